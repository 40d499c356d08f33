"""``engine``: what a game engine takes, as one folder.

- ``textures/``: the BC7 DDS files of ``facerig compress`` as written (DX10 header, BC7_UNORM for the PCA bases
  and the region masks, BC7_UNORM_SRGB for the mean diffuse, full mip chains);
- ``mesh.glb``: the rig, its morph targets and the head's motion (the ``gltf`` exporter's output);
- ``weights.bin``: per frame, the blendshape weights of the glb's morph targets, each PCA basis's texture
  weights and the head's motion, little-endian float32 blocks at the offsets the manifest gives;
- ``shaders/``: the render stage's GLSL (the shaders the image diffs measured, the source of truth), and HLSL
  and MSL generated from it by ``glslangValidator`` (GLSL to SPIR-V) and ``spirv-cross``, not ported by hand;
- ``manifest.json`` (versioned, validated by ``manifest.schema.json`` beside it): units, axes, fps, every basis
  with its components' scale and bias, the region masks with their channels and windows, the shaders' entry
  points and uniforms, the sha256 of every file;
- ``conformance.json``: decoded texels and vertices at chosen frames for an engine port to check itself against.

The decode an engine implements (the talk's "Reconstruction"), for a basis of ``K`` components over ``R``
regions at the component grid's texel ``(x, y)`` of a ``size`` grid over ``zoomWindow`` ``(u0, v0, u1, v1)``::

    u = u0 + (x + 0.5) / size * (u1 - u0);  v = v1 - (y + 0.5) / size * (v1 - v0)
    value[c] = mean[c](u, v) + sum_r mask_r(x, y) * sum_k w[c, r, k] * (code_k(x, y) / 255 * scale[k] + bias[k])

``mean`` sampled bilinearly (clamped; the sRGB mean decoded to linear first), ``code_k`` component ``k`` in
texture ``k // 4`` channel ``k % 4``, the masks at the component grid's size.
"""
from __future__ import annotations

import hashlib
import json
import re
import shutil
import subprocess
from importlib import resources
from pathlib import Path

import jsonschema
import numpy as np
from pxr import Sdf, Usd
from scipy.spatial.transform import Rotation

from facerig_usd.actor import COMPRESSION, RIG_MESH, SKELETON
from facerig_usd.compress.bc7 import dds_info
from facerig_usd.compress.decode import load_basis
from facerig_usd.errors import FaceRigError
from facerig_usd.exporters.base import ExportOptions, ExportReport, prepare_output, replace_output, temporary_beside
from facerig_usd.exporters.evaluate import usdskel_points
from facerig_usd.exporters.gltf import build_gltf, head_motion, to_gltf_frame
from facerig_usd.exporters.rig import SOLVE, read_export_rig
from facerig_usd.render.realtime import shader_source
from facerig_usd.stage import open_actor

__all__ = ["NAME", "DESCRIPTION", "SUFFIX", "MANIFEST_VERSION", "SHADERS", "export", "cross_compile",
           "manifest_schema"]

NAME = "engine"
DESCRIPTION = ("a folder for a game engine: the BC7 DDS textures and region masks, the mesh as glb, per-frame "
               "blendshape and texture weights in weights.bin, GLSL with generated HLSL and MSL, a versioned "
               "manifest.json with its JSON Schema, and conformance.json")
SUFFIX = ""
MANIFEST_VERSION = 1
SHADERS = {"skin": ("skin.vert", "skin.frag"), "eye": ("eye.vert", "eye.frag"), "teeth": ("teeth.vert", "teeth.frag")}
_STAGE = {".vert": "vert", ".frag": "frag"}
_UNIFORM = re.compile(r"^\s*uniform\s+(?:(?:lowp|mediump|highp)\s+)?\w+\s+(\w+)", re.M)


RECONSTRUCTION = (
    "A basis of K = componentCount components over the regions R at texel (x, y) of its resolution x resolution "
    "grid over zoomWindow (u0, v0, u1, v1), row 0 at the top: u = u0 + (x + 0.5) / resolution * (u1 - u0), "
    "v = v1 - (y + 0.5) / resolution * (v1 - v0); value[c] = mean[c](u, v) + sum_r mask_r(x, y) * "
    "sum_k w[c, r, k] * (code_k(x, y) / 255 * componentScale[k] + componentBias[k]). mean: meanTexture's "
    "meanChannels at mip 0 sampled bilinearly at (u, v) with edges clamped (texel row 0 at v = 1), decoded from "
    "sRGB to linear when meanColorSpace is sRGB, else code / 255. code_k: texture basisTextures[k // 4], channel "
    "k % 4 (r, g, b, a), mip 0. mask_r: regionMasks' texture and channel (code / 255, over the same window), "
    "brought to the basis's resolution: the box average when it shrinks by a whole factor, bilinear at texel "
    "centres with edges clamped when it grows. w[c, r, k]: the frame's block textureWeights:<channel> in "
    "weights.bin, sample channel c, region r (the basis's regions order), component k.")
"""The decode an engine implements, in words (the manifest carries it; the module docstring shows it as code)."""


def manifest_schema() -> dict:
    """The JSON Schema of ``manifest.json`` (shipped beside it)."""
    return json.loads((resources.files("facerig_usd.exporters") / "engine_manifest.schema.json").read_text())


def _tool(name: str) -> str:
    found = shutil.which(name)
    if not found:
        package = "glslang-tools" if name == "glslangValidator" else "spirv-cross"
        raise FaceRigError(f"engine: {name} is not installed (Debian package {package}; .ci/install installs it)")
    return found


def _run(command: list[str], what: str) -> None:
    result = subprocess.run(command, capture_output=True, text=True)
    if result.returncode != 0:
        text = (result.stdout + result.stderr).strip().splitlines()
        raise FaceRigError(f"engine: {what} failed: {text[-1] if text else result.returncode}")


def cross_compile(glsl: Path, out_dir: Path) -> dict[str, Path]:
    """GLSL to SPIR-V (OpenGL semantics: loose uniforms stay uniforms) to HLSL (shader model 5.0) and MSL.
    Returns the files by language."""
    stage = _STAGE[glsl.suffix]
    spirv = out_dir / "spirv" / f"{glsl.name}.spv"
    hlsl = out_dir / "hlsl" / f"{glsl.stem}.{stage}.hlsl"
    msl = out_dir / "msl" / f"{glsl.stem}.{stage}.metal"
    for path in (spirv, hlsl, msl):
        path.parent.mkdir(parents=True, exist_ok=True)
    _run([_tool("glslangValidator"), "-G", "--auto-map-locations", "--auto-map-bindings", "-S", stage,
          "-o", str(spirv), str(glsl)], f"glslangValidator on {glsl.name}")
    _run([_tool("spirv-cross"), str(spirv), "--hlsl", "--shader-model", "50", "--output", str(hlsl)],
         f"spirv-cross --hlsl on {glsl.name}")
    _run([_tool("spirv-cross"), str(spirv), "--msl", "--output", str(msl)], f"spirv-cross --msl on {glsl.name}")
    # the generated HLSL compiled again, by glslang's HLSL front end, so a broken translation is caught here
    _run([_tool("glslangValidator"), "-D", "-V", "-S", stage, "-e", "main", "--auto-map-locations",
          "--auto-map-bindings", "-o", str(spirv.with_suffix(".hlsl.spv")), str(hlsl)],
         f"glslangValidator on the generated {hlsl.name}")
    spirv.with_suffix(".hlsl.spv").unlink()
    return {"spirv": spirv, "hlsl": hlsl, "msl": msl}


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _take_texture_weights(stage: Usd.Stage, take: str, times: np.ndarray) -> dict[str, tuple[str, np.ndarray]]:
    """Each FaceRigTextureWeights of the take: its basis path and (F, n) weights at ``times``."""
    out = {}
    prim = stage.GetPrimAtPath(f"{SOLVE}/{take}")
    for child in prim.GetChildren() if prim else []:
        if child.GetTypeName() != "FaceRigTextureWeights":
            continue
        basis = child.GetRelationship("basis").GetTargets()
        attr = child.GetAttribute("weights")
        out[child.GetName()] = (str(basis[0]) if basis else "",
                                np.stack([np.asarray(attr.Get(float(t)), np.float64) for t in times]))
    return out


def _mask_attributes(stage: Usd.Stage, regions: list[str]) -> list[dict]:
    head = stage.GetPrimAtPath(RIG_MESH)
    out = []
    for region in regions:
        asset = head.GetAttribute(f"faceRegion:{region}:maskTexture").Get()
        out.append({"region": region, "texture": f"textures/{Path(asset.path).name}",
                    "channel": str(head.GetAttribute(f"faceRegion:{region}:maskChannel").Get()),
                    "window": [float(x) for x in head.GetAttribute(f"faceRegion:{region}:maskWindow").Get()],
                    "source": asset.resolvedPath})
    return out


def _conformance(stage: Usd.Stage, rig, bases: list[dict], texture_weights: dict, frames: list[int],
                 source_vertex: np.ndarray, targets: list[str]) -> dict:
    """Texels decoded by the project's decoder and vertices evaluated by UsdSkel, at ``frames`` (indices)."""
    take = rig.take
    texels = []
    for basis in bases:
        loaded = load_basis(stage.GetPrimAtPath(basis["prim"]))
        weights = texture_weights[basis["weightsName"]][1]
        grid = loaded.size
        inside = np.flatnonzero(loaded.masks.sum(0) > 0.5)
        rng = np.random.default_rng(7)
        picks = rng.choice(inside, size=min(6, len(inside)), replace=False)
        for f in frames:
            decoded = loaded.map_of(weights[f]).reshape(-1, loaded.mean.shape[-1])
            for t in picks:
                texels.append({"channel": basis["channel"], "frame": int(f), "x": int(t % grid), "y": int(t // grid),
                               "value": [float(v) for v in decoded[t]]})
    session = stage.GetSessionLayer()
    with Usd.EditContext(stage, session):
        variants = stage.GetPrimAtPath(SKELETON).GetVariantSets().GetVariantSet("take")
        variants.SetVariantSelection(take.name)
    frame = to_gltf_frame(rig.up_axis, rig.meters_per_unit)
    moved = np.linalg.norm(rig.dense_offsets(), axis=-1).max(0)
    chosen = np.argsort(-moved)[:6].tolist() + [int(np.argmin(moved))]
    first_split = {int(v): i for i, v in reversed(list(enumerate(source_vertex)))}
    vertices = []
    for f in frames:
        points = usdskel_points(stage, RIG_MESH, float(take.times[f]))
        for v in chosen:
            vertices.append({"frame": int(f), "rigVertex": int(v), "glbVertex": first_split[v],
                             "position": [float(x) for x in frame[:3, :3] @ points[v] + frame[:3, 3]]})
    session.Clear()
    return {"version": MANIFEST_VERSION, "frames": [int(f) for f in frames],
            "timeCodes": [float(take.times[f]) for f in frames], "texels": texels, "vertices": vertices,
            "tolerances": {"texel": 2.0 / 255.0, "vertexMeters": 1e-6},
            "morphTargets": targets}


def export(actor: Path, out: Path, options: ExportOptions) -> ExportReport:
    stage = open_actor(actor)
    out = prepare_output(Path(out), options.overwrite, "engine package")
    if not options.animation:
        raise FaceRigError("engine: the package carries the take's weights; it has no --no-animation form")
    rig = read_export_rig(stage, Path(actor), take=options.take, animation=True, maps=False)
    basis_prims = [p for p in (stage.GetPrimAtPath(COMPRESSION).GetChildren()
                               if stage.GetPrimAtPath(COMPRESSION) else [])
                   if p.GetTypeName() == "FaceRigPCABasis"]
    if not basis_prims:
        raise FaceRigError(f"{stage.GetRootLayer().identifier}: the actor is not compressed (run facerig compress); "
                           "the engine package ships its BC7 bases")
    texture_weights = _take_texture_weights(stage, rig.take.name, rig.take.times)
    tmp = temporary_beside(out)
    shutil.rmtree(tmp, ignore_errors=True)
    try:
        (tmp / "textures").mkdir(parents=True)
        doc, blob, info = build_gltf(rig, ExportOptions(textures=False))
        doc.set_binary_blob(blob)
        doc.save_binary(str(tmp / "mesh.glb"))
        targets = doc.meshes[0].extras["targetNames"]
        used = [rig.take.shape_names.index(n) for n in targets]
        copied: dict[str, dict] = {}

        def ship(asset) -> str:
            path = Path(asset.resolvedPath)
            if not asset.resolvedPath or not path.exists():
                raise FaceRigError(f"engine: texture @{asset.path}@ does not exist (run facerig compress again)")
            name = f"textures/{path.name}"
            if name not in copied:
                shutil.copyfile(path, tmp / name)
                dds = dds_info(path)
                copied[name] = {"file": name, "format": dds.format_name, "width": dds.width, "height": dds.height,
                                "mips": dds.mips}
            return name

        bases = []
        for prim in basis_prims:
            regions = [str(r) for r in prim.GetAttribute("regionNames").Get()]
            weights_name = next((n for n, (b, _) in texture_weights.items() if b == str(prim.GetPath())), None)
            if weights_name is None:
                raise FaceRigError(f"{SOLVE}/{rig.take.name}: no texture weights for the basis {prim.GetPath()} "
                                   "(run facerig solve again after facerig compress)")
            bases.append({
                "channel": str(prim.GetAttribute("channel").Get()), "prim": str(prim.GetPath()),
                "weightsName": weights_name,
                "meanTexture": ship(prim.GetAttribute("meanTexture").Get()),
                "meanChannels": [str(c) for c in prim.GetAttribute("meanChannels").Get()],
                "meanColorSpace": str(prim.GetAttribute("meanColorSpace").Get()),
                "basisTextures": [ship(a) for a in prim.GetAttribute("basisTextures").Get()],
                "componentsPerTexture": int(prim.GetAttribute("componentsPerTexture").Get()),
                "componentCount": int(prim.GetAttribute("componentCount").Get()),
                "sampleChannels": int(prim.GetAttribute("sampleChannels").Get()),
                "resolution": int(prim.GetAttribute("resolution").Get()[0]),
                "zoomWindow": [float(x) for x in prim.GetAttribute("zoomWindow").Get()],
                "regions": regions,
                "componentScale": [float(x) for x in prim.GetAttribute("quantizeScale").Get()],
                "componentBias": [float(x) for x in prim.GetAttribute("quantizeBias").Get()],
            })
        masks = _mask_attributes(stage, bases[0]["regions"])
        for mask in masks:
            mask["texture"] = ship(Sdf.AssetPath(mask["texture"], mask.pop("source")))
        # weights.bin: blocks of float32, frame-major
        frames = len(rig.take.times)
        blocks, offset, layout = [], 0, {}

        def block(name: str, values: np.ndarray, meaning: str) -> None:
            nonlocal offset
            values = np.ascontiguousarray(values, "<f4")
            blocks.append(values.tobytes())
            layout[name] = {"offset": offset, "frames": frames, "floatsPerFrame": int(values.size // frames),
                            "layout": meaning}
            offset += values.nbytes

        block("blendShapeWeights", np.clip(rig.take.weights[:, used], 0.0, 1.0),
              "frame, morph target (mesh.glb's targetNames order)")
        for basis in bases:
            block(f"textureWeights:{basis['channel']}", texture_weights[basis["weightsName"]][1],
                  "frame, sample channel, region (the basis's regions order), component")
        rotation, translation = head_motion(rig)
        frame_matrix = to_gltf_frame(rig.up_axis, rig.meters_per_unit)
        turn = frame_matrix[:3, :3] / rig.meters_per_unit
        quats = Rotation.from_matrix(np.einsum("ij,fjk,lk->fil", turn, rotation, turn)).as_quat()
        block("headTranslation", translation @ frame_matrix[:3, :3].T, "frame, xyz metres (glTF frame)")
        block("headRotation", quats, "frame, quaternion xyzw (glTF frame)")
        (tmp / "weights.bin").write_bytes(b"".join(blocks))
        # shaders: the GLSL as the render stage draws it, cross-compiled
        shaders = []
        for program, files in SHADERS.items():
            for name in files:
                glsl = tmp / "shaders" / "glsl" / name
                glsl.parent.mkdir(parents=True, exist_ok=True)
                text = shader_source(name)
                glsl.write_text(text)
                made = cross_compile(glsl, tmp / "shaders")
                msl_text = made["msl"].read_text()
                entry = re.search(r"\b(?:vertex|fragment)\s+\w+\s+(\w+)\s*\(", msl_text)
                shaders.append({"program": program, "stage": "vertex" if name.endswith(".vert") else "fragment",
                                "glsl": str(glsl.relative_to(tmp)), "spirv": str(made["spirv"].relative_to(tmp)),
                                "hlsl": str(made["hlsl"].relative_to(tmp)), "msl": str(made["msl"].relative_to(tmp)),
                                "entryPoints": {"glsl": "main", "spirv": "main", "hlsl": "main",
                                                "msl": entry.group(1) if entry else "main0"},
                                "uniforms": sorted(set(_UNIFORM.findall(text)))})
        conformance = _conformance(stage, rig, bases, texture_weights,
                                   sorted({0, frames // 2, frames - 1}), info["source_vertex"], targets)
        (tmp / "conformance.json").write_text(json.dumps(conformance, indent=1))
        schema = manifest_schema()
        (tmp / "manifest.schema.json").write_text(json.dumps(schema, indent=1))
        for basis in bases:
            basis.pop("prim")
            basis.pop("weightsName")
        manifest = {
            "format": "facerig-engine", "version": MANIFEST_VERSION, "actor": rig.actor,
            "units": {"metersPerUnit": 1.0, "source_metersPerUnit": rig.meters_per_unit},
            "axes": {"up": "+Y", "forward": "+Z", "handedness": "right"},
            "fps": rig.fps, "take": rig.take.name, "frames": frames,
            "timeCodes": [float(t) for t in rig.take.times],
            "mesh": {"file": "mesh.glb", "morphTargets": targets, "vertices": info["vertices"]},
            "textures": sorted(copied.values(), key=lambda t: t["file"]),
            "bases": bases, "regionMasks": masks,
            "weights": {"file": "weights.bin", "dtype": "float32", "byteOrder": "little", "blocks": layout},
            "shaders": shaders, "conformance": "conformance.json", "reconstruction": RECONSTRUCTION,
        }
        files = sorted(p for p in tmp.rglob("*") if p.is_file())
        manifest["files"] = {str(p.relative_to(tmp)): _sha(p) for p in files}
        jsonschema.validate(manifest, schema)
        (tmp / "manifest.json").write_text(json.dumps(manifest, indent=1))
        replace_output(tmp, out)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    report = ExportReport(NAME, outputs=[str(out)], take=rig.take.name, frames=frames, targets=len(targets))
    report.bytes = sum(p.stat().st_size for p in out.rglob("*") if p.is_file())
    report.notes = list(rig.notes) + ["MSL is generated by spirv-cross and not compiled here (no Metal compiler on "
                                      "Linux); GLSL and the generated HLSL are compiled by glslangValidator"]
    report.figures = {"textures": len(copied), "shaders": len(shaders), "bases": len(bases)}
    return report
