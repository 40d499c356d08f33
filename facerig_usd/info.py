"""``facerig info``: what an actor stage holds, without loading its scan payloads."""
from __future__ import annotations

from pathlib import Path

import numpy as np
from pxr import Sdf, Usd, UsdGeom, UsdSkel

from facerig_usd.stage import EDIT_SCULPT, fix_paths, layer_provenance, open_actor
from facerig_usd.actor import RENDER_FRAMES, mm_per_unit, region_instances

__all__ = ["summarize"]


def _frame_range(attr: Usd.Attribute) -> list[float] | None:
    times = attr.GetTimeSamples()
    return [times[0], times[-1]] if times else None


def _edit(actor_dir: Path) -> dict | None:
    layer = actor_dir / "layers" / "edit.usda"
    sculpt = actor_dir / EDIT_SCULPT
    if not layer.is_file():
        return None
    recorded = (layer_provenance(sculpt) or {}).get("parameters", {}) if sculpt.is_file() else {}
    return {"layer": "layers/edit.usda", "sculpt": EDIT_SCULPT, "source": recorded.get("source", "?")}


def summarize(path: str | Path) -> dict:
    """A JSON-able summary of the actor at ``path``; ``text`` holds the human version."""
    stage = open_actor(path, load_payloads=False)
    root = stage.GetDefaultPrim()
    summary: dict = {
        "stage": stage.GetRootLayer().realPath,
        "actor": root.GetAttribute("faceRig:actor").Get() if root.HasAPI("FaceRigCaptureSessionAPI") else None,
        "metersPerUnit": UsdGeom.GetStageMetersPerUnit(stage),
        "upAxis": str(UsdGeom.GetStageUpAxis(stage)),
        "timeCodesPerSecond": stage.GetTimeCodesPerSecond(),
        "layers": [], "scans": [], "aligned": [], "mapSets": [], "blendShapes": {}, "observedJoints": {}, "regions": {}, "pcaBases": [],
        "eyes": [], "teeth": [], "takes": [],
        "renders": [],
    }
    for sub in stage.GetRootLayer().subLayerPaths:
        prov = layer_provenance(Path(stage.GetRootLayer().ComputeAbsolutePath(sub))) or {}
        summary["layers"].append({"path": sub, "tool": prov.get("tool"), "version": prov.get("version")})
    for prim in stage.Traverse(Usd.TraverseInstanceProxies(Usd.PrimAllPrimsPredicate)):
        if prim.HasAPI("FaceRigScanAPI"):
            summary["scans"].append({
                "path": str(prim.GetPath()),
                "expression": prim.GetAttribute("faceRig:scan:expression").Get(),
                "neutral": bool(prim.GetAttribute("faceRig:scan:isNeutral").Get()),
                "triangles": prim.GetAttribute("faceRig:scan:triangleCount").Get(),
            })
        if prim.HasAPI("FaceRigAlignmentAPI"):
            summary["aligned"].append({"path": str(prim.GetPath()),
                                       "meanResidual": prim.GetAttribute("faceRig:alignment:meanResidual").Get()})
        if prim.HasAPI("FaceRigMapSetAPI"):
            summary["mapSets"].append({"path": str(prim.GetPath()), "size": prim.GetAttribute("faceRig:maps:size").Get(),
                                       "tiles": list(prim.GetAttribute("faceRig:maps:tiles").Get() or []),
                                       "coverage": prim.GetAttribute("faceRig:maps:coverageFraction").Get()})
        if prim.IsA(UsdGeom.Mesh):
            names = UsdSkel.BindingAPI(prim).GetBlendShapesAttr().Get()
            if names:
                summary["blendShapes"][str(prim.GetPath())] = list(names)
            if region_instances(prim):
                summary["regions"][str(prim.GetPath())] = region_instances(prim)
        if prim.HasAPI("FaceRigShapeJointsAPI") and not prim.HasAttribute("faceRig:regional:shape"):
            confidence = np.asarray(prim.GetAttribute("faceRig:shape:jointConfidence").Get() or [], float)
            if len(confidence):
                summary["observedJoints"][prim.GetName()] = {
                    "dot": int((confidence >= 1.0).sum()), "surface": int(((confidence > 0) & (confidence < 1)).sum()),
                    "inferred": int((confidence == 0).sum())}
        if prim.HasAPI("FaceRigEyeAPI"):
            summary["eyes"].append({"path": str(prim.GetPath()),
                                    "center": list(prim.GetAttribute("faceRig:eye:center").Get()),
                                    "radius": prim.GetAttribute("faceRig:eye:radius").Get(),
                                    "fitError": prim.GetAttribute("faceRig:eye:fitError").Get()})
        if prim.HasAPI("FaceRigTeethAPI"):
            summary["teeth"].append({"path": str(prim.GetPath()), "row": prim.GetAttribute("faceRig:teeth:row").Get(),
                                     "vertices": len(UsdGeom.Mesh(prim).GetPointsAttr().Get() or [])})
        if prim.GetTypeName() == "FaceRigPCABasis":
            summary["pcaBases"].append({
                "path": str(prim.GetPath()), "channel": prim.GetAttribute("channel").Get(),
                "components": prim.GetAttribute("componentCount").Get(),
                "regions": prim.GetAttribute("regionCount").Get(),
                "resolution": list(prim.GetAttribute("resolution").Get()),
                "capturedEnergy": prim.GetAttribute("capturedEnergy").Get(),
                "encoding": prim.GetAttribute("encoding").Get(),
                "shapes": len(prim.GetAttribute("shapeNames").Get() or []),
                "worstShapeError": max(prim.GetAttribute("shapeErrors").Get() or [0.0]),
                "driverJoints": list(prim.GetAttribute("driverJoints").Get() or []),
                "storage": prim.GetAttribute("storage").Get(),
                "vertices": len(prim.GetAttribute("vertexMean").Get() or []),
            })
        if prim.IsA(UsdSkel.Animation):
            entry = {"path": str(prim.GetPath()), "kind": "blendShapeWeights",
                     "frames": _frame_range(UsdSkel.Animation(prim).GetBlendShapeWeightsAttr())}
            settings = prim.GetParent().GetChild("Settings") if prim.GetParent() else None
            if settings and settings.GetTypeName() == "FaceRigSolverSettings":
                mm = mm_per_unit(stage)
                entry["solve"] = {
                    "method": settings.GetAttribute("method").Get(),
                    "channelMode": settings.GetAttribute("channelMode").Get(),
                    "resampling": settings.GetAttribute("resampling").Get(),
                    "takeFramesPerSecond": settings.GetAttribute("takeFramesPerSecond").Get(),
                    **{f"residual{key}Mm": (settings.GetAttribute(f"residual{key}").Get() or 0.0) * mm
                       for key in ("Mean", "P95", "Max")},
                    "outlierSamples": settings.GetAttribute("outlierSamples").Get(),
                    "filledSamples": settings.GetAttribute("filledSamples").Get(),
                    "excludedShapes": list(settings.GetAttribute("excludedShapes").Get() or [])}
            summary["takes"].append(entry)
        if prim.GetTypeName() == "FaceRigLocatorSet" and prim.HasAttribute("faceRig:take:framesPerSecond"):
            positions = prim.GetAttribute("positions")
            summary["takes"].append({"path": str(prim.GetPath()), "kind": "mocap",
                                     "frames": _frame_range(positions),
                                     "frameCount": positions.GetNumTimeSamples(),
                                     "framesPerSecond": prim.GetAttribute("faceRig:take:framesPerSecond").Get(),
                                     "markers": len(prim.GetAttribute("names").Get() or [])})
        if prim.GetParent() and prim.GetParent().GetPath() == Sdf.Path(RENDER_FRAMES):
            images = sorted(a.GetName().rsplit(":", 1)[1] for a in prim.GetAttributes()
                            if a.GetName().startswith("faceRig:render:realtime:"))
            summary["renders"].append({
                "frame": prim.GetName(), "source": prim.GetAttribute("faceRig:render:source").Get(),
                "reference": bool(prim.GetAttribute("faceRig:render:reference").Get()),
                "samplesPerPixel": prim.GetAttribute("faceRig:render:samplesPerPixel").Get(),
                "boundary": prim.GetAttribute("faceRig:render:boundary").Get(), "realtime": images})
        if prim.GetTypeName() == "FaceRigTextureWeights":
            summary["takes"].append({"path": str(prim.GetPath()), "kind": "textureWeights",
                                     "frames": _frame_range(prim.GetAttribute("weights"))})
    summary["memory"] = _memory(stage)
    actor_dir = Path(stage.GetRootLayer().realPath).parent
    summary["edit"] = _edit(actor_dir)
    summary["fixes"] = [{"layer": path.relative_to(actor_dir).as_posix()} for path in fix_paths(actor_dir)]
    summary["build"] = _last_build(actor_dir)
    summary["text"] = _text(summary)
    return summary


def _memory(stage: Usd.Stage) -> dict | None:
    """The talk's memory table of the BC7 textures (None without any; an error string where one is unreadable)."""
    from facerig_usd.compress.budget import actor_memory_table
    from facerig_usd.errors import FaceRigError

    try:
        table = actor_memory_table(stage)
    except FaceRigError as exc:
        return {"error": str(exc)}
    return table.as_dict() | {"text": table.text()} if table.rows else None


def _last_build(actor_dir: Path) -> dict | None:
    """The summary ``facerig build`` left in ``build.json``, when it did."""
    import json

    try:
        return json.loads((actor_dir / "build.json").read_text())
    except (OSError, ValueError):
        return None


def _text(s: dict) -> str:
    lines = [f"actor {s['actor']!r}  ({s['stage']})",
             f"  units: {s['metersPerUnit']:g} m per unit, up {s['upAxis']}, {s['timeCodesPerSecond']:g} frames/s",
             "  layers: " + (", ".join(f"{l['path']} ({l['tool'] or 'hand-made'})" for l in s["layers"]) or "none")]
    neutral = [x["expression"] for x in s["scans"] if x["neutral"]]
    lines.append(f"  scans: {len(s['scans'])}" + (f" (neutral: {neutral[0]}; " if neutral else " (")
                 + ", ".join(x["expression"] for x in s["scans"] if not x["neutral"]) + ")" if s["scans"]
                 else "  scans: none")
    if s["aligned"]:
        lines.append(f"  aligned shapes: {len(s['aligned'])} (" + ", ".join(
            f"{Path(a['path']).name} {a['meanResidual']:.3f}" for a in s["aligned"]) + " mean residual)")
    if s["mapSets"]:
        first = s["mapSets"][0]
        lines.append(f"  map sets: {len(s['mapSets'])} at {first['size']} texels, UDIM tiles "
                     f"{', '.join(map(str, first['tiles']))} (" + ", ".join(
                         f"{Path(m['path']).name} {m['coverage']:.0%} seen" for m in s["mapSets"]) + ")")
    for mesh, names in s["blendShapes"].items():
        whole = [n for n in names if "__" not in n]      # <shape>__<region>: the solve's regional split
        regional = f", and {len(names) - len(whole)} regional (<shape>__<region>)" if len(whole) < len(names) else ""
        lines.append(f"  blendshapes on {mesh}: {len(whole)} ({', '.join(whole)}){regional}")
    if s["observedJoints"]:
        lines.append("  joint offsets the scans showed (by a dot / by the surface / inferred): " + ", ".join(
            f"{name} {c['dot']}/{c['surface']}/{c['inferred']}" for name, c in s["observedJoints"].items()))
    for mesh, names in s["regions"].items():
        lines.append(f"  regions on {mesh}: {len(names)} ({', '.join(names)})")
    if s["eyes"]:
        lines.append(f"  eyes: {len(s['eyes'])} (" + ", ".join(
            f"{Path(e['path']).name} radius {e['radius']:.2f}, sphere fit {e['fitError']:.3f} RMS" for e in s["eyes"])
            + ")")
    if s["teeth"]:
        lines.append("  teeth: " + ", ".join(f"{t['row']} row {t['vertices']} vertices ({t['path']})"
                                             for t in s["teeth"]))
    for b in s["pcaBases"]:
        driven = f", driven by {len(b['driverJoints'])} joints' Y" if b["driverJoints"] else ""
        where = (f"per vertex of {b['vertices']}" if b["storage"] == "vertex"
                 else f"at {b['resolution'][0]}x{b['resolution'][1]}, {b['encoding']}")
        lines.append(f"  PCA basis {b['channel']}: {b['components']} components x {b['regions']} regions "
                     f"{where}, "
                     f"{(b['capturedEnergy'] or 0):.1%} of the energy from {b['shapes']} shapes, worst shape RMS "
                     f"error {b['worstShapeError']:.4f}{driven} ({b['path']})")
    memory = s.get("memory")
    if memory and "error" in memory:
        lines.append(f"  texture memory: {memory['error']}")
    elif memory:
        lines.append("  texture memory (the talk's slide):")
        lines.extend("    " + line for line in memory["text"].splitlines())
    for t in s["takes"]:
        frames = f"frames {t['frames'][0]:g}-{t['frames'][1]:g}" if t["frames"] else "no time samples"
        if t["kind"] == "mocap":
            frames = (f"{t['frameCount']} frames at {t['framesPerSecond']:g} frames/s (time codes "
                      f"{t['frames'][0]:g}-{t['frames'][1]:g}), {t['markers']} markers") if t["frames"] else frames
        solve = t.get("solve")
        if solve:
            frames += (f"; {solve['method']} ({solve['channelMode']}), marker residual mean "
                       f"{solve['residualMeanMm']:.3f} mm, p95 {solve['residualP95Mm']:.3f} mm, max "
                       f"{solve['residualMaxMm']:.3f} mm, {solve['filledSamples']} samples filled, "
                       f"{solve['outlierSamples']} outliers left out"
                       + (f", {solve['takeFramesPerSecond']:g} frames/s {solve['resampling']}"
                          if solve["resampling"] != "none" else "")
                       + (f", left out of the markers' solve: {', '.join(solve['excludedShapes'])}"
                          if solve["excludedShapes"] else ""))
        lines.append(f"  take {t['path']}: {t['kind']}, {frames}")
    for r in s["renders"]:
        reference = (f"reference ({r['samplesPerPixel']} spp, {r['boundary']} boundary)" if r["reference"]
                     else "no reference")
        lines.append(f"  render {r['frame']} of {r['source']}: {reference}, realtime "
                     f"{', '.join(r['realtime']) or 'none'} (facerig validate --render compares them)")
    if s.get("edit"):
        e = s["edit"]
        lines.append(f"  edit of the neutral: {e['layer']}, sculpted from {e['source']} (kept in {e['sculpt']}; "
                     "facerig edit neutral)")
    if s.get("fixes"):
        lines.append("  fix layers (strongest of all; facerig fixes lists what each overrides): "
                     + ", ".join(f["layer"] for f in s["fixes"]))
    if s.get("build"):
        from facerig_usd.build import BuildReport, StageResult

        record = s["build"]
        stages = [StageResult(**{k: v for k, v in stage.items() if k in StageResult.__dataclass_fields__})
                  for stage in record.get("stages", [])]
        lines.append(f"  last build (facerig-usd {record.get('version')}):")
        lines.extend("    " + line for line in BuildReport(Path(record["actor"]), stages, record.get("seconds", 0.0),
                                                          record.get("peak_gb", 0.0)).table().splitlines())
    return "\n".join(lines)
