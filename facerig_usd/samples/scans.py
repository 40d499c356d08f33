"""Synthetic photogrammetry scans of a :class:`SourceHead` expression, with their ground truth.

A scan gets a topology of its own: points on a jittered grid of the rig's (isometrically mapped) UV space,
placed on the deformed rig surface and triangulated by Delaunay, triangles across UV charts, in holes (mouth,
nostrils, ears), below a random neck cut and out of sight of the capture rig's cameras (:func:`seen_by_cameras`)
dropped, its own UV atlas from xatlas on the coarse mesh, then midpoint subdivision to the asked density, noise,
a few degenerate faces as real scans have, and a rigid head pose of its own.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import trimesh
import xatlas
from scipy.spatial import Delaunay, cKDTree

from facerig_usd.samples.heads import SourceHead
from facerig_usd.samples.realism import random_pose
from facerig_usd.geometry.mesh import vertex_normals
from facerig_usd.geometry.projection import sample_image
from facerig_usd.geometry.tangents import bake_tangent_normals, surface_gradient, tangent_frames
from facerig_usd.geometry.raster import UVLocator, interpolate, rasterize, surface_areas, texel_footprint, uv_areas

__all__ = ["Scan", "SurfaceLocator", "SkinTexture", "surface_pores", "dot_outlines", "make_scan", "vertex_strain",
           "true_normal_map",
           "capture_cameras", "seen_by_cameras", "COARSE_FACES"]

COARSE_FACES = 20_000  # xatlas takes ~3 s per 20k faces: atlas about this many, subdivide the rest


@dataclass
class Scan:
    vertices: np.ndarray      # (N, 3) in the scan's own frame
    faces: np.ndarray         # (F, 3)
    uv: np.ndarray            # (N, 2) the scan's own atlas
    texture: np.ndarray       # (S, S, 3) float in [0, 1], lighting baked in, sRGB-encoded later
    rig_uv_of_texel: np.ndarray  # (S, S, 3): rig (u, v) of each scan texel, third channel 1 where covered
    rig_to_scan: np.ndarray   # (4, 4) column-vector rigid transform, rig space -> scan frame
    degenerate_faces: int
    vertex_rig_uv: np.ndarray  # (N, 2) rig UV of each scan vertex: the true scan-to-rig correspondence


def _smooth_noise(rng: np.random.Generator, size: int, scale: float) -> np.ndarray:
    noise = rng.standard_normal((size, size)).astype(np.float32)
    sigma = max(scale * size, 0.5)
    noise = cv2.GaussianBlur(noise, (0, 0), sigma)
    return noise / (noise.std() + 1e-8)


def vertex_strain(head: SourceHead, offsets: np.ndarray) -> np.ndarray:
    """Per-vertex area ratio - 1 of the expression against the neutral (<0 compressed, >0 stretched)."""
    ratio = (surface_areas((head.vertices + offsets)[head.triangles])
             / np.maximum(surface_areas(head.vertices[head.triangles]), 1e-9))
    acc = np.zeros(len(head.vertices)); cnt = np.zeros(len(head.vertices))
    for k in range(3):
        np.add.at(acc, head.triangles[:, k], ratio)
        np.add.at(cnt, head.triangles[:, k], 1)
    return acc / np.maximum(cnt, 1) - 1.0


def _uv_jacobian(points: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """2x2 map from the triangle's tangent plane (mm, first edge as x) to UV."""
    e1 = (points[1] - points[0]) / np.linalg.norm(points[1] - points[0])
    normal = np.cross(points[1] - points[0], points[2] - points[0])
    normal /= np.linalg.norm(normal)
    e2 = np.cross(normal, e1)
    edges = points[1:] - points[0]
    local = np.array([edges @ e1, edges @ e2])
    return np.stack([uv[1] - uv[0], uv[2] - uv[0]], axis=1) @ np.linalg.inv(local)


def dot_outlines(head: SourceHead, radius_mm: float = 1.5, sides: int = 24) -> list[np.ndarray]:
    """Each marker dot's outline in rig UVs (in marker order): a circle of ``radius_mm`` on the skin, mapped through the UV
    Jacobian at the marker site (an ellipse where the UVs stretch). Of the triangles around the site, the one
    with the median stretch is used, and a site stretched beyond three times the typical one gets a round dot,
    so a sliver or a UV seam cannot smear a dot across the map."""
    outlines = []
    angles = np.linspace(0, 2 * np.pi, sides, endpoint=False)
    circle = radius_mm * np.stack([np.cos(angles), np.sin(angles)])
    for vertex in head.marker_vertices:
        candidates = []
        for tri in np.flatnonzero((head.triangles == vertex).any(axis=1)):
            corner = list(head.triangles[tri]).index(vertex)
            order = [corner, (corner + 1) % 3, (corner + 2) % 3]
            jacobian = _uv_jacobian(head.vertices[head.triangles[tri][order]], head.tri_uv[tri][order])
            candidates.append((np.linalg.norm(jacobian), head.tri_uv[tri][order][0], jacobian))
        candidates.sort(key=lambda c: c[0])
        norm, centre, jacobian = candidates[len(candidates) // 2]
        outlines.append((centre, norm, jacobian))
    # where every triangle at a site is stretched (inner lip corners), paint a round dot of typical size
    typical = float(np.median([norm for _, norm, _ in outlines]))
    result = []
    for centre, norm, jacobian in outlines:
        if norm > 3.0 * typical:
            jacobian = np.eye(2) * typical / np.sqrt(2.0)
        result.append(centre + (jacobian @ circle).T)  # the tangent frame's rotation does not matter to a circle
    return result


def surface_pores(head: SourceHead, ids: np.ndarray, bary: np.ndarray, rng: np.random.Generator, *,
                  per_mm2: float = 1.0, radius_mm: float = 0.2) -> np.ndarray:
    """Pore darkness (0 to about 1) per texel of a rasterization of the head's UVs: round pores of
    ``radius_mm`` (Gaussian sigma) scattered uniformly over the neutral surface, ``per_mm2`` of them, each
    summed where it lies on the skin. Made on the surface, not in the UVs, so a pore is the same size and
    round wherever the UV layout stretches or squashes the skin (ICT's lips: squashed across, and a UV-space
    noise there became streaks no flow could follow). Each texel sees the pores blurred by its own footprint,
    which keeps them from aliasing on small textures."""
    points, triangles = head.vertices, head.triangles
    corners = points[triangles]
    areas = surface_areas(corners)
    count = int(rng.poisson(per_mm2 * areas.sum()))
    chosen = rng.choice(len(triangles), count, p=areas / areas.sum())
    r1, r2 = np.sqrt(rng.random(count)), rng.random(count)
    weights = np.stack([1 - r1, r1 * (1 - r2), r1 * r2], axis=1)
    centres = (corners[chosen] * weights[..., None]).sum(1)
    strength = rng.uniform(0.4, 1.0, count)
    inside = ids >= 0
    tri = ids[inside]
    texel_points = (corners[tri] * bary[inside][..., None]).sum(1)
    texel_mm = texel_footprint(corners, head.tri_uv, ids.shape[0])
    sigma2 = radius_mm ** 2 + (0.5 * np.minimum(texel_mm[tri], 10 * radius_mm)) ** 2
    distance, index = cKDTree(centres).query(texel_points, k=4, distance_upper_bound=4 * radius_mm + 1.0,
                                             workers=-1)
    found = np.isfinite(distance)
    index = np.where(found, index, 0)
    darkness = (np.where(found, strength[index] * np.exp(-distance ** 2 / (2 * sigma2[:, None])), 0).sum(1)
                * radius_mm ** 2 / sigma2)
    out = np.zeros(ids.shape, np.float32)
    out[inside] = np.clip(darkness, 0, 1)
    return out


class SkinTexture:
    """The actor's diffuse albedo in rig UVs, per expression: skin tone, melanin, pores, painted marker dots
    (outlines from :func:`dot_outlines`), and from each expression's strain against the neutral, wrinkles and
    blood flow (redder where compressed, paler where stretched). Lighting-free: the truth a perfect projection
    would recover. What does not depend on the expression is made once per actor."""

    def __init__(self, head: SourceHead, size: int, seed: int, dots: list[np.ndarray] | None = None,
                 dot_radius_mm: float = 1.5, *, centres: np.ndarray | None = None, radii: np.ndarray | None = None,
                 outline_radius_mm: float | None = None, movable: np.ndarray | None = None) -> None:
        """``dots``: outlines bounding each dot (:func:`dot_outlines`, of ``outline_radius_mm``, default
        ``dot_radius_mm``); ``centres`` (M, 3) where each dot is painted on the neutral (default its marker
        vertex) and ``radii`` (M,) its radius (default ``dot_radius_mm``); ``movable`` (M,) the dots that
        :meth:`albedo` may be given other centres for (the skull's, which slide)."""
        rng = np.random.default_rng(seed)  # the skin is the actor's: seeded by the session, not by the scan
        self.head, self.size = head, size
        base = np.array([0.72, 0.52, 0.42], np.float32)
        melanin = 0.06 * _smooth_noise(rng, size, 0.03)
        self.ids, self.bary = rasterize(head.tri_uv, size)
        self.pores = surface_pores(head, self.ids, self.bary, rng)
        self.skin = base[None, None] * (1.0 + melanin[..., None]) - 0.5 * self.pores[..., None] * base
        rows = np.arange(size, dtype=np.float32)[:, None] / size
        self.wrinkle_pattern = 0.5 + 0.5 * np.sin(2 * np.pi * 90 * rows + _smooth_noise(rng, size, 0.02) * 0.6)
        count = len(head.marker_vertices)
        self.outlines = dots or []
        self.outline_radius = outline_radius_mm or dot_radius_mm
        self.centres = head.vertices[head.marker_vertices] if centres is None else np.asarray(centres, float)
        self.radii = np.full(count, dot_radius_mm) if radii is None else np.asarray(radii, float)
        self.movable = np.zeros(count, bool) if movable is None else np.asarray(movable, bool)
        self.paint = np.zeros((size, size), np.float32)
        self.paint_fixed = self.paint
        if dots:
            self.paint_fixed = self._paint_dots(np.zeros((size, size), np.float32), np.flatnonzero(~self.movable),
                                                self.centres)
            self.paint = self._paint_dots(self.paint_fixed.copy(), np.flatnonzero(self.movable), self.centres)

    def _paint_dots(self, paint: np.ndarray, which: np.ndarray, centres: np.ndarray) -> np.ndarray:
        """Paint the dots ``which`` where the skin is within their radius of their centre, measured on the
        neutral surface, so dots are round on the skin whatever the UVs do; the outlines only bound the texels
        to look at."""
        size, head = self.size, self.head
        for i in which:
            outline = self.outlines[i]
            lo = np.floor(np.stack([outline[:, 0].min(), 1 - outline[:, 1].max()]) * size).astype(int) - 3
            hi = np.ceil(np.stack([outline[:, 0].max(), 1 - outline[:, 1].min()]) * size).astype(int) + 3
            (c0, r0), (c1, r1) = np.clip(lo, 0, size - 1), np.clip(hi, 0, size - 1)
            ids = self.ids[r0:r1 + 1, c0:c1 + 1]
            bary = self.bary[r0:r1 + 1, c0:c1 + 1]
            inside = ids >= 0
            corners = head.vertices[head.triangles[ids[inside]]]
            points = (corners * bary[inside][..., None]).sum(1)
            distance = np.linalg.norm(points - centres[i], axis=1)
            texel = np.sqrt(max(np.ptp(outline[:, 0]) * np.ptp(outline[:, 1]), 1e-12)) * size / (
                2 * self.outline_radius)
            coverage = np.zeros(ids.shape, np.float32)
            coverage[inside] = np.clip((self.radii[i] - distance) * texel + 0.5, 0, 1)  # antialiased edge
            window = paint[r0:r1 + 1, c0:c1 + 1]
            np.maximum(window, coverage, out=window)
        return paint

    def _strain(self, offsets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        strain = vertex_strain(self.head, offsets)
        strain_tex = interpolate(self.ids, self.bary, strain[self.head.triangles][..., None])[..., 0]
        return np.clip(-strain_tex, 0, 0.6)[..., None], np.clip(strain_tex, 0, 0.6)[..., None]

    def albedo(self, offsets: np.ndarray, centres: np.ndarray | None = None) -> np.ndarray:
        """The albedo of the expression ``offsets``; ``centres`` (M, 3) on the neutral moves the movable dots."""
        compress, stretch = self._strain(offsets)
        albedo = self.skin + compress * np.array([0.10, -0.08, -0.06]) + stretch * np.array([0.10, 0.10, 0.10])
        albedo -= (compress[..., 0] * 0.5 * self.wrinkle_pattern)[..., None] * np.array([0.20, 0.20, 0.18])
        paint = self.paint if centres is None else self._paint_dots(
            self.paint_fixed.copy(), np.flatnonzero(self.movable), centres)
        paint = paint[..., None]
        albedo = albedo * (1 - paint) + paint * np.array([0.05, 0.08, 0.05])
        return np.clip(albedo, 0, 1).astype(np.float32)

    def height(self, offsets: np.ndarray, depth_mm: float) -> np.ndarray:
        """(H, W) skin detail in rig UVs, mm along the normal (negative: into the skin): the pores, and the
        wrinkles where the expression compresses the skin, ``depth_mm`` deep."""
        compress, _ = self._strain(offsets)
        return (-depth_mm * (self.pores + 2.0 * compress[..., 0] * self.wrinkle_pattern)).astype(np.float32)


def _fill_outside(values: np.ndarray, inside: np.ndarray, rounds: int = 4) -> np.ndarray:
    """``values`` with the texels outside the layout given their inside neighbours' mean, a texel a round, so
    differences across a chart's border see the chart's own values, not zeros."""
    out, known = np.where(inside, values, 0).astype(np.float32), inside.astype(np.float32)
    kernel = np.ones((3, 3), np.float32)
    for _ in range(rounds):
        total = cv2.filter2D(out * known, -1, kernel, borderType=cv2.BORDER_REPLICATE)
        count = cv2.filter2D(known, -1, kernel, borderType=cv2.BORDER_REPLICATE)
        grow = (known == 0) & (count > 0)
        out[grow] = total[grow] / count[grow]
        known[grow] = 1.0
    return out


def true_normal_map(head: SourceHead, offsets: np.ndarray, height: np.ndarray | None, ids: np.ndarray,
                    bary: np.ndarray) -> np.ndarray:
    """(S, S, 3) the tangent-space normal map (MikkTSpace frames of the expression's base surface, unit
    vectors in [-1, 1]; (0, 0, 1) off the layout) of the skin the scan displaces by ``height`` (mm along the
    normal, in rig UVs at the rasterization ``ids``/``bary``): the base normal tilted by the height's surface
    gradient, ``normalize(N - grad h)``. None: the flat map."""
    size = ids.shape[0]
    out = np.zeros((size, size, 3), np.float32)
    out[..., 2] = 1.0
    if height is None:
        return out
    inside = ids >= 0
    points = head.vertices + offsets
    h = _fill_outside(height, inside)
    # d/du along columns, d/dv up the rows (v = 0 is the bottom row)
    h_u = (np.roll(h, -1, 1) - np.roll(h, 1, 1)) * (size / 2.0)
    h_v = -(np.roll(h, -1, 0) - np.roll(h, 1, 0)) * (size / 2.0)
    tri, b = ids[inside], bary[inside]
    gradient = surface_gradient(points, head.triangles, head.tri_uv, tri, np.stack([h_u[inside], h_v[inside]], 1))
    normals = vertex_normals(points, head.triangles)
    base = (normals[head.triangles[tri]] * b[..., None]).sum(1)
    base /= np.linalg.norm(base, axis=1, keepdims=True)
    detail = base - gradient
    detail /= np.linalg.norm(detail, axis=1, keepdims=True)
    frames = tangent_frames(points, head.triangles, head.tri_uv)
    out[inside] = bake_tangent_normals(frames, tri, b, detail).astype(np.float32)
    return out


def uv_charts(head: SourceHead) -> np.ndarray:
    """Chart id of every rig triangle: triangles sharing an edge with the same UVs on both sides share a chart."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    tris, uv = head.triangles, np.round(head.tri_uv * 1e6).astype(np.int64)
    rows = []
    for k in range(3):
        a, b = tris[:, k], tris[:, (k + 1) % 3]
        ua, ub = uv[:, k], uv[:, (k + 1) % 3]
        swap = a > b
        lo_v, hi_v = np.where(swap, b, a), np.where(swap, a, b)
        lo_uv, hi_uv = np.where(swap[:, None], ub, ua), np.where(swap[:, None], ua, ub)
        rows.append(np.column_stack([lo_v, hi_v, lo_uv, hi_uv]))
    keys = np.concatenate(rows)
    tri_of_edge = np.tile(np.arange(len(tris)), 3)
    _, inverse = np.unique(keys, axis=0, return_inverse=True)
    inverse = inverse.ravel()
    order = np.argsort(inverse, kind="stable")
    same = inverse[order][1:] == inverse[order][:-1]
    a, b = tri_of_edge[order][:-1][same], tri_of_edge[order][1:][same]
    graph = coo_matrix((np.ones(len(a)), (a, b)), shape=(len(tris), len(tris)))
    return connected_components(graph, directed=False)[1]


def isometric_uv_transform(head: SourceHead) -> np.ndarray:
    """The 2x2 linear map that makes rig UV lengths proportional to surface lengths on average.

    Fits the metric G (du^T G du = edge length^2) over every rig edge by least squares and returns G^(1/2),
    so that a Delaunay triangulation in the mapped UVs has triangles that are not stretched on the surface.
    """
    du = np.concatenate([head.tri_uv[:, (k + 1) % 3] - head.tri_uv[:, k] for k in range(3)])
    dp = np.concatenate([head.vertices[head.triangles[:, (k + 1) % 3]] - head.vertices[head.triangles[:, k]]
                         for k in range(3)])
    design = np.column_stack([du[:, 0] ** 2, 2 * du[:, 0] * du[:, 1], du[:, 1] ** 2])
    g11, g12, g22 = np.linalg.lstsq(design, (dp ** 2).sum(1), rcond=None)[0]
    values, vectors = np.linalg.eigh(np.array([[g11, g12], [g12, g22]]))
    return vectors @ np.diag(np.sqrt(np.clip(values, 1e-12, None))) @ vectors.T


def make_scan(head: SourceHead, offsets: np.ndarray, albedo: np.ndarray, *, faces: int, texture_size: int,
              rng: np.random.Generator, noise_mm: float = 0.05, locator: SurfaceLocator | None = None,
              any_pose: bool = False, height: np.ndarray | None = None, colour: np.ndarray | None = None) -> Scan:
    """One scan of the rig surface ``head.vertices + offsets`` (see the module doc for what makes it a scan).
    ``any_pose``: any orientation and up to 100 mm away (:func:`~facerig_usd.samples.realism.random_pose`);
    ``height``: (H, W) skin detail in rig UVs, mm along the normal, displaced into the geometry; ``colour``:
    (3,) the scan's exposure and white balance, applied to its texture."""
    locator = locator or SurfaceLocator(head)
    deformed = head.vertices + offsets
    levels = max(0, int(round(np.log(max(faces, 1) / COARSE_FACES) / np.log(4.0))))
    coarse = int(np.ceil(faces / 4 ** levels))
    points, rig_uv, tris = _sample_surface(locator, deformed, coarse // 2 + 100, rng)
    neck_cut = np.quantile(deformed[:, 1], 0.03) + rng.uniform(0, 25.0)
    tris = tris[points[tris].mean(1)[:, 1] > neck_cut]
    tris = tris[seen_by_cameras(points, tris, capture_cameras(deformed))]
    used = np.unique(tris)
    remap = -np.ones(len(points), np.int64); remap[used] = np.arange(len(used))
    points, rig_uv, tris = points[used], rig_uv[used], remap[tris]

    vmapping, atlas_faces, atlas_uv = xatlas.parametrize(points.astype(np.float32), tris.astype(np.uint32))
    verts = points[vmapping]
    attrs = {"uv": atlas_uv.astype(np.float64), "rig_uv": rig_uv[vmapping]}
    ids, bary_tex = rasterize(atlas_uv[atlas_faces].astype(np.float64), texture_size)
    cover = ids >= 0
    rig_uv_tex = interpolate(ids, bary_tex, attrs["rig_uv"][atlas_faces])
    normals = trimesh.Trimesh(verts, atlas_faces, process=False).vertex_normals
    normal_tex = interpolate(ids, bary_tex, normals[atlas_faces])
    light = np.array([0.35, 0.45, 0.82]) + rng.uniform(-0.15, 0.15, 3)
    light /= np.linalg.norm(light)
    shading = 0.72 + 0.38 * np.clip((normal_tex * light).sum(-1), 0, 1)
    map_x = (rig_uv_tex[..., 0] * albedo.shape[1] - 0.5).astype(np.float32)
    map_y = ((1 - rig_uv_tex[..., 1]) * albedo.shape[0] - 0.5).astype(np.float32)
    colour_tex = cv2.remap(albedo, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    lit = colour_tex * shading[..., None] * (1.0 if colour is None else np.asarray(colour, np.float32))
    texture = np.clip(lit, 0, 1) * cover[..., None]
    texture = _dilate(texture.astype(np.float32), cover)
    faces_out = atlas_faces.astype(np.int64)
    for _ in range(levels):
        verts, faces_out, attrs = trimesh.remesh.subdivide(verts, faces_out, vertex_attributes=attrs)
    if levels:
        # midpoints back onto the true surface, so the scan's chords do not cut the rig's creases
        tri, bary = locator.locate_q(locator.to_q(attrs["rig_uv"]), strict=False)
        found = tri >= 0
        verts[found], attrs["rig_uv"][found] = locator.evaluate(deformed, tri[found], bary[found])
    # noise along the surface normal, the same for the copies of a vertex on a UV seam: the same offset along
    # the same normal (each copy's own normal sees only its side of the seam, and would split them)
    _, first, inverse = np.unique(np.round(verts, 6), axis=0, return_index=True, return_inverse=True)
    inverse = inverse.ravel()
    normals = np.zeros((len(first), 3))
    np.add.at(normals, inverse, trimesh.Trimesh(verts, faces_out, process=False).vertex_normals)
    normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
    along = rng.normal(0.0, noise_mm, len(first))
    if height is not None:   # the skin's detail, sampled at each vertex's rig UV
        along = along + sample_image(height[..., None], attrs["rig_uv"][first])[:, 0]
    verts = verts + (along[:, None] * normals)[inverse]
    degenerate = max(3, len(faces_out) // 2000)
    pick = rng.integers(0, len(faces_out), degenerate)
    faces_out = np.concatenate([faces_out, faces_out[pick[: degenerate // 2]],
                                faces_out[pick[degenerate // 2:]][:, [0, 0, 1]]])
    rig_to_scan = random_pose(rng, any_pose)
    verts = verts @ rig_to_scan[:3, :3].T + rig_to_scan[:3, 3]
    rig_uv_of_texel = np.concatenate([rig_uv_tex, cover[..., None]], axis=-1).astype(np.float32)
    return Scan(verts, faces_out, attrs["uv"], texture, rig_uv_of_texel, rig_to_scan, degenerate, attrs["rig_uv"])


def capture_cameras(points: np.ndarray, rings: tuple[float, ...] = (-45.0, -15.0, 15.0, 45.0), per_ring: int = 12,
                    distance: float = 3.0) -> np.ndarray:
    """Camera positions of a capture rig around a head (``points``): ``per_ring`` cameras on each ring, at the
    ``rings``' elevations in degrees, ``distance`` head sizes from the centre of its bounding box (48 cameras,
    as the session manifests say)."""
    low, high = points.min(0), points.max(0)
    centre, radius = 0.5 * (low + high), distance * float((high - low).max())
    azimuth = np.radians(np.arange(per_ring) * 360.0 / per_ring)
    out = [centre + radius * np.stack([np.sin(azimuth) * np.cos(e), np.full(per_ring, np.sin(e)),
                                       np.cos(azimuth) * np.cos(e)], 1) for e in np.radians(rings)]
    return np.concatenate(out)


def seen_by_cameras(points: np.ndarray, triangles: np.ndarray, cameras: np.ndarray, *, min_views: int = 2,
                    min_cosine: float = 0.2) -> np.ndarray:
    """Triangles whose centre at least ``min_views`` cameras see (photogrammetry needs two views): facing the
    camera at under arccos(``min_cosine``), the first thing on the ray from the camera (trimesh's ray queries,
    embree where installed). The inside of the lips, the nostrils and the deep folds are not, and a real scan
    has no surface there. With embree (embreex, x86-64 only) a 200k scan's 12k coarse triangles take 0.1 s;
    trimesh's own rays are about 90x slower (1.8 s against 0.02 for 7k rays of one camera)."""
    mesh = trimesh.Trimesh(points, triangles, process=False)
    centres, normals = mesh.triangles_center, mesh.face_normals
    views = np.zeros(len(triangles), np.int64)
    for camera in cameras:
        rays = centres - camera
        rays /= np.linalg.norm(rays, axis=1, keepdims=True)
        facing = np.flatnonzero(-(rays * normals).sum(1) > min_cosine)
        first = mesh.ray.intersects_first(np.broadcast_to(camera, (len(facing), 3)), rays[facing])
        views[facing[first == facing]] += 1
    return views >= min_views


class SurfaceLocator:
    """Finds the rig triangle and barycentrics under any rig UV, through a rasterization of the rig's UV layout
    mapped isometrically (:func:`isometric_uv_transform`); built once per head, shared by its scans."""

    def __init__(self, head: SourceHead, resolution: int = 4096) -> None:
        self.head = head
        transform = isometric_uv_transform(head)
        q_corner = head.tri_uv @ transform.T
        lo = q_corner.reshape(-1, 2).min(0)
        extent = (q_corner.reshape(-1, 2).max(0) - lo).max()
        self.to_q = lambda uv: ((uv @ transform.T) - lo) / extent
        self.q_corner = (q_corner - lo) / extent
        self.uv_locator = UVLocator(self.q_corner, resolution)
        self.q_area = uv_areas(self.q_corner)
        self.charts = uv_charts(head)

    def locate_q(self, q: np.ndarray, strict: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """Triangle and barycentrics of points in isometric UV space (:meth:`UVLocator.locate`): -1 outside
        the layout when ``strict``, else the nearest triangle around the point."""
        return self.uv_locator.locate(q, strict)

    def evaluate(self, deformed: np.ndarray, tri: np.ndarray, bary: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Surface points and rig UVs at (triangle, barycentrics)."""
        return ((deformed[self.head.triangles[tri]] * bary[..., None]).sum(1),
                (self.head.tri_uv[tri] * bary[..., None]).sum(1))


def _sample_surface(locator: SurfaceLocator, deformed: np.ndarray, count: int, rng: np.random.Generator
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """About ``count`` points on the deformed rig surface and a triangulation of them that shares nothing with
    the rig's: a jittered grid in isometric rig UV space, located in the rig triangles, triangulated by
    Delaunay; triangles across UV charts, across gaps of the UV layout, or touching a hole (mouth, nostrils,
    ears) are dropped."""
    head = locator.head
    spacing = np.sqrt(locator.q_area.sum() / count)
    axis = np.arange(0.0, 1.0, spacing)
    grid = np.stack(np.meshgrid(axis, axis), -1).reshape(-1, 2)
    grid += rng.uniform(-0.3, 0.3, grid.shape) * spacing
    tri, bary = locator.locate_q(grid)
    hole_tri = np.isin(head.triangles, head.hole_vertices).any(axis=1)
    inside = tri >= 0
    inside[inside] &= ~hole_tri[tri[inside]]
    tri, bary = tri[inside], bary[inside]
    q = (locator.q_corner[tri] * bary[..., None]).sum(1)
    points, rig_uv = locator.evaluate(deformed, tri, bary)
    tris = Delaunay(q).simplices
    chart = locator.charts[tri]
    keep = (chart[tris[:, 0]] == chart[tris[:, 1]]) & (chart[tris[:, 1]] == chart[tris[:, 2]])
    q_edge = np.stack([np.linalg.norm(q[tris[:, i]] - q[tris[:, (i + 1) % 3]], axis=1) for i in range(3)], 1)
    keep &= q_edge.max(1) < 2.5 * spacing
    return points, rig_uv, tris[keep]


def _dilate(texture: np.ndarray, cover: np.ndarray, texels: int = 4) -> np.ndarray:
    """Bleed colour a few texels past the charts, so that filtering at chart borders does not fetch black."""
    weight = cover.astype(np.float32)
    out = texture.copy()
    for _ in range(texels):
        blurred = cv2.blur(out * weight[..., None], (3, 3))
        w = cv2.blur(weight, (3, 3))
        grow = (weight == 0) & (w > 0)
        out[grow] = blurred[grow] / w[grow][:, None]
        weight = np.where(grow, 1.0, weight)
    return out
