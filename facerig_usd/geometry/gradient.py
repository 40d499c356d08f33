"""Per-triangle differential operators on a triangle mesh: the gradient of a piecewise-linear function, the
deformation gradient between two poses of one mesh (Sumner and Popovic, "Deformation Transfer for Triangle
Meshes", SIGGRAPH 2004, section 3), and rotations by polar decomposition."""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp

__all__ = ["triangle_areas", "gradient_operator", "deformation_gradients", "polar_rotations"]

DEGENERATE_AREA = 1e-12
"""Triangles with less area than this (squared stage units) carry no gradient."""


def triangle_areas(points: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """(T,) areas."""
    p = points[triangles]
    return 0.5 * np.linalg.norm(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), axis=1)


def gradient_operator(points: np.ndarray, triangles: np.ndarray) -> sp.csr_matrix:
    """G (3T x V): ``(G @ f)[3t:3t+3]`` is the gradient on triangle t of the function that is linear on each
    triangle and takes the value ``f[v]`` at vertex v (``grad phi_i = n x (p_k - p_j) / 2A``). ``G.T @ diag(A)
    @ G`` (A: each triangle's area three times) is the cotangent Laplacian. Degenerate triangles' rows are zero."""
    p = points[triangles]
    cross = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    double_area = np.linalg.norm(cross, axis=1)
    good = double_area > 2 * DEGENERATE_AREA
    unit = np.zeros_like(cross)
    unit[good] = cross[good] / double_area[good, None]
    scale = np.where(good, 1.0 / np.maximum(double_area, 1e-300), 0.0)
    rows, cols, values = [], [], []
    base = 3 * np.arange(len(triangles))
    for corner in range(3):
        j, k = (corner + 1) % 3, (corner + 2) % 3
        grad = np.cross(unit, p[:, k] - p[:, j]) * scale[:, None]
        for axis in range(3):
            rows.append(base + axis)
            cols.append(triangles[:, corner])
            values.append(grad[:, axis])
    return sp.csr_matrix((np.concatenate(values), (np.concatenate(rows), np.concatenate(cols))),
                         shape=(3 * len(triangles), len(points)))


def _frames(points: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """(T, 3, 3) columns: two edges and the normal scaled by the square root of its length (Sumner and
    Popovic's fourth vertex), so that a frame is invertible and the normal scales as the edges do."""
    p = points[triangles]
    e1, e2 = p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]
    normal = np.cross(e1, e2)
    length = np.linalg.norm(normal, axis=1, keepdims=True)
    normal = normal / np.sqrt(np.maximum(length, 1e-300))
    return np.stack([e1, e2, normal], axis=2)


def deformation_gradients(rest: np.ndarray, deformed: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """(T, 3, 3) affine parts Q with ``Q @ (rest edge) = deformed edge`` for both edges of each triangle and its
    normal (Sumner and Popovic 2004, eq. 3-4); the identity on a degenerate triangle."""
    before, after = _frames(rest, triangles), _frames(deformed, triangles)
    out = np.broadcast_to(np.eye(3), (len(triangles), 3, 3)).copy()
    good = (triangle_areas(rest, triangles) > DEGENERATE_AREA) & (triangle_areas(deformed, triangles) > DEGENERATE_AREA)
    if good.any():
        out[good] = after[good] @ np.linalg.inv(before[good])
    return out


def polar_rotations(matrices: np.ndarray) -> np.ndarray:
    """(N, 3, 3) the rotation of each matrix's polar decomposition (the closest rotation, by SVD)."""
    u, _, vt = np.linalg.svd(matrices)
    flip = np.where(np.linalg.det(u @ vt) < 0, -1.0, 1.0)
    u[:, :, 2] *= flip[:, None]
    return u @ vt

