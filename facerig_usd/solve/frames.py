"""Per-frame pieces of the mocap solve on numpy arrays: short gaps in a marker's trajectory filled, and a
frame's PCA texture weights from its blendshape weights (the talk's "animate by just changing weights (shader
constants)")."""
from __future__ import annotations

import warnings

import numpy as np
from scipy.interpolate import CubicSpline

__all__ = ["fill_gaps", "spikes", "texture_weights"]


def fill_gaps(positions: np.ndarray, max_gap: int = 10) -> tuple[np.ndarray, np.ndarray]:
    """(F, M, 3) positions with every gap (NaN run) of at most ``max_gap`` frames between two seen samples filled
    by a cubic spline through the marker's seen samples (natural ends; linear with fewer than 4), and the
    (F, M) mask of the samples filled. Longer gaps, and gaps at the take's ends, stay NaN: a solve must not
    invent a marker for long."""
    positions = np.asarray(positions, np.float64)
    out = positions.copy()
    filled = np.zeros(positions.shape[:2], bool)
    frames = np.arange(len(positions))
    for m in range(positions.shape[1]):
        seen = np.isfinite(positions[:, m]).all(-1)
        if seen.all() or seen.sum() < 2:
            continue
        missing = ~seen
        starts = np.flatnonzero(missing & ~np.r_[False, missing[:-1]])
        ends = np.flatnonzero(missing & ~np.r_[missing[1:], False]) + 1
        inner = [(a, b) for a, b in zip(starts, ends) if a > 0 and b < len(positions) and b - a <= max_gap]
        if not inner:
            continue
        known = frames[seen]
        if len(known) >= 4:
            curve = CubicSpline(known, positions[seen, m], bc_type="natural")
        else:
            def curve(t, known=known, values=positions[seen, m]):
                return np.stack([np.interp(t, known, values[:, c]) for c in range(3)], axis=-1)
        for a, b in inner:
            out[a:b, m] = curve(frames[a:b])
            filled[a:b, m] = True
    return out, filled


def spikes(residual: np.ndarray, *, window: int = 5, scale: float = 6.0, floor: float = 0.0) -> np.ndarray:
    """(F, M) the samples whose residual (F, M) (the distance of a marker to where the solved rig puts it) jumps
    above its neighbours' in time: more than the median of the ``window`` frames around it by ``scale`` robust
    standard deviations of that marker's jumps (1.4826 times their median) and by ``floor``. A reflection or a
    swapped label lasts a frame or two; a shape the rig cannot make, or one marker that sits off its site, lasts
    as long as the expression, and raises the median with it. NaN residuals are never spikes."""
    residual = np.asarray(residual, np.float64)
    half = window // 2
    padded = np.pad(residual, ((half, half), (0, 0)), constant_values=np.nan)
    windows = np.lib.stride_tricks.sliding_window_view(padded, window, axis=0)      # (F, M, window)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)      # a marker whose window is all gap
        jump = residual - np.nanmedian(windows, axis=-1)
        spread = 1.4826 * np.nanmedian(np.abs(jump), axis=0)                        # (M,)
    return np.isfinite(jump) & (jump > np.maximum(scale * np.nan_to_num(spread), floor))


def texture_weights(shape_weights: dict[str, np.ndarray], neutral: str, blend: np.ndarray,
                    names: list[str]) -> np.ndarray:
    """(F, C, R, K) a take's PCA texture weights: the neutral's regional weights plus, for every blendshape, its
    frame weight times its own minus the neutral's (the maps blend as the shapes do). ``shape_weights`` from
    FaceRigPCABasis.shapeWeights per shape (each (C, R, K)); ``blend`` the solved weights of ``names``, (F, S)
    for the whole face or (F, R, S) per region (region r's texture weights follow region r's shape weights);
    a shape without maps adds nothing."""
    base = np.asarray(shape_weights[neutral], np.float64)
    blend = np.asarray(blend, np.float64)
    if blend.ndim == 2:
        blend = np.broadcast_to(blend[:, None, :], (len(blend), base.shape[1], blend.shape[1]))
    out = np.broadcast_to(base, (len(blend),) + base.shape).copy()
    for s, name in enumerate(names):
        if name in shape_weights and name != neutral:
            out += np.einsum("fr,crk->fcrk", blend[:, :, s], shape_weights[name] - base)
    return out
