from __future__ import annotations

import numpy as np
import pytest

from facerig_usd.render import choose_variant, find_libllvm


@pytest.mark.parametrize("prefer_llvm", [False, True])
def test_mitsuba_renders_a_lit_sphere(prefer_llvm):
    variant = choose_variant(prefer_llvm=prefer_llvm)
    if prefer_llvm and find_libllvm():
        assert variant == "llvm_ad_rgb"
    import mitsuba as mi

    scene = mi.load_dict({
        "type": "scene",
        "integrator": {"type": "path", "max_depth": 3},
        "sensor": {"type": "perspective", "fov": 30, "to_world": mi.ScalarTransform4f().look_at(
            origin=[0, 0, 5], target=[0, 0, 0], up=[0, 1, 0]),
            "film": {"type": "hdrfilm", "width": 16, "height": 16}, "sampler": {"type": "independent",
                                                                                "sample_count": 8}},
        "sphere": {"type": "sphere", "bsdf": {"type": "diffuse"}},
        "light": {"type": "constant"},
    })
    image = np.asarray(mi.render(scene))
    assert image.shape == (16, 16, 3)
    centre, corner = image[8, 8].mean(), image[0, 0].mean()
    assert 0.3 < centre < 1.05  # a white diffuse sphere under unit environment light
    assert corner == pytest.approx(1.0, abs=0.05)  # the environment itself
