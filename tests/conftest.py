from __future__ import annotations

from pathlib import Path

import pytest

import facerig_usd  # noqa: F401  (registers the FaceRig schema before any stage is opened)

REPO = Path(__file__).resolve().parent.parent
ASSETS = Path(__file__).resolve().parent / "assets"
MINIMAL_ACTOR = REPO / "samples" / "minimal_actor"
ICT_DIR = REPO.parent / "shared" / "data" / "ict-facekit"


def flat_grid(n: int, size: float):
    """A flat n x n vertex grid of side ``size`` in the z = 0 plane (normal +z), its triangles, and UVs = xy / size."""
    import numpy as np

    u = np.linspace(0.0, 1.0, n)
    uv = np.stack(np.meshgrid(u, u), -1).reshape(-1, 2)
    points = np.column_stack([uv * size, np.zeros(len(uv))])
    i = np.arange(n - 1)
    a = (i[:, None] * n + i[None]).ravel()
    triangles = np.concatenate([np.stack([a, a + 1, a + n + 1], 1), np.stack([a, a + n + 1, a + n], 1)])
    return points, triangles, uv


@pytest.fixture
def minimal_actor_copy(tmp_path: Path) -> Path:
    import shutil

    target = tmp_path / "actor"
    shutil.copytree(MINIMAL_ACTOR, target)
    return target


@pytest.fixture(scope="session")
def small_session(tmp_path_factory) -> Path:
    """A small procedural capture session (2 scans of 3k triangles, 128-texel textures, one 20-frame take),
    plus each scan's true marker positions as a markers file (geometry-only scans need one)."""
    import json

    import numpy as np

    from facerig_usd.samples.make import make_session

    out = tmp_path_factory.mktemp("small") / "session"
    make_session(out, scans=2, scan_faces=3000, texture_size=128, frames=20)
    for name in ("neutral", "smile"):
        truth = np.load(out / "truth" / "scans" / f"{name}.npz", allow_pickle=False)
        markers = {str(n): [float(x) for x in p] for n, p in zip(truth["marker_names"], truth["markers_scan"])}
        (out / "truth" / f"{name}_markers.json").write_text(json.dumps(markers))
    return out


@pytest.fixture
def session_copy(small_session, tmp_path) -> Path:
    """A copy of the small session to break."""
    import shutil

    target = tmp_path / "session"
    shutil.copytree(small_session, target)
    return target


@pytest.fixture(scope="session")
def gl():
    """The headless OpenGL context the realtime renders need; skipped, saying why, where there is none."""
    from facerig_usd.errors import FaceRigError
    from facerig_usd.render.realtime import gl_context

    try:
        return gl_context()
    except FaceRigError as error:     # .ci/install installs Mesa's EGL; elsewhere say why
        pytest.skip(str(error))


BUILD_SETTINGS = ["maps.size=128", "maps.crop_size=64", "maps.ao_size=32", "maps.ao_rays=8", "compress.base_size=64",
                  "compress.diffuse_size=32", "compress.normal_size=16", "compress.mask_size=16", "render.width=48",
                  "render.height=48", "render.spp=4", "render.patch_size=48"]
"""Small maps, textures and renders: a build of the ``built`` session in about 45 s."""


def facerig_cli(*args: str, check: bool = True, env: dict | None = None):
    """``facerig ARGS`` in a subprocess (as a user runs it); AssertionError with its stderr when it fails."""
    import subprocess
    import sys

    done = subprocess.run([sys.executable, "-m", "facerig_usd.cli", *args], capture_output=True, text=True,
                          env=env, timeout=900)
    if check and done.returncode != 0:
        raise AssertionError(f"facerig {' '.join(args)} exited {done.returncode}:\n{done.stderr[-3000:]}")
    return done


def build_args(session: Path, actor: Path, *extra: str) -> list[str]:
    return ["build", str(session), "-o", str(actor), "--jobs", "1", "--export", "gltf", "-q",
            *[a for s in BUILD_SETTINGS for a in ("--set", s)], *extra]


@pytest.fixture(scope="session")
def built(tmp_path_factory) -> Path:
    """A 3-scan procedural session with one take, built once per run (the build's and the edit's tests share
    it): ``<folder>/session`` and ``<folder>/actor``. Copy it before changing it."""
    from facerig_usd.samples.make import make_session

    folder = tmp_path_factory.mktemp("build")
    make_session(folder / "session", scans=3, scan_faces=6000, texture_size=256, frames=24, seed=3)
    facerig_cli(*build_args(folder / "session", folder / "actor"))
    return folder


@pytest.fixture
def built_copy(built, tmp_path) -> Path:
    """The built session and actor, copied side by side (the actor records the session relative to itself)."""
    import shutil

    shutil.copytree(built / "session", tmp_path / "session")
    shutil.copytree(built / "actor", tmp_path / "actor")
    return tmp_path
