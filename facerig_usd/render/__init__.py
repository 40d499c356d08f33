"""Rendering (Part 4 of the talk): the realtime skin approximations in GLSL (:mod:`.realtime`, shaders in
``shaders/``) and their Mitsuba 3 reference (:mod:`.reference`), the image diffs between them (:mod:`.compare`),
and ``facerig render`` (:mod:`.stage_tool`)."""
from facerig_usd.render.mitsuba_setup import choose_variant, find_libllvm

__all__ = ["choose_variant", "find_libllvm"]
