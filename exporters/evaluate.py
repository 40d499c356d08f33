"""A skinned mesh's points at a time code as OpenUSD's UsdSkel evaluates them (blendshapes through
``BlendShapeQuery``, then linear blend skinning through ``SkinningQuery``, then the skeleton's world
transform): the truth every exporter's round trip is measured against."""
from __future__ import annotations

import numpy as np
from pxr import Usd, UsdGeom, UsdSkel, Vt

from facerig_usd.errors import FaceRigError

__all__ = ["usdskel_points"]


def usdskel_points(stage: Usd.Stage, mesh_path: str, time: float) -> np.ndarray:
    """(V, 3) world-space points of the skinned mesh at ``mesh_path`` at time code ``time``."""
    mesh = stage.GetPrimAtPath(mesh_path)
    if not mesh or not mesh.IsA(UsdGeom.Mesh):
        raise FaceRigError(f"{stage.GetRootLayer().identifier}: no mesh at {mesh_path}")
    root = UsdSkel.Root.Find(mesh)
    if not root:
        raise FaceRigError(f"{mesh_path}: not under a SkelRoot")
    cache = UsdSkel.Cache()
    cache.Populate(root, Usd.PrimDefaultPredicate)
    skinning = cache.GetSkinningQuery(mesh)
    binding = UsdSkel.BindingAPI(mesh)
    skeleton = binding.GetInheritedSkeleton()
    skel_query = cache.GetSkelQuery(skeleton)
    points = UsdGeom.Mesh(mesh).GetPointsAttr().Get(time)
    points = Vt.Vec3fArray(points)
    animation = skel_query.GetAnimQuery()
    if animation and skinning.HasBlendShapes():
        weights = animation.ComputeBlendShapeWeights(time)
        mapper = skinning.GetBlendShapeMapper()
        if mapper is not None and not mapper.IsNull():
            weights = mapper.Remap(weights)
        blend = UsdSkel.BlendShapeQuery(binding)
        sub_weights, shape_index, sub_index = blend.ComputeSubShapeWeights(weights)
        blend.ComputeDeformedPoints(sub_weights, shape_index, sub_index, blend.ComputeBlendShapePointIndices(),
                                    blend.ComputeSubShapePointOffsets(), points)
    xforms = skel_query.ComputeSkinningTransforms(time)
    if not skinning.ComputeSkinnedPoints(xforms, points, time):
        raise FaceRigError(f"{mesh_path}: UsdSkel could not skin the mesh at time {time:g}")
    world = np.asarray(UsdGeom.Xformable(skeleton.GetPrim()).ComputeLocalToWorldTransform(time), np.float64)
    out = np.asarray(points, np.float64)
    return out @ world[:3, :3] + world[3, :3]
