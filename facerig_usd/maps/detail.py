"""Skin detail finer than the scan resolves, extracted from the diffuse (the talk: photogrammetry "can capture
fine wrinkles (but not pores)", so "you will have to sculpt or extract your normals from the diffuse"; its
normal maps use a "custom transfer function"), on numpy arrays.

The transfer function here is a gain, measured on the scan itself rather than set by hand. Where the skin
is deeper (pores, the floor of a wrinkle) its diffuse is darker, both in its albedo and in the shading that
photogrammetry bakes in. At each scan vertex we know two things. One is its height over the aligned base
mesh, which is a point sample of the true detail plus the scan's noise, even where the vertices are too far
apart to draw a pore. The other is the log luminance of the diffuse map there. The same operator, a
vertex's value minus the mean over its one-ring, is applied to both per-vertex fields. It removes what the
base mesh and the exposure contribute. The gain is then the least-squares slope of the one against the
other (robust: texels whose diffuse departs from the skin's by more than ``clip`` MADs, such as painted
dots, moles or hair, are left out).

The slope is the best linear prediction of the height from the diffuse, so a texture that does not follow
the relief gives a gain near 0 and adds nothing. The fit is kept only where it is significant (a
correlation of at least ``min_correlation`` and of three standard errors of an unrelated pair's) and the
gain has the expected sign (darker is deeper).

The detail height is the gain times the log luminance above one scan edge (the finest scale the scan's
geometry resolves, and the default of the geometric normals' noise reduction), clipped to the same ``clip``
MADs. It is added to the geometric normal
map by partial-derivative blending: the tangent-space slopes add, which is exact for adding heights (C.
Barré-Brisebois and S. Hill, "Blending in Detail", 2012).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import sparse

from facerig_usd.geometry.images import luminance, masked_blur

__all__ = ["DetailGain", "ring_difference", "fit_detail_gain", "log_luminance", "diffuse_detail_height",
           "height_slopes", "blend_slopes"]


@dataclass(frozen=True)
class DetailGain:
    """The fitted transfer: ``gain`` mm of height per unit of log luminance (0 where none is used),
    ``correlation`` of the fit, ``samples`` the vertices it used, ``used`` whether the detail is applied."""

    gain: float
    correlation: float
    samples: int
    used: bool

    def as_stats(self) -> dict:
        return {"detailGain": round(float(self.gain), 6), "detailCorrelation": round(float(self.correlation), 4),
                "detailSamples": int(self.samples), "detailUsed": bool(self.used)}


def ring_difference(triangles: np.ndarray, count: int, values: np.ndarray) -> np.ndarray:
    """(V,) or (V, K): each vertex's value (of each column) minus its mean over the vertices it shares an edge
    with (its one-ring)."""
    tris = np.asarray(triangles, np.int64)
    rows = np.concatenate([tris[:, 0], tris[:, 1], tris[:, 2], tris[:, 1], tris[:, 2], tris[:, 0]])
    cols = np.concatenate([tris[:, 1], tris[:, 2], tris[:, 0], tris[:, 0], tris[:, 1], tris[:, 2]])
    adjacency = sparse.coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(count, count)).tocsr()
    adjacency.data[:] = 1.0                      # an edge shared by two triangles counts once
    degree = np.maximum(np.asarray(adjacency.sum(1)).ravel(), 1.0)
    return values - (adjacency @ values) / degree.reshape((-1,) + (1,) * (np.ndim(values) - 1))


def fit_detail_gain(height_difference: np.ndarray, luminance_difference: np.ndarray, valid: np.ndarray, *,
                    clip: float = 4.0, min_correlation: float = 0.05, min_samples: int = 1000) -> DetailGain:
    """The least-squares slope of the vertices' ring differences of height (mm) against those of log
    luminance, over ``valid`` vertices whose luminance difference lies within ``clip`` MADs of the median."""
    x, y = luminance_difference[valid], height_difference[valid]
    if len(x) < min_samples:
        return DetailGain(0.0, 0.0, int(len(x)), False)
    median = np.median(x)
    spread = 1.4826 * np.median(np.abs(x - median))
    keep = np.abs(x - median) <= clip * max(spread, 1e-12)
    x, y = x[keep], y[keep]
    if len(x) < min_samples or not np.any(x):
        return DetailGain(0.0, 0.0, int(len(x)), False)
    gain = float((x * y).sum() / (x * x).sum())
    correlation = float(np.corrcoef(x, y)[0, 1]) if y.std() > 0 else 0.0
    # significant: 3 standard errors of an unrelated pair's correlation (1 / sqrt(n)), and not negligible
    used = bool(gain > 0 and correlation >= max(min_correlation, 3.0 / np.sqrt(len(x))))
    return DetailGain(gain if used else 0.0, correlation, int(len(x)), used)


def log_luminance(diffuse: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(H, W) log of the linear diffuse's luminance, and the mask of texels where it is defined."""
    lum = luminance(diffuse)
    defined = mask & (lum > 1e-4)
    return np.where(defined, np.log(np.maximum(lum, 1e-4)), 0.0).astype(np.float32), defined


def diffuse_detail_height(log_lum: np.ndarray, mask: np.ndarray, sigma: float, gain: float, clip: float = 4.0
                          ) -> np.ndarray:
    """(H, W) the detail height (mm, negative into the skin) the diffuse gives above the scale ``sigma``
    (texels): ``gain`` times the log luminance minus its masked Gaussian blur, clipped to ``clip`` MADs."""
    band = np.where(mask, log_lum - masked_blur(log_lum, mask, sigma), 0.0)
    if not mask.any() or gain == 0:
        return np.zeros(log_lum.shape, np.float32)
    spread = 1.4826 * float(np.median(np.abs(band[mask])))
    return (gain * np.clip(band, -clip * spread, clip * spread)).astype(np.float32)


def height_slopes(height: np.ndarray, mask: np.ndarray, jacobian: np.ndarray, rows: np.ndarray,
                  cols: np.ndarray) -> np.ndarray:
    """(N, 2) the tangent-space slopes (d height along T, along B) of a height map at the texels
    (``rows``, ``cols``), from its UV derivatives by central differences and each texel's (N, 2, 2) map from
    (d/du, d/dv) to the slopes (:func:`facerig_usd.geometry.tangents.tangent_slopes`). A derivative whose
    difference would reach a texel outside ``mask`` (a hole, a chart's border) is 0."""
    size_v, size_u = height.shape
    across_u = mask & np.roll(mask, -1, 1) & np.roll(mask, 1, 1)
    across_v = mask & np.roll(mask, -1, 0) & np.roll(mask, 1, 0)
    h_u = np.where(across_u, np.roll(height, -1, 1) - np.roll(height, 1, 1), 0.0) * (size_u / 2.0)
    h_v = -np.where(across_v, np.roll(height, -1, 0) - np.roll(height, 1, 0), 0.0) * (size_v / 2.0)  # v up
    gradient = np.stack([h_u[rows, cols], h_v[rows, cols]], axis=1).astype(np.float64)
    return np.einsum("nij,nj->ni", jacobian, gradient)


def blend_slopes(normals: np.ndarray, slopes: np.ndarray) -> np.ndarray:
    """(N, 3) tangent-space normals with a height's slopes added (partial-derivative blending): the normal
    ``(x, y, z)`` has slopes ``-(x, y) / z``, the detail's are added, and the sum is made a unit normal."""
    z = np.maximum(normals[:, 2:3], 1e-3)
    out = np.concatenate([normals[:, :2] / z - slopes, np.ones_like(z)], axis=1)
    return out / np.linalg.norm(out, axis=1, keepdims=True)
