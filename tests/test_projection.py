"""Projection of scan textures into rig UVs and the optical flow on them, against known answers."""
from __future__ import annotations

import cv2
import numpy as np
import trimesh

from conftest import flat_grid
from facerig_usd.align.deform import RigSolver
from facerig_usd.geometry.closest import ScanPoints
from facerig_usd.geometry.flow import dense_flow, flow_targets, high_pass
from facerig_usd.geometry.projection import RigTexels, project_texture, sample_image
from facerig_usd.geometry.raster import UVLocator


def _pores(size: int, seed: int = 0) -> np.ndarray:
    """A skin-like texture: mid tone with sparse dark blobs, two texels across."""
    noise = cv2.GaussianBlur(np.random.default_rng(seed).standard_normal((size, size)).astype(np.float32), (0, 0), 1.0)
    noise /= noise.std()
    tone = 0.6 - 0.3 * np.clip(noise - 1.2, 0, None)
    return np.repeat(tone[..., None], 3, axis=2)


def test_closest_points_find_their_triangle_and_barycentrics():
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=50.0)
    points, triangles = np.asarray(sphere.vertices), np.asarray(sphere.faces)
    rng = np.random.default_rng(1)
    tri = rng.integers(0, len(triangles), 2000)
    bary = rng.dirichlet([2.0, 2.0, 2.0], len(tri))
    on_surface = (points[triangles[tri]] * bary[..., None]).sum(1)
    normal = np.asarray(sphere.face_normals)[tri]
    queries = on_surface + 0.05 * normal
    found, found_bary, distance = ScanPoints(points, triangles).closest(queries)
    assert (found == tri).mean() > 0.99
    assert np.abs(found_bary[found == tri] - bary[found == tri]).max() < 1e-6
    assert np.allclose(distance, 0.05, atol=1e-6)


def test_projection_reads_the_scan_texture_where_the_rig_meets_the_scan():
    # the scan: the rig's sheet with its own atlas (mirrored and shrunk), textured with a pattern known in
    # rig UVs; projected through the sheet itself, the rig-UV pattern must come back
    points, triangles, rig_uv = flat_grid(21, 40.0)
    scan_uv = 0.1 + 0.8 * (1.0 - rig_uv)
    pattern = _pores(256)
    rows, cols = np.mgrid[0:256, 0:256]
    texel_uv = np.stack([(cols + 0.5) / 256, 1.0 - (rows + 0.5) / 256], -1).reshape(-1, 2)
    rig_of_texel = 1.0 - (texel_uv - 0.1) / 0.8
    scan_texture = sample_image(pattern, rig_of_texel).reshape(256, 256, 3)
    texels = RigTexels(rig_uv[triangles], 128)
    colours, hit = project_texture(texels, points, triangles, ScanPoints(points + [0, 0, 0.02], triangles),
                                   scan_uv[triangles], scan_texture, max_distance=0.1)
    assert hit.all()
    expected = sample_image(pattern, np.stack([(texels.cols + 0.5) / 128, 1.0 - (texels.rows + 0.5) / 128], 1))
    inside = (texels.rows > 2) & (texels.rows < 125) & (texels.cols > 2) & (texels.cols < 125)
    assert np.abs(colours - expected)[inside].mean() < 0.01
    _, missed = project_texture(texels, points + [0, 0, 1.0], triangles, ScanPoints(points, triangles),
                                scan_uv[triangles], scan_texture, max_distance=0.5)
    assert not missed.any()


def test_flow_recovers_a_known_subtexel_shift():
    image = _pores(256, seed=3)
    shift = (1.3, -0.7)
    moved = cv2.warpAffine(image, np.float32([[1, 0, shift[0]], [0, 1, shift[1]]]), (256, 256),
                           flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT)
    mask = np.ones((256, 256), bool)
    flow, valid = dense_flow(high_pass(image, mask), high_pass(moved, mask))
    inner = np.zeros_like(valid)
    inner[16:-16, 16:-16] = True
    assert valid[inner].mean() > 0.95
    error = np.linalg.norm(flow[inner & valid] - shift, axis=1)
    assert np.median(error) < 0.1


def test_flow_targets_move_vertices_by_the_flow():
    points, triangles, uv = flat_grid(21, 40.0)
    size = 200
    flow = np.zeros((size, size, 2), np.float32)
    flow[..., 0], flow[..., 1] = 2.0, -1.0             # texels: right and up in the image
    valid = np.ones((size, size), bool)
    vertex_uv = uv.copy()
    targets, ok = flow_targets(flow, valid, vertex_uv, UVLocator(uv[triangles], size), points, triangles)
    inside = (uv > 0.05).all(1) & (uv < 0.95).all(1)
    assert ok[inside].all()
    mm_per_texel = 40.0 / size
    expected = points[inside] + np.array([2.0, 1.0, 0.0]) * mm_per_texel  # image up is +v, +y here
    assert np.abs(targets[inside] - expected).max() < 1e-6  # the flow is sampled in float32
    border = uv[:, 0] > 0.995
    flow[..., 0], flow[..., 1] = 1.0, 0.0                # a texel off the layout: kept on its border
    targets, ok = flow_targets(flow, valid, vertex_uv, UVLocator(uv[triangles], size), points, triangles)
    assert ok[border].all() and np.allclose(targets[border, 0], 40.0)
    flow[..., 0] = 5.0                                   # far off the layout: no target
    _, ok = flow_targets(flow, valid, vertex_uv, UVLocator(uv[triangles], size), points, triangles)
    assert not ok[border].any()


def test_varying_constraint_weights_pull_in_proportion():
    points, triangles, _ = flat_grid(11, 20.0)
    solver = RigSolver(points, triangles)
    sites = np.array([0, 120])
    targets = points[sites] + [0, 0, 1.0]
    strong = solver.deform(points, sites, targets, np.array([10.0, 0.01]), keep=False)
    assert strong[0, 2] > 0.95 and strong[120, 2] < strong[0, 2]


def test_flow_trust_falls_where_the_layout_squashes_the_skin():
    """A 40 x 40 mm sheet whose right half the UVs squash four times across: a texel there spans twice the
    skin (the square root of the area ratio), and its flow targets weigh the sixth power less."""
    from facerig_usd.align.texture import TextureLayout

    xs = np.linspace(0.0, 40.0, 41)
    gx, gy = np.meshgrid(xs, xs)
    points = np.stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)], 1)
    u = np.where(gx <= 20.0, gx / 20.0 * 0.5, 0.5 + (gx - 20.0) / 20.0 * 0.125).ravel()
    uv = np.stack([u * 0.9 + 0.05, (gy / 40.0 * 0.5 + 0.25).ravel()], 1)
    cells = [(r * 41 + c, r * 41 + c + 1, (r + 1) * 41 + c + 1, (r + 1) * 41 + c) for r in range(40) for c in range(40)]
    triangles = np.array([(a, b, c) for a, b, c, _ in cells] + [(a, c, d) for a, _, c, d in cells])
    sites = np.flatnonzero((gx.ravel() % 10 == 0) & (gy.ravel() % 10 == 0))
    layout = TextureLayout.build(points, triangles, uv[triangles], sites, np.zeros(len(sites), bool), size=256)
    left, right = (gx.ravel() < 18) & (gx.ravel() > 2), gx.ravel() > 22
    # u: 0.45 of the texture over 20 mm on the left; v: 0.5 over 40 mm
    np.testing.assert_allclose(layout.texel_mm[left], np.sqrt(20 / (0.45 * 256) * 40 / (0.5 * 256)), rtol=1e-6)
    np.testing.assert_allclose(layout.texel_mm[right] / layout.texel_mm[left].mean(), 2.0, rtol=1e-6)
    trust = layout.flow_trust()
    assert trust[left].min() == 1.0
    median = np.median(layout.texel_mm[layout.face_vertices])
    np.testing.assert_allclose(trust[right], (median / layout.texel_mm[right]) ** 6, rtol=1e-9)
    assert trust[right].max() < 0.2  # the median lies between the halves (1.5 left texels): 0.75^6
