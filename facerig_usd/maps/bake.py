"""One scan's map set in the rig's UV layout, on numpy arrays: the talk's "project the textures as a starting
point" through the final aligned mesh, de-lit, its holes filled from the neutral; tangent-space normals of the
scan's detail against the aligned base mesh, with the detail finer than the scan's edges from the diffuse
(:mod:`facerig_usd.maps.detail`); ambient occlusion and mean curvature on the scan surface; and the
aligned shape's per-vertex SH ambient occlusion.

Every texel of the layout is a point of the aligned base mesh; its closest point on the scan (within
``max_distance``) has the scan's colour, normal, curvature and occlusion there. Nothing here touches USD:
:mod:`facerig_usd.maps.stage_tool` reads the actor and writes the maps.
"""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass, field

import warnings
from concurrent.futures import ThreadPoolExecutor

import cv2
import numpy as np

from facerig_usd.geometry.closest import ScanPoints
from facerig_usd.geometry.mesh import vertex_normals
from facerig_usd.geometry.projection import RigTexels, sample_image
from facerig_usd.geometry.raster import texel_footprint
from facerig_usd.geometry.curvature import mean_curvature
from facerig_usd.maps.delight import delight, fit_irradiance, match_exposure
from facerig_usd.geometry.tangents import bake_tangent_normals, tangent_frames, tangent_slopes
from facerig_usd.maps.detail import (blend_slopes, diffuse_detail_height, fit_detail_gain, height_slopes,
                                     log_luminance, ring_difference)
from facerig_usd.maps.normals import smooth_normal_map
from facerig_usd.maps.occlusion import Occluder, ambient_occlusion, sh_occlusion

__all__ = ["MapSettings", "TileMaps", "ScanSurfaceMaps", "decode_texture", "bake_tile", "shape_sh_occlusion",
           "crop_window"]


@dataclass(frozen=True)
class MapSettings:
    """Parameters of the maps stage; lengths in stage units (the defaults are for mm)."""

    size: int = 2048
    """Texels a side of each map (the talk processes at 2k)."""
    crop_size: int = 1024
    """Texels a side of the maps cut from the face's centre (the talk's "1k maps from center")."""
    max_distance: float = 2.0
    """A texel whose closest scan point is farther has no scan there (filled from the neutral)."""
    delight: bool = True
    """Divide out the capture's lighting, fitted as order-2 SH of the scan's normals."""
    normal_smoothing: float | None = None
    """Sigma in texels (at ``size``) of the normal map's noise reduction (0: none). None: the scan's median edge
    length, in the layout's median texel footprint. The scan samples its surface once an edge, so a normal
    that turns faster is its noise and aliased detail; a Gaussian of one sample spacing keeps 0.7% of the
    sampling's Nyquist frequency (half a spacing keeps 29%)."""
    diffuse_detail: bool = True
    """Add the detail finer than the scan's edges from the diffuse, by a gain fitted on the scan itself
    (:mod:`facerig_usd.maps.detail`; the talk's "extract your normals from the diffuse")."""
    detail_clip: float = 4.0
    """Texels whose diffuse departs from the skin's by more than this many MADs (dots, moles, hair) give no
    detail and no fit."""
    ao_size: int = 512
    """Texels a side AO is cast at, then upsampled to ``size`` (AO is smooth; rays are the cost)."""
    ao_rays: int = 64
    ao_distance: float = 50.0
    """Occluders farther than this along a ray do not occlude."""
    shao_rays: int = 128

    def as_dict(self) -> dict:
        return asdict(self)


@dataclass
class TileMaps:
    """The maps of one UDIM tile, ``size`` x ``size``; ``layout``: the texels the rig's UVs cover;
    ``coverage``: those the scan was seen at (the rest filled from the neutral)."""

    tile: int
    diffuse: np.ndarray          # (S, S, 3) linear, de-lit
    normal: np.ndarray           # (S, S, 3) tangent space, unit, [-1, 1]
    ao: np.ndarray               # (S, S)
    curvature: np.ndarray        # (S, S) 1/stage unit
    coverage: np.ndarray         # (S, S) bool
    layout: np.ndarray           # (S, S) bool
    stats: dict = field(default_factory=dict)


def decode_texture(texture: np.ndarray, encoding: str) -> np.ndarray:
    """A scan texture as linear values: ``srgb`` decoded with colour-science's sRGB inverse transfer function
    (IEC 61966-2-1), ``linear`` (float EXR) as it is. The sRGB decode goes through a table of 65536 entries made
    by colour-science where the values are 8- or 16-bit codes (multiples of 1/65535: exact), a tenth of the time
    of decoding 12 million texels one by one."""
    if encoding == "linear":
        return np.asarray(texture, np.float32)
    with warnings.catch_warnings():   # colour-science warns on import that matplotlib (its plots) is missing
        warnings.simplefilter("ignore")
        import colour
    texture = np.clip(texture, 0.0, 1.0)
    codes = texture * 65535.0
    sample = codes.reshape(-1)[:: max(1, codes.size // 4096)]
    if np.abs(sample - np.rint(sample)).max() > 0.05:   # not 8- or 16-bit values: decode each one
        return np.asarray(colour.cctf_decoding(texture, function="sRGB"), np.float32)
    table = np.asarray(colour.cctf_decoding(np.linspace(0.0, 1.0, 65536), function="sRGB"), np.float32)
    return table[np.rint(codes).astype(np.int32)]


class ScanSurfaceMaps:
    """A scan in rig space with what the maps sample on it: closest points, smooth vertex normals, mean
    curvature, and rays for occlusion (built once per scan, shared by its tiles)."""

    def __init__(self, points: np.ndarray, triangles: np.ndarray, corner_uv: np.ndarray | None,
                 texture_linear: np.ndarray | None) -> None:
        self.points, self.triangles = points, triangles
        self.corner_uv, self.texture = corner_uv, texture_linear
        self.closest = ScanPoints(points, triangles)
        self.normals = vertex_normals(points, triangles)
        self.curvature = mean_curvature(points, triangles)
        self.occluder = Occluder(points, triangles)
        self.points32, self.normals32 = points.astype(np.float32), self.normals.astype(np.float32)
        self.curvature32 = self.curvature.astype(np.float32)[:, None]
        edges = points[triangles[:, [1, 2, 0]]] - points[triangles]
        self.edge_length = float(np.median(np.linalg.norm(edges, axis=-1)))

    def sample(self, queries: np.ndarray, max_distance: float) -> dict[str, np.ndarray]:
        tri, bary, distance = self.closest.closest(queries)
        corners = self.triangles[tri]
        bary32 = bary.astype(np.float32)

        def blend(values: np.ndarray) -> np.ndarray:
            return np.einsum("qk,qkc->qc", bary32, values[corners])
        normal = blend(self.normals32)
        normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-12)
        out = {"hit": distance < max_distance, "point": blend(self.points32), "normal": normal,
               "curvature": blend(self.curvature32)[:, 0], "distance": distance}
        if self.texture is not None and self.corner_uv is not None:
            out["colour"] = sample_image(self.texture, np.einsum("qk,qkc->qc", bary, self.corner_uv[tri]))
        return out


def crop_window(site_uv: np.ndarray, size: int, crop_size: int) -> tuple[int, int]:
    """(column, row) of the top-left texel of the ``crop_size`` window centred on the marker sites' UVs
    (``site_uv`` in the tile's unit square; the tile's centre without any), kept inside the map."""
    centre = site_uv.mean(0) if len(site_uv) else np.array([0.5, 0.5])
    column = int(round(centre[0] * size - crop_size / 2))
    row = int(round((1.0 - centre[1]) * size - crop_size / 2))
    return (int(np.clip(column, 0, size - crop_size)), int(np.clip(row, 0, size - crop_size)))


def _upsample(values: np.ndarray, mask: np.ndarray, size: int, fill: float) -> np.ndarray:
    """A masked map resized to ``size`` (normalised by the mask's own resize, so borders keep their values)."""
    m = mask.astype(np.float32)
    resized = cv2.resize(np.where(mask, values, 0).astype(np.float32), (size, size), interpolation=cv2.INTER_LINEAR)
    weight = cv2.resize(m, (size, size), interpolation=cv2.INTER_LINEAR)
    return np.where(weight > 1e-3, resized / np.maximum(weight, 1e-3), fill).astype(np.float32)


def bake_tile(tile: int, corner_uv: np.ndarray, tile_triangles: np.ndarray, aligned: np.ndarray,
              rig_triangles: np.ndarray, scan: ScanSurfaceMaps, settings: MapSettings, *,
              reference: TileMaps | None = None, say: Callable[[str], None] | None = None,
              layouts: dict | None = None) -> TileMaps:
    """The maps of one tile: ``corner_uv`` (T, 3, 2) every rig triangle's UVs, moved so that ``tile`` is the
    unit square, ``tile_triangles`` the rig triangles in it, ``aligned`` the aligned base mesh (rig space, like ``scan``).
    ``reference``: the neutral's maps of this tile, whose exposure this scan's diffuse is matched to and which
    fill what the scan does not see (None for the neutral itself)."""
    say = say or (lambda what: None)
    size = settings.size
    layouts = {} if layouts is None else layouts

    def rasterized(texel_count: int) -> RigTexels:
        key = (tile, texel_count)
        if key not in layouts:
            layouts[key] = RigTexels(corner_uv, texel_count, tile_triangles)
        return layouts[key]
    texels = rasterized(size)
    small = rasterized(settings.ao_size)
    layout = texels.mask
    # the rays release the GIL: AO is cast on a second core while this one projects and bakes the normals
    pool = ThreadPoolExecutor(1)
    ao_job = pool.submit(_ambient_occlusion, small, aligned, rig_triangles, scan, settings)
    pool.shutdown(wait=False)
    say("project")
    positions = texels.positions(aligned, rig_triangles)
    hit_data = scan.sample(positions, settings.max_distance)
    hit = hit_data["hit"]
    stats: dict = {"coverage": float(hit.mean()) if len(hit) else 0.0}

    # diffuse: linear, de-lit on the texels the scan sees, matched to the neutral, filled from it
    diffuse = np.zeros((size, size, 3), np.float32)
    if "colour" in hit_data:
        colours = hit_data["colour"].astype(np.float64)
        if settings.delight and hit.sum() > 100:
            say("de-light")
            coefficients = fit_irradiance(colours[hit], hit_data["normal"][hit])
            colours = delight(colours, hit_data["normal"], coefficients)
            stats["irradianceSH"] = coefficients.T.round(6).tolist()
        if reference is not None:
            seen = hit & reference.coverage[texels.rows, texels.cols]
            colours, gains = match_exposure(colours, reference.diffuse[texels.rows, texels.cols], seen)
            stats["exposureGains"] = [round(float(g), 6) for g in gains]
        diffuse[texels.rows, texels.cols] = colours.astype(np.float32)
    coverage = texels.image(hit, False)

    say("normals")
    frames = tangent_frames(aligned, rig_triangles, corner_uv)
    tangent = bake_tangent_normals(frames, texels.triangle, texels.bary, hit_data["normal"])
    normal = np.zeros((size, size, 3), np.float32)
    normal[..., 2] = 1.0
    normal[texels.rows, texels.cols] = tangent.astype(np.float32)
    footprint = float(np.median(texel_footprint(aligned[rig_triangles[tile_triangles]],
                                                corner_uv[tile_triangles], size)))
    scan_scale = scan.edge_length / max(footprint, 1e-9)     # one scan edge, in texels
    sigma = scan_scale if settings.normal_smoothing is None else settings.normal_smoothing
    stats["normalSmoothingTexels"] = round(float(sigma), 3)
    normal = smooth_normal_map(normal, coverage, sigma)
    if settings.diffuse_detail and "colour" in hit_data:
        say("detail from the diffuse")
        _add_diffuse_detail(normal, diffuse, coverage & layout, texels, corner_uv, tile_triangles, aligned,
                            rig_triangles, scan, settings, scan_scale, stats)

    curvature = texels.image(hit_data["curvature"].astype(np.float32) * hit)

    say("ambient occlusion")
    ao = ao_job.result()

    if reference is not None:   # what this scan does not see, the neutral's maps hold
        missing = layout & ~coverage
        diffuse[missing] = reference.diffuse[missing]
        normal[missing] = reference.normal[missing]
        curvature[missing] = reference.curvature[missing]
        ao[missing] = reference.ao[missing]
    ao[~layout] = 1.0
    return TileMaps(tile, diffuse, normal, ao, curvature, coverage, layout, stats)


def _add_diffuse_detail(normal: np.ndarray, diffuse: np.ndarray, mask: np.ndarray, texels: RigTexels,
                        corner_uv: np.ndarray, tile_triangles: np.ndarray, aligned: np.ndarray,
                        rig_triangles: np.ndarray, scan: ScanSurfaceMaps, settings: MapSettings, sigma: float,
                        stats: dict) -> None:
    """The detail above ``sigma`` texels (one scan edge) from the diffuse, added into ``normal`` in place:
    the gain fitted at the scan's vertices that land in this tile (their height over the aligned mesh against
    the diffuse's log luminance there), then partial-derivative blending (:mod:`facerig_usd.maps.detail`)."""
    log_lum, defined = log_luminance(diffuse, mask)
    tile_mesh = rig_triangles[tile_triangles]
    tri, bary, distance = ScanPoints(aligned, tile_mesh).closest(scan.points)
    base_normals = vertex_normals(aligned, rig_triangles)
    foot = np.einsum("nk,nkc->nc", bary, aligned[tile_mesh[tri]])
    towards = np.einsum("nk,nkc->nc", bary, base_normals[tile_mesh[tri]])
    towards /= np.maximum(np.linalg.norm(towards, axis=1, keepdims=True), 1e-12)
    height = np.einsum("nc,nc->n", scan.points - foot, towards)
    uv = np.einsum("nk,nkc->nc", bary, corner_uv[tile_triangles][tri])
    inside = (uv >= 0).all(1) & (uv <= 1).all(1) & (distance < settings.max_distance)
    lum_at = sample_image(log_lum[..., None], uv)[:, 0]
    inside &= sample_image(defined[..., None].astype(np.float32), uv)[:, 0] > 0.999
    rings = ring_difference(scan.triangles, len(scan.points),
                            np.column_stack([height, lum_at, (~inside).astype(np.float64)]))
    ring_inside = inside & (rings[:, 2] == 0)          # the vertex and its whole one-ring inside
    gain = fit_detail_gain(rings[:, 0], rings[:, 1], ring_inside, clip=settings.detail_clip)
    stats.update(gain.as_stats())
    if not gain.used:
        return
    detail = diffuse_detail_height(log_lum, defined, sigma, gain.gain, settings.detail_clip)
    at = defined[texels.rows, texels.cols]
    rows, cols, triangle = texels.rows[at], texels.cols[at], texels.triangle[at]
    jacobian = tangent_slopes(aligned, rig_triangles, corner_uv)[triangle]
    slopes = height_slopes(detail, defined, jacobian, rows, cols)
    normal[rows, cols] = blend_slopes(normal[rows, cols].astype(np.float64), slopes).astype(np.float32)


def _ambient_occlusion(small: RigTexels, aligned: np.ndarray, rig_triangles: np.ndarray, scan: ScanSurfaceMaps,
                       settings: MapSettings) -> np.ndarray:
    """The AO map at ``settings.size``: cast at the texels of ``small`` (``settings.ao_size``) on the scan
    surface, upsampled (1 where the scan is not seen)."""
    data = scan.sample(small.positions(aligned, rig_triangles), settings.max_distance)
    seen = data["hit"]
    values = np.ones(len(seen))
    if seen.any():
        values[seen] = ambient_occlusion(scan.occluder, data["point"][seen], data["normal"][seen],
                                         rays=settings.ao_rays, max_distance=settings.ao_distance)
    return _upsample(small.image(values.astype(np.float32), 1.0), small.image(seen, False), settings.size, 1.0)


def shape_sh_occlusion(points: np.ndarray, triangles: np.ndarray, settings: MapSettings) -> np.ndarray:
    """(V, 9) SH visibility per vertex of an aligned shape, against the shape itself."""
    return sh_occlusion(Occluder(points, triangles), points, vertex_normals(points, triangles),
                        rays=settings.shao_rays, max_distance=settings.ao_distance).astype(np.float32)
