"""``facerig samples preview DIR``: a PNG contact sheet of a session, so a person can see the scans are scans.

One row per scan: the scan rendered from the front (its own texture, simple shading, holes and neck cut visible),
the same render with the true marker positions as green crosses (the talk's locators), and its texture atlas.
"""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from facerig_usd.geometry.mesh import read_mesh
from facerig_usd.capture.manifest import read_manifest
from facerig_usd.geometry.raster import rasterize

__all__ = ["render_scan", "contact_sheet"]


def render_scan(points: np.ndarray, faces: np.ndarray, uv: np.ndarray, uv_index: np.ndarray, texture: np.ndarray,
                size: int, view: np.ndarray) -> tuple[np.ndarray, callable]:
    """Orthographic front render (painter's algorithm over the triangles); returns the image and the projection."""
    local = (points - view[:3, 3]) @ view[:3, :3]
    lo, hi = local[:, :2].min(0), local[:, :2].max(0)
    scale = 0.92 / (hi - lo).max()
    centre = (lo + hi) / 2

    def project(p: np.ndarray) -> np.ndarray:
        q = (p - view[:3, 3]) @ view[:3, :3]
        return (q[:, :2] - centre) * scale + 0.5

    screen = project(points)
    depth = local[faces, 2].mean(1)
    order = np.argsort(depth)                    # far first: nearer triangles overwrite them
    tris = faces[order]
    ids, bary = rasterize(screen[tris], size)
    image = np.full((size, size, 3), 0.12, np.float32)
    hit = ids >= 0
    tri = tris[ids[hit]]
    tri_uv = uv[uv_index[order][ids[hit]]]
    texel_uv = (tri_uv * bary[hit][..., None]).sum(1)
    a, b, c = (local[tri[:, k]] for k in range(3))
    normal = np.cross(b - a, c - a)
    normal /= np.linalg.norm(normal, axis=1, keepdims=True) + 1e-12
    shade = 0.35 + 0.65 * np.abs(normal @ np.array([0.3, 0.4, 0.87]))
    th, tw = texture.shape[:2]
    x = np.clip((texel_uv[:, 0] * tw).astype(int), 0, tw - 1)
    y = np.clip(((1 - texel_uv[:, 1]) * th).astype(int), 0, th - 1)
    image[hit] = texture[y, x] * shade[:, None]
    return image, project


def _read_png(path: Path) -> np.ndarray:
    pixels = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if pixels is None:
        raise ValueError(f"{path}: not an image")
    return pixels[..., ::-1].astype(np.float32) / 255.0


def contact_sheet(session_dir: Path, out: Path | None = None, tile: int = 320) -> Path:
    """Write the contact sheet PNG (default ``DIR/preview.png``); returns its path."""
    session = read_manifest(session_dir)
    root = session.path.parent
    out = Path(out or root / "preview.png")
    rows = []
    for scan in session.scans:
        points, faces, uv, uv_index = read_mesh(scan.mesh)
        texture = _read_png(scan.texture)
        truth = root / "truth" / "scans" / f"{scan.name}.npz"
        view = np.eye(4)
        markers = None
        if truth.exists():
            with np.load(truth, allow_pickle=False) as data:
                view = data["rig_to_scan"]       # look at the face from the rig's front, whatever the scan pose
                markers = data["markers_scan"]
        render, project = render_scan(points, faces, uv, uv_index, texture, tile, view)
        crosses = render.copy()
        if markers is not None:
            for x, y in project(markers) * tile:
                cv2.drawMarker(crosses, (int(x), int(tile - y)), (0.1, 1.0, 0.1), cv2.MARKER_CROSS, 9, 1)
        atlas = cv2.resize(texture, (tile, tile), interpolation=cv2.INTER_AREA)
        row = (np.clip(np.concatenate([render, crosses, atlas], axis=1), 0, 1)[..., ::-1] * 255).astype(np.uint8)
        label = f"{scan.name}: {len(faces):,} triangles"
        cv2.putText(row, label, (8, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 1, cv2.LINE_AA)
        rows.append(row)
    sheet = np.concatenate(rows, axis=0)
    out.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(out), sheet):
        raise ValueError(f"{out}: could not be written")
    return out
