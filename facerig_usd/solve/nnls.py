"""The mocap solve's least squares, on numpy arrays (the talk's "Part 3: Driving with Mocap").

Every frame asks the same question of the same matrix: which non-negative blendshape weights ``w`` best give
the frame's joint offsets, ``min |A w - b|``, ``A`` (channels x shapes) the shapes' joint offsets. The talk
solves it with NNLS ("Disallow negative weights: can't do a negative eyebrow up"), clamps at 1 ("I just clamped
at the end"; "could use a proper range solver"), and splits every joint offset into 6 channels
``[+x, -x, +y, -y, +z, -z]`` so that opposing shapes cannot cancel (Case 4).

:func:`nnls_frames` solves all frames at once by block principal pivoting (J. Kim and H. Park, "Fast
nonnegative matrix factorization: an active-set-like method and comparisons", SIAM J. Sci. Comput. 33(6),
2011, Algorithm 2), and :func:`nnls_systems` many systems (a take's regions) in one call. Two backends give the
same answers (:func:`solve_backend`):

- ``llvm`` (where Dr.Jit's LLVM backend loads, for systems of at most :data:`.bpp_llvm.MAX_SHAPES` shapes): one
  compiled kernel for all systems and frames, each lane pivoting its own frames in turn, each frame starting from
  the previous one's positive weights (:mod:`.bpp_llvm`);
- ``numpy`` (the rest, and everything without libLLVM): the normal equations ``G = A^T A`` shared by all frames,
  every passive set's system solved from a table of the inverses of ``G`` on all its subsets
  (:class:`_PassiveSolver`, where the region has few enough shapes), only the frames not yet optimal looked at
  again, and a frame's passive set started from the nearest frame solved before it (every 64th frame first, from
  nothing; then every 8th; then the rest), so most frames need one solve or two.

:func:`bounded_frames` adds the upper bound (``0 <= w <= 1``) by fixing the weights that pass it at the bound
and solving the rest again, until the bound's multipliers agree (a box active set around the same solver).
"""
from __future__ import annotations

import os
from typing import Sequence

import numpy as np

from facerig_usd.jit import llvm_available
from facerig_usd.solve.bpp_llvm import MAX_SHAPES, bpp_systems

__all__ = ["six_channel", "nnls_frames", "nnls_systems", "bounded_frames", "bounded_systems", "objective",
           "solve_backend"]


KEYFRAME_STRIDES = (64, 8)
COMPILED_STRIDES = ()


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


class _PassiveSolver:
    """Solves ``G_PP x_P = c_P`` for many columns at once, each on its own passive set ``P``.

    With few shapes (the talk's regions have 9 to 13) it keeps the inverse of ``G_PP`` for every one of the
    ``2^S`` subsets, built by bordering (each subset's inverse from the subset without its highest index by
    the Schur-complement update of the block-matrix inverse, Golub and Van Loan, "Matrix Computations",
    sec. 3.1 and 4.2), so a column's solve is one gathered matrix-vector product and the sets visited are
    never factorised again. It does so where building the table (``2^S S^2``) costs less than solving the
    frames (``F S^3``) and it fits in 64 MiB; otherwise each call gathers its columns' systems and solves them
    by one batched LAPACK call. A ridge of 1e-12 of G's mean diagonal keeps a set of dependent shapes
    solvable."""

    table_bytes = 64 << 20

    def __init__(self, gram: np.ndarray, frames: int) -> None:
        self.gram = gram
        count = gram.shape[0]
        self.ridge = _ridge(gram)
        size = (1 << count) * count * count * 8 if count < 40 else np.inf
        self.table = None
        if size <= self.table_bytes and (1 << count) <= frames * count:
            self.table = self._subset_inverses()
            self.powers = 1 << np.arange(count, dtype=np.int64)

    def _subset_inverses(self) -> np.ndarray:
        """(2^S, S, S): entry ``k`` the inverse of ``G`` on the subset whose bits are ``k``, zero outside it.
        Each level works on whole S x S entries, so its products are contiguous BLAS calls; the entries are
        zero outside their subsets, so the extra work multiplies zeros."""
        gram, count = self.gram, self.gram.shape[0]
        out = np.empty((1 << count, count, count))
        out[0] = 0.0
        for k in range(count):
            # the subsets without index k are done, and nothing past index k is in them
            size = 1 << k
            parents = out[:size]
            u = (parents.reshape(size * count, count) @ gram[:, k]).reshape(size, count)
            schur = gram[k, k] + self.ridge - u @ gram[:, k]
            u[:, k] = -1.0
            children = out[size:2 * size]
            np.multiply(u[:, :, None], (u / schur[:, None])[:, None, :], out=children)
            children += parents
        return out

    def __call__(self, rhs: np.ndarray, passive: np.ndarray) -> np.ndarray:
        """(S, F) the least-squares solution of every column on its passive set, zero elsewhere."""
        if self.table is not None:
            inverses = self.table[passive.T.astype(np.int64) @ self.powers]
            return np.matmul(inverses, rhs.T[:, :, None])[:, :, 0].T
        return self._solve_gathered(rhs, passive)

    def _solve_gathered(self, rhs: np.ndarray, passive: np.ndarray, chunk: int = 512) -> np.ndarray:
        """The columns sorted by the size of their sets; each chunk's systems gathered at the chunk's largest
        size (a smaller set padded with identity rows) and solved by numpy's stacked ``solve``: the solve's
        results are sparse, so the systems are much smaller than S x S."""
        gram = self.gram
        count, frames = rhs.shape
        out = np.zeros_like(rhs)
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
            systems[:, diagonal, diagonal] += np.where(real, self.ridge, 1.0)
            right = np.where(real, rhs[index, columns[:, None]], 0.0)
            solved = np.linalg.solve(systems, right[..., None])[..., 0]           # (f, k)
            rows = np.where(real, index, count)                                  # padding lands in a spare row
            block = np.zeros((len(columns), count + 1))
            np.put_along_axis(block, rows, np.where(real, solved, 0.0), axis=1)
            out[:, columns] = block[:, :count].T
        return out


def _bpp(solve: _PassiveSolver, rhs: np.ndarray, passive: np.ndarray, allowed: np.ndarray | None,
         tolerance: float, max_iterations: int) -> np.ndarray:
    """Block principal pivoting for ``min 1/2 w^T G w - c^T w, w >= 0`` of every column of ``rhs``, the
    variables outside ``allowed`` (None: all allowed) held at zero. A column is optimal when its weights on
    the passive set and its gradient off it are all non-negative; the work arrays hold only the columns not
    yet optimal, and each optimal column is written out once."""
    gram = solve.gram
    count, frames = rhs.shape
    out = np.zeros_like(rhs)
    if allowed is not None:
        passive = passive & allowed
    x = solve(rhs, passive) if passive.any() else np.zeros_like(rhs)
    columns = np.arange(frames)
    alpha = np.full(frames, 3)
    best = np.full(frames, count + 1)
    for _ in range(max_iterations):
        gradient = gram @ x - rhs
        infeasible = np.where(passive, x, gradient) < -tolerance
        if allowed is not None:
            infeasible &= allowed
        counts = infeasible.sum(0)
        todo = counts > 0
        done = ~todo
        out[:, columns[done]] = x[:, done]
        if not todo.any():
            break
        columns, passive, rhs, infeasible = columns[todo], passive[:, todo], rhs[:, todo], infeasible[:, todo]
        counts, alpha, best = counts[todo], alpha[todo], best[todo]
        if allowed is not None:
            allowed = allowed[:, todo]
        better = counts < best
        best = np.where(better, counts, best)
        alpha = np.where(better, 3, alpha)
        patience = ~better & (alpha >= 1)
        alpha = alpha - patience
        whole = better | patience
        passive ^= infeasible & whole
        backup = np.flatnonzero(~whole)                   # the single largest infeasible index: it terminates
        if len(backup):
            last = count - 1 - np.argmax(infeasible[::-1, backup], axis=0)
            passive[last, backup] ^= True
        x = solve(rhs, passive)
    return np.maximum(out, 0.0)


def solve_backend() -> str:
    """``llvm`` where Dr.Jit's LLVM backend loads (:mod:`.bpp_llvm`), else ``numpy``; ``FACERIG_SOLVE_BACKEND``
    (``auto``, ``llvm`` or ``numpy``) chooses."""
    chosen = os.environ.get("FACERIG_SOLVE_BACKEND", "auto").strip().lower() or "auto"
    if chosen not in ("auto", "llvm", "numpy"):
        raise ValueError(f"FACERIG_SOLVE_BACKEND={chosen!r}: expected auto, llvm or numpy")
    if chosen == "numpy":
        return "numpy"
    if llvm_available():
        return "llvm"
    if chosen == "llvm":
        raise RuntimeError("FACERIG_SOLVE_BACKEND=llvm, but Dr.Jit's LLVM backend does not load here "
                           "(install libllvm19 or set DRJIT_LIBLLVM_PATH)")
    return "numpy"


def nnls_frames(matrix: np.ndarray, targets: np.ndarray, *, strides: tuple[int, ...] | None = None,
                tolerance: float = 1e-10, max_iterations: int = 500) -> np.ndarray:
    """(S, F) non-negative least-squares weights of every frame: ``matrix`` (M, S), ``targets`` (M, F). Every
    ``strides[0]``-th frame is solved first from an empty passive set; the frames of each finer stride, and
    then all the others, start from the passive set of the nearest frame solved before them (a frame's shapes
    are mostly its neighbour's). None: the backend's default strides."""
    return nnls_systems([(matrix, targets)], strides=strides, tolerance=tolerance,
                        max_iterations=max_iterations)[0]


def nnls_systems(systems: Sequence[tuple[np.ndarray, np.ndarray]], *, strides: tuple[int, ...] | None = None,
                 tolerance: float = 1e-10, max_iterations: int = 500) -> list[np.ndarray]:
    """:func:`nnls_frames` of many systems ``(matrix, targets)`` at once (the compiled backend solves them in one
    launch)."""
    normal = [_normal(matrix, targets) for matrix, targets in systems]
    return _solve_normal([g for g, _ in normal], [c for _, c in normal], [None] * len(normal), strides=strides,
                         tolerance=tolerance, max_iterations=max_iterations)


def _normal(matrix: np.ndarray, targets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    matrix = np.asarray(matrix, np.float64)
    targets = np.asarray(targets, np.float64)
    return matrix.T @ matrix, matrix.T @ targets


def _threshold(gram: np.ndarray, rhs: np.ndarray, tolerance: float) -> float:
    """How far below zero a weight or multiplier may be and still count as feasible: ``tolerance`` of the
    problem's largest entry."""
    return tolerance * max(float(np.abs(rhs).max(initial=0.0)), float(np.abs(gram).max(initial=0.0)), 1e-300)


def _ridge(gram: np.ndarray) -> float:
    """1e-12 of G's mean diagonal: keeps a set of dependent shapes solvable."""
    return 1e-12 * float(np.trace(gram)) / max(gram.shape[0], 1) + 1e-300


def _nearest(solved: np.ndarray, columns: np.ndarray) -> np.ndarray | None:
    """For each of ``columns``, the nearest frame already solved (None: none is)."""
    known = np.flatnonzero(solved)
    if not len(known):
        return None
    after = np.minimum(np.searchsorted(known, columns), len(known) - 1)
    before = np.maximum(after - 1, 0)
    return np.where(np.abs(known[before] - columns) <= np.abs(known[after] - columns), known[before], known[after])


def _solve_normal(grams: list[np.ndarray], rhss: list[np.ndarray], alloweds: list[np.ndarray | None], *,
                  strides: tuple[int, ...] | None, tolerance: float, max_iterations: int,
                  solvers: list[_PassiveSolver | None] | None = None) -> list[np.ndarray]:
    """Every system's weights from its normal equations: the small ones by the compiled kernel where it loads,
    the others (and all of them without it) by numpy's :func:`_nnls_normal`. ``solvers``: numpy's passive-set
    solver of each system, reused where given and filled in where built (a caller that solves the same systems
    again, as the bounded solve does, builds each subset table once)."""
    compiled = solve_backend() == "llvm"
    out: list[np.ndarray | None] = [None] * len(grams)
    batch = [k for k, g in enumerate(grams) if compiled and 0 < g.shape[0] <= MAX_SHAPES and rhss[k].shape[1]]
    for k in sorted(set(range(len(grams))) - set(batch)):
        solver = solvers[k] if solvers is not None and solvers[k] is not None else \
            _PassiveSolver(grams[k], rhss[k].shape[1])
        if solvers is not None:
            solvers[k] = solver
        out[k] = _nnls_normal(solver, rhss[k], alloweds[k],
                              strides=KEYFRAME_STRIDES if strides is None else strides, tolerance=tolerance,
                              max_iterations=max_iterations)
    if batch:
        solved = _compiled_levels([grams[k] for k in batch], [rhss[k] for k in batch], [alloweds[k] for k in batch],
                                  strides=COMPILED_STRIDES if strides is None else strides, tolerance=tolerance,
                                  max_iterations=max_iterations)
        for k, weights in zip(batch, solved):
            out[k] = weights
    return out


def _compiled_levels(grams: list[np.ndarray], rhss: list[np.ndarray], alloweds: list[np.ndarray | None], *,
                     strides: tuple[int, ...], tolerance: float, max_iterations: int) -> list[np.ndarray]:
    """The keyframe levels of :func:`_nnls_normal` with every system's frames of a level in one kernel launch."""
    thresholds = [_threshold(g, c, tolerance) for g, c in zip(grams, rhss)]
    ridges = [_ridge(g) for g in grams]
    out = [np.zeros_like(c) for c in rhss]
    solved = [np.zeros(c.shape[1], bool) for c in rhss]
    for stride in (*strides, 1):
        columns, starts = [], []
        for c, done, weights in zip(rhss, solved, out):
            if not done.any() and stride == 1:
                columns.append(slice(None))
                starts.append(None)
                continue
            chosen = np.flatnonzero((np.arange(c.shape[1]) % stride == 0) & ~done)
            nearest = _nearest(done, chosen)
            columns.append(chosen)
            starts.append(None if nearest is None else weights[:, nearest] > 0)
        weights = bpp_systems(grams, [c[:, chosen] for c, chosen in zip(rhss, columns)], starts,
                                 [None if a is None else a[:, chosen] for a, chosen in zip(alloweds, columns)],
                                 thresholds, ridges, max_iterations)
        for k, chosen in enumerate(columns):
            out[k][:, chosen] = weights[k]
            solved[k][chosen] = True
    return out


def _nnls_normal(solve: _PassiveSolver, rhs: np.ndarray, allowed: np.ndarray | None, *, strides: tuple[int, ...],
                 tolerance: float, max_iterations: int) -> np.ndarray:
    """Every ``strides[0]``-th frame solved from an empty passive set, then every ``strides[1]``-th of the
    rest from the passive set of the nearest frame solved, and so on down to every frame."""
    frames = rhs.shape[1]
    scale = _threshold(solve.gram, rhs, tolerance)
    out = np.zeros_like(rhs)
    solved = np.zeros(frames, bool)
    index = np.arange(frames)
    for stride in (*strides, 1):
        columns = np.flatnonzero((index % stride == 0) & ~solved)
        if not len(columns):
            continue
        nearest = _nearest(solved, columns)
        start = np.zeros((rhs.shape[0], len(columns)), bool) if nearest is None else out[:, nearest] > 0
        out[:, columns] = _bpp(solve, rhs[:, columns], start, None if allowed is None else allowed[:, columns],
                               scale, max_iterations)
        solved[columns] = True
    return out


def bounded_frames(matrix: np.ndarray, targets: np.ndarray, upper: float = 1.0, *,
                   strides: tuple[int, ...] | None = None, tolerance: float = 1e-10,
                   max_iterations: int = 500) -> np.ndarray:
    """(S, F) least-squares weights in ``[0, upper]`` of every frame (the talk's "proper range solver"): the
    NNLS of :func:`nnls_frames`; the weights above ``upper`` fixed there and the others solved again with
    their pull taken out; a fixed weight whose multiplier says it wants to come down released; until neither
    changes."""
    return bounded_systems([(matrix, targets)], upper, strides=strides, tolerance=tolerance,
                           max_iterations=max_iterations)[0]


def bounded_systems(systems: Sequence[tuple[np.ndarray, np.ndarray]], upper: float = 1.0, *,
                    strides: tuple[int, ...] | None = None, tolerance: float = 1e-10,
                    max_iterations: int = 500) -> list[np.ndarray]:
    """:func:`bounded_frames` of many systems at once."""
    normal = [_normal(matrix, targets) for matrix, targets in systems]
    grams, rhss = [g for g, _ in normal], [c for _, c in normal]
    scales = [_threshold(g, c, tolerance) for g, c in normal]
    at_upper = [np.zeros(c.shape, bool) for c in rhss]
    weights = [np.zeros_like(c) for c in rhss]
    pending = list(range(len(normal)))
    solvers: list[_PassiveSolver | None] = [None] * len(normal)
    for _ in range(max((c.shape[0] for c in rhss), default=0) + 1):
        if not pending:
            break
        reused = [solvers[k] for k in pending]
        free = _solve_normal([grams[k] for k in pending],
                             [rhss[k] - grams[k] @ (at_upper[k] * upper) for k in pending],
                             [~at_upper[k] for k in pending], strides=strides, tolerance=tolerance,
                             max_iterations=max_iterations, solvers=reused)
        for k, solver in zip(pending, reused):
            solvers[k] = solver
        still = []
        for k, solved in zip(pending, free):
            weights[k] = np.where(at_upper[k], upper, solved)
            gradient = grams[k] @ weights[k] - rhss[k]            # > 0 at the bound: lowering it would help
            above = ~at_upper[k] & (weights[k] > upper + scales[k])
            release = at_upper[k] & (gradient > scales[k])
            if above.any() or release.any():
                at_upper[k] = (at_upper[k] | above) & ~release
                still.append(k)
        pending = still
    return [np.clip(w, 0.0, upper) for w in weights]
