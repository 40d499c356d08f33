"""The camera's flow (facerig_usd.align.views): pictures of a textured scan, and skin that slid, against known
answers."""
from __future__ import annotations

import cv2
import numpy as np

from conftest import flat_grid
from facerig_usd.align.deform import RigSolver, ScanSurface
from facerig_usd.align.views import (PIXEL_TEXELS, VIEW_TILT, ViewCamera, refine_with_views, render_view,
                                     view_directions, view_reference, view_references, view_targets)

SIZE = 40.0          # mm, the sheet's side
TEXELS = 256         # its texture: 0.16 mm a texel


def _pores(size: int, seed: int = 0) -> np.ndarray:
    noise = cv2.GaussianBlur(np.random.default_rng(seed).standard_normal((size, size)).astype(np.float32), (0, 0), 1.2)
    noise /= noise.std()
    return np.repeat((0.6 - 0.3 * np.clip(noise - 1.0, 0, None))[..., None], 3, axis=2)


def _sheet(slide: tuple[float, float] = (0.0, 0.0)):
    """A dense textured sheet (the scan) whose skin slid by ``slide`` mm: the point p shows the skin that lay at
    p - slide, so the texture is read at the UV of p - slide."""
    points, triangles, uv = flat_grid(161, SIZE)
    corner_uv = (uv - np.asarray(slide) / SIZE)[triangles]
    return ScanSurface(points, triangles), corner_uv


def _rig():
    points, triangles, _ = flat_grid(21, SIZE)
    return points, triangles


def test_the_camera_sees_the_sheet_where_it_is():
    scan, corner_uv = _sheet()
    texture = _pores(TEXELS)
    camera = ViewCamera.facing(scan.points, np.tile([0.0, 0.0, 1.0], (len(scan.points), 1)), pixel=0.1, margin=0.0)
    assert camera.shape == (400, 400) and np.isclose(camera.pixel, 0.1)
    view = render_view(camera, scan.points, scan.triangles, corner_uv, texture)
    assert view.good[2:-2, 2:-2].all()
    shown = view.position[view.good]
    assert np.abs(shown[:, 2]).max() < 1e-9
    # pixel (row, col)'s ray meets the sheet at the pixel's centre
    rows, cols = np.nonzero(view.good)
    expected = camera.origin + (cols[:, None] + 0.5) * 0.1 * camera.right - (rows[:, None] + 0.5) * 0.1 * camera.up
    assert np.abs(shown[:, :2] - expected[:, :2]).max() < 1e-6


def test_the_z_buffer_agrees_with_a_ray_tracer():
    # a bumpy closed head-sized ball, seen from an oblique camera: its back and its bumps hide skin, so each
    # pixel must show the nearest surface, as trimesh's ray-cast finds it
    import trimesh

    ball = trimesh.creation.icosphere(subdivisions=5, radius=60.0)
    direction = ball.vertices / np.linalg.norm(ball.vertices, axis=1, keepdims=True)
    bumps = 4.0 * np.sin(ball.vertices[:, 0] / 7.0) * np.cos(ball.vertices[:, 1] / 5.0)
    points = ball.vertices + bumps[:, None] * direction
    triangles = np.asarray(ball.faces)
    forward = np.array([0.3, -0.2, 1.0]) / np.linalg.norm([0.3, -0.2, 1.0])
    camera = ViewCamera.facing(points, np.tile(forward, (len(points), 1)), pixel=0.6, margin=2.0)
    corner_uv = np.zeros((len(triangles), 3, 2))
    view = render_view(camera, points, triangles, corner_uv, np.full((4, 4, 3), 0.5))
    rows, cols = camera.shape
    col, row = np.meshgrid(np.arange(cols) + 0.5, np.arange(rows) + 0.5)
    origins = (camera.origin + (col.ravel() * camera.pixel)[:, None] * camera.right
               - (row.ravel() * camera.pixel)[:, None] * camera.up)
    mesh = trimesh.Trimesh(points, triangles, process=False)
    location, ray, _ = mesh.ray.intersects_location(origins, np.tile(-forward, (len(origins), 1)),
                                                    multiple_hits=False)
    traced = np.full((rows * cols, 3), np.nan)
    traced[ray] = location
    seen = np.isfinite(view.position.reshape(-1, 3)[:, 0])
    assert seen.sum() > 0.5 * rows * cols
    # the outline may differ by a pixel's grazing edge; nowhere else
    assert (seen != np.isfinite(traced[:, 0])).sum() < 0.002 * seen.sum()
    both = seen & np.isfinite(traced[:, 0])
    assert np.abs(view.position.reshape(-1, 3)[both] - traced[both]).max() < 1e-6


def test_the_cameras_round_the_front_one_are_turned_alike_and_evenly():
    forward = np.array([0.2, -0.1, 1.0])
    directions = np.array(view_directions(forward, around=4))
    assert directions.shape == (5, 3)
    np.testing.assert_allclose(np.linalg.norm(directions, axis=1), 1.0)
    np.testing.assert_allclose(directions[0], forward / np.linalg.norm(forward))
    np.testing.assert_allclose(np.degrees(np.arccos(directions[1:] @ directions[0])), VIEW_TILT)
    # evenly round: opposite cameras' sideways parts cancel, neighbours' are at right angles
    side = directions[1:] - np.outer(directions[1:] @ directions[0], directions[0])
    np.testing.assert_allclose(side.sum(0), 0.0, atol=1e-12)
    np.testing.assert_allclose(side[0] @ side[1], 0.0, atol=1e-12)
    assert len(view_directions(forward, around=0)) == 1


def test_a_depth_edge_is_not_trusted():
    # two sheets, one 5 mm in front of the other's left half: along the front sheet's border the picture jumps
    points, triangles, uv = flat_grid(81, SIZE)
    front = points[:, 0] <= SIZE / 2
    near = points.copy()
    near[:, 2] = 5.0
    front_tris = triangles[front[triangles].all(1)]
    both = np.concatenate([points, near[front]])
    index = -np.ones(len(points), int)
    index[front] = len(points) + np.arange(front.sum())
    tris = np.concatenate([triangles, index[front_tris]])
    corner_uv = np.concatenate([uv[triangles], uv[front_tris]])
    camera = ViewCamera.facing(points, np.tile([0.0, 0.0, 1.0], (len(points), 1)), pixel=0.25, margin=0.0)
    view = render_view(camera, both, tris, corner_uv, _pores(256))
    x = view.position[..., 0]
    border = np.abs(np.nan_to_num(x, nan=-1.0) - SIZE / 2) < 0.3
    assert not view.good[border].any()
    assert view.good[np.abs(np.nan_to_num(x, nan=-1.0) - SIZE / 2) > 1.0].mean() > 0.95


def test_slid_skin_gets_its_targets():
    slide = np.array([1.2, -0.7, 0.0])
    rig, triangles = _rig()
    texture = _pores(TEXELS)
    neutral, neutral_uv = _sheet()
    face = np.arange(len(rig))
    reference = view_reference(rig, triangles, face, neutral, neutral_uv, texture, max_distance=0.5)
    assert np.isclose(reference.camera.pixel, PIXEL_TEXELS * SIZE / TEXELS)
    moved, moved_uv = _sheet(tuple(slide[:2]))
    picture = render_view(reference.camera, moved.points, moved.triangles, moved_uv, texture)
    inner = np.all(np.abs(rig[:, :2] - SIZE / 2) < SIZE / 2 - 4.0, axis=1)
    # the flow starts from where the mesh has the skin: from a mesh 0.36 mm (6 pixels) off the truth it holds
    # nearly everywhere; from one that did not move at all (24 pixels off) on over half the sheet; and where it
    # holds, it is right to a small fraction of a pixel
    for current, coverage in ((rig + slide + [0.3, -0.2, 0.0], 0.9), (rig, 0.5)):
        targets, valid, held = view_targets(reference, picture, current)
        assert valid[inner].mean() > coverage and held > coverage
        error = np.linalg.norm(targets[valid & inner] - (rig[valid & inner] + slide), axis=1)
        assert np.median(error) < 0.1 * reference.camera.pixel and error.max() < 0.5 * reference.camera.pixel


def test_a_patch_that_slid_keeps_its_targets_where_the_skin_may_slide():
    # the scan did not change, but the mesh has a small patch (9 vertices, a lid dragged up by the brows' dots)
    # 0.7 mm (6 pixels) off: the camera's targets for it are right, and its flow holds, but its nearest targets
    # lie mostly outside it and ask for no correction, so the neighbour check refuses most of it, unless the
    # patch is skin that may slide (the eyelids on the globe)
    rig, triangles = _rig()
    texture = _pores(TEXELS)
    neutral, neutral_uv = _sheet()
    reference = view_reference(rig, triangles, np.arange(len(rig)), neutral, neutral_uv, texture, max_distance=0.5)
    picture = render_view(reference.camera, neutral.points, neutral.triangles, neutral_uv, texture)
    patch = np.linalg.norm(rig - [SIZE / 2, SIZE / 2, 0.0], axis=1) < 3.0
    assert patch.sum() == 9
    current = np.where(patch[:, None], rig - [0.0, 0.7, 0.0], rig)
    _, checked, _ = view_targets(reference, picture, current)
    targets, sliding, _ = view_targets(reference, picture, current, sliding=patch)
    assert checked[patch].sum() <= 5 and sliding[patch].all()
    assert np.array_equal(sliding[~patch], checked[~patch])
    assert np.linalg.norm(targets[sliding] - rig[sliding], axis=1).max() < 0.1 * reference.camera.pixel
    # a share of held pixels above one keeps nothing more
    assert np.array_equal(view_targets(reference, picture, current, sliding=patch, sliding_share=1.01)[1], checked)


def test_the_refinement_moves_the_mesh_with_the_skin():
    slide = np.array([0.9, 0.5, 0.0])
    rig, triangles = _rig()
    texture = _pores(TEXELS)
    neutral, neutral_uv = _sheet()
    reference = view_reference(rig, triangles, np.arange(len(rig)), neutral, neutral_uv, texture, max_distance=0.5)
    moved, moved_uv = _sheet(tuple(slide[:2]))
    solver = RigSolver(rig, triangles)
    corner = np.array([0])
    points, report = refine_with_views(solver, [reference], moved, moved_uv, texture, rig, corner, rig[corner] + slide,
                                       np.arange(len(rig)), max_distance=0.5, min_correction=0.0)
    inner = np.all(np.abs(rig[:, :2] - SIZE / 2) < SIZE / 2 - 4.0, axis=1)
    assert np.linalg.norm(points[inner] - (rig[inner] + slide), axis=1).max() < 0.1
    assert report.valid_fraction > 0.8 and abs(report.moved_mm - np.linalg.norm(slide)) < 0.05


def test_cameras_round_the_front_one_agree_with_it():
    # the sheet seen by the front camera and four turned 35 degrees from it: each vertex takes the target of the
    # camera it faces most, and every camera's is right
    slide = np.array([0.9, 0.5, 0.0])
    rig, triangles = _rig()
    texture = _pores(TEXELS)
    neutral, neutral_uv = _sheet()
    references = view_references(rig, triangles, np.arange(len(rig)), neutral, neutral_uv, texture,
                                 max_distance=0.5, around=4)
    assert len(references) == 5
    moved, moved_uv = _sheet(tuple(slide[:2]))
    solver = RigSolver(rig, triangles)
    inner = np.all(np.abs(rig[:, :2] - SIZE / 2) < SIZE / 2 - 4.0, axis=1)
    for reference in references[1:]:
        picture = render_view(reference.camera, moved.points, moved.triangles, moved_uv, texture)
        targets, valid, _ = view_targets(reference, picture, rig, solver=solver)
        assert valid[inner].mean() > 0.8
        assert np.linalg.norm(targets[valid & inner] - (rig[valid & inner] + slide), axis=1).max() < 0.1
    corner = np.array([0])
    points, report = refine_with_views(solver, references, moved, moved_uv, texture, rig, corner,
                                       rig[corner] + slide, np.arange(len(rig)), max_distance=0.5,
                                       min_correction=0.0)
    assert np.linalg.norm(points[inner] - (rig[inner] + slide), axis=1).max() < 0.1
    assert report.valid_fraction > 0.8
