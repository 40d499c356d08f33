"""The cotangent Laplacian of a triangle mesh (Meyer et al., "Discrete Differential-Geometry Operators for
Triangulated 2-Manifolds", 2003), row-normalised."""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp

__all__ = ["cotangent_weights", "cotangent_laplacian"]


def cotangent_weights(points: np.ndarray, triangles: np.ndarray) -> sp.csr_matrix:
    """The symmetric cotangent edge weights (V x V): half the sum of the cotangents of the angles opposite each
    edge, negative cotangents clamped to zero (an obtuse triangle's edge would otherwise pull apart)."""
    n = len(points)
    rows, cols, weights = [], [], []
    for k in range(3):
        i, j, o = triangles[:, k], triangles[:, (k + 1) % 3], triangles[:, (k + 2) % 3]
        u, v = points[i] - points[o], points[j] - points[o]
        cot = (u * v).sum(1) / np.maximum(np.linalg.norm(np.cross(u, v), axis=1), 1e-12)
        w = 0.5 * np.clip(cot, 0.0, 1e3)
        rows += [i, j]; cols += [j, i]; weights += [w, w]
    rows, cols, weights = np.concatenate(rows), np.concatenate(cols), np.concatenate(weights)
    weights_matrix = sp.coo_matrix((weights, (rows, cols)), shape=(n, n)).tocsr()
    weights_matrix.sum_duplicates()
    return weights_matrix


def cotangent_laplacian(points: np.ndarray, triangles: np.ndarray) -> sp.csr_matrix:
    """The cotangent Laplacian L (V x V, rows sum to zero), negative cotangents clamped to keep it stable."""
    adjacency = cotangent_weights(points, triangles)
    degree = np.asarray(adjacency.sum(axis=1)).ravel()
    isolated = degree <= 0
    degree[isolated] = 1.0
    # normalised rows (a weighted mean of the neighbours minus the vertex): scale-free, like the talk's
    # "offset of a vertex from the average of its neighbours"
    # border vertices (neck cut, mouth and eye openings) keep their one-sided rows: a 1D border Laplacian, or
    # none, lets the lips and eyelids slide along the opening
    return (sp.diags(1.0 / degree) @ adjacency - sp.diags((~isolated).astype(float))).tocsr()
