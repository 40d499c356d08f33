from __future__ import annotations

from pathlib import Path

import pytest

import facerig_usd  # noqa: F401  (registers the FaceRig schema before any stage is opened)

REPO = Path(__file__).resolve().parent.parent
ASSETS = Path(__file__).resolve().parent / "assets"
MINIMAL_ACTOR = REPO / "samples" / "minimal_actor"
ICT_DIR = REPO.parent / "shared" / "data" / "ict-facekit"


@pytest.fixture
def minimal_actor_copy(tmp_path: Path) -> Path:
    import shutil

    target = tmp_path / "actor"
    shutil.copytree(MINIMAL_ACTOR, target)
    return target
