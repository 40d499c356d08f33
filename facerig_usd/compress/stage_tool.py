"""``facerig compress ACTOR``: the adapter between the actor stage and the regional PCA of its map sets.

It reads every scan's map set (``facerig maps``), the rig's regions and UVs, and writes ``textures/compress/``
(BC7 DDS files, replaced whole) and ``layers/compress.usda``: ``/Actor/Compression/{Diffuse,Normal,AO}``
(FaceRigPCABasis, each shape's regional weights on it) and the region masks on the rig mesh
(``faceRegion:<name>:maskTexture``). The layout is the talk's ("PCA Notes"):

- diffuse: a regular map of the neutral over the whole UV square (sRGB, ``base_size``) and the components,
  four to an RGBA texture, on the zoom window the maps stage cut from the face's centre (``diffuse_size``): 12
  components in 3 zoomed maps, "70 diffuse maps as 4, 1k maps";
- normal and AO: a regular map of the neutral's normal with its AO in alpha ("AO base is stored in alpha of
  Normal, but has separate PCA tex"), and their own components zoomed at ``normal_size`` ("zoom maps are 512");
- the 8 region masks, four to an RGBA texture over the zoom window (``mask_size``).

Everything is checked before anything is written: maps of another size or crop, a map with the wrong channel
count or a NaN, a scan without maps, more components than rows are refused, naming the map and scan.
"""
from __future__ import annotations

import dataclasses
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from pxr import Gf, Sdf, Usd, UsdGeom, Vt

from facerig_usd.actor import (COMPRESSION, RIG_MESH, neutral_scan_name, read_aligned, read_rig, region_vertex_weights,
                              scan_prims)
from facerig_usd.compress.basis import ChannelBasis, bc7_round_trip, fit_channel
from facerig_usd.compress.bc7 import write_dds
from facerig_usd.compress.budget import actor_memory_table
from facerig_usd.compress.textures import (crop_window_uv, pack_components, region_masks, resize, sample_window,
                                           srgb_decode_codes, srgb_encode)
from facerig_usd.errors import FaceRigError
from facerig_usd.files import image_spec, read_image
from facerig_usd.geometry.raster import udim_tiles
from facerig_usd.maps.stage_tool import ATTRIBUTES, CROPPED, MAPS
from facerig_usd.progress import Progress, quiet
from facerig_usd.pipeline import part_inputs
from facerig_usd.stage import TEMP_MARK, actor_lock, open_actor, replace_folder, write_layer

__all__ = ["CompressSettings", "COMPRESSION", "compress_actor", "compress_folder"]

CHANNELS = ("r", "g", "b", "a")


@dataclass(frozen=True)
class CompressSettings:
    """The talk's layout by default: 12 components each; 1k regular maps; 1k diffuse zoom; 512 normal/AO zoom."""

    diffuse_components: int = 12
    normal_components: int = 12
    ao_components: int = 12
    base_size: int = 1024
    diffuse_size: int = 1024
    normal_size: int = 512
    mask_size: int = 64
    regional: str = "joint"

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


def compress_folder(actor_dir: Path) -> Path:
    return Path(actor_dir) / "textures" / "compress"


@dataclass
class _MapSet:
    scan: str
    files: dict[str, Path]       # diffuse, normal, ao (whole square) and their crops: diffuse_crop, ...
    size: int
    crop: tuple[int, int, int, int]


def compress_actor(actor_dir: Path | str, settings: CompressSettings | None = None, *,
                   explicit_components: frozenset[str] = frozenset(), progress: Progress | None = None) -> dict:
    """Compress the actor's map sets into PCA bases; returns the statistics and the memory table. For the
    channels in ``explicit_components`` (``diffuse``, ``normal``, ``ao``: those a user gave) a component count
    larger than the rows of the channel is refused; the others are lowered to the rows with a note."""
    actor_dir = Path(actor_dir).resolve()
    settings = settings or CompressSettings()
    progress = progress or quiet()
    stage = open_actor(actor_dir, load_payloads=False)
    rig = read_rig(stage)
    if rig.corner_uv is None:
        raise FaceRigError(f"{RIG_MESH}: the rig mesh has no UVs (primvars:st): there is no layout to compress")
    tiles = sorted(set(udim_tiles(rig.corner_uv).tolist()))
    if len(tiles) > 1:
        raise FaceRigError(f"{RIG_MESH}: the rig's UVs span UDIM tiles {', '.join(map(str, tiles))}; the "
                           "compression zooms into one tile's square and does not yet pack a layout of several")
    regions, vertex_weights = region_vertex_weights(stage, len(rig.points))
    map_sets = _map_sets(stage)
    shapes = _shapes(stage, map_sets)
    first = map_sets[shapes[0]]
    _check_maps(map_sets, shapes, first)
    counts = _component_counts(settings, len(shapes), explicit_components, progress)
    window = crop_window_uv(first.crop, first.size)

    progress.item("regular maps", 3, "read the neutral's maps")
    neutral = map_sets[shapes[0]]
    base_diffuse = np.clip(resize(read_image(neutral.files["diffuse"], f"scan '{neutral.scan}''s diffuse map"),
                                  settings.base_size), 0, 1)
    base_normal = np.clip(resize(read_image(neutral.files["normal"], f"scan '{neutral.scan}''s normal map"),
                                 settings.base_size), 0, 1)
    base_ao = np.clip(resize(read_image(neutral.files["ao"], f"scan '{neutral.scan}''s AO map")[..., :1],
                             settings.base_size), 0, 1)
    progress.step("regular maps", "BC7")
    alpha = np.full(base_diffuse.shape[:2] + (1,), 255, np.uint8)
    diffuse_dds, diffuse_seen = bc7_round_trip(np.concatenate([srgb_encode(base_diffuse), alpha], -1), srgb=True)
    unorm = np.clip(np.rint(np.concatenate([base_normal, base_ao], -1) * 255), 0, 255).astype(np.uint8)
    normal_dds, normal_seen = bc7_round_trip(unorm)
    diffuse_mean = sample_window(srgb_decode_codes(diffuse_seen[..., :3]), window, settings.diffuse_size)
    normal_seen = normal_seen.astype(np.float32) / 255.0
    normal_mean = sample_window(normal_seen[..., :3], window, settings.normal_size)
    ao_mean = sample_window(normal_seen[..., 3:], window, settings.normal_size)
    progress.step("regular maps", "region masks")
    masks = region_masks(rig.corner_uv, rig.triangles, vertex_weights, window, settings.mask_size)
    mask_files, mask_seen = [], []
    for image in pack_components(np.clip(np.rint(masks * 255), 0, 255).astype(np.uint8)):
        data, seen = bc7_round_trip(image)
        mask_files.append(data)
        mask_seen.append(seen)
    mask_seen = np.concatenate(mask_seen, -1)[..., :len(regions)].astype(np.float32) / 255.0
    progress.finish("regular maps", f"{settings.base_size} texels, {len(regions)} region masks")

    scratch = Path(tempfile.mkdtemp(prefix=".compress.", suffix=TEMP_MARK, dir=actor_dir))
    try:
        rows = {"diffuse": _rows(scratch, "diffuse", len(shapes) * 3, settings.diffuse_size),
                "normal": _rows(scratch, "normal", len(shapes) * 3, settings.normal_size),
                "ao": _rows(scratch, "ao", len(shapes), settings.normal_size)}
        progress.item("maps", len(shapes), "read")
        for s, name in enumerate(shapes):
            files = map_sets[name].files
            what = f"scan '{name}''s"
            diffuse = resize(read_image(files["diffuse_crop"], f"{what} diffuse crop"), settings.diffuse_size)
            rows["diffuse"][3 * s:3 * s + 3] = (diffuse - diffuse_mean).reshape(-1, 3).T
            normal = resize(read_image(files["normal_crop"], f"{what} normal crop"), settings.normal_size)
            rows["normal"][3 * s:3 * s + 3] = (normal - normal_mean).reshape(-1, 3).T
            ao = resize(read_image(files["ao_crop"], f"{what} AO crop")[..., :1], settings.normal_size)
            rows["ao"][s] = (ao - ao_mean).reshape(-1)
            progress.step("maps", name)
        progress.finish("maps", f"{len(shapes)} shapes")
        bases: dict[str, ChannelBasis] = {}
        for key, size in (("diffuse", settings.diffuse_size), ("normal", settings.normal_size),
                          ("ao", settings.normal_size)):
            progress.item(key, 3, "PCA")
            seen_masks = resize(mask_seen, size).reshape(-1, len(regions)).T.astype(np.float64)
            rows[key].flush()
            bases[key] = fit_channel(rows[key], size, seen_masks, counts[key], method=settings.regional,
                                     say=lambda what, key=key: progress.step(key, what))
            if not len(bases[key].basis):
                progress.note(f"{key}: every scan's map is the neutral's: no components")
            progress.finish(key, f"{len(bases[key].basis)} components, "
                                 f"{bases[key].captured:.1%} of the energy")
    finally:
        shutil.rmtree(scratch, ignore_errors=True)

    files = {"diffuse_base.dds": diffuse_dds, "normal_base.dds": normal_dds}
    for key, basis in bases.items():
        for i, data in enumerate(basis.files):
            files[f"{key}_pca_{i}.dds"] = data
    for i, data in enumerate(mask_files):
        files[f"regions_{i}.dds"] = data
    parameters = {"settings": settings.as_dict(), "components": counts}
    layer = _write(actor_dir, files, bases, shapes, regions, window, settings, tiles[0], parameters)
    table = actor_memory_table(open_actor(actor_dir, load_payloads=False))
    return {"actor": str(actor_dir), "layer": str(layer.relative_to(actor_dir)), "shapes": shapes,
            "regions": regions, "window": list(window), "bases": {key: _stats(b, shapes, counts, key)
                                                                  for key, b in bases.items()},
            "memory": table.as_dict()}


def _shape_errors(basis: ChannelBasis, shapes: list[str]) -> np.ndarray:
    """(S,) each shape's RMS error over its texels and sample channels, from the fit's residual energies."""
    per_row = basis.residual / basis.basis.shape[1]
    return np.sqrt(per_row.reshape(len(shapes), -1).mean(1))


def _stats(basis: ChannelBasis, shapes: list[str], counts: dict, key: str) -> dict:
    per_shape = _shape_errors(basis, shapes)
    return {"components": int(len(basis.basis)), "asked": counts[key], "captured_energy": basis.captured,
            "rms_error": {s: float(e) for s, e in zip(shapes, per_shape)},
            "rms_data": float(np.sqrt(basis.energy.sum() / basis.energy.size / basis.basis.shape[1]))}


def _rows(folder: Path, name: str, count: int, size: int) -> np.ndarray:
    return np.lib.format.open_memmap(folder / f"{name}.npy", mode="w+", dtype=np.float32,
                                     shape=(count, size * size))


def _component_counts(settings: CompressSettings, shapes: int, explicit: frozenset[str], progress: Progress
                      ) -> dict:
    counts = {}
    for key, asked, rows in (("diffuse", settings.diffuse_components, 3 * shapes),
                             ("normal", settings.normal_components, 3 * shapes),
                             ("ao", settings.ao_components, shapes)):
        if asked < 1:
            raise FaceRigError(f"{key}: {asked} components asked; at least 1")
        if asked > rows:
            if key in explicit:
                raise FaceRigError(f"{key}: {asked} components asked of {shapes} scans' maps, which make {rows} "
                                   f"rows: at most {rows}")
            progress.note(f"{key}: {shapes} scans' maps make {rows} rows: {rows} components instead of {asked}")
            asked = rows
        counts[key] = asked
    return counts


def _map_sets(stage: Usd.Stage) -> dict[str, _MapSet]:
    scope = stage.GetPrimAtPath(MAPS)
    out = {}
    for prim in (scope.GetChildren() if scope else []):
        if not prim.HasAPI("FaceRigMapSetAPI"):
            continue
        files = {}
        for attribute, name, crop in ATTRIBUTES:
            if name not in CROPPED:
                continue
            key = f"{name}_crop" if crop else name
            asset = prim.GetAttribute(f"faceRig:maps:{attribute}").Get()
            if asset is None or not asset.path:
                raise FaceRigError(f"{prim.GetPath()}: the map set names no {attribute} map")
            if not asset.resolvedPath:
                raise FaceRigError(f"{prim.GetPath()}: scan '{prim.GetName()}''s {attribute} map "
                                   f"@{asset.path}@ does not exist")
            files[key] = Path(asset.resolvedPath)
        crop = tuple(int(x) for x in (prim.GetAttribute("faceRig:maps:crop").Get() or (0, 0, 0, 0)))
        out[prim.GetName()] = _MapSet(prim.GetName(), files, int(prim.GetAttribute("faceRig:maps:size").Get() or 0),
                                      crop)
    return out


def _shapes(stage: Usd.Stage, map_sets: dict[str, _MapSet]) -> list[str]:
    """The shapes to compress, the neutral first: every map set (in the scans' order, then any map set of no
    scan: maps brought from elsewhere), and every aligned scan must have one."""
    prims = scan_prims(stage)
    neutral = neutral_scan_name(prims)
    aligned = set(read_aligned(stage))
    scans = [p.GetName() for p in prims]
    names = [n for n in scans if n in aligned or n in map_sets] + sorted(set(map_sets) - set(scans))
    if neutral is None or neutral not in map_sets:
        raise FaceRigError("the actor's neutral scan has no maps (run `facerig maps` first): it is the mean of "
                           "the PCA" if neutral else "the actor has no neutral scan: it is the mean of the PCA")
    missing = [n for n in names if n not in map_sets]
    if missing:
        raise FaceRigError(f"scan{'s' if len(missing) > 1 else ''} {', '.join(repr(m) for m in missing)} "
                           f"{'have' if len(missing) > 1 else 'has'} no maps (run `facerig maps ACTOR --scans "
                           f"{' '.join(missing)}`)")
    names.sort(key=lambda n: n != neutral)
    return names


def _check_maps(map_sets: dict[str, _MapSet], shapes: list[str], first: _MapSet) -> None:
    """The same size and crop for every scan, and every file of the size and channels it must have."""
    for name in shapes:
        ms = map_sets[name]
        if ms.size != first.size or ms.crop != first.crop:
            raise FaceRigError(f"scan '{name}': its maps are {ms.size} texels cropped at {list(ms.crop)}, the "
                               f"neutral '{first.scan}''s {first.size} cropped at {list(first.crop)} (rerun "
                               "`facerig maps` with the same size for every scan)")
        if ms.crop[2] <= 0 or ms.crop[3] <= 0:
            raise FaceRigError(f"scan '{name}': its map set has no crop window")
        for key, path in ms.files.items():
            width, height, channels, _ = image_spec(path, f"scan '{name}''s {key} map")
            want = (ms.crop[2], ms.crop[3]) if key.endswith("_crop") else (ms.size, ms.size)
            if (width, height) != want:
                raise FaceRigError(f"{path}: scan '{name}''s {key} map is {width} x {height} texels, its map set "
                                   f"declares {want[0]} x {want[1]}")
            needed = 1 if key.startswith("ao") else 3
            if channels < needed:
                raise FaceRigError(f"{path}: scan '{name}''s {key} map has {channels} channel"
                                   f"{'s' if channels > 1 else ''}, it needs {needed}")


def _write(actor_dir: Path, files: dict[str, bytes], bases: dict[str, ChannelBasis], shapes: list[str],
           regions: list[str], window: tuple, settings: CompressSettings, tile: int, parameters: dict) -> Path:
    """The DDS files into a fresh folder swapped for the old one, then the layer; a failure puts the old back."""
    def write_files(fresh: Path) -> None:
        for name, data in files.items():
            write_dds(fresh / name, data)
    with actor_lock(actor_dir):
        return replace_folder(compress_folder(actor_dir), write_files, lambda: _write_layer(
            actor_dir, bases, shapes, regions, window, settings, tile, parameters))


def _asset(name: str) -> Sdf.AssetPath:
    return Sdf.AssetPath(f"../textures/compress/{name}")


def _write_layer(actor_dir: Path, bases: dict[str, ChannelBasis], shapes: list[str], regions: list[str],
                 window: tuple, settings: CompressSettings, tile: int, parameters: dict) -> Path:
    window4 = Gf.Vec4f(*map(float, window))
    layout = {"diffuse": ("Diffuse", "diffuse_base.dds", ["r", "g", "b"], "sRGB", settings.diffuse_size, 3),
              "normal": ("Normal", "normal_base.dds", ["r", "g", "b"], "raw", settings.normal_size, 3),
              "ao": ("AO", "normal_base.dds", ["a"], "raw", settings.normal_size, 1)}
    with write_layer(actor_dir, "compress", parameters=parameters,
                     inputs=part_inputs(actor_dir, "compress")) as out:
        UsdGeom.Scope.Define(out, COMPRESSION)
        for key, basis in bases.items():
            prim_name, mean, mean_channels, colour_space, size, channels = layout[key]
            prim = out.DefinePrim(f"{COMPRESSION}/{prim_name}", "FaceRigPCABasis")
            count = len(basis.basis)
            prim.GetAttribute("channel").Set(key)
            prim.GetAttribute("meanTexture").Set(_asset(mean))
            prim.GetAttribute("meanChannels").Set(mean_channels)
            prim.GetAttribute("meanColorSpace").Set(colour_space)
            prim.GetAttribute("meanResolution").Set(Gf.Vec2i(settings.base_size, settings.base_size))
            prim.GetAttribute("basisTextures").Set(Sdf.AssetPathArray(
                [_asset(f"{key}_pca_{i}.dds") for i in range(len(basis.files))]))
            prim.GetAttribute("componentsPerTexture").Set(4)
            prim.GetAttribute("componentCount").Set(count)
            prim.GetAttribute("sampleChannels").Set(channels)
            prim.GetAttribute("zoomWindow").Set(window4)
            prim.GetAttribute("tile").Set(tile)
            prim.GetAttribute("regionCount").Set(len(regions))
            prim.GetAttribute("regionNames").Set(regions)
            prim.GetAttribute("regionComponentCounts").Set(Vt.IntArray([count] * len(regions)))
            prim.GetAttribute("quantizeScale").Set(Vt.FloatArray.FromNumpy(basis.scale.astype(np.float32)))
            prim.GetAttribute("quantizeBias").Set(Vt.FloatArray.FromNumpy(basis.bias.astype(np.float32)))
            prim.GetAttribute("encoding").Set("bc7")
            prim.GetAttribute("resolution").Set(Gf.Vec2i(size, size))
            prim.GetAttribute("capturedEnergy").Set(float(basis.captured))
            prim.GetAttribute("shapeNames").Set(shapes)
            # (rows, K, R) -> (shape, channel, region, component), region-major as FaceRigTextureWeights
            weights = basis.weights.transpose(0, 2, 1).reshape(len(shapes), channels, len(regions), count)
            prim.GetAttribute("shapeWeights").Set(Vt.FloatArray.FromNumpy(weights.reshape(-1).astype(np.float32)))
            prim.GetAttribute("shapeErrors").Set(Vt.FloatArray.FromNumpy(
                _shape_errors(basis, shapes).astype(np.float32)))
        mesh = out.OverridePrim(RIG_MESH)
        for r, name in enumerate(regions):
            mesh.CreateAttribute(f"faceRegion:{name}:maskTexture", Sdf.ValueTypeNames.Asset,
                                 variability=Sdf.VariabilityUniform).Set(_asset(f"regions_{r // 4}.dds"))
            mesh.CreateAttribute(f"faceRegion:{name}:maskChannel", Sdf.ValueTypeNames.Token,
                                 variability=Sdf.VariabilityUniform).Set(CHANNELS[r % 4])
            mesh.CreateAttribute(f"faceRegion:{name}:maskWindow", Sdf.ValueTypeNames.Float4,
                                 variability=Sdf.VariabilityUniform).Set(window4)
    return actor_dir / "layers" / "compress.usda"
