"""The maps stage's algorithms against known answers: tangent frames and normal maps, ambient occlusion, SH-AO,
de-lighting, curvature, and one tile baked from a scan that is the rig's own surface."""
from __future__ import annotations

import numpy as np
import pytest
import trimesh

from conftest import flat_grid
from facerig_usd.geometry.tangents import bake_tangent_normals, surface_gradient, tangent_frames, tangent_slopes
from facerig_usd.maps.bake import MapSettings, ScanSurfaceMaps, bake_tile, crop_window, decode_texture
from facerig_usd.geometry.curvature import mean_curvature
from facerig_usd.maps.delight import delight, fit_irradiance, match_exposure
from facerig_usd.maps.detail import blend_slopes, fit_detail_gain, ring_difference
from facerig_usd.maps.occlusion import Occluder, ambient_occlusion, sh_occlusion
from facerig_usd.maps.sh import irradiance, sh_basis, sphere_directions


def _sphere_uv(radius: float = 20.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A UV sphere (latitude-longitude UVs, seam at u = 0/1), vertices split on the seam."""
    rows, cols = 24, 48
    theta = np.linspace(0.05, np.pi - 0.05, rows)
    phi = np.linspace(0.0, 2 * np.pi, cols + 1)
    t, p = np.meshgrid(theta, phi, indexing="ij")
    points = radius * np.stack([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)], -1).reshape(-1, 3)
    uv = np.stack([p / (2 * np.pi), 1.0 - t / np.pi], -1).reshape(-1, 2)
    w = cols + 1
    r, c = np.meshgrid(np.arange(rows - 1), np.arange(cols), indexing="ij")
    a = (r * w + c).ravel()
    triangles = np.concatenate([np.stack([a, a + w, a + w + 1], 1), np.stack([a, a + w + 1, a + 1], 1)])
    return points, triangles, uv


# --- tangent frames and normal maps (MikkTSpace convention) ---------------------------------------------------

def test_tangent_frame_of_a_plane_follows_its_uv_axes_and_mirrors_with_them():
    points, triangles, uv = flat_grid(6, 10.0)
    frames = tangent_frames(points, triangles, uv[triangles])
    tri = np.arange(len(triangles))
    bary = np.full((len(tri), 3), 1 / 3)
    n, t, b = frames.at(tri, bary)
    np.testing.assert_allclose(t / np.linalg.norm(t, axis=1, keepdims=True), [[1, 0, 0]] * len(tri), atol=1e-9)
    np.testing.assert_allclose(b, [[0, 1, 0]] * len(tri), atol=1e-9)
    np.testing.assert_allclose(n, [[0, 0, 1]] * len(tri), atol=1e-9)
    mirrored = uv.copy()
    mirrored[:, 1] = 1.0 - mirrored[:, 1]           # v runs down: the bitangent must flip, the tangent not
    _, t2, b2 = tangent_frames(points, triangles, mirrored[triangles]).at(tri, bary)
    np.testing.assert_allclose(t2 / np.linalg.norm(t2, axis=1, keepdims=True), [[1, 0, 0]] * len(tri), atol=1e-9)
    np.testing.assert_allclose(b2, [[0, -1, 0]] * len(tri), atol=1e-9)


def test_baked_normals_decode_back_as_a_mikktspace_shader_does():
    points, triangles, uv = _sphere_uv()
    frames = tangent_frames(points, triangles, uv[triangles])
    rng = np.random.default_rng(0)
    tri = rng.integers(0, len(triangles), 500)
    bary = rng.dirichlet([1, 1, 1], len(tri))
    n, t, b = frames.at(tri, bary)
    unit = n / np.linalg.norm(n, axis=1, keepdims=True)
    detail = unit + 0.3 * rng.standard_normal((len(tri), 3))
    detail -= np.minimum((detail * unit).sum(1, keepdims=True) - 0.2, 0) * unit   # keep them facing out
    detail /= np.linalg.norm(detail, axis=1, keepdims=True)
    local = bake_tangent_normals(frames, tri, bary, detail)
    decoded = local[:, :1] * t + local[:, 1:2] * b + local[:, 2:] * n
    decoded /= np.linalg.norm(decoded, axis=1, keepdims=True)
    np.testing.assert_allclose(decoded, detail, atol=1e-9)
    # the base normal itself is (0, 0, 1) up to the interpolated frame's skew (tangent nearly orthogonal)
    flat = bake_tangent_normals(frames, tri, bary, unit)
    assert np.degrees(np.arccos(np.clip(flat[:, 2], -1, 1))).max() < 1.0


def test_surface_gradient_of_a_linear_height_on_a_plane():
    points, triangles, uv = flat_grid(6, 10.0)        # u = x / 10, v = y / 10
    tri = np.arange(len(triangles))
    gradient = surface_gradient(points, triangles, uv[triangles], tri, np.tile([[2.0, -3.0]], (len(tri), 1)))
    np.testing.assert_allclose(gradient, [[0.2, -0.3, 0.0]] * len(tri), atol=1e-12)


# --- occlusion -------------------------------------------------------------------------------------------------

def test_ambient_occlusion_of_an_open_plane_is_one_and_of_a_cup_its_analytic_value():
    points, triangles, _ = flat_grid(21, 200.0)
    plane = Occluder(points - [100, 100, 0], triangles)
    queries = np.array([[0.0, 0.0, 0.0], [30.0, -20.0, 0.0]])
    np.testing.assert_array_equal(ambient_occlusion(plane, queries, [[0, 0, 1.0]] * 2), [1.0, 1.0])
    # a point at the bottom of an open cylinder (radius R, height H) sees the sky through a cone of half-angle
    # atan(R / H): its cosine-weighted share of the hemisphere is sin^2 = R^2 / (R^2 + H^2)
    radius, height = 10.0, 20.0
    cup = trimesh.creation.cylinder(radius=radius, height=height, sections=256)
    cup.apply_translation([0, 0, height / 2])
    open_top = ~((cup.triangles_center[:, 2] > height - 1e-6) & (cup.face_normals[:, 2] > 0.9))
    occluder = Occluder(cup.vertices, cup.faces[open_top])
    ao = ambient_occlusion(occluder, np.array([[0.0, 0.0, 0.0]]), np.array([[0.0, 0.0, 1.0]]), rays=4096)
    assert ao[0] == pytest.approx(radius ** 2 / (radius ** 2 + height ** 2), abs=0.005)
    # occluders beyond the distance limit do not count
    far = ambient_occlusion(occluder, np.array([[0.0, 0.0, 0.0]]), np.array([[0.0, 0.0, 1.0]]), rays=1024,
                            max_distance=5.0)
    assert far[0] == 1.0


def test_sh_occlusion_of_a_plane_is_the_hemisphere():
    points, triangles, _ = flat_grid(11, 200.0)
    coefficients = sh_occlusion(Occluder(points - [100, 100, 0], triangles), np.zeros((1, 3)), np.array([[0, 0, 1.0]]),
                                rays=512)[0]
    # integral over the upper hemisphere of Y00 = 2 pi * 0.282095, of Y10 (z) = pi * 0.488603, the rest 0
    expected = np.zeros(9)
    expected[0], expected[2] = 2 * np.pi * 0.282095, np.pi * 0.488603
    np.testing.assert_allclose(coefficients, expected, atol=0.02)


def test_sh_basis_is_orthonormal():
    directions = sphere_directions(20000)
    basis = sh_basis(directions)
    gram = basis.T @ basis * (4 * np.pi / len(directions))
    np.testing.assert_allclose(gram, np.eye(9), atol=5e-3)


# --- de-lighting -----------------------------------------------------------------------------------------------

def test_delighting_a_texture_lit_by_a_known_sh_light_gives_back_the_albedo():
    rng = np.random.default_rng(4)
    normals = rng.standard_normal((20000, 3))
    normals[:, 2] = np.abs(normals[:, 2]) + 0.3     # a face seen from the front: normals in the front half
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    albedo = np.array([0.6, 0.42, 0.33]) * (1 + 0.08 * rng.standard_normal((len(normals), 1)))
    albedo[:500] *= 0.2                             # painted dots: dark, and no lighting to fit
    light = np.zeros((9, 3))
    light[0], light[1], light[2], light[3], light[6] = [0.5, 0.45, 0.4], 0.1, 0.25, -0.15, 0.05
    lit = albedo * irradiance(light, normals)
    coefficients = fit_irradiance(lit, normals)
    flat = delight(lit, normals, coefficients)
    # back to the albedo up to one constant per channel (exposure): the ratio is flat across the normals
    ratio = flat[500:] / albedo[500:]
    assert (ratio.std(0) / ratio.mean(0)).max() < 0.01
    before = lit[500:] / albedo[500:]
    assert (before.std(0) / before.mean(0)).min() > 0.1
    matched, gains = match_exposure(flat, albedo, np.ones(len(albedo), bool))
    np.testing.assert_allclose(matched[500:], albedo[500:], rtol=0.03)


def test_srgb_decoding_is_colour_sciences():
    values = np.array([[[0.0, 0.04045, 0.5], [1.0, 0.2, 0.9]]], np.float32)
    decoded = decode_texture(values, "srgb")
    expected = np.where(values <= 0.04045, values / 12.92, ((values + 0.055) / 1.055) ** 2.4)
    np.testing.assert_allclose(decoded, expected, rtol=1e-5, atol=1e-7)
    np.testing.assert_array_equal(decode_texture(values, "linear"), values)


# --- curvature -------------------------------------------------------------------------------------------------

def test_mean_curvature_of_a_sphere_is_one_over_its_radius():
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=12.5)
    h = mean_curvature(sphere.vertices, sphere.faces)
    np.testing.assert_allclose(h, 1 / 12.5, rtol=0.02)
    points, triangles, _ = flat_grid(11, 10.0)
    assert np.abs(mean_curvature(points, triangles)).max() < 1e-12


# --- one tile baked ---------------------------------------------------------------------------------------------

def _dome(n: int = 41) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    points, triangles, uv = flat_grid(n, 60.0)
    r2 = ((points[:, :2] - 30.0) ** 2).sum(1)
    points[:, 2] = 8.0 * np.exp(-r2 / 400.0)        # a smooth bump: curved, unoccluded from above mostly
    return points, triangles, uv


def test_a_detail_free_scan_bakes_a_flat_normal_map_and_its_texture_back():
    rig, rig_triangles, rig_uv = _dome(31)
    # the scan: the same surface, finer and with an atlas of its own (the rig UVs mirrored)
    scan_points, scan_triangles, scan_grid_uv = _dome(121)
    scan_uv = 1.0 - scan_grid_uv
    size = 128
    rows, cols = np.mgrid[0:256, 0:256]
    texel_uv = np.stack([(cols + 0.5) / 256, 1.0 - (rows + 0.5) / 256], -1)
    pattern = (0.3 + 0.4 * (np.sin(texel_uv[..., 0] * 25) * np.cos(texel_uv[..., 1] * 17) > 0)).astype(np.float32)
    scan_texture = np.repeat(pattern[::-1, ::-1, None], 3, axis=2)   # the pattern, in the scan's mirrored atlas
    surface = ScanSurfaceMaps(scan_points, scan_triangles, scan_uv[scan_triangles], scan_texture)
    settings = MapSettings(size=size, crop_size=64, ao_size=32, ao_rays=16, delight=False, normal_smoothing=0)
    maps = bake_tile(1001, rig_uv[rig_triangles], np.arange(len(rig_triangles)), rig, rig_triangles, surface,
                     settings)
    inner = np.zeros((size, size), bool)
    inner[8:-8, 8:-8] = True
    inner &= maps.layout
    assert maps.coverage[inner].all()
    angle = np.degrees(np.arccos(np.clip(maps.normal[inner][:, 2], -1, 1)))
    assert angle.mean() < 0.5 and angle.max() < 2.0
    expected = pattern[::2, ::2]                                     # the rig's own layout, at 128 texels
    edges = np.abs(np.gradient(expected)[0]) + np.abs(np.gradient(expected)[1]) > 0
    assert np.abs(maps.diffuse[..., 0] - expected)[inner & ~edges].mean() < 0.01
    assert (maps.ao[inner] > 0.9).all()
    assert np.abs(maps.curvature[inner]).max() < 0.2


def test_tangent_slopes_tilt_a_normal_as_the_exact_bake_does():
    """A height's UV gradient through the per-triangle slope map gives the tangent-space normal that the
    surface gradient baked through the interpolated MikkTSpace frame gives, up to the frame's turn across
    a triangle (a coarse UV sphere: about 4 degrees a triangle), a few percent of the tilt."""
    points, triangles, uv = _sphere_uv()
    corner_uv = uv[triangles]
    frames = tangent_frames(points, triangles, corner_uv)
    rng = np.random.default_rng(3)
    tri = rng.integers(0, len(triangles), 400)
    bary = rng.dirichlet([4, 4, 4], len(tri))
    gradient_uv = rng.normal(0, 4.0, (len(tri), 2))               # height per UV unit: tilts of a few degrees
    n, _, _ = frames.at(tri, bary)
    unit = n / np.linalg.norm(n, axis=1, keepdims=True)
    exact = bake_tangent_normals(frames, tri, bary, unit - surface_gradient(points, triangles, corner_uv, tri,
                                                                            gradient_uv))
    flat = bake_tangent_normals(frames, tri, bary, unit)
    slopes = np.einsum("nij,nj->ni", tangent_slopes(points, triangles, corner_uv)[tri], gradient_uv)
    ours = blend_slopes(flat, slopes)
    tilt = np.degrees(np.arccos(np.clip((exact * flat).sum(1), -1, 1)))
    error = np.degrees(np.arccos(np.clip((exact * ours).sum(1), -1, 1)))
    assert tilt.mean() > 2.0
    assert error.mean() < 0.08 * tilt.mean() and error.max() < 0.5 * tilt.max()


def _pores(points: np.ndarray, rng: np.random.Generator, area: float, per_mm2: float = 0.5,
           sigma: float = 0.3) -> tuple[np.ndarray, np.ndarray]:
    """Pore centres on a square of side ``area`` mm, and the pore field at ``points``."""
    centres = rng.random((int(per_mm2 * area * area), 2)) * area
    return centres, _pore_field(centres, points, sigma)


def _pore_field(centres: np.ndarray, points: np.ndarray, sigma: float = 0.3) -> np.ndarray:
    """Pore darkness at ``points``: the sum of the pores' Gaussians, at most 1 (as the samples' pores)."""
    from scipy.spatial import cKDTree

    distance, _ = cKDTree(centres).query(points[:, :2], k=8, distance_upper_bound=4 * sigma)
    return np.minimum(np.where(np.isfinite(distance), np.exp(-distance ** 2 / (2 * sigma ** 2)), 0).sum(1), 1.0)


def test_the_detail_gain_is_the_heights_against_the_diffuse_and_nothing_for_an_unrelated_texture():
    points, triangles, _ = flat_grid(81, 40.0)                      # 0.5 mm edges
    rng = np.random.default_rng(4)
    _, field = _pores(points, rng, 40.0)
    height = -0.1 * field + rng.normal(0, 0.01, len(points))       # 0.1 mm deep pores, 0.01 mm of scan noise
    log_lum = np.log(0.5) - 0.4 * field + rng.normal(0, 0.01, len(points))   # 0.4 darker a pore
    valid = np.ones(len(points), bool)
    dh = ring_difference(triangles, len(points), height)
    fit = fit_detail_gain(dh, ring_difference(triangles, len(points), log_lum), valid)
    assert fit.used and fit.correlation > 0.5
    assert fit.gain == pytest.approx(0.1 / 0.4, rel=0.1)          # mm of depth over the pores' darkening
    unrelated = fit_detail_gain(dh, ring_difference(triangles, len(points), rng.permutation(log_lum)), valid)
    assert not unrelated.used and unrelated.gain == 0.0
    brighter_is_deeper = fit_detail_gain(dh, ring_difference(triangles, len(points), -log_lum), valid)
    assert not brighter_is_deeper.used


def test_pores_finer_than_the_scan_come_from_the_diffuse():
    """A flat patch whose pores (0.3 mm) the scan's 1 mm vertices sample but cannot draw, and whose diffuse
    darkens in them: the normal map with the detail from the diffuse is far closer to the true one, and the
    gain found is the pores' depth over their darkening."""
    side = 60.0
    rig, rig_triangles, rig_uv = flat_grid(31, side)
    scan_points, scan_triangles, scan_uv = flat_grid(61, side)
    rng = np.random.default_rng(5)
    centres, field = _pores(scan_points, rng, side)
    scan_points[:, 2] = -0.1 * field
    texture_size, size = 512, 256
    rows, cols = np.mgrid[0:texture_size, 0:texture_size]
    texel_points = np.column_stack([(cols.ravel() + 0.5) / texture_size * side,
                                    (1 - (rows.ravel() + 0.5) / texture_size) * side])
    texel_field = _pore_field(centres, texel_points)
    albedo = (0.5 * (1 - 0.4 * texel_field)).reshape(texture_size, texture_size).astype(np.float32)
    surface = ScanSurfaceMaps(scan_points, scan_triangles, scan_uv[scan_triangles], np.repeat(albedo[..., None], 3, 2))
    # the true normal map: the pores' height gradient at the rig texels (UV = xy / side: T = x, B = y)
    r, c = np.mgrid[0:size, 0:size]
    at = np.column_stack([(c.ravel() + 0.5) / size * side, (1 - (r.ravel() + 0.5) / size) * side])
    step = 0.01
    grad = np.stack([-0.1 * (_pore_field(centres, at + d) - _pore_field(centres, at - d)) / (2 * step)
                     for d in (np.array([step, 0.0]), np.array([0.0, step]))], axis=1)
    truth = np.column_stack([-grad, np.ones(len(at))])
    truth = (truth / np.linalg.norm(truth, axis=1, keepdims=True)).reshape(size, size, 3)
    inner = np.zeros((size, size), bool)
    inner[16:-16, 16:-16] = True
    errors = {}
    for detail in (False, True):
        settings = MapSettings(size=size, crop_size=64, ao_size=32, ao_rays=8, delight=False, diffuse_detail=detail)
        maps = bake_tile(1001, rig_uv[rig_triangles], np.arange(len(rig_triangles)), rig, rig_triangles, surface,
                         settings)
        errors[detail] = np.degrees(np.arccos(np.clip((maps.normal[inner] * truth[inner]).sum(1), -1, 1))).mean()
        if detail:
            assert maps.stats["detailUsed"] and 0.17 < maps.stats["detailGain"] < 0.3
    flat = np.degrees(np.arccos(np.clip(truth[inner][:, 2], -1, 1))).mean()
    assert errors[False] > 0.8 * flat                     # the geometry alone misses nearly all of it
    assert errors[True] < 0.5 * flat


def test_crop_window_centres_on_the_sites_and_stays_inside():
    assert crop_window(np.array([[0.5, 0.5]]), 2048, 1024) == (512, 512)
    assert crop_window(np.array([[0.05, 0.95]]), 2048, 1024) == (0, 0)
    assert crop_window(np.zeros((0, 2)), 2048, 512) == (768, 768)


def test_srgb_decoding_of_8_bit_codes_goes_through_the_table_exactly():
    codes = np.arange(256, dtype=np.float32).reshape(1, -1, 1).repeat(3, axis=2) / 255.0
    expected = np.where(codes <= 0.04045, codes / 12.92, ((codes + 0.055) / 1.055) ** 2.4)
    np.testing.assert_allclose(decode_texture(codes, "srgb"), expected, rtol=1e-5, atol=1e-7)


# --- the talk's neighbour flow: its pieces -----------------------------------------------------------------------

def test_nearest_scans_by_curvature_are_the_most_alike():
    from facerig_usd.align.neighbours import nearest_by_curvature

    rng = np.random.default_rng(2)
    base = rng.integers(0, 255, (64, 64)).astype(np.uint8)
    valid = np.ones((64, 64), bool)

    def moved(amount: int) -> np.ndarray:
        return np.clip(base.astype(int) + amount, 0, 255).astype(np.uint8)
    features = {"neutral": (base, valid), "a": (moved(5), valid), "b": (moved(40), valid), "c": (moved(10), valid),
                "d": (moved(80), valid)}
    nearest = nearest_by_curvature(features, count=2, exclude=("neutral",))
    assert nearest["a"] == ["c", "b"] and nearest["d"] == ["b", "c"]
    assert all("neutral" not in chosen and name not in chosen for name, chosen in nearest.items())


def test_near_openings_finds_the_holes_not_the_outer_border():
    from facerig_usd.align.neighbours import near_openings

    points, triangles, _ = flat_grid(21, 20.0)              # 1 mm cells
    centre = np.linalg.norm(points[:, :2] - 10.0, axis=1)
    hole = (centre[triangles] < 3.0).any(1)                   # an "eye" in the middle
    near = near_openings(points, triangles[~hole], radius=1.5)
    # the hole's border lies 3 to 3 + sqrt(2) mm from the centre (the cells it cut)
    ring = (centre > 3.0 + np.sqrt(2)) & (centre < 3.0 + 1.5)
    assert near[ring].all() and not near[centre > 3.0 + np.sqrt(2) + 1.5].any()
    outer = (points[:, :2].min(1) < 0.5) | (points[:, :2].max(1) > 19.5)
    assert not near[outer].any()


def test_the_median_leaves_out_a_flow_that_does_not_converge():
    import cv2

    from facerig_usd.align.deform import RigSolver
    from facerig_usd.align.neighbours import _median_targets
    from facerig_usd.align.texture import TextureLayout
    from facerig_usd.geometry.flow import high_pass

    points, triangles, uv = flat_grid(41, 40.0)
    uv = 0.05 + 0.9 * uv
    sites = np.flatnonzero((points[:, 0] % 10 == 0) & (points[:, 1] % 10 == 0))
    size = 256
    layout = TextureLayout.build(points, triangles, uv[triangles], sites, np.zeros(len(sites), bool), size=size)
    rng = np.random.default_rng(5)
    noise = cv2.GaussianBlur(rng.standard_normal((size, size)).astype(np.float32), (0, 0), 1.2)
    skin = np.repeat((0.5 + 0.2 * noise / noise.std())[..., None], 3, axis=2)
    mask = layout.texels.mask
    reference = high_pass(skin, mask)
    moved = high_pass(cv2.warpAffine(skin, np.float32([[1, 0, 1.5], [0, 1, 0]]), (size, size),
                                     borderMode=cv2.BORDER_REFLECT), mask)
    unrelated = high_pass(np.repeat(rng.random((size, size, 1)).astype(np.float32), 3, axis=2), mask)
    references = [(reference, mask), (unrelated, mask), (reference, mask)]
    targets, chosen, left_out = _median_targets(RigSolver(points, triangles), layout, moved, mask, references,
                                                points, min_votes=2, min_consistent=0.3)
    assert left_out == [1]
    inner = chosen & (np.abs(points[:, :2] - 20).max(1) < 15)
    assert inner.sum() > 500
    # the skin moved 1.5 texels right in the moving image: each vertex is sent that far along +x
    step = 1.5 / size / 0.9 * 40.0
    np.testing.assert_allclose((targets - points)[inner, 0].mean(), step, rtol=0.1)
    assert np.abs((targets - points)[inner, 1]).mean() < 0.1 * step
