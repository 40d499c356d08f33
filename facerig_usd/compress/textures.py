"""The talk's texture layout for the PCA ("PCA Notes"), on numpy arrays: a regular map of the whole UV square,
and maps "zoomed" on the face's centre (the window the maps stage cut out) that hold the PCA components four to
an RGBA texture; the region masks rasterized in that window; and what a GPU does when it samples them (bilinear
at texel centres, clamped at the edges), so that the weights are fitted to the textures the shader will read.

A window is ``(u0, v0, u1, v1)`` in the tile's UV square, v up (row 0 of an image is v = 1), as USD and OpenGL
read textures.
"""
from __future__ import annotations

import warnings

import cv2
import numpy as np
from scipy import ndimage

from facerig_usd.geometry.raster import interpolate, rasterize

__all__ = ["crop_window_uv", "resize", "sample_window", "region_masks", "pack_components", "unpack_components",
           "srgb_encode", "srgb_decode_codes"]


def crop_window_uv(crop: tuple[int, int, int, int], size: int) -> tuple[float, float, float, float]:
    """The UV window ``(u0, v0, u1, v1)`` of a crop ``(column, row, width, height)`` of a ``size`` map."""
    column, row, width, height = crop
    return (column / size, 1.0 - (row + height) / size, (column + width) / size, 1.0 - row / size)


def resize(image: np.ndarray, size: int) -> np.ndarray:
    """(H, W, C) to (size, size, C): the area average when it shrinks (a 2:1 shrink is the 2 x 2 box), bilinear
    at texel centres when it grows."""
    image = np.asarray(image, np.float32)
    if image.shape[0] == size and image.shape[1] == size:
        return image
    grows = size > image.shape[0]
    out = cv2.resize(image, (size, size), interpolation=cv2.INTER_LINEAR if grows else cv2.INTER_AREA)
    return out.reshape(size, size, -1)


def sample_window(image: np.ndarray, window: tuple[float, float, float, float], size: int) -> np.ndarray:
    """A (size, size, C) image of ``image`` (covering the whole UV square) sampled bilinearly at the texel
    centres of a ``size`` map of ``window``, clamped at the edges: what ``texture(map, uv)`` returns for the
    zoomed map's texels."""
    image = np.asarray(image, np.float32)
    h, w = image.shape[:2]
    u0, v0, u1, v1 = window
    centres = (np.arange(size) + 0.5) / size
    u = u0 + centres * (u1 - u0)
    v = v1 - centres * (v1 - v0)                      # row 0 is the window's top
    map_x = np.broadcast_to((u * w - 0.5)[None, :], (size, size)).astype(np.float32)
    map_y = np.broadcast_to(((1.0 - v) * h - 0.5)[:, None], (size, size)).astype(np.float32)
    out = cv2.remap(image, map_x, map_y, interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return out.reshape(size, size, -1)


def region_masks(corner_uv: np.ndarray, triangles: np.ndarray, vertex_weights: np.ndarray,
                 window: tuple[float, float, float, float], size: int, supersample: int = 4) -> np.ndarray:
    """(size, size, R) masks of the regions over ``window``: the vertex weights (V, R) interpolated over the
    rig's triangles (``corner_uv`` (T, 3, 2) in the tile's square, ``triangles`` (T, 3)), rasterized at
    ``supersample`` times ``size`` and area averaged; texels no triangle covers (gutters between UV islands)
    take the nearest covered texel's weights, so that a bilinear sample at an island's edge stays a partition
    of unity. Every texel's weights sum to one."""
    u0, v0, u1, v1 = window
    local = np.empty_like(corner_uv, dtype=np.float64)
    local[..., 0] = (corner_uv[..., 0] - u0) / (u1 - u0)
    local[..., 1] = (corner_uv[..., 1] - v0) / (v1 - v0)
    inside = ((local > -0.05) & (local < 1.05)).all(-1).any(-1)
    fine = size * supersample
    ids, bary = rasterize(local[inside], fine)
    values = interpolate(ids, bary, np.asarray(vertex_weights, np.float64)[triangles[inside]])
    covered = ids >= 0
    if not covered.any():
        return np.full((size, size, vertex_weights.shape[1]), 1.0 / vertex_weights.shape[1], np.float32)
    if not covered.all():
        nearest = ndimage.distance_transform_edt(~covered, return_distances=False, return_indices=True)
        values = values[nearest[0], nearest[1]]
    masks = resize(values.astype(np.float32), size)
    return masks / np.maximum(masks.sum(-1, keepdims=True), 1e-12)


def pack_components(planes: np.ndarray) -> list[np.ndarray]:
    """(H, W, N) planes as ceil(N / 4) RGBA images, plane ``n`` in image ``n // 4`` channel ``n % 4`` (the
    last one's unused channels zero)."""
    count = planes.shape[-1]
    padded = np.concatenate([planes, np.zeros(planes.shape[:2] + (-count % 4,), planes.dtype)], axis=-1)
    return [np.ascontiguousarray(padded[..., i:i + 4]) for i in range(0, padded.shape[-1], 4)]


def unpack_components(images: list[np.ndarray], count: int) -> np.ndarray:
    """The inverse of :func:`pack_components`: (H, W, count)."""
    return np.concatenate(images, axis=-1)[..., :count]


def srgb_encode(linear: np.ndarray) -> np.ndarray:
    """Linear [0, 1] values to 8-bit sRGB codes (IEC 61966-2-1, colour-science's inverse EOTF)."""
    with warnings.catch_warnings():   # colour-science warns on import that matplotlib (its plots) is missing
        warnings.simplefilter("ignore")
        import colour
    encoded = colour.cctf_encoding(np.clip(np.asarray(linear, np.float64), 0.0, 1.0), function="sRGB")
    return np.clip(np.rint(encoded * 255.0), 0, 255).astype(np.uint8)


def srgb_decode_codes(codes: np.ndarray) -> np.ndarray:
    """8-bit sRGB codes to linear float32 (colour-science's sRGB EOTF, through a 256-entry table)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        import colour
    table = np.asarray(colour.cctf_decoding(np.arange(256) / 255.0, function="sRGB"), np.float32)
    return table[codes]
