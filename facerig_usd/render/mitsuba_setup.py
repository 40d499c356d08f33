"""Pick the Mitsuba 3 variant: ``llvm_ad_rgb`` when libLLVM is found, else ``scalar_rgb``.

Dr.Jit's LLVM backend loads libLLVM at run time from ``DRJIT_LIBLLVM_PATH``; Debian's ``libllvm19`` puts it at
``/usr/lib/<triplet>/libLLVM-19.so``. When the variable is unset we look there before falling back.
"""
from __future__ import annotations

import glob
import os

__all__ = ["choose_variant", "find_libllvm"]

_LIBLLVM_PATTERNS = ("/usr/lib/*-linux-gnu/libLLVM-19.so", "/usr/lib/*-linux-gnu/libLLVM.so.19*",
                     "/usr/lib/llvm-19/lib/libLLVM*.so*")


def find_libllvm() -> str | None:
    """The libLLVM that Dr.Jit should load: ``DRJIT_LIBLLVM_PATH`` if set and present, else Debian's."""
    configured = os.environ.get("DRJIT_LIBLLVM_PATH")
    if configured:
        return configured if os.path.exists(configured) else None
    for pattern in _LIBLLVM_PATTERNS:
        found = sorted(glob.glob(pattern))
        if found:
            return found[0]
    return None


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
