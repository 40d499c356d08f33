"""The mocap solve's least squares, on numpy arrays (the talk's "Part 3: Driving with Mocap").

Every frame asks the same question of the same matrix: which non-negative blendshape weights ``w`` best give
the frame's joint offsets, ``min |A w - b|``, ``A`` (channels x shapes) the shapes' joint offsets. The talk
solves it with NNLS ("Disallow negative weights: can't do a negative eyebrow up"), clamps at 1 ("I just clamped
at the end"; "could use a proper range solver"), and splits every joint offset into 6 channels
``[+x, -x, +y, -y, +z, -z]`` so that opposing shapes cannot cancel (Case 4).

:func:`nnls_frames` solves all frames at once by block principal pivoting (J. Kim and H. Park, "Fast
nonnegative matrix factorization: an active-set-like method and comparisons", SIAM J. Sci. Comput. 33(6),
2011, Algorithm 2 with its column grouping): the normal equations ``G = A^T A`` are shared by all frames,
frames whose passive sets agree are solved together with one Cholesky factorisation, and a frame's passive set
starts from a solved frame near it (keyframes first), so most frames need one or two exchanges.
:func:`bounded_frames` adds the upper bound (``0 <= w <= 1``) by fixing the weights that pass it at the bound
and solving the rest again, until the bound's multipliers agree (a box active set around the same solver).
"""
from __future__ import annotations

import numpy as np

__all__ = ["six_channel", "nnls_frames", "bounded_frames", "objective"]


def six_channel(offsets: np.ndarray) -> np.ndarray:
    """(..., J, 3) joint offsets to (..., 6 J): per joint ``[+x, -x, +y, -y, +z, -z]``, each the part of the
    offset on that side (the talk's Case 4: [0, 5, 0] -> [0, 0, 5, 0, 0, 0], [1, -5, 0] -> [1, 0, 0, 5, 0, 0])."""
    offsets = np.asarray(offsets, np.float64)
    split = np.stack([np.maximum(offsets, 0.0), np.maximum(-offsets, 0.0)], axis=-1)   # (..., J, 3, 2)
    return split.reshape(*offsets.shape[:-2], -1)


def objective(matrix: np.ndarray, weights: np.ndarray, targets: np.ndarray) -> np.ndarray:
    """(F,) ``|A w_f - b_f|^2`` of weights (S, F) against targets (M, F)."""
    residual = matrix @ weights - targets
    return np.einsum("ij,ij->j", residual, residual)


def _solve_groups(gram: np.ndarray, rhs: np.ndarray, passive: np.ndarray, chunk: int = 512) -> np.ndarray:
    """(S, F) the least-squares solution of every column on its passive set, zero elsewhere. The columns are
    sorted by the size of their sets; each chunk's systems are gathered at the chunk's largest size (a smaller
    set padded with identity rows) and solved by one batched LAPACK call (numpy's stacked ``solve``), not a
    Python loop over sets: the solve's results are sparse, so the systems are much smaller than S x S. A ridge
    of 1e-12 of G's mean diagonal keeps a set of dependent shapes solvable."""
    count, frames = rhs.shape
    out = np.zeros_like(rhs)
    ridge = 1e-12 * float(np.trace(gram)) / max(count, 1) + 1e-300
    sizes = passive.sum(0)
    order = np.argsort(sizes, kind="stable")
    for start in range(0, frames, chunk):
        columns = order[start:start + chunk]
        k = int(sizes[columns].max())
        if k == 0:
            continue
        p = passive[:, columns].T                                           # (f, S)
        # each column's passive indices first (in order), then padding that points at index 0
        ranks = np.argsort(~p, axis=1, kind="stable")[:, :k]                # (f, k)
        real = np.take_along_axis(p, ranks, axis=1)                          # (f, k) False where padding
        index = np.where(real, ranks, 0)
        both = real[:, :, None] & real[:, None, :]
        systems = np.where(both, gram[index[:, :, None], index[:, None, :]], 0.0)
        diagonal = np.arange(k)
        systems[:, diagonal, diagonal] += np.where(real, ridge, 1.0)
        right = np.where(real, rhs[index, columns[:, None]], 0.0)
        solved = np.linalg.solve(systems, right[..., None])[..., 0]           # (f, k)
        rows = np.where(real, index, count)                                  # padding lands in a spare row
        block = np.zeros((len(columns), count + 1))
        np.put_along_axis(block, rows, np.where(real, solved, 0.0), axis=1)
        out[:, columns] = block[:, :count].T
    return out


def _bpp(gram: np.ndarray, rhs: np.ndarray, passive: np.ndarray, allowed: np.ndarray, tolerance: float,
         max_iterations: int) -> np.ndarray:
    """Block principal pivoting for ``min 1/2 w^T G w - c^T w, w >= 0`` of every column of ``rhs``, the
    variables outside ``allowed`` held at zero."""
    count, frames = rhs.shape
    passive = passive & allowed
    x = _solve_groups(gram, rhs, passive)
    y = gram @ x - rhs
    alpha = np.full(frames, 3)
    best = np.full(frames, count + 1)
    for _ in range(max_iterations):
        infeasible = ((passive & (x < -tolerance)) | (~passive & (y < -tolerance))) & allowed
        counts = infeasible.sum(0)
        todo = counts > 0
        if not todo.any():
            break
        better = todo & (counts < best)
        best[better] = counts[better]
        alpha[better] = 3
        patience = todo & ~better & (alpha >= 1)
        alpha[patience] -= 1
        whole = better | patience
        passive[:, whole] ^= infeasible[:, whole]
        backup = np.flatnonzero(todo & ~whole)            # the single largest infeasible index: it terminates
        if len(backup):
            last = count - 1 - np.argmax(infeasible[::-1, backup], axis=0)
            passive[last, backup] ^= True
        columns = np.flatnonzero(todo)
        x[:, columns] = _solve_groups(gram, rhs[:, columns], passive[:, columns])
        y[:, columns] = gram @ x[:, columns] - rhs[:, columns]
    return np.where(passive, np.maximum(x, 0.0), 0.0)


def nnls_frames(matrix: np.ndarray, targets: np.ndarray, *, stride: int = 8, tolerance: float = 1e-10,
                max_iterations: int = 500) -> np.ndarray:
    """(S, F) non-negative least-squares weights of every frame: ``matrix`` (M, S), ``targets`` (M, F). Every
    ``stride``-th frame is solved first from an empty passive set; every frame then starts from its keyframe's
    passive set (a frame's shapes are mostly its neighbour's)."""
    matrix = np.asarray(matrix, np.float64)
    targets = np.asarray(targets, np.float64)
    gram = matrix.T @ matrix
    rhs = matrix.T @ targets
    return _nnls_normal(gram, rhs, np.ones(rhs.shape, bool), stride=stride, tolerance=tolerance,
                        max_iterations=max_iterations)


def _threshold(gram: np.ndarray, rhs: np.ndarray, tolerance: float) -> float:
    """How far below zero a weight or multiplier may be and still count as feasible: ``tolerance`` of the
    problem's largest entry."""
    return tolerance * max(float(np.abs(rhs).max(initial=0.0)), float(np.abs(gram).max(initial=0.0)), 1e-300)


def _nnls_normal(gram: np.ndarray, rhs: np.ndarray, allowed: np.ndarray, *, stride: int, tolerance: float,
                 max_iterations: int) -> np.ndarray:
    frames = rhs.shape[1]
    scale = _threshold(gram, rhs, tolerance)
    keys = np.arange(0, frames, max(1, stride))
    start = np.zeros((rhs.shape[0], len(keys)), bool)
    key_weights = _bpp(gram, rhs[:, keys], start, allowed[:, keys], scale, max_iterations)
    nearest = np.minimum(np.arange(frames) // max(1, stride), len(keys) - 1)
    passive = (key_weights > 0)[:, nearest]
    return _bpp(gram, rhs, passive, allowed, scale, max_iterations)


def bounded_frames(matrix: np.ndarray, targets: np.ndarray, upper: float = 1.0, *, stride: int = 8,
                   tolerance: float = 1e-10, max_iterations: int = 500) -> np.ndarray:
    """(S, F) least-squares weights in ``[0, upper]`` of every frame (the talk's "proper range solver"): the
    NNLS of :func:`nnls_frames`; the weights above ``upper`` fixed there and the others solved again with
    their pull taken out; a fixed weight whose multiplier says it wants to come down released; until neither
    changes."""
    matrix = np.asarray(matrix, np.float64)
    targets = np.asarray(targets, np.float64)
    gram = matrix.T @ matrix
    rhs = matrix.T @ targets
    at_upper = np.zeros(rhs.shape, bool)
    scale = _threshold(gram, rhs, tolerance)
    weights = np.zeros_like(rhs)
    for _ in range(rhs.shape[0] + 1):
        fixed = at_upper * upper
        free = _nnls_normal(gram, rhs - gram @ fixed, ~at_upper, stride=stride, tolerance=tolerance,
                            max_iterations=max_iterations)
        weights = np.where(at_upper, upper, free)
        gradient = gram @ weights - rhs                       # > 0 at the bound: lowering it would help
        above = ~at_upper & (weights > upper + scale)
        release = at_upper & (gradient > scale)
        if not above.any() and not release.any():
            break
        at_upper = (at_upper | above) & ~release
    return np.clip(weights, 0.0, upper)
