"""The skin approximations against the Mitsuba reference, and what each costs: on a patch of skin where
subsurface scattering shows, then on one frame of an actor.

    python benchmarks/bench_render.py --actor demo/actor     # 512 x 512, 256 spp (the patch at 256 x 256)
    python benchmarks/bench_render.py --quick                # makes a small actor; 128 x 128, 32 spp
    python benchmarks/bench_render.py --json --sheets DIR
    python benchmarks/bench_render.py --noise-sweep 128:64 128:256 256:256   # the patch's noise floor against
                                                      # the approximations' spread, per size:samples

Part 1, the patch (:func:`facerig_usd.render.patch.skin_patch`): 40 x 40 mm of skin with bumps of 3 mm
wavelength as geometry in the reference and as a normal map on the flat square in the realtime images, a grazing
shadowed key light whose shadow edge crosses the middle, a dim unshadowed fill; at least 64 spp.
Part 2, the head: without ``--actor`` the benchmark makes one (``facerig samples make`` with 2 scans of 6k
triangles and 1024-texel textures, ingest, align, maps at 256). The frame is the aligned neutral with the
stage's camera and four lights (``facerig render``'s defaults when the stage has none).

Each: the reference (``render_reference``, index-matched boundary, seeds 0 and 1: the second gives the noise
floor, its error against the first), the realtime images (median frame time of 5 after a warm-up, on this
machine's OpenGL: llvmpipe here), and per approximation the errors of ``facerig validate --render`` (FLIP,
CIEDE2000 mean and p95, after one gain per channel). ``one_pass_fitted``: the ColorRatio that minimises the
squared error against the reference, per channel in closed form: the one-pass image is ``(1 - r) DiffN + r
DiffG`` per channel, so ``a DiffN + b DiffG`` is fitted by least squares and ``r = b / (a + b)`` (the gain is
fitted anyway). The top-level figures are the patch's; ``head`` holds the head's.
"""
from __future__ import annotations

import argparse
import json
import os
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
        subprocess.run(facerig + command, check=True, stdout=sys.stderr)   # stdout stays the result's
    return actor


def measure(reference_mesh, realtime_mesh, albedo, normal_map, camera, lights, spp: int,
            sheets: Path | None = None, prefix: str = "") -> dict:
    """Reference (seeds 0 and 1), realtime images and their errors, the fitted ratio; sheets if asked."""
    from facerig_usd.render.compare import compare_images, skin_mask, write_sheet
    from facerig_usd.render.realtime import APPROXIMATIONS, approximation, render_realtime
    from facerig_usd.render.reference import render_reference, slab_reflectance

    reflectance = slab_reflectance(boundary="index_matched")
    references = [render_reference(reference_mesh, albedo, camera, lights, spp=spp, seed=seed) for seed in (0, 1)]
    reference = references[0]

    def realtime(method):
        draw = dict(normal_map=normal_map, reflectance=reflectance)
        render_realtime(realtime_mesh, albedo, camera, lights, method, **draw)
        runs = [render_realtime(realtime_mesh, albedo, camera, lights, method, **draw) for _ in range(5)]
        return runs[0], float(np.median([r.milliseconds for r in runs]))

    images, milliseconds = {}, {}
    for name in APPROXIMATIONS:
        images[name], milliseconds[name] = realtime(approximation(name))
    mask = skin_mask(reference.alpha, images["lambert"].alpha)
    detail = images["lambert"].image[mask]         # the one-pass blend at ratio 0
    geometry = realtime(approximation("geometry", (1.0, 1.0, 1.0)))[0].image[mask]
    target = reference.diffuse[mask]
    fitted = []
    for c in range(3):
        (a, b), *_ = np.linalg.lstsq(np.column_stack([detail[:, c], geometry[:, c]]), target[:, c], rcond=None)
        fitted.append(float(np.clip(b / (a + b), 0.0, 1.0)) if abs(a + b) > 1e-12 else 0.0)
    images["one_pass_fitted"], milliseconds["one_pass_fitted"] = realtime(
        approximation("one_pass_fitted", tuple(fitted)))
    errors = {}
    for name, image in images.items():
        diff = compare_images(reference.diffuse, image.image, mask)
        errors[name] = diff.as_dict()
        if sheets:
            write_sheet(sheets / f"{prefix}{name}.png", diff, title=f"reference | {name} | FLIP {diff.flip:.3f}")
    noise = compare_images(reference.diffuse, references[1].diffuse, mask, match_gain=False).as_dict()
    return {"size": camera.width, "spp": spp, "triangles": realtime_mesh.triangle_count,
            "reference_triangles": reference_mesh.triangle_count, "variant": reference.variant,
            "reference_seconds": reference.seconds, "realtime_ms": milliseconds,
            "flip": {k: v["flip"] for k, v in errors.items()},
            "de2000_mean": {k: v["de2000_mean"] for k, v in errors.items()},
            "de2000_p95": {k: v["de2000_p95"] for k, v in errors.items()},
            "gain": {k: v["gain"] for k, v in errors.items()},
            "fitted_color_ratio": fitted, "noise_flip": noise["flip"], "noise_de2000_mean": noise["de2000_mean"],
            "pixels": int(mask.sum())}


def tessellation(mesh, albedo, normal_map, camera, lights) -> dict:
    """Triangles, frame time and silhouette pixels off full tessellation, per tessellation mode."""
    from facerig_usd.render.realtime import TESSELLATION, approximation, render_realtime

    out = {}
    for mode in TESSELLATION:
        draw = dict(normal_map=normal_map, use_shao=False, tessellation=mode, max_level=4)
        render_realtime(mesh, albedo, camera, lights, approximation("lambert"), **draw)
        runs = [render_realtime(mesh, albedo, camera, lights, approximation("lambert"), **draw) for _ in range(3)]
        out[mode] = {"triangles": runs[0].triangles, "ms": float(np.median([r.milliseconds for r in runs])),
                     "cover": runs[0].alpha > 0.5}
    full = out["everywhere"]["cover"]
    for mode in TESSELLATION:
        cover = out[mode].pop("cover")
        out[mode]["silhouette_pixels_off"] = int((cover ^ full).sum())
    return out


def _ao_map(mesh, size: int) -> np.ndarray:
    """(size, size) the mesh's AO map in its UV layout, as ``facerig maps`` casts it (64 rays, out to 50 mm),
    1 where no triangle is."""
    from facerig_usd.geometry.raster import interpolate, rasterize
    from facerig_usd.maps.occlusion import Occluder, ambient_occlusion

    ids, bary = rasterize(mesh.uv, size)
    covered = ids >= 0
    points = interpolate(ids, bary, mesh.positions)[covered]
    normals = interpolate(ids, bary, mesh.normals)[covered]
    normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
    corners = mesh.positions.reshape(-1, 3)
    occluder = Occluder(corners, np.arange(len(corners)).reshape(-1, 3))
    out = np.ones((size, size), np.float32)
    out[covered] = ambient_occlusion(occluder, points, normals, rays=64, max_distance=50.0)
    return out


def ict_scene(ict_dir: Path, size: int):
    """The ICT-FaceKit head with its SH visibility (128 rays, out to 100 mm), framed by ``facerig render``'s camera
    and lit by its four lamps."""
    from facerig_usd.geometry.mesh import vertex_normals
    from facerig_usd.maps.occlusion import Occluder, sh_occlusion
    from facerig_usd.render.scene import four_lights, frame_camera, render_mesh
    from facerig_usd.samples.heads import ict_head

    head = ict_head(ict_dir)
    points, triangles = head.vertices, head.triangles
    shao = sh_occlusion(Occluder(points, triangles), points, vertex_normals(points, triangles), rays=128,
                        max_distance=100.0)
    face = points[head.marker_vertices]
    return (render_mesh(points, triangles, head.tri_uv, shao=shao), frame_camera(face, size=(size, size), margin=1.05),
            four_lights(face))


def shao_on_ict(ict_dir: Path, size: int, spp: int) -> dict | None:
    """SH-AO on the ICT-FaceKit head (nostrils, ears): the unshadowed lights with and without it against the
    all-shadowed reference, where SH-AO changes the image by more than 5% and 30%; then the same against a
    reference of an opaque Lambertian skin (``boundary="lambert"``), and both under a uniform sky alone."""
    if not (ict_dir / "generic_neutral_mesh.obj.gz").exists():
        return None
    from facerig_usd.render.compare import compare_images, skin_mask
    from facerig_usd.render.realtime import approximation, render_realtime
    from facerig_usd.render.reference import render_reference, slab_reflectance

    mesh, camera, lights = ict_scene(ict_dir, size)
    albedo = np.tile(np.array([0.75, 0.55, 0.45], np.float32), (16, 16, 1))

    def against(boundary: str, reflectance, lamps=lights, sky=(0.0, 0.0, 0.0)) -> dict:
        images = {name: render_realtime(mesh, albedo, camera, lamps, approximation("lambert"), use_shao=use,
                                        reflectance=reflectance, ambient=sky)
                  for name, use in (("shao", True), ("no_shao", False))}
        reference = render_reference(mesh, albedo, camera, lamps, spp=spp, boundary=boundary, ambient=sky)
        mask = skin_mask(reference.alpha, images["shao"].alpha)
        change = np.abs(images["shao"].image - images["no_shao"].image).sum(-1) / np.maximum(
            images["no_shao"].image.sum(-1), 1e-9)
        out = {"pixels": int(mask.sum())}
        for name, image in images.items():
            diff = compare_images(reference.diffuse, image.image, mask)
            matched = image.image * np.asarray(diff.gain)
            out[name] = {"flip": diff.flip}
            for threshold in (0.05, 0.3):
                where = mask & (change > threshold)
                error = matched[where] - reference.diffuse[where]
                out[name][f"changed_{int(threshold * 100)}"] = {
                    "pixels": int(where.sum()),
                    "mean_abs_rel": float(np.abs(error).mean() / reference.diffuse[where].mean()),
                    "bias_rel": float(error.mean() / reference.diffuse[where].mean())}
        return out

    out = against("index_matched", slab_reflectance(boundary="index_matched"))
    # the same against an opaque Lambertian skin: occlusion without the light that scattering brings back
    out["lambert_reference"] = against("lambert", np.ones(3))
    # and a uniform sky alone, the light SH-AO is made for
    out["sky"] = against("index_matched", slab_reflectance(boundary="index_matched"), [], (1.0, 1.0, 1.0))
    out["sky_lambert_reference"] = against("lambert", np.ones(3), [], (1.0, 1.0, 1.0))
    return out


def specular_on_ict(ict_dir: Path, size: int, spp: int) -> dict | None:
    """The talk's "powdered doughnut" ("unshadowed lights causing highlights", "made worse by proper physically
    based shading") on the ICT-FaceKit head: the skin's specular reflection alone (the realtime GGX term, the
    reference's rough boundary over a black medium: the same BRDF, so no gain), the unshadowed lights with and
    without SH-AO, and each also masked by the AO map ("AO: use as specular mask"), against the all-shadowed
    reference, where SH-AO changes the specular by more than 5% and 30%; seeds 0 and 1 of the reference for
    its noise."""
    if not (ict_dir / "generic_neutral_mesh.obj.gz").exists():
        return None
    from facerig_usd.render.compare import compare_images, skin_mask
    from facerig_usd.render.realtime import approximation, render_realtime
    from facerig_usd.render.reference import render_specular

    mesh, camera, lights = ict_scene(ict_dir, size)
    white = np.ones((4, 4, 3), np.float32)
    ao_map = _ao_map(mesh, 512)
    images = {name: render_realtime(mesh, white, camera, lights, approximation("lambert"), use_shao=use,
                                    specular="only", specular_mask=ao_map if masked else None)
              for name, use, masked in (("shao", True, False), ("no_shao", False, False),
                                        ("shao_ao_mask", True, True), ("ao_mask", False, True))}
    start = time.perf_counter()
    references = [render_specular(mesh, camera, lights, spp=spp, seed=seed) for seed in (0, 1)]
    reference = references[0].full
    mask = skin_mask(references[0].alpha, images["shao"].alpha)
    change = np.abs(images["shao"].image - images["no_shao"].image).sum(-1) / np.maximum(
        images["no_shao"].image.sum(-1), 1e-9)
    out = {"pixels": int(mask.sum()), "reference_seconds": (time.perf_counter() - start) / 2}
    for name, image in [(key, value.image) for key, value in images.items()] + [("noise", references[1].full)]:
        diff = compare_images(reference, image, mask, match_gain=False)
        out[name] = {"flip": diff.flip, "mean_abs_rel": float(np.abs(image[mask] - reference[mask]).mean()
                                                              / reference[mask].mean())}
        for threshold in (0.05, 0.3):
            where = mask & (change > threshold)
            error = image[where] - reference[where]
            out[name][f"changed_{int(threshold * 100)}"] = {
                "pixels": int(where.sum()),
                "mean_abs_rel": float(np.abs(error).mean() / reference[where].mean()),
                "bias_rel": float(error.mean() / reference[where].mean())}
    return out


def print_table(title: str, result: dict) -> None:
    print(f"{title}: {result['size']} x {result['size']}, {result['spp']} spp, {result['triangles']} triangles "
          f"(reference {result['reference_triangles']}); reference {result['reference_seconds']:.1f} s "
          f"({result['variant']}); noise floor (seed 0 against 1): FLIP {result['noise_flip']:.4f}, dE00 mean "
          f"{result['noise_de2000_mean']:.2f}")
    print(f"  {'approximation':<17} {'FLIP':>7} {'dE00 mean':>10} {'dE00 p95':>9} {'ms':>7}  gain")
    for name in result["flip"]:
        print(f"  {name:<17} {result['flip'][name]:7.4f} {result['de2000_mean'][name]:10.3f} "
              f"{result['de2000_p95'][name]:9.3f} {result['realtime_ms'][name]:7.1f}  "
              + ", ".join(f"{g:.3f}" for g in result["gain"][name]))
    print(f"  fitted ColorRatio {', '.join(f'{r:.3f}' for r in result['fitted_color_ratio'])} "
          "(the talk's 0.233, 0.455, 0.649)")


def noise_sweep(points: list[str]) -> list[dict]:
    """Per ``SIZE:SPP``, the skin patch's noise floor (the reference at seeds 0 and 1 against each other) and the
    spread of the approximations' FLIP (max - min over lambert, one_pass, one_pass_mirror, texture_blur): where the
    floor is below the spread, the reference tells the approximations apart. What ``facerig render``'s default
    samples are chosen by."""
    from facerig_usd.render.patch import skin_patch
    from facerig_usd.render.realtime import APPROXIMATIONS

    rows = []
    for point in points:
        size, spp = (int(v) for v in point.split(":"))
        patch = skin_patch(size=size)
        result = measure(patch.reference_mesh, patch.realtime_mesh, patch.albedo, patch.normal_map, patch.camera,
                         patch.lights, spp)
        flips = [result["flip"][name] for name in APPROXIMATIONS]
        rows.append({"size": size, "spp": spp, "noise_flip": result["noise_flip"],
                     "spread": max(flips) - min(flips), "flip": {n: result["flip"][n] for n in APPROXIMATIONS},
                     "reference_seconds": result["reference_seconds"]})
    return rows


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--actor", type=Path, help="an aligned and mapped actor (default: make a small one)")
    parser.add_argument("--quick", action="store_true", help="128 x 128 at 32 spp (the patch at 64)")
    parser.add_argument("--size", type=int, help="image size (default 512, --quick 128)")
    parser.add_argument("--spp", type=int, help="reference samples per pixel (default 256, --quick 32)")
    parser.add_argument("--sheets", type=Path, help="write reference | realtime | FLIP sheets here")
    parser.add_argument("--json", action="store_true", help="print the figures as JSON")
    parser.add_argument("--scalar", action="store_true",
                        help="also time the head's reference with mitsuba's scalar_rgb variant")
    parser.add_argument("--ict-only", action="store_true",
                        help="only the parts on the ICT-FaceKit head (SH-AO on the diffuse and on the specular)")
    parser.add_argument("--ict-dir", type=Path, default=Path(os.environ.get(
        "FACERIG_ICT_DIR", Path(__file__).resolve().parents[2] / "shared" / "data" / "ict-facekit")),
        help="the ICT-FaceKit folder for the SH-AO part (skipped where it is absent)")
    parser.add_argument("--noise-sweep", nargs="+", metavar="SIZE:SPP",
                        help="only the skin patch's noise floor against the approximations' spread, per size:spp")
    args = parser.parse_args()
    if args.noise_sweep:
        import facerig_usd  # noqa: F401  (registers the schema)

        rows = noise_sweep(args.noise_sweep)
        if args.json:
            print(json.dumps(rows, indent=2))
        else:
            print(f"{'size':>5} {'spp':>5} {'noise floor':>11} {'spread':>7}  floor below the spread  reference s")
            for r in rows:
                print(f"{r['size']:>5} {r['spp']:>5} {r['noise_flip']:>11.4f} {r['spread']:>7.4f}  "
                      f"{'yes' if r['noise_flip'] < r['spread'] else 'no':<22}  {r['reference_seconds']:.1f}")
        return 0
    size = args.size or (128 if args.quick else 512)
    spp = args.spp or (32 if args.quick else 256)
    if args.sheets:
        args.sheets.mkdir(parents=True, exist_ok=True)

    import facerig_usd  # noqa: F401  (registers the schema)
    from facerig_usd.render.patch import skin_patch
    from facerig_usd.render.stage_tool import RenderSettings, _scene
    from facerig_usd.stage import open_actor

    if args.ict_only:
        result = {"shao_ict": shao_on_ict(args.ict_dir, min(size, 256), max(spp, 64)),
                  "specular_ict": specular_on_ict(args.ict_dir, min(size, 256), max(spp, 64))}
        if args.json:
            print(json.dumps(result, indent=2))
        else:
            print_ict(result, args.ict_dir)
        return 0
    patch = skin_patch(size=min(size, 256))
    result = measure(patch.reference_mesh, patch.realtime_mesh, patch.albedo, patch.normal_map, patch.camera,
                     patch.lights, max(spp, 64), args.sheets, "patch_")
    with tempfile.TemporaryDirectory() as scratch:
        actor = args.actor or small_actor(Path(scratch))
        scene = _scene(open_actor(actor, load_payloads=False), Path(actor), RenderSettings(width=size, height=size))
        result["head"] = measure(scene.mesh, scene.mesh, scene.albedo, scene.normal_map, scene.camera,
                                 scene.lights, spp, args.sheets, "head_")
        result["tessellation"] = tessellation(scene.mesh, scene.albedo, scene.normal_map, scene.camera,
                                              scene.lights)
        if args.scalar:
            from facerig_usd.render.reference import render_reference

            scalar = render_reference(scene.mesh, scene.albedo, scene.camera, scene.lights, spp=spp,
                                      prefer_llvm=False)
            result["head"]["reference_seconds_by_variant"] = {result["head"]["variant"]: result["head"][
                "reference_seconds"], scalar.variant: scalar.seconds}
    result["shao_ict"] = shao_on_ict(args.ict_dir, min(size, 256), max(spp, 64))
    result["specular_ict"] = specular_on_ict(args.ict_dir, min(size, 256), max(spp, 64))
    if args.json:
        print(json.dumps(result, indent=2))
        return 0
    print_table("skin patch", result)
    print_table("head", result["head"])
    if "reference_seconds_by_variant" in result["head"]:
        print("  reference seconds by variant: " + ", ".join(
            f"{k} {v:.1f} s" for k, v in result["head"]["reference_seconds_by_variant"].items()))
    print("tessellation of the head (Phong, level 4; silhouette: pixels whose coverage differs from level 4 "
          "everywhere)")
    for mode, row in result["tessellation"].items():
        print(f"  {mode:<11} {row['triangles']:>9} triangles {row['ms']:7.1f} ms  silhouette "
              f"{row['silhouette_pixels_off']} px")
    print_ict(result, args.ict_dir)
    return 0


def print_ict(result: dict, ict_dir: Path) -> None:
    shao = result["shao_ict"]
    if shao is None:
        print(f"SH-AO on the ICT head: skipped ({ict_dir} absent)")
    else:
        for title, part in (("skin1", shao), ("an opaque Lambertian skin", shao["lambert_reference"]),
                            ("skin1 under a sky alone", shao["sky"]),
                            ("an opaque skin under a sky alone", shao["sky_lambert_reference"])):
            print(f"SH-AO on the ICT head, Lambert, against the all-shadowed reference of {title} (after the gain):")
            for name in ("shao", "no_shao"):
                row = part[name]
                print(f"  {name:<8} FLIP {row['flip']:.4f}; where SH-AO changes the image by >5% "
                      f"({row['changed_5']['pixels']} px): error {row['changed_5']['mean_abs_rel']:.3f}, bias "
                      f"{row['changed_5']['bias_rel']:+.3f}; >30% ({row['changed_30']['pixels']} px): error "
                      f"{row['changed_30']['mean_abs_rel']:.3f}, bias {row['changed_30']['bias_rel']:+.3f}")
    specular = result.get("specular_ict")
    if specular is not None:
        print(f"the specular alone on the ICT head (GGX, no gain) against the all-shadowed reference "
              f"({specular['pixels']} px, reference {specular['reference_seconds']:.1f} s):")
        for name in ("shao", "no_shao", "shao_ao_mask", "ao_mask", "noise"):
            row = specular[name]
            print(f"  {name:<12} FLIP {row['flip']:.4f}, error {row['mean_abs_rel']:.3f}; where SH-AO changes it by "
                  f">5% ({row['changed_5']['pixels']} px): error {row['changed_5']['mean_abs_rel']:.3f}, bias "
                  f"{row['changed_5']['bias_rel']:+.3f}; >30% ({row['changed_30']['pixels']} px): error "
                  f"{row['changed_30']['mean_abs_rel']:.3f}, bias {row['changed_30']['bias_rel']:+.3f}")


if __name__ == "__main__":
    start = time.perf_counter()
    code = main()
    print(f"({time.perf_counter() - start:.0f} s)", file=sys.stderr)
    sys.exit(code)
