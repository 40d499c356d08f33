"""What makes a synthetic capture session as hard as a real one: the ways a real capture departs from the rig.

- Dots are painted by hand: each a little off its marker vertex, each of its own size (the manifest still says
  the nominal radius).
- The skin slides over the skull: the dots on rigid anatomy move a little from scan to scan.
- A scanner's frame is its own: any rotation, offsets of a head's size.
- The skin has detail the rig cannot represent (pores, wrinkles): in the scan geometry, not only its texture.
- Every scan is shot with its own exposure and white balance.

:class:`Realism` holds how much of each; :data:`HONEST` is the default for sessions made from a real face
(``ict``), :data:`IDEAL` the rig's own world (the procedural demo). Surface points are (triangle, barycentrics)
of the rig, so every scan's truth follows them through its expression.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from facerig_usd.geometry.barycentric import barycentrics_from_gram, gram_terms, outside_amount
from facerig_usd.geometry.mesh import vertex_normals

__all__ = ["Realism", "HONEST", "IDEAL", "SurfacePoints", "dot_centres", "slide", "random_pose",
           "exposure_and_white_balance"]


@dataclass(frozen=True)
class Realism:
    """How far a synthetic capture departs from the rig (lengths in mm)."""

    dot_offset_mm: tuple[float, float] = (0.0, 0.0)
    """Each dot's centre lies this far (uniformly in the range) from its marker vertex, along the skin."""
    dot_radius_mm: tuple[float, float] = (1.5, 1.5)
    """Each dot's radius, uniformly in the range (the manifest keeps 1.5)."""
    skull_slide_mm: float = 0.0
    """The dots on rigid anatomy move up to this far along the skin in each scan but the neutral."""
    any_pose: bool = False
    """Each scan in any orientation and up to 100 mm off the rig (else a few mm and degrees)."""
    detail_mm: float = 0.0
    """Depth of the skin detail (pores, expression wrinkles) displaced into the scan geometry."""
    exposure: float = 0.0
    """Each scan's exposure gain in [1 - e, 1 + e] and white balance per channel in [1 - e/3, 1 + e/3]."""

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


HONEST = Realism(dot_offset_mm=(0.3, 1.0), dot_radius_mm=(1.2, 1.8), skull_slide_mm=0.3, any_pose=True,
                 detail_mm=0.1, exposure=0.25)
IDEAL = Realism()


@dataclass
class SurfacePoints:
    """Points on the rig surface: a triangle (P,) and barycentrics (P, 3) each."""

    triangles: np.ndarray
    bary: np.ndarray

    def on(self, points: np.ndarray, triangles: np.ndarray) -> np.ndarray:
        """Their positions on a mesh with the rig's triangles (the neutral, or any expression)."""
        return (points[triangles[self.triangles]] * self.bary[..., None]).sum(1)


def _tangent(normal: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A random unit direction perpendicular to each unit normal (N, 3)."""
    helper = np.where(np.abs(normal[:, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
    u = np.cross(normal, helper)
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    v = np.cross(normal, u)
    angle = rng.uniform(0.0, 2 * np.pi, len(normal))[:, None]
    return np.cos(angle) * u + np.sin(angle) * v


def _onto_surface(points: np.ndarray, triangles: np.ndarray, targets: np.ndarray, k: int = 24) -> SurfacePoints:
    """The surface point nearest each target among the ``k`` triangles whose centroids are nearest it."""
    corners = points[triangles]
    tree = cKDTree(corners.mean(1))
    _, near = tree.query(targets, k=min(k, len(triangles)))
    near = np.atleast_2d(near)
    origin, e0, e1, d00, d01, d11, det = (term[near] for term in gram_terms(corners))
    bary = barycentrics_from_gram(targets[:, None] - origin, e0, e1, d00, d01, d11, det)
    miss = outside_amount(bary)
    clipped = np.clip(bary, 0.0, None)
    clipped /= np.maximum(clipped.sum(-1, keepdims=True), 1e-12)
    on = origin + e0 * clipped[..., 1:2] + e1 * clipped[..., 2:]
    distance = np.linalg.norm(on - targets[:, None], axis=-1) + 1e-9 * miss
    best = np.argmin(distance, axis=1)
    rows = np.arange(len(targets))
    return SurfacePoints(near[rows, best], clipped[rows, best])


def dot_centres(points: np.ndarray, triangles: np.ndarray, marker_vertices: np.ndarray,
                offset_mm: tuple[float, float], rng: np.random.Generator) -> SurfacePoints:
    """Where each dot is painted: a random direction along the skin from its marker vertex, at a distance
    uniformly in ``offset_mm``, put back on the surface (the offsets are small against the mesh's curvature).
    Without an offset, exactly the vertices."""
    if offset_mm[1] <= 0:
        markers = np.asarray(marker_vertices)
        holds = (triangles[None] == markers[:, None, None]).any(axis=2)   # (M, T): the triangles at each vertex
        triangle = np.argmax(holds, axis=1)
        return SurfacePoints(triangle, (triangles[triangle] == markers[:, None]).astype(float))
    normals = vertex_normals(points, triangles)[marker_vertices]
    distance = rng.uniform(offset_mm[0], offset_mm[1], len(marker_vertices))[:, None]
    targets = points[marker_vertices] + distance * _tangent(normals, rng)
    return _onto_surface(points, triangles, targets)


def slide(points: np.ndarray, triangles: np.ndarray, at: SurfacePoints, which: np.ndarray, distance_mm: float,
          rng: np.random.Generator) -> SurfacePoints:
    """``at`` with the points ``which`` (bool mask) moved along the skin by up to ``distance_mm``."""
    moved = SurfacePoints(at.triangles.copy(), at.bary.copy())
    index = np.flatnonzero(which)
    if not len(index) or distance_mm <= 0:
        return moved
    start = at.on(points, triangles)[index]
    face = np.cross(points[triangles[at.triangles[index], 1]] - points[triangles[at.triangles[index], 0]],
                    points[triangles[at.triangles[index], 2]] - points[triangles[at.triangles[index], 0]])
    normals = face / np.maximum(np.linalg.norm(face, axis=1, keepdims=True), 1e-12)
    step = rng.uniform(0.0, distance_mm, len(index))[:, None] * _tangent(normals, rng)
    landed = _onto_surface(points, triangles, start + step)
    moved.triangles[index], moved.bary[index] = landed.triangles, landed.bary
    return moved


def random_pose(rng: np.random.Generator, any_pose: bool, near_mm: float = 4.0, near_degrees: float = 3.0
                ) -> np.ndarray:
    """A 4x4 rig-to-scan transform (column vectors): any rotation and up to 100 mm away, or within
    ``near_mm`` and ``near_degrees`` of the rig."""
    if any_pose:
        q = rng.standard_normal(4)
        q /= np.linalg.norm(q)
        w, x, y, z = q
        rotation = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                             [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                             [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
        translation = rng.uniform(-100.0, 100.0, 3)
    else:
        axis = rng.standard_normal(3)
        axis /= np.linalg.norm(axis)
        angle = np.radians(rng.uniform(-near_degrees, near_degrees))
        k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
        rotation = np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k
        translation = rng.uniform(-near_mm, near_mm, 3)
    pose = np.eye(4)
    pose[:3, :3], pose[:3, 3] = rotation, translation
    return pose


def exposure_and_white_balance(rng: np.random.Generator, exposure: float) -> np.ndarray:
    """(3,) per-channel factors of one scan's exposure and white balance."""
    if exposure <= 0:
        return np.ones(3)
    return rng.uniform(1 - exposure, 1 + exposure) * rng.uniform(1 - exposure / 3, 1 + exposure / 3, 3)
