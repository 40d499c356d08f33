"""Artists' fix-up layers: ``layers/fixes/<artist-or-task>.usda``, the strongest layers of an actor's stack.

The talk: "Less than a day to manually tweak the lips ... Fully non-destructive". A fix is a plain USD layer of
``over`` opinions that a DCC opens as a sublayer (set it as the edit target, sculpt a blendshape's offsets, save).
No stage tool writes one and ``facerig build`` keeps them on every rerun: the root composes every file in
``layers/fixes/`` above the stage layers, in name order (a later name is stronger).

A fix records, in its ``customLayerData["faceRigFix"]``, the rig's topology and a hash of every shape as it was
under the fix when the fix was made (``facerig fixes new``) or last accepted (``--stamp``): the blendshapes'
``offsets`` and ``pointIndices``, the rig mesh's ``points``. When a rerun of the alignment (or an edit of the
neutral) changes a shape that a fix overrides, the fix is stale: ``facerig validate`` warns (rule ``StaleFix``)
and ``facerig fixes`` says which. A rig of another topology is refused while a fix records the old one.
"""
from __future__ import annotations

import hashlib
import re
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from pxr import Sdf, Usd, UsdSkel

from facerig_usd.actor import RIG_MESH
from facerig_usd.errors import FaceRigError
from facerig_usd.stage import (FIX_KEY, FIXES_FOLDER, actor_lock, export_atomic, fix_paths,
                               sync_fix_layers, topology_sha256)

__all__ = ["Fix", "new_fix", "list_fixes", "stamp_fix", "SHAPE_ATTRIBUTES"]

_NAME = re.compile(r"^[A-Za-z_][A-Za-z0-9_.-]*$")
SHAPE_ATTRIBUTES = {"BlendShape": ("offsets", "pointIndices"), "Mesh": ("points",)}
"""What a shape's hash covers, by the prim's type: what an alignment or an edit changes."""


@dataclass
class Fix:
    """One fix layer: what it overrides and whether the shapes under it changed since it was made."""

    name: str
    path: Path
    overrides: dict[str, list[str]]                    # prim path -> the properties it has opinions on
    recorded: dict[str, str]                           # prim path -> the shape's hash when made or stamped
    stale: list[str] = field(default_factory=list)     # overridden prims whose shape changed since
    unrecorded: list[str] = field(default_factory=list)   # overridden prims it holds no hash of
    made: str = ""

    def as_dict(self) -> dict:
        return {"name": self.name, "path": str(self.path), "overrides": self.overrides, "stale": self.stale,
                "unrecorded": self.unrecorded, "made": self.made}


def _stage_without_fixes(actor_dir: Path) -> Usd.Stage:
    from facerig_usd.stage import open_actor

    stage = open_actor(actor_dir, load_payloads=False)
    for path in fix_paths(actor_dir):
        layer = Sdf.Layer.FindOrOpen(str(path))
        if layer is not None:
            stage.MuteLayer(layer.identifier)
    return stage


def _shape_sha256(prim: Usd.Prim) -> str | None:
    attributes = SHAPE_ATTRIBUTES.get(prim.GetTypeName()) if prim else None
    if not attributes:
        return None
    digest = hashlib.sha256()
    for name in attributes:
        value = prim.GetAttribute(name).Get()
        digest.update(name.encode())
        if value is not None:
            digest.update(np.ascontiguousarray(np.asarray(value)).tobytes())
    return digest.hexdigest()


def _shape_prims(stage: Usd.Stage) -> list[Usd.Prim]:
    head = stage.GetPrimAtPath(RIG_MESH)
    if not head:
        return []
    out = [head]
    out += [p for p in head.GetChildren() if p.IsA(UsdSkel.BlendShape)]
    return out


def _record(stage: Usd.Stage) -> dict:
    """What a fix records of the stage under it: the rig's topology and every shape's hash."""
    from facerig_usd.actor import read_rig

    rig = read_rig(stage)
    return {"rigTopology": topology_sha256(len(rig.points), rig.triangles),
            "shapes": {str(p.GetPath()): _shape_sha256(p) for p in _shape_prims(stage)}}


def new_fix(actor_dir: Path | str, name: str, *, note: str = "") -> Path:
    """Make ``layers/fixes/<name>.usda`` (empty, recording every shape's hash and the rig's topology) and compose
    it above every stage layer; FaceRigError when it exists or the name is not a plain file name."""
    actor_dir = Path(actor_dir).resolve()
    if not _NAME.match(name):
        raise FaceRigError(f"fix name '{name}': use letters, digits, '_', '-' and '.', starting with a letter")
    path = actor_dir / FIXES_FOLDER / f"{name}.usda"
    if path.exists():
        raise FaceRigError(f"{path}: a fix of that name exists (pick another name, or --stamp it)")
    stage = _stage_without_fixes(actor_dir)
    if not stage.GetPrimAtPath(RIG_MESH):
        raise FaceRigError(f"{actor_dir}: no rig mesh at {RIG_MESH} to fix (run facerig build first)")
    layer = Sdf.Layer.CreateAnonymous(".usda")
    layer.comment = ("An artist's fix-up layer: open the actor's actor.usda, make this layer the edit target and "
                     "override what needs fixing. facerig build never writes it.")
    layer.customLayerData = {FIX_KEY: {"made": time.strftime("%Y-%m-%dT%H:%M:%S"), "note": note,
                                       **_record(stage)}}
    root = stage.GetRootLayer()
    layer.defaultPrim = root.defaultPrim
    for key in ("metersPerUnit", "upAxis"):
        if root.pseudoRoot.HasInfo(key):
            layer.pseudoRoot.SetInfo(key, root.pseudoRoot.GetInfo(key))
    with actor_lock(actor_dir):
        path.parent.mkdir(parents=True, exist_ok=True)
        export_atomic(layer, path)
        sync_fix_layers(actor_dir)
    return path


def _overrides(layer: Sdf.Layer) -> dict[str, list[str]]:
    found: dict[str, list[str]] = {}

    def visit(path: Sdf.Path) -> None:
        if path.IsPropertyPath():
            spec = layer.GetPropertyAtPath(path)
            if spec is not None and (isinstance(spec, Sdf.RelationshipSpec) or spec.HasDefaultValue()
                                     or layer.GetNumTimeSamplesForPath(path)):
                found.setdefault(str(path.GetPrimPath()), []).append(path.name)
    layer.Traverse(Sdf.Path.absoluteRootPath, visit)
    return {prim: sorted(props) for prim, props in sorted(found.items())}


def list_fixes(actor_dir: Path | str) -> list[Fix]:
    """Every fix layer, what it overrides and which of those shapes changed under it since it was made."""
    actor_dir = Path(actor_dir).resolve()
    paths = fix_paths(actor_dir)
    if not paths:
        return []
    stage = _stage_without_fixes(actor_dir)
    out = []
    for path in paths:
        layer = Sdf.Layer.FindOrOpen(str(path))
        if layer is None:
            raise FaceRigError(f"{path}: not a readable USD layer")
        data = dict(layer.customLayerData.get(FIX_KEY, {}))
        recorded = {str(k): str(v) for k, v in dict(data.get("shapes", {})).items()}
        fix = Fix(path.stem, path, _overrides(layer), recorded, made=str(data.get("made", "")))
        for prim_path in fix.overrides:
            now = _shape_sha256(stage.GetPrimAtPath(prim_path))
            if now is None:
                continue
            if prim_path not in recorded:
                fix.unrecorded.append(prim_path)
            elif recorded[prim_path] != now:
                fix.stale.append(prim_path)
        out.append(fix)
    return out


def stamp_fix(actor_dir: Path | str, name: str) -> list[str]:
    """Accept the shapes as they are now under the fix ``name`` (after a look at what changed): record their
    hashes and the rig's topology again. Returns the prims stamped. The one write facerig makes to a fix."""
    actor_dir = Path(actor_dir).resolve()
    path = actor_dir / FIXES_FOLDER / f"{name}.usda"
    layer = Sdf.Layer.FindOrOpen(str(path)) if path.is_file() else None
    if layer is None:
        raise FaceRigError(f"{path}: no fix of that name (facerig fixes {actor_dir} lists them)")
    stage = _stage_without_fixes(actor_dir)
    record = _record(stage)
    data = dict(layer.customLayerData.get(FIX_KEY, {}))
    data.update({**record, "stamped": time.strftime("%Y-%m-%dT%H:%M:%S")})
    updated = Sdf.Layer.CreateAnonymous(".usda")
    updated.TransferContent(layer)
    custom = dict(updated.customLayerData)
    custom[FIX_KEY] = data
    updated.customLayerData = custom
    with actor_lock(actor_dir):
        export_atomic(updated, path)
    return sorted(record["shapes"])
