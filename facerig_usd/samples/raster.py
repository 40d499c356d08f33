"""A small triangle rasterizer in UV space (OpenCV fills, numpy barycentrics), for baking synthetic textures."""
from __future__ import annotations

import cv2
import numpy as np

__all__ = ["rasterize", "interpolate", "surface_areas", "uv_areas", "texel_footprint"]


def rasterize(tri_uv: np.ndarray, size: int, barycentrics: bool = True) -> tuple[np.ndarray, np.ndarray | None]:
    """Per texel of a ``size`` x ``size`` image: the covering triangle (-1 for none) and its barycentrics
    (None when not asked for).

    UV (0, 0) is the bottom-left corner of the image (row 0 is v = 1), as USD and OpenGL read textures.
    """
    pix = np.empty_like(tri_uv, dtype=np.float64)
    pix[..., 0] = tri_uv[..., 0] * size - 0.5
    pix[..., 1] = (1.0 - tri_uv[..., 1]) * size - 0.5
    ids = np.full((size, size), -1, np.int32)
    shift = 4
    fixed = np.round(pix * (1 << shift)).astype(np.int32)
    for index, corners in enumerate(fixed):
        cv2.fillConvexPoly(ids, corners, int(index), lineType=cv2.LINE_8, shift=shift)
    if not barycentrics:
        return ids, None
    rows, cols = np.nonzero(ids >= 0)
    tri = ids[rows, cols]
    a, b, c = pix[tri, 0], pix[tri, 1], pix[tri, 2]
    p = np.stack([cols, rows], axis=1).astype(np.float64)
    v0, v1, v2 = b - a, c - a, p - a
    d00 = (v0 * v0).sum(1); d01 = (v0 * v1).sum(1); d11 = (v1 * v1).sum(1)
    d20 = (v2 * v0).sum(1); d21 = (v2 * v1).sum(1)
    denom = d00 * d11 - d01 * d01
    denom[np.abs(denom) < 1e-12] = 1e-12
    w1 = (d11 * d20 - d01 * d21) / denom
    w2 = (d00 * d21 - d01 * d20) / denom
    bary = np.zeros((size, size, 3))
    weights = np.clip(np.stack([1 - w1 - w2, w1, w2], axis=1), 0, 1)
    bary[rows, cols] = weights / weights.sum(1, keepdims=True)
    return ids, bary


def interpolate(ids: np.ndarray, bary: np.ndarray, corner_values: np.ndarray) -> np.ndarray:
    """Interpolate per-corner values (T, 3, C) over a rasterization; empty texels are 0."""
    out = np.zeros(ids.shape + corner_values.shape[2:])
    mask = ids >= 0
    values = corner_values[ids[mask]]
    out[mask] = (values * bary[mask][..., None]).sum(1)
    return out


def surface_areas(corners: np.ndarray) -> np.ndarray:
    """Area of each triangle from its (T, 3, 3) corner positions."""
    return 0.5 * np.linalg.norm(np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]), axis=1)


def uv_areas(corner_uv: np.ndarray) -> np.ndarray:
    """Area of each triangle in UV space (the unit square) from its (T, 3, 2) corner UVs."""
    e1, e2 = corner_uv[:, 1] - corner_uv[:, 0], corner_uv[:, 2] - corner_uv[:, 0]
    return 0.5 * np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])


def texel_footprint(corners: np.ndarray, corner_uv: np.ndarray, size: int) -> np.ndarray:
    """Per triangle, the width of skin one texel of a ``size`` x ``size`` texture spans (the square root of the
    surface area over the texture area): (T, 3, 3) corner positions, (T, 3, 2) corner UVs."""
    return np.sqrt(surface_areas(corners) / np.maximum(uv_areas(corner_uv), 1e-15)) / size
