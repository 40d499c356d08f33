"""De-lighting: the capture's lighting removed from a projected diffuse map using the aligned geometry.

A scan's texture is albedo times the irradiance the capture's lights gave each point, times the camera's
exposure and white balance. Irradiance from distant light is smooth in the surface normal: order-2 spherical
harmonics hold it to within a few percent for any lighting (Ramamoorthi and Hanrahan, "An Efficient
Representation for Irradiance Environment Maps", SIGGRAPH 2001). So per channel, colour ~ E(n) with E a
9-coefficient SH of the scan's normal, fitted by iteratively reweighted least squares (Tukey's biweight on the
log ratio) so that what is not lighting (painted dots, lips, brows, pores) does not bend it; the map divided by
E, normalised to E's mean over the face, keeps the skin's own colour variation and loses the shading.

What no geometry can tell is the absolute level (exposure times the mean irradiance): :func:`match_exposure`
sets each expression's level to the neutral's, per channel, on the skin both see.
"""
from __future__ import annotations

import numpy as np

from facerig_usd.maps.sh import SH_COUNT, sh_basis, sh_expand

__all__ = ["fit_irradiance", "delight", "match_exposure"]


def fit_irradiance(colours: np.ndarray, normals: np.ndarray, *, iterations: int = 8, tukey: float = 4.685,
                   max_samples: int = 200_000, seed: int = 0) -> np.ndarray:
    """(9, C) SH coefficients of the irradiance-times-mean-albedo that best explain ``colours`` (N, C, linear)
    from unit ``normals`` (N, 3), robustly: residuals of the log ratio beyond ``tukey`` robust standard
    deviations (the median absolute deviation's) weigh nothing."""
    colours = np.asarray(colours, dtype=np.float64)
    normals = np.asarray(normals, dtype=np.float64)
    if len(colours) > max_samples:
        pick = np.random.default_rng(seed).choice(len(colours), max_samples, replace=False)
        colours, normals = colours[pick], normals[pick]
    basis = sh_basis(normals)
    coefficients = np.zeros((SH_COUNT, colours.shape[1]))
    for c in range(colours.shape[1]):
        weight = np.ones(len(colours))
        values = colours[:, c]
        for _ in range(iterations):
            root = np.sqrt(weight)[:, None]
            coefficients[:, c] = np.linalg.lstsq(basis * root, values * root[:, 0], rcond=None)[0]
            fitted = basis @ coefficients[:, c]
            ratio = np.log(np.maximum(values, 1e-4) / np.maximum(fitted, 1e-4))
            centre = np.median(ratio)
            scale = 1.4826 * np.median(np.abs(ratio - centre)) + 1e-6
            u = (ratio - centre) / (tukey * scale)
            weight = np.where(np.abs(u) < 1.0, (1.0 - u * u) ** 2, 0.0)
            if weight.sum() < SH_COUNT * 4:
                break
    return coefficients


def delight(colours: np.ndarray, normals: np.ndarray, coefficients: np.ndarray, floor: float = 0.05
            ) -> np.ndarray:
    """``colours`` divided by the fitted irradiance at ``normals``, normalised to its mean over them (a
    fitted value under ``floor`` of that mean is taken as the floor: grazing normals the fit knows little of)."""
    fitted = sh_expand(normals, coefficients)
    mean = np.maximum(fitted.mean(0, keepdims=True), 1e-6)
    return colours * mean / np.maximum(fitted, floor * mean)


def match_exposure(colours: np.ndarray, reference: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``colours`` scaled per channel so that their median ratio to ``reference`` over ``mask`` is 1 (the
    camera's exposure and white balance of one scan against the neutral's); returns the scaled colours and the
    gains. Expressions change the albedo in places (blood flow, wrinkles); the median over the face is the skin
    they left as it was."""
    colours = np.asarray(colours, dtype=np.float64)
    if not mask.any():
        return colours, np.ones(colours.shape[-1])
    ratio = np.maximum(colours[mask], 1e-6) / np.maximum(reference[mask], 1e-6)
    gains = 1.0 / np.median(ratio, axis=0)
    return colours * gains, gains
