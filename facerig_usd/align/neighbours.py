"""The talk's swim fix as it describes it ("Optical Flow: on more trick"), on numpy arrays: every aligned
expression is flowed to its 5 nearest scans by curvature and to the neutral, and the per-vertex median of those
six corrections moves it, for three rounds, first on curvature and then on the high-pass diffuse; the flow is
ignored around the eyes, the mouth and the back of the head; the corrected meshes are what the maps stage
projects through.

Why six and a median: "In theory, all scans should converge to neutral. In reality, not all will converge.
Will at least converge to 'close' scans"; and "Median will ignore it if it does not solve well". Flowing to
the neutral alone (:func:`facerig_usd.align.texture.refine_with_texture`) is the other choice, and the default
until this one measures better (``benchmarks/bench_maps.py``).
"""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np
from scipy.spatial import cKDTree

from facerig_usd.align.deform import EyeContact, RigSolver, ScanSurface, lock_to_scan
from facerig_usd.align.locators import marker_spacing
from facerig_usd.align.texture import TextureLayout, project_features
from facerig_usd.geometry.curvature import mean_curvature
from facerig_usd.geometry.flow import dense_flow, flow_targets
from facerig_usd.geometry.images import masked_blur
from facerig_usd.geometry.mesh import triangle_edges, vertex_normals

__all__ = ["NeighbourScan", "curvature_features", "nearest_by_curvature", "near_openings", "neighbour_flow"]


@dataclass
class NeighbourScan:
    """One aligned scan for the neighbour flow: its mesh (rig space), its scan surface (rig space), the scan's
    corner UVs and texture, and the scan's mean curvature per vertex (computed once)."""

    points: np.ndarray
    surface: ScanSurface
    corner_uv: np.ndarray
    texture: np.ndarray
    curvature: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.curvature is None:
            self.curvature = mean_curvature(self.surface.points, self.surface.triangles)


def curvature_features(layout: TextureLayout, scan: NeighbourScan, max_distance: float, sigma: float = 1.5
                       ) -> tuple[np.ndarray, np.ndarray]:
    """The scan's mean curvature in the rig's UVs through its mesh, with image-space noise reduction (a masked
    Gaussian of ``sigma`` texels: "also apply some image-based noise reduction"), as 8 bits around 128 scaled
    by its robust spread; and its mask."""
    texels = layout.texels
    tri, bary, distance = scan.surface.exact().closest(texels.positions(scan.points, layout.triangles))
    values = (scan.curvature[scan.surface.triangles[tri]] * bary).sum(1)
    valid = texels.image(distance < max_distance, False)
    image = texels.image(values.astype(np.float32))
    m = valid.astype(np.float32)
    blurred = masked_blur(image, m, sigma)
    spread = 1.4826 * np.median(np.abs(blurred[valid] - np.median(blurred[valid]))) + 1e-9 if valid.any() else 1.0
    return np.clip(128.0 + 30.0 * blurred / spread * m, 0, 255).astype(np.uint8), valid


def nearest_by_curvature(features: dict[str, tuple[np.ndarray, np.ndarray]], count: int = 5,
                         exclude: tuple[str, ...] = ()) -> dict[str, list[str]]:
    """Each scan's ``count`` nearest others by the mean absolute difference of their curvature images where
    both have surface (``exclude``: never chosen, e.g. the neutral, which is always flowed to)."""
    names = list(features)
    out = {}
    for name in names:
        image, valid = features[name]
        scores = []
        for other in names:
            if other == name or other in exclude:
                continue
            other_image, other_valid = features[other]
            both = valid & other_valid
            if both.sum() < 100:
                continue
            scores.append((float(np.abs(image[both].astype(np.float32) - other_image[both]).mean()), other))
        out[name] = [other for _, other in sorted(scores)[:count]]
    return out


def near_openings(points: np.ndarray, triangles: np.ndarray, radius: float) -> np.ndarray:
    """(V,) vertices within ``radius`` of the rig mesh's openings (eyes, mouth): its border loops but the
    longest (the neck's or the scalp's cut)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    edges = np.sort(triangle_edges(triangles), axis=1)
    unique, counts = np.unique(edges, axis=0, return_counts=True)
    border = unique[counts == 1]
    if not len(border):
        return np.zeros(len(points), bool)
    n = len(points)
    _, loop = connected_components(coo_matrix((np.ones(len(border)), (border[:, 0], border[:, 1])), shape=(n, n)),
                                   directed=False)
    length = np.linalg.norm(points[border[:, 0]] - points[border[:, 1]], axis=1)
    per_loop = np.bincount(loop[border[:, 0]], weights=length, minlength=loop.max() + 1)
    openings = border[loop[border[:, 0]] != np.argmax(per_loop)].ravel()
    if not len(openings):
        return np.zeros(len(points), bool)
    return cKDTree(points[np.unique(openings)]).query(points)[0] < radius


def _median_targets(solver: RigSolver, layout: TextureLayout, moving: np.ndarray, moving_valid: np.ndarray,
                    references: list[tuple[np.ndarray, np.ndarray]], points: np.ndarray, min_votes: int,
                    min_consistent: float) -> tuple[np.ndarray, np.ndarray, list[int]]:
    """Per vertex, the component-wise median of where the flows from each reference put it (vertices with at
    least ``min_votes`` valid flows; the others keep their place), and the references left out: those whose
    flow came back consistent on under ``min_consistent`` of the texels both have (it did not converge)."""
    erode = np.ones((5, 5), np.uint8)
    estimates = np.full((len(references), len(points), 3), np.nan)
    left_out = []
    for k, (reference, reference_valid) in enumerate(references):
        flow, consistent = dense_flow(reference, moving)
        both = moving_valid & reference_valid
        if not both.any() or (consistent & both).sum() < min_consistent * both.sum():
            left_out.append(k)
            continue
        usable = cv2.erode((consistent & both).astype(np.uint8), erode).astype(bool)
        targets, ok = flow_targets(flow, usable, layout.vertex_uv, layout.texels.locator, points, solver.triangles)
        estimates[k, ok] = targets[ok]
    votes = np.isfinite(estimates[..., 0]).sum(0)
    chosen = votes >= min_votes
    median = np.where(chosen[:, None], np.nanmedian(np.where(chosen[None, :, None], estimates, 0.0), axis=0), points)
    return median, chosen, left_out


def neighbour_flow(solver: RigSolver, layout: TextureLayout, scans: dict[str, NeighbourScan], neutral: str,
                   refine: list[str], *, sites: dict[str, tuple[np.ndarray, np.ndarray]], rounds: int = 3,
                   neighbours: int = 5, weight: float = 3.0, max_distance: float = 1.0,
                   features_in_order: tuple[str, ...] = ("curvature", "diffuse"), min_consistent: float = 0.3,
                   on_round: Callable[[int], None] | None = None, eye_contact: EyeContact | None = None
                   ) -> tuple[dict[str, np.ndarray], dict[str, set[str]]]:
    """The refined meshes of the scans named in ``refine`` (the others, and the neutral, are references only).
    ``sites``: per scan, its labelled site vertices and where the locators put them (kept as constraints: a
    locator is a locator). Each round computes every scan's curvature and high-pass diffuse through the meshes
    as they stand, then moves each scan in ``refine`` by the median correction, first from curvature, then from
    the diffuse, deformed smoothly (the bi-Laplacian of :class:`RigSolver`, weighted by
    :meth:`TextureLayout.flow_trust`) and locked back onto its scan. ``features_in_order``: the talk's
    curvature then high-pass diffuse, or either alone. Also returns, per refined scan, the scans whose flow to
    it did not converge (consistent on under ``min_consistent`` of the texels) and the median left out.
    ``eye_contact``: the skin that slides on the eyeballs, put back on them after each lock."""
    spacing = marker_spacing(solver.neutral[next(iter(sites.values()))[0]]) if sites else 10.0
    masked = near_openings(solver.neutral, solver.triangles, 0.5 * spacing)
    trust = layout.flow_trust()
    points = {name: scan.points.copy() for name, scan in scans.items()}
    nearest: dict[str, list[str]] = {}
    left_out: dict[str, set[str]] = {name: set() for name in refine}
    for round_index in range(rounds):
        if on_round:
            on_round(round_index + 1)
        for kind in features_in_order:
            features = {}
            for name, scan in scans.items():
                current = NeighbourScan(points[name], scan.surface, scan.corner_uv, scan.texture, scan.curvature)
                if kind == "curvature":
                    features[name] = curvature_features(layout, current, max_distance)
                else:
                    features[name] = project_features(layout, points[name], scan.surface.exact(), scan.corner_uv,
                                                      scan.texture, max_distance)
            if not nearest:
                nearest = nearest_by_curvature(features, neighbours, exclude=(neutral,))
            for name in refine:
                if name == neutral:
                    continue
                others = nearest.get(name, []) + [neutral]
                references = [features[other] for other in others]
                targets, chosen, skipped = _median_targets(
                    solver, layout, features[name][0], features[name][1], references, points[name],
                    min_votes=max(1, (len(references) + 1) // 2), min_consistent=min_consistent)
                left_out[name].update(others[k] for k in skipped)
                chosen &= ~masked
                site_vertices, site_targets = sites[name]
                moved = np.flatnonzero(chosen)
                constrained = np.concatenate([moved, site_vertices])
                goals = np.concatenate([targets[moved], site_targets])
                constrained, first = np.unique(constrained[::-1], return_index=True)   # a site's locator wins
                goals = goals[::-1][first]
                point_weight = np.where(np.isin(constrained, site_vertices), 1.0, trust[constrained])
                directions = vertex_normals(points[name], solver.triangles)
                deformed = solver.deform(points[name], constrained, goals, weight * point_weight, keep=False)
                points[name], _ = lock_to_scan(deformed, directions, scans[name].surface, max_distance=max_distance)
                if eye_contact is not None:
                    points[name] = eye_contact.apply(points[name])
    return {name: points[name] for name in refine if name != neutral}, left_out
