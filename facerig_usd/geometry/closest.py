"""Closest points on a triangle mesh, with the triangle each lies in and its barycentrics."""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from facerig_usd.geometry.barycentric import barycentrics_from_gram, gram_terms, outside_amount
from facerig_usd.geometry.threads import pool, threads

__all__ = ["ScanPoints", "FAN_SIZES", "boundary_edges", "shown_by_surface"]

FAN_SIZES = np.array([4, 6, 8, 12])  # the fan sizes queries are grouped by (valences over 12 are cut at 12)


class ScanPoints:
    """Closest points on a triangle mesh with the triangle they lie in: the nearest vertex (a KD-tree), then
    the best of the triangles around it. At scan densities the nearest vertex's fan holds the closest point.

    ``tree`` and ``tree_vertices``: a KD-tree over ``points[tree_vertices]`` built already (the alignment's
    :class:`~facerig_usd.align.deform.ScanSurface` has one of the same scan)."""

    def __init__(self, points: np.ndarray, triangles: np.ndarray, tree: cKDTree | None = None,
                 tree_vertices: np.ndarray | None = None) -> None:
        self.points, self.triangles = points, triangles
        if tree is None:
            tree_vertices = np.unique(triangles.ravel())
            tree = cKDTree(points[tree_vertices], balanced_tree=False)   # half the build, queries as fast
        self.tree, self.tree_vertices = tree, tree_vertices
        corner_vertex = triangles.ravel()
        order = np.argsort(corner_vertex, kind="stable")
        counts = np.bincount(corner_vertex, minlength=len(points))
        self._start = np.concatenate([[0], np.cumsum(counts)])
        self._fan_faces = order // 3
        self._valence = counts
        self._frames: tuple[np.ndarray, ...] | None = None  # per-triangle origin, edges and Gram terms, on first use

    def closest(self, queries: np.ndarray, chunk: int = 16384) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Triangle, barycentrics and distance of the closest point to each query."""
        _, nearest = self.tree.query(queries, k=1, workers=threads())
        vertex = self.tree_vertices[nearest]
        tri = np.empty(len(queries), np.int64)
        bary = np.empty((len(queries), 3))
        distance = np.empty(len(queries))
        if self._frames is None:
            self._frames = gram_terms(self.points[self.triangles])
        # queries grouped by the size of their vertex's fan (most have six faces, a few up to twelve): a
        # padded fan of the largest size for all would test twice the triangles
        fan_size = FAN_SIZES[np.searchsorted(FAN_SIZES, np.minimum(self._valence[vertex], 12))]
        jobs = []
        for fan in np.unique(fan_size):
            group = np.flatnonzero(fan_size == fan)
            # in chunks: the (Q, fan, 3) temporaries stay in cache, and the chunks run side by side (they
            # write disjoint rows: the answer does not depend on how many threads there are)
            jobs += [(group[lo:lo + chunk], int(fan)) for lo in range(0, len(group), chunk)]

        def run(job: tuple[np.ndarray, int]) -> None:
            ids, fan = job
            tri[ids], bary[ids], distance[ids] = self._closest_in_fans(queries[ids], vertex[ids], fan)

        if len(jobs) > 1:
            list(pool().map(run, jobs))
        elif jobs:
            run(jobs[0])
        return tri, bary, distance

    def _closest_in_fans(self, queries: np.ndarray, vertex: np.ndarray, fan: int):
        slot = np.minimum(np.arange(fan)[None], np.maximum(self._valence[vertex], 1)[:, None] - 1)
        faces = self._fan_faces[self._start[vertex][:, None] + slot]           # (Q, fan)
        origin, e0, e1, d00, d01, d11, det = (term[faces] for term in self._frames)
        p = queries[:, None] - origin
        bary = barycentrics_from_gram(p, e0, e1, d00, d01, d11, det)
        outside = outside_amount(bary)
        np.clip(bary, 0, None, out=bary)
        bary /= np.maximum(bary.sum(-1, keepdims=True), 1e-12)
        offset = e0 * bary[..., 1:2] + e1 * bary[..., 2:] - p
        distance = np.sqrt(np.einsum("qfd,qfd->qf", offset, offset)) + 1e-6 * outside
        best = np.argmin(distance, axis=1)
        rows = np.arange(len(queries))
        return faces[rows, best], bary[rows, best], distance[rows, best]


def boundary_edges(triangles: np.ndarray) -> set[tuple[int, int]]:
    """The edges (sorted vertex pairs) that only one triangle has: the mesh's border and its holes' rims."""
    edges = np.sort(np.concatenate([triangles[:, [0, 1]], triangles[:, [1, 2]], triangles[:, [2, 0]]]), axis=1)
    unique, counts = np.unique(edges, axis=0, return_counts=True)
    return {(int(a), int(b)) for a, b in unique[counts == 1]}


def shown_by_surface(queries: np.ndarray, surface: ScanPoints, max_distance: float, margin: float = 0.0,
                     border: set[tuple[int, int]] | None = None, tolerance: float = 1e-6) -> np.ndarray:
    """(Q,) whether each query point has the surface under it: its closest point within ``max_distance``, inside
    the surface (not on its border; ``border``: :func:`boundary_edges`, found when not given) and at least
    ``margin`` from the border's vertices. Skin past a scan's border has its closest point on the border itself,
    and skin an alignment dragged onto the border lies right at it: the scan does not show either."""
    border = boundary_edges(surface.triangles) if border is None else border
    queries = np.asarray(queries, np.float64)
    tri, bary, distance = surface.closest(queries)
    shown = distance < max_distance
    corners = surface.triangles[tri]
    for k in range(3):          # on the edge opposite corner k when its barycentric coordinate is 0
        on_edge = bary[:, k] < tolerance
        a, b = corners[:, (k + 1) % 3], corners[:, (k + 2) % 3]
        for i in np.flatnonzero(on_edge & shown):
            if (min(a[i], b[i]), max(a[i], b[i])) in border:
                shown[i] = False
    if margin > 0 and border and shown.any():
        rim = np.unique(np.asarray(list(border)).ravel())
        on_surface = (bary[:, :, None] * surface.points[corners]).sum(1)
        near = cKDTree(surface.points[rim]).query(on_surface[shown], distance_upper_bound=margin)[0] < margin
        shown[np.flatnonzero(shown)[near]] = False
    return shown
