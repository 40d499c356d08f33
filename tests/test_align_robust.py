"""Alignment on captures no one tuned for: scans in any pose, labels the neighbours do not support, UDIM rig
layouts, and the honest synthetic sessions that exercise them."""
from __future__ import annotations

import numpy as np
import pytest

from conftest import ICT_DIR
from facerig_usd import FaceRigError
from facerig_usd.align.rigid import apply, coarse_pose, proper_axis_maps
from facerig_usd.align.scan_align import unsupported_labels
from facerig_usd.geometry.mesh import geodesic_distances, vertex_normals
from facerig_usd.geometry.raster import pack_udim, udim_tiles
from facerig_usd.samples.heads import procedural_head
from facerig_usd.samples.realism import HONEST, dot_centres, random_pose, slide


@pytest.fixture(scope="module")
def head():
    return procedural_head()


def test_the_24_axis_maps_are_proper_rotations():
    maps = proper_axis_maps()
    assert len(maps) == 24 and len({m.tobytes() for m in maps}) == 24
    for m in maps:
        np.testing.assert_allclose(m @ m.T, np.eye(3))
        assert np.linalg.det(m) == pytest.approx(1.0)


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_coarse_pose_finds_a_scan_in_any_pose(head, seed):
    rng = np.random.default_rng(seed)
    pose = random_pose(rng, any_pose=True)   # rig -> scan, any rotation, up to 100 mm away
    keep = head.vertices[:, 1] > np.quantile(head.vertices[:, 1], 0.2)   # a neck cut: part of the head missing
    scan = apply(pose, head.vertices[keep] + rng.normal(0.0, 0.05, (keep.sum(), 3)))
    found, score = coarse_pose(scan, head.vertices, vertex_normals(head.vertices, head.triangles))
    error = np.linalg.norm(apply(found, scan) - head.vertices[keep], axis=1)
    assert np.median(error) < 1.0 and score < 1.0


def test_a_label_its_neighbours_do_not_support_is_refused():
    # a sheet of sites whose skin moves smoothly; one site took a dot 2.5 spacings away
    n = 9
    xs, ys = np.meshgrid(np.arange(n) * 10.0, np.arange(n) * 10.0)
    rest = np.stack([xs.ravel(), ys.ravel(), np.zeros(n * n)], 1)
    triangles = np.array([(r * n + c, r * n + c + 1, (r + 1) * n + c + 1) for r in range(n - 1) for c in range(n - 1)]
                         + [(r * n + c, (r + 1) * n + c + 1, (r + 1) * n + c) for r in range(n - 1)
                            for c in range(n - 1)])
    sites = np.arange(n * n)
    geodesic = geodesic_distances(rest, triangles, sites)[:, sites]
    dots = rest + np.stack([0.3 * rest[:, 0], 0.1 * rest[:, 1], 2.0 * np.sin(rest[:, 0] / 30.0)], 1)
    labels = np.arange(n * n)
    assert not unsupported_labels(geodesic, rest, dots, labels, limit=10.0).any()
    wrong = 40
    dots = np.vstack([dots, dots[wrong] + [25.0, 0.0, 0.0]])
    labels[wrong] = len(dots) - 1
    refused = unsupported_labels(geodesic, rest, dots, labels, limit=10.0)
    assert np.flatnonzero(refused).tolist() == [wrong]


class TestUdim:
    def test_tiles_are_packed_side_by_side(self):
        corner_uv = np.array([[[0.1, 0.1], [0.9, 0.1], [0.1, 0.9]],      # 1001
                              [[1.2, 0.2], [1.8, 0.2], [1.2, 0.8]],      # 1002
                              [[0.3, 1.3], [0.6, 1.3], [0.3, 1.6]]])     # 1011
        assert udim_tiles(corner_uv).tolist() == [1001, 1002, 1011]
        packed, tiles = pack_udim(corner_uv)
        assert tiles == [1001, 1002, 1011]
        assert packed.min() >= 0 and packed.max() <= 1
        np.testing.assert_allclose(packed[1], (corner_uv[1] - [1, 0] + [1, 0]) / 2)
        areas = [abs(np.cross(t[1] - t[0], t[2] - t[0])) for t in packed]
        np.testing.assert_allclose(areas, [abs(np.cross(t[1] - t[0], t[2] - t[0])) / 4 for t in corner_uv])

    def test_one_tile_is_left_alone_and_a_spanning_triangle_refused(self):
        inside = np.array([[[0.1, 0.1], [0.9, 0.1], [0.1, 0.9]]])
        assert pack_udim(inside)[0] is inside
        with pytest.raises(FaceRigError) as error:
            pack_udim(np.array([[[0.1, 0.1], [0.9, 0.1], [0.1, 0.9]], [[0.8, 0.2], [1.4, 0.2], [0.8, 0.6]]]))
        assert str(error.value) == ("rig UVs: triangle 1 spans two UDIM tiles (1 triangles do); a UDIM layout "
                                    "keeps every triangle within one tile")


class TestHonestSessions:
    def test_dots_lie_off_their_vertices_by_the_asked_distance(self, head):
        rng = np.random.default_rng(0)
        centres = dot_centres(head.vertices, head.triangles, head.marker_vertices, HONEST.dot_offset_mm, rng)
        offset = np.linalg.norm(centres.on(head.vertices, head.triangles) - head.vertices[head.marker_vertices],
                                axis=1)
        # along the skin, put back on the surface: within a few hundredths of the asked range
        assert offset.min() > 0.25 and offset.max() < 1.05

    def test_without_offsets_the_dots_are_the_vertices(self, head):
        centres = dot_centres(head.vertices, head.triangles, head.marker_vertices, (0.0, 0.0),
                              np.random.default_rng(0))
        np.testing.assert_array_equal(centres.on(head.vertices, head.triangles), head.vertices[head.marker_vertices])

    def test_skull_dots_slide_and_the_others_stay(self, head):
        rng = np.random.default_rng(1)
        centres = dot_centres(head.vertices, head.triangles, head.marker_vertices, (0.0, 0.0), rng)
        moved = slide(head.vertices, head.triangles, centres, head.rigid, 0.3, rng)
        shift = np.linalg.norm(moved.on(head.vertices, head.triangles) - centres.on(head.vertices, head.triangles),
                               axis=1)
        assert shift[~head.rigid].max() == 0.0
        assert 0.0 < shift[head.rigid].max() <= 0.31


class TestSiteOffsets:
    """Dots painted beside their vertices: the offsets measured on the neutral, carried with the skin."""

    def test_offsets_turn_and_stretch_with_the_skin(self, head):
        from facerig_usd.align.deform import RigSolver

        solver = RigSolver(head.vertices, head.triangles)
        sites = head.marker_vertices[:20]
        rng = np.random.default_rng(0)
        offsets = rng.normal(0.0, 0.5, (len(sites), 3))
        angle = np.radians(30.0)
        gradient = np.array([[np.cos(angle), -np.sin(angle), 0.0], [np.sin(angle), np.cos(angle), 0.0],
                             [0.0, 0.0, 1.0]]) @ np.diag([1.3, 0.9, 1.0])   # a rotation after a stretch
        moved = head.vertices @ gradient.T + [5.0, -3.0, 2.0]
        np.testing.assert_allclose(solver.transport(moved, sites, offsets), offsets @ gradient.T, atol=1e-9)
        np.testing.assert_allclose(solver.transport(head.vertices, sites, offsets), offsets, atol=1e-9)

    def test_offsets_measured_where_the_rig_is_the_scan(self, head):
        from facerig_usd.align.deform import RigSolver
        from facerig_usd.align.scan_align import bind_offsets

        solver = RigSolver(head.vertices, head.triangles)
        sites = head.marker_vertices
        centres = dot_centres(head.vertices, head.triangles, sites, (0.3, 1.0), np.random.default_rng(2))
        dots = centres.on(head.vertices, head.triangles)
        labels = np.arange(len(sites))
        labels[5] = -1                                   # a site without a dot
        dots_far = dots.copy()
        dots_far[7] += 5.0 * np.array([0.0, 0.0, 1.0])   # a dot the rig's surface is nowhere near (an expression)
        offsets = bind_offsets(solver, sites, dots_far, labels, dot_radius=1.5)
        expected = dots - head.vertices[sites]
        keep = np.ones(len(sites), bool)
        keep[[5, 7]] = False
        np.testing.assert_allclose(offsets[keep], expected[keep], atol=1e-6)
        assert not offsets[[5, 7]].any()


@pytest.mark.slow
def test_an_honest_session_aligns(tmp_path):
    """Dots off their vertices, their own radii, sliding skull dots, any pose, skin detail, exposure: the
    procedural head's neutral and smile still come out within a fraction of a millimetre, every label right."""
    import json

    from scipy.spatial import cKDTree

    from facerig_usd.capture.ingest import ingest
    from facerig_usd.cli import main
    from facerig_usd.samples.make import make_session

    session, actor = tmp_path / "session", tmp_path / "actor"
    make_session(session, scans=2, scan_faces=40_000, texture_size=1024, frames=5, seed=7, realism=HONEST)
    ingest(session, actor)
    assert main(["align", str(actor), "-q", "--json"]) == 0
    from pxr import Usd

    stage = Usd.Stage.Open(str(actor / "actor.usda"))
    markers = json.loads((session / "rig" / "markers.json").read_text())
    for name in ("neutral", "smile"):
        truth = np.load(session / "truth" / "scans" / f"{name}.npz", allow_pickle=False)
        prim = stage.GetPrimAtPath(f"/Actor/Aligned/{name}")
        points = np.asarray(prim.GetAttribute("points").Get(), dtype=np.float64)
        near = cKDTree(truth["rig_points"][list(markers.values())]).query(truth["rig_points"])[0] < 20.0
        error = np.linalg.norm(points - truth["rig_points"], axis=1)[near]
        assert error.mean() < 0.25 and np.percentile(error, 95) < 0.7, (name, error.mean())
        assert prim.GetAttribute("faceRig:alignment:refusedLabels").Get() == 0
        offsets = np.asarray(prim.GetAttribute("faceRig:alignment:siteOffsets").Get())
        true_offsets = truth["markers_rig"] - truth["rig_points"][truth["marker_vertices"]]
        if name == "neutral":   # measured on the neutral to within the dots' detection
            assert np.median(np.linalg.norm(offsets - true_offsets, axis=1)) < 0.15


def test_eye_contact_keeps_the_lid_band_on_its_eyeball():
    from facerig_usd.align.deform import EyeContact

    rng = np.random.default_rng(3)
    centres, radius = [np.array([30.0, 0.0, 0.0]), np.array([-30.0, 0.0, 0.0])], 12.0
    directions = rng.standard_normal((40, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    # per eye: 10 vertices 0.4 mm off its globe (resting on it), 10 at 3 mm (the lid's outer skin)
    neutral = np.array([c + d * (radius + off) for c, chunk in zip(centres, np.split(directions, 2))
                              for d, off in zip(chunk, [0.4] * 10 + [3.0] * 10)])
    contact = EyeContact.build(neutral, [(c, radius) for c in centres], within=1.0)
    resting = np.r_[0:10, 20:30]
    np.testing.assert_array_equal(np.sort(contact.vertices), resting)
    assert EyeContact.build(neutral, [(c, radius) for c in centres], within=0.0) is None
    assert EyeContact.build(neutral, [], within=1.0) is None
    moved = neutral + rng.normal(0, 1.0, neutral.shape)          # an expression pushed everything about
    kept = contact.apply(moved)
    owner = np.where(np.arange(len(neutral)) < 20, 0, 1)
    for i in resting:
        radial = kept[i] - centres[owner[i]]
        assert abs(np.linalg.norm(radial) - (radius + 0.4)) < 1e-9            # back on its distance...
        before = moved[i] - centres[owner[i]]
        np.testing.assert_allclose(radial / np.linalg.norm(radial), before / np.linalg.norm(before))  # ...sliding
    others = np.setdiff1d(np.arange(len(neutral)), resting)
    np.testing.assert_array_equal(kept[others], moved[others])


@pytest.mark.slow
@pytest.mark.skipif(not ICT_DIR.exists(), reason="ICT-FaceKit not in ../shared")
def test_eyelids_slide_on_the_eyes_of_an_ict_smile(tmp_path):
    """On the ICT head the lids' inner band rests on the eyeballs; a smile's rising cheek must not lift it off
    them: with the contact kept, the band stays on the globe as the truth does, and it lands nearer the truth."""
    import dataclasses

    from facerig_usd.actor import read_eyes, read_rig
    from facerig_usd.align.deform import EyeContact
    from facerig_usd.align.settings import AlignSettings
    from facerig_usd.align.stage_tool import align_actor
    from facerig_usd.capture.ingest import ingest
    from facerig_usd.samples.make import make_session
    from facerig_usd.stage import open_actor

    session = tmp_path / "session"
    make_session(session, source="ict", ict_dir=ICT_DIR, scans=2, scan_faces=60_000, texture_size=1024, frames=5,
                 seed=3)
    actor = tmp_path / "actor"
    ingest(session, actor)
    stage = open_actor(actor, load_payloads=False)
    rig = read_rig(stage)
    band = EyeContact.build(rig.points, [(eye.centre, eye.radius) for eye in read_eyes(stage)], within=1.0)
    truth = np.load(session / "truth" / "scans" / "smile.npz")["rig_points"]
    true_drift = np.median(np.abs(np.linalg.norm(truth[band.vertices] - band.centres, axis=1) - band.distances))
    errors, drift = {}, {}
    # the neutral and the smile with the contact, then the smile again without it, from the same neutral
    for within, scans in ((1.0, None), (0.0, ["smile"])):
        results, problems = align_actor(actor, scans=scans, settings=dataclasses.replace(AlignSettings(),
                                                                                          eye_contact=within))
        assert not problems
        aligned = results["smile"].points
        errors[within] = np.linalg.norm(aligned - truth, axis=1)[band.vertices].mean()
        drift[within] = np.median(np.abs(np.linalg.norm(aligned[band.vertices] - band.centres, axis=1)
                                         - band.distances))
    # one run: the truth's band 0.10 mm off its neutral distance (median), the aligned 0.65 without the contact
    # and 0.05 with it; the band's error 1.01 -> 0.87 mm (1.13 without the contact before the camera kept the
    # lids' targets against their neighbours')
    assert true_drift < 0.2 < drift[0.0], (true_drift, drift)
    assert drift[1.0] < 0.1, drift
    assert errors[1.0] < 0.9 * errors[0.0], errors
