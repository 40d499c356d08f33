"""Compression's PCA at the talk's scale: quality against the truncated SVD, regional against global weights,
BC7 after the basis is quantised, and the time of each PCA against numpy's SVD and a randomized SVD.

    python benchmarks/bench_compress.py              # every ICT expression's albedo at 1k (24 shapes, 72 rows)
    python benchmarks/bench_compress.py --quick      # 256 texels a side: seconds
    python benchmarks/bench_compress.py --json       # one JSON object

The maps: the synthetic actor's true albedo in rig UVs (``SkinTexture.albedo``: pores, painted dots, and per
expression the wrinkles and blood flow its strain makes), for the neutral and every expression the ICT head
offers as a scan (24; the procedural head's 5 without it), the neutral as the mean. The PCA's rows are (shape, colour channel): the
talk's "SVD will solve all 210 columns" for 70 maps. Errors are Frobenius norms over the layout's texels.
The compression stage itself (reading map sets, writing BC7 bases into USD) is not built yet; this measures
the algorithms it will run (``facerig_usd.compress.pca``, ``facerig_usd.compress.bc7``).
"""
from __future__ import annotations

import argparse
import json
import resource
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_align import ICT  # noqa: E402


def randomized_svd(data: np.ndarray, rank: int, oversample: int = 10, power: int = 2, seed: int = 0):
    """Halko, Martinsson and Tropp, "Finding structure with randomness" (SIAM Review 2011), Algorithm 4.4:
    the baseline a randomized SVD gives."""
    rng = np.random.default_rng(seed)
    sketch = data @ rng.standard_normal((data.shape[1], rank + oversample)).astype(data.dtype)
    q, _ = np.linalg.qr(sketch)
    for _ in range(power):
        q, _ = np.linalg.qr(data @ (data.T @ q))
    u, s, vt = np.linalg.svd(q.T @ data, full_matrices=False)
    return (q @ u)[:, :rank], s[:rank], vt[:rank]


def _maps(size: int, limit: int | None):
    from facerig_usd.geometry.raster import interpolate
    from facerig_usd.samples.heads import ict_head, procedural_head
    from facerig_usd.samples.scans import SkinTexture

    head = ict_head(ICT) if ICT.exists() else procedural_head()
    skin = SkinTexture(head, size, seed=0)
    names = sorted(head.expressions)[:limit]
    neutral = skin.albedo(np.zeros_like(head.vertices))
    maps = [skin.albedo(head.expression_offsets(head.expressions[n])) for n in names]
    layout = skin.ids >= 0
    masks = interpolate(skin.ids, skin.bary, head.region_weights[head.triangles])   # (S, S, R)
    return names, neutral, maps, layout, masks


def run(size: int, limit: int | None) -> dict:
    import colour

    from facerig_usd.compress.bc7 import dequantize, quantize, read_dds, write_dds
    from facerig_usd.compress.pca import gram_pca, iterative_pca, project, reconstruct, regional_weights

    start = time.perf_counter()
    names, neutral, maps, layout, masks = _maps(size, limit)
    made = time.perf_counter() - start
    texels = np.flatnonzero(layout.ravel())
    # rows: (shape, channel), columns: the layout's texels
    data = np.stack([(m - neutral).reshape(-1, 3)[texels, c] for m in maps for c in range(3)]).astype(np.float32)
    region_masks = masks.reshape(-1, masks.shape[-1])[texels].T.astype(np.float64)
    total = float((data.astype(np.float64) ** 2).sum())
    out: dict = {"shapes": len(maps), "rows": int(len(data)), "texels": int(len(texels)), "size": size,
                 "make_seconds": made}

    t = time.perf_counter()
    singular = np.linalg.svd(data, compute_uv=False)
    out["svd_seconds"] = time.perf_counter() - t
    t = time.perf_counter()
    randomized_svd(data, 12)
    out["randomized_svd_seconds"] = time.perf_counter() - t

    quality = {}
    for k in (4, 8, 12):
        optimum = float(np.sqrt((singular[k:].astype(np.float64) ** 2).sum()))
        t = time.perf_counter()
        basis, _ = iterative_pca(data, k)
        iterative_seconds = time.perf_counter() - t
        residual = float(np.linalg.norm(data - project(data, basis) @ basis))
        t = time.perf_counter()
        blocks = lambda: (data[:, i:i + (1 << 18)] for i in range(0, data.shape[1], 1 << 18))  # noqa: E731
        basis_of, values, weights = gram_pca(blocks, len(data), k)
        gram_basis = np.concatenate([basis_of(b) for b in blocks()], axis=1)
        gram_seconds = time.perf_counter() - t
        gram_residual = float(np.linalg.norm(data - weights @ gram_basis))
        quality[k] = {"iterative_over_optimal": residual / optimum, "gram_over_optimal": gram_residual / optimum,
                      "iterative_seconds": iterative_seconds, "gram_seconds": gram_seconds,
                      "captured_energy": float(values.sum() / total)}
    out["quality"] = quality
    out["global_over_optimal"] = quality[12]["gram_over_optimal"]
    out["pca_seconds"] = quality[12]["gram_seconds"]
    out["iterative_seconds"] = quality[12]["iterative_seconds"]

    # regional against global weights, the same 12 components
    basis = gram_basis
    regional = regional_weights(data, basis, region_masks)
    global_error = data - project(data, basis) @ basis
    regional_error = data - reconstruct(0.0, basis, regional, region_masks)
    per_region = []
    for r in range(len(region_masks)):
        weight = region_masks[r]
        g = float(np.sqrt(((global_error ** 2) * weight).sum()))
        q = float(np.sqrt(((regional_error ** 2) * weight).sum()))
        per_region.append(q / g if g > 0 else 1.0)
    out["regional_over_global_per_region"] = per_region
    out["regional_over_global_worst"] = max(per_region)
    out["regional_over_global_total"] = float(np.linalg.norm(regional_error) / np.linalg.norm(global_error))

    # BC7: the 12 components quantised, packed four to an RGBA texture, encoded, decoded, reconstructed
    side = size
    image = np.zeros((len(basis), side * side))
    image[:, texels] = basis
    stack = image.T.reshape(side, side, len(basis))
    decoded = np.zeros_like(stack)
    mb = 0.0
    with tempfile.TemporaryDirectory() as tmp:
        for start_k in range(0, len(basis), 4):
            piece = stack[..., start_k:start_k + 4]
            piece = np.concatenate([piece, np.zeros(piece.shape[:2] + (4 - piece.shape[2],))], axis=2)
            codes, scale, bias = quantize(piece)
            mb += write_dds(Path(tmp) / f"basis{start_k}.dds", codes) / 1e6
            back = dequantize(read_dds(Path(tmp) / f"basis{start_k}.dds"), scale, bias)
            decoded[..., start_k:start_k + 4] = back[..., :min(4, len(basis) - start_k)]
    bc7_basis = decoded.reshape(-1, len(basis)).T[:, texels]
    exact = reconstruct(0.0, basis, regional, region_masks) + 0.0
    compressed = reconstruct(0.0, bc7_basis, regional, region_masks)
    mean = np.stack([neutral.reshape(-1, 3)[texels, c] for c in range(3)])
    shapes = len(maps)
    exact_rgb = exact.reshape(shapes, 3, -1) + mean[None]
    bc7_rgb = compressed.reshape(shapes, 3, -1) + mean[None]
    mse = float(((np.clip(bc7_rgb, 0, 1) - np.clip(exact_rgb, 0, 1)) ** 2).mean())
    out["bc7_psnr_db"] = 10 * np.log10(1.0 / max(mse, 1e-20))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")

        def lab(rgb):
            return colour.XYZ_to_Lab(colour.RGB_to_XYZ(np.clip(rgb, 0, 1), "sRGB", apply_cctf_decoding=False))
        # every 8th texel: colour-science's CIEDE2000 makes a dozen temporaries the size of its input
        de = colour.delta_E(lab(np.moveaxis(bc7_rgb[..., ::8], 1, -1)), lab(np.moveaxis(exact_rgb[..., ::8], 1, -1)),
                            method="CIE 2000")
    out["bc7_de2000_mean"] = float(de.mean())
    out["bc7_basis_mb"] = mb
    out["peak_gb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--size", type=int, default=1024, help="texels a side of the maps (default 1024)")
    parser.add_argument("--shapes", type=int, default=None, help="at most this many expressions (default all)")
    parser.add_argument("--quick", action="store_true", help="256 texels a side")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args()
    warnings.filterwarnings("ignore", module="colour")   # it warns on import that matplotlib is missing
    result = run(256 if args.quick else args.size, args.shapes)
    if args.json:
        print(json.dumps(result, indent=2))
        return
    print(f"{result['shapes']} shapes x 3 channels = {result['rows']} rows of {result['texels']:,} texels "
          f"({result['size']} a side)")
    print(f"  {'k':>3} {'iterative/SVD':>14} {'Gram/SVD':>9} {'energy':>7} {'iterative s':>11} {'Gram s':>7}")
    for k, q in result["quality"].items():
        print(f"  {k:>3} {q['iterative_over_optimal']:14.5f} {q['gram_over_optimal']:9.5f} {q['captured_energy']:7.4f} "
              f"{q['iterative_seconds']:11.2f} {q['gram_seconds']:7.2f}")
    print(f"  numpy SVD {result['svd_seconds']:.2f} s, randomized SVD (rank 12) {result['randomized_svd_seconds']:.2f} s, "
          f"Gram PCA {result['pca_seconds']:.2f} s ({result['svd_seconds'] / result['pca_seconds']:.1f}x faster than "
          f"the SVD)")
    print("  regional / global error per region: " + ", ".join(f"{r:.3f}" for r in
                                                              result["regional_over_global_per_region"])
          + f" (all: {result['regional_over_global_total']:.3f})")
    print(f"  BC7 of the basis: {result['bc7_psnr_db']:.1f} dB, CIEDE2000 {result['bc7_de2000_mean']:.3f} against the "
          f"unquantised reconstruction; {result['bc7_basis_mb']:.2f} MB of DDS; peak {result['peak_gb']:.2f} GB")


if __name__ == "__main__":
    main()
