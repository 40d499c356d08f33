"""Synthetic session generation: seconds per scan and peak memory by scan density, and the baseline of
atlasing the full-density scan with xatlas instead of a coarse one that is then subdivided.

    python benchmarks/bench_samples.py                 # procedural and ICT at 50k, 200k, 1M triangles
    python benchmarks/bench_samples.py --quick         # a small run (under 2 minutes)
    python benchmarks/bench_samples.py --json          # one JSON object
    python benchmarks/bench_samples.py --scan-counts 3 10 20 --source ict --faces 1000000
                                                       # peak memory and time by the number of scans
    python benchmarks/bench_samples.py --default       # the embedded default session (the demo's)

Each density runs in a fresh process, so its peak RSS is its own.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

CHILD = textwrap.dedent("""
    import json, resource, sys, tempfile, time
    from pathlib import Path
    from facerig_usd.samples.make import make_session
    source, faces, size, scans, frames = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4]), int(sys.argv[5])
    stamps = []
    def progress(message):
        stamps.append((time.perf_counter(), message))
    start = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        make_session(Path(tmp) / "s", source=source, scans=scans, scan_faces=faces, texture_size=size,
                     frames=frames, progress=progress)
        triangles = sum(1 for line in open(Path(tmp) / "s" / "scans" / "smile.obj") if line.startswith("f "))
    scan_times = [b[0] - a[0] for a, b in zip(stamps, stamps[1:]) if a[1].startswith("scan")]
    print(json.dumps({"setup_s": stamps[0][0] - start, "seconds_per_scan": sum(scan_times) / len(scan_times),
                      "total_s": time.perf_counter() - start, "triangles": triangles,
                      "peak_gb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6}))
""")

BASELINE = textwrap.dedent("""
    import json, sys, time
    import numpy as np, xatlas
    from facerig_usd.geometry.mesh import read_mesh
    from facerig_usd.samples.make import make_session
    import tempfile
    from pathlib import Path
    faces = int(sys.argv[1])
    with tempfile.TemporaryDirectory() as tmp:
        make_session(Path(tmp) / "s", scans=2, scan_faces=faces, texture_size=256, frames=10)
        points, tris, _, _ = read_mesh(Path(tmp) / "s" / "scans" / "smile.obj")
    start = time.perf_counter()
    xatlas.parametrize(points.astype(np.float32), tris.astype(np.uint32))
    print(json.dumps({"xatlas_full_s": time.perf_counter() - start}))
""")


def _run(code: str, *args) -> dict:
    result = subprocess.run([sys.executable, "-c", code, *map(str, args)], capture_output=True, text=True)
    if result.returncode:
        raise SystemExit(f"benchmark child failed:\n{result.stderr}")
    return json.loads(result.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="small densities only")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--texture-size", type=int, default=2048)
    parser.add_argument("--scans", type=int, default=3, help="scans per run, the neutral included")
    parser.add_argument("--scan-counts", type=int, nargs="+", help="instead: one session per scan count")
    parser.add_argument("--source", choices=("procedural", "ict"), default="ict", help="with --scan-counts")
    parser.add_argument("--faces", type=int, default=1_000_000, help="with --scan-counts")
    parser.add_argument("--default", action="store_true", help="instead: time the embedded default session")
    args = parser.parse_args()
    ict_dir = Path(os.environ.get("FACERIG_ICT_DIR") or Path(__file__).resolve().parents[1].parent / "shared" / "data"
                   / "ict-facekit")
    os.environ["FACERIG_ICT_DIR"] = str(ict_dir)   # the children read it
    if args.default:
        row = _run(CHILD, "procedural", 50_000, 512, 6, 120)
        print(json.dumps(row) if args.json else
              f"default procedural session (6 scans of 50k faces, 512 px, one take of 120 frames): "
              f"{row['total_s']:.1f} s, peak {row['peak_gb']:.2f} GB")
        return
    if args.scan_counts:
        rows = []
        for count in args.scan_counts:
            row = {"scans": count, **_run(CHILD, args.source, args.faces, args.texture_size, count, 300)}
            rows.append(row)
            if not args.json:
                print(f"{args.source} {count:3} scans of {args.faces:,} faces {args.texture_size}px: "
                      f"{row['total_s']:6.1f} s, peak {row['peak_gb']:.2f} GB", flush=True)
        if args.json:
            print(json.dumps(rows, indent=2))
        return
    densities = [20_000, 50_000] if args.quick else [50_000, 200_000, 1_000_000]
    size = 512 if args.quick else args.texture_size
    ict = ict_dir.exists()
    rows = []
    for source in ["procedural"] + (["ict"] if ict else []):
        for faces in densities:
            row = {"source": source, "scan_faces": faces, "texture_size": size,
                   **_run(CHILD, source, faces, size, args.scans, 30)}
            rows.append(row)
            if not args.json:
                print(f"{source:10} {faces:>9,} faces {size:>5}px  {row['triangles']:>9,} triangles  "
                      f"{row['seconds_per_scan']:6.2f} s/scan  peak {row['peak_gb']:.2f} GB", flush=True)
    baseline_faces = densities[1]  # where our scan atlases a coarse mesh and subdivides
    baseline = _run(BASELINE, baseline_faces)
    ours = next(r for r in rows if r["source"] == "procedural" and r["scan_faces"] == baseline_faces)
    summary = {"rows": rows, "baseline": {"scan_faces": baseline_faces, **baseline,
                                          "ratio_xatlas_full_to_our_whole_scan":
                                              baseline["xatlas_full_s"] / ours["seconds_per_scan"]}}
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        print(f"baseline: xatlas on the full {baseline_faces:,}-face scan alone takes "
              f"{baseline['xatlas_full_s']:.2f} s, {summary['baseline']['ratio_xatlas_full_to_our_whole_scan']:.1f}x "
              f"our whole scan (coarse atlas + subdivision, texture and files included)")


if __name__ == "__main__":
    main()
