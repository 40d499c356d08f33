"""Compression: the PCA's quality against the truncated SVD and regional against global weights (part 1, on
the ICT expressions' albedo), then ``facerig compress`` itself at the talk's scale (part 2: 70 map sets at 2k),
timed as a process of its own with its peak memory, its output read back from the DDS files.

    python benchmarks/bench_compress.py              # part 1 at 1k (24 shapes), part 2: 70 shapes at 2k
    python benchmarks/bench_compress.py --quick      # part 1 at 256, part 2: 12 shapes at 512 (under 2 min)
    python benchmarks/bench_compress.py --json       # one JSON object

Part 1's maps: the synthetic actor's true albedo in rig UVs (``SkinTexture.albedo``: pores, painted dots, and
per expression the wrinkles and blood flow its strain makes), the neutral as the mean; rows are (shape, colour
channel), the talk's "SVD will solve all 210 columns" for 70 maps; errors are Frobenius norms over the layout.

Part 2's map sets (``facerig_usd.samples.mapsets``, the maps stage's layout): per shape the true albedo, the
true tangent-space normal map of its skin detail (pores and strain wrinkles 0.05 mm deep) and the AO of its
deformed rig mesh (Embree, per vertex, interpolated), for the neutral, every ICT expression and pairs of them
up to 70. ``bc7_*`` compare the diffuse rebuilt from the DDS files with the same PCA rebuilt in floats (what
BC7 and the 8-bit quantisation cost); ``total_*`` the rebuilt diffuse with the original maps (the PCA's
truncation too). At the same scale, the Gram PCA of the diffuse rows is timed against one Gram-matrix
eigendecomposition, numpy's SVD and a randomized SVD of the same rows.
"""
from __future__ import annotations

import argparse
import json
import resource
import shutil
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
    localized = regional_weights(data, basis, region_masks, method="localized")
    localized_error = data - reconstruct(0.0, basis, localized, region_masks)
    out["localized_over_global_total"] = float(np.linalg.norm(localized_error) / np.linalg.norm(global_error))
    out["localized_over_global_per_region"] = [
        float(np.sqrt(((localized_error ** 2) * region_masks[r]).sum()) / np.sqrt(((global_error ** 2)
              * region_masks[r]).sum())) for r in range(len(region_masks))]

    # the talk's FACS 02 / FACS 27 case: shapes that move one region only (the largest shape's change kept to
    # the forehead, and to the chin) among the maps the PCA is made from; how much of each the reconstruction
    # puts where its region's mask is under 5%, RMS against RMS inside, with regional and with global weights
    biggest = int(np.argmax((data.astype(np.float64) ** 2).sum(1)))
    ends = (0, len(region_masks) - 1)
    confined = np.stack([data[biggest].astype(np.float64) * region_masks[r] for r in ends])
    augmented = np.concatenate([data.astype(np.float64), confined])
    a_blocks = lambda: (augmented[:, i:i + (1 << 18)] for i in range(0, augmented.shape[1], 1 << 18))  # noqa: E731
    a_of, _, _ = gram_pca(a_blocks, len(augmented), 12)
    a_basis = np.concatenate([a_of(b) for b in a_blocks()], axis=1)
    a_regional = regional_weights(augmented, a_basis, region_masks)[-2:]
    a_localized = regional_weights(augmented, a_basis, region_masks, method="localized")[-2:]
    leaks = {}
    for i, r in enumerate(ends):
        row = confined[i]
        away, near = region_masks[r] < 0.05, region_masks[r] > 0.5
        regional_row = reconstruct(0.0, a_basis, a_regional[i:i + 1], region_masks)[0]
        localized_row = reconstruct(0.0, a_basis, a_localized[i:i + 1], region_masks)[0]
        global_row = project(row[None], a_basis)[0] @ a_basis
        inside = np.sqrt((row[near] ** 2).mean())
        leaks[r] = {"regional": float(np.sqrt((regional_row[away] ** 2).mean()) / inside),
                    "localized": float(np.sqrt((localized_row[away] ** 2).mean()) / inside),
                    "global": float(np.sqrt((global_row[away] ** 2).mean()) / inside)}
    out["one_region_leak"] = leaks
    out["one_region_leak_regional_worst"] = max(v["regional"] for v in leaks.values())
    out["one_region_leak_global_worst"] = max(v["global"] for v in leaks.values())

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


def _talk_actor(folder: Path, shapes: int, size: int, say) -> tuple[Path, list[str]]:
    """An ingested actor (the ICT rig, or the procedural one without it) with ``shapes`` map sets of ``size``;
    one already made in ``folder`` with the same shapes and size is used again (``made.json`` says which)."""
    made = folder / "made.json"
    if made.exists():
        record = json.loads(made.read_text())
        if record.get("shapes") == shapes and record.get("size") == size:
            say(f"the map sets made before in {folder}")
            return folder / "actor", record["names"]
        shutil.rmtree(folder)
    folder.mkdir(parents=True, exist_ok=True)
    import itertools
    import subprocess

    from facerig_usd.geometry.raster import interpolate
    from facerig_usd.maps.bake import crop_window
    from facerig_usd.maps.normals import encode_normals
    from facerig_usd.maps.occlusion import Occluder, ambient_occlusion
    from facerig_usd.geometry.mesh import vertex_normals
    from facerig_usd.samples.heads import ict_head, procedural_head
    from facerig_usd.samples.make import make_session
    from facerig_usd.samples.mapsets import write_map_set
    from facerig_usd.samples.scans import SkinTexture, true_normal_map

    source = "ict" if ICT.exists() else "procedural"
    session = folder / "session"
    make_session(session, source=source, ict_dir=ICT if ICT.exists() else None, scans=2, scan_faces=2000,
                 texture_size=64, frames=5)
    actor = folder / "actor"
    subprocess.run([sys.executable, "-m", "facerig_usd.cli", "ingest", str(session), "-o", str(actor), "-q"],
                   check=True, capture_output=True)
    head = ict_head(ICT) if ICT.exists() else procedural_head()
    skin = SkinTexture(head, size, seed=0)
    singles = [(n, head.expressions[n]) for n in sorted(head.expressions)]
    pairs = [(f"{a}+{b}", {k: 0.7 * v for k, v in (head.expressions[a] | head.expressions[b]).items()})
             for (a, _), (b, _) in itertools.combinations(singles, 2)]
    rng = np.random.default_rng(0)
    chosen = [("neutral", {})] + singles[: shapes - 1]
    if len(chosen) < shapes:
        picks = rng.choice(len(pairs), shapes - len(chosen), replace=False)
        chosen += [pairs[i] for i in sorted(picks)]
    corner_of = {int(v): i for i, v in enumerate(head.triangles.ravel())}   # a vertex's last corner
    site_uv = head.tri_uv.reshape(-1, 2)[[corner_of[int(v)] for v in head.marker_vertices if int(v) in corner_of]]
    column, row = crop_window(site_uv, size, size // 2)
    crop = (column, row, size // 2, size // 2)
    names = []
    for index, (name, weights) in enumerate(chosen):
        offsets = head.expression_offsets(weights)
        points = head.vertices + offsets
        albedo = skin.albedo(offsets)
        normal = encode_normals(true_normal_map(head, offsets, skin.height(offsets, 0.05), skin.ids, skin.bary))
        occlusion = ambient_occlusion(Occluder(points, head.triangles), points,
                                      vertex_normals(points, head.triangles), rays=16)
        ao = interpolate(skin.ids, skin.bary, occlusion[head.triangles][..., None])
        ao[skin.ids < 0] = 1.0
        write_map_set(actor, name.replace("+", "_"), albedo, normal, ao, crop, half=True)
        names.append(name.replace("+", "_"))
        say(f"map set {index + 1}/{len(chosen)}: {name}")
    made.write_text(json.dumps({"shapes": shapes, "size": size, "names": names}))
    return actor, names


_PEAK_WRAPPER = ("import atexit, sys\n"
                 "from facerig_usd.cli import main\n"
                 "atexit.register(lambda: sys.stderr.write(next(l for l in open('/proc/self/status')"
                 " if l.startswith('VmHWM'))))\n"
                 "sys.exit(main(sys.argv[1:]))\n")
"""Runs the CLI and reports its own peak resident memory: VmHWM belongs to the process's memory map, which exec
makes anew, while ru_maxrss (self or children) keeps the high-water mark of the forking benchmark's image."""


def run_stage(shapes: int, size: int, say, workdir: Path | None = None) -> dict:
    """``facerig compress`` on ``shapes`` map sets of ``size``, in a process of its own; its output read back.
    ``workdir`` keeps the map sets for the next run (they take 20 s each at 2k to make)."""
    import subprocess

    import colour

    from facerig_usd.compress.decode import load_basis
    from facerig_usd.compress.pca import gram_pca, regional_fit
    from facerig_usd.compress.textures import resize
    from facerig_usd.files import read_image
    from facerig_usd.stage import open_actor

    out: dict = {"stage_shapes": shapes, "stage_size": size}
    with tempfile.TemporaryDirectory() as tmp:
        t = time.perf_counter()
        actor, names = _talk_actor(Path(workdir or Path(tmp) / "work"), shapes, size, say)
        out["stage_make_seconds"] = time.perf_counter() - t
        say("facerig compress")
        t = time.perf_counter()
        done = subprocess.run([sys.executable, "-c", _PEAK_WRAPPER, "compress", str(actor), "--json", "-q"],
                              capture_output=True, text=True)
        out["seconds"] = time.perf_counter() - t
        if done.returncode:
            raise SystemExit(f"facerig compress failed: {done.stderr}")
        peak_kb = int(done.stderr.strip().splitlines()[-1].split()[1])
        out["peak_gb"] = peak_kb * 1024 / 1e9
        result = json.loads(done.stdout)
        out["texture_mb"] = result["memory"]["total_mib"]
        out["texture_bytes"] = result["memory"]["total_bytes"]
        out["within_budget"] = result["memory"]["within_budget"]
        out["captured_energy"] = {k: b["captured_energy"] for k, b in result["bases"].items()}
        out["components"] = {k: b["components"] for k, b in result["bases"].items()}

        say("read back")
        stage = open_actor(actor, load_payloads=False)
        basis = load_basis(stage.GetPrimAtPath("/Actor/Compression/Diffuse"))
        zoom = basis.size
        truth = np.stack([resize(read_image(actor / "textures" / "maps" / n / "diffuse_crop.exr", n), zoom)
                          for n in names])                                         # (S, z, z, 3)
        rows = (truth - basis.mean[None]).transpose(0, 3, 1, 2).reshape(len(names) * 3, -1).astype(np.float32)
        blocks = lambda: (rows[:, i:i + (1 << 16)] for i in range(0, rows.shape[1], 1 << 16))  # noqa: E731
        k = out["components"]["diffuse"]
        t = time.perf_counter()
        gram = np.zeros((len(rows), len(rows)))
        for block in blocks():
            gram += block @ block.T                  # float32 products summed in float64, as gram_pca does
        np.linalg.eigh(gram)
        out["gram_seconds"] = time.perf_counter() - t
        t = time.perf_counter()
        basis_of, _, _ = gram_pca(blocks, len(rows), k)
        float_basis = np.concatenate([basis_of(b) for b in blocks()], axis=1)
        out["pca_seconds"] = time.perf_counter() - t
        t = time.perf_counter()
        np.linalg.svd(rows, full_matrices=False, compute_uv=False)
        out["svd_seconds"] = time.perf_counter() - t
        t = time.perf_counter()
        randomized_svd(rows, k)
        out["randomized_svd_seconds"] = time.perf_counter() - t
        weights, _ = regional_fit(rows, float_basis, basis.masks)
        in_floats = np.empty_like(truth)
        for s_index in range(len(names)):
            for c in range(3):
                w = weights[3 * s_index + c]                                     # (K, R)
                in_floats[s_index, ..., c] = (basis.mean[..., c].ravel() + (
                    np.einsum("kr,rt->kt", w, basis.masks) * float_basis).sum(0)).reshape(zoom, zoom)
        from_files = np.stack([basis.shape_map(n) for n in names])

        def psnr(a, b):
            return float(10 * np.log10(1.0 / max(((np.clip(a, 0, 1) - np.clip(b, 0, 1)) ** 2).mean(), 1e-20)))

        def de2000(a, b):
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")

                def lab(rgb):
                    return colour.XYZ_to_Lab(colour.RGB_to_XYZ(np.clip(rgb, 0, 1), "sRGB",
                                                               apply_cctf_decoding=False))
                return float(colour.delta_E(lab(a[:, ::4, ::4]), lab(b[:, ::4, ::4]), method="CIE 2000").mean())
        out["bc7_psnr_db"] = psnr(from_files, in_floats)
        out["bc7_de2000_mean"] = de2000(from_files, in_floats)
        out["total_psnr_db"] = psnr(from_files, truth)
        out["total_de2000_mean"] = de2000(from_files, truth)
        out["pca_psnr_db"] = psnr(in_floats, truth)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--size", type=int, default=1024, help="texels a side of the maps (default 1024)")
    parser.add_argument("--shapes", type=int, default=None, help="at most this many expressions (default all)")
    parser.add_argument("--quick", action="store_true", help="part 1 at 256 texels, part 2: 12 map sets at 512")
    parser.add_argument("--stage-shapes", type=int, default=None, help="part 2's map sets (default 70)")
    parser.add_argument("--stage-size", type=int, default=None, help="part 2's map size (default 2048)")
    parser.add_argument("--no-stage", action="store_true", help="part 1 only")
    parser.add_argument("--workdir", type=Path, default=None,
                        help="keep part 2's map sets here and use them again (default: a temporary folder)")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args()
    warnings.filterwarnings("ignore", module="colour")   # it warns on import that matplotlib is missing
    say = (lambda m: None) if args.json else (lambda m: print(f"  ... {m}", file=sys.stderr, flush=True))
    result = run(256 if args.quick else args.size, args.shapes)
    stage = None if args.no_stage else run_stage(args.stage_shapes or (12 if args.quick else 70),
                                                 args.stage_size or (512 if args.quick else 2048), say,
                                                 args.workdir)
    if args.json:
        print(json.dumps(result | {"algorithms_peak_gb": result["peak_gb"], "algorithms_bc7_psnr_db":
                                   result["bc7_psnr_db"], "algorithms_bc7_de2000_mean": result["bc7_de2000_mean"],
                                   "algorithms_svd_seconds": result["svd_seconds"],
                                   "algorithms_pca_seconds": result["pca_seconds"]} | (stage or {}), indent=2))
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
    print("  each region fitted under its own mask instead (--regional localized): " + ", ".join(
        f"{r:.3f}" for r in result["localized_over_global_per_region"])
          + f" (all: {result['localized_over_global_total']:.3f})")
    print("  one region's change (the talk's FACS 02 / 27, forehead / chin) leaking outside it, RMS over RMS "
          "inside: regional " + ", ".join(f"{v['regional']:.4f}" for v in result["one_region_leak"].values())
          + ", localized " + ", ".join(f"{v['localized']:.4f}" for v in result["one_region_leak"].values())
          + ", global " + ", ".join(f"{v['global']:.4f}" for v in result["one_region_leak"].values()))
    print(f"  BC7 of the basis: {result['bc7_psnr_db']:.1f} dB, CIEDE2000 {result['bc7_de2000_mean']:.3f} against the "
          f"unquantised reconstruction; {result['bc7_basis_mb']:.2f} MB of DDS; peak {result['peak_gb']:.2f} GB")
    if stage is None:
        return
    print(f"facerig compress: {stage['stage_shapes']} map sets at {stage['stage_size']} (made in "
          f"{stage['stage_make_seconds']:.0f} s)")
    print(f"  whole stage {stage['seconds']:.1f} s, peak {stage['peak_gb']:.2f} GB; components "
          + ", ".join(f"{k} {v} ({stage['captured_energy'][k]:.1%})" for k, v in stage["components"].items()))
    print(f"  texture memory {stage['texture_mb']:.3f} MiB ({'within' if stage['within_budget'] else 'OVER'} "
          "the talk's 8.7)")
    print(f"  diffuse from the DDS files against the same PCA in floats: {stage['bc7_psnr_db']:.1f} dB, CIEDE2000 "
          f"{stage['bc7_de2000_mean']:.3f}; against the maps: {stage['total_psnr_db']:.1f} dB, CIEDE2000 "
          f"{stage['total_de2000_mean']:.3f} (the PCA in floats: {stage['pca_psnr_db']:.1f} dB)")
    print(f"  on those rows: Gram PCA {stage['pca_seconds']:.2f} s = {stage['pca_seconds'] / stage['gram_seconds']:.2f}"
          f" x one Gram eigendecomposition ({stage['gram_seconds']:.2f} s); numpy SVD {stage['svd_seconds']:.1f} s "
          f"({stage['svd_seconds'] / stage['pca_seconds']:.0f}x), randomized SVD {stage['randomized_svd_seconds']:.2f}"
          f" s ({stage['randomized_svd_seconds'] / stage['pca_seconds']:.1f}x)")


if __name__ == "__main__":
    main()
