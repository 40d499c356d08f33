"""Block principal pivoting compiled: the NNLS of :mod:`.nnls` as one Dr.Jit LLVM kernel.

Each SIMD lane of the kernel takes :data:`CHUNK` consecutive frames of one system and solves them in turn, each
frame's pivoting starting from the previous frame's positive weights (a frame's shapes are mostly its
neighbour's: about 1.5 pivot rounds a frame against 3.8 from nothing). It holds the frame's weights and passive
set (a bit mask) in registers and pivots until its own answer is optimal (J. Kim and H. Park, "Fast nonnegative
matrix factorization: an active-set-like method and comparisons", SIAM J. Sci. Comput. 33(6), 2011,
Algorithm 2, the same rules as :func:`.nnls._bpp`: all infeasible variables exchanged while their count falls,
three more tries when it does not, then only the largest one). A passive set's system ``G_PP x_P = c_P`` is
solved by a Cholesky factorisation of ``G`` with the variables outside ``P`` replaced by identity rows,
unrolled for the system's size, so no set is ever gathered or tabled: what the numpy solver spends on memory
traffic (the gathered inverses, the compaction of the frames not yet optimal) the kernel does in registers.

Many systems go into one launch, each padded to the largest size with identity rows that never enter a passive
set, so the kernel is traced once a call (about 2 ms); Dr.Jit compiles one kernel per padded size (0.04-0.3 s)
and keeps it, in memory and in its disk cache. Systems larger than :data:`MAX_SHAPES` are left to numpy: the
unrolled kernel grows as ``S^3``.
"""
from __future__ import annotations

import numpy as np

__all__ = ["MAX_SHAPES", "bpp_systems"]

MAX_SHAPES = 16
CHUNK = 16
_ALIGN = 128     # bytes: Dr.Jit maps numpy memory and compiles aligned and unaligned loads as different kernels


def _aligned(values: np.ndarray, dtype) -> np.ndarray:
    """A C-contiguous copy of ``values`` whose data starts on a 128-byte boundary."""
    values = np.asarray(values, dtype)
    raw = np.empty(values.nbytes + _ALIGN, np.uint8)
    offset = (-raw.ctypes.data) % _ALIGN
    out = raw[offset:offset + values.nbytes].view(dtype).reshape(values.shape)
    out[...] = values
    return out


def _kernel(gram, ridge, threshold, system, first, length, rhs, start, allowed, max_iterations, size, frames):
    """Dr.Jit arrays in; each lane solves the ``length`` frames from ``first`` in turn, each frame's pivoting
    starting from the previous frame's positive weights (the first from ``start``). Out: ``size`` Float64 arrays
    of every frame's weights."""
    import drjit as dr
    from drjit.llvm import Float64, UInt32

    base = system * (size * size)
    g = [[dr.gather(Float64, gram, base + (i * size + j)) for j in range(size)] for i in range(size)]
    lane_ridge = dr.gather(Float64, ridge, system)
    lane_threshold = dr.gather(Float64, threshold, system)
    bits = [UInt32(1 << i) for i in range(size)]
    weights_out = [dr.zeros(Float64, frames) for _ in range(size)]
    dr.make_opaque(*weights_out)

    def solve(passive, c):
        inside = [(passive & bits[i]) != 0 for i in range(size)]
        lower = [[None] * size for _ in range(size)]
        inverse = [None] * size
        for j in range(size):
            pivot = dr.select(inside[j], g[j][j] + lane_ridge, 1.0)
            for k in range(j):
                pivot = dr.fma(-lower[j][k], lower[j][k], pivot)
            inverse[j] = 1.0 / dr.sqrt(dr.maximum(pivot, lane_ridge))
            for i in range(j + 1, size):
                value = dr.select(inside[i] & inside[j], g[i][j], 0.0)
                for k in range(j):
                    value = dr.fma(-lower[i][k], lower[j][k], value)
                lower[i][j] = value * inverse[j]
        y = [None] * size
        for i in range(size):
            value = dr.select(inside[i], c[i], 0.0)
            for k in range(i):
                value = dr.fma(-lower[i][k], y[k], value)
            y[i] = value * inverse[i]
        x = [None] * size
        for i in reversed(range(size)):
            value = y[i]
            for k in range(i + 1, size):
                value = dr.fma(-lower[k][i], x[k], value)
            x[i] = value * inverse[i]
        return x

    def frame_solve(frame, passive):
        c = [dr.gather(Float64, rhs[i], frame) for i in range(size)]
        permitted = dr.gather(UInt32, allowed, frame)

        def unfinished(passive, alpha, best, rounds, done, *weights):
            return ~done & (rounds < max_iterations)

        def pivot(passive, alpha, best, rounds, done, *weights):
            weights = solve(passive, c)
            infeasible = UInt32(0)
            for i in range(size):
                gradient = -c[i]
                for j in range(size):
                    gradient = dr.fma(g[i][j], weights[j], gradient)
                wrong = dr.select((passive & bits[i]) != 0, weights[i], gradient) < -lane_threshold
                infeasible = infeasible | dr.select(wrong, bits[i], UInt32(0))
            infeasible = infeasible & permitted
            count = dr.popcnt(infeasible)
            done = count == 0
            better = count < best
            best = dr.select(better, count, best)
            alpha = dr.select(better, UInt32(3), alpha)
            patience = ~better & (alpha >= 1)
            alpha = dr.select(patience, alpha - 1, alpha)
            largest = UInt32(1) << (UInt32(31) - dr.lzcnt(infeasible))
            flip = dr.select(better | patience, infeasible, largest)
            passive = dr.select(done, passive, passive ^ flip)
            return (passive, alpha, best, rounds + 1, done, *weights)

        zero = passive & UInt32(0)
        state = (passive & permitted, zero + 3, zero + (size + 1), zero, zero != zero, *[Float64(zero)] * size)
        final = dr.while_loop(state, unfinished, pivot)
        weights = [dr.maximum(w, 0.0) for w in final[5:]]
        positive = UInt32(0)
        for i in range(size):
            dr.scatter(weights_out[i], weights[i], frame)
            positive = positive | dr.select(weights[i] > 0, bits[i], UInt32(0))
        return positive

    def more(step, passive):
        return step < length

    def next_frame(step, passive):
        return step + 1, frame_solve(first + step, passive)

    dr.while_loop((start & UInt32(0), start), more, next_frame)
    dr.eval(*weights_out)
    return weights_out


def bpp_systems(grams: list[np.ndarray], rhs: list[np.ndarray], starts: list[np.ndarray | None],
                alloweds: list[np.ndarray | None], thresholds: list[float], ridges: list[float],
                max_iterations: int, chunk: int = CHUNK) -> list[np.ndarray]:
    """Every system's (S, F) weights: ``min 1/2 w^T G w - c^T w, w >= 0`` for each column of ``rhs[k]``
    (S_k, F_k) with ``G = grams[k]``, holding the variables outside ``alloweds[k]`` (None: all allowed) at zero.
    The columns are solved ``chunk`` at a time in order, each from the one before's positive weights, the first
    of a chunk from its passive set in ``starts[k]`` (S_k, F_k; None: empty). Every S_k at most
    :data:`MAX_SHAPES`; a column that is not optimal after ``max_iterations`` rounds keeps its last weights."""
    import drjit as dr
    from drjit.llvm import Float64, UInt32

    size = max(max(g.shape[0] for g in grams), 1)
    if size > MAX_SHAPES:
        raise ValueError(f"bpp_systems: {size} shapes in one system, at most {MAX_SHAPES}")
    frames = [r.shape[1] for r in rhs]
    lanes = int(sum(frames))
    if lanes == 0:
        return [np.zeros_like(r) for r in rhs]
    stride = -(-lanes // 16) * 16                  # each row of the packed right-hand sides starts aligned
    padded = _aligned(np.broadcast_to(np.eye(size), (len(grams), size, size)), np.float64)
    column = _aligned(np.zeros((size, stride)), np.float64)
    start = _aligned(np.zeros(lanes), np.uint32)
    allowed = _aligned(np.zeros(lanes), np.uint32)
    at = 0
    for k, (gram, right, passive, permitted) in enumerate(zip(grams, rhs, starts, alloweds)):
        count, n = right.shape
        powers = (1 << np.arange(count)).astype(np.uint32)
        padded[k, :count, :count] = gram
        column[:count, at:at + n] = right
        if passive is not None:
            start[at:at + n] = powers @ passive.astype(np.uint32)
        allowed[at:at + n] = powers.sum(dtype=np.uint32) if permitted is None else powers @ permitted.astype(np.uint32)
        at += n
    # each system's frames in chunks of ``chunk``, one lane a chunk, solved in order
    lane_first, lane_length, lane_system, lane_start, at = [], [], [], [], 0
    for k, n in enumerate(frames):
        heads = np.arange(0, n, chunk)
        lane_first.append(at + heads)
        lane_length.append(np.minimum(chunk, n - heads))
        lane_system.append(np.full(len(heads), k))
        lane_start.append(start[at + heads])
        at += n
    first = _aligned(np.concatenate(lane_first), np.uint32)
    length = _aligned(np.concatenate(lane_length), np.uint32)
    system = _aligned(np.concatenate(lane_system), np.uint32)
    lane_start = _aligned(np.concatenate(lane_start), np.uint32)
    ridge, threshold = _aligned(ridges, np.float64), _aligned(thresholds, np.float64)
    weights = _kernel(Float64(padded.reshape(-1)), Float64(ridge), Float64(threshold), UInt32(system),
                              UInt32(first), UInt32(length), tuple(Float64(row[:lanes]) for row in column),
                              UInt32(lane_start), UInt32(allowed), dr.opaque(UInt32, max_iterations), size, lanes)
    solved = [np.asarray(w) for w in weights]
    out, at = [], 0
    for right in rhs:
        count, n = right.shape
        out.append(np.stack([row[at:at + n] for row in solved[:count]]))
        at += n
    return out
