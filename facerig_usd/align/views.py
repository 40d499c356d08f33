"""Alignment refined by the scans' textures as one camera sees them, where the skin slid farther than the
rig-UV flow can follow.

The rig-UV flow of :mod:`facerig_usd.align.texture` projects a scan's texture through the mesh being aligned:
where that mesh has slid millimetres off (a browsUp's upper lid dragged up along the globe by the brows' dots,
a smile's lower-lid margin, an open jaw's mouth corners) the projection folds over itself and the flow finds a
third of the way back, or nothing (benchmarks/HISTORY.md). A camera does not depend on the mesh: each scan is
rendered, textured, from one orthographic virtual camera in front of the face (in rig space, after the rigid
fit), and the flow between the neutral's picture and an expression's says where each piece of the neutral's
skin went, as multi-view capture tracks skin through its cameras' images (Beeler et al., "High-Quality Passive
Facial Performance Capture using Anchor Frames", SIGGRAPH 2011). Each picture keeps, per pixel, the 3D point of
the scan it shows, so a flow vector is a 3D correspondence between the two scans; the neutral's points are tied
to the rig by its aligned mesh, every rig vertex the picture shows (the eyelids and inner lips too, which lie
beyond the rig-UV flow's face), and the rig's vertices get targets on the expression's scan. More cameras,
turned from the front one, see what it sees edge-on (:func:`view_directions`).
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy.spatial import cKDTree

from facerig_usd.align.deform import EyeContact, RigSolver, ScanSurface, lock_to_scan
from facerig_usd.geometry.closest import ScanPoints
from facerig_usd.geometry.flow import dense_flow, high_pass
from facerig_usd.geometry.images import masked_blur
from facerig_usd.geometry.mesh import vertex_normals
from facerig_usd.geometry.projection import sample_image
from facerig_usd.geometry.raster import rasterize_nearest, texel_footprint

__all__ = ["ViewCamera", "ScanView", "ViewReference", "ViewRefinement", "render_view", "scan_texel",
           "view_directions", "view_reference", "view_references", "predicted_flow", "view_targets",
           "refine_with_views"]

MAX_PIXELS = 4_000_000      # a camera's picture, at most (the pixel grows past it): DIS takes seconds a megapixel
PIXEL_TEXELS = 0.7          # a camera pixel, in texels of the neutral scan's texture (its median on the skin): on a
# tuning seed the targets of 0.7 came out nearer the truth than those of 1 (the eyelids 0.15 mm mean against 0.20),
# and 0.5 costs twice the time (benchmarks/HISTORY.md)
MIN_FACING = 0.5            # pixels where the skin faces the camera at under 60 degrees only: foreshortened skin
# smears its texture over few pixels, and an occluding contour's flow is the background's


def _picture_axes(forward: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit right and up axes across a unit ``forward`` (any pair: a rig's axes are its own)."""
    helper = np.eye(3)[int(np.argmin(np.abs(forward)))]
    right = np.cross(helper, forward)
    right /= np.linalg.norm(right)
    return right, np.cross(forward, right)


@dataclass(frozen=True)
class ViewCamera:
    """An orthographic camera: pixel (row, col)'s ray starts at ``origin + (col + 0.5) * pixel * right -
    (row + 0.5) * pixel * up`` and runs along ``-forward``."""

    origin: np.ndarray      # (3,) the top-left corner of the picture, in front of everything it sees
    right: np.ndarray
    up: np.ndarray
    forward: np.ndarray     # towards the camera
    pixel: float            # stage units a pixel
    shape: tuple[int, int]  # rows, columns

    @classmethod
    def facing(cls, points: np.ndarray, normals: np.ndarray, pixel: float, margin: float,
               forward: np.ndarray | None = None) -> ViewCamera:
        """A camera looking at ``points`` along ``forward`` (towards the camera; default their mean normal, the
        face's forward direction), framing those that face it with ``margin`` around, at ``pixel`` (enlarged
        to keep the picture within ``MAX_PIXELS``)."""
        forward = normals.mean(0) if forward is None else np.asarray(forward, np.float64).copy()
        forward /= max(np.linalg.norm(forward), 1e-12)
        points = points[normals @ forward > MIN_FACING]  # the skin the camera can use
        right, up = _picture_axes(forward)
        x, y, z = points @ right, points @ up, points @ forward
        width, height = x.max() - x.min() + 2 * margin, y.max() - y.min() + 2 * margin
        pixel = max(pixel, float(np.sqrt(width * height / MAX_PIXELS)))
        shape = (int(np.ceil(height / pixel)), int(np.ceil(width / pixel)))
        # orthographic: the rays may start as far out as need be, and another scan's skin (a pucker's lips)
        # stands out of the framed face by centimetres
        depth = z.max() + width + height
        origin = (x.min() - margin) * right + (y.max() + margin) * up + depth * forward
        return cls(origin, right, up, forward, pixel, shape)


@dataclass
class ScanView:
    """A scan as a camera sees it: its high-pass texture (8 bits), the 3D point each pixel shows, and where
    the picture can be trusted (the scan there, facing the camera, no depth edge beside)."""

    features: np.ndarray    # (H, W) uint8
    position: np.ndarray    # (H, W, 3), nan where nothing was hit
    good: np.ndarray        # (H, W) bool


def render_view(camera: ViewCamera, points: np.ndarray, triangles: np.ndarray, corner_uv: np.ndarray,
                texture: np.ndarray) -> ScanView:
    """Render the textured scan (``points`` in the camera's space, ``corner_uv`` (T, 3, 2), an (H, W, C)
    ``texture``) from ``camera``: per pixel the nearest surface along its ray, by a z-buffer
    (:func:`rasterize_nearest`; an orthographic view needs no ray tracer, and trimesh's Embree ray-cast took
    2-5x as long on a 2M-triangle scan, benchmarks/HISTORY.md)."""
    rel = points - camera.origin
    xy = np.stack([rel @ camera.right / camera.pixel - 0.5, -(rel @ camera.up) / camera.pixel - 0.5], axis=1)
    ids, weights = rasterize_nearest(xy, points @ camera.forward, triangles, camera.shape)
    hit = np.flatnonzero(ids.ravel() >= 0)
    tri = ids.ravel()[hit]
    bary = weights.reshape(-1, 3)[hit]
    corners = points[triangles[tri]]
    location = np.einsum("tki,tk->ti", corners, bary)
    uv = np.einsum("tki,tk->ti", corner_uv[tri], bary)
    normal = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    facing = (normal @ camera.forward) / np.maximum(np.sqrt(np.einsum("ti,ti->t", normal, normal)), 1e-12)
    rows, cols = camera.shape
    count = rows * cols
    colours = np.zeros((count, texture.shape[2] if texture.ndim == 3 else 1), np.float32)
    image = texture if texture.ndim == 3 else texture[..., None]
    colours[hit] = sample_image(image.astype(np.float32), uv)
    position = np.full((count, 3), np.nan)
    position[hit] = location
    good = np.zeros(count, bool)
    good[hit] = facing > MIN_FACING
    position, good = position.reshape(rows, cols, 3), good.reshape(rows, cols)
    # a depth edge (the lid's margin over the eye, the lips over the mouth): neighbours whose depths differ by
    # more than the steepest skin kept (60 degrees) allows, twice over, are not one surface
    depth = np.where(good, position @ camera.forward, np.nan)
    step = 2.0 * camera.pixel * np.tan(np.arccos(MIN_FACING))
    smooth = np.ones_like(good)
    for axis in (0, 1):
        jump = np.abs(np.diff(depth, axis=axis))
        edge = ~(jump <= step)  # nan (a neighbour off the scan) counts as an edge
        pad = [(0, 0), (0, 0)]
        pad[axis] = (1, 0)
        smooth &= ~np.pad(edge, pad, constant_values=False)
        pad[axis] = (0, 1)
        smooth &= ~np.pad(edge, pad, constant_values=False)
    good &= smooth
    colour = colours.reshape(rows, cols, -1)
    if colour.shape[2] == 1:
        colour = np.repeat(colour, 3, axis=2)
    return ScanView(high_pass(colour[..., :3], good), position, good)


def scan_texel(points: np.ndarray, triangles: np.ndarray, corner_uv: np.ndarray, texture: np.ndarray) -> float:
    """The median width of skin one texel of the scan's texture spans."""
    footprint = texel_footprint(points[triangles], corner_uv, int(max(texture.shape[:2])))
    return float(np.median(footprint[np.isfinite(footprint) & (footprint > 0)]))


@dataclass
class ViewReference:
    """The neutral as the camera sees it, and the rig's skin under each of its pixels: the rig vertex nearest
    (the largest barycentric of the closest point on the aligned neutral) and where the pixel's point lies from
    that vertex."""

    camera: ViewCamera
    view: ScanView
    pixels: np.ndarray      # (P,) flat indices of the pixels tied to the rig
    vertex: np.ndarray      # (P,) their rig vertex
    offset: np.ndarray      # (P, 3) the pixel's point minus its vertex, on the aligned neutral


VIEW_TILT = 35.0            # degrees the cameras around the front one turn from the face's forward direction


def view_directions(forward: np.ndarray, around: int = 4, tilt: float = VIEW_TILT) -> list[np.ndarray]:
    """The cameras' forward directions: the face's ``forward``, and ``around`` more turned from it by ``tilt``
    degrees, evenly round it. Each sees skin the front camera sees edge-on: under the brows and the nose, a
    jawOpen's inner lips, the mouth corners. No up is assumed (a rig's axes are its own)."""
    forward = np.asarray(forward, np.float64) / np.linalg.norm(forward)
    right, up = _picture_axes(forward)
    angle = np.radians(tilt)
    out = [forward]
    for k in range(around):
        azimuth = 2 * np.pi * k / around
        out.append(np.cos(angle) * forward + np.sin(angle) * (np.cos(azimuth) * right + np.sin(azimuth) * up))
    return out


def view_reference(aligned: np.ndarray, triangles: np.ndarray, face_vertices: np.ndarray, surface: ScanSurface,
                   corner_uv: np.ndarray, texture: np.ndarray, max_distance: float,
                   pixel_texels: float = PIXEL_TEXELS, forward: np.ndarray | None = None) -> ViewReference:
    """The camera (looking along ``forward``, default the aligned neutral's ``face_vertices``' mean normal; a
    pixel ``pixel_texels`` texels of the scan's texture) and the neutral's picture (``surface``: its scan in rig
    space), its pixels tied to the rig where the aligned mesh is within ``max_distance`` of the point they
    show."""
    normals = vertex_normals(aligned, triangles)[face_vertices]
    pixel = pixel_texels * scan_texel(surface.points, surface.triangles, corner_uv, texture)
    camera = ViewCamera.facing(aligned[face_vertices], normals, pixel, margin=4.0 * pixel, forward=forward)
    view = render_view(camera, surface.points, surface.triangles, corner_uv, texture)
    pixels = np.flatnonzero(view.good.ravel())
    shown = view.position.reshape(-1, 3)[pixels]
    tri, bary, distance = ScanPoints(aligned, triangles).closest(shown)
    vertex = triangles[tri, np.argmax(bary, axis=1)]
    # any rig vertex the picture shows, not the face's only: the eyelids and the inner lips lie farther from
    # the dots than the rig-UV flow's face reaches, and it is there that the skin slides farthest
    keep = distance < max_distance
    pixels, vertex, shown = pixels[keep], vertex[keep], shown[keep]
    return ViewReference(camera, view, pixels, vertex, shown - aligned[vertex])


def view_references(aligned: np.ndarray, triangles: np.ndarray, face_vertices: np.ndarray, surface: ScanSurface,
                    corner_uv: np.ndarray, texture: np.ndarray, max_distance: float,
                    around: int = 0) -> list[ViewReference]:
    """:func:`view_reference` from each of :func:`view_directions`' cameras."""
    forward = vertex_normals(aligned, triangles)[face_vertices].mean(0)
    return [view_reference(aligned, triangles, face_vertices, surface, corner_uv, texture, max_distance,
                           forward=direction)
            for direction in view_directions(forward, around)]


def _remap(image: np.ndarray, x: np.ndarray, y: np.ndarray, border: int) -> np.ndarray:
    """Bilinear samples of a one-channel float32 image at pixel coordinates, any number of them (OpenCV's remap
    takes maps under 32767 wide: the queries go in rows of 4096)."""
    count = len(x)
    width = 4096
    rows = max(1, -(-count // width))
    map_x = np.zeros(rows * width, np.float32)
    map_y = np.zeros(rows * width, np.float32)
    map_x[:count], map_y[:count] = x, y
    out = cv2.remap(image, map_x.reshape(rows, width), map_y.reshape(rows, width), cv2.INTER_LINEAR,
                    borderMode=border, borderValue=0.0)
    return out.ravel()[:count]


def predicted_flow(reference: ViewReference, current: np.ndarray) -> np.ndarray:
    """(H, W, 2) the flow the mesh ``current`` predicts: where each tied pixel's skin is on it, in the camera,
    less where the pixel is, blurred over the tied pixels (a millimetre) so that a fold of the mesh does not
    scramble it, and zero far from them."""
    camera = reference.camera
    rows, cols = camera.shape
    row, col = np.divmod(reference.pixels, cols)
    there = current[reference.vertex] + reference.offset - camera.origin
    flow = np.zeros((rows * cols, 2), np.float32)
    flow[reference.pixels, 0] = there @ camera.right / camera.pixel - 0.5 - col
    flow[reference.pixels, 1] = -(there @ camera.up) / camera.pixel - 0.5 - row
    tied = np.zeros(rows * cols, np.float32)
    tied[reference.pixels] = 1.0
    sigma = 1.0 / camera.pixel if camera.pixel < 1.0 else 1.0
    return np.stack([masked_blur(flow[:, k].reshape(rows, cols), tied.reshape(rows, cols), sigma)
                     for k in range(2)], axis=-1)


def view_targets(reference: ViewReference, moving: ScanView, current: np.ndarray, *,
                 solver: RigSolver | None = None, min_pixels: int = 4, spread: float = 2.0, neighbours: int = 8,
                 disagreement: float = 3.0, sliding: np.ndarray | None = None, sliding_share: float = 0.9
                 ) -> tuple[np.ndarray, np.ndarray, float]:
    """Per rig vertex, where the flow from the neutral's picture to ``moving`` (the expression's, same camera)
    says its skin is on the expression's scan: the median over the vertex's pixels of the point their flow lands
    on, less their offsets from the vertex (turned and stretched with the skin around the vertex on ``current``
    when a ``solver`` is given, :meth:`RigSolver.transport`). The flow starts from the one ``current`` predicts
    (:func:`predicted_flow`). A target is kept where ``min_pixels`` pixels have a flow that comes back
    (:func:`dense_flow`) and lands on trusted picture, where those pixels agree (their median distance from the
    median under ``spread`` pixels), and where its correction of ``current`` is within ``disagreement`` pixels
    of its ``neighbours`` nearest targets' median correction, or, on the skin that may slide as a patch over what
    lies beneath it (``sliding``, a (V,) mask: the eyelids on the globe), where at least ``sliding_share`` of the
    vertex's pixels held. Returns (V, 3) targets, the (V,) mask of vertices that have one, and the share of the
    reference's pixels whose flow held."""
    flow, consistent = dense_flow(reference.view.features, moving.features,
                                  initial=predicted_flow(reference, current))
    row, col = np.divmod(reference.pixels, moving.good.shape[1])
    fx = flow[..., 0].ravel()[reference.pixels]
    fy = flow[..., 1].ravel()[reference.pixels]
    # the landing point's position, bilinear where all four pixels around it are trusted
    trusted = _remap(moving.good.astype(np.float32), col + fx, row + fy, cv2.BORDER_CONSTANT) > 0.999
    position = np.nan_to_num(moving.position).astype(np.float32)
    landed = np.stack([_remap(np.ascontiguousarray(position[..., k]), col + fx, row + fy, cv2.BORDER_REPLICATE)
                       for k in range(3)], axis=1).astype(np.float64)
    ok = consistent.ravel()[reference.pixels] & trusted
    vertex_count = len(current)
    targets = np.zeros((vertex_count, 3))
    valid = np.zeros(vertex_count, bool)
    offset = reference.offset[ok]
    if solver is not None and len(offset):
        # the pixel's offset from its vertex turns and stretches with the skin around the vertex on ``current``
        # (:meth:`RigSolver.deformation_gradients`, one per vertex)
        unique, inverse = np.unique(reference.vertex[ok], return_inverse=True)
        offset = np.einsum("pij,pj->pi", solver.deformation_gradients(current, unique)[inverse], offset)
    vertex, goal = reference.vertex[ok], landed[ok] - offset
    if not len(vertex):
        return targets, valid, 0.0
    order = np.argsort(vertex, kind="stable")
    vertex, goal = vertex[order], goal[order]
    starts = np.flatnonzero(np.r_[True, vertex[1:] != vertex[:-1]])
    counts = np.diff(np.r_[starts, len(vertex)])
    limit = spread * reference.camera.pixel
    for start, count in zip(starts, counts):
        if count < min_pixels:
            continue
        group = goal[start:start + count]
        median = np.median(group, axis=0)
        if np.median(np.linalg.norm(group - median, axis=1)) < limit:
            targets[vertex[start]] = median
            valid[vertex[start]] = True
    # a correction of the mesh is smooth over the skin: one that differs from its nearest neighbours' by more
    # than ``disagreement`` pixels followed a flow gone astray
    kept = np.flatnonzero(valid)
    if len(kept) > neighbours:
        correction = targets[kept] - current[kept]
        _, near = cKDTree(current[kept]).query(current[kept], k=neighbours + 1)
        typical = np.median(correction[near[:, 1:]], axis=1)
        off = np.linalg.norm(correction - typical, axis=1) > disagreement * reference.camera.pixel
        if sliding is not None:
            # a lid slides over the globe as a patch (a browsUp's, dragged up by the brows' dots): its nearest
            # kept neighbours lie beyond it and ask for less, so there a target whose pixels nearly all held is
            # kept (the share separates the camera's right targets from its wrong ones: benchmarks/HISTORY.md)
            share = (np.bincount(reference.vertex[ok], minlength=vertex_count)
                     / np.maximum(np.bincount(reference.vertex, minlength=vertex_count), 1))
            off &= ~(np.asarray(sliding, bool)[kept] & (share[kept] >= sliding_share))
        valid[kept[off]] = False
    return targets, valid, float(ok.mean())


@dataclass
class ViewRefinement:
    valid_fraction: float   # of the face's vertices the camera gave a target
    flow_held: float        # share of the neutral's pixels whose flow held
    corrected: int          # vertices whose target was over the minimum correction away, and moved there
    moved_mm: float         # their median correction (0: none)


def refine_with_views(solver: RigSolver, references: list[ViewReference], surface: ScanSurface,
                      corner_uv: np.ndarray, texture: np.ndarray, points: np.ndarray, sites: np.ndarray,
                      locators: np.ndarray, face_vertices: np.ndarray, *, max_distance: float, weight: float = 3.0,
                      min_correction: float = 3.0, eye_contact: EyeContact | None = None,
                      sliding: np.ndarray | None = None, sliding_share: float = 0.9
                      ) -> tuple[np.ndarray, ViewRefinement]:
    """The expression's scan (``surface``, in rig space) seen by each of the neutral's cameras
    (``references``); each rig vertex with a target (:func:`view_targets`; where several cameras give one, that
    of the camera its skin faces most) over ``min_correction`` pixels from where ``points`` has it moved there,
    those with a nearer target held, with the locators, in the bi-Laplacian deformation (soft constraints; the
    others follow smoothly); then locked back onto the scan and, with ``eye_contact``, onto the eyeballs.
    ``sliding`` and ``sliding_share``: the skin whose targets need not agree with their neighbours'
    (:func:`view_targets`)."""
    normals = vertex_normals(points, solver.triangles)
    targets = np.zeros_like(points)
    valid = np.zeros(len(points), bool)
    best = np.full(len(points), -np.inf)
    held = []
    for reference in references:
        moving = render_view(reference.camera, surface.points, surface.triangles, corner_uv, texture)
        seen, sees, flow_held = view_targets(reference, moving, points, solver=solver, sliding=sliding,
                                             sliding_share=sliding_share)
        facing = normals @ reference.camera.forward
        better = sees & (facing > best)
        targets[better], valid[better], best[better] = seen[better], True, facing[better]
        held.append(flow_held)
    pixel = min(reference.camera.pixel for reference in references) if references else 1.0
    flow_held = float(np.mean(held)) if held else 0.0
    moved = np.flatnonzero(valid)
    if not len(moved):
        return points, ViewRefinement(0.0, flow_held, 0, 0.0)
    # a correction under ``min_correction`` pixels is within what the camera can tell: those vertices are held
    # where they are (the rig-UV flow placed them more precisely), and only the skin the camera sees far off moves
    goals = targets[moved].copy()
    small = np.linalg.norm(goals - points[moved], axis=1) <= min_correction * pixel
    goals[small] = points[moved][small]
    constrained = np.concatenate([moved, sites])
    goals = np.concatenate([goals, locators])
    constrained, first = np.unique(constrained[::-1], return_index=True)  # a site's locator wins
    goals = goals[::-1][first]
    out = solver.deform(points, constrained, goals, weight, keep=False)
    out, _ = lock_to_scan(out, normals, surface, max_distance=max_distance)
    if eye_contact is not None:
        out = eye_contact.apply(out)
    change = np.linalg.norm(targets[moved] - points[moved], axis=1)[~small]
    return out, ViewRefinement(float(valid[face_vertices].mean()), flow_held, int((~small).sum()),
                               float(np.median(change)) if len(change) else 0.0)
