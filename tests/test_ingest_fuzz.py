"""Property: whatever a manifest or an OBJ file holds, ingest either writes a good actor (exit 0, or 1 with one
line per scan left out) or refuses with exactly one line and exit 2, having written nothing; never a traceback,
never a file outside the actor folder."""
from __future__ import annotations

import contextlib
import io
import json
import shutil
import tempfile
from pathlib import Path

from hypothesis import HealthCheck, given, settings, strategies as st
from pxr import Usd

from facerig_usd.cli import main
from facerig_usd.validators import validate_stage

JSON_VALUES = st.recursive(
    st.none() | st.booleans() | st.integers(-2**40, 2**40) | st.floats(allow_nan=False, allow_infinity=False)
    | st.sampled_from(["", "../x.obj", "/etc/passwd", "rig/base.obj", "scans/smile.obj", "mm", "neutral", "AU6",
                       "rig/markers.json", "mocap/take01.c3d", "a b", "é"]),
    lambda children: st.lists(children, max_size=3) | st.dictionaries(st.sampled_from(
        ["name", "mesh", "texture", "neutral", "fps", "x"]), children, max_size=3),
    max_leaves=6)

FUZZ = settings(max_examples=25, deadline=None, derandomize=True,
                suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])


def _paths(value, prefix=()):
    """Every place in a JSON value: (keys...) tuples."""
    yield prefix
    if isinstance(value, dict):
        for key, child in value.items():
            yield from _paths(child, prefix + (key,))
    elif isinstance(value, list):
        for index, child in enumerate(value):
            yield from _paths(child, prefix + (index,))


@contextlib.contextmanager
def _session_copy(small_session: Path):
    """A fresh work folder with a copy of the session in it: (work folder, session)."""
    with tempfile.TemporaryDirectory() as tmp:
        workdir = Path(tmp)
        shutil.copytree(small_session, workdir / "session")
        yield workdir, workdir / "session"


def _run_ingest(session: Path, workdir: Path) -> None:
    before = {p for p in workdir.rglob("*")}
    actor = workdir / "actor"
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        code = main(["ingest", str(session), "-o", str(actor), "-q"])
    lines = err.getvalue().splitlines()
    assert "Traceback" not in err.getvalue()
    assert all(line.startswith("facerig: error: ") for line in lines), lines
    assert code in (0, 1, 2), (code, lines)
    created = {p for p in workdir.rglob("*")} - before
    assert all(p == actor or actor in p.parents for p in created), sorted(created)[:3]
    if code == 2:
        assert len(lines) == 1, lines
        assert not actor.exists() or not any(actor.iterdir())
    else:
        assert (code == 0) == (not lines), lines
        stage = Usd.Stage.Open(str(actor / "actor.usda"))
        assert [f for f in validate_stage(stage, only_facerig=True) if f.severity == "error"] == []


@FUZZ
@given(data=st.data())
def test_mutated_manifests(small_session, data):
    with _session_copy(small_session) as (workdir, session):
        manifest = json.loads((session / "session.json").read_text())
        for _ in range(data.draw(st.integers(1, 3))):
            places = [p for p in _paths(manifest) if p]
            place = data.draw(st.sampled_from(places))
            parent = manifest
            for key in place[:-1]:
                parent = parent[key]
            if data.draw(st.booleans()) and isinstance(parent, dict):
                del parent[place[-1]]
            else:
                parent[place[-1]] = data.draw(JSON_VALUES)
        (session / "session.json").write_text(json.dumps(manifest))
        _run_ingest(session, workdir)


@FUZZ
@given(data=st.data())
def test_mutated_obj_files(small_session, data):
    with _session_copy(small_session) as (workdir, session):
        target = session / data.draw(st.sampled_from(["rig/base.obj", "scans/smile.obj", "scans/neutral.obj"]))
        lines = target.read_text().splitlines()
        for _ in range(data.draw(st.integers(1, 4))):
            if not lines:
                break
            index = data.draw(st.integers(0, len(lines) - 1))
            action = data.draw(st.sampled_from(["token", "delete", "insert", "truncate"]))
            if action == "token":
                tokens = lines[index].split() or [""]
                k = data.draw(st.integers(0, len(tokens) - 1))
                tokens[k] = data.draw(st.sampled_from(["0", "-1", "-99999", "nan", "inf", "1e400", "x", "1/2/3/4",
                                                       "//", "", "9999999", "2.5"]))
                lines[index] = data.draw(st.sampled_from([" ", "\t"])).join(tokens)
            elif action == "delete":
                del lines[index]
            elif action == "insert":
                lines.insert(index, data.draw(st.sampled_from(["f 1", "v 1 2", "vt", "f 1/1 2/2 3", "\x00", "f"])))
            else:
                lines = lines[:index]
        target.write_text("\n".join(lines) + "\n")
        _run_ingest(session, workdir)
