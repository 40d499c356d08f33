"""Mean curvature of a triangle mesh per vertex: the discrete mean-curvature normal of Meyer et al.,
"Discrete Differential-Geometry Operators for Triangulated 2-Manifolds" (2003), over their mixed Voronoi area
(Voronoi where the triangle is not obtuse, else half or a quarter of the triangle). Positive where the surface bulges out (along its normals), in 1/units."""
from __future__ import annotations

import numpy as np

from facerig_usd.geometry.mesh import vertex_normals

__all__ = ["mean_curvature"]


def mean_curvature(points: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """(V,) signed mean curvature H = (k1 + k2) / 2; 0 on vertices of no triangle and on the mesh's border
    (where the one-sided operator means nothing)."""
    points = np.asarray(points, np.float64)
    laplace = np.zeros_like(points)
    area = np.zeros(len(points))
    corners = points[triangles]
    doubled = np.linalg.norm(np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]), axis=1)
    cots = np.zeros(triangles.shape)          # cotangent of the angle at each corner
    for k in range(3):
        u = corners[:, (k + 1) % 3] - corners[:, k]
        v = corners[:, (k + 2) % 3] - corners[:, k]
        cots[:, k] = (u * v).sum(1) / np.maximum(np.linalg.norm(np.cross(u, v), axis=1), 1e-12)
    obtuse = cots < 0
    for k in range(3):
        i, j = triangles[:, k], triangles[:, (k + 1) % 3]
        edge = (points[j] - points[i]) * cots[:, (k + 2) % 3][:, None]   # the edge i-j, the angle at o
        np.add.at(laplace, i, edge)
        np.add.at(laplace, j, -edge)
        # vertex k's share of the triangle: its Voronoi part, or half / a quarter of an obtuse triangle
        a, b = (k + 1) % 3, (k + 2) % 3
        voronoi = (((corners[:, b] - corners[:, k]) ** 2).sum(1) * cots[:, a]
                   + ((corners[:, a] - corners[:, k]) ** 2).sum(1) * cots[:, b]) / 8.0
        share = np.where(obtuse.any(1), np.where(obtuse[:, k], doubled / 4.0, doubled / 8.0), voronoi)
        np.add.at(area, triangles[:, k], share)
    # sum_j (cot a + cot b)(p_j - p_i) / (2 A_i) = -2 H n (the mean-curvature normal)
    curvature_normal = laplace / np.maximum(2.0 * area, 1e-20)[:, None]
    h = -0.5 * (curvature_normal * vertex_normals(points, triangles)).sum(1)
    edges = np.sort(np.concatenate([triangles[:, [0, 1]], triangles[:, [1, 2]], triangles[:, [2, 0]]]), axis=1)
    key = edges[:, 0].astype(np.int64) * len(points) + edges[:, 1]
    unique, counts = np.unique(key, return_counts=True)
    border = unique[counts == 1]
    h[np.unique(np.concatenate([border // len(points), border % len(points)]))] = 0.0
    h[area <= 0] = 0.0
    return h
