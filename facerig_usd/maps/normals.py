"""Normal-map post-processing: image-space noise reduction and the [0, 1] encoding. The frames and the bake
are :mod:`facerig_usd.geometry.tangents` (MikkTSpace convention)."""
from __future__ import annotations

import numpy as np

from facerig_usd.geometry.images import masked_blur

__all__ = ["smooth_normal_map", "encode_normals"]


def smooth_normal_map(normal_map: np.ndarray, mask: np.ndarray, sigma: float) -> np.ndarray:
    """Image-space noise reduction: the tangent-space x and y blurred by a Gaussian of ``sigma`` texels within
    ``mask`` (normalised by the mask's own blur, so chart borders do not darken), z rebuilt to unit length."""
    if sigma <= 0:
        return normal_map
    out = normal_map.astype(np.float32).copy()
    for c in range(2):
        out[..., c] = masked_blur(normal_map[..., c], mask, sigma)
    xy = np.clip((out[..., 0] ** 2 + out[..., 1] ** 2), 0, 1)
    out[..., 2] = np.sqrt(1.0 - xy)
    out[~mask] = (0.0, 0.0, 1.0)
    return out


def encode_normals(normal_map: np.ndarray) -> np.ndarray:
    """Tangent-space normals in [-1, 1] as the [0, 1] texel values normal maps store (``0.5 n + 0.5``)."""
    return 0.5 * normal_map + 0.5
