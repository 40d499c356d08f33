"""The mocap solve's least squares: the talk's Cases 1 to 4, and agreement with scipy's NNLS and BVLS."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import lsq_linear, nnls

from facerig_usd.jit import llvm_available
from facerig_usd.solve import nnls as nnls_module
from facerig_usd.solve.bpp_llvm import MAX_SHAPES
from facerig_usd.solve.nnls import (_PassiveSolver, bounded_frames, bounded_systems, nnls_frames, nnls_systems,
                                    objective, six_channel, solve_backend)


@pytest.fixture(params=["numpy", "llvm"])
def backend(request, monkeypatch):
    """Every solver test runs on numpy's block pivoting and on the compiled kernel (where libLLVM loads)."""
    if request.param == "llvm" and not llvm_available():
        pytest.skip("Dr.Jit's LLVM backend does not load here")
    monkeypatch.setenv("FACERIG_SOLVE_BACKEND", request.param)
    return request.param


def _solve(shapes: list[list[float]], target: list[float], channels: int = 3, bounded: bool = False):
    matrix = np.array(shapes, float).T                      # (3, S): one column per shape's joint offset
    b = np.array(target, float)[:, None]
    if channels == 6:
        matrix = six_channel(matrix.T[:, None, :]).T        # each shape's offset as [+x, -x, +y, -y, +z, -z]
        b = six_channel(b.T[:, None, :]).T
    return (bounded_frames(matrix, b) if bounded else nnls_frames(matrix, b))[:, 0]


@pytest.mark.usefixtures("backend")
def test_case_1_two_shapes_make_the_offset():
    np.testing.assert_allclose(_solve([[0, 5, 0], [1, 0, 0]], [1, 5, 0]), [1, 1], atol=1e-9)


@pytest.mark.usefixtures("backend")
def test_case_2_no_negative_eyebrow():
    """A0 = [0,5,0], A1 = [1,5,0], B = [1,0,0]: least squares says x = -1, y = 1; NNLS keeps both near 0."""
    weights = _solve([[0, 5, 0], [1, 5, 0]], [1, 0, 0])
    np.testing.assert_allclose(weights, [0.0, 1 / 26], atol=1e-9)   # y's best alone: (1 - y)^2 + 25 y^2


@pytest.mark.usefixtures("backend")
def test_case_3_clamped_or_bounded_at_one():
    shapes, target = [[0, 5, 0], [1, 5, 0], [0.1, 0, 0]], [1, 0, 0]
    np.testing.assert_allclose(_solve(shapes, target), [0, 0, 10], atol=1e-9)          # NNLS alone: z = 10
    assert np.clip(_solve(shapes, target), 0, 1)[2] == 1.0                              # the talk's clamp
    bounded = _solve(shapes, target, bounded=True)
    np.testing.assert_allclose(bounded, [0, 0.9 / 26, 1.0], atol=1e-9)   # z at the bound, y takes the rest


@pytest.mark.usefixtures("backend")
def test_case_4_opposing_shapes_cancel_only_in_three_channels():
    """A0 = [0,5,0] (brow up), A1 = [1,-5,0] (brow down): x = y = 1 makes [1,0,0] in xyz; in 6 channels the
    two can not cancel, and the brows stay (nearly) still."""
    shapes, target = [[0, 5, 0], [1, -5, 0]], [1, 0, 0]
    np.testing.assert_allclose(_solve(shapes, target), [1, 1], atol=1e-9)
    np.testing.assert_allclose(six_channel(np.array([[[0, 5, 0], [1, -5, 0]]], float)),
                               [[0, 0, 5, 0, 0, 0, 1, 0, 0, 5, 0, 0]])
    np.testing.assert_allclose(_solve(shapes, target, channels=6), [0, 1 / 26], atol=1e-9)


@pytest.mark.usefixtures("backend")
@pytest.mark.parametrize("seed,frames,table", [(0, 300, False), (1, 300, False), (2, 300, False), (3, 600, True)])
def test_many_frames_agree_with_scipy(seed, frames, table):
    """Both ways of solving the passive sets (the subset-inverse table when the take is long enough to pay for
    it, gathered systems otherwise) reach scipy's optimum."""
    rng = np.random.default_rng(seed)
    matrix = six_channel(rng.standard_normal((20, 3, 12)).transpose(2, 0, 1)).T       # (120, 12)
    assert (_PassiveSolver(matrix.T @ matrix, frames).table is not None) == table
    truth = np.clip(rng.standard_normal((12, frames)) * 0.5, 0, None)
    targets = matrix @ truth + 0.05 * rng.standard_normal((120, frames))
    ours = nnls_frames(matrix, targets)
    reference = np.stack([nnls(matrix, targets[:, f])[0] for f in range(frames)], axis=1)
    gap = (objective(matrix, ours, targets) - objective(matrix, reference, targets)) / objective(
        matrix, reference, targets)
    assert np.abs(gap).max() < 1e-9 and (ours >= 0).all()
    bounded = bounded_frames(matrix, targets, 1.0)
    bvls = np.stack([lsq_linear(matrix, targets[:, f], bounds=(0, 1), method="bvls").x for f in range(60)], axis=1)
    gap = (objective(matrix, bounded[:, :60], targets[:, :60]) - objective(matrix, bvls, targets[:, :60])) / \
        objective(matrix, bvls, targets[:, :60])
    assert gap.max() < 1e-9 and bounded.min() >= 0 and bounded.max() <= 1


@pytest.mark.usefixtures("backend")
@pytest.mark.parametrize("frames", [1, 4])
def test_dependent_shapes_still_solve(frames):
    matrix = np.array([[1.0, 1.0, 0.0], [0.0, 0.0, 1.0]])       # shapes 0 and 1 are the same
    assert (_PassiveSolver(matrix.T @ matrix, frames).table is not None) == (frames == 4)
    weights = nnls_frames(matrix, np.tile([[2.0], [1.0]], frames))
    np.testing.assert_allclose(matrix @ weights, np.tile([[2.0], [1.0]], frames), atol=1e-6)


def _random_system(rng, shapes: int, frames: int, rows: int = 60):
    matrix = rng.standard_normal((rows, shapes)) * rng.random(shapes)
    truth = np.clip(rng.standard_normal((shapes, frames)).cumsum(1) * 0.2, 0, None)      # smooth, sparse
    return matrix, matrix @ truth + 0.05 * rng.standard_normal((rows, frames))


@pytest.mark.usefixtures("backend")
def test_systems_solved_together_each_reach_scipy_s_optimum():
    """Systems of every size up to the kernel's largest and past it (left to numpy), one with a single frame,
    one with none, solved in one call: each at scipy's optimum, and the same as solving it alone."""
    rng = np.random.default_rng(11)
    systems = [_random_system(rng, s, f) for s, f in [(1, 40), (5, 1), (13, 300), (MAX_SHAPES, 200),
                                                      (MAX_SHAPES + 3, 50), (7, 0)]]
    together = nnls_systems(systems)
    for (matrix, targets), ours in zip(systems, together):
        assert ours.shape == (matrix.shape[1], targets.shape[1]) and (ours >= 0).all()
        np.testing.assert_allclose(ours, nnls_frames(matrix, targets), atol=1e-12)
        if targets.shape[1]:
            reference = np.stack([nnls(matrix, targets[:, f])[0] for f in range(targets.shape[1])], axis=1)
            gap = (objective(matrix, ours, targets) - objective(matrix, reference, targets)) / \
                objective(matrix, reference, targets)
            assert np.abs(gap).max() < 1e-9


@pytest.mark.usefixtures("backend")
@pytest.mark.parametrize("strides", [(), (4,), (64, 8)])
def test_keyframe_strides_change_the_path_not_the_answer(strides):
    rng = np.random.default_rng(12)
    matrix, targets = _random_system(rng, 11, 257)
    np.testing.assert_allclose(nnls_frames(matrix, targets, strides=strides), nnls_frames(matrix, targets),
                               atol=1e-12)


@pytest.mark.usefixtures("backend")
def test_bounded_systems_solved_together_match_bvls():
    rng = np.random.default_rng(13)
    systems = [_random_system(rng, s, 30) for s in (3, 12, MAX_SHAPES + 2)]
    for (matrix, targets), ours in zip(systems, bounded_systems(systems, 0.5)):
        bvls = np.stack([lsq_linear(matrix, targets[:, f], bounds=(0, 0.5), method="bvls").x
                         for f in range(30)], axis=1)
        gap = (objective(matrix, ours, targets) - objective(matrix, bvls, targets)) / objective(matrix, bvls, targets)
        assert gap.max() < 1e-9 and ours.min() >= 0 and ours.max() <= 0.5


def test_backend_is_chosen_by_the_environment(backend, monkeypatch):
    assert solve_backend() == backend
    monkeypatch.setenv("FACERIG_SOLVE_BACKEND", "cuda")
    with pytest.raises(ValueError, match=r"^FACERIG_SOLVE_BACKEND='cuda': expected auto, llvm or numpy$"):
        solve_backend()
    monkeypatch.setattr(nnls_module, "llvm_available", lambda: False)
    monkeypatch.setenv("FACERIG_SOLVE_BACKEND", "auto")
    assert solve_backend() == "numpy"
    monkeypatch.setenv("FACERIG_SOLVE_BACKEND", "llvm")
    with pytest.raises(RuntimeError, match="does not load here"):
        solve_backend()


def _rotation(rng) -> np.ndarray:
    q, _ = np.linalg.qr(rng.standard_normal((3, 3)))
    return q * np.sign(np.linalg.det(q))


def test_head_motion_ignores_gaps_and_a_slid_marker():
    from facerig_usd.solve.head import head_motion, remove_head_motion

    rng = np.random.default_rng(7)
    rest = rng.normal(0, 60, (8, 3))                     # skull and nose-bridge markers, mm
    frames, truth = [], []
    for _ in range(20):
        t = np.eye(4)
        t[:3, :3] = _rotation(rng)
        t[:3, 3] = rng.normal(0, 100, 3)
        truth.append(t)
        frames.append(rest @ t[:3, :3].T + t[:3, 3] + rng.normal(0, 0.05, rest.shape))
    frames, truth = np.array(frames), np.array(truth)
    frames[5:9, 2] = np.nan                               # a gap
    frames[:, 6] += [6.0, -3.0, 2.0]                      # a marker that slid 7 mm on the skin
    found, weights = head_motion(rest, frames)
    rotation_error = np.degrees(np.arccos(np.clip((np.einsum("fij,fij->f", found[:, :3, :3], truth[:, :3, :3])
                                                   - 1) / 2, -1, 1)))
    assert rotation_error.max() < 0.2
    assert np.abs(found[:, :3, 3] - truth[:, :3, 3]).max() < 0.3
    assert (weights[:, 6] == 0).all() and (weights[5:9, 2] == 0).all()
    back = remove_head_motion(frames, found)
    keep = np.isfinite(back).all(-1)
    keep[:, 6] = False
    assert np.abs(back[keep] - np.broadcast_to(rest, back.shape)[keep]).max() < 0.3


def test_a_frame_with_too_few_rigid_markers_has_no_pose():
    from facerig_usd.solve.head import head_motion

    rest = np.array([[0, 0, 0], [50, 0, 0], [0, 50, 0], [0, 0, 50]], float)
    frames = np.stack([rest, rest])
    frames[1, :2] = np.nan
    found, _ = head_motion(rest, frames)
    np.testing.assert_allclose(found[0], np.eye(4), atol=1e-9)
    assert np.isnan(found[1]).all()


def test_short_gaps_are_filled_and_long_ones_and_the_ends_left():
    from facerig_usd.solve.frames import fill_gaps

    t = np.arange(60) / 30.0
    path = np.stack([np.sin(t), np.cos(2 * t), t ** 2], -1)[:, None, :].repeat(2, axis=1)   # (60, 2, 3)
    holed = path.copy()
    holed[10:15, 0] = np.nan           # a short gap: filled
    holed[20:45, 0] = np.nan           # a long one: left
    holed[:3, 1] = np.nan              # the take's start: left
    out, filled = fill_gaps(holed, max_gap=10)
    np.testing.assert_allclose(out[10:15, 0], path[10:15, 0], atol=2e-3)
    assert filled[10:15, 0].all() and not filled[20:45, 0].any() and not filled[:3, 1].any()
    assert np.isnan(out[20:45, 0]).all() and np.isnan(out[:3, 1]).all()
    np.testing.assert_array_equal(out[~np.isnan(holed)], holed[~np.isnan(holed)])


def test_texture_weights_blend_as_the_shapes_do():
    from facerig_usd.solve.frames import texture_weights

    rng = np.random.default_rng(3)
    per_shape = {n: rng.standard_normal((3, 8, 12)) for n in ("neutral", "smile", "jawOpen")}
    blend = np.array([[0.0, 0.0], [1.0, 0.0], [0.5, 0.25]])
    out = texture_weights(per_shape, "neutral", blend, ["smile", "jawOpen"])
    np.testing.assert_allclose(out[0], per_shape["neutral"])
    np.testing.assert_allclose(out[1], per_shape["smile"])
    np.testing.assert_allclose(out[2], 0.25 * per_shape["neutral"] + 0.5 * per_shape["smile"]
                               + 0.25 * per_shape["jawOpen"])


def test_texture_weights_per_region_follow_each_region_s_shape_weights():
    from facerig_usd.solve.frames import texture_weights

    rng = np.random.default_rng(4)
    per_shape = {n: rng.standard_normal((3, 2, 5)) for n in ("neutral", "smile")}
    blend = np.array([[[1.0], [0.0]], [[0.25], [0.75]]])           # (F, R, S): region 0 smiles in frame 0
    out = texture_weights(per_shape, "neutral", blend, ["smile"])
    np.testing.assert_allclose(out[0, :, 0], per_shape["smile"][:, 0])
    np.testing.assert_allclose(out[0, :, 1], per_shape["neutral"][:, 1])
    np.testing.assert_allclose(out[1, :, 1], 0.25 * per_shape["neutral"][:, 1] + 0.75 * per_shape["smile"][:, 1])


def test_residual_spikes_are_found_and_lasting_errors_are_not():
    from facerig_usd.solve.frames import spikes

    rng = np.random.default_rng(5)
    residual = np.abs(rng.normal(0, 0.2, (200, 6)))
    residual[50, 1] += 5.0                  # a reflection for one frame
    residual[120:121, 3] += 4.0
    residual[60:100, 2] += 3.0              # a shape the rig can not make, for 40 frames
    residual[10, 4] = np.nan
    found = spikes(residual, floor=0.25)
    assert found[50, 1] and found[120, 3]
    assert not found[60:100, 2][5:-5].any()       # inside the lasting error: its neighbours are as large
    assert not found[10, 4]
    assert found.sum() <= 6                         # the two spikes and at most the lasting error's edges


def _line_rig(sites_per_region: list[int], shapes: int, rng, *, hard: bool = False):
    """A SolveRig of sites along a line in regions of the given sizes (soft Gaussian region weights, or hard),
    four rigid sites that no shape moves, and smooth random shapes over the whole line."""
    from facerig_usd.solve.take import SolveRig

    count = sum(sites_per_region)
    x = np.concatenate([np.linspace(r, r + 1, n, endpoint=False) for r, n in enumerate(sites_per_region)])
    centres = np.arange(len(sites_per_region)) + 0.5
    regions = np.exp(-0.5 * ((x[:, None] - centres[None]) / 0.45) ** 2)
    if hard:
        regions = (regions == regions.max(1, keepdims=True)).astype(float)
    regions /= regions.sum(1, keepdims=True)
    rest = np.column_stack([x * 40.0, np.zeros(count), np.zeros(count)])
    frequency = rng.uniform(0.3, 1.5, (shapes, 1, 3))
    phase = rng.uniform(0, 6.3, (shapes, 1, 3))
    offsets = 3.0 * np.sin(frequency * x[None, :, None] + phase)                    # (S, count, 3) mm
    rigid = np.array([[-80, 60, 0], [-80, -60, 0], [-80, 0, 60], [-80, 0, -60]], float)
    return SolveRig([f"m{i}" for i in range(count + 4)], np.vstack([rest, rigid]),
                    np.r_[np.zeros(count, bool), np.ones(4, bool)], [f"s{i}" for i in range(shapes)],
                    np.concatenate([offsets, np.zeros((shapes, 4, 3))], axis=1),
                    [f"r{i}" for i in range(len(sites_per_region))],
                    np.vstack([regions, np.full((4, len(sites_per_region)), 1.0 / len(sites_per_region))]))


def test_regions_drawn_to_the_whole_face_do_not_fit_their_few_markers_noise():
    """Regions of 3 to 5 markers and 14 shapes (as ICT's eye region of one dot): solved alone each region fits
    its markers' noise and the rig blends the regions' disagreeing weights into markers that none fitted."""
    from facerig_usd.solve.take import solve_take

    rng = np.random.default_rng(3)
    rig = _line_rig([5, 3, 4, 5], 14, rng)
    frames = 120
    truth = np.clip(rng.uniform(-0.5, 1.0, (frames, 14)), 0, 1)
    local = rig.rest[None] + np.einsum("fs,smk->fmk", truth, rig.offsets)
    positions = local + rng.normal(0, 0.1, local.shape)
    errors = {}
    for prior in (0.0, 0.1):
        solution = solve_take(rig, positions, region_prior=prior)
        residual = solution.residual[:, ~rig.rigid]
        errors[prior] = (np.sqrt(((solution.weights - truth[:, None]) ** 2).mean()), np.nanmean(residual))
    assert errors[0.1][0] < 0.5 * errors[0.0][0]
    assert errors[0.1][1] < errors[0.0][1]


def test_a_region_that_its_markers_determine_keeps_its_own_weight():
    """A one-sided expression of a shape that moves both regions: the prior draws each region towards the whole
    face's compromise by only a tenth."""
    from facerig_usd.solve.take import solve_take

    rig = _line_rig([15, 15], 2, np.random.default_rng(4), hard=True)
    truth = np.zeros((10, 2, 2))
    truth[:, 0, 0] = 0.8                        # shape 0 in region 0 only
    positions = rig.rest[None] + np.einsum("mr,frs,smk->fmk", rig.region_weights, truth, rig.offsets)
    weights = solve_take(rig, positions).weights
    whole = solve_take(rig, positions, region_prior=1e6).weights
    assert 0.3 < whole[0, 0, 0] < 0.6                                  # the whole face's compromise
    assert (weights[:, 0, 0] > 0.7).all() and (weights[:, 1, 0] < 0.1).all()


def test_shapes_the_markers_do_not_see_are_left_to_the_joints():
    from facerig_usd.solve.take import unseen_shapes

    markers = np.zeros((3, 4, 3))               # four marker sites
    joints = np.zeros((3, 2, 3))                # two eyelid-margin joint sites without a dot
    markers[0, 1] = [2.0, 0, 0]                 # a cheek shape
    joints[0, 0] = [0, 0.5, 0]
    # an aligned blink (as from ICT's 200k scans): the lid closes 4.4 mm, every dot is 0.3-1.3 mm off; its largest
    # dot offset is 30% of the lid's, its energy on the dots 10%
    joints[1, 0] = [0, -4.4, 0]
    markers[1] = [[0, -1.3, 0], [0.3, 0, 0], [0, 0, -0.4], [0.3, 0.3, 0]]
    np.testing.assert_array_equal(unseen_shapes(markers, joints, 0.25), [False, True, False])   # shape 2: still
    np.testing.assert_array_equal(unseen_shapes(markers, joints, 0.0), [False, False, False])
    assert not unseen_shapes(markers, np.zeros((3, 0, 3)), 0.25).any()     # no joint sites: nothing left out


def test_a_marker_whose_offsets_are_wrong_for_the_whole_take_is_weighed_out_and_named():
    """One site's offsets moved 10 mm on every shape (as a site below a scan's border, whose offsets the alignment
    made up): its residual stays high in every frame, so no spike finds it; the take-wide robust weight does,
    and the weights come out as without it."""
    from facerig_usd.solve.take import FLAGGED_BELOW, solve_take

    rng = np.random.default_rng(5)
    rig = _line_rig([8, 8, 8], 6, rng)
    frames = 90
    truth = np.clip(rng.uniform(-0.3, 1.0, (frames, 6)), 0, 1)
    positions = rig.rest[None] + np.einsum("fs,smk->fmk", truth, rig.offsets) + rng.normal(0, 0.1, (frames, 28, 3))
    bad = 10
    wrong = rig.offsets.copy()
    wrong[:, bad] += [10.0, 0.0, 0.0]                 # the rig believes every shape moves this site 10 mm more
    from dataclasses import replace

    believed = replace(rig, offsets=wrong)
    trusting = solve_take(believed, positions, marker_rounds=0)
    robust = solve_take(believed, positions)
    clean = solve_take(rig, positions)
    rmse = {name: np.sqrt(((s.weights - truth[:, None]) ** 2).mean())
            for name, s in (("trusting", trusting), ("robust", robust), ("clean", clean))}
    assert np.flatnonzero(robust.marker_weights < FLAGGED_BELOW).tolist() == [bad]
    assert robust.marker_weights[bad] == 0.0
    assert rmse["robust"] < 0.5 * rmse["trusting"]
    assert rmse["robust"] < 1.5 * rmse["clean"]
    assert (clean.marker_weights > FLAGGED_BELOW).all()      # a clean take flags nothing


def test_take_marker_weights_are_tukey_s_biweight_of_each_marker_s_median_residual():
    from facerig_usd.solve.take import MARKER_TUKEY, take_marker_weights

    residual = np.full((20, 5), 0.3)
    residual[:, 3] = 0.3 * MARKER_TUKEY * 0.5                  # half the cut-off: (1 - 0.25)^2
    residual[:, 4] = 50.0                                      # far past it
    residual[:3, 0] = np.nan                                   # gaps do not matter
    residual[::3, 1] = 9.0                                     # high in a third of its frames: the median holds
    weights = take_marker_weights(residual, floor=0.01)
    np.testing.assert_allclose(weights, [(1 - (1 / MARKER_TUKEY) ** 2) ** 2] * 3 + [0.5625, 0.0], atol=1e-9)
    assert take_marker_weights(np.full((10, 3), np.nan), floor=0.01).tolist() == [1.0, 1.0, 1.0]
