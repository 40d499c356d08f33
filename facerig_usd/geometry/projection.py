"""Scan textures projected into the rig's UV layout through an aligned base mesh (the talk's "project the scan
textures into the rig's UVs").

Every texel of the rig layout is a point of the aligned base mesh; its closest point on the scan has a place in
the scan's own atlas, whose texture colours the texel. :class:`RigTexels` rasterizes the layout once per rig;
:class:`~facerig_usd.geometry.closest.ScanPoints` answers the closest-point queries.
"""
from __future__ import annotations

import numpy as np
from scipy.ndimage import map_coordinates

from facerig_usd.geometry.closest import ScanPoints
from facerig_usd.geometry.raster import UVLocator

__all__ = ["RigTexels", "project_texture", "sample_image"]


class RigTexels:
    """The texels of a ``size`` x ``size`` rig texture that the layout covers, each with its rig triangle and
    barycentrics at the texel's centre, and the :class:`UVLocator` of that layout. ``triangles``: the rig
    triangles to rasterize (default all), e.g. the face only."""

    def __init__(self, corner_uv: np.ndarray, size: int, triangles: np.ndarray | None = None) -> None:
        self.size = size
        self.locator = UVLocator(corner_uv, size, triangles)
        self.rows, self.cols = np.nonzero(self.locator.ids >= 0)
        centres = np.stack([(self.cols + 0.5) / size, 1.0 - (self.rows + 0.5) / size], axis=1)
        self.triangle, self.bary = self.locator.locate(centres, strict=False)
        self.mask = self.locator.ids >= 0

    def positions(self, points: np.ndarray, triangles: np.ndarray) -> np.ndarray:
        """The 3D point of every covered texel on a mesh with the rig's triangles."""
        return np.einsum("tk,tkc->tc", self.bary, points[triangles[self.triangle]])

    def image(self, values: np.ndarray, fill: float = 0.0) -> np.ndarray:
        """Per-texel values (T, ...) as a (size, size, ...) image, ``fill`` elsewhere."""
        out = np.full((self.size, self.size) + values.shape[1:], fill, dtype=values.dtype)
        out[self.rows, self.cols] = values
        return out

def sample_image(image: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear samples of an (H, W, C) image at UVs (v = 0 at the bottom row, texel centres at half texels)."""
    h, w = image.shape[:2]
    coords = np.stack([(1.0 - uv[:, 1]) * h - 0.5, uv[:, 0] * w - 0.5])
    return np.stack([map_coordinates(image[..., c], coords, order=1, mode="nearest")
                     for c in range(image.shape[2])], axis=-1)


def project_texture(texels: RigTexels, aligned: np.ndarray, rig_triangles: np.ndarray, scan: ScanPoints,
                    scan_corner_uv: np.ndarray, texture: np.ndarray, max_distance: float
                    ) -> tuple[np.ndarray, np.ndarray]:
    """The scan texture in the rig's UVs: per covered texel of ``texels``, the colour of the scan where the
    aligned base mesh meets it. Returns the (T, C) colours and the (T,) mask of texels whose closest scan point
    is within ``max_distance`` (elsewhere the scan has a hole)."""
    positions = texels.positions(aligned, rig_triangles)
    tri, bary, distance = scan.closest(positions)
    uv = (scan_corner_uv[tri] * bary[..., None]).sum(1)
    return sample_image(texture, uv), distance < max_distance
