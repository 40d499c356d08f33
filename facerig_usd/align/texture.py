"""Alignment refined by the skin's texture: where no dot is, the pores say where the skin slid.

Geometry and dots fix a vertex only up to where the skin slid between dots (lip corners, lower eyelids, a
squinting cheek). The talk's maps stage answers with optical flow on the projected textures and "reapply optical
flow results to mesh"; here the same flow, from each expression's projection to the neutral's, corrects the
aligned mesh while it is made (:func:`refine_with_texture`), and the corrected correspondences of the skull
refine the scan's rigid pose (:func:`refit_rigid`), which a few skull dots fix less well (bench_align.py's
pose error column).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
from scipy.spatial import cKDTree

from facerig_usd.align.locators import marker_spacing
from facerig_usd.align.rigid import apply, procrustes
from facerig_usd.align.deform import EyeContact, RigSolver, ScanSurface, lock_to_scan
from facerig_usd.align.views import ViewReference, view_references
from facerig_usd.geometry.closest import ScanPoints
from facerig_usd.geometry.flow import dense_flow, flow_targets, high_pass
from facerig_usd.geometry.mesh import vertex_normals
from facerig_usd.geometry.projection import RigTexels, project_texture
from facerig_usd.geometry.raster import texel_footprint

__all__ = ["TextureLayout", "TextureReference", "TextureRefinement", "project_features", "texture_reference",
           "refine_with_texture", "refit_rigid"]

DEFAULT_TEXELS = 1024  # the rig-UV texture size the flow runs on (AlignSettings.texture_texels)


@dataclass
class TextureLayout:
    """The rig's UV layout where the face is (triangles within 1.5 marker spacings of a marker site), rasterized
    once per rig; each vertex's UV; the vertices of the skull's area (within ``rigid_radius`` spacings of a
    rigid site) for :func:`refit_rigid`."""

    texels: RigTexels
    vertex_uv: np.ndarray
    rigid_area: np.ndarray
    triangles: np.ndarray         # the rig's triangles (all of them, the texels index into these)
    face_vertices: np.ndarray     # the vertices of the rasterized triangles
    texel_mm: np.ndarray          # (V,) the skin one texel spans around each vertex, on the neutral (inf off the face)

    @classmethod
    def build(cls, points: np.ndarray, triangles: np.ndarray, corner_uv: np.ndarray, sites: np.ndarray,
              rigid_sites: np.ndarray, size: int = DEFAULT_TEXELS, rigid_radius: float = 0.75) -> TextureLayout:
        site_points = points[sites]
        spacing = marker_spacing(site_points)
        near = cKDTree(site_points).query(points[triangles].mean(1))[0] < 1.5 * spacing
        chosen = np.flatnonzero(near)
        vertex_uv = np.zeros((len(points), 2))
        vertex_uv[triangles[chosen].ravel()] = corner_uv[chosen].reshape(-1, 2)
        rigid_area = np.zeros(len(points), bool)
        if np.any(rigid_sites):
            rigid_area = cKDTree(points[sites[rigid_sites]]).query(points)[0] < rigid_radius * spacing
        footprint = texel_footprint(points[triangles[chosen]], corner_uv[chosen], size)
        total, count = np.zeros(len(points)), np.zeros(len(points))
        for k in range(3):
            np.add.at(total, triangles[chosen, k], footprint)
            np.add.at(count, triangles[chosen, k], 1)
        texel_mm = np.where(count > 0, total / np.maximum(count, 1), np.inf)
        return cls(RigTexels(corner_uv, size, chosen), vertex_uv, rigid_area, triangles,
                   np.unique(triangles[chosen]), texel_mm)

    def flow_trust(self, power: float = 6.0) -> np.ndarray:
        """(V,) weight of each vertex's flow target, 1 where a texel spans no more skin than the face's median
        and falling with the ``power`` of the excess: a flow is only as sharp as a texel, and where the layout
        squashes the skin (nostrils, inner lips) a fraction of a texel is millimetres. The inverse variance
        would be power 2; a steeper fall-off trusts those places less (benchmarks/HISTORY.md has the measured
        choice)."""
        median = float(np.median(self.texel_mm[self.face_vertices]))
        return np.minimum(1.0, (median / self.texel_mm) ** power)


@dataclass
class TextureReference:
    """The neutral's skin detail in the rig's UVs (:func:`high_pass` of its projection) and its aligned mesh;
    ``views``: the neutral as the cameras in front of the face see it (:mod:`facerig_usd.align.views`);
    ``unseen``: (V,) the rig vertices its scan does not show (the lips' inner bands, shut against each other)."""

    features: np.ndarray
    valid: np.ndarray
    points: np.ndarray
    views: list[ViewReference] = field(default_factory=list)
    unseen: np.ndarray | None = None


@dataclass
class TextureRefinement:
    rounds: int
    flow_texels: float            # median flow of the last round, in texels
    valid_fraction: float         # of the face's vertices with a valid flow in the last round
    rigid_correction_mm: float    # largest move of a vertex by the rigid re-fit
    valid: np.ndarray             # (V,) vertices the last round's flow moved


def project_features(layout: TextureLayout, aligned: np.ndarray, scan: ScanPoints, corner_uv: np.ndarray,
                     texture: np.ndarray, max_distance: float) -> tuple[np.ndarray, np.ndarray]:
    """The scan's skin detail in the rig's UVs through ``aligned``: 8-bit high-pass features and their mask."""
    colours, hit = project_texture(layout.texels, aligned, layout.triangles, scan, corner_uv, texture,
                                   max_distance)
    valid = layout.texels.image(hit, False)
    return high_pass(layout.texels.image(colours.astype(np.float32)), valid), valid


def texture_reference(layout: TextureLayout, aligned: np.ndarray, surface: ScanSurface, corner_uv: np.ndarray,
                      texture: np.ndarray, max_distance: float, cameras_around: int | None = 0
                      ) -> TextureReference:
    """The neutral's projected texture through its ``aligned`` mesh (``surface``: its scan in rig space), the
    reference the other scans flow to; unless ``cameras_around`` is None, its pictures too, from the front
    camera and that many around it (:func:`view_references`); and the vertices farther than ``max_distance``
    from its scan's surface, which it does not show."""
    exact = surface.exact()
    features, valid = project_features(layout, aligned, exact, corner_uv, texture, max_distance)
    views = ([] if cameras_around is None else
             view_references(aligned, layout.triangles, layout.face_vertices, surface, corner_uv, texture,
                             max_distance, around=cameras_around))
    # the true distance to the scan's triangles: the lock put these vertices on the tangent plane of a scan
    # vertex at a hole's rim, which reaches over the hole
    unseen = exact.closest(aligned)[2] > max_distance
    return TextureReference(features, valid, aligned, views, unseen)


def refine_with_texture(solver: RigSolver, layout: TextureLayout, reference: TextureReference,
                        surface: ScanSurface, corner_uv: np.ndarray, texture: np.ndarray,
                        points: np.ndarray, sites: np.ndarray, locators: np.ndarray, *, max_distance: float,
                        weight: float = 3.0, rounds: int = 2, tolerance: float = 0.15,
                        eye_contact: EyeContact | None = None) -> tuple[np.ndarray, TextureRefinement]:
    """Flow from this scan's projection to the neutral's, each vertex moved to where the flow says its skin is
    (soft constraints weighted by :meth:`TextureLayout.flow_trust`, with the locators, in the bi-Laplacian
    deformation; vertices without a valid flow follow smoothly), then locked back onto the scan; ``rounds``
    times or until the median flow is under ``tolerance`` texels. ``points`` and ``surface`` are in rig space;
    ``eye_contact``: the skin that slides on the eyeballs, put back on them after each lock."""
    scan = surface.exact()
    erode = np.ones((5, 5), np.uint8)
    trust = layout.flow_trust()
    trust[sites] = 1.0  # a locator is a locator
    valid_vertices = np.zeros(len(points), bool)
    median_flow = 0.0
    done = 0
    for done in range(1, rounds + 1):
        features, valid = project_features(layout, points, scan, corner_uv, texture, max_distance)
        flow, consistent = dense_flow(reference.features, features)
        usable = cv2.erode((consistent & valid & reference.valid).astype(np.uint8), erode).astype(bool)
        targets, valid_vertices = flow_targets(flow, usable, layout.vertex_uv, layout.texels.locator, points,
                                               solver.triangles)
        median_flow = float(np.median(np.linalg.norm(flow[usable], axis=1))) if usable.any() else 0.0
        moved = np.flatnonzero(valid_vertices)
        constrained = np.concatenate([moved, sites])
        goals = np.concatenate([targets[moved], locators])
        constrained, first = np.unique(constrained[::-1], return_index=True)  # a site's locator wins
        goals = goals[::-1][first]
        directions = vertex_normals(points, solver.triangles)
        # vertices without a valid flow (no skin detail there, or a flow that does not come back) follow
        # their neighbours' corrections smoothly rather than stay where the geometry put them
        points = solver.deform(points, constrained, goals, weight * trust[constrained], keep=False)
        points, _ = lock_to_scan(points, directions, surface, max_distance=max_distance)
        if eye_contact is not None:
            points = eye_contact.apply(points)
        if median_flow < tolerance:
            break
    return points, TextureRefinement(done, median_flow, float(valid_vertices[layout.face_vertices].mean()), 0.0,
                                     valid_vertices)


def refit_rigid(points: np.ndarray, reference: np.ndarray, area: np.ndarray, *, min_vertices: int = 30
                ) -> np.ndarray | None:
    """The rigid correction (4x4) that puts the skull's vertices of an aligned expression (``area``, those
    with texture-refined correspondences) onto the aligned neutral's; None with too few of them. Procrustes
    on hundreds of vertices, where the pre-alignment had eight dots."""
    if area.sum() < min_vertices:
        return None
    correction = procrustes(points[area], reference[area])
    # a vertex whose flow went wrong should not tilt the skull: drop the worst and fit again
    residual = np.linalg.norm(apply(correction, points[area]) - reference[area], axis=1)
    keep = residual <= np.percentile(residual, 80)
    return procrustes(points[area][keep], reference[area][keep])
