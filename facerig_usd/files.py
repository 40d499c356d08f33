"""Reading user files safely, and writing images whole or not at all: only regular files, within a size cap, every failure one FaceRigError line.

A FIFO would block a reader forever and ``/dev/zero`` never ends; a 1 MB PNG can decode to 20000 x 20000
texels. These helpers refuse what is not a regular file, files past a cap, images past a texel count, and
name the file and the problem in the message.
"""
from __future__ import annotations

import json
import os
import stat
import sys
from pathlib import Path
from typing import Any

import numpy as np

from facerig_usd.errors import FaceRigError

__all__ = ["regular_file", "read_json", "read_image", "write_image", "image_spec", "MAX_JSON_BYTES", "MAX_IMAGE_SIDE",
           "MAX_IMAGE_TEXELS"]

MAX_JSON_BYTES = 64 << 20
"""Marker, joint and manifest files are small; past this a JSON file is refused."""
MAX_IMAGE_SIDE = 32768
MAX_IMAGE_TEXELS = 16384 * 16384
"""A scan texture may be 16k x 16k (3 GB as float RGB); past either cap it is refused before it is decoded."""


def regular_file(path: Path | str, what: str, max_bytes: int | None = None) -> Path:
    """``path`` when it is a regular file (symlinks followed) no larger than ``max_bytes``."""
    path = Path(path)
    try:
        info = path.stat()
    except FileNotFoundError:
        raise FaceRigError(f"{path}: {what} does not exist") from None
    except OSError as exc:
        raise FaceRigError(f"{path}: {what} cannot be read ({exc.strerror})") from None
    if stat.S_ISDIR(info.st_mode):
        raise FaceRigError(f"{path}: {what} is a directory, not a file")
    if not stat.S_ISREG(info.st_mode):
        raise FaceRigError(f"{path}: {what} is not a regular file (a device, FIFO or socket)")
    if max_bytes is not None and info.st_size > max_bytes:
        raise FaceRigError(f"{path}: {what} is {info.st_size / 2**20:.1f} MiB, more than the "
                           f"{max_bytes / 2**20:.0f} MiB such a file may be")
    if not os.access(path, os.R_OK):
        raise FaceRigError(f"{path}: {what} is not readable (permission denied)")
    return path


def _no_constants(name: str):
    raise ValueError(f"{name} is not a JSON number")


def _unique_keys(pairs: list) -> dict:
    keys = [k for k, _ in pairs]
    if len(set(keys)) != len(keys):
        raise ValueError(f"key {next(k for k in keys if keys.count(k) > 1)!r} appears twice")
    return dict(pairs)


def read_json(path: Path | str, what: str) -> Any:
    """The JSON value in a regular file of at most :data:`MAX_JSON_BYTES`; NaN/Infinity literals (which
    Python's json accepts) and repeated keys (the last would silently win) are refused."""
    path = regular_file(path, what, MAX_JSON_BYTES)
    try:
        return json.loads(path.read_bytes().decode("utf-8"), parse_constant=_no_constants,
                          object_pairs_hook=_unique_keys)
    except UnicodeDecodeError:
        raise FaceRigError(f"{path}: {what} is not UTF-8 text") from None
    except json.JSONDecodeError as exc:
        raise FaceRigError(f"{path}: {what} is not valid JSON ({exc.msg} at line {exc.lineno} column "
                           f"{exc.colno})") from None
    except ValueError as exc:
        raise FaceRigError(f"{path}: {what} is not valid JSON ({exc})") from None
    except RecursionError:
        raise FaceRigError(f"{path}: {what} nests its arrays and objects too deeply to read (Python's JSON reader "
                           f"takes about {sys.getrecursionlimit()} levels; a {what} needs a handful)") from None


def image_spec(path: Path | str, what: str) -> tuple[int, int, int, bool]:
    """(width, height, channels, floating) of an image from its header, checked against the caps, without
    decoding; ``floating``: its texels are floating point (EXR, float TIFF), so they may hold NaN."""
    import OpenImageIO as oiio

    path = regular_file(path, what)
    reader = oiio.ImageInput.open(str(path))
    if reader is None:
        raise FaceRigError(f"{path}: {what} is not an image OpenImageIO can read ({_oiio_error(oiio)})")
    try:
        spec = reader.spec()
        width, height, channels = int(spec.width), int(spec.height), int(spec.nchannels)
        floating = spec.format.basetype in (oiio.FLOAT, oiio.HALF, oiio.DOUBLE)
    finally:
        reader.close()
    if width <= 0 or height <= 0 or channels <= 0:
        raise FaceRigError(f"{path}: {what} has no pixels ({width} x {height}, {channels} channels)")
    if max(width, height) > MAX_IMAGE_SIDE or width * height > MAX_IMAGE_TEXELS:
        raise FaceRigError(f"{path}: {what} is {width} x {height} texels, more than the {MAX_IMAGE_TEXELS:,} "
                           f"(at most {MAX_IMAGE_SIDE} a side) a texture may have")
    return width, height, channels, floating


def _oiio_error(oiio) -> str:
    message = oiio.geterror().strip().splitlines()
    return message[0] if message else "unknown format"


def read_image(path: Path | str, what: str) -> np.ndarray:
    """An (H, W, 3) float32 image, as stored (no colour conversion): grey is repeated to RGB, alpha dropped.
    Refused when it cannot be decoded, is over the caps, or holds a NaN or infinite texel."""
    import OpenImageIO as oiio

    width, height, channels, _ = image_spec(path, what)
    image = oiio.ImageBuf(str(path))
    pixels = image.get_pixels(oiio.FLOAT)
    if image.has_error or pixels is None:
        raise FaceRigError(f"{path}: {what} cannot be decoded ({image.geterror().strip() or 'truncated?'})")
    pixels = np.asarray(pixels, dtype=np.float32).reshape(height, width, channels)
    if channels in (1, 2):   # grey, grey + alpha
        pixels = np.repeat(pixels[..., :1], 3, axis=2)
    pixels = pixels[..., :3]
    if not np.isfinite(pixels).all():
        bad = np.argwhere(~np.isfinite(pixels).all(-1))[0]
        raise FaceRigError(f"{path}: {what} has a NaN or infinite texel (row {bad[0]}, column {bad[1]})")
    return np.ascontiguousarray(pixels)


def write_image(path: Path | str, pixels: np.ndarray, *, srgb: bool = False, half: bool = False,
                channel_names: list[str] | None = None) -> Path:
    """Write float pixels (H, W, C) as an 8-bit PNG (sRGB-encoded with ``srgb``) or an EXR (32-bit float, or
    16-bit ``half``; zip compressed), through a temporary file and a rename, so a reader never sees half an
    image. EXRs get a fixed DateTime: OpenImageIO stamps the clock otherwise, and the same input should give
    the same bytes."""
    import secrets

    import OpenImageIO as oiio

    path = Path(path)
    pixels = np.ascontiguousarray(pixels, dtype=np.float32)
    if pixels.ndim == 2:
        pixels = pixels[..., None]
    if srgb:
        pixels = np.where(pixels <= 0.0031308, 12.92 * pixels, 1.055 * np.power(np.maximum(pixels, 0), 1 / 2.4)
                          - 0.055).astype(np.float32)
    fmt = oiio.UINT8 if path.suffix == ".png" else (oiio.HALF if half else oiio.FLOAT)
    spec = oiio.ImageSpec(pixels.shape[1], pixels.shape[0], pixels.shape[2], fmt)
    if path.suffix == ".exr":
        spec.attribute("compression", "zip")
        spec.attribute("DateTime", "2000:01:01 00:00:00")
        if channel_names:
            spec.channelnames = tuple(channel_names)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise FaceRigError(f"{path.parent}: cannot create the folder ({exc.strerror})") from None
    tmp = path.parent / f".{path.name}.{os.getpid()}-{secrets.token_hex(4)}.facerig-tmp{path.suffix}"
    try:
        out = oiio.ImageOutput.create(str(tmp))
        if out is None or not out.open(str(tmp), spec) or not out.write_image(pixels):
            raise FaceRigError(f"{path}: could not be written ({oiio.geterror()})")
        out.close()
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path
