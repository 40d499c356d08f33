"""``facerig build`` and ``facerig status``: the whole pipeline as one command that redoes only what changed.

The stages and what each part reads are declared in :mod:`facerig_usd.pipeline`; here they are run in order.
Before a stage runs, each of its parts (a scan's alignment, a take's solve) is compared with the provenance its
layer records (:func:`part_states`): the sha256 of its inputs, its settings and the package version. Only the
parts that are not current run; a scan that fails in one stage is named in the summary and the others finish.
Every layer is written atomically (:mod:`facerig_usd.stage`), so a build killed at any point leaves each layer
either as it was or as it is made; a rerun makes the rest. The other scans get the neutral as they would read it
from disk (its maps are made before theirs, and its alignment reaches them rounded as the align layer stores it),
so a resumed build makes exactly what an uninterrupted one does.
The build holds the actor's lock from start to end, so a second build of the same actor is refused with the
holder's pid.
"""
from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import os
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from facerig_usd import __version__
from facerig_usd.errors import FaceRigError
from facerig_usd.pipeline import BUILD_STAGES, STAGES, StageSpec, part_inputs, scan_records, take_names
from facerig_usd.progress import Progress, quiet

__all__ = ["BuildOptions", "PartState", "StageResult", "BuildReport", "build", "status", "part_states",
           "BUILD_LOG", "BUILD_RECORD", "DEFAULT_EXPORTS"]

BUILD_LOG = "build.log"
BUILD_RECORD = "build.json"
"""Beside the root: the last build's summary, as data (what ``facerig info`` shows again)."""
DEFAULT_EXPORTS = ("usd", "gltf")
EXPORT_FILES = {"usd": "head.usdc", "usdz": "head.usdz", "gltf": "head.glb", "engine": "engine"}


@dataclass(frozen=True)
class BuildOptions:
    """What ``facerig build`` runs and how."""

    from_stage: str | None = None
    """The first stage to run (the earlier ones are taken as they are on disk)."""
    until: str | None = None
    """The last stage to run."""
    scans: tuple[str, ...] = ()
    """Only these scans' parts (empty: every scan)."""
    takes: tuple[str, ...] = ()
    """Only these takes' solves (empty: every take)."""
    jobs: int | None = 1
    """Scans aligned at once, each in a process of its own (None: as many as cores and memory allow)."""
    force: tuple[str, ...] = ()
    """Stages whose parts are all redone, current or not."""
    exports: tuple[str, ...] = DEFAULT_EXPORTS
    """Export targets written to ``exports/`` in the actor (``facerig export --list``)."""
    settings: dict = field(default_factory=dict)
    """Per stage name, its settings dataclass instance (default: the stage's defaults)."""
    scheduler: str | None = None
    """A dask.distributed scheduler (``tcp://HOST:PORT``) to make the scans' parts on (:mod:`facerig_usd.farm`)."""
    dask_local: int | None = None
    """Start a local dask cluster of this many worker processes for the scans' parts."""

    def __post_init__(self) -> None:
        for name in (self.from_stage, self.until, *self.force):
            if name is not None and name not in BUILD_STAGES:
                raise FaceRigError(f"unknown stage '{name}' (the stages: {', '.join(BUILD_STAGES)})")
        if self.from_stage and self.until and BUILD_STAGES.index(self.from_stage) > BUILD_STAGES.index(self.until):
            raise FaceRigError(f"--from {self.from_stage} comes after --until {self.until}")
        if self.jobs is not None and self.jobs < 1:
            raise FaceRigError(f"--jobs {self.jobs}: give 1 or more")
        if self.scheduler and self.dask_local:
            raise FaceRigError("give --scheduler or --dask-local, not both")
        if self.dask_local is not None and self.dask_local < 1:
            raise FaceRigError(f"--dask-local {self.dask_local}: give 1 or more workers")

    def runs(self, stage: str) -> bool:
        first = BUILD_STAGES.index(self.from_stage) if self.from_stage else 0
        last = BUILD_STAGES.index(self.until) if self.until else len(BUILD_STAGES) - 1
        return first <= BUILD_STAGES.index(stage) <= last


@dataclass
class PartState:
    """Whether one layer (or part of one) is current, and why not."""

    stage: str
    layer: str
    part: str | None
    current: bool
    why: str = ""
    inputs: tuple[str, ...] = ()
    """The names of what it is made from (:func:`facerig_usd.pipeline.part_inputs`), where they were looked at."""

    @property
    def path(self) -> str:
        return f"layers/{self.layer}/{self.part}.usda" if self.part else f"layers/{self.layer}.usda"

    def as_dict(self) -> dict:
        return {"stage": self.stage, "layer": self.path, "part": self.part, "current": self.current, "why": self.why}


@dataclass
class StageResult:
    """What one stage of a build did: the same for every stage."""

    stage: str
    ran: list[str] = field(default_factory=list)
    """The parts made (scan or take names; the stage's name for a whole stage)."""
    skipped: list[str] = field(default_factory=list)
    """The parts that were current."""
    problems: list[str] = field(default_factory=list)
    figures: dict = field(default_factory=dict)
    seconds: float = 0.0
    peak_gb: float = 0.0
    note: str = ""

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


@dataclass
class BuildReport:
    actor: Path
    stages: list[StageResult]
    seconds: float
    peak_gb: float

    @property
    def problems(self) -> list[str]:
        return [problem for stage in self.stages for problem in stage.problems]

    def as_dict(self) -> dict:
        return {"actor": str(self.actor), "version": __version__, "seconds": self.seconds, "peak_gb": self.peak_gb,
                "problems": self.problems, "stages": [s.as_dict() for s in self.stages]}

    def table(self) -> str:
        rows = [("stage", "seconds", "peak GB", "made", "current", "figures")]
        for s in self.stages:
            figures = ", ".join(f"{k} {_short(v)}" for k, v in s.figures.items())
            rows.append((s.stage, f"{s.seconds:.1f}", f"{s.peak_gb:.2f}", str(len(s.ran)), str(len(s.skipped)),
                         (s.note + "; " if s.note and figures else s.note) + figures))
        widths = [max(len(r[i]) for r in rows) for i in range(5)]
        lines = ["  ".join(c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(r[:5], widths)))
                 + "  " + r[5] for r in rows]
        lines.append(f"{'total':<{widths[0]}}  {self.seconds:>{widths[1]}.1f}  {self.peak_gb:>{widths[2]}.2f}")
        return "\n".join(lines)


def _short(value) -> str:
    return f"{value:.4g}" if isinstance(value, float) else str(value)


# -- what is current -------------------------------------------------------------------------------------------


def _normalised(value):
    return json.loads(json.dumps(value, sort_keys=True, default=str))


def _settings_of(options: BuildOptions, spec: StageSpec):
    if spec.name in options.settings:
        return options.settings[spec.name]
    kind = spec.settings_class()
    return kind() if kind is not None else None


def _difference(recorded, expected, prefix: str = "") -> str | None:
    """The first setting that differs, as ``name was A, now B``; None when equal."""
    if isinstance(recorded, dict) and isinstance(expected, dict):
        for key in sorted(set(recorded) | set(expected)):
            found = _difference(recorded.get(key), expected.get(key), f"{prefix}{key}.")
            if found:
                return found
        return None
    if recorded != expected:
        return f"{prefix[:-1] or 'setting'} was {recorded!r}, now {expected!r}"
    return None


def layer_state(actor_dir: Path, stage: str, layer: str, part: str | None, expected: dict | None) -> PartState:
    """Whether ``layers/<layer>[/<part>].usda`` was made by this version from these ``expected`` parameters (each
    key compared; None: not compared) and from :func:`part_inputs` as they are now."""
    from facerig_usd.stage import input_sha256, is_composed, layer_provenance, stage_layer_path

    state = PartState(stage, layer, part, False)
    path = stage_layer_path(actor_dir, layer, part)
    if not path.is_file():
        state.why = "not made yet"
        return state
    recorded = layer_provenance(path)
    if recorded is None:
        state.why = "no provenance (not written by a stage tool)"
        return state
    if recorded.get("version") != __version__:
        state.why = f"made by facerig-usd {recorded.get('version')}, this is {__version__}"
        return state
    if not is_composed(actor_dir, layer, part):
        state.why = "written but not composed by the actor (a writer killed in between)"
        return state
    inputs = part_inputs(actor_dir, layer, part)
    state.inputs = tuple(inputs)
    now = {name: input_sha256(actor_dir, name, file) for name, file in inputs.items()}
    was = recorded["inputs"]
    changed = sorted(n for n in now if n in was and now[n] != was[n])
    new = sorted(n for n in now if n not in was)
    gone = sorted(n for n in was if n not in now)
    if changed or new or gone:
        reasons = ([f"{_names(changed)} changed"] if changed else []) + \
                  ([f"{_names(new)} new"] if new else []) + ([f"{_names(gone)} gone"] if gone else [])
        state.why = "; ".join(reasons)
        return state
    for key, value in (expected or {}).items():
        found = _difference(recorded["parameters"].get(key), _normalised(value), f"{key}.")
        if found:
            state.why = found
            return state
    state.current = True
    return state


def _names(names: list[str]) -> str:
    return ", ".join(names[:3]) + (f" and {len(names) - 3} more" if len(names) > 3 else "")


def _rig_has(actor_dir: Path, what: str) -> bool:
    from facerig_usd.actor import RIG_EYES, RIG_MESH, RIG_TEETH
    from facerig_usd.stage import read_layer_fresh

    rig = read_layer_fresh(actor_dir / "layers" / "rig.usda")
    if rig is None:
        return False
    if what == "eyes":
        return bool(rig.GetPrimAtPath(RIG_EYES))
    if what == "teeth":
        return bool(rig.GetPrimAtPath(RIG_TEETH))
    head = rig.GetPrimAtPath(RIG_MESH)
    schemas = head.GetInfo("apiSchemas") if head else None
    items = list(schemas.GetAddedOrExplicitItems()) if schemas is not None else []
    return any(str(item).startswith("FaceRigRegionAPI:") for item in items)


def applies(actor_dir: Path, spec: StageSpec) -> bool:
    """Whether the stage runs for this actor at all (eyes and teeth where the rig has them, regions where the rig
    brings none)."""
    if spec.only_if is None:
        return True
    if spec.only_if == "edited":
        from facerig_usd.stage import EDIT_SCULPT

        return (actor_dir / EDIT_SCULPT).is_file()
    if spec.only_if == "no-regions":
        return not _rig_has(actor_dir, "regions") or (actor_dir / "layers" / "regions.usda").is_file()
    return _rig_has(actor_dir, spec.only_if)


def _ingest_state(actor_dir: Path, session: Path | None) -> tuple[PartState, set[str]]:
    """Whether the ingest is current, and if not, the inputs (names as :func:`part_inputs` gives them) that an
    ingest would change: one scan's payload and prim, one take's prim, the rig; ``*`` for all of them."""
    from facerig_usd.actor import CAPTURE, MOCAP
    from facerig_usd.capture.ingest import payload_sources
    from facerig_usd.capture.manifest import read_manifest
    from facerig_usd.stage import SPEC_MARK, layer_provenance, source_digests

    state = PartState("ingest", "ingest", None, False)
    path = actor_dir / "layers" / "ingest.usda"
    recorded = layer_provenance(path) if path.is_file() else None
    if recorded is None:
        state.why = "not made yet"
        return state, {"*"}
    if recorded.get("version") != __version__:
        state.why = f"made by facerig-usd {recorded.get('version')}, this is {__version__}"
        return state, {"*"}
    parameters = recorded["parameters"]
    manifest = Path(session).resolve() if session is not None else (actor_dir / parameters.get("session", "")).resolve()
    if manifest.is_dir():
        manifest = manifest / "session.json"
    if os.path.relpath(manifest, actor_dir).replace(os.sep, "/") != parameters.get("session"):
        state.why = f"ingested from another session ({parameters.get('session')})"
        return state, {"*"}
    if not manifest.is_file():
        state.why = f"its session {manifest} is not there"
        return state, {"*"}
    session_data = read_manifest(manifest)
    now = source_digests(actor_dir, session_data.files())
    was = parameters.get("sources", {})
    changed = sorted(n for n in set(now) | set(was) if now.get(n) != was.get(n))
    if not changed:
        state.current = (actor_dir / "layers" / "rig.usda").is_file()
        state.why = "" if state.current else "no rig layer"
        return state, set() if state.current else {"*"}
    state.why = f"{_names(changed)} changed in the session"
    affected = {"layers/ingest.usda"}
    digests = source_digests(actor_dir, session_data.rig_files())
    rig = layer_provenance(actor_dir / "layers" / "rig.usda") or {"parameters": {}}
    if rig["parameters"].get("sources") != digests:
        affected.add("layers/rig.usda")
    for scan in session_data.scans:
        payload = layer_provenance(actor_dir / "scans" / f"{scan.name}.usdc") or {"parameters": {}}
        sources = payload_sources(actor_dir, session_data, scan, digests)
        if payload["parameters"].get("sources") != sources:
            affected |= {f"scans/{scan.name}.usdc", f"layers/ingest.usda{SPEC_MARK}{CAPTURE}/{scan.name}"}
    manifest_changed = os.path.relpath(manifest, actor_dir).replace(os.sep, "/") in changed
    for take in session_data.takes:
        if manifest_changed or os.path.relpath(Path(take.c3d).resolve(), actor_dir).replace(os.sep, "/") in changed:
            affected.add(f"layers/ingest.usda{SPEC_MARK}{MOCAP}/{take.name}")
    return state, affected


def _expected(actor_dir: Path, spec: StageSpec, settings, layer: str, part: str | None) -> dict | None:
    """The parameters the stage records for this layer, as far as the build's settings decide them."""
    if layer in ("align", "shapes"):
        from facerig_usd.actor import read_rig
        from facerig_usd.align.stage_tool import effective_settings
        from facerig_usd.stage import open_actor

        stage = open_actor(actor_dir, load_payloads=False)
        return {"settings": effective_settings(stage, read_rig(stage), settings).as_dict()}
    if layer == "regions":
        from facerig_usd.regions.partition import DEFAULT_REGION_COUNT

        return {"count": DEFAULT_REGION_COUNT}
    if layer == "regional":
        from facerig_usd.align.shapes import SHAPE_OFFSET_EPSILON

        return {"epsilon": SHAPE_OFFSET_EPSILON}
    if layer == "solve":
        return {**dataclasses.asdict(settings), "take": part}
    if layer == "render":
        return {"settings": dataclasses.asdict(settings)}
    return {"settings": settings.as_dict()} if settings is not None else None


def part_states(actor_dir: Path | str, stage: str, options: BuildOptions | None = None,
                session: Path | None = None) -> list[PartState]:
    """Every layer and part the stage ``stage`` would write for this actor now, each current or not and why."""
    actor_dir = Path(actor_dir).resolve()
    options = options or BuildOptions()
    spec = next(s for s in STAGES if s.name == stage)
    if stage == "ingest":
        return [_ingest_state(actor_dir, session)[0]]
    if not (actor_dir / "layers" / "ingest.usda").is_file() or not applies(actor_dir, spec):
        return []
    settings = _settings_of(options, spec)
    states = []
    cache: dict = {}
    for layer in spec.layers:
        if layer in ("align", "maps"):
            parts = list(scan_records(actor_dir))
        elif layer == "solve":
            parts = take_names(actor_dir)
        elif layer == "render":
            from facerig_usd.render.stage_tool import PATCH, frame_name

            parts = [frame_name(settings.frame)] + ([PATCH] if settings.patch else [])
        else:
            parts = [None]
        for part in parts:
            key = layer if layer != "shapes" else "align"
            if key not in cache or layer == "solve":
                cache[key] = _expected(actor_dir, spec, settings, layer, part)
            states.append(layer_state(actor_dir, stage, layer, part, cache[key]))
    return states


def recorded_options(actor_dir: Path | str) -> BuildOptions:
    """The options of the actor's last build, as far as they decide what is current (its stages' settings)."""
    settings = {}
    for name, fields in _previous(Path(actor_dir)).get("settings", {}).items():
        spec = next((s for s in STAGES if s.name == name), None)
        kind = spec.settings_class() if spec is not None else None
        if kind is None:
            continue
        try:
            settings[name] = kind(**{k: tuple(v) if isinstance(v, list) else v for k, v in fields.items()})
        except (TypeError, ValueError):
            continue   # a field renamed since: the defaults
    return BuildOptions(settings=settings)


def status(actor_dir: Path | str, options: BuildOptions | None = None) -> list[PartState]:
    """Every stage's layers and parts, current or stale and why, as a build with ``options`` (default: the
    settings of the actor's last build) would find them; a part whose input is stale is stale too. Reads the
    provenance and the inputs' hashes; runs nothing."""
    actor_dir = Path(actor_dir).resolve()
    from facerig_usd.stage import ROOT_LAYER

    if not (actor_dir / ROOT_LAYER).is_file():
        raise FaceRigError(f"{actor_dir / ROOT_LAYER}: no such file (not an actor; make one with facerig build)")
    options = options or recorded_options(actor_dir)
    ingest, waiting = _ingest_state(actor_dir, None)
    found: list[PartState] = [ingest]
    for spec in STAGES[1:]:
        for state in part_states(actor_dir, spec.name, options):
            if state.current:
                behind = sorted(set(state.inputs) & waiting) or (["the ingest"] if "*" in waiting else [])
                if behind:
                    state.current = False
                    state.why = f"after {_names(behind)}, {'which is' if len(behind) == 1 else 'which are'} stale"
            if not state.current:
                waiting.add(state.path)
            found.append(state)
    return found


# -- running ---------------------------------------------------------------------------------------------------


class _PeakMemory:
    """The largest resident memory of this process and its children (the align workers) while a block runs,
    sampled from /proc every 0.2 s."""

    def __init__(self) -> None:
        self.peak = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._page = os.sysconf("SC_PAGE_SIZE") if hasattr(os, "sysconf") else 4096

    def _rss(self, pid: int) -> int:
        try:
            with open(f"/proc/{pid}/statm") as handle:
                total = int(handle.read().split()[1]) * self._page
            for task in os.listdir(f"/proc/{pid}/task"):
                with open(f"/proc/{pid}/task/{task}/children") as handle:
                    total += sum(self._rss(int(child)) for child in handle.read().split())
            return total
        except (OSError, ValueError):
            return 0

    def _run(self) -> None:
        while not self._stop.is_set():
            self.peak = max(self.peak, self._rss(os.getpid()))
            self._stop.wait(0.2)

    def __enter__(self) -> _PeakMemory:
        self.peak = self._rss(os.getpid())
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join()
        self.peak = max(self.peak, self._rss(os.getpid()))

    @property
    def gb(self) -> float:
        return self.peak / 2 ** 30


@dataclass
class _Context:
    session: Path
    actor: Path
    options: BuildOptions
    progress: Progress
    changed: bool = False
    """Whether a stage of this build wrote anything (validation and exports then run again)."""
    client: object | None = None
    """The dask client the scans' parts after the neutral go to; None: made here."""


def _stale(states: list[PartState], wanted: tuple[str, ...], force: bool) -> tuple[list[PartState], list[str]]:
    """The parts to make (the stale ones, or all when forced, among ``wanted``) and those left as they are."""
    run, skip = [], []
    for state in states:
        if wanted and state.part is not None and state.part not in wanted:
            skip.append(state.part or state.layer)
        elif force or not state.current:
            run.append(state)
        else:
            skip.append(state.part or state.layer)
    return run, skip


def _run_ingest(ctx: _Context, result: StageResult) -> None:
    from facerig_usd.capture.ingest import ingest

    state, _ = _ingest_state(ctx.actor, ctx.session)
    if state.current and "ingest" not in ctx.options.force:
        result.skipped.append("session")
        return
    result.note = state.why
    outcome = ingest(ctx.session, ctx.actor, overwrite=True, progress=ctx.progress)
    ctx.changed = True
    result.ran = sorted(set(outcome.scans) - set(outcome.current))
    result.skipped = sorted(outcome.current)
    result.problems += outcome.problems
    result.figures = {"scans": len(outcome.scans), "takes": len(outcome.takes)}
    if outcome.removed:
        result.note += f"{'; ' if result.note else ''}{len(outcome.removed)} stale layers removed"


def _farm_or_here(ctx: _Context, stage: str, names: list[str], here: Callable, summaries: list) -> tuple:
    if ctx.client is None or len(names) == 1 and names[0] == _neutral(ctx):
        return here(names)
    from facerig_usd.farm import run_parts

    made, problems, part_summaries = run_parts(ctx.client, ctx.actor, stage, names,
                                               ctx.options.settings.get(stage), ctx.progress)
    summaries += [s for s in part_summaries if s]
    return made, problems


def _neutral(ctx: _Context) -> str | None:
    return next((n for n, (is_neutral, _) in scan_records(ctx.actor).items() if is_neutral), None)


def _per_scan(ctx: _Context, result: StageResult, stage: str, layer: str,
              make: Callable[[list[str]], tuple[list[str], list[str]]], together: bool = False) -> None:
    """Run ``make`` on the stale scans of ``layer``: the neutral first and alone, here, then the others (on the
    farm, when there is one), whose currency is looked at again once the neutral is made (they read it).
    ``together``: a stale neutral and every other scan in one call (its workers start while it makes the
    neutral), for a stage that gives the others the neutral as they would read it from disk."""
    force = stage in ctx.options.force
    neutral = _neutral(ctx)
    scan_states = [s for s in part_states(ctx.actor, stage, ctx.options) if s.layer == layer]
    run, skipped = _stale([s for s in scan_states if s.part == neutral], ctx.options.scans, force)
    if run and together and ctx.client is None:
        names = [s.part for s in scan_states if s.part == neutral or not ctx.options.scans
                 or s.part in ctx.options.scans]
        made, problems = make(names)
        result.problems += problems
        result.ran += made
        result.skipped += [s.part for s in scan_states if s.part not in names]
        return
    if run:
        made, problems = make([neutral])
        result.problems += problems
        result.ran += made
        if neutral not in made:
            result.problems.append(f"{stage}: the neutral '{neutral}' failed, so no other scan was made")
            return
    result.skipped += skipped
    others = [s for s in part_states(ctx.actor, stage, ctx.options) if s.layer == layer and s.part != neutral]
    run, skipped = _stale(others, ctx.options.scans, force)
    result.skipped += skipped
    if run:
        made, problems = make([s.part for s in run])
        result.problems += problems
        result.ran += made


def _run_align(ctx: _Context, result: StageResult) -> None:
    from facerig_usd.align.stage_tool import align_actor, rewrite_shapes

    summaries: list[dict] = []

    def make(names: list[str]) -> tuple[list[str], list[str]]:
        from facerig_usd.align.stage_tool import alignment_summary

        results, problems = align_actor(ctx.actor, scans=names, settings=ctx.options.settings.get("align"),
                                        jobs=ctx.options.jobs, progress=ctx.progress)
        summaries.extend(alignment_summary(r) for r in results.values())
        return list(results), problems

    _per_scan(ctx, result, "align", "align", lambda names: _farm_or_here(ctx, "align", names, make, summaries),
              together=True)
    shapes = [s for s in part_states(ctx.actor, "align", ctx.options) if s.layer == "shapes"]
    neutral_aligned = (ctx.actor / "layers" / "align" / f"{_neutral(ctx)}.usda").is_file()
    if shapes and not shapes[0].current and neutral_aligned:   # align_actor writes it, but not after a farm's parts
        rewrite_shapes(ctx.actor)
        result.ran.append("shapes")
    if summaries:
        distances = [s["distance_to_scan_mean_mm"] for s in summaries if s["distance_to_scan_mean_mm"] is not None]
        result.figures = {"worst scan's mean distance mm": max(distances) if distances else float("nan"),
                          "labels refused": sum(s["refused_labels"] for s in summaries)}
        warnings = sum(len(s["warnings"]) for s in summaries)
        if warnings:
            result.figures["warnings"] = warnings


def _run_maps(ctx: _Context, result: StageResult) -> None:
    from facerig_usd.maps.stage_tool import make_maps

    coverage: list[float] = []

    def make(names: list[str]) -> tuple[list[str], list[str]]:
        results, problems = make_maps(ctx.actor, scans=names, settings=ctx.options.settings.get("maps"),
                                      progress=ctx.progress)
        coverage.extend(stats["coverage"] for stats in results.values())
        return list(results), problems

    summaries: list[dict] = []
    _per_scan(ctx, result, "maps", "maps", lambda names: _farm_or_here(ctx, "maps", names, make, summaries))
    coverage.extend(s["coverage"] for s in summaries)
    if coverage:
        result.figures = {"least coverage": min(coverage)}


def _whole(ctx: _Context, result: StageResult, stage: str, make: Callable[[], dict]) -> None:
    states = part_states(ctx.actor, stage, ctx.options)
    if not states:
        result.note = "no edit of the neutral" if stage == "edit" else "not for this rig"
        return
    run, skipped = _stale(states, (), stage in ctx.options.force)
    result.skipped += skipped
    if run:
        result.figures = make() or {}
        result.ran += [s.part or s.layer for s in run]


def _run_edit(ctx: _Context, result: StageResult) -> None:
    from facerig_usd.edit.stage_tool import transfer_edit

    def make() -> dict:
        outcome = transfer_edit(ctx.actor, ctx.options.settings.get("edit"), force=True, progress=ctx.progress)
        return {"shapes": outcome["shapes"], "edit max mm": round(outcome["edit_max_mm"], 3)}

    _whole(ctx, result, "edit", make)


def _run_regions(ctx: _Context, result: StageResult) -> None:
    from facerig_usd.regions.stage_tool import write_regions

    _whole(ctx, result, "regions", lambda: {"regions": len(write_regions(ctx.actor, replace=True))})


def _run_compress(ctx: _Context, result: StageResult) -> None:
    from facerig_usd.compress.stage_tool import compress_actor

    def make() -> dict:
        outcome = compress_actor(ctx.actor, ctx.options.settings.get("compress"), progress=ctx.progress)
        memory = outcome["memory"]
        figures = {f"{key} components": basis["components"] for key, basis in outcome["bases"].items()}
        figures["memory MiB"] = round(memory["total_mib"], 2)
        figures["talk budget MiB"] = memory["budget_mib"]
        return figures

    _whole(ctx, result, "compress", make)


def _run_eyes(ctx: _Context, result: StageResult) -> None:
    from facerig_usd.eyes.stage_tool import make_eyes

    _whole(ctx, result, "eyes", lambda: {"held-out RMS": make_eyes(
        ctx.actor, ctx.options.settings.get("eyes"), force=True, progress=ctx.progress)["held_out_rms"]})


def _run_teeth(ctx: _Context, result: StageResult) -> None:
    from facerig_usd.teeth.stage_tool import make_teeth

    _whole(ctx, result, "teeth", lambda: {"held-out RMS": make_teeth(
        ctx.actor, ctx.options.settings.get("teeth"), force=True, progress=ctx.progress)["held_out_rms"]})


def _run_solve(ctx: _Context, result: StageResult) -> None:
    from facerig_usd.solve.stage_tool import solve_actor

    states = part_states(ctx.actor, "solve", ctx.options)
    takes = [s for s in states if s.layer == "solve"]
    if not takes:
        result.note = "no takes"
        return
    force = "solve" in ctx.options.force
    run, skipped = _stale(takes, ctx.options.takes, force)
    regional = [s for s in states if s.layer == "regional"]
    if not run and all(s.current for s in regional):
        from facerig_usd.solve.stage_tool import bound_take_range

        bound_take_range(ctx.actor)   # a build killed between a take's layer and the root's range: set it now
        result.skipped += skipped
        return
    names = [s.part for s in run] or [t.part for t in takes if not ctx.options.takes or t.part in ctx.options.takes]
    outcome = solve_actor(ctx.actor, ctx.options.settings.get("solve"), takes=names, force=force,
                          progress=ctx.progress)
    result.problems += outcome["problems"]
    solved = {n: t for n, t in outcome["takes"].items() if t.get("status") != "current"}
    result.ran += sorted(solved)
    result.skipped += skipped + sorted(set(outcome["takes"]) - set(solved))
    if solved:
        result.figures = {"marker residual mean mm": max(t["residual_mean_mm"] for t in solved.values())}
        flagged = sorted({m for t in solved.values() for m in t.get("flagged_markers", [])})
        if flagged:
            result.figures["flagged markers"] = ", ".join(flagged)


def _run_render(ctx: _Context, result: StageResult) -> None:
    from facerig_usd.render.stage_tool import render_actor

    def make() -> dict:
        outcome = render_actor(ctx.actor, ctx.options.settings.get("render"), progress=ctx.progress)
        return {"triangles": outcome["triangles"], **{f"{k} ms": v for k, v in outcome["realtime_ms"].items()}}

    _whole(ctx, result, "render", make)


def _layers_digest(actor_dir: Path) -> str:
    """One digest of the name, size and mtime of every layer and payload the actor holds (what validation, the
    exports and the report are made from): a rewritten layer has a new mtime, and at the talk's scale the payloads
    are gigabytes that a no-change rerun must not read."""
    digest = hashlib.sha256()
    for path in sorted([*actor_dir.glob("layers/**/*.usda"), *actor_dir.glob("scans/*.usdc"),
                        actor_dir / "actor.usda"]):
        info = path.stat()
        digest.update(f"{path.relative_to(actor_dir).as_posix()} {info.st_size} {info.st_mtime_ns}\n".encode())
    return digest.hexdigest()


def _previous(actor_dir: Path) -> dict:
    try:
        return json.loads((actor_dir / BUILD_RECORD).read_text())
    except (OSError, ValueError):
        return {}


def _run_validate(ctx: _Context, result: StageResult) -> None:
    from facerig_usd.stage import open_actor
    from facerig_usd.validators import validate_stage

    previous = _previous(ctx.actor).get("validated")
    digest = _layers_digest(ctx.actor)
    if not ctx.changed and previous and previous.get("layers") == digest and "validate" not in ctx.options.force:
        result.skipped.append("validate")
        result.figures = previous.get("figures", {})
        return
    findings = validate_stage(open_actor(ctx.actor))
    errors = [f for f in findings if f.severity == "error"]
    result.figures = {"errors": len(errors), "warnings": len(findings) - len(errors)}
    result.problems += [str(f) for f in errors]
    if (ctx.actor / "layers" / "render.usda").is_file():
        from facerig_usd.render.stage_tool import compare_renders

        renders = compare_renders(ctx.actor)
        for frame, methods in renders.items():
            where = "patch " if frame == "patch" else ""
            for method, diff in methods.items():
                name = "noise floor" if method == "reference_noise" else method
                result.figures[f"{where}FLIP {name}"] = diff["flip"]
    result.ran.append("validate")
    result.figures["layers"] = digest


def _run_export(ctx: _Context, result: StageResult) -> None:
    from facerig_usd import exporters

    folder = ctx.actor / "exports"
    folder.mkdir(exist_ok=True)
    digest = _layers_digest(ctx.actor)
    previous = _previous(ctx.actor).get("exported", {})
    for target in ctx.options.exports:
        output = folder / EXPORT_FILES.get(target, target)
        if (not ctx.changed and previous.get(target) == digest and output.exists()
                and "export" not in ctx.options.force):
            result.skipped.append(target)
            continue
        try:
            report = exporters.export(ctx.actor, target, output, exporters.ExportOptions(overwrite=True))
        except FaceRigError as exc:
            result.problems.append(f"export {target}: {exc}")
            continue
        result.ran.append(target)
        result.figures[target] = str(output.relative_to(ctx.actor))
        result.figures[f"{target} MiB"] = round(report.bytes / 2 ** 20, 2)
        previous[target] = digest
    result.figures["_exported"] = previous


def _run_report(ctx: _Context, result: StageResult) -> None:
    from facerig_usd.report import write_report

    page = ctx.actor / "report" / "index.html"
    previous = _previous(ctx.actor).get("reported")
    digest = _layers_digest(ctx.actor)
    if not ctx.changed and page.is_file() and previous == digest and "report" not in ctx.options.force:
        result.skipped.append("report")
        result.figures = {"page": "report/index.html"}
        return
    write_report(ctx.actor, progress=ctx.progress)
    result.ran.append("report")
    result.figures = {"page": "report/index.html", "_reported": digest}


RUNNERS: dict[str, Callable[[_Context, StageResult], None]] = {
    "ingest": _run_ingest, "regions": _run_regions, "align": _run_align, "edit": _run_edit, "maps": _run_maps,
    "compress": _run_compress, "eyes": _run_eyes, "teeth": _run_teeth, "solve": _run_solve,
    "render": _run_render, "validate": _run_validate, "export": _run_export, "report": _run_report,
}
assert tuple(RUNNERS) == BUILD_STAGES


def build(session: Path | str, actor_dir: Path | str, options: BuildOptions | None = None, *,
          progress: Progress | None = None) -> BuildReport:
    """Run the pipeline from the capture ``session`` into ``actor_dir``, making only what is not current; returns
    each stage's result. A stage that cannot run at all (its input missing) stops the build with FaceRigError;
    a scan or take that fails is in its stage's problems, and the others finish."""
    from facerig_usd.capture.ingest import check_output_folder
    from facerig_usd.stage import ROOT_LAYER, actor_lock, is_actor, sync_fix_layers

    options = options or BuildOptions()
    session = Path(session).resolve()
    actor_dir = Path(actor_dir).resolve()
    if not is_actor(actor_dir):
        check_output_folder(actor_dir, overwrite=True)   # new, empty, or what a killed build left; nothing else
    started = time.perf_counter()
    stages: list[StageResult] = []
    with actor_lock(actor_dir, create=True), open(actor_dir / BUILD_LOG, "a") as log:
        progress = progress or quiet()
        progress.log = log
        log.write(f"{time.strftime('%Y-%m-%dT%H:%M:%S')} facerig build {session} -o {actor_dir} "
                  f"(facerig-usd {__version__}, pid {os.getpid()})\n")
        ctx = _Context(session, actor_dir, options, progress)
        if (actor_dir / ROOT_LAYER).is_file():
            # an artist's fix added to (or taken out of) layers/fixes/ since: composed (or not) from now on
            fixes = sync_fix_layers(actor_dir)
            if fixes:
                progress.note(f"keeping {len(fixes)} fix layer{'s' if len(fixes) > 1 else ''} above the stages: "
                              + ", ".join(f.removeprefix("./") for f in fixes))
        farm = contextlib.nullcontext()
        if options.scheduler or options.dask_local:
            from facerig_usd.farm import connect

            farm = connect(options.scheduler, options.dask_local)
        with farm as client, _PeakMemory() as whole:
            ctx.client = client
            for name in BUILD_STAGES:
                if not options.runs(name):
                    continue
                if name == "report":   # the page shows this build's summary
                    _record(actor_dir, BuildReport(actor_dir, stages, time.perf_counter() - started, whole.gb),
                            options.settings)
                result = StageResult(name)
                progress.note(f"== {name}")
                stage_started = time.perf_counter()
                with _PeakMemory() as memory:
                    try:
                        RUNNERS[name](ctx, result)
                    except FaceRigError as exc:
                        result.problems.append(f"{name}: {exc}")
                        result.seconds = time.perf_counter() - stage_started
                        stages.append(result)
                        progress.note(f"{name} failed: {exc}; the stages after it were not run")
                        break
                result.seconds = time.perf_counter() - stage_started
                result.peak_gb = memory.gb
                if result.ran and name not in ("validate", "export"):
                    ctx.changed = True
                stages.append(result)
                progress.note(f"{name}: {len(result.ran)} made, {len(result.skipped)} current "
                              f"({result.seconds:.1f} s)")
        report = BuildReport(actor_dir, stages, time.perf_counter() - started, whole.gb)
        _record(actor_dir, report, options.settings)
        log.write(f"{time.strftime('%Y-%m-%dT%H:%M:%S')} done in {report.seconds:.1f} s, "
                  f"{len(report.problems)} problem(s)\n")
        progress.log = None
    return report


def _record(actor_dir: Path, report: BuildReport, settings: dict) -> None:
    """Write :data:`BUILD_RECORD`, keeping the figures of the stages this build did not run."""
    from facerig_usd.stage import TEMP_MARK

    previous = _previous(actor_dir)
    document = report.as_dict()
    document["settings"] = {name: dataclasses.asdict(value) for name, value in settings.items()}
    for stage in document["stages"]:   # what the next build compares with, out of the figures (called twice)
        if stage["stage"] == "validate":
            layers = stage["figures"].pop("layers", None)
            document["validated"] = ({"layers": layers, "figures": stage["figures"]} if stage["ran"] and layers
                                     else previous.get("validated"))
        if stage["stage"] == "export":
            document["exported"] = stage["figures"].pop("_exported", None) or previous.get("exported", {})
        if stage["stage"] == "report":
            document["reported"] = stage["figures"].pop("_reported", None) or previous.get("reported")
    for key in ("validated", "exported", "reported"):
        if key not in document and key in previous:
            document[key] = previous[key]
    by_stage = {s["stage"]: s for s in previous.get("stages", [])}
    for stage in document["stages"]:
        if not stage["ran"] and stage["stage"] in by_stage and not stage["figures"]:
            stage["figures"] = by_stage[stage["stage"]].get("figures", {})

    temporary = actor_dir / f".{BUILD_RECORD}.{os.getpid()}{TEMP_MARK}"
    temporary.write_text(json.dumps(document, indent=2, default=str))
    os.replace(temporary, actor_dir / BUILD_RECORD)
    for stage, entry in zip(report.stages, document["stages"]):
        stage.figures = entry["figures"]

