from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest
from pxr import Sdf, Usd, UsdGeom

from facerig_usd import FaceRigError
from facerig_usd.stage import (ROOT_LAYER, create_actor, is_current, layer_provenance, open_actor, resolve_inside,
                               write_asset_layer, write_layer)


def test_import_registers_schema_in_a_fresh_process():
    code = ("import facerig_usd; from pxr import Usd; "
            "d = Usd.SchemaRegistry().FindConcretePrimDefinition('FaceRigPCABasis'); "
            "print(d.GetAttributeDefinition('componentCount').GetFallbackValue())")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert result.stdout.strip() == "12"


def test_late_import_is_a_clear_error():
    code = "from pxr import Usd; Usd.SchemaRegistry(); import facerig_usd"
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert result.returncode != 0
    assert "Import facerig_usd before opening any stage" in result.stderr


class TestCreateActor:
    def test_root_metadata(self, tmp_path):
        root = create_actor(tmp_path, "Ada", meters_per_unit=0.01, fps=24, camera_count=48,
                            camera_resolution=(5184, 3456))
        stage = Usd.Stage.Open(str(root))
        assert UsdGeom.GetStageMetersPerUnit(stage) == 0.01
        assert UsdGeom.GetStageUpAxis(stage) == "Y"
        assert stage.GetTimeCodesPerSecond() == 24
        actor = stage.GetDefaultPrim()
        assert actor.GetPath() == Sdf.Path("/Actor")
        assert actor.HasAPI("FaceRigCaptureSessionAPI")
        assert actor.GetAttribute("faceRig:actor").Get() == "Ada"
        assert tuple(actor.GetAttribute("faceRig:cameraResolution").Get()) == (5184, 3456)

    def test_refuses_to_replace_an_actor(self, tmp_path):
        create_actor(tmp_path, "Ada")
        with pytest.raises(FaceRigError, match="an actor already exists here"):
            create_actor(tmp_path, "Bob")


class TestWriteLayer:
    def test_layers_compose_in_pipeline_order(self, tmp_path):
        create_actor(tmp_path, "Ada")
        with write_layer(tmp_path, "align") as stage:
            stage.DefinePrim("/Actor/Aligned/smile").CreateAttribute("note", Sdf.ValueTypeNames.String).Set("align")
        with write_layer(tmp_path, "maps") as stage:
            stage.OverridePrim("/Actor/Aligned/smile").CreateAttribute("note", Sdf.ValueTypeNames.String).Set("maps")
        root = Sdf.Layer.FindOrOpen(str(tmp_path / ROOT_LAYER))
        assert list(root.subLayerPaths) == ["./layers/maps.usda", "./layers/align.usda"]
        stage = open_actor(tmp_path)
        assert stage.GetPrimAtPath("/Actor/Aligned/smile").GetAttribute("note").Get() == "maps"

    def test_stage_layer_adds_to_actor_without_redefining_it(self, tmp_path):
        create_actor(tmp_path, "Ada")
        with write_layer(tmp_path, "rig") as stage:
            stage.DefinePrim("/Actor/Rig", "SkelRoot")
        layer = Sdf.Layer.FindOrOpen(str(tmp_path / "layers" / "rig.usda"))
        assert layer.GetPrimAtPath("/Actor").specifier == Sdf.SpecifierOver

    def test_nothing_written_when_the_tool_fails(self, tmp_path):
        create_actor(tmp_path, "Ada")
        with pytest.raises(RuntimeError):
            with write_layer(tmp_path, "rig") as stage:
                stage.DefinePrim("/Actor/Rig", "SkelRoot")
                raise RuntimeError("solver diverged")
        assert not (tmp_path / "layers" / "rig.usda").exists()
        assert list(Sdf.Layer.FindOrOpen(str(tmp_path / ROOT_LAYER)).subLayerPaths) == []

    def test_provenance_and_is_current(self, tmp_path):
        create_actor(tmp_path, "Ada")
        with write_layer(tmp_path, "ingest") as stage:
            stage.DefinePrim("/Actor/Capture", "Scope")
        with write_layer(tmp_path, "align", parameters={"iterations": 5}) as stage:
            stage.DefinePrim("/Actor/Aligned", "Scope")
        prov = layer_provenance(tmp_path / "layers" / "align.usda")
        assert prov["tool"] == "align"
        assert prov["parameters"] == {"iterations": 5}
        assert set(prov["inputs"]) == {"layers/ingest.usda"}
        assert is_current(tmp_path, "align", parameters={"iterations": 5})
        assert not is_current(tmp_path, "align", parameters={"iterations": 6})
        with write_layer(tmp_path, "ingest") as stage:
            stage.DefinePrim("/Actor/Capture/extra", "Scope")
        assert not is_current(tmp_path, "align", parameters={"iterations": 5})

    def test_parts_are_inputs_and_have_provenance(self, tmp_path):
        create_actor(tmp_path, "Ada")
        with write_layer(tmp_path, "ingest") as stage:
            stage.DefinePrim("/Actor/Capture", "Scope")
        for scan in ("neutral", "smile"):
            with write_layer(tmp_path, "align", parameters={"iterations": 5}, part=scan) as stage:
                stage.DefinePrim(f"/Actor/Aligned/{scan}", "Mesh")
        assert is_current(tmp_path, "align", parameters={"iterations": 5}, part="smile")
        assert not is_current(tmp_path, "align", parameters={"iterations": 6}, part="smile")
        with write_layer(tmp_path, "shapes") as stage:
            stage.DefinePrim("/Actor/Shapes", "Scope")
        prov = layer_provenance(tmp_path / "layers" / "shapes.usda")
        assert set(prov["inputs"]) == {"layers/ingest.usda", "layers/align.usda", "layers/align/neutral.usda",
                                       "layers/align/smile.usda"}
        assert is_current(tmp_path, "shapes")
        # one scan realigned: its stage's index layer is unchanged, the shapes made from it are stale
        with write_layer(tmp_path, "align", parameters={"iterations": 5}, part="smile") as stage:
            stage.DefinePrim("/Actor/Aligned/smile", "Mesh").CreateAttribute("note", Sdf.ValueTypeNames.String)
        assert not is_current(tmp_path, "shapes")

    def test_unknown_stage_name(self, tmp_path):
        create_actor(tmp_path, "Ada")
        with pytest.raises(FaceRigError, match="unknown pipeline stage 'polish'"):
            with write_layer(tmp_path, "polish"):
                pass

    def test_asset_layer_path_cannot_leave_the_actor(self, tmp_path):
        actor = tmp_path / "actor"
        create_actor(actor, "Ada")
        with pytest.raises(FaceRigError, match="path leaves the actor folder"):
            with write_asset_layer(actor, "../../escaped.usda"):
                pass
        assert not (tmp_path / "escaped.usda").exists()
        assert not (tmp_path.parent / "escaped.usda").exists()


class TestResolveInside:
    @pytest.mark.parametrize("relative", ["../x.usda", "../../x", "/etc/passwd", "layers/../../x"])
    def test_escapes_are_refused(self, tmp_path, relative):
        with pytest.raises(FaceRigError, match="leaves the actor folder"):
            resolve_inside(tmp_path, relative)

    def test_symlink_out_is_refused(self, tmp_path):
        outside = tmp_path / "outside"
        outside.mkdir()
        actor = tmp_path / "actor"
        actor.mkdir()
        (actor / "textures").symlink_to(outside)
        with pytest.raises(FaceRigError, match="leaves the actor folder"):
            resolve_inside(actor, "textures/diffuse.png")

    def test_inside_is_kept(self, tmp_path):
        assert resolve_inside(tmp_path, "layers/./align.usda") == (tmp_path / "layers" / "align.usda").resolve()


class TestOpenActor:
    def test_missing(self, tmp_path):
        with pytest.raises(FaceRigError, match=r"actor.usda: no such file$"):
            open_actor(tmp_path)

    def test_not_usd(self, tmp_path):
        path = tmp_path / "actor.usda"
        path.write_text("this is not a layer\n")
        with pytest.raises(FaceRigError, match=r"actor.usda: not a readable USD layer \(.*is not a valid usda layer\)"):
            open_actor(path)

    def test_missing_sublayer(self, tmp_path):
        create_actor(tmp_path, "Ada")
        with write_layer(tmp_path, "rig") as stage:
            stage.DefinePrim("/Actor/Rig", "SkelRoot")
        (tmp_path / "layers" / "rig.usda").unlink()
        with pytest.raises(FaceRigError, match=r"actor.usda: sublayer ./layers/rig.usda is missing"):
            open_actor(tmp_path)

    def test_no_default_prim(self, tmp_path):
        path = tmp_path / "x.usda"
        path.write_text('#usda 1.0\ndef Xform "Actor"\n{\n}\n')
        with pytest.raises(FaceRigError, match="x.usda: no defaultPrim"):
            open_actor(path)

    def test_newer_schema_version(self, tmp_path):
        create_actor(tmp_path, "Ada")
        layer = Sdf.Layer.FindOrOpen(str(tmp_path / ROOT_LAYER))
        layer.GetAttributeAtPath("/Actor.faceRig:schemaVersion").default = 7
        layer.Save()
        with pytest.raises(FaceRigError, match="FaceRig schema version 7; .* knows versions up to 1"):
            open_actor(tmp_path)


WRITER = textwrap.dedent("""
    import sys, numpy as np
    import facerig_usd
    from pxr import Vt
    from facerig_usd.stage import write_layer
    actor = sys.argv[1]
    for generation in range(1, 10_000):
        with write_layer(actor, "align", parameters={"generation": generation}) as stage:
            mesh = stage.DefinePrim("/Actor/Aligned/smile", "Mesh")
            points = np.full((60_000, 3), generation, dtype=np.float32)
            mesh.GetAttribute("points").Set(Vt.Vec3fArray.FromNumpy(points))
        print(generation, flush=True)
""")


def test_killed_writer_leaves_a_complete_layer(tmp_path):
    create_actor(tmp_path, "Ada")
    layer_path = tmp_path / "layers" / "align.usda"
    rng = np.random.default_rng(3)
    for _ in range(3):
        proc = subprocess.Popen([sys.executable, "-c", WRITER, str(tmp_path)], stdout=subprocess.PIPE, text=True)
        proc.stdout.readline()  # at least one generation is complete
        time.sleep(rng.uniform(0.05, 0.6))
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
        stage = Usd.Stage.Open(str(layer_path))
        points = np.asarray(stage.GetPrimAtPath("/Actor/Aligned/smile").GetAttribute("points").Get())
        generation = layer_provenance(layer_path)["parameters"]["generation"]
        assert points.shape == (60_000, 3)
        assert np.all(points == generation)
    with write_layer(tmp_path, "align") as stage:
        stage.DefinePrim("/Actor/Aligned", "Scope")
    assert sorted(p.name for p in layer_path.parent.iterdir()) == ["align.usda"]


def test_payloads_stay_unloaded(minimal_actor_copy):
    stage = open_actor(minimal_actor_copy, load_payloads=False)
    scan = stage.GetPrimAtPath("/Actor/Capture/smile")
    assert scan.HasAPI("FaceRigScanAPI") and not scan.IsLoaded()
    assert scan.GetAttribute("faceRig:scan:expression").Get() == "smile"
    assert not stage.GetPrimAtPath("/Actor/Capture/smile/Locators")
    loaded = open_actor(minimal_actor_copy)
    assert len(loaded.GetPrimAtPath("/Actor/Capture/smile").GetAttribute("points").Get()) == 12
