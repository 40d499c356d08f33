"""Alignment accuracy against the truth, time and memory, with trimesh's non-rigid ICP as the baselines.

    python benchmarks/bench_align.py                  # ICT session, 200k and 2M triangle scans, 2k textures
    python benchmarks/bench_align.py --faces 200000   # one density
    python benchmarks/bench_align.py --quick          # a small run (under 2 minutes)
    python benchmarks/bench_align.py --json           # one JSON object

Error: per scan, the distance in mm from each aligned base-mesh vertex to its true position, over the face
(ICT's narrow face area, vertices 0-6705, without the eyes and the mouth interior: 10 mm around the eyelid
joint sites and 6 mm around the inner-lip joint sites, landmarks 36-47 and 60-67; only vertices the scan
covers). Also per scan: the labels a marker spacing off (a locator over 1 mm from its site's true marker),
the pose error (median distance between the scan's points placed by our rigid transform and by the true one),
the share of the face's vertices that the texture flow moved, the error of those it did not move, and the
vertices the camera's flow corrected ("cam", ``camera_corrected``). The
baselines, trimesh.registration.nricp_sumner and nricp_amberg, get the same scan after the same rigid
pre-alignment and our labelled locators as landmarks.

    python benchmarks/bench_align.py --session DIR    # an existing session (its truth/), not a new one
    python benchmarks/bench_align.py --no-texture     # geometry and dots only
    python benchmarks/bench_align.py --no-camera-flow # the texture passes without the camera's flow
    python benchmarks/bench_align.py --faces 200000 --seeds 100 101 102   # held-out seeds (see TUNING_SEEDS)

Besides the score over the face: the error over the whole face where the scan has surface (eyelids and lips
included, ``face_mean_mm``/``face_p95_mm``), and where it has none (``uncovered_mean_mm``: what the delivered
shape carries there), and the count of scored vertices. With several seeds the top-level figures of ``--json``
are the worst of every run, and ``heldout_seeds`` names the seeds never used for tuning.

    python benchmarks/bench_align.py --session DIR --jobs 2   # the scans after the neutral two at a time

Time: ``seconds`` per scan is from its start to its end (with ``--jobs`` over 1, while others run beside it);
``wall_seconds_per_scan`` the whole alignment's wall time over the scans, what a session takes a scan.
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
ICT = Path(os.environ.get("FACERIG_ICT_DIR") or REPO.parent / "shared" / "data" / "ict-facekit")


TUNING_SEEDS = (0, 1, 2, 3, 4)
"""The session seeds the alignment was tuned on; figures on other seeds are held out."""


def _face_masks(session: Path, rig_points: np.ndarray, source: str) -> tuple[np.ndarray, np.ndarray]:
    """The scored face (without the eyelids and the inner lips) and the whole face (with them)."""
    from scipy.spatial import cKDTree

    if source == "ict":
        joints = json.loads((session / "rig" / "joints.json").read_text())
        eyes = [v for n, v in joints.items() if n in {f"lm{i}" for i in range(36, 48)}]
        inner_lips = [v for n, v in joints.items() if n in {f"lm{i}" for i in range(60, 68)}]
        whole = np.arange(len(rig_points)) < 6706
        mask = whole.copy()
        for sites, radius in ((eyes, 10.0), (inner_lips, 6.0)):
            if sites:
                mask &= cKDTree(rig_points[sites]).query(rig_points)[0] > radius
        return mask, whole
    markers = np.array(list(json.loads((session / "rig" / "markers.json").read_text()).values()))
    mask = cKDTree(rig_points[markers]).query(rig_points)[0] < 20.0
    return mask, mask


def _covered(truth_points: np.ndarray, scan_rig: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Vertices whose true position is within 1 mm of the scan's surface (the true point-to-triangle distance:
    the tangent plane of the nearest scan vertex reaches over a hole, and counted the nostrils' insides)."""
    from facerig_usd.align.deform import ScanSurface

    return ScanSurface(scan_rig, triangles).exact().closest(truth_points)[2] < 1.0


def _errors(points: np.ndarray, truth_points: np.ndarray, mask: np.ndarray) -> tuple[float, float]:
    error = np.linalg.norm(points - truth_points, axis=1)[mask]
    return float(error.mean()), float(np.percentile(error, 95))


def _baselines(rig, scan_rig, triangles, landmarks, targets) -> dict[str, tuple[np.ndarray | None, float, str]]:
    import trimesh
    from trimesh import registration

    source = trimesh.Trimesh(rig.points, rig.triangles, process=False)
    target = trimesh.Trimesh(scan_rig, triangles, process=False)
    out = {}
    for name, fn in (("nricp_sumner", registration.nricp_sumner), ("nricp_amberg", registration.nricp_amberg)):
        start = time.perf_counter()
        try:
            result = fn(source, target, source_landmarks=landmarks, target_positions=targets)
            out[name] = (np.asarray(result), time.perf_counter() - start, "")
        except Exception as exc:  # noqa: BLE001  (a baseline failing is a result to report)
            out[name] = (None, time.perf_counter() - start, f"{type(exc).__name__}: {exc}")
    return out


def run(faces: int, scans: int, texture: int, source: str, baselines: bool, workdir: Path,
        session: Path | None = None, use_texture: bool = True, seed: int = 0, realism: str | None = None,
        eye_contact: float | None = None, camera_flow: bool = True, cameras_around: int | None = None,
        jobs: int = 1) -> dict:
    from scipy.spatial import cKDTree

    from facerig_usd.align.rigid import apply
    from facerig_usd.actor import read_rig
    from facerig_usd.align.stage_tool import align_actor
    from facerig_usd.capture.ingest import ingest
    from facerig_usd.geometry.mesh import read_mesh, weld_and_clean
    from facerig_usd.progress import Progress
    from facerig_usd.stage import open_actor

    actor = workdir / f"actor_{faces}_{seed}"
    if session is None:
        session = workdir / f"session_{faces}_{seed}"
        subprocess.run([sys.executable, "-m", "facerig_usd.cli", "samples", "make", "--source", source, "--scans",
                        str(scans), "--scan-faces", str(faces), "--texture-size", str(texture), "--frames", "5",
                        "--seed", str(seed), "--out", str(session), "-q", "--ict-dir", str(ICT)]
                       + (["--realism", realism] if realism else []), check=True, capture_output=True)
    generator = json.loads((session / "session.json").read_text()).get("generator", {})
    ingest(session, actor)
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    children_before = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss   # the session generator's, if run
    start = time.perf_counter()
    progress = Progress(enabled=False)
    results, problems = align_actor(actor, texture=use_texture, eye_contact=eye_contact, camera_flow=camera_flow,
                                    cameras_around=cameras_around, jobs=jobs, progress=progress)
    times = progress.durations
    total = time.perf_counter() - start
    peak = max(before, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss) / 1e6
    # the largest child's peak: the workers' where it passed the generator's, else not known (None)
    children = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    worker_peak = children / 1e6 if jobs > 1 and children > children_before else None
    rig = read_rig(open_actor(actor, load_payloads=False))
    mask_face, whole_face = _face_masks(session, rig.points, source)
    rows = []
    for name, result in results.items():
        truth = np.load(session / "truth" / "scans" / f"{name}.npz", allow_pickle=False)
        # welded at the UV seams as ingest does: the closest point is searched in the nearest vertex's fan, and
        # a seam cuts the fan in two (bench_projection.py --no-weld: p99 0.29 mm too far)
        points, tris, _ = weld_and_clean(*read_mesh(session / "scans" / f"{name}.obj")[:2])
        true_rig = apply(np.linalg.inv(truth["rig_to_scan"]), points)
        covered = _covered(truth["rig_points"], true_rig, tris)
        mask = mask_face & covered
        mean, p95 = _errors(result.points, truth["rig_points"], mask)
        face_mean, face_p95 = _errors(result.points, truth["rig_points"], whole_face & covered)
        uncovered = whole_face & ~covered
        uncovered_mean = _errors(result.points, truth["rig_points"], uncovered)[0] if uncovered.any() else None
        pose = np.linalg.norm(apply(result.scan_to_rig, points) - true_rig, axis=1)
        good = result.labels >= 0
        # wrong: a site given a dot other than the one nearest its true marker, or one over 3 mm (two dot radii)
        # from it. A right dot can sit a millimetre or two off (a mouth corner's, half hidden in the crease)
        dot_distance, true_dot = cKDTree(result.locators_rig).query(truth["markers_rig"][good])
        wrong = (result.labels[good] != true_dot) | (dot_distance > 3.0)
        dot_error = dot_distance[~wrong]
        row = {"scan": name, "triangles": int(len(tris)), "mean_mm": mean, "p95_mm": p95,
               "seconds": times.get(name, float("nan")),
               "locators": int(good.sum()), "sites": int(len(result.labels)), "wrong_labels": int(wrong.sum()),
               "dot_error_mm": float(dot_error.mean()) if len(dot_error) else None,
               "dot_error_p90_mm": float(np.percentile(dot_error, 90)) if len(dot_error) else None,
               "scored_vertices": int(mask.sum()), "face_mean_mm": face_mean, "face_p95_mm": face_p95,
               "face_vertices": int((whole_face & covered).sum()), "uncovered_mean_mm": uncovered_mean,
               "uncovered_vertices": int(uncovered.sum()), "pose_error_mm": float(np.median(pose)),
               "flow_coverage": result.texture.valid_fraction if result.texture else None,
               "camera_corrected": result.camera.corrected if result.camera else None}
        if result.texture is not None:
            no_flow = mask & ~result.texture.valid
            row["no_flow_vertices"] = int(no_flow.sum())
            row["no_flow_mean_mm"] = float(np.linalg.norm(result.points - truth["rig_points"], axis=1)[no_flow].mean())
        if baselines:
            ours_rig = apply(result.scan_to_rig, points)
            for base, (pts, seconds, error) in _baselines(rig, ours_rig, tris, rig.sites[good],
                                                          result.locators_rig[result.labels[good]]).items():
                if pts is None:
                    row[base] = {"failed": error, "seconds": seconds}
                else:
                    b_mean, b_p95 = _errors(pts, truth["rig_points"], mask)
                    row[base] = {"mean_mm": b_mean, "p95_mm": b_p95, "seconds": seconds}
        rows.append(row)
    return {"faces": faces, "texture_size": texture, "source": source, "rows": rows, "problems": problems,
            "total_seconds": total, "jobs": jobs, "peak_gb": peak, "worker_peak_gb": worker_peak,
            "seed": generator.get("seed"),
            "realism": generator.get("realism")}


def summarise(run_result: dict) -> dict:
    rows = run_result["rows"]
    uncovered = [r["uncovered_mean_mm"] for r in rows if r["uncovered_mean_mm"] is not None]
    out = {"faces": run_result["faces"], "mean_mm": max(r["mean_mm"] for r in rows),
           "p95_mm": max(r["p95_mm"] for r in rows),
           "face_mean_mm": max(r["face_mean_mm"] for r in rows), "face_p95_mm": max(r["face_p95_mm"] for r in rows),
           "uncovered_mean_mm": max(uncovered) if uncovered else None,
           "scored_vertices": min(r["scored_vertices"] for r in rows),
           "seconds_per_scan": float(np.mean([r["seconds"] for r in rows])),
           "wall_seconds_per_scan": run_result["total_seconds"] / len(rows), "jobs": run_result["jobs"],
           "peak_gb": run_result["peak_gb"]}
    best = None
    for base in ("nricp_sumner", "nricp_amberg"):
        ok = [r[base] for r in rows if base in r and "mean_mm" in r[base]]
        if len(ok) != len(rows):
            continue
        candidate = {"baseline": base, "baseline_mean_mm": max(b["mean_mm"] for b in ok),
                     "baseline_p95_mm": max(b["p95_mm"] for b in ok),
                     "baseline_seconds_per_scan": float(np.mean([b["seconds"] for b in ok]))}
        if best is None or candidate["baseline_mean_mm"] < best["baseline_mean_mm"]:
            best = candidate
    out.update(best or {"baseline": None})
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--faces", type=int, nargs="+", default=None, help="scan densities (default 200k and 2M)")
    parser.add_argument("--scans", type=int, default=6, help="scans per session, the neutral included")
    parser.add_argument("--texture-size", type=int, default=2048)
    parser.add_argument("--no-baselines", action="store_true", help="skip trimesh's nricp baselines")
    parser.add_argument("--quick", action="store_true",
                        help="2 scans (the neutral and a smile) at 50k triangles, 1k textures: under 2 minutes")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--session", type=Path, default=None,
                        help="an existing session folder to align (its truth/ is the ground truth) instead of "
                             "making one")
    parser.add_argument("--no-texture", action="store_true", help="align without the texture-flow refinement")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0],
                        help=f"one session per seed (default 0); seeds {', '.join(map(str, TUNING_SEEDS))} were "
                             "used for tuning, the others are held out")
    parser.add_argument("--realism", choices=("honest", "ideal"), default=None,
                        help="the sessions' realism (default: the generator's, honest for ict)")
    parser.add_argument("--eye-contact", type=float, default=None, metavar="MM",
                        help="align with `facerig align --eye-contact MM` (default: off, as facerig align)")
    parser.add_argument("--no-camera-flow", action="store_true",
                        help="align with `facerig align --no-camera-flow`: the texture passes only")
    parser.add_argument("--cameras-around", type=int, default=None, metavar="N",
                        help="align with `facerig align --cameras-around N` (default: as facerig align)")
    parser.add_argument("--jobs", type=int, default=1, metavar="N",
                        help="align with `facerig align --jobs N`: N scans after the neutral at once (default 1: "
                             "each scan's seconds are then its own, not shared with another)")
    args = parser.parse_args()
    source = "ict" if ICT.exists() else "procedural"
    faces = args.faces or ([50_000] if args.quick else [200_000, 2_000_000])
    if args.session is not None:
        generator = json.loads((args.session / "session.json").read_text()).get("generator", {})
        faces, source = [int(generator.get("scan_faces", 0))], generator.get("source", source)
    scans, texture = (2, 1024) if args.quick else (args.scans, args.texture_size)
    report = {"source": source, "runs": []}
    seeds = [None] if args.session is not None else args.seeds
    with tempfile.TemporaryDirectory() as tmp:
        for count, seed in ((c, s) for c in faces for s in seeds):
            result = run(count, scans, texture, source, not args.no_baselines and count <= 500_000, Path(tmp),
                         args.session, not args.no_texture, seed or 0, args.realism, args.eye_contact,
                         not args.no_camera_flow, args.cameras_around, args.jobs)
            result["summary"] = summarise(result)
            report["runs"].append(result)
            if not args.json:
                held = "held out" if result["seed"] not in TUNING_SEEDS else "a tuning seed"
                worker_peak = result["worker_peak_gb"]
                workers = (f", {args.jobs} at a time, worker peak "
                           f"{'unknown' if worker_peak is None else format(worker_peak, '.2f') + ' GB'}"
                           if args.jobs > 1 else "")
                print(f"{source} scans of {count:,} faces, {texture}px textures, seed {result['seed']} ({held}) "
                      f"(peak {result['peak_gb']:.2f} GB, {result['total_seconds']:.0f} s, "
                      f"{result['summary']['wall_seconds_per_scan']:.1f} s a scan{workers})")
                print(f"  {'scan':10} {'tris':>9} {'loc':>7} {'wrong':>5} {'dot mm':>6} {'mean mm':>8} {'p95 mm':>7} "
                      f"{'face mm':>11} {'uncov mm':>8} {'s':>6} "
                      f"{'pose mm':>7} {'flow':>5} {'no-flow mm':>10} {'cam':>5}   {'sumner mean/p95/s':>20}   "
                      f"{'amberg mean/p95/s':>20}")
                for r in result["rows"]:
                    cells = []
                    for base in ("nricp_sumner", "nricp_amberg"):
                        b = r.get(base)
                        cells.append("-" if b is None else ("failed" if "failed" in b else
                                     f"{b['mean_mm']:.3f}/{b['p95_mm']:.3f}/{b['seconds']:.1f}"))
                    print(f"  {r['scan']:10} {r['triangles']:>9,} {r['locators']:>3}/{r['sites']:<3} "
                          f"{r['wrong_labels']:>5} "
                          f"{'-' if r['dot_error_mm'] is None else format(r['dot_error_mm'], '6.3f'):>6} "
                          f"{r['mean_mm']:8.3f} {r['p95_mm']:7.3f} "
                          f"{r['face_mean_mm']:5.3f}/{r['face_p95_mm']:5.3f} "
                          f"{'-' if r['uncovered_mean_mm'] is None else format(r['uncovered_mean_mm'], '8.3f'):>8} "
                          f"{r['seconds']:6.1f} "
                          f"{r['pose_error_mm']:7.3f} "
                          f"{'-' if r['flow_coverage'] is None else format(r['flow_coverage'], '5.0%'):>5} "
                          f"{format(r['no_flow_mean_mm'], '10.3f') if 'no_flow_mean_mm' in r else '-':>10} "
                          f"{'-' if r['camera_corrected'] is None else r['camera_corrected']:>5}   "
                          f"{cells[0]:>20}   "
                          f"{cells[1]:>20}")
                for problem in result["problems"]:
                    print(f"  problem: {problem}")
    if args.json:
        # the first density's summary at the top level (mean_mm, p95_mm, seconds_per_scan, peak_gb,
        # baseline_mean_mm, baseline_p95_mm, baseline_seconds_per_scan), every run in "runs"
        run_seeds = [r["seed"] for r in report["runs"]]
        worst = {key: max(r["summary"][key] for r in report["runs"] if r["summary"].get(key) is not None)
                 for key in ("mean_mm", "p95_mm", "face_mean_mm", "face_p95_mm", "uncovered_mean_mm")
                 if any(r["summary"].get(key) is not None for r in report["runs"])}
        report["heldout_seeds"] = sorted({s for s in run_seeds if s is not None and s not in TUNING_SEEDS})
        report["tuning_seeds"] = sorted({s for s in run_seeds if s in TUNING_SEEDS})
        print(json.dumps({**report["runs"][0]["summary"], **worst, **report}, indent=2, default=str))


if __name__ == "__main__":
    main()
