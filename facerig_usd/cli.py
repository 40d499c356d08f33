"""The ``facerig`` command: one subcommand per stage tool, plus inspection.

Every subcommand prints bad input as one line (``facerig: error: <file>: <what is wrong>``) and exits 2;
``validate`` exits 1 when it finds an error.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
from collections.abc import Callable, Sequence
from pathlib import Path


from facerig_usd import __version__
from facerig_usd.errors import FaceRigError
from facerig_usd.pipeline import STAGES

__all__ = ["main", "build_parser"]


def _finite(kind: type, minimum: float | None = None, *, above: bool = False) -> Callable[[str], float]:
    """An argparse type: a finite number of ``kind`` at least (or, with ``above``, more than) ``minimum``."""
    def parse(text: str):
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a{'n integer' if kind is int else ' number'}")
        if not math.isfinite(value):
            raise argparse.ArgumentTypeError(f"{text!r} is not a finite number")
        if minimum is not None and (value <= minimum if above else value < minimum):
            raise argparse.ArgumentTypeError(f"{text} must be {'more than' if above else 'at least'} {minimum:g}")
        return value
    return parse


def _progress(args: argparse.Namespace):
    from facerig_usd.progress import Progress

    return Progress(enabled=not getattr(args, "quiet", False))


def _outside(args: argparse.Namespace):
    from facerig_usd.stage import outside_allowed

    return outside_allowed(getattr(args, "allow_outside", False))


def _cmd_validate(args: argparse.Namespace) -> int:
    from facerig_usd.stage import open_actor
    from facerig_usd.validators import validate_stage

    if args.list_rules:
        from facerig_usd.validators import RULES

        for rule in RULES:
            summary = " ".join((rule.doc or "").split())
            print(f"faceRig:{rule.name}: {summary}")
        return 0
    if args.stage is None:
        raise FaceRigError("validate needs a stage (an actor folder or a .usd file), or --list-rules")
    with _outside(args):
        stage = open_actor(args.stage)
        findings = validate_stage(stage, only_facerig=args.facerig_only)
    errors = sum(f.severity == "error" or (args.strict and f.severity == "warning") for f in findings)
    renders, over = None, []
    if args.render:
        from facerig_usd.render.stage_tool import compare_renders

        with _outside(args):
            renders = compare_renders(args.stage, frame=args.frame)
        if args.max_flip is not None:
            over = [f"{frame} {method}: FLIP {diff['flip']:.4f} over --max-flip {args.max_flip:g}"
                    for frame, methods in renders.items() for method, diff in methods.items()
                    if method != "reference_noise" and diff["flip"] > args.max_flip]
    if args.json:
        document = {"stage": str(args.stage), "errors": errors, "findings": [f.as_dict() for f in findings]}
        if renders is not None:
            document["renders"] = renders
            document["render_failures"] = over
        print(json.dumps(document, indent=2))
    else:
        for finding in findings:
            print(finding)
        warnings = sum(f.severity == "warning" for f in findings) if not args.strict else 0
        print(f"{args.stage}: {errors} error(s), {warnings} warning(s)" if findings else f"{args.stage}: valid")
        for frame, methods in (renders or {}).items():
            print(f"{frame}: image diffs against the reference, inside the skin mask (rows with _eyes or _teeth: "
                  "inside them, no gain)")
            width = max([18] + [len(method) for method in methods])
            print(f"  {'approximation':<{width}} {'FLIP':>7} {'PSNR dB':>8} {'dE00 mean':>10} {'dE00 p95':>9}  "
                  f"{'':<6}  sheet")
            floor = methods.get("reference_noise")
            for method, diff in methods.items():
                if method == "reference_noise":
                    continue
                mark = "" if floor is None else ("above" if diff["above_noise_floor"] else "within")
                print(f"  {method:<{width}} {diff['flip']:7.4f} {diff['psnr']:8.2f} {diff['de2000_mean']:10.3f} "
                      f"{diff['de2000_p95']:9.3f}  {mark:<6}  {diff.get('sheet', '')}")
            if floor is not None:
                print(f"  {'noise floor':<{width}} {floor['flip']:7.4f} {floor['psnr']:8.2f} "
                      f"{floor['de2000_mean']:10.3f} {floor['de2000_p95']:9.3f}  {'':<6}  {floor.get('sheet', '')}"
                      "\n  (the noise floor: the reference against itself at the next seed; 'within' marks an "
                      "approximation whose FLIP does not rise above it, so the reference cannot tell it apart)")
        for line in over:
            print(f"facerig: error: {line}", file=sys.stderr)
    return 1 if errors or over else 0


def _cmd_info(args: argparse.Namespace) -> int:
    from facerig_usd.info import summarize

    with _outside(args):
        summary = summarize(args.stage)
    print(json.dumps(summary, indent=2) if args.json else summary["text"])
    return 0


def _realism(args: argparse.Namespace):
    """The session's realism: the source's default, with each option given on the command line over it."""
    import dataclasses

    from facerig_usd.samples.realism import HONEST, IDEAL

    chosen = {"honest": HONEST, "ideal": IDEAL}.get(args.realism) or (HONEST if args.source == "ict" else IDEAL)
    overrides = {"dot_offset_mm": args.dot_offset_mm and tuple(args.dot_offset_mm),
                 "dot_radius_mm": args.dot_radius_mm and tuple(args.dot_radius_mm),
                 "skull_slide_mm": args.skull_slide_mm, "any_pose": None if args.pose is None else args.pose == "any",
                 "detail_mm": args.detail_mm, "exposure": args.exposure}
    for key in ("dot_offset_mm", "dot_radius_mm"):
        if overrides[key] and overrides[key][0] > overrides[key][1]:
            raise FaceRigError(f"--{key.replace('_', '-')} {overrides[key][0]:g} {overrides[key][1]:g}: the "
                               "first must not exceed the second")
    return dataclasses.replace(chosen, **{k: v for k, v in overrides.items() if v is not None})


def _cmd_samples_make(args: argparse.Namespace) -> int:
    from facerig_usd.samples.make import make_session

    realism = _realism(args)
    with _progress(args) as progress:
        path = make_session(args.out, source=args.source, ict_dir=args.ict_dir, scans=args.scans,
                            scan_faces=args.scan_faces, texture_size=args.texture_size, takes=args.takes,
                            frames=args.frames, seed=args.seed, noise_mm=args.noise_mm, overwrite=args.overwrite,
                            realism=realism, progress=progress.note)
    print(path)
    return 0


def _cmd_samples_preview(args: argparse.Namespace) -> int:
    from facerig_usd.samples.preview import contact_sheet

    print(contact_sheet(args.session, args.output, tile=args.tile))
    return 0


def _cmd_ingest(args: argparse.Namespace) -> int:
    from facerig_usd.capture.ingest import ingest

    with _progress(args) as progress:
        result = ingest(args.session, args.output, overwrite=args.overwrite, allow_outside=args.allow_outside,
                        progress=progress)
    if result.removed:
        print(f"facerig: warning: {result.root}: the re-ingest removed {len(result.removed)} layer(s) made from what "
              f"the actor held before, whose inputs changed ({', '.join(result.removed)}); run facerig align and "
              "the stages after it again", file=sys.stderr)
    if args.json:
        print(json.dumps(result.as_dict(), indent=2))
    else:
        for problem in result.problems:
            print(f"facerig: error: {problem}", file=sys.stderr)
        print(result.root)
    return 1 if result.problems else 0


def _cmd_align(args: argparse.Namespace) -> int:
    from facerig_usd.align.stage_tool import align_actor, alignment_summary

    with _outside(args), _progress(args) as progress:
        results, problems = align_actor(args.actor, scans=args.scans, dot_radius=args.dot_radius,
                                        texture=not args.no_texture, flow=args.flow, eye_contact=args.eye_contact,
                                        camera_flow=not args.no_camera_flow, cameras_around=args.cameras_around,
                                        jobs=args.jobs, progress=progress)
    summaries = [alignment_summary(result) for result in results.values()]
    if args.json:
        print(json.dumps({"actor": str(args.actor), "scans": summaries, "problems": problems}, indent=2))
        return 1 if problems else 0
    for s in summaries:
        flow, camera = s["texture_flow"], s["camera_flow"]
        print(f"{s['scan']}: {s['labelled_sites']}/{s['sites']} marker sites labelled from {s['locators']} "
              f"{s['locator_source']} locators, {s['iterations']} iterations, distance to the scan (mm) mean "
              f"{s['distance_to_scan_mean_mm']:.3f} p95 {s['distance_to_scan_p95_mm']:.3f}, "
              f"{s['locked_fraction']:.0%} of the vertices on the scan" + (
                  f", texture flow {flow['rounds']} rounds ({flow['median_flow_left_texels']:.2f} texels left, "
                  f"{flow['face_coverage']:.0%} of the face)" if flow else "") + (
                  f", camera flow moved {camera['corrected_vertices']} vertices by "
                  f"{camera['median_correction_mm']:.2f} mm (median)" if camera else ""))
        for warning in s["warnings"]:
            print(f"facerig: warning: {warning}", file=sys.stderr)
    for problem in problems:
        print(f"facerig: error: {problem}", file=sys.stderr)
    return 1 if problems else 0


def _cmd_regions(args: argparse.Namespace) -> int:
    from facerig_usd.regions.stage_tool import write_regions

    with _outside(args):
        names = write_regions(args.actor, count=args.count, replace=args.replace)
    print(f"{len(names)} regions: {', '.join(names)}")
    return 0


def _cmd_maps(args: argparse.Namespace) -> int:
    import dataclasses

    from facerig_usd.maps.bake import MapSettings
    from facerig_usd.maps.stage_tool import make_maps

    settings = dataclasses.replace(MapSettings(), size=args.size, crop_size=args.crop_size or args.size // 2,
                                   delight=not args.no_delight, ao_rays=args.ao_rays, ao_size=args.ao_size,
                                   diffuse_detail=not args.no_diffuse_detail)
    with _outside(args), _progress(args) as progress:
        results, problems = make_maps(args.actor, scans=args.scans, settings=settings, progress=progress)
    if args.json:
        print(json.dumps({"actor": str(args.actor), "scans": list(results.values()), "problems": problems},
                         indent=2))
        return 1 if problems else 0
    for stats in results.values():
        gains = ", ".join(f"{g:.3f}" for g in stats["exposure_gains"])
        print(f"{stats['scan']}: {len(stats['files'])} maps at {stats['size']} texels in "
              f"textures/maps/{stats['scan']}/, {stats['coverage']:.0%} of the layout seen (the rest from the "
              f"neutral), exposure gains {gains}{_detail_note(stats.get('detail', {}))}")
    for problem in problems:
        print(f"facerig: error: {problem}", file=sys.stderr)
    return 1 if problems else 0


def _detail_note(detail: dict) -> str:
    if "detailGain" not in detail:
        return ""
    if detail["detailUsed"]:
        return (f", pore detail from the diffuse at {detail['detailGain']:.3g} per unit of log luminance "
                f"(r {detail['detailCorrelation']:.2f})")
    return f", no detail from the diffuse (it does not follow the relief: r {detail['detailCorrelation']:.2f})"


def _cmd_compress(args: argparse.Namespace) -> int:
    import dataclasses

    from facerig_usd.compress.stage_tool import CompressSettings, compress_actor

    given = {key: value for key, value in (("diffuse_components", args.diffuse_components or args.components),
                                           ("normal_components", args.normal_components or args.components),
                                           ("ao_components", args.ao_components or args.components)) if value}
    settings = dataclasses.replace(CompressSettings(), base_size=args.base_size, diffuse_size=args.diffuse_size,
                                   normal_size=args.normal_size, mask_size=args.mask_size,
                                   regional=args.regional, **given)
    with _outside(args), _progress(args) as progress:
        result = compress_actor(args.actor, settings, explicit_components=frozenset(k.split("_")[0] for k in given),
                                progress=progress)
    if args.json:
        print(json.dumps(result, indent=2))
        return 0
    for key, basis in result["bases"].items():
        worst = max(basis["rms_error"].values())
        print(f"{key}: {basis['components']} components, {basis['captured_energy']:.1%} of the energy, worst "
              f"shape's RMS error {worst:.4f} (the maps' RMS offset {basis['rms_data']:.4f})")
    from facerig_usd.compress.budget import MemoryRow, MemoryTable

    table = MemoryTable([MemoryRow(**row) for row in result["memory"]["rows"]])
    print(table.text())
    return 0


def _cmd_eyes(args: argparse.Namespace) -> int:
    from facerig_usd.eyes.stage_tool import EyeSettings, make_eyes

    settings = EyeSettings(size=args.size, rays=args.rays, components=args.components,
                           joints_per_eye=args.joints_per_eye)
    with _outside(args), _progress(args) as progress:
        result = make_eyes(args.actor, settings, force=args.force, progress=progress)
    if args.json:
        print(json.dumps(result, indent=2))
    elif result["skipped"]:
        print(f"{result['layer']}: current, not made again (--force to redo)")
    else:
        print(f"{', '.join(result['eyes'])}: AO of {len(result['shapes'])} shapes in lat-long space, "
              f"{result['components']} components ({result['captured_energy']:.1%} of the energy, RMS error "
              f"{result['pca_rms']:.4f}); driven by {len(result['driver_joints'])} joints' Y (RMS error "
              f"{result['driven_rms']:.4f}; each shape left out and predicted from its joints "
              f"{result['held_out_rms']:.4f}, against {result['unchanged_rms']:.4f} for the neutral's AO); "
              f"{result['layer']}")
    return 0


def _cmd_edit(args: argparse.Namespace) -> int:
    from facerig_usd.edit.stage_tool import EditSettings, edit_neutral, remove_edit, transfer_edit

    if args.remove:
        if args.mesh is not None:
            raise FaceRigError("--remove takes the edit out; give no mesh with it")
        had = remove_edit(args.actor)
        print(f"{args.actor}: the neutral's edit taken out (facerig build redoes what read the edited shapes)"
              if had else f"{args.actor}: no edit of the neutral to take out")
        return 0
    settings = EditSettings(frames=args.frames, anchor_mm=args.anchor_mm)
    with _outside(args), _progress(args) as progress:
        if args.mesh is None:
            result = transfer_edit(args.actor, settings, force=args.force, progress=progress)
        else:
            result = edit_neutral(args.actor, args.mesh, settings, prim=args.prim, scale=args.scale,
                                  progress=progress)
    if args.json:
        print(json.dumps(result, indent=2))
    elif result["skipped"]:
        print(f"{result['layer']}: current, not made again (--force to redo)")
    else:
        print(f"{result['shapes']} shapes carried onto the sculpted neutral ({result['edited_vertices']:,} vertices "
              f"moved, up to {result['edit_max_mm']:.2f} mm; the transfer differs from adding the edit to each "
              f"shape by up to {result['largest_change_from_naive_mm']:.2f} mm) in {result['seconds']:.1f} s; "
              f"{result['layer']}. Run facerig build to redo what reads the shapes.")
    return 0


def _cmd_fixes(args: argparse.Namespace) -> int:
    from facerig_usd.edit.fixes import list_fixes, new_fix, stamp_fix

    if args.new:
        path = new_fix(args.actor, args.new, note=args.note or "")
        print(f"{path}: a new fix layer, composed above every stage layer; open {Path(args.actor) / 'actor.usda'} "
              "in a DCC, make this layer the edit target and override what needs fixing")
        return 0
    if args.stamp:
        stamped = stamp_fix(args.actor, args.stamp)
        print(f"{args.stamp}: accepted the {len(stamped)} shapes under it as they are now")
        return 0
    fixes = list_fixes(args.actor)
    if args.json:
        print(json.dumps([f.as_dict() for f in fixes], indent=2))
        return 0
    if not fixes:
        print(f"{args.actor}: no fix layers (facerig fixes ACTOR --new NAME makes one)")
        return 0
    for fix in fixes:
        print(f"{fix.path.relative_to(Path(args.actor).resolve()).as_posix()} (made {fix.made or 'outside facerig'}):"
              f" {len(fix.overrides)} prims overridden")
        for prim, properties in fix.overrides.items():
            mark = " STALE: the shape under it changed since the fix was made" if prim in fix.stale else \
                " (no record of the shape under it: --stamp to record it)" if prim in fix.unrecorded else ""
            print(f"  {prim}: {', '.join(properties)}{mark}")
    return 1 if any(f.stale for f in fixes) and args.strict else 0


def _cmd_teeth(args: argparse.Namespace) -> int:
    from facerig_usd.teeth.stage_tool import TeethSettings, make_teeth

    settings = TeethSettings(rays=args.rays, cone_degrees=args.cone_degrees, front=tuple(args.front),
                             components=args.components, joints=args.joints, reach=args.reach)
    with _outside(args), _progress(args) as progress:
        result = make_teeth(args.actor, settings, force=args.force, progress=progress)
    if args.json:
        print(json.dumps(result, indent=2))
    elif result["skipped"]:
        print(f"{result['layer']}: current, not made again (--force to redo)")
    else:
        if result["jaw_at_rest"]:
            print(f"warning: no lower_teeth for {', '.join(result['jaw_at_rest'])} in the session: the lower teeth "
                  "stay at rest there", file=sys.stderr)
        print(f"{' and '.join(result['rows'])} teeth: frontal AO of {len(result['shapes'])} shapes at "
              f"{result['vertices']} vertices, {result['components']} components ({result['captured_energy']:.1%} "
              f"of the energy); driven by {len(result['driver_joints'])} mouth joints' Y (RMS error "
              f"{result['driven_rms']:.4f}; each shape left out and predicted from its joints "
              f"{result['held_out_rms']:.4f}, against {result['unchanged_rms']:.4f} for the neutral's AO); "
              f"{result['layer']}")
    return 0


def _cmd_solve(args: argparse.Namespace) -> int:
    from facerig_usd.solve.stage_tool import SolveSettings, solve_actor

    settings = SolveSettings(channels=args.channels, method=args.method, weight_max=args.weight_max,
                             excluded=tuple(args.exclude or ()), max_gap=args.max_gap,
                             region_prior=args.region_prior, min_marker_share=args.min_marker_share,
                             trust_inferred=args.trust_inferred_offsets)
    with _outside(args), _progress(args) as progress:
        result = solve_actor(args.actor, settings, takes=args.takes, force=args.force, progress=progress,
                             joint_animations=tuple(args.joint_animation or ()))
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        for name, take in result["takes"].items():
            if take.get("status") == "current":
                print(f"{name}: current, not solved again")
                continue
            rate = "" if take["resampling"] == "none" else \
                (f", {take['take_fps']:g} frames/s {take['resampling']} to the stage's {take['stage_fps']:g}")
            print(f"{name}: {take['frames']} frames ({take['frame_range'][0]:g}-{take['frame_range'][1]:g}){rate}; "
                  f"marker residual mean {take['residual_mean_mm']:.3f} mm, p95 {take['residual_p95_mm']:.3f} mm, "
                  f"max {take['residual_max_mm']:.3f} mm; {take['filled_samples']} samples filled, "
                  f"{take['outlier_samples']} outliers and {take['unsolved_samples']} unsolved left out"
                  + (f"; no trajectory for {', '.join(take['missing_markers'])}" if take["missing_markers"] else "")
                  + (f"; {len(take['tracked_joints'])} joint sites tracked, residual mean "
                     f"{take['tracked_residual_mean_mm']:.3f} mm" if take["tracked_joints"] else ""))
            if take.get("inferred_markers_left_out"):
                print(f"facerig: warning: take '{name}': left out marker(s) "
                      f"{', '.join(take['inferred_markers_left_out'])}: some shape's offset there was only inferred "
                      "(no dot and no scan surface on its scan); --trust-inferred-offsets uses them",
                      file=sys.stderr)
            if take.get("flagged_markers"):
                weights = take["marker_weights"]
                print(f"facerig: warning: take '{name}': marker(s) "
                      + ", ".join(f"{m} (weight {weights[m]:.2f})" for m in take["flagged_markers"])
                      + " stayed far from the solved rig for the whole take and were weighed down: check their "
                        "labels, and the shapes' offsets there", file=sys.stderr)
    for problem in result["problems"]:
        print(f"facerig: error: {problem}", file=sys.stderr)
    return 1 if result["problems"] else 0


def _cmd_render(args: argparse.Namespace) -> int:
    from facerig_usd.render.stage_tool import RenderSettings, render_actor

    both = not (args.reference or args.realtime)
    settings = RenderSettings(frame=args.frame, width=args.size[0], height=args.size[1], spp=args.spp,
                              seed=args.seed, boundary=args.boundary, approximations=tuple(args.approximations),
                              use_shao=not args.no_shao, tessellation=args.tessellation,
                              tessellation_level=args.tessellation_level,
                              reference=both or args.reference,
                              realtime=both or args.realtime, sky=tuple(args.sky) if args.sky else None,
                              noise_floor=not args.no_noise_floor, patch=not args.no_patch,
                              patch_size=args.patch_size)
    with _outside(args), _progress(args) as progress:
        result = render_actor(args.actor, settings, progress=progress)
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        reference = "" if "reference_seconds" not in result else (
            "; reference from the cache" if result["reference_cached"] else
            f"; reference {result['reference_seconds']:.1f} s ({result.get('variant', '')})")
        timings = ", ".join(f"{k} {v:.1f} ms" for k, v in result["realtime_ms"].items())
        if timings:
            timings += f" ({result['realtime_triangles']} triangles after tessellation)"
        print(f"{result['name']}: {result['triangles']} triangles from {result['source']}{reference}"
              + (f"; realtime {timings}" if timings else "") + f"; images in renders/{result['name']}/")
        if "variant_note" in result:
            print(f"note: {result['variant_note']}")
    return 0


def _cmd_export(args: argparse.Namespace) -> int:
    from facerig_usd import exporters

    if args.list:
        for name in exporters.available():
            module = exporters.load(name)
            print(f"{name:8} {module.DESCRIPTION}")
        return 0
    if not args.actor or not args.to or not args.output:
        raise FaceRigError("export needs ACTOR, --to TARGET and -o OUT (or --list)")
    options = exporters.ExportOptions(take=args.take, all_takes=args.all_takes, animation=not args.no_animation,
                                      overwrite=args.overwrite, ascii=args.ascii, textures=not args.no_textures,
                                      interpolation=args.interpolation, sparse=args.sparse)
    with _outside(args):
        report = exporters.export(args.actor, args.to, args.output, options)
    if args.json:
        print(json.dumps(report.as_dict(), indent=2))
        return 0
    if args.quiet:
        return 0
    take = f", take '{report.take}' ({report.frames} frames)" if report.take else ", rest pose"
    print(f"{args.to}: {report.targets} blendshapes{take}, {report.bytes / 2**20:.1f} MiB in {report.seconds:.1f} s")
    for output in report.outputs:
        print(f"  wrote {output}")
    for note in report.notes:
        print(f"  note: {note}")
    return 0


def _stage_settings(assignments: list[str]) -> dict:
    """``--set STAGE.FIELD=VALUE`` into each stage's settings dataclass (VALUE as JSON, else as text)."""
    import dataclasses

    from facerig_usd.pipeline import stage_spec

    changes: dict[str, dict] = {}
    for text in assignments:
        key, equals, value = text.partition("=")
        stage, dot, name = key.partition(".")
        if not equals or not dot:
            raise FaceRigError(f"--set {text}: give STAGE.FIELD=VALUE, such as maps.size=1024")
        spec = stage_spec(stage)
        if spec.settings is None:
            raise FaceRigError(f"--set {text}: stage '{stage}' has no settings")
        try:
            parsed = json.loads(value)
        except ValueError:
            parsed = value
        changes.setdefault(stage, {})[name] = tuple(parsed) if isinstance(parsed, list) else parsed
    out = {}
    for stage, fields in changes.items():
        kind = stage_spec(stage).settings_class()
        known = {f.name for f in dataclasses.fields(kind)}
        unknown = sorted(set(fields) - known)
        if unknown:
            raise FaceRigError(f"--set {stage}.{unknown[0]}: {kind.__name__} has no such field (its fields: "
                               f"{', '.join(sorted(known))})")
        try:
            out[stage] = kind(**fields)
        except (TypeError, ValueError) as exc:
            raise FaceRigError(f"--set {stage}: {exc}") from None
    return out


def _build_options(args: argparse.Namespace):
    from facerig_usd.build import BuildOptions

    return BuildOptions(from_stage=args.from_stage, until=args.until, scans=tuple(args.scans or ()),
                        takes=tuple(args.takes or ()), jobs=args.jobs, force=tuple(args.force or ()),
                        exports=tuple(args.export) if args.export is not None else BuildOptions().exports,
                        settings=_stage_settings(args.set or []), scheduler=args.scheduler,
                        dask_local=args.dask_local)


def _print_build(report, args: argparse.Namespace) -> int:
    if args.json:
        print(json.dumps(report.as_dict(), indent=2, default=str))
    else:
        print(report.table())
        for problem in report.problems:
            print(f"facerig: error: {problem}", file=sys.stderr)
    return 1 if report.problems else 0


def _cmd_build(args: argparse.Namespace) -> int:
    from facerig_usd.build import build

    options = _build_options(args)
    with _outside(args), _progress(args) as progress:
        report = build(args.session, args.output, options, progress=progress)
    return _print_build(report, args)


def _cmd_status(args: argparse.Namespace) -> int:
    from facerig_usd.build import status

    with _outside(args):
        states = status(args.actor)
    if args.json:
        print(json.dumps([s.as_dict() for s in states], indent=2))
        return 0
    width = max([len(s.path) for s in states] + [10])
    for s in states:
        print(f"{s.stage:<9} {s.path:<{width}} {'current' if s.current else 'stale':<8} {s.why}".rstrip())
    stale = sum(not s.current for s in states)
    print(f"{args.actor}: {len(states) - stale} current, {stale} stale" + ("" if not stale else
          " (facerig build remakes them)"))
    return 0


def _cmd_report(args: argparse.Namespace) -> int:
    from facerig_usd.report import write_report

    with _outside(args), _progress(args) as progress:
        print(write_report(args.actor, size=args.size, progress=progress))
    return 0


def _cmd_demo(args: argparse.Namespace) -> int:
    from facerig_usd.build import BuildOptions, build
    from facerig_usd.samples.make import make_session

    out = Path(args.out)
    with _progress(args) as progress:
        session = out / "session"
        if not (session / "session.json").is_file():
            progress.note(f"making the embedded procedural sample in {session}")
            make_session(session, source="procedural", overwrite=True, progress=progress.note)
        report = build(session, out / "actor", BuildOptions(jobs=args.jobs), progress=progress)
    code = _print_build(report, args)
    actor = (out / "actor").resolve()
    print(f"stage:   {actor / 'actor.usda'}")
    if (actor / "report" / "index.html").is_file():
        print(f"report:  {actor / 'report' / 'index.html'}")
    for export in sorted((actor / "exports").glob("*")) if (actor / "exports").is_dir() else []:
        print(f"export:  {export}")
    return code


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="facerig",
        description="facerig-usd: turn a facial capture session into a realtime facial rig stored as USD. "
                    "An actor is a folder with a root actor.usda that composes one layer per pipeline stage.")
    parser.add_argument("--version", action="version", version=f"facerig-usd {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    outside = argparse.ArgumentParser(add_help=False)
    outside.add_argument("--allow-outside", action="store_true",
                         help="read layers and files outside the actor folder and its capture session (refused "
                              "by default)")
    quiet = argparse.ArgumentParser(add_help=False)
    quiet.add_argument("-q", "--quiet", action="store_true", help="no progress on stderr")

    from facerig_usd.pipeline import BUILD_STAGES

    build_options = argparse.ArgumentParser(add_help=False)
    build_options.add_argument("--from", dest="from_stage", choices=BUILD_STAGES, metavar="STAGE",
                               help="start at this stage, taking the earlier ones as they are")
    build_options.add_argument("--until", choices=BUILD_STAGES, metavar="STAGE", help="stop after this stage")
    build_options.add_argument("--scans", nargs="+", metavar="SCAN", help="only these scans' parts")
    build_options.add_argument("--takes", nargs="+", metavar="TAKE", help="only these takes' solves")
    build_options.add_argument("--jobs", type=_finite(int, 1), default=None,
                               help="scans aligned at once, each in a process of its own (default: as many as the "
                                    "cores and memory allow)")
    build_options.add_argument("--force", nargs="+", choices=BUILD_STAGES, metavar="STAGE",
                               help="redo every part of these stages, current or not")
    build_options.add_argument("--export", nargs="*", metavar="TARGET",
                               help="export targets written to ACTOR/exports/ (default: usd gltf; none: --export)")
    build_options.add_argument("--set", action="append", metavar="STAGE.FIELD=VALUE",
                               help="one setting of a stage's settings, such as maps.size=1024 (repeatable; "
                                    "VALUE as JSON)")
    build_options.add_argument("--scheduler", metavar="tcp://HOST:PORT",
                               help="make the scans' alignments and maps (after the neutral's) on this running "
                                    "dask.distributed cluster, whose workers share the actor folder")
    build_options.add_argument("--dask-local", type=_finite(int, 1), metavar="N",
                               help="start a local dask cluster of N worker processes for them")
    build_options.add_argument("--json", action="store_true", help="print the build's summary as JSON")
    stages_text = "; ".join(f"{spec.name}: {spec.summary}" for spec in STAGES)
    build_cmd = sub.add_parser(
        "build", parents=[outside, quiet, build_options],
        help="run the whole pipeline on a capture session, redoing only what changed",
        description=f"Run the stages in order ({stages_text}; then validate, with the image diffs of the render, "
                    "and export). Each scan's and take's part is compared with the provenance its layer records "
                    "(its inputs' sha256, its settings, the version) and only what is not current runs: change "
                    "one scan and that scan and what depends on it are redone, one take and only its solve and "
                    "the render, the rig and everything. A scan that fails is named and the others finish (exit "
                    "1; a rerun retries it). A build killed at any point is finished by a rerun. The summary "
                    "(time, peak memory, parts made and current, figures) is also in ACTOR/build.json, the "
                    "log in ACTOR/build.log.")
    build_cmd.add_argument("session", type=Path, help="the capture session folder or its session.json")
    build_cmd.add_argument("-o", "--output", type=Path, required=True, help="the actor folder (made or updated)")
    build_cmd.set_defaults(run=_cmd_build)

    status_cmd = sub.add_parser(
        "status", parents=[outside], help="which layers of an actor are current and why the others are not",
        description="Per stage and part (scan, take), whether its layer is current (made from its inputs as they "
                    "are now, with the default settings, by this version) or stale, and why: which input changed. "
                    "A part whose input is stale is stale too. Runs nothing.")
    status_cmd.add_argument("actor", type=Path, help="the actor folder")
    status_cmd.add_argument("--json", action="store_true", help="print the states as JSON")
    status_cmd.set_defaults(run=_cmd_status)

    report = sub.add_parser(
        "report", parents=[outside, quiet], help="write the actor's report page (report/index.html)",
        description="Write ACTOR/report/index.html, a static page with its pictures beside it: the last build's "
                    "summary, the scans, each aligned shape coloured by its distance to the scan, the maps, the PCA "
                    "textures and the memory table, the solved weight curves per take and region, the render "
                    "sheets and the validation findings. facerig build writes it as its last step.")
    report.add_argument("actor", type=Path, help="the actor folder")
    report.add_argument("--size", type=_finite(int, 64), default=256, help="pixel size of each picture (default 256)")
    report.set_defaults(run=_cmd_report)

    demo = sub.add_parser(
        "demo", parents=[quiet],
        help="make the embedded procedural sample and build it",
        description="Make the embedded procedural capture session in DIR/session (kept when it is there) and run "
                    "facerig build on it into DIR/actor; prints where the stage, the report and the exports are.")
    demo.add_argument("--out", type=Path, default=Path("demo"), help="the folder (default demo/)")
    demo.add_argument("--jobs", type=_finite(int, 1), default=None, help="scans aligned at once")
    demo.add_argument("--json", action="store_true", help="print the build's summary as JSON")
    demo.set_defaults(run=_cmd_demo)

    validate = sub.add_parser(
        "validate", parents=[outside], help="check an actor stage against OpenUSD's validators and the FaceRig rules",
        description="Run every registered OpenUSD validator and the FaceRig rules (faceRig:*) on a stage. Prints "
                    "each finding as SEVERITY id prim-path message. Exit status: 0 valid (warnings allowed), "
                    "1 errors found, 2 the stage could not be opened.")
    validate.add_argument("stage", nargs="?", help="actor folder or .usd/.usda/.usdc file")
    validate.add_argument("--list-rules", action="store_true",
                          help="print the FaceRig rules, each with what it checks, and exit")
    validate.add_argument("--strict", action="store_true",
                          help="count warnings as errors (exit 1 on any), as usdchecker --strict does")
    validate.add_argument("--json", action="store_true", help="print one JSON object for machines")
    validate.add_argument("--facerig-only", action="store_true", help="run only the FaceRig rules")
    validate.add_argument("--render", action="store_true",
                          help="also compare every frame facerig render wrote: each realtime approximation against "
                               "the Mitsuba reference inside the skin mask (FLIP, PSNR, CIEDE2000 mean and p95), "
                               "with a sheet renders/<frame>/sheet_<approximation>.png (reference | realtime | FLIP)")
    validate.add_argument("--frame", type=_finite(float), help="with --render: only this frame")
    validate.add_argument("--max-flip", type=_finite(float, 0.0),
                          help="with --render: exit 1 when an approximation's mean FLIP is above this")
    validate.set_defaults(run=_cmd_validate)

    info = sub.add_parser("info", parents=[outside], help="summarise an actor: scans, shapes, regions, PCA bases, takes",
                          description="Print a short human summary of an actor stage (payloads stay unloaded).")
    info.add_argument("stage", help="actor folder or .usd/.usda/.usdc file")
    info.add_argument("--json", action="store_true", help="print the summary as JSON")
    info.set_defaults(run=_cmd_info)

    samples = sub.add_parser("samples", help="synthetic capture sessions with ground truth")
    samples_sub = samples.add_subparsers(dest="samples_command", required=True, metavar="SAMPLES_COMMAND")
    make = samples_sub.add_parser(
        "make", parents=[quiet], help="write a synthetic capture session and its truth/ folder",
        description="Write a capture session (session.json, rig/, scans/, mocap/) made from a procedural head or "
                    "the ICT-FaceKit face, plus truth/ with the true rig points, UV map and weights.")
    make.add_argument("--source", choices=("procedural", "ict"), default="procedural")
    make.add_argument("--ict-dir", type=Path, default=None,
                      help="ICT-FaceKit folder for --source ict (default: $FACERIG_ICT_DIR)")
    make.add_argument("--scans", type=_finite(int, 1), default=6,
                      help="number of scans, the neutral included (default 6)")
    make.add_argument("--scan-faces", type=_finite(int, 100), default=50_000,
                      help="triangles per scan, at least (default 50000)")
    make.add_argument("--texture-size", type=_finite(int, 16), default=512,
                      help="scan texture resolution (default 512)")
    make.add_argument("--takes", type=_finite(int, 0), default=1, help="mocap takes (default 1)")
    make.add_argument("--frames", type=_finite(int, 1), default=120, help="frames per take (default 120)")
    make.add_argument("--noise-mm", type=_finite(float, 0.0), default=0.05, help="scan noise in mm (default 0.05)")
    make.add_argument("--seed", type=_finite(int, 0), default=0)
    real = make.add_argument_group(
        "realism", "how far the capture departs from the rig; 'honest' (the default for --source ict): dots "
                   "0.3-1.0 mm off their marker vertex with radii 1.2-1.8 mm (the manifest says 1.5), skull dots "
                   "sliding up to 0.3 mm, any scan pose, 0.1 mm of skin detail in the geometry, exposure and white "
                   "balance 25% apart; 'ideal' (the default for procedural): none of it. Each option below "
                   "overrides one part.")
    real.add_argument("--realism", choices=("honest", "ideal"), default=None)
    real.add_argument("--dot-offset-mm", type=_finite(float, 0.0), nargs=2, metavar=("LO", "HI"), default=None)
    real.add_argument("--dot-radius-mm", type=_finite(float, 0.0, above=True), nargs=2, metavar=("LO", "HI"),
                      default=None)
    real.add_argument("--skull-slide-mm", type=_finite(float, 0.0), default=None)
    real.add_argument("--pose", choices=("near", "any"), default=None)
    real.add_argument("--detail-mm", type=_finite(float, 0.0), default=None)
    real.add_argument("--exposure", type=_finite(float, 0.0), default=None,
                      help="spread of each scan's exposure gain (white balance a third of it)")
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
        "ingest", parents=[outside, quiet], help="turn a capture session into an actor stage",
        description="Read session.json and write an actor folder: the rig layer (base mesh, regions, marker sites), "
                    "the ingest layer (scans as payloads, mocap markers). Every file is checked before anything is "
                    "written; a bad rig, take or neutral scan writes nothing (exit 2). Another scan that cannot be "
                    "read is reported and left out; the exit status is then 1. The output folder must be new, "
                    "empty, or an actor (with --overwrite).")
    ingest.add_argument("session", type=Path, help="session folder or its session.json")
    ingest.add_argument("-o", "--output", type=Path, required=True, help="actor folder to write")
    ingest.add_argument("--overwrite", action="store_true",
                        help="replace an existing actor's ingest and rig layers, or what a killed ingest left")
    ingest.add_argument("--json", action="store_true", help="print what was ingested as JSON")
    ingest.set_defaults(run=_cmd_ingest)

    align = sub.add_parser(
        "align", parents=[outside, quiet], help="fit the base mesh to every scan and write the aligned shapes and blendshapes",
        description="Find each scan's locators (its painted dots, centred on its surface, or the manifest's "
                    "marker positions) and label them, pre-align it rigidly, then loop SolveForLocators / "
                    "LockToScan (and scan the mesh does not reach pulling the mesh that did not lock) / "
                    "RelaxMesh; the neutral first, then every "
                    "other scan refined by the optical flow of its texture (projected into the rig's UVs) to the "
                    "neutral's, its unlabelled sites given the dots at their refined places, the loop and the "
                    "refinement run again from there (twice in all, up to four times while each pass labels more "
                    "sites), then the skin that texture flow left far off moved by the flow between the neutral "
                    "and the scan as one camera in front of the face sees them, and its rigid pose re-fitted on "
                    "the skull. Writes layers/align/<scan>.usda "
                    "per scan and layers/shapes.usda (joint rig, blendshapes). A scan that fails is reported and "
                    "the others still aligned; the exit status is then 1.")
    align.add_argument("actor", type=Path, help="actor folder")
    align.add_argument("--scans", nargs="+", metavar="SCAN", help="align only these scans (default: all)")
    align.add_argument("--dot-radius", type=_finite(float, 0.0, above=True), default=None,
                       help="radius of the painted dots in stage units (default: the manifest's rig.dot_radius, "
                            "else 1.5 mm)")
    align.add_argument("--json", action="store_true",
                       help="print each scan's result (labels, distance to the scan in mm, flow) as JSON")
    align.add_argument("--no-texture", action="store_true",
                       help="geometry and dots only: skip the texture-flow refinement (faster, less accurate)")
    align.add_argument("--flow", choices=("neutral", "neighbours"), default=None,
                       help="whom each expression's texture flows to: the neutral (the default), or then, once "
                            "every scan is aligned, the talk's three rounds of flow to its 5 nearest scans by "
                            "curvature and the neutral, each vertex moved by the median")
    align.add_argument("--eye-contact", type=_finite(float, 0.0), default=None, metavar="DISTANCE",
                       help="keep the rig's skin within DISTANCE (stage units) of its eyeballs sliding on them: the "
                            "eyelids rest on the globe (default 0, off; 2 mm improves most expressions' eyelids "
                            "but folds a browsUp's upper lid: benchmarks/RESULTS.md)")
    align.add_argument("--no-camera-flow", action="store_true",
                       help="skip the camera's flow: the neutral's and each expression's scan as one camera in front "
                            "of the face sees them, which moves the skin the texture flow left over three pixels off "
                            "(a browsUp's upper lid dragged up by the brows' dots)")
    align.add_argument("--cameras-around", type=_finite(int, 0), default=None, metavar="N",
                       help="N more cameras for the camera's flow, turned 35 degrees from the front one, evenly "
                            "round it: they see the skin the front one sees edge-on (under the brows). Each costs "
                            "as much time as the front one (default 0: benchmarks/HISTORY.md)")
    align.add_argument("--jobs", type=_finite(int, 1), default=None, metavar="N",
                       help="align N scans at once after the neutral, each in a process of its own (default: one "
                            "a core, as many as the free memory holds at 3 GB each; 1: one after the other in "
                            "this process). The shapes come out the same whatever N")
    align.set_defaults(run=_cmd_align)

    regions = sub.add_parser(
        "regions", parents=[outside], help="make smooth face regions from the marker sites, for a rig without painted regions",
        description="Cluster the marker sites into regions and give every vertex smooth weights that sum to one; "
                    "writes layers/regions.usda.")
    regions.add_argument("actor", type=Path, help="actor folder")
    regions.add_argument("--count", type=_finite(int, 1), default=8,
                         help="number of regions (default 8, as in the talk; at most the marker sites)")
    regions.add_argument("--replace", action="store_true", help="replace the rig's own regions")
    regions.set_defaults(run=_cmd_regions)

    maps = sub.add_parser(
        "maps", parents=[outside, quiet], help="bake each aligned scan's maps in the rig's UVs: diffuse, normal, AO, curvature, SH-AO",
        description="For every aligned scan, the neutral first: the scan texture projected through the aligned "
                    "mesh into the rig's UV layout, decoded to linear, the capture's lighting divided out (order-2 "
                    "SH of the scan's normals, fitted robustly), exposure matched to the neutral, and what the scan "
                    "does not see filled from the neutral (a coverage map says where); tangent-space normals "
                    "(MikkTSpace) of the scan's detail against the aligned mesh; ambient occlusion and mean "
                    "curvature on the scan surface; the aligned shape's per-vertex SH ambient occlusion. Writes "
                    "EXRs under textures/maps/<scan>/ (one per UDIM tile where the layout spans several), the "
                    "maps also cut from the face's centre at the crop size, and layers/maps/<scan>.usda. A scan "
                    "that cannot be mapped is named and the others still made; the exit status is then 1.")
    maps.add_argument("actor", type=Path, help="actor folder")
    maps.add_argument("--scans", nargs="+", metavar="SCAN", help="only these scans (default: all aligned)")
    maps.add_argument("--size", type=_finite(int, 16), default=2048, help="texels a side (default 2048)")
    maps.add_argument("--crop-size", type=_finite(int, 16), default=None,
                      help="texels a side of the maps cut from the face's centre (default half of --size)")
    maps.add_argument("--ao-size", type=_finite(int, 16), default=512,
                      help="texels a side AO is ray traced at before it is upsampled (default 512)")
    maps.add_argument("--ao-rays", type=_finite(int, 1), default=64, help="rays per AO texel (default 64)")
    maps.add_argument("--no-delight", action="store_true", help="keep the capture's lighting in the diffuse")
    maps.add_argument("--no-diffuse-detail", action="store_true",
                      help="normals from the scan's geometry only; by default the detail finer than the scan's "
                           "edges (pores) is added from the diffuse, by a gain fitted on the scan's own vertices, "
                           "where the diffuse follows the relief (the fitted gain is in the layer)")
    maps.add_argument("--json", action="store_true", help="print each scan's maps and statistics as JSON")
    maps.set_defaults(run=_cmd_maps)

    compress = sub.add_parser(
        "compress", parents=[outside, quiet], help="regional PCA of the map sets into BC7 textures, with the memory table",
        description="The talk's Step 2: every scan's diffuse, normal and AO maps (from `facerig maps`) as offsets "
                    "from the neutral, in the zoom window cut from the face's centre; per channel a PCA of the "
                    "rows (shape x colour channel), the components quantised per component, four to an RGBA "
                    "texture, BC7 (DDS, full mips); each shape's least-squares weights per region (the rig's "
                    "region masks, rasterized); regular maps of the neutral (diffuse in sRGB; normal with the AO "
                    "in alpha). Writes textures/compress/ and layers/compress.usda, and prints the memory table "
                    "against the talk's 8.7 MB. Nothing is written when a map is missing, of another size or "
                    "channel count, or holds a NaN.")
    compress.add_argument("actor", type=Path, help="actor folder")
    compress.add_argument("--components", type=_finite(int, 1), default=None,
                          help="components of every channel (default 12, the talk's; lowered to the rows there "
                               "are when not given)")
    for key in ("diffuse", "normal", "ao"):
        compress.add_argument(f"--{key}-components", type=_finite(int, 1), default=None,
                              help=f"components of the {key} basis (overrides --components)")
    compress.add_argument("--base-size", type=_finite(int, 4), default=1024,
                          help="texels a side of the regular (whole UV) maps (default 1024)")
    compress.add_argument("--diffuse-size", type=_finite(int, 4), default=1024,
                          help="texels a side of the zoomed diffuse components (default 1024)")
    compress.add_argument("--normal-size", type=_finite(int, 4), default=512,
                          help="texels a side of the zoomed normal and AO components (default 512)")
    compress.add_argument("--mask-size", type=_finite(int, 4), default=64,
                          help="texels a side of the region masks over the zoom window (default 64: the talk's "
                               "budget leaves them 35 KB)")
    from facerig_usd.compress.pca import REGIONAL_METHODS

    compress.add_argument("--regional", choices=REGIONAL_METHODS, default=REGIONAL_METHODS[0],
                          help="how each shape's region weights are fitted: all regions together for the least "
                               "error (joint, the default), or each under its own mask (localized); "
                               "benchmarks/RESULTS.md compares them")
    compress.add_argument("--json", action="store_true", help="print the statistics and the memory table as JSON")
    compress.set_defaults(run=_cmd_compress)

    eyes = sub.add_parser(
        "eyes", parents=[outside, quiet],
        help="bake the eyes' AO per shape in lat-long space, PCA it, drive it by the eyelid joints",
        description="The talk's Eyes slides: for every aligned shape, the ambient occlusion of each eyeball (the "
                    "sphere ingest fitted to the session's rig.eyes) under that shape's lids, in lat-long space "
                    "around the eye; a PCA of those maps about the neutral's; and the ridge-regression linear map "
                    "from the Y offsets of the joints around each eye to the PCA weights, so a frame's eye AO "
                    "follows its eyelid joints. Writes textures/eyes/ and layers/eyes.usda (/Actor/Eyes/AO); "
                    "skipped when current. Needs `facerig align`.")
    eyes.add_argument("actor", type=Path, help="actor folder")
    eyes.add_argument("--size", type=_finite(int, 8), default=128,
                      help="lat-long texels across one eye (the height is half; default 128)")
    eyes.add_argument("--rays", type=_finite(int, 1), default=64, help="AO rays per texel (default 64)")
    eyes.add_argument("--components", type=_finite(int, 1), default=12,
                      help="PCA components kept (default 12, the talk's; fewer where the shapes give fewer)")
    eyes.add_argument("--joints-per-eye", type=_finite(int, 1), default=6,
                      help="joints nearest each eye's rim whose Y drives the AO (default 6)")
    eyes.add_argument("--force", action="store_true", help="make it again even when current")
    eyes.add_argument("--json", action="store_true", help="print what was made as JSON")
    eyes.set_defaults(run=_cmd_eyes)

    edit = sub.add_parser(
        "edit", parents=[outside, quiet],
        help="art direction: sculpt the neutral once, every expression follows (deformation transfer)",
        description="The talk's conclusions: 'Art director wants a smaller nose, don't want to resculpt 70 "
                    "expressions'. `facerig edit neutral ACTOR MESH` keeps MESH (an OBJ, PLY or USD mesh with the "
                    "rig's vertices in the rig's order and its faces, in the actor's units: a sculpt of the rig "
                    "mesh exported from a DCC) as the actor's neutral, in edits/neutral.usdc, and carries every "
                    "blendshape onto it by deformation transfer (Sumner and Popovic 2004): each shape keeps its "
                    "own deformation, so a smaller nose is smaller in every expression and a jaw still opens about "
                    "its hinge. Writes layers/edit.usda, stronger than the shapes layer: the rig mesh, every "
                    "blendshape's offsets and joint offsets, the skeleton's rest pose. The scans and their "
                    "alignments do not change; what reads the shapes is stale and `facerig build` redoes it (and "
                    "redoes the transfer when the alignment under it changes). Without MESH: the transfer again "
                    "from the kept sculpt. benchmarks/bench_edit.py measures it against a known truth.")
    edit.add_argument("what", choices=("neutral",), help="what is edited (the neutral)")
    edit.add_argument("actor", type=Path, help="actor folder")
    edit.add_argument("mesh", type=Path, nargs="?", default=None,
                      help="the sculpted neutral (OBJ, PLY, USD); none: carry the kept sculpt again")
    edit.add_argument("--prim", default=None,
                      help="the mesh prim in a USD file (default: the one with the rig's point count)")
    edit.add_argument("--scale", type=_finite(float, 0, above=True), default=1.0,
                      help="multiply the mesh's points by this (a sculpt exported in other units; default 1; a USD "
                           "file's metersPerUnit is applied by itself)")
    edit.add_argument("--frames", choices=("global", "local"), default="global",
                      help="the frames each expression's deformation is carried in: the edit's rigid motion "
                           "(global, the default: a local sculpt leaves a jaw's rotation as it was) or each "
                           "triangle's rotation under the edit (local); benchmarks/RESULTS.md compares them")
    edit.add_argument("--anchor-mm", type=_finite(float, 0), default=0.01,
                      help="vertices no expression moves further than this are held where the edit puts them "
                           "(default 0.01 mm)")
    edit.add_argument("--remove", action="store_true", help="take the edit out of the actor")
    edit.add_argument("--force", action="store_true", help="carry the kept sculpt again even when current")
    edit.add_argument("--json", action="store_true", help="print what was made as JSON")
    edit.set_defaults(run=_cmd_edit)

    fixes = sub.add_parser(
        "fixes", help="list the artists' fix layers, what each overrides, and which are stale; make or stamp one",
        description="Artists' fix-up layers live in ACTOR/layers/fixes/<name>.usda, the strongest layers of the "
                    "actor (a later name is stronger). Open actor.usda in a DCC with a fix layer as the edit "
                    "target and override a blendshape's offsets (the lips, say); facerig build never writes them "
                    "and keeps them on every rerun. A fix records the shapes under it when it is made; when a new "
                    "alignment or an edit of the neutral changes a shape it overrides, it is stale (listed here, "
                    "and a warning of facerig validate). A rig of another topology is refused while a fix "
                    "records the old one.")
    fixes.add_argument("actor", type=Path, help="actor folder")
    fixes.add_argument("--new", metavar="NAME", help="make layers/fixes/NAME.usda (empty) and compose it")
    fixes.add_argument("--note", help="with --new: what the fix is for (kept in the layer)")
    fixes.add_argument("--stamp", metavar="NAME",
                       help="accept the shapes under fix NAME as they are now (after looking at what changed)")
    fixes.add_argument("--strict", action="store_true", help="exit 1 when a fix is stale")
    fixes.add_argument("--json", action="store_true", help="print the fixes as JSON")
    fixes.set_defaults(run=_cmd_fixes)

    teeth = sub.add_parser(
        "teeth", parents=[outside, quiet],
        help="bake the teeth's AO from a light in front per shape, PCA it, drive it by the mouth joints",
        description="The talk's Teeth slides (\"AO based on light source in front\", \"Drive with Y of mouth "
                    "joints\"): for every aligned shape, with the lower teeth where that scan's jaw puts them "
                    "(the session's lower_teeth), how much of a disc light in front of the face reaches each "
                    "vertex of the teeth past the lips; a PCA of those per-vertex maps about the neutral's; and "
                    "the ridge-regression linear map from the Y offsets of the joints nearest the incisors to the "
                    "PCA weights. Writes layers/teeth.usda (/Actor/Teeth/AO, stored per vertex); skipped when "
                    "current. Needs `facerig align` and the session's rig.teeth.")
    teeth.add_argument("actor", type=Path, help="actor folder")
    teeth.add_argument("--rays", type=_finite(int, 1), default=64, help="rays per vertex (default 64)")
    teeth.add_argument("--cone-degrees", type=_finite(float, 0.0, above=True), default=30.0,
                       help="half angle of the light in front, degrees (default 30)")
    teeth.add_argument("--front", type=_finite(float), nargs=3, default=(0.0, 0.0, 1.0), metavar=("X", "Y", "Z"),
                       help="the direction the face looks in the rig's frame (default 0 0 1)")
    teeth.add_argument("--components", type=_finite(int, 1), default=12,
                       help="PCA components kept (default 12, the talk's; fewer where the shapes give fewer)")
    teeth.add_argument("--joints", type=_finite(int, 1), default=8,
                       help="joints nearest the incisors whose Y drives the AO (default 8)")
    teeth.add_argument("--reach", type=_finite(float, 0.0, above=True), default=30.0,
                       help="how far from the incisors a driving joint may be, stage units (default 30)")
    teeth.add_argument("--force", action="store_true", help="make it again even when current")
    teeth.add_argument("--json", action="store_true", help="print what was made as JSON")
    teeth.set_defaults(run=_cmd_teeth)

    solve = sub.add_parser(
        "solve", parents=[outside, quiet], help="drive the rig with the mocap takes: blendshape weights per region by NNLS",
        description="The talk's Part 3: per frame the head's rigid motion found on the rigid markers and taken out "
                    "(robustly), short gaps filled, every marker's offset from the rig's rest in 6 channels "
                    "[+x,-x,+y,-y,+z,-z], and per region the non-negative weights of the shapes (defined by their "
                    "joint offsets) that best make it, at most --weight-max. Writes layers/regional.usda (each "
                    "blendshape split by the region weights) and layers/solve/<take>.usda per take: a UsdSkel "
                    "SkelAnimation (head motion, joint trajectories, regional blendShapeWeights), the solver's "
                    "settings and residuals, and per-region PCA texture weights when the actor is compressed. A "
                    "take recorded at a multiple of the stage's rate is decimated, at a fraction of it "
                    "interpolated. A take that cannot be solved is named and the others solved; the exit status "
                    "is then 1. Takes whose inputs and settings did not change are skipped.")
    solve.add_argument("actor", type=Path, help="actor folder")
    solve.add_argument("--takes", nargs="+", metavar="TAKE", help="solve only these takes (default: all)")
    from facerig_usd.solve.take import CHANNEL_MODES, METHODS

    solve.add_argument("--channels", choices=CHANNEL_MODES, default=CHANNEL_MODES[0],
                       help="joint offsets as plain xyz (threeChannel, the default), or as 6 one-sided channels "
                            "per joint so that opposing shapes cannot cancel (sixChannel, the talk's Case 4; it "
                            "misfits a face whose active shapes push a joint opposite ways: benchmarks/RESULTS.md "
                            "compares them)")
    solve.add_argument("--method", choices=METHODS, default=METHODS[0],
                       help="nnls: non-negative least squares clamped at --weight-max (the talk's); "
                            "boundedLeastSquares: the bound inside the solve; leastSquares: unconstrained, then "
                            "clamped (for comparison)")
    solve.add_argument("--weight-max", type=_finite(float, 0.0, above=True), default=1.0,
                       help="largest blendshape weight (default 1)")
    solve.add_argument("--exclude", nargs="+", metavar="SHAPE",
                       help="blendshapes left out of the solve (their weights stay 0)")
    solve.add_argument("--min-marker-share", type=_finite(float, 0.0), default=0.25, metavar="SHARE",
                       help="also leave out a shape whose marker sites hold less than SHARE of its motion's "
                            "energy there and at the joint sites without a dot (eyelid shapes, whose motion is on "
                            "the eyelid margins: the talk's "
                            "\"ignore blendshapes for eyelids, just use joint animation\"; default 0.25; 0: none)")
    solve.add_argument("--trust-inferred-offsets", action="store_true",
                       help="solve with every marker site alike; by default a site where some shape's offset was "
                            "only inferred by the alignment (no dot labelled and no scan surface there on that "
                            "shape's scan, as past a scan's border) is left out, unless its region has no better "
                            "one (the shapes layer's faceRig:shape:jointConfidence)")
    solve.add_argument("--region-prior", type=_finite(float, 0.0), default=0.1, metavar="STRENGTH",
                       help="solve the whole face first and draw each region's weights towards it, a shape's "
                            "whole-face weight counting STRENGTH times its own motion on the region's markers "
                            "(default 0.1); 0: the talk's independent regions, which fit a region's few markers' "
                            "noise (benchmarks/RESULTS.md)")
    solve.add_argument("--max-gap", type=_finite(int, 0), default=10,
                       help="fill gaps in a marker's trajectory up to this many take frames (default 10); longer "
                            "ones leave the marker out of those frames")
    solve.add_argument("--joint-animation", nargs="+", type=Path, metavar="FILE",
                       help="also solve these USD files' SkelAnimations of the rig's joints (head, head/<marker "
                            "site>), animated elsewhere, each a take named after its file; SkelAnimations "
                            "composed under /Actor/Mocap are solved as takes anyway")
    solve.add_argument("--force", action="store_true", help="solve takes again even when nothing changed")
    solve.add_argument("--json", action="store_true", help="print each take's result as JSON")
    solve.set_defaults(run=_cmd_solve)

    from facerig_usd.render.realtime import APPROXIMATIONS
    from facerig_usd.render.reference import BOUNDARIES

    render = sub.add_parser(
        "render", parents=[outside, quiet], help="render a frame by the Mitsuba reference and the realtime shaders",
        description="The talk's Part 4. One frame (default: the aligned neutral at rest; --frame: the rig at "
                    "that time code of the take bound to its skeleton) with the neutral's maps, the camera and "
                    "the four lights of /Actor/Render (made in front of the face and written when absent): the "
                    "Mitsuba 3 reference (brute-force subsurface scattering of skin1; cached by its inputs' "
                    "hashes) and the project's GLSL shaders on a headless OpenGL 4.5 context, one image per "
                    "approximation. Writes renders/<frame>/*.exr (linear RGBA) and layers/render/<frame>.usda. "
                    "Compare them with facerig validate --render.")
    render.add_argument("actor", type=Path, help="actor folder")
    render.add_argument("--frame", type=_finite(float), help="time code to render (default: the neutral at rest)")
    render.add_argument("--reference", action="store_true", help="render the reference (default: both)")
    render.add_argument("--realtime", action="store_true", help="render the realtime images (default: both)")
    render.add_argument("--spp", type=_finite(int, 1), default=256,
                        help="reference samples per pixel (default 256, where the skin patch's noise floor is below "
                             "the approximations' spread)")
    render.add_argument("--seed", type=_finite(int, 0), default=0, help="reference sampler seed (default 0)")
    render.add_argument("--size", type=_finite(int, 8), nargs=2, default=(256, 256), metavar=("W", "H"),
                        help="image size in pixels (default 256 256)")
    render.add_argument("--sky", type=_finite(float, 0.0), nargs=3, default=None, metavar=("R", "G", "B"),
                        help="a uniform environment of this radiance around the head, in both renderers (written as "
                             "the UsdLux.DomeLight /Actor/Render/Lights/Sky; default: the stage's, else none; "
                             "0 0 0 removes it): the light ambient occlusion is made for")
    render.add_argument("--boundary", choices=BOUNDARIES, default=BOUNDARIES[0],
                        help="the reference's skin boundary: index_matched (default: emitter sampling in the "
                             "medium, 10x less noise), rough (GGX dielectric, IOR 1.4, its reflection taken out) "
                             "or lambert (no medium: an opaque Lambertian skin, to tell occlusion from scattering)")
    names = tuple(APPROXIMATIONS) + ("material",)
    render.add_argument("--approximations", nargs="+", choices=names, default=names, metavar="NAME",
                        help=f"realtime approximations to draw: {', '.join(names)} (default: all; material: what "
                             "/Actor/Render/SkinMaterial's FaceRigSkinShadingAPI says, the talk's one-pass blend "
                             "unless a stronger layer changes it)")
    render.add_argument("--no-shao", action="store_true",
                        help="leave the unshadowed lights unoccluded (no SH ambient occlusion)")
    from facerig_usd.render.realtime import TESSELLATION

    render.add_argument("--tessellation", choices=TESSELLATION, default="adaptive",
                        help="Phong tessellation in the realtime images: near the silhouette and the mesh's open "
                             "border only (adaptive, default), every edge, or none")
    render.add_argument("--tessellation-level", type=_finite(int, 1), default=4, metavar="N",
                        help="the most an edge is split (default 4: on the demo head adaptive level 4 puts the "
                             "silhouette where level 4 everywhere does, with 28%% of its triangles)")
    render.add_argument("--no-noise-floor", action="store_true",
                        help="render the reference at one seed only (by default also at the next, whose difference "
                             "is the noise floor validate --render prints)")
    render.add_argument("--no-patch", action="store_true",
                        help="leave out the skin patch (rendered by default: a square of skin with bumps under a "
                             "grazing light, where the approximations separate)")
    render.add_argument("--patch-size", type=_finite(int, 16), default=256,
                        help="the skin patch's image side in pixels (default 256)")
    render.add_argument("--json", action="store_true", help="print what was rendered as JSON")
    render.set_defaults(run=_cmd_render)

    export = sub.add_parser(
        "export", parents=[outside, quiet],
        help="export the rig and a solved take for DCCs and engines (usd, usdz, gltf, engine)",
        description="Export the actor's rig (the aligned neutral with its blendshapes, the skeleton, the eyes and "
                    "teeth) and one solved take. Targets: usd, one flattened UsdSkel asset a DCC opens (usdc, or "
                    "usda with --ascii; the neutral's maps as PNG in <stem>_textures/ beside it); usdz, the same "
                    "packaged for ARKit (Y up, one usdc layer, PNG only) and checked by OpenUSD's usdz and UsdSkel "
                    "validators; gltf, a glTF 2.0 binary (Y up, metres, morph targets of the shapes the take "
                    "uses, the weights and the head's motion as one animation, PNG textures); engine, a folder "
                    "with the BC7 DDS textures and region masks, mesh.glb, weights.bin (per-frame blendshape and "
                    "texture weights), the GLSL shaders with HLSL and MSL generated by glslangValidator and "
                    "spirv-cross, manifest.json with its JSON Schema, and conformance.json. An existing output is "
                    "kept unless --overwrite; an actor without a solved take (or, for engine, not compressed) is "
                    "refused with what to run, and nothing is written. Exporters are found by name under the "
                    "entry-point group facerig_usd.exporters: --list shows them.")
    export.add_argument("actor", nargs="?", type=Path, help="the actor folder (or its actor.usda)")
    export.add_argument("--to", metavar="TARGET", help="usd, usdz, gltf or engine (or any exporter --list shows)")
    export.add_argument("-o", "--output", type=Path, metavar="OUT",
                        help="the file to write (the folder, for engine); with --all-takes each take's name is "
                             "added to its stem")
    export.add_argument("--take", help="the solved take (default: the one bound to the skeleton, else the only one)")
    export.add_argument("--all-takes", action="store_true", help="usd, usdz, gltf: one file per solved take")
    export.add_argument("--no-animation", action="store_true",
                        help="usd, usdz, gltf: the rest pose and every bound blendshape, without a take")
    export.add_argument("--no-textures", action="store_true", help="leave the neutral's maps out")
    export.add_argument("--ascii", action="store_true", help="usd: write usda instead of usdc")
    export.add_argument("--interpolation", choices=("LINEAR", "STEP"), default="LINEAR",
                        help="gltf: the weights' interpolation between frames (default LINEAR)")
    export.add_argument("--sparse", action="store_true",
                        help="gltf: sparse morph target accessors (each with a zeroed bufferView) instead of dense")
    export.add_argument("--overwrite", action="store_true", help="replace an existing output")
    export.add_argument("--list", action="store_true", help="list the exporters and exit")
    export.add_argument("--json", action="store_true", help="print the export report as JSON")
    export.set_defaults(run=_cmd_export)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    run: Callable[[argparse.Namespace], int] = args.run
    try:
        return run(args)
    except FaceRigError as exc:
        print(f"facerig: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:   # a file system refusal the tools did not name themselves
        where = f"{exc.filename}: " if exc.filename else ""
        print(f"facerig: error: {where}{exc.strerror or exc}", file=sys.stderr)
        return 2
    except MemoryError:
        print("facerig: error: out of memory (an input is larger than this machine can hold)", file=sys.stderr)
        return 2
    except Exception as exc:   # a bug: one line, the traceback on request
        if os.environ.get("FACERIG_TRACEBACK"):
            raise
        print(f"facerig: internal error: {type(exc).__name__}: {exc} (a bug in facerig-usd; set "
              "FACERIG_TRACEBACK=1 to see where)", file=sys.stderr)
        return 3
    except KeyboardInterrupt:
        print("facerig: interrupted; layers already written are complete, the one in progress was not written",
              file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
