"""The mocap solve's least squares at the talk's system size ("System setup": 150 joints x 6 channels = 900
rows, 70 shapes; "do this for each region separately (8 times)"), against a per-frame loop of
``scipy.optimize.nnls`` on the same region problems, in the same run.

    python benchmarks/bench_solve.py            # 4000 frames; the ICT take 1800 frames
    python benchmarks/bench_solve.py --quick    # 1000 frames; the ICT take 600 frames
    python benchmarks/bench_solve.py --json
    python benchmarks/bench_solve.py --wrong-marker [--quick]   # one marker's offsets wrong on every shape

Part 1, speed. The problem is synthetic: 150 joints in 8 regions; each of 70 shapes moves
the joints of one region, or of two neighbouring ones, by smooth random offsets; a take's weights are smooth
curves in [0, 1], sparse (each shape active about a third of the time), and the joints' offsets carry 0.1 mm
of noise. Each region's problem: its joints' 6-channel offsets (rows) against the shapes that move them.

Part 2, accuracy (skipped without ``../shared/data/ict-facekit``): the ICT-FaceKit head as the rig, its 43 real
shapes as the blendshapes (what an actor with a scan per shape and a perfect alignment has: the solver alone, not
the alignment), its 130 painted marker sites (20 more without a dot) and 8 regions; a take made as ``facerig
samples make`` makes them (smooth co-activated weight curves, antagonists included; rigid head motion; 0.2 mm noise
per axis; short gaps) solved by :func:`facerig_usd.solve.take.solve_take` as ``facerig solve`` does (head motion,
gap filling, the whole face and then each region drawn towards it; the shapes the dots barely see, the blinks and
eye-wides, left to the joints and out of the weight RMSE, which is also given with them; and all shapes again with
the eyelid margins and inner lips tracked as contour points, 0.3 mm noise, the blinks fitted to them). The weight
error is each shape's regional weights averaged by the energy of its offsets in each region, against the truth; the
marker residual is the solved rig's markers against the take, as a ratio to the noise's mean length (0.2 mm x
sqrt(8/pi) = 0.319 mm). Then the same take with 10% of its samples dropped in gaps of 3-10 frames and 1% of them
thrown 5 mm off.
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


def _with_backend(backend: str, threads: int | None, solve):
    """``solve()`` with ``FACERIG_SOLVE_BACKEND=backend`` and, for the compiled one, Dr.Jit's thread pool at
    ``threads`` (None: its default, one a core)."""
    import os

    before = os.environ.get("FACERIG_SOLVE_BACKEND")
    os.environ["FACERIG_SOLVE_BACKEND"] = backend
    pool = None
    if backend == "llvm" and threads is not None:
        import drjit as dr

        pool = dr.thread_count()
        dr.set_thread_count(threads)
    try:
        return solve()
    finally:
        if pool is not None:
            import drjit as dr

            dr.set_thread_count(pool)
        if before is None:
            os.environ.pop("FACERIG_SOLVE_BACKEND", None)
        else:
            os.environ["FACERIG_SOLVE_BACKEND"] = before


def run(frames: int) -> dict:
    """The solvers on the same region problems, each the best of three runs, interleaved (a busy moment hits all
    alike): ``nnls_systems`` (all 8 regions in one call) on the compiled backend with Dr.Jit's thread pool and
    with one thread, on the numpy backend, and scipy's loop on the first 500 frames."""
    from scipy.optimize import nnls

    from facerig_usd.jit import llvm_available
    from facerig_usd.solve.nnls import nnls_systems, objective

    blocks, truth = problem(frames)
    systems = [(matrix, targets) for matrix, targets, _ in blocks]
    variants = [("numpy", None)]
    if llvm_available():
        variants = [("llvm", None), ("llvm", 1)] + variants
    started = time.perf_counter()
    _with_backend(*variants[0], lambda: nnls_systems(systems))    # Dr.Jit traces (and compiles, once a machine)
    first_call = time.perf_counter() - started
    seconds = {variant: np.inf for variant in variants}
    solved = {}
    scipy_seconds = np.inf
    sample = min(frames, 500)
    for _ in range(3):
        for variant in variants:
            t = time.perf_counter()
            solved[variant] = _with_backend(*variant, lambda: nnls_systems(systems))
            seconds[variant] = min(seconds[variant], time.perf_counter() - t)
        t = time.perf_counter()
        reference = [np.stack([nnls(matrix, targets[:, f])[0] for f in range(sample)], axis=1)
                     for matrix, targets in systems]
        scipy_seconds = min(scipy_seconds, (time.perf_counter() - t) * frames / sample)

    def gap(weights: list[np.ndarray]) -> float:
        worst = 0.0
        for (matrix, targets), w, ref in zip(systems, weights, reference):
            a, b = objective(matrix, w[:, :sample], targets[:, :sample]), objective(matrix, ref, targets[:, :sample])
            worst = max(worst, float(np.max(np.abs(a - b) / np.maximum(b, 1e-300))))
        return worst

    ours = solved[variants[0]]
    weights = np.zeros_like(truth)
    counts = np.zeros(len(truth))
    for (_, _, columns), w in zip(blocks, ours):
        weights[columns] += w
        counts[columns] += 1
    weights /= counts[:, None]
    result = {"frames": frames, "shapes": int(truth.shape[0]), "regions": len(blocks),
              "rows_per_region": [int(m.shape[0]) for m, _, _ in blocks],
              "shapes_per_region": [int(m.shape[1]) for m, _, _ in blocks],
              "backend": variants[0][0], "first_call_seconds": first_call,
              "seconds": seconds[variants[0]], "frames_per_second": frames / seconds[variants[0]],
              "scipy_frames_per_second": frames / scipy_seconds,
              "speedup_vs_scipy": scipy_seconds / seconds[variants[0]],
              "max_rel_objective_gap": gap(ours),
              "numpy_frames_per_second": frames / seconds[("numpy", None)],
              "numpy_speedup_vs_scipy": scipy_seconds / seconds[("numpy", None)],
              "numpy_max_rel_objective_gap": gap(solved[("numpy", None)]),
              "max_abs_weight_difference_between_backends":
                  max(float(np.abs(a - b).max()) for a, b in zip(ours, solved[("numpy", None)])),
              "weight_rmse_synthetic": float(np.sqrt(((np.clip(weights, 0, 1) - truth) ** 2).mean()))}
    if ("llvm", 1) in seconds:
        import drjit as dr

        result.update(threads=dr.thread_count(), one_thread_frames_per_second=frames / seconds[("llvm", 1)],
                      one_thread_speedup_vs_scipy=scipy_seconds / seconds[("llvm", 1)])
    return result


def _effective_weights(rig, weights: np.ndarray) -> np.ndarray:
    """(F, S) each shape's regional weights (F, R, S) averaged by the energy of its offsets in each region."""
    energy = np.stack([(rig.offsets[:, rig.site_region == r] ** 2).sum((1, 2))
                       for r in range(len(rig.region_names))])                 # (R, S)
    return np.einsum("frs,rs->fs", weights, energy) / np.maximum(energy.sum(0), 1e-300)


def accuracy(frames: int, ict_dir: Path | None, trust_every_marker: bool = False) -> dict | None:
    from facerig_usd.errors import FaceRigError
    from facerig_usd.samples.heads import ict_head
    from facerig_usd.samples.make import CONTOUR_NOISE_MM
    from facerig_usd.samples.mocap import marker_trajectories, weight_curves
    from facerig_usd.solve.stage_tool import SolveSettings
    from facerig_usd.solve.take import SolveRig, marker_energy_share, solve_take, unseen_shapes

    try:
        head = ict_head(ict_dir)
    except FaceRigError as exc:          # no ICT-FaceKit here: the accuracy part is skipped, said in the output
        return {"skipped": str(exc)}
    names = sorted(head.shapes)
    mv = head.marker_vertices
    regions = [f"region{r}" for r in range(head.region_weights.shape[1])]
    joint_sites = np.array(list(head.joint_sites.values()), np.int64)
    tracked_rig = SolveRig(list(head.joint_sites), head.vertices[joint_sites], np.zeros(len(joint_sites), bool),
                           names, np.stack([head.shapes[n][joint_sites] for n in names]), regions,
                           head.region_weights[joint_sites])
    rig = SolveRig(head.marker_names, head.vertices[mv], head.rigid, names,
                   np.stack([head.shapes[n][mv] for n in names]), regions, head.region_weights[mv],
                   tracked=tracked_rig)
    rng = np.random.default_rng([7, 1000])
    truth = weight_curves(names, frames, rng)
    clean, motion = marker_trajectories(head, [head.shapes[n] for n in names], truth, rng, noise_mm=0.2,
                                        gap_count=4)
    # the eyelid margins and inner lips as a contour tracker gives them (`facerig samples make` does the same)
    tracks, _ = marker_trajectories(head, [head.shapes[n] for n in names], truth, np.random.default_rng([7, 2000]),
                                    noise_mm=CONTOUR_NOISE_MM, gap_count=2, vertices=joint_sites, motion=motion)
    noise = 0.2 * np.sqrt(8 / np.pi)
    harsh = clean.copy()
    bad = np.random.default_rng(8)
    count, dropped = clean.shape[0] * clean.shape[1], 0
    while dropped < 0.1 * count:
        m, start, length = bad.integers(clean.shape[1]), bad.integers(frames), bad.integers(3, 11)
        dropped += int(np.isfinite(harsh[start:start + length, m, 0]).sum())
        harsh[start:start + length, m] = np.nan
    thrown = (bad.random(clean.shape[:2]) < 0.01) & np.isfinite(harsh).all(-1)
    direction = bad.normal(size=clean.shape)
    direction /= np.linalg.norm(direction, axis=-1, keepdims=True)
    harsh[thrown] += 5.0 * direction[thrown]
    # as `facerig solve` does by default: the shapes the dots barely see (the blinks) are left to the joints
    share = marker_energy_share(rig.offsets, tracked_rig.offsets)
    excluded = unseen_shapes(rig.offsets, tracked_rig.offsets, SolveSettings().min_marker_share)
    solved = ~excluded
    rows = []
    variants = [(c, m, 0.1) for c in ("threeChannel", "sixChannel") for m in ("nnls", "boundedLeastSquares")]
    variants += [("threeChannel", "nnls", 0.0), ("sixChannel", "nnls", 0.0)]     # the talk's independent regions
    for channels, method, prior in variants:
        row = {"channels": channels, "method": method, "region_prior": prior}
        for label, take in (("clean", clean), ("gaps_outliers", harsh)):
            t = time.perf_counter()
            rounds = {"marker_rounds": 0} if trust_every_marker else {}    # 0: the solve before the take-wide weight
            solution = solve_take(rig, take, channels=channels, method=method, joint_driven=excluded,
                                  region_prior=prior, **rounds)
            seconds = time.perf_counter() - t
            error = _effective_weights(rig, solution.weights) - truth
            residual = solution.residual[np.isfinite(solution.residual)]
            tracked = solve_take(rig, take, channels=channels, method=method, joint_driven=excluded,
                                 region_prior=prior, tracked=tracks, **rounds)
            tracked_error = _effective_weights(rig, tracked.weights) - truth
            row[label] = {"weight_rmse": float(np.sqrt(np.mean(error[:, solved] ** 2))),
                          "weight_rmse_with_excluded": float(np.sqrt(np.mean(error ** 2))),
                          "weight_rmse_tracked": float(np.sqrt(np.mean(tracked_error ** 2))),
                          "weight_rmse_tracked_per_excluded": {
                              n: float(np.sqrt(np.mean(tracked_error[:, i] ** 2)))
                              for i, n in enumerate(names) if excluded[i]},
                          "marker_residual_mm": float(residual.mean()),
                          "marker_residual_over_noise": float(residual.mean() / noise),
                          "outliers_found": int(solution.outliers.sum()),
                          "outliers_thrown_found": int((solution.outliers & thrown).sum()),
                          "frames_per_second": frames / seconds}
        row["gaps_outliers_over_clean"] = row["gaps_outliers"]["weight_rmse"] / row["clean"]["weight_rmse"]
        rows.append(row)
    return {"frames": frames, "shapes": len(names), "markers": len(mv), "rigid_markers": int(head.rigid.sum()),
            "excluded_shapes": [n for n, e in zip(names, excluded) if e],
            "marker_energy_share_excluded_max": float(share[excluded].max(initial=0.0)),
            "marker_energy_share_others_min": float(share[~excluded].min(initial=1.0)),
            "noise_mm_per_axis": 0.2, "noise_mean_mm": noise, "outliers_thrown": int(thrown.sum()),
            "dropped_fraction": dropped / count, "rows": rows}


def wrong_marker(frames: int, ict_dir: Path | None, shift_mm: float = 10.0) -> dict:
    """The accuracy part's rig and clean take, but the rig believes one marker's offsets are ``shift_mm`` off on
    every shape (as a site past a scan's border whose offsets the alignment made up): the weights solved as
    ``facerig solve`` does (its take-wide marker weight), trusting every marker alike (``marker_rounds=0``, the
    solve before), and on the right offsets; and the markers the take-wide weight flags."""
    from dataclasses import replace

    from facerig_usd.errors import FaceRigError
    from facerig_usd.samples.heads import ict_head
    from facerig_usd.samples.mocap import marker_trajectories, weight_curves
    from facerig_usd.solve.stage_tool import SolveSettings
    from facerig_usd.solve.take import FLAGGED_BELOW, SolveRig, solve_take, unseen_shapes

    try:
        head = ict_head(ict_dir)
    except FaceRigError as exc:
        return {"skipped": str(exc)}
    names = sorted(head.shapes)
    mv = head.marker_vertices
    regions = [f"region{r}" for r in range(head.region_weights.shape[1])]
    joint_sites = np.array(list(head.joint_sites.values()), np.int64)
    tracked_offsets = np.stack([head.shapes[n][joint_sites] for n in names])
    rig = SolveRig(head.marker_names, head.vertices[mv], head.rigid, names,
                   np.stack([head.shapes[n][mv] for n in names]), regions, head.region_weights[mv])
    rng = np.random.default_rng([7, 1000])
    truth = weight_curves(names, frames, rng)
    take, _ = marker_trajectories(head, [head.shapes[n] for n in names], truth, rng, noise_mm=0.2, gap_count=4)
    excluded = unseen_shapes(rig.offsets, tracked_offsets, SolveSettings().min_marker_share)
    moving = np.linalg.norm(rig.offsets[~excluded], axis=-1).max(0)            # how far any solved shape moves it
    moving[rig.rigid] = 0.0
    bad = int(np.argsort(moving)[len(moving) // 2])                             # a marker of middling motion
    wrong = rig.offsets.copy()
    wrong[:, bad] += np.where(np.linalg.norm(rig.offsets[:, bad], axis=-1, keepdims=True) > 0,
                              [shift_mm, 0.0, 0.0], 0.0)                          # every shape that moves it
    believed = replace(rig, offsets=wrong)
    out = {"frames": frames, "marker": rig.site_names[bad], "shift_mm": shift_mm}
    for label, solve_rig, rounds in (("right_offsets", rig, 4), ("trusting", believed, 0),
                                     ("take_wide_weight", believed, 4)):
        solution = solve_take(solve_rig, take, joint_driven=excluded, marker_rounds=rounds)
        error = _effective_weights(rig, solution.weights) - truth
        out[f"weight_rmse_{label}"] = float(np.sqrt(np.mean(error[:, ~excluded] ** 2)))
        if label == "take_wide_weight":
            out["flagged_markers"] = [rig.site_names[i] for i in np.flatnonzero(solution.marker_weights < FLAGGED_BELOW)]
            out["weight_of_the_wrong_marker"] = float(solution.marker_weights[bad])
    return out


def end_to_end(ict_dir: Path, scans: int, faces: int, frames: int, texture_size: int = 2048) -> dict:
    """The issue's protocol: an ICT session as ``facerig samples make --source ict`` makes it (honest realism;
    its take played on the scanned expressions, 0.2 mm of noise per axis; scan textures of ``texture_size``, in
    which the aligner finds the dots: at the generator's default 512 a dot spans a few texels and its centre
    is found 0.26 mm off, a one-off diagnostic in benchmarks/HISTORY.md), ``ingest``, ``align`` and ``solve``
    (each channel mode and method), the solved take's weights against ``truth/takes/take01.npz``. The solve's
    regional weights (``<shape>__<region>``) are averaged per shape by the energy of its offsets in each region
    (over the rig's vertices); the marker residual is the solve's own (``residual_mean_mm``)."""
    import subprocess
    import tempfile

    from pxr import UsdSkel

    from facerig_usd.actor import REGIONAL_SEPARATOR, RIG_MESH, read_rig, region_vertex_weights
    from facerig_usd.stage import open_actor

    facerig = [sys.executable, "-m", "facerig_usd.cli"]
    rows = []
    with tempfile.TemporaryDirectory(prefix="bench_solve.") as folder:
        session, actor = Path(folder) / "session", Path(folder) / "actor"
        for command in (["samples", "make", "--source", "ict", "--ict-dir", str(ict_dir), "--scans", str(scans),
                         "--scan-faces", str(faces), "--texture-size", str(texture_size), "--frames", str(frames),
                         "--out", str(session), "-q"],
                        ["ingest", str(session), "-o", str(actor), "-q"], ["align", str(actor), "-q"]):
            subprocess.run(facerig + command, check=True, stdout=sys.stderr)
        truth = np.load(session / "truth" / "takes" / "take01.npz")
        true_names = [str(n) for n in truth["shape_names"]]
        variants = [(c, m, 0.1) for c in ("threeChannel", "sixChannel") for m in ("nnls", "boundedLeastSquares")]
        variants += [("threeChannel", "nnls", 0.0), ("sixChannel", "nnls", 0.0)]
        for channels, method, prior in variants:
            done = subprocess.run(facerig + ["solve", str(actor), "--channels", channels, "--method", method,
                                             "--region-prior", str(prior), "--force", "--json", "-q"],
                                  check=True, capture_output=True, text=True)
            take = json.loads(done.stdout)["takes"]["take01"]
            stage = open_actor(actor, load_payloads=False)
            stage.Reload()          # the solve layer just rewritten, not the one this process read before
            rig = read_rig(stage)
            regions, vertex_weights = region_vertex_weights(stage, len(rig.points))
            animation = UsdSkel.Animation(stage.GetPrimAtPath(take["animation"]))
            names = [str(n) for n in animation.GetBlendShapesAttr().Get()]
            attr = animation.GetBlendShapeWeightsAttr()
            solved = np.array([np.asarray(attr.Get(t)) for t in attr.GetTimeSamples()])
            effective = np.zeros((len(solved), len(true_names)))
            for s, shape in enumerate(true_names):
                blend = UsdSkel.BlendShape(stage.GetPrimAtPath(f"{RIG_MESH}/{shape}"))
                offsets = np.asarray(blend.GetOffsetsAttr().Get(), np.float64)
                indices = np.asarray(blend.GetPointIndicesAttr().Get(), np.int64)
                energy = (vertex_weights[indices] * (offsets ** 2).sum(1)[:, None]).sum(0)      # (R,)
                columns = [names.index(f"{shape}{REGIONAL_SEPARATOR}{r}") for r in regions]
                effective[:, s] = solved[:, columns] @ energy / max(energy.sum(), 1e-300)
            error = effective - truth["weights"][:len(effective)]
            solved_shapes = np.array([n not in take["excluded_shapes"] for n in true_names])
            rows.append({"channels": channels, "method": method, "region_prior": prior,
                         "excluded_shapes": take["excluded_shapes"],
                         "weight_rmse": float(np.sqrt(np.mean(error[:, solved_shapes] ** 2))),
                         "weight_rmse_with_excluded": float(np.sqrt(np.mean(error ** 2))),
                         "weight_rmse_per_shape": dict(zip(true_names, map(float, np.sqrt((error ** 2).mean(0))))),
                         "marker_residual_mm": take["residual_mean_mm"],
                         "marker_residual_over_noise": take["residual_mean_mm"] / (0.2 * np.sqrt(8 / np.pi))})
        rows.append(_true_shapes_row(session, actor, truth, true_names))
    return {"scans": scans, "scan_faces": faces, "texture_size": texture_size, "frames": frames, "shapes": true_names,
            "rows": rows}


def _true_shapes_row(session: Path, actor: Path, truth, true_names: list[str]) -> dict:
    """The same take solved with the defaults on the true shapes at the rig's sites (each scan's
    ``truth/scans/<scan>.npz`` ``rig_points`` less the neutral's) instead of the aligned ones: what is left is
    the solver's, the rest of the aligned rows' error is the alignment's. Regional weights averaged by the
    energy of the true offsets at the marker sites of each region."""
    from facerig_usd.actor import read_rig
    from facerig_usd.solve.stage_tool import SolveSettings, _read_rig, read_takes
    from facerig_usd.solve.take import SolveRig, solve_take, unseen_shapes
    from facerig_usd.stage import open_actor

    stage = open_actor(actor, load_payloads=False)
    stage.Reload()
    aligned, sites = _read_rig(stage), read_rig(stage)
    manifest = json.loads((session / "session.json").read_text())
    neutral = next(s["name"] for s in manifest["scans"] if s.get("neutral"))
    points = {n: np.load(session / "truth" / "scans" / f"{n}.npz")["rig_points"] for n in [neutral] + true_names}
    offsets = np.stack([points[n] - points[neutral] for n in true_names])                        # (S, V, 3)
    joint_vertices = np.asarray(sites.joint_vertices, np.int64)
    tracked = SolveRig(list(sites.joint_names), points[neutral][joint_vertices], np.zeros(len(joint_vertices), bool),
                       true_names, offsets[:, joint_vertices], aligned.regions,
                       aligned.vertex_weights[joint_vertices]) if len(joint_vertices) else None
    rig = SolveRig(sites.site_names, points[neutral][sites.sites], sites.rigid, true_names, offsets[:, sites.sites],
                   aligned.regions, aligned.vertex_weights[sites.sites], tracked=tracked)
    take = next(t for t in read_takes(stage, sites.site_names, list(sites.joint_names))[0] if t.name == "take01")
    unseen = unseen_shapes(rig.offsets, offsets[:, joint_vertices], SolveSettings().min_marker_share)
    solution = solve_take(rig, take.positions, joint_driven=unseen, tracked=take.tracked)
    error = _effective_weights(rig, solution.weights) - truth["weights"][:len(solution.weights)]
    residual = solution.residual[np.isfinite(solution.residual)]
    return {"channels": "threeChannel", "method": "nnls", "region_prior": 0.1, "shapes": "true",
            "excluded_shapes": [n for n, u in zip(true_names, unseen) if u],
            "weight_rmse": float(np.sqrt(np.mean(error[:, ~unseen] ** 2))),
            "weight_rmse_with_excluded": float(np.sqrt(np.mean(error ** 2))),
            "weight_rmse_per_shape": dict(zip(true_names, map(float, np.sqrt((error ** 2).mean(0))))),
            "marker_residual_mm": float(residual.mean()),
            "marker_residual_over_noise": float(residual.mean() / (0.2 * np.sqrt(8 / np.pi)))}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", type=int, default=4000)
    parser.add_argument("--quick", action="store_true", help="1000 frames")
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--no-accuracy", action="store_true", help="only the speed part")
    parser.add_argument("--end-to-end", action="store_true",
                        help="only the solve of an aligned ICT actor against its take's truth (the issue's protocol)")
    parser.add_argument("--scans", type=int, default=12, help="with --end-to-end: scans in the session")
    parser.add_argument("--scan-faces", type=int, default=None,
                        help="with --end-to-end: triangles a scan (default 60,000; 30,000 with --quick)")
    parser.add_argument("--texture-size", type=int, default=2048,
                        help="with --end-to-end: the scans' texture size (default 2048, as bench_align's sessions: "
                             "the dots are found in it)")
    parser.add_argument("--ict-dir", type=Path, default=Path(__file__).resolve().parents[2] / "shared" / "data" /
                        "ict-facekit", help="the ICT-FaceKit folder (default ../shared/data/ict-facekit)")
    parser.add_argument("--trust-every-marker", action="store_true",
                        help="the accuracy part with the take-wide marker weight off (the solve before it), to "
                             "compare")
    parser.add_argument("--wrong-marker", action="store_true",
                        help="only the ICT take solved with one marker's offsets 10 mm wrong on every shape: the "
                             "take-wide marker weight against trusting every marker")
    args = parser.parse_args()
    if args.wrong_marker:
        result = wrong_marker(600 if args.quick else 1800, args.ict_dir)
        if args.json or "skipped" in result:
            print(json.dumps(result, indent=2))
            return
        print(f"{result['frames']} frames; marker {result['marker']}'s offsets {result['shift_mm']:g} mm wrong on "
              f"every shape: weight RMSE {result['weight_rmse_take_wide_weight']:.4f} with the take-wide weight "
              f"(the marker weighed {result['weight_of_the_wrong_marker']:.2f}; flagged "
              f"{', '.join(result['flagged_markers']) or 'none'}), {result['weight_rmse_trusting']:.4f} trusting "
              f"every marker, {result['weight_rmse_right_offsets']:.4f} on the right offsets")
        return
    if args.end_to_end:
        if not (args.ict_dir / "generic_neutral_mesh.obj.gz").exists():
            print(json.dumps({"skipped": f"{args.ict_dir} absent"}))
            return
        faces = args.scan_faces or (30_000 if args.quick else 60_000)
        result = end_to_end(args.ict_dir, args.scans, faces, 300 if args.quick else 600, args.texture_size)
        if args.json:
            print(json.dumps(result, indent=2))
            return
        print(f"end to end: an aligned ICT actor of {result['scans']} scans at {result['scan_faces']:,} triangles, "
              f"its {result['frames']}-frame take on {len(result['shapes'])} expressions")
        for row in result["rows"]:
            print(f"  {row.get('shapes', 'aligned'):<8} {row['channels']:<13} {row['method']:<20} prior "
                  f"{row['region_prior']:<4g} weight RMSE "
                  f"{row['weight_rmse']:.4f} ({row['weight_rmse_with_excluded']:.4f} with the excluded "
                  f"{', '.join(row['excluded_shapes']) or 'none'}), marker residual "
                  f"{row['marker_residual_mm']:.3f} mm ({row['marker_residual_over_noise']:.2f}x the noise)")
            print("    " + ", ".join(f"{k} {v:.3f}" for k, v in row["weight_rmse_per_shape"].items()))
        return
    result = run(1000 if args.quick else args.frames)
    result["accuracy"] = {"skipped": "--no-accuracy"} if args.no_accuracy else \
        accuracy(600 if args.quick else 1800, args.ict_dir, args.trust_every_marker)
    default = next((r for r in result["accuracy"].get("rows", []) if r["channels"] == "threeChannel"
                    and r["method"] == "nnls" and r["region_prior"] == 0.1), None)
    if default:      # the issue's keys, for the default solve (`facerig solve`'s defaults)
        result.update(weight_rmse=default["clean"]["weight_rmse"],
                      marker_residual_mm=default["clean"]["marker_residual_mm"],
                      weight_rmse_gaps_outliers=default["gaps_outliers"]["weight_rmse"])
    if args.json:
        print(json.dumps(result, indent=2))
        return
    print(f"{result['frames']} frames, {result['shapes']} shapes in {result['regions']} regions "
          f"(rows {result['rows_per_region']}, shapes {result['shapes_per_region']})")
    print(f"  nnls_systems ({result['backend']}"
          + (f", {result['threads']} threads" if "threads" in result else "")
          + f") {result['frames_per_second']:,.0f} frames/s; scipy's loop "
          f"{result['scipy_frames_per_second']:,.0f} frames/s; {result['speedup_vs_scipy']:.1f}x; objective gap "
          f"{result['max_rel_objective_gap']:.1e}; weight RMSE {result['weight_rmse_synthetic']:.4f}; first call "
          f"{result['first_call_seconds']:.2f} s")
    if "one_thread_frames_per_second" in result:
        print(f"  the same on one thread {result['one_thread_frames_per_second']:,.0f} frames/s "
              f"({result['one_thread_speedup_vs_scipy']:.1f}x)")
    print(f"  numpy backend {result['numpy_frames_per_second']:,.0f} frames/s ({result['numpy_speedup_vs_scipy']:.1f}x; "
          f"objective gap {result['numpy_max_rel_objective_gap']:.1e}); largest weight difference between the "
          f"backends {result['max_abs_weight_difference_between_backends']:.1e}")
    acc = result["accuracy"]
    if "skipped" in acc:
        print(f"accuracy: skipped ({acc['skipped']})")
        return
    print(f"accuracy: ICT-FaceKit rig, {acc['shapes']} shapes, {acc['markers']} markers ({acc['rigid_markers']} "
          f"rigid), {acc['frames']} frames, noise {acc['noise_mm_per_axis']} mm per axis (mean "
          f"{acc['noise_mean_mm']:.3f} mm); gaps {acc['dropped_fraction']:.1%} of the samples, "
          f"{acc['outliers_thrown']} outliers of 5 mm; left to the joints: {', '.join(acc['excluded_shapes'])} (their "
          f"energy on the dots at most {acc['marker_energy_share_excluded_max']:.2%}, the others' at least "
          f"{acc['marker_energy_share_others_min']:.1%})")
    print(f"  {'channels':<13} {'method':<20} {'prior':>5} {'weight RMSE':>11} {'all, tracked':>12} "
          f"{'residual mm':>11} {'/noise':>6} "
          f"{'RMSE gaps+outl.':>15} {'ratio':>5} {'outliers found':>14} {'frames/s':>8}")
    for row in acc["rows"]:
        c, h = row["clean"], row["gaps_outliers"]
        print(f"  {row['channels']:<13} {row['method']:<20} {row['region_prior']:>5g} {c['weight_rmse']:>11.4f} "
              f"{c['weight_rmse_tracked']:>12.4f} "
              f"{c['marker_residual_mm']:>11.3f} {c['marker_residual_over_noise']:>6.2f} {h['weight_rmse']:>15.4f} "
              f"{row['gaps_outliers_over_clean']:>5.2f} {h['outliers_thrown_found']:>6}/{acc['outliers_thrown']:<7} "
              f"{c['frames_per_second']:>8,.0f}")


if __name__ == "__main__":
    main()
