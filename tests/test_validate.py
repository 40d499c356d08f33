from __future__ import annotations

import json

import pytest
from pxr import Usd

from facerig_usd.cli import main
from facerig_usd.validators import RULES, validate_stage

from conftest import ASSETS, MINIMAL_ACTOR

# Each committed bad_*.usda is the minimal actor plus one override that breaks one rule.
EXPECTED = {
    "bad_region_partition.usda": {"faceRig:RegionPartition.NotPartitionOfUnity"},
    "bad_region_weight_count.usda": {"faceRig:RegionPartition.WeightCountMismatch"},
    "bad_blendshape_missing_target.usda": {"faceRig:BlendShapeTargets.MissingTarget"},
    "bad_blendshape_index_range.usda": {"faceRig:BlendShapeTargets.IndexOutOfRange"},
    "bad_blendshape_point_indices.usda": {"faceRig:BlendShapePointIndices.IndicesLengthMismatch"},
    "bad_anim_weights_length.usda": {"faceRig:AnimationWeights.WeightsLengthMismatch"},
    "bad_weight_bounds.usda": {"faceRig:WeightBounds.WeightOutOfBounds"},
    "bad_pca_basis_count.usda": {"faceRig:PCABasis.BasisCountMismatch"},
    "bad_pca_unknown_region.usda": {"faceRig:PCABasis.UnknownRegion"},
    "bad_pca_bc7_missing.usda": {"faceRig:TextureExists.MissingTexture",
                                  "usdUtilsValidators:MissingReferenceValidator.UnresolvableDependency"},
    "bad_pca_bc7_size.usda": {"faceRig:TextureResolution.ResolutionMismatch"},
    "bad_pca_shape_weights.usda": {"faceRig:PCABasis.ShapeWeightsLengthMismatch"},
    "bad_uniform_time_samples.usda": {"faceRig:UniformTimeSamples.TimeSampledUniform"},
    "bad_texture_weights_length.usda": {"faceRig:TextureWeights.WeightsLengthMismatch"},
    # OpenUSD's own MissingReferenceValidator sees the missing file too.
    "bad_texture_missing.usda": {"faceRig:TextureExists.MissingTexture",
                                 "usdUtilsValidators:MissingReferenceValidator.UnresolvableDependency"},
    "bad_texture_resolution.usda": {"faceRig:TextureResolution.ResolutionMismatch"},
    "bad_units.usda": {"faceRig:Units.MissingTimeCodesPerSecond"},
    "bad_locators.usda": {"faceRig:LocatorSet.LengthMismatch"},
    "bad_alignment_source.usda": {"faceRig:Alignment.MissingSourceScan"},
    "bad_scans_two_neutrals.usda": {"faceRig:Scans.NeutralCount"},
    "bad_schema_version.usda": {"faceRig:SchemaVersion.UnknownSchemaVersion"},
    "bad_nonfinite_points.usda": {"faceRig:FinitePoints.NonFiniteValue"},
    "bad_actor_layers.usda": {"faceRig:ActorLayers.MissingStageLayer"},
    "bad_shapes_missing.usda": {"faceRig:Shapes.AlignedWithoutBlendShape"},
    "bad_alignment_suspect.usda": {"faceRig:AlignmentQuality.SuspectAlignment"},
    "bad_shape_confidence.usda": {"faceRig:ShapeConfidence.LengthMismatch", "faceRig:ShapeConfidence.OutOfRange"},
    "bad_map_set.usda": {"faceRig:MapSet.MissingMap", "faceRig:MapSet.MissingSHAO",
                         "usdUtilsValidators:MissingReferenceValidator.UnresolvableDependency"},
}
WARNINGS = {"bad_alignment_suspect.usda"}   # reported as warnings: the stage is valid, a person should look


def test_every_bad_asset_is_listed():
    assert {p.name for p in ASSETS.glob("bad_*.usda")} == set(EXPECTED)


ACTOR_FOLDER_RULES = {"faceRig:StaleLayers", "faceRig:StaleFixes"}   # tests/test_edit.py: StaleFixes
"""Rules about an actor folder's layers, not one stage file: tested on a copy of the sample actor below."""


def test_every_rule_has_a_bad_asset():
    covered = {finding.split(".")[0] for ids in EXPECTED.values() for finding in ids} | ACTOR_FOLDER_RULES
    assert {f"faceRig:{rule.name}" for rule in RULES} <= covered


def test_a_layer_whose_input_was_edited_is_stale(minimal_actor_copy):
    assert validate_stage(Usd.Stage.Open(str(minimal_actor_copy / "actor.usda"))) == []
    rig = minimal_actor_copy / "layers" / "rig.usda"
    rig.write_text(rig.read_text() + "\n")          # any change to its bytes: the hash its readers recorded is gone
    findings = validate_stage(Usd.Stage.Open(str(minimal_actor_copy / "actor.usda")))
    stale = sorted({(f.id, f.message.split(":")[0]) for f in findings})
    assert stale == [("faceRig:StaleLayers.StaleLayer", f"layers/{name}.usda")
                     for name in ("align", "compress", "shapes", "solve")]
    assert all(f.severity == "error" and "layers/rig.usda changed since it was written" in f.message
               for f in findings)


def test_minimal_actor_is_clean():
    stage = Usd.Stage.Open(str(MINIMAL_ACTOR / "actor.usda"))
    assert validate_stage(stage) == []


@pytest.mark.parametrize("name", sorted(EXPECTED))
def test_bad_asset_reports_exactly_its_finding(name):
    stage = Usd.Stage.Open(str(ASSETS / name))
    findings = validate_stage(stage)
    assert {f.id for f in findings} == EXPECTED[name]
    assert all(f.severity == ("warning" if name in WARNINGS else "error") for f in findings)


def test_finding_names_prim_and_frame():
    findings = validate_stage(Usd.Stage.Open(str(ASSETS / "bad_weight_bounds.usda")))
    assert [(f.path, f.message) for f in findings] == [
        ("/Actor/Rig/Take1", "frame 3: weight 1.4 of 'smile' is outside [0, 1] set by /Actor/Solver")]


class TestCli:
    def test_valid_stage_exits_zero(self, capsys):
        assert main(["validate", str(MINIMAL_ACTOR)]) == 0
        assert capsys.readouterr().out.strip().endswith(": valid")

    def test_errors_exit_one(self, capsys):
        # the bad assets sublayer the sample actor, which lies outside their folder
        assert main(["validate", "--allow-outside", str(ASSETS / "bad_region_partition.usda")]) == 1
        out = capsys.readouterr().out
        assert "ERROR   faceRig:RegionPartition.NotPartitionOfUnity  /Actor/Rig/Head  region weights of 8 of 12" in out

    def test_json(self, capsys):
        assert main(["validate", "--json", "--allow-outside", str(ASSETS / "bad_locators.usda")]) == 1
        report = json.loads(capsys.readouterr().out)
        assert report["errors"] == 1
        assert report["findings"] == [{"id": "faceRig:LocatorSet.LengthMismatch", "severity": "error",
                                       "path": "/Actor/Rig/Markers", "message": "2 positions for 3 names"}]

    def test_newer_schema_exits_two_with_one_line(self, capsys):
        assert main(["validate", "--allow-outside", str(ASSETS / "bad_schema_version.usda")]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1
        assert err.startswith(f"facerig: error: {ASSETS / 'bad_schema_version.usda'}: /Actor was written with "
                              "FaceRig schema version 2")

    def test_sublayer_outside_is_refused_without_allow_outside(self, capsys):
        assert main(["validate", str(ASSETS / "bad_locators.usda")]) == 2
        assert capsys.readouterr().err == (
            f"facerig: error: {ASSETS / 'bad_locators.usda'}: sublayer {MINIMAL_ACTOR / 'actor.usda'} lies outside "
            f"the actor folder {ASSETS}; refusing to read it (pass --allow-outside to allow this)\n")

    def test_unopenable_stage_exits_two(self, tmp_path, capsys):
        path = tmp_path / "broken.usda"
        path.write_text("#usda 1.0\ndef Xform \"A\" {\n")
        assert main(["validate", str(path)]) == 2
        err = capsys.readouterr().err
        assert err.startswith(f"facerig: error: {path}: not a readable USD layer")
        assert "Traceback" not in err

    def test_info(self, capsys):
        assert main(["info", str(MINIMAL_ACTOR)]) == 0
        out = capsys.readouterr().out
        assert "scans: 2 (neutral: neutral; smile)" in out
        assert "regions on /Actor/Rig/Head: 2 (upper, lower)" in out
        assert "PCA basis diffuse: 2 components x 2 regions at 8x8" in out
        assert "take /Actor/Rig/Take1: blendShapeWeights, frames 1-3" in out

    def test_info_json(self, capsys):
        assert main(["info", "--json", str(MINIMAL_ACTOR)]) == 0
        summary = json.loads(capsys.readouterr().out)
        assert summary["blendShapes"] == {"/Actor/Rig/Head": ["smile", "jawOpen"]}
        assert [layer["tool"] for layer in summary["layers"]] == ["solve", "compress", "shapes", "align", "rig",
                                                                  "ingest"]


def test_strict_counts_warnings_as_errors(capsys):
    suspect = str(ASSETS / "bad_alignment_suspect.usda")
    assert main(["validate", "--allow-outside", suspect]) == 0
    assert capsys.readouterr().out.splitlines()[-1].endswith(": 0 error(s), 1 warning(s)")
    assert main(["validate", "--allow-outside", "--strict", suspect]) == 1
    assert capsys.readouterr().out.splitlines()[-1].endswith(": 1 error(s), 0 warning(s)")


def test_list_rules_names_every_rule_with_what_it_checks(capsys):
    assert main(["validate", "--list-rules"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert [line.split(":")[1] for line in lines] == [rule.name for rule in RULES]
    assert "faceRig:StaleFixes: An artist's fix layer (``layers/fixes/*.usda``) sits on the shapes it was made " \
           "on" in lines[[rule.name for rule in RULES].index("StaleFixes")]
    assert main(["validate"]) == 2
    assert "validate needs a stage (an actor folder or a .usd file), or --list-rules" in capsys.readouterr().err
