"""Alignment: each step's contract, exact recovery of a smooth deformation, error against the truth."""
from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from pxr import Usd, UsdGeom, UsdSkel

from facerig_usd.align.locators import (centre_on_surface, dark_texels, detect_dots, dot_texel_map,
                                        expected_dot_texels, lift_to_surface, merge_close)
from facerig_usd.regions.partition import make_regions
from facerig_usd.align.rigid import apply, procrustes, trimmed_procrustes
from facerig_usd.align.scan_align import (assign_free_dots, choose_labels, grow_labels, label_locators,
                                         label_near_aligned, unexplained_surface)
from facerig_usd.align.deform import (RigSolver, ScanSurface, align_mesh, as_rigid_as_possible, lock_to_scan,
                                     pull_to_unexplained, relax_mesh, solve_for_locators, vertex_normals)
from facerig_usd.capture.ingest import ingest
from facerig_usd.cli import main
from facerig_usd.geometry.raster import UVLocator
from facerig_usd.samples.make import make_session
from facerig_usd.validators import validate_stage


def _sheet(n: int = 31, size: float = 60.0) -> tuple[np.ndarray, np.ndarray]:
    """A flat square sheet in the XY plane, triangulated."""
    xs = np.linspace(-size / 2, size / 2, n)
    gx, gy = np.meshgrid(xs, xs)
    points = np.stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)], 1)
    tris = []
    for r in range(n - 1):
        for c in range(n - 1):
            i = r * n + c
            tris += [(i, i + 1, i + n + 1), (i, i + n + 1, i + n)]
    return points, np.asarray(tris)


def _bump(points: np.ndarray) -> np.ndarray:
    return 3.0 * np.exp(-(points[:, 0] ** 2 + points[:, 1] ** 2) / (2 * 15.0 ** 2))


class TestSteps:
    def test_solve_for_locators_reaches_the_locators(self):
        points, tris = _sheet()
        solver = RigSolver(points, tris)
        sites = np.array([0, 480, 960, 200, 700])
        targets = points[sites] + np.array([1.0, -2.0, 0.5])
        moved = solve_for_locators(solver, points, sites, targets, weight=100.0)
        assert np.abs(moved[sites] - targets).max() < 1e-2
        # smooth: a vertex next to a site moves almost as the site does
        assert np.linalg.norm(moved[481] - points[481] - [1.0, -2.0, 0.5]) < 0.2

    def test_lock_to_scan_puts_vertices_on_the_surface(self):
        points, tris = _sheet()
        scan_points, scan_tris = _sheet(61)
        scan_points[:, 2] = 0.7  # a parallel plane 0.7 above
        scan = ScanSurface(scan_points, scan_tris)
        locked_points, locked = lock_to_scan(points, vertex_normals(points, tris), scan, max_distance=1.0)
        assert locked.all()
        np.testing.assert_allclose(locked_points[:, 2], 0.7, atol=1e-9)
        np.testing.assert_allclose(locked_points[:, :2], points[:, :2], atol=1e-9)  # no sliding

    def test_lock_to_scan_rejects_far_and_facing_away(self):
        points, tris = _sheet()
        scan_points, scan_tris = _sheet(61)
        scan_points[:, 2] = np.where(scan_points[:, 0] > 0, 5.0, 0.3)
        far = ScanSurface(scan_points, scan_tris)
        _, locked = lock_to_scan(points, vertex_normals(points, tris), far, max_distance=1.0)
        assert locked[points[:, 0] < -5].all() and not locked[points[:, 0] > 5].any()
        flipped = ScanSurface(np.c_[scan_points[:, :2], np.full(len(scan_points), 0.3)], scan_tris[:, ::-1])
        _, locked = lock_to_scan(points, vertex_normals(points, tris), flipped, max_distance=1.0)
        assert not locked.any()

    def test_unexplained_scan_pulls_only_the_mesh_that_did_not_lock(self):
        """Scan 2 mm in front of the sheet, beyond the lock's reach: it pulls the unlocked half up onto itself,
        along the normal only, and leaves the locked half; scan nearer than ``min_distance``, facing away, or
        behind the sheet pulls nothing."""
        points, tris = _sheet()
        normals = vertex_normals(points, tris)
        scan_points, scan_tris = _sheet(61)
        scan_points[:, 2] = 2.0
        scan = ScanSurface(scan_points, scan_tris)
        locked = points[:, 0] < 0
        pulled = pull_to_unexplained(points, normals, scan, locked, tris, min_distance=1.0, max_distance=4.0)
        free = points[:, 0] > 2.5  # every triangle around them is unlocked
        np.testing.assert_allclose(pulled[free, 2], 2.0, atol=1e-9)
        np.testing.assert_allclose(pulled[:, :2], points[:, :2], atol=1e-9)
        np.testing.assert_array_equal(pulled[locked], points[locked])
        behind = ScanSurface(scan_points * [1.0, 1.0, -1.0], scan_tris)  # 2 mm below, facing up as well
        for near, other in ((3.0, scan), (1.0, ScanSurface(scan_points, scan_tris[:, ::-1])), (1.0, behind)):
            np.testing.assert_array_equal(pull_to_unexplained(points, normals, other, locked, tris,
                                                              min_distance=near, max_distance=4.0), points)

    def test_relax_keeps_the_neutral_and_smooths_a_displacement(self):
        points, tris = _sheet()
        points[:, 2] = _bump(points)  # detail of the neutral's own
        solver = RigSolver(points, tris)
        np.testing.assert_array_equal(relax_mesh(solver, points.copy(), 1.0), points)
        noisy = points + np.random.default_rng(0).normal(0, 0.2, points.shape)
        relaxed = relax_mesh(solver, noisy, 5.0)
        assert np.abs(relaxed - points).mean() < 0.5 * np.abs(noisy - points).mean()
        # around another rest shape (an aligned mesh refined further): that shape's detail is kept, not the
        # neutral's
        detail = np.exp(-((points[:, 0] - 9.0) ** 2 + points[:, 1] ** 2) / (2 * 3.0 ** 2))  # 1 mm, 3 mm wide
        rest = points + np.c_[np.zeros((len(points), 2)), detail]
        np.testing.assert_array_equal(relax_mesh(solver, rest.copy(), 50.0, rest), rest)
        assert np.abs(relax_mesh(solver, rest.copy(), 50.0) - rest).max() > 0.3  # around the neutral it flattens


def test_recovery_of_a_known_smooth_deformation():
    """A translation of a sheet plus a 3 mm bump, from 60 locators and the moved surface. The linear
    bi-Laplacian reproduces the translation exactly; what is left comes from locking along the normals of the
    smooth locator deformation, which the bump tilts: under 1% of the bump."""
    points, tris = _sheet(41, 80.0)
    solver = RigSolver(points, tris)
    move = lambda q: np.c_[q[:, :2] + [1.5, -0.8], _bump(q) + 2.0]  # noqa: E731
    truth = move(points)
    fine, fine_tris = _sheet(321, 100.0)
    sites = np.random.default_rng(1).choice(len(points), 60, replace=False)
    result = align_mesh(solver, ScanSurface(move(fine), fine_tris), sites, truth[sites])
    assert result.converged
    error = np.linalg.norm(result.points - truth, axis=1)
    assert error.max() < 0.03 and error.mean() < 0.005  # mm


def test_recovery_of_a_shear_and_bump():
    """An in-plane shear and stretch plus the bump: away from the sheet's free border (whose one-sided
    Laplacian rows resist affine maps), within 0.1 mm."""
    points, tris = _sheet(41, 80.0)
    solver = RigSolver(points, tris)
    move = lambda q: np.c_[q[:, :2] @ np.array([[1.04, 0.03], [-0.02, 0.97]]).T, _bump(q)]  # noqa: E731
    truth = move(points)
    fine, fine_tris = _sheet(321, 100.0)
    sites = np.random.default_rng(1).choice(len(points), 60, replace=False)
    result = align_mesh(solver, ScanSurface(move(fine), fine_tris), sites, truth[sites])
    inside = np.abs(points[:, :2]).max(1) < 25
    error = np.linalg.norm(result.points - truth, axis=1)[inside]
    assert error.max() < 0.1 and error.mean() < 0.015


def test_skin_that_turns_keeps_its_shape_where_only_its_rim_is_known():
    """A curved patch (a 12 mm cylinder's half, as a lip's band) turned 60 degrees and moved, its rim held where
    it went. The linear bi-Laplacian, for which turning a curved surface is not free, bends the inside off the
    turned shape; as-rigid-as-possible, from there, puts it back where the patch went by its shape alone (the
    scan out of reach); pulled to the scan's closest points as well, it lands between the two, on the scan."""
    points, tris = _sheet(31, 30.0)
    angle = points[:, 0] / 30.0 * np.pi
    neutral = np.c_[12.0 * np.sin(angle), points[:, 1], 12.0 * np.cos(angle)]
    solver = RigSolver(neutral, tris)
    turn = np.radians(60.0)
    rotation = np.array([[1, 0, 0], [0, np.cos(turn), -np.sin(turn)], [0, np.sin(turn), np.cos(turn)]])
    truth = neutral @ rotation.T + [2.0, -3.0, 5.0]
    rim = np.abs(points[:, :2]).max(1) > 11.0
    linear = solver.deform(neutral, np.flatnonzero(rim), truth[rim], 100.0)
    linear_error = np.linalg.norm(linear - truth, axis=1).max()
    assert linear_error > 0.3
    turned = as_rigid_as_possible(solver, linear, ~rim, ScanSurface(truth + [0.0, 0.0, 100.0], tris), iterations=50)
    np.testing.assert_array_equal(turned[rim], linear[rim])
    assert np.linalg.norm(turned - truth, axis=1).max() < 0.01
    scan = ScanSurface(truth, tris)
    pulled = as_rigid_as_possible(solver, linear, ~rim, scan, iterations=50)
    assert np.linalg.norm(pulled - truth, axis=1).max() < 0.7 * linear_error
    assert scan.exact().closest(pulled)[2].max() < 0.02
    assert as_rigid_as_possible(solver, linear, np.zeros(len(neutral), bool), scan) is linear   # nothing free


class TestRigid:
    def test_procrustes_recovers_a_transform(self):
        rng = np.random.default_rng(2)
        source = rng.normal(size=(30, 3)) * 50
        angle = np.radians(7)
        rotation = np.array([[np.cos(angle), 0, np.sin(angle)], [0, 1, 0], [-np.sin(angle), 0, np.cos(angle)]])
        target = source @ rotation.T + [3.0, -2.0, 1.0]
        transform = procrustes(source, target)
        np.testing.assert_allclose(apply(transform, source), target, atol=1e-9)

    def test_trimmed_procrustes_ignores_moved_markers(self):
        rng = np.random.default_rng(3)
        source = rng.normal(size=(40, 3)) * 50
        target = source + [2.0, 0.0, 0.0]
        target[:12] += rng.normal(size=(12, 3)) * 10  # the expression moved these
        transform, kept = trimmed_procrustes(source, target, keep=0.5)
        np.testing.assert_allclose(transform[:3, 3], [2.0, 0.0, 0.0], atol=1e-9)
        assert not kept[:12].any()


def test_labels_follow_a_large_motion():
    """Dots shifted by about the marker spacing in the lower half (an open jaw) still get their own sites."""
    points, tris = _sheet(41, 100.0)
    solver = RigSolver(points, tris)
    sites = np.flatnonzero((np.round(points[:, 0]) % 10 == 0) & (np.round(points[:, 1]) % 10 == 0))
    rest = points[sites]
    drop = np.clip(-rest[:, 1] / 50.0, 0, 1) * 9.0  # up to 9 mm on a 10 mm grid
    dots = rest - np.c_[np.zeros(len(rest)), drop, np.zeros(len(rest))]
    order = np.random.default_rng(4).permutation(len(dots))
    labels = label_locators(solver, sites, dots[order])
    found = labels >= 0
    assert found.mean() > 0.9
    np.testing.assert_array_equal(order[labels[found]], np.flatnonzero(found))


def _mouth_sheet(n: int, size: float = 100.0) -> tuple[np.ndarray, np.ndarray]:
    """The sheet with a mouth: no triangles where -5 < y < 0 and |x| < 30."""
    points, tris = _sheet(n, size)
    centre = points[tris].mean(1)
    mouth = (centre[:, 1] > -5) & (centre[:, 1] < 0) & (np.abs(centre[:, 0]) < 30)
    return points, tris[~mouth]


def _open_jaw():
    """The mouth sheet with the part below the mouth dropped by 9 mm (an open jaw), as a fine scan, and the dots
    of a 10 mm marker grid on it: points, solver, scan, sites, dots."""
    points, tris = _mouth_sheet(41)
    drop = lambda q: np.c_[q[:, 0], q[:, 1] - 9.0 * np.clip(-q[:, 1] / 10.0, 0, 1), q[:, 2]]  # noqa: E731
    fine, fine_tris = _mouth_sheet(321)
    sites = np.flatnonzero((np.round(points[:, 0]) % 10 == 0) & (np.round(points[:, 1]) % 10 == 0))
    return points, RigSolver(points, tris), ScanSurface(drop(fine), fine_tris), sites, drop(points[sites])


def test_labels_that_leave_skin_in_the_open_mouth_explain_the_scan_worse():
    """An open jaw (the sheet below the mouth dropped by 9 mm, on a 10 mm marker grid). The true labels explain
    the scan to within 0.05 mm on average; labels shifted by one row below the mouth (each lower site
    given the dot of the site above it, the classic open-jaw mistake) keep the lower lip where the mouth now
    is, and choose_labels takes the true ones."""
    points, solver, scan, sites, dots = _open_jaw()
    true_labels = np.arange(len(sites))
    index = {tuple(np.round(points[s, :2]).astype(int)): i for i, s in enumerate(sites)}
    shifted = true_labels.copy()
    for i, (x, y) in enumerate(np.round(points[sites, :2]).astype(int)):
        if y < 0:
            shifted[i] = index[(x, y + 10)] if y < -10 else -1
    good = unexplained_surface(solver, sites, dots, true_labels, scan)
    bad = unexplained_surface(solver, sites, dots, shifted, scan)
    assert good < 0.05 and bad > 3 * good
    np.testing.assert_array_equal(choose_labels(solver, sites, dots, scan, [shifted, true_labels]), true_labels)


def test_of_labellings_that_explain_the_scan_alike_the_one_with_more_labels_wins():
    """The open jaw again: the true labels, and the true labels without the lowest row. Both explain the scan to
    within 10% of each other, and the one that labels more sites is chosen, whichever scores lower."""
    points, solver, scan, sites, dots = _open_jaw()
    full = np.arange(len(sites))
    fewer = np.where(np.round(points[sites, 1]) <= -50, -1, full)
    scores = [unexplained_surface(solver, sites, dots, labels, scan) for labels in (fewer, full)]
    assert max(scores) <= 1.1 * min(scores)
    for candidates in ([fewer, full], [full, fewer]):
        np.testing.assert_array_equal(choose_labels(solver, sites, dots, scan, candidates), full)


def test_labels_from_the_aligned_mesh_take_only_plain_unused_dots():
    """After the refinement a site's dot is where the aligned mesh has the site: an unlabelled site gets the
    dot at its place, never a dot another site holds, nor one of two dots alike near, nor one two sites claim."""
    rng = np.random.default_rng(3)
    sites = np.stack(np.meshgrid(np.arange(6.0), np.arange(6.0)), -1).reshape(-1, 2) * 14.0
    sites = np.column_stack([sites, np.zeros(len(sites))])
    order = rng.permutation(len(sites))
    dots = sites[order] + rng.normal(0.0, 0.1, sites.shape)
    truth = np.argsort(order)                                   # the dot of each site
    labels = truth.copy()
    labels[[0, 7, 20]] = -1                                     # plain: their dots are free and alone
    labels[[1, 2]] = -1
    dots[truth[2]] = dots[truth[1]] + [0.2, 0.0, 0.0]           # two sites, one place: the dots sit together
    labels[14] = -1
    labels[15] = truth[14]                                      # site 14's dot is held by site 15
    got = label_near_aligned(sites, dots, labels, limit=1.5)
    np.testing.assert_array_equal(got[[0, 7, 20]], truth[[0, 7, 20]])
    assert got[1] == got[2] == -1
    assert got[14] == -1 and got[15] == truth[14]
    keep = np.setdiff1d(np.arange(len(sites)), [0, 1, 2, 7, 14, 20])
    np.testing.assert_array_equal(got[keep], labels[keep])
    # a site far from every dot (its dot was not detected) stays unlabelled; two sites at one dot get none
    moved = sites.copy()
    moved[7] += [0.0, 0.0, 5.0]
    moved[31] = moved[30] + [0.3, 0.0, 0.0]
    labels[[30, 31]] = -1
    got = label_near_aligned(moved, dots, labels, limit=1.5)
    assert got[7] == got[30] == got[31] == -1
    np.testing.assert_array_equal(got[[0, 20]], truth[[0, 20]])


def _slit_sheet() -> tuple[np.ndarray, np.ndarray]:
    """:func:`_sheet` (2 mm a vertex) cut along y = 0 for |x| < 15: two lips that touch at rest, joined at the
    corners. The lower side's copies of the cut's vertices are appended."""
    points, tris = _sheet()
    cut = np.flatnonzero((np.abs(points[:, 1]) < 1e-9) & (np.abs(points[:, 0]) < 15.0 - 1e-9))
    copies = len(points) + np.arange(len(cut))
    lower = points[tris].mean(1)[:, 1] < 0
    remap = np.arange(len(points))
    remap[cut] = copies
    tris = tris.copy()
    tris[lower] = remap[tris[lower]]
    return np.vstack([points, points[cut]]), tris


def test_free_dots_go_to_the_lower_lip_across_the_mouth():
    """An open jaw: the lower side of a slit moves down 2.5 marker spacings while the upper lip, touching it at
    rest, stays. The lower lip's nearest labelled sites in space are the upper lip's, so neither growing labels
    from the rest positions nor a smooth field over them finds its dots; the assignment by the mesh's
    deformation, which follows the chin across the slit, gives each its own, and a site whose dot is missing
    none, even with a stray dot farther than the limit from it; a dot as near two free sites goes to neither."""
    points, tris = _slit_sheet()
    solver = RigSolver(points, tris)
    x, y = points[:, 0], points[:, 1]
    lips = (np.abs(x % 6.0) < 1e-9) & (np.abs(x) < 13.0)
    upper_lip, lower_lip = lips & (np.abs(y - 2.0) < 1e-9), lips & (np.abs(y + 2.0) < 1e-9)
    on_grid = (np.abs(x % 6.0) < 1e-9) & (np.abs(y % 6.0) < 1e-9) & (np.abs(y) > 1.0)
    on_grid &= ~((np.abs(y) < 7.0) & (np.abs(x) < 15.0))  # the chin's first row 1.7 spacings below the lip
    sites = np.flatnonzero(on_grid | upper_lip | lower_lip)
    spacing = 6.0
    jaw = np.clip((15.0 - np.abs(x)) / 5.0, 0.0, 1.0) * (y < 0)
    moved = points - np.outer(jaw, [0.0, 2.5 * spacing, 0.0])
    dots = moved[sites] + np.random.default_rng(4).normal(0.0, 0.1, (len(sites), 3))
    truth = np.arange(len(sites))
    free = np.flatnonzero(lower_lip[sites])
    assert len(free) == 5
    grown = grow_labels(points[sites], dots, points[sites])
    assert np.all(grown[free] != truth[free])
    labels = truth.copy()
    labels[free] = -1
    np.testing.assert_array_equal(assign_free_dots(solver, sites, dots, labels, limit=spacing), truth)
    missing, others = free[2], free[[0, 1, 3, 4]]
    dots[missing] += [0.0, 0.0, 2.0 * spacing]  # its dot not detected, a stray two limits away
    got = assign_free_dots(solver, sites, dots, labels, limit=spacing)
    assert got[missing] == -1
    np.testing.assert_array_equal(got[others], truth[others])
    # a dot halfway between two free sites, one of whose dots is missing: as near either, so neither gets it
    dots[others[1]] = 0.5 * (moved[sites[others[1]]] + moved[sites[missing]])
    got = assign_free_dots(solver, sites, dots, labels, limit=spacing)
    assert got[others[1]] == got[missing] == -1
    np.testing.assert_array_equal(got[others[[0, 2, 3]]], truth[others[[0, 2, 3]]])


def test_dot_centres_on_the_surface_undo_the_atlas_stretch():
    """Four dots of 1.5 mm painted on a sheet whose atlas stretches along x (u = t^2): the texture's centroids,
    lifted, are off by a few hundredths of a millimetre where the texel density changes across a dot; the
    centres found from the dots' texels in 3D are within 0.02 mm, a fraction of a texel."""
    points, tris = _sheet(61, 60.0)
    corner_uv = np.c_[((points[:, 0] + 30.0) / 60.0) ** 2, (points[:, 1] + 30.0) / 60.0][tris]
    size = 512
    rows, cols = np.indices((size, size))
    texel_uv = np.stack([(cols.ravel() + 0.5) / size, 1.0 - (rows.ravel() + 0.5) / size], 1)
    tri, bary = UVLocator(corner_uv, size).locate(texel_uv)
    texel_points = np.where((tri >= 0)[:, None], (points[tris[np.maximum(tri, 0)]] * bary[..., None]).sum(1), np.nan)
    centres = np.array([[-5.0, 0.0, 0.0], [0.0, 12.0, 0.0], [8.0, -8.0, 0.0], [18.0, 14.0, 0.0]])
    luminance = np.full(len(texel_uv), 0.8)
    for centre in centres:
        luminance[np.linalg.norm(texel_points - centre, axis=1) < 1.5] = 0.1
    texture = np.repeat(luminance.reshape(size, size, 1), 3, 2).astype(np.float32)
    texels = expected_dot_texels(points, tris, corner_uv, size, 1.5)
    dark = dark_texels(texture, dot_texels=texels)
    uv, weights = detect_dots(dark, dot_texels=texels)
    lifted, found = lift_to_surface(uv, points, tris, corner_uv)
    from_texture = merge_close(lifted[found], 1.5, weights[found])
    assert len(from_texture) == 4
    error = lambda found: np.linalg.norm(found[:, None] - centres[None], axis=2).min(1)  # noqa: E731
    assert error(from_texture).max() > 0.03
    on_surface = centre_on_surface(from_texture, dark, points, tris, corner_uv, 1.5)
    assert error(on_surface).max() < min(0.02, error(from_texture).max() / 3)  # a texel: 0.07-0.15 mm


def test_lift_takes_a_dot_centre_in_the_padding_from_its_chart():
    """A centroid just past a chart's border (the padding of a baked texture) is lifted from the nearest point
    of the chart, within ``max_gap``; beyond it, or without it, it is not found."""
    points, tris = _sheet(11, 10.0)
    corner_uv = (0.25 + 0.5 * (points[:, :2] + 5.0) / 10.0)[tris]  # the chart covers u, v in [0.25, 0.75]
    outside = np.array([[0.76, 0.5], [0.5, 0.24], [0.80, 0.5]])
    lifted, found = lift_to_surface(outside, points, tris, corner_uv, max_gap=0.02)
    assert found.tolist() == [True, True, False]
    np.testing.assert_allclose(lifted[:2], [[5.0, 0.0, 0.0], [0.0, -5.0, 0.0]], atol=1e-9)
    assert not lift_to_surface(outside, points, tris, corner_uv)[1].any()


def test_dots_found_where_the_atlas_squeezes_the_skin():
    """A sheet in two charts, the right half's at a quarter of the left's scale (a sixteenth of the texels per
    mm^2): its dots cover under a quarter of the atlas's mean dot, and only the per-block figure
    (:func:`dot_texel_map`) keeps them."""
    points, tris = _sheet(61, 60.0)
    right = points[tris].mean(1)[:, 0] > 0
    corner = points[tris][..., :2] + [0.0, 30.0]
    corner_uv = np.where(right[:, None, None], [0.5, 0.0] + (corner - [0.0, 0.0]) * 0.00375,
                         (corner + [30.0, 0.0]) * 0.015)
    size = 512
    rows, cols = np.indices((size, size))
    texel_uv = np.stack([(cols.ravel() + 0.5) / size, 1.0 - (rows.ravel() + 0.5) / size], 1)
    tri, bary = UVLocator(corner_uv, size).locate(texel_uv)
    texel_points = np.where((tri >= 0)[:, None], (points[tris[np.maximum(tri, 0)]] * bary[..., None]).sum(1), np.nan)
    centres = np.array([[-15.0, -10.0, 0.0], [-15.0, 12.0, 0.0], [15.0, -10.0, 0.0], [15.0, 12.0, 0.0]])
    luminance = np.where(tri >= 0, 0.8, 0.0)
    for centre in centres:
        luminance[np.linalg.norm(texel_points - centre, axis=1) < 2.5] = 0.1
    texture = np.repeat(luminance.reshape(size, size, 1), 3, 2).astype(np.float32)
    texels, local = dot_texel_map(points, tris, corner_uv, size, 2.5)
    assert texels == expected_dot_texels(points, tris, corner_uv, size, 2.5)
    block = lambda uv: local[int((1 - uv[1]) * size) // 32, int(uv[0] * size) // 32]  # noqa: E731
    assert block([0.53, 0.1]) / block([0.2, 0.4]) == pytest.approx(1 / 16, rel=1e-6)
    dark = dark_texels(texture, dot_texels=texels)
    found = lambda uv: lift_to_surface(uv, points, tris, corner_uv)[0]  # noqa: E731
    with_atlas_mean = found(detect_dots(dark, dot_texels=texels)[0])
    with_blocks = found(detect_dots(dark, dot_texels=texels, local_dot_texels=local)[0])
    assert len(with_atlas_mean) == 2 and (with_atlas_mean[:, 0] < 0).all()
    assert len(with_blocks) == 4
    assert np.linalg.norm(with_blocks[:, None] - centres[None], axis=2).min(1).max() < 0.5


def test_regions_are_a_partition_of_unity():
    points, _ = _sheet(41, 100.0)
    sites = np.arange(0, len(points), 37)
    weights, assignment = make_regions(points, points[sites], 8)
    np.testing.assert_allclose(weights.sum(1), 1.0, atol=1e-12)
    assert weights.shape == (len(points), 8) and set(assignment) == set(range(8))


@pytest.fixture(scope="module")
def aligned_actor(tmp_path_factory) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("align")
    make_session(root / "session", scans=3, scan_faces=40_000, texture_size=1024, frames=5, seed=5)
    ingest(root / "session", root / "actor")
    assert main(["align", str(root / "actor")]) == 0
    return root / "session", root / "actor"


def _errors_against_truth(session: Path, actor: Path) -> dict[str, tuple[float, float]]:
    from scipy.spatial import cKDTree

    stage = Usd.Stage.Open(str(actor / "actor.usda"))
    rig = np.asarray(stage.GetPrimAtPath("/Actor/Rig/Head").GetAttribute("points").Get())
    markers = np.array(list(json.loads((session / "rig" / "markers.json").read_text()).values()))
    face = cKDTree(rig[markers]).query(rig)[0] < 15.0  # where the dots are
    out = {}
    for name in ("neutral", "smile", "jawOpen"):
        truth = np.load(session / "truth" / "scans" / f"{name}.npz", allow_pickle=False)
        aligned = np.asarray(stage.GetPrimAtPath(f"/Actor/Aligned/{name}").GetAttribute("points").Get())
        error = np.linalg.norm(aligned - truth["rig_points"], axis=1)[face]
        out[name] = (float(error.mean()), float(np.percentile(error, 95)))
    return out


@pytest.mark.slow
def test_error_against_truth_on_a_procedural_session(aligned_actor):
    for name, (mean, p95) in _errors_against_truth(*aligned_actor).items():
        assert mean < 0.2, name
        assert p95 < 0.5, name


@pytest.mark.slow
def test_texture_refinement_beats_geometry_alone(aligned_actor, tmp_path):
    """The flow of each expression's texture to the neutral's corrects where the skin slid between dots."""
    session, actor = aligned_actor
    copy = _copy(aligned_actor, tmp_path)
    assert main(["align", str(copy), "--no-texture"]) == 0
    refined, geometric = _errors_against_truth(session, actor), _errors_against_truth(session, copy)
    assert refined["neutral"] == geometric["neutral"]  # the neutral is the reference, not refined
    for name in ("smile", "jawOpen"):
        assert refined[name][0] < 0.95 * geometric[name][0], name
        assert refined[name][1] < 0.95 * geometric[name][1], name
    stage = Usd.Stage.Open(str(actor / "actor.usda"))
    smile = stage.GetPrimAtPath("/Actor/Aligned/smile")
    assert smile.GetAttribute("faceRig:alignment:flowApplied").Get() is True
    assert 0.5 < smile.GetAttribute("faceRig:alignment:flowCoverage").Get() <= 1.0
    assert smile.GetAttribute("faceRig:alignment:flowResidual").Get() < 0.5
    # the camera sees the front of the face: a correspondence for a good part of it
    assert 0.3 < smile.GetAttribute("faceRig:alignment:cameraCoverage").Get() <= 1.0
    neutral = stage.GetPrimAtPath("/Actor/Aligned/neutral")
    assert neutral.GetAttribute("faceRig:alignment:flowApplied").Get() is False
    assert neutral.GetAttribute("faceRig:alignment:cameraCorrected").Get() == 0


@pytest.mark.slow
def test_aligned_stage_layers(aligned_actor):
    session, actor = aligned_actor
    stage = Usd.Stage.Open(str(actor / "actor.usda"))
    assert validate_stage(stage) == []
    assert sorted(p.name for p in (actor / "layers" / "align").iterdir()) == ["jawOpen.usda", "neutral.usda",
                                                                               "smile.usda"]
    smile = stage.GetPrimAtPath("/Actor/Aligned/smile")
    assert smile.HasAPI("FaceRigAlignmentAPI")
    assert smile.GetRelationship("faceRig:alignment:sourceScan").GetTargets() == ["/Actor/Capture/smile"]
    assert UsdGeom.PrimvarsAPI(smile).GetPrimvar("residual").GetInterpolation() == UsdGeom.Tokens.vertex
    head = stage.GetPrimAtPath("/Actor/Rig/Head")
    binding = UsdSkel.BindingAPI(head)
    assert list(binding.GetBlendShapesAttr().Get()) == ["jawOpen", "smile"]
    skeleton = UsdSkel.Skeleton(stage.GetPrimAtPath("/Actor/Rig/Skeleton"))
    markers = json.loads((session / "rig" / "markers.json").read_text())
    assert len(skeleton.GetJointsAttr().Get()) == 1 + len(markers)
    shape = stage.GetPrimAtPath("/Actor/Rig/Head/jawOpen")
    offsets = np.asarray(shape.GetAttribute("faceRig:shape:jointOffsets").Get())
    assert offsets.shape == (1 + len(markers), 3)
    assert np.linalg.norm(offsets, axis=1).max() > 10.0  # the jaw joints move


def _copy(aligned_actor, tmp_path: Path) -> Path:
    """A copy of the session and the actor side by side (the actor names the session's files relatively)."""
    session, actor = aligned_actor
    shutil.copytree(session, tmp_path / "session")
    shutil.copytree(actor, tmp_path / "actor")
    return tmp_path / "actor"


@pytest.mark.slow
def test_bad_scans_are_reported_and_the_others_aligned(aligned_actor, tmp_path, capsys):
    copy = _copy(aligned_actor, tmp_path)
    from pxr import Sdf

    layer = Sdf.Layer.FindOrOpen(str(copy / "scans" / "smile.usdc"))
    points = np.asarray(layer.GetAttributeAtPath("/Scan.points").default) * 10.0  # as if in centimetres
    layer.GetAttributeAtPath("/Scan.points").default = points.tolist()
    layer.Save()
    # the neutral's alignment on disk is the texture reference; jawOpen shows that the others are aligned
    assert main(["align", str(copy), "--scans", "smile", "jawOpen"]) == 1
    err = capsys.readouterr().err
    assert "scan 'smile': " in err and "is it in other units?" in err
    assert "error: scan 'jawOpen'" not in err


@pytest.mark.slow
def test_regions_command(aligned_actor, tmp_path):
    copy = _copy(aligned_actor, tmp_path)
    assert main(["regions", str(copy)]) == 2  # the rig has painted regions
    assert main(["regions", str(copy), "--replace"]) == 0
    stage = Usd.Stage.Open(str(copy / "actor.usda"))
    assert validate_stage(stage) == []
    head = stage.GetPrimAtPath("/Actor/Rig/Head")
    names = [n for n in head.GetAppliedSchemas() if n.startswith("FaceRigRegionAPI:")]
    assert names == [f"FaceRigRegionAPI:region{k}" for k in range(8)]


@pytest.mark.slow
def test_scan_without_dots_is_reported(aligned_actor, tmp_path, capsys):
    import OpenImageIO as oiio

    copy = _copy(aligned_actor, tmp_path)
    texture = copy.parent / "session" / "scans" / "jawOpen.png"
    skin = np.full((64, 64, 3), 0.7, np.float32)
    out = oiio.ImageOutput.create(str(texture))
    out.open(str(texture), oiio.ImageSpec(64, 64, 3, oiio.UINT8))
    out.write_image(skin)
    out.close()
    assert main(["align", str(copy), "--scans", "jawOpen"]) == 1
    err = capsys.readouterr().err
    assert "facerig: error: scan 'jawOpen': only 0 locators found (at least 12 needed)" in err


@pytest.mark.slow
def test_non_manifold_scan_is_reported(aligned_actor, tmp_path, capsys):
    from pxr import Sdf

    copy = _copy(aligned_actor, tmp_path)
    layer = Sdf.Layer.FindOrOpen(str(copy / "scans" / "smile.usdc"))
    faces = np.asarray(layer.GetAttributeAtPath("/Scan.faceVertexIndices").default).reshape(-1, 3)
    extra = faces[::20].copy()
    extra[:, 2] = faces[1::20][: len(extra), 2]  # a third face on every 20th face's first edge
    layer.GetAttributeAtPath("/Scan.faceVertexIndices").default = np.concatenate([faces, extra]).ravel().tolist()
    layer.GetAttributeAtPath("/Scan.faceVertexCounts").default = [3] * (len(faces) + len(extra))
    uv_index = np.asarray(layer.GetAttributeAtPath("/Scan.primvars:st:indices").default).reshape(-1, 3)
    layer.GetAttributeAtPath("/Scan.primvars:st:indices").default = np.concatenate(
        [uv_index, uv_index[::20]]).ravel().tolist()
    layer.Save()
    assert main(["align", str(copy), "--scans", "smile"]) == 1
    assert "facerig: error: scan 'smile': non-manifold, " in capsys.readouterr().err


@pytest.mark.slow
def test_scan_uvs_that_do_not_match_its_faces_are_reported(aligned_actor, tmp_path, capsys):
    from pxr import Sdf

    copy = _copy(aligned_actor, tmp_path)
    layer = Sdf.Layer.FindOrOpen(str(copy / "scans" / "smile.usdc"))
    uv_index = list(layer.GetAttributeAtPath("/Scan.primvars:st:indices").default)
    layer.GetAttributeAtPath("/Scan.primvars:st:indices").default = uv_index[:-30]
    layer.Save()
    assert main(["align", str(copy), "--scans", "smile"]) == 1
    assert (f"facerig: error: scan 'smile': primvars:st has {len(uv_index) - 30} faceVarying values for "
            f"{len(uv_index)} face-vertices") in capsys.readouterr().err


@pytest.mark.slow
def test_given_marker_positions_are_used(aligned_actor):
    """A scan without painted dots aligns on the manifest's marker positions, labelled by name."""
    from facerig_usd.actor import ScanData
    from facerig_usd.align.scan_align import align_scan
    from facerig_usd.geometry.mesh import clean_faces, merge_seams, read_mesh

    session, _ = aligned_actor
    rig_points, rig_tris, _, _ = read_mesh(session / "rig" / "base.obj")
    markers = json.loads((session / "rig" / "markers.json").read_text())
    truth = np.load(session / "truth" / "scans" / "smile.npz", allow_pickle=False)
    points, tris = merge_seams(*read_mesh(session / "scans" / "smile.obj")[:2])
    tris = tris[clean_faces(points, tris)]
    order = np.random.default_rng(6).permutation(len(markers))[:100]  # a subset, in another order
    names = [str(truth["marker_names"][i]) for i in order]
    scan = ScanData("smile", points, tris, given_names=names, given_positions=truth["markers_scan"][order])
    result = align_scan(RigSolver(rig_points, rig_tris), np.array(list(markers.values())), list(markers), scan)
    assert result.locator_source == "manifest" and (result.labels >= 0).sum() == 100
    from scipy.spatial import cKDTree

    given_sites = np.array(list(markers.values()))[[list(markers).index(n) for n in names]]
    near = cKDTree(rig_points[given_sites]).query(rig_points)[0] < 10.0  # where the given markers are
    error = np.linalg.norm(result.points - truth["rig_points"], axis=1)[near]
    assert error.mean() < 0.2


@pytest.mark.slow
def test_scans_aligned_side_by_side_come_out_as_one_after_the_other(aligned_actor, tmp_path, capsys):
    """``--jobs 2``: the scans after the neutral in worker processes give the same shapes, bit for bit, as
    ``--jobs 1``; a scan that fails in a worker is reported and the other still aligned."""
    from pxr import Sdf

    serial = _copy(aligned_actor, tmp_path / "serial")
    side_by_side = _copy(aligned_actor, tmp_path / "side_by_side")
    assert main(["align", str(serial), "--scans", "smile", "jawOpen", "-q", "--jobs", "1"]) == 0
    layer = Sdf.Layer.FindOrOpen(str(side_by_side / "scans" / "smile.usdc"))
    points = np.asarray(layer.GetAttributeAtPath("/Scan.points").default) * 10.0  # as if in centimetres
    layer.GetAttributeAtPath("/Scan.points").default = points.tolist()
    layer.Save()
    capsys.readouterr()
    assert main(["align", str(side_by_side), "--scans", "smile", "jawOpen", "-q", "--jobs", "2"]) == 1
    err = capsys.readouterr().err
    assert "scan 'smile': " in err and "is it in other units?" in err
    stages = [Usd.Stage.Open(str(actor / "actor.usda")) for actor in (serial, side_by_side)]
    one, two = (stage.GetPrimAtPath("/Actor/Aligned/jawOpen") for stage in stages)
    np.testing.assert_array_equal(np.asarray(one.GetAttribute("points").Get()),
                                  np.asarray(two.GetAttribute("points").Get()))
    for name in ("faceRig:alignment:cameraCorrected", "faceRig:alignment:labelledSites",
                 "faceRig:alignment:warnings", "faceRig:alignment:siteOffsets"):
        assert one.GetAttribute(name).Get() == two.GetAttribute(name).Get(), name


@pytest.mark.slow
def test_a_script_without_a_main_guard_is_told_to_add_one(aligned_actor, tmp_path):
    """Spawned workers import the calling script again: without a ``__main__`` guard they die as they start, and
    the scans they were given are reported with what to do, not as out of memory."""
    actor = _copy(aligned_actor, tmp_path)
    script = tmp_path / "no_guard.py"
    script.write_text("import json\nfrom facerig_usd.align.stage_tool import align_actor\n"
                      f"results, problems = align_actor({str(actor)!r}, scans=['smile', 'jawOpen'], jobs=2)\n"
                      "print('PROBLEMS', json.dumps(problems))\n")
    run = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=600)
    printed = [line for line in run.stdout.splitlines() if line.startswith("PROBLEMS ")]
    assert len(printed) == 1, run.stdout + run.stderr   # the workers' own runs of the script never got there
    assert sorted(json.loads(printed[0][len("PROBLEMS "):])) == [   # in the order the pool found them dead
        f"scan '{name}': the worker processes died as they started (a script that aligns with jobs over 1 must do "
        'so under `if __name__ == "__main__":`, since each worker imports the script again); align it again with '
        "--jobs 1" for name in ("jawOpen", "smile")]


def test_jobs_by_default_fit_the_cores_the_scans_and_the_memory(monkeypatch):
    import facerig_usd.align.stage_tool as tool

    monkeypatch.setattr(tool, "usable_cores", lambda: 8)
    monkeypatch.setattr(tool, "_available_memory_gb", lambda: None)
    assert [tool.auto_jobs(n) for n in (0, 1, 3, 20)] == [1, 1, 3, 8]
    monkeypatch.setattr(tool, "_available_memory_gb", lambda: 2.5 * tool.JOB_MEMORY_GB)
    assert tool.auto_jobs(20) == 2
    monkeypatch.setattr(tool, "_available_memory_gb", lambda: 0.5)
    assert tool.auto_jobs(20) == 1
