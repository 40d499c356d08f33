"""The teeth: AO from a light in front, the jaw's motion, ingest of rig.teeth and each scan's lower_teeth, and
`facerig teeth` feeding the render."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import trimesh

from facerig_usd.cli import main
from facerig_usd.maps.occlusion import Occluder
from facerig_usd.teeth.occlusion import apply_rigid, cone_directions, frontal_occlusion, jaw_points, mouth_joints


def _plate(x0: float, x1: float, y0: float, y1: float, z: float):
    points = np.array([[x0, y0, z], [x1, y0, z], [x1, y1, z], [x0, y1, z]], float)
    return points, np.array([[0, 1, 2], [0, 2, 3]])


def test_cone_directions_fill_the_cone_evenly():
    d = cone_directions(400, 30.0)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0)
    angles = np.degrees(np.arccos(d[:, 2]))
    assert angles.max() <= 30.0 + 1e-9 and angles.min() < 2.0
    # an even spread over the cap's solid angle: half the directions within the half-solid-angle ring
    half = np.degrees(np.arccos(1.0 - 0.5 * (1.0 - np.cos(np.radians(30.0)))))
    assert np.mean(angles < half) == pytest.approx(0.5, abs=0.01)
    np.testing.assert_allclose(d.mean(0)[:2], 0.0, atol=0.01)


def test_frontal_occlusion_is_open_shut_and_half_as_the_geometry_says():
    front = np.array([0.0, 0.0, 1.0])
    points = np.zeros((1, 3))
    facing = np.array([[0.0, 0.0, 1.0]])
    far = Occluder(*_plate(-50, 50, 200, 300, 10))                    # nothing in front
    assert frontal_occlusion(far, points, facing, front, rays=128)[0] == pytest.approx(1.0)
    assert frontal_occlusion(far, points, -facing, front, rays=128)[0] == 0.0     # faces away from the light
    shut = Occluder(*_plate(-50, 50, -50, 50, 10))                    # a lip right in front
    assert frontal_occlusion(shut, points, facing, front, rays=128)[0] == 0.0
    half = Occluder(*_plate(0, 50, -50, 50, 10))                      # covers the directions with x > 0
    values = frontal_occlusion(half, np.zeros((64, 3)), np.tile(facing, (64, 1)), front, rays=128)
    assert values.mean() == pytest.approx(0.5, abs=0.02)
    # a surface tilted 45 degrees from the light: the directions it faces are weighed by their cosine, and with
    # nothing in the way it still receives all the light it could
    tilted = np.array([[np.sqrt(0.5), 0.0, np.sqrt(0.5)]])
    assert frontal_occlusion(far, points, tilted, front, rays=128)[0] == pytest.approx(1.0)


def test_the_jaw_blends_as_blendshapes_do():
    rest = np.random.default_rng(0).normal(size=(20, 3)) * 10.0
    angle = np.radians(12.0)
    open_jaw = np.eye(4)
    open_jaw[1:3, 1:3] = [[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]]
    open_jaw[:3, 3] = [0.0, -2.0, 1.0]
    slide = np.eye(4)
    slide[0, 3] = 3.0
    transforms = np.stack([np.eye(4), open_jaw, slide])
    np.testing.assert_allclose(jaw_points(rest, transforms, [0.0, 0.0, 0.0]), rest)
    np.testing.assert_allclose(jaw_points(rest, transforms, [0.0, 1.0, 0.0]), apply_rigid(open_jaw, rest))
    both = jaw_points(rest, transforms, [0.0, 0.5, 1.0])
    np.testing.assert_allclose(both, rest + 0.5 * (apply_rigid(open_jaw, rest) - rest) + [3.0, 0.0, 0.0])


def test_mouth_joints_are_the_nearest_to_the_incisors():
    teeth = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 20.0], [5.0, 0.0, 19.5]])   # the front: z near 20
    joints = np.array([[0.0, 0.0, 25.0], [0.0, 0.0, -3.0], [0.0, 40.0, 20.0], [4.0, 0.0, 22.0]])
    np.testing.assert_array_equal(mouth_joints(joints, teeth, np.array([0.0, 0.0, 1.0]), 2, 30.0), [3, 0])
    assert len(mouth_joints(joints, teeth, np.array([0.0, 0.0, 1.0]), 8, 30.0)) == 3   # the far one is left out


# --- ingest and the stage ----------------------------------------------------------------------------------


def _write_obj(path: Path, points: np.ndarray, triangles: np.ndarray) -> None:
    path.write_text("".join(f"v {x:.5f} {y:.5f} {z:.5f}\n" for x, y, z in points)
                    + "".join(f"f {a + 1} {b + 1} {c + 1}\n" for a, b, c in triangles))


JAW_DROP = 20.0


def _teeth_in_front_of_the_mouth(session: Path) -> tuple[np.ndarray, np.ndarray]:
    """Two slabs in front of the procedural face's mouth as the session's rig.teeth: the upper one in front and
    larger, the lower one right behind it (so the upper hides it from a light in front); the smile scan's jaw
    drops the lower one out from behind. Returns the two slabs' centres."""
    from facerig_usd.geometry.mesh import read_obj

    rig = read_obj(session / "rig" / "base.obj")
    near = np.flatnonzero((np.abs(rig.points[:, 0]) < 8) & (np.abs(rig.points[:, 1] + 8) < 4))
    mouth = rig.points[near[np.argmax(rig.points[near, 2])]]
    centres = [mouth + [0.0, 0.0, 8.0], mouth + [0.0, 0.0, 4.0]]
    for row, centre, extents in zip(("upper", "lower"), centres, ([40.0, 30.0, 2.0], [16.0, 6.0, 2.0])):
        box = trimesh.creation.box(extents=extents)
        _write_obj(session / "rig" / f"teeth_{row}.obj", np.asarray(box.vertices) + centre, np.asarray(box.faces))
    manifest = session / "session.json"
    data = json.loads(manifest.read_text())
    data["rig"]["teeth"] = {"upper": "rig/teeth_upper.obj", "lower": "rig/teeth_lower.obj"}
    for scan in data["scans"]:
        if scan["name"] == "smile":
            jaw = np.eye(4)
            jaw[1, 3] = -JAW_DROP
            scan["lower_teeth"] = jaw.reshape(-1).tolist()
    manifest.write_text(json.dumps(data))
    return np.array(centres)


def test_ingest_refuses_a_jaw_that_is_not_rigid(session_copy, tmp_path, capsys):
    _teeth_in_front_of_the_mouth(session_copy)
    manifest = session_copy / "session.json"
    data = json.loads(manifest.read_text())
    data["scans"][1]["lower_teeth"] = (np.diag([1.0, 1.1, 1.0, 1.0])).reshape(-1).tolist()
    manifest.write_text(json.dumps(data))
    assert main(["ingest", str(session_copy), "-o", str(tmp_path / "actor"), "-q"]) == 2
    assert ("scans[1].lower_teeth: is not a rigid motion (its upper-left 3 x 3 is 0.21 from orthonormal); the "
            "lower teeth move with the jaw, without scale or shear") in capsys.readouterr().err
    data["scans"][1]["lower_teeth"] = [1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 5, 1]
    manifest.write_text(json.dumps(data))
    assert main(["ingest", str(session_copy), "-o", str(tmp_path / "actor"), "-q"]) == 2
    assert ("scans[1].lower_teeth: the last row must be 0 0 0 1 (a row-major matrix acting on column vectors), "
            "not 0 0 5 1") in capsys.readouterr().err
    assert not (tmp_path / "actor" / "actor.usda").exists()
    data["scans"][1].pop("lower_teeth")
    manifest.write_text(json.dumps(data))
    (session_copy / "rig" / "teeth_lower.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\n")
    assert main(["ingest", str(session_copy), "-o", str(tmp_path / "actor"), "-q"]) == 2
    assert "teeth_lower.obj: the lower teeth mesh (rig.teeth.lower) has no faces" in capsys.readouterr().err
    assert not (tmp_path / "actor" / "actor.usda").exists()


def test_teeth_needs_teeth_in_the_rig(session_copy, tmp_path, capsys):
    assert main(["ingest", str(session_copy), "-o", str(tmp_path / "actor"), "-q"]) == 0
    assert main(["teeth", str(tmp_path / "actor"), "-q"]) == 2
    assert "/Actor/Rig/Teeth: the rig has no teeth (give the session's rig.teeth, then `facerig ingest`)" in \
        capsys.readouterr().err
    assert main(["teeth", str(tmp_path / "actor"), "-q", "--front", "0", "0", "0"]) == 2
    assert "--front must be a nonzero direction" in capsys.readouterr().err
    assert not (tmp_path / "actor" / "layers" / "teeth.usda").exists()


@pytest.mark.slow
def test_teeth_bakes_the_frontal_ao_that_the_jaw_uncovers_and_the_render_draws(gl, small_session, tmp_path,
                                                                                 capsys):
    from facerig_usd.render.stage_tool import RenderSettings, _scene
    from facerig_usd.stage import open_actor
    from facerig_usd.teeth.stage_tool import TEETH_AO, read_teeth
    from tests.test_maps_stage import _with_markers

    session = tmp_path / "session"
    shutil.copytree(small_session, session)
    _with_markers(session)
    _teeth_in_front_of_the_mouth(session)
    actor = tmp_path / "actor"
    assert main(["ingest", str(session), "-o", str(actor), "-q"]) == 0
    rows = read_teeth(open_actor(actor))
    assert [r.row for r in rows] == ["upper", "lower"] and all(len(r.points) == 8 for r in rows)
    capsys.readouterr()
    assert main(["teeth", str(actor), "-q"]) == 2                    # not aligned yet: says which stage to run
    assert "no aligned neutral (run `facerig align` first)" in capsys.readouterr().err
    assert main(["align", str(actor), "-q", "--no-texture"]) == 0
    capsys.readouterr()
    assert main(["teeth", str(actor), "-q", "--rays", "64", "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["rows"] == ["upper", "lower"] and result["shapes"] == ["neutral", "smile"]
    assert result["jaw_at_rest"] == [] and result["driver_joints"]     # the neutral needs no jaw
    stage = open_actor(actor)
    basis = stage.GetPrimAtPath(TEETH_AO)
    assert basis.GetAttribute("channel").Get() == "teeth" and basis.GetAttribute("storage").Get() == "vertex"
    assert [str(t) for t in basis.GetRelationship("vertexMeshes").GetTargets()] == [r.path for r in rows]
    maps = np.asarray(basis.GetAttribute("vertexMean").Get())
    weights = np.asarray(basis.GetAttribute("shapeWeights").Get())
    components = np.asarray(basis.GetAttribute("vertexBasis").Get()).reshape(len(weights) // 2, -1)
    smile = maps + weights[len(weights) // 2:] @ components
    lower = rows[1].points
    front = np.flatnonzero(lower[:, 2] > lower[:, 2].mean())        # the lower slab's front corners
    assert maps[8:][front].max() < 0.05                               # behind the upper slab: no frontal light
    assert smile[8:][front].min() > 0.9                               # the jaw dropped: in the light
    upper_front = np.flatnonzero(rows[0].points[:, 2] > rows[0].points[:, 2].mean())
    assert maps[:8][upper_front].min() > 0.9 and smile[:8][upper_front].min() > 0.9
    assert main(["teeth", str(actor), "-q", "--rays", "64"]) == 0
    assert "current, not made again" in capsys.readouterr().out
    assert main(["validate", str(actor)]) == 0
    capsys.readouterr()

    # the render: at rest the neutral's AO and the lower row at rest; a solved frame moves the lower row by the
    # frame's jaw and drives the AO by its joints
    assert main(["maps", str(actor), "--size", "64", "--ao-size", "16", "--ao-rays", "4", "-q"]) == 0
    rest = _scene(open_actor(actor), actor, RenderSettings(width=48, height=48))
    assert rest.teeth is not None and "mean (the neutral)" in rest.teeth_ao_source
    np.testing.assert_allclose(rest.teeth.ao.reshape(-1), maps[np.concatenate(
        [rows[0].triangles, rows[1].triangles + 8])].reshape(-1), atol=1e-6)
    assert main(["solve", str(actor), "-q"]) == 0
    capsys.readouterr()
    frames = [_scene(open_actor(actor), actor, RenderSettings(frame=float(f), width=48, height=48))
              for f in range(0, 20, 4)]
    assert all("driven by" in f.teeth_ao_source for f in frames)
    upper_corners = rest.teeth.positions[:len(rows[0].triangles)]
    drops = []
    for frame in frames:
        np.testing.assert_allclose(frame.teeth.positions[:len(rows[0].triangles)], upper_corners)
        moved = frame.teeth.positions[len(rows[0].triangles):] - rest.teeth.positions[len(rows[0].triangles):]
        np.testing.assert_allclose(moved[..., [0, 2]], 0.0, atol=1e-9)   # the jaw only drops
        drops.append(-moved[..., 1].mean())
    assert min(drops) >= -1e-9 and max(drops) <= JAW_DROP + 1e-6 and max(drops) > 0.1 * JAW_DROP
    assert main(["render", str(actor), "-q", "--size", "48", "48", "--spp", "8", "--approximations", "lambert",
                 "--json"]) == 0
    files = json.loads(capsys.readouterr().out)["files"]
    assert set(files) == {"reference", "reference_noise", "lambert", "lambert_no_ao"}
    assert main(["validate", "--render", str(actor), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)["renders"]["rest"]
    assert {"lambert", "lambert_teeth", "lambert_teeth_no_ao"} <= set(report)
    assert report["lambert_teeth"]["pixels"] > 0
    assert main(["info", str(actor)]) == 0
    info = capsys.readouterr().out
    assert "teeth: upper row 8 vertices (/Actor/Rig/Teeth/Upper), lower row 8 vertices" in info
    assert "PCA basis teeth: 1 components x 1 regions per vertex of 16" in info

    # per-vertex values that do not fit the teeth are a finding, named with the prim
    from pxr import Sdf

    layer = Sdf.Layer.FindOrOpen(str(actor / "layers" / "teeth.usda"))
    layer.GetAttributeAtPath(f"{TEETH_AO}.vertexMean").default = [0.5] * 15
    layer.Save()
    assert main(["validate", str(actor)]) == 1
    out = capsys.readouterr().out
    assert "VertexStorageMismatch" in out and "15 vertexMean values for 16 vertices of 2 vertexMeshes" in out
