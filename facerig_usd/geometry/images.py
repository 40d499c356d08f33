"""Image helpers the stages share: luminance and a Gaussian blur that stays inside a mask."""
from __future__ import annotations

import cv2
import numpy as np

__all__ = ["LUMINANCE", "luminance", "masked_blur"]

LUMINANCE = np.array([0.2126, 0.7152, 0.0722], np.float32)
"""Rec. 709 luminance weights of linear RGB."""


def luminance(rgb: np.ndarray) -> np.ndarray:
    """(H, W) the Rec. 709 luminance of an (H, W, 3+) image (channels past the third ignored)."""
    return np.asarray(rgb, np.float32)[..., :3] @ LUMINANCE


def masked_blur(image: np.ndarray, mask: np.ndarray, sigma: float) -> np.ndarray:
    """A Gaussian blur of ``sigma`` texels of ``image`` over the texels of ``mask`` only (a bool or a float
    weight map), normalised by the mask's own blur: texels outside the mask neither darken nor leak in."""
    m = np.asarray(mask, np.float32)
    weight = cv2.GaussianBlur(m, (0, 0), sigma)
    return cv2.GaussianBlur(np.asarray(image, np.float32) * m, (0, 0), sigma) / np.maximum(weight, 1e-4)
