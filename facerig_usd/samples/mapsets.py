"""Map sets made from known maps, in the file layout and layer of ``facerig maps`` (the compression issue's
"map sets made from truth/, with the same file layout"): so compression can be tested and benchmarked on maps
whose content is known, at any scale, without baking them from scans."""
from __future__ import annotations

from pathlib import Path

import numpy as np
from pxr import Gf, Sdf, UsdGeom, Vt

from facerig_usd.files import write_image
from facerig_usd.maps.stage_tool import ATTRIBUTES, CROPPED, MAPS, maps_folder
from facerig_usd.stage import write_layer

__all__ = ["write_map_set"]


def write_map_set(actor_dir: Path, scan: str, diffuse: np.ndarray, normal: np.ndarray, ao: np.ndarray,
                  crop: tuple[int, int, int, int], *, half: bool = False) -> None:
    """One scan's map set: ``diffuse`` (S, S, 3) linear, ``normal`` (S, S, 3) encoded (0.5 n + 0.5), ``ao``
    (S, S) or (S, S, 1), written whole and cut at ``crop`` (column, row, width, height), and
    ``layers/maps/<scan>.usda`` with FaceRigMapSetAPI pointing at them."""
    actor_dir = Path(actor_dir)
    folder = maps_folder(actor_dir, scan)
    column, row, width, height = crop
    ao = ao if ao.ndim == 3 else ao[..., None]
    for key, pixels in (("diffuse", diffuse), ("normal", normal), ("ao", ao)):
        write_image(folder / f"{key}.exr", pixels, half=half)
        write_image(folder / f"{key}_crop.exr", pixels[row:row + height, column:column + width], half=half)
    with write_layer(actor_dir, "maps", part=scan, parameters={"made_by": "samples.mapsets"}) as out:
        prim = UsdGeom.Scope.Define(out, f"{MAPS}/{scan}").GetPrim()
        prim.ApplyAPI("FaceRigMapSetAPI")
        for attribute, key, cropped in ATTRIBUTES:
            if key in CROPPED:   # compression reads these; curvature and coverage are not made here
                name = f"{key}_crop" if cropped else key
                prim.GetAttribute(f"faceRig:maps:{attribute}").Set(
                    Sdf.AssetPath(f"../../textures/maps/{scan}/{name}.exr"))
        prim.GetAttribute("faceRig:maps:size").Set(int(diffuse.shape[0]))
        prim.GetAttribute("faceRig:maps:crop").Set(Gf.Vec4i(*map(int, crop)))
        prim.GetAttribute("faceRig:maps:tiles").Set(Vt.IntArray([1001]))
