"""``usd``: the rig as one flattened, self-contained UsdSkel asset that a DCC opens (Blender, Maya, Houdini).

It holds a SkelRoot named after the actor with the head Mesh (``SkelBindingAPI``, rigidly skinned to the
``head`` joint, ``skel:blendShapes`` and ``skel:blendShapeTargets`` of equal length), the Skeleton, one sparse
BlendShape per shape the take animates, and the take as the Skeleton's ``skel:animationSource``: integer time
codes, ``startTimeCode``/``endTimeCode``, ``framesPerSecond`` equal to ``timeCodesPerSecond``. A
UsdPreviewSurface material reads the neutral's maps as PNG files in ``<stem>_textures/`` beside it. The eyes and
teeth ride on the head joint. Nothing else of the actor goes in: no scans, aligned meshes, render scene or
FaceRig typed prims.
"""
from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
from pxr import Gf, Sdf, Usd, UsdGeom, UsdShade, UsdSkel, Vt

from facerig_usd.errors import FaceRigError
from facerig_usd.exporters.base import ExportOptions, ExportReport, prepare_output, replace_output, temporary_beside
from facerig_usd.exporters.rig import ExportRig, check_name, read_export_rig, take_names
from facerig_usd.files import write_image
from facerig_usd.stage import open_actor

__all__ = ["NAME", "DESCRIPTION", "SUFFIX", "export", "build_asset", "write_textures", "per_take_outputs"]

NAME = "usd"
DESCRIPTION = ("one flattened UsdSkel asset (usdc; usda with --ascii): SkelRoot, head mesh with its blendshapes, "
               "skeleton, the take's SkelAnimation, a UsdPreviewSurface of the neutral's maps (PNG beside it), "
               "eyes and teeth")
SUFFIX = ".usdc"

TEXTURES = {"diffuse": ("diffuse.png", True), "normal": ("normal.png", False), "ao": ("ao.png", False)}
"""Each map's PNG and whether it is sRGB-encoded (the colour) or raw (data)."""


def write_textures(rig: ExportRig, folder: Path) -> dict[str, str]:
    """The neutral's maps as 8-bit PNGs in ``folder``: diffuse sRGB-encoded, normal and AO raw; by key."""
    written = {}
    for key, (name, srgb) in TEXTURES.items():
        if key not in rig.maps:
            continue
        pixels = np.clip(np.asarray(rig.maps[key], np.float32), 0.0, 1.0)
        if key == "ao":
            pixels = pixels[..., :1]
        else:
            pixels = pixels[..., :3]
        write_image(folder / name, pixels, srgb=srgb)
        written[key] = name
    return written


def _indexed_uv(uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    values, index = np.unique(np.round(uv.astype(np.float32), 7), axis=0, return_inverse=True)
    return values, index.reshape(-1)


def _material(stage: Usd.Stage, root: str, textures: dict[str, str], texture_prefix: str) -> UsdShade.Material:
    looks = UsdGeom.Scope.Define(stage, f"{root}/Looks")
    material = UsdShade.Material.Define(stage, f"{looks.GetPath()}/Skin")
    surface = UsdShade.Shader.Define(stage, f"{material.GetPath()}/PreviewSurface")
    surface.CreateIdAttr("UsdPreviewSurface")
    surface.CreateInput("roughness", Sdf.ValueTypeNames.Float).Set(0.45)
    surface.CreateInput("useSpecularWorkflow", Sdf.ValueTypeNames.Int).Set(0)
    material.CreateSurfaceOutput().ConnectToSource(surface.ConnectableAPI(), "surface")
    if not textures:
        surface.CreateInput("diffuseColor", Sdf.ValueTypeNames.Color3f).Set(Gf.Vec3f(0.6, 0.45, 0.4))
        return material
    reader = UsdShade.Shader.Define(stage, f"{material.GetPath()}/stReader")
    reader.CreateIdAttr("UsdPrimvarReader_float2")
    varname = material.CreateInput("frame_stPrimvarName", Sdf.ValueTypeNames.Token)
    varname.Set("st")
    reader.CreateInput("varname", Sdf.ValueTypeNames.Token).ConnectToSource(varname)
    st = reader.CreateOutput("result", Sdf.ValueTypeNames.Float2)

    def texture(key: str, output: str, kind, colour_space: str):
        shader = UsdShade.Shader.Define(stage, f"{material.GetPath()}/{key}Texture")
        shader.CreateIdAttr("UsdUVTexture")
        shader.CreateInput("file", Sdf.ValueTypeNames.Asset).Set(Sdf.AssetPath(f"{texture_prefix}{textures[key]}"))
        shader.CreateInput("sourceColorSpace", Sdf.ValueTypeNames.Token).Set(colour_space)
        shader.CreateInput("st", Sdf.ValueTypeNames.Float2).ConnectToSource(st)
        shader.CreateInput("wrapS", Sdf.ValueTypeNames.Token).Set("clamp")
        shader.CreateInput("wrapT", Sdf.ValueTypeNames.Token).Set("clamp")
        return shader, shader.CreateOutput(output, kind)

    if "diffuse" in textures:
        _, rgb = texture("diffuse", "rgb", Sdf.ValueTypeNames.Float3, "sRGB")
        surface.CreateInput("diffuseColor", Sdf.ValueTypeNames.Color3f).ConnectToSource(rgb)
    if "normal" in textures:
        shader, rgb = texture("normal", "rgb", Sdf.ValueTypeNames.Float3, "raw")
        shader.CreateInput("scale", Sdf.ValueTypeNames.Float4).Set(Gf.Vec4f(2, 2, 2, 1))
        shader.CreateInput("bias", Sdf.ValueTypeNames.Float4).Set(Gf.Vec4f(-1, -1, -1, 0))
        surface.CreateInput("normal", Sdf.ValueTypeNames.Normal3f).ConnectToSource(rgb)
    if "ao" in textures:
        _, r = texture("ao", "r", Sdf.ValueTypeNames.Float, "raw")
        surface.CreateInput("occlusion", Sdf.ValueTypeNames.Float).ConnectToSource(r)
    return material


def _rigid_binding(prim: Usd.Prim, skeleton: UsdSkel.Skeleton, points: int) -> None:
    """Skin every point wholly to joint 0 (``head``), per vertex: Blender reads vertex jointIndices."""
    binding = UsdSkel.BindingAPI.Apply(prim)
    binding.CreateSkeletonRel().SetTargets([skeleton.GetPath()])
    binding.CreateJointIndicesPrimvar(False, 1).Set(Vt.IntArray.FromNumpy(np.zeros(points, np.int32)))
    binding.CreateJointWeightsPrimvar(False, 1).Set(Vt.FloatArray.FromNumpy(np.ones(points, np.float32)))
    binding.CreateGeomBindTransformAttr().Set(Gf.Matrix4d(1.0))


def _mesh(stage: Usd.Stage, path: str, points: np.ndarray, counts: np.ndarray, indices: np.ndarray) -> UsdGeom.Mesh:
    mesh = UsdGeom.Mesh.Define(stage, path)
    mesh.GetPointsAttr().Set(Vt.Vec3fArray.FromNumpy(points.astype(np.float32)))
    mesh.GetFaceVertexCountsAttr().Set(Vt.IntArray.FromNumpy(counts.astype(np.int32)))
    mesh.GetFaceVertexIndicesAttr().Set(Vt.IntArray.FromNumpy(indices.astype(np.int32)))
    mesh.GetSubdivisionSchemeAttr().Set(UsdGeom.Tokens.none)
    mesh.GetOrientationAttr().Set(UsdGeom.Tokens.rightHanded)
    lo, hi = points.min(0), points.max(0)
    mesh.GetExtentAttr().Set(Vt.Vec3fArray([Gf.Vec3f(*map(float, lo)), Gf.Vec3f(*map(float, hi))]))
    return mesh


def build_asset(rig: ExportRig, *, up_axis: str | None = None, texture_prefix: str = "",
                textures: dict[str, str] | None = None) -> Usd.Stage:
    """The asset as an in-memory stage. ``up_axis`` "Y" turns a Z-up rig to Y up (usdz); default: as the actor."""
    root = f"/{check_name(rig.actor, 'actor')}"
    layer = Sdf.Layer.CreateAnonymous("asset.usda")
    stage = Usd.Stage.Open(layer)
    axis = up_axis or rig.up_axis
    UsdGeom.SetStageUpAxis(stage, axis)
    UsdGeom.SetStageMetersPerUnit(stage, rig.meters_per_unit)
    stage.SetTimeCodesPerSecond(rig.fps)
    stage.SetFramesPerSecond(rig.fps)
    skel_root = UsdSkel.Root.Define(stage, root)
    stage.SetDefaultPrim(skel_root.GetPrim())
    Usd.ModelAPI(skel_root.GetPrim()).SetKind("component")
    if axis != rig.up_axis:          # Z up to Y up: a quarter turn about X on the root
        turn = -90.0 if rig.up_axis == "Z" else 90.0
        UsdGeom.Xformable(skel_root).AddRotateXOp().Set(turn)
    skeleton = UsdSkel.Skeleton.Define(stage, f"{root}/Skeleton")
    skeleton.GetJointsAttr().Set(rig.joints)
    skeleton.GetBindTransformsAttr().Set(Vt.Matrix4dArray([Gf.Matrix4d(m.tolist()) for m in rig.bind_transforms]))
    skeleton.GetRestTransformsAttr().Set(Vt.Matrix4dArray([Gf.Matrix4d(m.tolist()) for m in rig.rest_transforms]))
    mesh = _mesh(stage, f"{root}/Head", rig.points, rig.counts, rig.indices)
    if rig.uv is not None:
        values, index = _indexed_uv(rig.uv)
        primvar = UsdGeom.PrimvarsAPI(mesh).CreatePrimvar("st", Sdf.ValueTypeNames.TexCoord2fArray,
                                                            UsdGeom.Tokens.faceVarying)
        primvar.Set(Vt.Vec2fArray.FromNumpy(values.astype(np.float32)))
        primvar.SetIndices(Vt.IntArray.FromNumpy(index.astype(np.int32)))
    _rigid_binding(mesh.GetPrim(), skeleton, len(rig.points))
    binding = UsdSkel.BindingAPI(mesh)
    targets = []
    for shape in rig.shapes:
        blend = UsdSkel.BlendShape.Define(stage, f"{mesh.GetPath()}/{shape.name}")
        blend.GetOffsetsAttr().Set(Vt.Vec3fArray.FromNumpy(shape.offsets.astype(np.float32)))
        blend.GetPointIndicesAttr().Set(Vt.IntArray.FromNumpy(shape.indices.astype(np.int32)))
        if shape.normal_offsets is not None:
            blend.GetNormalOffsetsAttr().Set(Vt.Vec3fArray.FromNumpy(shape.normal_offsets.astype(np.float32)))
        targets.append(blend.GetPath())
    binding.CreateBlendShapesAttr().Set([s.name for s in rig.shapes])
    binding.CreateBlendShapeTargetsRel().SetTargets(targets)
    material = _material(stage, root, textures or {}, texture_prefix)
    UsdShade.MaterialBindingAPI.Apply(mesh.GetPrim()).Bind(material)
    for extra in rig.extras:
        counts = np.full(len(extra.triangles), 3)
        group = "Eyes" if extra.kind == "eye" else "Teeth"
        UsdGeom.Scope.Define(stage, f"{root}/{group}")
        part = _mesh(stage, f"{root}/{group}/{check_name(extra.name, 'mesh')}", extra.points, counts,
                     extra.triangles.reshape(-1))
        _rigid_binding(part.GetPrim(), skeleton, len(extra.points))
        part.GetDisplayColorAttr().Set([Gf.Vec3f(0.9, 0.9, 0.88) if extra.kind == "eye" else Gf.Vec3f(0.85, 0.82, 0.7)])
    if rig.take is not None:
        take = rig.take
        animation = UsdSkel.Animation.Define(stage, f"{root}/Skeleton/{check_name(take.name, 'take')}")
        animation.GetJointsAttr().Set(take.joints)
        animation.GetBlendShapesAttr().Set(take.shape_names)
        translations, rotations = animation.GetTranslationsAttr(), animation.GetRotationsAttr()
        scales, weights = animation.GetScalesAttr(), animation.GetBlendShapeWeightsAttr()
        for f, t in enumerate(take.times):
            code = Usd.TimeCode(float(t))
            translations.Set(Vt.Vec3fArray.FromNumpy(take.translations[f].astype(np.float32)), code)
            rotations.Set(Vt.QuatfArray.FromNumpy(take.rotations[f].astype(np.float32)), code)
            scales.Set(Vt.Vec3hArray.FromNumpy(take.scales[f].astype(np.float16)), code)
            weights.Set(Vt.FloatArray.FromNumpy(np.clip(take.weights[f], 0.0, 1.0).astype(np.float32)), code)
        UsdSkel.BindingAPI.Apply(skeleton.GetPrim()).CreateAnimationSourceRel().SetTargets([animation.GetPath()])
        stage.SetStartTimeCode(float(take.times[0]))
        stage.SetEndTimeCode(float(take.times[-1]))
    return stage


def notes_for(rig: ExportRig) -> list[str]:
    """What a DCC will not read as written, and what was done about it."""
    notes = list(rig.notes)
    if any(s.normal_offsets is not None for s in rig.shapes):
        notes.append("normalOffsets are kept for UsdSkel readers; Blender reads only offsets and pointIndices and "
                     "recomputes the normals of each shape key from its points (the mesh carries no authored "
                     "normals, so nothing stale is frozen)")
    if any(s.inbetweens for s in rig.shapes):
        notes.append("inbetweens are not exported (Blender drops them); the shapes are linear")
    if rig.take is not None and rig.fps != 24.0:
        notes.append(f"framesPerSecond is {rig.fps:g}; Blender's USD import keeps its scene at 24 fps (it reads "
                     f"the frame range, not the rate): set the scene to {rig.fps:g} fps to play it in time")
    if any(e.kind == "teeth" for e in rig.extras):
        notes.append("the lower teeth ride on the head joint; the jaw's own motion of the render stage is not "
                     "exported")
    return notes


def per_take_outputs(stage: Usd.Stage, out: Path, options: ExportOptions) -> list[tuple[str | None, Path]]:
    """(take, output path) of each file to write: one, or with ``all_takes`` one per solved take."""
    if not options.animation:
        return [(None, out)]
    if not options.all_takes:
        return [(options.take, out)]
    names = take_names(stage)
    if not names:
        raise FaceRigError(f"{stage.GetRootLayer().identifier}: the actor has no solved take to export (run "
                           "facerig solve, or export the rest pose with --no-animation)")
    return [(name, out.with_name(f"{out.stem}_{name}{out.suffix}")) for name in names]


def export(actor: Path, out: Path, options: ExportOptions) -> ExportReport:
    stage = open_actor(actor)
    outputs = per_take_outputs(stage, Path(out), options)
    report = ExportReport(NAME)
    for take, path in outputs:
        path = prepare_output(path.with_suffix(".usda" if options.ascii else path.suffix or SUFFIX),
                              options.overwrite, "usd asset")
        rig = read_export_rig(stage, Path(actor), take=take, animation=options.animation, maps=options.textures)
        folder = path.parent / f"{path.stem}_textures"
        tmp_folder = temporary_beside(folder)
        shutil.rmtree(tmp_folder, ignore_errors=True)
        tmp = temporary_beside(path)
        try:
            textures = write_textures(rig, tmp_folder) if options.textures else {}
            asset = build_asset(rig, texture_prefix=f"./{folder.name}/", textures=textures)
            asset.GetRootLayer().Export(str(tmp), args={"format": "usda" if options.ascii else "usdc"})
            if textures:
                if folder.exists() and not options.overwrite:
                    raise FaceRigError(f"{folder}: exists already (pass --overwrite to replace it)")
                replace_output(tmp_folder, folder)
            replace_output(tmp, path)
        finally:
            tmp.unlink(missing_ok=True)
            shutil.rmtree(tmp_folder, ignore_errors=True)
        report.outputs.append(str(path))
        if textures:
            report.outputs.append(str(folder))
        report.bytes += path.stat().st_size + sum(f.stat().st_size for f in folder.glob("*")) if textures else \
            path.stat().st_size
        report.take = rig.take.name if rig.take else None
        report.frames = len(rig.take.times) if rig.take else 0
        report.targets = len(rig.shapes)
        report.notes = notes_for(rig)
    return report
