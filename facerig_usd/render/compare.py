"""The reference-vs-realtime image diff: FLIP, PSNR and CIEDE2000 inside the skin mask, and a sheet to look at.

Both images are linear. The realtime image is first matched to the reference by one gain per channel over the
mask (least squares), reported with the errors: a semi-infinite scattering medium is not Lambertian (brighter
than its hemispherical albedo where light and view are both near the normal), which no approximation here
models; the gain takes that overall level out so the errors measure where the light goes, which is what the
approximations differ in. Then one exposure for both (the reference's 99th percentile in the mask at 0.9),
sRGB-encoded by colour-science, for LDR FLIP (NVIDIA's flip-evaluator, at its default 67 pixels per degree),
PSNR and CIEDE2000 (colour-science, over CIE Lab of the sRGB values).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = ["ImageDiff", "skin_mask", "compare_images", "write_sheet"]


@dataclass
class ImageDiff:
    """Errors of one realtime image against the reference, inside the mask."""

    flip: float
    psnr: float
    de2000_mean: float
    de2000_p95: float
    gain: tuple[float, float, float]
    pixels: int
    flip_map: np.ndarray          # (H, W) FLIP error, 0 outside the mask
    flip_colour: np.ndarray       # (H, W, 3) the same in FLIP's magma colours, black outside the mask
    reference_ldr: np.ndarray     # (H, W, 3) sRGB in [0, 1], what was compared
    realtime_ldr: np.ndarray

    def as_dict(self) -> dict:
        return {"flip": self.flip, "psnr": self.psnr, "de2000_mean": self.de2000_mean,
                "de2000_p95": self.de2000_p95, "gain": list(self.gain), "pixels": self.pixels}


def skin_mask(reference_alpha: np.ndarray, realtime_alpha: np.ndarray, erode: int = 1) -> np.ndarray:
    """Pixels both images cover whole, less ``erode`` pixels at the silhouette (where the reference's filter
    blends the skin with the background)."""
    from scipy.ndimage import binary_erosion

    mask = (np.asarray(reference_alpha) > 0.999) & (np.asarray(realtime_alpha) > 0.999)
    return binary_erosion(mask, iterations=erode) if erode else mask


def _colour():
    import warnings

    with warnings.catch_warnings():      # colour-science warns on import that matplotlib is not installed
        warnings.simplefilter("ignore")
        import colour
    return colour


def _encode(linear: np.ndarray, exposure: float) -> np.ndarray:
    colour = _colour()

    return np.clip(colour.cctf_encoding(np.clip(linear * exposure, 0.0, 1.0), function="sRGB"), 0.0, 1.0)


def compare_images(reference: np.ndarray, realtime: np.ndarray, mask: np.ndarray, *,
                   match_gain: bool = True) -> ImageDiff:
    """FLIP, PSNR and CIEDE2000 of ``realtime`` against ``reference`` (both (H, W, 3) linear) inside ``mask``."""
    import flip_evaluator

    colour = _colour()

    reference = np.asarray(reference, np.float64)
    realtime = np.asarray(realtime, np.float64)
    mask = np.asarray(mask, bool)
    if not mask.any():
        raise ValueError("the skin mask is empty: the two images cover no pixel in common")
    r, t = reference[mask], realtime[mask]
    gain = (r * t).sum(0) / np.maximum((t * t).sum(0), 1e-20) if match_gain else np.ones(3)
    realtime = realtime * gain
    exposure = 0.9 / max(float(np.percentile(r.max(1), 99)), 1e-12)
    ref_ldr = _encode(reference, exposure) * mask[..., None]
    rt_ldr = _encode(realtime, exposure) * mask[..., None]
    flip_map, _, _ = flip_evaluator.evaluate(ref_ldr.astype(np.float32), rt_ldr.astype(np.float32), "LDR",
                                             applyMagma=False)
    flip_map = np.asarray(flip_map, np.float64).reshape(mask.shape) * mask    # flip returns (H, W, 1)
    flip_colour, _, _ = flip_evaluator.evaluate(ref_ldr.astype(np.float32), rt_ldr.astype(np.float32), "LDR",
                                                computeMeanError=False)
    flip_colour = np.asarray(flip_colour, np.float32)[..., :3] * mask[..., None]
    mse = float(((ref_ldr[mask] - rt_ldr[mask]) ** 2).mean())
    psnr = float("inf") if mse == 0 else float(10.0 * np.log10(1.0 / mse))
    lab = [colour.XYZ_to_Lab(colour.sRGB_to_XYZ(image[mask], apply_cctf_decoding=True)) for image in
           (ref_ldr, rt_ldr)]
    de = colour.delta_E(lab[0], lab[1], method="CIE 2000")
    return ImageDiff(float(flip_map[mask].mean()), psnr, float(de.mean()), float(np.percentile(de, 95)),
                     tuple(float(g) for g in gain), int(mask.sum()), flip_map.astype(np.float32), flip_colour,
                     ref_ldr.astype(np.float32), rt_ldr.astype(np.float32))


def write_sheet(path: Path | str, diff: ImageDiff, *, title: str | None = None) -> Path:
    """A PNG of reference | realtime | FLIP error map (magma), as compared."""
    from PIL import Image, ImageDraw

    row = np.concatenate([diff.reference_ldr, diff.realtime_ldr, diff.flip_colour], axis=1)
    image = Image.fromarray((np.clip(row, 0.0, 1.0) * 255 + 0.5).astype(np.uint8))
    if title:
        canvas = Image.new("RGB", (image.width, image.height + 16), (0, 0, 0))
        canvas.paste(image, (0, 16))
        ImageDraw.Draw(canvas).text((4, 2), title, fill=(255, 255, 255))
        image = canvas
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp.png")
    image.save(tmp)
    tmp.replace(path)
    return path
