"""``facerig compress`` on a real actor whose map sets are made here from known textures (the issue's "map sets
made from truth/, with the same file layout"): a low-rank basis given back, a one-region shape kept in its
region, the memory table against the files, reruns, and every bad input refused by name with nothing written.
The whole chain (align, maps, compress, validate) runs in the slow test at the end."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from pxr import UsdGeom, Vt

from facerig_usd.actor import RIG_MESH, read_rig, region_instances, scan_prims
from facerig_usd.cli import main
from facerig_usd.compress.bc7 import HEADER_BYTES
from facerig_usd.compress.decode import load_basis
from facerig_usd.compress.textures import crop_window_uv, region_masks, srgb_decode_codes
from facerig_usd.files import write_image
from facerig_usd.samples.mapsets import write_map_set
from facerig_usd.stage import open_actor, write_layer

SIZE, CROP = 64, (16, 22, 32, 32)   # the crop `facerig maps` cuts for this rig at 64 texels
SMALL = ["--base-size", "64", "--diffuse-size", "32", "--normal-size", "16", "--mask-size", "16"]
GREY = float(srgb_decode_codes(np.uint8(128)))   # a grey the sRGB base stores exactly


@pytest.fixture(scope="module")
def ingested(tmp_path_factory) -> Path:
    from facerig_usd.samples.make import make_session

    session = tmp_path_factory.mktemp("five") / "session"
    make_session(session, scans=5, scan_faces=2000, texture_size=64, frames=5)
    actor = tmp_path_factory.mktemp("compress") / "actor"
    assert main(["ingest", str(session), "-o", str(actor), "-q"]) == 0
    return actor


@pytest.fixture
def actor(ingested, tmp_path) -> Path:
    target = tmp_path / "actor"
    shutil.copytree(ingested, target)
    return target


def _scans(actor: Path) -> list[str]:
    stage = open_actor(actor, load_payloads=False)
    return sorted((p.GetName() for p in scan_prims(stage)), key=lambda n: n != "neutral")


def _smooth(rng, size: int, blur: float = 3.0) -> np.ndarray:
    import cv2

    field = cv2.GaussianBlur(rng.standard_normal((size, size)).astype(np.float32), (0, 0), blur)
    return field / np.abs(field).max()


def write_map_sets(actor: Path, crops: dict[str, dict[str, np.ndarray]]) -> None:
    """A map set per scan in the maps stage's layout: flat whole maps (the grey, a flat normal, no occlusion)
    with each scan's crop pasted in (``diffuse`` (32, 32, 3), ``normal`` (32, 32, 3), ``ao`` (32, 32))."""
    column, row, width, height = CROP
    for scan, maps in crops.items():
        whole = {"diffuse": np.full((SIZE, SIZE, 3), GREY, np.float32),
                 "normal": np.tile(np.array([0.5, 0.5, 1.0], np.float32), (SIZE, SIZE, 1)),
                 "ao": np.ones((SIZE, SIZE, 1), np.float32)}
        for key, image in whole.items():
            image[row:row + height, column:column + width] = maps[key].reshape(height, width, -1)
        write_map_set(actor, scan, whole["diffuse"], whole["normal"], whole["ao"], CROP)


def _flat_crops(scans: list[str]) -> dict[str, dict[str, np.ndarray]]:
    return {s: {"diffuse": np.full((32, 32, 3), GREY, np.float32),
                "normal": np.broadcast_to(np.array([0.5, 0.5, 1.0], np.float32), (32, 32, 3)).copy(),
                "ao": np.ones((32, 32), np.float32)} for s in scans}


def _varied_crops(scans: list[str], seed: int = 0) -> dict[str, dict[str, np.ndarray]]:
    """Every scan but the neutral moves all three maps by smooth fields of its own."""
    rng = np.random.default_rng(seed)
    crops = _flat_crops(scans)
    for scan in scans[1:]:
        crops[scan]["diffuse"] += 0.05 * np.stack([_smooth(rng, 32) for _ in range(3)], -1)
        crops[scan]["normal"] += 0.05 * np.stack([_smooth(rng, 32) for _ in range(3)], -1)
        crops[scan]["ao"] -= 0.1 * np.abs(_smooth(rng, 32))
    return crops


def _compress(actor: Path, capsys, *extra: str) -> tuple[int, dict | None, str]:
    code = main(["compress", str(actor), "-q", "--json", *SMALL, *extra])
    captured = capsys.readouterr()
    return code, (json.loads(captured.out) if code == 0 else None), captured.err


def _basis(actor: Path, name: str):
    stage = open_actor(actor, load_payloads=False)
    return load_basis(stage.GetPrimAtPath(f"/Actor/Compression/{name}"))


def test_maps_made_from_a_known_low_rank_basis_give_it_back(actor, capsys):
    rng = np.random.default_rng(0)
    scans = _scans(actor)
    truth = np.stack([_smooth(rng, 32) for _ in range(2)]) * 0.1          # 2 diffuse components
    crops = _flat_crops(scans)
    for scan in scans[1:]:
        coefficients = rng.uniform(-1, 1, (3, 2))                          # per colour channel
        crops[scan]["diffuse"] = (GREY + np.einsum("cj,jyx->yxc", coefficients, truth)).astype(np.float32)
    write_map_sets(actor, crops)
    code, result, err = _compress(actor, capsys, "--components", "2")
    assert code == 0, err
    assert result["bases"]["diffuse"]["captured_energy"] > 0.9999
    basis = _basis(actor, "Diffuse")
    # the span of the stored components is the truth's: principal angles' cosines near 1 (not 1: BC7 adds
    # about 3.7 codes of noise to each component, some 5% of its spread)
    q_true, _ = np.linalg.qr(truth.reshape(2, -1).T)
    q_found, _ = np.linalg.qr(basis.basis.T)
    cosines = np.linalg.svd(q_true.T @ q_found, compute_uv=False)
    assert cosines.min() > 0.99
    # every shape rebuilt from the DDS files and its weights, within BC7's error (4 codes of a component's range)
    stage = open_actor(actor, load_payloads=False)
    step = float(np.max(stage.GetPrimAtPath("/Actor/Compression/Diffuse").GetAttribute("quantizeScale").Get())) / 255
    for scan in scans:
        rebuilt = basis.shape_map(scan)
        error = np.sqrt(((rebuilt - crops[scan]["diffuse"]) ** 2).mean())
        assert error < 4 * step * np.abs(basis.weights[scan]).sum(axis=(1, 2)).max() + 1e-4, scan


def test_a_shape_that_moves_one_region_leaves_the_others_unchanged(actor, capsys):
    """The talk's FACS 02 / FACS 27 failure: with one component shared by the whole face, a brow raise
    must not darken the chin, nor a chin raise the forehead."""
    stage = open_actor(actor, load_payloads=False)
    rig = read_rig(stage)
    head = stage.GetPrimAtPath(RIG_MESH)
    regions = region_instances(head)
    weights = np.stack([np.asarray(head.GetAttribute(f"faceRegion:{r}:vertexWeights").Get()) for r in regions], 1)
    masks = region_masks(rig.corner_uv, rig.triangles, weights, crop_window_uv(CROP, SIZE), 32)
    forehead, chin = regions.index("foreheadBrows"), regions.index("chinNeck")
    pattern = 0.1 * _smooth(np.random.default_rng(1), 32, blur=1.5)
    scans = _scans(actor)
    crops = _flat_crops(scans)
    moves = {scans[1]: np.ones((32, 32)), scans[2]: masks[..., forehead], scans[3]: masks[..., chin],
             scans[4]: 0.5 * np.ones((32, 32))}
    for scan, where in moves.items():
        crops[scan]["diffuse"] = (GREY + (pattern * where)[..., None] * np.array([1.0, 0.8, 0.6])).astype(np.float32)
    write_map_sets(actor, crops)
    code, _, err = _compress(actor, capsys, "--diffuse-components", "1")
    assert code == 0, err
    basis = _basis(actor, "Diffuse")
    seen = basis.masks.T.reshape(32, 32, -1)
    for scan, moving, still in ((scans[2], forehead, chin), (scans[3], chin, forehead)):
        offset = basis.shape_map(scan)[..., 0] - GREY
        away = seen[..., still] > 0.5
        near = seen[..., moving] > 0.5
        assert away.sum() > 20 and near.sum() > 20
        # regional: the still region keeps under 5% of the moving region's change
        assert np.sqrt((offset[away] ** 2).mean()) < 0.05 * np.sqrt((offset[near] ** 2).mean()), scan
        # the global weights of the same component smear it over the whole face, past that bound
        global_weight = float((crops[scan]["diffuse"][..., 0] - GREY).ravel() @ basis.basis[0]
                              / (basis.basis[0] @ basis.basis[0]))
        smeared = (global_weight * basis.basis[0]).reshape(32, 32)
        assert np.sqrt((smeared[away] ** 2).mean()) > 0.05 * np.sqrt((offset[near] ** 2).mean())


def test_the_memory_table_adds_up_to_the_files_written(actor, capsys):
    write_map_sets(actor, _varied_crops(_scans(actor)))
    code, result, err = _compress(actor, capsys, "--components", "2")
    assert code == 0, err
    folder = actor / "textures" / "compress"
    files = {p.name: p.stat().st_size - HEADER_BYTES for p in folder.iterdir()}
    rows = {row["name"]: row["bytes"] for row in result["memory"]["rows"] if row["format"].startswith("BC7")}
    assert rows == files
    constants = [row for row in result["memory"]["rows"] if row["name"] == "region weights"]
    assert constants[0]["bytes"] == 4 * (3 + 3 + 1) * 8 * 2                 # channels x regions x components
    assert result["memory"]["total_bytes"] == sum(files.values()) + constants[0]["bytes"]
    info = json.loads(_run_info(actor, capsys))
    assert info["memory"]["total_bytes"] == result["memory"]["total_bytes"]


def _run_info(actor: Path, capsys) -> str:
    assert main(["info", str(actor), "--json"]) == 0
    return capsys.readouterr().out


def test_the_talk_s_layout_fits_its_budget():
    """12 components each, 1k regular maps, 1k diffuse zoom, 512 normal/AO zoom, 64-texel masks: under 8.7 MiB."""
    from facerig_usd.compress.bc7 import level_bytes
    from facerig_usd.compress.budget import TALK_BUDGET_MIB

    full = lambda size: level_bytes(size, size, size.bit_length())   # noqa: E731
    total = 2 * full(1024) + 3 * full(1024) + 6 * full(512) + 2 * full(64) + 4 * 7 * 8 * 12
    assert total <= TALK_BUDGET_MIB * (1 << 20)
    assert abs(full(2048) / (1 << 20) - 5.33) < 0.01                    # the talk's "single 2k map is 5.33MB"


def test_rerunning_replaces_the_textures_and_the_layer(actor, capsys):
    write_map_sets(actor, _varied_crops(_scans(actor)))
    assert _compress(actor, capsys, "--components", "3")[0] == 0
    assert _compress(actor, capsys, "--components", "2")[0] == 0
    stage = open_actor(actor, load_payloads=False)
    assert stage.GetPrimAtPath("/Actor/Compression/Diffuse").GetAttribute("componentCount").Get() == 2
    assert sorted(p.name for p in (actor / "textures" / "compress").iterdir()) == sorted(
        ["diffuse_base.dds", "normal_base.dds", "diffuse_pca_0.dds", "normal_pca_0.dds", "ao_pca_0.dds",
         "regions_0.dds", "regions_1.dds"])
    assert not list(actor.rglob("*.facerig-tmp*"))


def _nothing_written(actor: Path) -> bool:
    return not (actor / "layers" / "compress.usda").exists() and not (actor / "textures" / "compress").exists()


def test_maps_of_another_size_are_refused_by_name(actor, capsys):
    scans = _scans(actor)
    crops = _flat_crops(scans)
    write_map_sets(actor, crops)
    write_image(actor / "textures" / "maps" / scans[2] / "normal_crop.exr", np.zeros((16, 16, 3), np.float32))
    code, _, err = _compress(actor, capsys)
    assert code == 2
    assert err.strip() == (f"facerig: error: {actor.resolve() / 'textures' / 'maps' / scans[2] / 'normal_crop.exr'}: "
                           f"scan '{scans[2]}''s normal_crop map is 16 x 16 texels, its map set declares 32 x 32")
    assert _nothing_written(actor)


def test_a_map_with_too_few_channels_is_refused(actor, capsys):
    scans = _scans(actor)
    write_map_sets(actor, _flat_crops(scans))
    write_image(actor / "textures" / "maps" / scans[1] / "diffuse_crop.exr", np.zeros((32, 32, 1), np.float32))
    code, _, err = _compress(actor, capsys)
    assert code == 2 and f"scan '{scans[1]}''s diffuse_crop map has 1 channel, it needs 3" in err
    assert _nothing_written(actor)


def test_a_nan_texel_is_refused_with_its_place(actor, capsys):
    scans = _scans(actor)
    crops = _flat_crops(scans)
    crops[scans[3]]["ao"][5, 7] = np.nan
    write_map_sets(actor, crops)
    code, _, err = _compress(actor, capsys)
    assert code == 2
    assert err.strip().endswith(f"ao_crop.exr: scan '{scans[3]}''s AO crop has a NaN or infinite texel (row 5, "
                                "column 7)")
    assert _nothing_written(actor)


def test_a_scan_without_maps_is_named(actor, capsys):
    scans = _scans(actor)
    write_map_sets(actor, _flat_crops(scans[:-1]))
    stage_layer = actor / "layers" / "align.usda"
    assert not stage_layer.exists()        # not aligned: only its missing maps would name it; align one by hand
    with write_layer(actor, "align", part=scans[-1]) as out:
        mesh = UsdGeom.Mesh.Define(out, f"/Actor/Aligned/{scans[-1]}")
        mesh.GetPrim().ApplyAPI("FaceRigAlignmentAPI")
        rig = read_rig(open_actor(actor, load_payloads=False))
        mesh.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(rig.points.astype(np.float32)))
    code, _, err = _compress(actor, capsys)
    assert code == 2
    assert err.strip() == (f"facerig: error: scan '{scans[-1]}' has no maps (run `facerig maps ACTOR --scans "
                           f"{scans[-1]}`)")
    assert _nothing_written(actor)


def test_more_components_than_maps_are_refused_and_the_default_lowered(actor, capsys):
    scans = _scans(actor)
    write_map_sets(actor, _flat_crops(scans))
    code, _, err = _compress(actor, capsys, "--ao-components", "6")
    assert code == 2
    assert err.strip() == (f"facerig: error: ao: 6 components asked of {len(scans)} scans' maps, which make "
                           f"{len(scans)} rows: at most {len(scans)}")
    assert _nothing_written(actor)
    code = main(["compress", str(actor), "--json", *SMALL])
    captured = capsys.readouterr()
    assert code == 0
    assert f"ao: {len(scans)} scans' maps make {len(scans)} rows: {len(scans)} components instead of 12" in captured.err
    assert json.loads(captured.out)["bases"]["ao"]["asked"] == len(scans)


@pytest.mark.slow
def test_align_maps_compress_validate_on_a_small_actor(small_session, tmp_path, capsys):
    """The chain on a real (small) actor: its maps from `facerig maps`, compressed, valid, and each shape's
    diffuse rebuilt from the DDS files close to its map."""
    from tests.test_maps_stage import _with_markers

    from facerig_usd.compress.textures import resize
    from facerig_usd.files import read_image

    session = tmp_path / "session"
    shutil.copytree(small_session, session)
    _with_markers(session)
    actor = tmp_path / "actor"
    assert main(["ingest", str(session), "-o", str(actor), "-q"]) == 0
    assert main(["align", str(actor), "-q"]) == 0
    assert main(["maps", str(actor), "--size", "128", "--ao-size", "32", "--ao-rays", "8", "-q"]) == 0
    capsys.readouterr()
    code = main(["compress", str(actor), "-q", "--json", "--base-size", "64", "--diffuse-size", "64",
                 "--normal-size", "32", "--mask-size", "16"])
    out = capsys.readouterr()
    assert code == 0, out.err
    assert main(["validate", str(actor)]) == 0, capsys.readouterr().out
    basis = _basis(actor, "Diffuse")
    for scan in ("neutral", "smile"):
        truth = resize(read_image(actor / "textures" / "maps" / scan / "diffuse_crop.exr", "crop"), 64)
        error = np.sqrt(((basis.shape_map(scan) - truth) ** 2).mean())
        assert error < 0.02, (scan, error)
    # and the solve's texture weights: every frame's per-region PCA weights blend the shapes' as the solve's
    # regional shape weights say (the neutral's where no shape acts)
    assert main(["solve", str(actor), "-q"]) == 0
    assert main(["validate", str(actor)]) == 0, capsys.readouterr().out
    from pxr import Usd, UsdSkel

    stage = Usd.Stage.Open(str(actor / "actor.usda"))
    texture = stage.GetPrimAtPath("/Actor/Solve/take01/Diffuse")
    assert texture.GetTypeName() == "FaceRigTextureWeights"
    anim = UsdSkel.Animation(stage.GetPrimAtPath("/Actor/Solve/take01/Animation"))
    prim = stage.GetPrimAtPath("/Actor/Compression/Diffuse")
    regions = list(prim.GetAttribute("regionNames").Get())
    count, channels = prim.GetAttribute("componentCount").Get(), prim.GetAttribute("sampleChannels").Get()
    shapes = list(prim.GetAttribute("shapeNames").Get())
    per_shape = np.asarray(prim.GetAttribute("shapeWeights").Get()).reshape(len(shapes), channels, len(regions), count)
    solved_regions = list(stage.GetPrimAtPath("/Actor/Solve/take01/Settings").GetAttribute("regions").Get())
    names = list(anim.GetBlendShapesAttr().Get())
    for time in (0.0, 10.0):
        weights = np.asarray(anim.GetBlendShapeWeightsAttr().Get(time))
        expected = per_shape[shapes.index("neutral")].copy()
        for name, w in zip(names, weights):
            shape, region = name.split("__")
            r = regions.index(region)
            expected[:, r] += w * (per_shape[shapes.index(shape), :, r] - per_shape[shapes.index("neutral"), :, r])
        assert len(solved_regions) == len(regions)
        np.testing.assert_allclose(np.asarray(texture.GetAttribute("weights").Get(time)), expected.reshape(-1),
                                   rtol=1e-4, atol=1e-5)
