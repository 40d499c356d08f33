"""``facerig maps`` on a real (small) actor: files, layers, material, SH-AO, reruns, and the scans it must
refuse by name while it makes the others."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from pxr import Usd, UsdShade

from facerig_usd.cli import main
from facerig_usd.files import read_image
from facerig_usd.validators import validate_stage

MAP_FILES = {"ao.exr", "ao_crop.exr", "coverage.exr", "curvature.exr", "diffuse.exr", "diffuse_crop.exr",
             "normal.exr", "normal_crop.exr"}


def _with_markers(session: Path) -> Path:
    """The session's scans given their true marker positions (its 128-texel textures are too small for the
    dots to be found), textures kept."""
    manifest = session / "session.json"
    data = json.loads(manifest.read_text())
    for scan in data["scans"]:
        scan["markers"] = f"truth/{scan['name']}_markers.json"
    manifest.write_text(json.dumps(data))
    return session


@pytest.fixture(scope="module")
def marked_session(small_session, tmp_path_factory) -> Path:
    target = tmp_path_factory.mktemp("marked") / "session"
    shutil.copytree(small_session, target)
    return _with_markers(target)


@pytest.fixture(scope="module")
def aligned_actor(marked_session, tmp_path_factory) -> Path:
    actor = tmp_path_factory.mktemp("maps") / "actor"
    assert main(["ingest", str(marked_session), "-o", str(actor), "-q"]) == 0
    assert main(["align", str(actor), "-q"]) == 0
    return actor


@pytest.fixture
def actor_copy(aligned_actor, tmp_path) -> Path:
    target = tmp_path / "actor"
    shutil.copytree(aligned_actor, target, symlinks=True)
    return target


def _maps(actor: Path, capsys, *extra: str) -> tuple[int, dict, str]:
    code = main(["maps", str(actor), "--size", "128", "--ao-size", "32", "--ao-rays", "8", "-q", "--json", *extra])
    captured = capsys.readouterr()
    return code, json.loads(captured.out), captured.err


def test_maps_writes_every_map_a_layer_and_a_material(actor_copy, small_session, capsys):
    code, report, _ = _maps(actor_copy, capsys)
    assert code == 0 and report["problems"] == []
    assert [s["scan"] for s in report["scans"]] == ["neutral", "smile"]
    stage = Usd.Stage.Open(str(actor_copy / "actor.usda"))
    assert [f for f in validate_stage(stage) if f.severity == "error"] == []
    for name in ("neutral", "smile"):
        assert {p.name for p in (actor_copy / "textures" / "maps" / name).iterdir()} == MAP_FILES
        prim = stage.GetPrimAtPath(f"/Actor/Maps/{name}")
        assert prim.HasAPI("FaceRigMapSetAPI")
        diffuse = prim.GetAttribute("faceRig:maps:diffuse").Get()
        assert Path(diffuse.resolvedPath) == actor_copy / "textures" / "maps" / name / "diffuse.exr"
        assert read_image(diffuse.resolvedPath, "diffuse").shape == (128, 128, 3)
        crop = prim.GetAttribute("faceRig:maps:crop").Get()
        assert tuple(crop)[2:] == (64, 64)
        assert read_image(prim.GetAttribute("faceRig:maps:diffuseCrop").Get().resolvedPath, "crop").shape == (64, 64, 3)
        detail = next(s["detail"] for s in report["scans"] if s["scan"] == name)
        # the layer records the gain the normals' detail was taken from the diffuse with (0 where none was)
        assert prim.GetAttribute("faceRig:maps:detailGain").Get() == pytest.approx(detail["detailGain"], abs=1e-6)
        assert (detail["detailGain"] > 0) == detail["detailUsed"]
        material = UsdShade.Material(stage.GetPrimAtPath(f"/Actor/Maps/{name}/Material"))
        shader = material.ComputeSurfaceSource()[0]
        source = shader.GetInput("diffuseColor").GetConnectedSources()[0][0].source
        file = UsdShade.Shader(source.GetPrim()).GetInput("file").Get()
        assert Path(file.resolvedPath) == Path(diffuse.resolvedPath)
        mesh = stage.GetPrimAtPath(f"/Actor/Aligned/{name}")
        shao = np.asarray(mesh.GetAttribute("primvars:faceRig:shao").Get())
        points = len(mesh.GetAttribute("points").Get())
        assert shao.shape == (9 * points,)
        shao = shao.reshape(points, 9)
        # visibility of an open surface: Y00's coefficient within (0, 2 pi Y00], most of the skin near the top
        assert (shao[:, 0] > 0).all() and (shao[:, 0] <= 2 * np.pi * 0.282095 + 1e-3).all()
        assert np.median(shao[:, 0]) > 0.8 * 2 * np.pi * 0.282095
    assert main(["info", str(actor_copy), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert sorted((Path(m["path"]).name, m["size"], m["tiles"]) for m in info["mapSets"]) == [
        ("neutral", 128, [1001]), ("smile", 128, [1001])]
    # the neutral is its own reference; the smile's exposure is matched to it
    assert report["scans"][0]["exposure_gains"] == [1.0, 1.0, 1.0]
    smile = read_image(actor_copy / "textures" / "maps" / "smile" / "diffuse.exr", "diffuse")
    truth = read_image(small_session / "truth" / "scans" / "smile_diffuse_rig_uv.exr", "truth")
    coverage = read_image(actor_copy / "textures" / "maps" / "smile" / "coverage.exr", "c")[..., 0] > 0.5
    small_truth = truth.reshape(128, truth.shape[0] // 128, 128, truth.shape[1] // 128, 3).mean((1, 3))
    gain = np.median(small_truth[coverage] / np.maximum(smile[coverage], 1e-6), axis=0)
    relative = np.abs(smile[coverage] * gain - small_truth[coverage]) / np.maximum(small_truth[coverage], 1e-3)
    assert np.median(relative) < 0.1


def test_rerunning_one_scan_rewrites_only_its_files(actor_copy, capsys):
    assert _maps(actor_copy, capsys)[0] == 0
    neutral_dir = actor_copy / "textures" / "maps" / "neutral"
    before = {p.name: (p.stat().st_mtime_ns, p.read_bytes()) for p in neutral_dir.iterdir()}
    neutral_layer = (actor_copy / "layers" / "maps" / "neutral.usda").read_bytes()
    smile_layer = actor_copy / "layers" / "maps" / "smile.usda"
    smile_time = smile_layer.stat().st_mtime_ns
    code, report, _ = _maps(actor_copy, capsys, "--scans", "smile")
    assert code == 0 and [s["scan"] for s in report["scans"]] == ["smile"]
    assert {p.name: (p.stat().st_mtime_ns, p.read_bytes()) for p in neutral_dir.iterdir()} == before
    assert (actor_copy / "layers" / "maps" / "neutral.usda").read_bytes() == neutral_layer
    assert smile_layer.stat().st_mtime_ns > smile_time
    assert not [p for p in (actor_copy / "textures" / "maps").rglob("*facerig-tmp*")]


def test_a_scan_not_aligned_is_named_and_the_others_made(marked_session, tmp_path, capsys):
    actor = tmp_path / "actor"
    assert main(["ingest", str(marked_session), "-o", str(actor), "-q"]) == 0
    assert main(["align", str(actor), "--scans", "neutral", "-q"]) == 0
    capsys.readouterr()
    code, report, _ = _maps(actor, capsys)
    assert code == 1
    assert report["problems"] == ["scan 'smile': not aligned yet (run `facerig align` first)"]
    assert [s["scan"] for s in report["scans"]] == ["neutral"]
    assert not (actor / "textures" / "maps" / "smile").exists()
    assert not (actor / "layers" / "maps" / "smile.usda").exists()


def test_a_scan_without_texture_is_named_and_nothing_of_it_written(session_copy, tmp_path, capsys):
    manifest = _with_markers(session_copy) / "session.json"
    data = json.loads(manifest.read_text())
    data["scans"][1].pop("texture")
    manifest.write_text(json.dumps(data))
    actor = tmp_path / "actor"
    assert main(["ingest", str(session_copy), "-o", str(actor), "-q"]) == 0
    assert main(["align", str(actor), "-q"]) == 0
    capsys.readouterr()
    code, report, _ = _maps(actor, capsys)
    assert code == 1
    assert report["problems"] == ["scan 'smile': no texture, so no diffuse map can be projected from it"]
    assert (actor / "textures" / "maps" / "neutral" / "diffuse.exr").exists()
    assert not (actor / "textures" / "maps" / "smile").exists()


def test_unknown_scan_and_oversized_crop_are_refused(actor_copy, capsys):
    assert main(["maps", str(actor_copy), "--scans", "grin", "-q"]) == 2
    assert capsys.readouterr().err == "facerig: error: no scan named grin (the actor has neutral, smile)\n"
    assert main(["maps", str(actor_copy), "--size", "64", "--crop-size", "128", "-q"]) == 2
    assert capsys.readouterr().err == "facerig: error: the crop (128 texels) is larger than the maps (64)\n"


def _split_into_two_tiles(session: Path) -> None:
    """Move the UVs of the rig's left half (x < 0) one UDIM tile to the right (1001 -> 1002)."""
    lines = (session / "rig" / "base.obj").read_text().splitlines()
    points = [list(map(float, line.split()[1:4])) for line in lines if line.startswith("v ")]
    uvs = [list(map(float, line.split()[1:3])) for line in lines if line.startswith("vt ")]
    for line in lines:
        if line.startswith("f "):
            corners = [c.split("/") for c in line.split()[1:]]
            if np.mean([points[int(v) - 1][0] for v, _ in corners]) < 0:
                for _, t in corners:   # the rig's corners each have a UV of their own
                    uvs[int(t) - 1][0] += 1.0
    out, k = [], 0
    for line in lines:
        if line.startswith("vt "):
            out.append(f"vt {uvs[k][0]:.6f} {uvs[k][1]:.6f}")
            k += 1
        else:
            out.append(line)
    (session / "rig" / "base.obj").write_text("\n".join(out) + "\n")


def test_a_layout_in_two_udim_tiles_gets_a_map_per_tile(marked_session, tmp_path, capsys):
    session = tmp_path / "session"
    shutil.copytree(marked_session, session)
    _split_into_two_tiles(session)
    actor = tmp_path / "actor"
    assert main(["ingest", str(session), "-o", str(actor), "-q"]) == 0
    assert main(["align", str(actor), "-q"]) == 0
    capsys.readouterr()
    code, report, _ = _maps(actor, capsys)
    assert code == 0 and report["scans"][0]["tiles"] == [1001, 1002]
    names = {p.name for p in (actor / "textures" / "maps" / "smile").iterdir()}
    assert names == {f"{stem}.{tile}.exr" for stem in (n.removesuffix(".exr") for n in MAP_FILES)
                     for tile in (1001, 1002)}
    stage = Usd.Stage.Open(str(actor / "actor.usda"))
    assert [f for f in validate_stage(stage) if f.severity == "error"] == []
    asset = stage.GetPrimAtPath("/Actor/Maps/smile").GetAttribute("faceRig:maps:diffuse").Get()
    assert asset.path == "../../textures/maps/smile/diffuse.<UDIM>.exr"
    for tile in (1001, 1002):   # each tile's map holds the skin of its half of the face, seen by the scan
        coverage = read_image(actor / "textures" / "maps" / "smile" / f"coverage.{tile}.exr", "c")[..., 0]
        assert coverage.mean() > 0.05


def test_a_scan_whose_uvs_leave_its_texture_is_named(actor_copy, capsys):
    from pxr import Sdf, Vt

    layer = Sdf.Layer.FindOrOpen(str(actor_copy / "scans" / "smile.usdc"))
    found = []
    layer.Traverse(Sdf.Path.absoluteRootPath, lambda path: found.append(path) if path.name == "primvars:st" else None)
    attr = layer.GetAttributeAtPath(found[0])
    uv = np.array(attr.default)
    uv[0] = (1.5, 0.2)                        # one corner past the texture's right edge
    attr.default = Vt.Vec2fArray.FromNumpy(uv.astype(np.float32))
    layer.Save()
    code, report, _ = _maps(actor_copy, capsys)
    assert code == 1 and [s["scan"] for s in report["scans"]] == ["neutral"]
    assert len(report["problems"]) == 1
    assert report["problems"][0].startswith("scan 'smile': its UVs reach u ")
    assert report["problems"][0].endswith("outside [0, 1]: its texture has no texels there")


@pytest.mark.slow
def test_the_neighbour_flow_runs_on_an_aligned_actor(actor_copy, capsys):
    assert main(["align", str(actor_copy), "-q", "--json", "--flow", "neighbours"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert [s["scan"] for s in report["scans"]] == ["neutral", "smile"] and report["problems"] == []
    from facerig_usd.stage import layer_provenance

    provenance = layer_provenance(actor_copy / "layers" / "align" / "smile.usda")
    assert provenance["parameters"]["settings"]["flow"] == "neighbours"
    stage = Usd.Stage.Open(str(actor_copy / "actor.usda"))
    assert np.isfinite(np.asarray(stage.GetPrimAtPath("/Actor/Aligned/smile").GetAttribute("points").Get())).all()
    with pytest.raises(SystemExit) as refused:
        main(["align", str(actor_copy), "-q", "--flow", "sideways"])
    assert refused.value.code == 2
    assert "argument --flow: invalid choice: 'sideways'" in capsys.readouterr().err
