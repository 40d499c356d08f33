"""Ambient occlusion on the scan surface (the talk's AO maps, "use as specular mask") and per-vertex SH
ambient occlusion (visibility projected to order-2 spherical harmonics) for the rendering stage.

Rays are cast with trimesh's ray queries, Embree through ``embreex`` where it is installed (x86-64; trimesh's
own rays are about 90x slower). AO at a point is the cosine-weighted fraction of its hemisphere from which no
surface within ``max_distance`` is hit (Zhukov et al., "An ambient light illumination model", 1998, with the
obscurance cut at a distance); SH-AO is the visibility function V(w) over the whole sphere (0 below the
surface) projected onto the real SH basis, V_lm = integral V Y_lm dw, as in Sloan et al., "Precomputed Radiance
Transfer for Real-Time Rendering in Dynamic, Low-Frequency Lighting Environments" (SIGGRAPH 2002).
"""
from __future__ import annotations

import numpy as np
import trimesh

from facerig_usd.maps.sh import SH_COUNT, hemisphere_directions, sh_basis

__all__ = ["Occluder", "ambient_occlusion", "sh_occlusion"]


class Occluder:
    """A mesh to cast occlusion rays against (the scan for AO maps, the aligned shape for SH-AO)."""

    def __init__(self, points: np.ndarray, triangles: np.ndarray) -> None:
        self.mesh = trimesh.Trimesh(np.asarray(points, np.float64), np.asarray(triangles), process=False)
        size = float(np.linalg.norm(np.ptp(self.mesh.vertices, axis=0)))
        self.epsilon = 1e-4 * size

    def hit_within(self, origins: np.ndarray, directions: np.ndarray, max_distance: float,
                   chunk: int = 1 << 20) -> np.ndarray:
        """(N,) whether each ray hits the mesh within ``max_distance`` (origins moved off the surface by a tiny
        step along the ray, so a ray does not hit the triangle it starts on)."""
        hit = np.zeros(len(origins), bool)
        for start in range(0, len(origins), chunk):
            o = origins[start:start + chunk] + self.epsilon * directions[start:start + chunk]
            d = directions[start:start + chunk]
            locations, ray, _ = self.mesh.ray.intersects_location(o, d, multiple_hits=False)
            if len(ray):
                near = np.linalg.norm(locations - o[ray], axis=1) < max_distance
                hit[start + ray[near]] = True
        return hit


def _frames(normals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    helper = np.where(np.abs(normals[:, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
    u = np.cross(normals, helper)
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    return u, np.cross(normals, u)


def ambient_occlusion(occluder: Occluder, points: np.ndarray, normals: np.ndarray, *, rays: int = 64,
                      max_distance: float = 50.0, chunk_points: int = 16384, seed: int = 0,
                      on_chunk=None) -> np.ndarray:
    """(N,) ambient occlusion (1 open, 0 shut) at ``points`` with unit ``normals``: ``rays`` cosine-distributed
    directions per point, the pattern rotated at random about the normal per point (noise rather than bands)."""
    points = np.asarray(points, np.float64)
    normals = np.asarray(normals, np.float64)
    pattern = hemisphere_directions(rays, cosine=True)
    rng = np.random.default_rng(seed)
    out = np.ones(len(points))
    for start in range(0, len(points), chunk_points):
        p, n = points[start:start + chunk_points], normals[start:start + chunk_points]
        u, v = _frames(n)
        angle = rng.uniform(0, 2 * np.pi, len(p))[:, None]
        cu, su = np.cos(angle), np.sin(angle)
        ru, rv = cu * u + su * v, -su * u + cu * v
        directions = (pattern[None, :, 0:1] * ru[:, None] + pattern[None, :, 1:2] * rv[:, None]
                      + pattern[None, :, 2:3] * n[:, None])
        origins = np.repeat(p, rays, axis=0)
        hit = occluder.hit_within(origins, directions.reshape(-1, 3), max_distance).reshape(len(p), rays)
        out[start:start + chunk_points] = 1.0 - hit.mean(1)
        if on_chunk is not None:
            on_chunk(min(start + chunk_points, len(points)), len(points))
    return out


def sh_occlusion(occluder: Occluder, points: np.ndarray, normals: np.ndarray, *, rays: int = 128,
                 max_distance: float = 50.0, chunk_points: int = 8192) -> np.ndarray:
    """(N, 9) visibility over the sphere projected to SH per point: directions below the surface (against
    ``normals``) are not visible, the rest are unless a ray hits within ``max_distance``. Quadrature over
    ``rays`` directions spread evenly over each point's upper hemisphere (each 2 pi / rays of solid angle), so
    the horizon is exact and an open plane gives the hemisphere's coefficients."""
    points = np.asarray(points, np.float64)
    normals = np.asarray(normals, np.float64)
    pattern = hemisphere_directions(rays, cosine=False)
    out = np.zeros((len(points), SH_COUNT))
    for start in range(0, len(points), chunk_points):
        p, n = points[start:start + chunk_points], normals[start:start + chunk_points]
        u, v = _frames(n)
        directions = (pattern[None, :, 0:1] * u[:, None] + pattern[None, :, 1:2] * v[:, None]
                      + pattern[None, :, 2:3] * n[:, None]).reshape(-1, 3)
        visible = ~occluder.hit_within(np.repeat(p, rays, axis=0), directions, max_distance)
        basis = sh_basis(directions) * visible[:, None]
        out[start:start + chunk_points] = basis.reshape(len(p), rays, SH_COUNT).sum(1) * (2.0 * np.pi / rays)
    return out
