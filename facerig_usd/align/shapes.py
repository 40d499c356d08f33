"""``layers/shapes.usda``, written by ``facerig align`` once the neutral is aligned: the automatic joint rig
(a Skeleton with a joint at every marker and joint site), a sparse UsdSkel BlendShape per expression (offsets
and normal offsets from the aligned neutral) bound to the rig mesh, and each shape's joint offsets
(FaceRigShapeJointsAPI), which the mocap solve reads."""
from __future__ import annotations

from pathlib import Path

import numpy as np
from pxr import Gf, Sdf, Usd, UsdSkel, Vt

from facerig_usd.actor import RIG_MESH, SKELETON, RigData
from facerig_usd.geometry.mesh import vertex_normals
from facerig_usd.pipeline import part_inputs
from facerig_usd.stage import write_layer

__all__ = ["write_shapes", "author_shapes", "SHAPE_OFFSET_EPSILON"]

SHAPE_OFFSET_EPSILON = 1e-3
"""Offsets below this (stage units) are left out of a sparse blendshape."""


def write_shapes(actor_dir: Path, rig: RigData, aligned: dict[str, np.ndarray], neutral: str,
                 parameters: dict, observed: dict[str, np.ndarray] | None = None) -> list[str]:
    """Write the shapes layer from every aligned shape; returns the blendshape names. ``observed``: per scan,
    how far it showed each joint (:func:`facerig_usd.actor.observed_joints`); a shape's joint confidence is the
    lower of its scan's and the neutral's."""
    observed = observed or {}
    confidence = {name: np.minimum(observed[name], observed[neutral]) for name in aligned
                  if name != neutral and name in observed and neutral in observed}
    with write_layer(actor_dir, "shapes", parameters=parameters, inputs=part_inputs(actor_dir, "shapes")) as out:
        return author_shapes(out, rig, aligned[neutral], {n: p for n, p in aligned.items() if n != neutral},
                             confidence)


def author_shapes(out: Usd.Stage, rig: RigData, base: np.ndarray, shapes: dict[str, np.ndarray],
                  confidence: dict[str, np.ndarray] | None = None) -> list[str]:
    """Author the joint rig on ``base`` (the neutral: the rig mesh's points and the joints' rest positions) and a
    sparse blendshape per shape (``shapes``: name to points) with its normal and joint offsets; ``confidence``:
    per shape, the joint confidences (left unauthored where not given). Returns the blendshape names, sorted."""
    joint_names = ["head"] + [f"head/{n}" for n in rig.site_names + rig.joint_names]
    joint_vertices = np.concatenate([rig.sites, rig.joint_vertices]).astype(np.int64)
    base_normals = vertex_normals(base, rig.triangles)
    confidence = confidence or {}
    names = []
    skeleton = UsdSkel.Skeleton.Define(out, SKELETON)
    skeleton.GetJointsAttr().Set(joint_names)
    rest = [Gf.Matrix4d(1.0)] + [Gf.Matrix4d(1.0).SetTranslate(Gf.Vec3d(*map(float, base[v])))
                                 for v in joint_vertices]
    # bind (world) and rest (parent-local) transforms: joints hang off the root at the origin
    skeleton.GetBindTransformsAttr().Set(Vt.Matrix4dArray(rest))
    skeleton.GetRestTransformsAttr().Set(Vt.Matrix4dArray(rest))
    head = out.OverridePrim(RIG_MESH)
    # an over in this layer has no type of its own to take the attribute's type from
    head.CreateAttribute("points", Sdf.ValueTypeNames.Point3fArray).Set(
        Vt.Vec3fArray.FromNumpy(base.astype(np.float32)))
    binding = UsdSkel.BindingAPI.Apply(head)
    binding.CreateSkeletonRel().SetTargets([skeleton.GetPath()])
    binding.CreateJointIndicesPrimvar(True, 1).Set([0])
    binding.CreateJointWeightsPrimvar(True, 1).Set([1.0])
    targets = []
    for name, points in sorted(shapes.items()):
        offsets = points - base
        moved = np.flatnonzero(np.linalg.norm(offsets, axis=1) > SHAPE_OFFSET_EPSILON)
        shape = UsdSkel.BlendShape.Define(out, f"{RIG_MESH}/{name}")
        shape.GetOffsetsAttr().Set(Vt.Vec3fArray.FromNumpy(offsets[moved].astype(np.float32)))
        shape.GetPointIndicesAttr().Set(Vt.IntArray.FromNumpy(moved.astype(np.int32)))
        normal_offsets = vertex_normals(points, rig.triangles) - base_normals
        shape.GetNormalOffsetsAttr().Set(Vt.Vec3fArray.FromNumpy(normal_offsets[moved].astype(np.float32)))
        shape.GetPrim().ApplyAPI("FaceRigShapeJointsAPI")
        joint_offsets = np.vstack([np.zeros((1, 3)), offsets[joint_vertices]]).astype(np.float32)
        shape.GetPrim().GetAttribute("faceRig:shape:jointOffsets").Set(Vt.Vec3fArray.FromNumpy(joint_offsets))
        if name in confidence:
            shape.GetPrim().GetAttribute("faceRig:shape:jointConfidence").Set(
                Vt.FloatArray.FromNumpy(np.asarray(confidence[name], np.float32)))
        names.append(name)
        targets.append(shape.GetPath())
    binding.CreateBlendShapesAttr().Set(names)
    binding.CreateBlendShapeTargetsRel().SetTargets(targets)
    return names
