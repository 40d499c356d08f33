"""Source heads for synthetic capture sessions: a base rig (mesh, UVs, marker sites, regions) and expressions.

Both sources give the same :class:`SourceHead`; units are millimetres, +Y up, the face looking down +Z.
"""
from __future__ import annotations

import gzip
import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from facerig_usd.errors import FaceRigError

__all__ = ["SourceHead", "REGION_NAMES", "procedural_head", "ict_head", "ICT_DIR_VARIABLE", "ict_dir_from"]

REGION_NAMES = ("foreheadBrows", "eyes", "nose", "cheekLeft", "cheekRight", "mouthLeft", "mouthRight", "chinNeck")
ICT_DIR_VARIABLE = "FACERIG_ICT_DIR"
"""The environment variable naming the ICT-FaceKit folder when no ``--ict-dir`` is given."""


def ict_dir_from(ict_dir: Path | str | None) -> Path:
    """The ICT-FaceKit folder: ``ict_dir``, else ``$FACERIG_ICT_DIR``; a clear error when neither is given."""
    chosen = ict_dir or os.environ.get(ICT_DIR_VARIABLE)
    if not chosen:
        raise FaceRigError(f"the ict source needs the ICT-FaceKit folder: pass --ict-dir or set {ICT_DIR_VARIABLE} "
                           "(in this project: ../shared/data/ict-facekit)")
    return Path(chosen)


@dataclass
class Teeth:
    """The upper and lower teeth (points in mm, triangles) and, per source shape, the lower teeth's offsets (the
    jaw's motion): the upper teeth stay with the skull."""

    upper: tuple[np.ndarray, np.ndarray]
    lower: tuple[np.ndarray, np.ndarray]
    lower_shapes: dict[str, np.ndarray]

    def lower_transform(self, weights: dict[str, float]) -> tuple[np.ndarray, float]:
        """The rigid motion (4 x 4, acting on column vectors) that best fits the lower teeth under the shape
        ``weights`` (Kabsch), and its RMS residual in mm (the sum of rigid offsets is nearly rigid)."""
        rest = self.lower[0]
        moved = rest + sum((w * self.lower_shapes[n] for n, w in weights.items() if n in self.lower_shapes),
                           np.zeros_like(rest))
        centre, target = rest.mean(0), moved.mean(0)
        u, _, vt = np.linalg.svd((rest - centre).T @ (moved - target))
        flip = np.diag([1.0, 1.0, np.sign(np.linalg.det(vt.T @ u.T))])
        rotation = vt.T @ flip @ u.T
        matrix = np.eye(4)
        matrix[:3, :3], matrix[:3, 3] = rotation, target - rotation @ centre
        residual = float(np.sqrt(((rest @ rotation.T + matrix[:3, 3] - moved) ** 2).sum(1).mean()))
        return matrix, residual


@dataclass
class SourceHead:
    """A base rig and its expressions. ``tri_uv`` holds each triangle's corner UVs (UVs may be face-varying)."""

    name: str
    vertices: np.ndarray            # (V, 3) neutral, mm
    triangles: np.ndarray           # (T, 3) vertex indices
    tri_uv: np.ndarray              # (T, 3, 2) rig UVs per corner
    marker_names: list[str]
    marker_vertices: np.ndarray     # (M,) vertex index of each marker site
    region_weights: np.ndarray      # (V, 8), rows sum to one
    shapes: dict[str, np.ndarray]   # blendshape name -> (V, 3) offsets from neutral
    expressions: dict[str, dict[str, float]] = field(default_factory=dict)  # expression -> shape weights
    facs: dict[str, list[str]] = field(default_factory=dict)
    hole_vertices: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))  # where photogrammetry fails
    rigid: np.ndarray | None = None    # (M,) marker sites on rigid anatomy (default: those no shape moves)
    joint_sites: dict[str, int] = field(default_factory=dict)  # extra joint sites without a dot (inner lips)
    eyes: tuple[np.ndarray, np.ndarray] | None = None   # the eyeballs: points (mm) and triangles, rigid
    teeth: "Teeth | None" = None

    def __post_init__(self) -> None:
        if self.rigid is None:
            motion = np.max([np.linalg.norm(s[self.marker_vertices], axis=1) for s in self.shapes.values()], axis=0)
            self.rigid = motion < 0.05

    def expression_offsets(self, weights: dict[str, float]) -> np.ndarray:
        out = np.zeros_like(self.vertices)
        for shape, weight in weights.items():
            out += weight * self.shapes[shape]
        return out


def _soft_regions(points: np.ndarray, centres: np.ndarray, sigma: float) -> np.ndarray:
    """Smooth painted-looking region weights: a softmax of squared distance to each region's centre."""
    d2 = ((points[:, None, :] - centres[None, :, :]) ** 2).sum(-1)
    logits = -d2 / (2.0 * sigma ** 2)
    logits -= logits.max(axis=1, keepdims=True)
    w = np.exp(logits)
    return w / w.sum(axis=1, keepdims=True)


def _bump(points: np.ndarray, centre, radius: float) -> np.ndarray:
    return np.exp(-((points - np.asarray(centre)) ** 2).sum(-1) / (2.0 * radius ** 2))


def procedural_head(resolution: tuple[int, int] = (112, 88)) -> SourceHead:
    """A head made by code: a squashed ellipsoid with nose, brows and chin, 8 regions and 12 shapes."""
    nu, nv = resolution
    u = np.linspace(0.0, 1.0, nu)
    v = np.linspace(0.0, 1.0, nv)
    uu, vv = np.meshgrid(u, v)
    theta = (uu - 0.5) * np.radians(280.0)          # azimuth, 0 = front (+Z); open at the back
    height = (vv - 0.35) * 240.0                    # chin/neck at the bottom, crown at the top
    profile = 1.0 - np.clip((vv - 0.62) / 0.42, 0, 1) ** 2     # rounds the crown
    neck = 0.62 + 0.38 * np.clip((vv - 0.08) / 0.25, 0, 1)
    ax = 75.0 * np.sqrt(np.clip(profile, 0.02, 1)) * neck
    az = 95.0 * np.sqrt(np.clip(profile, 0.02, 1)) * neck
    x = ax * np.sin(theta)
    z = az * np.cos(theta)
    y = height
    pts = np.stack([x.ravel(), y.ravel(), z.ravel()], axis=1)
    front = np.clip(np.cos(theta.ravel()), 0, 1)
    nose = 22.0 * _bump(pts[:, :2], (0.0, 25.0), 11.0) * front
    brow = 5.0 * _bump(pts[:, :2] * [0.35, 1.0], (0.0, 62.0), 6.0) * front
    chin = 6.0 * _bump(pts[:, :2], (0.0, -38.0), 12.0) * front
    pts[:, 2] += nose + brow + chin
    quads = []
    for row in range(nv - 1):
        for col in range(nu - 1):
            i = row * nu + col
            quads.append((i, i + 1, i + 1 + nu, i + nu))
    quads = np.asarray(quads)
    tris = np.concatenate([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]])
    uv = np.stack([uu.ravel(), vv.ravel()], axis=1)
    tri_uv = uv[tris]

    # marker sites on a jittered grid over the front of the face, denser below the jaw
    rng = np.random.default_rng(12345)
    front_ids = np.flatnonzero((np.abs(theta.ravel()) < np.radians(70)) & (vv.ravel() > 0.12) & (vv.ravel() < 0.78))
    chosen: list[int] = []
    for vid in rng.permutation(front_ids):
        if all(np.linalg.norm(pts[vid] - pts[c]) > 14.0 for c in chosen):
            chosen.append(int(vid))
    below_jaw = np.flatnonzero((np.abs(theta.ravel()) < np.radians(60)) & (vv.ravel() > 0.1) & (vv.ravel() < 0.25))
    for vid in rng.permutation(below_jaw):
        if all(np.linalg.norm(pts[vid] - pts[c]) > 9.0 for c in chosen):
            chosen.append(int(vid))
    markers = np.asarray(sorted(chosen))
    names = [f"m{i:03d}" for i in range(len(markers))]

    centres = np.array([[0, 75, 85], [0, 45, 90], [0, 25, 110], [45, 15, 70], [-45, 15, 70],
                        [18, -12, 92], [-18, -12, 92], [0, -55, 60]], dtype=float)
    regions = _soft_regions(pts, centres, sigma=18.0)

    f = front[:, None]
    shapes: dict[str, np.ndarray] = {}
    for side, sx in (("L", 1.0), ("R", -1.0)):
        corner = (sx * 26.0, -8.0, 88.0)
        shapes[f"mouthSmile_{side}"] = f * _bump(pts, corner, 14.0)[:, None] * np.array([sx * 4.0, 6.0, -3.0])
        shapes[f"browInnerUp_{side}"] = f * _bump(pts, (sx * 14.0, 58.0, 90.0), 12.0)[:, None] * [0, 6.0, 0]
        shapes[f"browDown_{side}"] = f * _bump(pts, (sx * 22.0, 55.0, 88.0), 12.0)[:, None] * [0, -4.0, 1.0]
        shapes[f"cheekPuff_{side}"] = f * _bump(pts, (sx * 40.0, 0.0, 75.0), 16.0)[:, None] * [sx * 5.0, 0, 6.0]
        shapes[f"eyeSquint_{side}"] = f * _bump(pts, (sx * 30.0, 40.0, 85.0), 9.0)[:, None] * [0, 3.0, 0]
    jaw = np.clip((-5.0 - pts[:, 1]) / 30.0, 0, 1) * (pts[:, 1] > -110)
    shapes["jawOpen"] = f * jaw[:, None] * np.array([0, -18.0, -4.0])
    shapes["mouthPucker"] = f * _bump(pts, (0.0, -8.0, 95.0), 12.0)[:, None] * np.array([0, 0, 8.0])
    expressions = {
        "smile": {"mouthSmile_L": 1.0, "mouthSmile_R": 1.0, "eyeSquint_L": 0.6, "eyeSquint_R": 0.6},
        "jawOpen": {"jawOpen": 1.0},
        "browsUp": {"browInnerUp_L": 1.0, "browInnerUp_R": 1.0},
        "frown": {"browDown_L": 1.0, "browDown_R": 1.0},
        "pucker": {"mouthPucker": 1.0},
        "puff": {"cheekPuff_L": 1.0, "cheekPuff_R": 1.0},
        "smileLeft": {"mouthSmile_L": 1.0, "eyeSquint_L": 0.7},
        "smileRight": {"mouthSmile_R": 1.0, "eyeSquint_R": 0.7},
        "surprise": {"jawOpen": 0.6, "browInnerUp_L": 1.0, "browInnerUp_R": 1.0},
        "wideSmile": {"mouthSmile_L": 1.0, "mouthSmile_R": 1.0, "jawOpen": 0.4, "eyeSquint_L": 1.0,
                      "eyeSquint_R": 1.0},
    }
    facs = {"smile": ["AU6", "AU12"], "jawOpen": ["AU27"], "browsUp": ["AU1"], "frown": ["AU4"],
            "pucker": ["AU18"], "puff": ["AU34"], "surprise": ["AU1", "AU2", "AU26"]}
    mouth = np.flatnonzero((np.abs(pts[:, 0]) < 16) & (np.abs(pts[:, 1] + 8) < 3.0) & (front > 0.8))
    return SourceHead("procedural", pts, tris, tri_uv, names, markers, regions, shapes, expressions, facs, mouth)


def _read_obj_gz(path: Path) -> tuple[np.ndarray, np.ndarray, list[list[tuple[int, int]]], list[str]]:
    vertices, uvs, faces, materials = [], [], [], []
    material = ""
    with gzip.open(path, "rt") as handle:
        for line in handle:
            if line.startswith("v "):
                vertices.append(line.split()[1:4])
            elif line.startswith("vt "):
                uvs.append(line.split()[1:3])
            elif line.startswith("f "):
                corners = []
                for token in line.split()[1:]:
                    parts = token.split("/")
                    corners.append((int(parts[0]) - 1, int(parts[1]) - 1 if len(parts) > 1 and parts[1] else -1))
                faces.append(corners)
                materials.append(material)
            elif line.startswith("usemtl"):
                material = line.split()[1]
    return np.asarray(vertices, float), np.asarray(uvs, float), faces, materials


def _read_positions_gz(path: Path) -> np.ndarray:
    with gzip.open(path, "rt") as handle:
        return np.asarray([line.split()[1:4] for line in handle if line.startswith("v ")], float)


ICT_FACE_HEAD_VERTICES = 11248  # face 0-9408, head and neck 9409-11247 (the model's documentation)
ICT_EYEBALL_VERTICES = (21451, 24591)   # sclera and iris, left then right (its material groups)
ICT_TEETH_VERTICES = (17039, 21451)     # upper and lower teeth (the model's documentation)
ICT_COMBINATIONS = {
    "smile": {"mouthSmile_L": 1.0, "mouthSmile_R": 1.0, "cheekSquint_L": 1.0, "cheekSquint_R": 1.0},
    "jawOpen": {"jawOpen": 1.0},
    "browsUp": {"browInnerUp_L": 1.0, "browInnerUp_R": 1.0, "browOuterUp_L": 1.0, "browOuterUp_R": 1.0},
    "frown": {"browDown_L": 1.0, "browDown_R": 1.0, "mouthFrown_L": 0.6, "mouthFrown_R": 0.6},
    "pucker": {"mouthPucker": 1.0},
    "puff": {"cheekPuff_L": 1.0, "cheekPuff_R": 1.0},
    "blink": {"eyeBlink_L": 1.0, "eyeBlink_R": 1.0},
    "sneer": {"noseSneer_L": 1.0, "noseSneer_R": 1.0, "mouthUpperUp_L": 0.5, "mouthUpperUp_R": 0.5},
    "surprise": {"jawOpen": 0.5, "browInnerUp_L": 1.0, "browInnerUp_R": 1.0, "eyeWide_L": 1.0, "eyeWide_R": 1.0},
    "funnel": {"mouthFunnel": 1.0},
    "stretch": {"mouthStretch_L": 1.0, "mouthStretch_R": 1.0},
    "press": {"mouthPress_L": 1.0, "mouthPress_R": 1.0},
    "smileLeft": {"mouthSmile_L": 1.0, "cheekSquint_L": 1.0},
    "smileRight": {"mouthSmile_R": 1.0, "cheekSquint_R": 1.0},
    "jawLeft": {"jawLeft": 1.0},
    "jawRight": {"jawRight": 1.0},
    "dimple": {"mouthDimple_L": 1.0, "mouthDimple_R": 1.0},
    "rollLips": {"mouthRollLower": 1.0, "mouthRollUpper": 1.0},
    "shrug": {"mouthShrugLower": 1.0, "mouthShrugUpper": 1.0},
    "squint": {"eyeSquint_L": 1.0, "eyeSquint_R": 1.0, "cheekSquint_L": 0.5, "cheekSquint_R": 0.5},
    "mouthLeft": {"mouthLeft": 1.0},
    "mouthRight": {"mouthRight": 1.0},
    "jawForward": {"jawForward": 1.0},
    "closeMouth": {"jawOpen": 0.6, "mouthClose": 0.6},
}
ICT_FACS = {"smile": ["AU6", "AU12"], "jawOpen": ["AU27"], "browsUp": ["AU1", "AU2"], "frown": ["AU4", "AU15"],
            "pucker": ["AU18"], "puff": ["AU34"], "blink": ["AU45"], "sneer": ["AU9", "AU10"],
            "surprise": ["AU1", "AU2", "AU5", "AU26"], "funnel": ["AU22"], "stretch": ["AU20"], "press": ["AU24"]}


def ict_head(ict_dir: Path | None = None, marker_count: int = 150) -> SourceHead:
    """The ICT-FaceKit face and head-and-neck region as a base rig (converted from cm to mm)."""
    ict_dir = ict_dir_from(ict_dir)
    neutral_path = ict_dir / "generic_neutral_mesh.obj.gz"
    if not neutral_path.exists():
        raise FaceRigError(f"{neutral_path}: ICT-FaceKit neutral not found (check --ict-dir or {ICT_DIR_VARIABLE})")
    vertices, uvs, faces, _materials = _read_obj_gz(neutral_path)
    indices = json.loads((ict_dir / "vertex_indices.json").read_text())
    keep = ICT_FACE_HEAD_VERTICES
    tris, tri_uv = [], []
    for face in faces:
        if max(c[0] for c in face) >= keep:
            continue
        for k in range(1, len(face) - 1):
            corner = (face[0], face[k], face[k + 1])
            tris.append([c[0] for c in corner])
            tri_uv.append([uvs[c[1]] for c in corner])
    tris, tri_uv = np.asarray(tris), np.asarray(tri_uv)
    pts = vertices[:keep] * 10.0
    eye_lo, eye_hi = ICT_EYEBALL_VERTICES
    eye_tris = np.asarray([[face[0][0], face[k][0], face[k + 1][0]] for face in faces
                           if eye_lo <= min(c[0] for c in face) and max(c[0] for c in face) < eye_hi
                           for k in range(1, len(face) - 1)]) - eye_lo
    eyes = (vertices[eye_lo:eye_hi] * 10.0, eye_tris)
    shapes, teeth_offsets = {}, {}
    for name in sorted({s for combo in ICT_COMBINATIONS.values() for s in combo}):
        shape_path = ict_dir / f"{name}.obj.gz"
        if not shape_path.exists():
            raise FaceRigError(f"{shape_path}: ICT-FaceKit shape missing")
        positions = _read_positions_gz(shape_path) * 10.0
        shapes[name] = positions[:keep] - pts
        teeth_offsets[name] = positions[slice(*ICT_TEETH_VERTICES)] - vertices[slice(*ICT_TEETH_VERTICES)] * 10.0
    teeth = _ict_teeth(vertices, faces, teeth_offsets)
    landmarks = np.asarray(indices["idx_to_landmark_verts"], dtype=np.int64)
    chosen = list(dict.fromkeys(int(v) for v in landmarks))
    # sites on the skull, which no expression moves, for the rigid pre-alignment (the model's rigid vertices)
    static = np.asarray(indices["idx_to_rigid_verts"], dtype=np.int64)
    static = static[static < keep]
    still = np.max([np.linalg.norm(shape[static], axis=1) for shape in shapes.values()], axis=0) < 1e-3
    static = static[still & (pts[static, 1] > -60.0)]
    rigid_ids = [int(static[np.argmax(pts[static, 1])])]
    for _ in range(7):
        gap = np.min(np.linalg.norm(pts[static][:, None] - pts[rigid_ids][None], axis=2), axis=1)
        rigid_ids.append(int(static[np.argmax(gap)]))
    chosen += [v for v in rigid_ids if v not in chosen]
    face = np.arange(6706)  # the narrow face area of the model's documentation
    # extra sites by farthest-point sampling over the face; below the jaw is sampled twice as densely
    below = np.flatnonzero((pts[:9409, 1] < pts[landmarks[8], 1] + 5.0) & (pts[:9409, 2] > pts[landmarks[8], 2] - 60))
    for pool, count in ((face, marker_count - len(chosen) - 30), (below, 30)):
        dist = np.min(np.linalg.norm(pts[pool][:, None] - pts[chosen][None], axis=2), axis=1)
        for _ in range(max(count, 0)):
            best = int(np.argmax(dist))
            chosen.append(int(pool[best]))
            dist = np.minimum(dist, np.linalg.norm(pts[pool] - pts[pool[best]], axis=1))
    markers = np.asarray(chosen)
    names = [f"lm{i:02d}" if i < len(landmarks) else f"m{i:03d}" for i in range(len(markers))]
    rigid = np.isin(markers, rigid_ids)
    lm = pts[landmarks]
    centres = np.array([
        lm[17:27].mean(0) + [0, 25, 0],              # forehead and brows
        lm[36:48].mean(0),                           # eyes
        lm[27:36].mean(0),                           # nose
        (lm[1] + lm[31]) / 2 if lm[1, 0] > 0 else (lm[15] + lm[35]) / 2,
        (lm[15] + lm[35]) / 2 if lm[1, 0] > 0 else (lm[1] + lm[31]) / 2,
        (lm[48] + lm[62]) / 2, (lm[54] + lm[62]) / 2,
        lm[8] + [0, -25, -20],                       # chin and neck
    ])
    if centres[5, 0] < centres[6, 0]:
        centres[[5, 6]] = centres[[6, 5]]             # mouthLeft is the actor's left (+X)
    regions = _soft_regions(pts, centres, sigma=22.0)
    tri_uv[..., 0] *= 0.5  # the model's UVs span two tiles (face, head); the rig keeps both in one texture
    # photogrammetry fails inside the nostrils and the ear bowls: small balls around them lose their scan
    nostril_centres = lm[[31, 35]] + [0.0, 2.0, -5.0]
    nostrils = np.min(np.linalg.norm(pts[:, None] - nostril_centres[None], axis=2), axis=1) < 5.0
    band = np.abs(pts[:, 1] - lm[36:48, 1].mean()) < 25.0
    ears = np.zeros(keep, bool)
    for side in (1.0, -1.0):
        rim = np.flatnonzero(band & (side * pts[:, 0] > 0))
        outer = pts[rim[np.argmax(side * pts[rim, 0])]]
        ears |= np.linalg.norm(pts - (outer - [side * 8.0, 0.0, 0.0]), axis=1) < 12.0
    holes = np.flatnonzero(nostrils | ears)
    # dots are painted where a make-up artist can: not on the eyelid margins or inside the lips (landmarks
    # 36-47, 60-67: those become extra joint sites without a dot), and never closer than 6 mm
    painted = np.zeros(len(markers), bool)
    unpaintable = set(range(36, 48)) | set(range(60, 68))
    for i in range(len(markers)):
        if i in unpaintable:
            continue
        placed = markers[painted]
        if len(placed) == 0 or np.min(np.linalg.norm(pts[placed] - pts[markers[i]], axis=1)) >= 6.0:
            painted[i] = True
    joint_sites = {names[i]: int(markers[i]) for i in np.flatnonzero(~painted)}
    names = [n for n, p in zip(names, painted) if p]
    markers, rigid = markers[painted], rigid[painted]
    return SourceHead("ict", pts, tris, tri_uv, names, markers, regions, shapes, dict(ICT_COMBINATIONS),
                      dict(ICT_FACS), holes, rigid, joint_sites, eyes, teeth)


def _ict_teeth(vertices: np.ndarray, faces: list, offsets: dict[str, np.ndarray]) -> Teeth:
    """ICT-FaceKit's teeth, split into the rows that the jaw moves (the lower: what jawOpen moves) and not."""
    lo, hi = ICT_TEETH_VERTICES
    triangles = np.asarray([[face[0][0], face[k][0], face[k + 1][0]] for face in faces
                            if lo <= min(c[0] for c in face) and max(c[0] for c in face) < hi
                            for k in range(1, len(face) - 1)]) - lo
    moves = np.linalg.norm(offsets["jawOpen"], axis=1) > 1.0
    rows = []
    for keep in (~moves, moves):
        inside = keep[triangles].all(1)
        remap = np.cumsum(keep) - 1
        rows.append((vertices[lo:hi][keep] * 10.0, remap[triangles[inside]]))
    return Teeth(rows[0], rows[1], {name: offset[moves] for name, offset in offsets.items()})
