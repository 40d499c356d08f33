"""Barycentric coordinates of points in triangles: the one place every stage solves them.

:func:`uv_barycentrics` is the 2D solve (Cramer's rule on the triangle's edge vectors) used by the UV
rasterizer, the UV locator and the nearest point of a UV triangle; :func:`gram_terms` and
:func:`barycentrics_from_gram` are the 3D solve (the normal equations of the projection onto the triangle's
plane, Ericson, "Real-Time Collision Detection", 2004, section 3.4), split so that closest-point queries can
cache the per-triangle terms.
"""
from __future__ import annotations

import numpy as np

__all__ = ["uv_barycentrics", "gram_terms", "barycentrics_from_gram", "outside_amount"]

DEGENERATE = 1e-18
"""Squared-area scale below which a triangle is degenerate: its barycentrics are (3, -1, -1), outside."""


def uv_barycentrics(p: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Barycentrics (..., 3) of 2D points ``p`` in triangles ``(a, b, c)``, all broadcasting (..., 2).

    Coordinates are unclipped (negative outside the triangle); a degenerate triangle gives (3, -1, -1), which
    every caller reads as outside."""
    v0, v1, v2 = b - a, c - a, p - a
    det = v0[..., 0] * v1[..., 1] - v0[..., 1] * v1[..., 0]
    ok = np.abs(det) > DEGENERATE
    safe = np.where(ok, det, 1.0)
    w1 = np.where(ok, (v2[..., 0] * v1[..., 1] - v2[..., 1] * v1[..., 0]) / safe, -1.0)
    w2 = np.where(ok, (v0[..., 0] * v2[..., 1] - v0[..., 1] * v2[..., 0]) / safe, -1.0)
    return np.stack([1.0 - w1 - w2, w1, w2], axis=-1)


def gram_terms(corners: np.ndarray) -> tuple[np.ndarray, ...]:
    """Per triangle of (T, 3, 3) corners: origin, the two edges, their Gram entries and determinant."""
    origin, e0, e1 = corners[:, 0], corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]
    d00, d01, d11 = (e0 * e0).sum(-1), (e0 * e1).sum(-1), (e1 * e1).sum(-1)
    det = d00 * d11 - d01 * d01
    det = np.where(np.abs(det) < DEGENERATE, DEGENERATE, det)
    return origin, e0, e1, d00, d01, d11, det


def barycentrics_from_gram(offset: np.ndarray, e0: np.ndarray, e1: np.ndarray, d00: np.ndarray,
                           d01: np.ndarray, d11: np.ndarray, det: np.ndarray) -> np.ndarray:
    """Barycentrics (..., 3) of the projection onto each triangle's plane of ``offset`` = point - origin,
    from :func:`gram_terms` (indexed alike)."""
    d20 = np.einsum("...d,...d->...", offset, e0)
    d21 = np.einsum("...d,...d->...", offset, e1)
    w1 = (d11 * d20 - d01 * d21) / det
    w2 = (d00 * d21 - d01 * d20) / det
    return np.stack([1.0 - w1 - w2, w1, w2], axis=-1)


def outside_amount(bary: np.ndarray) -> np.ndarray:
    """How far outside its triangle each point is: the sum of its negative barycentrics (0 inside)."""
    return np.clip(-bary, 0.0, None).sum(-1)
