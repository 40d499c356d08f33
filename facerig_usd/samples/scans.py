"""Synthetic photogrammetry scans of a :class:`SourceHead` expression, with their ground truth.

A scan gets a topology of its own: points sampled on the deformed rig surface, triangulated in the rig's UV
space (Delaunay), triangles across UV charts and in holes (mouth, nostrils, ears) and below a random neck cut
dropped, its own UV atlas from xatlas on the coarse mesh, then midpoint subdivision to the asked density, noise,
a few degenerate faces as real scans have, and a rigid head pose of its own.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import trimesh
import xatlas
from scipy.spatial import Delaunay

from facerig_usd.samples.heads import SourceHead
from facerig_usd.samples.raster import interpolate, rasterize

__all__ = ["Scan", "skin_albedo", "make_scan", "vertex_strain", "COARSE_FACES"]

COARSE_FACES = 20_000  # xatlas takes ~3 s per 20k faces: atlas this, subdivide the rest


@dataclass
class Scan:
    vertices: np.ndarray      # (N, 3) in the scan's own frame
    faces: np.ndarray         # (F, 3)
    uv: np.ndarray            # (N, 2) the scan's own atlas
    texture: np.ndarray       # (S, S, 3) float in [0, 1], lighting baked in, sRGB-encoded later
    rig_uv_of_texel: np.ndarray  # (S, S, 3): rig (u, v) of each scan texel, third channel 1 where covered
    rig_to_scan: np.ndarray   # (4, 4) column-vector rigid transform, rig space -> scan frame
    degenerate_faces: int


def _smooth_noise(rng: np.random.Generator, size: int, scale: float) -> np.ndarray:
    noise = rng.standard_normal((size, size)).astype(np.float32)
    sigma = max(scale * size, 0.5)
    noise = cv2.GaussianBlur(noise, (0, 0), sigma)
    return noise / (noise.std() + 1e-8)


def vertex_strain(head: SourceHead, offsets: np.ndarray) -> np.ndarray:
    """Per-vertex area ratio - 1 of the expression against the neutral (<0 compressed, >0 stretched)."""
    def areas(points):
        a, b, c = (points[head.triangles[:, k]] for k in range(3))
        return 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    ratio = areas(head.vertices + offsets) / np.maximum(areas(head.vertices), 1e-9)
    acc = np.zeros(len(head.vertices)); cnt = np.zeros(len(head.vertices))
    for k in range(3):
        np.add.at(acc, head.triangles[:, k], ratio)
        np.add.at(cnt, head.triangles[:, k], 1)
    return acc / np.maximum(cnt, 1) - 1.0


def skin_albedo(head: SourceHead, offsets: np.ndarray, size: int, seed: int,
                marker_uv: np.ndarray | None = None, dot_radius_uv: float = 0.004) -> np.ndarray:
    """The expression's diffuse albedo in rig UVs: skin, melanin, pores, wrinkles and blood flow from strain,
    painted marker dots. Lighting-free: this is the truth a perfect projection would recover."""
    rng = np.random.default_rng(seed)  # the skin itself is the same on every scan: seed by actor, not scan
    base = np.array([0.72, 0.52, 0.42], np.float32)
    melanin = 0.06 * _smooth_noise(rng, size, 0.03)
    pores = np.clip(_smooth_noise(rng, size, 0.0007), 1.2, None) - 1.2
    ids, bary = rasterize(head.tri_uv, size)
    strain = vertex_strain(head, offsets)
    strain_tex = interpolate(ids, bary, strain[head.triangles][..., None])[..., 0]
    compress = np.clip(-strain_tex, 0, 0.6)
    stretch = np.clip(strain_tex, 0, 0.6)
    rows = np.arange(size, dtype=np.float32)[:, None] / size
    wrinkle_phase = _smooth_noise(rng, size, 0.02) * 0.6
    wrinkles = compress * 0.5 * (0.5 + 0.5 * np.sin(2 * np.pi * 90 * rows + wrinkle_phase))
    albedo = base[None, None] * (1.0 + melanin[..., None]) - 0.25 * pores[..., None] * base
    albedo += compress[..., None] * np.array([0.10, -0.08, -0.06])          # blood pooled where compressed
    albedo += stretch[..., None] * np.array([0.10, 0.10, 0.10])             # paler where stretched
    albedo -= wrinkles[..., None] * np.array([0.20, 0.20, 0.18])
    if marker_uv is not None:
        dots = np.zeros((size, size), np.float32)
        for u, v in marker_uv:
            cv2.circle(dots, (int(round(u * size * 16)), int(round((1 - v) * size * 16))),
                       max(int(round(dot_radius_uv * size * 16)), 8), 1.0, -1, cv2.LINE_AA, 4)
        albedo = albedo * (1 - dots[..., None]) + dots[..., None] * np.array([0.05, 0.08, 0.05])
    return np.clip(albedo, 0, 1).astype(np.float32)


def _random_rotation(rng: np.random.Generator, degrees: float) -> np.ndarray:
    axis = rng.standard_normal(3); axis /= np.linalg.norm(axis)
    angle = np.radians(rng.uniform(-degrees, degrees))
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k


def make_scan(head: SourceHead, offsets: np.ndarray, albedo: np.ndarray, *, faces: int, texture_size: int,
              rng: np.random.Generator, noise_mm: float = 0.05, pose_mm: float = 4.0, pose_degrees: float = 3.0
              ) -> Scan:
    """One scan of the rig surface ``head.vertices + offsets`` (see the module doc for what makes it a scan)."""
    deformed = head.vertices + offsets
    tri_points = deformed[head.triangles]
    areas = 0.5 * np.linalg.norm(np.cross(tri_points[:, 1] - tri_points[:, 0], tri_points[:, 2] - tri_points[:, 0]),
                                 axis=1)
    hole_tri = np.isin(head.triangles, head.hole_vertices).any(axis=1)
    areas = np.where(hole_tri, 0.0, areas)
    coarse = min(faces, COARSE_FACES)
    counts = rng.multinomial(coarse // 2 + 200, areas / areas.sum())
    tri_index = np.repeat(np.arange(len(counts)), counts)
    r1, r2 = rng.random(len(tri_index)), rng.random(len(tri_index))
    s = np.sqrt(r1)
    bary = np.stack([1 - s, s * (1 - r2), s * r2], axis=1)
    points = (tri_points[tri_index] * bary[..., None]).sum(1)
    rig_uv = (head.tri_uv[tri_index] * bary[..., None]).sum(1)
    tris = Delaunay(rig_uv).simplices
    edge = np.stack([np.linalg.norm(points[tris[:, i]] - points[tris[:, (i + 1) % 3]], axis=1) for i in range(3)], 1)
    keep = edge.max(1) < 4.0 * np.median(edge)
    neck_cut = np.quantile(deformed[:, 1], 0.03) + rng.uniform(0, 25.0)
    keep &= points[tris].mean(1)[:, 1] > neck_cut
    tris = tris[keep]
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
    colour = cv2.remap(albedo, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    texture = np.clip(colour * shading[..., None], 0, 1) * cover[..., None]
    texture = _dilate(texture.astype(np.float32), cover)
    faces_out = atlas_faces.astype(np.int64)
    while len(faces_out) < faces:
        verts, faces_out, attrs = _subdivide(verts, faces_out, attrs)
    # noise along the surface normal, the same for the copies of a vertex on a UV seam
    _, first, inverse = np.unique(np.round(verts, 6), axis=0, return_index=True, return_inverse=True)
    normals = trimesh.Trimesh(verts, faces_out, process=False).vertex_normals
    verts = verts + (rng.normal(0.0, noise_mm, len(first))[inverse.ravel()])[:, None] * normals
    degenerate = max(3, len(faces_out) // 2000)
    pick = rng.integers(0, len(faces_out), degenerate)
    faces_out = np.concatenate([faces_out, faces_out[pick[: degenerate // 2]],
                                faces_out[pick[degenerate // 2:]][:, [0, 0, 1]]])
    rotation = _random_rotation(rng, pose_degrees)
    translation = rng.uniform(-pose_mm, pose_mm, 3)
    rig_to_scan = np.eye(4); rig_to_scan[:3, :3] = rotation; rig_to_scan[:3, 3] = translation
    verts = verts @ rotation.T + translation
    rig_uv_of_texel = np.concatenate([rig_uv_tex, cover[..., None]], axis=-1).astype(np.float32)
    return Scan(verts, faces_out, attrs["uv"], texture, rig_uv_of_texel, rig_to_scan, degenerate)


def _subdivide(verts, faces, attrs):
    new_verts, new_faces, new_attrs = trimesh.remesh.subdivide(verts, faces, vertex_attributes=attrs)
    return new_verts, new_faces, new_attrs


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
