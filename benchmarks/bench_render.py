"""The skin approximations against the Mitsuba reference on one frame of an actor, and what each costs.

    python benchmarks/bench_render.py --actor demo/actor     # 512 x 512, 256 spp
    python benchmarks/bench_render.py --quick                # makes a small actor; 128 x 128, 32 spp
    python benchmarks/bench_render.py --json

Without ``--actor`` the benchmark makes one as the tests do (``facerig samples make`` with 2 scans of 3k
triangles and 128-texel textures, ingest, align, maps at 256). The frame is the aligned neutral with the stage's
camera and four lights (``facerig render``'s defaults when the stage has none): the reference
(``render_reference``, index-matched boundary, seeds 0 and 1: the second gives the noise floor, its error
against the first), the realtime images (median frame time of 5 after a warm-up, on this machine's OpenGL:
llvmpipe here), and per approximation the errors of ``facerig validate --render`` (FLIP, CIEDE2000 mean and
p95, after one gain per channel). ``one_pass_fitted``: the ColorRatio that minimises the squared error against
the reference, per channel in closed form: the one-pass image is ``(1 - r) DiffN + r DiffG`` per channel, so
``a DiffN + b DiffG`` is fitted by least squares and ``r = b / (a + b)`` (the gain is fitted anyway).
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def small_actor(root: Path) -> Path:
    facerig = [sys.executable, "-m", "facerig_usd.cli"]
    session, actor = root / "session", root / "actor"
    for command in (["samples", "make", "--source", "procedural", "--scans", "2", "--scan-faces", "6000",
                     "--texture-size", "1024", "--out", str(session), "-q"],
                    ["ingest", str(session), "-o", str(actor), "-q"], ["align", str(actor), "-q"],
                    ["maps", str(actor), "--size", "256", "--ao-size", "64", "--ao-rays", "16", "-q"]):
        subprocess.run(facerig + command, check=True)
    return actor


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--actor", type=Path, help="an aligned and mapped actor (default: make a small one)")
    parser.add_argument("--quick", action="store_true", help="128 x 128 at 32 spp")
    parser.add_argument("--size", type=int, help="image size (default 512, --quick 128)")
    parser.add_argument("--spp", type=int, help="reference samples per pixel (default 256, --quick 32)")
    parser.add_argument("--json", action="store_true", help="print the figures as JSON")
    args = parser.parse_args()
    size = args.size or (128 if args.quick else 512)
    spp = args.spp or (32 if args.quick else 256)

    import facerig_usd  # noqa: F401  (registers the schema)
    from facerig_usd.render.compare import compare_images, skin_mask
    from facerig_usd.render.realtime import APPROXIMATIONS, approximation, render_realtime
    from facerig_usd.render.reference import render_reference, slab_reflectance
    from facerig_usd.render.stage_tool import RenderSettings, _scene
    from facerig_usd.stage import open_actor

    with tempfile.TemporaryDirectory() as scratch:
        actor = args.actor or small_actor(Path(scratch))
        scene = _scene(open_actor(actor), Path(actor), RenderSettings(width=size, height=size))
        reflectance = slab_reflectance(boundary="index_matched")
        references = [render_reference(scene.mesh, scene.albedo, scene.camera, scene.lights, spp=spp, seed=seed)
                      for seed in (0, 1)]
        reference = references[0]

        def realtime(method):
            draw = dict(normal_map=scene.normal_map, reflectance=reflectance)
            render_realtime(scene.mesh, scene.albedo, scene.camera, scene.lights, method, **draw)
            runs = [render_realtime(scene.mesh, scene.albedo, scene.camera, scene.lights, method, **draw)
                    for _ in range(5)]
            return runs[0], float(np.median([r.milliseconds for r in runs]))

        images, milliseconds = {}, {}
        for name in APPROXIMATIONS:
            images[name], milliseconds[name] = realtime(approximation(name))
        mask = skin_mask(reference.alpha, images["lambert"].alpha)
        detail = images["lambert"].image[mask]         # one-pass at ratio 0
        geometry = realtime(approximation("geometry", (1.0, 1.0, 1.0)))[0].image[mask]
        target = reference.diffuse[mask]
        fitted = []
        for c in range(3):
            (a, b), *_ = np.linalg.lstsq(np.column_stack([detail[:, c], geometry[:, c]]), target[:, c], rcond=None)
            fitted.append(float(np.clip(b / (a + b), 0.0, 1.0)) if abs(a + b) > 1e-12 else 0.0)
        images["one_pass_fitted"], milliseconds["one_pass_fitted"] = realtime(
            approximation("one_pass_fitted", tuple(fitted)))
        errors = {name: compare_images(reference.diffuse, image.image, mask).as_dict()
                  for name, image in images.items()}
        noise = compare_images(reference.diffuse, references[1].diffuse, mask, match_gain=False).as_dict()

    result = {"size": size, "spp": spp, "triangles": scene.mesh.triangle_count, "variant": reference.variant,
              "reference_seconds": reference.seconds, "realtime_ms": milliseconds,
              "flip": {k: v["flip"] for k, v in errors.items()},
              "de2000_mean": {k: v["de2000_mean"] for k, v in errors.items()},
              "de2000_p95": {k: v["de2000_p95"] for k, v in errors.items()},
              "gain": {k: v["gain"] for k, v in errors.items()},
              "fitted_color_ratio": fitted, "noise_flip": noise["flip"], "noise_de2000_mean": noise["de2000_mean"],
              "pixels": int(mask.sum())}
    if args.json:
        print(json.dumps(result, indent=2))
        return 0
    print(f"{size} x {size}, {spp} spp, {scene.mesh.triangle_count} triangles; reference {reference.seconds:.1f} s "
          f"({reference.variant}); noise floor (seed 0 against 1): FLIP {noise['flip']:.4f}, dE00 mean "
          f"{noise['de2000_mean']:.2f}")
    print(f"{'approximation':<17} {'FLIP':>7} {'dE00 mean':>10} {'dE00 p95':>9} {'ms':>7}  gain")
    for name, error in errors.items():
        print(f"{name:<17} {error['flip']:7.4f} {error['de2000_mean']:10.3f} {error['de2000_p95']:9.3f} "
              f"{milliseconds[name]:7.1f}  {', '.join(f'{g:.3f}' for g in error['gain'])}")
    print(f"fitted ColorRatio {', '.join(f'{r:.3f}' for r in fitted)} (the talk's 0.233, 0.455, 0.649)")
    return 0


if __name__ == "__main__":
    start = time.perf_counter()
    code = main()
    print(f"({time.perf_counter() - start:.0f} s)", file=sys.stderr)
    sys.exit(code)
