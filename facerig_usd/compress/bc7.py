"""BC7 textures in DDS files: signed PCA bases quantised to unorm 8-bit with a scale and bias per component,
a full mip chain, BC7_UNORM blocks from etcpak's encoder, and the DX10 header (Microsoft's "DDS file layout for
textures": ``DDS_HEADER`` + ``DDS_HEADER_DXT10``). Read back with OpenImageIO or texture2ddecoder (which
returns BGRA); etcpak's own ``decompress_bc7`` crashes on Python 3.11 and is not used."""
from __future__ import annotations

import os
import secrets
import struct
from pathlib import Path

import numpy as np

from facerig_usd.errors import FaceRigError

__all__ = ["quantize", "dequantize", "mip_chain", "encode_bc7", "write_dds", "read_dds", "dds_bytes",
           "DXGI_FORMAT_BC7_UNORM"]

DXGI_FORMAT_BC7_UNORM = 98
_DDSD = 0x1 | 0x2 | 0x4 | 0x1000 | 0x20000 | 0x80000      # CAPS HEIGHT WIDTH PIXELFORMAT MIPMAPCOUNT LINEARSIZE
_DDSCAPS = 0x1000 | 0x400000 | 0x8                         # TEXTURE MIPMAP COMPLEX
_DDPF_FOURCC = 0x4


def quantize(values: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(H, W, C) floats to uint8 codes with per-channel ``scale`` and ``bias`` such that
    ``value ~ code / 255 * scale + bias`` (each channel's range mapped onto 0..255; a flat channel gets scale 1)."""
    low = values.reshape(-1, values.shape[-1]).min(0)
    high = values.reshape(-1, values.shape[-1]).max(0)
    scale = np.where(high > low, high - low, 1.0).astype(np.float64)
    codes = np.clip(np.rint((values - low) / scale * 255.0), 0, 255).astype(np.uint8)
    return codes, scale, low.astype(np.float64)


def dequantize(codes: np.ndarray, scale: np.ndarray, bias: np.ndarray) -> np.ndarray:
    return codes.astype(np.float64) / 255.0 * scale + bias


def mip_chain(image: np.ndarray) -> list[np.ndarray]:
    """(H, W, 4) uint8 and its mips down to 1 x 1, each the 2 x 2 box average of the one above."""
    levels = [image]
    current = image.astype(np.float32)
    while max(current.shape[:2]) > 1:
        h, w = current.shape[:2]
        h2, w2 = max(1, h // 2), max(1, w // 2)
        current = current[: h2 * 2 if h > 1 else 1, : w2 * 2 if w > 1 else 1]
        current = current.reshape(h2, current.shape[0] // h2, w2, current.shape[1] // w2, -1).mean((1, 3))
        levels.append(np.clip(np.rint(current), 0, 255).astype(np.uint8))
    return levels


def encode_bc7(rgba: np.ndarray) -> bytes:
    """BC7 blocks of one (H, W, 4) uint8 level (padded to whole 4 x 4 blocks by repeating its edge)."""
    import etcpak

    h, w = rgba.shape[:2]
    ph, pw = -h % 4, -w % 4
    padded = np.pad(rgba, ((0, ph), (0, pw), (0, 0)), mode="edge") if ph or pw else rgba
    return etcpak.compress_bc7(np.ascontiguousarray(padded).tobytes(), padded.shape[1], padded.shape[0])


def dds_bytes(rgba: np.ndarray) -> bytes:
    """A DDS file (DX10 header, BC7_UNORM, full mip chain) of an (H, W, 4) uint8 image."""
    if rgba.ndim != 3 or rgba.shape[2] != 4 or rgba.dtype != np.uint8:
        raise ValueError("dds_bytes takes an (H, W, 4) uint8 image")
    h, w = rgba.shape[:2]
    levels = mip_chain(rgba)
    blocks = [encode_bc7(level) for level in levels]
    pixel_format = struct.pack("<II4sIIIII", 32, _DDPF_FOURCC, b"DX10", 0, 0, 0, 0, 0)
    header = struct.pack("<IIIIIII", 124, _DDSD, h, w, len(blocks[0]), 0, len(levels)) + b"\0" * 44
    header += pixel_format + struct.pack("<IIIII", _DDSCAPS, 0, 0, 0, 0)
    dx10 = struct.pack("<IIIII", DXGI_FORMAT_BC7_UNORM, 3, 0, 1, 0)
    return b"DDS " + header + dx10 + b"".join(blocks)


def write_dds(path: Path | str, rgba: np.ndarray) -> int:
    """Write :func:`dds_bytes` through a temporary file and a rename; returns the file's size in bytes."""
    path = Path(path)
    data = dds_bytes(rgba)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.parent / f".{path.name}.{os.getpid()}-{secrets.token_hex(4)}.facerig-tmp.dds"
    try:
        tmp.write_bytes(data)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return len(data)


def read_dds(path: Path | str, decoder: str = "oiio") -> np.ndarray:
    """The top level of a BC7 DDS as (H, W, 4) uint8 RGBA, decoded by OpenImageIO (``oiio``) or by
    texture2ddecoder (``texture2ddecoder``, from the file's first level of blocks)."""
    path = Path(path)
    if decoder == "oiio":
        import OpenImageIO as oiio

        image = oiio.ImageBuf(str(path))
        pixels = image.get_pixels(oiio.UINT8)
        if image.has_error or pixels is None:
            raise FaceRigError(f"{path}: not a DDS OpenImageIO can read ({image.geterror().strip()})")
        pixels = np.asarray(pixels)
        if pixels.shape[2] == 3:
            pixels = np.concatenate([pixels, np.full(pixels.shape[:2] + (1,), 255, np.uint8)], axis=2)
        return pixels
    import texture2ddecoder

    data = path.read_bytes()
    if data[:4] != b"DDS " or data[84:88] != b"DX10":
        raise FaceRigError(f"{path}: not a DDS file with a DX10 header")
    h, w = struct.unpack("<II", data[12:20])
    if struct.unpack("<I", data[128:132])[0] != DXGI_FORMAT_BC7_UNORM:
        raise FaceRigError(f"{path}: not BC7_UNORM")
    size = ((w + 3) // 4) * ((h + 3) // 4) * 16
    bgra = np.frombuffer(texture2ddecoder.decode_bc7(data[148:148 + size], (w + 3) // 4 * 4, (h + 3) // 4 * 4),
                         np.uint8).reshape((h + 3) // 4 * 4, (w + 3) // 4 * 4, 4)[:h, :w]
    return np.ascontiguousarray(bgra[..., [2, 1, 0, 3]])
