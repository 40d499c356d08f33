"""``facerig edit neutral``: a sculpted neutral, and every expression carried onto it.

The sculpt (an OBJ, PLY or USD mesh with the rig's topology, in the actor's units) is kept in the actor as
``edits/neutral.usdc``; ``layers/edit.usda``, stronger than the shapes layer, puts it on the rig mesh and rewrites
every blendshape by deformation transfer (:mod:`facerig_usd.edit.transfer`): the offsets, normal offsets and
joint offsets, and the skeleton's rest pose at the sculpted joints. The scans and the alignment layers do not
change; what reads the shapes (the regional split, the eyes' and teeth's AO, the solve, the render) is stale and
``facerig build`` redoes it, and redoes the transfer itself when the shapes under it change (a new alignment).
"""
from __future__ import annotations

import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from pxr import Usd, UsdGeom

from facerig_usd.actor import RIG_MESH, mm_per_unit, read_rig, read_shapes, set_mesh
from facerig_usd.errors import FaceRigError
from facerig_usd.pipeline import part_inputs
from facerig_usd.progress import Progress, quiet
from facerig_usd.stage import (EDIT_SCULPT, file_sha256, is_current, open_actor, read_layer_fresh, remove_layers,
                               topology_sha256, write_asset_layer, write_layer)

__all__ = ["EditSettings", "edit_neutral", "transfer_edit", "remove_edit", "read_sculpt"]

SCULPT_PRIM = "/Sculpt"


@dataclass(frozen=True)
class EditSettings:
    """How the expressions follow an edited neutral."""

    frames: str = "global"
    """The frames each expression's deformation is carried in: ``global`` (the edit's rigid motion: a local
    sculpt leaves a jaw's rotation as it was) or ``local`` (each triangle's own rotation under the edit);
    benchmarks/bench_edit.py measures both."""
    anchor_mm: float = 0.01
    """Vertices no expression moves further than this (mm) are held where the neutral's edit puts them."""

    def as_dict(self) -> dict:
        return asdict(self)


def _mesh_from_usd(path: Path, prim_path: str | None, point_count: int
                   ) -> tuple[np.ndarray, np.ndarray, float | None]:
    stage = Usd.Stage.Open(str(path))
    if stage is None:
        raise FaceRigError(f"{path}: not a readable USD file")
    meshes = [p for p in stage.Traverse() if p.IsA(UsdGeom.Mesh)]
    if prim_path is not None:
        prim = stage.GetPrimAtPath(prim_path)
        if not prim or not prim.IsA(UsdGeom.Mesh):
            raise FaceRigError(f"{path}: no mesh at {prim_path} (its meshes: "
                               f"{', '.join(str(m.GetPath()) for m in meshes) or 'none'})")
    else:
        same = [m for m in meshes if len(UsdGeom.Mesh(m).GetPointsAttr().Get() or []) == point_count]
        named = [m for m in same if str(m.GetPath()) == RIG_MESH]
        if len(named) == 1 or len(same) == 1:
            prim = (named or same)[0]
        else:
            raise FaceRigError(f"{path}: {len(same)} meshes have the rig's {point_count} points; name one with "
                               f"--prim ({', '.join(str(m.GetPath()) for m in same) or 'none'})")
    from facerig_usd.actor import triangulate

    mesh = UsdGeom.Mesh(prim)
    points = np.asarray(mesh.GetPointsAttr().Get() or [], np.float64)
    counts = np.asarray(mesh.GetFaceVertexCountsAttr().Get() or [], np.int64)
    indices = np.asarray(mesh.GetFaceVertexIndicesAttr().Get() or [], np.int64)
    if counts.sum() != len(indices):
        raise FaceRigError(f"{path}: {prim.GetPath()}'s faceVertexCounts do not add up to its faceVertexIndices")
    meters = UsdGeom.GetStageMetersPerUnit(stage) if stage.HasAuthoredMetadata("metersPerUnit") else None
    transform = UsdGeom.Xformable(prim).ComputeLocalToWorldTransform(Usd.TimeCode.Default())
    matrix = np.asarray(transform, np.float64)
    points = points @ matrix[:3, :3] + matrix[3, :3]
    return points, triangulate(counts, indices), meters


def read_sculpt(path: Path | str, rig_points: np.ndarray, rig_triangles: np.ndarray, *, prim: str | None = None,
                scale: float = 1.0, meters_per_unit: float = 0.001) -> np.ndarray:
    """The sculpted neutral's points (V, 3) in the actor's units, from an OBJ, PLY or USD mesh that has the rig's
    vertices in the rig's order and its faces; FaceRigError naming the file and what differs."""
    from facerig_usd.files import regular_file
    from facerig_usd.geometry.mesh import read_mesh

    path = regular_file(path, "sculpted neutral")
    count = len(rig_points)
    if path.suffix.lower() in (".usd", ".usda", ".usdc", ".usdz"):
        points, triangles, file_meters = _mesh_from_usd(path, prim, count)
        if file_meters and scale == 1.0:
            scale = file_meters / meters_per_unit
    else:
        mesh = read_mesh(path)
        points, triangles = mesh.points, mesh.triangles
    points = points * scale
    if len(points) != count:
        raise FaceRigError(f"{path}: {len(points)} points, the rig has {count}: a sculpt of the neutral keeps the "
                           "rig's vertices (export it without welding, splitting or triangulating them away)")
    if triangles.shape != rig_triangles.shape or not np.array_equal(triangles, rig_triangles):
        if triangles.shape == rig_triangles.shape:
            first = int(np.flatnonzero((triangles != rig_triangles).any(1))[0])
            where = f"triangle {first} is {triangles[first].tolist()}, the rig's {rig_triangles[first].tolist()}"
        else:
            where = f"{len(triangles)} triangles, the rig has {len(rig_triangles)}"
        raise FaceRigError(f"{path}: its faces are not the rig's ({where}); a sculpt keeps the rig's topology")
    if not np.isfinite(points).all():
        raise FaceRigError(f"{path}: point {int(np.flatnonzero(~np.isfinite(points).all(1))[0])} is not finite")
    size = np.ptp(points, axis=0).max() / max(np.ptp(rig_points, axis=0).max(), 1e-12)
    if not 0.5 < size < 2.0:
        raise FaceRigError(f"{path}: the mesh is {size:.4g} times the rig's size: it is in other units than the "
                           f"actor (metersPerUnit {meters_per_unit:g}); export it in the actor's units or pass "
                           f"--scale {1 / size:.4g}")
    return points


def _read_stored_sculpt(actor_dir: Path) -> np.ndarray:
    stage = Usd.Stage.Open(str(actor_dir / EDIT_SCULPT))
    prim = stage.GetPrimAtPath(SCULPT_PRIM) if stage else None
    if not prim:
        raise FaceRigError(f"{actor_dir / EDIT_SCULPT}: no sculpted neutral at {SCULPT_PRIM} (run facerig edit "
                           "neutral)")
    return np.asarray(UsdGeom.Mesh(prim).GetPointsAttr().Get(), np.float64)


def _unedited_shapes(actor_dir: Path) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """The neutral and the blendshapes as the shapes layer wrote them (under any edit)."""
    layer = read_layer_fresh(actor_dir / "layers" / "shapes.usda")
    if layer is None:
        raise FaceRigError(f"{actor_dir}: no shapes layer (run facerig align, or facerig build)")
    return read_shapes(Usd.Stage.Open(layer))


def edit_neutral(actor_dir: Path | str, mesh: Path | str, settings: EditSettings | None = None, *,
                 prim: str | None = None, scale: float = 1.0, progress: Progress | None = None) -> dict:
    """Keep ``mesh`` as the actor's sculpted neutral and carry every expression onto it (:func:`transfer_edit`)."""
    actor_dir = Path(actor_dir).resolve()
    stage = open_actor(actor_dir, load_payloads=False)
    rig = read_rig(stage)
    meters = mm_per_unit(stage) / 1000.0
    points = read_sculpt(mesh, rig.points, rig.triangles, prim=prim, scale=scale, meters_per_unit=meters)
    mesh = Path(mesh).resolve()
    recorded = {"source": mesh.name, "sourceSha256": file_sha256(mesh), "scale": scale,
                "rigTopology": topology_sha256(len(rig.points), rig.triangles)}
    with write_asset_layer(actor_dir, EDIT_SCULPT, parameters=recorded, inputs={}) as out:
        sculpt = UsdGeom.Mesh.Define(out, SCULPT_PRIM)
        set_mesh(sculpt, points, rig.triangles)
        out.SetDefaultPrim(sculpt.GetPrim())
    return transfer_edit(actor_dir, settings, force=True, progress=progress)


def transfer_edit(actor_dir: Path | str, settings: EditSettings | None = None, *, force: bool = False,
                  progress: Progress | None = None) -> dict:
    """Write ``layers/edit.usda`` from the stored sculpt and the shapes layer: the rig mesh at the sculpt, every
    blendshape carried onto it. Skipped when current (unless ``force``). Returns what it did, with figures."""
    from facerig_usd.align.shapes import author_shapes
    from facerig_usd.edit.transfer import DeformationTransfer, naive_transfer

    actor_dir = Path(actor_dir).resolve()
    settings = settings or EditSettings()
    progress = progress or quiet()
    if not (actor_dir / EDIT_SCULPT).is_file():
        raise FaceRigError(f"{actor_dir}: no sculpted neutral ({EDIT_SCULPT}); give one with facerig edit neutral")
    parameters = {"settings": settings.as_dict()}
    inputs = part_inputs(actor_dir, "edit")
    if not force and is_current(actor_dir, "edit", parameters=parameters, inputs=inputs):
        return {"actor": str(actor_dir), "skipped": True, "layer": "layers/edit.usda"}
    started = time.perf_counter()
    stage = open_actor(actor_dir, load_payloads=False)
    rig = read_rig(stage)
    unit_mm = mm_per_unit(stage)
    base, shapes = _unedited_shapes(actor_dir)
    sculpt = _read_stored_sculpt(actor_dir)
    if len(sculpt) != len(base):
        raise FaceRigError(f"{actor_dir / EDIT_SCULPT}: {len(sculpt)} points, the rig's neutral has {len(base)} (the "
                           "rig changed since the sculpt: sculpt it again)")
    names = sorted(shapes)
    stillness = np.max([np.linalg.norm(shapes[n] - base, axis=1) for n in names], axis=0) if names else \
        np.zeros(len(base))
    transfer = DeformationTransfer(base, sculpt, rig.triangles, stillness=stillness,
                                   anchor=settings.anchor_mm / unit_mm, frames=settings.frames)
    edited, differs = {}, []
    for name in names:
        progress.item(name, 1, "transfer")
        edited[name] = transfer.transfer(shapes[name])
        differs.append(float(np.linalg.norm(edited[name] - naive_transfer(base, shapes[name], sculpt), axis=1)
                             .max() * unit_mm))
        progress.finish(name, f"{differs[-1]:.2f} mm from the edit added to it")
    with write_layer(actor_dir, "edit", parameters=parameters, inputs=inputs) as out:
        author_shapes(out, rig, sculpt, edited)
    moved = np.linalg.norm(sculpt - base, axis=1) * unit_mm
    return {"actor": str(actor_dir), "skipped": False, "layer": "layers/edit.usda", "shapes": len(names),
            "edit_max_mm": float(moved.max()), "edited_vertices": int((moved > 0.01).sum()),
            "held_vertices": int(len(transfer.held)), "largest_change_from_naive_mm": max(differs, default=0.0),
            "seconds": time.perf_counter() - started}


def remove_edit(actor_dir: Path | str) -> bool:
    """Take the edit out of the actor (its layer and the stored sculpt); False when it had none."""
    actor_dir = Path(actor_dir).resolve()
    had = (actor_dir / EDIT_SCULPT).is_file() or (actor_dir / "layers" / "edit.usda").is_file()
    if (actor_dir / "layers" / "edit.usda").is_file():
        remove_layers(actor_dir, ["layers/edit.usda"])
    (actor_dir / EDIT_SCULPT).unlink(missing_ok=True)
    folder = (actor_dir / EDIT_SCULPT).parent
    if folder.is_dir() and not any(folder.iterdir()):
        folder.rmdir()
    return had
