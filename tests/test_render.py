"""The renderers on scenes whose answers are known: the Mitsuba reference against the slab's independent Monte
Carlo, the realtime shaders against Lambert's law and the one-pass blend's formula, both renderers against each
other on what they must share (camera, UV orientation), and `facerig render` / `validate --render` on an actor."""
from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from facerig_usd.cli import main
from facerig_usd.errors import FaceRigError
from facerig_usd.render.realtime import APPROXIMATIONS, approximation, render_realtime
from facerig_usd.render.reference import render_reference, slab_reflectance
from facerig_usd.render.scene import Camera, PointLight, render_mesh
from tests.conftest import ICT_DIR, flat_grid


def test_the_reference_reproduces_the_slab_s_independent_monte_carlo():
    reflectance = slab_reflectance(spp=1024)
    np.testing.assert_allclose(reflectance, [0.4002, 0.1861, 0.0990], rtol=0.01)


def _plane(size: float = 100.0, n: int = 21, drop_corner: bool = False):
    points, triangles, uv = flat_grid(n, size)
    points = points - [size / 2, size / 2, 0.0]
    if drop_corner:   # an L: no symmetry to hide a flipped image
        centre = points[triangles].mean(1)
        triangles = triangles[~((centre[:, 0] > 0) & (centre[:, 1] > 0))]
    return render_mesh(points, triangles, uv[triangles])


def _top_camera(size: int = 64, distance: float = 300.0) -> Camera:
    return Camera((0.0, 0.0, distance), (0.0, 0.0, 0.0), (0.0, 1.0, 0.0), 25.0, size, size)


def test_lambert_gives_the_irradiance_law_on_a_plane_shadowed_or_not(gl):
    mesh = _plane()
    albedo = np.full((8, 8, 3), 0.5, np.float32)
    distance = 400.0
    for shadowed in (False, True):      # nothing occludes the plane: its shadow map must not darken it
        light = PointLight((0.0, 0.0, distance), (2e5, 1e5, 5e4), shadowed)
        image = render_realtime(mesh, albedo, _top_camera(), [light], approximation("lambert"),
                                reflectance=np.ones(3), use_shao=False)
        centre = image.image[31:33, 31:33].mean((0, 1))
        np.testing.assert_allclose(centre, 0.5 * np.array(light.intensity) / distance ** 2 / np.pi, rtol=0.01)


def test_the_lambertian_reference_is_the_realtime_lambert_on_a_plane(gl):
    """``boundary="lambert"`` renders an opaque Lambertian skin: on a lone plane (no other surface to bounce
    light back) it is the realtime Lambert with the albedo as it is, pixel for pixel within the samples' noise."""
    mesh = _plane()
    albedo = np.full((8, 8, 3), 0.5, np.float32)
    light = PointLight((60.0, 0.0, 400.0), (2e5, 1e5, 5e4))
    reference = render_reference(mesh, albedo, _top_camera(32), [light], spp=64, boundary="lambert")
    realtime = render_realtime(mesh, albedo, _top_camera(32), [light], approximation("lambert"),
                               reflectance=np.ones(3), use_shao=False)
    inside = (reference.alpha > 0.999) & (realtime.alpha > 0.999)
    np.testing.assert_allclose(reference.diffuse[inside].mean(0), realtime.image[inside].mean(0), rtol=0.01)
    np.testing.assert_allclose(reference.diffuse[inside], realtime.image[inside], rtol=0.03)


def test_a_sky_lights_an_open_plane_alike_with_sh_ao_or_without(gl):
    """A uniform environment of radiance L on a Lambertian plane gives albedo x L: in the reference, in the
    realtime skin without SH-AO (the whole hemisphere), and with it (the plane's own SH visibility, convolved
    with the cosine lobe in the shader)."""
    from facerig_usd.geometry.mesh import vertex_normals
    from facerig_usd.maps.occlusion import Occluder, sh_occlusion

    points, triangles, uv = flat_grid(21, 100.0)
    points = points - [50.0, 50.0, 0.0]
    shao = sh_occlusion(Occluder(points, triangles), points, vertex_normals(points, triangles), rays=256)
    mesh = render_mesh(points, triangles, uv[triangles], shao=shao)
    albedo = np.full((8, 8, 3), 0.5, np.float32)
    sky = (0.2, 0.1, 0.05)
    expected = 0.5 * np.array(sky)
    reference = render_reference(mesh, albedo, _top_camera(32), [], spp=64, boundary="lambert", ambient=sky)
    for use_shao in (False, True):
        realtime = render_realtime(mesh, albedo, _top_camera(32), [], approximation("lambert"),
                                   reflectance=np.ones(3), use_shao=use_shao, ambient=sky)
        inside = realtime.alpha > 0.999
        np.testing.assert_allclose(realtime.image[inside].mean(0), expected, rtol=0.01)
    np.testing.assert_allclose(reference.diffuse[inside].mean(0), expected, rtol=0.01)


def _tilted_normal_map(tilt: float = 0.5) -> np.ndarray:
    n = np.array([tilt, 0.0, 1.0]) / np.hypot(tilt, 1.0)
    return np.tile((0.5 * n + 0.5).astype(np.float32), (8, 8, 1))


def test_the_one_pass_blend_is_lerp_of_detail_and_geometry_light_per_channel(gl):
    mesh = _plane()
    albedo = np.full((8, 8, 3), 0.6, np.float32)
    camera = _top_camera()
    lights = [PointLight((-250.0, 0.0, 250.0), (1e5, 1e5, 1e5))]
    kwargs = dict(reflectance=np.ones(3), use_shao=False)
    detail = render_realtime(mesh, albedo, camera, lights, approximation("lambert"),
                             normal_map=_tilted_normal_map(), **kwargs).image
    geometry = render_realtime(mesh, albedo, camera, lights, approximation("lambert"), **kwargs).image
    assert abs(detail.mean() / geometry.mean() - 1.0) > 0.1            # the tilt matters under this light
    for name in ("one_pass", "one_pass_mirror"):
        method = approximation(name)
        blended = render_realtime(mesh, albedo, camera, lights, method, normal_map=_tilted_normal_map(),
                                  **kwargs).image
        ratio = np.asarray(method.color_ratio)
        np.testing.assert_allclose(blended, detail * (1 - ratio) + geometry * ratio, rtol=1e-4, atol=1e-7)


def test_texture_space_diffusion_keeps_smooth_light_as_it_is(gl):
    """Blurring light that does not vary keeps it, chart edges included (coverage-normalised blur)."""
    mesh = _plane()
    albedo = np.full((8, 8, 3), 0.5, np.float32)
    lights = [PointLight((0.0, 0.0, 5e4), (1e10, 1e10, 1e10))]
    kwargs = dict(reflectance=np.ones(3), use_shao=False)
    lambert = render_realtime(mesh, albedo, _top_camera(), lights, approximation("lambert"), **kwargs)
    blurred = render_realtime(mesh, albedo, _top_camera(), lights, approximation("texture_blur"), **kwargs)
    covered = lambert.alpha > 0
    np.testing.assert_allclose(blurred.image[covered], lambert.image[covered], rtol=0.01)


def test_both_renderers_share_the_camera_and_the_uv_orientation(gl):
    """An L-shaped plane whose albedo is red where v > 0.5 and green below: the same silhouette in both
    images, and red at the top of both."""
    mesh = _plane(drop_corner=True)
    albedo = np.zeros((16, 16, 3), np.float32)
    albedo[:8] = (0.8, 0.1, 0.1)    # rows 0-7: v in (0.5, 1]
    albedo[8:] = (0.1, 0.8, 0.1)
    camera = _top_camera(48)
    lights = [PointLight((0.0, 0.0, 400.0), (2e5, 2e5, 2e5))]
    reference = render_reference(mesh, albedo, camera, lights, spp=16)
    realtime = render_realtime(mesh, albedo, camera, lights, approximation("lambert"), use_shao=False)
    a, b = reference.alpha > 0.5, realtime.alpha > 0.5
    assert (a & b).sum() / (a | b).sum() > 0.95
    assert not b[8:20, 28:40].any() and b[8:20, 8:20].all()     # the missing corner is at the top right
    for image in (reference.diffuse, realtime.image):
        top, bottom = image[8:20, 8:20].mean((0, 1)), image[28:40, 8:20].mean((0, 1))
        assert top[0] > 2 * top[1] and bottom[1] > 2 * bottom[0]


def test_the_reference_ranks_the_approximations_on_a_skin_patch(gl):
    """The talk's claims as regressions, on the patch where scattering shows (bumps as geometry in the
    reference, as a normal map in the realtime images; a shadow edge): texture-space diffusion and the one-pass
    blend are both closer to the reference than Lambert, for two seeds of the reference; the reference prefers
    the mirrored blend (red the most blurred) to the talk's reading.
    Measured at 128 x 128, 64 spp (benchmarks/RESULTS.md): FLIP lambert 0.244, texture_blur 0.236, one_pass
    0.227, mirror 0.206; the noise floor 0.107."""
    from facerig_usd.render.compare import compare_images, skin_mask
    from facerig_usd.render.patch import skin_patch

    patch = skin_patch(size=128)
    reflectance = slab_reflectance(boundary="index_matched")
    images = {name: render_realtime(patch.realtime_mesh, patch.albedo, patch.camera, patch.lights,
                                    approximation(name), normal_map=patch.normal_map, reflectance=reflectance)
              for name in ("lambert", "texture_blur", "one_pass", "one_pass_mirror")}
    for seed in (0, 1):
        reference = render_reference(patch.reference_mesh, patch.albedo, patch.camera, patch.lights, spp=64,
                                     seed=seed)
        mask = skin_mask(reference.alpha, images["lambert"].alpha)
        flip = {name: compare_images(reference.diffuse, image.image, mask).flip for name, image in images.items()}
        assert flip["texture_blur"] < flip["lambert"] and flip["one_pass"] < flip["lambert"], flip
        assert flip["one_pass_mirror"] < flip["one_pass"], flip


def test_adaptive_tessellation_gets_the_silhouette_of_full_tessellation_at_a_fraction_of_its_triangles(gl):
    """A coarse icosphere (80 triangles): Phong tessellation at level 8 moves its silhouette by thousands of
    pixels; tessellating only near the silhouette lands within a few dozen of it, with a quarter of the
    triangles or fewer, and opens no crack (every pixel inside the silhouette covered)."""
    import trimesh
    from scipy.ndimage import binary_erosion, binary_fill_holes

    sphere = trimesh.creation.icosphere(subdivisions=1, radius=50.0)
    points, triangles = np.asarray(sphere.vertices), np.asarray(sphere.faces)
    d = points / np.linalg.norm(points, axis=1, keepdims=True)
    uv = np.column_stack([0.5 + np.arctan2(d[:, 0], d[:, 2]) / (2 * np.pi), 0.5 + np.arcsin(d[:, 1]) / np.pi])
    mesh = render_mesh(points, triangles, uv[triangles])
    camera = Camera((0.0, 0.0, 300.0), (0.0, 0.0, 0.0), (0.0, 1.0, 0.0), 25.0, 256, 256)
    lights = [PointLight((100.0, 100.0, 300.0), (1e5, 1e5, 1e5))]
    albedo = np.full((8, 8, 3), 0.6, np.float32)
    images = {mode: render_realtime(mesh, albedo, camera, lights, approximation("lambert"), use_shao=False,
                                    tessellation=mode) for mode in ("off", "adaptive", "everywhere")}
    cover = {mode: image.alpha > 0.5 for mode, image in images.items()}
    assert images["off"].triangles == len(triangles)
    assert images["everywhere"].triangles == len(triangles) * 8 * 8 * 1.5   # level 8: 96 triangles a patch
    assert images["adaptive"].triangles < 0.25 * images["everywhere"].triangles
    off_error = (cover["off"] ^ cover["everywhere"]).sum()
    adaptive_error = (cover["adaptive"] ^ cover["everywhere"]).sum()
    assert off_error > 2000 and adaptive_error < 0.03 * off_error, (off_error, adaptive_error)
    inside = binary_erosion(binary_fill_holes(cover["adaptive"]), iterations=2)
    assert cover["adaptive"][inside].all()
    with pytest.raises(FaceRigError, match="tessellation must be one of off, adaptive, everywhere"):
        render_realtime(mesh, albedo, camera, lights, approximation("lambert"), tessellation="some")


def test_the_realtime_specular_is_the_reference_s_rough_boundary_reflection(gl):
    """Like with like: the shader's GGX term and Mitsuba's rough dielectric (alpha 0.3, IOR 1.4) over a black
    medium give the same highlight on a sphere, the light ahead, to the side, and behind the camera."""
    import trimesh

    from facerig_usd.render.reference import render_specular

    sphere = trimesh.creation.icosphere(subdivisions=4, radius=50.0)
    points, triangles = np.asarray(sphere.vertices), np.asarray(sphere.faces)
    mesh = render_mesh(points, triangles, np.zeros((len(triangles), 3, 2)))
    camera = Camera((0.0, 0.0, 400.0), (0.0, 0.0, 0.0), (0.0, 1.0, 0.0), 20.0, 64, 64)
    for position in ((150.0, 120.0, 300.0), (-300.0, 0.0, 100.0), (0.0, 0.0, 400.0)):
        light = [PointLight(position, (1e5, 1e5, 1e5), False)]
        reference = render_specular(mesh, camera, light, spp=32)
        realtime = render_realtime(mesh, np.ones((4, 4, 3), np.float32), camera, light, approximation("lambert"),
                                   specular="only", use_shao=False)
        covered = (reference.alpha > 0.999) & (realtime.alpha > 0.999)
        ours, theirs = realtime.image[covered].mean(1), reference.full[covered].mean(1)
        strong = theirs > 0.1 * theirs.max()
        assert ours.sum() / theirs.sum() == pytest.approx(1.0, abs=0.01)
        assert np.median(ours[strong] / theirs[strong]) == pytest.approx(1.0, abs=0.01)
    diffuse = render_realtime(mesh, np.ones((4, 4, 3), np.float32), camera, light, approximation("lambert"))
    added = render_realtime(mesh, np.ones((4, 4, 3), np.float32), camera, light, approximation("lambert"),
                            specular="add")
    np.testing.assert_allclose(added.image, diffuse.image + realtime.image, atol=1e-5)


def test_the_ao_map_masks_the_specular_alone(gl):
    """"AO: use as specular mask": the highlight is scaled by the AO map where it is given, the diffuse is not."""
    mesh = _plane()
    camera = _top_camera(64)
    light = [PointLight((30.0, 20.0, 300.0), (1e5, 1e5, 1e5), False)]
    white = np.ones((8, 8, 3), np.float32)
    mask = np.ones((8, 8), np.float32)
    mask[:, :4] = 0.25                                     # the plane's left half (u < 0.5)
    plain, masked = (render_realtime(mesh, white, camera, light, approximation("lambert"), specular="only",
                                     use_shao=False, specular_mask=m) for m in (None, mask))
    left, right = slice(8, 28), slice(36, 56)             # pixel columns well inside each half
    np.testing.assert_allclose(masked.image[8:56, left], 0.25 * plain.image[8:56, left], rtol=1e-3, atol=1e-7)
    np.testing.assert_allclose(masked.image[8:56, right], plain.image[8:56, right], rtol=1e-5, atol=1e-7)
    diffuse = [render_realtime(mesh, white, camera, light, approximation("lambert"), use_shao=False,
                               specular_mask=m).image for m in (None, mask)]
    np.testing.assert_allclose(diffuse[1], diffuse[0], rtol=1e-6)


def test_sh_ao_dims_an_unshadowed_light_s_highlight_in_a_crevice_as_the_shadowed_reference_does(gl):
    """The talk's "powdered doughnut" ("unshadowed lights causing highlights ... made worse by proper physically
    based shading") in a trench 12 mm wide and 8 mm deep, lit by an unshadowed light 60 degrees to one side and
    seen from 30 degrees to the other: the wall hides the light from the floor, so the all-shadowed reference has
    no highlight there; without SH-AO the realtime floor shines as if open, with it most of that is gone, and the
    open surface keeps its highlight."""
    from facerig_usd.geometry.mesh import vertex_normals
    from facerig_usd.maps.occlusion import Occluder, sh_occlusion
    from facerig_usd.render.reference import render_specular

    width, depth = 12.0, 8.0
    points, triangles, uv = flat_grid(61, 60.0)
    points = points - [30.0, 30.0, 0.0]
    floor = np.abs(points[:, 0]) < width / 2
    points[floor, 2] = -depth
    shao = sh_occlusion(Occluder(points, triangles), points, vertex_normals(points, triangles), rays=256,
                        max_distance=100.0)
    mesh = render_mesh(points, triangles, uv[triangles], shao=shao)

    def side(degrees: float, sign: float) -> np.ndarray:
        return np.array([sign * np.sin(np.radians(degrees)), 0.0, np.cos(np.radians(degrees))])

    light = [PointLight(tuple(side(60.0, -1.0) * 2000.0), (4e6, 4e6, 4e6), False)]
    camera = Camera(tuple(side(30.0, 1.0) * 300.0), (0.0, 0.0, -depth / 2), (0.0, 1.0, 0.0), 12.0, 96, 96)
    reference = render_specular(mesh, camera, light, spp=64).full.mean(-1)
    white = np.ones((4, 4, 3), np.float32)
    images = {use: render_realtime(mesh, white, camera, light, approximation("lambert"), specular="only",
                                   use_shao=use).image.mean(-1) for use in (True, False)}
    # where the floor is: an albedo that is white on the floor's UVs only (u = x / 60 + 1/2), lit from above
    marked = np.zeros((60, 60, 3), np.float32)
    marked[:, int(np.ceil((0.5 - 5.0 / 60.0) * 60)):int((0.5 + 5.0 / 60.0) * 60)] = 1.0
    above = [PointLight((0.0, 0.0, 2000.0), (4e6, 4e6, 4e6), False)]
    on_floor = render_realtime(mesh, marked, camera, above, approximation("lambert"), use_shao=False).image.mean(-1)
    on_top = render_realtime(mesh, 1.0 - marked, camera, above, approximation("lambert"), use_shao=False)
    floor_pixels = on_floor > 0.5 * on_floor.max()
    top_pixels = (on_top.image.mean(-1) > 0.5 * on_top.image.mean(-1).max()) & ~floor_pixels
    assert floor_pixels.sum() > 100 and top_pixels.sum() > 1000
    highlight = images[False][top_pixels].mean()
    assert reference[floor_pixels].mean() < 0.02 * highlight            # the wall's shadow: no highlight
    assert images[False][floor_pixels].mean() > 0.5 * highlight         # unshadowed: it shines as if open
    assert abs(images[True][floor_pixels].mean() - reference[floor_pixels].mean()) < \
        0.3 * abs(images[False][floor_pixels].mean() - reference[floor_pixels].mean())
    assert images[True][top_pixels].mean() == pytest.approx(highlight, rel=0.02)
    assert reference[top_pixels].mean() == pytest.approx(highlight, rel=0.03)


@pytest.mark.skipif(not (ICT_DIR / "generic_neutral_mesh.obj.gz").exists(), reason="ICT-FaceKit data absent")
def test_sh_ao_takes_the_unshadowed_lamps_highlights_out_of_the_head_s_nostrils_and_ears(gl):
    """The same on the ICT-FaceKit head under the demo's four lamps: where SH-AO changes the specular by more
    than 30% (the nostrils, the ears, the eye corners), the highlights of the unshadowed lamps, against the
    all-shadowed reference's, are at least 70% less with it than without (measured: 88%)."""
    from facerig_usd.geometry.mesh import vertex_normals
    from facerig_usd.maps.occlusion import Occluder, sh_occlusion
    from facerig_usd.render.compare import skin_mask
    from facerig_usd.render.reference import render_specular
    from facerig_usd.render.scene import four_lights, frame_camera
    from facerig_usd.samples.heads import ict_head

    head = ict_head(ICT_DIR)
    points, triangles = head.vertices, head.triangles
    shao = sh_occlusion(Occluder(points, triangles), points, vertex_normals(points, triangles), rays=64,
                        max_distance=100.0)
    mesh = render_mesh(points, triangles, head.tri_uv, shao=shao)
    face = points[head.marker_vertices]
    camera, lights = frame_camera(face, size=(128, 128), margin=1.05), four_lights(face)
    reference = render_specular(mesh, camera, lights, spp=32)
    white = np.ones((4, 4, 3), np.float32)
    images = {use: render_realtime(mesh, white, camera, lights, approximation("lambert"), specular="only",
                                   use_shao=use) for use in (True, False)}
    change = np.abs(images[True].image - images[False].image).sum(-1) / np.maximum(images[False].image.sum(-1), 1e-9)
    crevices = skin_mask(reference.alpha, images[True].alpha) & (change > 0.3)
    assert crevices.sum() > 50
    excess = {use: images[use].image[crevices].mean() - reference.full[crevices].mean() for use in (True, False)}
    assert excess[False] > 1.0 * reference.full[crevices].mean()          # without: more than twice the reference
    assert abs(excess[True]) < 0.3 * excess[False]


def test_no_opengl_context_names_the_system_packages(monkeypatch):
    import moderngl

    from facerig_usd.render import realtime

    def refuse(**_):
        raise Exception("eglGetDisplay: no display")      # what moderngl raises without Mesa's EGL

    monkeypatch.setattr(realtime, "_CONTEXT", None)
    monkeypatch.setattr(moderngl, "create_standalone_context", refuse)
    with pytest.raises(FaceRigError, match=r"no headless OpenGL 4.5 context \(eglGetDisplay: no display\): install "
                                           "the system packages libegl1, libegl-mesa0 and libgl1-mesa-dri"):
        realtime.gl_context()


def test_unknown_approximations_and_boundaries_are_refused():
    with pytest.raises(FaceRigError, match="unknown approximation 'phong'"):
        approximation("phong")
    with pytest.raises(ValueError, match="boundary must be one of"):
        render_reference(_plane(), np.ones((4, 4, 3)), _top_camera(8), [], boundary="glass")


# --- the stage tool on a small actor -------------------------------------------------------------------------


@pytest.fixture(scope="module")
def mapped_actor(small_session, tmp_path_factory):
    from tests.test_maps_stage import _with_markers

    root = tmp_path_factory.mktemp("render")
    session = root / "session"
    shutil.copytree(small_session, session)
    _with_markers(session)
    actor = root / "actor"
    assert main(["ingest", str(session), "-o", str(actor), "-q"]) == 0
    assert main(["align", str(actor), "-q"]) == 0
    return actor


def _with_maps(mapped_actor, tmp_path, size: int, capsys):
    """A copy of the aligned actor (and the session beside it, which it names) with maps at ``size``."""
    shutil.copytree(mapped_actor.parent, tmp_path / "copy")
    actor = tmp_path / "copy" / "actor"
    assert main(["maps", str(actor), "--size", str(size), "--ao-size", "16", "--ao-rays", "4", "-q"]) == 0
    capsys.readouterr()
    return actor


def test_render_needs_the_aligned_shapes_and_says_which_stage_to_run(small_session, tmp_path, capsys):
    from tests.test_maps_stage import _with_markers

    session = tmp_path / "session"
    shutil.copytree(small_session, session)
    _with_markers(session)
    assert main(["ingest", str(session), "-o", str(tmp_path / "actor"), "-q"]) == 0
    assert main(["render", str(tmp_path / "actor"), "-q", "--size", "16", "16"]) == 2
    assert "the neutral scan 'neutral' is not aligned (run facerig align)" in capsys.readouterr().err
    assert not (tmp_path / "actor" / "renders").exists() and not (tmp_path / "actor" / "layers" / "render").exists()


@pytest.mark.slow
def test_render_needs_the_maps_and_says_which_stage_to_run(mapped_actor, capsys):
    assert main(["render", str(mapped_actor), "-q", "--size", "32", "32"]) == 2
    assert "no maps for the neutral scan 'neutral' at /Actor/Maps/neutral (run facerig maps)" in \
        capsys.readouterr().err


@pytest.mark.slow
def test_render_then_validate_render_on_a_small_actor(gl, mapped_actor, tmp_path, capsys):
    actor = _with_maps(mapped_actor, tmp_path, 128, capsys)
    assert main(["render", str(actor), "-q", "--size", "48", "48", "--spp", "16", "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    # the reference at a second seed (its noise floor), and the skin patch beside the frame
    assert set(result["files"]) == {"reference", "reference_noise", *APPROXIMATIONS, "material"}
    assert set(result["patch"]["files"]) == set(result["files"])
    assert not result["reference_cached"]
    for relative in result["files"].values():
        assert (actor / relative).exists()
    # the camera and lights are on the stage, and what is read back renders the same
    assert main(["render", str(actor), "-q", "--size", "48", "48", "--spp", "16", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["reference_cached"]
    from pxr import Usd, UsdLux

    stage = Usd.Stage.Open(str(actor / "actor.usda"))
    assert stage.GetPrimAtPath("/Actor/Render/Camera").GetTypeName() == "Camera"
    key = stage.GetPrimAtPath("/Actor/Render/Lights/Key")
    assert key.IsA(UsdLux.SphereLight) and UsdLux.ShadowAPI(key).GetShadowEnableAttr().Get()
    assert stage.GetPrimAtPath("/Actor/Render/Frames/rest").GetAttribute("faceRig:render:samplesPerPixel").Get() == 16

    assert main(["info", str(actor)]) == 0
    assert ("render rest of /Actor/Rig/Head: reference (16 spp, index_matched boundary), realtime lambert, "
            "material, one_pass, one_pass_mirror, texture_blur") in capsys.readouterr().out
    assert main(["validate", "--render", str(actor), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["errors"] == 0
    assert set(report["renders"]) == {"rest", "patch"}
    for frame in ("rest", "patch"):
        floor = report["renders"][frame]["reference_noise"]["flip"]
        assert 0.0 < floor < 1.0
        for name in (*APPROXIMATIONS, "material"):
            diff = report["renders"][frame][name]
            assert 0.0 < diff["flip"] < 1.0 and diff["pixels"] > 100
            assert (actor / diff["sheet"]).exists()
            assert diff["above_noise_floor"] == (diff["flip"] > floor)
    assert main(["validate", "--render", str(actor), "--max-flip", "0"]) == 1
    assert "rest lambert: FLIP" in capsys.readouterr().err
    # an image the render layer names must be there
    (actor / "renders" / "rest" / "realtime_lambert.exr").rename(actor / "renders" / "lambert.exr")
    assert main(["validate", str(actor)]) == 1
    assert ("faceRig:render:realtime:lambert: texture @../../renders/rest/realtime_lambert.exr@ does not exist"
            in capsys.readouterr().out)
    (actor / "renders" / "lambert.exr").rename(actor / "renders" / "rest" / "realtime_lambert.exr")
    # the realtime images alone again: the reference stays on record
    assert main(["render", str(actor), "-q", "--size", "48", "48", "--realtime", "--approximations", "lambert"]) == 0
    capsys.readouterr()
    assert main(["validate", "--render", str(actor), "--json"]) == 0
    renders = json.loads(capsys.readouterr().out)["renders"]
    assert set(renders["rest"]) == set(renders["patch"]) == {*APPROXIMATIONS, "material", "reference_noise"}


@pytest.mark.slow
def test_the_skin_material_says_what_ships_and_a_stronger_layer_changes_it(gl, mapped_actor, tmp_path, capsys):
    """The render layer's /Actor/Render/SkinMaterial carries FaceRigSkinShadingAPI with the talk's fallbacks, so
    the "material" image is the one-pass blend's; an artist's layer above the stage's own that sets Lambert
    makes it Lambert's."""
    from pxr import Sdf

    from facerig_usd.files import read_image

    actor = _with_maps(mapped_actor, tmp_path, 64, capsys)
    render = ["render", str(actor), "-q", "--realtime", "--size", "32", "32", "--approximations", "lambert",
              "one_pass", "material"]
    assert main(render) == 0
    images = actor / "renders" / "rest"
    np.testing.assert_array_equal(read_image(images / "realtime_material.exr", "m"),
                                  read_image(images / "realtime_one_pass.exr", "o"))
    edits = Sdf.Layer.CreateNew(str(actor / "layers" / "artist.usda"))
    spec = Sdf.CreatePrimInLayer(edits, "/Actor/Render/SkinMaterial")
    spec.specifier = Sdf.SpecifierOver
    attr = Sdf.AttributeSpec(spec, "faceRig:skin:sssApproximation", Sdf.ValueTypeNames.Token)
    attr.default = "lambert"
    edits.Save()
    root = Sdf.Layer.FindOrOpen(str(actor / "actor.usda"))
    root.subLayerPaths.insert(0, "./layers/artist.usda")       # the strongest
    root.Save()
    capsys.readouterr()
    assert main(render + ["--json"]) == 0
    assert json.loads(capsys.readouterr().out)["material"]["mode"] == "lambert"
    np.testing.assert_array_equal(read_image(images / "realtime_material.exr", "m"),
                                  read_image(images / "realtime_lambert.exr", "l"))


@pytest.mark.slow
def test_a_frame_needs_a_solved_take_and_must_be_inside_it(gl, mapped_actor, tmp_path, capsys):
    actor = _with_maps(mapped_actor, tmp_path, 64, capsys)
    assert main(["render", str(actor), "-q", "--frame", "3", "--realtime"]) == 2
    assert "no animation bound to /Actor/Rig/Skeleton for frame 3 (run facerig solve)" in capsys.readouterr().err
    assert main(["solve", str(actor), "-q"]) == 0
    capsys.readouterr()
    assert main(["render", str(actor), "-q", "--frame", "500", "--realtime"]) == 2
    assert "frame 500 is outside the take at /Actor/Solve/take01/Animation (frames 0-19)" in capsys.readouterr().err
    assert main(["render", str(actor), "-q", "--frame", "10", "--realtime", "--size", "32", "32", "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["source"] == "/Actor/Solve/take01/Animation" and result["albedo"] == "maps"


@pytest.mark.slow
def test_a_frame_of_a_compressed_actor_is_shaded_with_its_pca_diffuse(gl, mapped_actor, tmp_path, capsys):
    """The shaders rebuild the frame's diffuse and normal map from the components and the frame's texture
    weights as the compressed rig's decoder does on the CPU (the reference's albedo): the two images agree."""
    from pathlib import Path

    from facerig_usd.render.compare import skin_mask
    from facerig_usd.render.stage_tool import RenderSettings, _scene
    from facerig_usd.stage import open_actor

    actor = _with_maps(mapped_actor, tmp_path, 128, capsys)
    assert main(["compress", str(actor), "-q", "--base-size", "64", "--diffuse-size", "64", "--normal-size", "32",
                 "--mask-size", "16"]) == 0
    assert main(["solve", str(actor), "-q"]) == 0
    capsys.readouterr()
    assert main(["render", str(actor), "-q", "--frame", "10", "--size", "48", "48", "--spp", "8", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["albedo"] == "/Actor/Solve/take01/Diffuse"
    from facerig_usd.compress.decode import load_basis

    stage = open_actor(actor)
    scene = _scene(stage, Path(actor), RenderSettings(frame=10.0, width=128, height=128))
    assert scene.pca is not None and np.abs(scene.pca.weights).max() > 0
    mean_map = load_basis(stage.GetPrimAtPath("/Actor/Compression/Diffuse")).full_map_of(np.zeros_like(
        scene.pca.weights))         # the mean as the CPU's frame map holds it (resampled to its size)

    def draw(albedo, pca=None):
        return render_realtime(scene.mesh, albedo, scene.camera, scene.lights, approximation("lambert"),
                               normal_map=scene.normal_map, use_shao=False, pca=pca)

    shader = draw(scene.pca_mean, scene.pca).image - draw(scene.pca_mean).image
    cpu = draw(scene.albedo).image - draw(mean_map).image
    mask = skin_mask(draw(scene.albedo).alpha, draw(scene.albedo).alpha)
    # what the frame's weights change, as the shaders rebuild it and as the decoder does (measured: 3.7% apart,
    # correlation 0.998)
    assert np.abs(cpu[mask]).mean() > 1e-4
    assert np.abs(shader[mask] - cpu[mask]).mean() < 0.1 * np.abs(cpu[mask]).mean()
    assert np.corrcoef(shader[mask].ravel(), cpu[mask].ravel())[0, 1] > 0.98
    # and the normal map: the detail normal's change, rebuilt by the shaders and by the decoder (measured: 18.5%
    # apart, correlation 0.980: its components are 32 texels across here, so the decoder's map, sampled again
    # by the renderer, blurs the change across the window's edge over a larger share of it)
    assert scene.pca_normal is not None
    normals = load_basis(stage.GetPrimAtPath("/Actor/Compression/Normal"))
    normal_cpu = normals.full_map_of(scene.pca_normal.weights)
    normal_mean = normals.full_map_of(np.zeros_like(scene.pca_normal.weights))

    def lit(normal_map, pca_normal=None):
        return render_realtime(scene.mesh, scene.pca_mean, scene.camera, scene.lights, approximation("lambert"),
                               normal_map=normal_map, use_shao=False, pca_normal=pca_normal).image

    shader = lit(scene.pca_normal_mean, scene.pca_normal) - lit(scene.pca_normal_mean)
    cpu = lit(normal_cpu) - lit(normal_mean)
    assert np.abs(cpu[mask]).mean() > 1e-5
    assert np.abs(shader[mask] - cpu[mask]).mean() < 0.3 * np.abs(cpu[mask]).mean()
    assert np.corrcoef(shader[mask].ravel(), cpu[mask].ravel())[0, 1] > 0.95


@pytest.mark.slow
def test_without_libllvm_the_reference_falls_back_to_scalar_rgb_and_says_so(mapped_actor, tmp_path, capsys,
                                                                             monkeypatch):
    actor = _with_maps(mapped_actor, tmp_path, 64, capsys)
    monkeypatch.setenv("DRJIT_LIBLLVM_PATH", str(tmp_path / "no-libLLVM.so"))
    assert main(["render", str(actor), "-q", "--reference", "--size", "16", "16", "--spp", "4"]) == 0
    out = capsys.readouterr().out
    assert "(scalar_rgb)" in out
    assert "note: libLLVM was not found, so the reference rendered with mitsuba's scalar_rgb variant" in out


@pytest.mark.parametrize("shape", [(32, 32), (24, 40)])
def test_compare_flip_is_flip_s_own_mean_over_the_mask(shape):
    """The FLIP of :func:`compare_images` is flip-evaluator's per-pixel error averaged over the mask (flip returns
    (H, W, 1): broadcast against an (H, W) mask it once averaged an (H, W, W) cube, which shrank every figure)."""
    import flip_evaluator

    from facerig_usd.render.compare import compare_images

    rng = np.random.default_rng(3)
    reference = rng.uniform(0.1, 0.9, shape + (3,))
    realtime = np.clip(reference + rng.normal(0, 0.1, reference.shape), 0, 1)
    mask = np.zeros(shape, bool)
    mask[4:-4, 6:-6] = True
    diff = compare_images(reference, realtime, mask, match_gain=False)
    error, _, _ = flip_evaluator.evaluate(diff.reference_ldr, diff.realtime_ldr, "LDR", applyMagma=False)
    assert diff.flip_map.shape == shape
    assert diff.flip == pytest.approx(float(np.asarray(error)[..., 0][mask].mean()), rel=1e-6)


@pytest.mark.slow
def test_a_sky_is_a_dome_light_on_the_stage_that_both_renderers_draw(gl, mapped_actor, tmp_path, capsys):
    from pxr import UsdLux

    from facerig_usd.render.stage_tool import SKY, RenderSettings, _scene
    from facerig_usd.stage import open_actor

    actor = _with_maps(mapped_actor, tmp_path, 64, capsys)
    args = ["render", str(actor), "-q", "--size", "24", "24", "--spp", "4", "--approximations", "lambert", "--json"]
    assert main(args + ["--sky", "0.2", "0.1", "0.05"]) == 0
    assert json.loads(capsys.readouterr().out)["sky"] == pytest.approx([0.2, 0.1, 0.05])
    stage = open_actor(actor)
    dome = UsdLux.DomeLight(stage.GetPrimAtPath(SKY))
    assert dome.GetIntensityAttr().Get() == pytest.approx(0.2)
    assert tuple(dome.GetColorAttr().Get()) == pytest.approx((1.0, 0.5, 0.25))
    assert _scene(stage, actor, RenderSettings()).sky == pytest.approx((0.2, 0.1, 0.05))   # read back
    lit = _read_exr(actor / "renders" / "rest" / "realtime_lambert.exr")
    assert main(args + ["--sky", "0", "0", "0"]) == 0
    capsys.readouterr()
    assert not open_actor(actor).GetPrimAtPath(SKY)
    dark = _read_exr(actor / "renders" / "rest" / "realtime_lambert.exr")
    assert (lit[..., :3] - dark[..., :3]).min() > -1e-6 and (lit[..., :3] - dark[..., :3]).max() > 1e-3
    with pytest.raises(FaceRigError, match=r"the sky's radiance must be three finite numbers of at least 0"):
        RenderSettings(sky=(0.1, -1.0, 0.0))


def _read_exr(path):
    import OpenImageIO as oiio

    return np.asarray(oiio.ImageBuf(str(path)).get_pixels(oiio.FLOAT))
