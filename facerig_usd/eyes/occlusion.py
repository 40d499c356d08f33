"""Eye ambient occlusion on numpy arrays, as the talk's "Eyes" slides do it: "AO baked into Lat-Long space",
"Compress all 70 maps with PCA", "Drive using Y of eye joints".

- :func:`eye_occlusion`: per texel of a lat-long image around an eyeball (its fitted sphere), the AO of the
  eyeball's surface there under the shape's eyelids (:func:`facerig_usd.maps.occlusion.ambient_occlusion`: the
  cosine-weighted open fraction of the hemisphere, rays against the shape's head mesh).
- :func:`eye_pca`: the shapes' maps minus the neutral's, their leading principal components by numpy's SVD
  (Eckart-Young: the best rank-k approximation), and each shape's weights on them.
- :func:`driver_joints` and :func:`fit_driver`: the joints around each eye, and the linear map from their Y
  offsets to the PCA weights, fitted by ridge regression over the shapes (every shape is one sample: its joints'
  offsets, which FaceRigShapeJointsAPI stores, and its map's weights). A frame's eye AO is then a function of its
  eyelid joints, whatever moved them: the solved shapes or joint animation ("Ignore blendshapes for eyelids
  and lips; just use joint animation").
"""
from __future__ import annotations

import numpy as np

from facerig_usd.geometry.sphere import latlong_directions
from facerig_usd.maps.occlusion import Occluder, ambient_occlusion

__all__ = ["eye_occlusion", "eye_pca", "driver_joints", "fit_driver", "drive", "rebuild", "split_eyes"]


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


def eye_pca(maps: np.ndarray, neutral: int, components: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """PCA of (S, T) maps about the neutral's (row ``neutral``, the talk's mean): (T,) mean, (K, T) unit
    components, (S, K) every shape's weights and the fraction of the variance about the mean they capture."""
    maps = np.asarray(maps, np.float64)
    mean = maps[neutral]
    data = maps - mean
    _, values, vectors = np.linalg.svd(data, full_matrices=False)
    keep = int(min(components, np.count_nonzero(values > 1e-12 * max(values.max(initial=0.0), 1e-300))))
    basis = vectors[:keep]
    total = float((values ** 2).sum())
    captured = float((values[:keep] ** 2).sum() / total) if total > 0 else 1.0
    return mean, basis, data @ basis.T, captured


def driver_joints(joint_rest: np.ndarray, centre: np.ndarray, radius: float, count: int) -> np.ndarray:
    """The ``count`` joints nearest the eye's surface among those within two radii of its centre (the lids'
    joints sit on the eyeball's rim, about one radius away)."""
    distance = np.linalg.norm(np.asarray(joint_rest, np.float64) - centre, axis=1)
    near = np.flatnonzero(distance < 2.0 * radius)
    return near[np.argsort(np.abs(distance[near] - radius), kind="stable")[:count]]


def fit_driver(y_offsets: np.ndarray, weights: np.ndarray, ridge: float | None = None) -> tuple[np.ndarray, float]:
    """(K, J) the linear map from (S, J) joint Y offsets to (S, K) PCA weights, and the ridge it used.

    No constant: the neutral's joints are at rest and its weights zero (the mean is its map), so a frame at rest
    gets the neutral's AO. Ridge regression (Hoerl and Kennard 1970), since a rig has about as many eyelid joints
    as expressions: the penalty, relative to the offsets' mean energy, is the one of a log grid (1e-6 to 1e3)
    with the least leave-one-out error, computed in closed form from the hat matrix (Allen's PRESS, 1974);
    ``ridge`` fixes it instead. A large penalty tends to the neutral's AO, so the chosen map predicts a left-out
    shape no worse than no change does, as far as the grid resolves it."""
    x = np.asarray(y_offsets, np.float64)
    y = np.asarray(weights, np.float64)
    gram = x.T @ x
    scale = max(float(np.trace(gram)) / max(len(gram), 1), 1e-300)
    candidates = [ridge] if ridge is not None else list(10.0 ** np.arange(-6.0, 3.5, 0.5))
    best = None
    for value in candidates:
        inverse = np.linalg.inv(gram + value * scale * np.eye(len(gram)))
        leverage = np.einsum("ij,jk,ik->i", x, inverse, x)
        residual = (y - x @ (inverse @ (x.T @ y))) / np.maximum(1.0 - leverage, 1e-9)[:, None]
        press = float((residual ** 2).sum())
        if best is None or press < best[0]:
            best = (press, value, (inverse @ (x.T @ y)).T)
    return best[2], float(best[1])


def drive(matrix: np.ndarray, y_offsets: np.ndarray) -> np.ndarray:
    """(..., K) the PCA weights of (..., J) joint Y offsets through a :func:`fit_driver` map."""
    return np.asarray(y_offsets, np.float64) @ np.asarray(matrix, np.float64).T


def rebuild(mean: np.ndarray, components: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """The (H, W) AO map of PCA ``weights`` (K,): the (H, W) mean plus the weighted (K, H, W) components, in
    [0, 1]."""
    return np.clip(mean + np.tensordot(np.asarray(weights, np.float64), components, axes=1), 0.0, 1.0)


def split_eyes(maps: np.ndarray, count: int) -> list[np.ndarray]:
    """An (H, count W) map of the eyes side by side (as ``facerig eyes`` lays them out) as one (H, W) per eye."""
    return np.split(np.asarray(maps), count, axis=1)
