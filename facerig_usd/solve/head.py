"""The head's rigid motion in a mocap take, from its rigid markers (skull, nose bridge), so that what is left is
the face's own motion (the talk: "current frame animation has offset from neutral").

Per frame, the rigid transform from the rig's rest markers to the frame's: Umeyama's weighted Procrustes
("Least-Squares Estimation of Transformation Parameters Between Two Point Patterns", IEEE PAMI 1991) by a
batched SVD of every frame's cross-covariance, started on the half of the markers that fit best (trimmed, as
align's rigid fit), then iteratively reweighted least squares with Tukey's biweight (Beaton and Tukey, Technometrics 1974) on each marker's residual, its scale the frame's
median absolute residual: a marker in a gap (confidence 0) or one that slid does not move the head.
"""
from __future__ import annotations

import numpy as np

__all__ = ["head_motion", "remove_head_motion", "MIN_RIGID_MARKERS"]

MIN_RIGID_MARKERS = 3
"""A frame needs this many confident rigid markers for its head pose; fewer, and it has none (NaN)."""


def _weighted_procrustes(rest: np.ndarray, frames: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """(F, 4, 4) column-vector rigid transforms minimising sum_m w_fm |T_f rest_m - frames_fm|^2."""
    w = weights / np.maximum(weights.sum(1, keepdims=True), 1e-300)            # (F, M)
    rest = np.broadcast_to(rest, frames.shape)                                  # (F, M, 3)
    mu_s = np.einsum("fm,fmc->fc", w, rest)
    mu_t = np.einsum("fm,fmc->fc", w, frames)
    s = rest - mu_s[:, None]
    t = frames - mu_t[:, None]
    covariance = np.einsum("fm,fmi,fmj->fij", w, t, s)
    u, _, vt = np.linalg.svd(covariance)
    d = np.sign(np.linalg.det(u @ vt))
    fix = np.ones((len(d), 3))
    fix[:, 2] = np.where(d == 0, 1.0, d)
    rotation = (u * fix[:, None, :]) @ vt
    out = np.tile(np.eye(4), (len(d), 1, 1))
    out[:, :3, :3] = rotation
    out[:, :3, 3] = mu_t - np.einsum("fij,fj->fi", rotation, mu_s)
    return out


def head_motion(rest: np.ndarray, frames: np.ndarray, confidence: np.ndarray | None = None, *,
                iterations: int = 8, tukey: float = 4.685, floor_mm: float = 0.05) -> tuple[np.ndarray, np.ndarray]:
    """(F, 4, 4) the head's transform per frame (rig rest -> frame) and (F, M) each marker's final weight.
    ``rest`` (M, 3) the rigid markers on the rig (or (F, M, 3): where the rig puts them in each frame),
    ``frames`` (F, M, 3) in the take (NaN in a gap),
    ``confidence`` (F, M) in [0, 1] (default: 1 where finite). Residuals are scaled by the frame's median
    absolute residual / 0.6745, at least ``floor_mm`` (the markers' noise: a perfect fit is no reason to
    distrust them all). A frame with fewer than :data:`MIN_RIGID_MARKERS` confident markers gets NaN."""
    frames = np.asarray(frames, np.float64)
    rest = np.broadcast_to(np.asarray(rest, np.float64), frames.shape)
    seen = np.isfinite(frames).all(-1)
    base = seen.astype(np.float64) if confidence is None else np.where(seen, np.asarray(confidence, np.float64), 0)
    points = np.where(seen[..., None], frames, 0.0)
    weights = base.copy()
    enough = (base > 0).sum(1) >= MIN_RIGID_MARKERS
    transforms = np.full((len(frames), 4, 4), np.nan)
    if not enough.any():
        return transforms, weights * 0
    pts, w0, rest = points[enough], base[enough], rest[enough]
    w = w0.copy()
    current = _weighted_procrustes(rest, pts, w)
    for _ in range(3):   # a trimmed start, as align's rigid fit: the half with the smallest residuals
        moved = np.einsum("fij,fmj->fmi", current[:, :3, :3], rest) + current[:, None, :3, 3]
        residual = np.where(w0 > 0, np.linalg.norm(moved - pts, axis=-1), np.nan)
        keep = residual <= np.maximum(np.nanmedian(residual, axis=1, keepdims=True), 0.0)
        keep |= (np.nan_to_num(residual, nan=np.inf).argsort(1).argsort(1) < MIN_RIGID_MARKERS)
        current = _weighted_procrustes(rest, pts, w0 * keep)
    for _ in range(iterations):
        moved = np.einsum("fij,fmj->fmi", current[:, :3, :3], rest) + current[:, None, :3, 3]
        residual = np.linalg.norm(moved - pts, axis=-1)
        masked = np.where(w0 > 0, residual, np.nan)
        scale = np.maximum(np.nanmedian(masked, axis=1) / 0.6745, floor_mm)[:, None]
        u = residual / (tukey * scale)
        w = w0 * np.where(u < 1, (1 - u ** 2) ** 2, 0.0)
        few = (w > 0).sum(1) < MIN_RIGID_MARKERS        # keep the best three rather than lose the frame
        for r in np.flatnonzero(few):
            best = np.argsort(np.where(w0[r] > 0, residual[r], np.inf))[:MIN_RIGID_MARKERS]
            w[r] = 0
            w[r, best] = w0[r, best]
        current = _weighted_procrustes(rest, pts, w)
    transforms[enough] = current
    weights[enough] = w
    weights[~enough] = 0
    return transforms, weights


def remove_head_motion(points: np.ndarray, transforms: np.ndarray) -> np.ndarray:
    """(F, N, 3) take points brought back into the rig's rest frame: ``T_f^-1 p`` per frame (NaN stays NaN)."""
    rotation = transforms[:, :3, :3]
    translation = transforms[:, :3, 3]
    return np.einsum("fji,fnj->fni", rotation, points - translation[:, None])
