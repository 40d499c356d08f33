"""The maps stage against the truth: swimming, colour, normals, the diffuse set's PCA error, time and memory.

    python benchmarks/bench_maps.py                   # ICT session: 6 scans at 200k triangles, 2k textures and maps
    python benchmarks/bench_maps.py --quick           # 3 scans at 20k, 512 textures and maps: about 2 minutes
    python benchmarks/bench_maps.py --session DIR     # an existing session (its truth/)
    python benchmarks/bench_maps.py --json            # one JSON object

Per scan, against the session's ``truth/``:

- **swim**: for every rig texel of the face at 1k (ICT's face area without the eyelids and the inner lips,
  where the scan has surface), the distance in texels between the rig UV of the scan point its colour is taken
  from (the texel's closest scan point through the aligned mesh, its true rig UV from ``scan_vertex_rig_uv``)
  and the texel's own: mean and p95, for the actor aligned without the texture (``align --no-texture``),
  with its flow to the neutral (the default) and with the talk's flow to the 5 nearest scans by curvature and
  the neutral (``align --flow neighbours``); and the same on a sparse rig of ``--sparse`` markers (given as
  each scan's labelled marker positions, as a capture system reports them; the textures keep all the dots),
  where the markers alone leave the skin sliding between them.
- **colour**: CIEDE2000 (colour-science) of the stage's de-lit diffuse against
  ``truth/scans/<scan>_diffuse_rig_uv.exr`` on the face where the scan was seen, after one gain per channel
  for the whole session (fitted on the neutral: what a colour chart in the capture does; no geometry tells the
  absolute exposure), and of the projection before de-lighting with the same calibration.
- **normals**: the angle between the stage's tangent-space normals and ``truth/scans/<scan>_normal_rig_uv.exr``;
  with the truth's own angle to the flat normal, the detail there was to find, and the gain (and its fit's
  correlation) by which the stage took the pores from the diffuse (``faceRig:maps:detailGain``).
- **PCA**: the relative residual of the expressions' diffuse maps (minus the neutral's; the face at 256 texels)
  after the best rank-k approximation (truncated SVD), k = min(12, expressions - 1), with and without flow.
- **time**: each scan's ``facerig maps`` run (a process of its own, start-up included), and its peak RSS.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_align import ICT, TUNING_SEEDS, _covered, _face_masks  # noqa: E402

SWIM_TEXELS = 1024
PCA_TEXELS = 256


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "facerig_usd.cli", *args], check=True, capture_output=True, text=True)


def _timed_maps(actor: Path, scan: str, size: int) -> tuple[float, float]:
    """Seconds and peak GB of one scan's maps in a process of its own."""
    code = ("import resource, sys; from facerig_usd.cli import main; code = main(sys.argv[1:]); "
            "print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss, file=sys.stderr); sys.exit(code)")
    start = time.perf_counter()
    done = subprocess.run([sys.executable, "-c", code, "maps", str(actor), "--scans", scan, "--size", str(size),
                           "-q"], capture_output=True, text=True)
    seconds = time.perf_counter() - start
    if done.returncode != 0:
        raise RuntimeError(f"maps {scan}: {done.stderr.strip()}")
    return seconds, int(done.stderr.strip().splitlines()[-1]) / 1e6


def _sparse_session(session: Path, out: Path, keep: int) -> Path:
    """A copy of ``session`` whose rig has ``keep`` of its markers (farthest-point sampled on the neutral,
    the rigid ones among them kept rigid), each scan given their true positions as labelled markers."""
    import shutil

    from facerig_usd.geometry.mesh import read_mesh

    shutil.copytree(session, out, ignore=shutil.ignore_patterns("mocap"))
    markers = json.loads((session / "rig" / "markers.json").read_text())
    points = read_mesh(session / "rig" / "base.obj").points
    names = list(markers)
    positions = points[[markers[n] for n in names]]
    chosen = [int(np.argmin(positions[:, 1]))]
    distance = np.linalg.norm(positions - positions[chosen[0]], axis=1)
    while len(chosen) < min(keep, len(names)):
        chosen.append(int(np.argmax(distance)))
        distance = np.minimum(distance, np.linalg.norm(positions - positions[chosen[-1]], axis=1))
    kept = {names[i]: markers[names[i]] for i in sorted(chosen)}
    (out / "rig" / "markers.json").write_text(json.dumps(kept, indent=1))
    manifest = json.loads((out / "session.json").read_text())
    manifest["rig"]["rigid_markers"] = [n for n in manifest["rig"].get("rigid_markers", []) if n in kept]
    manifest["takes"] = []
    # the kept markers' positions as the capture system's labelled markers: a 40-marker capture has 40 dots, but
    # the textures still show all 130, and left to find the dots the labelling would meet 90 that are no site's
    for scan in manifest["scans"]:
        truth = np.load(session / "truth" / "scans" / f"{scan['name']}.npz", allow_pickle=False)
        positions = {str(n): [float(x) for x in p] for n, p in zip(truth["marker_names"], truth["markers_scan"])
                     if str(n) in kept}
        (out / "truth" / f"{scan['name']}_sparse_markers.json").write_text(json.dumps(positions))
        scan["markers"] = f"truth/{scan['name']}_sparse_markers.json"
    (out / "session.json").write_text(json.dumps(manifest, indent=2))
    return out


class _Truth:
    """One scan's truth and its surface in rig space, for the swim and the lit projection."""

    def __init__(self, session: Path, name: str) -> None:
        from scipy.spatial import cKDTree

        from facerig_usd.align.rigid import apply
        from facerig_usd.geometry.mesh import read_mesh, weld_and_clean

        self.npz = np.load(session / "truth" / "scans" / f"{name}.npz", allow_pickle=False)
        raw = read_mesh(session / "scans" / f"{name}.obj")
        points, triangles, kept = weld_and_clean(raw.points, raw.triangles)
        self.points, self.triangles = points, triangles
        self.corner_uv = raw.uv[raw.uv_index[kept]] if raw.uv is not None else None
        # welding renumbers: each welded vertex takes the true rig UV of its nearest raw copy
        self.rig_uv = self.npz["scan_vertex_rig_uv"][cKDTree(raw.points).query(points)[1]]
        self.true_rig = apply(np.linalg.inv(self.npz["rig_to_scan"]), points)


def _face_texels(rig, mask: np.ndarray, size: int, covered: np.ndarray):
    from facerig_usd.geometry.projection import RigTexels

    face = np.flatnonzero((mask & covered)[rig.triangles].all(1))
    return RigTexels(rig.corner_uv, size, face)


def _swim(rig, aligned: np.ndarray, scan_to_rig: np.ndarray, truth: _Truth, texels) -> np.ndarray:
    """Per face texel, the distance (texels at the texels' size) from its own UV to the true rig UV of the
    scan point it is projected from."""
    from facerig_usd.align.rigid import apply
    from facerig_usd.geometry.closest import ScanPoints

    scan = ScanPoints(apply(scan_to_rig, truth.points), truth.triangles)
    tri, bary, distance = scan.closest(texels.positions(aligned, rig.triangles))
    true_uv = (truth.rig_uv[truth.triangles[tri]] * bary[..., None]).sum(1)
    own = np.stack([(texels.cols + 0.5) / texels.size, 1.0 - (texels.rows + 0.5) / texels.size], 1)
    return (np.linalg.norm(true_uv - own, axis=1) * texels.size)[distance < 2.0]


def _aligned(actor: Path) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    from facerig_usd.actor import read_aligned, scan_prims
    from facerig_usd.stage import open_actor

    stage = open_actor(actor, load_payloads=False)
    transforms = {p.GetName(): np.asarray(p.GetAttribute("faceRig:scan:rigTransform").Get(), float).T
                  for p in scan_prims(stage)}
    return read_aligned(stage), transforms


def _lab(rgb: np.ndarray) -> np.ndarray:
    import colour

    return colour.XYZ_to_Lab(colour.RGB_to_XYZ(np.clip(rgb, 0, None), "sRGB", apply_cctf_decoding=False))


def _resized(image: np.ndarray, size: int) -> np.ndarray:
    import cv2

    if image.shape[0] == size:
        return image
    return cv2.resize(image, (size, size), interpolation=cv2.INTER_AREA if image.shape[0] > size else cv2.INTER_LINEAR)


def run(session: Path, work: Path, size: int, sparse: int, neighbours: bool = True) -> dict:
    import colour

    from facerig_usd.actor import read_rig
    from facerig_usd.align.rigid import apply
    from facerig_usd.files import read_image
    from facerig_usd.geometry.closest import ScanPoints
    from facerig_usd.geometry.projection import sample_image
    from facerig_usd.maps.bake import decode_texture
    from facerig_usd.stage import open_actor

    names = [s["name"] for s in json.loads((session / "session.json").read_text())["scans"]]
    neutral = next(s["name"] for s in json.loads((session / "session.json").read_text())["scans"] if s.get("neutral"))
    actors = {}
    variants = [("flow", []), ("noflow", ["--no-texture"])] + ([("neighbours", ["--flow", "neighbours"])]
                                                               if neighbours else [])
    for key, extra in variants:
        actors[key] = work / f"actor_{key}"
        _cli("ingest", str(session), "-o", str(actors[key]), "-q")
        _cli("align", str(actors[key]), "-q", *extra)
    if sparse:
        sparse_session = _sparse_session(session, work / "sparse_session", sparse)
        for key, extra in (("sparse_flow", []), ("sparse_noflow", ["--no-texture"])):
            actors[key] = work / f"actor_{key}"
            _cli("ingest", str(sparse_session), "-o", str(actors[key]), "-q")
            _cli("align", str(actors[key]), "-q", *extra)

    timings = {}
    for name in [neutral] + [n for n in names if n != neutral]:
        timings[name] = _timed_maps(actors["flow"], name, size)
    for name in [neutral] + [n for n in names if n != neutral]:
        _cli("maps", str(actors["noflow"]), "--scans", name, "--size", str(PCA_TEXELS * 2), "--ao-size", "32",
             "--ao-rays", "4", "-q")

    flow_stage = open_actor(actors["flow"], load_payloads=False)
    rig = read_rig(flow_stage)
    narrow, _ = _face_masks(session, rig.points, "ict" if ICT.exists() and (session / "rig" / "joints.json").exists() else "procedural")
    meshes = {key: _aligned(actor) for key, actor in actors.items()}
    rows, calibration = [], None
    for name in [neutral] + [n for n in names if n != neutral]:
        truth = _Truth(session, name)
        covered = _covered(truth.npz["rig_points"], truth.true_rig, truth.triangles)
        texels = _face_texels(rig, narrow, SWIM_TEXELS, covered)
        row: dict = {"scan": name, "face_texels_1k": int(len(texels.rows)), "swim_sparse_flow": None,
                     "swim_sparse_noflow": None, "swim_neighbours": None}
        for key in actors:
            aligned, transforms = meshes[key]
            if name not in aligned:
                row[f"swim_{key}"] = None
                continue
            swim = _swim(rig, aligned[name], transforms[name], truth, texels)
            row[f"swim_{key}"] = [float(swim.mean()), float(np.percentile(swim, 95))]
        # colour and normals at the maps' size, on the face where the scan was seen
        folder = actors["flow"] / "textures" / "maps" / name
        diffuse = read_image(folder / "diffuse.exr", "diffuse")
        seen = read_image(folder / "coverage.exr", "coverage")[..., 0] > 0.5
        big = _face_texels(rig, narrow, size, covered)
        mask = big.mask & seen
        true_diffuse = _resized(read_image(session / "truth" / "scans" / f"{name}_diffuse_rig_uv.exr", "truth"), size)
        # the lit projection, for the colour before de-lighting: the same closest points the stage uses
        aligned, transforms = meshes["flow"]
        scan = ScanPoints(apply(transforms[name], truth.points), truth.triangles)
        tri, bary, _ = scan.closest(big.positions(aligned[name], rig.triangles))
        texture = decode_texture(read_image(session / "scans" / f"{name}.png", "texture"), "srgb")
        lit = np.zeros_like(diffuse)
        lit[big.rows, big.cols] = sample_image(texture, (truth.corner_uv[tri] * bary[..., None]).sum(1))
        if calibration is None:   # the neutral: one gain per channel for the session, for each of the two
            calibration = {k: np.median(true_diffuse[mask] / np.maximum(v[mask], 1e-6), axis=0)
                           for k, v in (("delit", diffuse), ("lit", lit))}
        for key, image in (("de2000", diffuse), ("de2000_lit", lit)):
            de = colour.delta_E(_lab(image[mask] * calibration["lit" if key.endswith("lit") else "delit"]),
                                _lab(true_diffuse[mask]), method="CIE 2000")
            row[key] = [float(de.mean()), float(np.percentile(de, 95))]
        raw = colour.delta_E(_lab(diffuse[mask]), _lab(true_diffuse[mask]), method="CIE 2000")
        row["de2000_uncalibrated_mean"] = float(raw.mean())
        normal = read_image(folder / "normal.exr", "normal") * 2.0 - 1.0
        true_normal = _resized(read_image(session / "truth" / "scans" / f"{name}_normal_rig_uv.exr", "truth"), size)
        true_normal /= np.maximum(np.linalg.norm(true_normal, axis=-1, keepdims=True), 1e-6)
        ours = normal / np.maximum(np.linalg.norm(normal, axis=-1, keepdims=True), 1e-6)
        angle = np.degrees(np.arccos(np.clip((ours[mask] * true_normal[mask]).sum(-1), -1, 1)))
        detail = np.degrees(np.arccos(np.clip(true_normal[mask][:, 2], -1, 1)))
        row["normal_deg"] = [float(angle.mean()), float(np.percentile(angle, 95))]
        row["true_detail_deg_mean"] = float(detail.mean())
        map_set = flow_stage.GetPrimAtPath(f"/Actor/Maps/{name}")
        row["diffuse_detail_gain"] = float(map_set.GetAttribute("faceRig:maps:detailGain").Get())
        row["diffuse_detail_correlation"] = float(map_set.GetAttribute("faceRig:maps:detailCorrelation").Get())
        row["coverage"] = float(seen[big.mask].mean())
        row["seconds"], row["peak_gb"] = timings[name]
        rows.append(row)

    # PCA of the expressions' diffuse maps, with and without flow, on the face at PCA_TEXELS
    pca = {}
    face_small = _face_texels(rig, narrow, PCA_TEXELS, np.ones(len(rig.points), bool)).mask
    for key, actor in (("flow", actors["flow"]), ("noflow", actors["noflow"])):
        maps = {n: _resized(read_image(actor / "textures" / "maps" / n / "diffuse.exr", "d"), PCA_TEXELS)
                for n in names}
        data = np.stack([(maps[n] - maps[neutral])[face_small].ravel() for n in names if n != neutral])
        k = max(1, min(12, len(data) - 1))
        singular = np.linalg.svd(data, compute_uv=False)
        pca[key] = float(np.sqrt((singular[k:] ** 2).sum() / (singular ** 2).sum()))
        pca["components"] = k
    return {"session": str(session), "rows": rows, "pca_error": pca, "sparse_markers": sparse}


def summarise(result: dict) -> dict:
    rows = result["rows"]

    def worst(key: str, index: int = 0):
        values = [r[key][index] for r in rows if r.get(key) is not None]
        return max(values) if values else None
    return {
        "swim_mean_texels": worst("swim_flow"), "swim_p95_texels": worst("swim_flow", 1),
        "swim_noflow_mean_texels": worst("swim_noflow"),
        "swim_neighbours_mean_texels": worst("swim_neighbours"), "swim_neighbours_p95_texels": worst("swim_neighbours", 1),
        "swim_sparse_mean_texels": worst("swim_sparse_flow"),
        "swim_sparse_noflow_mean_texels": worst("swim_sparse_noflow"),
        "de2000_mean": worst("de2000"), "de2000_lit_mean": worst("de2000_lit"),
        "normal_deg_mean": worst("normal_deg"),
        "pca_error_flow": result["pca_error"]["flow"], "pca_error_noflow": result["pca_error"]["noflow"],
        "seconds_per_scan": max(r["seconds"] for r in rows), "peak_gb": max(r["peak_gb"] for r in rows),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--session", type=Path, default=None, help="an existing session (default: make one)")
    parser.add_argument("--scans", type=int, default=6, help="scans of the session made (default 6)")
    parser.add_argument("--faces", type=int, default=200_000, help="triangles a scan (default 200k)")
    parser.add_argument("--texture-size", type=int, default=2048)
    parser.add_argument("--size", type=int, default=2048, help="texels a side of the maps (default 2048)")
    parser.add_argument("--seed", type=int, default=0,
                        help=f"the session's seed (default 0; {', '.join(map(str, TUNING_SEEDS))} were used for "
                             "tuning the alignment)")
    parser.add_argument("--sparse", type=int, default=40, help="markers of the sparse rig (default 40; 0: none)")
    parser.add_argument("--no-neighbours", action="store_true", help="skip the actor aligned with --flow neighbours")
    parser.add_argument("--quick", action="store_true",
                        help="3 scans at 20k, 512 textures and maps, no sparse rig and no neighbour flow: a smoke "
                             "run of about 2 minutes")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args()
    warnings.filterwarnings("ignore", module="colour")
    if args.quick:
        args.scans, args.faces, args.texture_size, args.size, args.sparse = 3, 20_000, 512, 512, 0
        args.no_neighbours = True
    source = "ict" if ICT.exists() else "procedural"
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        session = args.session
        if session is None:
            session = work / "session"
            _cli("samples", "make", "--source", source, "--ict-dir", str(ICT), "--scans", str(args.scans),
                 "--scan-faces", str(args.faces), "--texture-size", str(args.texture_size), "--frames", "5",
                 "--seed", str(args.seed), "--out", str(session), "-q")
        start = time.perf_counter()
        result = run(session, work, args.size, args.sparse, not args.no_neighbours)
        result["total_seconds"] = time.perf_counter() - start
    result["summary"] = summarise(result)
    result.update(source=source, size=args.size, seed=None if args.session else args.seed)
    if args.json:
        print(json.dumps({**result["summary"], **result}, indent=2))
        return
    print(f"{source} session {result['session']}: maps at {args.size}, swim at {SWIM_TEXELS} texels, "
          f"sparse rig of {args.sparse} markers")
    print(f"  {'scan':10} {'swim flow':>12} {'no flow':>12} {'neighbours':>12} {'sparse flow':>12} {'sparse none':>12} "
          f"{'dE00 de-lit':>12} {'dE00 lit':>12} {'normal deg':>12} {'detail':>6} {'gain':>6} {'r':>5} {'seen':>5} "
          f"{'s':>6} {'GB':>5}")
    fmt = lambda v: "-" if v is None else f"{v[0]:.2f}/{v[1]:.2f}"  # noqa: E731
    for r in result["rows"]:
        print(f"  {r['scan']:10} {fmt(r['swim_flow']):>12} {fmt(r['swim_noflow']):>12} {fmt(r['swim_neighbours']):>12} "
              f"{fmt(r['swim_sparse_flow']):>12} {fmt(r['swim_sparse_noflow']):>12} {fmt(r['de2000']):>12} "
              f"{fmt(r['de2000_lit']):>12} {fmt(r['normal_deg']):>12} {r['true_detail_deg_mean']:6.2f} "
              f"{r['diffuse_detail_gain']:6.3f} {r['diffuse_detail_correlation']:5.2f} {r['coverage']:5.0%} {r['seconds']:6.1f} {r['peak_gb']:5.2f}")
    p = result["pca_error"]
    print(f"  PCA residual of the expressions' diffuse at {p['components']} components: flow {p['flow']:.4f}, "
          f"no flow {p['noflow']:.4f}")


if __name__ == "__main__":
    main()
