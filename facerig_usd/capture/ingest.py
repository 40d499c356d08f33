"""``facerig ingest SESSION -o ACTOR``: a capture session into an actor stage (rig layer, ingest layer, scan
payloads, mocap markers), through the layer writer.

Everything the manifest names is read and checked before anything is written: the rig (mesh, marker and joint
sites, regions) and the takes first, then each scan (the neutral first), whose payload is written once it is
known good. A scan that fails is reported and left out (exit 1); a bad rig, take or neutral writes nothing
(exit 2). The root and the stage layers come last, so a killed ingest leaves no actor that looks complete, and
``--overwrite`` resumes it.
"""
from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import struct
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from pxr import Gf, Sdf, UsdGeom, UsdSkel, Vt

from facerig_usd.actor import (CAPTURE, MOCAP, RIG, RIG_EYES, RIG_JOINT_SITES, RIG_MARKERS, RIG_MESH, RIG_TEETH,
                               set_mesh)
from facerig_usd.capture.manifest import IDENTIFIER, UNITS_TO_MM, ScanEntry, Session, TakeEntry, read_manifest
from facerig_usd.errors import FaceRigError
from facerig_usd.files import image_spec, read_image, read_json, regular_file
from facerig_usd.geometry.mesh import MeshData, read_mesh, triangle_edges, weld_and_clean, wound_inward
from facerig_usd.geometry.sphere import eye_groups, fit_sphere
from facerig_usd.progress import Progress, quiet
from facerig_usd import __version__
from facerig_usd.stage import (LOCK_FILE, ROOT_LAYER, actor_lock, check_rig_topology, create_actor, is_actor,
                               layer_provenance, remove_layers, source_digests, stale_layers, write_asset_layer,
                               write_layer)

__all__ = ["ingest", "IngestResult", "check_output_folder", "payload_sources"]

_NAME = re.compile(IDENTIFIER)


@dataclass
class _Rig:
    mesh: MeshData
    markers: dict[str, int]
    joints: dict[str, int]
    regions: dict[str, np.ndarray] | None
    eyes: list[_Eye] = field(default_factory=list)
    teeth: list[tuple[str, MeshData]] = field(default_factory=list)   # ("upper", mesh), ("lower", mesh)


@dataclass
class _Eye:
    name: str
    points: np.ndarray
    triangles: np.ndarray
    centre: np.ndarray
    radius: float
    fit_error: float


@dataclass
class _Take:
    entry: TakeEntry
    names: list[str]
    points: np.ndarray      # (frames, markers, 3) mm, NaN where occluded
    fps: float


@dataclass
class IngestResult:
    """What ``ingest`` wrote: the root layer, each ingested scan's statistics, and the problems of those
    that were left out."""

    root: Path
    scans: dict[str, dict]
    takes: dict[str, dict]
    problems: list[str]
    removed: list[str] = field(default_factory=list)
    """The layers of the actor's earlier stages that a re-ingest removed, their inputs having changed."""
    current: list[str] = field(default_factory=list)
    """The scans whose payloads were made from the same files before, so not read again."""

    def as_dict(self) -> dict:
        return {"actor": str(self.root), "scans": self.scans, "takes": self.takes, "problems": self.problems,
                "removed": self.removed, "current": self.current}


def check_output_folder(actor_dir: Path, overwrite: bool) -> None:
    """An actor may be written into a new or empty folder, over an actor (with ``overwrite``), or over what a
    killed ingest left (its lock file, with ``overwrite``); never into another non-empty folder."""
    if actor_dir.exists() and not actor_dir.is_dir():
        raise FaceRigError(f"{actor_dir}: exists and is not a folder")
    if not actor_dir.exists() or not any(actor_dir.iterdir()):
        return
    if is_actor(actor_dir):
        if not overwrite:
            raise FaceRigError(f"{actor_dir / ROOT_LAYER}: an actor already exists here (pass --overwrite to "
                               "replace its ingest and rig layers)")
        return
    if (actor_dir / LOCK_FILE).exists():
        if not overwrite:
            raise FaceRigError(f"{actor_dir}: an ingest that did not finish left files here; pass --overwrite "
                               "to replace them")
        return
    raise FaceRigError(f"{actor_dir}: the folder is not empty and holds no actor; refusing to write into it "
                       "(give a new or empty folder)")


def _read_sites(path: Path, what: str, vertex_count: int, allow_empty: bool = False) -> dict[str, int]:
    sites = read_json(path, what)
    if not isinstance(sites, dict) or not (sites or allow_empty):
        raise FaceRigError(f"{path}: {what} must be a JSON object of name -> base-mesh vertex index")
    for name, vertex in sites.items():
        if not _NAME.match(name):
            raise FaceRigError(f"{path}: {what} name {name!r} must be a plain identifier (ASCII letters, digits and _)")
        if isinstance(vertex, bool) or not isinstance(vertex, int):
            raise FaceRigError(f"{path}: {what} '{name}' must be a vertex index (an integer), not {vertex!r}")
        if not 0 <= vertex < vertex_count:
            raise FaceRigError(f"{path}: {what} '{name}' names vertex {vertex}, outside the base mesh's "
                               f"{vertex_count} vertices")
    return sites


def _read_regions(path: Path, vertex_count: int) -> dict[str, np.ndarray]:
    import zipfile

    regular_file(path, "rig.regions")
    try:
        with np.load(path, allow_pickle=False) as data:
            missing = sorted({"names", "weights"} - set(data.files))
            if missing:
                raise FaceRigError(f"{path}: regions file lacks {' and '.join(missing)} (it needs 'names' (R,) "
                                   "and 'weights' (V, R))")
            names, weights = [str(n) for n in np.atleast_1d(data["names"])], np.asarray(data["weights"])
    except FaceRigError:
        raise
    except (ValueError, OSError, EOFError, zipfile.BadZipFile) as exc:
        raise FaceRigError(f"{path}: not a readable .npz regions file ({exc})") from None
    if weights.shape != (vertex_count, len(names)) or not np.issubdtype(weights.dtype, np.number):
        raise FaceRigError(f"{path}: weights are {weights.shape} {weights.dtype}, expected ({vertex_count}, "
                           f"{len(names)}) numbers")
    bad = [n for n in names if not _NAME.match(n)]
    if bad or len(set(names)) != len(names):
        raise FaceRigError(f"{path}: region names must be unique plain identifiers ({bad or names})")
    weights = weights.astype(np.float64)
    if not np.isfinite(weights).all():
        vertex = int(np.flatnonzero(~np.isfinite(weights).all(1))[0])
        raise FaceRigError(f"{path}: region weight of vertex {vertex} is NaN or infinite")
    if weights.min() < -1e-3 or weights.max() > 1 + 1e-3:
        raise FaceRigError(f"{path}: region weights must lie in [0, 1] (found {weights.min():.4g} to "
                           f"{weights.max():.4g})")
    if np.abs(weights.sum(1) - 1).max() > 1e-3:
        vertex = int(np.argmax(np.abs(weights.sum(1) - 1)))
        raise FaceRigError(f"{path}: region weights do not sum to one at every vertex (vertex {vertex}: "
                           f"{weights[vertex].sum():.4g})")
    return dict(zip(names, weights.T))


def _read_rig(session: Session, scale: float) -> _Rig:
    mesh = read_mesh(session.rig_mesh)
    if len(mesh.triangles) == 0:
        raise FaceRigError(f"{session.rig_mesh}: the base mesh has no faces")
    mesh = mesh._replace(points=mesh.points * scale)
    markers = _read_sites(session.rig_markers, "marker site", len(mesh.points))
    unknown = sorted(set(session.rigid_markers) - set(markers))
    if unknown:
        raise FaceRigError(f"{session.path}: rig.rigid_markers names {', '.join(unknown)}, which are not marker "
                           f"sites of {session.rig_markers.name}")
    joints = _read_sites(session.rig_joints, "joint site", len(mesh.points), allow_empty=True) if session.rig_joints else {}
    shared = sorted(set(joints) & set(markers))
    if shared:
        raise FaceRigError(f"{session.rig_joints}: joint sites {', '.join(shared)} have the names of marker sites")
    regions = _read_regions(session.rig_regions, len(mesh.points)) if session.rig_regions else None
    eyes = _read_eyes(session.rig_eyes, scale) if session.rig_eyes else []
    teeth = []
    for row, path in zip(("upper", "lower"), session.rig_teeth or ()):
        teeth_mesh = read_mesh(path)
        if len(teeth_mesh.triangles) == 0:
            raise FaceRigError(f"{path}: the {row} teeth mesh (rig.teeth.{row}) has no faces")
        teeth.append((row, teeth_mesh._replace(points=teeth_mesh.points * scale)))
    return _Rig(mesh, markers, joints, regions, eyes, teeth)


EYE_FIT_TOLERANCE = 0.15
"""How far (RMS, as a fraction of its radius) an eye's vertices may lie from its fitted sphere: a cornea's
bulge and an inset iris stay well inside it (ICT-FaceKit's eyes: 0.07)."""


def _read_eyes(path: Path, scale: float) -> list[_Eye]:
    """The eyeballs of ``rig.eyes``: at most two eyes, each one or more shells (sclera, iris, cornea) that
    one sphere fits; named EyeL (+x, the actor's left) and EyeR, or Eye for a single one."""
    mesh = read_mesh(path)
    if len(mesh.triangles) == 0:
        raise FaceRigError(f"{path}: the eyes mesh has no faces")
    points = mesh.points * scale
    groups = eye_groups(points, mesh.triangles)
    if not groups or len(groups) > 2:
        raise FaceRigError(f"{path}: found {len(groups)} eyes (shells that one sphere fits); rig.eyes must hold "
                           "one or two eyeballs")
    names = ["EyeL", "EyeR"] if len(groups) == 2 else ["Eye"]
    eyes = []
    for name, ids in zip(names, groups):
        centre, radius, error = fit_sphere(points[ids])
        if not radius > 0 or error > EYE_FIT_TOLERANCE * radius:
            raise FaceRigError(f"{path}: {name} is no eyeball: its vertices lie {error:.3g} mm (RMS) from the "
                               f"sphere that fits them best (radius {radius:.3g} mm), more than "
                               f"{EYE_FIT_TOLERANCE:.0%} of it")
        keep = np.zeros(len(points), bool)
        keep[ids] = True
        triangles = mesh.triangles[keep[mesh.triangles].all(1)]
        remap = np.cumsum(keep) - 1
        eyes.append(_Eye(name, points[ids], remap[triangles], centre, radius, error))
    return eyes


def _c3d_declared_frames(path: Path) -> tuple[int, int] | None:
    """(frames, bytes the point and analog data need) from a little-endian (Intel) C3D header, or None when
    the header is of another processor type. ezc3d reads what a truncated file holds without a word."""
    with open(path, "rb") as handle:
        header = handle.read(512)
        if len(header) < 512:
            return None
        handle.seek(512)
        parameters = handle.read(4)
    if len(parameters) < 4 or parameters[3] != 84:   # 84: Intel
        return None
    points, analog, first, last = struct.unpack_from("<HHHH", header, 2)
    scale, = struct.unpack_from("<f", header, 12)
    data_start, = struct.unpack_from("<H", header, 16)
    frames = last - first + 1
    size = 4 if scale < 0 else 2
    return frames, (data_start - 1) * 512 + frames * (points * 4 + analog) * size


def _take_scale(point, take: TakeEntry, session_units: str, path: Path) -> float:
    """mm per unit of a take: its own POINT:UNITS (what the mocap system wrote), else the manifest's units for
    the take, else the session's; a take whose file and manifest entry disagree is refused."""
    stated = None
    if "UNITS" in point and len(point["UNITS"]["value"]):
        stated = str(point["UNITS"]["value"][0]).strip().lower() or None
    if stated is not None and stated not in UNITS_TO_MM:
        raise FaceRigError(f"{path}: take '{take.name}' is in '{stated}' (POINT:UNITS), which is none of "
                           f"{', '.join(UNITS_TO_MM)}")
    if stated and take.units and stated != take.units:
        raise FaceRigError(f"{path}: take '{take.name}' is in {stated} (POINT:UNITS) but the manifest says "
                           f"{take.units}")
    return UNITS_TO_MM[stated or take.units or session_units]


def _rig_label(label: str, rig_markers: dict[str, int]) -> str:
    """A C3D label as the rig names it: a subject prefix (Vicon's ``Subject:m000``) stripped when the rest is
    a rig marker and the whole is not."""
    if label not in rig_markers and ":" in label and label.rsplit(":", 1)[1] in rig_markers:
        return label.rsplit(":", 1)[1]
    return label


def _read_take(take: TakeEntry, rig_markers: dict[str, int], session_units: str,
               rig_joints: dict[str, int] | None = None) -> _Take:
    import ezc3d

    path = regular_file(take.c3d, f"take '{take.name}'")
    try:
        c3d = ezc3d.c3d(str(path))
    except (OSError, RuntimeError, ValueError) as exc:
        raise FaceRigError(f"{path}: take '{take.name}' is not a readable C3D file ({exc})") from None
    point = c3d["parameters"]["POINT"]
    names: list[str] = []
    block = 1
    while True:  # LABELS, LABELS2, LABELS3, ...: 255 labels a block
        key = "LABELS" if block == 1 else f"LABELS{block}"
        if key not in point:
            break
        names += [_rig_label(str(n).strip(), {**rig_markers, **(rig_joints or {})}) for n in point[key]["value"]]
        block += 1
    data = np.asarray(c3d["data"]["points"], dtype=np.float64)
    count = data.shape[1]
    names = names[:count]
    if len(names) < count:
        raise FaceRigError(f"{path}: take '{take.name}' has {count} points but only {len(names)} labels")
    declared = _c3d_declared_frames(path)
    if declared is not None and (data.shape[2] < declared[0] or path.stat().st_size < declared[1]):
        raise FaceRigError(f"{path}: take '{take.name}' is truncated: its header declares {declared[0]} frames, "
                           f"the file holds {data.shape[2]} whole")
    if data.shape[2] == 0:
        raise FaceRigError(f"{path}: take '{take.name}' has no frames")
    rate = float(point["RATE"]["value"][0]) if "RATE" in point and len(point["RATE"]["value"]) else 0.0
    if take.fps is not None and rate > 0 and abs(take.fps - rate) > 1e-3 * rate:
        raise FaceRigError(f"{path}: take '{take.name}' is recorded at {rate:g} frames/s but the manifest says "
                           f"{take.fps:g}")
    fps = take.fps if take.fps is not None else rate
    if not fps > 0:
        raise FaceRigError(f"{path}: take '{take.name}' states no frame rate; give takes[].fps in the manifest")
    known = [n for n in names if n in rig_markers]
    if not known:
        raise FaceRigError(f"{path}: take '{take.name}' shares no marker with the rig (its labels: "
                           f"{', '.join(names[:5])}{', ...' if len(names) > 5 else ''})")
    scale = _take_scale(point, take, session_units, path)
    positions = data[:3].transpose(2, 1, 0) * scale        # (frames, markers, 3)
    if "meta_points" in c3d["data"]:
        residual = np.asarray(c3d["data"]["meta_points"]["residuals"])[0].T  # (frames, markers)
        positions[residual < 0] = np.nan   # the C3D convention for an occluded sample
    positions[~np.isfinite(positions).all(-1)] = np.nan
    return _Take(take, names, positions, fps)


def _relative(from_dir: Path, target: Path) -> str:
    return os.path.relpath(target, from_dir).replace(os.sep, "/")


def _check_texture(scan: ScanEntry, where: str) -> None:
    """A texture's header within the caps; a float image (EXR, float TIFF) decoded and checked for NaN."""
    if image_spec(scan.texture, f"texture of {where}")[3]:
        read_image(scan.texture, f"texture of {where}")


def _prepare_scan(scan: ScanEntry, scale: float, rig_markers: dict[str, int]
                  ) -> tuple[np.ndarray, np.ndarray, MeshData, dict, dict | None, bool]:
    where = f"scan '{scan.name}' ({scan.mesh})"
    mesh = read_mesh(scan.mesh)
    if len(mesh.triangles) == 0:
        raise FaceRigError(f"{where}: mesh is empty")
    markers = None
    if scan.markers is not None:
        given = read_json(scan.markers, f"markers of scan '{scan.name}'")
        ok = isinstance(given, dict) and given and all(
            _NAME.match(k) and isinstance(v, list) and len(v) == 3 and
            all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v) for k, v in given.items())
        if not ok:
            raise FaceRigError(f"{scan.markers}: markers of scan '{scan.name}' must be a JSON object of marker "
                               "name -> [x, y, z]")
        markers = {k: np.asarray(v, float) * scale for k, v in given.items()}
        if not set(markers) & set(rig_markers):
            names = sorted(markers)
            raise FaceRigError(f"{scan.markers}: markers of scan '{scan.name}': none of its {len(names)} names "
                               f"({', '.join(names[:4])}{', ...' if len(names) > 4 else ''}) is a marker site of "
                               f"the rig (such as {', '.join(sorted(rig_markers)[:4])})")
    if scan.texture is None and markers is None:
        raise FaceRigError(f"{where}: has no texture to find its painted dots in and no marker positions; give "
                           "it a texture or a markers file")
    if scan.texture is not None:
        if mesh.uv is None:
            raise FaceRigError(f"{where}: has a texture but no texture coordinates (vt) to map it")
        _check_texture(scan, where)
    count = len(mesh.triangles)
    points, faces, keep = weld_and_clean(mesh.points * scale, mesh.triangles)
    if len(faces) == 0:
        raise FaceRigError(f"{where}: every face is degenerate")
    uv_index = mesh.uv_index[keep] if mesh.uv_index is not None else None
    reversed_winding = wound_inward(points, faces)
    if reversed_winding:   # faces outward, as the alignment's camera and normals take them
        faces = np.ascontiguousarray(faces[:, ::-1])
        uv_index = np.ascontiguousarray(uv_index[:, ::-1]) if uv_index is not None else None
    edges = triangle_edges(faces)
    stats = {"triangleCount": len(faces), "vertexCount": len(points),
             "meanEdgeLength": float(np.linalg.norm(points[edges[:, 0]] - points[edges[:, 1]], axis=1).mean()),
             "removedFaceCount": count - len(keep)}
    return points, faces, mesh._replace(uv_index=uv_index), stats, markers, reversed_winding


def _entry_digest(scan: ScanEntry, session: Session) -> str:
    """A digest of what the manifest says of one scan (and the session's units), so that an edit of another
    scan's entry or of the takes leaves this scan's payload current; paths relative to the manifest, so that a
    session moved whole keeps it."""
    folder = Path(session.path).resolve().parent

    def plain(value):
        if isinstance(value, np.ndarray):
            return value.tolist()
        if isinstance(value, Path):
            return os.path.relpath(Path(value).resolve(), folder).replace(os.sep, "/")
        return value

    fields = {k: plain(v) for k, v in vars(scan).items()}
    return hashlib.sha256(json.dumps([fields, session.units], sort_keys=True).encode()).hexdigest()


def payload_sources(actor_dir: Path, session: Session, scan: ScanEntry,
                    rig_sources: dict[str, str] | None = None) -> dict[str, str]:
    """What a scan's payload is made from, as its provenance records it: the sha256 of the rig's files and of the
    scan's, and a digest of the scan's entry in the manifest."""
    if rig_sources is None:
        rig_sources = source_digests(actor_dir, session.rig_files())
    return {**rig_sources, **source_digests(actor_dir, session.scan_files(scan)),
            "entry": _entry_digest(scan, session)}


def _current_payload(actor_dir: Path, scan: ScanEntry, sources: dict) -> dict | None:
    """The statistics of the scan's payload when it was made from these very ``sources``; else None."""
    path = actor_dir / "scans" / f"{scan.name}.usdc"
    recorded = layer_provenance(path) if path.is_file() else None
    if not recorded or recorded.get("version") != __version__:
        return None
    parameters = recorded["parameters"]
    if parameters.get("sources") != sources or "stats" not in parameters:
        return None
    return parameters["stats"]


def _write_scan_payload(actor_dir: Path, scan: ScanEntry, prepared, sources: dict) -> dict:
    points, faces, mesh, stats, markers, _ = prepared
    parameters = {"mesh": _relative(actor_dir, Path(scan.mesh).resolve()), "sources": sources, "stats": stats}
    with write_asset_layer(actor_dir, f"scans/{scan.name}.usdc", parameters=parameters) as stage:
        geom = UsdGeom.Mesh.Define(stage, "/Scan")
        stage.SetDefaultPrim(geom.GetPrim())
        set_mesh(geom, points, faces, mesh.uv, mesh.uv_index)
        if markers is not None:
            locators = stage.DefinePrim("/Scan/Locators", "FaceRigLocatorSet")
            locators.GetAttribute("names").Set(list(markers))
            locators.GetAttribute("positions").Set(Vt.Vec3fArray.FromNumpy(
                np.asarray(list(markers.values())).astype(np.float32)))
            locators.GetAttribute("source").Set("manifest")
    return stats


def ingest(session_path: Path | str, actor_dir: Path | str, *, overwrite: bool = False,
           allow_outside: bool = False, progress: Progress | None = None) -> IngestResult:
    """Ingest a session into ``actor_dir``; returns what was written and the problems of the scans left out.
    Raises FaceRigError, having written nothing, for a bad manifest, rig, take or neutral scan."""
    progress = progress or quiet()
    session = read_manifest(session_path, allow_outside=allow_outside)
    actor_dir = Path(actor_dir).resolve()
    check_output_folder(actor_dir, overwrite)
    scale = UNITS_TO_MM[session.units]
    rig = _read_rig(session, scale)
    check_rig_topology(actor_dir, len(rig.mesh.points), rig.mesh.triangles)   # an artist's fix, an edit: made on it
    takes = [_read_take(take, rig.markers, session.units, rig.joints) for take in session.takes]
    problems: list[str] = []
    ingested: list[tuple[ScanEntry, dict]] = []
    scans = sorted(session.scans, key=lambda s: not s.neutral)   # the neutral first: without it, nothing
    fresh = not actor_dir.exists() or not any(actor_dir.iterdir())
    try:
        with actor_lock(actor_dir, create=True):
            rig_sources = source_digests(actor_dir, session.rig_files())
            reused: list[str] = []
            for scan in scans:
                progress.item(scan.name, 2, "read and check")
                sources = payload_sources(actor_dir, session, scan, rig_sources)
                stats = _current_payload(actor_dir, scan, sources)
                if stats is not None:   # the same files as the payload was made from: not read again
                    ingested.append((scan, stats))
                    reused.append(scan.name)
                    progress.finish(scan.name, f"{stats['triangleCount']:,} triangles (current)")
                    continue
                try:
                    prepared = _prepare_scan(scan, scale, rig.markers)
                    *_, reversed_winding = prepared
                    if reversed_winding:
                        progress.note(f"scan '{scan.name}' ({scan.mesh}): its faces were wound inward; ingested "
                                      "with their winding reversed, to face out")
                    progress.step(scan.name, "write")
                    ingested.append((scan, _write_scan_payload(actor_dir, scan, prepared, sources)))
                    progress.finish(scan.name, f"{ingested[-1][1]['triangleCount']:,} triangles")
                except FaceRigError as exc:
                    if scan.neutral:
                        raise FaceRigError(f"{exc} (the neutral: nothing was ingested)") from None
                    problems.append(str(exc))
                    progress.finish(scan.name, "left out")
            create_actor(actor_dir, session.actor, meters_per_unit=0.001, capture_units=session.units,
                         camera_count=session.cameras, camera_resolution=session.resolution, overwrite=True,
                         manifest=session.path)
            _write_ingest_layer(actor_dir, session, ingested, takes)
            _write_rig_layer(actor_dir, session, rig, scale)       # after ingest, which it follows in the order
            removed = [] if fresh else [layer for layer, _ in stale_layers(actor_dir)]
            if removed:
                # what align, maps, ... made from the actor's earlier session no longer follows from its inputs
                remove_layers(actor_dir, removed)
    except FaceRigError:
        if fresh and actor_dir.exists() and not is_actor(actor_dir):
            for child in actor_dir.iterdir():   # the folder was empty: a refused ingest leaves it so
                shutil.rmtree(child) if child.is_dir() else child.unlink()
        raise
    return IngestResult(actor_dir / ROOT_LAYER, {scan.name: stats for scan, stats in ingested},
                        {t.entry.name: {"frames": int(len(t.points)), "fps": t.fps, "markers": len(t.names)}
                         for t in takes}, problems, removed, reused)


def _write_rig_layer(actor_dir: Path, session: Session, rig: _Rig, scale: float) -> None:
    points = rig.mesh.points
    # paths relative to the actor, so that an actor moved with its session keeps the same provenance
    parameters = {"mesh": _relative(actor_dir, Path(session.rig_mesh).resolve())}
    if session.rig_eyes:
        parameters["eyes"] = _relative(actor_dir, Path(session.rig_eyes).resolve())
    if session.rig_teeth:
        parameters["teeth"] = [_relative(actor_dir, Path(p).resolve()) for p in session.rig_teeth]
    parameters["sources"] = source_digests(actor_dir, session.rig_files())
    # made from the rig's files alone: the ingest layer, which a change of any scan or take rewrites, is no input
    with write_layer(actor_dir, "rig", parameters=parameters, inputs={}) as stage:
        UsdSkel.Root.Define(stage, RIG)
        mesh = UsdGeom.Mesh.Define(stage, RIG_MESH)
        set_mesh(mesh, points, rig.mesh.triangles, rig.mesh.uv, rig.mesh.uv_index)
        prim = mesh.GetPrim()
        for name, weight in (rig.regions or {}).items():
            prim.ApplyAPI("FaceRigRegionAPI", name)
            prim.GetAttribute(f"faceRegion:{name}:vertexWeights").Set(Vt.FloatArray.FromNumpy(
                weight.astype(np.float32)))
        locators = stage.DefinePrim(RIG_MARKERS, "FaceRigLocatorSet")
        ids = np.asarray(list(rig.markers.values()), np.int64)
        locators.GetAttribute("names").Set(list(rig.markers))
        locators.GetAttribute("positions").Set(Vt.Vec3fArray.FromNumpy(points[ids].astype(np.float32)))
        locators.GetAttribute("vertexIndices").Set(Vt.IntArray.FromNumpy(ids.astype(np.int32)))
        locators.GetAttribute("source").Set("rig")
        locators.GetAttribute("rigidNames").Set(session.rigid_markers)
        if session.dot_radius is not None:
            locators.GetAttribute("dotRadius").Set(float(session.dot_radius * scale))
        if rig.eyes:
            UsdGeom.Scope.Define(stage, RIG_EYES)
        for eye in rig.eyes:
            eye_mesh = UsdGeom.Mesh.Define(stage, f"{RIG_EYES}/{eye.name}")
            set_mesh(eye_mesh, eye.points, eye.triangles)
            eye_prim = eye_mesh.GetPrim()
            eye_prim.ApplyAPI("FaceRigEyeAPI")
            eye_prim.GetAttribute("faceRig:eye:center").Set(Gf.Vec3f(*map(float, eye.centre)))
            eye_prim.GetAttribute("faceRig:eye:radius").Set(float(eye.radius))
            eye_prim.GetAttribute("faceRig:eye:fitError").Set(float(eye.fit_error))
        if rig.teeth:
            UsdGeom.Scope.Define(stage, RIG_TEETH)
        for row, teeth_mesh in rig.teeth:
            prim = UsdGeom.Mesh.Define(stage, f"{RIG_TEETH}/{row.capitalize()}")
            set_mesh(prim, teeth_mesh.points, teeth_mesh.triangles)
            prim.GetPrim().ApplyAPI("FaceRigTeethAPI")
            prim.GetPrim().GetAttribute("faceRig:teeth:row").Set(row)
        if rig.joints:
            extra = stage.DefinePrim(RIG_JOINT_SITES, "FaceRigLocatorSet")
            ids = np.asarray(list(rig.joints.values()), dtype=np.int64)
            extra.GetAttribute("names").Set(list(rig.joints))
            extra.GetAttribute("positions").Set(Vt.Vec3fArray.FromNumpy(points[ids].astype(np.float32)))
            extra.GetAttribute("vertexIndices").Set(Vt.IntArray.FromNumpy(ids.astype(np.int32)))
            extra.GetAttribute("source").Set("rig")


def _write_ingest_layer(actor_dir: Path, session: Session, ingested: list[tuple[ScanEntry, dict]],
                        takes: list[_Take]) -> None:
    parameters = {"session": _relative(actor_dir, Path(session.path).resolve()),
                  "sources": source_digests(actor_dir, session.files())}
    with write_layer(actor_dir, "ingest", parameters=parameters) as stage:
        UsdGeom.Scope.Define(stage, CAPTURE)
        layers_dir = actor_dir / "layers"
        for scan, stats in ingested:
            prim = UsdGeom.Mesh.Define(stage, f"{CAPTURE}/{scan.name}").GetPrim()
            prim.GetPayloads().AddPayload(f"../scans/{scan.name}.usdc")
            prim.ApplyAPI("FaceRigScanAPI")
            prim.GetAttribute("faceRig:scan:expression").Set(scan.expression)
            prim.GetAttribute("faceRig:scan:facsCodes").Set(scan.facs)
            prim.GetAttribute("faceRig:scan:isNeutral").Set(scan.neutral)
            prim.GetAttribute("faceRig:scan:sourceMesh").Set(Sdf.AssetPath(_relative(layers_dir, scan.mesh)))
            if scan.texture:
                prim.GetAttribute("faceRig:scan:sourceTexture").Set(
                    Sdf.AssetPath(_relative(layers_dir, scan.texture)))
            for key, value in stats.items():
                prim.GetAttribute(f"faceRig:scan:{key}").Set(value)
            if scan.lower_teeth is not None:
                jaw = scan.lower_teeth.copy()
                jaw[:3, 3] *= UNITS_TO_MM[session.units]   # stage units are mm
                prim.GetAttribute("faceRig:scan:lowerTeethTransform").Set(Gf.Matrix4d(jaw.T.tolist()))
        if takes:
            UsdGeom.Scope.Define(stage, MOCAP)
        for take in takes:
            prim = stage.DefinePrim(f"{MOCAP}/{take.entry.name}", "FaceRigLocatorSet")
            prim.GetAttribute("names").Set(take.names)
            prim.GetAttribute("source").Set("manifest")
            prim.CreateAttribute("faceRig:take:framesPerSecond", Sdf.ValueTypeNames.Double, True,
                                 Sdf.VariabilityUniform).Set(float(take.fps))
            positions, confidence = prim.GetAttribute("positions"), prim.GetAttribute("confidence")
            per_frame = stage.GetTimeCodesPerSecond() / take.fps   # the take's frames in the stage's time codes
            for frame, frame_points in enumerate(take.points):
                seen = np.isfinite(frame_points).all(1)
                time = frame * per_frame
                positions.Set(Vt.Vec3fArray.FromNumpy(np.nan_to_num(frame_points).astype(np.float32)), time)
                confidence.Set(Vt.FloatArray.FromNumpy(seen.astype(np.float32)), time)
