"""Rendering: the realtime skin approximation and its Mitsuba 3 reference (Part 4 of the talk)."""
from facerig_usd.render.mitsuba_setup import choose_variant, find_libllvm

__all__ = ["choose_variant", "find_libllvm"]
