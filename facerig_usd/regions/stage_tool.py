"""``facerig regions ACTOR``: smooth regions from the marker sites into ``layers/regions.usda``."""
from __future__ import annotations

from pathlib import Path

import numpy as np
from pxr import Vt

from facerig_usd.actor import RIG_MESH, read_rig, region_instances
from facerig_usd.errors import FaceRigError
from facerig_usd.regions.partition import DEFAULT_REGION_COUNT, make_regions
from facerig_usd.pipeline import part_inputs
from facerig_usd.stage import actor_lock, open_actor, write_layer

__all__ = ["write_regions"]


def write_regions(actor_dir: Path | str, count: int = DEFAULT_REGION_COUNT, replace: bool = False) -> list[str]:
    """Smooth regions from the marker sites, into ``layers/regions.usda``; refuses to replace regions the rig
    already has unless ``replace``, and more regions than marker sites. Returns the region names."""
    actor_dir = Path(actor_dir).resolve()
    with actor_lock(actor_dir):
        stage = open_actor(actor_dir, load_payloads=False)
        rig = read_rig(stage)
        if count < 1 or count > len(rig.sites):
            raise FaceRigError(f"{actor_dir}: --count {count} regions cannot be made from the rig's "
                               f"{len(rig.sites)} marker sites (give 1 to {len(rig.sites)})")
        existing = region_instances(stage.GetPrimAtPath(RIG_MESH))
        if existing and not replace:
            raise FaceRigError(f"{RIG_MESH} already has {len(existing)} regions ({', '.join(existing)}); pass "
                               "--replace to make new ones from the marker sites")
        weights, assignment = make_regions(rig.points, rig.points[rig.sites], count)
        names = [f"region{k}" for k in range(count)]
        with write_layer(actor_dir, "regions", parameters={"count": count},
                         inputs=part_inputs(actor_dir, "regions")) as out:
            head = out.OverridePrim(RIG_MESH)
            for name in existing:
                head.RemoveAPI("FaceRigRegionAPI", name)
            for k, name in enumerate(names):
                head.ApplyAPI("FaceRigRegionAPI", name)
                head.GetAttribute(f"faceRegion:{name}:vertexWeights").Set(Vt.FloatArray.FromNumpy(
                    weights[:, k].astype(np.float32)))
                head.GetAttribute(f"faceRegion:{name}:joints").Set(
                    [f"head/{rig.site_names[i]}" for i in np.flatnonzero(assignment == k)])
    return names
