"""``facerig ingest SESSION -o ACTOR``: a capture session into an actor stage (rig layer, ingest layer, scan
payloads, mocap markers), through the layer writer."""
from __future__ import annotations

import json
import os
from collections.abc import Callable
from pathlib import Path

import numpy as np
from pxr import Gf, Sdf, UsdGeom, UsdSkel, Vt

from facerig_usd.capture.manifest import UNITS_TO_MM, Session, read_manifest
from facerig_usd.errors import FaceRigError
from facerig_usd.stage import create_actor, write_asset_layer, write_layer

__all__ = ["read_mesh", "clean_faces", "triangle_edges", "merge_seams", "weld_and_clean", "set_mesh", "ingest"]


def read_mesh(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, np.ndarray | None]:
    """Points, triangles, UVs and per-corner UV indices of an OBJ (polygons fanned) or PLY (trimesh)."""
    if path.suffix.lower() == ".ply":
        import trimesh

        mesh = trimesh.load(path, process=False, force="mesh")
        uv = getattr(mesh.visual, "uv", None)
        return np.asarray(mesh.vertices), np.asarray(mesh.faces), uv, None if uv is None else np.asarray(mesh.faces)
    if path.suffix.lower() != ".obj":
        raise FaceRigError(f"{path}: scan meshes must be OBJ or PLY")
    vertices, uvs, faces, uv_faces = [], [], [], []
    with open(path) as handle:
        for line in handle:
            tag = line[:2]
            if tag == "v ":
                vertices.append(line.split()[1:4])
            elif tag == "vt":
                uvs.append(line.split()[1:3])
            elif tag == "f ":
                corners = [c.split("/") for c in line.split()[1:]]
                v = [int(c[0]) - 1 for c in corners]
                t = [int(c[1]) - 1 if len(c) > 1 and c[1] else -1 for c in corners]
                for k in range(1, len(v) - 1):
                    faces.append((v[0], v[k], v[k + 1]))
                    uv_faces.append((t[0], t[k], t[k + 1]))
    points = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    tris = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    uv = np.asarray(uvs, dtype=np.float64).reshape(-1, 2) if uvs else None
    uv_index = np.asarray(uv_faces, dtype=np.int64).reshape(-1, 3) if uv is not None else None
    if uv_index is not None and (uv_index < 0).any():
        uv, uv_index = None, None
    return points, tris, uv, uv_index


def clean_faces(points: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Indices of the faces to keep: no repeated vertex, non-zero area, no duplicate of an earlier face."""
    keep = (faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 0] != faces[:, 2])
    a, b, c = points[faces[:, 0]], points[faces[:, 1]], points[faces[:, 2]]
    keep &= np.linalg.norm(np.cross(b - a, c - a), axis=1) > 1e-12
    _, first = np.unique(np.sort(faces, axis=1), axis=0, return_index=True)
    unique = np.zeros(len(faces), bool); unique[first] = True
    return np.flatnonzero(keep & unique)


def triangle_edges(faces: np.ndarray) -> np.ndarray:
    """(3F, 2) the three edges of every triangle, each once per triangle that has it."""
    return np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])


def merge_seams(points: np.ndarray, faces: np.ndarray, tolerance: float = 0.1
                ) -> tuple[np.ndarray, np.ndarray]:
    """Weld the vertices that an exporter split at UV seams, so the mesh is one connected surface: vertices
    closer than ``tolerance`` times the median edge length become one, at their mean. Copies are not always
    bit-identical (a float path of their own, or, in sessions made before the generator kept them together,
    each side's normal moved them a few hundredths of an edge apart, where the next vertex is a third of an
    edge or more away). An exact match left a crack along every chart seam of those scans, where the nearest
    vertex's fan misses the closest point by up to 1.7 mm (``benchmarks/bench_projection.py --no-weld``)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    if len(faces) == 0:
        return points, faces
    edges = triangle_edges(faces)
    radius = tolerance * float(np.median(np.linalg.norm(points[edges[:, 0]] - points[edges[:, 1]], axis=1)))
    pairs = cKDTree(points).query_pairs(radius, output_type="ndarray") if radius > 0 else np.zeros((0, 2), int)
    n = len(points)
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    count, group = connected_components(graph, directed=False)
    welded = np.zeros((count, points.shape[1]))
    np.add.at(welded, group, points)
    welded /= np.bincount(group, minlength=count)[:, None]
    return welded, group[faces]


def weld_and_clean(points: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A scan's surface as ingest stores it: the seams welded (:func:`merge_seams`), then the faces
    :func:`clean_faces` keeps (after the weld: it may join the corners of a sliver too). Returns the points,
    the kept faces and their indices into ``faces``."""
    points, faces = merge_seams(points, faces)
    keep = clean_faces(points, faces)
    return points, faces[keep], keep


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


def _relative(from_dir: Path, target: Path) -> str:
    return os.path.relpath(target, from_dir).replace(os.sep, "/")


def ingest(session_path: Path | str, actor_dir: Path | str, *, overwrite: bool = False,
           progress: Callable[[str], None] | None = None) -> list[str]:
    """Ingest a session; returns the problems of scans that could not be ingested (the others are)."""
    session = read_manifest(session_path)
    actor_dir = Path(actor_dir)
    say = progress or (lambda message: None)
    scale = UNITS_TO_MM[session.units]
    create_actor(actor_dir, session.actor, meters_per_unit=0.001, capture_units=session.units,
                 camera_count=session.cameras, camera_resolution=session.resolution, overwrite=overwrite)
    _write_rig(session, actor_dir, scale)
    problems, ingested = [], []
    for scan in session.scans:
        say(f"scan {scan.name}")
        try:
            ingested.append(_write_scan(session, scan, actor_dir, scale))
        except FaceRigError as exc:
            problems.append(str(exc))
    with write_layer(actor_dir, "ingest", parameters={"session": str(session.path)}) as stage:
        UsdGeom.Scope.Define(stage, "/Actor/Capture")
        layers_dir = actor_dir / "layers"
        for scan, stats in ingested:
            prim = UsdGeom.Mesh.Define(stage, f"/Actor/Capture/{scan.name}").GetPrim()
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
        _write_takes(stage, session, scale)
    return problems


def _write_rig(session: Session, actor_dir: Path, scale: float) -> None:
    points, faces, uv, uv_index = read_mesh(session.rig_mesh)
    points = points * scale
    markers = json.loads(session.rig_markers.read_text())
    if any(not 0 <= int(v) < len(points) for v in markers.values()):
        raise FaceRigError(f"{session.rig_markers}: a marker site names a vertex outside the base mesh's "
                           f"{len(points)} vertices")
    regions = None
    if session.rig_regions is not None:
        with np.load(session.rig_regions, allow_pickle=False) as data:
            names, weights = [str(n) for n in data["names"]], data["weights"]
        if weights.shape != (len(points), len(names)):
            raise FaceRigError(f"{session.rig_regions}: weights are {weights.shape}, expected "
                               f"({len(points)}, {len(names)})")
        if np.abs(weights.sum(1) - 1).max() > 1e-3:
            raise FaceRigError(f"{session.rig_regions}: region weights do not sum to one at every vertex")
        regions = dict(zip(names, weights.T))
    with write_layer(actor_dir, "rig", parameters={"mesh": str(session.rig_mesh)}) as stage:
        UsdSkel.Root.Define(stage, "/Actor/Rig")
        mesh = UsdGeom.Mesh.Define(stage, "/Actor/Rig/Head")
        set_mesh(mesh, points, faces, uv, uv_index)
        prim = mesh.GetPrim()
        for name, weight in (regions or {}).items():
            prim.ApplyAPI("FaceRigRegionAPI", name)
            prim.GetAttribute(f"faceRegion:{name}:vertexWeights").Set(Vt.FloatArray.FromNumpy(
                weight.astype(np.float32)))
        locators = stage.DefinePrim("/Actor/Rig/Markers", "FaceRigLocatorSet")
        ids = np.asarray([int(v) for v in markers.values()])
        locators.GetAttribute("names").Set(list(markers))
        locators.GetAttribute("positions").Set(Vt.Vec3fArray.FromNumpy(points[ids].astype(np.float32)))
        locators.GetAttribute("vertexIndices").Set(Vt.IntArray.FromNumpy(ids.astype(np.int32)))
        locators.GetAttribute("source").Set("rig")
        unknown = sorted(set(session.rigid_markers) - set(markers))
        if unknown:
            raise FaceRigError(f"{session.path}: rig.rigid_markers names {unknown}, which are not marker sites")
        locators.GetAttribute("rigidNames").Set(session.rigid_markers)
        if session.rig_joints is not None:
            joints = json.loads(session.rig_joints.read_text())
            if any(not 0 <= int(v) < len(points) for v in joints.values()):
                raise FaceRigError(f"{session.rig_joints}: a joint site names a vertex outside the base mesh")
            extra = stage.DefinePrim("/Actor/Rig/JointSites", "FaceRigLocatorSet")
            ids = np.asarray([int(v) for v in joints.values()], dtype=np.int64).reshape(-1)
            extra.GetAttribute("names").Set(list(joints))
            extra.GetAttribute("positions").Set(Vt.Vec3fArray.FromNumpy(points[ids].astype(np.float32).reshape(-1, 3)))
            extra.GetAttribute("vertexIndices").Set(Vt.IntArray.FromNumpy(ids.astype(np.int32)))
            extra.GetAttribute("source").Set("rig")


def _write_scan(session: Session, scan, actor_dir: Path, scale: float):
    where = f"scan '{scan.name}' ({scan.mesh})"
    if scan.texture is None:
        raise FaceRigError(f"{where}: has no texture")
    points, faces, uv, uv_index = read_mesh(scan.mesh)
    if len(faces) == 0:
        raise FaceRigError(f"{where}: mesh is empty")
    count = len(faces)
    points, faces, keep = weld_and_clean(points * scale, faces)
    removed = count - len(keep)
    uv_index = uv_index[keep] if uv_index is not None else None
    edges = triangle_edges(faces)
    mean_edge = float(np.linalg.norm(points[edges[:, 0]] - points[edges[:, 1]], axis=1).mean())
    with write_asset_layer(actor_dir, f"scans/{scan.name}.usdc", parameters={"mesh": str(scan.mesh)}) as stage:
        mesh = UsdGeom.Mesh.Define(stage, "/Scan")
        stage.SetDefaultPrim(mesh.GetPrim())
        set_mesh(mesh, points, faces, uv, uv_index)
        if scan.markers is not None:
            given = json.loads(scan.markers.read_text())
            locators = stage.DefinePrim("/Scan/Locators", "FaceRigLocatorSet")
            locators.GetAttribute("names").Set(list(given))
            locators.GetAttribute("positions").Set(Vt.Vec3fArray.FromNumpy(
                (np.asarray(list(given.values()), float) * scale).astype(np.float32)))
            locators.GetAttribute("source").Set("manifest")
    return scan, {"triangleCount": len(faces), "vertexCount": len(points), "meanEdgeLength": mean_edge,
                  "removedFaceCount": removed}


def _write_takes(stage, session: Session, scale: float) -> None:
    import ezc3d

    if not session.takes:
        return
    UsdGeom.Scope.Define(stage, "/Actor/Mocap")
    for take in session.takes:
        c3d = ezc3d.c3d(str(take.c3d))
        names = list(c3d["parameters"]["POINT"]["LABELS"]["value"])
        points = np.asarray(c3d["data"]["points"])[:3].transpose(2, 1, 0) * scale   # (frames, markers, 3)
        prim = stage.DefinePrim(f"/Actor/Mocap/{take.name}", "FaceRigLocatorSet")
        prim.GetAttribute("names").Set(names)
        prim.GetAttribute("source").Set("manifest")
        positions, confidence = prim.GetAttribute("positions"), prim.GetAttribute("confidence")
        for frame, frame_points in enumerate(points):
            seen = np.isfinite(frame_points).all(1)
            positions.Set(Vt.Vec3fArray.FromNumpy(np.nan_to_num(frame_points).astype(np.float32)), frame)
            confidence.Set(Vt.FloatArray.FromNumpy(seen.astype(np.float32)), frame)
