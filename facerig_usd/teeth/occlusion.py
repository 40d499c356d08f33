"""Teeth occlusion on numpy arrays, as the talk's "Teeth" slides do it: "AO based on light source in front",
"Compress all 70 maps with PCA", "Drive with Y of mouth joints".

- :func:`frontal_occlusion`: per point of the teeth, the fraction of the light of a disc source in front of the
  face (a cone of directions about ``front``) that reaches it past the lips, the other row and the teeth
  themselves: the cosine-weighted unoccluded part of the cone over the cosine-weighted whole, by rays
  (Embree through trimesh, as every occlusion here).
- :func:`mouth_joints`: the joints nearest the front of the teeth, whose Y offsets drive the PCA weights
  (:mod:`facerig_usd.driven`).
- :func:`jaw_points`: the lower teeth at a blend of the shapes' jaw motions, the way blendshapes blend.
"""
from __future__ import annotations

import numpy as np

from facerig_usd.maps.occlusion import Occluder

__all__ = ["cone_directions", "frontal_occlusion", "mouth_joints", "jaw_points", "apply_rigid"]


def cone_directions(count: int, half_angle_degrees: float) -> np.ndarray:
    """(count, 3) unit directions spread evenly over the solid angle of a cone about +z (a Fibonacci spiral on
    the spherical cap: cos(theta) uniform in [cos(half angle), 1])."""
    i = np.arange(count) + 0.5
    cos_theta = 1.0 - (1.0 - np.cos(np.radians(half_angle_degrees))) * i / count
    sin_theta = np.sqrt(np.maximum(0.0, 1.0 - cos_theta ** 2))
    phi = i * np.pi * (3.0 - np.sqrt(5.0))
    return np.column_stack([sin_theta * np.cos(phi), sin_theta * np.sin(phi), cos_theta])


def _rotation_to(axis: np.ndarray) -> np.ndarray:
    """A rotation taking +z to the unit ``axis``."""
    z = np.asarray(axis, np.float64) / np.linalg.norm(axis)
    helper = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    return np.column_stack([x, np.cross(z, x), z])


def frontal_occlusion(occluder: Occluder, points: np.ndarray, normals: np.ndarray, front: np.ndarray, *,
                      cone_degrees: float = 30.0, rays: int = 64, max_distance: float = 200.0,
                      seed: int = 0) -> np.ndarray:
    """(N,) in [0, 1]: how much of a disc light in front (the directions within ``cone_degrees`` of ``front``)
    reaches each point with unit ``normals``, relative to what would reach it with nothing in the way:
    sum over the cone of V(w) max(n.w, 0) over the sum of max(n.w, 0). A point facing away from the whole cone
    gets 0 (no frontal light reaches it). The pattern is turned about ``front`` at random per point (noise,
    not bands)."""
    points = np.asarray(points, np.float64)
    normals = np.asarray(normals, np.float64)
    pattern = cone_directions(rays, cone_degrees) @ _rotation_to(front).T            # (R, 3) about front
    axis = np.asarray(front, np.float64) / np.linalg.norm(front)
    angle = np.random.default_rng(seed).uniform(0.0, 2.0 * np.pi, len(points))
    # Rodrigues: each point's copy of the pattern turned by its angle about the cone's axis
    c, s = np.cos(angle)[:, None, None], np.sin(angle)[:, None, None]
    along = (pattern @ axis)[None, :, None] * axis
    directions = (pattern[None] * c + np.cross(axis, pattern)[None] * s + along * (1.0 - c))
    cosine = np.maximum(np.einsum("nrk,nk->nr", directions, normals), 0.0)
    out = np.zeros(len(points))
    facing = cosine.sum(1) > 1e-9
    if facing.any():
        lit = cosine[facing] > 0
        rows, cols = np.nonzero(lit)
        hit = occluder.hit_within(points[facing][rows], directions[facing][rows, cols], max_distance)
        reach = np.zeros(lit.shape)
        reach[rows, cols] = ~hit
        out[facing] = (reach * cosine[facing]).sum(1) / cosine[facing].sum(1)
    return out


def mouth_joints(joint_rest: np.ndarray, teeth_points: np.ndarray, front: np.ndarray, count: int,
                 reach: float) -> np.ndarray:
    """The ``count`` joints nearest the front of the teeth (the points in the foremost tenth along ``front``:
    the incisors, which the lips cover and uncover), among those within ``reach`` of them."""
    teeth_points = np.asarray(teeth_points, np.float64)
    axis = np.asarray(front, np.float64) / np.linalg.norm(front)
    depth = teeth_points @ axis
    incisors = teeth_points[depth >= depth.max() - 0.1 * (depth.max() - depth.min())]
    distance = np.min(np.linalg.norm(np.asarray(joint_rest, np.float64)[:, None] - incisors[None], axis=2), axis=1)
    near = np.flatnonzero(distance < reach)
    return near[np.argsort(distance[near], kind="stable")[:count]]


def apply_rigid(matrix: np.ndarray, points: np.ndarray) -> np.ndarray:
    """``points`` (N, 3) moved by a 4 x 4 rigid motion acting on column vectors."""
    matrix = np.asarray(matrix, np.float64)
    return np.asarray(points, np.float64) @ matrix[:3, :3].T + matrix[:3, 3]


def jaw_points(rest: np.ndarray, transforms: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """The lower teeth at shape ``weights`` (S,): the rest points plus each shape's jaw offset (its (S, 4, 4)
    motion of the rest points, minus them) times its weight, as blendshapes add; a weight of one on one shape
    gives that shape's motion exactly."""
    rest = np.asarray(rest, np.float64)
    out = rest.copy()
    for matrix, weight in zip(np.asarray(transforms, np.float64), np.asarray(weights, np.float64)):
        if weight:
            out += weight * (apply_rigid(matrix, rest) - rest)
    return out
