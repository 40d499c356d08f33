"""Build ``samples/minimal_actor``: the smallest actor stage that uses every FaceRig schema class.

It is written through the same layer writer as the pipeline's stage tools (one layer per stage, scans as
payloads), so it doubles as an example of the layout. The committed copy is checked against a rebuild by the
tests; rebuild it after a schema or layout change with

    python samples/build_minimal_actor.py samples/minimal_actor
"""
from __future__ import annotations

import argparse
import shutil
from pathlib import Path

import numpy as np

import facerig_usd  # noqa: F401  (registers the schema before pxr opens a stage)
from pxr import Gf, Sdf, Usd, UsdGeom, UsdShade, UsdSkel, Vt

from facerig_usd.compress.bc7 import write_dds
from facerig_usd.files import write_image
from facerig_usd.stage import create_actor, write_asset_layer, write_layer

GRID = (4, 3)  # a 4 x 3 vertex patch of "skin", 10 mm apart
EXPRESSIONS = ("neutral", "smile")
SHAPES = ("smile", "jawOpen")
JOINTS = ("head", "head/jaw", "head/browL", "head/browR")
TEXTURE_SIZE = 8


def _grid_points() -> np.ndarray:
    xs, ys = np.meshgrid(np.arange(GRID[0]) * 10.0, np.arange(GRID[1]) * 10.0)
    return np.stack([xs.ravel(), ys.ravel(), np.zeros(xs.size)], axis=1)


def _grid_faces() -> list[int]:
    w = GRID[0]
    quads = []
    for row in range(GRID[1] - 1):
        for col in range(w - 1):
            i = row * w + col
            quads += [i, i + 1, i + 1 + w, i + w]
    return quads


def _define_mesh(stage: Usd.Stage, path: str, points: np.ndarray) -> UsdGeom.Mesh:
    mesh = UsdGeom.Mesh.Define(stage, path)
    faces = _grid_faces()
    mesh.GetPointsAttr().Set(Vt.Vec3fArray.FromNumpy(points.astype(np.float32)))
    mesh.GetFaceVertexCountsAttr().Set([4] * (len(faces) // 4))
    mesh.GetFaceVertexIndicesAttr().Set(faces)
    mesh.GetSubdivisionSchemeAttr().Set(UsdGeom.Tokens.none)
    lo, hi = points.min(axis=0), points.max(axis=0)
    mesh.GetExtentAttr().Set([Gf.Vec3f(*lo), Gf.Vec3f(*hi)])
    uv = (points[:, :2] - lo[:2]) / (hi[:2] - lo[:2])
    primvar = UsdGeom.PrimvarsAPI(mesh).CreatePrimvar("st", Sdf.ValueTypeNames.TexCoord2fArray,
                                                        UsdGeom.Tokens.vertex)
    primvar.Set(Vt.Vec2fArray.FromNumpy(uv.astype(np.float32)))
    return mesh


def _write_textures(actor: Path) -> None:
    (actor / "textures").mkdir(parents=True, exist_ok=True)
    ramp = np.linspace(0.0, 1.0, TEXTURE_SIZE, dtype=np.float32)
    images = {
        "scan_neutral.png": np.stack(np.broadcast_arrays(ramp[None, :], ramp[:, None], 0.5), axis=-1),
        "scan_smile.png": np.stack(np.broadcast_arrays(ramp[:, None], ramp[None, :], 0.5), axis=-1),
        "diffuse_mean.png": np.full((TEXTURE_SIZE, TEXTURE_SIZE, 3), (0.8, 0.6, 0.5), np.float32),
        "diffuse_pc0.png": np.broadcast_to(ramp[None, :, None], (TEXTURE_SIZE, TEXTURE_SIZE, 3)),
        "diffuse_pc1.png": np.broadcast_to(ramp[:, None, None], (TEXTURE_SIZE, TEXTURE_SIZE, 3)),
        "mask_upper.png": np.broadcast_to((ramp[::-1] > 0.5)[:, None, None], (TEXTURE_SIZE, TEXTURE_SIZE, 1)),
        "mask_lower.png": np.broadcast_to((ramp > 0.5)[:, None, None], (TEXTURE_SIZE, TEXTURE_SIZE, 1)),
    }
    for name, pixels in images.items():
        write_image(actor / "textures" / name, pixels)
    # the AO basis as `facerig compress` writes one: BC7 DDS, components four to an RGBA texture
    write_dds(actor / "textures" / "ao_mean.dds", np.full((TEXTURE_SIZE, TEXTURE_SIZE, 4), 200, np.uint8))
    codes = np.random.default_rng(0).integers(0, 256, (TEXTURE_SIZE, TEXTURE_SIZE, 4)).astype(np.uint8)
    codes[..., 2:] = 0
    write_dds(actor / "textures" / "ao_pca_0.dds", codes)


def build(actor: Path) -> Path:
    if actor.exists():
        shutil.rmtree(actor)
    root = create_actor(actor, "Minimal Sample", meters_per_unit=0.001, fps=30, capture_units="mm",
                        camera_count=48, camera_resolution=(5184, 3456))
    _write_textures(actor)
    neutral = _grid_points()
    smile = neutral + np.where(neutral[:, 1:2] > 5, [0.0, 2.0, 1.0], [0.0, 0.0, 0.0])
    region_upper = (neutral[:, 1] > 15).astype(np.float32) * 0.75 + (neutral[:, 1] > 5) * 0.25
    regions = {"upper": region_upper, "lower": 1.0 - region_upper}

    # ingest: the scan's metadata in the ingest layer, its geometry and locators in a payload of its own
    for name, points in zip(EXPRESSIONS, (neutral, smile)):
        with write_asset_layer(actor, f"scans/{name}.usda") as scan_stage:
            mesh = _define_mesh(scan_stage, "/Scan", points + [100.0, 0.0, 0.0])
            scan_stage.SetDefaultPrim(mesh.GetPrim())
            locators = scan_stage.DefinePrim("/Scan/Locators", "FaceRigLocatorSet")
            locators.GetAttribute("names").Set(["browL", "browR", "jaw"])
            locators.GetAttribute("positions").Set(Vt.Vec3fArray.FromNumpy(
                (points[[8, 11, 1]] + [100.0, 0.0, 0.0]).astype(np.float32)))
            locators.GetAttribute("source").Set("detected")
            locators.GetAttribute("confidence").Set([0.9, 0.95, 0.8])
    with write_layer(actor, "ingest") as stage:
        UsdGeom.Scope.Define(stage, "/Actor/Capture")
        for name, points in zip(EXPRESSIONS, (neutral, smile)):
            prim = UsdGeom.Mesh.Define(stage, f"/Actor/Capture/{name}").GetPrim()
            prim.GetPayloads().AddPayload(f"../scans/{name}.usda")
            prim.ApplyAPI("FaceRigScanAPI")
            prim.GetAttribute("faceRig:scan:expression").Set(name)
            prim.GetAttribute("faceRig:scan:isNeutral").Set(name == "neutral")
            prim.GetAttribute("faceRig:scan:facsCodes").Set(["AU6", "AU12"] if name == "smile" else [])
            prim.GetAttribute("faceRig:scan:sourceTexture").Set(Sdf.AssetPath(f"../textures/scan_{name}.png"))
            prim.GetAttribute("faceRig:scan:rigTransform").Set(Gf.Matrix4d().SetTranslate(Gf.Vec3d(-100, 0, 0)))
            prim.GetAttribute("faceRig:scan:triangleCount").Set(len(_grid_faces()) // 2)
            prim.GetAttribute("faceRig:scan:vertexCount").Set(len(points))
            prim.GetAttribute("faceRig:scan:meanEdgeLength").Set(10.0)

    # rig: skeleton, base mesh with regions and marker sites, skin material
    with write_layer(actor, "rig") as stage:
        UsdSkel.Root.Define(stage, "/Actor/Rig")
        skeleton = UsdSkel.Skeleton.Define(stage, "/Actor/Rig/Skeleton")
        skeleton.GetJointsAttr().Set(list(JOINTS))
        rest = [Gf.Matrix4d(1).SetTranslate(Gf.Vec3d(*t)) for t in ((0, 0, 0), (10, 0, 0), (0, 20, 0), (30, 20, 0))]
        skeleton.GetRestTransformsAttr().Set(rest)
        skeleton.GetBindTransformsAttr().Set(rest)
        mesh = _define_mesh(stage, "/Actor/Rig/Head", neutral)
        prim = mesh.GetPrim()
        binding = UsdSkel.BindingAPI.Apply(prim)
        binding.CreateSkeletonRel().SetTargets([skeleton.GetPath()])
        binding.CreateJointIndicesPrimvar(True, 1).Set([0])
        binding.CreateJointWeightsPrimvar(True, 1).Set([1.0])
        for region, weights in regions.items():
            prim.ApplyAPI("FaceRigRegionAPI", region)
            prim.GetAttribute(f"faceRegion:{region}:vertexWeights").Set(Vt.FloatArray.FromNumpy(weights))
            prim.GetAttribute(f"faceRegion:{region}:maskTexture").Set(Sdf.AssetPath(f"../textures/mask_{region}.png"))
            prim.GetAttribute(f"faceRegion:{region}:joints").Set(["head/browL", "head/browR"] if region == "upper"
                                                                 else ["head/jaw"])
        markers = stage.DefinePrim("/Actor/Rig/Markers", "FaceRigLocatorSet")
        markers.GetAttribute("names").Set(["browL", "browR", "jaw"])
        markers.GetAttribute("positions").Set(Vt.Vec3fArray.FromNumpy(neutral[[8, 11, 1]].astype(np.float32)))
        markers.GetAttribute("vertexIndices").Set([8, 11, 1])
        markers.GetAttribute("source").Set("rig")

        material = UsdShade.Material.Define(stage, "/Actor/Rig/Looks/Skin")
        material.GetPrim().ApplyAPI("FaceRigSkinShadingAPI")
        surface = UsdShade.Shader.Define(stage, "/Actor/Rig/Looks/Skin/Surface")
        surface.CreateIdAttr("UsdPreviewSurface")
        reader = UsdShade.Shader.Define(stage, "/Actor/Rig/Looks/Skin/Diffuse")
        reader.CreateIdAttr("UsdUVTexture")
        reader.CreateInput("file", Sdf.ValueTypeNames.Asset).Set(Sdf.AssetPath("../textures/diffuse_mean.png"))
        st_reader = UsdShade.Shader.Define(stage, "/Actor/Rig/Looks/Skin/UV")
        st_reader.CreateIdAttr("UsdPrimvarReader_float2")
        st_reader.CreateInput("varname", Sdf.ValueTypeNames.String).Set("st")
        reader.CreateInput("st", Sdf.ValueTypeNames.Float2).ConnectToSource(
            st_reader.ConnectableAPI(), "result")
        st_reader.CreateOutput("result", Sdf.ValueTypeNames.Float2)
        reader.CreateOutput("rgb", Sdf.ValueTypeNames.Float3)
        surface.CreateInput("diffuseColor", Sdf.ValueTypeNames.Color3f).ConnectToSource(reader.ConnectableAPI(), "rgb")
        material.CreateSurfaceOutput().ConnectToSource(surface.ConnectableAPI(), "surface")
        UsdShade.MaterialBindingAPI.Apply(prim).Bind(material)

    # align: the base mesh solved onto the smile scan
    with write_layer(actor, "align") as stage:
        UsdGeom.Scope.Define(stage, "/Actor/Aligned")
        aligned = _define_mesh(stage, "/Actor/Aligned/smile", smile)
        prim = aligned.GetPrim()
        prim.ApplyAPI("FaceRigAlignmentAPI")
        prim.GetRelationship("faceRig:alignment:sourceScan").SetTargets(["/Actor/Capture/smile"])
        for attr, value in (("iterations", 6), ("converged", True), ("meanResidual", 0.04),
                            ("p95Residual", 0.09), ("maxResidual", 0.2), ("locatorResidual", 0.05),
                            ("lockedFraction", 0.97)):
            prim.GetAttribute(f"faceRig:alignment:{attr}").Set(value)

    # shapes: sparse UsdSkel blendshapes on the rig mesh
    with write_layer(actor, "shapes") as stage:
        head = stage.OverridePrim("/Actor/Rig/Head")
        targets = []
        for name, offsets in (("smile", smile - neutral), ("jawOpen", np.where(neutral[:, 1:2] < 5, [0.0, -4.0, 0.0],
                                                                                [0.0, 0.0, 0.0]))):
            moved = np.flatnonzero(np.linalg.norm(offsets, axis=1) > 0)
            shape = UsdSkel.BlendShape.Define(stage, f"/Actor/Rig/Head/{name}")
            shape.GetOffsetsAttr().Set(Vt.Vec3fArray.FromNumpy(offsets[moved].astype(np.float32)))
            shape.GetPointIndicesAttr().Set(Vt.IntArray.FromNumpy(moved.astype(np.int32)))
            targets.append(shape.GetPath())
        binding = UsdSkel.BindingAPI.Apply(head)
        binding.CreateBlendShapesAttr().Set(list(SHAPES))
        binding.CreateBlendShapeTargetsRel().SetTargets(targets)

    # compress: a 2-component, 2-region PCA basis of the diffuse map
    with write_layer(actor, "compress") as stage:
        UsdGeom.Scope.Define(stage, "/Actor/Textures")
        basis = stage.DefinePrim("/Actor/Textures/diffuse", "FaceRigPCABasis")
        basis.GetAttribute("channel").Set("diffuse")
        basis.GetAttribute("meanTexture").Set(Sdf.AssetPath("../textures/diffuse_mean.png"))
        basis.GetAttribute("basisTextures").Set([Sdf.AssetPath(f"../textures/diffuse_pc{i}.png") for i in range(2)])
        basis.GetAttribute("componentCount").Set(2)
        basis.GetAttribute("regionCount").Set(2)
        basis.GetAttribute("regionNames").Set(list(regions))
        basis.GetAttribute("regionComponentCounts").Set([2, 1])
        basis.GetAttribute("quantizeScale").Set([0.01, 0.02])
        basis.GetAttribute("quantizeBias").Set([-0.5, -0.5])
        basis.GetAttribute("encoding").Set("rgba8")
        basis.GetAttribute("resolution").Set(Gf.Vec2i(TEXTURE_SIZE, TEXTURE_SIZE))
        basis.GetAttribute("capturedEnergy").Set(0.93)
        ao = stage.DefinePrim("/Actor/Textures/ao", "FaceRigPCABasis")
        ao.GetAttribute("channel").Set("ao")
        ao.GetAttribute("meanTexture").Set(Sdf.AssetPath("../textures/ao_mean.dds"))
        ao.GetAttribute("meanChannels").Set(["r"])
        ao.GetAttribute("basisTextures").Set([Sdf.AssetPath("../textures/ao_pca_0.dds")])
        ao.GetAttribute("componentsPerTexture").Set(4)
        ao.GetAttribute("componentCount").Set(2)
        ao.GetAttribute("sampleChannels").Set(1)
        ao.GetAttribute("regionCount").Set(2)
        ao.GetAttribute("regionNames").Set(list(regions))
        ao.GetAttribute("regionComponentCounts").Set([2, 2])
        ao.GetAttribute("quantizeScale").Set([0.2, 0.1])
        ao.GetAttribute("quantizeBias").Set([-0.1, -0.05])
        ao.GetAttribute("encoding").Set("bc7")
        ao.GetAttribute("resolution").Set(Gf.Vec2i(TEXTURE_SIZE, TEXTURE_SIZE))
        ao.GetAttribute("capturedEnergy").Set(0.97)
        ao.GetAttribute("shapeNames").Set(list(EXPRESSIONS))
        ao.GetAttribute("shapeWeights").Set([0, 0, 0, 0, 1, 0.5, 0.2, 0.1])   # (shape, channel, region, component)

    # solve: settings, blendshape weights and texture weights of a three-frame take
    with write_layer(actor, "solve") as stage:
        settings = stage.DefinePrim("/Actor/Solver", "FaceRigSolverSettings")
        settings.GetAttribute("excludedShapes").Set(["eyeBlink_L", "eyeBlink_R"])
        settings.GetRelationship("skeleton").SetTargets(["/Actor/Rig/Skeleton"])
        anim = UsdSkel.Animation.Define(stage, "/Actor/Rig/Take1")
        anim.GetJointsAttr().Set(list(JOINTS))
        anim.GetBlendShapesAttr().Set(list(SHAPES))
        weights_by_frame = {1: [0.0, 0.0], 2: [0.5, 0.25], 3: [1.0, 0.0]}
        for frame, weights in weights_by_frame.items():
            anim.GetBlendShapeWeightsAttr().Set(weights, frame)
        anim.GetTranslationsAttr().Set([Gf.Vec3f(0, 0, 0), Gf.Vec3f(10, 0, 0), Gf.Vec3f(0, 20, 0),
                                        Gf.Vec3f(30, 20, 0)])
        anim.GetRotationsAttr().Set([Gf.Quatf(1)] * len(JOINTS))
        anim.GetScalesAttr().Set([Gf.Vec3h(1, 1, 1)] * len(JOINTS))
        UsdSkel.BindingAPI.Apply(stage.OverridePrim("/Actor/Rig/Skeleton")).CreateAnimationSourceRel().SetTargets(
            [anim.GetPath()])
        UsdGeom.Scope.Define(stage, "/Actor/TextureAnim")
        texture_weights = stage.DefinePrim("/Actor/TextureAnim/Take1_diffuse", "FaceRigTextureWeights")
        texture_weights.GetRelationship("basis").SetTargets(["/Actor/Textures/diffuse"])
        for frame, (w_smile, w_jaw) in weights_by_frame.items():
            texture_weights.GetAttribute("weights").Set([w_smile, w_jaw, w_jaw, 0.0], frame)
        stage.SetStartTimeCode(1)
        stage.SetEndTimeCode(3)
    return root


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("out", type=Path, nargs="?", default=Path(__file__).resolve().parent / "minimal_actor")
    print(build(parser.parse_args().out))


if __name__ == "__main__":
    main()
