"""Tangent frames and tangent-space normals in the MikkTSpace convention that DCCs and engines decode.

Frames follow Mikkelsen, "Simulation of Wrinkled Surfaces Revisited" (MSc thesis, 2008), whose MikkTSpace is
what Blender, Maya, Substance, Unity and Unreal use: each triangle's tangent from its UV derivatives, normalised
and accumulated per vertex (per vertex *and* UV *and* handedness where a seam or a mirror splits it) weighted
by the corner's angle, orthogonalised against the vertex normal (Gram-Schmidt), with the bitangent's sign kept
per corner; the shader rebuilds ``B = sign * cross(N, T)`` from the interpolated, unnormalised N and T and
decodes ``normalize(x T + y B + z N)``. :func:`bake_tangent_normals` inverts exactly that per texel, so what a
MikkTSpace shader decodes is the normal that was baked. (A maintained binding was looked for: ``pymikktspace``
does not build here, with Cython 3 or 2; this implementation is tested for the properties the convention
fixes.) Used by the maps stage and by the synthetic sessions' true normal maps.
"""
from __future__ import annotations

import numpy as np

from facerig_usd.geometry.mesh import vertex_normals

__all__ = ["TangentFrames", "tangent_frames", "bake_tangent_normals", "surface_gradient", "tangent_slopes"]


class TangentFrames:
    """Per triangle corner: the vertex normal (T, 3, 3), the tangent (T, 3, 3) and the bitangent sign (T, 3)."""

    def __init__(self, normals: np.ndarray, tangents: np.ndarray, signs: np.ndarray) -> None:
        self.normals, self.tangents, self.signs = normals, tangents, signs

    def at(self, triangle: np.ndarray, bary: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Interpolated (unnormalised) N and T and the rebuilt B at (triangle, barycentrics), as a shader has."""
        n = (self.normals[triangle] * bary[..., None]).sum(1)
        t = (self.tangents[triangle] * bary[..., None]).sum(1)
        sign = np.where((self.signs[triangle] * bary).sum(1) < 0, -1.0, 1.0)
        return n, t, sign[:, None] * np.cross(n, t)


def tangent_frames(points: np.ndarray, triangles: np.ndarray, corner_uv: np.ndarray) -> TangentFrames:
    """MikkTSpace-style tangent frames of a mesh with per-corner UVs (see the module doc)."""
    points = np.asarray(points, np.float64)
    corners = points[triangles]
    e1, e2 = corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]
    d1, d2 = corner_uv[:, 1] - corner_uv[:, 0], corner_uv[:, 2] - corner_uv[:, 0]
    det = d1[:, 0] * d2[:, 1] - d2[:, 0] * d1[:, 1]
    safe = np.where(np.abs(det) > 1e-20, det, 1.0)
    tangent = (e1 * d2[:, 1:2] - e2 * d1[:, 1:2]) / safe[:, None]
    bitangent = (e2 * d1[:, 0:1] - e1 * d2[:, 0:1]) / safe[:, None]
    tangent /= np.maximum(np.linalg.norm(tangent, axis=1, keepdims=True), 1e-20)
    orientation = np.where(det < 0, -1.0, 1.0)   # mirrored UVs: the bitangent's sign flips
    # corner angles weight each triangle's tangent at its vertices
    angles = np.zeros(triangles.shape)
    for k in range(3):
        a = corners[:, (k + 1) % 3] - corners[:, k]
        b = corners[:, (k + 2) % 3] - corners[:, k]
        cosine = (a * b).sum(1) / np.maximum(np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1), 1e-20)
        angles[:, k] = np.arccos(np.clip(cosine, -1.0, 1.0))
    angles *= np.abs(det)[:, None] > 1e-20
    # a corner's key: its vertex, its UV and its handedness (MikkTSpace splits a vertex on all three)
    uv_key = np.round(corner_uv.reshape(-1, 2) * 2 ** 20).astype(np.int64)
    keys = np.column_stack([triangles.ravel(), uv_key, np.repeat(orientation, 3).astype(np.int64)])
    _, group = np.unique(keys, axis=0, return_inverse=True)
    group = group.ravel()
    summed = np.zeros((group.max() + 1, 3))
    np.add.at(summed, group, (np.repeat(tangent, 3, axis=0) * angles.reshape(-1, 1)))
    normals = vertex_normals(points, triangles)[triangles].reshape(-1, 3)
    t = summed[group]
    t -= (t * normals).sum(1, keepdims=True) * normals
    length = np.linalg.norm(t, axis=1, keepdims=True)
    # a degenerate UV corner: any tangent perpendicular to the normal
    fallback = np.cross(normals, np.where(np.abs(normals[:, :1]) < 0.9, [[1.0, 0, 0]], [[0, 1.0, 0]]))
    t = np.where(length > 1e-12, t / np.maximum(length, 1e-20), fallback / np.linalg.norm(fallback, axis=1,
                                                                                          keepdims=True))
    signs = np.repeat(orientation, 3).reshape(-1, 3)
    # the corner's own triangle decides the sign where its bitangent disagrees with the frame's
    b = np.repeat(bitangent, 3, axis=0)
    frame_sign = np.sign((np.cross(normals, t) * b).sum(1)).reshape(-1, 3)
    signs = np.where(frame_sign != 0, frame_sign, signs)
    return TangentFrames(normals.reshape(-1, 3, 3), t.reshape(-1, 3, 3), signs)


def bake_tangent_normals(frames: TangentFrames, triangle: np.ndarray, bary: np.ndarray, detail: np.ndarray,
                         chunk: int = 131072) -> np.ndarray:
    """(N, 3) tangent-space normals (unit, z towards the surface's outside) at the texels (``triangle``,
    ``bary``) whose world-space detail normal is ``detail``: ``normalize(M^-1 detail)`` with ``M = [T B N]``
    as the shader interpolates them, so that the shader's ``normalize(M x)`` gives ``detail`` back. A chunk
    of texels at a time, so that the temporaries of a 2k map stay small."""
    if len(triangle) > chunk:
        return np.concatenate([bake_tangent_normals(frames, triangle[s:s + chunk], bary[s:s + chunk],
                                                    detail[s:s + chunk], chunk) for s in range(0, len(triangle), chunk)])
    n, t, b = frames.at(triangle, bary)
    d = np.asarray(detail, np.float64)
    # M^-1 d by the adjugate: the rows of M^-1 are (b x n, n x t, t x b) / det M
    rows = np.stack([np.cross(b, n), np.cross(n, t), np.cross(t, b)], axis=1)          # (N, 3, 3)
    det = np.einsum("ni,ni->n", t, rows[:, 0])
    local = np.einsum("nij,nj->ni", rows, d) / np.where(np.abs(det) > 1e-20, det, 1e-20)[:, None]
    local[:, 2] = np.maximum(local[:, 2], 1e-3)               # a detail normal facing into the base: grazing
    return local / np.linalg.norm(local, axis=1, keepdims=True)


def _position_derivatives(corners: np.ndarray, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per triangle (corners (N, 3, 3), its UVs (N, 3, 2)): its edge vectors (N, 3, 2), the position
    derivatives ``[P_u P_v]`` (N, 3, 2), and whether its UVs span an area (else ``P_u``, ``P_v`` are its
    edges)."""
    e = np.stack([corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]], axis=2)        # (N, 3, 2)
    d = np.stack([uv[:, 1] - uv[:, 0], uv[:, 2] - uv[:, 0]], axis=2)                              # (N, 2, 2)
    ok = np.abs(np.linalg.det(d)) > 1e-20
    d[~ok] = np.eye(2)
    return e, e @ np.linalg.inv(d), ok


def surface_gradient(points: np.ndarray, triangles: np.ndarray, corner_uv: np.ndarray, triangle: np.ndarray,
                     gradient_uv: np.ndarray) -> np.ndarray:
    """(N, 3) the surface gradient of a function given by its UV gradient ``gradient_uv`` (N, 2: d/du, d/dv)
    at points of the rig triangles ``triangle``: ``[P_u P_v] G^-1 grad_uv`` with ``P_u``, ``P_v`` the
    triangle's position derivatives and ``G`` their Gram matrix (the metric)."""
    _, derivatives, ok = _position_derivatives(points[triangles[triangle]], corner_uv[triangle])
    gram = np.einsum("nki,nkj->nij", derivatives, derivatives)
    gram[~ok] = np.eye(2)
    out = np.einsum("nki,ni->nk", derivatives, np.linalg.solve(gram, gradient_uv[..., None])[..., 0])
    out[~ok] = 0.0
    return out


def tangent_slopes(points: np.ndarray, triangles: np.ndarray, corner_uv: np.ndarray) -> np.ndarray:
    """(T, 2, 2) per triangle, the map from a function's UV derivatives ``(d/du, d/dv)`` to its slopes along
    the triangle's unit tangent (``P_u``'s direction) and bitangent (the normal crossed with it, turned to
    ``P_v``'s side, as MikkTSpace's sign makes it): the rows ``t^T M`` and ``b^T M`` of the surface gradient's
    ``M = [P_u P_v] G^-1`` (:func:`surface_gradient`). A height ``h`` then tilts the tangent-space normal to
    ``normalize(-slope_t, -slope_b, 1)``, up to how far the shader's interpolated frame is from the
    triangle's."""
    e, derivatives, ok = _position_derivatives(np.asarray(points, np.float64)[triangles], corner_uv)
    gram = np.einsum("nki,nkj->nij", derivatives, derivatives)
    singular = ~ok | (np.abs(np.linalg.det(gram)) < 1e-30)
    gram[singular] = np.eye(2)
    m = derivatives @ np.linalg.inv(gram)                                                        # (T, 3, 2)
    normal = np.cross(e[:, :, 0], e[:, :, 1])
    normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-30)
    t = derivatives[:, :, 0] / np.maximum(np.linalg.norm(derivatives[:, :, 0], axis=1, keepdims=True), 1e-30)
    b = np.cross(normal, t)
    b *= np.where(np.einsum("nk,nk->n", b, derivatives[:, :, 1]) < 0, -1.0, 1.0)[:, None]
    out = np.stack([np.einsum("nk,nkj->nj", t, m), np.einsum("nk,nkj->nj", b, m)], axis=1)
    out[singular] = 0.0
    return out
