"""The actor folder: a root ``actor.usda`` that composes one layer per pipeline stage.

Layout (paths relative to the actor folder)::

    actor.usda                  root: stage metadata, /Actor (FaceRigCaptureSessionAPI), the stage layers
    layers/<stage>.usda         what one stage tool wrote, and only that tool
    scans/<expression>.usdc     one payload per scan, so the root opens without loading the scans
    textures/...                images a stage wrote

Every write goes through :func:`write_layer` (or :func:`write_asset_layer` for payloads): the layer is built in
memory, exported beside its destination and renamed over it, so a crash leaves the previous layer intact. Each
layer records its provenance in ``customLayerData["faceRig"]``: the tool, the package version, the parameters
and the sha256 of every input layer, which is what :func:`is_current` compares to skip a stage whose inputs did
not change. Every path a tool writes is resolved inside the actor folder (:func:`resolve_inside`).
"""
from __future__ import annotations

import contextlib
import hashlib
import json
import os
import re
import tempfile
from collections.abc import Iterator, Mapping
from pathlib import Path

from pxr import Gf, Sdf, Tf, Usd, UsdGeom

from facerig_usd import __version__
from facerig_usd.errors import FaceRigError
from facerig_usd.schema import SCHEMA_VERSION

__all__ = ["ROOT_LAYER", "ACTOR_PRIM", "STAGE_ORDER", "create_actor", "open_actor", "actor_dir_of",
           "resolve_inside", "write_layer", "write_asset_layer", "layer_provenance", "is_current", "file_sha256",
           "stage_layer_path"]

ROOT_LAYER = "actor.usda"
ACTOR_PRIM = "/Actor"
STAGE_ORDER = ("ingest", "rig", "regions", "align", "shapes", "maps", "compress", "solve", "render")
"""Pipeline order; a later stage's layer is stronger, so it may refine what an earlier one wrote."""


def resolve_inside(root: Path, relative: str | os.PathLike) -> Path:
    """``root / relative``, refused when it would leave ``root`` (``../x``, an absolute path, a symlink out)."""
    root = Path(root).resolve()
    candidate = (root / relative).resolve()
    if candidate != root and root not in candidate.parents:
        raise FaceRigError(f"{relative}: path leaves the actor folder {root}; refusing to write there")
    return candidate


def file_sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def stage_layer_path(actor_dir: Path, stage_name: str, part: str | None = None) -> Path:
    """``layers/<stage>.usda``, or ``layers/<stage>/<part>.usda`` for one part of a stage (one scan's layer)."""
    if stage_name not in STAGE_ORDER:
        raise FaceRigError(f"unknown pipeline stage '{stage_name}' (known: {', '.join(STAGE_ORDER)})")
    if part is None:
        return resolve_inside(actor_dir, f"layers/{stage_name}.usda")
    if not part.isidentifier():
        raise FaceRigError(f"'{part}' cannot name a layer: use letters, digits and _")
    return resolve_inside(actor_dir, f"layers/{stage_name}/{part}.usda")


def actor_dir_of(stage: Usd.Stage) -> Path:
    return Path(stage.GetRootLayer().realPath).parent


def _set_stage_metadata(layer: Sdf.Layer, up_axis: str, meters_per_unit: float, fps: float) -> None:
    layer.pseudoRoot.SetInfo(UsdGeom.Tokens.upAxis, up_axis)
    layer.pseudoRoot.SetInfo(UsdGeom.Tokens.metersPerUnit, meters_per_unit)
    layer.timeCodesPerSecond = fps
    layer.framesPerSecond = fps
    layer.defaultPrim = ACTOR_PRIM.lstrip("/")


def _atomic_export(layer: Sdf.Layer, destination: Path) -> None:
    """Export ``layer`` to ``destination`` through a temporary file in the same folder and a rename."""
    destination.parent.mkdir(parents=True, exist_ok=True)
    for stale in destination.parent.glob(f".{destination.stem}.*"):
        stale.unlink(missing_ok=True)  # ours or Sdf's own temporary, left by a writer killed mid-export
    fd, tmp = tempfile.mkstemp(prefix=f".{destination.stem}.", suffix=destination.suffix, dir=destination.parent)
    os.close(fd)
    try:
        if not layer.Export(tmp):
            raise FaceRigError(f"{destination}: could not be written")
        os.replace(tmp, destination)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def create_actor(actor_dir: Path, actor: str, *, meters_per_unit: float = 0.001, up_axis: str = "Y",
                 fps: float = 30.0, capture_units: str = "mm", camera_count: int = 0,
                 camera_resolution: tuple[int, int] = (0, 0), overwrite: bool = False) -> Path:
    """Create an actor folder with its root ``actor.usda``; returns the root's path.

    Refuses to replace an existing actor unless ``overwrite``; the root keeps the stage layers it composes.
    """
    actor_dir = Path(actor_dir)
    root_path = actor_dir / ROOT_LAYER
    if root_path.exists() and not overwrite:
        raise FaceRigError(f"{root_path}: an actor already exists here (pass overwrite to replace its root)")
    if up_axis not in ("Y", "Z"):
        raise FaceRigError(f"upAxis must be 'Y' or 'Z', not '{up_axis}'")
    layer = Sdf.Layer.CreateAnonymous(".usda")
    _set_stage_metadata(layer, up_axis, meters_per_unit, fps)
    if root_path.exists():
        layer.subLayerPaths = list(Sdf.Layer.FindOrOpen(str(root_path)).subLayerPaths)
    stage = Usd.Stage.Open(layer)
    prim = UsdGeom.Xform.Define(stage, ACTOR_PRIM).GetPrim()
    Usd.ModelAPI(prim).SetKind("component")
    prim.ApplyAPI("FaceRigCaptureSessionAPI")
    prim.GetAttribute("faceRig:schemaVersion").Set(SCHEMA_VERSION)
    prim.GetAttribute("faceRig:actor").Set(actor)
    prim.GetAttribute("faceRig:captureUnits").Set(capture_units)
    prim.GetAttribute("faceRig:cameraCount").Set(int(camera_count))
    prim.GetAttribute("faceRig:cameraResolution").Set(Gf.Vec2i(*(int(v) for v in camera_resolution)))
    _atomic_export(layer, root_path)
    return root_path


def open_actor(path: Path | str, *, load_payloads: bool = True) -> Usd.Stage:
    """Open an actor stage (its folder or any root layer), checking what a tool needs before it reads.

    Raises FaceRigError naming the file for: a missing path, a file that is not a USD layer, a missing
    sublayer, no defaultPrim, or a FaceRig schema version newer than this package knows.
    """
    path = Path(path)
    if path.is_dir():
        path = path / ROOT_LAYER
    if not path.exists():
        raise FaceRigError(f"{path}: no such file")
    try:
        layer = Sdf.Layer.FindOrOpen(str(path))
    except Tf.ErrorException as exc:
        raise FaceRigError(f"{path}: not a readable USD layer ({_first_line(exc)})") from None
    if layer is None:
        raise FaceRigError(f"{path}: not a readable USD layer")
    for sub in layer.subLayerPaths:
        resolved = Path(layer.ComputeAbsolutePath(sub))
        if not resolved.exists():
            raise FaceRigError(f"{path}: sublayer {sub} is missing ({resolved})")
    load = Usd.Stage.LoadAll if load_payloads else Usd.Stage.LoadNone
    try:
        stage = Usd.Stage.Open(layer, load)
    except Tf.ErrorException as exc:
        raise FaceRigError(f"{path}: cannot be composed ({_first_line(exc)})") from None
    default = stage.GetDefaultPrim()
    if not default:
        raise FaceRigError(f"{path}: no defaultPrim; an actor stage needs one (for example {ACTOR_PRIM})")
    if default.HasAPI("FaceRigCaptureSessionAPI"):
        version = default.GetAttribute("faceRig:schemaVersion").Get()
        if version is not None and version > SCHEMA_VERSION:
            raise FaceRigError(
                f"{path}: {default.GetPath()} was written with FaceRig schema version {version}; this "
                f"facerig-usd {__version__} knows versions up to {SCHEMA_VERSION}: upgrade facerig-usd")
    return stage


def _first_line(exc: Exception) -> str:
    """The human part of a Tf error: the quoted message of its last line, without the C++ location."""
    lines = [line.strip() for line in str(exc).splitlines() if line.strip()]
    if not lines:
        return type(exc).__name__
    match = re.search(r" : '(.*)'$", lines[-1])
    return match.group(1) if match else lines[-1]


def _register_sublayer(actor_dir: Path, stage_name: str) -> None:
    """Make the root compose ``layers/<stage>.usda``, keeping STAGE_ORDER (later stages stronger)."""
    root_path = actor_dir / ROOT_LAYER
    root = Sdf.Layer.FindOrOpen(str(root_path))
    if root is None:
        raise FaceRigError(f"{root_path}: no actor root here (create it with `facerig ingest` first)")
    entry = f"./layers/{stage_name}.usda"
    paths = list(root.subLayerPaths)
    if entry in paths:
        return
    rank = {f"./layers/{name}.usda": i for i, name in enumerate(STAGE_ORDER)}
    paths.append(entry)
    paths.sort(key=lambda p: -rank.get(p, -1))
    updated = Sdf.Layer.CreateAnonymous(".usda")
    updated.TransferContent(root)
    updated.subLayerPaths = paths
    _atomic_export(updated, root_path)
    root.Reload()


def _provenance(tool: str, parameters: Mapping, inputs: Mapping[str, Path]) -> dict:
    return {
        "tool": tool,
        "version": __version__,
        "schemaVersion": SCHEMA_VERSION,
        # JSON text: a VtDictionary cannot hold None or mixed lists, and the text compares exactly.
        "parameters": json.dumps(dict(parameters), sort_keys=True, default=str),
        "inputs": {name: file_sha256(Path(path)) for name, path in sorted(inputs.items())},
    }


def _layer_like(template: Sdf.Layer | None, name: str) -> Sdf.Layer:
    """An empty in-memory layer with the stage metadata of the actor's root ``template``."""
    layer = Sdf.Layer.CreateAnonymous(f"{name}.usda")
    if template is not None:
        _set_stage_metadata(layer, template.pseudoRoot.GetInfo(UsdGeom.Tokens.upAxis) or "Y",
                            template.pseudoRoot.GetInfo(UsdGeom.Tokens.metersPerUnit) or 0.01,
                            template.timeCodesPerSecond)
    return layer


def _export_with_provenance(layer: Sdf.Layer, destination: Path, tool: str, parameters: Mapping | None,
                            inputs: Mapping[str, Path] | None) -> None:
    data = dict(layer.customLayerData)
    data["faceRig"] = _provenance(tool, parameters or {}, inputs or {})
    layer.customLayerData = data
    _atomic_export(layer, destination)


@contextlib.contextmanager
def _layer_stage(stage_name: str, template: Sdf.Layer | None) -> Iterator[Usd.Stage]:
    layer = _layer_like(template, stage_name)
    # LoadNone: payloads authored here point at files relative to the destination, not to this anonymous layer.
    yield Usd.Stage.Open(layer, Usd.Stage.LoadNone)


def _register_part(actor_dir: Path, stage_name: str, part: str) -> None:
    """Make ``layers/<stage>.usda`` an index that sublayers ``layers/<stage>/<part>.usda`` (parts sorted)."""
    index_path = stage_layer_path(actor_dir, stage_name)
    existing = Sdf.Layer.FindOrOpen(str(index_path)) if index_path.exists() else None
    entry = f"./{stage_name}/{part}.usda"
    paths = list(existing.subLayerPaths) if existing is not None else []
    if entry not in paths or existing is None:
        index = _layer_like(Sdf.Layer.FindOrOpen(str(actor_dir / ROOT_LAYER)), stage_name)
        index.subLayerPaths = sorted(set(paths) | {entry})
        _export_with_provenance(index, index_path, stage_name, {"index": True}, {})
        if existing is not None:
            existing.Reload()
    _register_sublayer(actor_dir, stage_name)


@contextlib.contextmanager
def write_layer(actor_dir: Path, stage_name: str, *, parameters: Mapping | None = None,
                inputs: Mapping[str, Path] | None = None, part: str | None = None) -> Iterator[Usd.Stage]:
    """Build the layer of one pipeline stage and replace ``layers/<stage>.usda`` atomically on success.

    Yields a stage on an empty in-memory layer with the actor's metadata; author ``over``/``def`` prims under
    ``/Actor`` there. Read inputs from :func:`open_actor`. Nothing is written if the block raises.
    ``inputs`` maps a name to an input file whose hash goes into the provenance (default: every stage layer
    the root composes before this one; not the root itself, whose sublayer list changes as stages run).
    ``part`` writes ``layers/<stage>/<part>.usda`` instead, composed by the stage's index layer, so that a stage
    working per scan can rerun one scan without touching the others.
    """
    actor_dir = Path(actor_dir)
    destination = stage_layer_path(actor_dir, stage_name, part)
    root_path = actor_dir / ROOT_LAYER
    template = Sdf.Layer.FindOrOpen(str(root_path)) if root_path.exists() else None
    if template is None:
        raise FaceRigError(f"{root_path}: no actor root here")
    if inputs is None:
        inputs = _upstream_layers(actor_dir, stage_name)
    with _layer_stage(stage_name, template) as stage:
        stage.OverridePrim(ACTOR_PRIM)
        yield stage
        layer = stage.GetRootLayer()
        actor_spec = layer.GetPrimAtPath(ACTOR_PRIM)
        if actor_spec and not actor_spec.typeName:
            actor_spec.specifier = Sdf.SpecifierOver  # the root defines /Actor; a stage layer only adds to it
        _export_with_provenance(layer, destination, stage_name, parameters, inputs)
    if part is None:
        _register_sublayer(actor_dir, stage_name)
    else:
        _register_part(actor_dir, stage_name, part)


@contextlib.contextmanager
def write_asset_layer(actor_dir: Path, relative: str, *, parameters: Mapping | None = None,
                      inputs: Mapping[str, Path] | None = None) -> Iterator[Usd.Stage]:
    """Like :func:`write_layer` for a payload or other asset layer at ``relative`` (not composed by the root)."""
    actor_dir = Path(actor_dir)
    destination = resolve_inside(actor_dir, relative)
    template = Sdf.Layer.FindOrOpen(str(actor_dir / ROOT_LAYER))
    with _layer_stage(destination.stem, template) as stage:
        yield stage
        _export_with_provenance(stage.GetRootLayer(), destination, destination.stem, parameters, inputs)


def _upstream_layers(actor_dir: Path, stage_name: str) -> dict[str, Path]:
    """Every stage layer before ``stage_name``, and the parts an index layer composes: rewriting one scan's
    part leaves its stage's index unchanged, so the index's hash alone would not see it."""
    inputs = {}
    for name in STAGE_ORDER[:STAGE_ORDER.index(stage_name)]:
        path = actor_dir / "layers" / f"{name}.usda"
        if not path.exists():
            continue
        inputs[f"layers/{name}.usda"] = path
        layer = Sdf.Layer.FindOrOpen(str(path))
        for entry in layer.subLayerPaths if layer is not None else []:
            if entry.startswith(f"./{name}/"):
                part = path.parent / entry
                if part.exists():
                    inputs[f"layers/{entry[2:]}"] = part
    return inputs


def layer_provenance(path: Path) -> dict | None:
    """The ``faceRig`` provenance of a written layer, or None when it has none; parameters decoded."""
    layer = Sdf.Layer.FindOrOpen(str(path))
    if layer is None:
        return None
    data = layer.customLayerData.get("faceRig")
    if data is None:
        return None
    data = dict(data)
    data["parameters"] = json.loads(data.get("parameters", "{}"))
    data["inputs"] = dict(data.get("inputs", {}))
    return data


def is_current(actor_dir: Path, stage_name: str, *, parameters: Mapping | None = None,
               inputs: Mapping[str, Path] | None = None, part: str | None = None) -> bool:
    """True when ``layers/<stage>.usda`` (``layers/<stage>/<part>.usda`` for one ``part``) exists and was made
    from these parameters and unchanged inputs."""
    actor_dir = Path(actor_dir)
    destination = stage_layer_path(actor_dir, stage_name, part)
    if not destination.exists():
        return False
    recorded = layer_provenance(destination)
    if recorded is None or recorded.get("version") != __version__:
        return False
    if inputs is None:
        inputs = _upstream_layers(actor_dir, stage_name)
    expected = _provenance(stage_name, parameters or {}, inputs)
    return (recorded["inputs"] == expected["inputs"]
            and recorded["parameters"] == json.loads(expected["parameters"]))
