"""The one exception type that tools raise for bad input; the CLI prints it as a single line."""
from __future__ import annotations

__all__ = ["FaceRigError"]


class FaceRigError(Exception):
    """Bad input or a failed stage, with a message that names the file, prim or frame and what is wrong."""
