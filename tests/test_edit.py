"""Art direction: an edit of the neutral carried onto every expression by deformation transfer, artists' fix
layers that survive every rebuild, and what goes stale when what is under them changes."""
from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from pxr import Sdf, Usd, Vt

from conftest import build_args, facerig_cli
from facerig_usd.edit.transfer import DeformationTransfer, naive_transfer
from facerig_usd.errors import FaceRigError


@pytest.fixture(scope="module")
def head():
    from facerig_usd.samples.heads import procedural_head

    head = procedural_head()
    shapes = {name: head.vertices + offsets for name, offsets in head.shapes.items()}
    stillness = np.max([np.linalg.norm(o, axis=1) for o in head.shapes.values()], axis=0)
    return head.vertices, head.triangles, shapes, stillness


def _compact(points: np.ndarray, centre, radius: float) -> np.ndarray:
    """A smooth bump that is exactly zero past ``radius``."""
    x = np.clip(1.0 - np.linalg.norm(points - np.asarray(centre), axis=1) / radius, 0.0, 1.0)
    return x * x * (3 - 2 * x)


def _rotation(degrees_y: float, degrees_x: float) -> np.ndarray:
    a, b = np.radians(degrees_y), np.radians(degrees_x)
    turn = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    tilt = np.array([[1, 0, 0], [0, np.cos(b), -np.sin(b)], [0, np.sin(b), np.cos(b)]])
    return turn @ tilt


@pytest.mark.parametrize("frames", ["global", "local"])
def test_an_identity_edit_changes_no_shape(head, frames):
    neutral, triangles, shapes, stillness = head
    transfer = DeformationTransfer(neutral, neutral, triangles, stillness=stillness, anchor=0.01, frames=frames)
    for name, shape in shapes.items():
        assert np.abs(transfer.transfer(shape) - shape).max() < 1e-9, name


@pytest.mark.parametrize("frames", ["global", "local"])
def test_a_rigid_edit_moves_every_shape_rigidly(head, frames):
    neutral, triangles, shapes, stillness = head
    rotation, translation = _rotation(25.0, -10.0), np.array([4.0, -7.0, 12.0])
    transfer = DeformationTransfer(neutral, neutral @ rotation.T + translation, triangles, stillness=stillness,
                                   anchor=0.01, frames=frames)
    naive = 0.0
    for name, shape in shapes.items():
        expected = shape @ rotation.T + translation
        assert np.abs(transfer.transfer(shape) - expected).max() < 1e-8, name
        naive = max(naive, np.abs(naive_transfer(neutral, shape, transfer.target) - expected).max())
    assert naive > 3.0      # adding the edit's displacement leaves the offsets unturned


def test_an_edit_far_from_a_shapes_motion_leaves_its_delta_unchanged(head):
    neutral, triangles, shapes, stillness = head
    # the nose made smaller towards its root; a brow raised 8 mm beyond the edit's reach
    root = neutral[np.argmax(neutral[:, 2])] + [0.0, 6.0, -15.0]
    edited = neutral + _compact(neutral, root, 15.0)[:, None] * (root - neutral) * 0.2
    near = (np.abs(neutral[:, 0] - 20.0) < 3) & (np.abs(neutral[:, 1] - 66.0) < 3)
    brow = neutral[near][np.argmax(neutral[near, 2])]       # on the skin above the left eye
    brow_shape = neutral + _compact(neutral, brow, 10.0)[:, None] * [0.0, 6.0, 0.0]
    assert np.linalg.norm(brow - root) > 15.0 + 10.0 + 8.0     # no triangle is both edited and moved
    still = np.maximum(stillness, np.linalg.norm(brow_shape - neutral, axis=1))
    transfer = DeformationTransfer(neutral, edited, triangles, stillness=still, anchor=0.01)
    out = transfer.transfer(brow_shape)
    assert np.abs((out - edited) - (brow_shape - neutral)).max() < 1e-8
    assert np.abs(out - edited).max() > 5.0      # the shape is still there


def test_a_jaw_that_opens_about_a_hinge_carries_a_chin_edit_with_it(head):
    """The truth is the edited chin turned by the jaw; adding the edit to the jaw-open shape leaves it unturned."""
    neutral, triangles, _, _ = head
    hinge = np.array([0.0, 14.0, 30.0])
    weight = np.clip((-10.0 - neutral[:, 1]) / 12.0, 0, 1) * np.clip((neutral[:, 1] + 100.0) / 30.0, 0, 1) * \
        np.clip((neutral[:, 2] - 40.0) / 30.0, 0, 1)
    weight = weight * weight * (3 - 2 * weight)

    def jaw(points: np.ndarray) -> np.ndarray:
        angle = np.radians(14.0) * weight
        c, s = np.cos(angle), np.sin(angle)
        p = points - hinge
        return np.column_stack([p[:, 0], c * p[:, 1] - s * p[:, 2], s * p[:, 1] + c * p[:, 2]]) + hinge

    chin = neutral[np.argmin(np.abs(neutral[:, 1] + 38.0) + 1e3 * (np.abs(neutral[:, 0]) > 3) - neutral[:, 2] * 1e-3)]
    edited = neutral + _compact(neutral, chin, 20.0)[:, None] * [0.0, 0.0, 4.0]
    shape = jaw(neutral)
    truth = jaw(edited)      # the skin's own jaw weights, carried with it
    transfer = DeformationTransfer(neutral, edited, triangles,
                                   stillness=np.linalg.norm(shape - neutral, axis=1), anchor=0.01)
    out = transfer.transfer(shape)
    rotated = (weight >= 0.99) & (np.linalg.norm(edited - neutral, axis=1) > 0.05)
    error = np.linalg.norm(out - truth, axis=1)[rotated].mean()
    naive = np.linalg.norm(naive_transfer(neutral, shape, edited) - truth, axis=1)[rotated].mean()
    assert naive > 0.3 and error < naive / 5, (error, naive)


def test_the_frames_must_be_named(head):
    neutral, triangles, _, _ = head
    with pytest.raises(FaceRigError, match="frames 'world' is not one of global, local"):
        DeformationTransfer(neutral, neutral, triangles, frames="world")


# -- the sculpt as a file ------------------------------------------------------------------------------------------


def _write_obj(path: Path, points: np.ndarray, triangles: np.ndarray) -> Path:
    lines = [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in points]
    lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in triangles]
    path.write_text("\n".join(lines) + "\n")
    return path


def test_a_sculpt_of_another_mesh_is_refused_naming_the_file_and_what_differs(head, tmp_path):
    from facerig_usd.edit.stage_tool import read_sculpt

    neutral, triangles, _, _ = head
    fewer = _write_obj(tmp_path / "fewer.obj", neutral[:-1], triangles[(triangles < len(neutral) - 1).all(1)])
    with pytest.raises(FaceRigError, match=f"fewer.obj: {len(neutral) - 1} points, the rig has {len(neutral)}"):
        read_sculpt(fewer, neutral, triangles)
    flipped = triangles.copy()
    flipped[7] = flipped[7, ::-1]
    other = _write_obj(tmp_path / "other.obj", neutral, flipped)
    with pytest.raises(FaceRigError, match=rf"other.obj: its faces are not the rig's \(triangle 7 is "
                                           rf"\[{flipped[7, 0]}, {flipped[7, 1]}, {flipped[7, 2]}\]"):
        read_sculpt(other, neutral, triangles)
    metres = _write_obj(tmp_path / "metres.obj", neutral / 1000.0, triangles)
    with pytest.raises(FaceRigError, match="metres.obj: the mesh is 0.001 times the rig's size: it is in other "
                                           "units than the actor .* pass --scale 1000"):
        read_sculpt(metres, neutral, triangles)
    assert np.abs(read_sculpt(metres, neutral, triangles, scale=1000.0) - neutral).max() < 1e-3   # 6 decimals of m


# -- on a built actor ---------------------------------------------------------------------------------------------


def _composed(actor: Path):
    from facerig_usd.actor import read_shapes
    from facerig_usd.stage import open_actor

    return read_shapes(open_actor(actor, load_payloads=False))


def _sculpt(actor: Path, path: Path, move) -> Path:
    from facerig_usd.actor import read_rig
    from facerig_usd.stage import open_actor

    rig = read_rig(open_actor(actor, load_payloads=False))
    base, _ = _composed(actor)
    return _write_obj(path, move(base), rig.triangles)


def _status(actor: Path) -> dict[str, str]:
    out = facerig_cli("status", str(actor), "--json").stdout
    return {p["layer"].removeprefix("layers/").removesuffix(".usda"): "current" if p["current"] else p["why"]
            for p in json.loads(out)}


@pytest.mark.slow
def test_an_edit_of_the_neutral_is_its_own_layer_and_the_build_redoes_what_reads_the_shapes(built_copy):
    actor, session = built_copy / "actor", built_copy / "session"
    base, shapes = _composed(actor)
    nose = base[np.argmax(base[:, 2])]
    sculpt = _sculpt(actor, built_copy / "nose.obj",
                     lambda p: p + _compact(p, nose, 25.0)[:, None] * [0.0, -2.0, -3.0])
    facerig_cli("edit", "neutral", str(actor), str(sculpt), "-q")
    state = _status(actor)
    assert state["edit"] == "current"
    for layer in ("align/neutral", "align/smile", "shapes", "maps/smile"):      # the scans' side does not change
        assert state[layer] == "current", layer
    for layer in ("regional", "solve/take01", "compress"):
        assert "layers/edit.usda new" in state[layer], (layer, state[layer])
    edited_base, edited = _composed(actor)
    assert np.abs(edited_base - np.loadtxt(sculpt, usecols=(1, 2, 3), max_rows=len(base))).max() < 1e-4
    for name in shapes:     # a smaller nose in every expression, each shape's own motion kept away from it
        far = _compact(base, nose, 40.0) == 0
        assert np.abs((edited[name] - edited_base)[far] - (shapes[name] - base)[far]).max() < 0.05, name
    report = facerig_cli(*build_args(session, actor), "--json")
    ran = {s["stage"]: s["ran"] for s in json.loads(report.stdout)["stages"]}
    assert ran["align"] == [] and ran["maps"] == [] and ran["edit"] == []
    assert ran["solve"] and ran["compress"] and ran["render"]
    assert all(v == "current" for v in _status(actor).values())

    # an identity edit: every blendshape as the shapes layer has it (float32 offsets)
    facerig_cli("edit", "neutral", str(actor), "--remove")
    assert not (actor / "layers" / "edit.usda").exists() and not (actor / "edits").exists()
    base, shapes = _composed(actor)
    facerig_cli("edit", "neutral", str(actor), str(_sculpt(actor, built_copy / "same.obj", lambda p: p)), "-q")
    again_base, again = _composed(actor)
    assert np.abs(again_base - base).max() < 1e-5
    assert all(np.abs(again[n] - shapes[n]).max() < 1e-4 for n in shapes)


def _fix_smile(actor: Path, lift: float) -> None:
    """What an artist does in a DCC: the fix layer as the edit target, the smile's offsets changed, saved."""
    from facerig_usd.stage import open_actor

    stage = open_actor(actor, load_payloads=False)
    layer = Sdf.Layer.FindOrOpen(str(actor / "layers" / "fixes" / "lips.usda"))
    stage.SetEditTarget(Usd.EditTarget(layer))
    offsets = stage.GetPrimAtPath("/Actor/Rig/Head/smile").GetAttribute("offsets")
    values = np.array(offsets.Get())
    values[:20] += [0.0, lift, 0.0]
    offsets.Set(Vt.Vec3fArray.FromNumpy(values.astype(np.float32)))
    layer.Save()


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _rescale_rig(session: Path, factor: float, flip_first_face: bool = False) -> None:
    manifest = json.loads((session / "session.json").read_text())
    rig = session / manifest["rig"]["mesh"]
    lines = rig.read_text().splitlines()
    vertices = np.array([[float(x) for x in line.split()[1:4]] for line in lines if line.startswith("v ")])
    centre = vertices.mean(0)
    out, index, flipped = [], 0, False
    for line in lines:
        if line.startswith("v "):
            x, y, z = centre + (vertices[index] - centre) * factor
            out.append(f"v {x:.6f} {y:.6f} {z:.6f}")
            index += 1
        elif line.startswith("f ") and flip_first_face and not flipped:
            corners = line.split()[1:]
            out.append("f " + " ".join(corners[::-1]))
            flipped = True
        else:
            out.append(line)
    rig.write_text("\n".join(out) + "\n")


@pytest.mark.slow
def test_a_fix_survives_rebuilds_byte_for_byte_and_is_stale_once_the_alignment_under_it_changes(built_copy):
    actor, session = built_copy / "actor", built_copy / "session"
    facerig_cli("fixes", str(actor), "--new", "lips", "--note", "the upper lip, thinner")
    _fix_smile(actor, 0.8)
    fix = actor / "layers" / "fixes" / "lips.usda"
    made = _sha(fix)
    _, before = _composed(actor)
    facerig_cli(*build_args(session, actor))
    listing = facerig_cli("fixes", str(actor)).stdout
    assert "layers/fixes/lips.usda" in listing and "/Actor/Rig/Head/smile: offsets" in listing
    assert "STALE" not in listing
    assert _sha(fix) == made
    validate = facerig_cli("validate", str(actor)).stdout
    assert "StaleFix" not in validate

    # a rig update of the same topology and new proportions: alignment again from the new rig, the fix kept
    _rescale_rig(session, 1.01)
    report = json.loads(facerig_cli(*build_args(session, actor), "--json").stdout)
    ran = {s["stage"]: s["ran"] for s in report["stages"]}
    assert ran["align"] == ["neutral", "smile", "jawOpen"]
    assert _sha(fix) == made
    _, after = _composed(actor)
    assert np.abs(after["smile"] - before["smile"]).max() > 0.1         # the new rig's alignment
    stage = Usd.Stage.Open(str(actor / "actor.usda"))
    assert stage.GetPrimAtPath("/Actor/Rig/Head/smile").GetAttribute("offsets").GetPropertyStack()[0].layer \
        .realPath == str(fix)                                           # and the fix on top of it
    validate = facerig_cli("validate", str(actor)).stdout
    assert "WARNING faceRig:StaleFixes.StaleFix" in validate
    assert "layers/fixes/lips.usda overrides /Actor/Rig/Head/smile, whose shape under it changed since the fix " \
           "was made" in validate
    assert "/Actor/Rig/Head/smile: offsets STALE" in facerig_cli("fixes", str(actor)).stdout
    assert facerig_cli("fixes", str(actor), "--strict", check=False).returncode == 1
    facerig_cli("fixes", str(actor), "--stamp", "lips")
    assert "StaleFix" not in facerig_cli("validate", str(actor)).stdout

    # a rig of another topology is refused by the fix, naming it, before anything is written
    layers = {p: _sha(p) for p in actor.glob("layers/**/*.usda")}
    _rescale_rig(session, 1.0, flip_first_face=True)
    done = facerig_cli(*build_args(session, actor), check=False)
    assert done.returncode != 0
    assert "the new rig's topology" in done.stderr + done.stdout
    assert "layers/fixes/lips.usda was made on" in done.stderr + done.stdout
    assert {p: _sha(p) for p in actor.glob("layers/**/*.usda")} == layers
    shutil.rmtree(built_copy / "session")


def test_a_usd_sculpt_is_read_in_its_own_units_and_a_mesh_is_picked_by_its_point_count(head, tmp_path):
    from pxr import UsdGeom

    from facerig_usd.actor import set_mesh
    from facerig_usd.edit.stage_tool import read_sculpt

    neutral, triangles, _, _ = head
    path = tmp_path / "sculpt.usda"
    stage = Usd.Stage.CreateNew(str(path))
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)                   # a DCC that exports in metres
    set_mesh(UsdGeom.Mesh.Define(stage, "/World/Other"), neutral[:30] / 1000.0, triangles[:1])
    set_mesh(UsdGeom.Mesh.Define(stage, "/World/Face"), neutral / 1000.0 + [0.0, 0.0, 0.002], triangles)
    stage.Save()
    points = read_sculpt(path, neutral, triangles, meters_per_unit=0.001)
    assert np.abs(points - (neutral + [0.0, 0.0, 2.0])).max() < 1e-3        # float32 metres, read as mm
    with pytest.raises(FaceRigError, match=r"sculpt.usda: no mesh at /World/Nose \(its meshes: /World/Other, "
                                           r"/World/Face\)"):
        read_sculpt(path, neutral, triangles, prim="/World/Nose", meters_per_unit=0.001)
