"""Real spherical harmonics of order 2 (9 coefficients), as Ramamoorthi and Hanrahan use them in "An Efficient
Representation for Irradiance Environment Maps" (SIGGRAPH 2001): the basis, the cosine lobe's convolution
constants that turn radiance coefficients into irradiance, and stratified directions to project with.

Coefficient order: (l, m) = (0, 0), (1, -1), (1, 0), (1, 1), (2, -2), (2, -1), (2, 0), (2, 1), (2, 2), with
y, z, x for m = -1, 0, 1 as in that paper.
"""
from __future__ import annotations

import numpy as np

__all__ = ["sh_basis", "sh_expand", "SH_COUNT", "COSINE_LOBE", "irradiance", "sphere_directions", "hemisphere_directions"]

SH_COUNT = 9

COSINE_LOBE = np.array([np.pi] + [2.0 * np.pi / 3.0] * 3 + [np.pi / 4.0] * 5)
"""A_l of the clamped cosine per coefficient: irradiance E_lm = A_l L_lm."""


def sh_basis(directions: np.ndarray) -> np.ndarray:
    """(N, 9) the real SH basis at unit ``directions`` (N, 3)."""
    x, y, z = np.asarray(directions, dtype=np.float64).T
    return np.stack([
        np.full_like(x, 0.282095),
        0.488603 * y, 0.488603 * z, 0.488603 * x,
        1.092548 * x * y, 1.092548 * y * z, 0.315392 * (3.0 * z * z - 1.0), 1.092548 * x * z,
        0.546274 * (x * x - y * y),
    ], axis=1)


def sh_expand(directions: np.ndarray, coefficients: np.ndarray, chunk: int = 65536) -> np.ndarray:
    """``sh_basis(directions) @ coefficients`` (coefficients (9,) or (9, C)), a chunk of directions at a time:
    the (N, 9) basis of a 2k map's texels would be 200 MB of temporaries."""
    directions = np.asarray(directions, dtype=np.float64)
    coefficients = np.asarray(coefficients, dtype=np.float64)
    out = np.empty((len(directions),) + coefficients.shape[1:])
    for start in range(0, len(directions), chunk):
        out[start:start + chunk] = sh_basis(directions[start:start + chunk]) @ coefficients
    return out


def irradiance(radiance_coefficients: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """Irradiance at ``normals`` (N, 3) of a light given by its radiance SH coefficients (9,) or (9, C)."""
    coefficients = np.asarray(radiance_coefficients, dtype=np.float64)
    lobe = COSINE_LOBE if coefficients.ndim == 1 else COSINE_LOBE[:, None]
    return sh_expand(normals, lobe * coefficients)


def sphere_directions(count: int, seed: int = 0) -> np.ndarray:
    """(count, 3) unit directions spread evenly over the sphere (a Fibonacci lattice, randomly rotated)."""
    i = np.arange(count) + 0.5
    z = 1.0 - 2.0 * i / count
    phi = np.pi * (3.0 - np.sqrt(5.0)) * i
    r = np.sqrt(np.maximum(0.0, 1.0 - z * z))
    directions = np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)
    q, _ = np.linalg.qr(np.random.default_rng(seed).standard_normal((3, 3)))
    return directions @ q.T


def hemisphere_directions(count: int, cosine: bool = True) -> np.ndarray:
    """(count, 3) directions over the hemisphere around +z on a Fibonacci spiral: cosine-distributed (for
    ambient occlusion, each direction counting the same) or uniform in solid angle."""
    i = np.arange(count) + 0.5
    u = i / count
    z = np.sqrt(1.0 - u) if cosine else 1.0 - u
    phi = np.pi * (3.0 - np.sqrt(5.0)) * i
    r = np.sqrt(np.maximum(0.0, 1.0 - z * z))
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)
