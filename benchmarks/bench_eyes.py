"""The eyes (Part 4, "Eyes"): how well the eyelid joints predict the eye AO, and whether the AO brings the
realtime eyes closer to the Mitsuba reference.

    python benchmarks/bench_eyes.py             # an ICT session of 12 scans at 60k triangles; 256 spp
    python benchmarks/bench_eyes.py --quick     # 8 scans at 30k triangles; 64 spp
    python benchmarks/bench_eyes.py --json --sheet eyes.jpg   # and a picture: reference | with AO | without

Skipped without ``../shared/data/ict-facekit`` (the procedural head has no eyes). The session is made as
``facerig samples make --source ict`` makes it (honest realism; its eyes are the ICT-FaceKit eyeballs), then
``facerig ingest``, ``align`` and ``eyes`` with their defaults.

Part 1, the driver: each expression left out in turn, the PCA and the joints-to-weights map fitted to the others
and its AO predicted from its own joints' Y offsets alone; its RMS error against its baked AO, beside the error of
predicting no change (the neutral's AO). Then a frame between the scans: the shape that closes the lids most at
half weight, its AO baked on that mesh, against the AO driven by its joints (the map fitted to all shapes), the
neutral's and that shape's maps blended half and half (what driving by shape weights gives), and no change.
Part 2, the image: the neutral and the blink shape (the one whose lids close most) seen close up (the two eyes
filling the frame), four lights as ``facerig render`` places them; the reference (seeds 0 and 1: the second is
the noise floor) against the realtime eyes with their AO (driven from the shape's joints) and without, FLIP and
CIEDE2000 inside the eyes, no gain (both renderers light the eyes as the same diffuse surface); then against a
reference whose skin is an opaque Lambertian surface (``boundary="lambert"``), which keeps the lids' occlusion and
interreflection but not the light that skin1 passes through them. Last, a uniform sky alone (radiance 1, no
lamps: the light ambient occlusion is made for), against both references.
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


def make_actor(root: Path, ict_dir: Path, scans: int, faces: int) -> Path:
    facerig = [sys.executable, "-m", "facerig_usd.cli"]
    session, actor = root / "session", root / "actor"
    for command in (["samples", "make", "--source", "ict", "--ict-dir", str(ict_dir), "--scans", str(scans),
                     "--scan-faces", str(faces), "--frames", "30", "--out", str(session), "-q"],
                    ["ingest", str(session), "-o", str(actor), "-q"], ["align", str(actor), "-q"]):
        subprocess.run(facerig + command, check=True, stdout=sys.stderr)   # stdout stays the result's
    return actor


def save_picture(rows: list[np.ndarray], path: Path) -> None:
    """Linear image rows stacked, exposed to their 99.5th percentile and gamma-encoded as a JPEG."""
    from PIL import Image

    picture = np.concatenate(rows, axis=0)
    exposure = 0.9 / max(float(np.percentile(picture, 99.5)), 1e-12)
    encoded = np.clip(picture * exposure, 0, 1) ** (1 / 2.2)
    Image.fromarray((encoded * 255 + 0.5).astype(np.uint8)).save(path, quality=90)


def eye_camera(eyes, size: tuple[int, int]):
    """A camera in front of the eyes, the pair filling the frame's width."""
    from facerig_usd.render.scene import Camera

    centres = np.array([e.centre for e in eyes])
    target = centres.mean(0)
    span = np.ptp(centres[:, 0]) + 3.0 * max(e.radius for e in eyes)
    fov_y = 28.0
    distance = 0.5 * span * size[1] / size[0] / np.tan(np.radians(fov_y / 2))
    return Camera(tuple(target + [0.0, 0.0, distance]), tuple(target), (0.0, 1.0, 0.0), fov_y, *size)


def ict_render_args(description: str, what: str) -> argparse.Namespace | None:
    """The arguments of an ICT close-up benchmark (this one, bench_teeth's); None, said in the output, where the
    ICT-FaceKit folder is absent (the procedural head has no ``what``)."""
    parser = argparse.ArgumentParser(description=description, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="8 scans at 30k triangles, 64 spp")
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--spp", type=int, default=None)
    parser.add_argument("--sheet", type=Path, default=None,
                        help="write the close-ups as one picture: per shape, reference | with AO | without")
    parser.add_argument("--ict-dir", type=Path, default=Path(__file__).resolve().parents[2] / "shared" / "data" /
                        "ict-facekit", help="the ICT-FaceKit folder (default ../shared/data/ict-facekit)")
    args = parser.parse_args()
    if not (args.ict_dir / "generic_neutral_mesh.obj.gz").exists():
        print(json.dumps({"skipped": f"{args.ict_dir} absent"}) if args.json else
              f"skipped: {args.ict_dir} absent (the procedural head has no {what})")
        return None
    return args


def main() -> None:
    args = ict_render_args(__doc__, "eyes")
    if args is None:
        return
    from facerig_usd.actor import read_aligned, read_rig
    from facerig_usd.driven import drive, read_driven_basis, rebuild, shape_joint_offsets
    from facerig_usd.eyes.occlusion import split_eyes
    from facerig_usd.eyes.stage_tool import EyeSettings, make_eyes, read_eyes
    from facerig_usd.files import read_image
    from facerig_usd.render.compare import compare_images
    from facerig_usd.render.realtime import approximation, render_realtime
    from facerig_usd.render.reference import render_reference
    from facerig_usd.render.scene import four_lights, render_eye, render_mesh
    from facerig_usd.stage import open_actor
    from scipy.ndimage import binary_erosion

    scans, faces, spp = (8, 30_000, 64) if args.quick else (12, 60_000, 256)
    spp = args.spp or spp
    with tempfile.TemporaryDirectory(prefix="bench_eyes.") as folder:
        actor = make_actor(Path(folder), args.ict_dir, scans, faces)
        start = time.perf_counter()
        made = make_eyes(actor, EyeSettings())
        bake_seconds = time.perf_counter() - start
        stage = open_actor(actor, load_payloads=False)
        eyes, aligned, rig = read_eyes(stage), read_aligned(stage), read_rig(stage)
        basis = stage.GetPrimAtPath("/Actor/Eyes/AO")
        mean, components = read_driven_basis(basis)
        drivers = [str(j) for j in basis.GetAttribute("driverJoints").Get()]
        matrix = np.asarray(basis.GetAttribute("driverMatrix").Get(), np.float64).reshape(len(components), -1)
        shapes = made["shapes"]
        joints, _, offsets = shape_joint_offsets(stage, shapes, shapes[0])
        heights = offsets[:, [joints.index(j) for j in drivers], 1]
        closing = shapes[1 + int(np.argmin([made["ao_mean"][s] for s in shapes[1:]]))]
        # a frame between the scans: the closing shape at half weight, its AO baked on that mesh as the truth
        from facerig_usd.eyes.occlusion import eye_occlusion
        from facerig_usd.maps.occlusion import Occluder

        c = shapes.index(closing)
        half_mesh = 0.5 * (aligned[shapes[0]] + aligned[closing])
        size = EyeSettings().size
        truth = np.hstack([eye_occlusion(Occluder(half_mesh, rig.triangles), e.centre, e.radius, size, size // 2)
                           for e in eyes])

        def baked(name: str) -> np.ndarray:
            return read_image(actor / "textures" / "eyes" / "shapes" / f"{name}.exr", name)[..., 0].astype(float)

        half = {"driven": rebuild(mean, components, drive(matrix, 0.5 * heights[c])),
                "shape_weights": 0.5 * (baked(shapes[0]) + baked(closing)),
                "unchanged": baked(shapes[0])}
        half_rms = {key: float(np.sqrt(((np.clip(v, 0, 1) - truth) ** 2).mean())) for key, v in half.items()}
        face = aligned[shapes[0]][rig.sites]
        lights = four_lights(face)
        camera = eye_camera(eyes, (256, 128))
        images, rows = {}, []
        for shape in (shapes[0], closing):
            s = shapes.index(shape)
            ao = split_eyes(rebuild(mean, components, drive(matrix, heights[s])), len(eyes))
            drawn = [render_eye(e.points, e.triangles, e.centre, e.radius, ao[i]) for i, e in enumerate(eyes)]
            mesh = render_mesh(aligned[shape], rig.triangles, rig.corner_uv)
            albedo = np.full((8, 8, 3), 0.7, np.float32)
            references = [render_reference(mesh, albedo, camera, lights, spp=spp, seed=seed, eyes=drawn)
                          for seed in (0, 1)]
            # and an opaque Lambertian skin: the lids' occlusion without the light that passes through them
            opaque = render_reference(mesh, albedo, camera, lights, spp=spp, eyes=drawn, boundary="lambert")
            with_ao = render_realtime(mesh, albedo, camera, lights, approximation("lambert"), eyes=drawn)
            without = render_realtime(mesh, albedo, camera, lights, approximation("lambert"), eyes=drawn,
                                      use_eye_ao=False)
            mask = binary_erosion(with_ao.eyes > 0.999, iterations=1)
            row = {"pixels": int(mask.sum()), "reference_seconds": references[0].seconds}
            for key, image in (("ao", with_ao.image), ("no_ao", without.image), ("noise", references[1].diffuse)):
                diff = compare_images(references[0].diffuse, image, mask, match_gain=False)
                row[key] = {"flip": diff.flip, "de2000_mean": diff.de2000_mean,
                            "mean_ratio": float(image[mask].mean() / references[0].diffuse[mask].mean())}
            for key, image in (("ao", with_ao.image), ("no_ao", without.image)):
                diff = compare_images(opaque.diffuse, image, mask, match_gain=False)
                row[f"{key}_opaque"] = {"flip": diff.flip, "de2000_mean": diff.de2000_mean,
                                        "mean_ratio": float(image[mask].mean() / opaque.diffuse[mask].mean())}
            # the light AO is made for: a uniform sky, no lamps; against skin1 and against the opaque skin
            sky = (1.0, 1.0, 1.0)
            sky_ao = render_realtime(mesh, albedo, camera, [], approximation("lambert"), eyes=drawn, ambient=sky)
            sky_without = render_realtime(mesh, albedo, camera, [], approximation("lambert"), eyes=drawn,
                                          use_eye_ao=False, ambient=sky)
            row["sky"] = {}
            for boundary in ("index_matched", "lambert"):
                sky_reference = render_reference(mesh, albedo, camera, [], spp=spp, eyes=drawn, boundary=boundary,
                                                 ambient=sky)
                row["sky"][boundary] = {}
                for key, image in (("ao", sky_ao.image), ("no_ao", sky_without.image)):
                    diff = compare_images(sky_reference.diffuse, image, mask, match_gain=False)
                    row["sky"][boundary][key] = {
                        "flip": diff.flip, "de2000_mean": diff.de2000_mean,
                        "mean_ratio": float(image[mask].mean() / sky_reference.diffuse[mask].mean())}
            images[shape] = row
            rows.append(np.concatenate([references[0].diffuse, with_ao.image, without.image], axis=1))
    if args.sheet:
        save_picture(rows, args.sheet)
    result = {"scans": scans, "scan_faces": faces, "spp": spp, "eyes": made["eyes"], "shapes": len(shapes),
              "components": made["components"], "captured_energy": made["captured_energy"],
              "driver_joints": len(made["driver_joints"]), "bake_seconds": bake_seconds,
              "held_out_rms": made["held_out_rms"], "unchanged_rms": made["unchanged_rms"],
              "held_out_rms_per_shape": made["held_out_rms_per_shape"], "closing_shape": closing,
              "half_closing_rms": half_rms, "images": images}
    if args.json:
        print(json.dumps(result, indent=2))
        return
    print(f"{len(shapes)} shapes ({scans} scans at {faces:,} triangles), {made['components']} components "
          f"({made['captured_energy']:.1%}), {len(made['driver_joints'])} driver joints; bake + PCA "
          f"{bake_seconds:.1f} s")
    print(f"each shape left out, its AO predicted from its joints: RMS {made['held_out_rms']:.4f} (no change, the "
          f"neutral's: {made['unchanged_rms']:.4f})")
    for name, error in made["held_out_rms_per_shape"].items():
        print(f"  {name:<12} {error:.4f}")
    print(f"{closing} at half weight, against its AO baked on that mesh: driven by its joints "
          f"{half_rms['driven']:.4f}, the shapes' maps blended by weight {half_rms['shape_weights']:.4f}, no change "
          f"{half_rms['unchanged']:.4f}")
    print(f"eyes close up, {spp} spp, inside the eyes, no gain:")
    print(f"  {'shape':<12} {'pixels':>6} {'FLIP AO':>8} {'FLIP no AO':>10} {'noise':>7} {'dE AO':>6} "
          f"{'dE no AO':>8} {'mean AO/ref':>11} {'no AO/ref':>9}")
    for name, row in images.items():
        print(f"  {name:<12} {row['pixels']:>6} {row['ao']['flip']:>8.4f} {row['no_ao']['flip']:>10.4f} "
              f"{row['noise']['flip']:>7.4f} {row['ao']['de2000_mean']:>6.2f} {row['no_ao']['de2000_mean']:>8.2f} "
              f"{row['ao']['mean_ratio']:>11.3f} {row['no_ao']['mean_ratio']:>9.3f}")
    print("the same against a reference of an opaque Lambertian skin:")
    for name, row in images.items():
        print(f"  {name:<12} {row['pixels']:>6} {row['ao_opaque']['flip']:>8.4f} {row['no_ao_opaque']['flip']:>10.4f} "
              f"{'':>7} {row['ao_opaque']['de2000_mean']:>6.2f} {row['no_ao_opaque']['de2000_mean']:>8.2f} "
              f"{row['ao_opaque']['mean_ratio']:>11.3f} {row['no_ao_opaque']['mean_ratio']:>9.3f}")
    print("under a uniform sky alone (no lamps), against skin1 and against the opaque skin:")
    for name, row in images.items():
        for boundary, part in row["sky"].items():
            print(f"  {name:<12} {boundary:<13} FLIP AO {part['ao']['flip']:.4f}, no AO {part['no_ao']['flip']:.4f}; "
                  f"dE {part['ao']['de2000_mean']:.2f} / {part['no_ao']['de2000_mean']:.2f}; mean over the reference "
                  f"{part['ao']['mean_ratio']:.3f} / {part['no_ao']['mean_ratio']:.3f}")


if __name__ == "__main__":
    main()
