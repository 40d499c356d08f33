"""PCA of the animated maps, on numpy arrays, as the talk's "Step 2: Compression/Decompression" does it.

The data: per shape its map minus the mean (the talk: "use zoomed neutral expression as mean"), one row per
shape, texels x channels flattened. :func:`iterative_pca` is the talk's "Iterative Calculation" ("Algorithm:
From Wikipedia: calculate first eigenvector; after each eigenvector, subtract out the projection of each vector
into the eigenvector"): power iteration for the leading eigenvector of the shapes' covariance, then deflation.
:func:`gram_pca` gets the same components from the shapes' Gram matrix (shapes x shapes), accumulated over
blocks of texels read one at a time, so the maps never sit in memory together (Sirovich's method of snapshots,
"Turbulence and the dynamics of coherent structures", 1987: with fewer shapes than texels the eigenvectors of
D D^T give those of D^T D). Both are checked against numpy's SVD (Eckart-Young: the truncated SVD is the best
rank-k approximation) in the tests.

:func:`regional_weights` is the talk's "Regions": "instead of choosing weights for each texture, you choose
weights for each region": per shape, the least-squares weights of every component masked by each region ("find
optimal weights for 8 separate masked textures"), each region's fitted under its own mask (see
:func:`regional_weights` for why, and for the joint least squares also offered).
"""
from __future__ import annotations

from collections.abc import Callable, Iterable

import numpy as np

__all__ = ["iterative_pca", "gram_pca", "project", "regional_weights", "regional_fit", "reconstruct",
           "captured_energy", "REGIONAL_METHODS"]


def iterative_pca(data: np.ndarray, components: int, *, iterations: int = 200, tolerance: float = 1e-10,
                  seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(K, T) unit basis vectors and (K,) their eigenvalues (variance captured, summed over shapes) of ``data``
    (S, T: one row per shape, already minus the mean), one eigenvector at a time: power iteration on
    ``D^T D`` (as ``D^T (D v)``, never forming it), then every row's projection on it subtracted."""
    residue = np.array(data, dtype=np.float64, copy=True)
    rng = np.random.default_rng(seed)
    basis, values = [], []
    for _ in range(min(components, *residue.shape)):
        vector = residue.T @ rng.standard_normal(len(residue))
        norm = np.linalg.norm(vector)
        if norm == 0:
            break
        vector /= norm
        for _ in range(iterations):
            following = residue.T @ (residue @ vector)
            norm = np.linalg.norm(following)
            if norm == 0:
                break
            following /= norm
            converged = 1.0 - abs(following @ vector) < tolerance
            vector = following
            if converged:
                break
        weights = residue @ vector
        values.append(float(weights @ weights))
        basis.append(vector)
        residue -= np.outer(weights, vector)
    return np.array(basis).reshape(-1, data.shape[1]), np.array(values)


def gram_pca(blocks: Callable[[], Iterable[np.ndarray]], shapes: int, components: int
             ) -> tuple[Callable[[np.ndarray], np.ndarray], np.ndarray, np.ndarray]:
    """PCA from a stream of texel blocks: ``blocks()`` yields (S, t) pieces of the (S, T) data (minus the mean)
    in texel order, and may be called twice. Returns a function that maps one block to its (K, t) piece of the
    basis (called with the blocks in the same order), the (K,) eigenvalues, and the (S, K) weights of each
    shape (its projections on the basis). The first pass accumulates the Gram matrix ``G = D D^T``; its
    eigenvectors ``U`` give the basis ``D^T U / sqrt(lambda)``, made block by block. Float32 blocks (the maps
    as stored) are multiplied in float32 and summed in float64, faster than converting each block (HISTORY.md),
    and a block's 65536 texels lose no digit the 8-bit textures keep."""
    gram = np.zeros((shapes, shapes))
    for block in blocks():
        block = np.asarray(block)
        if block.dtype != np.float32:
            block = block.astype(np.float64)
        gram += block @ block.T
    values, vectors = np.linalg.eigh(gram)
    order = np.argsort(values)[::-1][:components]
    values, vectors = np.clip(values[order], 0.0, None), vectors[:, order]
    keep = values > values.max(initial=0.0) * 1e-12
    values, vectors = values[keep], vectors[:, keep]
    scale = 1.0 / np.sqrt(values)

    def basis_of(block: np.ndarray) -> np.ndarray:
        block = np.asarray(block)
        if block.dtype != np.float32:
            return (vectors * scale).T @ block.astype(np.float64)
        return ((vectors * scale).T.astype(np.float32) @ block).astype(np.float64)
    return basis_of, values, vectors * np.sqrt(values)


def project(data: np.ndarray, basis: np.ndarray) -> np.ndarray:
    """(S, K) global PCA weights: each shape's projection on each (unit) basis vector."""
    return np.asarray(data, np.float64) @ basis.T


REGIONAL_METHODS = ("joint", "localized")
"""How :func:`regional_weights` fits: ``joint`` (the default) solves all regions' weights at once for the least
total error; ``localized`` fits each region's weights with that region's mask as the weight of every texel's
error."""


def regional_weights(data: np.ndarray, basis: np.ndarray, masks: np.ndarray, chunk: int = 1 << 16,
                     method: str = "joint") -> np.ndarray:
    """(S, K, R) per shape, component and region, the talk's regional weights ("instead of choosing weights for
    each texture, you choose weights for each region"; "find optimal weights for 8 separate masked textures.
    Least squares"), reconstructed as ``sum_k sum_r w[k, r] mask_r basis_k``. ``masks`` (R, T) per texel of
    the flattened data, summing to one; ``basis`` (K, T); ``data`` (S, T), which may be a memory map, is read
    ``chunk`` texels at a time and the (K R, T) masked components never exist whole.

    ``joint``: the least-squares optimum over all K R weights together: the least total error, never worse
    than the global weights (one of its choices). ``localized``: region r's weights minimise
    ``sum_t mask_r(t) (d(t) - sum_k w[k, r] basis_k(t))^2``, R systems of K x K; by Jensen's inequality (the
    masks sum to one) also never worse than global. Measured on the ICT expressions (``bench_compress.py``):
    joint 0.56 of the global error, localized 0.71; a change confined to the forehead leaks 22% (joint) or
    15% (localized) of itself outside it, one confined to the chin 0.5% or 4%: soft masks let both trade error
    across a border, so joint stays the default."""
    return regional_fit(data, basis, masks, chunk, method)[0]


def regional_fit(data: np.ndarray, basis: np.ndarray, masks: np.ndarray, chunk: int = 1 << 16,
                 method: str = "joint") -> tuple[np.ndarray, np.ndarray]:
    """:func:`regional_weights` and each row's residual energy (sum of squares of data minus reconstruction)."""
    if method not in REGIONAL_METHODS:
        raise ValueError(f"unknown regional method '{method}' (one of {', '.join(REGIONAL_METHODS)})")
    count, regions = len(basis), len(masks)
    energy = np.zeros(len(data))
    if method == "joint":
        normal = np.zeros((count * regions, count * regions))
        rhs = np.zeros((len(data), count * regions))
        for start in range(0, data.shape[1], chunk):
            piece = slice(start, start + chunk)
            rows = np.asarray(data[:, piece], np.float64)
            design = (basis[:, None, piece] * masks[None, :, piece]).reshape(count * regions, -1)
            normal += design @ design.T
            rhs += rows @ design.T
            energy += np.einsum("ij,ij->i", rows, rows)
        weights = np.linalg.lstsq(normal, rhs.T, rcond=None)[0].T
        residual = np.maximum(energy - np.einsum("ij,ij->i", rhs, weights), 0.0)
        return weights.reshape(len(data), count, regions), residual
    normal = np.zeros((regions, count, count))
    rhs = np.zeros((regions, len(data), count))
    for start in range(0, data.shape[1], chunk):
        piece = slice(start, start + chunk)
        rows = np.asarray(data[:, piece], np.float64)
        for r in range(regions):
            weighted = basis[:, piece] * masks[r, piece]
            normal[r] += weighted @ basis[:, piece].T
            rhs[r] += rows @ weighted.T
    weights = np.stack([np.linalg.lstsq(normal[r], rhs[r].T, rcond=None)[0].T for r in range(regions)], axis=2)
    residual = np.zeros(len(data))
    for start in range(0, data.shape[1], chunk):
        piece = slice(start, start + chunk)
        rows = np.asarray(data[:, piece], np.float64)
        rebuilt = reconstruct(np.zeros(rows.shape[1]), basis[:, piece], weights, masks[:, piece])
        residual += np.einsum("ij,ij->i", rows - rebuilt, rows - rebuilt)
    return weights, residual


def reconstruct(mean: np.ndarray, basis: np.ndarray, weights: np.ndarray, masks: np.ndarray | None = None
                ) -> np.ndarray:
    """``mean + sum_k w[k] basis_k`` (global weights (S, K)) or ``mean + sum_k sum_r w[k, r] mask_r basis_k``
    (regional weights (S, K, R) with ``masks`` (R, T)); (S, T)."""
    if masks is None:
        return mean + weights @ basis
    out = np.zeros((len(weights), basis.shape[1])) + mean
    for k in range(len(basis)):   # a component at a time: (S, T) at most in memory, never (S, K, T)
        out += (weights[:, k, :] @ masks) * basis[k]
    return out


def captured_energy(values: np.ndarray, total: float) -> float:
    """The share of the data's energy (sum of squares about the mean) that the components hold."""
    return float(values.sum() / total) if total > 0 else 1.0
