"""Bad input, as a careless or hostile user gives it: one line naming the file and the problem, exit 2 (1 for a
scan left out), nothing written or lost, nothing read from outside the session or the actor."""
from __future__ import annotations

import fcntl
import json
import os
import shutil
import stat
from pathlib import Path

import numpy as np
import pytest
from pxr import Sdf, Usd

from facerig_usd import FaceRigError
from facerig_usd.cli import main
from facerig_usd.files import read_image
from facerig_usd.geometry.mesh import read_mesh
from facerig_usd.stage import LOCK_FILE, TEMP_MARK, actor_lock, write_layer
from facerig_usd.validators import validate_stage

from conftest import MINIMAL_ACTOR, REPO


def _edit(session: Path, change) -> Path:
    manifest = session / "session.json"
    data = json.loads(manifest.read_text())
    change(data)
    manifest.write_text(json.dumps(data))
    return manifest


def _ingest(session: Path, actor: Path, capsys, *extra: str) -> tuple[int, str]:
    code = main(["ingest", str(session), "-o", str(actor), "-q", *extra])
    return code, capsys.readouterr().err


def _one_error(err: str) -> str:
    """The single error line, without its prefix."""
    assert err.count("\n") == 1 and "Traceback" not in err, err
    assert err.startswith("facerig: error: ")
    return err[len("facerig: error: "):].rstrip("\n")


def _ingested(session: Path, tmp_path: Path) -> Path:
    actor = tmp_path / "actor"
    assert main(["ingest", str(session), "-o", str(actor), "-q"]) == 0
    return actor


class TestManifest:
    @pytest.mark.parametrize("change, message", [
        (lambda m: m.clear() or m.update({"scans": 1}), "the manifest: 'format' is a required property"),
        (lambda m: m["rig"].update(dot_radius="big"), 'rig.dot_radius: must be a number, not a string ("big")'),
        (lambda m: m["scans"][1].update(facs="AU6"), 'scans[1].facs: must be an array, not a string ("AU6")'),
        (lambda m: m["capture"].update(resolution=[5184]), "capture.resolution: must have exactly 2 items, not 1"),
        (lambda m: m.update(version=True), "version: must be an integer, not a boolean (true)"),
        (lambda m: m["rig"].update(dot_radius=0), "rig.dot_radius: 0 is less than or equal to the minimum of 0"),
        (lambda m: m["takes"][0].update(fps=-30), "takes[0].fps: -30 is less than or equal to the minimum of 0"),
        (lambda m: m["scans"][0].update(textrue="x.png"),
         "scans[0]: unknown field(s) ('textrue' was unexpected)"),
    ])
    def test_types_and_ranges_name_the_field(self, session_copy, tmp_path, capsys, change, message):
        manifest = _edit(session_copy, change)
        code, err = _ingest(session_copy, tmp_path / "actor", capsys)
        assert (code, _one_error(err)) == (2, f"{manifest}: {message}")
        assert not (tmp_path / "actor").exists()

    def test_a_list_is_no_manifest(self, session_copy, tmp_path, capsys):
        (session_copy / "session.json").write_text("[1, 2]")
        code, err = _ingest(session_copy, tmp_path / "actor", capsys)
        assert (code, _one_error(err)) == (2, f"{session_copy / 'session.json'}: the manifest: must be an object, "
                                              "not an array ([1, 2])")

    def test_nan_literal_and_repeated_keys(self, session_copy, tmp_path, capsys):
        manifest = session_copy / "session.json"
        text = manifest.read_text()
        manifest.write_text(text.replace('"dot_radius": 1.5', '"dot_radius": NaN'))
        assert _one_error(_ingest(session_copy, tmp_path / "a", capsys)[1]) == (
            f"{manifest}: session manifest is not valid JSON (NaN is not a JSON number)")
        manifest.write_text(text.replace('"units": "mm"', '"units": "mm", "units": "cm"'))
        assert _one_error(_ingest(session_copy, tmp_path / "a", capsys)[1]) == (
            f"{manifest}: session manifest is not valid JSON (key 'units' appears twice)")


class TestContainment:
    def test_paths_that_leave_the_session(self, session_copy, tmp_path, capsys):
        manifest = _edit(session_copy, lambda m: m["rig"].update(mesh="../elsewhere/base.obj"))
        (tmp_path / "elsewhere").mkdir()
        shutil.copy(session_copy / "rig" / "base.obj", tmp_path / "elsewhere" / "base.obj")
        assert _one_error(_ingest(session_copy, tmp_path / "actor", capsys)[1]) == (
            f"{manifest}: rig.mesh names ../elsewhere/base.obj, which lies outside the session folder "
            f"{session_copy} (pass --allow-outside to read files elsewhere)")
        assert _ingest(session_copy, tmp_path / "actor", capsys, "--allow-outside")[0] == 0

    def test_absolute_paths_and_symlinks_out(self, session_copy, tmp_path, capsys):
        manifest = _edit(session_copy, lambda m: m["rig"].update(markers="/etc/passwd"))
        assert _one_error(_ingest(session_copy, tmp_path / "actor", capsys)[1]) == (
            f"{manifest}: rig.markers names the absolute path /etc/passwd; paths are relative to the session "
            "folder (pass --allow-outside to read files elsewhere)")
        _edit(session_copy, lambda m: m["rig"].update(markers="rig/markers.json"))
        (session_copy / "rig" / "markers.json").unlink()
        (session_copy / "rig" / "markers.json").symlink_to("/etc/passwd")
        assert _one_error(_ingest(session_copy, tmp_path / "actor", capsys)[1]) == (
            f"{manifest}: rig.markers names rig/markers.json, a symlink to /etc/passwd, which lies outside the "
            f"session folder {session_copy} (pass --allow-outside to follow it)")

    def test_actor_sublayer_and_texture_outside(self, session_copy, tmp_path, capsys):
        actor = _ingested(session_copy, tmp_path)
        root = Sdf.Layer.FindOrOpen(str(actor / "actor.usda"))
        root.subLayerPaths.append(str(MINIMAL_ACTOR / "layers" / "solve.usda"))
        root.Save()
        assert main(["info", str(actor)]) == 2
        assert _one_error(capsys.readouterr().err) == (
            f"{actor / 'actor.usda'}: sublayer {MINIMAL_ACTOR / 'layers' / 'solve.usda'} lies outside the actor "
            f"folder {actor} and its capture session {session_copy}; refusing to read it (pass --allow-outside "
            "to allow this)")
        del root.subLayerPaths[-1]
        root.Save()
        ingest_layer = Sdf.Layer.FindOrOpen(str(actor / "layers" / "ingest.usda"))
        attr = ingest_layer.GetAttributeAtPath("/Actor/Capture/smile.faceRig:scan:sourceTexture")
        outside = tmp_path / "other.png"
        shutil.copy(session_copy / "scans" / "smile.png", outside)
        attr.default = Sdf.AssetPath(str(outside))
        ingest_layer.Save()
        assert main(["align", str(actor), "--scans", "smile", "-q"]) == 1
        err = capsys.readouterr().err
        assert (f"facerig: error: scan 'smile': texture {outside} lies outside the actor folder {actor} and its "
                f"capture session {session_copy}; refusing to read it") in err


class TestFiles:
    def test_directory_fifo_and_device(self, session_copy, tmp_path, capsys):
        mesh = session_copy / "scans" / "smile.obj"
        original = mesh.read_bytes()
        mesh.unlink()
        mesh.mkdir()
        code, err = _ingest(session_copy, tmp_path / "actor", capsys)
        assert (code, _one_error(err)) == (2, f"{mesh}: scans[1].mesh is a directory, not a file")
        mesh.rmdir()
        os.mkfifo(mesh)   # would block a reader forever
        assert _one_error(_ingest(session_copy, tmp_path / "actor", capsys)[1]) == (
            f"{mesh}: scans[1].mesh is not a regular file (a device, FIFO or socket)")
        mesh.unlink()
        mesh.write_bytes(original)
        markers = session_copy / "rig" / "markers.json"
        markers.unlink()
        markers.symlink_to("/dev/zero")   # would read until memory runs out
        assert _one_error(_ingest(session_copy, tmp_path / "actor", capsys, "--allow-outside")[1]) == (
            f"{Path('/dev/zero')}: rig.markers is not a regular file (a device, FIFO or socket)")

    def test_huge_texture_is_refused_before_decoding(self, session_copy, tmp_path, capsys):
        import cv2

        texture = session_copy / "scans" / "smile.png"
        cv2.imwrite(str(texture), np.zeros((20000, 20000), np.uint8))   # a few hundred kB, 400M texels
        code, err = _ingest(session_copy, tmp_path / "actor", capsys)
        assert code == 1
        assert _one_error(err) == (f"{texture}: texture of scan 'smile' ({session_copy / 'scans' / 'smile.obj'}) "
                                   "is 20000 x 20000 texels, more than the 268,435,456 (at most 32768 a side) a "
                                   "texture may have")

    def test_grey_texture_reads_as_rgb_and_nan_texels_are_refused(self, tmp_path):
        import OpenImageIO as oiio

        grey = tmp_path / "grey.png"
        out = oiio.ImageOutput.create(str(grey))
        out.open(str(grey), oiio.ImageSpec(8, 4, 1, oiio.UINT8))
        out.write_image(np.full((4, 8, 1), 128, np.uint8))
        out.close()
        image = read_image(grey, "texture")
        assert image.shape == (4, 8, 3) and np.allclose(image, 128 / 255)
        exr = tmp_path / "nan.exr"
        pixels = np.ones((4, 8, 3), np.float32)
        pixels[2, 5, 1] = np.nan
        out = oiio.ImageOutput.create(str(exr))
        out.open(str(exr), oiio.ImageSpec(8, 4, 3, oiio.FLOAT))
        out.write_image(pixels)
        out.close()
        with pytest.raises(FaceRigError) as error:
            read_image(exr, "texture")
        assert str(error.value) == f"{exr}: texture has a NaN or infinite texel (row 2, column 5)"


class TestMeshes:
    def _obj(self, tmp_path: Path, text: str) -> Path:
        path = tmp_path / "m.obj"
        path.write_text(text)
        return path

    def test_index_zero_and_past_the_end(self, tmp_path):
        with pytest.raises(FaceRigError) as error:
            read_mesh(self._obj(tmp_path, "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 0 1 2\n"))
        assert str(error.value) == f"{tmp_path / 'm.obj'}:4: vertex index 0 (OBJ indices start at 1)"
        with pytest.raises(FaceRigError) as error:
            read_mesh(self._obj(tmp_path, "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 4\n"))
        assert str(error.value) == f"{tmp_path / 'm.obj'}:4: vertex index 4 is past the 3 vertices of the file"

    def test_relative_indices_and_tabs_read_like_absolute_ones(self, tmp_path):
        absolute = read_mesh(self._obj(tmp_path, "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 1 1 0\nvt 0 0\nvt 1 0\nvt 0 1\n"
                                                 "vt 1 1\nf 1/1 2/2 4/4 3/3\n"))
        relative = read_mesh(self._obj(tmp_path, "v\t0 0 0\nv 1\t0 0\nv 0 1 0\nv 1 1 0\nvt 0 0\nvt 1 0\n"
                                                 "vt 0 1\nvt 1 1\nf\t-4/-4 -3/-3 -1/-1 -2/-2\n"))
        for a, b in zip(absolute, relative):
            np.testing.assert_array_equal(a, b)
        assert absolute.triangles.tolist() == [[0, 1, 3], [0, 3, 2]]
        assert absolute.uv is not None

    @pytest.mark.parametrize("text, message", [
        ("v 0 0 zero\n", "1: a vertex needs three numbers, not 'v 0 0 zero'"),
        ("v 0 0 0\nv 1 0 0\nv 0 1 nan\nf 1 2 3\n", "3: vertex coordinate is NaN or infinite"),
        ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2\n", "4: a face needs at least three corners, not 'f 1 2'"),
        ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3/x\n", "4: face corner '3/x' is not an index (v, v/vt, v//vn or "
                                                   "v/vt/vn)"),
        ("v 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\nf 1/1 2/1 3/1\nf 1 2 3\n",
         "6: 1 faces have no texture coordinates while 1 have them; give every face its UVs or none"),
        ("v 0 0 0\nf -2 1 1\n", "2: relative vertex index -2 reaches before the first of the 1 defined so far"),
    ])
    def test_bad_obj_lines_name_the_line(self, tmp_path, text, message):
        with pytest.raises(FaceRigError) as error:
            read_mesh(self._obj(tmp_path, text))
        assert str(error.value) == f"{tmp_path / 'm.obj'}:{message}"

    def test_binary_and_other_formats(self, tmp_path):
        (tmp_path / "m.obj").write_bytes(b"v 0 0 0\n\xff\xfe\x00")
        with pytest.raises(FaceRigError) as error:
            read_mesh(tmp_path / "m.obj")
        assert str(error.value) == f"{tmp_path / 'm.obj'}: not a text OBJ file (byte 8 is not UTF-8)"
        (tmp_path / "m.stl").write_text("solid")
        with pytest.raises(FaceRigError) as error:
            read_mesh(tmp_path / "m.stl")
        assert str(error.value) == f"{tmp_path / 'm.stl'}: meshes must be OBJ or PLY, not '.stl'"

    def test_ply_with_uvs(self, tmp_path):
        import trimesh

        box = trimesh.creation.box()
        uv = np.random.default_rng(0).random((len(box.vertices), 2))
        box.visual = trimesh.visual.TextureVisuals(uv=uv)
        box.export(tmp_path / "box.ply")
        mesh = read_mesh(tmp_path / "box.ply")
        np.testing.assert_allclose(mesh.points, box.vertices)
        np.testing.assert_allclose(mesh.uv[mesh.uv_index], uv[box.faces], atol=1e-6)
        (tmp_path / "bad.ply").write_text("ply\nformat ascii 1.0\nelement vertex 3\nend_header\n0 0\n")
        with pytest.raises(FaceRigError) as error:
            read_mesh(tmp_path / "bad.ply")
        assert str(error.value).startswith(f"{tmp_path / 'bad.ply'}: not a PLY mesh trimesh can read (")

    def test_mesh_nan_is_refused_at_ingest(self, session_copy, tmp_path, capsys):
        mesh = session_copy / "rig" / "base.obj"
        lines = mesh.read_text().splitlines(keepends=True)
        first = next(i for i, line in enumerate(lines) if line.startswith("v "))
        lines[first] = "v nan 0 0\n"
        mesh.write_text("".join(lines))
        code, err = _ingest(session_copy, tmp_path / "actor", capsys)
        assert (code, _one_error(err)) == (2, f"{mesh}:{first + 1}: vertex coordinate is NaN or infinite")
        assert not (tmp_path / "actor").exists()


class TestRigAndTakes:
    def test_regions_without_keys_or_with_nan(self, session_copy, tmp_path, capsys):
        regions = session_copy / "rig" / "regions.npz"
        with np.load(regions) as data:
            names, weights = data["names"], data["weights"]
        np.savez(regions, foo=np.zeros(3))
        assert _one_error(_ingest(session_copy, tmp_path / "actor", capsys)[1]) == (
            f"{regions}: regions file lacks names and weights (it needs 'names' (R,) and 'weights' (V, R))")
        weights[7, 2] = np.nan
        np.savez(regions, names=names, weights=weights)
        assert _one_error(_ingest(session_copy, tmp_path / "actor", capsys)[1]) == (
            f"{regions}: region weight of vertex 7 is NaN or infinite")
        regions.write_bytes(b"not a zip")
        assert _one_error(_ingest(session_copy, tmp_path / "actor", capsys)[1]).startswith(
            f"{regions}: not a readable .npz regions file (")
        assert not (tmp_path / "actor").exists()

    def test_markers_that_are_not_vertex_indices(self, session_copy, tmp_path, capsys):
        markers = session_copy / "rig" / "markers.json"
        data = json.loads(markers.read_text())
        first = next(iter(data))
        for bad, message in ((99999999, "names vertex 99999999, outside the base mesh's"),
                             (True, "must be a vertex index (an integer), not True"),
                             ("7", "must be a vertex index (an integer), not '7'")):
            markers.write_text(json.dumps({**data, first: bad}))
            assert message in _one_error(_ingest(session_copy, tmp_path / "actor", capsys)[1])

    def test_c3d_garbage_truncated_and_unknown_labels(self, session_copy, tmp_path, capsys):
        from facerig_usd.samples.mocap import write_c3d

        take = session_copy / "mocap" / "take01.c3d"
        good = take.read_bytes()
        take.write_bytes(b"garbage" * 10)
        assert _one_error(_ingest(session_copy, tmp_path / "actor", capsys)[1]) == (
            f"{take}: take 'take01' is not a readable C3D file (File must be a valid c3d file: iostream error)")
        take.write_bytes(good[: len(good) - 3000])   # whole frames lost from the end
        assert "take 'take01' is truncated: its header declares 20 frames, the file holds" in \
            _one_error(_ingest(session_copy, tmp_path / "actor", capsys)[1])
        write_c3d(take, ["Subject:x1", "Subject:x2"], np.zeros((5, 2, 3)), 30.0)
        assert _one_error(_ingest(session_copy, tmp_path / "actor", capsys)[1]) == (
            f"{take}: take 'take01' shares no marker with the rig (its labels: Subject:x1, Subject:x2)")
        assert not (tmp_path / "actor").exists()

    def test_take_rate_is_checked_and_recorded(self, session_copy, tmp_path, capsys):
        _edit(session_copy, lambda m: m["takes"][0].update(fps=60))
        take = session_copy / "mocap" / "take01.c3d"
        assert _one_error(_ingest(session_copy, tmp_path / "actor", capsys)[1]) == (
            f"{take}: take 'take01' is recorded at 30 frames/s but the manifest says 60")
        _edit(session_copy, lambda m: m["takes"][0].pop("fps"))
        actor = _ingested(session_copy, tmp_path)
        stage = Usd.Stage.Open(str(actor / "actor.usda"))
        prim = stage.GetPrimAtPath("/Actor/Mocap/take01")
        assert prim.GetAttribute("faceRig:take:framesPerSecond").Get() == 30.0

    def test_dot_radius_is_recorded(self, session_copy, tmp_path):
        _edit(session_copy, lambda m: m.update(units="cm") or m["rig"].update(dot_radius=0.2))
        actor = _ingested(session_copy, tmp_path)
        stage = Usd.Stage.Open(str(actor / "actor.usda"))
        markers = stage.GetPrimAtPath("/Actor/Rig/Markers")
        assert markers.GetAttribute("dotRadius").Get() == pytest.approx(2.0)   # 0.2 cm in stage mm


class TestActorFolder:
    def test_overwrite_replaces_an_actor_again_and_again(self, session_copy, tmp_path, capsys):
        actor = _ingested(session_copy, tmp_path)
        code, err = _ingest(session_copy, actor, capsys)
        assert (code, _one_error(err)) == (2, f"{actor / 'actor.usda'}: an actor already exists here (pass "
                                              "--overwrite to replace its ingest and rig layers)")
        for _ in range(2):
            assert _ingest(session_copy, actor, capsys, "--overwrite") == (0, "")
        stage = Usd.Stage.Open(str(actor / "actor.usda"))
        assert list(stage.GetRootLayer().subLayerPaths) == ["./layers/rig.usda", "./layers/ingest.usda"]
        assert validate_stage(stage) == []

    def test_a_refused_rig_writes_nothing(self, session_copy, tmp_path, capsys):
        (tmp_path / "actor").mkdir()
        (session_copy / "rig" / "markers.json").write_text("{}")
        code, err = _ingest(session_copy, tmp_path / "actor", capsys)
        assert code == 2 and "marker site must be a JSON object" in err
        assert list((tmp_path / "actor").iterdir()) == []

    def test_a_folder_that_is_not_an_actor_is_left_alone(self, session_copy, tmp_path, capsys):
        target = tmp_path / "mine"
        (target / "scans").mkdir(parents=True)
        (target / "scans" / "smile.usdc").write_text("the user's own file")
        for extra in ((), ("--overwrite",)):
            code, err = _ingest(session_copy, target, capsys, *extra)
            assert (code, _one_error(err)) == (2, f"{target}: the folder is not empty and holds no actor; "
                                                  "refusing to write into it (give a new or empty folder)")
        assert (target / "scans" / "smile.usdc").read_text() == "the user's own file"

    def test_a_killed_ingest_is_resumed_with_overwrite(self, session_copy, tmp_path, capsys):
        actor = tmp_path / "actor"
        (actor / "scans").mkdir(parents=True)
        (actor / LOCK_FILE).write_text("12345")                # what a killed ingest leaves
        (actor / "scans" / f".neutral.usdc.12345-ab{TEMP_MARK}.usdc").write_text("half")
        code, err = _ingest(session_copy, actor, capsys)
        assert (code, _one_error(err)) == (2, f"{actor}: an ingest that did not finish left files here; pass "
                                              "--overwrite to replace them")
        assert _ingest(session_copy, actor, capsys, "--overwrite") == (0, "")
        assert not list(actor.rglob(f"*{TEMP_MARK}*")) and not (actor / LOCK_FILE).exists()
        assert validate_stage(Usd.Stage.Open(str(actor / "actor.usda"))) == []

    def test_validate_reports_an_actor_whose_layers_are_missing(self, session_copy, tmp_path, capsys):
        actor = _ingested(session_copy, tmp_path)
        root = Sdf.Layer.FindOrOpen(str(actor / "actor.usda"))
        root.subLayerPaths.clear()
        root.Save()
        assert main(["validate", str(actor)]) == 1
        assert ("ERROR   faceRig:ActorLayers.MissingStageLayer  /Actor  the actor composes no layers/ingest.usda, "
                "layers/rig.usda: its ingest did not finish (run facerig ingest again with --overwrite)"
                in capsys.readouterr().out)

    def test_truncated_layer_under_validate_and_info(self, session_copy, tmp_path, capsys):
        actor = _ingested(session_copy, tmp_path)
        rig = actor / "layers" / "rig.usda"
        rig.write_bytes(rig.read_bytes()[:5000])
        for command in ("validate", "info"):
            assert main([command, str(actor)]) == 2
            assert _one_error(capsys.readouterr().err).startswith(
                f"{rig}: sublayer of {actor / 'actor.usda'} is not a readable USD layer (")

    def test_a_write_that_is_refused_is_one_line(self, session_copy, tmp_path, capsys, monkeypatch):
        actor = _ingested(session_copy, tmp_path)

        def refuse(*args, **kwargs):
            raise PermissionError(13, "Permission denied")

        monkeypatch.setattr(os, "replace", refuse)   # as on a read-only actor (root ignores chmod)
        assert main(["regions", str(actor), "--replace"]) == 2
        assert _one_error(capsys.readouterr().err) == (f"{actor / 'layers' / 'regions.usda'}: cannot be written "
                                                       "(Permission denied)")
        assert not (actor / "layers" / "regions.usda").exists()
        assert not list(actor.rglob(f"*{TEMP_MARK}*"))

    def test_regions_count_beyond_the_sites(self, session_copy, tmp_path, capsys):
        actor = _ingested(session_copy, tmp_path)
        sites = len(json.loads((session_copy / "rig" / "markers.json").read_text()))
        assert main(["regions", str(actor), "--replace", "--count", "500"]) == 2
        assert _one_error(capsys.readouterr().err) == (
            f"{actor}: --count 500 regions cannot be made from the rig's {sites} marker sites (give 1 to {sites})")


class TestLayerFiles:
    def test_other_files_beside_a_layer_survive_its_write(self, minimal_actor_copy):
        keep = minimal_actor_copy / "layers" / ".shapes.usda.orig"
        keep.write_text("a user's backup")
        stale = minimal_actor_copy / "layers" / f".shapes.usda.999999-dead{TEMP_MARK}.usda"
        stale.write_text("a killed writer's temporary")
        with write_layer(minimal_actor_copy, "shapes") as stage:
            stage.OverridePrim("/Actor/Rig")
        assert keep.read_text() == "a user's backup"
        assert not stale.exists()

    def test_layers_get_the_umask_mode(self, minimal_actor_copy):
        old = os.umask(0o027)
        try:
            with write_layer(minimal_actor_copy, "shapes") as stage:
                stage.OverridePrim("/Actor/Rig")
        finally:
            os.umask(old)
        assert stat.S_IMODE((minimal_actor_copy / "layers" / "shapes.usda").stat().st_mode) == 0o640

    def test_a_second_writer_is_refused_while_one_holds_the_lock(self, minimal_actor_copy):
        lock = minimal_actor_copy / LOCK_FILE
        with open(lock, "w") as other:   # another process's lock: a separate open file description
            other.write("4242")
            other.flush()
            fcntl.flock(other, fcntl.LOCK_EX)
            with pytest.raises(FaceRigError) as error:
                with write_layer(minimal_actor_copy, "shapes") as stage:
                    stage.OverridePrim("/Actor/Rig")
            assert str(error.value) == (f"{minimal_actor_copy}: another facerig process (pid 4242) is writing "
                                        "this actor; wait for it to finish")
        with actor_lock(minimal_actor_copy):   # free again once the other let go
            pass


class TestCommandLine:
    @pytest.mark.parametrize("argv, message", [
        (["align", "x", "--dot-radius", "0"], "argument --dot-radius: 0 must be more than 0"),
        (["align", "x", "--dot-radius", "nan"], "argument --dot-radius: 'nan' is not a finite number"),
        (["align", "x", "--jobs", "0"], "argument --jobs: 0 must be at least 1"),
        (["samples", "make", "--out", "x", "--noise-mm", "nan"], "argument --noise-mm: 'nan' is not a finite number"),
        (["samples", "make", "--out", "x", "--scan-faces", "-5"], "argument --scan-faces: -5 must be at least 100"),
        (["regions", "x", "--count", "two"], "argument --count: 'two' is not an integer"),
    ])
    def test_bad_numbers(self, argv, message, capsys):
        with pytest.raises(SystemExit) as exit_:
            main(argv)
        assert exit_.value.code == 2
        assert capsys.readouterr().err.splitlines()[-1].endswith(f"error: {message}")

    def test_ict_source_needs_its_folder(self, tmp_path, capsys, monkeypatch):
        monkeypatch.delenv("FACERIG_ICT_DIR", raising=False)
        assert main(["samples", "make", "--source", "ict", "--out", str(tmp_path / "s")]) == 2
        assert _one_error(capsys.readouterr().err) == (
            "the ict source needs the ICT-FaceKit folder: pass --ict-dir or set FACERIG_ICT_DIR (in this project: "
            "../shared/data/ict-facekit)")


def test_geometry_only_scans_and_a_symlinked_actor(session_copy, tmp_path, capsys):
    """Scans with manifest markers and no texture are ingested and aligned without the flow; through a
    symlinked actor folder the shapes layer still gets every blendshape."""
    def geometry_only(manifest):
        for scan in manifest["scans"]:
            scan.pop("texture")
            scan["markers"] = f"truth/{scan['name']}_markers.json"
    _edit(session_copy, geometry_only)
    actor = _ingested(session_copy, tmp_path)
    link = tmp_path / "link"
    link.symlink_to(actor)
    assert main(["align", str(link), "-q"]) == 0
    capsys.readouterr()
    assert main(["align", str(link), "--scans", "smile", "-q", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert [s["scan"] for s in report["scans"]] == ["smile"] and report["scans"][0]["texture_flow"] is None
    stage = Usd.Stage.Open(str(actor / "actor.usda"))
    assert list(stage.GetPrimAtPath("/Actor/Rig/Head").GetAttribute("skel:blendShapes").Get()) == ["smile"]
    findings = validate_stage(stage)
    assert [f for f in findings if f.severity == "error"] == []
    # what the warnings may say: without a texture the skin under the neck cut, which no dot or scan shows, is
    # made up (against the truth it moves 9-10 mm where the truth does not move), and the aligner says so
    assert all(f.id == "faceRig:AlignmentQuality.SuspectAlignment" and "the scan does not show" in f.message
               for f in findings)


class TestObjReaderAgainstTrimesh:
    """Why the OBJ reader is our own: trimesh (``process=False, maintain_order=True``) gives the same points,
    faces and corner UVs where every vertex has one UV (our scans), but splits vertices that have several (a
    rig's UV seams), which renumbers them and breaks the marker files that index them."""

    def test_same_mesh_where_each_vertex_has_one_uv(self, small_session):
        import trimesh

        path = small_session / "scans" / "smile.obj"
        ours = read_mesh(path)
        theirs = trimesh.load(path, process=False, maintain_order=True, force="mesh")
        np.testing.assert_array_equal(ours.points, theirs.vertices)
        np.testing.assert_array_equal(ours.triangles, theirs.faces)
        np.testing.assert_allclose(ours.uv[ours.uv_index], theirs.visual.uv[theirs.faces], atol=1e-12)

    @pytest.mark.heavy
    @pytest.mark.skipif(not (REPO.parent / "shared" / "data" / "ict-facekit").exists(),
                        reason="ICT-FaceKit not in ../shared")
    def test_trimesh_renumbers_a_rig_with_uv_seams(self, tmp_path):
        import gzip

        import trimesh

        path = tmp_path / "ict.obj"
        source = REPO.parent / "shared" / "data" / "ict-facekit" / "generic_neutral_mesh.obj.gz"
        path.write_bytes(gzip.decompress(source.read_bytes()))
        ours = read_mesh(path)
        theirs = trimesh.load(path, process=False, maintain_order=True, force="mesh")
        assert len(ours.points) == sum(line.startswith(b"v ") for line in path.read_bytes().splitlines())
        assert len(theirs.vertices) > len(ours.points)   # split at the seams: the OBJ's vertex numbers are lost
        assert len(theirs.faces) == len(ours.triangles)  # the same surface (in another face order, by material)
        corners = ours.points[ours.triangles]
        area = 0.5 * np.linalg.norm(np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]), axis=1)
        assert theirs.area == pytest.approx(area.sum(), rel=1e-9)
