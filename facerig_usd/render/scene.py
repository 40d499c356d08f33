"""What both renderers draw, as numpy arrays: the mesh by triangle corners, the camera, the point lights and the
skin's measured scattering coefficients. USD-free; :mod:`facerig_usd.render.stage_tool` fills it from the actor.
"""
from __future__ import annotations

import hashlib
from dataclasses import dataclass

import numpy as np

from facerig_usd.geometry.mesh import vertex_normals
from facerig_usd.geometry.sphere import latlong_directions, latlong_uv
from facerig_usd.geometry.tangents import tangent_frames

__all__ = ["SKIN1_SIGMA_S_PRIME", "SKIN1_SIGMA_A", "SKIN1_REFLECTANCE", "SKIN_IOR", "Camera", "PointLight",
           "RenderMesh", "render_mesh", "frame_camera", "four_lights", "digest", "RenderEye", "render_eye",
           "eye_albedo", "IRIS_DEGREES", "PUPIL_DEGREES", "TEETH_ALBEDO", "RenderTeeth", "render_teeth"]

SKIN1_SIGMA_S_PRIME = np.array([0.74, 0.88, 1.01])
"""Reduced scattering of skin1 per mm (Jensen, Marschner, Levoy and Hanrahan, "A Practical Model for Subsurface
Light Transport", SIGGRAPH 2001, table 2), R, G, B."""
SKIN1_SIGMA_A = np.array([0.032, 0.17, 0.48])
"""Absorption of skin1 per mm (same table)."""
SKIN_IOR = 1.4
SKIN1_REFLECTANCE = np.array([0.4002, 0.1861, 0.0990])
"""Diffuse reflectance of a semi-infinite slab of skin1 behind a smooth boundary of IOR 1.4 under uniform light,
seen head-on, (radiance - F0) / (1 - F0): an independent Monte Carlo's figures, which the reference reproduces
within 1% (tests/test_render_reference.py). The realtime side multiplies its albedo by it, since the reference
puts the albedo map on the boundary over this medium."""


@dataclass(frozen=True)
class Camera:
    """A pinhole camera: where it is, what it looks at, its vertical field of view and its image size."""

    position: tuple[float, float, float]
    target: tuple[float, float, float]
    up: tuple[float, float, float] = (0.0, 1.0, 0.0)
    fov_y: float = 30.0
    width: int = 256
    height: int = 256

    def view(self) -> np.ndarray:
        """4x4 world-to-camera matrix (OpenGL: the camera looks down -z)."""
        eye, target, up = (np.asarray(v, np.float64) for v in (self.position, self.target, self.up))
        forward = target - eye
        forward /= np.linalg.norm(forward)
        right = np.cross(forward, up)
        right /= np.linalg.norm(right)
        true_up = np.cross(right, forward)
        m = np.eye(4)
        m[0, :3], m[1, :3], m[2, :3] = right, true_up, -forward
        m[:3, 3] = -m[:3, :3] @ eye
        return m

    def projection(self, near: float, far: float) -> np.ndarray:
        """4x4 OpenGL perspective projection of this camera's field of view and aspect."""
        f = 1.0 / np.tan(np.radians(self.fov_y) / 2.0)
        aspect = self.width / self.height
        m = np.zeros((4, 4))
        m[0, 0], m[1, 1] = f / aspect, f
        m[2, 2], m[2, 3] = (far + near) / (near - far), 2.0 * far * near / (near - far)
        m[3, 2] = -1.0
        return m


@dataclass(frozen=True)
class PointLight:
    """An isotropic point light: ``intensity`` in W/sr per channel (radiance at distance d: intensity / d^2)."""

    position: tuple[float, float, float]
    intensity: tuple[float, float, float]
    shadowed: bool = False


@dataclass
class RenderMesh:
    """A triangle mesh by corners (T, 3, ...): positions, smooth vertex normals, MikkTSpace tangents and
    bitangent signs, UVs (v up; image row 0 at v = 1), and optional per-corner SH visibility (T, 3, 9)."""

    positions: np.ndarray
    normals: np.ndarray
    tangents: np.ndarray
    signs: np.ndarray
    uv: np.ndarray
    shao: np.ndarray | None = None
    mm_per_unit: float = 1.0
    border: np.ndarray | None = None        # (T, 3) 1 at corners on the mesh's open border, else 0

    @property
    def triangle_count(self) -> int:
        return len(self.positions)


def render_mesh(points: np.ndarray, triangles: np.ndarray, corner_uv: np.ndarray, *, shao: np.ndarray | None = None,
                mm_per_unit: float = 1.0) -> RenderMesh:
    """A :class:`RenderMesh` of an indexed mesh with per-corner UVs and optional per-vertex SH visibility."""
    points = np.asarray(points, np.float64)
    triangles = np.asarray(triangles, np.int64)
    frames = tangent_frames(points, triangles, corner_uv)
    normals = vertex_normals(points, triangles)[triangles]
    edges = np.sort(np.concatenate([triangles[:, [0, 1]], triangles[:, [1, 2]], triangles[:, [2, 0]]]), axis=1)
    unique, counts = np.unique(edges, axis=0, return_counts=True)
    on_border = np.zeros(len(points), bool)
    on_border[unique[counts == 1].ravel()] = True
    return RenderMesh(points[triangles], normals, frames.tangents, frames.signs, np.asarray(corner_uv, np.float64),
                      None if shao is None else np.asarray(shao, np.float64)[triangles], mm_per_unit,
                      on_border[triangles].astype(np.float64))


def frame_camera(points: np.ndarray, *, size: tuple[int, int] = (256, 256), fov_y: float = 30.0,
                 forward: tuple[float, float, float] = (0.0, 0.0, 1.0),
                 up: tuple[float, float, float] = (0.0, 1.0, 0.0), margin: float = 1.1) -> Camera:
    """A camera in front of ``points`` (looking against ``forward``, the way the face looks) that fits them."""
    points = np.asarray(points, np.float64)
    centre = 0.5 * (points.min(0) + points.max(0))
    radius = np.linalg.norm(points - centre, axis=1).max() * margin
    distance = radius / np.sin(np.radians(fov_y) / 2.0)
    direction = np.asarray(forward, np.float64) / np.linalg.norm(forward)
    return Camera(tuple(centre + direction * distance), tuple(centre), tuple(up), fov_y, size[0], size[1])


def four_lights(points: np.ndarray, *, forward=(0.0, 0.0, 1.0), up=(0.0, 1.0, 0.0),
                power: float = 1.0) -> list[PointLight]:
    """The talk's demo lighting: a shadowed key light above and to the side, and three unshadowed ones (fill,
    rim, under), placed around ``points`` at a few head sizes so their falloff over the face is gentle.
    ``power`` scales them so that the key light's irradiance at the face's centre is about ``power``."""
    points = np.asarray(points, np.float64)
    centre = 0.5 * (points.min(0) + points.max(0))
    size = np.linalg.norm(points.max(0) - points.min(0))
    f = np.asarray(forward, np.float64)
    u = np.asarray(up, np.float64)
    r = np.cross(u, f)
    placements = [(f + 0.7 * u + 0.8 * r, (1.0, 0.95, 0.9), True),
                  (f - 0.2 * u - 1.0 * r, (0.25, 0.28, 0.35), False),
                  (-0.6 * f + 0.5 * u - 0.9 * r, (0.35, 0.35, 0.35), False),
                  (0.8 * f - 0.9 * u, (0.12, 0.11, 0.10), False)]
    lights = []
    for direction, colour, shadowed in placements:
        direction = direction / np.linalg.norm(direction)
        distance = 2.5 * size
        intensity = np.asarray(colour) * power * distance ** 2
        lights.append(PointLight(tuple(centre + direction * distance), tuple(intensity), shadowed))
    return lights


def digest(*parts) -> str:
    """sha256 of arrays, numbers and strings, in order: the cache key of a render."""
    h = hashlib.sha256()
    for part in parts:
        if isinstance(part, np.ndarray):
            h.update(str(part.dtype).encode() + str(part.shape).encode())
            h.update(np.ascontiguousarray(part).tobytes())
        else:
            h.update(repr(part).encode())
        h.update(b"|")
    return h.hexdigest()


IRIS_DEGREES = 32.0
"""Angular radius of the iris seen from the eye's centre (a 6 mm iris on a 12 mm eyeball: asin(0.5))."""
PUPIL_DEGREES = 11.0


def eye_albedo(width: int = 256, height: int = 128) -> np.ndarray:
    """(height, width, 3) a generic eye's linear albedo in the lat-long space of :mod:`facerig_usd.geometry.sphere`
    (gazing along +z): sclera, a brown iris and the pupil, which both renderers put on the eyeballs."""
    directions = latlong_directions(width, height)
    angle = np.degrees(np.arccos(np.clip(directions[..., 2], -1.0, 1.0)))
    out = np.empty(directions.shape, np.float32)
    out[:] = (0.62, 0.58, 0.54)
    iris = angle < IRIS_DEGREES
    out[iris] = (0.16, 0.08, 0.04)
    out[angle < PUPIL_DEGREES] = (0.01, 0.01, 0.01)
    return out


@dataclass
class RenderEye:
    """An eyeball by corners (T, 3, 3): positions, normals (the fitted sphere's), lat-long UVs of the corners
    (for the reference's bitmap), the sphere, and its AO in lat-long space (H, W) or None."""

    positions: np.ndarray
    normals: np.ndarray
    uv: np.ndarray
    centre: np.ndarray
    radius: float
    ao: np.ndarray | None = None


def render_eye(points: np.ndarray, triangles: np.ndarray, centre: np.ndarray, radius: float,
               ao: np.ndarray | None = None) -> RenderEye:
    """A :class:`RenderEye` of an indexed eyeball mesh; its normals point away from the sphere's centre."""
    corners = np.asarray(points, np.float64)[np.asarray(triangles, np.int64)]
    directions = corners - np.asarray(centre, np.float64)
    directions /= np.maximum(np.linalg.norm(directions, axis=-1, keepdims=True), 1e-12)
    return RenderEye(corners, directions, latlong_uv(directions), np.asarray(centre, np.float64), float(radius),
                     None if ao is None else np.asarray(ao, np.float32))


TEETH_ALBEDO = (0.60, 0.55, 0.45)
"""The teeth's linear albedo in both renderers: enamel's off-white (about sRGB 0.80 / 0.77 / 0.70)."""


@dataclass
class RenderTeeth:
    """The teeth by corners (T, 3, 3): positions, smooth vertex normals, and the frame's AO per corner (T, 3) or
    None. ``uv`` is zero: both renderers give them the constant :data:`TEETH_ALBEDO`."""

    positions: np.ndarray
    normals: np.ndarray
    uv: np.ndarray
    ao: np.ndarray | None = None


def render_teeth(points: np.ndarray, triangles: np.ndarray, ao: np.ndarray | None = None) -> RenderTeeth:
    """A :class:`RenderTeeth` of an indexed mesh (all rows together) and its per-vertex AO."""
    points = np.asarray(points, np.float64)
    triangles = np.asarray(triangles, np.int64)
    return RenderTeeth(points[triangles], vertex_normals(points, triangles)[triangles],
                       np.zeros(triangles.shape + (2,)), None if ao is None else np.asarray(ao, np.float32)[triangles])
