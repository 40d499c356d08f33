"""``facerig align ACTOR``: the adapter between the actor stage and :mod:`facerig_usd.align.scan_align`.

Reads the rig (base mesh, marker and joint sites) and every scan from the composed stage, aligns each scan on
its own (a scan that fails is reported and the others still aligned), and writes:

- ``layers/align/<scan>.usda`` per scan: ``/Actor/Aligned/<scan>``, a Mesh with the base topology in rig space,
  a per-vertex ``residual`` primvar, FaceRigAlignmentAPI statistics; and the scan's solved rigid transform;
- ``layers/shapes.usda``: the automatic joint rig (a Skeleton with a joint at every marker and joint site), a
  UsdSkel BlendShape per expression (sparse offsets and normal offsets from the aligned neutral) bound to the rig
  mesh with SkelBindingAPI, and each shape's joint offsets (FaceRigShapeJointsAPI).
"""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from pxr import Gf, Sdf, Usd, UsdGeom, UsdSkel, Vt

from facerig_usd.align.regions import DEFAULT_REGION_COUNT, make_regions
from facerig_usd.align.scan_align import ScanAlignment, ScanData, align_scan
from facerig_usd.align.rigid import apply
from facerig_usd.align.solve import RigSolver, ScanSurface, Schedule, vertex_normals
from facerig_usd.align.texture import TextureLayout, TextureReference, texture_reference
from facerig_usd.capture.ingest import set_mesh, triangle_edges
from facerig_usd.errors import FaceRigError
from facerig_usd.stage import open_actor, write_layer
from facerig_usd.validators.rules import region_instances

__all__ = ["RIG_MESH", "RigData", "read_rig", "read_scan", "check_scan", "align_actor", "write_regions"]

RIG_MESH = "/Actor/Rig/Head"
SHAPE_OFFSET_EPSILON = 1e-3  # offsets below this (stage units) are left out of a sparse blendshape


@dataclass
class RigData:
    points: np.ndarray
    triangles: np.ndarray
    counts: np.ndarray
    indices: np.ndarray
    site_names: list[str]
    sites: np.ndarray
    rigid: np.ndarray
    joint_names: list[str]
    joint_vertices: np.ndarray
    corner_uv: np.ndarray | None = None     # (T, 3, 2) rig UVs of the triangles' corners


def _fan_corners(counts: np.ndarray) -> np.ndarray:
    """(T, 3) face-vertex positions of the triangles that fan each polygon."""
    counts = np.asarray(counts, dtype=np.int64)
    per_face = np.maximum(counts - 2, 0)
    start = np.repeat(np.cumsum(counts) - counts, per_face)
    k = np.arange(per_face.sum()) - np.repeat(np.cumsum(per_face) - per_face, per_face) + 1
    return np.stack([start, start + k, start + k + 1], axis=1)


def _triangulate(counts: np.ndarray, indices: np.ndarray) -> np.ndarray:
    return indices[_fan_corners(counts)]


def _corner_uv(prim: Usd.Prim, counts: np.ndarray, indices: np.ndarray, what: str) -> np.ndarray | None:
    """(T, 3, 2) UVs of the fanned triangles' corners from the ``st`` primvar (face-varying or per vertex)."""
    primvar = UsdGeom.PrimvarsAPI(prim).GetPrimvar("st")
    if not primvar or not primvar.HasValue():
        return None
    uv = np.asarray(primvar.Get(), dtype=np.float64)
    index = np.asarray(primvar.GetIndices()) if primvar.IsIndexed() else np.arange(len(uv))
    interpolation = primvar.GetInterpolation()
    if interpolation == UsdGeom.Tokens.faceVarying:
        expected, per = len(indices), "face-vertices"
    elif interpolation in (UsdGeom.Tokens.vertex, UsdGeom.Tokens.varying):
        expected, per = int(indices.max()) + 1 if len(indices) else 0, "vertices"
    else:
        return None
    if len(index) < expected or (len(index) and (index.max() >= len(uv) or index.min() < 0)):
        raise FaceRigError(f"{what}: primvars:st has {len(index)} {interpolation} values for {expected} {per}"
                           + (" or indexes past its values" if len(index) >= expected else ""))
    positions = _fan_corners(counts)
    return uv[index[positions if per == "face-vertices" else indices[positions]]]


def read_rig(stage: Usd.Stage) -> RigData:
    mesh = stage.GetPrimAtPath(RIG_MESH)
    if not mesh or not mesh.IsA(UsdGeom.Mesh):
        raise FaceRigError(f"{stage.GetRootLayer().identifier}: no rig mesh at {RIG_MESH} (run facerig ingest)")
    geom = UsdGeom.Mesh(mesh)
    # the rig as ingest made it: the shapes layer (stronger) puts the aligned neutral on the same mesh as the
    # blendshapes' base, and aligning again must start from the rig, not from the last result
    specs = geom.GetPointsAttr().GetPropertyStack(Usd.TimeCode.Default())
    authored = [spec.default for spec in specs if spec.HasDefaultValue()]
    points = np.asarray(authored[-1] if authored else geom.GetPointsAttr().Get(), dtype=np.float64)
    counts = np.asarray(geom.GetFaceVertexCountsAttr().Get())
    indices = np.asarray(geom.GetFaceVertexIndicesAttr().Get())
    markers = stage.GetPrimAtPath("/Actor/Rig/Markers")
    if not markers:
        raise FaceRigError(f"{stage.GetRootLayer().identifier}: no marker sites at /Actor/Rig/Markers")
    names = list(markers.GetAttribute("names").Get() or [])
    sites = np.asarray(markers.GetAttribute("vertexIndices").Get() or [], dtype=np.int64)
    rigid_names = set(markers.GetAttribute("rigidNames").Get() or [])
    joints = stage.GetPrimAtPath("/Actor/Rig/JointSites")
    joint_names = list(joints.GetAttribute("names").Get() or []) if joints else []
    joint_vertices = np.asarray(joints.GetAttribute("vertexIndices").Get() or [], np.int64) if joints else \
        np.zeros(0, np.int64)
    return RigData(points, _triangulate(counts, indices), counts, indices, names, sites,
                   np.array([n in rigid_names for n in names]), joint_names, joint_vertices,
                   _corner_uv(mesh, counts, indices, RIG_MESH))


def _read_texture(path: str) -> np.ndarray:
    import OpenImageIO as oiio

    image = oiio.ImageBuf(path)
    if image.has_error:
        raise FaceRigError(f"{path}: cannot read the scan texture ({image.geterror()})")
    return np.asarray(image.get_pixels(oiio.FLOAT))[..., :3]


def read_scan(prim: Usd.Prim) -> ScanData:
    name = prim.GetName()
    geom = UsdGeom.Mesh(prim)
    points = geom.GetPointsAttr().Get()
    if points is None or len(points) == 0:
        raise FaceRigError(f"scan '{name}': mesh is empty")
    counts = np.asarray(geom.GetFaceVertexCountsAttr().Get())
    indices = np.asarray(geom.GetFaceVertexIndicesAttr().Get())
    if (counts != 3).any():
        raise FaceRigError(f"scan '{name}': faces must be triangles (ingest triangulates them)")
    triangles = indices.reshape(-1, 3).astype(np.int64)
    corner_uv = _corner_uv(prim, counts, indices, f"scan '{name}'")
    texture = None
    asset = prim.GetAttribute("faceRig:scan:sourceTexture").Get()
    if asset is not None and asset.path:
        if not asset.resolvedPath:
            raise FaceRigError(f"scan '{name}': texture @{asset.path}@ does not exist")
        texture = _read_texture(asset.resolvedPath)
    locators = prim.GetChild("Locators")
    given_names = given_positions = None
    if locators and locators.GetAttribute("source").Get() == "manifest":
        given_names = list(locators.GetAttribute("names").Get())
        given_positions = np.asarray(locators.GetAttribute("positions").Get(), dtype=np.float64)
    return ScanData(name, np.asarray(points, dtype=np.float64), triangles, corner_uv, texture, given_names,
                    given_positions)


def check_scan(scan: ScanData, rig: RigData) -> None:
    """Refuse scans the solve cannot mean anything on: non-manifold, or in other units than the rig."""
    edges = np.sort(triangle_edges(scan.triangles), axis=1).astype(np.int64)
    # one integer per edge: np.unique over rows sorts 5M edges of a 2M-face scan several times slower
    _, counts = np.unique(edges[:, 0] * len(scan.points) + edges[:, 1], return_counts=True)
    shared = int((counts > 2).sum())
    if shared > 0.005 * len(counts):
        raise FaceRigError(f"scan '{scan.name}': non-manifold, {shared} edges are shared by more than two faces")
    scan_size = np.linalg.norm(np.ptp(scan.points, axis=0))
    rig_size = np.linalg.norm(np.ptp(rig.points, axis=0))
    if not 0.5 < scan_size / rig_size < 2.0:
        raise FaceRigError(f"scan '{scan.name}': {scan_size:.4g} across but the rig is {rig_size:.4g}; is it in "
                           f"other units? (set the session's units and ingest again)")


def _write_aligned(actor_dir: Path, rig: RigData, alignment: ScanAlignment,
                   scan_path: Sdf.Path, parameters: dict) -> None:
    with write_layer(actor_dir, "align", part=alignment.name, parameters=parameters) as out:
        UsdGeom.Scope.Define(out, "/Actor/Aligned")
        mesh = UsdGeom.Mesh.Define(out, f"/Actor/Aligned/{alignment.name}")
        set_mesh(mesh, alignment.points, rig.indices, counts=rig.counts)
        residual = np.where(np.isfinite(alignment.result.residual), alignment.result.residual, -1.0)
        primvar = UsdGeom.PrimvarsAPI(mesh).CreatePrimvar("residual", Sdf.ValueTypeNames.FloatArray,
                                                            UsdGeom.Tokens.vertex)
        primvar.Set(Vt.FloatArray.FromNumpy(residual.astype(np.float32)))
        prim = mesh.GetPrim()
        prim.ApplyAPI("FaceRigAlignmentAPI")
        finite = residual[residual >= 0]
        stats = {
            "iterations": alignment.result.iterations, "converged": alignment.result.converged,
            "meanResidual": float(finite.mean()) if len(finite) else 0.0,
            "p95Residual": float(np.percentile(finite, 95)) if len(finite) else 0.0,
            "maxResidual": float(finite.max()) if len(finite) else 0.0,
            "locatorResidual": alignment.result.locator_residual,
            "lockedFraction": float(alignment.result.locked.mean()),
            "flowApplied": alignment.texture is not None,
        }
        if alignment.texture is not None:
            stats.update(flowResidual=alignment.texture.flow_texels, flowCoverage=alignment.texture.valid_fraction,
                         rigidCorrection=alignment.texture.rigid_correction_mm)
        for key, value in stats.items():
            prim.GetAttribute(f"faceRig:alignment:{key}").Set(value)
        prim.GetRelationship("faceRig:alignment:sourceScan").SetTargets([scan_path])
        scan = out.OverridePrim(scan_path)
        scan_to_rig = Gf.Matrix4d(alignment.scan_to_rig.T.tolist())  # Gf is row-vector: transpose
        scan.CreateAttribute("faceRig:scan:rigTransform", Sdf.ValueTypeNames.Matrix4d, False,
                             Sdf.VariabilityUniform).Set(scan_to_rig)


def _write_shapes(actor_dir: Path, rig: RigData, aligned: dict[str, np.ndarray], neutral: str,
                  parameters: dict) -> None:
    base = aligned[neutral]
    joint_names = ["head"] + [f"head/{n}" for n in rig.site_names + rig.joint_names]
    joint_vertices = np.concatenate([rig.sites, rig.joint_vertices]).astype(np.int64)
    base_normals = vertex_normals(base, rig.triangles)
    with write_layer(actor_dir, "shapes", parameters=parameters) as out:
        skeleton = UsdSkel.Skeleton.Define(out, "/Actor/Rig/Skeleton")
        skeleton.GetJointsAttr().Set(joint_names)
        rest = [Gf.Matrix4d(1.0)] + [Gf.Matrix4d(1.0).SetTranslate(Gf.Vec3d(*map(float, base[v])))
                                     for v in joint_vertices]
        # bind (world) and rest (parent-local) transforms: joints hang off the root at the origin
        skeleton.GetBindTransformsAttr().Set(Vt.Matrix4dArray(rest))
        skeleton.GetRestTransformsAttr().Set(Vt.Matrix4dArray(rest))
        head = out.OverridePrim(RIG_MESH)
        # an over in this layer has no type of its own to take the attribute's type from
        head.CreateAttribute("points", Sdf.ValueTypeNames.Point3fArray).Set(
            Vt.Vec3fArray.FromNumpy(base.astype(np.float32)))
        binding = UsdSkel.BindingAPI.Apply(head)
        binding.CreateSkeletonRel().SetTargets([skeleton.GetPath()])
        binding.CreateJointIndicesPrimvar(True, 1).Set([0])
        binding.CreateJointWeightsPrimvar(True, 1).Set([1.0])
        names, targets = [], []
        for name, points in sorted(aligned.items()):
            if name == neutral:
                continue
            offsets = points - base
            moved = np.flatnonzero(np.linalg.norm(offsets, axis=1) > SHAPE_OFFSET_EPSILON)
            shape = UsdSkel.BlendShape.Define(out, f"{RIG_MESH}/{name}")
            shape.GetOffsetsAttr().Set(Vt.Vec3fArray.FromNumpy(offsets[moved].astype(np.float32)))
            shape.GetPointIndicesAttr().Set(Vt.IntArray.FromNumpy(moved.astype(np.int32)))
            normal_offsets = vertex_normals(points, rig.triangles) - base_normals
            shape.GetNormalOffsetsAttr().Set(Vt.Vec3fArray.FromNumpy(normal_offsets[moved].astype(np.float32)))
            shape.GetPrim().ApplyAPI("FaceRigShapeJointsAPI")
            joint_offsets = np.vstack([np.zeros((1, 3)), offsets[joint_vertices]]).astype(np.float32)
            shape.GetPrim().GetAttribute("faceRig:shape:jointOffsets").Set(Vt.Vec3fArray.FromNumpy(joint_offsets))
            names.append(name)
            targets.append(shape.GetPath())
        binding.CreateBlendShapesAttr().Set(names)
        binding.CreateBlendShapeTargetsRel().SetTargets(targets)


def align_actor(actor_dir: Path | str, *, scans: list[str] | None = None, dot_radius: float | None = None,
                texture: bool = True, progress: Callable[[str], None] | None = None
                ) -> tuple[dict[str, ScanAlignment], list[str]]:
    """Align the actor's scans (all, or ``scans``); returns the alignments and the problems of those that
    failed. The neutral is aligned first; with ``texture`` (and rig UVs) every other scan is then refined by
    the optical flow of its texture to the neutral's (the neutral's alignment on disk is used when it is not
    among ``scans``). The shapes layer is rewritten from every aligned scan on disk once the neutral is
    aligned."""
    actor_dir = Path(actor_dir)
    say = progress or (lambda message: None)
    stage = open_actor(actor_dir, load_payloads=False)
    rig = read_rig(stage)
    capture = stage.GetPrimAtPath("/Actor/Capture")
    prims = [p for p in (capture.GetAllChildren() if capture else []) if p.HasAPI("FaceRigScanAPI")]  # unloaded too
    if not prims:
        raise FaceRigError(f"{actor_dir}: no scans under /Actor/Capture (run facerig ingest)")
    known = {p.GetName() for p in prims}
    unknown = sorted(set(scans or []) - known)
    if unknown:
        raise FaceRigError(f"{actor_dir}: no scan named {', '.join(unknown)} (scans: {', '.join(sorted(known))})")
    if dot_radius is None:
        dot_radius = 1.5 * (0.001 / UsdGeom.GetStageMetersPerUnit(stage))  # 1.5 mm in stage units
    neutral = next((p.GetName() for p in prims if p.GetAttribute("faceRig:scan:isNeutral").Get()), None)
    solver = RigSolver(rig.points, rig.triangles)
    layout = None
    if texture and rig.corner_uv is not None:
        layout = TextureLayout.build(rig.points, rig.triangles, rig.corner_uv, rig.sites, rig.rigid)
    parameters = {"dotRadius": dot_radius, "textureRefinement": layout is not None}
    results: dict[str, ScanAlignment] = {}
    problems: list[str] = []
    # the neutral first: its projected texture is what the other scans' textures flow to; when this run does
    # not align it, its alignment on disk is the reference
    prims.sort(key=lambda p: p.GetName() != neutral)
    aligning_neutral = neutral is not None and (not scans or neutral in scans)
    reference = _stored_reference(stage, layout, neutral, say) if layout is not None and not aligning_neutral \
        else None
    for prim in prims:
        if scans and prim.GetName() not in scans:
            continue
        is_neutral = prim.GetName() == neutral
        say(f"align {prim.GetName()}")
        try:
            prim.Load()
            data = read_scan(prim)
            check_scan(data, rig)
            result = align_scan(solver, rig.sites, rig.site_names, data, rigid_sites=rig.rigid,
                                dot_radius=dot_radius, layout=layout, reference=None if is_neutral else reference)
            if is_neutral and layout is not None and data.texture is not None and data.corner_uv is not None:
                reference = _reference(layout, result.points, result.scan_to_rig, data)
            _write_aligned(actor_dir, rig, result, prim.GetPath(), parameters)
            results[prim.GetName()] = result
        except FaceRigError as exc:
            problems.append(str(exc))
            if is_neutral and layout is not None:
                say("the neutral failed: the other scans are not refined by the texture")
        finally:
            prim.Unload()
    aligned = _read_aligned(actor_dir)
    if neutral in aligned:
        _write_shapes(actor_dir, rig, aligned, neutral, parameters)
    elif neutral is not None:
        problems.append(f"scan '{neutral}': the neutral is not aligned, so no blendshapes were written")
    return results, problems


def _stored_reference(stage: Usd.Stage, layout: TextureLayout, neutral: str | None,
                      say: Callable[[str], None]) -> TextureReference | None:
    """The neutral's texture reference from its alignment on disk (when this run does not align it)."""
    if neutral is None:
        say("no neutral scan: the alignment is not refined by the texture")
        return None
    aligned = stage.GetPrimAtPath(f"/Actor/Aligned/{neutral}")
    prim = stage.GetPrimAtPath(f"/Actor/Capture/{neutral}")
    transform = prim.GetAttribute("faceRig:scan:rigTransform").Get() if prim else None
    if not aligned or transform is None:
        say(f"the neutral '{neutral}' is not aligned yet: the alignment is not refined by the texture")
        return None
    say(f"texture reference from the aligned {neutral}")
    prim.Load()
    try:
        data = read_scan(prim)
        if data.texture is None or data.corner_uv is None:
            return None
        points = np.asarray(UsdGeom.Mesh(aligned).GetPointsAttr().Get(), dtype=np.float64)
        return _reference(layout, points, np.asarray(transform, dtype=np.float64).T, data)
    finally:
        prim.Unload()


def _reference(layout: TextureLayout, aligned: np.ndarray, scan_to_rig: np.ndarray, scan: ScanData
               ) -> TextureReference:
    surface = ScanSurface(apply(scan_to_rig, scan.points), scan.triangles)
    return texture_reference(layout, aligned, surface, scan.corner_uv, scan.texture, Schedule().lock_distance[-1])


def _read_aligned(actor_dir: Path) -> dict[str, np.ndarray]:
    stage = open_actor(actor_dir, load_payloads=False)
    group = stage.GetPrimAtPath("/Actor/Aligned")
    return {p.GetName(): np.asarray(UsdGeom.Mesh(p).GetPointsAttr().Get(), dtype=np.float64)
            for p in (group.GetChildren() if group else []) if p.HasAPI("FaceRigAlignmentAPI")}


def write_regions(actor_dir: Path | str, count: int = DEFAULT_REGION_COUNT, replace: bool = False) -> list[str]:
    """``facerig regions``: smooth regions from the marker sites, into ``layers/regions.usda``; refuses to
    replace regions the rig already has unless ``replace``. Returns the region names."""
    actor_dir = Path(actor_dir)
    stage = open_actor(actor_dir, load_payloads=False)
    rig = read_rig(stage)
    existing = region_instances(stage.GetPrimAtPath(RIG_MESH))
    if existing and not replace:
        raise FaceRigError(f"{RIG_MESH} already has {len(existing)} regions ({', '.join(existing)}); pass --replace "
                           "to make new ones from the marker sites")
    weights, assignment = make_regions(rig.points, rig.points[rig.sites], count)
    names = [f"region{k}" for k in range(count)]
    with write_layer(actor_dir, "regions", parameters={"count": count}) as out:
        head = out.OverridePrim(RIG_MESH)
        for name in existing:
            head.RemoveAPI("FaceRigRegionAPI", name)
        for k, name in enumerate(names):
            head.ApplyAPI("FaceRigRegionAPI", name)
            head.GetAttribute(f"faceRegion:{name}:vertexWeights").Set(Vt.FloatArray.FromNumpy(
                weights[:, k].astype(np.float32)))
            head.GetAttribute(f"faceRegion:{name}:joints").Set(
                [f"head/{rig.site_names[i]}" for i in np.flatnonzero(assignment == k)])
    return names
