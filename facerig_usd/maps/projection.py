"""Scan textures projected into the rig's UV layout through an aligned base mesh (the talk's "project the scan
textures into the rig's UVs").

Every texel of the rig layout is a point of the aligned base mesh; its closest point on the scan has a place in
the scan's own atlas, whose texture colours the texel. :class:`RigTexels` rasterizes the layout once per rig,
:class:`ScanPoints` answers closest-point queries with the scan triangle and its barycentrics.
"""
from __future__ import annotations

import numpy as np
from scipy.ndimage import map_coordinates
from scipy.spatial import cKDTree

from facerig_usd.samples.raster import rasterize

__all__ = ["RigTexels", "ScanPoints", "project_texture", "sample_image", "UVLocator"]


class RigTexels:
    """The texels of a ``size`` x ``size`` rig texture that the layout covers, each with its rig triangle and
    barycentrics at the texel's centre, and the :class:`UVLocator` of that layout. ``triangles``: the rig
    triangles to rasterize (default all), e.g. the face only."""

    def __init__(self, corner_uv: np.ndarray, size: int, triangles: np.ndarray | None = None) -> None:
        self.size = size
        self.locator = UVLocator(corner_uv, size, triangles)
        self.rows, self.cols = np.nonzero(self.locator.ids >= 0)
        centres = np.stack([(self.cols + 0.5) / size, 1.0 - (self.rows + 0.5) / size], axis=1)
        self.triangle, self.bary = self.locator.locate(centres, strict=False)
        self.mask = self.locator.ids >= 0

    def positions(self, points: np.ndarray, triangles: np.ndarray) -> np.ndarray:
        """The 3D point of every covered texel on a mesh with the rig's triangles."""
        return (points[triangles[self.triangle]] * self.bary[..., None]).sum(1)

    def image(self, values: np.ndarray, fill: float = 0.0) -> np.ndarray:
        """Per-texel values (T, ...) as a (size, size, ...) image, ``fill`` elsewhere."""
        out = np.full((self.size, self.size) + values.shape[1:], fill, dtype=values.dtype)
        out[self.rows, self.cols] = values
        return out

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
        a, b, cc = (self.corner_uv[np.maximum(candidates, 0), k] for k in range(3))
        v0, v1, v2 = b - a, cc - a, uv[:, None] - a
        det = v0[..., 0] * v1[..., 1] - v0[..., 1] * v1[..., 0]
        det = np.where(np.abs(det) < 1e-15, 1e-15, det)
        w1 = (v2[..., 0] * v1[..., 1] - v2[..., 1] * v1[..., 0]) / det
        w2 = (v0[..., 0] * v2[..., 1] - v0[..., 1] * v2[..., 0]) / det
        bary = np.stack([1 - w1 - w2, w1, w2], -1)
        return bary, np.where(candidates >= 0, np.clip(-bary, 0, None).sum(-1), np.inf)


FAN_SIZES = np.array([4, 6, 8, 12])  # the fan sizes queries are grouped by (valences over 12 are cut at 12)


class ScanPoints:
    """Closest points on a triangle mesh with the triangle they lie in: the nearest vertex (a KD-tree), then
    the best of the triangles around it. At scan densities the nearest vertex's fan holds the closest point.

    ``tree`` and ``tree_vertices``: a KD-tree over ``points[tree_vertices]`` built already (the alignment's
    :class:`~facerig_usd.align.solve.ScanSurface` has one of the same scan)."""

    def __init__(self, points: np.ndarray, triangles: np.ndarray, tree: cKDTree | None = None,
                 tree_vertices: np.ndarray | None = None) -> None:
        self.points, self.triangles = points, triangles
        if tree is None:
            tree_vertices = np.unique(triangles.ravel())
            tree = cKDTree(points[tree_vertices])
        self.tree, self.tree_vertices = tree, tree_vertices
        corner_vertex = triangles.ravel()
        order = np.argsort(corner_vertex, kind="stable")
        counts = np.bincount(corner_vertex, minlength=len(points))
        self._start = np.concatenate([[0], np.cumsum(counts)])
        self._fan_faces = order // 3
        self._valence = counts
        self._frames: tuple[np.ndarray, ...] | None = None  # per-triangle origin, edges and Gram terms, on first use

    def closest(self, queries: np.ndarray, chunk: int = 32768) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Triangle, barycentrics and distance of the closest point to each query."""
        _, nearest = self.tree.query(queries, k=1, workers=-1)
        vertex = self.tree_vertices[nearest]
        tri = np.empty(len(queries), np.int64)
        bary = np.empty((len(queries), 3))
        distance = np.empty(len(queries))
        if self._frames is None:
            corners = self.points[self.triangles]
            origin, e0, e1 = corners[:, 0], corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]
            d00, d01, d11 = (e0 * e0).sum(-1), (e0 * e1).sum(-1), (e1 * e1).sum(-1)
            det = d00 * d11 - d01 * d01
            det[np.abs(det) < 1e-18] = 1e-18
            self._frames = (origin, e0, e1, d00, d01, d11, det)
        # queries grouped by the size of their vertex's fan (most have six faces, a few up to twelve): a
        # padded fan of the largest size for all would test twice the triangles
        fan_size = FAN_SIZES[np.searchsorted(FAN_SIZES, np.minimum(self._valence[vertex], 12))]
        for fan in np.unique(fan_size):
            group = np.flatnonzero(fan_size == fan)
            for lo in range(0, len(group), chunk):  # in chunks: the (Q, fan, 3) temporaries stay in cache
                ids = group[lo:lo + chunk]
                tri[ids], bary[ids], distance[ids] = self._closest_in_fans(queries[ids], vertex[ids], int(fan))
        return tri, bary, distance

    def _closest_in_fans(self, queries: np.ndarray, vertex: np.ndarray, fan: int):
        slot = np.minimum(np.arange(fan)[None], np.maximum(self._valence[vertex], 1)[:, None] - 1)
        faces = self._fan_faces[self._start[vertex][:, None] + slot]           # (Q, fan)
        origin, e0, e1, d00, d01, d11, det = (term[faces] for term in self._frames)
        p = queries[:, None] - origin
        d20, d21 = np.einsum("qfd,qfd->qf", p, e0), np.einsum("qfd,qfd->qf", p, e1)
        w1 = (d11 * d20 - d01 * d21) / det
        w2 = (d00 * d21 - d01 * d20) / det
        bary = np.stack([1 - w1 - w2, w1, w2], -1)
        outside = np.clip(-bary, 0, None).sum(-1)
        np.clip(bary, 0, None, out=bary)
        bary /= np.maximum(bary.sum(-1, keepdims=True), 1e-12)
        offset = e0 * bary[..., 1:2] + e1 * bary[..., 2:] - p
        distance = np.sqrt(np.einsum("qfd,qfd->qf", offset, offset)) + 1e-6 * outside
        best = np.argmin(distance, axis=1)
        rows = np.arange(len(queries))
        return faces[rows, best], bary[rows, best], distance[rows, best]


def sample_image(image: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear samples of an (H, W, C) image at UVs (v = 0 at the bottom row, texel centres at half texels)."""
    h, w = image.shape[:2]
    coords = np.stack([(1.0 - uv[:, 1]) * h - 0.5, uv[:, 0] * w - 0.5])
    return np.stack([map_coordinates(image[..., c], coords, order=1, mode="nearest")
                     for c in range(image.shape[2])], axis=-1)


def project_texture(texels: RigTexels, aligned: np.ndarray, rig_triangles: np.ndarray, scan: ScanPoints,
                    scan_corner_uv: np.ndarray, texture: np.ndarray, max_distance: float
                    ) -> tuple[np.ndarray, np.ndarray]:
    """The scan texture in the rig's UVs: per covered texel of ``texels``, the colour of the scan where the
    aligned base mesh meets it. Returns the (T, C) colours and the (T,) mask of texels whose closest scan point
    is within ``max_distance`` (elsewhere the scan has a hole)."""
    positions = texels.positions(aligned, rig_triangles)
    tri, bary, distance = scan.closest(positions)
    uv = (scan_corner_uv[tri] * bary[..., None]).sum(1)
    return sample_image(texture, uv), distance < max_distance
