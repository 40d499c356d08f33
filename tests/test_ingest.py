from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from pxr import Usd, UsdGeom

from facerig_usd import FaceRigError
from facerig_usd.capture.ingest import ingest
from facerig_usd.geometry.mesh import clean_faces, merge_seams
from facerig_usd.capture.manifest import read_manifest
from facerig_usd.cli import main
from facerig_usd.samples.make import make_session
from facerig_usd.validators import validate_stage


@pytest.fixture(scope="module")
def session(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("ingest") / "session"
    make_session(out, scans=3, scan_faces=4000, texture_size=128, frames=30, seed=11)
    return out


@pytest.fixture(scope="module")
def actor(session, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("ingest") / "actor"
    assert ingest(session, out).problems == []
    return out


def _copy(session: Path, tmp_path: Path) -> Path:
    target = tmp_path / "session"
    shutil.copytree(session, target)
    return target


def test_ingested_actor_is_valid(actor):
    stage = Usd.Stage.Open(str(actor / "actor.usda"))
    assert validate_stage(stage) == []
    assert UsdGeom.GetStageMetersPerUnit(stage) == 0.001


def test_scans_are_cleaned_payloads(session, actor):
    stage = Usd.Stage.Open(str(actor / "actor.usda"), Usd.Stage.LoadNone)
    scan = stage.GetPrimAtPath("/Actor/Capture/smile")
    assert scan.HasAPI("FaceRigScanAPI") and not scan.IsLoaded()
    truth = np.load(session / "truth" / "scans" / "smile.npz", allow_pickle=False)
    assert scan.GetAttribute("faceRig:scan:removedFaceCount").Get() == int(truth["injected_degenerate_faces"])
    scan.Load()
    indices = np.asarray(scan.GetAttribute("faceVertexIndices").Get())
    assert len(indices) == 3 * scan.GetAttribute("faceRig:scan:triangleCount").Get()
    faces = indices.reshape(-1, 3)
    points = np.asarray(scan.GetAttribute("points").Get())
    assert len(clean_faces(points, faces)) == len(faces)  # nothing left to clean
    st = UsdGeom.PrimvarsAPI(scan).GetPrimvar("st")
    assert st.GetInterpolation() == UsdGeom.Tokens.faceVarying and len(st.GetIndices()) == len(indices)


def test_rig_regions_and_markers(session, actor):
    stage = Usd.Stage.Open(str(actor / "actor.usda"))
    head = stage.GetPrimAtPath("/Actor/Rig/Head")
    names = [n.split(":", 1)[1] for n in head.GetAppliedSchemas() if n.startswith("FaceRigRegionAPI:")]
    assert len(names) == 8
    total = sum(np.asarray(head.GetAttribute(f"faceRegion:{n}:vertexWeights").Get()) for n in names)
    np.testing.assert_allclose(total, 1.0, atol=1e-5)
    markers = json.loads((session / "rig" / "markers.json").read_text())
    locators = stage.GetPrimAtPath("/Actor/Rig/Markers")
    assert list(locators.GetAttribute("names").Get()) == list(markers)
    assert list(locators.GetAttribute("vertexIndices").Get()) == list(markers.values())


def test_mocap_gaps_have_zero_confidence(session, actor):
    import ezc3d

    stage = Usd.Stage.Open(str(actor / "actor.usda"))
    take = stage.GetPrimAtPath("/Actor/Mocap/take01")
    raw = np.asarray(ezc3d.c3d(str(session / "mocap" / "take01.c3d"))["data"]["points"])[:3].transpose(2, 1, 0)
    assert take.GetAttribute("positions").GetTimeSamples() == list(range(30))
    for frame in (0, 17, 29):
        seen = np.asarray(take.GetAttribute("confidence").Get(frame)) > 0
        assert np.array_equal(seen, np.isfinite(raw[frame]).all(1))
        np.testing.assert_allclose(np.asarray(take.GetAttribute("positions").Get(frame))[seen], raw[frame][seen],
                                   atol=1e-3)


def test_scan_without_texture_is_reported_and_the_rest_ingested(session, tmp_path):
    copy = _copy(session, tmp_path)
    manifest = json.loads((copy / "session.json").read_text())
    del manifest["scans"][1]["texture"]
    (copy / "session.json").write_text(json.dumps(manifest))
    code = main(["ingest", str(copy), "-o", str(tmp_path / "actor")])
    assert code == 1
    stage = Usd.Stage.Open(str(tmp_path / "actor" / "actor.usda"))
    assert stage.GetPrimAtPath("/Actor/Capture/neutral") and stage.GetPrimAtPath("/Actor/Capture/jawOpen")
    assert not stage.GetPrimAtPath("/Actor/Capture/smile")


def test_a_scan_wound_inward_is_ingested_facing_out(session, actor, tmp_path, capsys):
    """A scanner that winds its faces the other way: ingest reverses them (and their UVs' corners), so the scan
    stored is the one an outward-wound export gives; measured worse without (benchmarks/HISTORY.md)."""
    copy = _copy(session, tmp_path)
    obj = copy / "scans" / "smile.obj"
    lines = [("f " + " ".join(line.split()[:0:-1])) if line.startswith("f ") else line
             for line in obj.read_text().splitlines()]
    obj.write_text("\n".join(lines) + "\n")
    assert main(["ingest", str(copy), "-o", str(tmp_path / "actor")]) == 0
    assert (f"scan 'smile' ({obj.resolve()}): its faces were wound inward; ingested with their winding "
            "reversed, to face out") in capsys.readouterr().err
    stages = [Usd.Stage.Open(str(a / "actor.usda")) for a in (actor, tmp_path / "actor")]
    for name in ("faceVertexIndices", "points"):
        one, two = (np.asarray(stage.GetPrimAtPath("/Actor/Capture/smile").GetAttribute(name).Get())
                    for stage in stages)
        np.testing.assert_array_equal(one, two)
    one, two = (UsdGeom.PrimvarsAPI(stage.GetPrimAtPath("/Actor/Capture/smile")).GetPrimvar("st") for stage in stages)
    np.testing.assert_array_equal(np.asarray(one.GetIndices()), np.asarray(two.GetIndices()))
    np.testing.assert_array_equal(np.asarray(one.Get()), np.asarray(two.Get()))
    neutral = stages[1].GetPrimAtPath("/Actor/Capture/neutral")   # the others as they were
    np.testing.assert_array_equal(np.asarray(neutral.GetAttribute("faceVertexIndices").Get()),
                                  np.asarray(stages[0].GetPrimAtPath("/Actor/Capture/neutral")
                                             .GetAttribute("faceVertexIndices").Get()))


def test_empty_scan_message(session, tmp_path):
    copy = _copy(session, tmp_path)
    (copy / "scans" / "jawOpen.obj").write_text("# nothing here\n")
    problems = ingest(copy, tmp_path / "actor").problems
    assert problems == [f"scan 'jawOpen' ({(copy / 'scans' / 'jawOpen.obj').resolve()}): mesh is empty"]


def test_units_are_converted(session, tmp_path, actor):
    copy = _copy(session, tmp_path)
    manifest = json.loads((copy / "session.json").read_text())
    manifest["units"] = "cm"
    (copy / "session.json").write_text(json.dumps(manifest))
    ingest(copy, tmp_path / "actor")
    stage_cm = Usd.Stage.Open(str(tmp_path / "actor" / "actor.usda"))
    stage_mm = Usd.Stage.Open(str(actor / "actor.usda"))
    in_cm = np.asarray(stage_cm.GetPrimAtPath("/Actor/Rig/Head").GetAttribute("points").Get())
    in_mm = np.asarray(stage_mm.GetPrimAtPath("/Actor/Rig/Head").GetAttribute("points").Get())
    np.testing.assert_allclose(in_cm, 10 * in_mm, rtol=1e-6)
    assert stage_cm.GetDefaultPrim().GetAttribute("faceRig:captureUnits").Get() == "cm"


@pytest.mark.parametrize("edit, message", [
    (lambda m: m.update(version=2), "manifest version 2 is not 1, the one this facerig-usd reads"),
    (lambda m: m["scans"][0].update(mesh="scans/missing.obj"), "scans[0].mesh names scans/missing.obj, which does not exist"),
    (lambda m: m["scans"][1].update(name="../evil"), "scans[1].name: '../evil' must be a plain identifier (ASCII letters, digits and _, not starting with a digit)"),
    (lambda m: m["scans"][1].update(neutral=True), "exactly one scan must be marked neutral, found 2 (neutral, smile)"),
    (lambda m: m["scans"][1].update(name="sourire_é"), "scans[1].name: 'sourire_é' must be a plain identifier (ASCII letters, digits and _, not starting with a digit)"),
    (lambda m: m["scans"][1].update(name="a" * 10000), "scans[1].name: a name of 10000 characters ('aaaaaaaaaaaaaaaaaaaa'...); names are at most 64 (they name files and prims)"),
    (lambda m: m.update(units="inch"), "units: 'inch' is not one of ['mm', 'cm', 'm']"),
])
def test_manifest_errors(session, tmp_path, edit, message):
    copy = _copy(session, tmp_path)
    manifest = json.loads((copy / "session.json").read_text())
    edit(manifest)
    (copy / "session.json").write_text(json.dumps(manifest))
    with pytest.raises(FaceRigError) as error:
        read_manifest(copy)
    assert str(error.value) == f"{(copy / 'session.json').resolve()}: {message}"
    assert main(["ingest", str(copy), "-o", str(tmp_path / "actor")]) == 2
    assert not (tmp_path / "actor").exists()


def test_seam_copies_a_little_apart_are_welded_and_near_vertices_are_not():
    """A grid split along a UV seam, the copies up to 2% of an edge apart (as each side's normal moves them):
    one surface again, every copy at the mean of its pair; vertices 30% of an edge apart stay two."""
    rng = np.random.default_rng(0)
    n = 8
    xs, ys = np.meshgrid(np.arange(n, dtype=float), np.arange(n, dtype=float))
    grid = np.stack([xs.ravel(), ys.ravel(), np.zeros(n * n)], 1)
    faces = np.array([(r * n + c, r * n + c + 1, (r + 1) * n + c + 1) for r in range(n - 1) for c in range(n - 1)]
                     + [(r * n + c, (r + 1) * n + c + 1, (r + 1) * n + c) for r in range(n - 1) for c in range(n - 1)])
    seam = np.flatnonzero(grid[:, 0] == 3)                  # the column the two charts share
    copies = grid[seam] + rng.uniform(-0.01, 0.01, (len(seam), 3))
    points = np.concatenate([grid, copies])
    split = faces.copy()
    right = (grid[faces].mean(1)[:, 0] > 3)                 # the right chart uses the copies
    remap = np.arange(len(grid))
    remap[seam] = len(grid) + np.arange(len(seam))
    split[right] = remap[faces[right]]
    welded, welded_faces = merge_seams(points, split)
    assert len(welded) == n * n
    index = dict(zip(split.ravel().tolist(), welded_faces.ravel().tolist()))  # old vertex -> welded vertex
    for k, vertex in enumerate(seam):
        assert index[vertex] == index[len(grid) + k]
        np.testing.assert_allclose(welded[index[vertex]], 0.5 * (grid[vertex] + copies[k]), atol=1e-12)
    others = np.setdiff1d(np.arange(len(grid)), seam)
    np.testing.assert_array_equal(welded[[index[v] for v in others]], grid[others])
    near = np.concatenate([grid, grid[:1] + [0.3, 0.0, 0.0]])
    assert len(merge_seams(near, faces)[0]) == n * n + 1
