"""Synthetic capture sessions: determinism, and the consistency of their ground truth."""
from __future__ import annotations

import json
import warnings
from pathlib import Path

import cv2
import numpy as np
import OpenImageIO as oiio
import pytest
import trimesh

from facerig_usd import FaceRigError
from facerig_usd.geometry.mesh import read_mesh
from facerig_usd.samples.heads import procedural_head
from facerig_usd.samples.make import make_session

from conftest import ICT_DIR

NOISE_MM = 0.05


@pytest.fixture(scope="module")
def session(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("session") / "s"
    make_session(out, scans=3, scan_faces=30_000, texture_size=512, takes=1, frames=40, seed=7, noise_mm=NOISE_MM)
    return out


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_same_seed_same_bytes(tmp_path):
    kwargs = dict(scans=2, scan_faces=3000, texture_size=128, frames=20)
    make_session(tmp_path / "a", seed=3, **kwargs)
    make_session(tmp_path / "b", seed=3, **kwargs)
    make_session(tmp_path / "c", seed=4, **kwargs)
    a, b, c = _files(tmp_path / "a"), _files(tmp_path / "b"), _files(tmp_path / "c")
    assert a == b
    assert a.keys() == c.keys() and a["scans/smile.obj"] != c["scans/smile.obj"]


def test_manifest_lists_what_was_written(session):
    manifest = json.loads((session / "session.json").read_text())
    assert manifest["format"] == "facerig-session" and manifest["version"] == 1
    assert [s["name"] for s in manifest["scans"]] == ["neutral", "smile", "jawOpen"]
    assert [s["neutral"] for s in manifest["scans"]] == [True, False, False]
    for entry in manifest["scans"]:
        assert (session / entry["mesh"]).exists() and (session / entry["texture"]).exists()


def _scan_in_rig_space(session: Path, name: str):
    truth = np.load(session / "truth" / "scans" / f"{name}.npz", allow_pickle=False)
    points, faces, uv, uv_index = read_mesh(session / "scans" / f"{name}.obj")
    rig_to_scan = truth["rig_to_scan"]
    rig = (points - rig_to_scan[:3, 3]) @ rig_to_scan[:3, :3]
    return truth, rig, faces, uv


@pytest.mark.parametrize("name", ["neutral", "smile", "jawOpen"])
def test_true_rig_vertices_lie_on_the_scan(session, name):
    truth, rig, faces, _ = _scan_in_rig_space(session, name)
    _, distance, _ = trimesh.proximity.closest_point(trimesh.Trimesh(rig, faces, process=False), truth["rig_points"])
    covered = distance < 1.0  # the rest fall in holes, below the neck cut or behind the ears
    assert covered.mean() > 0.85
    # |N(0, 0.05)| has median 0.034 and 90th percentile 0.082; the scan's chords add a little
    assert np.median(distance[covered]) < NOISE_MM
    assert np.percentile(distance[covered], 90) < 2.5 * NOISE_MM


def test_scan_shares_no_vertex_with_the_rig(session):
    truth, rig, faces, _ = _scan_in_rig_space(session, "neutral")
    head = procedural_head()
    from scipy.spatial import cKDTree

    nearest, _ = cKDTree(rig).query(head.vertices)
    assert np.mean(nearest < 1e-3) < 0.01
    assert len(faces) != len(head.triangles)


def _dot_centres(texture: np.ndarray) -> np.ndarray:
    """Centroids (col, row) of the dark painted dots in a scan texture."""
    dark = (texture.mean(axis=2) < 0.4).astype(np.uint8)  # dots are ~0.25 in sRGB, skin ~0.8
    count, _, stats, centroids = cv2.connectedComponentsWithStats(dark)
    sizes = stats[1:, cv2.CC_STAT_AREA]
    return centroids[1:][(sizes >= 4) & (sizes <= 200)]


def test_true_uv_map_carries_dots_onto_marker_sites(session):
    texture = cv2.imread(str(session / "scans" / "smile.png"))[..., ::-1] / 255.0
    texel_map = oiio.ImageBuf(str(session / "truth" / "scans" / "smile_scan_texel_rig_uv.exr")).get_pixels(oiio.FLOAT)
    truth = np.load(session / "truth" / "scans" / "smile.npz", allow_pickle=False)
    centres = _dot_centres(texture)
    assert len(centres) > 0.8 * len(truth["marker_names"])
    cols, rows = np.round(centres).astype(int).T
    covered = texel_map[rows, cols, 2] > 0
    rig_uv = texel_map[rows, cols, :2][covered]
    from scipy.spatial import cKDTree

    distance, _ = cKDTree(truth["marker_rig_uv"]).query(rig_uv)
    dot_radius_uv = 1.5 / 415.0  # 1.5 mm dots; the procedural UVs span about 415 mm around the head
    assert np.median(distance) < 0.5 * dot_radius_uv
    assert np.mean(distance < 2 * dot_radius_uv) > 0.9


def test_c3d_reads_back_the_same_with_ezc3d_and_c3d(session):
    import c3d
    import ezc3d

    path = session / "mocap" / "take01.c3d"
    points = np.asarray(ezc3d.c3d(str(path))["data"]["points"])[:3].transpose(2, 1, 0)
    with open(path, "rb") as handle, warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "No analog data found": we write none
        reader = c3d.Reader(handle)
        frames = np.stack([p for _, p, _ in reader.read_frames()])
        labels = [label.strip() for label in reader.point_labels]
    missing = np.isnan(points).any(axis=2)
    assert missing.any()  # the takes have occlusion gaps
    assert np.array_equal(missing, frames[..., 3] < 0)
    np.testing.assert_allclose(frames[..., :3][~missing], points[~missing], rtol=0, atol=1e-4)
    assert labels == procedural_head().marker_names


def test_take_truth_reproduces_the_markers(session):
    head = procedural_head()
    truth = np.load(session / "truth" / "takes" / "take01.npz", allow_pickle=False)
    import ezc3d

    points = np.asarray(ezc3d.c3d(str(session / "mocap" / "take01.c3d"))["data"]["points"])[:3].transpose(2, 1, 0)
    # the takes play the scanned expressions, the actor's shapes
    deltas = np.stack([head.expression_offsets(head.expressions[str(n)])[head.marker_vertices]
                       for n in truth["shape_names"]])
    local = head.vertices[head.marker_vertices][None] + np.einsum("fs,smk->fmk", truth["weights"], deltas)
    motion = truth["head_to_capture"]
    expected = np.einsum("fij,fmj->fmi", motion[:, :3, :3], local) + motion[:, None, :3, 3]
    error = np.linalg.norm(points - expected, axis=2)[~np.isnan(points).any(axis=2)]
    assert np.sqrt(np.mean(error ** 2)) == pytest.approx(0.2 * np.sqrt(3), rel=0.15)  # the 0.2 mm marker noise
    assert truth["weights"].min() >= 0 and truth["weights"].max() <= 1


def test_refuses_to_overwrite_a_session(session):
    with pytest.raises(FaceRigError, match="a session already exists here"):
        make_session(session)


def test_overwrite_replaces_only_sessions(tmp_path):
    folder = tmp_path / "notes"
    folder.mkdir()
    (folder / "keep.txt").write_text("mine")
    with pytest.raises(FaceRigError, match="folder is not empty and holds no session"):
        make_session(folder, overwrite=True, scans=1, scan_faces=2000, texture_size=64, frames=5)
    assert (folder / "keep.txt").read_text() == "mine"


@pytest.mark.heavy
@pytest.mark.skipif(not ICT_DIR.exists(), reason="ICT-FaceKit not in ../shared")
def test_ict_session_truth(tmp_path):
    out = tmp_path / "ict"
    from facerig_usd.samples.realism import IDEAL

    # the ideal realism: the scan is the rig's surface but for its noise (the honest one adds skin detail)
    make_session(out, source="ict", ict_dir=ICT_DIR, scans=2, scan_faces=200_000, texture_size=512, frames=10,
                 realism=IDEAL)
    truth, rig, faces, _ = _scan_in_rig_space(out, "smile")
    _, distance, _ = trimesh.proximity.closest_point(trimesh.Trimesh(rig, faces, process=False), truth["rig_points"])
    covered = distance < 1.0
    assert covered.mean() > 0.8  # the head-and-neck region loses more to the neck cut, ears and nostrils
    assert np.median(distance[covered]) < NOISE_MM
    joints = json.loads((out / "rig" / "joints.json").read_text())
    assert len(truth["marker_names"]) + len(joints) == 150  # dots, and joint sites where no dot can be painted


def test_preview_contact_sheet(session, tmp_path):
    from facerig_usd.samples.preview import contact_sheet

    path = contact_sheet(session, tmp_path / "sheet.png", tile=96)
    sheet = cv2.imread(str(path))
    assert sheet.shape == (3 * 96, 3 * 96, 3)  # one row per scan: render, render with markers, texture
    render = sheet[:96, :96].astype(float)
    assert (render.std(axis=2) + render.mean(axis=2) > 60).mean() > 0.2  # the head covers the render
    crosses = sheet[:96, 96:192].astype(int)
    assert ((crosses[..., 1] > 200) & (crosses[..., 0] < 100)).sum() > 50  # green marker crosses


def test_pores_are_round_on_the_skin_where_the_uvs_squash_it():
    """A 20 mm square whose UVs squash v four times against u: the pores, made on the surface, come out four
    times wider in u than in v in the texture (so round on the skin), one per square millimetre."""
    from types import SimpleNamespace

    from facerig_usd.geometry.raster import rasterize
    from facerig_usd.samples.scans import surface_pores

    vertices = np.array([[0, 0, 0], [20, 0, 0], [20, 20, 0], [0, 20, 0]], float)
    triangles = np.array([[0, 1, 2], [0, 2, 3]])
    uv = vertices[:, :2] / 20.0 * [1.0, 0.25]
    head = SimpleNamespace(vertices=vertices, triangles=triangles, tri_uv=uv[triangles])
    ids, bary = rasterize(head.tri_uv, 512)
    pores = surface_pores(head, ids, bary, np.random.default_rng(0), per_mm2=1.0, radius_mm=0.2)
    patch = pores[ids.shape[0] - 120:, 8:-8].astype(np.float64)  # inside the square, away from its edges
    patch -= patch.mean()
    spectrum = np.abs(np.fft.fft2(patch)) ** 2
    autocorrelation = np.fft.ifft2(spectrum).real
    autocorrelation /= autocorrelation[0, 0]

    def half_width(profile):  # where the autocorrelation falls to one half, between texels
        k = int(np.argmax(profile < 0.5))
        return k - 1 + (profile[k - 1] - 0.5) / (profile[k - 1] - profile[k])

    along_u, along_v = half_width(autocorrelation[0, :]), half_width(autocorrelation[:, 0])
    assert 3.0 < along_u / along_v < 5.0
    # one pore per mm^2 of strength 0.7 on average, each a Gaussian of 2 pi (0.2 mm)^2: 0.176 of darkness on
    # average, a little less where overlapping pores clip at 1
    assert 0.15 < pores[ids >= 0].mean() < 0.18


def test_surface_locator_finds_points_beside_shared_edges():
    """A point just inside a triangle, beside the edge it shares, is found in that triangle, exactly: the
    rasterizer gives the texels along an edge to either triangle, and clipping the barycentrics of the wrong
    one would move the point onto the edge."""
    from facerig_usd.samples.scans import SurfaceLocator

    head = procedural_head()
    locator = SurfaceLocator(head, resolution=1024)
    q = locator.q_corner
    midpoints = 0.5 * (q[:, 0] + q[:, 1])
    beside = midpoints + 0.01 * (q[:, 2] - midpoints)
    tri, bary = locator.locate_q(beside, strict=False)
    assert (tri >= 0).all()
    found = (q[tri] * bary[..., None]).sum(1)
    assert np.abs(found - beside).max() < 1e-9


def test_scans_drop_what_no_two_cameras_see():
    """A triangle shut inside a box is seen by no camera, and every face of the box by at least two; a triangle
    facing the cameras from behind the box's front face is hidden by it."""
    from facerig_usd.samples.scans import capture_cameras, seen_by_cameras

    box = trimesh.creation.box(extents=(40.0, 40.0, 40.0))
    inner = np.array([[-5.0, -5.0, 0.0], [5.0, -5.0, 0.0], [0.0, 5.0, 0.0]])
    points = np.concatenate([box.vertices, inner])
    triangles = np.concatenate([box.faces, [[8, 9, 10]]])
    cameras = capture_cameras(points)
    seen = seen_by_cameras(points, triangles, cameras)
    assert seen[:-1].all() and not seen[-1]
    assert seen_by_cameras(inner, np.array([[0, 1, 2]]), cameras)[0]  # alone, the same triangle is seen


def test_honest_session_departs_from_the_rig_as_asked(tmp_path):
    """The honest realism: dots off their vertices with their own radii, skull dots sliding, any pose, skin
    detail in the geometry, each scan's own exposure; the truth follows all of it."""
    import trimesh

    from facerig_usd.samples.realism import HONEST

    out = tmp_path / "honest"
    make_session(out, scans=2, scan_faces=6000, texture_size=256, frames=5, realism=HONEST)
    generator = json.loads((out / "session.json").read_text())["generator"]
    assert generator["realism"]["any_pose"] and generator["realism"]["dot_offset_mm"] == [0.3, 1.0]
    truth = {name: np.load(out / "truth" / "scans" / f"{name}.npz", allow_pickle=False)
             for name in ("neutral", "smile")}
    neutral = truth["neutral"]
    offset = np.linalg.norm(neutral["markers_rig"] - neutral["rig_points"][neutral["marker_vertices"]], axis=1)
    assert offset.min() > 0.25 and offset.max() < 1.05
    assert 1.2 <= neutral["dot_radius_mm"].min() and neutral["dot_radius_mm"].max() <= 1.8
    assert np.linalg.norm(neutral["rig_to_scan"][:3, 3]) > 10.0   # a pose of the scanner's own
    faces = read_mesh(out / "rig" / "base.obj").triangles
    for name in ("neutral", "smile"):
        _, rig, _, _ = _scan_in_rig_space(out, name)
        rig_surface = trimesh.Trimesh(truth[name]["rig_points"], faces, process=False)
        # on the rig's surface but for the noise and the skin detail (0.1 mm deep pores and wrinkles)
        distance = np.abs(trimesh.proximity.signed_distance(rig_surface, rig[::7]))
        assert np.median(distance) < 0.2 and np.percentile(distance, 99) < 0.6
