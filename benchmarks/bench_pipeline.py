"""``facerig build`` end to end: wall time per stage, peak memory, a rerun with nothing changed, and a rerun after
one scan's texture changed, against the baseline of the stage commands run one after another by hand (what the
README did before ``facerig build``: ingest, align, eyes and teeth where the rig has them, maps, compress, solve,
render, validate --render, export), in the same run.

    python benchmarks/bench_pipeline.py --quick       # (a) alone: the demo sample at 3 scans and 512-texel maps
    python benchmarks/bench_pipeline.py               # (a) the demo sample as `facerig demo` makes it, and
                                                      # (b) an ict session (20 scans, 2 takes; skipped without
                                                      # ../shared's ICT-FaceKit)
    python benchmarks/bench_pipeline.py --case b --scans 8 --scan-faces 200000    # a smaller (b)
    python benchmarks/bench_pipeline.py --case c      # (c) the talk's scale: 70 scans at 1M triangles, 2k maps
    python benchmarks/bench_pipeline.py --json
    python benchmarks/bench_pipeline.py --case a --farm 2 --no-baseline   # and a 2-worker dask farm vs --jobs 2

Each case builds into a fresh folder with ``--jobs`` (default: as many as the machine allows). Peak memory is the
largest resident memory of the build's process and its align workers, sampled every 0.2 s. ``one_scan_share`` is
the one-scan rerun's time as a share of the full build (the issue's target: under 5% at the talk's scale, where
one scan is 1/70 of the per-scan work).
"""
from __future__ import annotations

import argparse
import contextlib
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

ICT_DEFAULT = Path(__file__).resolve().parents[2] / "shared" / "data" / "ict-facekit"

CASES = {
    # name: (source, scans, scan_faces, texture_size, takes, frames, maps_size)
    "a-quick": ("procedural", 3, 50_000, 512, 1, 120, 512),
    "a": ("procedural", 6, 50_000, 512, 1, 120, 2048),
    "b": ("ict", 20, 1_000_000, 2048, 2, 300, 2048),
    "c": ("ict", 70, 1_000_000, 2048, 2, 300, 2048),
}


def _settings(maps_size: int) -> list[str]:
    if maps_size == 2048:
        return []
    return [f"maps.size={maps_size}", f"maps.crop_size={maps_size // 2}", f"maps.ao_size={max(32, maps_size // 4)}"]


def _run(argv: list[str]) -> None:
    from facerig_usd.cli import main

    with contextlib.redirect_stdout(sys.stderr):
        code = main(argv)
    if code not in (0,):
        raise SystemExit(f"bench_pipeline: facerig {' '.join(argv[:3])} ... exited {code}")


def _brighten(path: Path) -> None:
    import numpy as np

    from facerig_usd.files import read_image, write_image

    pixels = read_image(path, "texture")
    h, w = pixels.shape[:2]
    pixels[h // 3:h // 2, w // 3:w // 2] = np.clip(pixels[h // 3:h // 2, w // 3:w // 2] * 1.05 + 0.01, 0, 1)
    write_image(path, pixels)


def baseline(session: Path, actor: Path, source: str, maps_size: int) -> float:
    """The stage commands one after another, as the README's chain ran them."""
    started = time.perf_counter()
    maps = [] if maps_size == 2048 else ["--size", str(maps_size), "--ao-size", str(max(32, maps_size // 4))]
    steps = [["ingest", str(session), "-o", str(actor), "--overwrite", "-q"], ["align", str(actor), "-q"],
             *([["eyes", str(actor), "-q"], ["teeth", str(actor), "-q"]] if source == "ict" else []),
             ["maps", str(actor), *maps, "-q"], ["compress", str(actor), "-q"], ["solve", str(actor), "-q"],
             ["render", str(actor), "-q"], ["validate", "--render", str(actor)],
             ["export", str(actor), "--to", "usd", "-o", str(actor / "head.usdc"), "--overwrite", "-q"],
             ["export", str(actor), "--to", "gltf", "-o", str(actor / "head.glb"), "--overwrite", "-q"]]
    for step in steps:
        _run(step)
    return time.perf_counter() - started


def _layers(actor: Path) -> dict[str, str]:
    """Every layer's and payload's sha256, the render's timings (like timestamps) left out."""
    import hashlib
    import re

    timing = re.compile(rb"(Seconds|_ms|Ms) = [-0-9.e]+")
    return {p.relative_to(actor).as_posix(): hashlib.sha256(timing.sub(b"", p.read_bytes())).hexdigest()
            for p in sorted([*actor.glob("layers/**/*.usda"), *actor.glob("scans/*.usdc"), actor / "actor.usda"])}


def run_case(name: str, work: Path, *, jobs: int | None, ict_dir: Path, with_baseline: bool,
             scans: int | None = None, scan_faces: int | None = None, farm: int | None = None) -> dict:
    from facerig_usd.build import BuildOptions, build
    from facerig_usd.cli import _stage_settings
    from facerig_usd.progress import Progress
    from facerig_usd.samples.make import make_session

    source, count, faces, texture, takes, frames, maps_size = CASES[name]
    count, faces = scans or count, scan_faces or faces
    if source == "ict" and not ict_dir.is_dir():
        return {"case": name, "skipped": f"no ICT-FaceKit at {ict_dir}"}
    folder = work / name
    session = folder / "session"
    if not (session / "session.json").is_file():
        print(f"{name}: making the session ({count} scans of {faces:,} triangles)", file=sys.stderr)
        make_session(session, source=source, ict_dir=ict_dir if source == "ict" else None, scans=count,
                     scan_faces=faces, texture_size=texture, takes=takes, frames=frames, seed=7, overwrite=True)
    shutil.rmtree(folder / "actor", ignore_errors=True)
    options = BuildOptions(jobs=jobs, settings=_stage_settings(_settings(maps_size)))
    with Progress() as progress:
        report = build(session, folder / "actor", options, progress=progress)
        if report.problems:
            raise SystemExit(f"bench_pipeline: {name}: the build had problems: {report.problems[:3]}")
        started = time.perf_counter()
        build(session, folder / "actor", options, progress=progress)
        rerun = time.perf_counter() - started
        changed = next(p for p in sorted((session / "scans").glob("*.png")) if "neutral" not in p.name)
        _brighten(changed)
        started = time.perf_counter()
        one = build(session, folder / "actor", options, progress=progress)
        one_scan = time.perf_counter() - started
    row = {"case": name, "source": source, "scans": count, "scan_faces": faces, "maps_size": maps_size,
           "takes": takes, "jobs": jobs, "seconds": report.seconds, "peak_gb": report.peak_gb,
           "stages": {s.stage: round(s.seconds, 2) for s in report.stages},
           "stage_peak_gb": {s.stage: round(s.peak_gb, 3) for s in report.stages},
           "rerun_seconds": rerun, "one_scan_rerun_seconds": one_scan, "one_scan_share": one_scan / report.seconds,
           "one_scan_redone": {s.stage: s.ran for s in one.stages if s.ran}, "changed_scan": changed.stem}
    if farm:
        import dataclasses

        shutil.rmtree(folder / "farm", ignore_errors=True)
        shutil.rmtree(folder / "jobs", ignore_errors=True)
        with Progress() as progress:
            timed = {}
            for label, farm_options in (("jobs", dataclasses.replace(options, jobs=farm)),
                                        ("farm", dataclasses.replace(options, jobs=1, dask_local=farm))):
                started = time.perf_counter()
                build(session, folder / label, farm_options, progress=progress)
                timed[label] = time.perf_counter() - started
        row.update(farm_workers=farm, farm_seconds=timed["farm"], farm_jobs_seconds=timed["jobs"],
                   farm_vs_jobs=timed["farm"] / timed["jobs"],
                   farm_same_layers=_layers(folder / "farm") == _layers(folder / "jobs"))
    if with_baseline:
        shutil.rmtree(folder / "chain", ignore_errors=True)
        row["baseline_chain_seconds"] = baseline(session, folder / "chain", source, maps_size)
        row["build_vs_chain"] = report.seconds / row["baseline_chain_seconds"]
    return row


def table(rows: list[dict]) -> str:
    lines = [f"{'case':<8} {'scans':>5} {'faces':>9} {'maps':>5} {'build s':>8} {'peak GB':>7} {'rerun s':>7} "
             f"{'1-scan s':>8} {'1-scan %':>8} {'chain s':>8} {'build/chain':>11}"]
    farms = [r for r in rows if "farm_seconds" in r]
    for r in rows:
        if "skipped" in r:
            lines.append(f"{r['case']:<8} skipped: {r['skipped']}")
            continue
        chain = r.get("baseline_chain_seconds")
        lines.append(f"{r['case']:<8} {r['scans']:>5} {r['scan_faces']:>9,} {r['maps_size']:>5} {r['seconds']:>8.1f} "
                     f"{r['peak_gb']:>7.2f} {r['rerun_seconds']:>7.2f} {r['one_scan_rerun_seconds']:>8.1f} "
                     f"{100 * r['one_scan_share']:>7.1f}% {chain or float('nan'):>8.1f} "
                     f"{r.get('build_vs_chain', float('nan')):>11.2f}")
        lines.append("         stages (s): " + ", ".join(f"{k} {v:g}" for k, v in r["stages"].items()))
        lines.append("         one-scan rerun redid: " + "; ".join(
            f"{k} {', '.join(v)}" for k, v in r["one_scan_redone"].items()))
    for r in farms:
        lines.append(f"{r['case']:<8} farm of {r['farm_workers']} dask workers {r['farm_seconds']:.1f} s, --jobs "
                     f"{r['farm_workers']} {r['farm_jobs_seconds']:.1f} s: {r['farm_vs_jobs']:.2f}x; same layers: "
                     f"{r['farm_same_layers']}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="(a) alone, at 3 scans and 512-texel maps")
    parser.add_argument("--case", choices=sorted(CASES), action="append", help="the cases to run")
    parser.add_argument("--scans", type=int, help="override the case's scan count")
    parser.add_argument("--scan-faces", type=int, help="override the case's triangles per scan")
    parser.add_argument("--jobs", type=int, default=None, help="facerig build --jobs (default: automatic)")
    parser.add_argument("--no-baseline", action="store_true", help="skip the stage-by-stage chain")
    parser.add_argument("--farm", type=int, metavar="N",
                        help="also build with a local dask cluster of N workers and with --jobs N, each from "
                             "scratch: their times and whether their layers are the same")
    parser.add_argument("--ict-dir", type=Path, default=ICT_DEFAULT)
    parser.add_argument("--work", type=Path, help="keep the sessions and actors here (default: a temporary folder)")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    cases = args.case or (["a-quick"] if args.quick else ["a", "b"])
    with tempfile.TemporaryDirectory(prefix="bench-pipeline-") as temporary:
        work = args.work or Path(temporary)
        rows = [run_case(c, work, jobs=args.jobs, ict_dir=args.ict_dir, with_baseline=not args.no_baseline,
                         scans=args.scans, scan_faces=args.scan_faces, farm=args.farm) for c in cases]
    print(json.dumps(rows, indent=2) if args.json else table(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
