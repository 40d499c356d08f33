"""The capture-session manifest (``session.json``, format ``facerig-session`` version 1); see samples/README.md.

The manifest is checked against :data:`SESSION_SCHEMA` (JSON Schema, draft 2020-12) with ``jsonschema``, so a
wrong type or range is reported with the field's path (``scans[2].facs``); then every file it names must be a
regular file inside the session folder (``../``, absolute paths and symlinks that leave it are refused unless
``allow_outside``).
"""
from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from facerig_usd.errors import FaceRigError
from facerig_usd.files import read_json, regular_file

__all__ = ["Session", "ScanEntry", "TakeEntry", "read_manifest", "MANIFEST_VERSION", "UNITS_TO_MM",
           "SESSION_SCHEMA", "IDENTIFIER"]

MANIFEST_VERSION = 1
UNITS_TO_MM = {"mm": 1.0, "cm": 10.0, "m": 1000.0}
IDENTIFIER = "^[A-Za-z_][A-Za-z0-9_]*$"
NAME_LENGTH = 64
"""The longest scan or take name: it names files (with a temporary suffix, well within the file system's 255
bytes), prims, and in the exports Blender's shape keys (63 bytes at most)."""

_path = {"type": "string", "minLength": 1}
_name = {"type": "string", "pattern": IDENTIFIER, "maxLength": NAME_LENGTH}
SESSION_SCHEMA: dict = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "type": "object",
    "required": ["format", "version", "rig", "scans"],
    "properties": {
        "format": {"const": "facerig-session"},
        "version": {"type": "integer"},
        "actor": {"type": "string"},
        "units": {"enum": list(UNITS_TO_MM)},
        "capture": {
            "type": "object", "additionalProperties": False,
            "properties": {
                "cameras": {"type": "integer", "minimum": 0},
                "resolution": {"type": "array", "items": {"type": "integer", "minimum": 1},
                               "minItems": 2, "maxItems": 2},
            },
        },
        "rig": {
            "type": "object", "additionalProperties": False, "required": ["mesh", "markers"],
            "properties": {
                "mesh": _path, "markers": _path, "regions": _path, "joints": _path, "eyes": _path,
                "teeth": {"type": "object", "additionalProperties": False, "required": ["upper", "lower"],
                          "properties": {"upper": _path, "lower": _path}},
                "rigid_markers": {"type": "array", "items": _name, "uniqueItems": True},
                "dot_radius": {"type": "number", "exclusiveMinimum": 0},
            },
        },
        "scans": {
            "type": "array", "minItems": 1,
            "items": {
                "type": "object", "additionalProperties": False, "required": ["name", "mesh"],
                "properties": {
                    "name": _name, "mesh": _path, "texture": _path, "markers": _path,
                    "expression": {"type": "string"},
                    "facs": {"type": "array", "items": {"type": "string", "minLength": 1}},
                    "neutral": {"type": "boolean"},
                    "lower_teeth": {"type": "array", "items": {"type": "number"}, "minItems": 16, "maxItems": 16},
                },
            },
        },
        "takes": {
            "type": "array",
            "items": {
                "type": "object", "additionalProperties": False, "required": ["name", "c3d"],
                "properties": {"name": _name, "c3d": _path, "fps": {"type": "number", "exclusiveMinimum": 0},
                               "units": {"enum": list(UNITS_TO_MM)}},
            },
        },
    },
}


@dataclass
class ScanEntry:
    name: str
    mesh: Path
    texture: Path | None
    expression: str
    facs: list[str] = field(default_factory=list)
    neutral: bool = False
    markers: Path | None = None
    lower_teeth: np.ndarray | None = None   # (4, 4) the jaw's rigid motion in the rig's frame, manifest units


@dataclass
class TakeEntry:
    name: str
    c3d: Path
    fps: float | None   # None: the C3D's own rate
    units: str | None = None   # None: the C3D's own POINT:UNITS, else the session's


@dataclass
class Session:
    path: Path
    actor: str
    units: str
    cameras: int
    resolution: tuple[int, int]
    rig_mesh: Path
    rig_markers: Path
    rig_regions: Path | None
    rig_joints: Path | None
    rigid_markers: list[str]
    dot_radius: float | None   # manifest units; None: not given
    scans: list[ScanEntry]
    takes: list[TakeEntry]
    rig_eyes: Path | None = None   # the eyeballs, a mesh in the rig's frame
    rig_teeth: tuple[Path, Path] | None = None   # the upper and the lower teeth, meshes in the rig's frame

    def rig_files(self) -> list[Path]:
        """The rig's files, which every scan is read against."""
        return [Path(p) for p in (self.rig_mesh, self.rig_markers, self.rig_regions, self.rig_joints,
                                  self.rig_eyes, *(self.rig_teeth or ())) if p is not None]

    def scan_files(self, scan: ScanEntry) -> list[Path]:
        """The files one scan is made of."""
        return [Path(p) for p in (scan.mesh, scan.texture, scan.markers) if p is not None]

    def files(self) -> list[Path]:
        """Every file of the session, each once: what an ingest reads."""
        found = [Path(self.path)] + self.rig_files() + [f for scan in self.scans for f in self.scan_files(scan)] + \
            [Path(take.c3d) for take in self.takes]
        return list(dict.fromkeys(found))


def _where(error) -> str:
    parts = []
    for part in error.absolute_path:
        parts.append(f"[{part}]" if isinstance(part, int) else (f".{part}" if parts else str(part)))
    return "".join(parts) or "the manifest"


def _json_type(value) -> str:
    for kind, name in ((bool, "boolean"), (int, "integer"), (float, "number"), (str, "string"), (list, "array"),
                       (dict, "object"), (type(None), "null")):
        if isinstance(value, kind):
            return name
    return type(value).__name__


def _a(kind: str) -> str:
    return f"an {kind}" if kind[0] in "aeiou" else f"a {kind}"


def _schema_error(path: Path, data) -> None:
    import jsonschema

    validator = jsonschema.Draft202012Validator(SESSION_SCHEMA)
    error = jsonschema.exceptions.best_match(validator.iter_errors(data))
    if error is None:
        return
    where = _where(error)
    if error.validator == "type":
        expected = error.validator_value
        message = f"must be {_a(expected)}, not {_a(_json_type(error.instance))} ({json.dumps(error.instance)[:60]})"
    elif error.validator in ("minItems", "maxItems"):
        low, high = error.schema.get("minItems"), error.schema.get("maxItems")
        wanted = f"exactly {low}" if low == high else (f"at least {low}" if high is None else f"{low} to {high}")
        message = f"must have {wanted} item{'s' if high != 1 else ''}, not {len(error.instance)}"
    elif error.validator == "additionalProperties":
        message = error.message.replace("Additional properties are not allowed", "unknown field(s)")
    elif error.validator == "pattern":
        message = (f"{error.instance!r} must be a plain identifier (ASCII letters, digits and _, not starting with a "
                   "digit)")
    elif error.validator == "maxLength":
        message = (f"a name of {len(error.instance)} characters ({error.instance[:20]!r}...); names are at most "
                   f"{error.validator_value} (they name files and prims)")
    elif error.validator == "const":
        message = f"must be {error.validator_value!r}, not {error.instance!r}"
    else:
        message = error.message
    raise FaceRigError(f"{path}: {where}: {message}")


def _file(root: Path, manifest: Path, where: str, value: str | None, allow_outside: bool) -> Path | None:
    if value is None:
        return None
    if Path(value).is_absolute() and not allow_outside:
        raise FaceRigError(f"{manifest}: {where} names the absolute path {value}; paths are relative to the "
                           "session folder (pass --allow-outside to read files elsewhere)")
    path = (root / value).resolve()
    if not allow_outside and path != root and root not in path.parents:
        lexical = Path(os.path.normpath(root / value))
        if lexical == root or root in lexical.parents:      # inside by name: a symlink on the way leads out
            raise FaceRigError(f"{manifest}: {where} names {value}, a symlink to {path}, which lies outside the "
                               f"session folder {root} (pass --allow-outside to follow it)")
        raise FaceRigError(f"{manifest}: {where} names {value}, which lies outside the session folder {root} "
                           "(pass --allow-outside to read files elsewhere)")
    if not path.exists():
        raise FaceRigError(f"{manifest}: {where} names {value}, which does not exist")
    regular_file(path, where)
    return path


def read_manifest(path: Path | str, *, allow_outside: bool = False) -> Session:
    """Read and check a session manifest; every error names the manifest and the field."""
    path = Path(path).resolve()
    if path.is_dir():
        path = path / "session.json"
    if not path.exists():
        raise FaceRigError(f"{path}: no session manifest here")
    data = read_json(path, "session manifest")
    _schema_error(path, data)
    if data["version"] != MANIFEST_VERSION:
        raise FaceRigError(f"{path}: manifest version {data['version']!r} is not {MANIFEST_VERSION}, the one "
                           "this facerig-usd reads")
    root = path.parent
    rig = data["rig"]
    files = lambda where, value: _file(root, path, where, value, allow_outside)  # noqa: E731
    scans = []
    for i, entry in enumerate(data["scans"]):
        where = f"scans[{i}]"
        scans.append(ScanEntry(entry["name"], files(f"{where}.mesh", entry["mesh"]),
                               files(f"{where}.texture", entry.get("texture")),
                               entry.get("expression", entry["name"]), list(entry.get("facs", [])),
                               entry.get("neutral", False), files(f"{where}.markers", entry.get("markers")),
                               _rigid_matrix(path, f"{where}.lower_teeth", entry.get("lower_teeth"))))
    neutrals = [s.name for s in scans if s.neutral]
    if len(neutrals) != 1:
        raise FaceRigError(f"{path}: exactly one scan must be marked neutral, found {len(neutrals)}"
                           + (f" ({', '.join(neutrals)})" if neutrals else ""))
    names = [s.name for s in scans]
    if len(set(names)) != len(names):
        raise FaceRigError(f"{path}: scan name '{next(n for n in names if names.count(n) > 1)}' is used twice")
    takes = [TakeEntry(t["name"], files(f"takes[{i}].c3d", t["c3d"]), t.get("fps"), t.get("units"))
             for i, t in enumerate(data.get("takes", []))]
    take_names = [t.name for t in takes]
    if len(set(take_names)) != len(take_names):
        raise FaceRigError(f"{path}: take name '{next(n for n in take_names if take_names.count(n) > 1)}' is "
                           "used twice")
    capture = data.get("capture", {})
    dot_radius = rig.get("dot_radius")
    if dot_radius is not None and not math.isfinite(dot_radius):
        raise FaceRigError(f"{path}: rig.dot_radius must be a finite number")
    return Session(path, data.get("actor", root.name), data.get("units", "mm"), capture.get("cameras", 0),
                   tuple(capture.get("resolution", (0, 0))), files("rig.mesh", rig["mesh"]),
                   files("rig.markers", rig["markers"]), files("rig.regions", rig.get("regions")),
                   files("rig.joints", rig.get("joints")), list(rig.get("rigid_markers", [])), dot_radius,
                   scans, takes, files("rig.eyes", rig.get("eyes")),
                   (files("rig.teeth.upper", rig["teeth"]["upper"]), files("rig.teeth.lower", rig["teeth"]["lower"]))
                   if "teeth" in rig else None)


RIGID_TOLERANCE = 1e-3
"""How far a rigid motion's rotation may be from orthonormal (largest entry of R^T R - I)."""


def _rigid_matrix(path: Path, where: str, values: list[float] | None) -> np.ndarray | None:
    """A manifest's 16 numbers as a rigid motion: row-major, acting on column vectors (p' = M p), last row
    (0, 0, 0, 1), a rotation (orthonormal, determinant +1) in its upper left."""
    if values is None:
        return None
    matrix = np.asarray(values, np.float64).reshape(4, 4)
    if not np.isfinite(matrix).all():
        raise FaceRigError(f"{path}: {where}: must hold finite numbers")
    rotation = matrix[:3, :3]
    if np.abs(matrix[3] - [0.0, 0.0, 0.0, 1.0]).max() > RIGID_TOLERANCE:
        raise FaceRigError(f"{path}: {where}: the last row must be 0 0 0 1 (a row-major matrix acting on column "
                           f"vectors), not {' '.join(f'{v:g}' for v in matrix[3])}")
    off = float(np.abs(rotation.T @ rotation - np.eye(3)).max())
    if off > RIGID_TOLERANCE or np.linalg.det(rotation) < 0:
        raise FaceRigError(f"{path}: {where}: is not a rigid motion (its upper-left 3 x 3 is "
                           + ("a reflection" if np.linalg.det(rotation) < 0 else f"{off:.3g} from orthonormal")
                           + "); the lower teeth move with the jaw, without scale or shear")
    return matrix
