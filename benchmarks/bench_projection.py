"""Closest points on a scan: facerig's ScanPoints against trimesh's proximity query, the baseline.

The texture projection asks for the closest scan point of every rig texel (a million and more per scan and
round), so this query is most of the alignment's time. Both answer the same queries on the same mesh; the
table gives queries per second, the ratio, and how far our distances are from trimesh's exact ones.

    python benchmarks/bench_projection.py                    # an icosphere of 327k faces, noisy like a scan
    python benchmarks/bench_projection.py --mesh SCAN.obj    # a real scan (OBJ or PLY), welded as ingest does
    python benchmarks/bench_projection.py --mesh SCAN.obj --no-weld   # as exported, split at its UV seams
    python benchmarks/bench_projection.py --json             # one JSON object

trimesh gets a sample of the queries (``--baseline-queries``): it takes seconds per ten thousand.
"""
from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

import numpy as np
import trimesh

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from facerig_usd.geometry.closest import ScanPoints  # noqa: E402
from facerig_usd.geometry.mesh import clean_faces, read_mesh, weld_and_clean  # noqa: E402


def _mesh(path: Path | None, rng: np.random.Generator, weld: bool = True) -> tuple[np.ndarray, np.ndarray, str]:
    if path is not None:
        points, triangles = read_mesh(path)[:2]
        if weld:  # as ingest stores them
            return *weld_and_clean(points, triangles)[:2], path.name
        return points, triangles[clean_faces(points, triangles)], path.name + " (not welded)"
    sphere = trimesh.creation.icosphere(subdivisions=7, radius=100.0)
    points = sphere.vertices + rng.normal(0.0, 0.05, sphere.vertices.shape)
    return points, np.asarray(sphere.faces), f"icosphere r=100 mm, {len(sphere.faces)} faces, 0.05 mm noise"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--mesh", type=Path, help="a scan mesh (default: a noisy icosphere)")
    parser.add_argument("--queries", type=int, default=1_500_000, help="closest-point queries (default 1.5M)")
    parser.add_argument("--baseline-queries", type=int, default=20_000, help="of them, for trimesh")
    parser.add_argument("--no-weld", action="store_true", help="keep --mesh split at its UV seams")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args(argv)
    rng = np.random.default_rng(0)
    points, triangles, name = _mesh(args.mesh, rng, weld=not args.no_weld)
    used = np.unique(triangles)
    queries = points[rng.choice(used, args.queries)] + rng.normal(0.0, 0.5, (args.queries, 3))

    start = time.perf_counter()
    surface = ScanPoints(points, triangles)
    build = time.perf_counter() - start
    start = time.perf_counter()
    _, _, distance = surface.closest(queries)
    ours = time.perf_counter() - start

    sample = queries[: args.baseline_queries]
    mesh = trimesh.Trimesh(points, triangles, process=False)
    start = time.perf_counter()
    _, exact, _ = trimesh.proximity.closest_point(mesh, sample)
    baseline = time.perf_counter() - start
    difference = np.abs(distance[: len(sample)] - exact)
    near = exact < 0.25  # a texel of an aligned mesh is about this far from the scan

    result = {
        "mesh": name, "triangles": int(len(triangles)), "queries": int(len(queries)),
        "build_seconds": build, "ours_seconds": ours, "ours_queries_per_second": len(queries) / ours,
        "baseline": "trimesh.proximity.closest_point", "baseline_queries": int(len(sample)),
        "baseline_queries_per_second": len(sample) / baseline,
        "speedup": (len(queries) / ours) / (len(sample) / baseline),
        "distance_difference_max_mm": float(difference.max()),
        "distance_difference_p99_mm": float(np.percentile(difference, 99)),
        "near_distance_difference_max_mm": float(difference[near].max()) if near.any() else None,
        "near_distance_difference_p99_mm": float(np.percentile(difference[near], 99)) if near.any() else None,
        "machine": f"{platform.processor() or platform.machine()}, {platform.python_version()}",
    }
    if args.json:
        print(json.dumps(result, indent=2))
        return 0
    print(f"{name}: {len(queries)} queries ({len(sample)} for the baseline)")
    print("| method | queries/s | ratio | distance vs exact, max / p99 | the same, queries within 0.25 mm |")
    print("| --- | ---: | ---: | --- | --- |")
    print(f"| ScanPoints.closest | {result['ours_queries_per_second']:,.0f} | {result['speedup']:.1f}x | "
          f"{result['distance_difference_max_mm']:.2e} / {result['distance_difference_p99_mm']:.2e} mm | "
          f"{result['near_distance_difference_max_mm']:.2e} / {result['near_distance_difference_p99_mm']:.2e} mm |")
    print(f"| trimesh.proximity.closest_point | {result['baseline_queries_per_second']:,.0f} | 1.0x | exact | exact |")
    print(f"(KD-tree and fans built in {build:.2f} s, once per scan)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
