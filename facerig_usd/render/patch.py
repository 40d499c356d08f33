"""A patch of skin where subsurface scattering shows, to let the reference decide between the approximations.

A 40 x 40 mm square of skin with bumps of a few mm (a wrinkle-and-pore scale the diffusion profile's red
reaches across and its blue does not) under a grazing key light, half of it in the shadow of a thick block of
skin above and outside the view, and a dim unshadowed fill light from the other side. The reference renders the
bumps as geometry; the realtime side renders the flat square with the same bumps as a tangent-space normal
map, which is the situation the talk's approximations are for: the detail lives in the normal map, the
geometry is smooth, and the light should spread as it does in skin, across the bumps and across the shadow's
edge. Units are mm.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from facerig_usd.render.scene import Camera, PointLight, RenderMesh, render_mesh

__all__ = ["SkinPatch", "skin_patch"]


@dataclass
class SkinPatch:
    """The patch: the reference's mesh (bumps as geometry), the realtime side's (flat, with ``normal_map``),
    albedo, camera, lights, and the image mask of the shadow's edge (where it crosses the patch, +-3 mm)."""

    reference_mesh: RenderMesh
    realtime_mesh: RenderMesh
    normal_map: np.ndarray
    albedo: np.ndarray
    camera: Camera
    lights: list[PointLight]
    shadow_edge_x: float


def _height(x: np.ndarray, y: np.ndarray, amplitude: float, wavelength: float) -> np.ndarray:
    k = 2.0 * np.pi / wavelength
    return amplitude * (np.sin(k * x) * np.cos(0.8 * k * y) + 0.5 * np.sin(1.7 * k * (x + y)))


def _grid(n: int, size: float, z=None):
    u = np.linspace(0.0, 1.0, n)
    uv = np.stack(np.meshgrid(u, u), -1).reshape(-1, 2)
    xy = (uv - 0.5) * size
    points = np.column_stack([xy, np.zeros(len(xy)) if z is None else z(xy[:, 0], xy[:, 1])])
    i = np.arange(n - 1)
    a = (i[:, None] * n + i[None]).ravel()
    triangles = np.concatenate([np.stack([a, a + 1, a + n + 1], 1), np.stack([a, a + n + 1, a + n], 1)])
    return points, triangles, uv


def _block(tan_key: float) -> tuple[np.ndarray, np.ndarray]:
    """A 24 mm thick block of skin 18-42 mm above the patch whose left face runs along the key light's rays
    through x = 0, so the shadow's edge is x = 0 with no penumbra, and which the camera does not see."""
    corners = []
    for x_side in (0, 1):
        for y in (-60.0, 60.0):
            for z in (18.0, 42.0):
                corners.append([z * tan_key + 100.0 * x_side, y, z])
    points = np.array(corners, np.float64)
    faces = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1], [2, 3, 7], [2, 7, 6],
                      [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])
    return points, faces


def skin_patch(*, size: int = 128, grid: int = 161, amplitude: float = 0.2, wavelength: float = 3.0,
               map_size: int = 512) -> SkinPatch:
    """The patch scene (see the module doc); ``size`` is the image's side in pixels."""
    side = 40.0
    height = lambda x, y: _height(x, y, amplitude, wavelength)      # noqa: E731
    bumpy, triangles, uv = _grid(grid, side, height)
    flat, flat_triangles, flat_uv = _grid(grid, side)
    # the key light comes from +x at 60 degrees from the normal; the block shades the half x > 0 from it
    key_direction = np.array([np.sin(np.radians(60.0)), 0.0, np.cos(np.radians(60.0))])
    key = key_direction * 600.0
    block_points, block_faces = _block(np.tan(np.radians(60.0)))

    def with_block(points, faces, corner_uv):
        block_uv = np.full((len(block_faces), 3, 2), 0.999)          # a corner of the albedo, out of view
        return (np.vstack([points, block_points]), np.vstack([faces, block_faces + len(points)]),
                np.concatenate([corner_uv, block_uv]))

    reference_mesh = render_mesh(*with_block(bumpy, triangles, uv[triangles]))
    realtime_mesh = render_mesh(*with_block(flat, flat_triangles, flat_uv[flat_triangles]))
    # the normal map: the bumps' normals in the flat square's tangent frame (T = +x, B = +y, N = +z)
    t = (np.arange(map_size) + 0.5) / map_size
    x = (t - 0.5) * side
    y = (0.5 - t) * side                 # image row 0 is v = 1, the top (+y)
    gx, gy = np.meshgrid(x, y)
    e = 1e-3
    dx = (height(gx + e, gy) - height(gx - e, gy)) / (2 * e)
    dy = (height(gx, gy + e) - height(gx, gy - e)) / (2 * e)
    n = np.stack([-dx, -dy, np.ones_like(dx)], -1)
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    albedo = np.full((64, 64, 3), 0.8, np.float32)
    camera = Camera((0.0, 0.0, 150.0), (0.0, 0.0, 0.0), (0.0, 1.0, 0.0),
                    2.0 * np.degrees(np.arctan(0.5 * 0.8 * side / 150.0)), size, size)
    fill = np.array([-0.5, 0.3, 0.8])
    fill = fill / np.linalg.norm(fill) * 600.0
    lights = [PointLight(tuple(key), (3.6e5, 3.6e5, 3.6e5), True), PointLight(tuple(fill), (4e4, 4e4, 4e4), False)]
    return SkinPatch(reference_mesh, realtime_mesh, (0.5 * n + 0.5).astype(np.float32), albedo, camera, lights, 0.0)
