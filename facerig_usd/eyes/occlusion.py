"""Eye ambient occlusion on numpy arrays, as the talk's "Eyes" slides do it: "AO baked into Lat-Long space",
"Compress all 70 maps with PCA", "Drive using Y of eye joints".

- :func:`eye_occlusion`: per texel of a lat-long image around an eyeball (its fitted sphere), the AO of the
  eyeball's surface there under the shape's eyelids (:func:`facerig_usd.maps.occlusion.ambient_occlusion`: the
  cosine-weighted open fraction of the hemisphere, rays against the shape's head mesh).
- :func:`driver_joints`: the joints around each eye, whose Y offsets drive the AO's PCA weights
  (:mod:`facerig_usd.driven`, shared with the teeth: the PCA about the neutral and the ridge-fitted map).
"""
from __future__ import annotations

import numpy as np

from facerig_usd.geometry.sphere import latlong_directions
from facerig_usd.maps.occlusion import Occluder, ambient_occlusion

__all__ = ["eye_occlusion", "driver_joints", "split_eyes"]


def eye_occlusion(occluder: Occluder, centre: np.ndarray, radius: float, width: int, height: int, *,
                  rays: int = 64, max_distance: float | None = None, seed: int = 0) -> np.ndarray:
    """(height, width) AO (1 open, 0 shut) of the sphere ``centre``, ``radius`` at every lat-long texel, against
    ``occluder`` (the shape's head). ``max_distance`` defaults to four radii: the lids, the brow and the nose
    shade an eye, the back of the head does not."""
    directions = latlong_directions(width, height).reshape(-1, 3)
    points = np.asarray(centre, np.float64) + radius * directions
    reach = 4.0 * radius if max_distance is None else max_distance
    return ambient_occlusion(occluder, points, directions, rays=rays, max_distance=reach,
                             seed=seed).reshape(height, width)


def driver_joints(joint_rest: np.ndarray, centre: np.ndarray, radius: float, count: int) -> np.ndarray:
    """The ``count`` joints nearest the eye's surface among those within two radii of its centre (the lids'
    joints sit on the eyeball's rim, about one radius away)."""
    distance = np.linalg.norm(np.asarray(joint_rest, np.float64) - centre, axis=1)
    near = np.flatnonzero(distance < 2.0 * radius)
    return near[np.argsort(np.abs(distance[near] - radius), kind="stable")[:count]]


def split_eyes(maps: np.ndarray, count: int) -> list[np.ndarray]:
    """An (H, count W) map of the eyes side by side (as ``facerig eyes`` lays them out) as one (H, W) per eye."""
    return np.split(np.asarray(maps), count, axis=1)
