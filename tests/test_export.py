"""`facerig export`: the four targets on a solved, compressed procedural actor, each read back by readers we did not
write (OpenUSD's validators and UsdSkel, Blender's USD and glTF importers, the Khronos glTF validator, three.js in
headless Chromium, glslangValidator) and measured against UsdSkel's own evaluation of the exported asset."""
from __future__ import annotations

import hashlib
import json
import shutil
import struct
import zipfile
from pathlib import Path

import numpy as np
import pytest
from pxr import Sdf, Usd, UsdGeom, UsdShade, UsdSkel

from facerig_usd import exporters
from facerig_usd.cli import main
from facerig_usd.errors import FaceRigError
from facerig_usd.exporters.evaluate import usdskel_points
from facerig_usd.exporters.gltf import split_vertices, to_gltf_frame
from facerig_usd.exporters.rig import read_export_rig
from facerig_usd.stage import open_actor
from facerig_usd.validators import validate_with, validator_names
from facerig_usd.validators import external
from facerig_usd.validators.glb import read_glb

pytestmark = pytest.mark.slow   # builds and solves an actor once per module

ACTOR_NAME = "synthetic_procedural_actor_seed_3"
HEAD = f"/{ACTOR_NAME}/Head"
FRAMES = (0, 11, 23)
BOUND = "take01"     # the take the composed actor binds to the skeleton (the strongest solve part)


@pytest.fixture(scope="module")
def built(tmp_path_factory) -> Path:
    """A procedural actor taken through every stage up to solve (3 scans, two 24-frame takes at 30 fps)."""
    from facerig_usd.samples.make import make_session

    root = tmp_path_factory.mktemp("export")
    make_session(root / "session", scans=3, scan_faces=6000, texture_size=256, takes=2, frames=24, seed=3)
    actor = str(root / "actor")
    for command in (["ingest", str(root / "session"), "-o", actor], ["align", actor, "--jobs", "1"],
                    ["maps", actor, "--size", "128", "--ao-size", "32", "--ao-rays", "8"],
                    ["compress", actor, "--base-size", "64", "--diffuse-size", "32", "--normal-size", "16",
                     "--mask-size", "16"],
                    ["solve", actor]):
        assert main(command + ["-q"]) == 0, command
    return root


@pytest.fixture(scope="module")
def actor(built) -> Path:
    return built / "actor"


@pytest.fixture(scope="module")
def outputs(actor, tmp_path_factory) -> dict[str, Path]:
    out = tmp_path_factory.mktemp("exported")
    files = {"usd": out / "head.usdc", "usda": out / "ascii" / "head.usda", "usdz": out / "head.usdz",
             "gltf": out / "head.glb", "sparse": out / "sparse" / "head.glb", "engine": out / "engine"}
    (out / "ascii").mkdir()
    (out / "sparse").mkdir()
    for key, target, extra in (("usd", "usd", []), ("usda", "usd", ["--ascii"]), ("usdz", "usdz", []),
                               ("gltf", "gltf", []), ("sparse", "gltf", ["--sparse"]), ("engine", "engine", [])):
        assert main(["export", str(actor), "--to", target, "-o", str(files[key]), "-q"] + extra) == 0, key
    return files


@pytest.fixture(scope="module")
def rig(actor):
    return read_export_rig(open_actor(actor), actor)


def _truth(asset: Path, frame: int) -> np.ndarray:
    """UsdSkel's own evaluation of the exported head, in glTF's frame (Y up, metres)."""
    stage = Usd.Stage.Open(str(asset))
    points = usdskel_points(stage, HEAD, float(frame))
    matrix = to_gltf_frame(UsdGeom.GetStageUpAxis(stage), UsdGeom.GetStageMetersPerUnit(stage))
    return points @ matrix[:3, :3].T


def _blender_points(points: np.ndarray) -> np.ndarray:
    """Blender's USD importer turns a Y-up stage to Z up and scales to metres: (x, y, z) -> (x, -z, y)."""
    return np.column_stack([points[:, 0], -points[:, 2], points[:, 1]])


# --- one interface, found by name ----------------------------------------------------------------------------------

def test_the_four_targets_are_entry_points_and_listed(capsys):
    assert exporters.available() == {"engine": "facerig_usd.exporters.engine", "gltf": "facerig_usd.exporters.gltf",
                                     "usd": "facerig_usd.exporters.usd", "usdz": "facerig_usd.exporters.usdz"}
    assert main(["export", "--list"]) == 0
    listed = capsys.readouterr().out.splitlines()
    assert [line.split()[0] for line in listed] == ["engine", "gltf", "usd", "usdz"]
    assert all(len(line.split(None, 1)[1]) > 40 for line in listed)
    with pytest.raises(FaceRigError, match="no exporter named 'fbx' \\(known: engine, gltf, usd, usdz; a package "
                                           "adds one under the entry-point group 'facerig_usd.exporters'\\)"):
        exporters.load("fbx")


def test_a_package_of_another_name_adds_an_exporter(actor, tmp_path, monkeypatch, capsys):
    """A studio's exporter, declared under the entry-point group by a distribution of its own, is listed and run."""
    import importlib
    import sys

    site = tmp_path / "site"
    (site / "studio_exporter-1.0.dist-info").mkdir(parents=True)
    (site / "studio_exporter-1.0.dist-info" / "METADATA").write_text("Metadata-Version: 2.1\nName: studio-exporter\n"
                                                                     "Version: 1.0\n")
    (site / "studio_exporter-1.0.dist-info" / "entry_points.txt").write_text(
        "[facerig_usd.exporters]\npoints = studio_points\n")
    (site / "studio_points.py").write_text(
        "from facerig_usd.exporters import ExportReport\n"
        "from facerig_usd.exporters.base import prepare_output\n"
        "from facerig_usd.exporters.rig import read_export_rig\n"
        "from facerig_usd.stage import open_actor\n"
        "NAME, DESCRIPTION, SUFFIX = 'points', 'the rest points as text, one vertex a line', '.txt'\n"
        "def export(actor, out, options):\n"
        "    out = prepare_output(out, options.overwrite, 'points')\n"
        "    rig = read_export_rig(open_actor(actor), actor, animation=False, maps=False)\n"
        "    out.write_text('\\n'.join(' '.join(f'{x:.4f}' for x in p) for p in rig.points))\n"
        "    return ExportReport(NAME, outputs=[str(out)], bytes=out.stat().st_size, targets=len(rig.shapes))\n")
    monkeypatch.syspath_prepend(str(site))
    importlib.invalidate_caches()
    assert exporters.available()["points"] == "studio_points"
    assert main(["export", "--list"]) == 0
    assert "points   the rest points as text, one vertex a line" in capsys.readouterr().out
    assert main(["export", str(actor), "--to", "points", "-o", str(tmp_path / "head.txt"), "-q"]) == 0
    rows = np.loadtxt(tmp_path / "head.txt")
    rig = read_export_rig(open_actor(actor), actor, animation=False, maps=False)
    np.testing.assert_allclose(rows, rig.points, atol=1e-4)
    sys.modules.pop("studio_points", None)


def test_help_documents_each_target(capsys):
    with pytest.raises(SystemExit):
        main(["export", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    for words in ("usd, one flattened UsdSkel asset", "usdz, the same packaged for ARKit",
                  "gltf, a glTF 2.0 binary", "engine, a folder with the BC7 DDS textures", "--overwrite", "--take"):
        assert words in text


def test_an_existing_output_is_kept_without_overwrite(actor, outputs, capsys):
    before = hashlib.sha256(outputs["gltf"].read_bytes()).hexdigest()
    assert main(["export", str(actor), "--to", "gltf", "-o", str(outputs["gltf"])]) != 0
    assert f"{outputs['gltf']}: exists already (pass --overwrite to replace it)" in capsys.readouterr().err
    assert hashlib.sha256(outputs["gltf"].read_bytes()).hexdigest() == before
    assert main(["export", str(actor), "--to", "gltf", "-o", str(outputs["gltf"]), "--overwrite", "-q"]) == 0
    assert read_glb(outputs["gltf"]).doc["animations"][0]["name"] == BOUND


def _without(built: Path, tmp_path: Path, layer: str) -> Path:
    """A copy of the actor whose root no longer composes ``layers/<layer>.usda`` (as if that stage never ran)."""
    shutil.copytree(built / "session", tmp_path / "session")
    shutil.copytree(built / "actor", tmp_path / "actor")
    root = Sdf.Layer.FindOrOpen(str(tmp_path / "actor" / "actor.usda"))
    root.subLayerPaths.remove(f"./layers/{layer}.usda")
    root.Save()
    return tmp_path / "actor"


def test_an_unsolved_actor_is_refused_by_name_and_nothing_is_written(built, tmp_path, capsys):
    unsolved = _without(built, tmp_path, "solve")
    for target, name in (("usd", "a.usdc"), ("usdz", "a.usdz"), ("gltf", "a.glb"), ("engine", "pkg")):
        assert main(["export", str(unsolved), "--to", target, "-o", str(tmp_path / name)]) != 0
        err = capsys.readouterr().err
        assert "the actor has no solved take to export (run facerig solve" in err, err
        assert sorted(p.name for p in tmp_path.iterdir()) == ["actor", "session"]
    # the rest pose, as the option says
    assert main(["export", str(unsolved), "--to", "gltf", "-o", str(tmp_path / "rest.glb"), "--no-animation",
                 "-q"]) == 0
    glb = read_glb(tmp_path / "rest.glb")
    assert "animations" not in glb.doc or not glb.doc["animations"]
    assert len(glb.doc["meshes"][0]["primitives"][0]["targets"]) == len(glb.doc["meshes"][0]["extras"]["targetNames"])


def test_an_uncompressed_actor_is_refused_for_engine(built, tmp_path, capsys):
    uncompressed = _without(built, tmp_path, "compress")
    assert main(["export", str(uncompressed), "--to", "engine", "-o", str(tmp_path / "pkg")]) != 0
    assert "the actor is not compressed (run facerig compress)" in capsys.readouterr().err
    assert not (tmp_path / "pkg").exists()
    assert not list(tmp_path.glob(".pkg*"))


def test_a_mirrored_bind_transform_is_refused(built, tmp_path, capsys):
    """Blender skips the skeletal animation of a skeleton whose bind matrix has a negative determinant."""
    shutil.copytree(built / "session", tmp_path / "session")
    shutil.copytree(built / "actor", tmp_path / "actor")
    stage = Usd.Stage.Open(str(tmp_path / "actor" / "actor.usda"))
    skeleton = UsdSkel.Skeleton(stage.GetPrimAtPath("/Actor/Rig/Skeleton"))
    binds = list(skeleton.GetBindTransformsAttr().Get())
    from pxr import Gf

    binds[0] = Gf.Matrix4d(-1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1) * binds[0]
    skeleton.GetBindTransformsAttr().Set(binds)      # in the root layer: stronger than the align layer
    stage.GetRootLayer().Save()
    assert main(["export", str(tmp_path / "actor"), "--to", "usd", "-o", str(tmp_path / "a.usdc")]) == 2
    assert capsys.readouterr().err == (
        "facerig: error: /Actor/Rig/Skeleton: the bind transform of joint(s) head is mirrored (negative "
        "determinant); Blender skips the skeletal animation of such a skeleton\n")
    assert not (tmp_path / "a.usdc").exists()


def test_an_unknown_take_names_the_takes(actor, tmp_path, capsys):
    assert main(["export", str(actor), "--to", "usd", "-o", str(tmp_path / "a.usdc"), "--take", "take99"]) != 0
    assert "no solved take 'take99' (the takes are take01, take02)" in capsys.readouterr().err
    assert not list(tmp_path.iterdir())


def test_the_bound_take_is_the_default_and_all_takes_writes_one_file_each(actor, rig, tmp_path):
    assert rig.take.name == BOUND
    assert main(["export", str(actor), "--to", "gltf", "-o", str(tmp_path / "head.glb"), "--all-takes", "-q"]) == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["head_take01.glb", "head_take02.glb"]
    weights = {}
    for take in ("take01", "take02"):
        glb = read_glb(tmp_path / f"head_{take}.glb")
        assert [a["name"] for a in glb.doc["animations"]] == [take]
        sampler = glb.doc["animations"][0]["samplers"][0]
        weights[take] = glb.accessor(sampler["output"])
        chosen = read_export_rig(open_actor(actor), actor, take=take).take
        names = glb.doc["meshes"][0]["extras"]["targetNames"]
        order = [chosen.shape_names.index(n) for n in names]
        np.testing.assert_allclose(weights[take].reshape(24, -1), np.clip(chosen.weights[:, order], 0, 1), atol=1e-6)
    assert weights["take01"].shape != weights["take02"].shape or not np.allclose(weights["take01"], weights["take02"])


def test_solve_sets_the_actor_stage_range_from_the_bound_take(actor):
    stage = open_actor(actor)
    assert (stage.GetStartTimeCode(), stage.GetEndTimeCode()) == (0.0, 23.0)
    assert stage.GetRootLayer().HasStartTimeCode() and stage.GetRootLayer().HasEndTimeCode()


# --- usd -------------------------------------------------------------------------------------------------------------

def test_usd_asset_holds_the_skinned_head_and_nothing_else(outputs, rig):
    for key in ("usd", "usda"):
        layer = Sdf.Layer.FindOrOpen(str(outputs[key]))
        assert layer.GetFileFormat().formatId == ("usdc" if key == "usd" else "usda")
        assert not layer.subLayerPaths and not layer.externalReferences or \
            all(str(r).endswith(".png") for r in layer.externalReferences)
    stage = Usd.Stage.Open(str(outputs["usd"]))
    assert stage.GetTimeCodesPerSecond() == stage.GetFramesPerSecond() == 30.0
    assert (stage.GetStartTimeCode(), stage.GetEndTimeCode()) == (0.0, 23.0)
    types = {p.GetTypeName() for p in stage.Traverse()}
    assert types <= {"SkelRoot", "Skeleton", "SkelAnimation", "Mesh", "BlendShape", "Scope", "Material", "Shader"}
    assert not any(t.startswith("FaceRig") for t in types)
    head = stage.GetPrimAtPath(HEAD)
    assert head.HasAPI(UsdSkel.BindingAPI)
    binding = UsdSkel.BindingAPI(head)
    names, targets = binding.GetBlendShapesAttr().Get(), binding.GetBlendShapeTargetsRel().GetTargets()
    assert len(names) == len(targets) == len(rig.shapes) == 16
    skeleton = UsdSkel.Skeleton(stage.GetPrimAtPath(f"/{ACTOR_NAME}/Skeleton"))
    source = UsdSkel.BindingAPI(skeleton).GetAnimationSourceRel().GetTargets()
    animation = UsdSkel.Animation(stage.GetPrimAtPath(source[0]))
    weights = animation.GetBlendShapeWeightsAttr()
    assert weights.GetTimeSamples() == [float(t) for t in range(24)]
    assert list(animation.GetBlendShapesAttr().Get()) == list(names)
    for shape in targets:
        blend = UsdSkel.BlendShape(stage.GetPrimAtPath(shape))
        assert len(blend.GetOffsetsAttr().Get()) == len(blend.GetPointIndicesAttr().Get()) > 0
        assert len(blend.GetNormalOffsetsAttr().Get()) == len(blend.GetOffsetsAttr().Get())
    shaders = {UsdShade.Shader(p).GetIdAttr().Get() for p in stage.Traverse() if p.IsA(UsdShade.Shader)}
    assert shaders == {"UsdPreviewSurface", "UsdUVTexture", "UsdPrimvarReader_float2"}
    files = [UsdShade.Shader(p).GetInput("file").Get() for p in stage.Traverse()
             if p.IsA(UsdShade.Shader) and UsdShade.Shader(p).GetInput("file")]
    assert files and all(Path(f.resolvedPath).is_file() and f.path.endswith(".png") for f in files)
    assert validate_with(stage, validator_names("UsdSkelValidators")) == []


def test_usd_asset_evaluates_as_the_actor_does(actor, outputs):
    """UsdSkel on the exported asset against UsdSkel on the actor stage: the same skinned points."""
    stage = open_actor(actor)
    asset = Usd.Stage.Open(str(outputs["usd"]))
    from facerig_usd.actor import RIG_MESH

    for frame in FRAMES:
        expected = usdskel_points(stage, RIG_MESH, float(frame))
        got = usdskel_points(asset, HEAD, float(frame))
        assert np.abs(got - expected).max() <= 1e-6 * np.ptp(expected, 0).max()


def test_blender_imports_the_usd_asset_with_its_keys_range_and_positions(outputs, rig):
    if why := external.missing("blender"):
        pytest.skip(why)
    report, points = external.blender_probe(outputs["usd"], "usd", "Head", list(FRAMES))
    assert list(report["meshes"]) == ["Head"] + [m for m in report["meshes"] if m != "Head"]
    assert report["meshes"]["Head"]["shape_keys"] == [s.name for s in rig.shapes]
    assert report["armatures"] == ["Skeleton"]
    assert (report["frame_start"], report["frame_end"]) == (0, 23)
    for name in report["meshes"]["Head"]["shape_keys"]:
        keyed = report["curves"][name]
        assert [f for f, _ in keyed] == [float(f) for f in range(24)]
        i = rig.take.shape_names.index(name)
        np.testing.assert_allclose([v for _, v in keyed], np.clip(rig.take.weights[:, i], 0, 1), atol=1e-6)
    for frame in FRAMES:
        truth = _truth(outputs["usd"], frame)
        error = np.abs(points[frame] - _blender_points(truth)).max() / np.ptp(truth, 0).max()
        assert error <= 1e-4, (frame, error)


# --- usdz ------------------------------------------------------------------------------------------------------------

def test_usdz_is_clean_under_the_usdz_and_usdskel_validators_and_the_arkit_rules(outputs):
    from facerig_usd.exporters.usdz import check
    from facerig_usd.validators.arkit import arkit_findings

    assert check(outputs["usdz"]) == []
    assert arkit_findings(outputs["usdz"]) == []
    with zipfile.ZipFile(outputs["usdz"]) as archive:
        names = archive.namelist()
        assert names[0] == f"{ACTOR_NAME}.usdc"
        assert sorted(names[1:]) == ["textures/ao.png", "textures/diffuse.png", "textures/normal.png"]
        assert all(i.compress_type == zipfile.ZIP_STORED for i in archive.infolist())
    stage = Usd.Stage.Open(str(outputs["usdz"]))
    assert UsdGeom.GetStageUpAxis(stage) == "Y"


def test_a_stored_but_unaligned_repack_fails_the_validators(outputs, tmp_path):
    from facerig_usd.exporters.usdz import check

    repacked = tmp_path / "unaligned.usdz"
    with zipfile.ZipFile(outputs["usdz"]) as source, zipfile.ZipFile(repacked, "w", zipfile.ZIP_STORED) as out:
        for info in source.infolist():
            out.writestr(zipfile.ZipInfo(info.filename, info.date_time), source.read(info.filename))
    findings = check(repacked)
    assert any("align" in f.lower() for f in findings), findings


def test_the_arkit_rules_bite(tmp_path, outputs):
    from facerig_usd.validators.arkit import arkit_findings

    bad = tmp_path / "bad.usdz"
    with zipfile.ZipFile(outputs["usdz"]) as source, zipfile.ZipFile(bad, "w", zipfile.ZIP_STORED) as out:
        for info in source.infolist():
            out.writestr(info, source.read(info.filename))
        out.writestr("shaders/skin.frag", "void main() {}")
    assert arkit_findings(bad) == [f"{bad}[shaders/skin.frag]: file type .frag is not one ARKit reads"]


# --- gltf ------------------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("key", ["gltf", "sparse"])
def test_gltf_validator_reports_no_errors_or_warnings(outputs, key):
    if why := external.missing("gltf-validator"):
        pytest.skip(why)
    report = external.gltf_validate(outputs[key])
    issues = report["issues"]
    assert (issues["numErrors"], issues["numWarnings"]) == (0, 0), issues["messages"][:5]
    info = report["info"]
    assert info["animationCount"] == 1 and info["hasMorphTargets"] and info["hasTextures"]


@pytest.mark.parametrize("key", ["gltf", "sparse"])
def test_gltf_structure_and_positions_read_back_with_numpy(outputs, rig, key):
    glb = read_glb(outputs[key])
    doc = glb.doc
    assert doc["asset"]["version"] == "2.0"
    mesh = doc["meshes"][doc["nodes"][next(i for i, n in enumerate(doc["nodes"]) if n.get("name") == "Head")]["mesh"]]
    primitive = mesh["primitives"][0]
    targets = primitive["targets"]
    assert len(mesh["extras"]["targetNames"]) == len(targets) == 16
    for target in targets:
        position = doc["accessors"][target["POSITION"]]
        assert "min" in position and "max" in position
        if key == "sparse":
            assert "bufferView" in position and "sparse" in position
            for view in (position["sparse"]["indices"]["bufferView"], position["sparse"]["values"]["bufferView"]):
                assert "target" not in doc["bufferViews"][view]
        else:
            assert "sparse" not in position
    channel = doc["animations"][0]["channels"][0]
    sampler = doc["animations"][0]["samplers"][channel["sampler"]]
    assert channel["target"]["path"] == "weights" and sampler["interpolation"] == "LINEAR"
    times = glb.accessor(sampler["input"])[:, 0]
    np.testing.assert_allclose(times, np.arange(24) / 30.0, atol=1e-6)
    assert doc["accessors"][sampler["output"]]["count"] == 24 * 16
    source, _, _ = split_vertices(rig.counts, rig.indices, rig.uv)
    for frame in FRAMES:
        truth = _truth(outputs["usd"], frame)
        got = glb.world_points("Head", frame / 30.0)
        assert np.abs(got - truth[source]).max() <= 1e-4 * np.ptp(truth, 0).max()
    # the morph weights at the frame times are the take's
    weights = glb.accessor(sampler["output"]).reshape(24, 16)
    order = [rig.take.shape_names.index(n) for n in mesh["extras"]["targetNames"]]
    np.testing.assert_allclose(weights, np.clip(rig.take.weights[:, order], 0, 1), atol=1e-6)


def test_gltf_step_interpolation_is_an_option(actor, tmp_path):
    assert main(["export", str(actor), "--to", "gltf", "-o", str(tmp_path / "step.glb"), "--interpolation", "STEP",
                 "--no-textures", "-q"]) == 0
    doc = read_glb(tmp_path / "step.glb").doc
    assert doc["animations"][0]["samplers"][0]["interpolation"] == "STEP"
    assert not doc.get("images")


def test_three_js_plays_the_glb_in_chromium(outputs, rig, tmp_path):
    if why := external.missing("three"):
        pytest.skip(why)
    glb = read_glb(outputs["gltf"])
    names = glb.doc["meshes"][0]["extras"]["targetNames"]
    source, _, _ = split_vertices(rig.counts, rig.indices, rig.uv)
    moved = np.linalg.norm(rig.dense_offsets(), axis=-1).max(0)[source]
    vertices = np.argsort(-moved)[:20].tolist() + [0]
    times = [0.0, 11 / 30.0, 23 / 30.0]
    shot = tmp_path / "three.png"
    result = external.three_probe(outputs["gltf"], times, 11 / 30.0, vertices, screenshot=shot)
    assert result["errors"] == []
    assert result["animations"][0]["name"] == BOUND
    assert result["animations"][0]["duration"] == pytest.approx(23 / 30.0, abs=1e-6)
    assert result["targets"] == 16 and result["targetNames"] == names
    order = [rig.take.shape_names.index(n) for n in names]
    for t, weights in zip(FRAMES, result["weights"]):
        np.testing.assert_allclose(weights, np.clip(rig.take.weights[t, order], 0, 1), atol=1e-6)
    truth = _truth(outputs["usd"], 11)
    assert np.abs(np.asarray(result["positions"]) - truth[source][vertices]).max() <= 1e-4 * np.ptp(truth, 0).max()
    # the picture shows the face: most of the middle is lit skin, not the clear colour
    from facerig_usd.files import read_image

    pixels = read_image(shot, "screenshot")[..., :3]
    background = pixels[2, 2]
    middle = pixels[pixels.shape[0] // 4: 3 * pixels.shape[0] // 4, pixels.shape[1] // 3: 2 * pixels.shape[1] // 3]
    face = np.abs(middle - background).max(-1) > 0.05
    assert face.mean() > 0.8, face.mean()
    assert middle[face].std(0).max() > 0.01          # shaded, not a flat silhouette


def test_blender_imports_the_glb_with_its_keys_and_animation(outputs, rig):
    if why := external.missing("blender"):
        pytest.skip(why)
    report, points = external.blender_probe(outputs["gltf"], "gltf", "Head", list(FRAMES), fps=30)
    names = read_glb(outputs["gltf"]).doc["meshes"][0]["extras"]["targetNames"]
    assert report["meshes"]["Head"]["shape_keys"] == names
    for name in names:
        assert [round(f) for f, _ in report["curves"][name]] == list(range(24))
    source, _, _ = split_vertices(rig.counts, rig.indices, rig.uv)
    for frame in FRAMES:
        truth = _truth(outputs["usd"], frame)[source]
        error = np.abs(points[frame] - _blender_points(truth)).max() / np.ptp(truth, 0).max()
        assert error <= 1e-4, (frame, error)


# --- engine ----------------------------------------------------------------------------------------------------------

def test_engine_manifest_is_valid_and_its_hashes_hold(outputs):
    import jsonschema

    package = outputs["engine"]
    manifest = json.loads((package / "manifest.json").read_text())
    jsonschema.validate(manifest, json.loads((package / "manifest.schema.json").read_text()))
    files = sorted(str(p.relative_to(package)) for p in package.rglob("*") if p.is_file())
    assert sorted(manifest["files"]) == [f for f in files if f != "manifest.json"]
    for name, digest in manifest["files"].items():
        assert hashlib.sha256((package / name).read_bytes()).hexdigest() == digest, name
    formats = {t["file"]: t["format"] for t in manifest["textures"]}
    assert formats["textures/diffuse_base.dds"] == "BC7_UNORM_SRGB"
    assert {f for n, f in formats.items() if n != "textures/diffuse_base.dds"} == {"BC7_UNORM"}
    for texture in manifest["textures"]:
        assert texture["mips"] == int(np.log2(max(texture["width"], texture["height"]))) + 1
    assert manifest["fps"] == 30.0 and manifest["frames"] == 24 and manifest["axes"]["up"] == "+Y"


def test_engine_shaders_compile(outputs, tmp_path):
    import subprocess

    package = outputs["engine"]
    manifest = json.loads((package / "manifest.json").read_text())
    assert {(s["program"], s["stage"]) for s in manifest["shaders"]} == {
        (p, s) for p in ("skin", "eye", "teeth") for s in ("vertex", "fragment")}
    for shader in manifest["shaders"]:
        stage = "vert" if shader["stage"] == "vertex" else "frag"
        glsl = subprocess.run(["glslangValidator", "-G", "--auto-map-locations", "-S", stage, "-o",
                               str(tmp_path / "a.spv"), str(package / shader["glsl"])], capture_output=True, text=True)
        assert glsl.returncode == 0, glsl.stdout
        hlsl = subprocess.run(["glslangValidator", "-D", "-V", "-S", stage, "-e", shader["entryPoints"]["hlsl"],
                               "--auto-map-locations", "--auto-map-bindings", "-o", str(tmp_path / "b.spv"),
                               str(package / shader["hlsl"])], capture_output=True, text=True)
        assert hlsl.returncode == 0, hlsl.stdout
        msl = (package / shader["msl"]).read_text()
        assert f" {shader['entryPoints']['msl']}(" in msl and "#include <metal_stdlib>" in msl
        source = (package / shader["glsl"]).read_text()
        assert all(f" {u}" in source for u in shader["uniforms"])


# The package read from its manifest alone: no import of the project's decoder.

def _dds_rgba(path: Path) -> np.ndarray:
    """Mip 0 of a DX10 BC7 DDS as (H, W, 4) uint8 RGBA, decoded by texture2ddecoder."""
    import texture2ddecoder

    data = path.read_bytes()
    assert data[:4] == b"DDS " and data[84:88] == b"DX10"
    height, width = struct.unpack_from("<II", data, 12)
    dxgi = struct.unpack_from("<I", data, 128)[0]
    assert dxgi in (98, 99)                  # BC7_UNORM, BC7_UNORM_SRGB
    blocks = ((width + 3) // 4) * ((height + 3) // 4) * 16
    bgra = texture2ddecoder.decode_bc7(data[148:148 + blocks], width, height)
    return np.frombuffer(bgra, np.uint8).reshape(height, width, 4)[..., [2, 1, 0, 3]]


def _bilinear(image: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """``image`` (H, W, C) at (u, v), texel row 0 at v = 1, edges clamped."""
    h, w = image.shape[:2]
    x, y = u * w - 0.5, (1.0 - v) * h - 0.5
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    fx, fy = (x - x0)[..., None], (y - y0)[..., None]

    def at(yy, xx):
        return image[np.clip(yy, 0, h - 1), np.clip(xx, 0, w - 1)]
    return ((1 - fy) * ((1 - fx) * at(y0, x0) + fx * at(y0, x0 + 1))
            + fy * ((1 - fx) * at(y0 + 1, x0) + fx * at(y0 + 1, x0 + 1)))


def _to_grid(plane: np.ndarray, size: int) -> np.ndarray:
    n = plane.shape[0]
    if n == size:
        return plane
    if n > size:
        f = n // size
        return plane.reshape(size, f, size, f).mean((1, 3))
    centres = (np.arange(size) + 0.5) / size
    u, v = np.meshgrid(centres, 1.0 - centres)
    return _bilinear(plane[..., None], u, v)[..., 0]


def test_engine_package_decodes_from_the_manifest_alone_to_its_conformance(outputs):
    package = outputs["engine"]
    manifest = json.loads((package / "manifest.json").read_text())
    conformance = json.loads((package / manifest["conformance"]).read_text())
    weights_bin = np.fromfile(package / manifest["weights"]["file"], "<f4")
    channels = "rgba"
    masks = {m["region"]: m for m in manifest["regionMasks"]}
    checked = 0
    for basis in manifest["bases"]:
        size, k = basis["resolution"], basis["componentCount"]
        u0, v0, u1, v1 = basis["zoomWindow"]
        mean_rgba = _dds_rgba(package / basis["meanTexture"]).astype(np.float64) / 255.0
        mean = mean_rgba[..., [channels.index(c) for c in basis["meanChannels"]]]
        if basis["meanColorSpace"] == "sRGB":
            mean = np.where(mean <= 0.04045, mean / 12.92, ((mean + 0.055) / 1.055) ** 2.4)
        codes = np.concatenate([_dds_rgba(package / t) for t in basis["basisTextures"]], -1)[..., :k]
        planes = codes.astype(np.float64) / 255.0 * np.asarray(basis["componentScale"]) + basis["componentBias"]
        region_planes = []
        for region in basis["regions"]:
            mask = masks[region]
            assert mask["window"] == basis["zoomWindow"]
            plane = _dds_rgba(package / mask["texture"])[..., channels.index(mask["channel"])] / 255.0
            region_planes.append(_to_grid(plane, size))
        block = manifest["weights"]["blocks"][f"textureWeights:{basis['channel']}"]
        for texel in (t for t in conformance["texels"] if t["channel"] == basis["channel"]):
            x, y, f = texel["x"], texel["y"], texel["frame"]
            start = block["offset"] // 4 + f * block["floatsPerFrame"]
            w = weights_bin[start:start + block["floatsPerFrame"]].reshape(basis["sampleChannels"],
                                                                           len(basis["regions"]), k)
            u = u0 + (x + 0.5) / size * (u1 - u0)
            v = v1 - (y + 0.5) / size * (v1 - v0)
            value = _bilinear(mean, np.asarray(u), np.asarray(v)).copy()
            for c in range(basis["sampleChannels"]):
                for r in range(len(basis["regions"])):
                    value[c] += region_planes[r][y, x] * (w[c, r] * planes[y, x]).sum()
            np.testing.assert_allclose(value, texel["value"], atol=conformance["tolerances"]["texel"])
            checked += 1
    assert checked == len(conformance["texels"]) > 0
    # vertices: mesh.glb's morph targets weighted by weights.bin, moved by the head's motion
    glb = read_glb(package / manifest["mesh"]["file"])
    primitive = glb.doc["meshes"][0]["primitives"][0]
    rest = glb.accessor(primitive["attributes"]["POSITION"])
    deltas = [glb.accessor(t["POSITION"]) for t in primitive["targets"]]
    blocks = manifest["weights"]["blocks"]

    def frame_block(name: str, f: int) -> np.ndarray:
        b = blocks[name]
        start = b["offset"] // 4 + f * b["floatsPerFrame"]
        return weights_bin[start:start + b["floatsPerFrame"]].astype(np.float64)

    from scipy.spatial.transform import Rotation

    for vertex in conformance["vertices"]:
        f, i = vertex["frame"], vertex["glbVertex"]
        weights = frame_block("blendShapeWeights", f)
        local = rest[i] + sum(w * d[i] for w, d in zip(weights, deltas))
        moved = Rotation.from_quat(frame_block("headRotation", f)).apply(local) + frame_block("headTranslation", f)
        np.testing.assert_allclose(moved, vertex["position"], atol=conformance["tolerances"]["vertexMeters"])
