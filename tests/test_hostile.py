"""The last bad inputs of the hostile-user catalogue: a stage too deep for OpenUSD's recursive walk, a manifest
too deep for Python's JSON reader, layers left stale by a re-ingest or a hand edit, names too long or not ASCII,
a typo in an actor path, USD parse errors, symlinks out of the session, markers that name no site; and a
property test that runs `validate` and `info` on mutated layers in a subprocess."""
from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st
from pxr import Sdf

from facerig_usd.cli import main
from facerig_usd.stage import stale_layers

from conftest import MINIMAL_ACTOR, REPO

FACERIG = [sys.executable, "-m", "facerig_usd.cli"]


def _run(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run(FACERIG + list(args), capture_output=True, text=True, timeout=timeout, cwd=REPO)


def _deep_layer(path: Path, depth: int) -> Path:
    text = ['#usda 1.0\n(\n    defaultPrim = "Actor"\n)\n', 'def Xform "Actor" {\n']
    text += [f'def Xform "p{i}" {{\n' for i in range(depth - 1)]
    text.append("}\n" * depth)
    path.write_text("".join(text))
    return path


def test_validate_and_info_survive_a_stage_of_20000_nested_prims(tmp_path):
    stage = _deep_layer(tmp_path / "actor.usda", 20000)
    info = _run("info", str(stage))
    assert info.returncode == 0, (info.returncode, info.stderr[-500:])
    assert info.stdout.startswith("actor None")
    validate = _run("validate", str(stage))
    assert validate.returncode in (0, 1), (validate.returncode, validate.stderr[-500:])
    assert "Traceback" not in validate.stderr and "MissingUpAxisMetadata" in validate.stdout


def test_a_manifest_nested_100000_deep_is_bad_input(tmp_path, capsys):
    (tmp_path / "session").mkdir()
    manifest = tmp_path / "session" / "session.json"
    manifest.write_text("[" * 100000 + "]" * 100000)
    assert main(["ingest", str(tmp_path / "session"), "-o", str(tmp_path / "actor")]) == 2
    assert capsys.readouterr().err == (
        f"facerig: error: {manifest}: session manifest nests its arrays and objects too deeply to read (Python's "
        f"JSON reader takes about {sys.getrecursionlimit()} levels; a session manifest needs a handful)\n")
    assert not (tmp_path / "actor").exists()


def test_a_typo_in_the_actor_path_creates_no_folder(tmp_path, capsys):
    typo = tmp_path / "nx" / "typo" / "deeper" / "actor"
    for command in ("align", "regions", "maps", "compress", "eyes", "teeth", "solve"):
        assert main([command, str(typo), "-q"] if command != "regions" else [command, str(typo)]) == 2, command
        err = capsys.readouterr().err
        assert err.startswith(f"facerig: error: {typo}"), err
        assert err.count("\n") == 1
        assert not (tmp_path / "nx").exists(), command
    assert main(["align", str(typo), "-q"]) == 2
    assert capsys.readouterr().err == (f"facerig: error: {typo / 'actor.usda'}: no such file (no actor folder at "
                                       f"{typo}; make one with facerig ingest)\n")


def test_a_usd_parse_error_names_the_file_line_and_column(tmp_path, capsys):
    shutil.copytree(MINIMAL_ACTOR, tmp_path / "actor")
    root = tmp_path / "actor" / "actor.usda"
    root.write_text(root.read_text().replace("defaultPrim", "float a = (')\n    defaultPrim", 1))
    assert main(["info", str(tmp_path / "actor")]) == 2
    err = capsys.readouterr().err
    line = next(i for i, text in enumerate(root.read_text().splitlines(), 1) if "float a" in text)
    assert err.startswith(f"facerig: error: {root}: not a readable USD layer ({root}:{line}:"), err
    assert "pegtl" not in err and err.count("\n") == 1


@pytest.fixture(scope="module")
def aligned(tmp_path_factory) -> Path:
    from facerig_usd.samples.make import make_session

    root = tmp_path_factory.mktemp("reingest")
    make_session(root / "session", scans=2, scan_faces=6000, texture_size=256, frames=5, seed=3)
    assert main(["ingest", str(root / "session"), "-o", str(root / "actor"), "-q"]) == 0
    assert main(["align", str(root / "actor"), "-q", "--jobs", "1"]) == 0
    return root


@pytest.fixture
def actor_copy(aligned, tmp_path) -> Path:
    shutil.copytree(aligned / "session", tmp_path / "session")
    shutil.copytree(aligned / "actor", tmp_path / "actor")
    return tmp_path / "actor"


def _layers(actor: Path) -> dict[str, bytes]:
    return {str(p.relative_to(actor)): p.read_bytes() for p in sorted((actor / "layers").rglob("*.usda"))}


@pytest.mark.slow
def test_reingesting_the_same_session_keeps_every_layer_byte_for_byte(actor_copy, capsys):
    before = _layers(actor_copy)
    assert "layers/align.usda" in before and "layers/shapes.usda" in before
    assert main(["ingest", str(actor_copy.parent / "session"), "-o", str(actor_copy), "--overwrite", "-q"]) == 0
    assert "warning" not in capsys.readouterr().err
    assert _layers(actor_copy) == before
    assert stale_layers(actor_copy) == []


@pytest.mark.slow
def test_reingesting_another_session_removes_the_stale_layers_and_says_which(actor_copy, tmp_path, capsys):
    from facerig_usd.samples.make import make_session

    make_session(tmp_path / "other", scans=2, scan_faces=2000, texture_size=64, frames=5, seed=9)
    assert main(["ingest", str(tmp_path / "other"), "-o", str(actor_copy), "--overwrite", "-q"]) == 0
    removed = ("layers/align/neutral.usda, layers/align/smile.usda, layers/shapes.usda")
    assert capsys.readouterr().err == (
        f"facerig: warning: {actor_copy / 'actor.usda'}: the re-ingest removed 3 layer(s) made from what the actor "
        f"held before, whose inputs changed ({removed}); run facerig align and the stages after it again\n")
    assert sorted(_layers(actor_copy)) == ["layers/ingest.usda", "layers/rig.usda"]
    assert list(Sdf.Layer.FindOrOpen(str(actor_copy / "actor.usda")).subLayerPaths) == [
        "./layers/rig.usda", "./layers/ingest.usda"]
    assert main(["info", str(actor_copy), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert not info.get("blendshapes")


@pytest.mark.slow
def test_a_hand_edited_input_makes_validate_report_each_stale_layer(actor_copy, capsys):
    ingest = actor_copy / "layers" / "ingest.usda"
    ingest.write_text(ingest.read_text().replace('faceRig:scan:expression = "smile"',
                                                 'faceRig:scan:expression = "grin"'))
    assert main(["validate", str(actor_copy), "--facerig-only"]) == 1
    out = capsys.readouterr().out
    stale = [line for line in out.splitlines() if "StaleLayer" in line]
    # only what reads the smile's prim: not the neutral's alignment, not the rig (pipeline.part_inputs)
    assert [line.split("  ")[-1] for line in stale] == [
        f"{layer}: layers/ingest.usda#/Actor/Capture/smile changed since it was written; it no longer follows from "
        f"them (run facerig {command} again)" for layer, command in (("layers/align/smile.usda", "align"),
                                                                      ("layers/shapes.usda", "align"))]


def test_markers_that_name_no_site_are_refused_by_ingest_naming_them(session_copy, tmp_path, capsys):
    manifest = json.loads((session_copy / "session.json").read_text())
    markers = session_copy / "truth" / "smile_markers.json"
    markers.write_text(json.dumps({f"dot{i}": [0.0, 0.0, float(i)] for i in range(6)}))
    manifest["scans"][1]["markers"] = "truth/smile_markers.json"
    (session_copy / "session.json").write_text(json.dumps(manifest))
    sites = sorted(json.loads((session_copy / manifest["rig"]["markers"]).read_text()))[:4]
    assert main(["ingest", str(session_copy), "-o", str(tmp_path / "actor"), "-q"]) == 1
    assert capsys.readouterr().err == (
        f"facerig: error: {markers}: markers of scan 'smile': none of its 6 names (dot0, dot1, dot2, dot3, ...) is "
        f"a marker site of the rig (such as {', '.join(sites)})\n")


# --- mutated layers, in a subprocess: exit 0, 1 or 2, one line per finding, never a signal or a traceback ----------

def _mutate(folder: Path, kind: str, size: int) -> Path:
    shutil.copytree(MINIMAL_ACTOR, folder)
    root = folder / "actor.usda"
    if kind == "deep":
        sub = _deep_layer(folder / "layers" / "deep.usda", 1000 + size * 29)
        layer = Sdf.Layer.FindOrOpen(str(root))
        layer.subLayerPaths.append(f"./layers/{sub.name}")
        layer.Save()
    elif kind == "huge array":
        (folder / "layers" / "huge.usda").write_text(
            '#usda 1.0\nover "Actor" {\n    float[] big = [' + ", ".join(["1.5"] * (10000 + size * 2000)) + "]\n}\n")
        layer = Sdf.Layer.FindOrOpen(str(root))
        layer.subLayerPaths.append("./layers/huge.usda")
        layer.Save()
    elif kind == "sublayer cycle":
        (folder / "layers" / "a.usda").write_text('#usda 1.0\n(\n    subLayers = [@./b.usda@]\n)\n')
        (folder / "layers" / "b.usda").write_text('#usda 1.0\n(\n    subLayers = [@./a.usda@]\n)\n')
        layer = Sdf.Layer.FindOrOpen(str(root))
        layer.subLayerPaths.append("./layers/a.usda")
        layer.Save()
    elif kind == "reference cycle":
        (folder / "layers" / "r.usda").write_text(
            '#usda 1.0\n(\n    defaultPrim = "R"\n)\ndef "R" (\n    references = @./r.usda@\n)\n{\n}\n')
        root.write_text(root.read_text() + '\ndef "Loop" (\n    references = @./layers/r.usda@\n)\n{\n}\n')
    elif kind == "asset out":
        root.write_text(root.read_text() + '\ndef "Out" (\n    references = @../../../../etc/passwd.usda@\n)\n{\n}\n')
    elif kind == "truncated":
        data = root.read_bytes()
        root.write_bytes(data[: max(1, len(data) * size // 100)])
    elif kind == "truncated sublayer":
        layers = sorted((folder / "layers").glob("*.usd*"))
        victim = layers[size % len(layers)]
        data = victim.read_bytes()
        victim.write_bytes(data[: len(data) * (size % 97) // 100])
    return folder


MUTATIONS = ["deep", "huge array", "sublayer cycle", "reference cycle", "asset out", "truncated", "truncated sublayer"]


def _every_mutation(test):
    for kind in MUTATIONS:                  # each kind at least once, whatever Hypothesis draws besides
        test = example(kind=kind, size=99 if kind == "deep" else 37)(test)
    return test


@pytest.mark.slow
@settings(max_examples=10, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@_every_mutation
@given(kind=st.sampled_from(MUTATIONS), size=st.integers(0, 99))
def test_validate_and_info_end_well_on_mutated_layers(tmp_path_factory, kind, size):
    folder = _mutate(tmp_path_factory.mktemp("mutated") / "actor", kind, size)
    for command in ("validate", "info"):
        run = _run(command, str(folder))
        assert run.returncode in (0, 1, 2), (kind, size, command, run.returncode, run.stderr[-800:])
        assert "Traceback" not in run.stderr and "internal error" not in run.stderr, (kind, size, run.stderr[-800:])
        if run.returncode == 2:
            assert run.stderr.count("\n") == 1 and run.stderr.startswith("facerig: error: "), run.stderr
        if command == "validate" and run.returncode in (0, 1):
            findings = [line for line in run.stdout.splitlines() if line.startswith(("ERROR", "WARNING"))]
            assert all("\n" not in f for f in findings)
            assert run.stdout.rstrip().splitlines()[-1].endswith(("warning(s)", ": valid"))
    shutil.rmtree(folder, ignore_errors=True)
