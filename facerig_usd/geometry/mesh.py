"""Triangle meshes on arrays: reading OBJ and PLY, fanning polygons, edges, cleaning, welding seams, normals."""
from __future__ import annotations

from pathlib import Path
from typing import NamedTuple

import numpy as np

from facerig_usd.errors import FaceRigError
from facerig_usd.files import regular_file

__all__ = ["MeshData", "read_mesh", "read_obj", "read_ply", "fan_corners", "triangle_edges", "clean_faces",
           "concatenate_meshes", "merge_seams", "weld_and_clean", "vertex_normals", "edge_graph", "geodesic_distances"]


class MeshData(NamedTuple):
    """A mesh as read from a file: points (N, 3), triangles (T, 3) indexing them, and optional UVs (K, 2)
    with per-corner UV indices (T, 3), so that ``uv[uv_index]`` are the (T, 3, 2) corner UVs."""

    points: np.ndarray
    triangles: np.ndarray
    uv: np.ndarray | None = None
    uv_index: np.ndarray | None = None


def read_mesh(path: Path | str) -> MeshData:
    """An OBJ (:func:`read_obj`) or PLY (:func:`read_ply`) mesh; any fault is a FaceRigError naming the file."""
    path = regular_file(path, "mesh")
    suffix = path.suffix.lower()
    if suffix == ".obj":
        return read_obj(path)
    if suffix == ".ply":
        return read_ply(path)
    raise FaceRigError(f"{path}: meshes must be OBJ or PLY, not '{path.suffix or 'no suffix'}'")


def _resolve(index: int, count: int, path: Path, number: int, what: str) -> int:
    """An OBJ index (1-based, or negative: relative to the last element defined so far) as a 0-based one."""
    if index > 0:
        return index - 1   # may point forward; checked once the whole file is read
    if index < 0 and count + index >= 0:
        return count + index
    if index == 0:
        raise FaceRigError(f"{path}:{number}: {what} index 0 (OBJ indices start at 1)")
    raise FaceRigError(f"{path}:{number}: relative {what} index {index} reaches before the first of the {count} "
                       f"defined so far")


def read_obj(path: Path | str) -> MeshData:
    """Points, triangles and UVs of a Wavefront OBJ (``v``, ``vt``, ``f`` with ``v``, ``v/vt``, ``v//vn`` or
    ``v/vt/vn`` corners; polygons fanned from their first corner; any whitespace between tokens).

    The OBJ's vertex order is kept (marker files index it). trimesh's loader is not used here: it splits
    vertices wherever a vertex has several UVs, which renumbers a rig whose UVs have seams. Refused with the
    line number: a token that is not a number, index 0, an index past the elements defined, a face with fewer
    than three corners, faces with and without UVs in one file, a NaN or infinite coordinate."""
    path = Path(path)
    vertices: list[tuple[float, float, float]] = []
    vertex_lines: list[int] = []
    uvs: list[tuple[float, float]] = []
    faces: list[tuple[int, int, int]] = []
    uv_faces: list[tuple[int, int, int]] = []
    face_lines: list[int] = []
    with_uv = without_uv = 0
    first_without_uv = 0
    try:
        with open(path, encoding="utf-8") as handle:
            for number, line in enumerate(handle, 1):
                tokens = line.split()
                if not tokens:
                    continue
                tag = tokens[0]
                if tag == "v":
                    try:
                        vertices.append((float(tokens[1]), float(tokens[2]), float(tokens[3])))
                    except (ValueError, IndexError):
                        raise FaceRigError(f"{path}:{number}: a vertex needs three numbers, not "
                                           f"'{line.strip()[:60]}'") from None
                    vertex_lines.append(number)
                elif tag == "vt":
                    try:
                        uvs.append((float(tokens[1]), float(tokens[2]) if len(tokens) > 2 else 0.0))
                    except (ValueError, IndexError):
                        raise FaceRigError(f"{path}:{number}: a texture coordinate needs numbers, not "
                                           f"'{line.strip()[:60]}'") from None
                elif tag == "f":
                    if len(tokens) < 4:
                        raise FaceRigError(f"{path}:{number}: a face needs at least three corners, not "
                                           f"'{line.strip()[:60]}'")
                    v, t = [], []
                    for corner in tokens[1:]:
                        parts = corner.split("/")
                        try:
                            v.append(_resolve(int(parts[0]), len(vertices), path, number, "vertex"))
                            t.append(_resolve(int(parts[1]), len(uvs), path, number, "texture coordinate")
                                     if len(parts) > 1 and parts[1] else -1)
                        except ValueError:
                            raise FaceRigError(f"{path}:{number}: face corner '{corner}' is not an index "
                                               "(v, v/vt, v//vn or v/vt/vn)") from None
                    if -1 in t:
                        without_uv += 1
                        first_without_uv = first_without_uv or number
                    else:
                        with_uv += 1
                    for k in range(1, len(v) - 1):
                        faces.append((v[0], v[k], v[k + 1]))
                        uv_faces.append((t[0], t[k], t[k + 1]))
                        face_lines.append(number)
    except UnicodeDecodeError as exc:
        raise FaceRigError(f"{path}: not a text OBJ file (byte {exc.start} is not UTF-8)") from None
    except OSError as exc:
        raise FaceRigError(f"{path}: cannot be read ({exc.strerror})") from None
    points = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    triangles = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    if len(triangles) and triangles.max() >= len(points):
        at = int(np.flatnonzero((triangles >= len(points)).any(1))[0])
        raise FaceRigError(f"{path}:{face_lines[at]}: vertex index {triangles[at].max() + 1} is past the "
                           f"{len(points)} vertices of the file")
    bad = ~np.isfinite(points).all(1)
    if bad.any():
        raise FaceRigError(f"{path}:{vertex_lines[int(np.flatnonzero(bad)[0])]}: vertex coordinate is NaN or "
                           "infinite")
    if with_uv and without_uv:
        raise FaceRigError(f"{path}:{first_without_uv}: {without_uv} faces have no texture coordinates while "
                           f"{with_uv} have them; give every face its UVs or none")
    if not with_uv:
        return MeshData(points, triangles)
    uv = np.asarray(uvs, dtype=np.float64).reshape(-1, 2)
    uv_index = np.asarray(uv_faces, dtype=np.int64).reshape(-1, 3)
    if uv_index.max() >= len(uv):
        at = int(np.flatnonzero((uv_index >= len(uv)).any(1))[0])
        raise FaceRigError(f"{path}:{face_lines[at]}: texture coordinate index {uv_index[at].max() + 1} is past "
                           f"the {len(uv)} of the file")
    if not np.isfinite(uv).all():
        raise FaceRigError(f"{path}: a texture coordinate is NaN or infinite")
    return MeshData(points, triangles, uv, uv_index)


def read_ply(path: Path | str) -> MeshData:
    """Points, triangles and per-vertex UVs (as corner UVs) of a PLY, through trimesh (no merging, no
    reordering); a file trimesh cannot read, or one with NaN coordinates, is refused."""
    import trimesh

    path = Path(path)
    try:
        mesh = trimesh.load(path, file_type="ply", process=False, maintain_order=True, force="mesh")
    except Exception as exc:  # trimesh raises whatever its parsers raise on a bad file
        raise FaceRigError(f"{path}: not a PLY mesh trimesh can read ({type(exc).__name__}: {exc})") from None
    if not isinstance(mesh, trimesh.Trimesh):
        raise FaceRigError(f"{path}: holds no triangle mesh")
    points, triangles = np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int64).reshape(-1, 3)
    if not np.isfinite(points).all():
        raise FaceRigError(f"{path}: vertex {int(np.flatnonzero(~np.isfinite(points).all(1))[0])} is NaN or "
                           "infinite")
    uv = getattr(mesh.visual, "uv", None)
    if uv is None or len(uv) != len(points):
        return MeshData(points, triangles)
    uv = np.asarray(uv, np.float64)
    if not np.isfinite(uv).all():
        raise FaceRigError(f"{path}: a texture coordinate is NaN or infinite")
    return MeshData(points, triangles, uv, triangles.copy())


def fan_corners(counts: np.ndarray) -> np.ndarray:
    """(T, 3) face-vertex positions of the triangles that fan each polygon of ``counts`` corners."""
    counts = np.asarray(counts, dtype=np.int64)
    per_face = np.maximum(counts - 2, 0)
    start = np.repeat(np.cumsum(counts) - counts, per_face)
    k = np.arange(per_face.sum()) - np.repeat(np.cumsum(per_face) - per_face, per_face) + 1
    return np.stack([start, start + k, start + k + 1], axis=1)


def triangle_edges(faces: np.ndarray) -> np.ndarray:
    """(3F, 2) the three edges of every triangle, each once per triangle that has it."""
    return np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])


def clean_faces(points: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Indices of the faces to keep: no repeated vertex, non-zero area, no duplicate of an earlier face."""
    keep = (faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 0] != faces[:, 2])
    a, b, c = points[faces[:, 0]], points[faces[:, 1]], points[faces[:, 2]]
    keep &= np.linalg.norm(np.cross(b - a, c - a), axis=1) > 1e-12
    _, first = np.unique(np.sort(faces, axis=1), axis=0, return_index=True)
    unique = np.zeros(len(faces), bool)
    unique[first] = True
    return np.flatnonzero(keep & unique)


def concatenate_meshes(meshes: list[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
    """Several (points, triangles) as one mesh: the points in order, each mesh's indices shifted past those
    before it."""
    points, triangles, start = [], [], 0
    for p, t in meshes:
        points.append(np.asarray(p))
        triangles.append(np.asarray(t) + start)
        start += len(p)
    return np.concatenate(points), np.concatenate(triangles)


def merge_seams(points: np.ndarray, faces: np.ndarray, tolerance: float = 0.1) -> tuple[np.ndarray, np.ndarray]:
    """Weld the vertices that an exporter split at UV seams, so the mesh is one connected surface: vertices
    closer than ``tolerance`` times the median edge length become one, at their mean. Copies are not always
    bit-identical (each written through a float path of its own), and an exact match leaves a crack along every
    chart seam where the nearest vertex's fan misses the closest point (``bench_projection.py --no-weld``)."""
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


def wound_inward(points: np.ndarray, triangles: np.ndarray) -> bool:
    """Whether the triangles mostly face inward: the volume they enclose, as cones from the points' centroid,
    is negative. For a head scan, closed or cut at the neck and holed, the centroid lies inside and outward
    faces make it positive; OBJ and PLY say nothing of which way a scanner winds its faces."""
    centre = points.mean(0)
    a, b, c = (points[triangles[:, k]] - centre for k in range(3))
    return float(np.einsum("ij,ij->", a, np.cross(b, c))) < 0.0


def vertex_normals(points: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Unit vertex normals (V, 3): the area-weighted sum of the normals of the triangles around each vertex."""
    a, b, c = (points[triangles[:, k]] for k in range(3))
    face = np.cross(b - a, c - a)
    corner_vertex = triangles.T.ravel()  # the order np.add.at over the columns would add in, in half the time
    normals = np.stack([np.bincount(corner_vertex, np.tile(face[:, j], 3), len(points)) for j in range(3)],
                       axis=1).astype(face.dtype, copy=False)
    return normals / np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)


def edge_graph(points: np.ndarray, triangles: np.ndarray):
    """The mesh's edges as a sparse (V, V) graph weighted by their lengths."""
    from scipy.sparse import coo_matrix

    edges = np.unique(np.sort(triangle_edges(triangles), axis=1), axis=0)
    lengths = np.linalg.norm(points[edges[:, 0]] - points[edges[:, 1]], axis=1)
    n = len(points)
    return coo_matrix((lengths, (edges[:, 0], edges[:, 1])), shape=(n, n)).tocsr()


def geodesic_distances(points: np.ndarray, triangles: np.ndarray, sources: np.ndarray) -> np.ndarray:
    """(S, V) shortest distances along the mesh's edges from each source vertex (Dijkstra; an upper bound of the
    geodesic distance, within a few percent of it on a regular mesh); inf where no path leads."""
    from scipy.sparse.csgraph import dijkstra

    return dijkstra(edge_graph(points, triangles), directed=False, indices=np.asarray(sources))
