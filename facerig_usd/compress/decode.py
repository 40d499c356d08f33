"""The read side of a compressed actor: a FaceRigPCABasis from its DDS files and attributes, and any shape's map
rebuilt from them as the realtime shader does it (the talk's "Reconstruction": ``mean + sum_k sum_r w[k, r]
mask_r basis_k``, the mean being the regular map sampled in the zoom window). Used by the tests, the benchmark
and the renderer to check what was written, not what was fitted in memory."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from pxr import Usd

from facerig_usd.actor import RIG_MESH
from facerig_usd.compress.bc7 import read_dds
from facerig_usd.compress.textures import resize, sample_window, srgb_decode_codes, unpack_components
from facerig_usd.errors import FaceRigError

__all__ = ["LoadedBasis", "load_basis"]

_CHANNEL = {"r": 0, "g": 1, "b": 2, "a": 3}


@dataclass
class LoadedBasis:
    """``mean`` (size, size, C) the mean at the zoomed texels, ``basis`` (K, size * size), ``masks`` (R, size *
    size) sampled at the zoomed texels, ``weights`` {shape: (C, R, K)}, ``mean_full`` the mean's whole map."""

    channel: str
    size: int
    mean: np.ndarray
    basis: np.ndarray
    masks: np.ndarray
    weights: dict[str, np.ndarray]
    window: tuple[float, float, float, float]
    mean_full: np.ndarray | None = None

    def shape_map(self, shape: str) -> np.ndarray:
        """(size, size, C) the shape's map in the zoom window, rebuilt from the textures and its weights."""
        if shape not in self.weights:
            raise FaceRigError(f"the {self.channel} basis has no weights for shape '{shape}' "
                               f"(it has {', '.join(self.weights)})")
        return self.map_of(self.weights[shape])

    def map_of(self, w: np.ndarray) -> np.ndarray:
        """(size, size, C) the map in the zoom window of regional weights ``w`` (C, R, K): a shape's, or a
        solved frame's (FaceRigTextureWeights)."""
        w = np.asarray(w, np.float64).reshape(-1, len(self.masks), len(self.basis))
        out = self.mean.reshape(-1, self.mean.shape[-1]).copy()
        for c in range(w.shape[0]):
            per_texel = np.einsum("rk,rt->kt", w[c], self.masks)     # each component's weight at each texel
            out[:, c] += (per_texel * self.basis).sum(0)
        return out.reshape(self.mean.shape)


    def full_map_of(self, w: np.ndarray) -> np.ndarray:
        """The whole map of regional weights ``w``: the mean, plus inside the zoom window the change the
        components make there, sampled bilinearly as a shader does; as large as ``mean_full`` or as it takes for
        the window to keep the components' resolution, whichever is larger."""
        import cv2

        delta = (self.map_of(w) - self.mean).astype(np.float32)
        u0, v0, u1, v1 = self.window
        h, w_ = self.mean_full.shape[:2]
        # the components' texels across the window, on their grid where the window lies on the map's texels (a
        # crop does): sampling the map again (a renderer's bilinear filter) then changes the change least
        scale = max(1.0, self.size / max((u1 - u0) * w_, 1e-9), self.size / max((v1 - v0) * h, 1e-9))
        h, w_ = int(round(h * scale)), int(round(w_ * scale))
        full = cv2.resize(np.asarray(self.mean_full, np.float32), (w_, h), interpolation=cv2.INTER_LINEAR)
        full = full.reshape(h, w_, -1)
        u = (np.arange(w_) + 0.5) / w_
        v = 1.0 - (np.arange(h) + 0.5) / h
        x = np.broadcast_to(((u - u0) / (u1 - u0) * self.size - 0.5)[None, :], (h, w_)).astype(np.float32)
        y = np.broadcast_to(((v1 - v) / (v1 - v0) * self.size - 0.5)[:, None], (h, w_)).astype(np.float32)
        inside = ((u >= u0) & (u <= u1))[None, :] & ((v >= v0) & (v <= v1))[:, None]
        change = cv2.remap(delta, x, y, interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        full[inside] += change.reshape(h, w_, -1)[inside]
        return full


def _path(asset, what: str) -> Path:
    if not asset or not asset.resolvedPath:
        raise FaceRigError(f"{what}: texture @{getattr(asset, 'path', '')}@ does not exist")
    return Path(asset.resolvedPath)


def load_basis(prim: Usd.Prim, decoder: str = "oiio") -> LoadedBasis:
    """A basis prim and its textures, decoded by OpenImageIO (``oiio``) or texture2ddecoder."""
    where = str(prim.GetPath())
    channel = prim.GetAttribute("channel").Get()
    size = int(prim.GetAttribute("resolution").Get()[0])
    count = int(prim.GetAttribute("componentCount").Get())
    channels = int(prim.GetAttribute("sampleChannels").Get() or 1)
    window = tuple(float(x) for x in prim.GetAttribute("zoomWindow").Get())
    mean_codes = read_dds(_path(prim.GetAttribute("meanTexture").Get(), where), decoder)
    picks = [_CHANNEL[c] for c in (prim.GetAttribute("meanChannels").Get() or ["r", "g", "b", "a"][:channels])]
    if prim.GetAttribute("meanColorSpace").Get() == "sRGB":
        mean_full = srgb_decode_codes(mean_codes[..., picks])
    else:
        mean_full = mean_codes[..., picks].astype(np.float32) / 255.0
    mean = sample_window(mean_full, window, size)
    textures = [read_dds(_path(a, where), decoder) for a in prim.GetAttribute("basisTextures").Get()]
    scale = np.asarray(prim.GetAttribute("quantizeScale").Get(), np.float64)
    bias = np.asarray(prim.GetAttribute("quantizeBias").Get(), np.float64)
    planes = unpack_components(textures, count).astype(np.float64) / 255.0 * scale + bias
    basis = planes.reshape(-1, count).T
    regions = list(prim.GetAttribute("regionNames").Get())
    mask_planes = []
    head = prim.GetStage().GetPrimAtPath(RIG_MESH)
    if not head or not head.HasAttribute(f"faceRegion:{regions[0]}:maskTexture"):
        raise FaceRigError(f"{where}: {RIG_MESH} holds no mask texture of region '{regions[0]}'")
    cache: dict[str, np.ndarray] = {}
    for region in regions:
        path = _path(head.GetAttribute(f"faceRegion:{region}:maskTexture").Get(), f"region '{region}'")
        if str(path) not in cache:
            cache[str(path)] = read_dds(path, decoder)
        pick = _CHANNEL[head.GetAttribute(f"faceRegion:{region}:maskChannel").Get() or "r"]
        mask_planes.append(cache[str(path)][..., pick].astype(np.float32) / 255.0)
    masks = resize(np.stack(mask_planes, -1), size).reshape(-1, len(regions)).T.astype(np.float64)
    shapes = list(prim.GetAttribute("shapeNames").Get() or [])
    flat = np.asarray(prim.GetAttribute("shapeWeights").Get() or [], np.float64)
    weights = dict(zip(shapes, flat.reshape(len(shapes), channels, len(regions), count))) if shapes else {}
    return LoadedBasis(channel, size, mean, basis, masks, weights, window, mean_full)
