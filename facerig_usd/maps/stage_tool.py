"""``facerig maps ACTOR``: the adapter between the actor stage and :mod:`facerig_usd.maps.bake`.

For every aligned scan (the neutral first: the others are matched to it and filled from it), the map set in the
rig's UV layout as EXR files under ``textures/maps/<scan>/`` (one per UDIM tile where the layout spans several),
and ``layers/maps/<scan>.usda`` (composed by ``layers/maps.usda``): ``/Actor/Maps/<scan>`` with
FaceRigMapSetAPI pointing at them with their statistics, a UsdPreviewSurface material of them that a DCC can
look at, and the aligned shape's per-vertex SH ambient occlusion (``primvars:faceRig:shao``, 9 per vertex).
A scan's folder is replaced whole, and only after all its maps are written; rerunning one scan touches nothing
of the others.
"""
from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
from pxr import Gf, Sdf, UsdGeom, UsdShade, Vt

from facerig_usd.actor import (ALIGNED, MAPS, RIG_MESH, neutral_scan_name, read_aligned, read_rig, read_scan,
                               scan_prims)
from facerig_usd.align.rigid import apply
from facerig_usd.errors import FaceRigError
from facerig_usd.files import read_image, write_image
from facerig_usd.geometry.raster import udim_tiles
from facerig_usd.maps.bake import (MapSettings, ScanSurfaceMaps, TileMaps, bake_tile, crop_window, decode_texture,
                                   shape_sh_occlusion)
from facerig_usd.maps.normals import encode_normals
from facerig_usd.progress import Progress, quiet
from facerig_usd.pipeline import part_inputs
from facerig_usd.stage import actor_lock, open_actor, replace_folder, write_layer

__all__ = ["MAPS", "ATTRIBUTES", "CROPPED", "make_maps", "maps_folder", "map_file"]

MAP_NAMES = ("diffuse", "normal", "ao", "curvature", "coverage")
CROPPED = ("diffuse", "normal", "ao")
ATTRIBUTES = (("diffuse", "diffuse", False), ("normal", "normal", False), ("ambientOcclusion", "ao", False),
              ("curvature", "curvature", False), ("coverage", "coverage", False), ("diffuseCrop", "diffuse", True),
              ("normalCrop", "normal", True), ("ambientOcclusionCrop", "ao", True))
"""The map set's asset attributes (``faceRig:maps:<attribute>``): the map each names, and whether it is the crop."""
UV_SLACK = 1e-3
"""How far past [0, 1] a scan's UVs may reach (exporters round) before the scan is refused."""


def maps_folder(actor_dir: Path, scan: str) -> Path:
    return Path(actor_dir) / "textures" / "maps" / scan


def map_file(name: str, tile: int, tiles: list[int], crop: bool = False) -> str:
    """A map's file name: ``diffuse.exr``, or ``diffuse.1002.exr`` in a layout of several tiles."""
    stem = f"{name}_crop" if crop else name
    return f"{stem}.exr" if len(tiles) == 1 else f"{stem}.{tile}.exr"


def _asset(scan: str, name: str, tiles: list[int], crop: bool = False) -> str:
    """The map's asset path as written in ``layers/maps/<scan>.usda`` (relative to that layer)."""
    stem = f"{name}_crop" if crop else name
    file = f"{stem}.exr" if len(tiles) == 1 else f"{stem}.<UDIM>.exr"
    return f"../../textures/maps/{scan}/{file}"


def make_maps(actor_dir: Path | str, *, scans: list[str] | None = None, settings: MapSettings | None = None,
              progress: Progress | None = None) -> tuple[dict[str, dict], list[str]]:
    """Write the map sets of the actor's aligned scans (all, or ``scans``); returns each written scan's
    statistics and the problems of those that could not be made (named, the others still made)."""
    actor_dir = Path(actor_dir).resolve()
    settings = settings or MapSettings()
    progress = progress or quiet()
    if settings.crop_size > settings.size:
        raise FaceRigError(f"the crop ({settings.crop_size} texels) is larger than the maps ({settings.size})")
    stage = open_actor(actor_dir, load_payloads=False)
    rig = read_rig(stage)
    if rig.corner_uv is None:
        raise FaceRigError(f"{RIG_MESH}: the rig mesh has no UVs (primvars:st), so there is no layout to map into")
    tiles_of = udim_tiles(rig.corner_uv)
    tiles = sorted(set(tiles_of.tolist()))
    prims = scan_prims(stage)
    names = [p.GetName() for p in prims]
    neutral = neutral_scan_name(prims)
    if scans:
        unknown = [s for s in scans if s not in names]
        if unknown:
            raise FaceRigError(f"no scan named {', '.join(unknown)} (the actor has {', '.join(names)})")
    aligned = read_aligned(stage)
    wanted = [n for n in names if not scans or n in scans]
    if neutral is None:
        raise FaceRigError("the actor has no neutral scan: the maps of the others are matched to it")
    reference = None
    if neutral not in wanted:
        reference = _stored_reference(actor_dir, neutral, tiles, settings)
        if reference is None:
            progress.note(f"the neutral '{neutral}' has no maps yet: making its maps first")
            wanted.insert(0, neutral)
    wanted.sort(key=lambda n: n != neutral)
    if len(tiles) > 1:
        progress.note(f"the rig's UVs span UDIM tiles {', '.join(map(str, tiles))}: one file per tile")
    parameters = {"settings": settings.as_dict()}
    results: dict[str, dict] = {}
    problems: list[str] = []
    by_name = dict(zip(names, prims))
    layouts: dict = {}   # each tile's rasterized layout, shared by the scans
    for name in wanted:
        progress.item(name, 3 + 4 * len(tiles), "read")
        if name not in aligned:
            problems.append(f"scan '{name}': not aligned yet (run `facerig align` first)")
            progress.finish(name, "not aligned")
            if name == neutral:
                problems.append("the other scans' maps need the neutral's: none were made")
                break
            continue
        prim = by_name[name]
        try:
            prim.Load()
            data = read_scan(prim)
            if data.texture is None or data.corner_uv is None:
                raise FaceRigError(f"scan '{name}': {'no texture' if data.texture is None else 'no UVs'}, so no "
                                   "diffuse map can be projected from it")
            low, high = data.corner_uv.min(axis=(0, 1)), data.corner_uv.max(axis=(0, 1))
            if (low < -UV_SLACK).any() or (high > 1 + UV_SLACK).any():
                raise FaceRigError(f"scan '{name}': its UVs reach u {low[0]:.3g} to {high[0]:.3g}, v {low[1]:.3g} to "
                                   f"{high[1]:.3g}, outside [0, 1]: its texture has no texels there")
            transform = prim.GetAttribute("faceRig:scan:rigTransform").Get()
            scan_to_rig = np.asarray(transform, dtype=np.float64).T
            surface = ScanSurfaceMaps(apply(scan_to_rig, data.points), data.triangles, data.corner_uv,
                                      decode_texture(data.texture, data.texture_encoding))
            step = progress.callback(name)
            pool = ThreadPoolExecutor(1)   # SH-AO's rays on a second core while the tiles bake
            shao_job = pool.submit(shape_sh_occlusion, aligned[name], rig.triangles, settings)
            pool.shutdown(wait=False)
            tile_maps = []
            for tile in tiles:
                origin = np.array([(tile - 1001) % 10, (tile - 1001) // 10], float)
                tile_maps.append(bake_tile(tile, rig.corner_uv - origin, np.flatnonzero(tiles_of == tile),
                                           aligned[name], rig.triangles, surface, settings,
                                           reference=None if reference is None else reference[tile], say=step,
                                           layouts=layouts))
            step("SH ambient occlusion")
            shao = shao_job.result()
            crops = {m.tile: crop_window(_site_uv(rig, m.tile), settings.size, settings.crop_size)
                     for m in tile_maps}
            step("write")
            stats = _write_scan(actor_dir, name, tile_maps, crops, tiles, shao, settings, parameters,
                                prim.GetPath())
            results[name] = stats
            if name == neutral:
                reference = {m.tile: m for m in tile_maps}
            progress.finish(name, f"{stats['coverage']:.0%} of the layout seen")
        except FaceRigError as exc:
            problems.append(str(exc))
            progress.finish(name, "failed")
            if name == neutral:
                problems.append("the other scans' maps need the neutral's: none were made")
                break
        finally:
            prim.Unload()
    return results, problems


def _site_uv(rig, tile: int) -> np.ndarray:
    """The marker sites' UVs within ``tile`` (its unit square)."""
    origin = np.array([(tile - 1001) % 10, (tile - 1001) // 10], float)
    vertices, first = np.unique(rig.triangles.ravel(), return_index=True)   # each vertex's first corner
    corners = first[np.searchsorted(vertices, rig.sites)]
    site_uv = rig.corner_uv.reshape(-1, 2)[corners] - origin
    return site_uv[((site_uv >= 0) & (site_uv <= 1)).all(1)]


def _stored_reference(actor_dir: Path, neutral: str, tiles: list[int], settings: MapSettings
                      ) -> dict[int, TileMaps] | None:
    """The neutral's maps from disk (None when they are missing or of another size)."""
    folder = maps_folder(actor_dir, neutral)
    out = {}
    for tile in tiles:
        paths = {m: folder / map_file(m, tile, tiles) for m in MAP_NAMES}
        if not all(p.exists() for p in paths.values()):
            return None
        images = {m: read_image(p, f"the neutral's {m} map") for m, p in paths.items()}
        if images["diffuse"].shape[0] != settings.size:
            return None
        coverage = images["coverage"][..., 0] > 0.5
        normal = images["normal"] * 2.0 - 1.0
        out[tile] = TileMaps(tile, images["diffuse"], normal, images["ao"][..., 0], images["curvature"][..., 0],
                             coverage, coverage, {})
    return out


def _write_scan(actor_dir: Path, name: str, tile_maps: list[TileMaps], crops: dict[int, tuple[int, int]],
                tiles: list[int], shao: np.ndarray, settings: MapSettings, parameters: dict,
                scan_path: Sdf.Path) -> dict:
    """Write one scan's map files into a fresh folder, swap it for the old one, then write its layer; a
    failure puts the old folder back."""
    crop = settings.crop_size

    def write_files(fresh: Path) -> None:
        for maps in tile_maps:
            column, row = crops[maps.tile]
            images = {"diffuse": maps.diffuse, "normal": encode_normals(maps.normal), "ao": maps.ao,
                      "curvature": maps.curvature, "coverage": maps.coverage.astype(np.float32)}
            for key, pixels in images.items():
                write_image(fresh / map_file(key, maps.tile, tiles), pixels, half=True)
                if key in CROPPED:
                    write_image(fresh / map_file(key, maps.tile, tiles, crop=True),
                                pixels[row:row + crop, column:column + crop], half=True)
    with actor_lock(actor_dir):
        return replace_folder(maps_folder(actor_dir, name), write_files, lambda: _write_layer(
            actor_dir, name, tile_maps, crops, tiles, shao, settings, parameters, scan_path))


def _write_layer(actor_dir: Path, name: str, tile_maps: list[TileMaps], crops: dict[int, tuple[int, int]],
                 tiles: list[int], shao: np.ndarray, settings: MapSettings, parameters: dict,
                 scan_path: Sdf.Path) -> dict:
    coverage = min(float(m.coverage[m.layout].mean()) if m.layout.any() else 0.0 for m in tile_maps)
    gains = tile_maps[0].stats.get("exposureGains", [1.0, 1.0, 1.0])
    column, row = crops[tiles[0]]
    stats = {"scan": name, "coverage": coverage, "exposure_gains": gains, "tiles": tiles, "size": settings.size,
             "crop": [column, row, settings.crop_size, settings.crop_size],
             "files": sorted(str(p.relative_to(actor_dir)) for p in maps_folder(actor_dir, name).iterdir())}
    detail = max((m.stats for m in tile_maps), key=lambda s: s.get("detailSamples", -1))
    stats["detail"] = {key: detail[key] for key in ("detailGain", "detailCorrelation", "detailSamples",
                                                    "detailUsed") if key in detail}
    with write_layer(actor_dir, "maps", part=name, parameters=parameters,
                     inputs=part_inputs(actor_dir, "maps", name)) as out:
        UsdGeom.Scope.Define(out, MAPS)
        scope = UsdGeom.Scope.Define(out, f"{MAPS}/{name}")
        prim = scope.GetPrim()
        prim.ApplyAPI("FaceRigMapSetAPI")
        prim.GetRelationship("faceRig:maps:sourceScan").SetTargets([scan_path])
        prim.GetRelationship("faceRig:maps:alignedMesh").SetTargets([Sdf.Path(f"{ALIGNED}/{name}")])
        for attribute, key, crop in ATTRIBUTES:
            prim.GetAttribute(f"faceRig:maps:{attribute}").Set(Sdf.AssetPath(_asset(name, key, tiles, crop)))
        prim.GetAttribute("faceRig:maps:size").Set(settings.size)
        prim.GetAttribute("faceRig:maps:crop").Set(Gf.Vec4i(column, row, settings.crop_size, settings.crop_size))
        prim.GetAttribute("faceRig:maps:tiles").Set(Vt.IntArray(tiles))
        prim.GetAttribute("faceRig:maps:coverageFraction").Set(coverage)
        prim.GetAttribute("faceRig:maps:exposureGains").Set(Gf.Vec3f(*map(float, gains)))
        prim.GetAttribute("faceRig:maps:flow").Set("alignment")
        prim.GetAttribute("faceRig:maps:detailGain").Set(float(detail.get("detailGain", 0.0)))
        prim.GetAttribute("faceRig:maps:detailCorrelation").Set(float(detail.get("detailCorrelation", 0.0)))
        _material(out, name, tiles)
        mesh = out.OverridePrim(f"{ALIGNED}/{name}")
        primvar = UsdGeom.PrimvarsAPI(mesh).CreatePrimvar("faceRig:shao", Sdf.ValueTypeNames.FloatArray,
                                                          UsdGeom.Tokens.vertex, 9)
        primvar.Set(Vt.FloatArray.FromNumpy(shao.reshape(-1)))
    return stats


def _material(out, name: str, tiles: list[int]) -> None:
    """A UsdPreviewSurface of the maps, for a DCC to look at (linear EXRs: sourceColorSpace raw)."""
    path = f"{MAPS}/{name}/Material"
    material = UsdShade.Material.Define(out, path)
    surface = UsdShade.Shader.Define(out, f"{path}/PreviewSurface")
    surface.CreateIdAttr("UsdPreviewSurface")
    reader = UsdShade.Shader.Define(out, f"{path}/st")
    reader.CreateIdAttr("UsdPrimvarReader_float2")
    reader.CreateInput("varname", Sdf.ValueTypeNames.String).Set("st")
    st = reader.CreateOutput("result", Sdf.ValueTypeNames.Float2)

    def texture(key: str, output: str, kind):
        shader = UsdShade.Shader.Define(out, f"{path}/{key}Texture")
        shader.CreateIdAttr("UsdUVTexture")
        shader.CreateInput("file", Sdf.ValueTypeNames.Asset).Set(Sdf.AssetPath(_asset(name, key, tiles)))
        shader.CreateInput("sourceColorSpace", Sdf.ValueTypeNames.Token).Set("raw")
        shader.CreateInput("st", Sdf.ValueTypeNames.Float2).ConnectToSource(st)
        return shader.CreateOutput(output, kind), shader

    diffuse, _ = texture("diffuse", "rgb", Sdf.ValueTypeNames.Float3)
    surface.CreateInput("diffuseColor", Sdf.ValueTypeNames.Color3f).ConnectToSource(diffuse)
    normal, normal_shader = texture("normal", "rgb", Sdf.ValueTypeNames.Float3)
    normal_shader.CreateInput("scale", Sdf.ValueTypeNames.Float4).Set(Gf.Vec4f(2, 2, 2, 1))
    normal_shader.CreateInput("bias", Sdf.ValueTypeNames.Float4).Set(Gf.Vec4f(-1, -1, -1, 0))
    surface.CreateInput("normal", Sdf.ValueTypeNames.Normal3f).ConnectToSource(normal)
    occlusion, _ = texture("ao", "r", Sdf.ValueTypeNames.Float)
    surface.CreateInput("occlusion", Sdf.ValueTypeNames.Float).ConnectToSource(occlusion)
    surface.CreateInput("roughness", Sdf.ValueTypeNames.Float).Set(0.45)
    material.CreateSurfaceOutput().ConnectToSource(surface.ConnectableAPI(), "surface")
