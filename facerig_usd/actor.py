"""What an actor stage holds and where: its prim paths and the read and write helpers every stage tool shares.

:mod:`facerig_usd.stage` is the folder (layers, provenance, atomic writes); this module is the content: the
rig, the scans, the aligned shapes, as numpy arrays, and the authoring of a mesh.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from pxr import Gf, Sdf, Usd, UsdGeom, Vt

from facerig_usd.errors import FaceRigError
from facerig_usd.files import image_spec, read_image
from facerig_usd.geometry.mesh import fan_corners
from facerig_usd.stage import ACTOR_PRIM, allowed_roots, check_inside

__all__ = ["read_map_tiles", "observed_joints", "OBSERVED_BY_DOT", "OBSERVED_BY_SURFACE", "ACTOR_PRIM", "RIG", "RIG_MESH", "RIG_MARKERS", "RIG_JOINT_SITES", "RIG_EYES", "RIG_TEETH", "SKELETON", "CAPTURE", "ALIGNED",
           "MOCAP", "MAPS", "COMPRESSION", "EYES", "TEETH", "SOLVE", "RENDER", "RENDER_FRAMES", "REGIONAL_SEPARATOR", "RigData", "ScanData", "read_rig", "read_scan", "scan_prims", "neutral_scan_name",
           "read_aligned", "read_shapes", "EyeSphere", "read_eyes", "mm_per_unit", "region_instances", "region_vertex_weights", "corner_uv", "triangulate", "set_mesh"]

RIG = f"{ACTOR_PRIM}/Rig"
RIG_MESH = f"{RIG}/Head"
RIG_MARKERS = f"{RIG}/Markers"
RIG_JOINT_SITES = f"{RIG}/JointSites"
RIG_EYES = f"{RIG}/Eyes"
RIG_TEETH = f"{RIG}/Teeth"
SKELETON = f"{RIG}/Skeleton"
CAPTURE = f"{ACTOR_PRIM}/Capture"
ALIGNED = f"{ACTOR_PRIM}/Aligned"
MOCAP = f"{ACTOR_PRIM}/Mocap"
MAPS = f"{ACTOR_PRIM}/Maps"
"""Each scan's map set (``facerig maps``)."""
COMPRESSION = f"{ACTOR_PRIM}/Compression"
"""The PCA bases and region masks (``facerig compress``)."""
EYES = f"{ACTOR_PRIM}/Eyes"
TEETH = f"{ACTOR_PRIM}/Teeth"
SOLVE = f"{ACTOR_PRIM}/Solve"
RENDER = f"{ACTOR_PRIM}/Render"
RENDER_FRAMES = f"{RENDER}/Frames"
REGIONAL_SEPARATOR = "__"
"""Between a shape's name and a region's in the name of a regional blendshape (``smile__mouthLeft``)."""


@dataclass
class RigData:
    """The base mesh as ingest wrote it, its marker and joint sites."""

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
    dot_radius: float | None = None         # the painted dots' radius from the manifest, stage units


@dataclass
class ScanData:
    """A cleaned scan in its own frame, as ingest wrote it (stage units)."""

    name: str
    points: np.ndarray
    triangles: np.ndarray
    corner_uv: np.ndarray | None = None     # (F, 3, 2) atlas coordinates
    texture: np.ndarray | None = None       # (H, W, 3) float
    given_names: list[str] | None = None    # locators from the manifest, if any
    given_positions: np.ndarray | None = None
    texture_encoding: str = "srgb"          # "srgb" (8/16-bit images) or "linear" (floating point: EXR)


def triangulate(counts: np.ndarray, indices: np.ndarray) -> np.ndarray:
    """(T, 3) vertex indices of the triangles that fan each polygon."""
    return np.asarray(indices)[fan_corners(counts)]


def corner_uv(prim: Usd.Prim, counts: np.ndarray, indices: np.ndarray, what: str) -> np.ndarray | None:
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
    positions = fan_corners(counts)
    return uv[index[positions if per == "face-vertices" else indices[positions]]]


def _mesh_arrays(prim: Usd.Prim, what: str, points=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    geom = UsdGeom.Mesh(prim)
    points = geom.GetPointsAttr().Get() if points is None else points
    if points is None or len(points) == 0:
        raise FaceRigError(f"{what}: mesh is empty")
    points = np.asarray(points, dtype=np.float64)
    counts = np.asarray(geom.GetFaceVertexCountsAttr().Get() or [], np.int64)
    indices = np.asarray(geom.GetFaceVertexIndicesAttr().Get() or [], np.int64)
    if counts.sum() != len(indices) or (len(indices) and (indices.min() < 0 or indices.max() >= len(points))):
        raise FaceRigError(f"{what}: faceVertexCounts and faceVertexIndices do not describe faces of its "
                           f"{len(points)} points")
    if not np.isfinite(points).all():
        raise FaceRigError(f"{what}: point {int(np.flatnonzero(~np.isfinite(points).all(1))[0])} is NaN or "
                           "infinite")
    return points, counts, indices


def read_rig(stage: Usd.Stage) -> RigData:
    """The base mesh as ingest made it (not the aligned neutral the shapes layer puts on the same prim), its
    marker sites (which of them rigid) and joint sites."""
    where = stage.GetRootLayer().identifier
    mesh = stage.GetPrimAtPath(RIG_MESH)
    if not mesh or not mesh.IsA(UsdGeom.Mesh):
        raise FaceRigError(f"{where}: no rig mesh at {RIG_MESH} (run facerig ingest)")
    geom = UsdGeom.Mesh(mesh)
    # the shapes layer (stronger) puts the aligned neutral on the mesh as the blendshapes' base; aligning
    # again must start from the rig: the weakest authored value
    specs = geom.GetPointsAttr().GetPropertyStack(Usd.TimeCode.Default())
    authored = [spec.default for spec in specs if spec.HasDefaultValue()]
    points, counts, indices = _mesh_arrays(mesh, RIG_MESH, authored[-1] if authored else None)
    markers = stage.GetPrimAtPath(RIG_MARKERS)
    if not markers:
        raise FaceRigError(f"{where}: no marker sites at {RIG_MARKERS}")
    names = list(markers.GetAttribute("names").Get() or [])
    sites = np.asarray(markers.GetAttribute("vertexIndices").Get() or [], dtype=np.int64)
    if len(names) != len(sites) or (len(sites) and (sites.min() < 0 or sites.max() >= len(points))):
        raise FaceRigError(f"{where}: {RIG_MARKERS} has {len(names)} names and {len(sites)} vertex indices, "
                           f"which must match and index the rig's {len(points)} points")
    rigid_names = set(markers.GetAttribute("rigidNames").Get() or [])
    dot_radius = markers.GetAttribute("dotRadius").Get()
    joints = stage.GetPrimAtPath(RIG_JOINT_SITES)
    joint_names = list(joints.GetAttribute("names").Get() or []) if joints else []
    joint_vertices = np.asarray(joints.GetAttribute("vertexIndices").Get() or [], np.int64) if joints else \
        np.zeros(0, np.int64)
    return RigData(points, triangulate(counts, indices), counts, indices, names, sites,
                   np.array([n in rigid_names for n in names], bool), joint_names, joint_vertices,
                   corner_uv(mesh, counts, indices, RIG_MESH), float(dot_radius) if dot_radius else None)


def scan_prims(stage: Usd.Stage) -> list[Usd.Prim]:
    """The scan prims under /Actor/Capture, loaded or not."""
    capture = stage.GetPrimAtPath(CAPTURE)
    return [p for p in (capture.GetAllChildren() if capture else []) if p.HasAPI("FaceRigScanAPI")]


def neutral_scan_name(prims: list[Usd.Prim]) -> str | None:
    return next((p.GetName() for p in prims if p.GetAttribute("faceRig:scan:isNeutral").Get()), None)


def read_scan(prim: Usd.Prim) -> ScanData:
    """A loaded scan prim's triangles, corner UVs, texture (decoded) and manifest locators."""
    name = prim.GetName()
    what = f"scan '{name}'"
    points, counts, indices = _mesh_arrays(prim, what)
    if (counts != 3).any():
        raise FaceRigError(f"{what}: faces must be triangles (ingest triangulates them)")
    triangles = indices.reshape(-1, 3)
    uv = corner_uv(prim, counts, indices, what)
    texture, encoding = None, "srgb"
    asset = prim.GetAttribute("faceRig:scan:sourceTexture").Get()
    if asset is not None and asset.path:
        if not asset.resolvedPath:
            raise FaceRigError(f"{what}: texture @{asset.path}@ does not exist")
        path = check_inside(asset.resolvedPath, allowed_roots(prim.GetStage().GetRootLayer()), f"{what}: texture")
        texture = read_image(path, f"the texture of {what}")
        encoding = "linear" if image_spec(path, f"the texture of {what}")[3] else "srgb"
    locators = prim.GetChild("Locators")
    given_names = given_positions = None
    if locators and locators.GetAttribute("source").Get() == "manifest":
        given_names = list(locators.GetAttribute("names").Get())
        given_positions = np.asarray(locators.GetAttribute("positions").Get(), dtype=np.float64)
    return ScanData(name, points, triangles, uv, texture, given_names, given_positions, encoding)


@dataclass
class EyeSphere:
    """One of the rig's eyeballs (``/Actor/Rig/Eyes/*``, FaceRigEyeAPI): its mesh and the sphere ingest fitted."""

    name: str
    points: np.ndarray
    triangles: np.ndarray
    centre: np.ndarray
    radius: float


def read_eyes(stage: Usd.Stage) -> list[EyeSphere]:
    """The rig's eyeballs, in the order of ``/Actor/Rig/Eyes``' children; empty when the rig has none."""
    group = stage.GetPrimAtPath(RIG_EYES)
    out = []
    for prim in (group.GetChildren() if group else []):
        if not prim.HasAPI("FaceRigEyeAPI"):
            continue
        mesh = UsdGeom.Mesh(prim)
        points = np.asarray(mesh.GetPointsAttr().Get(), np.float64)
        counts = np.asarray(mesh.GetFaceVertexCountsAttr().Get(), np.int64)
        if len(counts) and (counts != 3).any():
            raise FaceRigError(f"{prim.GetPath()}: an eye mesh must be triangles (as ingest writes it)")
        triangles = np.asarray(mesh.GetFaceVertexIndicesAttr().Get(), np.int64).reshape(-1, 3)
        radius = float(prim.GetAttribute("faceRig:eye:radius").Get() or 0.0)
        if not radius > 0:
            raise FaceRigError(f"{prim.GetPath()}: faceRig:eye:radius must be positive, not {radius}")
        centre = np.asarray(prim.GetAttribute("faceRig:eye:center").Get(), np.float64)
        out.append(EyeSphere(prim.GetName(), points, triangles, centre, radius))
    return out


def read_aligned(stage: Usd.Stage) -> dict[str, np.ndarray]:
    """Every aligned shape's points, by scan name."""
    group = stage.GetPrimAtPath(ALIGNED)
    return {p.GetName(): np.asarray(UsdGeom.Mesh(p).GetPointsAttr().Get(), dtype=np.float64)
            for p in (group.GetChildren() if group else []) if p.HasAPI("FaceRigAlignmentAPI")}


def read_shapes(stage: Usd.Stage) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """The rig as its blendshapes define it, composed (an edit of the neutral, an artist's fix included): the
    neutral (the rig mesh's points) and every whole blendshape's points by name (not the regional ones the solve
    adds); FaceRigError before ``facerig align`` has written them."""
    from pxr import UsdSkel

    head = stage.GetPrimAtPath(RIG_MESH)
    binding = UsdSkel.BindingAPI(head) if head else None
    names = list(binding.GetBlendShapesAttr().Get() or []) if binding else []
    targets = list(binding.GetBlendShapeTargetsRel().GetTargets()) if binding else []
    if not names:
        raise FaceRigError(f"{RIG_MESH}: the rig has no blendshapes (run facerig align)")
    base = np.asarray(UsdGeom.Mesh(head).GetPointsAttr().Get(), np.float64)
    shapes = {}
    for name, target in zip(names, targets):
        prim = stage.GetPrimAtPath(target)
        if not prim or prim.HasAttribute("faceRig:regional:shape"):
            continue
        blend = UsdSkel.BlendShape(prim)
        offsets = np.asarray(blend.GetOffsetsAttr().Get() or [], np.float64).reshape(-1, 3)
        indices = np.asarray(blend.GetPointIndicesAttr().Get() or [], np.int64)
        if len(indices) != len(offsets) or (len(indices) and (indices.min() < 0 or indices.max() >= len(base))):
            raise FaceRigError(f"{target}: {len(offsets)} offsets and {len(indices)} pointIndices, which must "
                               f"match and index the rig's {len(base)} points")
        points = base.copy()
        points[indices] += offsets
        shapes[str(name)] = points
    return base, shapes


OBSERVED_BY_DOT = 1.0
"""A joint site's offset on a scan where its dot was labelled."""
OBSERVED_BY_SURFACE = 0.5
"""A joint site's offset on a scan with no dot there, where the skin was locked to the scan's surface."""


def observed_joints(stage: Usd.Stage, rig: RigData) -> dict[str, np.ndarray]:
    """Per aligned scan, how far it showed each joint of the rig's skeleton (the head, the marker sites, the
    joint sites without a dot): :data:`OBSERVED_BY_DOT` where the site's dot was labelled
    (``faceRig:alignment:siteLabelled``) and the scan's surface lies under it (``faceRig:alignment:jointShown``),
    :data:`OBSERVED_BY_SURFACE` where only one of the two holds (no dot; or a dot at the scan's border), 0 where
    neither (inferred: past the scan's border, in a hole). Scans aligned before these were recorded are missing
    from the result.""" 
    group = stage.GetPrimAtPath(ALIGNED)
    out = {}
    joints = len(rig.sites) + len(rig.joint_vertices)
    for prim in group.GetChildren() if group else []:
        if not prim.HasAPI("FaceRigAlignmentAPI"):
            continue
        labelled = prim.GetAttribute("faceRig:alignment:siteLabelled").Get()
        shown = prim.GetAttribute("faceRig:alignment:jointShown").Get()
        if not labelled or len(labelled) != len(rig.sites) or not shown or len(shown) != joints:
            continue
        shown = np.asarray(shown, bool)
        seen = np.where(shown, OBSERVED_BY_SURFACE, 0.0)
        dot = np.asarray(labelled, bool)
        # a labelled dot at the scan's border (a dot the border cuts, its centre pulled towards the rim) is
        # trusted as far as the surface there
        seen[:len(rig.sites)] = np.where(dot & shown[:len(rig.sites)], OBSERVED_BY_DOT,
                                         np.where(dot, OBSERVED_BY_SURFACE, seen[:len(rig.sites)]))
        out[prim.GetName()] = np.concatenate([[1.0], seen])        # the head joint: the rigid pose, always known
    return out


def read_map_tiles(prim: Usd.Prim, attribute: str, tiles: list[int]) -> np.ndarray | None:
    """The map that ``prim``'s ``faceRig:maps:<attribute>`` names, a UDIM layout's ``tiles`` side by side in
    tile order (None when the attribute names no file); FaceRigError naming each tile file that is missing."""
    attr = prim.GetAttribute(f"faceRig:maps:{attribute}")
    asset = attr.Get() if attr else None
    if asset is None or not asset.path:
        return None
    pattern = asset.resolvedPath or asset.path
    if "<UDIM>" in asset.path or not asset.resolvedPath:
        pattern = attr.GetPropertyStack()[0].layer.ComputeAbsolutePath(asset.path)
    files = [Path(pattern.replace("<UDIM>", str(tile))) for tile in tiles]
    missing = [str(f) for f in files if not f.exists()]
    if missing:
        raise FaceRigError(f"{prim.GetPath()}: faceRig:maps:{attribute} names {', '.join(missing)}, which does not "
                           "exist (run facerig maps again)")
    return np.concatenate([read_image(f, f"{prim.GetPath()} {attribute}") for f in files], axis=1)


def mm_per_unit(stage: Usd.Stage) -> float:
    """Millimetres per stage unit (metersPerUnit; 1 mm when unauthored, the actors' own unit)."""
    return (UsdGeom.GetStageMetersPerUnit(stage) or 0.001) * 1000.0


def region_instances(prim: Usd.Prim) -> list[str]:
    """The names of the FaceRigRegionAPI instances applied to a prim."""
    return [name.split(":", 1)[1] for name in prim.GetAppliedSchemas() if name.startswith("FaceRigRegionAPI:")]


def region_vertex_weights(stage: Usd.Stage, vertex_count: int) -> tuple[list[str], np.ndarray]:
    """The rig's regions and their (V, R) vertex weights; FaceRigError when it has none or a region's weights
    do not cover the rig's vertices."""
    head = stage.GetPrimAtPath(RIG_MESH)
    regions = region_instances(head) if head else []
    if not regions:
        raise FaceRigError(f"{RIG_MESH}: the rig has no regions (FaceRigRegionAPI); run `facerig regions` first")
    columns = []
    for region in regions:
        weights = np.asarray(head.GetAttribute(f"faceRegion:{region}:vertexWeights").Get() or [], np.float64)
        if len(weights) != vertex_count:
            raise FaceRigError(f"{RIG_MESH}: region '{region}' has {len(weights)} vertexWeights for the rig's "
                               f"{vertex_count} vertices")
        columns.append(weights)
    return regions, np.stack(columns, axis=1)


def set_mesh(mesh: UsdGeom.Mesh, points: np.ndarray, faces: np.ndarray, uv=None, uv_index=None,
             counts: np.ndarray | None = None) -> None:
    """Author a polygon mesh: points, topology (triangles, or ``counts`` per face with flat ``faces``),
    extent, no subdivision, and a face-varying ``st`` primvar when UVs are given."""
    mesh.GetPointsAttr().Set(Vt.Vec3fArray.FromNumpy(points.astype(np.float32)))
    counts = np.full(len(faces), 3, np.int32) if counts is None else np.asarray(counts, np.int32)
    mesh.GetFaceVertexCountsAttr().Set(Vt.IntArray.FromNumpy(counts))
    mesh.GetFaceVertexIndicesAttr().Set(Vt.IntArray.FromNumpy(np.asarray(faces).astype(np.int32).ravel()))
    mesh.GetSubdivisionSchemeAttr().Set(UsdGeom.Tokens.none)
    lo, hi = points.min(0), points.max(0)
    mesh.GetExtentAttr().Set([Gf.Vec3f(*map(float, lo)), Gf.Vec3f(*map(float, hi))])
    if uv is not None:
        primvar = UsdGeom.PrimvarsAPI(mesh).CreatePrimvar("st", Sdf.ValueTypeNames.TexCoord2fArray,
                                                            UsdGeom.Tokens.faceVarying)
        primvar.Set(Vt.Vec2fArray.FromNumpy(uv.astype(np.float32)))
        primvar.SetIndices(Vt.IntArray.FromNumpy(uv_index.astype(np.int32).ravel()))
