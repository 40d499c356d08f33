"""The mocap solve's least squares at the talk's system size ("System setup": 150 joints x 6 channels = 900
rows, 70 shapes; "do this for each region separately (8 times)"), against a per-frame loop of
``scipy.optimize.nnls`` on the same region problems, in the same run.

    python benchmarks/bench_solve.py            # 4000 frames
    python benchmarks/bench_solve.py --quick    # 1000 frames
    python benchmarks/bench_solve.py --json

The problem is synthetic (the solve stage is not built yet): 150 joints in 8 regions; each of 70 shapes moves
the joints of one region, or of two neighbouring ones, by smooth random offsets; a take's weights are smooth
curves in [0, 1], sparse (each shape active about a third of the time), and the joints' offsets carry 0.1 mm
of noise. Each region's problem: its joints' 6-channel offsets (rows) against the shapes that move them.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def problem(frames: int, seed: int = 0):
    from facerig_usd.solve.nnls import six_channel

    rng = np.random.default_rng(seed)
    joints, shapes, regions = 150, 70, 8
    region_of = np.repeat(np.arange(regions), int(np.ceil(joints / regions)))[:joints]
    offsets = np.zeros((shapes, joints, 3))
    moved = []
    for s in range(shapes):
        which = {s % regions} | ({(s % regions + 1) % regions} if rng.random() < 0.4 else set())
        moved.append(which)
        for r in which:
            mask = region_of == r
            offsets[s, mask] = rng.normal(0, 3.0, (mask.sum(), 3)) * rng.random((mask.sum(), 1))
    t = np.arange(frames) / 30.0
    phase = rng.random((shapes, 1)) * 10
    speed = 0.3 + rng.random((shapes, 1))
    weights = np.clip(1.6 * np.sin(speed * t[None] + phase) - 0.6, 0, 1)        # sparse smooth curves
    motion = np.einsum("sjc,sf->fjc", offsets, weights) + rng.normal(0, 0.1, (frames, joints, 3))
    channels = six_channel(offsets)                                             # (S, 900)
    targets = six_channel(motion)                                               # (F, 900)
    blocks = []
    for r in range(regions):
        rows = np.flatnonzero(np.repeat(region_of == r, 6))
        columns = [s for s in range(shapes) if r in moved[s]]
        blocks.append((channels[np.ix_(columns, rows)].T, targets[:, rows].T, columns))
    return blocks, weights


def run(frames: int) -> dict:
    from scipy.optimize import nnls

    from facerig_usd.solve.nnls import nnls_frames, objective

    blocks, truth = problem(frames)
    t = time.perf_counter()
    ours = [nnls_frames(matrix, targets) for matrix, targets, _ in blocks]
    ours_seconds = time.perf_counter() - t
    sample = min(frames, 500)
    t = time.perf_counter()
    reference = [np.stack([nnls(matrix, targets[:, f])[0] for f in range(sample)], axis=1)
                 for matrix, targets, _ in blocks]
    scipy_seconds = (time.perf_counter() - t) * frames / sample
    gap = 0.0
    for (matrix, targets, _), w, ref in zip(blocks, ours, reference):
        a, b = objective(matrix, w[:, :sample], targets[:, :sample]), objective(matrix, ref, targets[:, :sample])
        gap = max(gap, float(np.max(np.abs(a - b) / np.maximum(b, 1e-300))))
    solved = np.zeros_like(truth)
    counts = np.zeros(len(truth))
    for (_, _, columns), w in zip(blocks, ours):
        solved[columns] += w
        counts[columns] += 1
    solved /= counts[:, None]
    return {"frames": frames, "shapes": int(truth.shape[0]), "regions": len(blocks),
            "rows_per_region": [int(m.shape[0]) for m, _, _ in blocks],
            "shapes_per_region": [int(m.shape[1]) for m, _, _ in blocks],
            "seconds": ours_seconds, "frames_per_second": frames / ours_seconds,
            "scipy_frames_per_second": frames / scipy_seconds, "speedup_vs_scipy": scipy_seconds / ours_seconds,
            "max_rel_objective_gap": gap,
            "weight_rmse_synthetic": float(np.sqrt(((np.clip(solved, 0, 1) - truth) ** 2).mean()))}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", type=int, default=4000)
    parser.add_argument("--quick", action="store_true", help="1000 frames")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    result = run(1000 if args.quick else args.frames)
    if args.json:
        print(json.dumps(result, indent=2))
        return
    print(f"{result['frames']} frames, {result['shapes']} shapes in {result['regions']} regions "
          f"(rows {result['rows_per_region']}, shapes {result['shapes_per_region']})")
    print(f"  nnls_frames {result['frames_per_second']:,.0f} frames/s; scipy's loop "
          f"{result['scipy_frames_per_second']:,.0f} frames/s; {result['speedup_vs_scipy']:.1f}x; objective gap "
          f"{result['max_rel_objective_gap']:.1e}; weight RMSE {result['weight_rmse_synthetic']:.4f}")


if __name__ == "__main__":
    main()
