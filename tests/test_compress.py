"""The compression stage's PCA against numpy's SVD (Eckart-Young) and the regional weights' promises."""
from __future__ import annotations

import numpy as np
import pytest

from facerig_usd.compress.pca import (gram_pca, iterative_pca, project, reconstruct, regional_fit,
                                      regional_weights)


def _shapes(count: int = 20, texels: int = 3000, rank: int = 30, seed: int = 0) -> np.ndarray:
    """Shapes minus the mean with a decaying spectrum, like maps of expressions."""
    rng = np.random.default_rng(seed)
    left = rng.standard_normal((count, rank))
    right = rng.standard_normal((rank, texels))
    return (left * 0.7 ** np.arange(rank)) @ right


def _svd_residual(data: np.ndarray, k: int) -> float:
    singular = np.linalg.svd(data, compute_uv=False)
    return float(np.sqrt((singular[k:] ** 2).sum()))


@pytest.mark.parametrize("k", [4, 8, 12])
def test_iterative_and_gram_pca_reach_the_truncated_svd(k):
    data = _shapes()
    optimum = _svd_residual(data, k)
    basis, values = iterative_pca(data, k)
    np.testing.assert_allclose(basis @ basis.T, np.eye(k), atol=1e-8)
    residual = np.linalg.norm(data - project(data, basis) @ basis)
    assert residual <= optimum * 1.005
    blocks = lambda: (data[:, i:i + 512] for i in range(0, data.shape[1], 512))  # noqa: E731
    basis_of, gram_values, weights = gram_pca(blocks, len(data), k)
    gram_basis = np.concatenate([basis_of(b) for b in blocks()], axis=1)
    assert np.linalg.norm(data - weights @ gram_basis) <= optimum * 1.005
    np.testing.assert_allclose(weights, project(data, gram_basis), atol=1e-8)
    np.testing.assert_allclose(gram_values, values, rtol=1e-6)


def test_regional_weights_keep_one_region_s_change_out_of_the_others():
    """A shape that moves only the forehead (FACS 02) must leave the chin's texels as they were, and one that
    moves only the chin (FACS 27) the forehead's: with global weights a component shared by both cannot."""
    texels = 2000
    rng = np.random.default_rng(3)
    pattern = rng.standard_normal(texels)
    forehead = np.zeros(texels)
    forehead[:1000] = 1.0
    masks = np.stack([forehead, 1.0 - forehead])
    stretch = 3.0 * pattern                               # the whole face: what makes the first component shared
    brow_raise = pattern * forehead                      # the forehead moves, the chin not
    chin_raise = 0.8 * pattern * (1.0 - forehead)
    data = np.stack([stretch, brow_raise, chin_raise])
    basis, _ = iterative_pca(data, 1)
    weights = regional_weights(data, basis, masks)
    rebuilt = reconstruct(np.zeros(texels), basis, weights, masks)
    assert np.abs(rebuilt[1, 1000:]).max() < 1e-9 and np.abs(rebuilt[2, :1000]).max() < 1e-9
    np.testing.assert_allclose(rebuilt, data, atol=1e-9)
    global_rebuilt = reconstruct(np.zeros(texels), basis, project(data, basis))
    assert np.abs(global_rebuilt[1, 1000:]).max() > 0.1   # the global weights smear it over both


@pytest.mark.parametrize("method", ["joint", "localized"])
def test_regional_weights_are_never_worse_than_global_at_the_same_basis(method):
    data = _shapes(count=12, texels=1500, seed=5)
    rng = np.random.default_rng(1)
    soft = rng.random((4, 1500))
    masks = soft / soft.sum(0)                              # a partition of unity, as the rig's regions
    basis, _ = iterative_pca(data, 6)
    weights, residual = regional_fit(data, basis, masks, chunk=400, method=method)
    rebuilt_error = data - reconstruct(0, basis, weights, masks)
    np.testing.assert_allclose(residual, (rebuilt_error ** 2).sum(1), rtol=1e-8)   # the residual it reports
    global_error = np.linalg.norm(data - reconstruct(0, basis, project(data, basis)))
    assert np.linalg.norm(rebuilt_error) <= global_error + 1e-9
    with pytest.raises(ValueError, match="unknown regional method 'nearest'"):
        regional_fit(data, basis, masks, method="nearest")


def test_dds_round_trip_through_both_decoders_within_bc7_s_error(tmp_path):
    import cv2

    from facerig_usd.compress.bc7 import dequantize, quantize, read_dds, write_dds

    rng = np.random.default_rng(7)
    smooth = cv2.GaussianBlur(rng.standard_normal((256, 256, 4)).astype(np.float32), (0, 0), 6.0)
    basis = smooth / np.abs(smooth).max() * 0.3            # signed, like PCA components
    codes, scale, bias = quantize(basis)
    np.testing.assert_allclose(dequantize(codes, scale, bias), basis, atol=scale.max() / 255 / 2 + 1e-9)
    size = write_dds(tmp_path / "basis.dds", codes)
    ours = read_dds(tmp_path / "basis.dds", "oiio")
    theirs = read_dds(tmp_path / "basis.dds", "texture2ddecoder")
    np.testing.assert_array_equal(ours, theirs)           # the two decoders agree bit for bit
    error = ours.astype(float) - codes
    # four unrelated smooth channels in one block are BC7's hard case (measured: 39 dB, at worst 23 codes)
    assert 10 * np.log10(255 ** 2 / (error ** 2).mean()) > 36 and np.abs(error).max() <= 32
    # 4 x 4 blocks of 16 bytes over the mip chain down to 1 x 1, plus the 148-byte header
    levels = [max(1, 256 >> i) for i in range(9)]
    assert size == 148 + sum(((n + 3) // 4) ** 2 * 16 for n in levels)
    import OpenImageIO as oiio
    spec = oiio.ImageInput.open(str(tmp_path / "basis.dds"))
    assert spec.spec().width == 256
    mips = 0
    while spec.seek_subimage(0, mips):
        mips += 1
    spec.close()
    assert mips == 9


def test_an_srgb_dds_reads_the_same_through_both_decoders(tmp_path):
    from facerig_usd.compress.bc7 import dds_info, read_dds, write_dds

    y, x = np.mgrid[0:64, 0:64] / 63.0
    shade = 0.6 + 0.3 * np.sin(6 * x) * np.cos(4 * y)                   # a skin-like colour, lit smoothly
    image = np.stack([200 * shade, 140 * shade, 110 * shade, np.full_like(x, 255)], -1).astype(np.uint8)
    write_dds(tmp_path / "base.dds", image, srgb=True)
    info = dds_info(tmp_path / "base.dds")
    assert (info.width, info.height, info.mips, info.format_name) == (64, 64, 7, "BC7_UNORM_SRGB")
    oiio, t2d = read_dds(tmp_path / "base.dds", "oiio"), read_dds(tmp_path / "base.dds", "texture2ddecoder")
    np.testing.assert_array_equal(oiio, t2d)
    assert np.sqrt(((oiio.astype(float) - image) ** 2).mean()) < 2.0


def test_a_truncated_dds_is_refused_by_name(tmp_path):
    from facerig_usd.compress.bc7 import dds_info, write_dds
    from facerig_usd.errors import FaceRigError

    write_dds(tmp_path / "t.dds", np.zeros((16, 16, 4), np.uint8))
    data = (tmp_path / "t.dds").read_bytes()
    (tmp_path / "t.dds").write_bytes(data[:-40])
    with pytest.raises(FaceRigError, match=r"t\.dds: 328 bytes of blocks, 368 needed for 16 x 16 with 5 mips"):
        dds_info(tmp_path / "t.dds")


def test_sampling_a_window_is_what_a_gpu_reads():
    from facerig_usd.compress.textures import sample_window

    image = np.arange(64, dtype=np.float32).reshape(8, 8, 1)
    np.testing.assert_allclose(sample_window(image, (0, 0, 1, 1), 8), image)   # the whole square: itself
    # the top-left quarter at twice the texels: texel centres fall between source texels, bilinear, clamped
    quarter = sample_window(image, (0, 0.5, 0.5, 1), 8)[..., 0]
    assert quarter[0, 0] == image[0, 0, 0]                                     # clamped at the edge
    np.testing.assert_allclose(quarter[1, 1], 0.5625 * 0 + 0.1875 * 1 + 0.1875 * 8 + 0.0625 * 9)


def test_region_masks_are_a_partition_of_unity_even_between_islands():
    from conftest import flat_grid

    from facerig_usd.compress.textures import region_masks

    _, triangles, grid_uv = flat_grid(6, 1.0)
    uv = grid_uv * 0.5 + 0.25                      # an island in the middle, gutters around it
    weights = np.stack([uv[:, 0], 1 - uv[:, 0]], 1)
    masks = region_masks(uv[triangles], triangles, weights, (0, 0, 1, 1), 16)
    np.testing.assert_allclose(masks.sum(-1), 1.0, atol=1e-6)
    assert masks[8, 0, 0] == pytest.approx(masks[8, 4, 0], abs=0.05)   # the gutter takes the nearest island texel
