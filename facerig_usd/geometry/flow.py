"""Optical flow between textures in the rig's UVs, and flow turned into where each vertex should be.

The talk fixes texture swimming with optical flow on high-pass diffuse (and curvature) between a scan and its
neighbours, and "reapplies the optical flow results to the mesh". Here: OpenCV's DIS flow (Kroeger et al.,
"Fast Optical Flow using Dense Inverse Search", ECCV 2016) on contrast-normalised high-pass luminance, kept only
where forward and backward flow agree.
"""
from __future__ import annotations

import cv2
import numpy as np

from facerig_usd.geometry.images import luminance as rgb_luminance, masked_blur
from facerig_usd.geometry.raster import UVLocator

__all__ = ["high_pass", "dense_flow", "flow_targets"]


def high_pass(rgb: np.ndarray, mask: np.ndarray, sigma: float = 4.0) -> np.ndarray:
    """Luminance minus its blur (``sigma`` texels), divided by its local contrast, as 8 bits around 128: what
    is left is the skin's own detail (pores, freckles, the dots), not its lighting or its blood flow."""
    luminance = rgb_luminance(rgb)
    m = mask.astype(np.float32)
    detail = (luminance - masked_blur(luminance, m, sigma)) * m
    contrast = np.sqrt(masked_blur(detail ** 2, m, 2.5 * sigma)) + 1e-3
    return np.clip(128.0 + 40.0 * detail / contrast * m, 0, 255).astype(np.uint8)


def dense_flow(reference: np.ndarray, moving: np.ndarray, *, consistency: float = 0.5,
               initial: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Flow F (H, W, 2; texels, x right, y down) with reference(p) ~ moving(p + F(p)), and where it holds:
    the backward flow from ``p + F(p)`` must come back within ``consistency`` texels. ``initial``: a first
    guess of F (DIS refines a flow it is given); the backward flow starts from its negation."""
    dis = cv2.DISOpticalFlow.create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM)
    dis.setFinestScale(0)
    forward = dis.calc(reference, moving, None if initial is None else np.ascontiguousarray(initial, np.float32))
    backward = dis.calc(moving, reference, None if initial is None else np.ascontiguousarray(-initial, np.float32))
    h, w = reference.shape
    grid_x, grid_y = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    back = cv2.remap(backward, grid_x + forward[..., 0], grid_y + forward[..., 1], cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_CONSTANT, borderValue=(1e3, 1e3))
    return forward, np.linalg.norm(forward + back, axis=-1) < consistency


def flow_targets(flow: np.ndarray, valid: np.ndarray, vertex_uv: np.ndarray, locator: UVLocator,
                 points: np.ndarray, triangles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Where each vertex should be after the flow: the skin that the reference shows at the vertex's UV ``u``
    is found at ``u + F(u)`` in the moving texture, that is on the current mesh's point at ``u + F(u)``.
    Returns (V, 3) targets and the mask of vertices whose flow is valid and lands inside the layout."""
    size = flow.shape[0]
    col = vertex_uv[:, 0] * size - 0.5
    row = (1.0 - vertex_uv[:, 1]) * size - 0.5
    c0, r0 = np.clip(np.round(col).astype(int), 0, size - 1), np.clip(np.round(row).astype(int), 0, size - 1)
    ok = valid[r0, c0]
    map_x, map_y = col.astype(np.float32)[None], row.astype(np.float32)[None]
    # one channel at a time, each contiguous: OpenCV reads a strided channel view as interleaved data
    fx, fy = (cv2.remap(np.ascontiguousarray(flow[..., k]), map_x, map_y, cv2.INTER_LINEAR,
                                borderMode=cv2.BORDER_REPLICATE)[0] for k in range(2))
    moved_uv = vertex_uv + np.stack([fx, -fy], axis=1) / size
    # the nearest place of the layout, accepted within a texel and a half: a vertex on a chart's border whose
    # flow points out of the chart stays on the border rather than losing its correction
    tri, bary = locator.locate(moved_uv, strict=False)
    landed = (locator.corner_uv[np.maximum(tri, 0)] * bary[..., None]).sum(1)
    ok &= (tri >= 0) & (np.linalg.norm(landed - moved_uv, axis=1) * size <= 1.5)
    targets = points.copy()
    targets[ok] = (points[triangles[tri[ok]]] * bary[ok][..., None]).sum(1)
    return targets, ok
