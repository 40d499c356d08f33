"""The exporters on a solved, compressed actor: per target the export time, the file size, the morph target
count, the largest vertex error against UsdSkel's own evaluation, and the outside readers' error counts.

    python benchmarks/bench_export.py                 # the procedural sample, and an ict actor of 20 shapes with
                                                      # a 300-frame take (skipped without ../shared's ICT-FaceKit)
    python benchmarks/bench_export.py --quick         # a small procedural actor only (under 2 minutes)
    python benchmarks/bench_export.py --actor demo/actor --label demo    # an actor you have
    python benchmarks/bench_export.py --json

The truth is UsdSkel (``UsdSkel.Cache``, ``SkinningQuery``, ``BlendShapeQuery``) evaluating the actor stage itself
at the first, middle and last frames of the take; each target's error is the largest distance of any vertex from
it, over those frames, as a fraction of the head's size (its bounding box's longest side):

- usd and usdz: UsdSkel evaluating the exported file;
- gltf (and gltf-sparse, the same with ``--sparse`` accessors): the .glb read back with numpy (``facerig_usd.validators.glb``), and, where installed, Blender's glTF
  importer and three.js in headless Chromium (one frame);
- usd in Blender: Blender's USD importer's evaluated mesh;
- engine: mesh.glb's morph targets weighted by weights.bin's blocks and moved by its head motion, as the manifest
  says an engine does.

Validator counts: usd, OpenUSD's UsdSkelValidators; usdz, those and the UsdzValidators and the ARKit rules; gltf,
the Khronos validator's errors and warnings; engine, the manifest's JSON Schema errors and sha256 mismatches.
The baseline, in the same run: the actor stage flattened into one usdc (``Usd.Stage.Flatten``), what a user could
hand over before the exporters; its time and size, and each target's as a ratio to it.
"""
from __future__ import annotations

import argparse
import contextlib
import hashlib
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

ICT_DEFAULT = Path(__file__).resolve().parents[2] / "shared" / "data" / "ict-facekit"


def build_actor(root: Path, source: str, *, scans: int, scan_faces: int, texture_size: int, frames: int,
                maps_size: int, ict_dir: Path | None = None, seed: int = 3) -> Path:
    """A session made by ``facerig samples make`` and taken through ingest, align (eyes and teeth for the ICT
    head, which has them), maps, compress and solve."""
    from facerig_usd.cli import main

    actor = root / "actor"
    if (actor / "actor.usda").exists() and (actor / "layers" / "solve.usda").exists():
        return actor
    make = ["samples", "make", "--source", source, "--scans", str(scans), "--scan-faces", str(scan_faces),
            "--texture-size", str(texture_size), "--frames", str(frames), "--seed", str(seed),
            "--out", str(root / "session"), "--overwrite", "-q"]
    if ict_dir is not None:
        make += ["--ict-dir", str(ict_dir)]
    steps = [make, ["ingest", str(root / "session"), "-o", str(actor), "--overwrite", "-q"],
             ["align", str(actor), "-q"],
             *([["eyes", str(actor), "-q"], ["teeth", str(actor), "-q"]] if source == "ict" else []),
             ["maps", str(actor), "--size", str(maps_size), "--ao-size", str(max(32, maps_size // 4)), "-q"],
             ["compress", str(actor), "--base-size", str(maps_size // 2), "--diffuse-size", str(maps_size // 4),
              "--normal-size", str(maps_size // 8), "--mask-size", str(maps_size // 8), "-q"],
             ["solve", str(actor), "-q"]]
    for step in steps:
        started = time.perf_counter()
        with contextlib.redirect_stdout(sys.stderr):      # the commands' own summaries, apart from --json
            code = main(step)
        if code != 0:
            raise SystemExit(f"bench_export: facerig {' '.join(step)} failed")
        print(f"  built: facerig {step[0]} {time.perf_counter() - started:.0f} s", file=sys.stderr)
    return actor


def _size(path: Path) -> int:
    return path.stat().st_size if path.is_file() else sum(p.stat().st_size for p in path.rglob("*") if p.is_file())


def _engine_points(package: Path, frame: int) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    from facerig_usd.validators.glb import read_glb

    manifest = json.loads((package / "manifest.json").read_text())
    data = np.fromfile(package / manifest["weights"]["file"], "<f4").astype(np.float64)

    def block(name: str) -> np.ndarray:
        b = manifest["weights"]["blocks"][name]
        start = b["offset"] // 4 + frame * b["floatsPerFrame"]
        return data[start:start + b["floatsPerFrame"]]
    glb = read_glb(package / manifest["mesh"]["file"])
    primitive = glb.doc["meshes"][0]["primitives"][0]
    points = glb.accessor(primitive["attributes"]["POSITION"])
    for w, target in zip(block("blendShapeWeights"), primitive.get("targets", [])):
        if w:
            points = points + w * glb.accessor(target["POSITION"])
    return Rotation.from_quat(block("headRotation")).apply(points) + block("headTranslation")


def _engine_errors(package: Path) -> int:
    import jsonschema

    manifest = json.loads((package / "manifest.json").read_text())
    schema = json.loads((package / "manifest.schema.json").read_text())
    errors = len(list(jsonschema.Draft202012Validator(schema).iter_errors(manifest)))
    return errors + sum(hashlib.sha256((package / n).read_bytes()).hexdigest() != d
                        for n, d in manifest["files"].items())


def measure(actor: Path, label: str, out: Path, readers: bool = True) -> dict:
    from pxr import Usd, UsdGeom

    from facerig_usd import exporters
    from facerig_usd.actor import RIG_MESH
    from facerig_usd.exporters.evaluate import usdskel_points
    from facerig_usd.exporters.gltf import split_vertices, to_gltf_frame
    from facerig_usd.exporters.rig import read_export_rig
    from facerig_usd.exporters.usdz import check
    from facerig_usd.stage import open_actor
    from facerig_usd.validators import external, validate_with, validator_names
    from facerig_usd.validators.glb import read_glb

    stage = open_actor(actor)
    rig = read_export_rig(stage, actor)
    frames = len(rig.take.times)
    picks = sorted({0, frames // 2, frames - 1})
    codes = [float(rig.take.times[f]) for f in picks]
    to_gltf = to_gltf_frame(rig.up_axis, rig.meters_per_unit)[:3, :3]
    truth = {f: usdskel_points(stage, RIG_MESH, c) for f, c in zip(picks, codes)}
    size = float(max(np.ptp(p, 0).max() for p in truth.values()))
    truth_gltf = {f: p @ to_gltf.T for f, p in truth.items()}
    size_m = size * rig.meters_per_unit
    source, _, _ = split_vertices(rig.counts, rig.indices, rig.uv)
    start = rig.take.times[0]

    result = {"label": label, "actor": str(actor), "vertices": int(len(rig.points)), "frames": frames,
              "bound_shapes": len(rig.shapes), "seconds": {}, "bytes": {}, "targets": {}, "max_error": {},
              "validator_errors": {}, "readers": {}}
    started = time.perf_counter()
    flat = out / "flattened.usdc"
    stage.Flatten().Export(str(flat))
    result["baseline"] = {"what": "the actor stage flattened into one usdc", "seconds": time.perf_counter() - started,
                          "bytes": _size(flat)}
    files = {"usd": out / "head.usdc", "usdz": out / "head.usdz", "gltf": out / "head.glb",
             "gltf-sparse": out / "head_sparse.glb", "engine": out / "engine"}
    for target, path in files.items():
        report = exporters.export(actor, target.split("-")[0], path,
                                  exporters.ExportOptions(overwrite=True, sparse=target == "gltf-sparse"))
        result["seconds"][target] = report.seconds
        result["bytes"][target] = report.bytes
        result["targets"][target] = report.targets
    # the errors against UsdSkel on the actor
    for target in ("usd", "usdz"):
        asset = Usd.Stage.Open(str(files[target]))
        head = f"{asset.GetDefaultPrim().GetPath()}/Head"
        turn = np.eye(3)
        if UsdGeom.GetStageUpAxis(asset) != rig.up_axis:      # usdz is Y up; compare in glTF's frame
            turn = to_gltf_frame(rig.up_axis, 1.0)[:3, :3]
        result["max_error"][target] = max(
            float(np.abs(usdskel_points(asset, head, c) - truth[f] @ turn.T).max()) for f, c in zip(picks, codes)
        ) / size
    result["validator_errors"]["usd"] = len(validate_with(Usd.Stage.Open(str(files["usd"])),
                                                          validator_names("UsdSkelValidators")))
    result["validator_errors"]["usdz"] = len(check(files["usdz"]))
    for target in ("gltf", "gltf-sparse"):
        glb = read_glb(files[target])
        result["max_error"][target] = max(
            float(np.abs(glb.world_points("Head", (c - start) / rig.fps) - truth_gltf[f][source]).max())
            for f, c in zip(picks, codes)) / size_m
    result["max_error"]["engine"] = max(
        float(np.abs(_engine_points(files["engine"], f) - truth_gltf[f][source]).max()) for f in picks) / size_m
    result["validator_errors"]["engine"] = _engine_errors(files["engine"])
    for target in ("gltf", "gltf-sparse"):
        if external.missing("gltf-validator") is None:
            issues = external.gltf_validate(files[target])["issues"]
            result["validator_errors"][target] = issues["numErrors"] + issues["numWarnings"]
        else:
            result["validator_errors"][target] = None
    if readers and external.missing("blender") is None:
        for kind in ("usd", "gltf"):
            started = time.perf_counter()
            report, points = external.blender_probe(files[kind], kind, "Head", picks, fps=rig.fps)
            errors = []
            for f in picks:
                expected = truth_gltf[f][source] if kind == "gltf" else truth_gltf[f]   # glTF: split vertices
                blender = np.column_stack([expected[:, 0], -expected[:, 2], expected[:, 1]])
                errors.append(float(np.abs(points[f] - blender).max()))
            result["readers"][f"blender_{kind}"] = {"max_error": max(errors) / size_m,
                                                    "shape_keys": len(report["meshes"]["Head"]["shape_keys"]),
                                                    "seconds": time.perf_counter() - started}
    if readers and external.missing("three") is None:
        middle = picks[len(picks) // 2]
        moved = np.linalg.norm(rig.dense_offsets(), axis=-1).max(0)[source]
        vertices = np.argsort(-moved)[:200].tolist()
        started = time.perf_counter()
        three = external.three_probe(files["gltf"], [(c - start) / rig.fps for c in codes],
                                     (rig.take.times[middle] - start) / rig.fps, vertices,
                                     screenshot=out / f"three_{label}.png")
        error = float(np.abs(np.asarray(three["positions"]) - truth_gltf[middle][source][vertices]).max()) / size_m
        result["readers"]["three"] = {"max_error": error, "console_errors": len(three["errors"]),
                                      "targets": three["targets"], "seconds": time.perf_counter() - started}
    return result


def _table(result: dict) -> str:
    base = result["baseline"]
    lines = [f"{result['label']}: {result['vertices']:,} vertices, {result['bound_shapes']} bound blendshapes, "
             f"{result['frames']} frames; baseline (flattened actor) {base['seconds']:.2f} s, "
             f"{base['bytes'] / 2**20:.1f} MiB",
             f"{'target':<11} {'seconds':>8} {'vs base':>8} {'MiB':>8} {'vs base':>8} {'targets':>8} "
             f"{'max error':>10} {'validator':>9}"]
    for target in ("usd", "usdz", "gltf", "gltf-sparse", "engine"):
        errors = result["validator_errors"][target]
        lines.append(f"{target:<11} {result['seconds'][target]:>8.2f} {result['seconds'][target] / base['seconds']:>7.2f}x "
                     f"{result['bytes'][target] / 2**20:>8.2f} {result['bytes'][target] / base['bytes']:>7.2f}x "
                     f"{result['targets'][target]:>8} {result['max_error'][target]:>10.1e} "
                     f"{'-' if errors is None else errors:>9}")
    for name, reader in result["readers"].items():
        lines.append(f"  reader {name}: max error {reader['max_error']:.1e} of the head's size, "
                     f"{reader['seconds']:.1f} s" + (f", {reader['console_errors']} console errors"
                                                      if "console_errors" in reader else ""))
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="a small procedural actor only")
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--actor", type=Path, help="measure this solved, compressed actor instead")
    parser.add_argument("--label", default=None, help="with --actor: its name in the table")
    parser.add_argument("--ict-dir", type=Path, default=ICT_DEFAULT)
    parser.add_argument("--work", type=Path, help="build the actors here and keep them (reused by a rerun)")
    parser.add_argument("--no-readers", action="store_true", help="leave out Blender and three.js")
    args = parser.parse_args()
    work = args.work or Path(tempfile.mkdtemp(prefix="facerig-bench-export-"))
    work.mkdir(parents=True, exist_ok=True)
    runs: list[tuple[str, Path]] = []
    skipped = []
    if args.actor:
        runs.append((args.label or args.actor.name, args.actor.resolve()))
    elif args.quick:
        runs.append(("procedural-small", build_actor(work / "procedural-small", "procedural", scans=3,
                                                     scan_faces=6000, texture_size=256, frames=24, maps_size=128)))
    else:
        runs.append(("procedural", build_actor(work / "procedural", "procedural", scans=6, scan_faces=50000,
                                               texture_size=512, frames=120, maps_size=512)))
        if (args.ict_dir / "README.md").exists() or args.ict_dir.is_dir():
            runs.append(("ict-20", build_actor(work / "ict-20", "ict", scans=21, scan_faces=60000, texture_size=1024,
                                               frames=300, maps_size=512, ict_dir=args.ict_dir)))
        else:
            skipped.append(f"ict: {args.ict_dir} absent")
    results = []
    for label, actor in runs:
        out = work / f"out-{label}"
        shutil.rmtree(out, ignore_errors=True)
        out.mkdir(parents=True)
        results.append(measure(actor, label, out, readers=not args.no_readers))
    if args.json:
        print(json.dumps({"runs": results, "skipped": skipped}, indent=2))
    else:
        print("\n\n".join(_table(r) for r in results))
        for line in skipped:
            print(f"skipped {line}")
    if not args.work:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
