"""Exporters of an actor to DCCs and engines: ``usd`` (a flattened UsdSkel asset), ``usdz`` (ARKit package),
``gltf`` (glTF 2.0 binary) and ``engine`` (BC7 textures, weights, manifest and shader source).

Installed as ``facerig_usd.exporters``. Each exporter is a plain module (see :mod:`.base`) declared under the
entry-point group ``facerig_usd.exporters`` in its package's metadata, and found by name::

    from facerig_usd import exporters
    report = exporters.export("demo/actor", "gltf", "demo/head.glb")
"""
from __future__ import annotations

import time
from importlib.metadata import entry_points
from pathlib import Path
from types import ModuleType

from facerig_usd.errors import FaceRigError
from facerig_usd.exporters.base import ExportOptions, ExportReport

__all__ = ["ENTRY_POINT_GROUP", "ExportOptions", "ExportReport", "available", "load", "export"]

ENTRY_POINT_GROUP = "facerig_usd.exporters"
_REQUIRED = ("NAME", "DESCRIPTION", "SUFFIX", "export")


def available() -> dict[str, str]:
    """Every declared exporter's name and the module that implements it."""
    return {ep.name: ep.value for ep in sorted(entry_points(group=ENTRY_POINT_GROUP), key=lambda e: e.name)}


def load(name: str) -> ModuleType:
    """The exporter declared as ``name``; FaceRigError naming the known ones when there is none."""
    found = [ep for ep in entry_points(group=ENTRY_POINT_GROUP) if ep.name == name]
    if not found:
        raise FaceRigError(f"no exporter named '{name}' (known: {', '.join(available()) or 'none'}; a package "
                           f"adds one under the entry-point group '{ENTRY_POINT_GROUP}')")
    module = found[0].load()
    missing = [attr for attr in _REQUIRED if not hasattr(module, attr)]
    if missing:
        raise FaceRigError(f"exporter '{name}' ({found[0].value}) lacks {', '.join(missing)}")
    return module


def export(actor: Path | str, target: str, out: Path | str, options: ExportOptions | None = None) -> ExportReport:
    """Export ``actor`` (its folder or root layer) as ``target`` to ``out``."""
    module = load(target)
    started = time.perf_counter()
    report = module.export(Path(actor), Path(out), options or ExportOptions())
    report.seconds = time.perf_counter() - started
    return report
