"""Dr.Jit's LLVM backend (Mitsuba 3's array compiler), shared by the reference render and the mocap solve.

Dr.Jit loads libLLVM at run time from ``DRJIT_LIBLLVM_PATH``; Debian's ``libllvm19`` puts it at
``/usr/lib/<triplet>/libLLVM-19.so``. When the variable is unset we look there, and where no libLLVM loads the
callers fall back (the render to Mitsuba's ``scalar_rgb``, the solve to numpy).
"""
from __future__ import annotations

import functools
import glob
import os

__all__ = ["find_libllvm", "llvm_available"]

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


@functools.cache
def llvm_available() -> bool:
    """Whether Dr.Jit's LLVM backend loads here (libLLVM found and initialised)."""
    libllvm = find_libllvm()
    if libllvm:
        os.environ.setdefault("DRJIT_LIBLLVM_PATH", libllvm)
    try:
        import drjit as dr

        return bool(dr.has_backend(dr.JitBackend.LLVM))
    except (ImportError, RuntimeError, AttributeError):
        return False
