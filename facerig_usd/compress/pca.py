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
optimal weights for 8 separate masked textures"), solved jointly (the talk's one-component-at-a-time removal,
"leaving residue", can end worse than the global weights; the joint solve cannot).
"""
from __future__ import annotations

from collections.abc import Callable, Iterable

import numpy as np

__all__ = ["iterative_pca", "gram_pca", "project", "regional_weights", "regional_fit", "reconstruct",
           "captured_energy"]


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
    as stored) are multiplied in float32 and summed in float64: 3.5 times faster than converting each block,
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


def regional_weights(data: np.ndarray, basis: np.ndarray, masks: np.ndarray, chunk: int = 1 << 16
                     ) -> np.ndarray:
    """(S, K, R) per shape, component and region, the talk's regional weights: the least-squares weights of
    the components masked by each region ("find optimal weights for 8 separate masked textures"), for all
    components at once, so the fit is never worse than the global weights (which are one of its choices: the
    masks sum to one). ``masks`` (R, T) per texel of the flattened data (a channel-interleaved layout repeats a
    texel's mask per channel); ``basis`` (K, T). The normal equations are accumulated over ``chunk`` texels at
    a time: the (K R, T) masked components never exist whole, and ``data`` (which may be a memory map) is read
    a chunk at a time."""
    return regional_fit(data, basis, masks, chunk)[0]


def regional_fit(data: np.ndarray, basis: np.ndarray, masks: np.ndarray, chunk: int = 1 << 16
                 ) -> tuple[np.ndarray, np.ndarray]:
    """:func:`regional_weights` and each row's residual energy (sum of squares of data minus reconstruction),
    from the same normal equations: ``|d|^2 - b . w`` at the least-squares optimum."""
    count, regions = len(basis), len(masks)
    normal = np.zeros((count * regions, count * regions))
    rhs = np.zeros((len(data), count * regions))
    energy = np.zeros(len(data))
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
