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
from pxr import Gf, Sdf, Usd, UsdGeom, UsdSkel, Vt

from facerig_usd.actor import RIG_EYES, RIG_MESH, SKELETON, neutral_scan_name, read_aligned, read_rig, scan_prims
from facerig_usd.errors import FaceRigError
from facerig_usd.eyes.occlusion import driver_joints, drive, eye_occlusion, eye_pca, fit_driver
from facerig_usd.files import read_image, write_image
from facerig_usd.maps.occlusion import Occluder
from facerig_usd.progress import Progress, quiet
from facerig_usd.stage import actor_lock, is_current, open_actor, replace_folder, write_layer

__all__ = ["EyeSettings", "EYES", "EYE_AO", "EyeSphere", "read_eyes", "read_eye_basis", "shape_joint_offsets",
           "make_eyes", "eyes_folder"]

EYES = "/Actor/Eyes"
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


@dataclass
class EyeSphere:
    name: str
    points: np.ndarray
    triangles: np.ndarray
    centre: np.ndarray
    radius: float


def eyes_folder(actor_dir: Path) -> Path:
    return Path(actor_dir) / "textures" / "eyes"


def read_eyes(stage: Usd.Stage) -> list[EyeSphere]:
    """The rig's eyeballs, in the order of ``/Actor/Rig/Eyes``' children; empty when the rig has none."""
    group = stage.GetPrimAtPath(RIG_EYES)
    out = []
    for prim in (group.GetChildren() if group else []):
        if not prim.HasAPI("FaceRigEyeAPI"):
            continue
        mesh = UsdGeom.Mesh(prim)
        points = np.asarray(mesh.GetPointsAttr().Get(), np.float64)
        counts = np.asarray(mesh.GetFaceVertexCountsAttr().Get(), np.int64)
        if len(counts) and (counts != 3).any():
            raise FaceRigError(f"{prim.GetPath()}: an eye mesh must be triangles (as ingest writes it)")
        triangles = np.asarray(mesh.GetFaceVertexIndicesAttr().Get(), np.int64).reshape(-1, 3)
        radius = float(prim.GetAttribute("faceRig:eye:radius").Get() or 0.0)
        if not radius > 0:
            raise FaceRigError(f"{prim.GetPath()}: faceRig:eye:radius must be positive, not {radius}")
        centre = np.asarray(prim.GetAttribute("faceRig:eye:center").Get(), np.float64)
        out.append(EyeSphere(prim.GetName(), points, triangles, centre, radius))
    return out


def shape_joint_offsets(stage: Usd.Stage, shapes: list[str], neutral: str) -> tuple[list[str], np.ndarray, np.ndarray]:
    """The skeleton's joints, their rest positions (J, 3) and every shape's joint offsets (S, J, 3)."""
    skeleton = UsdSkel.Skeleton(stage.GetPrimAtPath(SKELETON))
    if not skeleton:
        raise FaceRigError(f"{SKELETON}: no skeleton (run `facerig align`: it writes the joint rig)")
    joints = [str(j) for j in skeleton.GetJointsAttr().Get()]
    rest = np.array([np.asarray(m.ExtractTranslation()) for m in skeleton.GetRestTransformsAttr().Get()])
    offsets = np.zeros((len(shapes), len(joints), 3))
    for s, name in enumerate(shapes):
        if name == neutral:
            continue
        prim = stage.GetPrimAtPath(f"{RIG_MESH}/{name}")
        values = prim.GetAttribute("faceRig:shape:jointOffsets").Get() if prim else None
        if values is None or len(values) != len(joints):
            raise FaceRigError(f"{RIG_MESH}/{name}: blendshape '{name}' has no joint offsets for the skeleton's "
                               f"{len(joints)} joints (rerun `facerig align`)")
        offsets[s] = np.asarray(values, np.float64)
    return joints, rest, offsets


def read_eye_basis(prim: Usd.Prim) -> tuple[np.ndarray, np.ndarray]:
    """(H, W) mean and (K, H, W) components of the eyes' FaceRigPCABasis (EXR, four components an image), as
    :func:`make_eyes` writes them."""
    import OpenImageIO as oiio

    count = int(prim.GetAttribute("componentCount").Get() or 0)
    mean_asset = prim.GetAttribute("meanTexture").Get()
    mean = read_image(mean_asset.resolvedPath or mean_asset.path, f"{prim.GetPath()} meanTexture")[..., 0]
    components = np.zeros((count,) + mean.shape)
    for i, asset in enumerate(prim.GetAttribute("basisTextures").Get() or []):
        pixels = oiio.ImageBuf(asset.resolvedPath or asset.path).get_pixels(oiio.FLOAT)
        if pixels is None or pixels.ndim != 3 or pixels.shape[:2] != mean.shape:
            raise FaceRigError(f"{prim.GetPath()}: basis texture @{asset.path}@ is missing or not "
                               f"{mean.shape[1]}x{mean.shape[0]}")
        for c in range(min(4, count - 4 * i, pixels.shape[2])):
            components[4 * i + c] = pixels[..., c]
    return mean.astype(np.float64), components


def make_eyes(actor_dir: Path | str, settings: EyeSettings | None = None, *, force: bool = False,
              progress: Progress | None = None) -> dict:
    """Bake, compress and rig the actor's eye AO; returns what was made (``skipped`` when it is current)."""
    actor_dir = Path(actor_dir).resolve()
    settings = settings or EyeSettings()
    if settings.size < 8 or settings.size % 2:
        raise FaceRigError(f"--size must be an even number of texels, at least 8, not {settings.size}")
    progress = progress or quiet()
    parameters = {"settings": settings.as_dict()}
    if not force and is_current(actor_dir, "eyes", parameters=parameters):
        return {"actor": str(actor_dir), "skipped": True, "layer": "layers/eyes.usda"}
    stage = open_actor(actor_dir, load_payloads=False)
    eyes = read_eyes(stage)
    if not eyes:
        raise FaceRigError(f"{RIG_EYES}: the rig has no eyes (give the session's rig.eyes, then `facerig ingest`)")
    aligned = read_aligned(stage)
    neutral = neutral_scan_name(scan_prims(stage))
    if not aligned or neutral not in aligned:
        raise FaceRigError(f"{actor_dir}: no aligned neutral (run `facerig align` first)")
    shapes = [neutral] + sorted(n for n in aligned if n != neutral)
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

    mean, basis, weights, captured = eye_pca(maps.reshape(len(shapes), -1), 0, settings.components)
    matrix, ridge = fit_driver(offsets[:, drivers, 1], weights)
    driven = drive(matrix, offsets[:, drivers, 1])
    # the errors of what is stored: the mean and the components as the half-float EXRs hold them
    rebuilt = mean.astype(np.float16) + weights @ basis.astype(np.float16).astype(np.float64)
    shape_errors = np.sqrt(((rebuilt - maps.reshape(len(shapes), -1)) ** 2).mean(1))
    driven_errors = np.sqrt(((mean + driven @ basis - maps.reshape(len(shapes), -1)) ** 2).mean(1))
    held_out = _held_out_errors(maps.reshape(len(shapes), -1), offsets[:, drivers, 1], settings.components)

    def write_files(fresh: Path) -> None:
        (fresh / "shapes").mkdir()
        for s, name in enumerate(shapes):
            write_image(fresh / "shapes" / f"{name}.exr", maps[s][..., None], half=True, channel_names=["Y"])
        write_image(fresh / "mean.exr", mean.reshape(height, -1, 1).astype(np.float32), half=True,
                    channel_names=["Y"])
        for i in range(0, len(basis), 4):
            block = np.zeros((height, width * len(eyes), 4), np.float32)
            for c, component in enumerate(basis[i:i + 4]):
                block[..., c] = component.reshape(height, -1)
            write_image(fresh / f"pca_{i // 4}.exr", block, half=True)

    def write_stage_layer() -> Path:
        with write_layer(actor_dir, "eyes", parameters=parameters) as out:
            UsdGeom.Scope.Define(out, EYES)
            prim = out.DefinePrim(EYE_AO, "FaceRigPCABasis")
            count = len(basis)
            prim.GetAttribute("channel").Set("eyes")
            prim.GetAttribute("meanTexture").Set(Sdf.AssetPath("../textures/eyes/mean.exr"))
            prim.GetAttribute("basisTextures").Set(Sdf.AssetPathArray(
                [f"../textures/eyes/pca_{i}.exr" for i in range((count + 3) // 4)]))
            prim.GetAttribute("componentsPerTexture").Set(4)
            prim.GetAttribute("componentCount").Set(count)
            prim.GetAttribute("sampleChannels").Set(1)
            prim.GetAttribute("regionCount").Set(1)
            prim.GetAttribute("regionNames").Set(["latlong"])     # one region: the whole lat-long map
            prim.GetAttribute("regionComponentCounts").Set(Vt.IntArray([count]))
            prim.GetAttribute("quantizeScale").Set(Vt.FloatArray([1.0] * count))
            prim.GetAttribute("quantizeBias").Set(Vt.FloatArray([0.0] * count))
            prim.GetAttribute("encoding").Set("rgba16f")
            prim.GetAttribute("resolution").Set(Gf.Vec2i(width * len(eyes), height))
            prim.GetAttribute("capturedEnergy").Set(float(captured))
            prim.GetAttribute("shapeNames").Set(shapes)
            prim.GetAttribute("shapeWeights").Set(Vt.FloatArray.FromNumpy(weights.reshape(-1).astype(np.float32)))
            prim.GetAttribute("shapeErrors").Set(Vt.FloatArray.FromNumpy(shape_errors.astype(np.float32)))
            prim.GetAttribute("driverJoints").Set([joints[j] for j in drivers])
            prim.GetAttribute("driverMatrix").Set(Vt.FloatArray.FromNumpy(matrix.reshape(-1).astype(np.float32)))
        return actor_dir / "layers" / "eyes.usda"

    with actor_lock(actor_dir):
        layer = replace_folder(eyes_folder(actor_dir), write_files, write_stage_layer)
    return {"actor": str(actor_dir), "skipped": False, "layer": str(layer.relative_to(actor_dir)),
            "eyes": [e.name for e in eyes], "shapes": shapes, "components": int(len(basis)),
            "captured_energy": captured, "driver_joints": [joints[j] for j in drivers], "driver_ridge": ridge,
            "ao_mean": {name: float(maps[s].mean()) for s, name in enumerate(shapes)},
            "pca_rms": float(np.sqrt((shape_errors ** 2).mean())),
            "driven_rms": float(np.sqrt((driven_errors ** 2).mean())),
            "driven_rms_per_shape": dict(zip(shapes, map(float, driven_errors))),
            "held_out_rms_per_shape": dict(zip(shapes[1:], map(float, held_out))),
            "held_out_rms": float(np.sqrt((held_out ** 2).mean())) if len(held_out) else float("nan"),
            "unchanged_rms": float(np.sqrt(((maps[1:] - maps[0]) ** 2).mean())) if len(shapes) > 1 else 0.0}


def _held_out_errors(maps: np.ndarray, y_offsets: np.ndarray, components: int) -> np.ndarray:
    """(S - 1,) every shape but the neutral left out in turn: the RMS error of its AO as the PCA and driver
    fitted to the other shapes predict it from its joints alone (what a frame between the scans gets)."""
    errors = []
    for s in range(1, len(maps)):
        keep = np.flatnonzero(np.arange(len(maps)) != s)
        mean, basis, weights, _ = eye_pca(maps[keep], 0, components)
        matrix, _ = fit_driver(y_offsets[keep], weights)
        predicted = mean + drive(matrix, y_offsets[s]) @ basis
        errors.append(float(np.sqrt(((predicted - maps[s]) ** 2).mean())))
    return np.asarray(errors)
