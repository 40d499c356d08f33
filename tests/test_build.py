"""``facerig build`` and ``facerig status``: one command for the pipeline that redoes only what changed, and a
build killed at any point that a rerun finishes with the same layers."""
from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from conftest import build_args as _build_args
from conftest import facerig_cli as _cli
from facerig_usd.errors import FaceRigError

pytestmark = pytest.mark.slow

TIMING = re.compile(rb"(Seconds|_ms|Ms) = [-0-9.e]+")


def _layers(actor: Path) -> dict[str, str]:
    """Every layer and payload's sha256, the render's timings (like timestamps) left out."""
    found = {}
    for path in sorted([*actor.glob("layers/**/*.usda"), *actor.glob("scans/*.usdc"), actor / "actor.usda"]):
        found[path.relative_to(actor).as_posix()] = hashlib.sha256(TIMING.sub(b"", path.read_bytes())).hexdigest()
    return found


@pytest.fixture
def copy(built_copy) -> Path:
    """The built session and actor (conftest's ``built``), copied side by side."""
    return built_copy


def _report(actor: Path) -> dict[str, dict]:
    return {s["stage"]: s for s in json.loads((actor / "build.json").read_text())["stages"]}


def test_a_build_makes_every_stage_and_status_says_current(built):
    actor = built / "actor"
    report = _report(actor)
    assert report["align"]["ran"] == ["neutral", "smile", "jawOpen"]
    assert report["maps"]["ran"] == ["neutral", "smile", "jawOpen"]
    for stage in ("compress", "solve", "render", "validate"):
        assert report[stage]["ran"], stage
    assert report["export"]["ran"] == ["gltf"] and (actor / "exports" / "head.glb").stat().st_size > 0
    assert report["report"]["ran"] == ["report"] and (actor / "report" / "index.html").is_file()
    assert report["validate"]["figures"]["errors"] == 0
    figures = report["validate"]["figures"]
    assert 0 < figures["FLIP noise floor"] < 1 and 0 < figures["patch FLIP noise floor"] < 1
    assert (actor / "build.log").read_text().count("facerig build") == 1
    done = _cli("status", str(actor), "--json")
    states = json.loads(done.stdout)
    assert states and all(s["current"] for s in states), [s for s in states if not s["current"]]
    assert {s["layer"] for s in states} >= {"layers/align/smile.usda", "layers/shapes.usda", "layers/solve/take01.usda",
                                            "layers/render/rest.usda"}


def test_the_report_page_loads_in_chromium_with_every_picture(built, tmp_path):
    from facerig_usd.validators.external import missing, page_probe

    if missing("chromium"):
        pytest.skip(missing("chromium"))
    folder = built / "actor" / "report"
    page = (folder / "index.html").read_text()
    result = page_probe(folder, screenshot=tmp_path / "report.png")
    assert result["console"] == [] and result["missing"] == [] and result["broken"] == []
    assert result["headings"] == ["Build", "Scans", "Aligned shapes", "Maps", "Compression", "Solved weights",
                                  "Renders", "Validation"]
    # a picture per scan, per aligned shape, per render sheet; the weight curves of the take
    assert result["images"] == page.count("<img ") and page.count("src='scans/") == 3
    assert page.count("src='aligned/") == 3 and "src='weights/take01.png'" in page
    # the five approximations and the noise floor, on the head and on the skin patch
    assert page.count("src='renders/rest_sheet_") == 6 and page.count("src='renders/patch_sheet_") == 6
    import cv2

    shot = cv2.imread(str(tmp_path / "report.png"))
    assert shot is not None and shot.shape[0] > 1500 and shot.std() > 20


def test_a_rerun_with_nothing_changed_makes_nothing(copy):
    actor = copy / "actor"
    before = _layers(actor)
    done = _cli(*_build_args(copy / "session", actor, "--json"))
    report = {s["stage"]: s for s in json.loads(done.stdout)["stages"]}
    assert all(not s["ran"] for s in report.values()), {k: s["ran"] for k, s in report.items() if s["ran"]}
    assert report["align"]["skipped"] == ["neutral", "smile", "jawOpen"]
    assert _layers(actor) == before


def _brighten(path: Path) -> None:
    from facerig_usd.files import read_image, write_image

    pixels = read_image(path, "texture")
    pixels[40:60, 40:60] = np.clip(pixels[40:60, 40:60] * 1.1 + 0.02, 0, 1)
    write_image(path, pixels, srgb=False)


def test_one_changed_scan_redoes_that_scan_and_what_follows(copy):
    actor = copy / "actor"
    before = _layers(actor)
    _brighten(copy / "session" / "scans" / "smile.png")
    states = {s["layer"]: s for s in json.loads(_cli("status", str(actor), "--json").stdout)}
    assert not states["layers/align/smile.usda"]["current"]
    assert "scans/smile.png changed" in states["layers/align/smile.usda"]["why"]
    assert states["layers/align/neutral.usda"]["current"] and states["layers/maps/jawOpen.usda"]["current"]
    assert not states["layers/compress.usda"]["current"] and not states["layers/solve/take01.usda"]["current"]
    _cli(*_build_args(copy / "session", actor))
    after = _layers(actor)
    changed = {name for name in after if before.get(name) != after[name]}
    assert {"layers/align/smile.usda", "layers/maps/smile.usda", "scans/smile.usdc", "layers/shapes.usda",
            "layers/compress.usda"} <= changed
    untouched = {"layers/align/neutral.usda", "layers/align/jawOpen.usda", "layers/maps/neutral.usda",
                 "layers/maps/jawOpen.usda", "scans/neutral.usdc", "scans/jawOpen.usdc", "layers/rig.usda"}
    assert not changed & untouched, changed & untouched
    report = _report(actor)
    assert report["align"]["ran"] == ["smile"] and sorted(report["align"]["skipped"]) == ["jawOpen", "neutral"]
    assert report["ingest"]["ran"] == ["smile"]


def test_one_changed_take_redoes_only_its_solve_and_the_render(copy):
    actor = copy / "actor"
    before = _layers(actor)
    import ezc3d

    from facerig_usd.samples.mocap import write_c3d

    path = copy / "session" / "mocap" / "take01.c3d"
    c3d = ezc3d.c3d(str(path))
    names = list(c3d["parameters"]["POINT"]["LABELS"]["value"])
    positions = np.transpose(np.asarray(c3d["data"]["points"])[:3], (2, 1, 0))
    positions[:, :, 1] += 0.5      # the actor half a millimetre higher in every frame: a take recorded again
    write_c3d(path, names, positions, float(c3d["parameters"]["POINT"]["RATE"]["value"][0]))
    _cli(*_build_args(copy / "session", actor))
    after = _layers(actor)
    changed = {name for name in after if before.get(name) != after[name]}
    assert "layers/solve/take01.usda" in changed and "layers/ingest.usda" in changed
    assert not {n for n in changed if n.startswith(("layers/align", "layers/maps", "scans/"))
                or n in ("layers/shapes.usda", "layers/compress.usda", "layers/rig.usda")}, changed
    report = _report(actor)
    assert report["ingest"]["ran"] == [] and report["solve"]["ran"] == ["take01"]


def test_a_render_setting_redoes_only_the_render(copy):
    actor = copy / "actor"
    before = _layers(actor)
    done = _cli(*_build_args(copy / "session", actor, "--set", "render.spp=2", "--json"))
    report = {s["stage"]: s for s in json.loads(done.stdout)["stages"]}
    assert [k for k, s in report.items() if s["ran"] and k not in ("validate", "export", "report")] == ["render"]
    after = _layers(actor)
    assert {n for n in after if before.get(n) != after[n]} == {"layers/render/rest.usda", "layers/render/patch.usda"}
    # status compares with the last build's settings: all current
    assert all(s["current"] for s in json.loads(_cli("status", str(actor), "--json").stdout))


def test_a_scan_that_fails_is_named_the_others_finish_and_a_rerun_retries_only_it(copy):
    actor = copy / "actor"
    obj = copy / "session" / "scans" / "jawOpen.obj"
    original = obj.read_text()
    lines = [(" ".join(["v", *(f"{3 * float(x):.6f}" for x in line.split()[1:4])]) if line.startswith("v ") else line)
             for line in original.splitlines()]
    obj.write_text("\n".join(lines) + "\n")
    done = _cli(*_build_args(copy / "session", actor), check=False)
    assert done.returncode == 1
    assert "facerig: error: scan 'jawOpen':" in done.stderr and "across but the rig is" in done.stderr
    assert not (actor / "layers" / "align" / "jawOpen.usda").exists()
    report = _report(actor)
    assert report["solve"]["ran"] == ["take01"] and "jawOpen" not in report["maps"]["ran"]
    obj.write_text(original)
    _cli(*_build_args(copy / "session", actor))
    report = _report(actor)
    assert report["align"]["ran"] == ["jawOpen"] and sorted(report["align"]["skipped"]) == ["neutral", "smile"]


def _wait_for(path: Path, process: subprocess.Popen, timeout: float = 600) -> None:
    deadline = time.monotonic() + timeout
    while not path.exists():
        if process.poll() is not None:
            raise AssertionError(f"the build ended ({process.returncode}) before {path} was written")
        if time.monotonic() > deadline:
            raise AssertionError(f"{path} not written in {timeout} s")
        time.sleep(0.05)


def test_a_build_killed_again_and_again_is_finished_by_a_rerun_with_the_same_layers(built, tmp_path):
    """SIGKILL mid-ingest, after the neutral's alignment, mid-alignment, after the neutral's maps and between the
    take's layer and the root's time range, each kill on what the run before left; then a rerun to the end."""
    shutil.copytree(built / "session", tmp_path / "session")
    actor = tmp_path / "actor"
    for after in ("scans/smile.usdc", "layers/align/neutral.usda", "layers/align/smile.usda",
                  "layers/maps/neutral.usda", "layers/solve/take01.usda"):
        process = subprocess.Popen([sys.executable, "-m", "facerig_usd.cli",
                                    *_build_args(tmp_path / "session", actor)],
                                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
        try:
            _wait_for(actor / after, process)
        finally:
            os.killpg(process.pid, signal.SIGKILL)
            process.wait()
    _cli(*_build_args(tmp_path / "session", actor))
    assert _layers(actor) == _layers(built / "actor")


def test_a_take_written_but_never_composed_is_solved_again_and_composed(copy):
    """A build killed after a take's layer was written and before the solve's index composed it (the moment CI
    once hit by chance): the rerun's solve must not take the layer on disk for a current one."""
    from pxr import Sdf

    actor = copy / "actor"
    expected = _layers(actor)
    root = Sdf.Layer.FindOrOpen(str(actor / "actor.usda"))
    root.subLayerPaths.remove("./layers/solve.usda")
    root.Save()
    (actor / "layers" / "solve.usda").unlink()
    assert "written but not composed" in _cli("status", str(actor)).stdout
    _cli(*_build_args(copy / "session", actor))
    assert _report(actor)["solve"]["ran"] == ["take01"]
    assert _layers(actor) == expected


def test_a_farm_of_two_workers_one_killed_mid_task_makes_the_same_layers(built, tmp_path):
    pytest.importorskip("distributed")
    from distributed import Client, LocalCluster

    shutil.copytree(built / "session", tmp_path / "session")
    actor = tmp_path / "actor"
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None,
                      silence_logs=40) as cluster, Client(cluster) as client:
        process = subprocess.Popen([sys.executable, "-m", "facerig_usd.cli",
                                    *_build_args(tmp_path / "session", actor, "--scheduler", cluster.scheduler_address)],
                                   stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        killed = None
        deadline = time.monotonic() + 600
        while killed is None and process.poll() is None and time.monotonic() < deadline:
            busy = {worker: keys for worker, keys in client.processing().items()
                    if any(str(k).startswith("facerig-align-") for k in keys)}
            if busy:
                time.sleep(1.0)   # well into the task
                worker = next(iter(busy))
                pids = client.run(os.getpid, workers=[worker])
                os.kill(pids[worker], signal.SIGKILL)
                killed = worker
            time.sleep(0.1)
        _, stderr = process.communicate(timeout=900)
    assert killed is not None, "no align task was seen running on a worker"
    assert process.returncode == 0, stderr[-3000:]
    assert _report(actor)["align"]["ran"] == ["neutral", "smile", "jawOpen", "shapes"]
    assert _layers(actor) == _layers(built / "actor")


def test_a_second_build_of_the_same_actor_is_refused_with_the_holders_pid(copy):
    holder = subprocess.Popen([sys.executable, "-c", (
        "import sys, time\nfrom facerig_usd.stage import actor_lock\n"
        f"with actor_lock({str(copy / 'actor')!r}):\n    print('held', flush=True)\n    time.sleep(60)\n")],
        stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        done = _cli(*_build_args(copy / "session", copy / "actor"), check=False)
        assert done.returncode == 2
        assert f"pid {holder.pid}" in done.stderr
    finally:
        holder.kill()
        holder.wait()


def test_build_options_are_checked_before_anything_runs(tmp_path):
    from facerig_usd.build import BuildOptions

    with pytest.raises(FaceRigError, match="unknown stage 'allign'"):
        BuildOptions(until="allign")
    with pytest.raises(FaceRigError, match="--from solve comes after --until maps"):
        BuildOptions(from_stage="solve", until="maps")
    done = _cli("build", str(tmp_path), "-o", str(tmp_path / "a"), "--set", "maps.sise=3", check=False)
    assert done.returncode == 2
    assert "facerig: error: --set maps.sise: MapSettings has no such field (its fields: " in done.stderr
    assert not (tmp_path / "a").exists()
    done = _cli("status", str(tmp_path / "nothing"), check=False)
    assert done.returncode == 2 and "not an actor" in done.stderr


@pytest.mark.heavy
def test_an_ict_session_builds_with_its_eyes_and_teeth(tmp_path):
    from conftest import ICT_DIR
    from facerig_usd.samples.make import make_session

    if not ICT_DIR.exists():
        pytest.skip("ICT-FaceKit not in ../shared")
    make_session(tmp_path / "session", source="ict", ict_dir=ICT_DIR, scans=3, scan_faces=50_000, texture_size=1024,
                 frames=24, seed=5)
    small = ["eyes.size=32", "eyes.rays=8", "teeth.rays=8"]
    _cli(*_build_args(tmp_path / "session", tmp_path / "actor", *[a for s in small for a in ("--set", s)]))
    report = _report(tmp_path / "actor")
    assert report["eyes"]["ran"] == ["eyes"] and report["teeth"]["ran"] == ["teeth"]
    assert report["validate"]["figures"]["errors"] == 0
    states = json.loads(_cli("status", str(tmp_path / "actor"), "--json").stdout)
    assert all(s["current"] for s in states) and {"layers/eyes.usda", "layers/teeth.usda"} <= {s["layer"] for s in states}
