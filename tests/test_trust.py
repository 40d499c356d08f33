"""The solve trusts each marker by what the scans showed of it: the alignment records per scan which sites had
their dot labelled and which had the scan's surface under them, the shapes layer a confidence per joint offset,
and the solve leaves out the sites whose offsets were only inferred; ``--allow-outside`` reaches align's
workers."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from pxr import Usd

from facerig_usd.cli import main
from facerig_usd.solve.take import site_trust


def test_site_trust_leaves_out_inferred_offsets_unless_their_region_has_nothing_else():
    confidence = np.array([[1.0, 0.5, 0.0, 1.0, 0.0, 0.0],
                           [1.0, 1.0, 1.0, 0.5, 0.0, 0.0],
                           [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]])       # shape 2 is not solved (left to the joints)
    regions = np.array([0, 0, 0, 1, 2, 2])
    trust, out, kept = site_trust(confidence, np.array([True, True, False]), regions)
    np.testing.assert_array_equal(trust, [1.0, 0.5, 0.0, 0.5, 1.0, 1.0])
    np.testing.assert_array_equal(out, [False, False, True, False, False, False])
    np.testing.assert_array_equal(kept, [False, False, False, False, True, True])   # region 2: nothing better
    ones, none, _ = site_trust(confidence, np.array([True, True, False]), regions, trust_inferred=True)
    assert ones.tolist() == [1.0] * 6 and not none.any()


def _cut_below(obj: Path, height: float) -> None:
    """Remove the faces of an OBJ scan whose centre lies below ``height`` (y, scan space): a scan cut there."""
    lines = obj.read_text().splitlines()
    vertices = np.array([[float(x) for x in line.split()[1:4]] for line in lines if line.startswith("v ")])
    kept = []
    for line in lines:
        if line.startswith("f "):
            ids = [int(token.split("/")[0]) - 1 for token in line.split()[1:]]
            if vertices[ids, 1].mean() < height:
                continue
        kept.append(line)
    obj.write_text("\n".join(kept) + "\n")


@pytest.fixture(scope="module")
def cut_session(tmp_path_factory) -> tuple[Path, list[str]]:
    """A 2-scan session whose smile scan is cut just above its twelve lowest markers (the neck's), and the
    markers more than 2 mm below the cut (the scan shows nothing near them)."""
    from facerig_usd.samples.make import make_session

    session = tmp_path_factory.mktemp("trust") / "session"
    make_session(session, scans=2, scan_faces=6000, texture_size=256, frames=12, seed=3)
    truth = np.load(session / "truth" / "scans" / "smile.npz")
    heights = truth["markers_scan"][:, 1]
    cut = float(np.sort(heights)[11] + 0.5)
    _cut_below(session / "scans" / "smile.obj", cut)
    below = [str(n) for n, h in zip(truth["marker_names"], heights) if h < cut - 2.0]
    assert len(below) >= 5
    return session, below


@pytest.mark.slow
def test_sites_past_a_scan_s_border_are_inferred_and_left_out_of_the_solve(cut_session, tmp_path, capsys):
    session, below = cut_session
    actor = tmp_path / "actor"
    assert main(["ingest", str(session), "-o", str(actor), "-q"]) == 0
    assert main(["align", str(actor), "-q", "--jobs", "1"]) == 0
    capsys.readouterr()
    stage = Usd.Stage.Open(str(actor / "actor.usda"))
    smile = stage.GetPrimAtPath("/Actor/Rig/Head/smile")
    confidence = np.asarray(smile.GetAttribute("faceRig:shape:jointConfidence").Get())
    joints = [str(j).split("/")[-1] for j in stage.GetPrimAtPath("/Actor/Rig/Skeleton").GetAttribute("joints").Get()]
    assert len(confidence) == len(joints) and confidence[0] == 1.0
    by_name = dict(zip(joints, confidence))
    aligned = stage.GetPrimAtPath("/Actor/Aligned/smile")
    labelled = dict(zip(joints[1:], aligned.GetAttribute("faceRig:alignment:siteLabelled").Get()))
    unlabelled = [m for m in below if not labelled[m]]
    assert len(unlabelled) >= 4
    assert [by_name[m] for m in unlabelled] == [0.0] * len(unlabelled)    # no dot and no surface under them
    assert all(by_name[m] <= 0.5 for m in below)          # a dot the border cuts: no more than the surface
    # the aligner tells on itself: the cut scan's made-up skin moved far from what the seen skin did
    warnings = list(aligned.GetAttribute("faceRig:alignment:warnings").Get())
    assert any(w.startswith("scan 'smile': ") and "vertices the scan does not show (no dot, no surface under them) "
               "moved over 3 mm further than the seen skin within 15 mm, most in region '" in w for w in warnings)
    assert (confidence[1:] == 1.0).sum() > 20                 # the dots found above the cut
    assert main(["info", str(actor)]) == 0
    line = next(x for x in capsys.readouterr().out.splitlines() if "joint offsets the scans showed" in x)
    inferred = int((confidence == 0).sum())
    assert f"smile {(confidence == 1).sum()}/{((confidence > 0) & (confidence < 1)).sum()}/{inferred}" in line
    assert main(["validate", str(actor), "--facerig-only"]) in (0, 1)
    assert "ShapeConfidence" not in capsys.readouterr().out
    assert main(["solve", str(actor), "-q", "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    take = result["takes"]["take01"]
    left_out = set(take["inferred_markers_left_out"])
    assert set(unlabelled) <= left_out
    assert all(take["marker_trust"][m] == 0.0 for m in left_out)
    assert main(["solve", str(actor), "-q", "--json", "--force", "--trust-inferred-offsets"]) == 0
    trusting = json.loads(capsys.readouterr().out)["takes"]["take01"]
    assert trusting["inferred_markers_left_out"] == [] and set(trusting["marker_trust"].values()) == {1.0}


@pytest.mark.slow
def test_allow_outside_reaches_align_s_workers(tmp_path, capsys):
    """Scan textures outside the session: with --allow-outside every scan aligns in its worker (--jobs 2)."""
    from facerig_usd.samples.make import make_session

    session = tmp_path / "session"
    make_session(session, scans=3, scan_faces=3000, texture_size=256, frames=5, seed=3)
    (tmp_path / "elsewhere").mkdir()
    manifest = json.loads((session / "session.json").read_text())
    for scan in manifest["scans"]:
        moved = tmp_path / "elsewhere" / Path(scan["texture"]).name
        shutil.move(session / scan["texture"], moved)
        scan["texture"] = f"../elsewhere/{moved.name}"
    (session / "session.json").write_text(json.dumps(manifest))
    actor = tmp_path / "actor"
    assert main(["ingest", str(session), "-o", str(actor), "-q", "--allow-outside"]) == 0
    assert main(["align", str(actor), "-q", "--jobs", "2", "--allow-outside"]) == 0, capsys.readouterr().err
    stage = Usd.Stage.Open(str(actor / "actor.usda"))
    shapes = stage.GetPrimAtPath("/Actor/Rig/Head").GetAttribute("skel:blendShapes").Get()
    assert sorted(shapes) == sorted(s["name"] for s in manifest["scans"] if not s.get("neutral"))


def test_unseen_skin_that_moves_further_than_its_seen_neighbours_is_found():
    from facerig_usd.align.scan_align import dragged_unseen

    x = np.linspace(0.0, 100.0, 101)
    rest = np.column_stack([x, np.zeros_like(x), np.zeros_like(x)])
    moved = rest + [0.0, 2.0, 0.0]                        # the whole strip rises 2 mm
    shown = x <= 60.0                                     # the scan ends at 60 mm
    moved[x > 70.0, 1] += 10.0                            # past 70 mm the unseen skin was dragged 10 mm further
    found = dragged_unseen(rest, moved, shown, radius=15.0, excess=3.0)
    # judged where shown skin lies within 15 mm (61-75 mm); farther out there is nothing to compare with
    np.testing.assert_array_equal(np.flatnonzero(found), np.flatnonzero((x > 70.0) & (x <= 75.0)))
    assert not dragged_unseen(rest, rest + [0.0, 2.0, 0.0], shown, radius=15.0, excess=3.0).any()
