"""``facerig solve ACTOR``: the adapter between the actor stage and the mocap solve of :mod:`.take`.

It reads the rig's marker and joint sites, its regions, the aligned shapes' joint offsets
(FaceRigShapeJointsAPI) and every mocap take ingest stored (``/Actor/Mocap/<take>``, a time-sampled
FaceRigLocatorSet, confidence 0 in gaps), and writes:

- ``layers/regional.usda``: every blendshape split by the rig's region weights into ``<shape>__<region>``
  (offsets times the region's vertex weight), bound to the rig mesh beside the whole shapes, so that the
  per-region weights of the talk ("do this for each region separately") are what UsdSkel evaluates; the
  regions sum to one, so equal weights in every region give the whole shape back;
- ``layers/solve/<take>.usda`` per take (composed by ``layers/solve.usda``): ``/Actor/Solve/<take>/Animation``
  (a SkelAnimation of the rig's skeleton: the head joint carries the head's rigid motion, every marker joint
  its trajectory in the head's frame, every joint site without a dot where a contour tracker saw it
  (the take carries it under the joint site's name) or else where the solved shapes put it; the regional
  ``blendShapeWeights``), ``Settings`` (FaceRigSolverSettings: what was used and the residuals) and, when the
  actor is compressed, ``Diffuse``/``Normal``/``AO`` (FaceRigTextureWeights: every frame's per-region PCA
  weights). The skeleton's variant set ``take`` picks the take it plays.

The shapes the dots barely see (:func:`.take.unseen_shapes`: the eyelids') are left out of the markers'
solve; where the take tracks the joint sites they move, they are fitted to those joints, else they stay 0.

A take that cannot be solved is named with its frame or marker and the others still solved (exit 1); nothing
of it is written.
"""
from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
from pxr import Gf, Sdf, Usd, UsdGeom, UsdSkel, Vt
from scipy.spatial.transform import Rotation, Slerp

from facerig_usd.actor import (COMPRESSION, MOCAP, SOLVE, REGIONAL_SEPARATOR, RIG_MESH, SKELETON, mm_per_unit, neutral_scan_name,
                               read_rig, region_vertex_weights, scan_prims)
from facerig_usd.align.shapes import SHAPE_OFFSET_EPSILON
from facerig_usd.errors import FaceRigError
from facerig_usd.progress import Progress, quiet
from facerig_usd.solve.frames import texture_weights
from facerig_usd.solve.take import CHANNEL_MODES, FLAGGED_BELOW, METHODS, SolveRig, site_trust, TakeSolution, UnsolvableTake, evaluate_sites, \
    solve_take, unseen_shapes
from facerig_usd.pipeline import part_inputs
from facerig_usd.stage import (actor_lock, allowed_roots, check_inside, file_sha256, is_current, open_actor,
                               set_time_range, write_layer)

__all__ = ["bound_take_range", "SolveSettings", "solve_actor", "read_takes", "SOLVE"]

"""A regional blendshape is named ``<shape>__<region>``."""


@dataclass(frozen=True)
class SolveSettings:
    """The solve's parameters (recorded in each take's layer, so that an unchanged take is skipped)."""

    channels: str = "threeChannel"
    method: str = "nnls"
    weight_max: float = 1.0
    excluded: tuple[str, ...] = ()
    max_gap: int = 10
    region_prior: float = 0.1
    min_marker_share: float = 0.25
    trust_inferred: bool = False
    """Trust the offsets that the scans did not show (inferred, skin past a scan's border) like the observed
    ones; by default a marker site where any shape's offset was only inferred is left out of the solve, unless
    its region has nothing better."""

    def __post_init__(self) -> None:
        if self.channels not in CHANNEL_MODES:
            raise FaceRigError(f"channel mode must be one of {', '.join(CHANNEL_MODES)}, not '{self.channels}'")
        if self.method not in METHODS:
            raise FaceRigError(f"method must be one of {', '.join(METHODS)}, not '{self.method}'")
        if not (np.isfinite(self.region_prior) and self.region_prior >= 0):
            raise FaceRigError(f"the region prior must be a number >= 0, not {self.region_prior}")
        if not (np.isfinite(self.min_marker_share) and 0 <= self.min_marker_share <= 1):
            raise FaceRigError(f"the least marker share must be between 0 and 1, not {self.min_marker_share}")


@dataclass
class _Take:
    name: str
    path: Sdf.Path | None             # the take's prim on the actor's stage (None: read from a file)
    fps: float
    times: np.ndarray                 # (F,) stage time codes of the take's frames
    positions: np.ndarray             # (F, M, 3) per rig site, NaN where unseen
    missing: list[str] = field(default_factory=list)
    unknown: list[str] = field(default_factory=list)
    where: str = ""                   # how messages name it: its prim path, or file and prim path
    source_file: Path | None = None   # a joint animation read from a file (its hash keys the rerun)
    tracked: np.ndarray | None = None  # (F, T, 3) per joint site without a dot (a contour tracker's), NaN: none


@dataclass
class _Rig:
    joints: list[str]
    joint_rest: np.ndarray            # (J, 3), J = 1 + sites + joint sites (the skeleton's order)
    joint_offsets: np.ndarray         # (S, J, 3)
    joint_region_weights: np.ndarray  # (J, R)
    sites: SolveRig
    shapes: list[str]
    targets: list[Sdf.Path]
    regions: list[str]
    vertex_weights: np.ndarray        # (V, R)
    neutral: str | None
    joint_confidence: np.ndarray | None = None   # (S, J) how far the scans showed each offset; None: not recorded


def _read_rig(stage: Usd.Stage) -> _Rig:
    rig = read_rig(stage)
    head = stage.GetPrimAtPath(RIG_MESH)
    skeleton = UsdSkel.Skeleton(stage.GetPrimAtPath(SKELETON))
    if not skeleton:
        raise FaceRigError(f"{SKELETON}: no skeleton (run `facerig align`: it writes the joint rig)")
    joints = list(skeleton.GetJointsAttr().Get() or [])
    expected = ["head"] + [f"head/{n}" for n in rig.site_names + rig.joint_names]
    if joints != expected:
        raise FaceRigError(f"{SKELETON}: its joints are not the rig's marker and joint sites (the rig changed "
                           "since it was aligned; run `facerig align` again)")
    rest = np.array([np.asarray(m.ExtractTranslation()) for m in skeleton.GetRestTransformsAttr().Get()])
    binding = UsdSkel.BindingAPI(head)
    names = list(binding.GetBlendShapesAttr().Get() or [])
    targets = list(binding.GetBlendShapeTargetsRel().GetTargets())
    shapes, paths, offsets, confidences = [], [], [], []
    for name, target in zip(names, targets):
        prim = stage.GetPrimAtPath(target)
        if prim and prim.HasAttribute("faceRig:regional:shape"):
            continue
        if not prim or not prim.HasAPI("FaceRigShapeJointsAPI"):
            raise FaceRigError(f"{target}: blendshape '{name}' has no joint offsets (FaceRigShapeJointsAPI); "
                               "the solve defines shapes by joints (run `facerig align` again)")
        values = np.asarray(prim.GetAttribute("faceRig:shape:jointOffsets").Get() or [], np.float64)
        if values.shape != (len(joints), 3) or not np.isfinite(values).all():
            raise FaceRigError(f"{target}: blendshape '{name}' has {len(values)} joint offsets for the skeleton's "
                               f"{len(joints)} joints" if values.shape[:1] != (len(joints),) else
                               f"{target}: blendshape '{name}' has a joint offset that is not finite")
        confidence = np.asarray(prim.GetAttribute("faceRig:shape:jointConfidence").Get() or [], np.float64)
        if len(confidence) not in (0, len(joints)):
            raise FaceRigError(f"{target}: blendshape '{name}' has {len(confidence)} joint confidences for the "
                               f"skeleton's {len(joints)} joints (run `facerig align` again)")
        shapes.append(name)
        paths.append(target)
        offsets.append(values)
        confidences.append(confidence if len(confidence) else None)
    if not shapes:
        raise FaceRigError(f"{RIG_MESH}: the rig has no blendshapes to solve for (run `facerig align`)")
    regions, vertex_weights = region_vertex_weights(stage, len(rig.points))
    joint_vertices = np.concatenate([[rig.sites[0] if len(rig.sites) else 0], rig.sites, rig.joint_vertices])
    joint_region = vertex_weights[joint_vertices]
    joint_region[0] = 0.0                  # the head joint is the root: no shape moves it
    offsets = np.stack(offsets)
    site_joints = np.arange(1, 1 + len(rig.sites))
    free_joints = np.arange(1 + len(rig.sites), len(joints))      # joint sites without a dot
    tracked = SolveRig(list(rig.joint_names), rest[free_joints], np.zeros(len(free_joints), bool), shapes,
                       offsets[:, free_joints], regions, joint_region[free_joints]) if len(free_joints) else None
    sites = SolveRig(rig.site_names, rest[site_joints], rig.rigid, shapes, offsets[:, site_joints], regions,
                     joint_region[site_joints], tracked=tracked)
    recorded = None
    if all(c is not None for c in confidences):
        recorded = np.clip(np.stack(confidences), 0.0, 1.0)
    return _Rig(joints, rest, offsets, joint_region, sites, shapes, paths, regions, vertex_weights,
                neutral_scan_name(scan_prims(stage)), recorded)


def _split_tracked(take: _Take, markers: int) -> _Take:
    """A take read against the marker sites and then the joint sites: the joint sites' columns as ``tracked``
    (None where the take has none of them)."""
    tracked = take.positions[:, markers:]
    take.tracked = tracked if np.isfinite(tracked).any() else None
    take.positions = take.positions[:, :markers]
    return take


def read_takes(stage: Usd.Stage, site_names: list[str], tracked_names: list[str] = ()
               ) -> tuple[list[_Take], dict[str, str]]:
    """Every mocap take as positions per rig site (and per joint site without a dot, ``tracked_names``, where
    it tracks them): the FaceRigLocatorSets ingest wrote and any SkelAnimation of the rig's joints composed
    under /Actor/Mocap; and by take name the problem of each take that cannot be read (named with its marker
    or joint and frame)."""
    mocap = stage.GetPrimAtPath(MOCAP)
    takes, problems = [], {}
    index = {name: i for i, name in enumerate(list(site_names) + list(tracked_names))}
    skeleton = UsdSkel.Skeleton(stage.GetPrimAtPath(SKELETON))
    for prim in mocap.GetChildren() if mocap else []:
        try:
            if prim.GetTypeName() == "FaceRigLocatorSet":
                takes.append(_split_tracked(_read_take(prim, index, len(site_names)), len(site_names)))
            elif prim.IsA(UsdSkel.Animation):
                takes.append(_split_tracked(joint_animation_take(prim, index, skeleton, prim.GetName(),
                                                                 prim.GetPath(), len(site_names)), len(site_names)))
        except UnsolvableTake as exc:
            problems[prim.GetName()] = f"take '{prim.GetName()}' ({prim.GetPath()}): {exc}"
    return takes, problems


def joint_animation_takes(path: Path, stage: Usd.Stage, site_names: list[str], tracked_names: list[str] = ()
                          ) -> tuple[list[_Take], dict[str, str]]:
    """The SkelAnimations of a USD file (the rig's joints animated elsewhere) as takes: named after the file,
    or ``<file>_<prim>`` where it holds several."""
    where = str(path)
    layer_stage = Usd.Stage.Open(str(path)) if path.exists() else None
    if layer_stage is None:
        raise FaceRigError(f"{where}: no such USD file (--joint-animation)")
    animations = [p for p in layer_stage.Traverse() if p.IsA(UsdSkel.Animation)]
    if not animations:
        raise FaceRigError(f"{where}: holds no SkelAnimation (--joint-animation)")
    index = {name: i for i, name in enumerate(list(site_names) + list(tracked_names))}
    skeleton = UsdSkel.Skeleton(stage.GetPrimAtPath(SKELETON))
    takes, problems = [], {}
    for prim in animations:
        name = path.stem if len(animations) == 1 else f"{path.stem}_{prim.GetName()}"
        try:
            take = _split_tracked(joint_animation_take(prim, index, skeleton, name, None, len(site_names)),
                                  len(site_names))
            take.where, take.source_file = f"{where}:{prim.GetPath()}", path
            takes.append(take)
        except UnsolvableTake as exc:
            problems[name] = f"take '{name}' ({where}:{prim.GetPath()}): {exc}"
    return takes, problems


def joint_animation_take(prim: Usd.Prim, index: dict[str, int], skeleton: UsdSkel.Skeleton, name: str,
                         path: Sdf.Path | None, markers: int | None = None) -> _Take:
    """A SkelAnimation of the rig's joints (``head``, ``head/<site>``) as a take: every marker joint's position
    in the skeleton's space at each of its time samples, as UsdSkel composes the joints (the animation's local
    transforms over the skeleton's rest transforms for the joints it leaves out). Joints are exact: every
    animated marker is seen in every frame."""
    if not skeleton:
        raise UnsolvableTake(f"the actor has no skeleton at {SKELETON} to read joint animation against (run "
                             "facerig align)")
    query = UsdSkel.Cache().GetAnimQuery(prim)
    if not query:
        raise UnsolvableTake("not a SkelAnimation UsdSkel can read")
    animated = list(query.GetJointOrder())
    joints = list(skeleton.GetJointsAttr().Get() or [])
    site_of = {f"head/{site}": i for site, i in index.items()}
    shared = [j for j in animated if j in site_of and j in joints]
    marker_joints = {f"head/{site}" for site in list(index)[:markers]}
    if not any(j in marker_joints for j in shared):
        raise UnsolvableTake(f"none of its {len(animated)} joints ({', '.join(animated[:5])}"
                             f"{', ...' if len(animated) > 5 else ''}) is one of the rig's marker joints "
                             "(head/<marker site>)")
    times = np.asarray(query.GetJointTransformTimeSamples(), np.float64)
    if not len(times):
        raise UnsolvableTake("no time-sampled joint transforms: it is not a take")
    rest = skeleton.GetRestTransformsAttr().Get()
    if rest is None or len(rest) != len(joints):
        raise UnsolvableTake(f"{SKELETON} has {0 if rest is None else len(rest)} rest transforms for its "
                             f"{len(joints)} joints")
    mapper = UsdSkel.AnimMapper(animated, joints)
    topology = UsdSkel.Topology(joints)
    joint_index = {j: k for k, j in enumerate(joints)}
    out = np.full((len(times), len(index), 3), np.nan)
    for f, t in enumerate(times):
        local = mapper.RemapTransforms(query.ComputeJointLocalTransforms(t), Vt.Matrix4dArray(rest))
        world = UsdSkel.ConcatJointTransforms(topology, local)
        for joint in shared:
            position = np.asarray(world[joint_index[joint]].ExtractTranslation(), np.float64)
            if not np.isfinite(position).all():
                raise UnsolvableTake(f"frame {_frame_label(t)}: joint '{joint}' is not finite")
            out[f, site_of[joint]] = position
    fps = prim.GetStage().GetTimeCodesPerSecond()
    animated_sites = {j.split("/", 1)[1] for j in shared}
    missing = [n for n in list(index)[:markers] if n not in animated_sites]
    unknown = [j for j in animated if j != "head" and j not in site_of]
    return _Take(name, path, fps, times, out, missing, unknown, str(path) if path else "")


def _read_take(prim: Usd.Prim, index: dict[str, int], markers: int | None = None) -> _Take:
    """A FaceRigLocatorSet take per site of ``index``, whose first ``markers`` (default all) are the marker
    sites: it must share one of those, and only those count as missing."""
    marker_names = list(index)[:markers]
    names = list(prim.GetAttribute("names").Get() or [])
    positions_attr, confidence_attr = prim.GetAttribute("positions"), prim.GetAttribute("confidence")
    times = np.asarray(positions_attr.GetTimeSamples(), np.float64)
    if not len(times):
        raise UnsolvableTake("no time-sampled positions: it is not a take")
    shared = [n for n in names if n in set(marker_names)]
    if not shared:
        raise UnsolvableTake(f"none of its {len(names)} markers ({', '.join(names[:5])}"
                             f"{', ...' if len(names) > 5 else ''}) is one of the rig's marker sites")
    columns = np.array([index.get(n, -1) for n in names])
    out = np.full((len(times), len(index), 3), np.nan)
    stage_fps = prim.GetStage().GetTimeCodesPerSecond()
    fps_attr = prim.GetAttribute("faceRig:take:framesPerSecond")
    fps = float(fps_attr.Get()) if fps_attr and fps_attr.HasAuthoredValue() else stage_fps
    for f, t in enumerate(times):
        points = np.asarray(positions_attr.Get(t), np.float64)
        confidence = confidence_attr.Get(t) if confidence_attr.HasAuthoredValue() else None
        confidence = np.ones(len(points)) if confidence is None else np.asarray(confidence, np.float64)
        if points.shape != (len(names), 3) or len(confidence) != len(names):
            raise UnsolvableTake(f"frame {_frame_label(t)}: {len(points)} positions and {len(confidence)} "
                                 f"confidences for its {len(names)} markers")
        seen = confidence > 0
        bad = np.flatnonzero(seen & ~np.isfinite(points).all(1))
        if len(bad):
            raise UnsolvableTake(f"frame {_frame_label(t)}: marker '{names[bad[0]]}' is not finite "
                                 f"({points[bad[0]].tolist()}) but has confidence {confidence[bad[0]]:g}")
        keep = seen & (columns >= 0)
        out[f, columns[keep]] = points[keep]
    missing = [n for n in marker_names if n not in set(names)]
    unknown = [n for n in names if n not in index]
    return _Take(prim.GetName(), prim.GetPath(), fps, times, out, missing, unknown, str(prim.GetPath()))


def _frame_label(time_code: float) -> str:
    return f"{time_code:g}"


def _resampling(take: _Take, stage_fps: float) -> tuple[str, int]:
    """How the take's frames become the stage's: ("none" | "decimated" | "interpolated", factor)."""
    ratio = take.fps / stage_fps
    if abs(ratio - 1) < 1e-9:
        return "none", 1
    if ratio > 1 and abs(ratio - round(ratio)) < 1e-6:
        return "decimated", int(round(ratio))
    if ratio < 1 and abs(1 / ratio - round(1 / ratio)) < 1e-6:
        return "interpolated", int(round(1 / ratio))
    raise UnsolvableTake(f"recorded at {take.fps:g} frames/s, which does not divide the stage's {stage_fps:g} "
                         "time codes per second nor they it; resample the take to a rate that does (for example "
                         f"{stage_fps:g} or {2 * stage_fps:g} frames/s) before ingest")


def _slerp_interpolate(times: np.ndarray, transforms: np.ndarray, out_times: np.ndarray) -> np.ndarray:
    rotations = Slerp(times, Rotation.from_matrix(transforms[:, :3, :3]))(out_times).as_matrix()
    out = np.tile(np.eye(4), (len(out_times), 1, 1))
    out[:, :3, :3] = rotations
    for c in range(3):
        out[:, c, 3] = np.interp(out_times, times, transforms[:, c, 3])
    return out


def _linear(times: np.ndarray, values: np.ndarray, out_times: np.ndarray) -> np.ndarray:
    flat = values.reshape(len(times), -1)
    position = np.interp(out_times, times, np.arange(len(times), dtype=np.float64))
    low = np.floor(position).astype(int)
    high = np.minimum(low + 1, len(times) - 1)
    frac = (position - low)[:, None]
    return ((1 - frac) * flat[low] + frac * flat[high]).reshape((len(out_times),) + values.shape[1:])


def _regional_names(shapes: list[str], regions: list[str]) -> list[str]:
    return [f"{shape}{REGIONAL_SEPARATOR}{region}" for region in regions for shape in shapes]


def _write_regional(actor_dir: Path, stage: Usd.Stage, rig: _Rig) -> list[str]:
    """``layers/regional.usda``: every blendshape split by the region weights, bound beside the whole ones."""
    names = _regional_names(rig.shapes, rig.regions)
    clash = sorted(set(names) & set(rig.shapes))
    if clash:
        raise FaceRigError(f"{RIG_MESH}: blendshape '{clash[0]}' has the name of a regional shape "
                           f"(<shape>{REGIONAL_SEPARATOR}<region>); rename the scan")
    parameters = {"epsilon": SHAPE_OFFSET_EPSILON}
    if is_current(actor_dir, "regional", parameters=parameters,
                  inputs=part_inputs(actor_dir, "regional")):
        return names
    with write_layer(actor_dir, "regional", parameters=parameters,
                     inputs=part_inputs(actor_dir, "regional")) as out:
        head = out.OverridePrim(RIG_MESH)
        sources = []
        for source in rig.targets:
            blend = UsdSkel.BlendShape(stage.GetPrimAtPath(source))
            offsets = np.asarray(blend.GetOffsetsAttr().Get(), np.float64)
            normals = np.asarray(blend.GetNormalOffsetsAttr().Get() or np.zeros_like(offsets), np.float64)
            sources.append((offsets, normals, np.asarray(blend.GetPointIndicesAttr().Get(), np.int64)))
        targets = []
        for r, region in enumerate(rig.regions):
            for shape, (offsets, normals, indices) in zip(rig.shapes, sources):
                weight = rig.vertex_weights[indices, r][:, None]
                part = offsets * weight
                keep = np.linalg.norm(part, axis=1) > SHAPE_OFFSET_EPSILON
                regional = UsdSkel.BlendShape.Define(out, f"{RIG_MESH}/{shape}{REGIONAL_SEPARATOR}{region}")
                regional.GetOffsetsAttr().Set(Vt.Vec3fArray.FromNumpy(part[keep].astype(np.float32)))
                regional.GetPointIndicesAttr().Set(Vt.IntArray.FromNumpy(indices[keep].astype(np.int32)))
                regional.GetNormalOffsetsAttr().Set(Vt.Vec3fArray.FromNumpy(
                    (normals[keep] * weight[keep]).astype(np.float32)))
                prim = regional.GetPrim()
                prim.CreateAttribute("faceRig:regional:shape", Sdf.ValueTypeNames.Token, True,
                                     Sdf.VariabilityUniform).Set(shape)
                prim.CreateAttribute("faceRig:regional:region", Sdf.ValueTypeNames.Token, True,
                                     Sdf.VariabilityUniform).Set(region)
                targets.append(regional.GetPath())
        binding = UsdSkel.BindingAPI.Apply(head)
        binding.CreateBlendShapesAttr().Set(list(rig.shapes) + names)
        binding.CreateBlendShapeTargetsRel().SetTargets(list(rig.targets) + targets)
    return names


def _texture_bases(stage: Usd.Stage, rig: _Rig) -> dict[str, dict]:
    """Every PCA basis of the compression with each shape's (C, R, K) weights, regions in the rig's order."""
    out = {}
    group = stage.GetPrimAtPath(COMPRESSION)
    for prim in group.GetChildren() if group else []:
        if prim.GetTypeName() != "FaceRigPCABasis":
            continue
        names = list(prim.GetAttribute("shapeNames").Get() or [])
        regions = list(prim.GetAttribute("regionNames").Get() or [])
        channels = int(prim.GetAttribute("sampleChannels").Get() or 1)
        count = int(prim.GetAttribute("componentCount").Get() or 0)
        values = np.asarray(prim.GetAttribute("shapeWeights").Get() or [], np.float64)
        if rig.neutral not in names or sorted(regions) != sorted(rig.regions) or \
                len(values) != len(names) * channels * len(regions) * count:
            raise FaceRigError(f"{prim.GetPath()}: its shapes or regions are not the rig's (compressed before the "
                               "rig changed; run `facerig compress` again)")
        per_shape = values.reshape(len(names), channels, len(regions), count)
        order = [regions.index(r) for r in rig.regions]
        out[prim.GetName()] = {"path": prim.GetPath(), "regions": regions,
                               "weights": {n: per_shape[i][:, order] for i, n in enumerate(names)}}
    return out


def solve_actor(actor_dir: Path | str, settings: SolveSettings | None = None, *, takes: list[str] | None = None,
                force: bool = False, progress: Progress | None = None,
                joint_animations: list[Path] | tuple[Path, ...] = ()) -> dict:
    """Solve the actor's mocap takes and the ``joint_animations`` (USD files with SkelAnimations of the rig's
    joints); returns each take's result and the problems (takes not solved)."""
    actor_dir = Path(actor_dir).resolve()
    settings = settings or SolveSettings()
    progress = progress or quiet()
    with actor_lock(actor_dir):
        stage = open_actor(actor_dir, load_payloads=False)
        rig = _read_rig(stage)
        unknown = sorted(set(settings.excluded) - set(rig.shapes))
        if unknown:
            raise FaceRigError(f"{RIG_MESH}: --exclude names '{unknown[0]}', which is none of the rig's "
                               f"blendshapes ({', '.join(rig.shapes)})")
        tracked_names = rig.sites.tracked.site_names if rig.sites.tracked is not None else []
        all_takes, problems = read_takes(stage, rig.sites.site_names, tracked_names)
        for file in joint_animations:
            path = check_inside(file, allowed_roots(stage.GetRootLayer()), "joint animation")
            extra, extra_problems = joint_animation_takes(path, stage, rig.sites.site_names, tracked_names)
            clash = sorted(({t.name for t in extra} | set(extra_problems)) & ({t.name for t in all_takes} |
                                                                               set(problems)))
            if clash:
                raise FaceRigError(f"{path}: its take '{clash[0]}' has the name of a take the actor has; rename "
                                   "the file")
            all_takes += extra
            problems.update(extra_problems)
        known = {t.name for t in all_takes} | set(problems)
        if takes:
            missing = [t for t in takes if t not in known]
            if missing:
                raise FaceRigError(f"{MOCAP}: no take '{missing[0]}' (the actor's takes: "
                                   f"{', '.join(sorted(known)) or 'none'})")
            all_takes = [t for t in all_takes if t.name in takes]
            problems = {name: text for name, text in problems.items() if name in takes}
        if not all_takes and not problems:
            raise FaceRigError(f"{MOCAP}: the actor has no mocap takes to solve (the session's takes[])")
        unseen = unseen_shapes(rig.sites.offsets, rig.joint_offsets[:, 1 + len(rig.sites.site_names):],
                               settings.min_marker_share)
        user_excluded = np.array([s in settings.excluded for s in rig.shapes])
        unseen &= ~user_excluded
        excluded = user_excluded | unseen
        if excluded.all():
            raise FaceRigError(f"{RIG_MESH}: every blendshape is excluded from the solve (--exclude, and the shapes "
                               f"the markers barely see: {', '.join(np.asarray(rig.shapes)[unseen]) or 'none'})")
        if unseen.any():
            progress.note(f"left to the joints (the markers see less than {settings.min_marker_share:g} of their "
                          f"motion's energy): {', '.join(np.asarray(rig.shapes)[unseen])}")
        trust, left_out, kept = np.ones(len(rig.sites.site_names)), [], []
        if rig.joint_confidence is not None:
            site_joints = np.arange(1, 1 + len(rig.sites.site_names))
            trust, out_mask, kept_mask = site_trust(rig.joint_confidence[:, site_joints], ~excluded,
                                                    rig.sites.site_region, trust_inferred=settings.trust_inferred)
            left_out = [n for n, o in zip(rig.sites.site_names, out_mask) if o]
            kept = [n for n, k in zip(rig.sites.site_names, kept_mask) if k]
            if left_out:
                progress.note(f"left out of the solve, their offsets only inferred on some shape's scan (no dot, no "
                              f"scan surface there): {', '.join(left_out)}")
            if kept:
                progress.note(f"kept though only inferred, their regions having no marker better seen: "
                              f"{', '.join(kept)}")
        regional = _write_regional(actor_dir, stage, rig)
        bases = _texture_bases(stage, rig)
        results = {}
        for take in all_takes:
            parameters = {**asdict(settings), "take": take.name}
            if take.source_file is not None:
                parameters["jointAnimation"] = {"file": str(take.source_file), "sha256": file_sha256(take.source_file)}
            if not force and is_current(actor_dir, "solve", parameters=parameters, part=take.name,
                                            inputs=part_inputs(actor_dir, "solve", take.name)):
                results[take.name] = {"status": "current"}
                progress.note(f"{take.name}: current (its inputs and settings did not change); --force to solve "
                              "it again")
                continue
            progress.item(take.name, 3, f"solve {len(take.times)} frames")
            started = time.perf_counter()
            try:
                mode, factor = _resampling(take, stage.GetTimeCodesPerSecond())
                solution = solve_take(rig.sites, take.positions, channels=settings.channels,
                                      method=settings.method, weight_max=settings.weight_max,
                                      excluded=user_excluded, joint_driven=unseen, tracked=take.tracked,
                                      max_gap=settings.max_gap, region_prior=settings.region_prior,
                                      site_trust=trust)
            except UnsolvableTake as exc:
                problems[take.name] = f"take '{take.name}' ({take.where}): {exc}"
                progress.finish(take.name, "not solved")
                continue
            progress.step(take.name, "write the animation")
            summary = _write_take(actor_dir, stage, rig, take, solution, settings, parameters, regional, bases,
                                  mode, factor, [s for s, e in zip(rig.shapes, excluded) if e], trust)
            summary["inferred_markers_left_out"], summary["inferred_markers_kept"] = left_out, kept
            summary["seconds"] = time.perf_counter() - started
            results[take.name] = summary
            progress.finish(take.name, f"{summary['frames']} frames, residual mean {summary['residual_mean_mm']:.3f}"
                                       f" mm, p95 {summary['residual_p95_mm']:.3f} mm")
        if results:
            bound_take_range(actor_dir)
    return {"actor": str(actor_dir), "takes": results, "problems": list(problems.values())}


def bound_take_range(actor_dir: Path) -> None:
    """The actor plays the take bound to the skeleton: its first and last time codes as the stage's range."""
    stage = open_actor(actor_dir, load_payloads=False)
    skeleton = stage.GetPrimAtPath(SKELETON)
    targets = UsdSkel.BindingAPI(skeleton).GetAnimationSourceRel().GetTargets() if skeleton else []
    animation = UsdSkel.Animation(stage.GetPrimAtPath(targets[0])) if targets else None
    times = animation.GetBlendShapeWeightsAttr().GetTimeSamples() if animation else []
    set_time_range(actor_dir, times[0] if times else None, times[-1] if times else None)


def _write_take(actor_dir: Path, stage: Usd.Stage, rig: _Rig, take: _Take, solution: TakeSolution,
                settings: SolveSettings, parameters: dict, regional: list[str], bases: dict, mode: str,
                factor: int, excluded: list[str], trust: np.ndarray) -> dict:
    mm = mm_per_unit(stage)
    residual = solution.residual
    seen_residual = residual[np.isfinite(residual)]
    joint_all = SolveRig(rig.joints, rig.joint_rest, np.zeros(len(rig.joints), bool), rig.shapes,
                         rig.joint_offsets, rig.regions, rig.joint_region_weights)
    joints = evaluate_sites(joint_all, solution.weights)                       # (F, J, 3) in the head's frame
    sites = slice(1, 1 + len(rig.sites.site_names))
    measured = np.isfinite(solution.local).all(-1)
    joints[:, sites] = np.where(measured[..., None], solution.local, joints[:, sites])
    tracked_joints: list[str] = []
    if solution.tracked is not None:
        # the joint sites a tracker gave: animated directly ("just use joint animation"), where it saw them
        free = slice(1 + len(rig.sites.site_names), len(rig.joints))
        tracked_seen = np.isfinite(solution.tracked).all(-1)
        joints[:, free] = np.where(tracked_seen[..., None], solution.tracked, joints[:, free])
        tracked_joints = [n for n, seen in zip(rig.sites.tracked.site_names, tracked_seen.any(0)) if seen]
        fitted = evaluate_sites(rig.sites.tracked, solution.weights)
        tracked_residual = np.linalg.norm(fitted - solution.tracked, axis=-1)[tracked_seen]
    joints[:, 0] = 0.0
    head, weights, times = solution.head, solution.weights, take.times
    if mode == "decimated":
        keep = np.flatnonzero(np.abs(times - np.round(times)) < 1e-6)
        head, weights, joints, times = head[keep], weights[keep], joints[keep], np.round(times[keep])
    elif mode == "interpolated":
        out_times = np.arange(np.ceil(times[0]), np.floor(times[-1]) + 1)
        head = _slerp_interpolate(times, head, out_times)
        weights = _linear(times, weights, out_times)
        joints = _linear(times, joints, out_times)
        times = out_times
    path = f"{SOLVE}/{take.name}"
    robust = (solution.marker_weights if solution.marker_weights is not None
              else np.ones(len(rig.sites.site_names)))
    flagged = [n for n, w in zip(rig.sites.site_names, robust) if w < FLAGGED_BELOW]
    marker_weights = robust * trust
    summary = {
        "frames": int(len(times)), "take_frames": int(len(take.times)), "take_fps": take.fps,
        "stage_fps": stage.GetTimeCodesPerSecond(), "resampling": mode, "factor": factor,
        "frame_range": [float(times[0]), float(times[-1])],
        "residual_mean_mm": float(seen_residual.mean() * mm) if len(seen_residual) else float("nan"),
        "residual_p95_mm": float(np.percentile(seen_residual, 95) * mm) if len(seen_residual) else float("nan"),
        "residual_max_mm": float(seen_residual.max() * mm) if len(seen_residual) else float("nan"),
        "filled_samples": int(solution.filled.sum()), "unsolved_samples": int((~measured & ~solution.outliers).sum()),
        "outlier_samples": int(solution.outliers.sum()),
        "missing_markers": take.missing, "unknown_markers": take.unknown, "excluded_shapes": excluded,
        "tracked_joints": tracked_joints,
        "tracked_residual_mean_mm": float(tracked_residual.mean() * mm) if tracked_joints else None,
        "nonzero_weights": float((weights > 0).mean()), "animation": f"{path}/Animation",
        "texture_weights": sorted(bases),
        "flagged_markers": flagged,
        "marker_weights": {n: float(w) for n, w in zip(rig.sites.site_names, robust)},
        "marker_trust": {n: float(w) for n, w in zip(rig.sites.site_names, trust)},
    }
    with write_layer(actor_dir, "solve", parameters=parameters, part=take.name,
                     inputs=part_inputs(actor_dir, "solve", take.name)) as out:
        UsdGeom.Scope.Define(out, SOLVE)
        UsdGeom.Scope.Define(out, path)
        animation = UsdSkel.Animation.Define(out, f"{path}/Animation")
        animation.GetJointsAttr().Set(rig.joints)
        animation.GetBlendShapesAttr().Set(regional)
        animation.GetScalesAttr().Set(Vt.Vec3hArray(len(rig.joints), Gf.Vec3h(1, 1, 1)))
        translations, rotations = animation.GetTranslationsAttr(), animation.GetRotationsAttr()
        blend = animation.GetBlendShapeWeightsAttr()
        # (x, y, z, w), as scipy writes them and VtQuatfArray holds them; every joint but the head unrotated
        quats = np.tile(np.float32([0.0, 0.0, 0.0, 1.0]), (len(times), len(rig.joints), 1))
        quats[:, 0] = Rotation.from_matrix(head[:, :3, :3]).as_quat()
        for f, t in enumerate(times):
            moved = joints[f].copy()
            moved[0] = head[f, :3, 3]
            translations.Set(Vt.Vec3fArray.FromNumpy(moved.astype(np.float32)), float(t))
            rotations.Set(Vt.QuatfArray.FromNumpy(quats[f]), float(t))
            blend.Set(Vt.FloatArray.FromNumpy(weights[f].reshape(-1).astype(np.float32)), float(t))
        solver = out.DefinePrim(f"{path}/Settings", "FaceRigSolverSettings")
        solver.GetAttribute("channelMode").Set(settings.channels)
        solver.GetAttribute("method").Set(settings.method)
        solver.GetAttribute("excludedShapes").Set(excluded)
        solver.GetAttribute("regionPrior").Set(float(settings.region_prior))
        solver.GetAttribute("minMarkerShare").Set(float(settings.min_marker_share))
        solver.GetAttribute("weightMin").Set(0.0)
        solver.GetAttribute("weightMax").Set(float(settings.weight_max))
        solver.GetRelationship("skeleton").SetTargets([Sdf.Path(SKELETON)])
        if take.path is not None:
            solver.GetRelationship("take").SetTargets([take.path])
        solver.GetAttribute("regions").Set(rig.regions)
        solver.GetAttribute("takeFramesPerSecond").Set(float(take.fps))
        solver.GetAttribute("resampling").Set(mode)
        solver.GetAttribute("maxGapFrames").Set(int(settings.max_gap))
        solver.GetAttribute("filledSamples").Set(summary["filled_samples"])
        solver.GetAttribute("unsolvedSamples").Set(summary["unsolved_samples"])
        solver.GetAttribute("outlierSamples").Set(summary["outlier_samples"])
        solver.GetAttribute("missingMarkers").Set(take.missing)
        solver.GetAttribute("markerWeights").Set(Vt.FloatArray.FromNumpy(np.asarray(marker_weights, np.float32)))
        solver.GetAttribute("flaggedMarkers").Set(flagged)
        for key in ("mean", "p95", "max"):
            value = summary[f"residual_{key}_mm"] / mm
            solver.GetAttribute(f"residual{key.capitalize() if key != 'p95' else 'P95'}").Set(float(value))
        for name, basis in bases.items():
            prim = out.DefinePrim(f"{path}/{name}", "FaceRigTextureWeights")
            prim.GetRelationship("basis").SetTargets([basis["path"]])
            per_frame = texture_weights(basis["weights"], rig.neutral, weights, rig.shapes)   # (F, C, R, K)
            back = [rig.regions.index(r) for r in basis["regions"]]                     # the basis's order
            attr = prim.GetAttribute("weights")
            for f, t in enumerate(times):
                attr.Set(Vt.FloatArray.FromNumpy(per_frame[f][:, back].reshape(-1).astype(np.float32)), float(t))
        skeleton = out.OverridePrim(SKELETON)
        UsdSkel.BindingAPI.Apply(skeleton)
        variants = skeleton.GetVariantSets().AddVariantSet("take")
        variants.AddVariant(take.name)
        variants.SetVariantSelection(take.name)
        with variants.GetVariantEditContext():
            skeleton.CreateRelationship("skel:animationSource").SetTargets([animation.GetPath()])
    return summary
