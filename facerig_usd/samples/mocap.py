"""Synthetic mocap takes: smooth co-activated weight curves, marker trajectories, C3D files (ezc3d)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from facerig_usd.samples.heads import SourceHead

__all__ = ["weight_curves", "marker_trajectories", "write_c3d"]


def weight_curves(shapes: list[str], frames: int, rng: np.random.Generator) -> np.ndarray:
    """(frames, shapes) weights in [0, 1]: onset, hold and release bumps; _L and _R shapes mostly together."""
    weights = np.zeros((frames, len(shapes)))
    t = np.arange(frames)
    index = {name: i for i, name in enumerate(shapes)}
    for i, name in enumerate(shapes):
        if name.endswith("_R") and name[:-2] + "_L" in index and rng.random() < 0.7:
            continue  # copied from its left partner below
        for _ in range(rng.poisson(max(frames / 90.0, 1.0))):
            onset, hold, ramp = rng.uniform(0, frames), rng.uniform(5, 40), rng.uniform(4, 15)
            peak = rng.uniform(0.3, 1.0)
            rise = np.clip((t - onset) / ramp, 0, 1)
            fall = np.clip((onset + ramp + hold + ramp - t) / ramp, 0, 1)
            curve = peak * np.minimum(rise, fall)
            weights[:, i] = np.maximum(weights[:, i], curve * curve * (3 - 2 * curve))
    for i, name in enumerate(shapes):
        partner = name[:-2] + "_L" if name.endswith("_R") else None
        if partner in index and not weights[:, i].any():
            weights[:, i] = weights[:, index[partner]] * rng.uniform(0.8, 1.0)
    return np.clip(weights, 0, 1)


def marker_trajectories(head: SourceHead, offsets: list[np.ndarray], weights: np.ndarray, rng: np.random.Generator,
                        noise_mm: float = 0.2, gap_count: int = 4, vertices: np.ndarray | None = None,
                        motion: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(frames, markers, 3) positions in mm (the weighted sum of ``offsets``, one (V, 3) array per column of
    ``weights``, rigid head motion, noise, NaN gaps) and the (frames, 4, 4) head motion, rig space to capture
    space, column-vector convention. ``vertices``: the sites (default the head's marker vertices); ``motion``:
    the head motion to use (default a new one)."""
    frames = len(weights)
    vertices = head.marker_vertices if vertices is None else np.asarray(vertices, np.int64)
    sites = head.vertices[vertices]
    deltas = np.stack([shape[vertices] for shape in offsets]) if len(offsets) else \
        np.zeros((0, len(sites), 3))   # (S, M, 3)
    local = sites[None] + np.einsum("fs,smk->fmk", weights, deltas)
    if motion is not None:
        out = np.einsum("fij,fmj->fmi", motion[:, :3, :3], local) + motion[:, None, :3, 3]
        return _noise_and_gaps(out, rng, noise_mm, gap_count), motion
    t = np.arange(frames) / 30.0
    yaw = np.radians(6.0) * np.sin(2 * np.pi * 0.15 * t + rng.uniform(0, 6))
    pitch = np.radians(4.0) * np.sin(2 * np.pi * 0.23 * t + rng.uniform(0, 6))
    out = np.empty_like(local)
    motion = np.tile(np.eye(4), (frames, 1, 1))
    for f in range(frames):
        cy, sy, cp, sp = np.cos(yaw[f]), np.sin(yaw[f]), np.cos(pitch[f]), np.sin(pitch[f])
        rot = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]]) @ np.array([[1, 0, 0], [0, cp, -sp], [0, sp, cp]])
        shift = [3.0 * np.sin(t[f]), 2.0 * np.sin(0.7 * t[f]), 0.0]
        out[f] = local[f] @ rot.T + shift
        motion[f, :3, :3], motion[f, :3, 3] = rot, shift
    return _noise_and_gaps(out, rng, noise_mm, gap_count), motion


def _noise_and_gaps(out: np.ndarray, rng: np.random.Generator, noise_mm: float, gap_count: int) -> np.ndarray:
    out += rng.normal(0, noise_mm, out.shape)
    frames = len(out)
    for _ in range(gap_count):
        marker, start = rng.integers(0, out.shape[1]), rng.integers(0, max(frames - 15, 1))
        out[start:start + rng.integers(3, 15), marker] = np.nan
    return out


def write_c3d(path: Path, names: list[str], positions: np.ndarray, fps: float) -> None:
    """Write (frames, markers, 3) positions in mm as a C3D file; NaN samples become occluded ones (residual
    -1, position 0, as the C3D format marks them)."""
    import ezc3d

    c3d = ezc3d.c3d()
    c3d["parameters"]["POINT"]["RATE"]["value"] = [float(fps)]
    c3d["parameters"]["POINT"]["LABELS"]["value"] = list(names)
    c3d["parameters"]["POINT"]["UNITS"]["value"] = ["mm"]
    points = np.ones((4, positions.shape[1], positions.shape[0]))
    points[:3] = np.nan_to_num(np.transpose(positions, (2, 1, 0)))
    c3d["data"]["points"] = points
    # the C3D convention for a sample the cameras lost: residual -1 (readers other than ezc3d ignore NaN)
    occluded = ~np.isfinite(positions).all(-1).T                               # (markers, frames)
    c3d["data"]["meta_points"] = {"residuals": np.where(occluded, -1.0, 0.0)[None],
                                  "camera_masks": np.zeros((7,) + occluded.shape, bool)}
    c3d.write(str(path))
