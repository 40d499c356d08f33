"""``facerig teeth ACTOR``: the adapter between the actor stage and :mod:`facerig_usd.teeth.occlusion`.

It reads the rig's teeth (``/Actor/Rig/Teeth/*``, FaceRigTeethAPI: the rows ingest read from ``rig.teeth``),
every aligned shape (``facerig align``) with its joint offsets (FaceRigShapeJointsAPI), each scan's jaw
(``faceRig:scan:lowerTeethTransform``, which moves the lower row) and the skeleton's rest pose, and writes
``layers/teeth.usda``: ``/Actor/Teeth/AO``, a FaceRigPCABasis of channel ``teeth`` stored per vertex of the
rows (their UVs are free to overlap, as mirrored teeth layouts do), with every shape's weights, the joints that
drive it (the ``joints`` nearest the incisors: the lips') and the linear map from their Y offsets to its weights.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from pxr import Usd, UsdGeom

from facerig_usd.actor import CAPTURE, TEETH, RIG_TEETH, SKELETON, read_rig
from facerig_usd.driven import DrivenBasis, rig_shapes, author_vertex_basis, shape_joint_offsets
from facerig_usd.errors import FaceRigError
from facerig_usd.geometry.mesh import concatenate_meshes, vertex_normals
from facerig_usd.maps.occlusion import Occluder
from facerig_usd.progress import Progress, quiet
from facerig_usd.pipeline import part_inputs
from facerig_usd.stage import actor_lock, is_current, open_actor, write_layer
from facerig_usd.teeth.occlusion import apply_rigid, frontal_occlusion, mouth_joints

__all__ = ["TeethSettings", "TEETH", "TEETH_AO", "TeethRow", "read_teeth", "jaw_transforms", "make_teeth"]

TEETH_AO = f"{TEETH}/AO"


@dataclass(frozen=True)
class TeethSettings:
    """Rays per vertex, the frontal light's half angle in degrees and the direction the face looks (the rig's
    frame: +z, as the cameras and lights are placed), components kept (the talk keeps 12 for every map), joints
    that drive the AO and how far from the incisors (stage units) they may be."""

    rays: int = 64
    cone_degrees: float = 30.0
    front: tuple[float, float, float] = (0.0, 0.0, 1.0)
    components: int = 12
    joints: int = 8
    reach: float = 30.0

    def as_dict(self) -> dict:
        return asdict(self)


@dataclass
class TeethRow:
    path: str
    row: str            # "upper" or "lower"
    points: np.ndarray
    triangles: np.ndarray


def read_teeth(stage: Usd.Stage) -> list[TeethRow]:
    """The rig's rows of teeth, in the order of ``/Actor/Rig/Teeth``' children; empty when the rig has none."""
    group = stage.GetPrimAtPath(RIG_TEETH)
    out = []
    for prim in (group.GetChildren() if group else []):
        if not prim.HasAPI("FaceRigTeethAPI"):
            continue
        mesh = UsdGeom.Mesh(prim)
        counts = np.asarray(mesh.GetFaceVertexCountsAttr().Get(), np.int64)
        if len(counts) and (counts != 3).any():
            raise FaceRigError(f"{prim.GetPath()}: a teeth mesh must be triangles (as ingest writes it)")
        out.append(TeethRow(str(prim.GetPath()), str(prim.GetAttribute("faceRig:teeth:row").Get()),
                            np.asarray(mesh.GetPointsAttr().Get(), np.float64),
                            np.asarray(mesh.GetFaceVertexIndicesAttr().Get(), np.int64).reshape(-1, 3)))
    return out


def jaw_transforms(stage: Usd.Stage, shapes: list[str]) -> tuple[np.ndarray, list[str]]:
    """(S, 4, 4) every shape's jaw (its scan's lowerTeethTransform, as a matrix acting on column vectors) and the
    shapes whose scan gave none (identity: the jaw at rest)."""
    out = np.repeat(np.eye(4)[None], len(shapes), axis=0)
    missing = []
    for s, name in enumerate(shapes):
        attr = stage.GetPrimAtPath(f"{CAPTURE}/{name}").GetAttribute("faceRig:scan:lowerTeethTransform")
        if attr and attr.HasAuthoredValue():
            out[s] = np.asarray(attr.Get(), np.float64).T
        else:
            missing.append(name)
    return out, missing


def make_teeth(actor_dir: Path | str, settings: TeethSettings | None = None, *, force: bool = False,
               progress: Progress | None = None) -> dict:
    """Bake, compress and rig the actor's teeth AO; returns what was made (``skipped`` when it is current)."""
    actor_dir = Path(actor_dir).resolve()
    settings = settings or TeethSettings()
    if settings.rays < 1 or not 0.0 < settings.cone_degrees <= 90.0:
        raise FaceRigError(f"--rays must be at least 1 and --cone-degrees in (0, 90], not {settings.rays} and "
                           f"{settings.cone_degrees:g}")
    if not np.linalg.norm(settings.front) > 0:
        raise FaceRigError("--front must be a nonzero direction")
    progress = progress or quiet()
    parameters = {"settings": settings.as_dict()}
    if not force and is_current(actor_dir, "teeth", parameters=parameters, inputs=part_inputs(actor_dir, "teeth")):
        return {"actor": str(actor_dir), "skipped": True, "layer": "layers/teeth.usda"}
    stage = open_actor(actor_dir, load_payloads=False)
    rows = read_teeth(stage)
    if not rows:
        raise FaceRigError(f"{RIG_TEETH}: the rig has no teeth (give the session's rig.teeth, then "
                           "`facerig ingest`)")
    aligned, shapes = rig_shapes(stage, actor_dir)
    neutral = shapes[0]
    rig = read_rig(stage)
    joints, rest, offsets = shape_joint_offsets(stage, shapes, neutral)
    all_teeth = np.concatenate([r.points for r in rows])
    drivers = mouth_joints(rest, all_teeth, np.asarray(settings.front), settings.joints, settings.reach)
    if not len(drivers):
        raise FaceRigError(f"{RIG_TEETH}: no joint of {SKELETON} lies within {settings.reach:g} of the incisors; "
                           "the teeth's AO has nothing to be driven by (give the rig joint sites on the lips)")
    jaws, at_rest = jaw_transforms(stage, shapes)
    at_rest = [name for name in at_rest if name != neutral]    # the neutral's jaw is the rest pose

    maps = np.zeros((len(shapes), 1, len(all_teeth)), np.float32)
    progress.item("teeth AO", len(shapes), f"{len(all_teeth)} vertices, {settings.rays} rays each")
    for s, name in enumerate(shapes):
        placed = [apply_rigid(jaws[s], r.points) if r.row == "lower" else r.points for r in rows]
        meshes = [(aligned[name], rig.triangles)] + [(p, r.triangles) for p, r in zip(placed, rows)]
        occluder = Occluder(*concatenate_meshes(meshes))
        points = np.concatenate(placed)
        normals = np.concatenate([vertex_normals(p, r.triangles) for p, r in zip(placed, rows)])
        maps[s, 0] = frontal_occlusion(occluder, points, normals, np.asarray(settings.front),
                                       cone_degrees=settings.cone_degrees, rays=settings.rays)
        progress.step("teeth AO", name)
    progress.finish("teeth AO", f"{len(shapes)} shapes")
    basis = DrivenBasis(shapes, maps, offsets[:, drivers, 1], settings.components, [joints[j] for j in drivers],
                        stored=np.float32)
    with actor_lock(actor_dir):
        with write_layer(actor_dir, "teeth", parameters=parameters, inputs=part_inputs(actor_dir, "teeth")) as out:
            author_vertex_basis(out, TEETH_AO, "teeth", [r.path for r in rows], basis)
    return {"actor": str(actor_dir), "skipped": False, "layer": "layers/teeth.usda",
            "rows": [r.row for r in rows], "vertices": int(len(all_teeth)), "jaw_at_rest": at_rest,
            **basis.summary()}

