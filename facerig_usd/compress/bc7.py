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

__all__ = ["quantize", "dequantize", "mip_chain", "encode_bc7", "decode_bc7", "write_dds", "read_dds", "dds_bytes",
           "dds_info", "DdsInfo", "level_bytes", "DXGI_FORMAT_BC7_UNORM", "DXGI_FORMAT_BC7_UNORM_SRGB", "HEADER_BYTES"]

DXGI_FORMAT_BC7_UNORM = 98
DXGI_FORMAT_BC7_UNORM_SRGB = 99
"""The GPU decodes this one's colour from sRGB before it filters (the diffuse base); the PCA bases are linear."""
HEADER_BYTES = 148
"""``DDS `` magic, DDS_HEADER (124) and DDS_HEADER_DXT10 (20): what a file holds besides its blocks."""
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


def encode_bc7(rgba: np.ndarray, perceptual: bool = False) -> bytes:
    """BC7 blocks of one (H, W, 4) uint8 level (padded to whole 4 x 4 blocks by repeating its edge). Channels
    weigh the same unless ``perceptual`` (etcpak's default, R 128 G 64 B 16 A 32, meant for colour): the PCA
    bases and masks are data, where green is no more important than alpha (HISTORY.md compares the two)."""
    import etcpak

    h, w = rgba.shape[:2]
    ph, pw = -h % 4, -w % 4
    padded = np.pad(rgba, ((0, ph), (0, pw), (0, 0)), mode="edge") if ph or pw else rgba
    params = etcpak.BC7CompressBlockParams()
    if perceptual:
        params.init_perceptual_weights()
    else:
        params.init_linear_weights()
    return etcpak.compress_bc7(np.ascontiguousarray(padded).tobytes(), padded.shape[1], padded.shape[0], params)


def decode_bc7(blocks: bytes, width: int, height: int) -> np.ndarray:
    """(H, W, 4) uint8 RGBA of one level's BC7 blocks, by texture2ddecoder (which returns BGRA)."""
    import texture2ddecoder

    w4, h4 = (width + 3) // 4 * 4, (height + 3) // 4 * 4
    bgra = np.frombuffer(texture2ddecoder.decode_bc7(blocks[:w4 * h4], w4, h4), np.uint8).reshape(h4, w4, 4)
    return np.ascontiguousarray(bgra[:height, :width][..., [2, 1, 0, 3]])


def dds_bytes(rgba: np.ndarray, *, srgb: bool = False) -> bytes:
    """A DDS file (DX10 header, BC7_UNORM or with ``srgb`` BC7_UNORM_SRGB, full mip chain) of an (H, W, 4)
    uint8 image. The mips of an sRGB image are averaged as stored codes, as most texture tools do; an sRGB
    image is a colour, encoded with the perceptual channel weights."""
    if rgba.ndim != 3 or rgba.shape[2] != 4 or rgba.dtype != np.uint8:
        raise ValueError("dds_bytes takes an (H, W, 4) uint8 image")
    h, w = rgba.shape[:2]
    levels = mip_chain(rgba)
    blocks = [encode_bc7(level, perceptual=srgb) for level in levels]
    pixel_format = struct.pack("<II4sIIIII", 32, _DDPF_FOURCC, b"DX10", 0, 0, 0, 0, 0)
    header = struct.pack("<IIIIIII", 124, _DDSD, h, w, len(blocks[0]), 0, len(levels)) + b"\0" * 44
    header += pixel_format + struct.pack("<IIIII", _DDSCAPS, 0, 0, 0, 0)
    dx10 = struct.pack("<IIIII", DXGI_FORMAT_BC7_UNORM_SRGB if srgb else DXGI_FORMAT_BC7_UNORM, 3, 0, 1, 0)
    return b"DDS " + header + dx10 + b"".join(blocks)


def write_dds(path: Path | str, rgba: np.ndarray | bytes, *, srgb: bool = False) -> int:
    """Write :func:`dds_bytes` of ``rgba`` (or a DDS file's bytes already made) through a temporary file and a
    rename; returns the file's size in bytes."""
    path = Path(path)
    data = rgba if isinstance(rgba, bytes) else dds_bytes(rgba, srgb=srgb)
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
    info = dds_info(path)
    data = path.read_bytes()
    return decode_bc7(data[HEADER_BYTES:], info.width, info.height)


class DdsInfo:
    """What a BC7 DDS file's header says: size, mip count, DXGI format, and the bytes of its blocks."""

    def __init__(self, width: int, height: int, mips: int, dxgi_format: int, payload_bytes: int) -> None:
        self.width, self.height, self.mips = width, height, mips
        self.dxgi_format, self.payload_bytes = dxgi_format, payload_bytes

    @property
    def format_name(self) -> str:
        return "BC7_UNORM_SRGB" if self.dxgi_format == DXGI_FORMAT_BC7_UNORM_SRGB else "BC7_UNORM"


def level_bytes(width: int, height: int, mips: int) -> int:
    """The BC7 blocks of a full chain of ``mips`` levels (16 bytes per 4 x 4 block, at least one a level)."""
    total = 0
    for level in range(mips):
        w, h = max(1, width >> level), max(1, height >> level)
        total += ((w + 3) // 4) * ((h + 3) // 4) * 16
    return total


def dds_info(path: Path | str) -> DdsInfo:
    """The header of a BC7 DDS file with a DX10 header, checked against the file's length."""
    path = Path(path)
    with open(path, "rb") as handle:
        head = handle.read(HEADER_BYTES)
        handle.seek(0, os.SEEK_END)
        length = handle.tell()
    if len(head) < HEADER_BYTES or head[:4] != b"DDS " or head[84:88] != b"DX10":
        raise FaceRigError(f"{path}: not a DDS file with a DX10 header")
    h, w = struct.unpack("<II", head[12:20])
    mips = max(1, struct.unpack("<I", head[28:32])[0])
    dxgi = struct.unpack("<I", head[128:132])[0]
    if dxgi not in (DXGI_FORMAT_BC7_UNORM, DXGI_FORMAT_BC7_UNORM_SRGB):
        raise FaceRigError(f"{path}: DXGI format {dxgi}, not BC7_UNORM (98) or BC7_UNORM_SRGB (99)")
    payload = length - HEADER_BYTES
    if payload < level_bytes(w, h, mips):
        raise FaceRigError(f"{path}: {payload} bytes of blocks, {level_bytes(w, h, mips)} needed for {w} x {h} "
                           f"with {mips} mips (truncated?)")
    return DdsInfo(w, h, mips, dxgi, payload)
