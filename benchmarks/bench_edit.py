"""Art direction (the talk's conclusions: "Art director wants a smaller nose, don't want to resculpt 70
expressions"): deformation transfer of every expression onto an edited neutral, against a truth that separates a
real transfer from adding the edit to every shape.

    python benchmarks/bench_edit.py              # the procedural head and ICT-FaceKit's (where ../shared has it)
    python benchmarks/bench_edit.py --quick      # the procedural head only
    python benchmarks/bench_edit.py --json

The truth: each expression is a warp of space ``f`` (a function of position), so the expression of an edited
neutral ``T0`` is ``f(T0)`` exactly. ``jawRotate`` turns the lower face 14 degrees about a hinge axis behind
the cheeks, blended into the still skin over 15 mm above the mouth, under the chin and towards the ears (an
expression that rotates a region, where adding the edit's displacement is wrong by the rotation of that
displacement); ``smileWarp`` and ``browWarp`` move skin by blended translations (where the naive sum is nearly
right). The edits: ``chinForward`` (the chin 4 mm forward), ``jawWiden`` (the lower face 3 mm wider), ``noseSmaller``
(the nose scaled to 85% about its root) and ``turnHead`` (the whole head turned 8 degrees and moved: rigid).

Errors are in mm over the skin the expression or the edit moves by more than 0.05 mm; ``naive`` is the edited
neutral plus the expression's offsets, measured on the rotated region (the jaw's skin that turns by at least half
the angle) for ``jawRotate``. Both frames of :mod:`facerig_usd.edit.transfer` are run; ``global`` is the default.
The timing: the ICT rig's 53 shapes and 17 pairs of them (70), one factorisation, as ``facerig edit neutral``
runs it (the stillness of every vertex, the factorisation, the transfers).
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

TARGET_MEAN_MM = 0.1
TARGET_NAIVE_RATIO = 5.0
TARGET_SECONDS_70 = 30.0
CARRIED_MM = 0.1
"""An edit the rotation carries: the naive sum is wrong by at least this on the rotated region (mean, mm)."""


def _smoothstep(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3 - 2 * x)


def _rotation_x(degrees: float) -> np.ndarray:
    a = np.radians(degrees)
    return np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])


class Landmarks:
    """Where the face is (+Y up, looking down +Z, mm): the nose tip, the chin, the mouth's height, the jaw's hinge.
    From the mesh alone (the front-most midline points), but where the head says where it made its mouth and chin
    (the procedural head: its ellipsoid bulges more than its chin does)."""

    def __init__(self, points: np.ndarray, mouth_y: float | None = None, chin_y: float | None = None) -> None:
        centre_x = np.median(points[:, 0])
        front = np.abs(points[:, 0] - centre_x) < 8
        self.nose = points[front][np.argmax(points[front, 2])]
        if chin_y is None:
            below = front & (points[:, 1] < self.nose[1] - 50) & (points[:, 1] > self.nose[1] - 90)
        else:
            below = front & (np.abs(points[:, 1] - chin_y) < 2.0)
        self.chin = points[below][np.argmax(points[below, 2])]
        self.mouth_y = self.nose[1] - 0.5 * (self.nose[1] - self.chin[1]) if mouth_y is None else mouth_y
        self.hinge = np.array([centre_x, self.nose[1] - 12.0, self.nose[2] - 85.0])
        self.centre_x = centre_x


PROCEDURAL_LANDMARKS = {"mouth_y": -8.0, "chin_y": -38.0}
"""Where :func:`facerig_usd.samples.heads.procedural_head` puts its mouth (its smile's corners, its lips' line) and
its chin's bump."""


def _rotation_x_each(radians: np.ndarray) -> np.ndarray:
    c, s = np.cos(radians), np.sin(radians)
    out = np.zeros((len(radians), 3, 3))
    out[:, 0, 0] = 1
    out[:, 1, 1], out[:, 1, 2], out[:, 2, 1], out[:, 2, 2] = c, -s, s, c
    return out


class Expression:
    """An expression as skinning: a weight per vertex of the rest mesh (the skin's own, carried with it when a
    sculptor moves that skin) and a motion, so that the expression of an edited neutral is known exactly: the
    motion applied to the edited points with the same weights ("the edit carried by the region's rotation")."""

    def __init__(self, weight, motion, rotates: bool) -> None:
        self.weight, self.motion, self.rotates = weight, motion, rotates

    def apply(self, rest: np.ndarray, points: np.ndarray) -> np.ndarray:
        return self.motion(self.weight(rest), points)


def expressions(marks: Landmarks) -> dict[str, Expression]:
    """The benchmark's expressions, by name."""
    def jaw_weight(p: np.ndarray) -> np.ndarray:
        below_mouth = _smoothstep((marks.mouth_y + 4.0 - p[:, 1]) / 12.0)
        above_neck = _smoothstep((p[:, 1] - (marks.chin[1] - 60.0)) / 30.0)
        in_front = _smoothstep((p[:, 2] - marks.hinge[2] - 10.0) / 30.0)
        return below_mouth * above_neck * in_front

    def jaw(weight: np.ndarray, p: np.ndarray) -> np.ndarray:
        # the angle blended (a twist): the skin between the jaw and the still face turns part of the way
        turned = np.einsum("vij,vj->vi", _rotation_x_each(np.radians(14.0) * weight), p - marks.hinge)
        return turned + marks.hinge

    def bump(centre, radius):
        return lambda p: np.exp(-((p - centre) ** 2).sum(1) / (2 * radius ** 2))

    def translate(direction):
        return lambda weight, p: p + weight[:, None] * np.asarray(direction, np.float64)

    corner = marks.chin + [25.0, 0.55 * (marks.nose[1] - marks.chin[1]) - 8.0, -12.0]
    brow_centre = marks.nose + [0.0, 35.0, -15.0]
    return {"jawRotate": Expression(jaw_weight, jaw, True),
            "smileWarp": Expression(bump(corner, 13.0), translate([3.0, 5.0, -2.5]), False),
            "browWarp": Expression(bump(brow_centre, 16.0), translate([0.0, 5.0, 0.5]), False)}


RIGID_EDITS = ("turnHead",)


def edits(marks: Landmarks) -> dict[str, callable]:
    """The edits, by name: each maps the neutral's (N, 3) points to the sculpted ones."""
    def chin_forward(p):
        return p + np.exp(-((p - marks.chin) ** 2).sum(1) / (2 * 10.0 ** 2))[:, None] * [0.0, 0.0, 4.0]

    def jaw_widen(p):
        lower = _smoothstep((marks.chin[1] + 25.0 - p[:, 1]) / 15.0)
        return p + (lower * np.clip((p[:, 0] - marks.centre_x) / 60.0, -1, 1) * 1.5)[:, None] * [1.0, 0, 0]

    root = marks.nose + [0.0, 8.0, -12.0]

    def nose_smaller(p):
        weight = np.exp(-((p - root) ** 2).sum(1) / (2 * 10.0 ** 2))[:, None]
        return p + weight * (0.85 - 1.0) * (p - root)

    turn = _rotation_x(3.0) @ np.array([[np.cos(0.14), 0, np.sin(0.14)], [0, 1, 0], [-np.sin(0.14), 0, np.cos(0.14)]])

    def turn_head(p):
        return p @ turn.T + [2.0, -3.0, 1.5]

    return {"chinForward": chin_forward, "jawWiden": jaw_widen, "noseSmaller": nose_smaller, "turnHead": turn_head}


def measure_head(name: str, points: np.ndarray, triangles: np.ndarray, frames: str, landmarks: dict) -> list[dict]:
    from facerig_usd.edit.transfer import DeformationTransfer, naive_transfer

    marks = Landmarks(points, **landmarks)
    warps = expressions(marks)
    sources = {name: expression.apply(points, points) for name, expression in warps.items()}
    stillness = np.max([np.linalg.norm(s - points, axis=1) for s in sources.values()], axis=0)
    rows = []
    for edit_name, edit in edits(marks).items():
        target = edit(points)
        started = time.perf_counter()
        transfer = DeformationTransfer(points, target, triangles, stillness=stillness, anchor=0.01, frames=frames)
        for expr, expression in warps.items():
            got = transfer.transfer(sources[expr])
            truth = edit(sources[expr]) if edit_name in RIGID_EDITS else expression.apply(points, target)
            naive = naive_transfer(points, sources[expr], target)
            moved = (np.linalg.norm(sources[expr] - points, axis=1) > 0.05) | \
                    (np.linalg.norm(target - points, axis=1) > 0.05)
            error = np.linalg.norm(got - truth, axis=1)
            naive_error = np.linalg.norm(naive - truth, axis=1)
            row = {"head": name, "edit": edit_name, "shape": expr, "frames": frames,
                   "vertices": int(moved.sum()),
                   "mean_mm": float(error[moved].mean()), "p95_mm": float(np.percentile(error[moved], 95)),
                   "max_mm": float(error[moved].max()),
                   "naive_mean_mm": float(naive_error[moved].mean()),
                   "naive_p95_mm": float(np.percentile(naive_error[moved], 95))}
            if expression.rotates:
                rotated = (expression.weight(points) >= 0.99) & moved
                row["rotated_vertices"] = int(rotated.sum())
                row["rotated_mean_mm"] = float(error[rotated].mean())
                row["naive_rotated_mean_mm"] = float(naive_error[rotated].mean())
                row["naive_ratio"] = row["naive_rotated_mean_mm"] / max(row["rotated_mean_mm"], 1e-9)
            rows.append(row)
        rows[-1]["seconds_for_edit"] = time.perf_counter() - started
    return rows


def time_ict_70(ict_dir: Path) -> dict:
    from facerig_usd.edit.transfer import DeformationTransfer
    from facerig_usd.samples.heads import ict_head

    head = ict_head(ict_dir)
    names = sorted(head.shapes)
    shapes = [head.vertices + head.shapes[n] for n in names]
    rng = np.random.default_rng(0)
    for _ in range(70 - len(shapes)):
        a, b = rng.choice(len(names), 2, replace=False)
        shapes.append(head.vertices + head.shapes[names[a]] + head.shapes[names[b]])
    marks = Landmarks(head.vertices)
    target = edits(marks)["noseSmaller"](head.vertices)
    started = time.perf_counter()
    stillness = np.max([np.linalg.norm(s - head.vertices, axis=1) for s in shapes], axis=0)
    transfer = DeformationTransfer(head.vertices, target, head.triangles, stillness=stillness, anchor=0.01)
    factorised = time.perf_counter() - started
    for shape in shapes:
        transfer.transfer(shape)
    total = time.perf_counter() - started
    return {"shapes": len(shapes), "vertices": len(head.vertices), "triangles": len(head.triangles),
            "seconds": total, "factorisation_seconds": factorised, "held_vertices": len(transfer.held)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="the procedural head only (under a minute)")
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--ict-dir", type=Path, default=Path(__file__).resolve().parents[2] / "shared" / "data" /
                        "ict-facekit", help="the ICT-FaceKit folder (default ../shared/data/ict-facekit)")
    args = parser.parse_args()
    from facerig_usd.samples.heads import ict_head, procedural_head

    heads = [("procedural", procedural_head(), PROCEDURAL_LANDMARKS)]
    have_ict = (args.ict_dir / "generic_neutral_mesh.obj.gz").exists()
    if have_ict and not args.quick:
        heads.append(("ict", ict_head(args.ict_dir), {}))
    rows = []
    for name, head, landmarks in heads:
        for frames in ("global", "local"):
            rows += measure_head(name, head.vertices, head.triangles, frames, landmarks)
    timing = time_ict_70(args.ict_dir) if have_ict and not args.quick else None
    default = [r for r in rows if r["frames"] == "global"]
    # the edits the rotation carries (widening moves skin along the hinge's axis, which the rotation leaves as it
    # is: there the naive sum is exact too)
    jaw = [r for r in default if "naive_ratio" in r and r["edit"] not in RIGID_EDITS
           and r["naive_rotated_mean_mm"] >= CARRIED_MM]
    worst = min(jaw, key=lambda r: r["naive_ratio"])
    local = [r for r in rows if r["frames"] == "local" and "naive_ratio" in r and r["edit"] not in RIGID_EDITS
             and r["naive_rotated_mean_mm"] >= CARRIED_MM]
    summary = {
        "local_frames_naive_ratio": min(r["naive_ratio"] for r in local),
        "mean_mm": max(r["mean_mm"] for r in default),
        "p95_mm": max(r["p95_mm"] for r in default),
        # the carried edit with the lowest ratio: its head, its rotated region's error and the naive one's
        "naive_mean_mm": worst["naive_rotated_mean_mm"],
        "rotated_mean_mm": worst["rotated_mean_mm"],
        "naive_ratio": worst["naive_ratio"],
        "worst_ratio_head": worst["head"],
        "seconds": timing["seconds"] if timing else None,
        "targets": {"mean_mm": TARGET_MEAN_MM, "naive_ratio": TARGET_NAIVE_RATIO, "seconds": TARGET_SECONDS_70},
    }
    summary["met"] = {"mean_mm": summary["mean_mm"] < TARGET_MEAN_MM,
                      "naive_ratio": summary["naive_ratio"] >= TARGET_NAIVE_RATIO,
                      "seconds": None if timing is None else timing["seconds"] < TARGET_SECONDS_70}
    if args.json:
        print(json.dumps({"summary": summary, "timing_ict_70": timing, "rows": rows}, indent=2))
        return
    print(f"{'head':<11}{'frames':<8}{'edit':<13}{'shape':<11}{'mean':>7}{'p95':>7}{'max':>7}"
          f"{'naive':>7}{'n p95':>7}{'rot':>7}{'n rot':>7}{'ratio':>7}")
    for r in rows:
        ratio = f"{r['naive_ratio']:7.1f}" if r.get("naive_rotated_mean_mm", 0) >= CARRIED_MM else f"{'-':>7}"
        rot = (f"{r['rotated_mean_mm']:7.3f}{r['naive_rotated_mean_mm']:7.3f}{ratio}" if "naive_ratio" in r else "")
        print(f"{r['head']:<11}{r['frames']:<8}{r['edit']:<13}{r['shape']:<11}{r['mean_mm']:7.3f}{r['p95_mm']:7.3f}"
              f"{r['max_mm']:7.3f}{r['naive_mean_mm']:7.3f}{r['naive_p95_mm']:7.3f}{rot}")
    print(f"\nworst shape (global frames): mean {summary['mean_mm']:.3f} mm (target < {TARGET_MEAN_MM}), "
          f"p95 {summary['p95_mm']:.3f} mm; rotated region ({summary['worst_ratio_head']}): "
          f"{summary['rotated_mean_mm']:.3f} mm against naive "
          f"{summary['naive_mean_mm']:.3f} mm, {summary['naive_ratio']:.1f}x (target >= {TARGET_NAIVE_RATIO}x; "
          f"frames=local: {summary['local_frames_naive_ratio']:.1f}x)")
    if timing:
        print(f"ICT rig, {timing['shapes']} shapes on {timing['vertices']} vertices: {timing['seconds']:.2f} s "
              f"(factorisation {timing['factorisation_seconds']:.2f} s; target < {TARGET_SECONDS_70} s)")


if __name__ == "__main__":
    main()
