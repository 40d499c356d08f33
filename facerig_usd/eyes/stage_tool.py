"""``facerig eyes ACTOR``: the adapter between the actor stage and :mod:`facerig_usd.eyes.occlusion`.

It reads the rig's eyeballs (``/Actor/Rig/Eyes/*``, FaceRigEyeAPI: the spheres ingest fitted to ``rig.eyes``),
every aligned shape (``facerig align``) with its joint offsets (FaceRigShapeJointsAPI) and the skeleton's rest
pose, and writes:

- ``textures/eyes/`` (replaced whole): ``shapes/<scan>.exr``, every shape's eye AO in lat-long space (the eyes
  side by side, in the order of ``/Actor/Rig/Eyes``' children, each ``size`` x ``size / 2``); ``mean.exr``, the
  neutral's; ``pca_<i>.exr``, the components four to an RGBA image (half float);
- ``layers/eyes.usda``: ``/Actor/Eyes/AO``, a FaceRigPCABasis of channel ``eyes`` with every shape's weights,
  the joints that drive it (the ``joints_per_eye`` joints nearest each eye's rim) and the linear map from their
  Y offsets to its weights (``driverJoints``, ``driverMatrix``).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from facerig_usd.actor import EYES, RIG_EYES, SKELETON, EyeSphere, read_eyes, read_rig
from facerig_usd.errors import FaceRigError
from facerig_usd.driven import DrivenBasis, rig_shapes, author_driven_basis, shape_joint_offsets, write_basis_files
from facerig_usd.eyes.occlusion import driver_joints, eye_occlusion
from facerig_usd.maps.occlusion import Occluder
from facerig_usd.progress import Progress, quiet
from facerig_usd.pipeline import part_inputs
from facerig_usd.stage import actor_lock, is_current, open_actor, replace_folder, write_layer

__all__ = ["EyeSettings", "EYES", "EYE_AO", "EyeSphere", "read_eyes", "make_eyes", "eyes_folder"]

EYE_AO = f"{EYES}/AO"


@dataclass(frozen=True)
class EyeSettings:
    """Lat-long width per eye (the height is half), rays per texel, components kept (the talk keeps 12 for
    every map), joints per eye that drive the AO."""

    size: int = 128
    rays: int = 64
    components: int = 12
    joints_per_eye: int = 6

    def as_dict(self) -> dict:
        return asdict(self)


def eyes_folder(actor_dir: Path) -> Path:
    return Path(actor_dir) / "textures" / "eyes"


def make_eyes(actor_dir: Path | str, settings: EyeSettings | None = None, *, force: bool = False,
              progress: Progress | None = None) -> dict:
    """Bake, compress and rig the actor's eye AO; returns what was made (``skipped`` when it is current)."""
    actor_dir = Path(actor_dir).resolve()
    settings = settings or EyeSettings()
    if settings.size < 8 or settings.size % 2:
        raise FaceRigError(f"--size must be an even number of texels, at least 8, not {settings.size}")
    progress = progress or quiet()
    parameters = {"settings": settings.as_dict()}
    if not force and is_current(actor_dir, "eyes", parameters=parameters, inputs=part_inputs(actor_dir, "eyes")):
        return {"actor": str(actor_dir), "skipped": True, "layer": "layers/eyes.usda"}
    stage = open_actor(actor_dir, load_payloads=False)
    eyes = read_eyes(stage)
    if not eyes:
        raise FaceRigError(f"{RIG_EYES}: the rig has no eyes (give the session's rig.eyes, then `facerig ingest`)")
    aligned, shapes = rig_shapes(stage, actor_dir)
    neutral = shapes[0]
    rig = read_rig(stage)
    joints, rest, offsets = shape_joint_offsets(stage, shapes, neutral)
    chosen = [driver_joints(rest, eye.centre, eye.radius, settings.joints_per_eye) for eye in eyes]
    missing = [eye.name for eye, ids in zip(eyes, chosen) if not len(ids)]
    if missing:
        raise FaceRigError(f"{RIG_EYES}/{missing[0]}: no joint of {SKELETON} lies within two radii of the eye; "
                           "its AO has nothing to be driven by (give the rig joint sites on the eyelids)")
    drivers = np.concatenate(chosen)
    width, height = settings.size, settings.size // 2

    maps = np.zeros((len(shapes), height, width * len(eyes)), np.float32)
    progress.item("eye AO", len(shapes), f"{len(eyes)} eyes, {width} x {height} texels each")
    for s, name in enumerate(shapes):
        occluder = Occluder(aligned[name], rig.triangles)
        for e, eye in enumerate(eyes):
            maps[s, :, e * width:(e + 1) * width] = eye_occlusion(occluder, eye.centre, eye.radius, width, height,
                                                                  rays=settings.rays)
        progress.step("eye AO", name)
    progress.finish("eye AO", f"{len(shapes)} shapes")

    basis = DrivenBasis(shapes, maps, offsets[:, drivers, 1], settings.components, [joints[j] for j in drivers])

    def write_stage_layer() -> Path:
        with write_layer(actor_dir, "eyes", parameters=parameters, inputs=part_inputs(actor_dir, "eyes")) as out:
            author_driven_basis(out, EYE_AO, "eyes", "latlong", "../textures/eyes", basis)
        return actor_dir / "layers" / "eyes.usda"

    with actor_lock(actor_dir):
        layer = replace_folder(eyes_folder(actor_dir), lambda fresh: write_basis_files(fresh, basis),
                               write_stage_layer)
    return {"actor": str(actor_dir), "skipped": False, "layer": str(layer.relative_to(actor_dir)),
            "eyes": [e.name for e in eyes], **basis.summary()}
