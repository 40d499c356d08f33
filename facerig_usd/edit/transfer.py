"""Deformation transfer of every expression onto an edited neutral, on arrays.

Sumner and Popovic, "Deformation Transfer for Triangle Meshes" (SIGGRAPH 2004), in the gradient-domain form of
Botsch, Sumner, Pauly and Gross, "Deformation Transfer for Detail-Preserving Surface Editing" (VMV 2006): each
expression's deformation gradient per triangle (source neutral to expression, with Sumner and Popovic's fourth
vertex along the normal) is applied to the edited neutral's triangles, and the edited expression is the mesh whose
per-triangle gradients fit those best in the area-weighted least-squares sense: a Poisson system ``L x = G^T A g``
with the edited neutral's cotangent Laplacian ``L = G^T A G``. That matrix depends on the edited neutral alone, so
one factorisation serves every shape (the talk: "don't want to resculpt 70 expressions").

The deformation is carried in the frame of the edit's rigid motion (``frames="global"``: the Kabsch fit of the
edited neutral to the source one, per connected part of the mesh, on the half of it that the edit moves least):
a head the sculptor turned as a whole turns every expression with it, while a local edit (a chin moved forward) keeps each expression's motion as it was in
the world, so a jaw that opens about a hinge still opens about it. ``frames="local"`` rotates each triangle's
deformation by the edit's own rotation there (the polar part of the edit's deformation gradient), which also
turns the motion where the sculpt tilts the skin; ``benchmarks/bench_edit.py`` measures both.

Translation is the Poisson system's null space: vertices that no expression moves (``anchor_mm``) are held where
the naive transfer (the edited neutral plus the expression's offsets) puts them, and a connected part with none
is held at its stillest vertex.
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components
from scipy.sparse.linalg import splu

from facerig_usd.align.rigid import trimmed_procrustes
from facerig_usd.errors import FaceRigError
from facerig_usd.geometry.gradient import deformation_gradients, gradient_operator, polar_rotations, triangle_areas

__all__ = ["FRAMES", "validate_frames", "DeformationTransfer", "naive_transfer"]

FRAMES = {
    "global": "each part of the mesh: the edit's rigid motion (a local sculpt leaves the motion in world frames)",
    "local": "each triangle: the rotation of the edit's deformation gradient there",
}
"""The frames an expression's deformation is carried in, by name."""


def validate_frames(frames: str) -> str:
    if frames not in FRAMES:
        raise FaceRigError(f"frames '{frames}' is not one of {', '.join(FRAMES)}")
    return frames


def naive_transfer(source_neutral: np.ndarray, source_shape: np.ndarray, target_neutral: np.ndarray) -> np.ndarray:
    """The baseline: the edited neutral plus the expression's offsets (exact where an expression only translates
    skin, wrong wherever it rotates it)."""
    return target_neutral + (source_shape - source_neutral)


class DeformationTransfer:
    """Carries expressions of ``source_neutral`` onto ``target_neutral`` (same triangles), one factorisation for
    all of them.

    Parameters
    ----------
    source_neutral, target_neutral : (V, 3) the neutral before and after the edit.
    triangles : (T, 3) vertex indices.
    stillness : (V,) how far any expression moves each vertex (stage units); with ``anchor`` it picks the
        vertices held in place. None: every part is held at one vertex.
    anchor : vertices with ``stillness <= anchor`` are held (stage units).
    frames : a key of :data:`FRAMES`.
    """

    def __init__(self, source_neutral: np.ndarray, target_neutral: np.ndarray, triangles: np.ndarray, *,
                 stillness: np.ndarray | None = None, anchor: float = 0.0, frames: str = "global") -> None:
        self.frames = validate_frames(frames)
        self.source = np.asarray(source_neutral, np.float64)
        self.target = np.asarray(target_neutral, np.float64)
        self.triangles = np.asarray(triangles, np.int64)
        if self.source.shape != self.target.shape:
            raise FaceRigError(f"the edited neutral has {len(self.target)} points and the neutral "
                               f"{len(self.source)}: an edit must keep the rig's topology")
        count = len(self.source)
        gradient = gradient_operator(self.target, self.triangles)
        areas = np.repeat(triangle_areas(self.target, self.triangles), 3)
        self._gradient_t_area = (gradient.T @ sp.diags(areas)).tocsr()
        laplacian = (self._gradient_t_area @ gradient).tocsc()

        adjacency = sp.coo_matrix((np.ones(3 * len(self.triangles)),
                                   (self.triangles.ravel(), np.roll(self.triangles, 1, axis=1).ravel())),
                                  shape=(count, count))
        part_count, labels = connected_components(adjacency, directed=False)
        stillness = np.zeros(count) if stillness is None else np.asarray(stillness, np.float64)
        held = stillness <= anchor
        in_triangles = np.zeros(count, bool)
        in_triangles[self.triangles.ravel()] = True
        held |= ~in_triangles
        self._vertex_rotation = np.zeros((count, 3, 3))     # each part's: the edit's rigid fit on it
        for label in range(part_count):
            vertices = np.flatnonzero(labels == label)
            if not held[vertices].any():
                held[vertices[np.argmin(stillness[vertices])]] = True
            # the half of the part the edit moves least: a local sculpt is no rotation of the whole
            transform = trimmed_procrustes(self.source[vertices], self.target[vertices])[0] \
                if len(vertices) >= 6 else np.eye(4)
            self._vertex_rotation[vertices] = transform[:3, :3]
        self.held = np.flatnonzero(held)
        self.free = np.flatnonzero(~held)
        self._free_rows = laplacian[self.free][:, self.free].tocsc()
        self._coupling = laplacian[self.free][:, self.held].tocsr()
        self._solver = splu(self._free_rows) if len(self.free) else None
        if self.frames == "global":
            self._triangle_rotation = self._vertex_rotation[self.triangles[:, 0]]
        else:
            edit = deformation_gradients(self.source, self.target, self.triangles)
            self._triangle_rotation = polar_rotations(edit)

    def transfer(self, source_shape: np.ndarray) -> np.ndarray:
        """(V, 3) the expression ``source_shape`` (a pose of the source neutral) on the edited neutral."""
        source_shape = np.asarray(source_shape, np.float64)
        if source_shape.shape != self.source.shape:
            raise FaceRigError(f"an expression of {len(source_shape)} points on a neutral of {len(self.source)}")
        deformation = deformation_gradients(self.source, source_shape, self.triangles)
        rotation = self._triangle_rotation
        carried = rotation @ deformation @ np.transpose(rotation, (0, 2, 1))
        # the gradient of coordinate c on a triangle is row c of the carried deformation (in the triangle's
        # plane; the Poisson system ignores the normal part)
        wanted = carried.transpose(0, 2, 1).reshape(-1, 3)
        right = self._gradient_t_area @ wanted
        out = np.empty_like(self.source)
        offsets = source_shape - self.source
        out[self.held] = self.target[self.held] + np.einsum("vij,vj->vi", self._vertex_rotation[self.held],
                                                            offsets[self.held])
        if self._solver is not None:
            rhs = right[self.free] - self._coupling @ out[self.held]
            out[self.free] = self._solver.solve(np.ascontiguousarray(rhs))
        return out
