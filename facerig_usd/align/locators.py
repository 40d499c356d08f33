"""Locators without the tedium: painted dots found in a scan's texture, lifted onto its surface, labelled.

The talk placed them by hand (10-15 minutes a scan). Here: dark blobs against the local skin tone in the scan
texture (connected components of about a dot's size where they are in the atlas, :func:`dot_texel_map`), their
centroids lifted to 3D through the scan's UV atlas, duplicates across chart borders merged, each centroid found
again on the surface from the dot's texels in 3D (:func:`centre_on_surface`), then labels from the rig's marker
sites (:func:`label_by_nearest`).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from facerig_usd.geometry.barycentric import uv_barycentrics
from facerig_usd.geometry.images import luminance as rgb_luminance
from facerig_usd.geometry.raster import UVLocator, surface_areas, uv_areas

__all__ = ["DarkTexels", "dark_texels", "detect_dots", "expected_dot_texels", "dot_texel_map", "lift_to_surface",
           "merge_close", "centre_on_surface", "label_by_nearest", "marker_spacing"]


def marker_spacing(sites: np.ndarray) -> float:
    """The typical distance between marker sites: the median distance of a site to its nearest other site."""
    return float(np.median(cKDTree(sites).query(sites, k=2)[0][:, 1]))


def expected_dot_texels(points: np.ndarray, triangles: np.ndarray, corner_uv: np.ndarray, texture_size: int,
                        dot_radius: float) -> float:
    """How many texels a dot of ``dot_radius`` (stage units) covers, on average over the mesh: the whole
    surface's area over the texels its atlas covers (per triangle, :func:`~facerig_usd.geometry.raster.texel_footprint` squared)."""
    return _dot_texels(surface_areas(points[triangles]).sum(), uv_areas(corner_uv).sum(), texture_size, dot_radius)


def _dot_texels(skin_area: float, uv_area: float, texture_size: int, dot_radius: float) -> float:
    texel_area = skin_area / max(uv_area * texture_size ** 2, 1.0)
    return float(np.pi * dot_radius ** 2 / texel_area)


def dot_texel_map(points: np.ndarray, triangles: np.ndarray, corner_uv: np.ndarray, texture_size: int,
                  dot_radius: float, cell: int = 32) -> tuple[float, np.ndarray]:
    """:func:`expected_dot_texels` (the first value, from the same triangle areas) and the same where each part
    of the atlas is: per ``cell`` x ``cell`` block of texels (rows from v = 1 down), the texels a dot covers
    there, from the triangles whose UV centre is in it (the whole atlas's figure in blocks without one). An atlas
    does not give every chart the same texel density, so a dot can cover a tenth or several times the texels
    the atlas's mean says."""
    blocks = -(-texture_size // cell)
    centre = corner_uv.mean(1)
    col = np.clip((centre[:, 0] * texture_size // cell).astype(np.int64), 0, blocks - 1)
    row = np.clip(((1.0 - centre[:, 1]) * texture_size // cell).astype(np.int64), 0, blocks - 1)
    block = row * blocks + col
    triangle_skin, triangle_uv = surface_areas(points[triangles]), uv_areas(corner_uv)
    skin = np.bincount(block, triangle_skin, blocks * blocks)
    texels = np.bincount(block, triangle_uv * texture_size ** 2, blocks * blocks)
    overall = _dot_texels(triangle_skin.sum(), triangle_uv.sum(), texture_size, dot_radius)
    local = np.where(skin > 0, np.pi * dot_radius ** 2 * texels / np.maximum(skin, 1e-30), overall)
    return overall, local.reshape(blocks, blocks)


@dataclass
class DarkTexels:
    """The texels of a texture's painted dots (:func:`dark_texels`), for :func:`detect_dots` and
    :func:`centre_on_surface`."""

    mask: np.ndarray      # (H, W) bool
    weights: np.ndarray   # (H, W) how much darker than the skin around each texel is (0 off the mask)


def detect_dots(dark: DarkTexels, *, dot_texels: float, local_dot_texels: np.ndarray | None = None
                ) -> tuple[np.ndarray, np.ndarray]:
    """Centroids (u, v) of the painted dots (rows from v = 1 down) and their weights (darkness summed over the
    blob's texels: the share of the dot a fragment holds): the connected blobs of ``dark``. ``dot_texels`` is
    the area a whole dot covers in this texture (see :func:`expected_dot_texels`), and ``local_dot_texels``
    the same per block of texels (:func:`dot_texel_map`, looked up at each blob's centroid); blobs much
    smaller than both (pores; the half of a dot cut by a chart border is kept) or larger than both (wrinkles,
    eyebrows) or not round are rejected."""
    import cv2

    weights = dark.weights
    count, labels, stats, _ = cv2.connectedComponentsWithStats(dark.mask.astype(np.uint8), connectivity=8)
    size = dark.mask.shape
    index = labels.ravel()
    total = np.bincount(index, weights.ravel(), count)
    rows, cols = np.indices(size)
    mean_row = np.bincount(index, (weights * rows).ravel(), count) / np.maximum(total, 1e-12)
    mean_col = np.bincount(index, (weights * cols).ravel(), count) / np.maximum(total, 1e-12)
    area = stats[:, cv2.CC_STAT_AREA]
    box = np.maximum(stats[:, cv2.CC_STAT_WIDTH], stats[:, cv2.CC_STAT_HEIGHT]).astype(float)
    fill_ratio = area / np.maximum(box ** 2, 1)         # a disc fills pi/4 of its box; a line much less
    smallest = largest = np.full(count, float(dot_texels))
    if local_dot_texels is not None:
        cell = -(-size[0] // local_dot_texels.shape[0])
        local = local_dot_texels[np.clip(mean_row // cell, 0, local_dot_texels.shape[0] - 1).astype(np.int64),
                                 np.clip(mean_col // cell, 0, local_dot_texels.shape[1] - 1).astype(np.int64)]
        # the atlas's own figure stays allowed: the texture bleeds past the charts, and where a chart is
        # squeezed a dot at its border bleeds into many more texels than it covers
        smallest, largest = np.minimum(local, smallest), np.maximum(local, largest)
    keep = np.flatnonzero((area >= np.maximum(0.25 * smallest, 2)) & (area <= 2.5 * largest + 4) & (fill_ratio > 0.35))
    keep = keep[keep > 0]
    uv = np.stack([(mean_col[keep] + 0.5) / size[1], 1.0 - (mean_row[keep] + 0.5) / size[0]], axis=1)
    return uv, total[keep]


def dark_texels(texture: np.ndarray, *, dot_texels: float, darkness: float = 0.55) -> DarkTexels:
    """The texels of painted dots: luminance below ``darkness`` times the local skin luminance (a median of the
    covered texels over a window a few dots wide, so baked-in lighting gradients do not matter), grown by one
    texel; each weighted by how much darker than that skin it is. ``dot_texels``: as for :func:`detect_dots`."""
    import cv2

    luminance = rgb_luminance(texture)
    covered = luminance > 0.02
    fill = np.where(covered, luminance, np.median(luminance[covered]) if covered.any() else 0.5)
    window = int(max(15, 4 * np.sqrt(dot_texels))) | 1
    background = cv2.medianBlur((np.clip(fill, 0, 1) * 255).astype(np.uint8), min(window, 255)).astype(np.float32)
    background /= 255
    dark = covered & (luminance < darkness * np.maximum(background, 1e-3))
    # the blob keeps a wider margin than its core, so a dot's antialiased rim counts in its centroid
    dark = cv2.dilate(dark.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool) & covered
    return DarkTexels(dark, np.where(dark, np.clip(background - luminance, 0, None), 0).astype(np.float64))


def centre_on_surface(positions: np.ndarray, dark: DarkTexels, points: np.ndarray, triangles: np.ndarray,
                      corner_uv: np.ndarray, dot_radius: float, *, reach: float = 4.0 / 3.0, rounds: int = 2
                      ) -> np.ndarray:
    """Each dot's centre found again in 3D: the texels of ``dark`` (:func:`dark_texels`) lifted onto the scan's
    surface, and each dot at the mean of those within ``reach`` dot radii of it, each weighted by its
    darkness times the skin its texel covers, put back on the surface (onto the plane of the nearest texel's
    triangle); ``rounds`` times, from where the last round put it.

    A centroid taken in the texture is off where the scan's atlas stretches across a dot, and a dot that a
    chart border cuts is merged from fragments weighted by texels, not by skin."""
    mask, weights = dark.mask, dark.weights
    size = mask.shape[0]
    # only the triangles whose texel box holds a dark texel are rasterized (a summed-area table counts them):
    # rasterizing a dense scan's whole atlas costs seconds
    table = np.pad(mask.astype(np.int64).cumsum(0).cumsum(1), ((1, 0), (1, 0)))
    col = corner_uv[..., 0] * size
    row = (1.0 - corner_uv[..., 1]) * size
    low = lambda t: np.clip(np.floor(t.min(1)).astype(int) - 1, 0, size)  # noqa: E731
    high = lambda t: np.clip(np.ceil(t.max(1)).astype(int) + 1, 0, size)  # noqa: E731
    c0, c1, r0, r1 = low(col), high(col), low(row), high(row)
    under = np.flatnonzero(table[r1, c1] - table[r0, c1] - table[r1, c0] + table[r0, c0] > 0)
    rows, cols = np.nonzero(mask)
    uv = np.stack([(cols + 0.5) / size, 1.0 - (rows + 0.5) / size], axis=1)
    # not strict: a triangle smaller than a texel may be under no texel's centre, so the 3 x 3 texels' own
    # triangles can all miss it (on a dense scan, half a dot's texels, which moves its centroid); the
    # nearest of them is taken unless it is half a texel away (a texel of the dilated margin beyond a chart)
    tri, bary = UVLocator(corner_uv, size, under).locate(uv, strict=False)
    inside = (tri >= 0) & (np.linalg.norm((corner_uv[np.maximum(tri, 0)] * bary[..., None]).sum(1) - uv, axis=1)
                           * size < 0.5)
    tri, bary, texel_weight = tri[inside], bary[inside], weights[rows[inside], cols[inside]]
    corners = points[triangles[tri]]
    lifted = (corners * bary[..., None]).sum(1)
    normal = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    skin = np.linalg.norm(normal, axis=1) / 2.0 / np.maximum(uv_areas(corner_uv[tri]) * size * size, 1e-12)
    normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-12)
    texel_weight = texel_weight * skin
    out = np.array(positions, dtype=np.float64, copy=True)
    if not len(lifted):
        return out
    tree = cKDTree(lifted)
    for _ in range(rounds):
        for i, group in enumerate(tree.query_ball_point(out, reach * dot_radius)):
            if not group or texel_weight[group].sum() <= 0:
                continue
            mean = np.average(lifted[group], axis=0, weights=texel_weight[group])
            nearest = group[int(np.argmin(np.linalg.norm(lifted[group] - mean, axis=1)))]
            out[i] = mean - ((mean - lifted[nearest]) @ normal[nearest]) * normal[nearest]
    return out


def lift_to_surface(uv: np.ndarray, points: np.ndarray, triangles: np.ndarray, corner_uv: np.ndarray,
                    k: int = 24, max_gap: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """3D points on the mesh at atlas coordinates ``uv`` (corner_uv: (F, 3, 2)); returns points and a mask of
    the coordinates found. A coordinate outside every triangle but within ``max_gap`` (UV units) of one is
    lifted from that triangle's nearest point: the texture is bled past the charts, so a dot cut by a chart
    border has texels outside it, and its fragment's centroid can fall in the margin, a texel or two out.

    Only the triangles whose UV box, ``max_gap`` wider, holds a coordinate are searched (a dense scan's
    millions of others cannot hold one, and a tree over them all costs a second)."""
    near = _boxes_holding(corner_uv, uv, max_gap)
    if not len(near):
        return np.zeros((len(uv), 3)), np.zeros(len(uv), bool)
    corner_uv, triangles = corner_uv[near], triangles[near]
    centroids = corner_uv.mean(1)
    tree = cKDTree(centroids)
    _, candidates = tree.query(uv, k=min(k, len(centroids)))
    out = np.zeros((len(uv), 3))
    found = np.zeros(len(uv), bool)
    for row, (p, tris) in enumerate(zip(uv, np.atleast_2d(candidates))):
        corners = corner_uv[tris]
        nearest, weights = _closest_in_triangles(p, corners)
        gap = np.linalg.norm(nearest - p, axis=1)
        j = int(np.argmin(gap))
        if gap[j] <= max(max_gap, 1e-12):
            out[row] = weights[j] @ points[triangles[tris[j]]]
            found[row] = True
    return out, found


def _boxes_holding(corner_uv: np.ndarray, uv: np.ndarray, pad: float, cells: int = 1024) -> np.ndarray:
    """The triangles (of (F, 3, 2) ``corner_uv``) whose UV bounding box, ``pad`` wider each way, holds one of
    ``uv``: on a ``cells`` x ``cells`` grid of the unit square, by a summed-area table of the cells that hold
    one (a box is rounded out to whole cells, so a few more come back, never fewer; UVs outside the unit
    square are clamped to its border cells, on both sides)."""
    def cell(t: np.ndarray) -> np.ndarray:
        return np.clip(np.floor(t * cells), 0, cells - 1).astype(np.int64)
    held = np.zeros((cells + 1, cells + 1), np.int64)
    np.add.at(held, (cell(uv[:, 1]) + 1, cell(uv[:, 0]) + 1), 1)
    table = held.cumsum(0).cumsum(1)
    a, b, c = corner_uv[:, 0], corner_uv[:, 1], corner_uv[:, 2]   # not .min(1): a strided reduce is slow
    low, high = np.minimum(np.minimum(a, b), c) - pad, np.maximum(np.maximum(a, b), c) + pad
    u0, u1, v0, v1 = cell(low[:, 0]), cell(high[:, 0]) + 1, cell(low[:, 1]), cell(high[:, 1]) + 1
    return np.flatnonzero(table[v1, u1] - table[v0, u1] - table[v1, u0] + table[v0, u0] > 0)


def _closest_in_triangles(p: np.ndarray, corners: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The nearest point to ``p`` in each 2D triangle of ``corners`` (T, 3, 2), and its barycentrics."""
    weights = uv_barycentrics(p, corners[:, 0], corners[:, 1], corners[:, 2])
    inside = (weights >= -1e-6).all(1)
    best_point = np.where(inside[:, None], p, np.inf)
    best_weights = weights.copy()
    # outside: the nearest point of the nearest edge
    for i, j in ((0, 1), (1, 2), (2, 0)):
        start, edge = corners[:, i], corners[:, j] - corners[:, i]
        t = np.clip(((p - start) * edge).sum(1) / np.maximum((edge * edge).sum(1), 1e-30), 0.0, 1.0)
        on_edge = start + t[:, None] * edge
        better = ~inside & (np.linalg.norm(on_edge - p, axis=1) < np.linalg.norm(best_point - p, axis=1))
        best_point[better] = on_edge[better]
        edge_weights = np.zeros((len(corners), 3))
        edge_weights[:, i], edge_weights[:, j] = 1 - t, t
        best_weights[better] = edge_weights[better]
    return best_point, best_weights


def merge_close(points: np.ndarray, radius: float, weights: np.ndarray | None = None) -> np.ndarray:
    """Average detections closer than ``radius``: a dot split across a UV chart border is found once per
    fragment, and the fragments' centroids weighted by their share of the dot are the dot's centroid."""
    weights = np.ones(len(points)) if weights is None else np.asarray(weights, float)
    tree = cKDTree(points)
    groups = tree.query_ball_point(points, radius)
    seen = np.zeros(len(points), bool)
    merged = []
    for i, group in enumerate(groups):
        if seen[i]:
            continue
        group = [j for j in group if not seen[j]]
        seen[group] = True
        merged.append(np.average(points[group], axis=0, weights=weights[group]))
    return np.asarray(merged).reshape(-1, 3)


def label_by_nearest(detected: np.ndarray, predicted_sites: np.ndarray, max_distance: float
                     ) -> np.ndarray:
    """For every marker site, the index of its detection (-1 for none): mutual nearest neighbours within
    ``max_distance``, so a detection is given to at most one site and a lone outlier to none."""
    if len(detected) == 0:
        return -np.ones(len(predicted_sites), np.int64)
    site_tree, dot_tree = cKDTree(predicted_sites), cKDTree(detected)
    distance, nearest_dot = dot_tree.query(predicted_sites)
    _, nearest_site = site_tree.query(detected)
    labels = np.where((distance < max_distance) & (nearest_site[nearest_dot] == np.arange(len(predicted_sites))),
                      nearest_dot, -1)
    return labels.astype(np.int64)
