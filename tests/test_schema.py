from __future__ import annotations

import json
import subprocess
import sys

import pytest
from pxr import Sdf, Tf, Usd

from facerig_usd.schema import SCHEMA_DIR
from facerig_usd.schema.generate import generate, read_schema

_layer, _global, CLASSES = read_schema()


class TestRegistration:
    def test_every_class_is_registered(self):
        registry = Usd.SchemaRegistry()
        for cls in CLASSES:
            assert Tf.Type.FindByName(cls.name), cls.name
            if cls.kind == "concreteTyped":
                definition = registry.FindConcretePrimDefinition(cls.name)
            else:
                definition = registry.FindAppliedAPIPrimDefinition(cls.name)
            assert definition is not None, cls.name
            expected = {cls.generated_property_name(p.name) for p in cls.spec.properties}
            assert set(definition.GetPropertyNames()) == expected, cls.name
            assert definition.GetDocumentation().strip(), cls.name

    def test_schema_kinds(self):
        kinds = {cls.name: Usd.SchemaRegistry().GetSchemaKind(cls.name) for cls in CLASSES}
        assert kinds["FaceRigRegionAPI"] == Usd.SchemaKind.MultipleApplyAPI
        assert kinds["FaceRigScanAPI"] == Usd.SchemaKind.SingleApplyAPI
        assert kinds["FaceRigPCABasis"] == Usd.SchemaKind.ConcreteTyped

    def test_fallbacks_match_source(self):
        stage = Usd.Stage.CreateInMemory()
        for cls in CLASSES:
            if cls.kind == "concreteTyped":
                prim = stage.DefinePrim(f"/{cls.name}", cls.name)
            elif cls.kind == "singleApplyAPI":
                prim = stage.DefinePrim(f"/{cls.name}")
                assert prim.ApplyAPI(cls.name)
            else:
                prim = stage.DefinePrim(f"/{cls.name}")
                assert prim.ApplyAPI(cls.name, "mouth")
            for spec in cls.spec.properties:
                if not isinstance(spec, Sdf.AttributeSpec) or not spec.HasDefaultValue():
                    continue
                name = spec.name if cls.kind != "multipleApplyAPI" else f"{cls.namespace_prefix}:mouth:{spec.name}"
                attr = prim.GetAttribute(name)
                assert attr, f"{cls.name}: {name}"
                assert attr.Get() == spec.default, f"{cls.name}: {name}"

    def test_talk_defaults(self):
        stage = Usd.Stage.CreateInMemory()
        basis = stage.DefinePrim("/B", "FaceRigPCABasis")
        assert basis.GetAttribute("componentCount").Get() == 12
        assert basis.GetAttribute("regionCount").Get() == 8
        material = stage.DefinePrim("/M")
        material.ApplyAPI("FaceRigSkinShadingAPI")
        assert tuple(material.GetAttribute("faceRig:skin:colorRatio").Get()) == pytest.approx((0.233, 0.455, 0.649))
        assert material.GetAttribute("faceRig:skin:blurMapSize").Get() == 256

    def test_multiple_apply_namespace(self):
        stage = Usd.Stage.CreateInMemory()
        mesh = stage.DefinePrim("/Head", "Mesh")
        mesh.ApplyAPI("FaceRigRegionAPI", "mouthLeft")
        assert "FaceRigRegionAPI:mouthLeft" in mesh.GetAppliedSchemas()
        assert mesh.GetAttribute("faceRegion:mouthLeft:vertexWeights").IsDefined()

    def test_every_property_documented(self):
        for cls in CLASSES:
            assert cls.spec.documentation.strip()
            for prop in cls.spec.properties:
                assert prop.documentation.strip(), f"{cls.name}.{prop.name}"


class TestGenerate:
    def test_regeneration_is_byte_identical(self):
        usda, plug_info = generate()
        assert (SCHEMA_DIR / "generatedSchema.usda").read_bytes() == usda.encode()
        assert (SCHEMA_DIR / "plugInfo.json").read_bytes() == plug_info.encode()

    def test_check_mode_passes_on_committed_files(self):
        result = subprocess.run([sys.executable, "-m", "facerig_usd.schema", "generate", "--check"],
                                capture_output=True, text=True)
        assert result.returncode == 0, result.stderr

    def test_check_mode_detects_a_stale_file(self, tmp_path):
        for name in ("schema.usda", "generatedSchema.usda", "plugInfo.json"):
            (tmp_path / name).write_bytes((SCHEMA_DIR / name).read_bytes())
        source = (tmp_path / "schema.usda").read_text()
        (tmp_path / "schema.usda").write_text(source.replace('"Name of the captured actor', '"Name of the actor'))
        result = subprocess.run([sys.executable, "-m", "facerig_usd.schema", "generate", "--check",
                                 "--schema-dir", str(tmp_path)], capture_output=True, text=True)
        assert result.returncode == 1
        assert "generatedSchema.usda" in result.stderr and "plugInfo.json" not in result.stderr

    def test_plug_info_declares_kinds(self):
        types = json.loads((SCHEMA_DIR / "plugInfo.json").read_text())["Plugins"][0]["Info"]["Types"]
        assert types["FaceRigRegionAPI"]["schemaKind"] == "multipleApplyAPI"
        assert types["FaceRigTextureWeights"]["bases"] == ["UsdTyped"]

    def test_undocumented_property_is_refused(self, tmp_path):
        source = (SCHEMA_DIR / "schema.usda").read_text()
        broken = source.replace('        doc = "Upper bound: weights are clamped to it after the solve (the talk '
                                'clamped at 1.0)."\n', "")
        assert broken != source
        (tmp_path / "schema.usda").write_text(broken)
        with pytest.raises(ValueError, match="property FaceRigSolverSettings.weightMax has no doc string"):
            generate(tmp_path / "schema.usda")
