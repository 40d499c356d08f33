"""The pipeline, declared once: its stages in order, the layers each writes, its parts, and what each part reads.

``STAGE_ORDER`` (the layers' strength order in the actor's root), the CLI's stage subcommands, ``facerig build``
and ``facerig status`` all read :data:`STAGES`. Whether a layer or part is current comes from the provenance
it records (:mod:`facerig_usd.stage`): the sha256 of each input named by :func:`part_inputs`, its parameters and
the package version. The inputs are narrow on purpose (the talk: "Fully non-destructive. Not an issue to rerun
the whole pipeline"): a scan's alignment and maps read that scan's prim in the ingest layer, its payload and its
texture, and the neutral's; a take's solve reads that take's prim, not the ingest layer whole. So one changed
scan redoes that scan and what depends on it, one changed take only its solve and the render, a new rig everything.

This module imports nothing of the stages at import time (``stage.py`` reads :data:`STAGE_ORDER` from it).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

__all__ = ["StageSpec", "STAGES", "STAGE_ORDER", "stage_spec", "part_inputs", "scan_records", "take_names",
           "BUILD_STAGES"]


@dataclass(frozen=True)
class StageSpec:
    """One stage of the pipeline."""

    name: str
    layers: tuple[str, ...]
    """The layers it writes, in strength order (``layers/<layer>.usda``)."""
    parts: str
    """``scans`` (a part per scan), ``takes`` (per take), or ``whole``."""
    settings: str | None
    """``module:Class`` of its settings dataclass, whose docstring and fields the CLI's help reads."""
    summary: str
    only_if: str | None = None
    """``eyes``, ``teeth``, ``no-regions`` or ``edited``: run only where the rig has eyes, teeth, no regions of its
    own, or where the actor holds a sculpted neutral (``facerig edit neutral``)."""
    package: str = ""
    """The package under ``facerig_usd/`` that holds it (default: its name)."""

    def __post_init__(self) -> None:
        if not self.package:
            object.__setattr__(self, "package", self.name)

    def settings_class(self) -> type | None:
        """Its settings dataclass, imported (None for a stage without settings)."""
        if self.settings is None:
            return None
        import importlib

        module, name = self.settings.split(":")
        return getattr(importlib.import_module(module), name)


STAGES: tuple[StageSpec, ...] = (
    StageSpec("ingest", ("ingest", "rig"), "scans", None,
              "read the capture session: each scan's payload, the rig, the takes", package="capture"),
    StageSpec("regions", ("regions",), "whole", None,
              "smooth regions from the marker sites (only where the rig brings none)", only_if="no-regions"),
    StageSpec("align", ("align", "shapes"), "scans", "facerig_usd.align.settings:AlignSettings",
              "fit the base mesh to every scan; the joint rig and blendshapes from them"),
    StageSpec("edit", ("edit",), "whole", "facerig_usd.edit.stage_tool:EditSettings",
              "every expression carried onto the sculpted neutral (facerig edit neutral)", only_if="edited"),
    StageSpec("maps", ("maps",), "scans", "facerig_usd.maps.bake:MapSettings",
              "each scan's diffuse, normal, AO, curvature and SH-AO maps in the rig's UVs"),
    StageSpec("compress", ("compress",), "whole", "facerig_usd.compress.stage_tool:CompressSettings",
              "regional PCA of the animated maps into BC7 textures, with the memory table"),
    StageSpec("eyes", ("eyes",), "whole", "facerig_usd.eyes.stage_tool:EyeSettings",
              "the eyeballs' AO per shape, compressed and driven by joints", only_if="eyes"),
    StageSpec("teeth", ("teeth",), "whole", "facerig_usd.teeth.stage_tool:TeethSettings",
              "the teeth's AO per shape and the jaw, driven by joints", only_if="teeth"),
    StageSpec("solve", ("regional", "solve"), "takes", "facerig_usd.solve.stage_tool:SolveSettings",
              "blendshape weights per region for every mocap take"),
    StageSpec("render", ("render",), "whole", "facerig_usd.render.stage_tool:RenderSettings",
              "the Mitsuba reference and the realtime approximations of one frame"),
)

STAGE_ORDER: tuple[str, ...] = tuple(layer for spec in STAGES for layer in spec.layers)
"""Every layer in strength order (a later one is stronger, so it may refine what an earlier one wrote)."""

BUILD_STAGES: tuple[str, ...] = tuple(spec.name for spec in STAGES) + ("validate", "export", "report")
"""What ``facerig build`` runs, in order: the stages, then the validation, the exports and the report page (which
write no layer)."""


def stage_spec(name: str) -> StageSpec:
    for spec in STAGES:
        if spec.name == name:
            return spec
    from facerig_usd.errors import FaceRigError

    raise FaceRigError(f"unknown stage '{name}' (the stages: {', '.join(BUILD_STAGES)})")


def scan_records(actor_dir: Path | str) -> dict[str, tuple[bool, Path | None]]:
    """Each ingested scan's name, whether it is the neutral, and its source texture (None without one), read from
    the ingest layer as it is on disk."""
    from facerig_usd.actor import CAPTURE
    from facerig_usd.stage import read_layer_fresh

    path = Path(actor_dir) / "layers" / "ingest.usda"
    layer = read_layer_fresh(path)
    capture = layer.GetPrimAtPath(CAPTURE) if layer is not None else None
    out = {}
    for prim in capture.nameChildren if capture else []:
        neutral = prim.attributes.get("faceRig:scan:isNeutral")
        texture = prim.attributes.get("faceRig:scan:sourceTexture")
        texture_path = None
        if texture is not None and texture.default and texture.default.path:
            texture_path = (path.parent / texture.default.path).resolve()
        out[prim.name] = (bool(neutral.default) if neutral is not None else False, texture_path)
    return out


def take_names(actor_dir: Path | str) -> list[str]:
    """The ingested mocap takes' names, from the ingest layer as it is on disk."""
    from facerig_usd.actor import MOCAP
    from facerig_usd.stage import read_layer_fresh

    layer = read_layer_fresh(Path(actor_dir) / "layers" / "ingest.usda")
    mocap = layer.GetPrimAtPath(MOCAP) if layer is not None else None
    return [prim.name for prim in mocap.nameChildren] if mocap else []


def part_inputs(actor_dir: Path | str, layer: str, part: str | None = None) -> dict[str, Path]:
    """What the layer ``layer`` (its ``part``, for a per-scan or per-take layer) is made from: names (paths
    relative to the actor, or ``<layer>#<prim path>`` for one prim's specs) mapped to the files, for the
    provenance its writer records and for ``facerig status``."""
    import os

    from facerig_usd.actor import CAPTURE, MOCAP
    from facerig_usd.stage import ACTOR_PRIM, FIXES_FOLDER, ROOT_LAYER, SPEC_MARK, fix_paths, read_layer_fresh

    actor_dir = Path(actor_dir).resolve()
    ingest = actor_dir / "layers" / "ingest.usda"
    scans = scan_records(actor_dir)
    neutral = next((name for name, (is_neutral, _) in scans.items() if is_neutral), None)
    inputs: dict[str, Path] = {f"{ROOT_LAYER}{SPEC_MARK}{ACTOR_PRIM}": actor_dir / ROOT_LAYER}

    def add(relative: str) -> None:
        if (actor_dir / relative).is_file():
            inputs[relative] = actor_dir / relative

    def add_scan(name: str | None) -> None:
        if name not in scans:
            return
        inputs[f"layers/ingest.usda{SPEC_MARK}{CAPTURE}/{name}"] = ingest
        add(f"scans/{name}.usdc")
        texture = scans[name][1]
        if texture is not None and texture.is_file():
            inputs[os.path.relpath(texture, actor_dir).replace(os.sep, "/")] = texture

    def add_stage_layers(before: str) -> None:
        """Every layer before ``before`` and the parts each index composes, but the ingest layer, whose scans
        and takes are added one by one."""
        for name in STAGE_ORDER[:STAGE_ORDER.index(before)]:
            if name == "ingest":
                continue
            add(f"layers/{name}.usda")
            folder = actor_dir / "layers" / name
            if folder.is_dir():
                for child in sorted(folder.glob("*.usda")):
                    add(f"layers/{name}/{child.name}")
        if STAGE_ORDER.index(before) > STAGE_ORDER.index("edit"):
            # what reads the shapes reads them as the artists' fixes leave them: their opinions (not what the
            # fix records of the shapes under it, which --stamp rewrites)
            for path in fix_paths(actor_dir):
                layer = read_layer_fresh(path)
                if layer is not None and layer.GetPrimAtPath(ACTOR_PRIM):
                    inputs[f"{FIXES_FOLDER}/{path.name}{SPEC_MARK}{ACTOR_PRIM}"] = path

    add("layers/rig.usda")
    if layer == "regions":
        return inputs
    add("layers/regions.usda")
    if layer == "align":
        add_scan(part)
        if part != neutral:
            add_scan(neutral)
            add(f"layers/align/{neutral}.usda")
    elif layer == "edit":
        add("layers/shapes.usda")
        add("edits/neutral.usdc")
    elif layer == "maps":
        add_scan(part)
        add(f"layers/align/{part}.usda")
        if part != neutral:
            add(f"layers/maps/{neutral}.usda")
    else:
        add_stage_layers(layer)
        for name in scans:
            add_scan(name)
        if layer == "solve" and part is not None and part in take_names(actor_dir):
            inputs[f"layers/ingest.usda{SPEC_MARK}{MOCAP}/{part}"] = ingest
        elif layer == "render":
            add("layers/ingest.usda")
    return inputs
