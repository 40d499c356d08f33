"""Triangles in UV space: a rasterizer (OpenCV fills, numpy barycentrics), the lookup of the triangle under any
UV (:class:`UVLocator`), and triangle areas in space and in UV; and a z-buffer rasterizer of triangles in a
picture (:func:`rasterize_nearest`)."""
from __future__ import annotations

import cv2
import numpy as np

from facerig_usd.geometry.barycentric import DEGENERATE, outside_amount, uv_barycentrics

__all__ = ["rasterize", "rasterize_nearest", "interpolate", "surface_areas", "uv_areas", "texel_footprint", "UVLocator", "udim_tiles",
           "pack_udim"]


def rasterize(tri_uv: np.ndarray, size: int, barycentrics: bool = True) -> tuple[np.ndarray, np.ndarray | None]:
    """Per texel of a ``size`` x ``size`` image: the covering triangle (-1 for none) and its barycentrics
    (None when not asked for).

    UV (0, 0) is the bottom-left corner of the image (row 0 is v = 1), as USD and OpenGL read textures.
    """
    pix = np.empty_like(tri_uv, dtype=np.float64)
    pix[..., 0] = tri_uv[..., 0] * size - 0.5
    pix[..., 1] = (1.0 - tri_uv[..., 1]) * size - 0.5
    ids = np.full((size, size), -1, np.int32)
    shift = 4
    fixed = np.round(pix * (1 << shift)).astype(np.int32)
    for index, corners in enumerate(fixed):
        cv2.fillConvexPoly(ids, corners, int(index), lineType=cv2.LINE_8, shift=shift)
    if not barycentrics:
        return ids, None
    rows, cols = np.nonzero(ids >= 0)
    tri = ids[rows, cols]
    p = np.stack([cols, rows], axis=1).astype(np.float64)
    weights = np.clip(uv_barycentrics(p, pix[tri, 0], pix[tri, 1], pix[tri, 2]), 0, 1)
    bary = np.zeros((size, size, 3))
    bary[rows, cols] = weights / weights.sum(1, keepdims=True)
    return ids, bary


def rasterize_nearest(xy: np.ndarray, depth: np.ndarray, triangles: np.ndarray, shape: tuple[int, int],
                      chunk: int = 1 << 22) -> tuple[np.ndarray, np.ndarray]:
    """Per pixel of a ``shape`` (rows, columns) picture: the nearest triangle whose projection covers the
    pixel's centre (-1 for none) and the centre's barycentrics in it.

    ``xy`` (N, 2) are the vertices' picture coordinates (x along columns, y along rows, pixel (r, c)'s centre at
    (c, r)) and ``depth`` (N,) their nearness (larger wins). A z-buffer over edge functions (Pineda, "A Parallel
    Algorithm for Polygon Rasterization", SIGGRAPH 1988), vectorised: each triangle's candidate pixels are the
    centres in its bounding box, ``chunk`` candidates at a time. Barycentrics are affine in the picture, which
    for an orthographic view are the triangle's own. A centre on a shared edge goes to either triangle;
    degenerate triangles (no area in the picture) cover nothing. Triangles facing away from the viewer that
    lie wholly behind what is drawn in front of them are skipped (their test costs a tenth of drawing them)."""
    rows, cols = shape
    a, b, c = (xy[triangles[:, k]] for k in range(3))
    low = np.minimum(np.minimum(a, b), c)
    high = np.maximum(np.maximum(a, b), c)
    x0, y0 = np.ceil(low[:, 0]).clip(0, cols), np.ceil(low[:, 1]).clip(0, rows)
    width = (np.floor(high[:, 0]).clip(-1, cols - 1) - x0 + 1).clip(0).astype(np.int64)
    height = (np.floor(high[:, 1]).clip(-1, rows - 1) - y0 + 1).clip(0).astype(np.int64)
    ab, ac = b - a, c - a
    det = ab[:, 0] * ac[:, 1] - ab[:, 1] * ac[:, 0]
    count = np.where(np.abs(det) > DEGENERATE, width * height, 0)
    chosen = np.flatnonzero(count)
    a, ab, ac, det = a[chosen], ab[chosen], ac[chosen], det[chosen]
    z = depth[triangles[chosen]]
    x0, y0, width, height = x0[chosen], y0[chosen], width[chosen], height[chosen]
    nearest = np.full(rows * cols, -np.inf)
    ids = np.full(rows * cols, -1, np.int64)
    bary = np.zeros((rows * cols, 2))

    def planes(subset: np.ndarray) -> np.ndarray:
        """Per triangle, its barycentrics w1, w2 and its depth as affine functions of the pixel (x, y)."""
        a_, ab_, ac_, det_, z_ = a[subset], ab[subset], ac[subset], det[subset], z[subset]
        w1x, w1y = ac_[:, 1] / det_, -ac_[:, 0] / det_
        w2x, w2y = -ab_[:, 1] / det_, ab_[:, 0] / det_
        return np.stack([w1x, w1y, -(a_[:, 0] * w1x + a_[:, 1] * w1y), w2x, w2y, -(a_[:, 0] * w2x + a_[:, 1] * w2y),
                         z_[:, 0], z_[:, 1] - z_[:, 0], z_[:, 2] - z_[:, 0], x0[subset], y0[subset]], axis=1)

    # triangles go in groups of one bounding-box size (past 4 pixels, the next power of two), so each group's
    # candidates are a broadcast (triangles, box pixels); a box past the triangle's own holds no centre of it
    def padded(size: np.ndarray) -> np.ndarray:
        return np.where(size <= 4, size, 2 ** np.ceil(np.log2(np.maximum(size, 1))).astype(np.int64))

    def draw(subset: np.ndarray) -> None:
        box_w, box_h = padded(width[subset]), padded(height[subset])
        key = box_w * (2 * max(rows, cols) + 1) + box_h
        order = np.argsort(key, kind="stable")
        plane, triangle = planes(subset[order]), chosen[subset[order]]
        box_w, box_h, key = box_w[order], box_h[order], key[order]
        starts = np.flatnonzero(np.r_[True, key[1:] != key[:-1]])
        for lo, hi in zip(starts, np.r_[starts[1:], len(order)]):
            w, h = int(box_w[lo]), int(box_h[lo])
            per_step = max(1, chunk // (w * h))
            dx, dy = np.meshgrid(np.arange(w), np.arange(h))
            for first in range(lo, hi, per_step):
                f = plane[first:min(hi, first + per_step)]
                px = f[:, 9, None] + dx.ravel()[None]
                py = f[:, 10, None] + dy.ravel()[None]
                w1 = f[:, 0, None] * px + f[:, 1, None] * py + f[:, 2, None]
                w2 = f[:, 3, None] * px + f[:, 4, None] * py + f[:, 5, None]
                inside = (w1 >= -1e-9) & (w2 >= -1e-9) & (w1 + w2 <= 1.0 + 1e-9) & (px < cols) & (py < rows)
                which, _ = np.nonzero(inside)
                w1, w2 = w1[inside], w2[inside]
                pixel = (py[inside] * cols + px[inside]).astype(np.int64)
                near = f[which, 6] + w1 * f[which, 7] + w2 * f[which, 8]
                np.maximum.at(nearest, pixel, near)
                won = near >= nearest[pixel]
                pixel = pixel[won]
                ids[pixel], bary[pixel, 0], bary[pixel, 1] = triangle[first + which[won]], w1[won], w2[won]

    # the triangles that face the viewer first (counter-clockwise with y down); then of those that face away
    # (the far side of a closed surface: half of a whole head) only those not wholly behind the nearest surface
    # drawn over their box, which a 4 x 4 minimum of the depths drawn answers for small boxes (the depth inside a
    # triangle is at most its corners'). The winner of a pixel is the nearest either way.
    facing = det < 0
    draw(np.flatnonzero(facing))
    away = np.flatnonzero(~facing)
    if len(away):
        window = cv2.erode(nearest.reshape(rows, cols), np.ones((4, 4), np.uint8), anchor=(0, 0),
                           borderType=cv2.BORDER_CONSTANT, borderValue=np.inf)
        corners = z[away]
        slack = 1e-6 * (1.0 + np.abs(corners - corners[:, :1]).sum(1))
        hidden = ((width[away] <= 4) & (height[away] <= 4)
                  & (corners.max(1) + slack < window[y0[away].astype(np.int64), x0[away].astype(np.int64)]))
        draw(away[~hidden])
    weights = np.concatenate([1.0 - bary.sum(1, keepdims=True), bary], axis=1)
    weights[ids < 0] = 0.0
    return ids.reshape(rows, cols), weights.reshape(rows, cols, 3)


def interpolate(ids: np.ndarray, bary: np.ndarray, corner_values: np.ndarray) -> np.ndarray:
    """Interpolate per-corner values (T, 3, C) over a rasterization; empty texels are 0."""
    out = np.zeros(ids.shape + corner_values.shape[2:])
    mask = ids >= 0
    values = corner_values[ids[mask]]
    out[mask] = (values * bary[mask][..., None]).sum(1)
    return out


def surface_areas(corners: np.ndarray) -> np.ndarray:
    """Area of each triangle from its (T, 3, 3) corner positions."""
    return 0.5 * np.linalg.norm(np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]), axis=1)


def uv_areas(corner_uv: np.ndarray) -> np.ndarray:
    """Area of each triangle in UV space (the unit square) from its (T, 3, 2) corner UVs."""
    e1, e2 = corner_uv[:, 1] - corner_uv[:, 0], corner_uv[:, 2] - corner_uv[:, 0]
    return 0.5 * np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])


def texel_footprint(corners: np.ndarray, corner_uv: np.ndarray, size: int) -> np.ndarray:
    """Per triangle, the width of skin one texel of a ``size`` x ``size`` texture spans (the square root of the
    surface area over the texture area): (T, 3, 3) corner positions, (T, 3, 2) corner UVs."""
    return np.sqrt(surface_areas(corners) / np.maximum(uv_areas(corner_uv), 1e-15)) / size


class UVLocator:
    """Triangle and barycentrics under any rig UV, from a rasterization of the layout at ``size``.

    A rasterizer gives the texels along an edge to one of the two triangles, so a point near an edge may
    find the other one: the triangles of the 3 x 3 texels around the point are all tried and the one that
    holds it (or misses it least) wins."""

    def __init__(self, corner_uv: np.ndarray, size: int, triangles: np.ndarray | None = None) -> None:
        self.corner_uv = corner_uv
        self.size = size
        chosen = np.arange(len(corner_uv)) if triangles is None else np.asarray(triangles)
        ids, _ = rasterize(corner_uv[chosen], size, barycentrics=False)
        self.ids = np.where(ids >= 0, chosen[np.maximum(ids, 0)], -1)

    def locate(self, uv: np.ndarray, strict: bool = True, chunk: int = 1 << 18) -> tuple[np.ndarray, np.ndarray]:
        """(triangle, barycentrics) of each UV; triangle -1 outside the layout (``strict``) or, when not
        strict, the nearest triangle of the texels around it with clipped barycentrics. In chunks of ``chunk``
        queries: the nine candidates per query would take gigabytes for a 7.5M-triangle scan's points."""
        if len(uv) > chunk:
            parts = [self.locate(uv[lo:lo + chunk], strict, chunk) for lo in range(0, len(uv), chunk)]
            return np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts])
        s = self.size
        col = np.floor(uv[:, 0] * s).astype(int)
        row = np.floor((1.0 - uv[:, 1]) * s).astype(int)
        # most points lie in their own texel's triangle: only the others try the 3 x 3 texels around
        own = self.ids[np.clip(row, 0, s - 1), np.clip(col, 0, s - 1)][:, None]
        bary, miss = self._barycentrics(uv, own)
        tri, bary = own[:, 0].copy(), bary[:, 0]
        elsewhere = np.flatnonzero(miss[:, 0] > 0)
        if len(elsewhere):
            offsets = np.array([(0, 0), (-1, 0), (1, 0), (0, -1), (0, 1), (-1, -1), (-1, 1), (1, -1), (1, 1)])
            r = np.clip(row[elsewhere, None] + offsets[None, :, 0], 0, s - 1)
            c = np.clip(col[elsewhere, None] + offsets[None, :, 1], 0, s - 1)
            candidates = self.ids[r, c]                                        # (Q, 9)
            around, around_miss = self._barycentrics(uv[elsewhere], candidates)
            best = np.argmin(around_miss, axis=1)
            rows = np.arange(len(elsewhere))
            limit = 1e-9 if strict else np.inf
            tri[elsewhere] = np.where(around_miss[rows, best] <= limit, candidates[rows, best], -1)
            bary[elsewhere] = around[rows, best]
        bary = np.clip(bary, 0, 1)
        return tri, bary / np.maximum(bary.sum(1, keepdims=True), 1e-12)

    def _barycentrics(self, uv: np.ndarray, candidates: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Barycentrics (Q, K, 3) of each UV in each of its (Q, K) candidate triangles, and how far outside
        each it is (the sum of the negative barycentrics; inf for no triangle)."""
        a, b, c = (self.corner_uv[np.maximum(candidates, 0), k] for k in range(3))
        bary = uv_barycentrics(uv[:, None], a, b, c)
        return bary, np.where(candidates >= 0, outside_amount(bary), np.inf)


def udim_tiles(corner_uv: np.ndarray) -> np.ndarray:
    """(T,) the UDIM tile number of each triangle (1001 + u tile + 10 x v tile), from its UV centre."""
    centre = np.floor(corner_uv.mean(1)).astype(np.int64)
    return 1001 + centre[:, 0] + 10 * centre[:, 1]


def pack_udim(corner_uv: np.ndarray, what: str = "rig UVs") -> tuple[np.ndarray, list[int]]:
    """Corner UVs (T, 3, 2) laid out in UDIM tiles, packed side by side into the unit square (a grid of
    tiles, each scaled down), so one texture holds every tile; and the tile numbers in the grid's order.
    A layout in tile 1001 alone comes back unchanged. Raises FaceRigError for a triangle that spans two tiles
    or a tile outside UDIM's ten columns."""
    from facerig_usd.errors import FaceRigError

    tiles = udim_tiles(corner_uv)
    names = sorted(set(tiles.tolist()))
    if names == [1001]:
        return corner_uv, names
    tile_origin = np.floor(corner_uv.mean(1))[:, None, :]
    local = corner_uv - tile_origin
    spans = np.flatnonzero(((local < -1e-6) | (local > 1 + 1e-6)).any(axis=(1, 2)))
    if len(spans):
        raise FaceRigError(f"{what}: triangle {spans[0]} spans two UDIM tiles ({len(spans)} triangles do); a "
                           "UDIM layout keeps every triangle within one tile")
    columns = np.floor(corner_uv.mean(1))[:, 0]
    if columns.min() < 0 or columns.max() > 9:
        raise FaceRigError(f"{what}: UVs reach u = {corner_uv[..., 0].min():.3g} to {corner_uv[..., 0].max():.3g}, "
                           "outside UDIM's ten tiles across (0 <= u < 10, v >= 0)")
    grid = int(np.ceil(np.sqrt(len(names))))
    slot = {name: index for index, name in enumerate(names)}
    index = np.array([slot[t] for t in tiles.tolist()])
    offset = np.stack([index % grid, index // grid], axis=1)[:, None, :]
    return (np.clip(local, 0.0, 1.0) + offset) / grid, names
