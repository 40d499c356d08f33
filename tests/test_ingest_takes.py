"""Takes as mocap systems write them: the file's own units, its frame rate in the stage's time codes, Vicon's
subject prefixes, occlusion as residual -1; and `facerig info` listing the takes."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from pxr import Usd

from facerig_usd.capture.ingest import ingest
from facerig_usd.cli import main
from facerig_usd.samples.make import make_session
from facerig_usd.samples.mocap import write_c3d


@pytest.fixture(scope="module")
def session(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("takes") / "session"
    make_session(out, scans=1, scan_faces=2000, texture_size=64, frames=12, seed=5)
    return out


def _take(session: Path, tmp_path: Path, *, labels=None, fps: float = 30.0, units: str = "mm",
          entry: dict | None = None) -> tuple[Path, np.ndarray, list[str]]:
    """A copy of the session whose take is rewritten: its first frames' markers, labelled ``labels(name)``, at
    ``fps`` with POINT:UNITS ``units``, a sample occluded; the manifest entry updated with ``entry``."""
    import ezc3d

    copy = tmp_path / "session"
    shutil.copytree(session, copy)
    path = copy / "mocap" / "take01.c3d"
    c3d = ezc3d.c3d(str(path))
    names = [str(n) for n in c3d["parameters"]["POINT"]["LABELS"]["value"]]
    points = np.asarray(c3d["data"]["points"])[:3].transpose(2, 1, 0).copy()     # (frames, markers, 3) in mm
    points[3, 2] = np.nan
    scale = {"mm": 1.0, "cm": 0.1, "m": 0.001}[units]
    write_c3d(path, [labels(n) for n in names] if labels else names, points * scale, fps)
    if units != "mm":
        data = ezc3d.c3d(str(path))
        data["parameters"]["POINT"]["UNITS"]["value"] = [units]
        data.write(str(path))
    manifest = json.loads((copy / "session.json").read_text())
    for key, value in (entry or {}).items():
        if value is None:
            manifest["takes"][0].pop(key, None)
        else:
            manifest["takes"][0][key] = value
    (copy / "session.json").write_text(json.dumps(manifest))
    return copy, points, names


def test_a_take_in_mm_inside_a_cm_session_comes_in_at_its_own_scale(session, tmp_path):
    copy, points, _ = _take(session, tmp_path, units="cm")
    manifest = json.loads((copy / "session.json").read_text())
    manifest["units"] = "m"                       # the session's meshes in metres, the take in centimetres
    (copy / "session.json").write_text(json.dumps(manifest))
    ingest(copy, tmp_path / "actor")
    stage = Usd.Stage.Open(str(tmp_path / "actor" / "actor.usda"))
    take = stage.GetPrimAtPath("/Actor/Mocap/take01")
    seen = np.isfinite(points[0]).all(1)
    np.testing.assert_allclose(np.asarray(take.GetAttribute("positions").Get(0))[seen], points[0][seen], rtol=1e-5,
                               atol=1e-3)


def test_a_take_whose_units_contradict_its_manifest_entry_is_refused(session, tmp_path, capsys):
    copy, _, _ = _take(session, tmp_path, entry={"units": "cm"})
    assert main(["ingest", str(copy), "-o", str(tmp_path / "actor")]) == 2
    err = capsys.readouterr().err.strip()
    assert err == (f"facerig: error: {(copy / 'mocap' / 'take01.c3d').resolve()}: take 'take01' is in mm "
                   "(POINT:UNITS) but the manifest says cm")
    assert not (tmp_path / "actor" / "actor.usda").exists()


def test_a_60_fps_take_is_timed_in_the_stage_s_time_codes(session, tmp_path, capsys):
    copy, points, _ = _take(session, tmp_path, fps=60.0, entry={"fps": None})   # the file's rate, not 30
    ingest(copy, tmp_path / "actor")
    stage = Usd.Stage.Open(str(tmp_path / "actor" / "actor.usda"))
    take = stage.GetPrimAtPath("/Actor/Mocap/take01")
    assert stage.GetTimeCodesPerSecond() == 30
    assert take.GetAttribute("faceRig:take:framesPerSecond").Get() == 60
    times = take.GetAttribute("positions").GetTimeSamples()
    assert times == [f * 0.5 for f in range(len(points))]            # 12 frames at 60 fps: 0.2 s of stage time
    seen = np.isfinite(points[5]).all(1)
    np.testing.assert_allclose(np.asarray(take.GetAttribute("positions").Get(2.5))[seen], points[5][seen], atol=1e-3)
    assert main(["info", str(tmp_path / "actor")]) == 0
    assert (f"take /Actor/Mocap/take01: mocap, {len(points)} frames at 60 frames/s (time codes 0-5.5), "
            f"{points.shape[1]} markers") in capsys.readouterr().out


def test_vicon_subject_prefixes_are_stripped(session, tmp_path):
    copy, _, names = _take(session, tmp_path, labels=lambda n: f"Actor01:{n}")
    ingest(copy, tmp_path / "actor")
    stage = Usd.Stage.Open(str(tmp_path / "actor" / "actor.usda"))
    assert list(stage.GetPrimAtPath("/Actor/Mocap/take01").GetAttribute("names").Get()) == names


def test_a_tracked_joint_site_s_label_is_read_with_its_prefix_stripped(session, tmp_path):
    """A contour tracker's point for a joint site without a dot, labelled with the joint site's name."""
    copy, _, names = _take(session, tmp_path, labels=lambda n: f"Actor01:{n}")
    manifest = json.loads((copy / "session.json").read_text())
    markers = json.loads((copy / manifest["rig"]["markers"]).read_text())
    (copy / manifest["rig"]["joints"]).write_text(json.dumps({"innerLip": int(max(markers.values())) + 1}))
    import ezc3d

    path = copy / "mocap" / "take01.c3d"
    c3d = ezc3d.c3d(str(path))
    labels = [str(n) for n in c3d["parameters"]["POINT"]["LABELS"]["value"]]
    points = np.asarray(c3d["data"]["points"])[:3].transpose(2, 1, 0).copy()
    write_c3d(path, labels[:-1] + ["Actor01:innerLip"], points, 30.0)
    ingest(copy, tmp_path / "actor")
    stage = Usd.Stage.Open(str(tmp_path / "actor" / "actor.usda"))
    assert list(stage.GetPrimAtPath("/Actor/Mocap/take01").GetAttribute("names").Get()) == names[:-1] + ["innerLip"]


def test_occlusion_is_written_as_residual_minus_one_and_read_as_a_gap(session, tmp_path):
    import ezc3d

    copy, points, _ = _take(session, tmp_path)
    raw = ezc3d.c3d(str(copy / "mocap" / "take01.c3d"), ignore_bad_formatting=False)
    residuals = raw["data"]["meta_points"]["residuals"][0].T                # (frames, markers)
    assert residuals[3, 2] == -1                                            # the sample occluded here
    np.testing.assert_array_equal(residuals == -1, ~np.isfinite(points).all(-1))   # and the take's own gaps
    ingest(copy, tmp_path / "actor")
    stage = Usd.Stage.Open(str(tmp_path / "actor" / "actor.usda"))
    confidence = np.asarray(stage.GetPrimAtPath("/Actor/Mocap/take01").GetAttribute("confidence").Get(3))
    np.testing.assert_array_equal(confidence > 0, np.isfinite(points[3]).all(1))
    assert confidence[2] == 0
