"""How many threads this process's numerical work may use: every core it may run on, unless a caller that runs
several such processes side by side (``facerig align --jobs``) gives each its share, so that they do not
oversubscribe the machine."""
from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor

__all__ = ["usable_cores", "threads", "limit_threads", "pool"]

_LIMIT: int | None = None
_POOL: ThreadPoolExecutor | None = None


def usable_cores() -> int:
    """The cores this process may run on (its affinity where the system says, else the machine's)."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


def threads() -> int:
    """Threads for one piece of work (a KD-tree query's ``workers``, :func:`pool`'s size)."""
    return _LIMIT or usable_cores()


def limit_threads(count: int) -> None:
    """Use ``count`` threads from now on, OpenCV's included."""
    global _LIMIT, _POOL
    import cv2

    _LIMIT = max(1, int(count))
    cv2.setNumThreads(_LIMIT)
    if _POOL is not None:
        _POOL.shutdown(wait=False)
        _POOL = None


def pool() -> ThreadPoolExecutor:
    """A shared pool of :func:`threads` threads, for numpy work in chunks (numpy lets go of the interpreter
    over large arrays)."""
    global _POOL
    if _POOL is None:
        _POOL = ThreadPoolExecutor(threads(), thread_name_prefix="facerig")
    return _POOL


def _forget_pool() -> None:
    global _POOL
    _POOL = None


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_forget_pool)  # a forked child has none of its parent's threads
