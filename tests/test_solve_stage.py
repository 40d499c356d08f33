"""`facerig solve` on a real aligned actor: takes recovered, UsdSkel's own evaluation against the take, resampling,
bad takes refused by name, reruns skipped."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from pxr import Sdf, Usd, UsdGeom, UsdSkel, Vt

from facerig_usd.cli import main
from facerig_usd.solve.stage_tool import _read_rig

pytestmark = pytest.mark.slow   # aligns an actor once per module


@pytest.fixture(scope="module")
def aligned(tmp_path_factory) -> tuple[Path, Path]:
    from facerig_usd.samples.make import make_session

    root = tmp_path_factory.mktemp("solve")
    make_session(root / "session", scans=4, scan_faces=6000, texture_size=256, frames=60, seed=3)
    # a joint site without a dot where the first expression moves the skin most (as ICT's inner lips)
    session = root / "session"
    manifest = json.loads((session / "session.json").read_text())
    markers = set(json.loads((session / manifest["rig"]["markers"]).read_text()).values())
    neutral = np.load(session / "truth" / "scans" / f"{manifest['scans'][0]['name']}.npz")["rig_points"]
    moved = np.load(session / "truth" / "scans" / f"{manifest['scans'][1]['name']}.npz")["rig_points"]
    motion = np.linalg.norm(moved - neutral, axis=1)
    motion[list(markers)] = 0.0
    (session / manifest["rig"]["joints"]).write_text(json.dumps({"innerLip": int(np.argmax(motion))}))
    assert main(["ingest", str(root / "session"), "-o", str(root / "actor"), "-q"]) == 0
    assert main(["align", str(root / "actor"), "-q"]) == 0
    return root / "session", root / "actor"


@pytest.fixture
def actor(aligned, tmp_path) -> Path:
    """A copy of the aligned actor beside a copy of its session (the actor points at the session's files)."""
    shutil.copytree(aligned[0], tmp_path / aligned[0].name)
    target = tmp_path / aligned[1].name
    shutil.copytree(aligned[1], target)
    return target


def _open(actor: Path) -> Usd.Stage:
    stage = Usd.Stage.Open(str(actor / "actor.usda"))
    stage.Reload()
    return stage


def _add_take(actor: Path, name: str, names: list[str], positions: np.ndarray, fps: float,
              confidence: np.ndarray | None = None) -> None:
    """Author a mocap take into the actor's ingest layer as ingest does (a time-sampled FaceRigLocatorSet)."""
    layer = Sdf.Layer.FindOrOpen(str(actor / "layers" / "ingest.usda"))
    stage = Usd.Stage.Open(layer)
    prim = stage.DefinePrim(f"/Actor/Mocap/{name}", "FaceRigLocatorSet")
    prim.GetAttribute("names").Set(names)
    prim.CreateAttribute("faceRig:take:framesPerSecond", Sdf.ValueTypeNames.Double, True,
                         Sdf.VariabilityUniform).Set(float(fps))
    per_frame = stage.GetTimeCodesPerSecond() / fps
    seen = np.isfinite(positions).all(-1) if confidence is None else confidence > 0
    conf = seen.astype(np.float32) if confidence is None else confidence.astype(np.float32)
    for f in range(len(positions)):
        prim.GetAttribute("positions").Set(Vt.Vec3fArray.FromNumpy(positions[f].astype(np.float32)), f * per_frame)
        prim.GetAttribute("confidence").Set(Vt.FloatArray.FromNumpy(conf[f]), f * per_frame)
    layer.Save()


def _known_take(actor: Path, weights: np.ndarray, seed: int = 0) -> tuple[list[str], np.ndarray, np.ndarray]:
    """Marker positions made by the rig's own shapes (joint offsets) with ``weights`` (F, S) and a head motion."""
    rig = _read_rig(_open(actor))
    local = rig.sites.rest[None] + np.einsum("fs,smk->fmk", weights, rig.sites.offsets)
    rng = np.random.default_rng(seed)
    angles = rng.uniform(-0.1, 0.1, (len(weights), 3))
    from scipy.spatial.transform import Rotation

    rotation = Rotation.from_euler("xyz", angles).as_matrix()
    shift = rng.uniform(-20, 20, (len(weights), 3))
    moved = np.einsum("fij,fmj->fmi", rotation, local) + shift[:, None]
    return rig.sites.site_names, moved, weights


def _solved_weights(stage: Usd.Stage, take: str) -> tuple[np.ndarray, list[str], list[str]]:
    anim = UsdSkel.Animation(stage.GetPrimAtPath(f"/Actor/Solve/{take}/Animation"))
    regions = list(stage.GetPrimAtPath(f"/Actor/Solve/{take}/Settings").GetAttribute("regions").Get())
    names = list(anim.GetBlendShapesAttr().Get())
    attr = anim.GetBlendShapeWeightsAttr()
    times = attr.GetTimeSamples()
    values = np.array([attr.Get(t) for t in times]).reshape(len(times), len(regions), -1)
    return values, [n.split("__")[0] for n in names[:values.shape[2]]], regions


def test_a_take_made_from_the_rig_s_own_shapes_is_recovered_in_every_region(actor, capsys):
    rig = _read_rig(_open(actor))
    rng = np.random.default_rng(1)
    truth = np.clip(rng.uniform(-0.3, 1.0, (30, len(rig.shapes))), 0, 1)
    names, positions, _ = _known_take(actor, truth)
    _add_take(actor, "known", names, positions, 30)
    assert main(["solve", str(actor), "--takes", "known", "--channels", "threeChannel", "-q"]) == 0
    weights, shapes, _ = _solved_weights(_open(actor), "known")
    order = [shapes.index(n) for n in rig.shapes]
    moved = np.stack([np.abs(rig.sites.offsets[:, rig.sites.site_region == r]).max((1, 2))
                      for r in range(len(rig.regions))])                  # (R, S): what a region can see
    error = np.abs(weights[:, :, order] - truth[:, None])[:, moved > 0.5]
    assert error.max() < 5e-3


def test_one_shape_at_a_time_is_recovered_in_both_channel_modes(actor):
    from facerig_usd.solve.take import solve_take

    rig = _read_rig(_open(actor)).sites
    for s in range(len(rig.shape_names)):
        truth = np.zeros((10, len(rig.shape_names)))
        truth[:, s] = np.linspace(0, 1, 10)
        _, positions, _ = _known_take(actor, truth, seed=s)
        strong = [r for r in range(len(rig.region_names))
                  if np.abs(rig.offsets[s][rig.site_region == r]).max(initial=0) > 0.5]
        assert strong
        for channels in ("sixChannel", "threeChannel"):
            solved = solve_take(rig, positions, channels=channels).weights
            np.testing.assert_allclose(solved[:, strong], truth[:, None].repeat(len(strong), 1), atol=2e-3)


def _skinned_markers(stage: Usd.Stage, time: float) -> np.ndarray:
    """The rig's marker vertices at ``time`` as UsdSkel evaluates the skeleton's bound animation: blendshapes
    (BlendShapeQuery) and then skinning (the skinning query of UsdSkel.Cache)."""
    cache = UsdSkel.Cache()
    root = UsdSkel.Root(stage.GetPrimAtPath("/Actor/Rig"))
    cache.Populate(root, Usd.PrimDefaultPredicate)
    mesh = stage.GetPrimAtPath("/Actor/Rig/Head")
    skinning = cache.GetSkinningQuery(mesh)
    skeleton = cache.GetSkelQuery(UsdSkel.Skeleton(stage.GetPrimAtPath("/Actor/Rig/Skeleton")))
    animation = skeleton.GetAnimQuery()
    blend = UsdSkel.BlendShapeQuery(UsdSkel.BindingAPI(mesh))
    points = Vt.Vec3fArray(UsdGeom.Mesh(mesh).GetPointsAttr().Get())
    weights = skinning.GetBlendShapeMapper().Remap(animation.ComputeBlendShapeWeights(time))
    sub_weights, shape_index, sub_index = blend.ComputeSubShapeWeights(weights)
    assert blend.ComputeDeformedPoints(sub_weights, shape_index, sub_index, blend.ComputeBlendShapePointIndices(),
                                       blend.ComputeSubShapePointOffsets(), points)
    assert skinning.ComputeSkinnedPoints(skeleton.ComputeSkinningTransforms(time), points, time)
    sites = np.asarray(stage.GetPrimAtPath("/Actor/Rig/Markers").GetAttribute("vertexIndices").Get())
    return np.asarray(points, np.float64)[sites]


def test_usdskel_puts_the_markers_where_the_take_has_them(aligned, actor, capsys):
    assert main(["solve", str(actor), "--json", "-q"]) == 0
    result = json.loads(capsys.readouterr().out)["takes"]["take01"]
    stage = _open(actor)
    take = stage.GetPrimAtPath("/Actor/Mocap/take01")
    names = list(stage.GetPrimAtPath("/Actor/Rig/Markers").GetAttribute("names").Get())
    columns = [list(take.GetAttribute("names").Get()).index(n) for n in names]
    distances = []
    for time in (0, 17, 33, 59):
        skinned = _skinned_markers(stage, time)
        seen = np.asarray(take.GetAttribute("confidence").Get(time))[columns] > 0
        captured = np.asarray(take.GetAttribute("positions").Get(time), np.float64)[columns]
        distances.append(np.linalg.norm(skinned - captured, axis=1)[seen])
    distances = np.concatenate(distances)
    noise = 0.2 * np.sqrt(8 / np.pi)        # mean length of the take's 0.2 mm-per-axis noise
    assert distances.mean() < 1.5 * noise
    assert abs(distances.mean() - result["residual_mean_mm"]) < 0.1   # the reported residual is UsdSkel's
    assert main(["validate", str(actor)]) == 0


def test_rates_are_decimated_or_interpolated_and_one_that_does_not_divide_is_named(actor, capsys):
    rig = _read_rig(_open(actor))
    truth = np.tile(np.linspace(0, 1, 12)[:, None], (1, len(rig.shapes))) * 0.5
    names, positions, _ = _known_take(actor, truth)
    _add_take(actor, "fast", names, positions, 60)
    _add_take(actor, "slow", names, positions, 15)
    _add_take(actor, "odd", names, positions, 25)
    assert main(["solve", str(actor), "--takes", "fast", "slow", "odd", "--json", "-q"]) == 1
    captured = capsys.readouterr()
    takes = json.loads(captured.out)["takes"]
    assert takes["fast"]["resampling"] == "decimated" and takes["fast"]["frames"] == 6
    assert takes["slow"]["resampling"] == "interpolated" and takes["slow"]["frames"] == 23
    assert takes["slow"]["frame_range"] == [0.0, 22.0]
    assert ("take 'odd' (/Actor/Mocap/odd): recorded at 25 frames/s, which does not divide the stage's 30 time "
            "codes per second") in captured.err
    assert not (actor / "layers" / "solve" / "odd.usda").exists()
    stage = _open(actor)
    slow = UsdSkel.Animation(stage.GetPrimAtPath("/Actor/Solve/slow/Animation"))
    assert slow.GetBlendShapeWeightsAttr().GetTimeSamples() == [float(t) for t in range(23)]
    assert stage.GetPrimAtPath("/Actor/Solve/slow/Settings").GetAttribute("resampling").Get() == "interpolated"


def test_bad_takes_are_named_with_their_frame_and_marker_and_the_rest_solved(actor, capsys):
    rig = _read_rig(_open(actor))
    names, positions, _ = _known_take(actor, np.full((8, len(rig.shapes)), 0.2))
    headless = positions.copy()
    headless[3:5, rig.sites.rigid] = np.nan            # every rigid marker lost in frames 3 and 4
    _add_take(actor, "headless", names, headless, 30)
    broken = positions.copy()
    broken[2, 5] = np.nan
    _add_take(actor, "broken", names, broken, 30, confidence=np.ones(broken.shape[:2]))
    _add_take(actor, "strangers", [f"Other:{n}" for n in names], positions, 30)
    assert main(["solve", str(actor), "-q"]) == 1
    err = capsys.readouterr().err
    rigid = ", ".join(n for n, r in zip(names, rig.sites.rigid) if r)
    assert f"take 'headless' (/Actor/Mocap/headless): frames 3, 4: fewer than 3 of the rigid markers ({rigid}) " \
           "seen, so the head cannot be placed" in err
    assert f"take 'broken' (/Actor/Mocap/broken): frame 2: marker '{names[5]}' is not finite" in err
    assert "take 'strangers' (/Actor/Mocap/strangers): none of its" in err
    solved = sorted(p.name for p in (actor / "layers" / "solve").iterdir())
    assert solved == ["take01.usda"]


def test_a_rerun_skips_what_is_current_and_force_solves_again(actor, capsys):
    assert main(["solve", str(actor), "-q"]) == 0
    capsys.readouterr()
    before = (actor / "layers" / "solve" / "take01.usda").stat().st_mtime_ns
    assert main(["solve", str(actor), "-q"]) == 0
    assert "take01: current, not solved again" in capsys.readouterr().out
    assert (actor / "layers" / "solve" / "take01.usda").stat().st_mtime_ns == before
    assert main(["solve", str(actor), "-q", "--method", "boundedLeastSquares"]) == 0
    assert (actor / "layers" / "solve" / "take01.usda").stat().st_mtime_ns != before


def test_unknown_excluded_shapes_and_takes_are_refused(actor, capsys):
    assert main(["solve", str(actor), "--exclude", "noSuchShape", "-q"]) == 2
    assert "--exclude names 'noSuchShape', which is none of the rig's blendshapes" in capsys.readouterr().err
    assert main(["solve", str(actor), "--takes", "take99", "-q"]) == 2
    assert "no take 'take99' (the actor's takes: take01)" in capsys.readouterr().err
    assert not (actor / "layers" / "solve").exists()


def test_an_excluded_shape_stays_at_zero(actor):
    rig = _read_rig(_open(actor))
    assert main(["solve", str(actor), "--exclude", rig.shapes[0], "-q"]) == 0
    weights, shapes, _ = _solved_weights(_open(actor), "take01")
    assert not weights[:, :, shapes.index(rig.shapes[0])].any()
    assert weights[:, :, [shapes.index(n) for n in rig.shapes[1:]]].any()
    stage = _open(actor)
    assert list(stage.GetPrimAtPath("/Actor/Solve/take01/Settings").GetAttribute("excludedShapes").Get()) == \
        [rig.shapes[0]]


def _joint_animation_file(path: Path, joints: list[str], transforms: np.ndarray, fps: float = 30.0) -> Path:
    """A USD file with one SkelAnimation of ``joints`` whose local transforms are ``transforms`` (F, J, 4, 4),
    as another tool would write the rig's joints animated elsewhere."""
    from pxr import Gf

    path.parent.mkdir(parents=True, exist_ok=True)
    stage = Usd.Stage.CreateNew(str(path))
    stage.SetTimeCodesPerSecond(fps)
    anim = UsdSkel.Animation.Define(stage, "/Joints")
    anim.GetJointsAttr().Set(joints)
    for f, frame in enumerate(transforms):
        anim.SetTransforms(Vt.Matrix4dArray([Gf.Matrix4d(m.T.tolist()) for m in frame]), float(f))
    stage.GetRootLayer().Save()
    return path


def test_a_joint_animation_made_elsewhere_is_solved_like_a_mocap_take(actor, capsys):
    """The rig's joints animated by another tool (head motion on `head`, each marker joint in the head's frame)
    and given as a USD file: solved to the weights that made it, as a take named after the file."""
    from scipy.spatial.transform import Rotation

    rig = _read_rig(_open(actor))
    rng = np.random.default_rng(4)
    truth = np.clip(rng.uniform(-0.3, 1.0, (20, len(rig.shapes))), 0, 1)
    local = rig.sites.rest[None] + np.einsum("fs,smk->fmk", truth, rig.sites.offsets)
    head = np.tile(np.eye(4), (len(truth), 1, 1))
    head[:, :3, :3] = Rotation.from_euler("xyz", rng.uniform(-0.1, 0.1, (len(truth), 3))).as_matrix()
    head[:, :3, 3] = rng.uniform(-20, 20, (len(truth), 3))
    sites = np.tile(np.eye(4), (len(truth), len(rig.sites.site_names), 1, 1))
    sites[..., :3, 3] = local
    joints = ["head"] + [f"head/{n}" for n in rig.sites.site_names]
    file = _joint_animation_file(actor / "elsewhere" / "performance.usda", joints,
                                 np.concatenate([head[:, None], sites], axis=1))
    assert main(["solve", str(actor), "--joint-animation", str(file), "--takes", "performance",
                 "--channels", "threeChannel", "-q", "--json"]) == 0
    result = json.loads(capsys.readouterr().out)["takes"]["performance"]
    assert result["frames"] == 20 and result["filled_samples"] == 0
    weights, shapes, _ = _solved_weights(_open(actor), "performance")
    order = [shapes.index(n) for n in rig.shapes]
    moved = np.stack([np.abs(rig.sites.offsets[:, rig.sites.site_region == r]).max((1, 2))
                      for r in range(len(rig.regions))])
    assert np.abs(weights[:, :, order] - truth[:, None])[:, moved > 0.5].max() < 5e-3
    # rerun: current; another file's joints that are not the rig's are named; a file outside is refused
    assert main(["solve", str(actor), "--joint-animation", str(file), "--takes", "performance", "--channels",
                 "threeChannel", "-q"]) == 0
    assert "performance: current" in capsys.readouterr().out
    other = _joint_animation_file(actor / "elsewhere" / "other.usda", ["root", "root/arm"],
                                  np.tile(np.eye(4), (3, 2, 1, 1)))
    assert main(["solve", str(actor), "--joint-animation", str(other), "--takes", "other", "-q"]) == 1
    assert ("take 'other' (" + str(other) + ":/Joints): none of its 2 joints (root, root/arm) is one of the "
            "rig's marker joints (head/<marker site>)") in capsys.readouterr().err
    outside = _joint_animation_file(actor.parent / "outside.usda", joints[:2], np.tile(np.eye(4), (3, 2, 1, 1)))
    assert main(["solve", str(actor), "--joint-animation", str(outside), "-q"]) == 2
    assert "joint animation " + str(outside) + " lies outside the actor folder" in capsys.readouterr().err


def _dim_smile_at_the_dots(actor: Path, factor: float = 0.1) -> None:
    """Make the aligned smile's dots see ``factor`` of its motion (as a blink's: its motion is on the eyelid
    margins, which carry no dot), its joint site without a dot (the fixture's inner lip) unchanged."""
    stage = _open(actor)
    rig = _read_rig(stage)
    attr = stage.GetPrimAtPath(rig.targets[rig.shapes.index("smile")]).GetAttribute("faceRig:shape:jointOffsets")
    spec = attr.GetPropertyStack()[0]
    offsets = np.asarray(spec.default, np.float64)
    assert np.linalg.norm(offsets[-1]) > 3.0                       # the inner-lip joint site moves
    offsets[1:1 + len(rig.sites.site_names)] *= factor
    spec.default = Vt.Vec3fArray.FromNumpy(offsets.astype(np.float32))
    spec.layer.Save()


def test_a_tracked_joint_site_is_animated_directly_and_drives_the_shapes_the_dots_do_not_see(actor, capsys):
    """A take that also carries the inner lip (as a contour tracker gives it, under the joint site's name): the
    joint follows the track, and the smile, which the dots barely see, gets the weight that the track asks."""
    from scipy.spatial.transform import Rotation

    _dim_smile_at_the_dots(actor)
    rig = _read_rig(_open(actor))
    frames = 30
    truth = np.zeros((frames, len(rig.shapes)))
    truth[:, rig.shapes.index("smile")] = np.linspace(0.0, 0.9, frames)
    truth[:, rig.shapes.index("browsUp")] = 0.5 * np.sin(np.linspace(0, 3, frames)) ** 2
    sites = np.concatenate([rig.sites.rest, rig.sites.tracked.rest])
    offsets = np.concatenate([rig.sites.offsets, rig.sites.tracked.offsets], axis=1)
    local = sites[None] + np.einsum("fs,smk->fmk", truth, offsets)
    rng = np.random.default_rng(5)
    rotation = Rotation.from_euler("xyz", rng.uniform(-0.1, 0.1, (frames, 3))).as_matrix()
    moved = np.einsum("fij,fmj->fmi", rotation, local) + rng.uniform(-20, 20, (frames, 3))[:, None]
    names = rig.sites.site_names + rig.sites.tracked.site_names
    _add_take(actor, "tracked", names, moved, 30.0)
    assert main(["solve", str(actor), "--takes", "tracked", "--json", "-q"]) == 0
    result = json.loads(capsys.readouterr().out)["takes"]["tracked"]
    assert result["tracked_joints"] == ["innerLip"] and result["excluded_shapes"] == ["smile"]
    assert result["tracked_residual_mean_mm"] < 0.05
    stage = _open(actor)
    weights, shapes, _ = _solved_weights(stage, "tracked")
    np.testing.assert_allclose(weights[:, :, shapes.index("smile")],
                               truth[:, None, rig.shapes.index("smile")].repeat(weights.shape[1], 1), atol=0.02)
    animation = UsdSkel.Animation(stage.GetPrimAtPath("/Actor/Solve/tracked/Animation"))
    joints = list(animation.GetJointsAttr().Get())
    translations = np.array([np.asarray(animation.GetTranslationsAttr().Get(t))
                             for t in animation.GetTranslationsAttr().GetTimeSamples()])
    np.testing.assert_allclose(translations[:, joints.index("head/innerLip")], local[:, -1], atol=0.05)


def test_shapes_whose_motion_the_markers_do_not_see_are_left_to_the_joints(actor, capsys):
    """A shape whose dots barely move (as a blink's: its motion is on the eyelid margins, which carry no dot) is
    left out by default, named, recorded in the settings, and stays at zero; with --min-marker-share 0 it is
    solved."""
    _dim_smile_at_the_dots(actor)
    assert main(["solve", str(actor)]) == 0
    assert "left to the joints (the markers see less than 0.25 of their motion's energy): smile" in capsys.readouterr().err
    stage = _open(actor)
    settings = stage.GetPrimAtPath("/Actor/Solve/take01/Settings")
    assert list(settings.GetAttribute("excludedShapes").Get()) == ["smile"]
    assert settings.GetAttribute("minMarkerShare").Get() == 0.25
    weights, shapes, _ = _solved_weights(stage, "take01")
    assert not weights[:, :, shapes.index("smile")].any()
    assert main(["solve", str(actor), "--min-marker-share", "0", "-q"]) == 0
    weights, shapes, _ = _solved_weights(_open(actor), "take01")
    assert weights[:, :, shapes.index("smile")].any()
