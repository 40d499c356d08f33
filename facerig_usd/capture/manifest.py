"""The capture-session manifest (``session.json``, format ``facerig-session`` version 1); see samples/README.md."""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

from facerig_usd.errors import FaceRigError

__all__ = ["Session", "ScanEntry", "TakeEntry", "read_manifest", "MANIFEST_VERSION", "UNITS_TO_MM"]

MANIFEST_VERSION = 1
UNITS_TO_MM = {"mm": 1.0, "cm": 10.0, "m": 1000.0}


@dataclass
class ScanEntry:
    name: str
    mesh: Path
    texture: Path | None
    expression: str
    facs: list[str] = field(default_factory=list)
    neutral: bool = False
    markers: Path | None = None


@dataclass
class TakeEntry:
    name: str
    c3d: Path
    fps: float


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
    dot_radius: float
    scans: list[ScanEntry]
    takes: list[TakeEntry]


def _file(root: Path, manifest: Path, where: str, value, required: bool = True) -> Path | None:
    if value is None and not required:
        return None
    if not isinstance(value, str) or not value:
        raise FaceRigError(f"{manifest}: {where} must be a relative file path")
    path = (root / value).resolve()
    if not path.exists():
        raise FaceRigError(f"{manifest}: {where} names {value}, which does not exist")
    return path


def read_manifest(path: Path | str) -> Session:
    """Read and check a session manifest; every error names the manifest and the field."""
    path = Path(path)
    if path.is_dir():
        path = path / "session.json"
    if not path.exists():
        raise FaceRigError(f"{path}: no session manifest here")
    try:
        data = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise FaceRigError(f"{path}: not valid JSON ({exc})") from None
    if data.get("format") != "facerig-session":
        raise FaceRigError(f"{path}: 'format' must be 'facerig-session'")
    if data.get("version") != MANIFEST_VERSION:
        raise FaceRigError(f"{path}: manifest version {data.get('version')!r} is not {MANIFEST_VERSION}, the one "
                           "this facerig-usd reads")
    units = data.get("units", "mm")
    if units not in UNITS_TO_MM:
        raise FaceRigError(f"{path}: units '{units}' must be one of {', '.join(UNITS_TO_MM)}")
    root = path.parent
    rig = data.get("rig") or {}
    scans = []
    for i, entry in enumerate(data.get("scans") or []):
        where = f"scans[{i}]"
        name = entry.get("name")
        if not isinstance(name, str) or not name.isidentifier():
            raise FaceRigError(f"{path}: {where}.name {name!r} must be a plain identifier (letters, digits, _)")
        scans.append(ScanEntry(name, _file(root, path, f"{where}.mesh", entry.get("mesh")),
                               _file(root, path, f"{where}.texture", entry.get("texture"), required=False),
                               entry.get("expression", name), list(entry.get("facs", [])),
                               bool(entry.get("neutral", False)),
                               _file(root, path, f"{where}.markers", entry.get("markers"), required=False)))
    if not scans:
        raise FaceRigError(f"{path}: 'scans' lists no scan")
    if sum(s.neutral for s in scans) != 1:
        raise FaceRigError(f"{path}: exactly one scan must be marked neutral, "
                           f"found {sum(s.neutral for s in scans)}")
    names = [s.name for s in scans]
    if len(set(names)) != len(names):
        raise FaceRigError(f"{path}: scan names must be unique")
    takes = [TakeEntry(t.get("name", f"take{i}"), _file(root, path, f"takes[{i}].c3d", t.get("c3d")),
                       float(t.get("fps", 30.0))) for i, t in enumerate(data.get("takes") or [])]
    capture = data.get("capture") or {}
    return Session(path, str(data.get("actor", root.name)), units, int(capture.get("cameras", 0)),
                   tuple(capture.get("resolution", (0, 0))), _file(root, path, "rig.mesh", rig.get("mesh")),
                   _file(root, path, "rig.markers", rig.get("markers")),
                   _file(root, path, "rig.regions", rig.get("regions"), required=False),
                   _file(root, path, "rig.joints", rig.get("joints"), required=False),
                   [str(n) for n in rig.get("rigid_markers", [])], float(rig.get("dot_radius", 1.5)), scans, takes)
