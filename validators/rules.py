"""The FaceRig validation rules, registered with OpenUSD's ``UsdValidation`` registry.

Each rule is a plain function with the ``UsdValidation`` Python signature (``(prim, timeRange)`` for prim
rules, ``(stage, timeRange)`` for stage rules) returning ``ValidationError`` objects whose sites are the
offending prims. A finding's identifier is ``faceRig:<Rule>.<ErrorName>``, as OpenUSD's own validators do.
"""
from __future__ import annotations

import itertools

import os
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from pxr import Sdf, Usd, UsdGeom, UsdSkel, UsdValidation

from facerig_usd.actor import ALIGNED, RIG_MESH, region_instances
from facerig_usd.schema import SCHEMA_VERSION

__all__ = ["Rule", "RULES", "KEYWORD", "register_rules", "PARTITION_TOLERANCE", "STAGE_LAYERS_NEEDED"]

PARTITION_TOLERANCE = 1e-3
"""How far the region weights of a vertex may sum from one (weights are painted and stored as float32)."""

_Error = UsdValidation.ValidationErrorType.Error
_Warn = UsdValidation.ValidationErrorType.Warn


@dataclass(frozen=True)
class Rule:
    """One validator: its name (without the ``faceRig:`` prefix), what it checks, and where it runs."""

    name: str
    doc: str
    function: Callable
    kind: str = "prim"  # "prim" or "stage"
    schema_types: tuple[str, ...] = field(default_factory=tuple)


def _finding(error_name: str, prim: Usd.Prim, message: str, severity=_Error) -> UsdValidation.ValidationError:
    site = UsdValidation.ValidationErrorSite(prim.GetStage(), prim.GetPath())
    return UsdValidation.ValidationError(error_name, severity, [site], message)


def _stage_finding(error_name: str, stage: Usd.Stage, message: str, severity=_Error):
    site = UsdValidation.ValidationErrorSite(stage, Sdf.Path.absoluteRootPath)
    return UsdValidation.ValidationError(error_name, severity, [site], message)


def _sample_times(attr: Usd.Attribute) -> list:
    times = list(attr.GetTimeSamples())
    if attr.HasAuthoredValue() and not times:
        times = [Usd.TimeCode.Default()]
    return times


def _frame(time) -> str:
    return "default value" if isinstance(time, Usd.TimeCode) and time.IsDefault() else f"frame {float(time):g}"


def _point_count(prim: Usd.Prim) -> int | None:
    points = UsdGeom.Mesh(prim).GetPointsAttr().Get() if prim.IsA(UsdGeom.Mesh) else None
    return None if points is None else len(points)


# --- regions -----------------------------------------------------------------------------------------------

def check_region_partition(prim: Usd.Prim, time_range=None) -> list:
    """Region weights form a partition of unity: one weight in [0, 1] per vertex and region, summing to one."""
    regions = region_instances(prim)
    if not regions:
        return []
    count = _point_count(prim)
    findings, total = [], None
    for region in regions:
        weights = prim.GetAttribute(f"faceRegion:{region}:vertexWeights").Get()
        weights = np.zeros(0) if weights is None else np.asarray(weights, dtype=np.float64)
        if count is not None and len(weights) != count:
            findings.append(_finding("WeightCountMismatch", prim,
                                     f"region '{region}' has {len(weights)} vertex weights for {count} points"))
            continue
        bad = np.flatnonzero(~np.isfinite(weights) | (weights < -PARTITION_TOLERANCE)
                             | (weights > 1 + PARTITION_TOLERANCE))
        if len(bad):
            findings.append(_finding("WeightOutOfRange", prim,
                                     f"region '{region}': {len(bad)} weights outside [0, 1], first at vertex "
                                     f"{bad[0]} ({weights[bad[0]]:g})"))
        total = weights.copy() if total is None else total + weights
    if findings or total is None:
        return findings
    off = np.flatnonzero(np.abs(total - 1.0) > PARTITION_TOLERANCE)
    if len(off):
        worst = off[np.argmax(np.abs(total[off] - 1.0))]
        findings.append(_finding("NotPartitionOfUnity", prim,
                                 f"region weights of {len(off)} of {len(total)} vertices do not sum to one; "
                                 f"vertex {worst} sums to {total[worst]:.4g} over {len(regions)} regions"))
    return findings


# --- blendshapes -------------------------------------------------------------------------------------------

def check_blendshape_targets(prim: Usd.Prim, time_range=None) -> list:
    """Every ``skel:blendShapes`` name has a BlendShape target, and the target's offsets fit the mesh."""
    binding = UsdSkel.BindingAPI(prim)
    names_attr = binding.GetBlendShapesAttr()
    if not names_attr.HasAuthoredValue() and not binding.GetBlendShapeTargetsRel().HasAuthoredTargets():
        return []
    names = list(names_attr.Get() or [])
    targets = binding.GetBlendShapeTargetsRel().GetTargets()
    findings = []
    if len(names) != len(targets):
        findings.append(_finding("CountMismatch", prim,
                                 f"{len(names)} skel:blendShapes names but {len(targets)} skel:blendShapeTargets"))
    count = _point_count(prim)
    for name, path in zip(names, targets):
        target = prim.GetStage().GetPrimAtPath(path)
        if not target or not target.IsA(UsdSkel.BlendShape):
            findings.append(_finding("MissingTarget", prim,
                                     f"blendshape '{name}' targets {path}, which is not a BlendShape prim"))
            continue
        if count is None:
            continue
        shape = UsdSkel.BlendShape(target)
        offsets = shape.GetOffsetsAttr().Get() or []
        indices = shape.GetPointIndicesAttr().Get()
        if indices is None or len(indices) == 0:
            if len(offsets) != count:
                findings.append(_finding("OffsetCountMismatch", prim,
                                         f"blendshape '{name}' ({path}) has {len(offsets)} offsets and no "
                                         f"pointIndices, but the mesh has {count} points"))
        else:
            idx = np.asarray(indices)
            if idx.min() < 0 or idx.max() >= count:
                findings.append(_finding("IndexOutOfRange", prim,
                                         f"blendshape '{name}' ({path}) has pointIndices in "
                                         f"[{idx.min()}, {idx.max()}] but the mesh has {count} points"))
    return findings


def check_blendshape_point_indices(prim: Usd.Prim, time_range=None) -> list:
    """A BlendShape's pointIndices (when authored) and normalOffsets have one entry per offset, no duplicates."""
    shape = UsdSkel.BlendShape(prim)
    offsets = shape.GetOffsetsAttr().Get() or []
    findings = []
    indices = shape.GetPointIndicesAttr().Get()
    if indices is not None and len(indices) > 0:
        if len(indices) != len(offsets):
            findings.append(_finding("IndicesLengthMismatch", prim,
                                     f"{len(indices)} pointIndices for {len(offsets)} offsets"))
        elif len(set(indices)) != len(indices):
            findings.append(_finding("DuplicateIndices", prim, "pointIndices name the same point more than once"))
    normals = shape.GetNormalOffsetsAttr().Get()
    if normals is not None and len(normals) not in (0, len(offsets)):
        findings.append(_finding("NormalOffsetsLengthMismatch", prim,
                                 f"{len(normals)} normalOffsets for {len(offsets)} offsets"))
    return findings


def check_shape_confidence(prim: Usd.Prim, time_range=None) -> list:
    """A blendshape's joint confidences (FaceRigShapeJointsAPI), where recorded, are one per joint offset, each
    in [0, 1]."""
    if not prim.HasAPI("FaceRigShapeJointsAPI"):
        return []
    confidence = prim.GetAttribute("faceRig:shape:jointConfidence").Get()
    if not confidence:
        return []
    offsets = prim.GetAttribute("faceRig:shape:jointOffsets").Get() or []
    values = np.asarray(confidence, np.float64)
    findings = []
    if len(values) != len(offsets):
        findings.append(_finding("LengthMismatch", prim, f"{len(values)} joint confidences for {len(offsets)} "
                                                         "joint offsets"))
    bad = np.flatnonzero(~np.isfinite(values) | (values < 0) | (values > 1))
    if len(bad):
        findings.append(_finding("OutOfRange", prim, f"joint confidence {values[bad[0]]:g} at joint {bad[0]} is "
                                                     f"outside [0, 1] ({len(bad)} such)"))
    return findings


def check_animation_weights(prim: Usd.Prim, time_range=None) -> list:
    """A SkelAnimation's blendShapeWeights hold one weight per blendShapes name at every time sample."""
    anim = UsdSkel.Animation(prim)
    names = anim.GetBlendShapesAttr().Get() or []
    attr = anim.GetBlendShapeWeightsAttr()
    for time in _sample_times(attr):
        weights = attr.Get(time) or []
        if len(weights) != len(names):
            return [_finding("WeightsLengthMismatch", prim,
                             f"{_frame(time)}: {len(weights)} blendShapeWeights for {len(names)} blendShapes")]
    return []


def _solver_bounds(animation: Usd.Prim) -> tuple[float, float, Sdf.Path] | None:
    """The bounds of the solve that wrote ``animation``: its sibling FaceRigSolverSettings (a solved take's
    Settings), else the first on the stage."""
    siblings = animation.GetParent().GetChildren() if animation.GetParent() else []
    for prim in itertools.chain(siblings, animation.GetStage().Traverse()):
        if prim.GetTypeName() == "FaceRigSolverSettings":
            return (prim.GetAttribute("weightMin").Get(), prim.GetAttribute("weightMax").Get(), prim.GetPath())
    return None


def check_weight_bounds(prim: Usd.Prim, time_range=None) -> list:
    """Solved blendshape weights stay within the bounds of the stage's FaceRigSolverSettings."""
    bounds = _solver_bounds(prim)
    if bounds is None:
        return []
    low, high, settings = bounds
    anim = UsdSkel.Animation(prim)
    names = list(anim.GetBlendShapesAttr().Get() or [])
    attr = anim.GetBlendShapeWeightsAttr()
    for time in _sample_times(attr):
        weights = np.asarray(attr.Get(time) or [], dtype=np.float64)
        bad = np.flatnonzero((weights < low - 1e-6) | (weights > high + 1e-6))
        if len(bad):
            i = bad[0]
            name = names[i] if i < len(names) else f"#{i}"
            return [_finding("WeightOutOfBounds", prim,
                             f"{_frame(time)}: weight {weights[i]:g} of '{name}' is outside [{low:g}, {high:g}] "
                             f"set by {settings}")]
    return []


# --- PCA texture bases -------------------------------------------------------------------------------------

def _region_names_on_stage(stage: Usd.Stage) -> set[str]:
    names: set[str] = set()
    for prim in stage.Traverse():
        names.update(region_instances(prim))
    return names


def _check_vertex_storage(prim: Usd.Prim, components: int) -> list:
    stage = prim.GetStage()
    targets = prim.GetRelationship("vertexMeshes").GetTargets()
    meshes = [UsdGeom.Mesh(stage.GetPrimAtPath(t)) for t in targets]
    absent = [str(t) for t, m in zip(targets, meshes) if not m]
    if not targets or absent:
        return [_finding("VertexMeshesMissing", prim, f"vertexMeshes {absent or 'unset'} are not meshes on the stage")]
    vertices = sum(len(m.GetPointsAttr().Get() or []) for m in meshes)
    findings = []
    for attr_name, wanted in (("vertexMean", vertices), ("vertexBasis", components * vertices)):
        count = len(prim.GetAttribute(attr_name).Get() or [])
        if count != wanted:
            findings.append(_finding("VertexStorageMismatch", prim,
                                     f"{count} {attr_name} values for {vertices} vertices of {len(meshes)} "
                                     f"vertexMeshes" + (f" x {components} components" if attr_name == "vertexBasis"
                                                        else "")))
    return findings


def check_pca_basis(prim: Usd.Prim, time_range=None) -> list:
    """A PCA basis has a basis texture per componentsPerTexture components, regionCount regions that exist
    (the rig's, unless joints drive it), per-component arrays, and sample channels x regions x components weights
    per shape; a joint-driven one a components x joints driverMatrix; one stored per vertex (storage "vertex") a
    value per vertex of its vertexMeshes in vertexMean and components times as many in vertexBasis."""
    components = prim.GetAttribute("componentCount").Get()
    regions = prim.GetAttribute("regionCount").Get()
    textures = prim.GetAttribute("basisTextures").Get() or []
    per_texture = max(1, prim.GetAttribute("componentsPerTexture").Get() or 1)
    findings = []
    if prim.GetAttribute("storage").Get() == "vertex":
        findings += _check_vertex_storage(prim, components)
    elif len(textures) != -(-components // per_texture):
        findings.append(_finding("BasisCountMismatch", prim,
                                 f"{len(textures)} basisTextures for componentCount {components} at "
                                 f"{per_texture} per texture"))
    names = list(prim.GetAttribute("regionNames").Get() or [])
    if len(names) != regions:
        findings.append(_finding("RegionCountMismatch", prim, f"{len(names)} regionNames for regionCount {regions}"))
    per_region = list(prim.GetAttribute("regionComponentCounts").Get() or [])
    if per_region and (len(per_region) != regions or max(per_region) > components or min(per_region) < 0):
        findings.append(_finding("RegionComponentsMismatch", prim,
                                 f"regionComponentCounts {per_region} must hold {regions} counts in "
                                 f"[0, {components}]"))
    for attr_name in ("quantizeScale", "quantizeBias"):
        values = prim.GetAttribute(attr_name).Get()
        if values is not None and len(values) not in (0, components):
            findings.append(_finding("QuantizationLengthMismatch", prim,
                                     f"{len(values)} {attr_name} values for componentCount {components}"))
    driven_by_joints = bool(prim.GetAttribute("driverJoints").Get())      # the eyes: its region is its map
    missing = [] if driven_by_joints else sorted(set(names) - _region_names_on_stage(prim.GetStage()))
    if missing:
        findings.append(_finding("UnknownRegion", prim,
                                 f"regionNames {missing} are not FaceRigRegionAPI instances on any prim"))
    channels = prim.GetAttribute("sampleChannels").Get() or 1
    shapes = prim.GetAttribute("shapeNames").Get() or []
    weights = prim.GetAttribute("shapeWeights").Get() or []
    if (shapes or weights) and len(weights) != len(shapes) * channels * regions * components:
        findings.append(_finding("ShapeWeightsLengthMismatch", prim,
                                 f"{len(weights)} shapeWeights for {len(shapes)} shapes x {channels} sample channels "
                                 f"x {regions} regions x {components} components"))
    if driven_by_joints:
        joints = len(prim.GetAttribute("driverJoints").Get())
        matrix = prim.GetAttribute("driverMatrix").Get() or []
        if len(matrix) != components * joints:
            findings.append(_finding("DriverMatrixMismatch", prim,
                                     f"{len(matrix)} driverMatrix values for {components} components x {joints} "
                                     "driverJoints"))
    mean_channels = prim.GetAttribute("meanChannels").Get() or []
    if mean_channels and len(mean_channels) != channels:
        findings.append(_finding("MeanChannelsMismatch", prim,
                                 f"{len(mean_channels)} meanChannels for {channels} sample channels"))
    return findings


def check_texture_weights(prim: Usd.Prim, time_range=None) -> list:
    """Texture weights name a PCA basis and hold regionCount x componentCount weights at every sample."""
    targets = prim.GetRelationship("basis").GetTargets()
    basis = prim.GetStage().GetPrimAtPath(targets[0]) if targets else None
    if not basis or basis.GetTypeName() != "FaceRigPCABasis":
        return [_finding("MissingBasis", prim, f"basis {list(map(str, targets)) or 'unset'} is not a FaceRigPCABasis")]
    channels = basis.GetAttribute("sampleChannels").Get() or 1
    expected = channels * basis.GetAttribute("componentCount").Get() * basis.GetAttribute("regionCount").Get()
    attr = prim.GetAttribute("weights")
    for time in _sample_times(attr):
        weights = attr.Get(time) or []
        if len(weights) != expected:
            return [_finding("WeightsLengthMismatch", prim,
                             f"{_frame(time)}: {len(weights)} weights, but {basis.GetPath()} has "
                             f"{channels} sample channel{'s' if channels > 1 else ''} x "
                             f"{basis.GetAttribute('regionCount').Get()} regions x "
                             f"{basis.GetAttribute('componentCount').Get()} components = {expected}")]
    return []


# --- textures ----------------------------------------------------------------------------------------------

_TEXTURE_ATTRIBUTES = {"faceRig:scan:sourceTexture", "meanTexture", "basisTextures", "inputs:file"}


def _texture_attributes(prim: Usd.Prim) -> Iterable[Usd.Attribute]:
    for attr in prim.GetAttributes():
        name = attr.GetName()
        if name in _TEXTURE_ATTRIBUTES or (name.startswith("faceRegion:") and name.endswith(":maskTexture")) or \
                (name.startswith("faceRig:render:") and attr.GetTypeName() == Sdf.ValueTypeNames.Asset):
            yield attr


def _asset_paths(attr: Usd.Attribute) -> list[Sdf.AssetPath]:
    value = attr.Get()
    if value is None:
        return []
    return list(value) if not isinstance(value, Sdf.AssetPath) else [value]


def _udim_files(attr: Usd.Attribute, asset: Sdf.AssetPath, tiles: Iterable[int] | None = None) -> list[str]:
    """The files of a ``<UDIM>`` asset path (relative to the layer that authored it): those of ``tiles``
    that exist, or with no tiles given every tile found."""
    import glob

    specs = attr.GetPropertyStack(Usd.TimeCode.Default())
    if not specs:
        return []
    pattern = specs[0].layer.ComputeAbsolutePath(asset.path)
    if tiles is None:
        return sorted(glob.glob(glob.escape(pattern).replace(glob.escape("<UDIM>"), "[1-9][0-9][0-9][0-9]")))
    return [pattern.replace("<UDIM>", str(tile)) for tile in tiles
            if os.path.exists(pattern.replace("<UDIM>", str(tile)))]


def check_texture_exists(prim: Usd.Prim, time_range=None) -> list:
    """Every texture a FaceRig prim or a UsdShade texture reader names exists on disk (a ``<UDIM>`` path: at
    least one tile of it), the images a render layer records included."""
    findings = []
    for attr in _texture_attributes(prim):
        for asset in _asset_paths(attr):
            if not asset.path:
                continue
            if "<UDIM>" in asset.path:
                if not _udim_files(attr, asset):
                    findings.append(_finding("MissingTexture", prim, f"{attr.GetName()}: no tile of the UDIM "
                                             f"texture @{asset.path}@ exists (relative to the layer that authored it)"))
                continue
            if not asset.resolvedPath or not os.path.exists(asset.resolvedPath):
                findings.append(_finding("MissingTexture", prim, f"{attr.GetName()}: texture @{asset.path}@ "
                                         f"does not exist (relative to the layer that authored it)"))
    return findings


def _image_size(path: str) -> tuple[int, int] | None:
    import OpenImageIO as oiio

    image = oiio.ImageInput.open(path)
    if image is None:
        return None
    spec = image.spec()
    image.close()
    return spec.width, spec.height


def check_texture_resolution(prim: Usd.Prim, time_range=None) -> list:
    """Every basis texture of a PCA basis has the basis's declared resolution, and its mean the mean's
    (meanResolution, or the same)."""
    declared_basis = tuple(prim.GetAttribute("resolution").Get() or (0, 0))
    declared_mean = tuple(prim.GetAttribute("meanResolution").Get() or (0, 0))
    findings = []
    for attr_name, declared in (("meanTexture", declared_mean if declared_mean != (0, 0) else declared_basis),
                                ("basisTextures", declared_basis)):
        if declared == (0, 0):
            continue
        for asset in _asset_paths(prim.GetAttribute(attr_name)):
            if not asset.resolvedPath:
                continue  # MissingTexture reports it
            size = _image_size(asset.resolvedPath)
            if size is None:
                findings.append(_finding("UnreadableTexture", prim, f"{attr_name}: @{asset.path}@ is not an image"))
            elif size != declared:
                findings.append(_finding("ResolutionMismatch", prim,
                                         f"{attr_name}: @{asset.path}@ is {size[0]}x{size[1]}, the basis declares "
                                         f"{declared[0]}x{declared[1]}"))
    return findings


# --- map sets ----------------------------------------------------------------------------------------------

def check_map_set(prim: Usd.Prim, time_range=None) -> list:
    """A scan's map set (FaceRigMapSetAPI): every map exists, one file per listed UDIM tile where the path
    has <UDIM>, at the declared size (the crops at the crop's); the aligned mesh it names carries 9 SH-AO
    coefficients per point."""
    if not prim.HasAPI("FaceRigMapSetAPI"):
        return []
    findings = []
    size = prim.GetAttribute("faceRig:maps:size").Get() or 0
    crop = tuple(prim.GetAttribute("faceRig:maps:crop").Get() or (0, 0, 0, 0))
    tiles = list(prim.GetAttribute("faceRig:maps:tiles").Get() or [1001])
    for attr in prim.GetAttributes():
        name = attr.GetName()
        if not name.startswith("faceRig:maps:") or attr.GetTypeName() != Sdf.ValueTypeNames.Asset:
            continue
        asset = attr.Get()
        if asset is None or not asset.path:
            findings.append(_finding("MissingMap", prim, f"{name}: no map"))
            continue
        files = _udim_files(attr, asset, tiles) if "<UDIM>" in asset.path else (
            [asset.resolvedPath] if asset.resolvedPath and os.path.exists(asset.resolvedPath) else [])
        expected = len(tiles) if "<UDIM>" in asset.path else 1
        if len(files) < expected:
            findings.append(_finding("MissingMap", prim, f"{name}: @{asset.path}@ has {len(files)} of its {expected} "
                                     "file(s) on disk"))
            continue
        want = (crop[2], crop[3]) if name.endswith("Crop") else (size, size)
        for path in files:
            found = _image_size(path)
            if found is None:
                findings.append(_finding("UnreadableMap", prim, f"{name}: {os.path.basename(path)} is not an image"))
            elif want[0] and found != want:
                findings.append(_finding("MapSizeMismatch", prim, f"{name}: {os.path.basename(path)} is "
                                         f"{found[0]}x{found[1]}, the map set declares {want[0]}x{want[1]}"))
    targets = prim.GetRelationship("faceRig:maps:alignedMesh").GetTargets()
    mesh = prim.GetStage().GetPrimAtPath(targets[0]) if targets else None
    if not mesh:
        findings.append(_finding("MissingAlignedMesh", prim, "faceRig:maps:alignedMesh: names no prim on the stage"))
        return findings
    points = _point_count(mesh)
    shao = mesh.GetAttribute("primvars:faceRig:shao").Get()
    if shao is None:
        findings.append(_finding("MissingSHAO", prim, f"{mesh.GetPath()}: no primvars:faceRig:shao"))
    elif points is not None and len(shao) != 9 * points:
        findings.append(_finding("SHAOCount", prim, f"{mesh.GetPath()}: primvars:faceRig:shao has {len(shao)} "
                                 f"values, 9 per point would be {9 * points}"))
    return findings


# --- capture, locators, alignment --------------------------------------------------------------------------

def check_locator_set(prim: Usd.Prim, time_range=None) -> list:
    """A locator set has one position (and vertex index, confidence where authored) per unique name, at every
    time sample of a mocap take."""
    names = list(prim.GetAttribute("names").Get() or [])
    findings = []
    for attr_name in ("positions", "vertexIndices", "confidence"):
        attr = prim.GetAttribute(attr_name)
        for time in _sample_times(attr) or [Usd.TimeCode.Default()]:
            values = attr.Get(time)
            count = 0 if values is None else len(values)
            if (attr_name == "positions" or count) and count != len(names):
                where = "" if time == Usd.TimeCode.Default() else f"{_frame(time)}: "
                findings.append(_finding("LengthMismatch", prim, f"{where}{count} {attr_name} for {len(names)} names"))
                break
    duplicates = sorted({n for n in names if names.count(n) > 1})
    if duplicates:
        findings.append(_finding("DuplicateName", prim, f"locator names {duplicates} appear more than once"))
    return findings


def check_alignment(prim: Usd.Prim, time_range=None) -> list:
    """An aligned shape names a scan it was solved to, and its residual statistics are consistent."""
    if not prim.HasAPI("FaceRigAlignmentAPI"):
        return []
    findings = []
    targets = prim.GetRelationship("faceRig:alignment:sourceScan").GetTargets()
    scan = prim.GetStage().GetPrimAtPath(targets[0]) if targets else None
    if not scan or not scan.HasAPI("FaceRigScanAPI"):
        findings.append(_finding("MissingSourceScan", prim,
                                 f"faceRig:alignment:sourceScan {list(map(str, targets)) or 'unset'} is not a scan"))
    mean, p95, top = (prim.GetAttribute(f"faceRig:alignment:{n}").Get() for n in ("meanResidual", "p95Residual",
                                                                                 "maxResidual"))
    if not (0 <= mean <= top and 0 <= p95 <= top + 1e-9):
        findings.append(_finding("InconsistentResiduals", prim,
                                 f"residuals mean {mean:g}, p95 {p95:g}, max {top:g} must be >= 0 and <= max"))
    return findings


def check_scans(stage: Usd.Stage, time_range=None) -> list:
    """The scans of a session have unique expression names and exactly one neutral."""
    scans = [p for p in stage.Traverse() if p.HasAPI("FaceRigScanAPI")]
    if not scans:
        return []
    findings = []
    neutrals = [p for p in scans if p.GetAttribute("faceRig:scan:isNeutral").Get()]
    if len(neutrals) != 1:
        where = ", ".join(str(p.GetPath()) for p in neutrals) or "none"
        findings.append(_stage_finding("NeutralCount", stage,
                                       f"{len(neutrals)} scans are marked neutral ({where}); exactly one must be"))
    seen: dict[str, Sdf.Path] = {}
    for prim in scans:
        name = prim.GetAttribute("faceRig:scan:expression").Get()
        if name in seen:
            findings.append(_finding("DuplicateExpression", prim, f"expression '{name}' is also {seen[name]}"))
        seen.setdefault(name, prim.GetPath())
    return findings


def check_units(stage: Usd.Stage, time_range=None) -> list:
    """The stage states its time units (timeCodesPerSecond) and a positive metersPerUnit.

    Whether metersPerUnit and upAxis are authored at all is OpenUSD's own usdGeomValidators:StageMetadataChecker,
    which runs beside this rule; this one adds what it does not check."""
    findings = []
    layer = stage.GetRootLayer().identifier
    if not stage.HasAuthoredMetadata("timeCodesPerSecond"):
        findings.append(_stage_finding("MissingTimeCodesPerSecond", stage,
                                       f"{layer}: timeCodesPerSecond is not authored; takes and weight curves "
                                       f"need it (for example timeCodesPerSecond = 30)"))
    if stage.HasAuthoredMetadata("metersPerUnit") and not UsdGeom.GetStageMetersPerUnit(stage) > 0:
        findings.append(_stage_finding("InvalidMetersPerUnit", stage,
                                       f"{layer}: metersPerUnit is {UsdGeom.GetStageMetersPerUnit(stage)}; it must "
                                       f"be positive (0.001 for millimetres)"))
    return findings


def check_schema_version(stage: Usd.Stage, time_range=None) -> list:
    """The actor's defaultPrim carries FaceRigCaptureSessionAPI with a schema version this package knows."""
    default = stage.GetDefaultPrim()
    if not default or not default.HasAPI("FaceRigCaptureSessionAPI"):
        return []
    version = default.GetAttribute("faceRig:schemaVersion").Get()
    if version > SCHEMA_VERSION:
        return [_finding("UnknownSchemaVersion", default,
                         f"schema version {version} is newer than {SCHEMA_VERSION}, the newest this package knows")]
    return []


def check_finite_points(prim: Usd.Prim, time_range=None) -> list:
    """A mesh's points, a blendshape's offsets and a locator set's positions are finite numbers (no NaN or
    infinity), at every time sample."""
    if prim.IsA(UsdGeom.Mesh):
        attr = UsdGeom.Mesh(prim).GetPointsAttr()
    elif prim.IsA(UsdSkel.BlendShape):
        attr = UsdSkel.BlendShape(prim).GetOffsetsAttr()
    elif prim.GetTypeName() == "FaceRigLocatorSet":
        attr = prim.GetAttribute("positions")
    else:
        return []
    for time in _sample_times(attr):
        values = attr.Get(time)
        if values is None or not len(values):
            continue
        values = np.asarray(values, dtype=np.float64)
        bad = np.flatnonzero(~np.isfinite(values).all(axis=-1))
        if len(bad):
            return [_finding("NonFiniteValue", prim, f"{_frame(time)}: {attr.GetName()} holds {len(bad)} NaN or "
                                                     f"infinite values, the first at index {bad[0]}")]
    return []


def check_alignment_quality(prim: Usd.Prim, time_range=None) -> list:
    """An aligned shape the aligner found suspicious (``faceRig:alignment:warnings``: refused labels, sites
    far from their dots, few labels, little texture flow), or with under 80% of the marker sites labelled,
    is reported as a warning: look at it before building on it."""
    if not prim.HasAPI("FaceRigAlignmentAPI"):
        return []
    findings = [_finding("SuspectAlignment", prim, text, _Warn)
                for text in prim.GetAttribute("faceRig:alignment:warnings").Get() or []]
    sites = prim.GetAttribute("faceRig:alignment:siteCount").Get() or 0
    labelled = prim.GetAttribute("faceRig:alignment:labelledSites").Get() or 0
    if sites and labelled < 0.8 * sites and not findings:
        findings.append(_finding("FewLabels", prim, f"{labelled} of {sites} marker sites were labelled", _Warn))
    return findings


STAGE_LAYERS_NEEDED = ("ingest", "rig")
"""The stage layers every actor composes once ingest finished."""


def check_actor_layers(stage: Usd.Stage, time_range=None) -> list:
    """An actor (a defaultPrim with FaceRigCaptureSessionAPI) composes the layers ingest writes
    (``layers/ingest.usda``, ``layers/rig.usda``): without them an ingest did not finish."""
    default = stage.GetDefaultPrim()
    if not default or not default.HasAPI("FaceRigCaptureSessionAPI"):
        return []
    present = {Path(layer.realPath or layer.identifier).as_posix() for layer in stage.GetLayerStack()}
    missing = [name for name in STAGE_LAYERS_NEEDED if not any(p.endswith(f"/layers/{name}.usda") for p in present)]
    if missing:
        return [_finding("MissingStageLayer", default,
                         f"the actor composes no {', '.join(f'layers/{m}.usda' for m in missing)}: its ingest did "
                         f"not finish (run facerig ingest again with --overwrite)")]
    return []


def check_stale_layers(stage: Usd.Stage, time_range=None) -> list:
    """Every stage layer (and part) an actor composes was made from its inputs as they are now: the input hashes
    its provenance records still match (a re-ingest of another session or a hand-edited layer breaks them)."""
    from facerig_usd.stage import ROOT_LAYER, stale_layers

    root = stage.GetRootLayer()
    if not root.realPath or Path(root.realPath).name != ROOT_LAYER:
        return []
    findings = []
    for layer, why in stale_layers(Path(root.realPath).parent):
        stage_name = layer.split("/")[1].removesuffix(".usda")
        findings.append(_stage_finding("StaleLayer", stage, f"{layer}: {why}; it no longer follows from them "
                                                            f"(run facerig {_RERUN.get(stage_name, stage_name)} "
                                                            "again)"))
    return findings


def check_stale_fixes(stage: Usd.Stage, time_range=None) -> list:
    """An artist's fix layer (``layers/fixes/*.usda``) sits on the shapes it was made on: the hash it records of
    each shape it overrides still matches the shape under it (a new alignment or an edit of the neutral changed
    it: look at the fix again, then ``facerig fixes ACTOR --stamp NAME``)."""
    from facerig_usd.edit.fixes import list_fixes
    from facerig_usd.stage import ROOT_LAYER

    root = stage.GetRootLayer()
    if not root.realPath or Path(root.realPath).name != ROOT_LAYER:
        return []
    findings = []
    for fix in list_fixes(Path(root.realPath).parent):
        for prim in fix.stale:
            findings.append(_stage_finding(
                "StaleFix", stage, f"layers/fixes/{fix.path.name} overrides {prim}, whose shape under it changed "
                                   f"since the fix was made (look at the fix again, then facerig fixes ACTOR "
                                   f"--stamp {fix.name})", severity=_Warn))
    return findings


_RERUN = {"shapes": "align", "regional": "solve", "rig": "ingest"}
"""The command that rewrites a stage layer, where its name is not the stage's."""


def check_shapes(stage: Usd.Stage, time_range=None) -> list:
    """Every aligned shape but the neutral is a blendshape of the rig mesh (``skel:blendShapes``)."""
    group = stage.GetPrimAtPath(ALIGNED)
    if not group:
        return []
    neutral = {p.GetName() for p in stage.Traverse() if p.HasAPI("FaceRigScanAPI")
               and p.GetAttribute("faceRig:scan:isNeutral").Get()}
    aligned = [p.GetName() for p in group.GetChildren() if p.HasAPI("FaceRigAlignmentAPI")]
    expressions = [n for n in aligned if n not in neutral]
    rig = stage.GetPrimAtPath(RIG_MESH)
    names = set(UsdSkel.BindingAPI(rig).GetBlendShapesAttr().Get() or []) if rig else set()
    missing = [n for n in expressions if n not in names]
    if missing:
        return [_stage_finding("AlignedWithoutBlendShape", stage,
                               f"{len(missing)} aligned shapes have no blendshape on {RIG_MESH} "
                               f"({', '.join(missing)}): the shapes layer is stale or was written from a stale "
                               f"index (run facerig align again)")]
    return []


def check_uniform_time_samples(prim: Usd.Prim, time_range=None) -> list:
    """An attribute the prim's schemas declare uniform (one value for all time) has no time samples."""
    definition = prim.GetPrimDefinition()
    findings = []
    for attr in prim.GetAttributes():
        spec = definition.GetAttributeDefinition(attr.GetName())
        if spec and spec.GetVariability() == Sdf.VariabilityUniform and attr.GetNumTimeSamples():
            findings.append(_finding("TimeSampledUniform", prim,
                                     f"{attr.GetName()} is uniform in the schema but has {attr.GetNumTimeSamples()} "
                                     "time samples (readers take its default and ignore them)"))
    return findings


RULES: tuple[Rule, ...] = (
    Rule("RegionPartition", check_region_partition.__doc__, check_region_partition, schema_types=("UsdGeomMesh",)),
    Rule("BlendShapeTargets", check_blendshape_targets.__doc__, check_blendshape_targets,
         schema_types=("UsdGeomMesh",)),
    Rule("BlendShapePointIndices", check_blendshape_point_indices.__doc__, check_blendshape_point_indices,
         schema_types=("UsdSkelBlendShape",)),
    Rule("ShapeConfidence", check_shape_confidence.__doc__, check_shape_confidence,
         schema_types=("UsdSkelBlendShape",)),
    Rule("AnimationWeights", check_animation_weights.__doc__, check_animation_weights,
         schema_types=("UsdSkelAnimation",)),
    Rule("WeightBounds", check_weight_bounds.__doc__, check_weight_bounds, schema_types=("UsdSkelAnimation",)),
    Rule("PCABasis", check_pca_basis.__doc__, check_pca_basis, schema_types=("FaceRigPCABasis",)),
    Rule("TextureWeights", check_texture_weights.__doc__, check_texture_weights,
         schema_types=("FaceRigTextureWeights",)),
    Rule("TextureExists", check_texture_exists.__doc__, check_texture_exists),
    Rule("TextureResolution", check_texture_resolution.__doc__, check_texture_resolution,
         schema_types=("FaceRigPCABasis",)),
    Rule("LocatorSet", check_locator_set.__doc__, check_locator_set, schema_types=("FaceRigLocatorSet",)),
    Rule("Alignment", check_alignment.__doc__, check_alignment, schema_types=("UsdGeomMesh",)),
    Rule("Scans", check_scans.__doc__, check_scans, kind="stage"),
    Rule("Units", check_units.__doc__, check_units, kind="stage"),
    Rule("SchemaVersion", check_schema_version.__doc__, check_schema_version, kind="stage"),
    Rule("FinitePoints", check_finite_points.__doc__, check_finite_points,
         schema_types=("UsdGeomMesh", "UsdSkelBlendShape", "FaceRigLocatorSet")),
    Rule("ActorLayers", check_actor_layers.__doc__, check_actor_layers, kind="stage"),
    Rule("Shapes", check_shapes.__doc__, check_shapes, kind="stage"),
    Rule("StaleLayers", check_stale_layers.__doc__, check_stale_layers, kind="stage"),
    Rule("StaleFixes", check_stale_fixes.__doc__, check_stale_fixes, kind="stage"),
    Rule("AlignmentQuality", check_alignment_quality.__doc__, check_alignment_quality,
         schema_types=("UsdGeomMesh",)),
    Rule("MapSet", check_map_set.__doc__, check_map_set, schema_types=("UsdGeomScope",)),
    Rule("UniformTimeSamples", check_uniform_time_samples.__doc__, check_uniform_time_samples),
)

KEYWORD = "faceRig"
_registered = False


def register_rules() -> None:
    """Register every rule as ``faceRig:<name>`` with the UsdValidation registry (idempotent)."""
    global _registered
    if _registered:
        return
    registry = UsdValidation.ValidationRegistry()
    for rule in RULES:
        metadata = UsdValidation.ValidatorMetadata(name=f"{KEYWORD}:{rule.name}", doc=" ".join(rule.doc.split()),
                                                   keywords=[KEYWORD], schemaTypes=list(rule.schema_types))
        if rule.kind == "stage":
            registry.RegisterStageValidator(metadata, rule.function)
        else:
            registry.RegisterPrimValidator(metadata, rule.function)
    _registered = True
