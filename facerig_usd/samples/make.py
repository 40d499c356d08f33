"""``facerig samples make``: write a capture session (manifest, rig, scans, takes) and its ``truth/`` folder.

Scans are made and written one at a time, so a session of many dense scans never holds them all in memory.
"""
from __future__ import annotations

import json
import shutil
from collections.abc import Callable
from pathlib import Path

import numpy as np

from facerig_usd.errors import FaceRigError
from facerig_usd.files import write_image
from facerig_usd.samples.heads import REGION_NAMES, ict_head, procedural_head
from facerig_usd.samples.mocap import marker_trajectories, weight_curves, write_c3d
from facerig_usd.samples.realism import HONEST, IDEAL, Realism, dot_centres, exposure_and_white_balance, slide
from facerig_usd.samples.scans import (SkinTexture, SurfaceLocator, capture_cameras, dot_outlines, make_scan,
                                      true_normal_map)

__all__ = ["make_session", "MANIFEST_NAME", "MANIFEST_VERSION"]

MANIFEST_NAME = "session.json"
MANIFEST_VERSION = 1
CONTOUR_NOISE_MM = 0.3
"""Noise per axis of the eyelid and inner-lip points a contour tracker gives a take (a dot's: 0.2 mm)."""


def _write_obj(path: Path, vertices: np.ndarray, faces: np.ndarray, uv: np.ndarray | None,
               corner_uv_index: np.ndarray | None = None, texture: str | None = None) -> None:
    """Write an OBJ in chunks: building the text of a million faces at once left a fragmented Python heap
    behind, and a session's peak memory grew with every scan written."""
    chunk = 65536

    def write_rows(handle, template: str, rows: np.ndarray) -> None:
        for start in range(0, len(rows), chunk):
            handle.write("".join(template % tuple(row) for row in rows[start:start + chunk].tolist()))

    with open(path, "w") as handle:
        if texture:
            handle.write(f"mtllib {path.stem}.mtl\n")
        write_rows(handle, "v %.5f %.5f %.5f\n", vertices)
        if uv is not None:
            write_rows(handle, "vt %.6f %.6f\n", uv)
        if texture:
            handle.write("usemtl scan\n")
        if uv is not None:
            tex_index = corner_uv_index if corner_uv_index is not None else faces
            write_rows(handle, "f %d/%d %d/%d %d/%d\n", np.stack([faces + 1, tex_index + 1], axis=2).reshape(-1, 6))
        else:
            write_rows(handle, "f %d %d %d\n", faces + 1)
    if texture:
        path.with_suffix(".mtl").write_text(f"newmtl scan\nmap_Kd {texture}\n")


def make_session(out: Path, *, source: str = "procedural", ict_dir: Path | None = None, scans: int = 6,
                 scan_faces: int = 50_000, texture_size: int = 512, takes: int = 1, frames: int = 120,
                 seed: int = 0, noise_mm: float = 0.05, fps: float = 30.0, overwrite: bool = False,
                 realism: Realism | None = None, progress: Callable[[str], None] | None = None) -> Path:
    """Write a session to ``out``; returns the manifest path. Same arguments, same bytes.

    ``realism``: how far the capture departs from the rig (:mod:`facerig_usd.samples.realism`); default
    :data:`~facerig_usd.samples.realism.HONEST` for ``ict``, :data:`~facerig_usd.samples.realism.IDEAL` for
    ``procedural``.

    ``overwrite`` replaces a session folder made before (one holding a session.json), never another folder."""
    out = Path(out)
    if (out / MANIFEST_NAME).exists():
        if not overwrite:
            raise FaceRigError(f"{out / MANIFEST_NAME}: a session already exists here; choose another --out "
                               "or pass --overwrite")
        shutil.rmtree(out)
    elif out.exists() and any(out.iterdir()):
        raise FaceRigError(f"{out}: folder is not empty and holds no session; choose another --out")
    if source not in ("procedural", "ict"):
        raise FaceRigError(f"unknown source '{source}' (procedural or ict)")
    head = procedural_head() if source == "procedural" else ict_head(ict_dir)
    if scans < 1 or scans > len(head.expressions) + 1:
        raise FaceRigError(f"--scans must be between 1 and {len(head.expressions) + 1} for source {source}")
    say = progress or (lambda message: None)
    try:
        return _write_session(out, head, source=source, scans=scans, scan_faces=scan_faces,
                              texture_size=texture_size, takes=takes, frames=frames, seed=seed, noise_mm=noise_mm,
                              fps=fps, realism=realism, say=say)
    except BaseException:
        shutil.rmtree(out, ignore_errors=True)   # a session half written is no session: nothing is left
        raise


def _write_session(out: Path, head, *, source: str, scans: int, scan_faces: int, texture_size: int, takes: int,
                   frames: int, seed: int, noise_mm: float, fps: float, realism: Realism | None,
                   say: Callable[[str], None]) -> Path:
    for folder in ("rig", "scans", "mocap", "truth/scans", "truth/takes"):
        (out / folder).mkdir(parents=True, exist_ok=True)

    # the rig: base mesh with its UVs (face-varying), marker sites, painted region weights
    corner_uv = head.tri_uv.reshape(-1, 2)
    _write_obj(out / "rig" / "base.obj", head.vertices, head.triangles, corner_uv,
               np.arange(len(corner_uv)).reshape(-1, 3))
    (out / "rig" / "markers.json").write_text(json.dumps(
        {name: int(v) for name, v in zip(head.marker_names, head.marker_vertices)}, indent=1) + "\n")
    (out / "rig" / "joints.json").write_text(json.dumps(head.joint_sites, indent=1) + "\n")
    np.savez_compressed(out / "rig" / "regions.npz", names=np.asarray(REGION_NAMES), weights=head.region_weights)
    if head.eyes is not None:
        _write_obj(out / "rig" / "eyes.obj", head.eyes[0], head.eyes[1], None)
    if head.teeth is not None:
        _write_obj(out / "rig" / "teeth_upper.obj", *head.teeth.upper, None)
        _write_obj(out / "rig" / "teeth_lower.obj", *head.teeth.lower, None)

    realism = realism or (HONEST if source == "ict" else IDEAL)
    realism_rng = np.random.default_rng([seed, 2000])
    centres = dot_centres(head.vertices, head.triangles, head.marker_vertices, realism.dot_offset_mm, realism_rng)
    radii = realism_rng.uniform(*realism.dot_radius_mm, len(head.marker_vertices))
    reach = realism.dot_offset_mm[1] + realism.dot_radius_mm[1] + realism.skull_slide_mm
    dots = dot_outlines(head, radius_mm=max(reach, 1.5))
    movable = head.rigid if realism.skull_slide_mm > 0 else None
    skin = SkinTexture(head, texture_size, seed, dots, centres=centres.on(head.vertices, head.triangles),
                       radii=radii, outline_radius_mm=max(reach, 1.5), movable=movable)
    locator = SurfaceLocator(head)
    expression_names = ["neutral"] + list(head.expressions)[: scans - 1]
    scan_entries = []
    for index, name in enumerate(expression_names):
        say(f"scan {index + 1}/{len(expression_names)}: {name}")
        weights = {} if name == "neutral" else head.expressions[name]
        offsets = head.expression_offsets(weights)
        scan_dots = centres
        if movable is not None and name != "neutral":
            scan_dots = slide(head.vertices, head.triangles, centres, movable, realism.skull_slide_mm,
                              np.random.default_rng([seed, 3000 + index]))
        albedo = skin.albedo(offsets, None if scan_dots is centres else scan_dots.on(head.vertices, head.triangles))
        height = skin.height(offsets, realism.detail_mm) if realism.detail_mm > 0 else None
        colour = exposure_and_white_balance(np.random.default_rng([seed, 4000 + index]), realism.exposure)
        scan = make_scan(head, offsets, albedo, faces=scan_faces, texture_size=texture_size,
                         rng=np.random.default_rng([seed, index]), noise_mm=noise_mm, locator=locator,
                         any_pose=realism.any_pose, height=height,
                         colour=None if realism.exposure <= 0 else colour)
        _write_obj(out / "scans" / f"{name}.obj", scan.vertices, scan.faces, scan.uv, texture=f"{name}.png")
        write_image(out / "scans" / f"{name}.png", scan.texture, srgb=True)
        write_image(out / "truth" / "scans" / f"{name}_diffuse_rig_uv.exr", albedo, srgb=False)
        write_image(out / "truth" / "scans" / f"{name}_scan_texel_rig_uv.exr", scan.rig_uv_of_texel, srgb=False)
        write_image(out / "truth" / "scans" / f"{name}_normal_rig_uv.exr",
                    true_normal_map(head, offsets, height, skin.ids, skin.bary), half=True)
        rig_points = head.vertices + offsets
        jaw, jaw_residual = head.teeth.lower_transform(weights) if head.teeth is not None else (np.eye(4), 0.0)
        markers_rig = scan_dots.on(rig_points, head.triangles)   # the dots' centres: off their vertices
        markers_scan = markers_rig @ scan.rig_to_scan[:3, :3].T + scan.rig_to_scan[:3, 3]
        np.savez_compressed(out / "truth" / "scans" / f"{name}.npz", rig_points=rig_points,
                            rig_to_scan=scan.rig_to_scan, marker_names=np.asarray(head.marker_names),
                            markers_rig=markers_rig, markers_scan=markers_scan,
                            marker_rig_uv=(head.tri_uv[scan_dots.triangles] * scan_dots.bary[..., None]).sum(1),
                            marker_vertices=head.marker_vertices, dot_radius_mm=radii,
                            scan_vertex_rig_uv=scan.vertex_rig_uv,
                            injected_degenerate_faces=scan.degenerate_faces,
                            shape_names=np.asarray(sorted(weights), dtype=str),
                            shape_weights=np.asarray([weights[k] for k in sorted(weights)]),
                            lower_teeth_transform=jaw, lower_teeth_residual_mm=jaw_residual)
        entry = {"name": name, "mesh": f"scans/{name}.obj", "texture": f"scans/{name}.png",
                 "expression": name, "facs": head.facs.get(name, []), "neutral": name == "neutral"}
        if head.teeth is not None:
            # the jaw as a capture team records it for each scan (from the teeth the scan shows, or a jaw
            # tracker): the lower teeth's rigid motion in the rig's frame, here the true one
            entry["lower_teeth"] = [round(float(v), 6) for v in jaw.reshape(-1)]
        scan_entries.append(entry)
        del scan, albedo

    # takes are played on the scanned expressions, the shapes the actor's rig will have, so that the solve's
    # weights have a truth to meet; the source shapes' weights they make are kept too
    take_shapes = expression_names[1:]
    take_offsets = [head.expression_offsets(head.expressions[name]) for name in take_shapes]
    source_names = sorted(head.shapes)
    source_of = np.array([[head.expressions[e].get(n, 0.0) for n in source_names] for e in take_shapes])
    take_entries = []
    for take in range(takes):
        say(f"take {take + 1}/{takes}")
        take_rng = np.random.default_rng([seed, 1000 + take])
        weights = weight_curves(take_shapes, frames, take_rng)
        positions, head_motion = marker_trajectories(head, take_offsets, weights, take_rng)
        names = list(head.marker_names)
        if head.joint_sites:
            # the eyelid margins and inner lips carry no dot: a contour tracker on the capture's video gives
            # them (noisier than a dot, CONTOUR_NOISE_MM), with the same head motion; own generator, so that
            # the dots' samples are those of a session without them
            tracked, _ = marker_trajectories(head, take_offsets, weights, np.random.default_rng([seed, 2000 + take]),
                                             noise_mm=CONTOUR_NOISE_MM, gap_count=2, motion=head_motion,
                                             vertices=np.array(list(head.joint_sites.values())))
            positions = np.concatenate([positions, tracked], axis=1)
            names += list(head.joint_sites)
        write_c3d(out / "mocap" / f"take{take + 1:02d}.c3d", names, positions, fps)
        np.savez_compressed(out / "truth" / "takes" / f"take{take + 1:02d}.npz",
                            shape_names=np.asarray(take_shapes, dtype=str), weights=weights,
                            source_shape_names=np.asarray(source_names, dtype=str),
                            source_weights=weights @ source_of.reshape(len(take_shapes), len(source_names)),
                            head_to_capture=head_motion, marker_names=np.asarray(head.marker_names),
                            tracked_names=np.asarray(list(head.joint_sites), dtype=str))
        take_entries.append({"name": f"take{take + 1:02d}", "c3d": f"mocap/take{take + 1:02d}.c3d", "fps": fps})

    manifest = {
        "format": "facerig-session", "version": MANIFEST_VERSION,
        "actor": f"synthetic {source} actor (seed {seed})", "units": "mm",
        "capture": {"cameras": len(capture_cameras(head.vertices)), "resolution": [5184, 3456]},
        "rig": {"mesh": "rig/base.obj", "markers": "rig/markers.json", "joints": "rig/joints.json",
                "regions": "rig/regions.npz",
                "rigid_markers": [n for n, r in zip(head.marker_names, head.rigid) if r],
                "dot_radius": 1.5, **({"eyes": "rig/eyes.obj"} if head.eyes is not None else {}),
                **({"teeth": {"upper": "rig/teeth_upper.obj", "lower": "rig/teeth_lower.obj"}}
                   if head.teeth is not None else {})},
        "scans": scan_entries, "takes": take_entries,
        "generator": {"source": source, "seed": seed, "scan_faces": scan_faces, "texture_size": texture_size,
                      "noise_mm": noise_mm, "realism": realism.as_dict()},
    }
    path = out / MANIFEST_NAME
    path.write_text(json.dumps(manifest, indent=2) + "\n")
    return path
