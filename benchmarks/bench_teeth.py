"""The teeth (Part 4, "Teeth"): how well the mouth joints predict the teeth's AO from a light in front, and
whether that AO brings the realtime teeth closer to the Mitsuba reference.

    python benchmarks/bench_teeth.py             # an ICT session of 12 scans at 60k triangles; 256 spp
    python benchmarks/bench_teeth.py --quick     # 8 scans at 30k triangles; 64 spp
    python benchmarks/bench_teeth.py --json --sheet teeth.jpg   # and a picture: reference | with AO | without

Skipped without ``../shared/data/ict-facekit`` (the procedural head has no teeth). The session is made as
``facerig samples make --source ict`` makes it (honest realism; its teeth are the ICT-FaceKit teeth, the lower
row moved by each scan's ``lower_teeth``, the jaw's true motion), then ``facerig ingest``, ``align`` and
``teeth`` with their defaults.

Part 1, the driver: each expression left out in turn, the PCA and the joints-to-weights map fitted to the others and
its AO predicted from its own joints' Y offsets alone; its RMS error against its baked AO, beside the error of
predicting no change (the neutral's AO). Then a frame between the scans: the shape that opens the mouth most at half
weight (its mesh and its jaw halfway), its AO baked there, against the AO driven by its joints (the map fitted to
all shapes), the neutral's and that shape's AO blended half and half (what driving by shape weights gives) and no
change. Part 2, the image: the shapes that open the mouth most seen close up, four lights as ``facerig render``
places them; the reference (seeds 0 and 1: the second is the noise floor) against the realtime teeth with their AO
(the shape's own, as its PCA weights rebuild it), without, and with the AO its joints drive, FLIP and CIEDE2000
inside the teeth, no gain (both renderers light the teeth as the same diffuse surface); skin1 and an opaque
Lambertian skin (``boundary="lambert"``); then a uniform sky alone (radiance 1, no lamps).
"""
from __future__ import annotations

import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

# the same session, arguments and picture as the eyes' benchmark
from benchmarks.bench_eyes import ict_render_args, make_actor, save_picture  # noqa: E402


def mouth_camera(mouth: np.ndarray, size: tuple[int, int]):
    """A camera in front of the mouth (the centre of the ``mouth`` points), 70 mm filling the frame's width."""
    from facerig_usd.render.scene import Camera

    target = np.asarray(mouth, np.float64).mean(0)
    fov_y = 12.0
    distance = 0.5 * 70.0 * size[1] / size[0] / np.tan(np.radians(fov_y / 2))
    return Camera(tuple(target + [0.0, 0.0, distance]), tuple(target), (0.0, 1.0, 0.0), fov_y, *size)


def main() -> None:
    args = ict_render_args(__doc__, "teeth")
    if args is None:
        return
    from facerig_usd.actor import read_aligned, read_rig
    from facerig_usd.driven import drive, driver_of, read_vertex_basis, rebuild, shape_joint_offsets
    from facerig_usd.geometry.mesh import concatenate_meshes, vertex_normals
    from facerig_usd.maps.occlusion import Occluder
    from facerig_usd.render.compare import compare_images
    from facerig_usd.render.realtime import approximation, render_realtime
    from facerig_usd.render.reference import render_reference
    from facerig_usd.render.scene import four_lights, render_mesh, render_teeth
    from facerig_usd.stage import open_actor
    from facerig_usd.teeth.occlusion import frontal_occlusion, jaw_points
    from facerig_usd.teeth.stage_tool import TEETH_AO, TeethSettings, jaw_transforms, make_teeth, read_teeth
    from scipy.ndimage import binary_erosion

    scans, faces, spp = (8, 30_000, 64) if args.quick else (12, 60_000, 256)
    spp = args.spp or spp
    settings = TeethSettings()
    with tempfile.TemporaryDirectory(prefix="bench_teeth.") as folder:
        actor = make_actor(Path(folder), args.ict_dir, scans, faces)
        start = time.perf_counter()
        made = make_teeth(actor, settings)
        bake_seconds = time.perf_counter() - start
        stage = open_actor(actor, load_payloads=False)
        rows, aligned, rig = read_teeth(stage), read_aligned(stage), read_rig(stage)
        basis = stage.GetPrimAtPath(TEETH_AO)
        mean, components = read_vertex_basis(basis)
        drivers, matrix = driver_of(basis, len(components))
        shapes = made["shapes"]
        joints, joint_rest, offsets = shape_joint_offsets(stage, shapes, shapes[0])
        driver_ids = [joints.index(j) for j in drivers]
        heights = offsets[:, driver_ids, 1]
        jaws, _ = jaw_transforms(stage, shapes)
        triangles = concatenate_meshes([(r.points, r.triangles) for r in rows])[1]

        def teeth_points(weights: np.ndarray) -> np.ndarray:
            return np.concatenate([jaw_points(r.points, jaws, weights) if r.row == "lower" else r.points
                                   for r in rows])

        def bake(mesh_points: np.ndarray, points: np.ndarray) -> np.ndarray:
            occluder = Occluder(*concatenate_meshes([(mesh_points, rig.triangles), (points, triangles)]))
            return frontal_occlusion(occluder, points, vertex_normals(points, triangles),
                                     np.asarray(settings.front), cone_degrees=settings.cone_degrees,
                                     rays=settings.rays)

        def shape_ao(name: str) -> np.ndarray:
            w = np.asarray(basis.GetAttribute("shapeWeights").Get(), np.float64).reshape(len(shapes), -1)
            return rebuild(mean, components, w[shapes.index(name)])

        opening = sorted(shapes[1:], key=lambda s: -made["ao_mean"][s])
        widest = opening[0]
        w = shapes.index(widest)
        half_weights = np.zeros(len(shapes))
        half_weights[w] = 0.5
        truth = bake(0.5 * (aligned[shapes[0]] + aligned[widest]), teeth_points(half_weights))
        half = {"driven": rebuild(mean, components, drive(matrix, 0.5 * heights[w])),
                "shape_weights": 0.5 * (shape_ao(shapes[0]) + shape_ao(widest)),
                "unchanged": shape_ao(shapes[0])}
        half_rms = {key: float(np.sqrt(((np.clip(v, 0, 1) - truth) ** 2).mean())) for key, v in half.items()}

        face = aligned[shapes[0]][rig.sites]
        lights = four_lights(face)
        images, pictures = {}, []
        for shape in opening[:2]:
            s = shapes.index(shape)
            weights = np.eye(len(shapes))[s]
            points = teeth_points(weights)
            camera = mouth_camera(joint_rest[driver_ids] + offsets[s, driver_ids], (256, 160))   # the lips' joints
            drawn = render_teeth(points, triangles, shape_ao(shape))
            driven = render_teeth(points, triangles, rebuild(mean, components, drive(matrix, heights[s])))
            mesh = render_mesh(aligned[shape], rig.triangles, rig.corner_uv)
            albedo = np.full((8, 8, 3), 0.7, np.float32)
            references = [render_reference(mesh, albedo, camera, lights, spp=spp, seed=seed, teeth=drawn)
                          for seed in (0, 1)]
            opaque = render_reference(mesh, albedo, camera, lights, spp=spp, teeth=drawn, boundary="lambert")
            with_ao = render_realtime(mesh, albedo, camera, lights, approximation("lambert"), teeth=drawn)
            without = render_realtime(mesh, albedo, camera, lights, approximation("lambert"), teeth=drawn,
                                      use_teeth_ao=False)
            by_joints = render_realtime(mesh, albedo, camera, lights, approximation("lambert"), teeth=driven)
            mask = binary_erosion(with_ao.teeth > 0.999, iterations=1)
            row = {"pixels": int(mask.sum()), "ao_mean": made["ao_mean"][shape],
                   "reference_seconds": references[0].seconds}
            for reference_name, reference in (("skin1", references[0]), ("opaque", opaque)):
                row[reference_name] = {}
                for key, image in (("ao", with_ao.image), ("no_ao", without.image), ("driven", by_joints.image)) + (
                        (("noise", references[1].diffuse),) if reference_name == "skin1" else ()):
                    diff = compare_images(reference.diffuse, image, mask, match_gain=False)
                    row[reference_name][key] = {
                        "flip": diff.flip, "de2000_mean": diff.de2000_mean,
                        "mean_ratio": float(image[mask].mean() / reference.diffuse[mask].mean())}
            sky = (1.0, 1.0, 1.0)
            sky_images = {key: render_realtime(mesh, albedo, camera, [], approximation("lambert"), teeth=drawn,
                                               use_teeth_ao=key == "ao", ambient=sky).image for key in ("ao", "no_ao")}
            row["sky"] = {}
            for boundary in ("index_matched", "lambert"):
                sky_reference = render_reference(mesh, albedo, camera, [], spp=spp, teeth=drawn, boundary=boundary,
                                                 ambient=sky)
                row["sky"][boundary] = {}
                for key, image in sky_images.items():
                    diff = compare_images(sky_reference.diffuse, image, mask, match_gain=False)
                    row["sky"][boundary][key] = {
                        "flip": diff.flip, "de2000_mean": diff.de2000_mean,
                        "mean_ratio": float(image[mask].mean() / sky_reference.diffuse[mask].mean())}
            images[shape] = row
            pictures.append(np.concatenate([references[0].diffuse, with_ao.image, without.image], axis=1))
    if args.sheet:
        save_picture(pictures, args.sheet)
    result = {"scans": scans, "scan_faces": faces, "spp": spp, "shapes": len(shapes),
              "vertices": made["vertices"], "components": made["components"],
              "captured_energy": made["captured_energy"], "driver_joints": made["driver_joints"],
              "bake_seconds": bake_seconds, "held_out_rms": made["held_out_rms"],
              "unchanged_rms": made["unchanged_rms"], "held_out_rms_per_shape": made["held_out_rms_per_shape"],
              "ao_mean": made["ao_mean"], "widest_shape": widest, "half_open_rms": half_rms, "images": images}
    if args.json:
        print(json.dumps(result, indent=2))
        return
    print(f"{len(shapes)} shapes ({scans} scans at {faces:,} triangles), {made['vertices']} teeth vertices, "
          f"{made['components']} components ({made['captured_energy']:.1%}), driven by "
          f"{', '.join(made['driver_joints'])}; bake + PCA {bake_seconds:.1f} s")
    print(f"each shape left out, its AO predicted from its joints: RMS {made['held_out_rms']:.4f} (no change, the "
          f"neutral's: {made['unchanged_rms']:.4f})")
    for name, error in made["held_out_rms_per_shape"].items():
        print(f"  {name:<12} {error:.4f}   (its AO mean {made['ao_mean'][name]:.3f})")
    print(f"{widest} at half weight, against its AO baked there: driven by its joints {half_rms['driven']:.4f}, "
          f"the shapes' AO blended by weight {half_rms['shape_weights']:.4f}, no change {half_rms['unchanged']:.4f}")
    print(f"the mouth close up, {spp} spp, inside the teeth, no gain:")
    print(f"  {'shape':<10} {'reference':<9} {'pixels':>6} {'FLIP AO':>8} {'no AO':>7} {'driven':>7} {'noise':>7} "
          f"{'dE AO':>6} {'no AO':>6} {'mean AO/ref':>11} {'no AO/ref':>9} {'driven/ref':>10}")
    for name, row in images.items():
        for reference_name in ("skin1", "opaque"):
            part = row[reference_name]
            noise = f"{part['noise']['flip']:>7.4f}" if "noise" in part else f"{'':>7}"
            print(f"  {name:<10} {reference_name:<9} {row['pixels']:>6} {part['ao']['flip']:>8.4f} "
                  f"{part['no_ao']['flip']:>7.4f} {part['driven']['flip']:>7.4f} {noise} "
                  f"{part['ao']['de2000_mean']:>6.2f} {part['no_ao']['de2000_mean']:>6.2f} "
                  f"{part['ao']['mean_ratio']:>11.3f} {part['no_ao']['mean_ratio']:>9.3f} "
                  f"{part['driven']['mean_ratio']:>10.3f}")
    print("under a uniform sky alone (no lamps):")
    for name, row in images.items():
        for boundary, part in row["sky"].items():
            print(f"  {name:<10} {boundary:<13} FLIP AO {part['ao']['flip']:.4f}, no AO {part['no_ao']['flip']:.4f}; "
                  f"dE {part['ao']['de2000_mean']:.2f} / {part['no_ao']['de2000_mean']:.2f}; mean over the "
                  f"reference {part['ao']['mean_ratio']:.3f} / {part['no_ao']['mean_ratio']:.3f}")


if __name__ == "__main__":
    main()
