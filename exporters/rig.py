"""What every exporter reads from an actor: the rig mesh at rest, its bound blendshapes, the skeleton, one solved
take, the eyes and teeth, and the neutral's maps, as numpy arrays (no exporter walks the stage itself).

The rig is what UsdSkel evaluates: the mesh under the SkelRoot ``/Actor/Rig`` with the aligned neutral as its
points, skinned to the skeleton's ``head`` joint, the blendshapes that the take's SkelAnimation names (the
regional ``<shape>__<region>`` split the solve binds), each sparse (``pointIndices``, ``offsets``,
``normalOffsets``).
"""
from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from pxr import Usd, UsdGeom, UsdSkel

from facerig_usd.actor import (ACTOR_PRIM, RIG_EYES, RIG_MESH, RIG_TEETH, SKELETON, neutral_scan_name,
                               read_map_tiles, scan_prims)
from facerig_usd.errors import FaceRigError
from facerig_usd.geometry.mesh import fan_corners

__all__ = ["Shape", "Take", "StaticMesh", "ExportRig", "read_export_rig", "take_names", "check_name",
           "BLENDER_NAME_BYTES", "SOLVE", "portable_name"]

SOLVE = f"{ACTOR_PRIM}/Solve"
BLENDER_NAME_BYTES = 63
"""Blender cuts an ID name (object, shape key, bone) past 63 bytes."""
_PORTABLE = re.compile(r"[A-Za-z_][A-Za-z0-9_]*\Z")


def check_name(name: str, what: str) -> str:
    """``name`` when every DCC keeps it as it is (an ASCII identifier of at most 63 bytes); else FaceRigError."""
    if not _PORTABLE.match(name):
        raise FaceRigError(f"{what} '{name}': not a name every DCC keeps (ASCII letters, digits and _, not "
                           "starting with a digit); Blender, Maya and Houdini would rename it")
    if len(name.encode()) > BLENDER_NAME_BYTES:
        raise FaceRigError(f"{what} '{name}': {len(name.encode())} bytes, more than Blender's "
                           f"{BLENDER_NAME_BYTES}-byte limit on names")
    return name


def portable_name(text: str, fallback: str = "Actor") -> str:
    """``text`` made a name every DCC keeps: other characters as ``_``, no leading digit, at most 63 bytes."""
    name = re.sub(r"_+", "_", re.sub(r"[^A-Za-z0-9_]", "_", text)).strip("_") or fallback
    if name[0].isdigit():
        name = f"_{name}"
    return name[:BLENDER_NAME_BYTES].rstrip("_") or fallback


@dataclass
class Shape:
    """One sparse blendshape: ``indices`` (N,) into the rig's points, ``offsets`` and ``normal_offsets`` (N, 3)."""

    name: str
    indices: np.ndarray
    offsets: np.ndarray
    normal_offsets: np.ndarray | None
    inbetweens: int = 0


@dataclass
class Take:
    """A solved take: integer ``times`` (F,), ``weights`` (F, S) in ``shape_names``' order, the head joint's
    ``head_rotation`` (F, 4) quaternions (x, y, z, w) and ``head_translation`` (F, 3), every joint's
    ``translations``/``rotations``/``scales`` (F, J, ...) in ``joints``' order."""

    name: str
    path: str
    times: np.ndarray
    shape_names: list[str]
    weights: np.ndarray
    joints: list[str]
    translations: np.ndarray
    rotations: np.ndarray
    scales: np.ndarray

    @property
    def head_translation(self) -> np.ndarray:
        return self.translations[:, 0]

    @property
    def head_rotation(self) -> np.ndarray:
        return self.rotations[:, 0]


@dataclass
class StaticMesh:
    """An eye or a row of teeth: triangles, moving rigidly with the head."""

    name: str
    kind: str            # "eye" or "teeth"
    points: np.ndarray
    triangles: np.ndarray


@dataclass
class ExportRig:
    """The rig as exporters read it (stage units and axes; ``up_axis``, ``meters_per_unit`` say which)."""

    actor_dir: Path
    actor: str
    up_axis: str
    meters_per_unit: float
    fps: float
    points: np.ndarray                 # (V, 3) the aligned neutral
    counts: np.ndarray                 # (P,) vertices per face
    indices: np.ndarray                # (sum counts,) face-vertex indices
    uv: np.ndarray | None              # (sum counts, 2) face-varying UVs, one per face-vertex (UDIMs packed)
    joints: list[str]
    bind_transforms: np.ndarray        # (J, 4, 4) row-vector matrices as USD stores them
    rest_transforms: np.ndarray
    shapes: list[Shape]
    take: Take | None
    extras: list[StaticMesh] = field(default_factory=list)
    maps: dict[str, np.ndarray] = field(default_factory=dict)   # diffuse (linear RGB), normal (0.5 n + 0.5), ao
    notes: list[str] = field(default_factory=list)

    @property
    def triangles(self) -> np.ndarray:
        return self.indices[fan_corners(self.counts)]

    def shape(self, name: str) -> Shape:
        return next(s for s in self.shapes if s.name == name)

    def dense_offsets(self) -> np.ndarray:
        """(S, V, 3) every shape's offsets at every vertex."""
        dense = np.zeros((len(self.shapes), len(self.points), 3))
        for i, shape in enumerate(self.shapes):
            dense[i, shape.indices] = shape.offsets
        return dense


def take_names(stage: Usd.Stage) -> list[str]:
    """The solved takes (``/Actor/Solve/<take>/Animation``), sorted."""
    solve = stage.GetPrimAtPath(SOLVE)
    return sorted(p.GetName() for p in (solve.GetChildren() if solve else [])
                  if p.GetChild("Animation") and p.GetChild("Animation").IsA(UsdSkel.Animation))


def _bound_take(stage: Usd.Stage) -> str | None:
    skeleton = stage.GetPrimAtPath(SKELETON)
    targets = UsdSkel.BindingAPI(skeleton).GetAnimationSourceRel().GetTargets() if skeleton else []
    if targets and str(targets[0].GetParentPath().GetParentPath()) == SOLVE:
        return targets[0].GetParentPath().name
    return None


def _read_take(stage: Usd.Stage, name: str, joints: list[str]) -> Take:
    path = f"{SOLVE}/{name}/Animation"
    animation = UsdSkel.Animation(stage.GetPrimAtPath(path))
    blend = animation.GetBlendShapeWeightsAttr()
    times = np.asarray(blend.GetTimeSamples(), np.float64)
    if len(times) == 0:
        raise FaceRigError(f"{path}: the take has no blendShapeWeights time samples")
    if np.any(np.abs(times - np.round(times)) > 1e-6):
        raise FaceRigError(f"{path}: time codes {times[np.abs(times - np.round(times)) > 1e-6][:3].tolist()} are "
                           "not whole frames (solve writes whole frames; rerun facerig solve)")
    shape_names = [str(n) for n in animation.GetBlendShapesAttr().Get() or []]
    weights = np.stack([np.asarray(blend.Get(t), np.float64) for t in times])
    if weights.shape[1] != len(shape_names):
        raise FaceRigError(f"{path}: blendShapeWeights hold {weights.shape[1]} values for "
                           f"{len(shape_names)} blendShapes")
    anim_joints = [str(j) for j in animation.GetJointsAttr().Get() or []]
    order = [anim_joints.index(j) if j in anim_joints else -1 for j in joints]
    translations = np.zeros((len(times), len(joints), 3))
    rotations = np.tile([0.0, 0.0, 0.0, 1.0], (len(times), len(joints), 1))
    scales = np.ones((len(times), len(joints), 3))
    t_attr, r_attr, s_attr = (animation.GetTranslationsAttr(), animation.GetRotationsAttr(),
                              animation.GetScalesAttr())
    for f, t in enumerate(times):
        tr, rot, sc = t_attr.Get(t), r_attr.Get(t), s_attr.Get(t)
        tr = np.asarray(tr, np.float64) if tr is not None else np.zeros((len(anim_joints), 3))
        rot = (np.array([[q.GetImaginary()[0], q.GetImaginary()[1], q.GetImaginary()[2], q.GetReal()] for q in rot])
               if rot is not None else np.tile([0.0, 0.0, 0.0, 1.0], (len(anim_joints), 1)))
        sc = np.asarray(sc, np.float64) if sc is not None else np.ones((len(anim_joints), 3))
        for j, source in enumerate(order):
            if source >= 0:
                translations[f, j], rotations[f, j], scales[f, j] = tr[source], rot[source], sc[source]
    return Take(name, path, np.round(times), shape_names, weights, joints, translations, rotations, scales)


def _packed_uv(mesh: Usd.Prim, counts: np.ndarray, indices: np.ndarray, tiles: list[int]) -> np.ndarray | None:
    """One UV per face-vertex; a UDIM layout's tiles packed side by side in tile order (as the maps are)."""
    primvar = UsdGeom.PrimvarsAPI(mesh).GetPrimvar("st")
    if not primvar or not primvar.HasValue():
        return None
    values = np.asarray(primvar.Get(), np.float64)
    index = np.asarray(primvar.GetIndices()) if primvar.IsIndexed() else np.arange(len(values))
    if primvar.GetInterpolation() == UsdGeom.Tokens.faceVarying:
        uv = values[index]
    else:
        uv = values[index[indices]]
    if len(tiles) <= 1:
        return uv - np.floor(np.clip(uv.min(0), 0, None))   # tile 1001 as [0, 1]
    face = np.repeat(np.arange(len(counts)), counts)
    tile = 1001 + np.floor(uv[:, 0]).astype(int) + 10 * np.floor(uv[:, 1]).astype(int)
    face_tile = np.full(len(counts), 1 << 30)
    np.minimum.at(face_tile, face, tile)
    unknown = sorted(set(face_tile.tolist()) - set(tiles))
    if unknown:
        raise FaceRigError(f"{RIG_MESH}: UVs in tile(s) {unknown} that the neutral's maps do not have ({tiles})")
    column = np.searchsorted(np.asarray(tiles), face_tile)[face]
    lo = np.full((len(counts), 2), np.inf)
    np.minimum.at(lo, face, uv)
    local = uv - np.floor(lo[face])
    out = np.empty_like(uv)
    out[:, 0] = (column + np.clip(local[:, 0], 0.0, 1.0)) / len(tiles)
    out[:, 1] = np.clip(local[:, 1], 0.0, 1.0)
    return out


def _neutral_maps(stage: Usd.Stage) -> tuple[dict[str, np.ndarray], list[int]]:
    """The neutral's diffuse, normal and AO maps, a UDIM layout's tiles side by side."""
    neutral = neutral_scan_name(scan_prims(stage))
    prim = stage.GetPrimAtPath(f"{ACTOR_PRIM}/Maps/{neutral}") if neutral else None
    if not prim or not prim.GetAttribute("faceRig:maps:diffuse").Get():
        return {}, [1001]
    tiles = [int(t) for t in prim.GetAttribute("faceRig:maps:tiles").Get() or [1001]]
    maps = {}
    for key, attribute in (("diffuse", "diffuse"), ("normal", "normal"), ("ao", "ambientOcclusion")):
        image = read_map_tiles(prim, attribute, tiles)
        if image is not None:
            maps[key] = image
    return maps, tiles


def _extras(stage: Usd.Stage) -> list[StaticMesh]:
    out = []
    for group, kind in ((RIG_EYES, "eye"), (RIG_TEETH, "teeth")):
        prim = stage.GetPrimAtPath(group)
        for child in (prim.GetChildren() if prim else []):
            if not child.IsA(UsdGeom.Mesh):
                continue
            mesh = UsdGeom.Mesh(child)
            points = np.asarray(mesh.GetPointsAttr().Get(), np.float64)
            counts = np.asarray(mesh.GetFaceVertexCountsAttr().Get(), np.int64)
            indices = np.asarray(mesh.GetFaceVertexIndicesAttr().Get(), np.int64)
            out.append(StaticMesh(f"{kind}_{child.GetName()}", kind, points, indices[fan_corners(counts)]))
    return out


def read_export_rig(stage: Usd.Stage, actor_dir: Path, *, take: str | None = None,
                    animation: bool = True, maps: bool = True) -> ExportRig:
    """Read the rig and one take (``take``, else the one bound to the skeleton, else the only one) from an
    opened actor stage. ``animation`` False exports the rest pose and every bound shape without a take."""
    where = stage.GetRootLayer().identifier
    mesh = stage.GetPrimAtPath(RIG_MESH)
    if not mesh or not mesh.IsA(UsdGeom.Mesh):
        raise FaceRigError(f"{where}: no rig mesh at {RIG_MESH} (run facerig ingest)")
    skeleton_prim = stage.GetPrimAtPath(SKELETON)
    if not skeleton_prim or not skeleton_prim.IsA(UsdSkel.Skeleton):
        raise FaceRigError(f"{where}: no skeleton at {SKELETON} (run facerig align)")
    binding = UsdSkel.BindingAPI(mesh)
    bound_names = [str(n) for n in binding.GetBlendShapesAttr().Get() or []]
    targets = binding.GetBlendShapeTargetsRel().GetTargets()
    if not bound_names:
        raise FaceRigError(f"{RIG_MESH}: the rig has no blendshapes (run facerig align)")
    if len(targets) != len(bound_names):
        raise FaceRigError(f"{RIG_MESH}: skel:blendShapes has {len(bound_names)} names and skel:blendShapeTargets "
                           f"{len(targets)} targets")
    geom = UsdGeom.Mesh(mesh)
    points = np.asarray(geom.GetPointsAttr().Get(), np.float64)
    counts = np.asarray(geom.GetFaceVertexCountsAttr().Get(), np.int64)
    indices = np.asarray(geom.GetFaceVertexIndicesAttr().Get(), np.int64)
    skeleton = UsdSkel.Skeleton(skeleton_prim)
    joints = [str(j) for j in skeleton.GetJointsAttr().Get()]
    bind = np.asarray(skeleton.GetBindTransformsAttr().Get(), np.float64).reshape(-1, 4, 4)
    rest = np.asarray(skeleton.GetRestTransformsAttr().Get(), np.float64).reshape(-1, 4, 4)
    mirrored = [joints[i] for i in np.flatnonzero(np.linalg.det(bind[:, :3, :3]) < 0)]
    if mirrored:
        raise FaceRigError(f"{SKELETON}: the bind transform of joint(s) {', '.join(mirrored[:5])} is mirrored "
                           "(negative determinant); Blender skips the skeletal animation of such a skeleton")
    for joint in joints:
        check_name(joint.rsplit("/", 1)[-1], f"{SKELETON} joint")
    notes: list[str] = []
    chosen = None
    if animation:
        names = take_names(stage)
        if not names:
            raise FaceRigError(f"{where}: the actor has no solved take to export (run facerig solve, or export the "
                               "rest pose with --no-animation)")
        if take is not None and take not in names:
            raise FaceRigError(f"{where}: no solved take '{take}' (the takes are {', '.join(names)})")
        name = take or _bound_take(stage) or (names[0] if len(names) == 1 else None)
        if name is None:
            raise FaceRigError(f"{where}: {len(names)} solved takes and none bound; choose one with --take "
                               f"({', '.join(names)})")
        chosen = _read_take(stage, name, joints)
        wanted = chosen.shape_names
    else:
        wanted = bound_names
    by_name = dict(zip(bound_names, targets))
    shapes = []
    for name in wanted:
        if name not in by_name:
            notes.append(f"the take names blendshape '{name}', which the rig mesh does not bind: left out")
            continue
        check_name(name, f"{RIG_MESH} blendshape")
        shape = UsdSkel.BlendShape(stage.GetPrimAtPath(by_name[name]))
        if not shape:
            raise FaceRigError(f"{RIG_MESH}: blendshape target {by_name[name]} of '{name}' is not a BlendShape")
        offsets = np.asarray(shape.GetOffsetsAttr().Get() or [], np.float64).reshape(-1, 3)
        point_indices = shape.GetPointIndicesAttr().Get()
        point_indices = (np.asarray(point_indices, np.int64) if point_indices is not None and len(point_indices)
                         else np.arange(len(offsets)))
        normal_offsets = shape.GetNormalOffsetsAttr().Get()
        normal_offsets = np.asarray(normal_offsets, np.float64).reshape(-1, 3) if normal_offsets else None
        shapes.append(Shape(name, point_indices, offsets, normal_offsets, len(shape.GetInbetweens())))
    if chosen is not None:
        keep = [chosen.shape_names.index(s.name) for s in shapes]
        chosen.weights = chosen.weights[:, keep]
        chosen.shape_names = [s.name for s in shapes]
    images, tiles = _neutral_maps(stage) if maps else ({}, [1001])
    uv = _packed_uv(mesh, counts, indices, tiles)
    actor_prim = stage.GetPrimAtPath(ACTOR_PRIM)
    label = str(actor_prim.GetAttribute("faceRig:actor").Get() or "") if actor_prim else ""
    actor = portable_name(label)
    if label and actor != label:
        notes.append(f"the actor '{label}' is named {actor} in the asset (a name every DCC keeps)")
    return ExportRig(Path(actor_dir), actor, str(UsdGeom.GetStageUpAxis(stage)),
                     float(UsdGeom.GetStageMetersPerUnit(stage) or 0.01), float(stage.GetTimeCodesPerSecond()),
                     points, counts, indices, uv, joints, bind, rest, shapes, chosen, _extras(stage), images, notes)
