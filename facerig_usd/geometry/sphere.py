"""Eyeballs as spheres: a least-squares sphere fit, eyeball shells grouped into eyes, and the lat-long
parameterisation of a sphere that the talk bakes eye AO in ("Eyes: AO baked into Lat-Long space").

Lat-long convention (the eye's own frame is the rig's: +z forward, +y up): a texel's longitude is
``atan2(x, z)`` (0 at the front, u = 0.5) and its latitude ``asin(y)`` (v = 1 at the top, row 0 of an image, as
every image in the project is stored).
"""
from __future__ import annotations

import numpy as np
from scipy.sparse.csgraph import connected_components
from scipy.sparse import coo_matrix

__all__ = ["fit_sphere", "eye_groups", "latlong_directions", "latlong_uv"]


def fit_sphere(points: np.ndarray) -> tuple[np.ndarray, float, float]:
    """(centre (3,), radius, RMS distance of the points to the sphere) of the least-squares sphere through
    ``points`` (N >= 4), by the algebraic fit ``|p|^2 = 2 c.p + (r^2 - |c|^2)``, which is linear in its
    unknowns (Pratt, "Direct least-squares fitting of algebraic surfaces", SIGGRAPH 1987)."""
    points = np.asarray(points, np.float64)
    if len(points) < 4:
        raise ValueError(f"a sphere needs at least 4 points, not {len(points)}")
    origin = points.mean(0)
    local = points - origin
    system = np.hstack([2.0 * local, np.ones((len(local), 1))])
    solution, *_ = np.linalg.lstsq(system, (local ** 2).sum(1), rcond=None)
    centre = solution[:3]
    radius = float(np.sqrt(max(solution[3] + centre @ centre, 0.0)))
    rms = float(np.sqrt(((np.linalg.norm(local - centre, axis=1) - radius) ** 2).mean()))
    return centre + origin, radius, rms


def eye_groups(points: np.ndarray, triangles: np.ndarray) -> list[np.ndarray]:
    """The vertex indices of every eye in a mesh of eyeballs: its connected shells (a sclera, an iris, a cornea
    are often separate), those whose fitted spheres' centres lie within the larger radius of each other taken
    as one eye; sorted by x, largest first (the rig's +x is the actor's left)."""
    points = np.asarray(points, np.float64)
    triangles = np.asarray(triangles, np.int64)
    edges = np.concatenate([triangles[:, [0, 1]], triangles[:, [1, 2]], triangles[:, [2, 0]]])
    graph = coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(len(points),) * 2)
    count, label = connected_components(graph, directed=False)
    used = np.zeros(len(points), bool)
    used[triangles.ravel()] = True
    shells = [np.flatnonzero((label == c) & used) for c in range(count)]
    shells = [s for s in shells if len(s) >= 4]
    spheres = [fit_sphere(points[s]) for s in shells]
    parent = list(range(len(shells)))

    def root(i: int) -> int:
        while parent[i] != i:
            i = parent[i]
        return i

    for i in range(len(shells)):
        for j in range(i + 1, len(shells)):
            (ci, ri, _), (cj, rj, _) = spheres[i], spheres[j]
            if np.linalg.norm(ci - cj) < max(ri, rj):
                parent[root(j)] = root(i)
    groups: dict[int, list[int]] = {}
    for i in range(len(shells)):
        groups.setdefault(root(i), []).append(i)
    eyes = [np.concatenate([shells[i] for i in members]) for members in groups.values()]
    return sorted(eyes, key=lambda ids: -float(points[ids, 0].mean()))


def latlong_directions(width: int, height: int) -> np.ndarray:
    """(height, width, 3) the unit direction at every texel centre of a lat-long image (row 0 at the top)."""
    u = (np.arange(width) + 0.5) / width
    v = 1.0 - (np.arange(height) + 0.5) / height
    longitude = (u - 0.5) * 2.0 * np.pi
    latitude = (v - 0.5) * np.pi
    lon, lat = np.meshgrid(longitude, latitude)
    return np.stack([np.cos(lat) * np.sin(lon), np.sin(lat), np.cos(lat) * np.cos(lon)], axis=-1)


def latlong_uv(directions: np.ndarray) -> np.ndarray:
    """(..., 2) the lat-long (u, v) of unit ``directions`` (..., 3), the inverse of :func:`latlong_directions`."""
    d = np.asarray(directions, np.float64)
    u = np.arctan2(d[..., 0], d[..., 2]) / (2.0 * np.pi) + 0.5
    v = np.arcsin(np.clip(d[..., 1], -1.0, 1.0)) / np.pi + 0.5
    return np.stack([u, v], axis=-1)
