from __future__ import annotations

import importlib.util

import numpy as np
import OpenImageIO as oiio

from conftest import MINIMAL_ACTOR, REPO


def _builder():
    spec = importlib.util.spec_from_file_location("build_minimal_actor", REPO / "samples" / "build_minimal_actor.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_committed_minimal_actor_matches_its_builder(tmp_path):
    rebuilt = tmp_path / "minimal_actor"
    _builder().build(rebuilt)
    committed = sorted(p.relative_to(MINIMAL_ACTOR) for p in MINIMAL_ACTOR.rglob("*") if p.is_file())
    assert committed == sorted(p.relative_to(rebuilt) for p in rebuilt.rglob("*") if p.is_file())
    for relative in committed:
        if relative.suffix == ".usda":
            assert (rebuilt / relative).read_text() == (MINIMAL_ACTOR / relative).read_text(), relative
        else:
            a = oiio.ImageBuf(str(rebuilt / relative)).get_pixels(oiio.UINT8)
            b = oiio.ImageBuf(str(MINIMAL_ACTOR / relative)).get_pixels(oiio.UINT8)
            assert np.array_equal(a, b), relative
