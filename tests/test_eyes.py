"""The eyes: sphere fits and lat-long space, eye AO under a lid, its PCA and joint driver, ingest of rig.eyes,
and `facerig eyes` feeding the render."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import trimesh

from facerig_usd.cli import main
from facerig_usd.driven import drive, fit_driver, pca_about_neutral
from facerig_usd.eyes.occlusion import driver_joints, eye_occlusion
from facerig_usd.files import read_image
from facerig_usd.geometry.sphere import eye_groups, fit_sphere, latlong_directions, latlong_uv
from facerig_usd.maps.occlusion import Occluder


def test_a_sphere_fit_finds_the_sphere_under_noise():
    rng = np.random.default_rng(0)
    d = rng.normal(size=(500, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    centre, radius, rms = fit_sphere(np.array([3.0, -2.0, 40.0]) + (12.0 + rng.normal(0, 0.05, (500, 1))) * d)
    np.testing.assert_allclose(centre, [3.0, -2.0, 40.0], atol=0.02)
    assert radius == pytest.approx(12.0, abs=0.02) and rms == pytest.approx(0.05, abs=0.01)


def _eyeball(centre, radius: float, subdivisions: int = 3):
    sphere = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    return np.asarray(sphere.vertices) + centre, np.asarray(sphere.faces)


def test_eye_shells_are_grouped_into_eyes_left_first():
    """A sclera and a separate iris cap are one eye; the eye at +x (the actor's left) comes first."""
    parts = []
    for x in (-30.0, 30.0):
        parts.append(_eyeball([x, 0.0, 0.0], 12.0))
        cap = trimesh.creation.icosphere(subdivisions=2, radius=12.2)
        keep = cap.vertices[:, 2] > 10.0
        faces = cap.faces[keep[cap.faces].all(1)]
        used = np.unique(faces)
        remap = np.full(len(cap.vertices), -1)
        remap[used] = np.arange(len(used))
        parts.append((cap.vertices[used] + [x, 0.0, 0.0], remap[faces]))
    points, triangles, offset = [], [], 0
    for p, t in parts:
        points.append(p)
        triangles.append(t + offset)
        offset += len(p)
    groups = eye_groups(np.vstack(points), np.vstack(triangles))
    assert len(groups) == 2
    assert np.vstack(points)[groups[0], 0].mean() > 0 > np.vstack(points)[groups[1], 0].mean()
    assert sum(len(g) for g in groups) == offset


def test_latlong_uv_inverts_latlong_directions():
    directions = latlong_directions(16, 8)
    uv = latlong_uv(directions)
    u = (np.arange(16) + 0.5) / 16
    v = 1.0 - (np.arange(8) + 0.5) / 8
    np.testing.assert_allclose(uv[..., 0], np.broadcast_to(u, (8, 16)), atol=1e-12)
    np.testing.assert_allclose(uv[..., 1], np.broadcast_to(v[:, None], (8, 16)), atol=1e-12)
    np.testing.assert_allclose(directions[3, 8], [np.sin(np.pi / 16) * np.cos(np.pi / 16), np.sin(np.pi / 16),
                                                  np.cos(np.pi / 16) ** 2], atol=1e-12)


def _lid(height: float, size: float = 60.0, z: float = 11.0):
    """A square plate in front of an eye at the origin, from ``height`` up: an upper lid closed down to it."""
    points = np.array([[-size, height, z], [size, height, z], [size, size, z], [-size, size, z]], float)
    return points, np.array([[0, 1, 2], [0, 2, 3]])


def test_eye_ao_is_open_without_lids_and_shut_where_a_lid_covers_the_eye():
    points, triangles = _lid(100.0)                    # far above: nothing covers the eye
    open_ao = eye_occlusion(Occluder(points, triangles), np.zeros(3), 10.0, 32, 16, rays=32)
    assert open_ao.min() > 0.99
    points, triangles = _lid(0.0)                      # covers the eye's upper front
    lidded = eye_occlusion(Occluder(points, triangles), np.zeros(3), 10.0, 32, 16, rays=32)
    front = slice(12, 20)
    assert lidded[4:8, front].mean() < 0.2            # just above the gaze: right under the plate
    assert lidded[9:13, front].mean() > 0.9           # below it: open
    assert lidded[8:, :4].min() > 0.99                # the lower back of the eye sees nothing of it


def test_the_driver_recovers_a_linear_map_and_the_pca_rebuilds_the_maps():
    rng = np.random.default_rng(1)
    heights = rng.normal(0, 2.0, (12, 4))
    heights[0] = 0.0                                   # the neutral
    truth = rng.normal(size=(3, 4))
    maps = 0.5 + heights @ truth.T @ rng.normal(size=(3, 40)) * 0.01
    mean, basis, weights, captured = pca_about_neutral(maps, 0, 8)
    assert len(basis) == 3 and captured == pytest.approx(1.0)
    np.testing.assert_allclose(mean + weights @ basis, maps, atol=1e-10)
    matrix, ridge = fit_driver(heights, weights)
    assert ridge <= 1e-5                               # exact data: leave-one-out wants no penalty
    np.testing.assert_allclose(drive(matrix, heights), weights, atol=1e-5)
    new = rng.normal(0, 2.0, (3, 4))                   # heights no shape had: the same linear map
    np.testing.assert_allclose(drive(matrix, new), drive(fit_driver(heights, weights, ridge=0.0)[0], new), atol=1e-4)
    # weights the joints do not explain: the chosen penalty predicts a left-out shape no worse than no change
    unexplained = rng.normal(size=weights.shape)
    _, ridge = fit_driver(heights, unexplained)
    held_out = [unexplained[i] - drive(fit_driver(np.delete(heights, i, 0), np.delete(unexplained, i, 0), ridge)[0],
                                       heights[i]) for i in range(len(heights))]
    assert ridge >= 1.0 and (np.square(held_out).sum() <= np.square(unexplained).sum())


def test_driver_joints_are_those_on_the_eye_s_rim():
    joints = np.array([[0.0, 0.0, 10.0], [0.0, 0.0, 30.0], [0.0, 9.0, 4.0], [50.0, 0.0, 0.0]])
    np.testing.assert_array_equal(driver_joints(joints, np.zeros(3), 10.0, 2), [0, 2])


# --- ingest and the stage ----------------------------------------------------------------------------------


def _write_obj(path: Path, points: np.ndarray, triangles: np.ndarray) -> None:
    path.write_text("".join(f"v {x:.5f} {y:.5f} {z:.5f}\n" for x, y, z in points)
                    + "".join(f"f {a + 1} {b + 1} {c + 1}\n" for a, b, c in triangles))


def _eyes_poking_out(session: Path, radius: float = 9.0) -> list[np.ndarray]:
    """Two eyeballs at the procedural face's eye positions, sunk so that a third of each shows, written as the
    session's rig.eyes; returns their centres."""
    from facerig_usd.geometry.mesh import read_obj

    rig = read_obj(session / "rig" / "base.obj")
    centres, points, triangles = [], [], []
    for x in (30.0, -30.0):
        near = np.flatnonzero((np.abs(rig.points[:, 0] - x) < 6) & (np.abs(rig.points[:, 1] - 40) < 6))
        surface = rig.points[near[np.argmax(rig.points[near, 2])]]
        centre = surface - [0.0, 0.0, radius / 3.0]
        p, t = _eyeball(centre, radius)
        triangles.append(t + sum(len(q) for q in points))
        points.append(p)
        centres.append(centre)
    _write_obj(session / "rig" / "eyes.obj", np.vstack(points), np.vstack(triangles))
    manifest = session / "session.json"
    data = json.loads(manifest.read_text())
    data["rig"]["eyes"] = "rig/eyes.obj"
    manifest.write_text(json.dumps(data))
    return centres


def test_ingest_fits_the_session_s_eyes(session_copy, tmp_path, capsys):
    from facerig_usd.eyes.stage_tool import read_eyes
    from facerig_usd.stage import open_actor

    centres = _eyes_poking_out(session_copy)
    assert main(["ingest", str(session_copy), "-o", str(tmp_path / "actor"), "-q"]) == 0
    eyes = read_eyes(open_actor(tmp_path / "actor"))
    assert [e.name for e in eyes] == ["EyeL", "EyeR"]
    for eye, centre in zip(eyes, centres):
        np.testing.assert_allclose(eye.centre, centre, atol=0.05)
        assert eye.radius == pytest.approx(9.0, rel=0.02)
    capsys.readouterr()
    assert main(["eyes", str(tmp_path / "actor"), "-q"]) == 2        # not aligned yet: says which stage to run
    assert "no aligned neutral (run `facerig align` first)" in capsys.readouterr().err
    assert not (tmp_path / "actor" / "layers" / "eyes.usda").exists()
    assert not (tmp_path / "actor" / "textures" / "eyes").exists()


def test_ingest_refuses_eyes_that_are_no_eyeballs(session_copy, tmp_path, capsys):
    _eyes_poking_out(session_copy)
    lens_points, lens_triangles = _eyeball([0.0, 0.0, 0.0], 10.0)        # a flat lens: no sphere fits it
    _write_obj(session_copy / "rig" / "eyes.obj", lens_points * [1.0, 1.0, 0.3], lens_triangles)
    assert main(["ingest", str(session_copy), "-o", str(tmp_path / "actor"), "-q"]) == 2
    err = capsys.readouterr().err
    assert "eyes.obj: Eye is no eyeball: its vertices lie" in err and "more than 15% of it" in err
    assert not (tmp_path / "actor" / "actor.usda").exists()
    points, triangles = zip(*[_eyeball([x, 0.0, 0.0], 9.0, 1) for x in (-60.0, 0.0, 60.0)])
    _write_obj(session_copy / "rig" / "eyes.obj", np.vstack(points),
               np.vstack([t + i * len(points[0]) for i, t in enumerate(triangles)]))
    assert main(["ingest", str(session_copy), "-o", str(tmp_path / "actor2"), "-q"]) == 2
    assert "found 3 eyes (shells that one sphere fits); rig.eyes must hold one or two eyeballs" in \
        capsys.readouterr().err


def test_eyes_needs_eyes_in_the_rig(small_session, tmp_path, capsys):
    from tests.test_maps_stage import _with_markers

    session = tmp_path / "session"
    shutil.copytree(small_session, session)
    _with_markers(session)
    assert main(["ingest", str(session), "-o", str(tmp_path / "actor"), "-q"]) == 0
    assert main(["eyes", str(tmp_path / "actor"), "-q"]) == 2
    assert "/Actor/Rig/Eyes: the rig has no eyes (give the session's rig.eyes, then `facerig ingest`)" in \
        capsys.readouterr().err


@pytest.mark.slow
def test_eyes_bakes_compresses_and_drives_the_eye_ao_that_the_render_draws(gl, small_session, tmp_path, capsys):
    from facerig_usd.eyes.stage_tool import EYE_AO
    from facerig_usd.render.stage_tool import RenderSettings, _scene
    from facerig_usd.stage import open_actor
    from tests.test_maps_stage import _with_markers

    session = tmp_path / "session"
    shutil.copytree(small_session, session)
    _with_markers(session)
    _eyes_poking_out(session)
    actor = tmp_path / "actor"
    assert main(["ingest", str(session), "-o", str(actor), "-q"]) == 0
    assert main(["align", str(actor), "-q", "--no-texture"]) == 0
    capsys.readouterr()
    assert main(["eyes", str(actor), "-q", "--size", "32", "--rays", "16", "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["eyes"] == ["EyeL", "EyeR"] and result["shapes"] == ["neutral", "smile"]
    assert 0.0 < result["ao_mean"]["neutral"] < 1.0 and result["driver_joints"]
    stage = open_actor(actor)
    basis = stage.GetPrimAtPath(EYE_AO)
    assert basis.GetAttribute("channel").Get() == "eyes"
    assert tuple(basis.GetAttribute("resolution").Get()) == (64, 16)
    assert max(basis.GetAttribute("shapeErrors").Get()) < 1e-3      # one component holds two shapes exactly
    for relative in ["mean.exr", "pca_0.exr", "shapes/neutral.exr", "shapes/smile.exr"]:
        assert (actor / "textures" / "eyes" / relative).is_file()
    assert main(["eyes", str(actor), "-q", "--size", "32", "--rays", "16"]) == 0
    assert "current, not made again" in capsys.readouterr().out

    # a solved frame's eye AO is the basis driven by its joints' heights
    assert main(["maps", str(actor), "--size", "64", "--ao-size", "16", "--ao-rays", "4", "-q"]) == 0
    assert main(["solve", str(actor), "-q"]) == 0
    capsys.readouterr()
    scene = _scene(open_actor(actor), actor, RenderSettings(frame=10.0, width=48, height=48))
    assert len(scene.eyes) == 2 and "driven by" in scene.eye_ao_source
    rest = _scene(open_actor(actor), actor, RenderSettings(width=48, height=48))
    mean = read_image(actor / "textures" / "eyes" / "mean.exr", "mean")[..., 0]
    np.testing.assert_allclose(np.hstack([e.ao for e in rest.eyes]), np.clip(mean, 0, 1), atol=1e-3)
    assert main(["render", str(actor), "-q", "--size", "48", "48", "--spp", "8", "--approximations", "lambert",
                 "--json"]) == 0
    files = json.loads(capsys.readouterr().out)["files"]
    assert set(files) == {"reference", "reference_noise", "lambert", "lambert_no_ao"}
    assert main(["validate", "--render", str(actor), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)["renders"]["rest"]
    assert {"lambert", "lambert_eyes", "lambert_eyes_no_ao"} <= set(report)
    assert report["lambert_eyes"]["pixels"] > 0 and report["lambert_eyes"]["gain"] == [1.0, 1.0, 1.0]

    assert main(["info", str(actor)]) == 0
    info = capsys.readouterr().out
    assert "eyes: 2 (EyeL radius 9.00" in info and "driven by" in info and "(/Actor/Eyes/AO)" in info

    # a driver matrix that does not fit the basis is a finding, named with the prim
    from pxr import Sdf

    layer = Sdf.Layer.FindOrOpen(str(actor / "layers" / "eyes.usda"))
    layer.GetAttributeAtPath(f"{EYE_AO}.driverMatrix").default = [0.0]
    layer.Save()
    assert main(["validate", str(actor)]) == 1
    assert "DriverMatrixMismatch" in capsys.readouterr().out


@pytest.mark.slow
def test_eyes_far_from_every_joint_are_refused_by_name(small_session, tmp_path, capsys):
    from tests.test_maps_stage import _with_markers

    session = tmp_path / "session"
    shutil.copytree(small_session, session)
    _with_markers(session)
    points, triangles = _eyeball([0.0, 0.0, 400.0], 5.0)          # floating far in front of the face
    _write_obj(session / "rig" / "eyes.obj", points, triangles)
    manifest = session / "session.json"
    data = json.loads(manifest.read_text())
    data["rig"]["eyes"] = "rig/eyes.obj"
    manifest.write_text(json.dumps(data))
    actor = tmp_path / "actor"
    assert main(["ingest", str(session), "-o", str(actor), "-q"]) == 0
    assert main(["align", str(actor), "-q", "--no-texture"]) == 0
    capsys.readouterr()
    assert main(["eyes", str(actor), "-q", "--size", "16", "--rays", "4"]) == 2
    assert "/Actor/Rig/Eyes/Eye: no joint of /Actor/Rig/Skeleton lies within two radii of the eye" in \
        capsys.readouterr().err
    assert not (actor / "layers" / "eyes.usda").exists() and not (actor / "textures" / "eyes").exists()
