"""The ``facerig`` command: one subcommand per stage tool, plus inspection.

Every subcommand prints bad input as one line (``facerig: error: <file>: <what is wrong>``) and exits 2;
``validate`` exits 1 when it finds an error.
"""
from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from facerig_usd import __version__
from facerig_usd.errors import FaceRigError

__all__ = ["main", "build_parser"]


def _cmd_validate(args: argparse.Namespace) -> int:
    from facerig_usd.stage import open_actor
    from facerig_usd.validators import validate_stage

    stage = open_actor(args.stage)
    findings = validate_stage(stage, only_facerig=args.facerig_only)
    errors = sum(f.severity == "error" for f in findings)
    if args.json:
        print(json.dumps({"stage": str(args.stage), "errors": errors, "findings": [f.as_dict() for f in findings]},
                         indent=2))
    else:
        for finding in findings:
            print(finding)
        warnings = len(findings) - errors
        print(f"{args.stage}: {errors} error(s), {warnings} warning(s)" if findings else f"{args.stage}: valid")
    return 1 if errors else 0


def _cmd_info(args: argparse.Namespace) -> int:
    from facerig_usd.info import summarize

    summary = summarize(args.stage)
    print(json.dumps(summary, indent=2) if args.json else summary["text"])
    return 0


def _progress(message: str) -> None:
    print(f"  {message}", file=sys.stderr, flush=True)


def _cmd_samples_make(args: argparse.Namespace) -> int:
    from facerig_usd.samples.make import make_session

    path = make_session(args.out, source=args.source, ict_dir=args.ict_dir, scans=args.scans,
                        scan_faces=args.scan_faces, texture_size=args.texture_size, takes=args.takes,
                        frames=args.frames, seed=args.seed, noise_mm=args.noise_mm, overwrite=args.overwrite,
                        progress=_progress)
    print(path)
    return 0


def _cmd_samples_preview(args: argparse.Namespace) -> int:
    from facerig_usd.samples.preview import contact_sheet

    print(contact_sheet(args.session, args.output, tile=args.tile))
    return 0


def _cmd_ingest(args: argparse.Namespace) -> int:
    from facerig_usd.capture.ingest import ingest

    problems = ingest(args.session, args.output, overwrite=args.overwrite, progress=_progress)
    for problem in problems:
        print(f"facerig: error: {problem}", file=sys.stderr)
    print(args.output / "actor.usda")
    return 1 if problems else 0


def _cmd_align(args: argparse.Namespace) -> int:
    from facerig_usd.align.stage_tool import align_actor

    results, problems = align_actor(args.actor, scans=args.scans, dot_radius=args.dot_radius,
                                    texture=not args.no_texture, progress=_progress)
    for name, result in results.items():
        stats = result.result
        finite = stats.residual[np.isfinite(stats.residual)]
        print(f"{name}: {int((result.labels >= 0).sum())}/{len(result.labels)} locators ({result.locator_source}), "
              f"{stats.iterations} iterations, residual mean {finite.mean():.3f} p95 {np.percentile(finite, 95):.3f}, "
              f"locked {stats.locked.mean():.0%}" + (
                  f", texture flow {result.texture.rounds} rounds (left {result.texture.flow_texels:.2f} texels, "
                  f"{result.texture.valid_fraction:.0%} of the face)" if result.texture else ""))
        for warning in result.warnings:
            print(f"facerig: warning: {warning}", file=sys.stderr)
    for problem in problems:
        print(f"facerig: error: {problem}", file=sys.stderr)
    return 1 if problems else 0


def _cmd_regions(args: argparse.Namespace) -> int:
    from facerig_usd.align.stage_tool import write_regions

    names = write_regions(args.actor, count=args.count, replace=args.replace)
    print(f"{len(names)} regions: {', '.join(names)}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="facerig",
        description="facerig-usd: turn a facial capture session into a realtime facial rig stored as USD. "
                    "An actor is a folder with a root actor.usda that composes one layer per pipeline stage.")
    parser.add_argument("--version", action="version", version=f"facerig-usd {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    validate = sub.add_parser(
        "validate", help="check an actor stage against OpenUSD's validators and the FaceRig rules",
        description="Run every registered OpenUSD validator and the FaceRig rules (faceRig:*) on a stage. Prints "
                    "each finding as SEVERITY id prim-path message. Exit status: 0 valid (warnings allowed), "
                    "1 errors found, 2 the stage could not be opened.")
    validate.add_argument("stage", help="actor folder or .usd/.usda/.usdc file")
    validate.add_argument("--json", action="store_true", help="print one JSON object for machines")
    validate.add_argument("--facerig-only", action="store_true", help="run only the FaceRig rules")
    validate.set_defaults(run=_cmd_validate)

    info = sub.add_parser("info", help="summarise an actor: scans, shapes, regions, PCA bases, takes",
                          description="Print a short human summary of an actor stage (payloads stay unloaded).")
    info.add_argument("stage", help="actor folder or .usd/.usda/.usdc file")
    info.add_argument("--json", action="store_true", help="print the summary as JSON")
    info.set_defaults(run=_cmd_info)

    samples = sub.add_parser("samples", help="synthetic capture sessions with ground truth")
    samples_sub = samples.add_subparsers(dest="samples_command", required=True, metavar="SAMPLES_COMMAND")
    make = samples_sub.add_parser(
        "make", help="write a synthetic capture session and its truth/ folder",
        description="Write a capture session (session.json, rig/, scans/, mocap/) made from a procedural head or "
                    "the ICT-FaceKit face, plus truth/ with the true rig points, UV map and weights.")
    make.add_argument("--source", choices=("procedural", "ict"), default="procedural")
    make.add_argument("--ict-dir", type=Path, default=None, help="ICT-FaceKit folder (default ../shared/data/ict-facekit)")
    make.add_argument("--scans", type=int, default=6, help="number of scans, the neutral included (default 6)")
    make.add_argument("--scan-faces", type=int, default=50_000, help="triangles per scan, at least (default 50000)")
    make.add_argument("--texture-size", type=int, default=512, help="scan texture resolution (default 512)")
    make.add_argument("--takes", type=int, default=1, help="mocap takes (default 1)")
    make.add_argument("--frames", type=int, default=120, help="frames per take (default 120)")
    make.add_argument("--noise-mm", type=float, default=0.05, help="scan noise in mm (default 0.05)")
    make.add_argument("--seed", type=int, default=0)
    make.add_argument("--out", type=Path, required=True, help="session folder to create")
    make.add_argument("--overwrite", action="store_true", help="replace a session made here before")
    make.set_defaults(run=_cmd_samples_make)
    preview = samples_sub.add_parser(
        "preview", help="write a PNG contact sheet of a session's scans",
        description="Render each scan from the front with its own texture, again with the true marker positions as "
                    "green crosses, and its texture atlas; one row per scan.")
    preview.add_argument("session", type=Path, help="session folder")
    preview.add_argument("-o", "--output", type=Path, default=None, help="PNG to write (default SESSION/preview.png)")
    preview.add_argument("--tile", type=int, default=320, help="pixel size of each picture (default 320)")
    preview.set_defaults(run=_cmd_samples_preview)

    ingest = sub.add_parser(
        "ingest", help="turn a capture session into an actor stage",
        description="Read session.json and write an actor folder: the rig layer (base mesh, regions, marker sites), "
                    "the ingest layer (scans as payloads, mocap markers). A scan that cannot be read is reported "
                    "and skipped; the exit status is then 1.")
    ingest.add_argument("session", type=Path, help="session folder or its session.json")
    ingest.add_argument("-o", "--output", type=Path, required=True, help="actor folder to write")
    ingest.add_argument("--overwrite", action="store_true", help="replace an existing actor's layers")
    ingest.set_defaults(run=_cmd_ingest)

    align = sub.add_parser(
        "align", help="fit the base mesh to every scan and write the aligned shapes and blendshapes",
        description="Find each scan's locators (its painted dots, centred on its surface, or the manifest's "
                    "marker positions) and label them, pre-align it rigidly, then loop SolveForLocators / "
                    "LockToScan (and scan the mesh does not reach pulling the mesh that did not lock) / "
                    "RelaxMesh; the neutral first, then every "
                    "other scan refined by the optical flow of its texture (projected into the rig's UVs) to the "
                    "neutral's, its unlabelled sites given the dots at their refined places, the loop and the "
                    "refinement run again from there (twice in all, up to four times while each pass labels more "
                    "sites), and its rigid pose re-fitted on the skull. Writes layers/align/<scan>.usda "
                    "per scan and layers/shapes.usda (joint rig, blendshapes). A scan that fails is reported and "
                    "the others still aligned; the exit status is then 1.")
    align.add_argument("actor", type=Path, help="actor folder")
    align.add_argument("--scans", nargs="+", metavar="SCAN", help="align only these scans (default: all)")
    align.add_argument("--dot-radius", type=float, default=None,
                       help="radius of the painted dots in stage units (default: 1.5 mm)")
    align.add_argument("--no-texture", action="store_true",
                       help="geometry and dots only: skip the texture-flow refinement (faster, less accurate)")
    align.set_defaults(run=_cmd_align)

    regions = sub.add_parser(
        "regions", help="make smooth face regions from the marker sites, for a rig without painted regions",
        description="Cluster the marker sites into regions and give every vertex smooth weights that sum to one; "
                    "writes layers/regions.usda.")
    regions.add_argument("actor", type=Path, help="actor folder")
    regions.add_argument("--count", type=int, default=8, help="number of regions (default 8, as in the talk)")
    regions.add_argument("--replace", action="store_true", help="replace the rig's own regions")
    regions.set_defaults(run=_cmd_regions)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    run: Callable[[argparse.Namespace], int] = args.run
    try:
        return run(args)
    except FaceRigError as exc:
        print(f"facerig: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("facerig: interrupted; layers already written are complete, the one in progress was not written",
              file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
