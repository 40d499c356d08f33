"""The surface every exporter shares: its options, its report, and the checks before it writes.

An exporter is a module with ``NAME``, ``DESCRIPTION``, ``SUFFIX`` (what its output is called) and
``export(actor, out_path, options) -> ExportReport``, declared under the entry-point group
``facerig_usd.exporters`` (as OpenTimelineIO declares its adapters), so another package can add its own.
"""
from __future__ import annotations

import os
import shutil
from dataclasses import asdict, dataclass, field
from pathlib import Path

from facerig_usd.errors import FaceRigError

__all__ = ["ExportOptions", "ExportReport", "prepare_output", "replace_output", "temporary_beside", "NAME_MAX"]

NAME_MAX = 255
"""The longest file name most file systems take, in bytes."""


@dataclass
class ExportOptions:
    """What a user chooses for an export; every target reads the fields that concern it."""

    take: str | None = None
    """The solved take to export (default: the one bound to the skeleton, else the only one)."""
    all_takes: bool = False
    """usd/usdz/gltf: one file per take, named ``<stem>_<take><suffix>``."""
    animation: bool = True
    """False: export the rest pose and every bound blendshape, without a take (for an actor not yet solved)."""
    overwrite: bool = False
    """Replace an existing output."""
    ascii: bool = False
    """usd: write usda instead of usdc."""
    textures: bool = True
    """Include the neutral's maps as textures (False: geometry and animation only)."""
    interpolation: str = "LINEAR"
    """gltf: the weights' sampler interpolation, LINEAR or STEP."""
    sparse: bool = False
    """gltf: morph targets as sparse accessors (each with a bufferView) instead of dense ones."""


@dataclass
class ExportReport:
    """What an export wrote and measured; ``figures`` holds the target's own numbers."""

    target: str
    outputs: list[str] = field(default_factory=list)
    seconds: float = 0.0
    bytes: int = 0
    take: str | None = None
    frames: int = 0
    targets: int = 0
    notes: list[str] = field(default_factory=list)
    figures: dict = field(default_factory=dict)

    def as_dict(self) -> dict:
        return asdict(self)


def prepare_output(out: Path, overwrite: bool, what: str) -> Path:
    """Check that ``out`` may be written: its folder exists, its name fits, it is not there (or ``overwrite``)."""
    out = Path(out).absolute()
    if len(out.name.encode()) + 32 > NAME_MAX:     # room for the temporary's prefix and suffix
        raise FaceRigError(f"{out}: the file name is {len(out.name.encode())} bytes, too long for the file system "
                           f"with a temporary suffix ({NAME_MAX - 32} at most)")
    if not out.parent.is_dir():
        raise FaceRigError(f"{out.parent}: no such folder to write the {what} into")
    if (out.exists() or out.is_symlink()) and not overwrite:
        raise FaceRigError(f"{out}: exists already (pass --overwrite to replace it)")
    if out.is_dir() and not out.is_symlink() and overwrite and what != "engine package":
        raise FaceRigError(f"{out}: is a folder, not a file; not replacing it")
    return out


def temporary_beside(out: Path) -> Path:
    return out.parent / f".{out.name}.{os.getpid()}.facerig-tmp{''.join(out.suffixes[-1:])}"


def replace_output(tmp: Path, out: Path) -> None:
    """Move the finished ``tmp`` (file or folder) onto ``out``, so ``out`` is never half written."""
    if out.is_dir() and not out.is_symlink():
        old = out.parent / f".{out.name}.{os.getpid()}.facerig-old"
        os.replace(out, old)
        os.replace(tmp, out)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.replace(tmp, out)
