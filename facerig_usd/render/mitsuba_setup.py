"""Pick the Mitsuba 3 variant: ``llvm_ad_rgb`` when libLLVM is found (:mod:`facerig_usd.jit`), else
``scalar_rgb``."""
from __future__ import annotations

import os

from facerig_usd.jit import find_libllvm

__all__ = ["choose_variant", "find_libllvm"]


def choose_variant(prefer_llvm: bool = True) -> str:
    """Set a Mitsuba variant and return its name; ``llvm_ad_rgb`` only when its libLLVM loads."""
    import mitsuba as mi

    libllvm = find_libllvm() if prefer_llvm else None
    if libllvm:
        os.environ.setdefault("DRJIT_LIBLLVM_PATH", libllvm)
        try:
            mi.set_variant("llvm_ad_rgb")
            return "llvm_ad_rgb"
        except (ImportError, AttributeError, RuntimeError):
            pass
    mi.set_variant("scalar_rgb")
    return "scalar_rgb"
