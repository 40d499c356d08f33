"""One channel's regional PCA basis, as the shader will read it: the components from :func:`gram_pca` over the
rows of that channel (one per shape and colour channel, the zoomed neutral subtracted), quantised per component
to 8 bits, packed four to an RGBA texture and BC7 encoded; then decoded again, and the regional weights of
every row fitted to the decoded components and masks, so the weights make up for what BC7 and the quantisation
changed (the talk's "Regions" slides: "find optimal weights for 8 separate masked textures. Least squares").
"""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from facerig_usd.compress.bc7 import HEADER_BYTES, decode_bc7, dds_bytes, dequantize, quantize
from facerig_usd.compress.pca import captured_energy, gram_pca, regional_fit
from facerig_usd.compress.textures import pack_components, unpack_components

__all__ = ["ChannelBasis", "fit_channel", "bc7_round_trip", "BLOCK_TEXELS"]

BLOCK_TEXELS = 1 << 16
"""Texels per block read from the rows (a memory map on disk) at a time."""


@dataclass
class ChannelBasis:
    """A fitted basis: ``basis`` (K, T) the decoded components (what the shader samples), ``files`` the DDS
    bytes of each RGBA texture, ``scale``/``bias`` (K,) the dequantisation, ``weights`` (rows, K, R),
    ``captured`` the share of the rows' energy the components hold, ``residual`` (rows,)
    each row's energy left after the regional fit through the decoded textures, ``energy`` (rows,) each row's."""

    basis: np.ndarray
    files: list[bytes]
    scale: np.ndarray
    bias: np.ndarray
    weights: np.ndarray
    captured: float
    residual: np.ndarray
    energy: np.ndarray


def bc7_round_trip(rgba: np.ndarray, srgb: bool = False) -> tuple[bytes, np.ndarray]:
    """The DDS file of an (H, W, 4) uint8 image and its top level as a GPU decodes it (texture2ddecoder)."""
    data = dds_bytes(rgba, srgb=srgb)
    return data, decode_bc7(data[HEADER_BYTES:], rgba.shape[1], rgba.shape[0])


def fit_channel(rows: np.ndarray, size: int, masks: np.ndarray, components: int, *, method: str = "joint",
                say: Callable[[str], None] | None = None) -> ChannelBasis:
    """The regional PCA of ``rows`` (N, size * size; may be a memory map, read ``BLOCK_TEXELS`` at a time) with
    ``masks`` (R, size * size) as the shader sees them, ``components`` kept (fewer when the rows have less
    rank); ``method`` the regional fit's (:data:`~facerig_usd.compress.pca.REGIONAL_METHODS`)."""
    say = say or (lambda what: None)
    texels = rows.shape[1]

    def blocks():
        for start in range(0, texels, BLOCK_TEXELS):
            yield rows[:, start:start + BLOCK_TEXELS]
    say("PCA")
    basis_of, values, _ = gram_pca(blocks, len(rows), components)
    basis = np.concatenate([basis_of(block) for block in blocks()], axis=1)
    energy = np.zeros(len(rows))
    for block in blocks():
        block = np.asarray(block, np.float64)
        energy += np.einsum("ij,ij->i", block, block)
    if not len(basis):   # every row zero: the channel does not animate
        return ChannelBasis(basis, [], np.zeros(0), np.zeros(0), np.zeros((len(rows), 0, len(masks))), 1.0,
                            energy, energy)
    say("BC7")
    planes = basis.T.reshape(size, size, len(basis))
    codes, scale, bias = quantize(planes)
    files, decoded = [], []
    for image in pack_components(codes):
        data, seen = bc7_round_trip(image)
        files.append(data)
        decoded.append(seen)
    seen_basis = dequantize(unpack_components(decoded, len(basis)), scale, bias)
    seen_basis = seen_basis.reshape(texels, len(basis)).T
    say("regional weights")
    weights, residual = regional_fit(rows, seen_basis, masks, BLOCK_TEXELS, method)
    return ChannelBasis(seen_basis, files, scale, bias, weights, captured_energy(values, energy.sum()),
                        residual, energy)
