"""Align the base mesh to one scan, on numpy arrays: locators, rigid pre-alignment, the solve loop.

Nothing here touches USD: :mod:`facerig_usd.align.stage_tool` reads the actor and writes the layers.
"""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.spatial import cKDTree

from facerig_usd.align.locators import (centre_on_surface, dark_texels, detect_dots, dot_texel_map,
                                        lift_to_surface, marker_spacing, merge_close)
from facerig_usd.align.rigid import apply, coarse_pose, icp_points, surface_pose, trimmed_procrustes
from facerig_usd.actor import ScanData
from facerig_usd.align.deform import AlignResult, EyeContact, RigSolver, ScanSurface, align_mesh, as_rigid_as_possible
from facerig_usd.align.settings import AlignSettings
from facerig_usd.align.texture import (TextureLayout, TextureReference, TextureRefinement, refine_with_texture,
                                       refit_rigid)
from facerig_usd.align.views import ViewRefinement, refine_with_views
from facerig_usd.errors import FaceRigError
from facerig_usd.geometry.closest import shown_by_surface

__all__ = ["dragged_unseen", "DRAG_RADIUS_MM", "DRAG_EXCESS_MM", "Locators", "find_locators", "label_locators", "label_candidates", "choose_labels",
           "unexplained_surface", "grow_labels", "coherent_point_drift", "assign_free_dots", "label_near_aligned",
           "align_scan", "ScanAlignment", "unsupported_labels", "bind_offsets"]


@dataclass
class Locators:
    positions: np.ndarray                   # (D, 3) in the scan frame
    source: str                             # "detected" or "manifest"
    names: list[str] | None = None          # known for manifest locators


def find_locators(scan: ScanData, dot_radius: float) -> Locators:
    """The scan's locators: those of the manifest, else the painted dots found in its texture."""
    if scan.given_positions is not None:
        return Locators(np.asarray(scan.given_positions, float), "manifest", list(scan.given_names or []))
    if scan.texture is None or scan.corner_uv is None:
        raise FaceRigError(f"scan '{scan.name}': no texture and no marker positions, so no locators")
    texels, local = dot_texel_map(scan.points, scan.triangles, scan.corner_uv, scan.texture.shape[0], dot_radius)
    dark = dark_texels(scan.texture, dot_texels=texels)
    uv, weights = detect_dots(dark, dot_texels=texels, local_dot_texels=local)
    if len(uv) == 0:
        return Locators(np.zeros((0, 3)), "detected")
    # within two texels of a chart: baked textures are padded past their charts (the synthetic scans by four
    # texels), and the fragment of a dot that a chart border cuts takes its padding with it
    points, found = lift_to_surface(uv, scan.points, scan.triangles, scan.corner_uv,
                                    max_gap=2.0 / scan.texture.shape[0])
    if not found.any():
        return Locators(np.zeros((0, 3)), "detected")
    merged = merge_close(points[found], dot_radius, weights[found])
    centred = centre_on_surface(merged, dark, scan.points, scan.triangles, scan.corner_uv, dot_radius)
    # fragments of one dot lifted from the padding can land over a radius apart and centre on the same dot
    return Locators(merge_close(centred, dot_radius), "detected")


def _field(rest: np.ndarray, moved: np.ndarray):
    """Thin-plate-spline displacement field through the labelled sites (linear RBF where the sites are
    coplanar, which the thin-plate spline's affine part cannot take)."""
    from scipy.interpolate import RBFInterpolator

    try:
        return RBFInterpolator(rest, moved - rest, kernel="thin_plate_spline", smoothing=1e-3)
    except np.linalg.LinAlgError:
        return RBFInterpolator(rest, moved - rest, kernel="linear", degree=0, smoothing=1e-3)


def _leave_one_out_outliers(rest: np.ndarray, moved: np.ndarray, limit: float) -> np.ndarray:
    """Labelled sites whose dot is far (over ``limit``) from what the others' smooth field predicts there."""
    bad = np.zeros(len(rest), bool)
    if len(rest) < 8:
        return bad
    for i in range(len(rest)):
        others = np.arange(len(rest)) != i
        predicted = rest[i] + _field(rest[others], moved[others])(rest[i:i + 1])[0]
        bad[i] = np.linalg.norm(predicted - moved[i]) > limit
    return bad


def unsupported_labels(geodesic: np.ndarray, rest: np.ndarray, dots: np.ndarray, labels: np.ndarray, *,
                       limit: float, neighbours: int = 6) -> np.ndarray:
    """(M,) the labelled sites whose dot the rest of the labelling does not support: the site's displacement
    (its dot minus its rest position) differs by more than ``limit`` from the mean displacement of its
    ``neighbours`` nearest labelled sites along the skin (``geodesic``: (M, M) distances along the mesh, so
    the sites across the mouth's slit are no neighbours), weighted by inverse distance. A skin displacement is
    smooth along the skin; a site that took a neighbour's dot (its own not on the scan: below the neck cut, in a
    hole) is a spacing or more off what its neighbours say."""
    good = np.flatnonzero(labels >= 0)
    bad = np.zeros(len(labels), bool)
    if len(good) <= neighbours:
        return bad
    distance = geodesic[np.ix_(good, good)].astype(float)
    np.fill_diagonal(distance, np.inf)
    nearest = np.argsort(distance, axis=1)[:, :neighbours]
    near_distance = np.take_along_axis(distance, nearest, 1)
    weight = np.where(np.isfinite(near_distance), 1.0 / np.maximum(near_distance, 1e-9), 0.0)
    moved = dots[labels[good]] - rest[good]
    predicted = (moved[nearest] * weight[..., None]).sum(1) / np.maximum(weight.sum(1, keepdims=True), 1e-12)
    off = np.linalg.norm(moved - predicted, axis=1) > limit
    bad[good[off & (weight.sum(1) > 0)]] = True
    return bad


def coherent_point_drift(moving: np.ndarray, fixed: np.ndarray, *, beta: float, smoothness: float = 2.0,
                         outliers: float = 0.2, iterations: int = 150, tolerance: float = 1e-6) -> np.ndarray:
    """Non-rigid Coherent Point Drift (Myronenko and Song, "Point Set Registration: Coherent Point Drift",
    IEEE PAMI 2010): moves ``moving`` onto ``fixed`` by a smooth Gaussian-kernel displacement field (width
    ``beta``, in the points' units) fitted by EM to a Gaussian mixture, with a uniform outlier term. It follows
    large coherent motions (an open jaw) that nearest-neighbour matching cannot. Returns the moved points."""
    scale = float(np.sqrt(((moving - moving.mean(0)) ** 2).sum(1).mean()))
    shift = moving.mean(0)
    y, x = (moving - shift) / scale, (fixed - shift) / scale
    m, n, d = len(y), len(x), y.shape[1]
    kernel = np.exp(-((y[:, None] - y[None]) ** 2).sum(-1) / (2.0 * (beta / scale) ** 2))
    w = np.zeros_like(y)
    moved = y.copy()
    sigma2 = ((x[None] - y[:, None]) ** 2).sum() / (d * m * n)
    for _ in range(iterations):
        d2 = ((x[None] - moved[:, None]) ** 2).sum(-1)
        p = np.exp(-d2 / (2.0 * sigma2))
        c = (2.0 * np.pi * sigma2) ** (d / 2) * outliers / (1 - outliers) * m / n
        p /= p.sum(0, keepdims=True) + c
        p1, pt1 = p.sum(1), p.sum(0)
        np_ = p1.sum()
        px = p @ x
        w = np.linalg.solve(p1[:, None] * kernel + smoothness * sigma2 * np.eye(m), px - p1[:, None] * y)
        moved = y + kernel @ w
        previous = sigma2
        sigma2 = max((pt1 @ (x ** 2).sum(1) - 2 * (px * moved).sum() + p1 @ (moved ** 2).sum(1)) / (np_ * d), 1e-10)
        if abs(previous - sigma2) < tolerance:
            break
    return moved * scale + shift


def label_locators(solver: RigSolver, sites: np.ndarray, dots: np.ndarray) -> np.ndarray:
    """Labels from two first guesses, the rig's own site positions and their coherent drift onto the dots
    (see :func:`grow_labels`), merged: where they agree or only one labels a site, it keeps that dot; where they
    disagree, neither. Drift follows an open jaw that the rest positions cannot; on a smile, where most sites
    barely move, the rest positions label more."""
    rest = solver.neutral[sites]
    spacing = marker_spacing(rest)
    guesses = [rest]
    if len(dots) >= 8:
        guesses.append(coherent_point_drift(rest, dots, beta=4.0 * spacing, smoothness=3.0))
    results = [grow_labels(rest, dots, guess) for guess in guesses]
    return _merge_labels(results, len(dots))


def _merge_labels(results: list[np.ndarray], dot_count: int) -> np.ndarray:
    merged = results[0].copy()
    for other in results[1:]:
        conflict = (merged >= 0) & (other >= 0) & (merged != other)
        merged[conflict] = -1
        add = (merged < 0) & (other >= 0) & ~conflict
        merged[add] = other[add]
        dots_used = merged[merged >= 0]
        twice = np.flatnonzero(np.bincount(dots_used, minlength=dot_count) > 1)
        merged[np.isin(merged, twice)] = -1  # one dot given to two sites by the two guesses: to neither
    return merged


DRIFT_WIDTHS = (4.0, 6.0, 8.0)  # coherent drift kernel widths tried, in marker spacings
DRIFT_SMOOTHNESS = (3.0, 1.0)   # and the weights of its smoothness prior (CPD's lambda)


def label_candidates(solver: RigSolver, sites: np.ndarray, dots: np.ndarray) -> list[np.ndarray]:
    """Labellings from several first guesses: the rest positions, the coherent drift at each of
    ``DRIFT_WIDTHS`` and ``DRIFT_SMOOTHNESS``, and :func:`label_locators`' merge of the rest and the first
    drift. Which drift follows a motion depends on the motion and even on where the dots were detected (the
    same expression scanned at two densities can favour different widths), so :func:`choose_labels` picks by
    how well each explains the scan."""
    rest = solver.neutral[sites]
    spacing = marker_spacing(rest)
    results = [grow_labels(rest, dots, rest)]
    if len(dots) >= 8:
        results += [grow_labels(rest, dots, coherent_point_drift(rest, dots, beta=width * spacing,
                                                                 smoothness=smoothness))
                    for smoothness in DRIFT_SMOOTHNESS for width in DRIFT_WIDTHS]
        results.append(_merge_labels(results[:2], len(dots)))
    return results


def unexplained_surface(solver: RigSolver, sites: np.ndarray, dots: np.ndarray, labels: np.ndarray,
                        surface: ScanSurface) -> float:
    """How far the neutral, deformed smoothly so that the labelled sites reach their dots, stays from the
    scan: the mean distance of its face vertices (within 1.5 spacings of a site) to the scan surface, each
    capped at half a spacing. A dot given to the wrong site folds the skin between them away from the scan."""
    return _Explained(solver, sites, surface).score(dots, labels)


class _Explained:
    """:func:`unexplained_surface` for many labellings of one scan: the face and the spacing found once."""

    def __init__(self, solver: RigSolver, sites: np.ndarray, surface: ScanSurface) -> None:
        rest = solver.neutral[sites]
        self.solver, self.sites, self.surface = solver, sites, surface
        spacing = marker_spacing(rest)
        self.cap = 0.5 * spacing
        self.face = cKDTree(rest).query(solver.neutral)[0] < 1.5 * spacing

    def score(self, dots: np.ndarray, labels: np.ndarray) -> float:
        good = labels >= 0
        deformed = self.solver.deform(self.solver.neutral, self.sites[good], dots[labels[good]], weight=3.0)
        distance = self.surface.exact().closest(deformed[self.face])[2]
        return float(np.minimum(distance, self.cap).mean())


def choose_labels(solver: RigSolver, sites: np.ndarray, dots: np.ndarray, surface: ScanSurface,
                  candidates: list[np.ndarray], margin: float = 0.1) -> np.ndarray:
    """Of the candidate labellings whose smooth deformation of the neutral explains the scan about as well as
    the best (:func:`unexplained_surface` within ``margin`` of it), the one that labels the most sites (then
    the best explaining). The score is no count of right labels: a site whose dot moved far, labelled while its
    neighbours are not, bends the smooth deformation off the scan between them (more right labels can score
    worse), and the solve is better off with every right label."""
    explained = _Explained(solver, sites, surface)
    scores = np.array([explained.score(dots, labels) if (labels >= 0).sum() >= 4 else np.inf
                       for labels in candidates])
    near_best = np.flatnonzero(scores <= (1.0 + margin) * scores.min())
    counts = np.array([(candidates[i] >= 0).sum() for i in near_best])
    best = near_best[counts == counts.max()]
    return candidates[int(best[np.argmin(scores[best])])]


def grow_labels(rest: np.ndarray, dots: np.ndarray, guess: np.ndarray, ratio: float = 0.5,
                rounds: int = 200, share: float = 0.3, passes: int = 4) -> np.ndarray:
    """Give each marker site (at ``rest``) its dot (-1 for none), growing from where the prediction is surest.

    The first prediction is ``guess``; each round corrects it by a thin-plate-spline field through what the
    sites labelled so far say, and labels the surest share of the sites whose nearest unused dot is close
    (under a third of the marker spacing) and clearly nearer than the second nearest (``ratio``), or within one
    spacing and nearer still by a wide margin. An open jaw moves its markers by about the marker spacing, so that a site's
    nearest dot is often its neighbour's: labelling from the still parts of the face outwards lets the
    prediction follow the motion before those sites are decided. Then outlier rejection: a label whose dot the
    other labels' field does not predict (leave one out) is dropped, that pairing forbidden, and the growth
    resumed.
    """
    spacing = marker_spacing(rest)
    tight = spacing / 3.0
    labels = -np.ones(len(rest), np.int64)
    if len(dots) < 2:
        return labels
    tree = cKDTree(dots)
    forbidden: set[tuple[int, int]] = set()
    drifted = guess
    for _ in range(passes):
        for _ in range(rounds):
            good = labels >= 0
            if good.sum() >= 4:
                predicted = drifted + _field(rest[good], dots[labels[good]] - drifted[good] + rest[good])(rest)
            else:
                predicted = drifted.copy()
            distance, nearest = tree.query(predicted, k=2)
            used = np.zeros(len(dots), bool)
            used[labels[good]] = True
            near = (distance[:, 0] < tight) & (distance[:, 0] < ratio * distance[:, 1])
            decisive = (distance[:, 0] < spacing) & (distance[:, 0] < 0.6 * ratio * distance[:, 1])
            candidate = (labels < 0) & (near | decisive) & ~used[nearest[:, 0]]
            candidate &= np.array([(i, int(j)) not in forbidden for i, j in enumerate(nearest[:, 0])])
            claimed = np.bincount(nearest[candidate, 0], minlength=len(dots))
            candidate &= claimed[nearest[:, 0]] == 1  # a dot claimed by two sites goes to neither this round
            if not candidate.any():
                break
            confidence = distance[:, 0] / np.maximum(distance[:, 1], 1e-9)
            order = np.flatnonzero(candidate)[np.argsort(confidence[candidate])]
            take = order[: max(1, int(np.ceil(share * len(order))))]
            labels[take] = nearest[take, 0]
        good = np.flatnonzero(labels >= 0)
        bad = _leave_one_out_outliers(rest[good], dots[labels[good]], limit=0.6 * spacing)
        if not bad.any():
            break
        for i in good[bad]:
            forbidden.add((int(i), int(labels[i])))
            labels[i] = -1
    return labels


def assign_free_dots(solver: RigSolver, sites: np.ndarray, dots: np.ndarray, labels: np.ndarray, *,
                     limit: float, margin: float = 0.2) -> np.ndarray:
    """``labels`` with the dots no site holds given to the sites without one: a minimum-cost assignment
    (scipy's ``linear_sum_assignment``) between those dots and where the neutral, deformed smoothly through the
    labelled sites, puts those sites; pairs farther apart than ``limit`` are left out, and so is a pair the
    best assignment without it costs less than ``margin`` times the limit more than (a site whose own dot was
    not found, its neighbour's dot as near as the neighbour: on an open jaw's chin, two sites 3.6 mm apart).

    Growing labels (:func:`grow_labels`) needs a site's dot to be plainly the nearest to its prediction, and
    its field is over the rest positions, where the lips touch: on an open jaw the lower lip moves three
    spacings while the upper lip beside it stays, and no prediction from its neighbours in space is near. The
    deformation follows the mesh, across the mouth's corners and not through its slit, so it puts the lower
    lip's sites within a spacing of their dots, and the
    assignment decides between neighbouring sites by all the free dots at once, not by one ratio test each.
    :func:`choose_labels` keeps it only where it explains the scan about as well."""
    out = labels.copy()
    good = labels >= 0
    free_sites = np.flatnonzero(~good)
    free_dots = np.setdiff1d(np.arange(len(dots)), labels[good])
    if len(free_sites) == 0 or len(free_dots) == 0 or good.sum() < 4:
        return out
    predicted = solver.deform(solver.neutral, sites[good], dots[labels[good]], weight=3.0, keep=False)[
        sites[free_sites]]
    # a pair at the limit or beyond costs the limit: leaving a site without a dot
    cost = np.minimum(np.linalg.norm(predicted[:, None] - dots[free_dots][None], axis=2), limit)
    rows, cols = linear_sum_assignment(cost)
    best = cost[rows, cols].sum()
    for row, col in zip(rows, cols):
        if cost[row, col] >= limit:
            continue
        without = cost.copy()
        without[row, col] = limit
        others = linear_sum_assignment(without)
        if without[others].sum() - best >= margin * limit:
            out[free_sites[row]] = free_dots[col]
    return out


def label_near_aligned(site_points: np.ndarray, dots: np.ndarray, labels: np.ndarray, *, limit: float,
                       ratio: float = 0.25) -> np.ndarray:
    """``labels`` with each unlabelled site given the unused dot at its place on an aligned mesh
    (``site_points``): within ``limit`` of it and nearer than ``ratio`` times the second nearest dot, and
    claimed by no other site. After the texture refinement the mesh is within a fraction of a millimetre of
    the skin, so a dot that no first guess could give a site (an open jaw's chin, two spacings from where the
    rest positions and the drift put it) is plain to see."""
    out = labels.copy()
    free = np.flatnonzero(labels < 0)
    if len(free) == 0 or len(dots) < 2:
        return out
    used = np.zeros(len(dots), bool)
    used[labels[labels >= 0]] = True
    distance, nearest = cKDTree(dots).query(site_points[free], k=2)
    ok = (distance[:, 0] < limit) & (distance[:, 0] < ratio * distance[:, 1]) & ~used[nearest[:, 0]]
    claimed = np.bincount(nearest[ok, 0], minlength=len(dots))
    ok &= claimed[nearest[:, 0]] == 1
    out[free[ok]] = nearest[ok, 0]
    return out


@dataclass
class ScanAlignment:
    """What aligning one scan produced."""

    name: str
    points: np.ndarray                      # base topology in rig space
    scan_to_rig: np.ndarray                 # 4x4 column-vector rigid transform
    result: AlignResult
    locators_rig: np.ndarray                # (D, 3) locators in rig space
    labels: np.ndarray                      # (M,) locator index per marker site, -1 where none
    rigid_fit_sites: np.ndarray             # (M,) sites the rigid fit used
    locator_source: str
    warnings: list[str] = field(default_factory=list)
    texture: TextureRefinement | None = None  # None: not refined by the texture (the neutral, or no texture)
    refused: np.ndarray | None = None       # (M,) sites whose label was refused (unsupported by their neighbours)
    site_residual: np.ndarray | None = None  # (M,) distance of each site to its dot after the solve (nan: none)
    site_offsets: np.ndarray | None = None   # (M, 3) where each site's dot lies from its vertex on the neutral
    camera: ViewRefinement | None = None    # None: not refined by the camera's flow
    shown: np.ndarray | None = None         # (V,) rig vertices with the scan's surface under them (not past its border)
    surface: ScanSurface | None = field(default=None, repr=False)  # the scan at ``scan_to_rig``, for whoever
    # needs it next (the neutral's texture reference); not stored, and None when the transform moved after it


def _refuse(solver: RigSolver, sites: np.ndarray, dots: np.ndarray, labels: np.ndarray, settings: AlignSettings,
            refused: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``labels`` without those :func:`unsupported_labels` refuses (and the sites refused before), and the
    running mask of refused sites. Dots and the neutral's sites in the same (rig) frame."""
    rest = solver.neutral[sites]
    bad = unsupported_labels(solver.site_geodesics(sites), rest, dots, labels,
                             limit=settings.support_limit * marker_spacing(rest))
    refused = refused | bad
    out = labels.copy()
    out[refused] = -1
    return out, refused


def bind_offsets(solver: RigSolver, sites: np.ndarray, dots: np.ndarray, labels: np.ndarray, dot_radius: float
                 ) -> np.ndarray:
    """(M, 3) where each labelled site's dot lies from its vertex, measured on the neutral rig (dots in rig
    space): the dot's closest point on the rig, where the rig's surface is within a dot radius of the dot and
    that point within two of the vertex (a dot painted beside its vertex), else zero (the rig does not match the
    scan there: an expression, or a base mesh not the actor's). Dots are painted by hand and rarely on a
    vertex; a site pulled onto its dot slides the skin around it by that much."""
    offsets = np.zeros((len(sites), 3))
    good = np.flatnonzero(labels >= 0)
    if not len(good):
        return offsets
    tri, bary, distance = solver.neutral_surface.closest(dots[labels[good]])
    on_rig = (solver.neutral[solver.triangles[tri]] * bary[..., None]).sum(1)
    offset = on_rig - solver.neutral[sites[good]]
    ok = (distance < dot_radius) & (np.linalg.norm(offset, axis=1) < 2.0 * dot_radius)
    offsets[good[ok]] = offset[ok]
    return offsets


def _rigid_fit(source: np.ndarray, target: np.ndarray, rigid: np.ndarray, still: float
               ) -> tuple[np.ndarray, np.ndarray]:
    """Procrustes on the sites of rigid anatomy (when at least four are labelled) and the sites within
    ``still`` of where they were; without rigid sites, trimmed Procrustes on the half the expression moved
    least."""
    from facerig_usd.align.rigid import procrustes

    if rigid.sum() < 4:
        return trimmed_procrustes(source, target, keep=0.4)
    # start from the skull's sites, then add every site that the expression left where it was: far from the
    # skull, a fit on a few sites tilts by their noise times the lever arm
    transform, used = procrustes(source[rigid], target[rigid]), rigid
    for _ in range(4):
        residual = np.linalg.norm(apply(transform, source) - target, axis=1)
        used = rigid | (residual < still)
        transform = procrustes(source[used], target[used])
    return transform, used


def align_scan(solver: RigSolver, sites: np.ndarray, site_names: list[str], scan: ScanData, *,
               rigid_sites: np.ndarray | None = None, settings: AlignSettings = AlignSettings(),
               initial: np.ndarray | None = None, layout: TextureLayout | None = None,
               reference: TextureReference | None = None, site_offsets: np.ndarray | None = None,
               measure_offsets: bool = False, eye_contact: EyeContact | None = None,
               lids: np.ndarray | None = None, on_step: Callable[[str], None] | None = None) -> ScanAlignment:
    """Locators, rigid pre-alignment, labels (the free dots then assigned to the free sites,
    :func:`assign_free_dots`), then the SolveForLocators / LockToScan / RelaxMesh loop, then
    (given the rig's texture ``layout`` and the neutral's ``reference``, and a textured scan) the texture
    refinement of :mod:`facerig_usd.align.texture`, the sites still unlabelled labelled from the refined
    mesh (:func:`label_near_aligned`), the loop and the refinement again from there
    (``settings.texture_passes``, and more while each pass labels more sites), the camera's flow where the skin
    slid farther than the rig-UV flow follows (:mod:`facerig_usd.align.views`; with the neutral's pictures in
    ``reference.views``), the skin the neutral's scan does not show (``reference.unseen``) and
    ``settings.unseen_margin`` round it re-solved as rigidly as possible
    (:func:`~facerig_usd.align.deform.as_rigid_as_possible`), and the rigid re-fit.

    ``rigid_sites``: (M,) marker sites on rigid anatomy, for the rigid fit. ``initial``: a scan-to-rig
    transform to start the rigid search from (default: :func:`~facerig_usd.align.rigid.coarse_pose`, for a
    scan in any orientation).
    ``site_offsets`` (M, 3): where each site's dot lies from its vertex on the neutral (the neutral's
    :attr:`ScanAlignment.site_offsets`); ``measure_offsets`` (the neutral): measure them on this scan
    (:func:`bind_offsets`) after posing it by its surface where that fits the rig (the rig is the actor's
    neutral); else none. ``eye_contact``: the skin that slides on the eyeballs (:class:`EyeContact`), kept on
    them by the loop and the refinement. ``lids``: a (V,) mask of the skin over the eyeballs, where the camera's
    targets need not agree with their neighbours' (``settings.camera_lid_share``). ``on_step`` is told the step
    that starts, for progress."""
    step = on_step or (lambda what: None)
    rigid_sites = np.zeros(len(sites), bool) if rigid_sites is None else np.asarray(rigid_sites, bool)
    dot_radius, min_locators, schedule = settings.dot_radius, settings.min_locators, settings.schedule
    step("locators")
    locators = find_locators(scan, dot_radius)
    if len(locators.positions) < min_locators:
        raise FaceRigError(f"scan '{scan.name}': only {len(locators.positions)} locators found "
                           f"(at least {min_locators} needed); check its texture or give marker positions")
    rig_sites = solver.neutral[sites]
    if locators.names:
        index = {name: i for i, name in enumerate(site_names)}
        labels = -np.ones(len(sites), np.int64)
        for j, name in enumerate(locators.names):
            if name in index:
                labels[index[name]] = j
    else:
        # unlabelled dots: the scan's pose found from its surface (a scanner's frame is its own), a rigid ICP
        # of the dots onto the sites from there, labels in that frame, refined after the rigid fit
        if initial is None:
            initial, _ = coarse_pose(scan.points, solver.neutral, solver.neutral_normals)
        labels = label_locators(solver, sites, apply(icp_points(locators.positions, rig_sites, initial=initial),
                                                     locators.positions))
        if (labels >= 0).sum() < min_locators:
            raise FaceRigError(f"scan '{scan.name}': only {(labels >= 0).sum()} of {len(locators.positions)} "
                               f"locators could be matched to the rig's {len(sites)} marker sites")
    good = labels >= 0
    refused = np.zeros(len(sites), bool)
    step("rigid fit and labels")
    measured = measure_offsets
    offsets = np.zeros((len(sites), 3)) if site_offsets is None or measured else np.asarray(site_offsets, float)
    transform, used = _rigid_fit(locators.positions[labels[good]], rig_sites[good] + offsets[good],
                                 rigid_sites[good], still=settings.still_fraction * dot_radius)
    if measured:
        # the dots lie off their vertices by what is to be measured, so the pose comes from the surface where
        # the rig is the scan's shape (the actor's neutral): trimmed point-to-plane ICP, kept when it fits
        correction, fit = surface_pose(apply(transform, scan.points), solver.neutral, solver.neutral_normals)
        if fit < settings.surface_fit_limit * dot_radius:
            transform = correction @ transform
    dots_rig = apply(transform, locators.positions)
    if measured:
        offsets = bind_offsets(solver, sites, dots_rig, labels, dot_radius)
    fitted = np.zeros(len(sites), bool)
    fitted[np.flatnonzero(good)[used]] = True
    surface, surface_transform = ScanSurface(apply(transform, scan.points), scan.triangles), transform
    if not locators.names:
        # relabelled in the rigid frame from several first guesses; the labels of the ICP frame compete too
        labels = choose_labels(solver, sites, dots_rig, surface,
                               [labels] + label_candidates(solver, sites, dots_rig))
        assigned = assign_free_dots(solver, sites, dots_rig, labels, limit=settings.free_dot_limit * marker_spacing(rig_sites))
        if (assigned != labels).any():  # most scans have no free dot near a free site: nothing to score
            labels = choose_labels(solver, sites, dots_rig, surface, [labels, assigned])
    labels, refused = _refuse(solver, sites, dots_rig, labels, settings, refused)
    good = labels >= 0
    if measured:   # the labels may have changed in the rigid frame
        offsets = bind_offsets(solver, sites, dots_rig, labels, dot_radius)
    step("solve loop")
    start = solver.deform(solver.neutral, sites[good], dots_rig[labels[good]] - offsets[good],
                          weight=settings.start_weight)
    result = align_mesh(solver, surface, sites[good], dots_rig[labels[good]], schedule, start=start,
                        offsets=offsets[good], eye_contact=eye_contact)
    points, refinement, camera = result.points, None, None
    if layout is not None and reference is not None and scan.texture is not None and scan.corner_uv is not None:
        limit = settings.relabel_limit * marker_spacing(rig_sites)
        for texture_pass in range(settings.max_texture_passes):
            if texture_pass:
                added = 0
                if not locators.names:
                    before = good.sum()
                    labels = label_near_aligned(points[sites], dots_rig, labels, limit=limit)
                    labels, refused = _refuse(solver, sites, dots_rig, labels, settings, refused)
                    good = labels >= 0
                    added = int(good.sum() - before)
                if texture_pass >= settings.texture_passes and added == 0:
                    break
                # around the refined mesh: its relax keeps the texture's corrections where neither the lock nor
                # the flow reaches (relaxing towards the neutral undoes them)
                result = align_mesh(solver, surface, sites[good], dots_rig[labels[good]], schedule, start=points,
                                    rest=points, offsets=offsets[good], eye_contact=eye_contact)
            step(f"texture pass {texture_pass + 1}")
            targets = dots_rig[labels[good]] - solver.transport(result.points, sites[good], offsets[good])
            points, refinement = refine_with_texture(
                solver, layout, reference, surface, scan.corner_uv, scan.texture, result.points, sites[good],
                targets, max_distance=schedule.lock_distance[-1], weight=settings.flow_weight,
                rounds=settings.flow_rounds, tolerance=settings.flow_tolerance, eye_contact=eye_contact)
        if reference.views:
            step("camera flow")
            targets = dots_rig[labels[good]] - solver.transport(points, sites[good], offsets[good])
            points, camera = refine_with_views(
                solver, reference.views, surface, scan.corner_uv, scan.texture, points, sites[good], targets,
                layout.face_vertices, max_distance=schedule.lock_distance[-1], weight=settings.flow_weight,
                min_correction=settings.camera_min_correction, eye_contact=eye_contact, sliding=lids,
                sliding_share=settings.camera_lid_share)
        if reference.unseen is not None and reference.unseen.any() and settings.unseen_margin >= 0:
            step("unseen skin")
            free = cKDTree(solver.neutral[reference.unseen]).query(
                solver.neutral, distance_upper_bound=settings.unseen_margin)[0] <= settings.unseen_margin
            free[sites] = False
            points = as_rigid_as_possible(solver, points, free, surface, data_weight=settings.unseen_data_weight,
                                          max_distance=2.0 * schedule.lock_distance[-1])
            if eye_contact is not None:
                points = eye_contact.apply(points)
        correction = refit_rigid(points, reference.points, layout.rigid_area & refinement.valid)
        if correction is not None:
            corrected = apply(correction, points)
            refinement.rigid_correction_mm = float(np.linalg.norm(corrected - points, axis=1).max())
            points, transform, dots_rig = corrected, correction @ transform, apply(correction, dots_rig)
    site_residual = np.full(len(sites), np.nan)
    site_residual[good] = np.linalg.norm(
        points[sites[good]] + solver.transport(points, sites[good], offsets[good]) - dots_rig[labels[good]], axis=1)
    warnings = _warnings(scan.name, site_names, good, refused, site_residual, refinement, dot_radius)
    # which of the rig's vertices the scan shows: in the frame the surface was built in
    in_surface = points if transform is surface_transform else \
        apply(surface_transform @ np.linalg.inv(transform), points)
    shown = shown_by_surface(in_surface, surface.exact(), max_distance=schedule.lock_distance[-1],
                             margin=2.0 * schedule.lock_distance[-1])
    return ScanAlignment(scan.name, points, transform, result, dots_rig, labels, fitted,
                         locators.source, warnings, refinement, refused, site_residual, offsets, camera,
                         shown, surface if transform is surface_transform else None)


DRAG_RADIUS_MM = 15.0
"""How far around an unseen vertex the seen skin it is compared with lies (on the rest mesh)."""
DRAG_EXCESS_MM = 3.0
"""How much further than the seen skin beside it an unseen vertex may move before the aligner says so."""


def dragged_unseen(rest: np.ndarray, points: np.ndarray, shown: np.ndarray, *, radius: float,
                   excess: float) -> np.ndarray:
    """(V,) the vertices the scan does not show (``shown`` False: no surface under them, past its border or in a
    hole) that moved from ``rest`` more than ``excess`` further than the mean of the shown vertices within
    ``radius`` of them on the rest mesh: skin the alignment made up, dragged away from what its seen
    neighbours did. Vertices with no shown vertex that near are not judged (the mouth's inside)."""
    motion = np.linalg.norm(np.asarray(points) - np.asarray(rest), axis=1)
    unseen = np.flatnonzero(~shown)
    out = np.zeros(len(rest), bool)
    if not len(unseen) or not shown.any():
        return out
    seen = np.flatnonzero(shown)
    neighbours = cKDTree(rest[seen]).query_ball_point(rest[unseen], r=radius)
    for vertex, near in zip(unseen, neighbours):
        if near:
            out[vertex] = motion[vertex] - motion[seen[near]].mean() > excess
    return out


def _warnings(name: str, site_names: list[str], good: np.ndarray, refused: np.ndarray, site_residual: np.ndarray,
              refinement: TextureRefinement | None, dot_radius: float) -> list[str]:
    """What an aligned scan says about itself that a person should look at: few labels, refused labels, a
    site the solve left far from its dot, a texture flow that holds on little of the face."""
    out = []
    if good.sum() < 0.8 * len(good):
        out.append(f"scan '{name}': {good.sum()} of {len(good)} marker sites have a locator")
    if refused.any():
        names = [site_names[i] for i in np.flatnonzero(refused)]
        out.append(f"scan '{name}': {len(names)} labels refused, their dots far from where their neighbours put "
                   f"them ({', '.join(names[:6])}{', ...' if len(names) > 6 else ''})")
    far = np.flatnonzero(np.nan_to_num(site_residual) > 2.0 * dot_radius)
    if len(far):
        worst = far[np.argmax(site_residual[far])]
        out.append(f"scan '{name}': {len(far)} sites end over two dot radii from their dots (worst "
                   f"{site_names[worst]}, {site_residual[worst]:.2f} mm): a wrong label or a scan the mesh cannot "
                   "reach there")
    if refinement is not None and refinement.valid_fraction < 0.5:
        out.append(f"scan '{name}': the texture flow holds on only {refinement.valid_fraction:.0%} of the face")
    return out
