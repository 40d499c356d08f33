"""``facerig align ACTOR``: the adapter between the actor stage and :mod:`facerig_usd.align.scan_align`.

Reads the rig and every scan from the composed stage, aligns each scan on its own (a scan that fails is
reported and the others still aligned), and writes ``layers/align/<scan>.usda`` per scan
(``/Actor/Aligned/<scan>``: a Mesh with the base topology in rig space, a per-vertex ``residual`` primvar,
FaceRigAlignmentAPI statistics, and the scan's solved rigid transform), then the shapes layer
(:mod:`facerig_usd.align.shapes`) from every aligned scan on disk.
"""
from __future__ import annotations

import dataclasses
import multiprocessing
import os
import pickle
import queue
import tempfile
from collections.abc import Callable
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from pxr import Gf, Sdf, Usd, UsdGeom, Vt

from facerig_usd.actor import (ALIGNED, CAPTURE, RIG_MESH, RigData, ScanData, mm_per_unit, neutral_scan_name,
                               observed_joints, read_aligned, read_eyes, read_rig, read_scan, region_vertex_weights,
                               scan_prims, set_mesh)
from facerig_usd.align.deform import EyeContact, RigSolver, ScanSurface
from facerig_usd.align.neighbours import NeighbourScan, neighbour_flow
from facerig_usd.align.rigid import apply
from facerig_usd.align.scan_align import DRAG_EXCESS_MM, DRAG_RADIUS_MM, ScanAlignment, align_scan, dragged_unseen
from facerig_usd.align.settings import DEFAULT_DOT_RADIUS_MM, AlignSettings
from facerig_usd.align.shapes import write_shapes
from facerig_usd.align.texture import TextureLayout, TextureReference, texture_reference
from facerig_usd.errors import FaceRigError
from facerig_usd.geometry.mesh import triangle_edges
from facerig_usd.geometry.raster import pack_udim
from facerig_usd.geometry.threads import limit_threads, usable_cores
from facerig_usd.progress import Progress, quiet
from facerig_usd.pipeline import part_inputs
from facerig_usd.stage import (actor_lock, allow_outside, is_outside_allowed, layer_provenance, open_actor,
                               stage_layer_path, write_layer)

__all__ = ["check_scan", "align_actor", "alignment_summary", "auto_jobs", "JOB_MEMORY_GB", "effective_settings",
           "rewrite_shapes"]


def check_scan(scan: ScanData, rig: RigData) -> None:
    """Refuse scans the solve cannot mean anything on: non-manifold, or in other units than the rig."""
    edges = np.sort(triangle_edges(scan.triangles), axis=1).astype(np.int64)
    # one integer per edge: np.unique over rows sorts millions of edges several times slower
    _, counts = np.unique(edges[:, 0] * len(scan.points) + edges[:, 1], return_counts=True)
    shared = int((counts > 2).sum())
    if shared > 0.005 * len(counts):
        raise FaceRigError(f"scan '{scan.name}': non-manifold, {shared} edges are shared by more than two faces")
    scan_size = np.linalg.norm(np.ptp(scan.points, axis=0))
    rig_size = np.linalg.norm(np.ptp(rig.points, axis=0))
    if not 0.5 < scan_size / rig_size < 2.0:
        raise FaceRigError(f"scan '{scan.name}': {scan_size:.4g} across but the rig is {rig_size:.4g}; is it in "
                           f"other units? (set the session's units and ingest again)")


def alignment_summary(alignment: ScanAlignment) -> dict:
    """What a person or a farm log wants to know of one aligned scan; distances in stage units (mm)."""
    result = alignment.result
    finite = result.residual[np.isfinite(result.residual)]
    summary = {
        "scan": alignment.name,
        "locators": int(len(alignment.locators_rig)),
        "labelled_sites": int((alignment.labels >= 0).sum()),
        "sites": int(len(alignment.labels)),
        "locator_source": alignment.locator_source,
        "iterations": int(result.iterations),
        "converged": bool(result.converged),
        "distance_to_scan_mean_mm": float(finite.mean()) if len(finite) else None,
        "distance_to_scan_p95_mm": float(np.percentile(finite, 95)) if len(finite) else None,
        "locked_fraction": float(result.locked.mean()),
        "refused_labels": int(alignment.refused.sum()),
        "site_residual_max_mm": float(np.nanmax(alignment.site_residual)) if np.isfinite(
            alignment.site_residual).any() else None,
        "texture_flow": None,
        "camera_flow": None,
        "warnings": list(alignment.warnings),
    }
    if alignment.texture is not None:
        summary["texture_flow"] = {"rounds": alignment.texture.rounds,
                                   "median_flow_left_texels": alignment.texture.flow_texels,
                                   "face_coverage": alignment.texture.valid_fraction,
                                   "rigid_correction_mm": alignment.texture.rigid_correction_mm}
    if alignment.camera is not None:
        summary["camera_flow"] = {"face_coverage": alignment.camera.valid_fraction,
                                  "flow_held": alignment.camera.flow_held,
                                  "corrected_vertices": alignment.camera.corrected,
                                  "median_correction_mm": alignment.camera.moved_mm}
    return summary


def drag_warning(alignment: ScanAlignment, rig: RigData, regions: tuple[list[str], np.ndarray] | None,
                 mm: float) -> str | None:
    """The aligner telling on itself: skin with no dot and no scan under it that moved a few mm further than
    the seen skin beside it (:func:`dragged_unseen`), by count and the region that holds most of it."""
    if alignment.shown is None:
        return None
    shown = alignment.shown.copy()
    shown[rig.sites[alignment.labels >= 0]] = True
    dragged = dragged_unseen(rig.points, alignment.points, shown, radius=DRAG_RADIUS_MM / mm,
                             excess=DRAG_EXCESS_MM / mm)
    if not dragged.any():
        return None
    where = ""
    if regions is not None:
        names, weights = regions
        share = weights[dragged].sum(0)
        where = f", most in region '{names[int(np.argmax(share))]}' ({share.max():.0f})"
    excess = np.linalg.norm(alignment.points - rig.points, axis=1)[dragged].max() * mm
    return (f"scan '{alignment.name}': {int(dragged.sum())} vertices the scan does not show (no dot, no surface "
            f"under them) moved over {DRAG_EXCESS_MM:g} mm further than the seen skin within {DRAG_RADIUS_MM:g} mm"
            f"{where}, up to {excess:.1f} mm from rest: skin past the scan's border dragged, or a hole")


def _write_aligned(actor_dir: Path, alignment: ScanAlignment, rig: RigData, scan_path: Sdf.Path,
                   parameters: dict, regions: tuple[list[str], np.ndarray] | None = None, mm: float = 1.0) -> None:
    warning = drag_warning(alignment, rig, regions, mm)
    if warning and warning not in alignment.warnings:
        alignment.warnings.append(warning)
    with write_layer(actor_dir, "align", part=alignment.name, parameters=parameters,
                     inputs=part_inputs(actor_dir, "align", alignment.name)) as out:
        UsdGeom.Scope.Define(out, ALIGNED)
        mesh = UsdGeom.Mesh.Define(out, f"{ALIGNED}/{alignment.name}")
        set_mesh(mesh, alignment.points, rig.indices, counts=rig.counts)
        residual = np.where(np.isfinite(alignment.result.residual), alignment.result.residual, -1.0)
        primvar = UsdGeom.PrimvarsAPI(mesh).CreatePrimvar("residual", Sdf.ValueTypeNames.FloatArray,
                                                            UsdGeom.Tokens.vertex)
        primvar.Set(Vt.FloatArray.FromNumpy(residual.astype(np.float32)))
        prim = mesh.GetPrim()
        prim.ApplyAPI("FaceRigAlignmentAPI")
        finite = residual[residual >= 0]
        stats = {
            "iterations": alignment.result.iterations, "converged": alignment.result.converged,
            "meanResidual": float(finite.mean()) if len(finite) else 0.0,
            "p95Residual": float(np.percentile(finite, 95)) if len(finite) else 0.0,
            "maxResidual": float(finite.max()) if len(finite) else 0.0,
            "locatorResidual": alignment.result.locator_residual,
            "lockedFraction": float(alignment.result.locked.mean()),
            "flowApplied": alignment.texture is not None,
        }
        if alignment.texture is not None:
            stats.update(flowResidual=alignment.texture.flow_texels, flowCoverage=alignment.texture.valid_fraction,
                         rigidCorrection=alignment.texture.rigid_correction_mm)
        if alignment.camera is not None:
            stats.update(cameraCorrected=alignment.camera.corrected, cameraCoverage=alignment.camera.valid_fraction)
        residual_sites = alignment.site_residual[np.isfinite(alignment.site_residual)]
        stats.update(siteCount=int(len(alignment.labels)), labelledSites=int((alignment.labels >= 0).sum()),
                     refusedLabels=int(alignment.refused.sum()),
                     siteResidualMax=float(residual_sites.max()) if len(residual_sites) else 0.0)
        prim.GetAttribute("faceRig:alignment:warnings").Set(list(alignment.warnings))
        labelled = (alignment.labels >= 0) & ~(alignment.refused if alignment.refused is not None
                                               else np.zeros(len(alignment.labels), bool))
        prim.GetAttribute("faceRig:alignment:siteLabelled").Set(Vt.BoolArray(labelled.tolist()))
        if alignment.shown is not None:
            joint_vertices = np.concatenate([rig.sites, rig.joint_vertices]).astype(np.int64)
            prim.GetAttribute("faceRig:alignment:jointShown").Set(Vt.BoolArray(
                alignment.shown[joint_vertices].tolist()))
        prim.GetAttribute("faceRig:alignment:siteOffsets").Set(Vt.Vec3fArray.FromNumpy(
            alignment.site_offsets.astype(np.float32)))
        for key, value in stats.items():
            prim.GetAttribute(f"faceRig:alignment:{key}").Set(value)
        prim.GetRelationship("faceRig:alignment:sourceScan").SetTargets([scan_path])
        scan = out.OverridePrim(scan_path)
        scan_to_rig = Gf.Matrix4d(alignment.scan_to_rig.T.tolist())  # Gf is row-vector: transpose
        scan.CreateAttribute("faceRig:scan:rigTransform", Sdf.ValueTypeNames.Matrix4d, False,
                             Sdf.VariabilityUniform).Set(scan_to_rig)


def align_actor(actor_dir: Path | str, *, scans: list[str] | None = None, settings: AlignSettings | None = None,
                dot_radius: float | None = None, texture: bool = True, flow: str | None = None,
                eye_contact: float | None = None, camera_flow: bool | None = None, cameras_around: int | None = None,
                jobs: int | None = 1, progress: Progress | None = None, shapes: bool = True
                ) -> tuple[dict[str, ScanAlignment], list[str]]:
    """Align the actor's scans (all, or ``scans``); returns the alignments and the problems of those that
    failed. The neutral is aligned first; with ``texture`` (and rig UVs) every other scan is then refined by
    the optical flow of its texture to the neutral's (the neutral's alignment on disk is used when it is not
    among ``scans``). The shapes layer is rewritten from every aligned scan on disk once the neutral is
    aligned. ``dot_radius`` (stage units) overrides the manifest's and the settings'; ``flow`` the settings'
    choice of whom the texture flows to ("neutral" or "neighbours", :class:`AlignSettings`); ``eye_contact``
    (stage units) the settings' band of skin that slides on the eyeballs (0: off); ``camera_flow`` the settings'
    choice of the camera's flow after the texture passes, ``cameras_around`` their cameras round the front one.
    ``jobs``: how many scans after the neutral are aligned at once, each in a process of its own (None: as
    many as :func:`auto_jobs` allows); the alignments are the same whatever the number. The workers are
    spawned, so a script that asks for more than one must call this under ``if __name__ == "__main__":``.
    ``shapes=False`` leaves the shapes layer as it is (a farm task, whose build writes it once every scan is back).
    """
    actor_dir = Path(actor_dir).resolve()
    progress = progress or quiet()
    if jobs is not None and jobs < 1:
        raise FaceRigError(f"jobs: {jobs} (1 or more)")
    with actor_lock(actor_dir):
        return _align_locked(actor_dir, scans, settings, dot_radius, texture, flow, eye_contact, camera_flow,
                             cameras_around, jobs, progress, shapes)


JOB_MEMORY_GB = 3.0
"""What one scan's alignment may take, for :func:`auto_jobs`: a 2M-triangle scan peaks at 2.4 GB
(benchmarks/RESULTS.md)."""


def auto_jobs(scans: int) -> int:
    """How many scans to align at once by default: one a core this process may use, no more than ``scans``,
    and no more than the available memory holds at :data:`JOB_MEMORY_GB` each (where the system says)."""
    jobs = min(usable_cores(), max(scans, 1))
    available = _available_memory_gb()
    if available is not None:
        jobs = min(jobs, max(1, int(available // JOB_MEMORY_GB)))
    return max(1, jobs)


def _available_memory_gb() -> float | None:
    try:
        with open("/proc/meminfo") as meminfo:
            for line in meminfo:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) / 2 ** 20
    except OSError:
        pass
    return None


@dataclass
class _Aligner:
    """What aligning any scan of one actor takes, built once per process (this one, or a worker's)."""

    rig: RigData
    settings: AlignSettings
    solver: RigSolver
    layout: TextureLayout | None
    eye_contact: EyeContact | None
    lids: np.ndarray | None

    @classmethod
    def build(cls, stage: Usd.Stage, rig: RigData, settings: AlignSettings, texture: bool,
              progress: Progress) -> _Aligner:
        eyes = [(eye.centre, eye.radius) for eye in read_eyes(stage)]
        eye_contact = EyeContact.build(rig.points, eyes, settings.eye_contact)
        lid_skin = EyeContact.build(rig.points, eyes, settings.camera_lid_band)
        lids = None
        if lid_skin is not None:
            lids = np.zeros(len(rig.points), bool)
            lids[lid_skin.vertices] = True
        if eye_contact is not None:
            progress.note(f"{len(eye_contact.vertices)} vertices of the rig rest on its eyeballs (within "
                          f"{settings.eye_contact:g} stage units): they slide on them")
        layout = None
        if texture and rig.corner_uv is not None:
            corner_uv, tiles = pack_udim(rig.corner_uv, f"{RIG_MESH} primvars:st")
            if len(tiles) > 1:
                progress.note(f"the rig's UVs span UDIM tiles {', '.join(map(str, tiles))}: the texture flow runs "
                              "on them packed side by side")
            layout = TextureLayout.build(rig.points, rig.triangles, corner_uv, rig.sites, rig.rigid,
                                         size=settings.texture_texels, rigid_radius=settings.rigid_radius)
        return cls(rig, settings, RigSolver(rig.points, rig.triangles), layout, eye_contact, lids)

    def align(self, data: ScanData, *, neutral: bool, reference: TextureReference | None,
              neutral_offsets: np.ndarray | None, on_step: Callable[[str], None]) -> ScanAlignment:
        """Check the scan and align it; FaceRigError for a scan that can not be aligned."""
        check_scan(data, self.rig)
        rig = self.rig
        return align_scan(self.solver, rig.sites, rig.site_names, data, rigid_sites=rig.rigid,
                          settings=self.settings, layout=self.layout, reference=None if neutral else reference,
                          site_offsets=None if neutral else neutral_offsets, measure_offsets=neutral,
                          eye_contact=self.eye_contact, lids=self.lids, on_step=on_step)


def _read_loaded(prim: Usd.Prim) -> ScanData:
    """A scan prim's data (:func:`read_scan`), its payload loaded for the read only."""
    prim.Load()
    try:
        return read_scan(prim)
    finally:
        prim.Unload()


def effective_settings(stage: Usd.Stage, rig: RigData, settings: AlignSettings | None = None, *,
                       dot_radius: float | None = None, flow: str | None = None, eye_contact: float | None = None,
                       camera_flow: bool | None = None, cameras_around: int | None = None) -> AlignSettings:
    """The settings an alignment of this actor runs with (and records): ``settings`` (default: the defaults
    at the stage's scale) with the rig's dot radius and each option given over them."""
    mm = 0.001 / UsdGeom.GetStageMetersPerUnit(stage)  # stage units per millimetre
    settings = settings or AlignSettings(dot_radius=DEFAULT_DOT_RADIUS_MM * mm)
    radius = dot_radius if dot_radius is not None else rig.dot_radius
    if radius is not None:
        settings = settings.with_dot_radius(radius)
    if flow is not None:
        if flow not in ("neutral", "neighbours"):
            raise FaceRigError(f"unknown flow '{flow}' (neutral or neighbours)")
        settings = dataclasses.replace(settings, flow=flow)
    if eye_contact is not None:
        settings = dataclasses.replace(settings, eye_contact=float(eye_contact))
    if camera_flow is not None:
        settings = dataclasses.replace(settings, camera_flow=bool(camera_flow))
    if cameras_around is not None:
        if cameras_around < 0:
            raise FaceRigError(f"cameras around the front one: {cameras_around} (0 or more)")
        settings = dataclasses.replace(settings, cameras_around=int(cameras_around))
    return settings


def _align_locked(actor_dir: Path, scans: list[str] | None, settings: AlignSettings | None,
                  dot_radius: float | None, texture: bool, flow: str | None, eye_contact: float | None,
                  camera_flow: bool | None, cameras_around: int | None, jobs: int | None, progress: Progress,
                  shapes: bool = True) -> tuple[dict[str, ScanAlignment], list[str]]:
    stage = open_actor(actor_dir, load_payloads=False)
    rig = read_rig(stage)
    prims = scan_prims(stage)
    if not prims:
        raise FaceRigError(f"{actor_dir}: no scans under {CAPTURE} (run facerig ingest)")
    known = {p.GetName() for p in prims}
    unknown = sorted(set(scans or []) - known)
    if unknown:
        raise FaceRigError(f"{actor_dir}: no scan named {', '.join(unknown)} (scans: {', '.join(sorted(known))})")
    settings = effective_settings(stage, rig, settings, dot_radius=dot_radius, flow=flow, eye_contact=eye_contact,
                                  camera_flow=camera_flow, cameras_around=cameras_around)
    neutral = neutral_scan_name(prims)
    aligner = _Aligner.build(stage, rig, settings, texture, progress)
    layout = aligner.layout
    parameters = {"settings": settings.as_dict(), "textureRefinement": layout is not None}
    results: dict[str, ScanAlignment] = {}
    problems: list[str] = []
    kept: dict[str, tuple[ScanData | None, ScanAlignment]] = {}   # what the neighbour flow needs of each scan
    # the neutral first: its projected texture is what the other scans' textures flow to; when this run does
    # not align it, its alignment on disk is the reference
    prims.sort(key=lambda p: p.GetName() != neutral)
    chosen = [p for p in prims if not scans or p.GetName() in scans]
    aligning_neutral = neutral is not None and (not scans or neutral in scans)
    reference = None
    if layout is not None and not aligning_neutral:
        reference = _stored_reference(stage, layout, neutral, settings, progress)
    neutral_offsets = None if aligning_neutral else _stored_offsets(stage, neutral, len(rig.sites))
    steps = 4 + (settings.texture_passes + settings.camera_flow + (settings.unseen_margin >= 0)
                 if layout is not None else 0)
    others = [p for p in chosen if p.GetName() != neutral]
    jobs = auto_jobs(len(others)) if jobs is None else min(jobs, max(len(others), 1))
    pool = _WorkerPool(actor_dir, settings, texture, jobs) if jobs > 1 and len(others) > 1 else None

    regions, mm = _regions_and_scale(stage, rig)

    def finished(prim: Usd.Prim, data: ScanData | None, result: ScanAlignment) -> None:
        name = prim.GetName()
        if settings.flow == "neighbours" and layout is not None and (data is None or data.texture is not None):
            kept[name] = (data, result)
        _write_aligned(actor_dir, result, rig, prim.GetPath(), parameters, regions, mm)
        results[name] = result
        summary = alignment_summary(result)
        progress.finish(name, f"distance to scan {summary['distance_to_scan_mean_mm']:.3f} mm mean")

    def failed(prim: Usd.Prim, exc: Exception) -> None:
        problems.append(str(exc))
        progress.finish(prim.GetName(), "failed")
        if prim.GetName() == neutral and layout is not None:
            progress.note("the neutral failed: the other scans are not refined by the texture")

    try:
        # with workers, this process aligns the neutral only, while they start
        for prim in chosen if pool is None else [p for p in chosen if p.GetName() == neutral]:
            name = prim.GetName()
            is_neutral = name == neutral
            progress.item(name, steps, "read")
            try:
                data = _read_loaded(prim)
                result = aligner.align(data, neutral=is_neutral, reference=reference,
                                       neutral_offsets=neutral_offsets, on_step=progress.callback(name))
                # the others get the neutral as they would read it from disk (float32 points and offsets): the
                # same alignments whether they are made in this run or a later one
                if is_neutral:
                    neutral_offsets = result.site_offsets.astype(np.float32).astype(np.float64)
                if is_neutral and layout is not None and data.texture is not None and data.corner_uv is not None:
                    reference = _reference(layout, result.points.astype(np.float32).astype(np.float64),
                                           result.scan_to_rig, data, settings)
                result.surface = None   # a dense scan's surface is hundreds of megabytes: not kept for every scan
                finished(prim, data, result)
            except FaceRigError as exc:
                failed(prim, exc)
        if pool is not None:
            progress.note(f"{len(others)} scans, {jobs} at a time")
            pool.align(others, reference, neutral_offsets, steps, progress, finished, failed)
    finally:
        if pool is not None:
            pool.close()
    results = {p.GetName(): results[p.GetName()] for p in chosen if p.GetName() in results}
    if settings.flow == "neighbours" and layout is not None and kept:
        _neighbour_pass(actor_dir, stage, aligner.solver, layout, rig, kept, results, neutral, settings, parameters,
                        progress, aligner.eye_contact)
    if not shapes:
        return results, problems
    final = open_actor(actor_dir, load_payloads=False)
    aligned = read_aligned(final)
    if neutral in aligned:
        write_shapes(actor_dir, rig, aligned, neutral, parameters, observed_joints(final, rig))
    elif neutral is not None:
        problems.append(f"scan '{neutral}': the neutral is not aligned, so no blendshapes were written")
    return results, problems


def rewrite_shapes(actor_dir: Path | str) -> list[str]:
    """Write the shapes layer again from the alignments on disk (what align does after its scans), with the
    neutral's recorded settings; returns the blendshape names. For a shapes layer lost or stale while every
    scan's alignment is current."""
    actor_dir = Path(actor_dir).resolve()
    with actor_lock(actor_dir):
        stage = open_actor(actor_dir, load_payloads=False)
        rig = read_rig(stage)
        neutral = neutral_scan_name(scan_prims(stage))
        aligned = read_aligned(stage)
        if neutral not in aligned:
            raise FaceRigError(f"scan '{neutral}': the neutral is not aligned, so no blendshapes can be written")
        recorded = layer_provenance(stage_layer_path(actor_dir, "align", neutral)) or {}
        return write_shapes(actor_dir, rig, aligned, neutral, recorded.get("parameters", {}),
                            observed_joints(stage, rig))


class _WorkerPool:
    """Scans aligned side by side, each in a worker process of its own (spawned: the parent's threads and USD's
    do not survive a fork), with what every scan needs built once per worker (:class:`_Aligner`). The neutral's
    reference goes to the workers in a file; their progress comes back on a queue; this process writes the
    layers, one at a time."""

    def __init__(self, actor_dir: Path, settings: AlignSettings, texture: bool, jobs: int) -> None:
        context = multiprocessing.get_context("spawn")
        self._messages = context.Queue()
        self._folder = tempfile.TemporaryDirectory(prefix="facerig-align-")
        self._executor = ProcessPoolExecutor(jobs, mp_context=context, initializer=_worker_start,
                                             initargs=(str(actor_dir), settings, texture, self._messages,
                                                       max(1, usable_cores() // jobs), is_outside_allowed()))
        # started now, so that the workers read the rig while this process aligns the neutral
        self._ready = [self._executor.submit(_worker_ready) for _ in range(jobs)]

    def align(self, prims: list[Usd.Prim], reference: TextureReference | None, neutral_offsets: np.ndarray | None,
              steps: int, progress: Progress, finished: Callable, failed: Callable) -> None:
        reference_file = None
        if reference is not None:
            reference_file = os.path.join(self._folder.name, "reference.pickle")
            with open(reference_file, "wb") as out:
                pickle.dump(reference, out, protocol=pickle.HIGHEST_PROTOCOL)
        pending = {}
        for prim in prims:
            try:
                pending[self._executor.submit(_worker_align, prim.GetName(), reference_file, neutral_offsets)] = prim
            except BrokenProcessPool:   # a worker died already (starting up, or out of memory)
                progress.item(prim.GetName(), steps, "read")
                failed(prim, self._died(prim))
        started: set[str] = set()
        while pending:
            done, _ = wait(pending, timeout=0.2, return_when=FIRST_COMPLETED)
            self._drain(progress, steps, started, pending.values())
            for future in done:
                prim = pending.pop(future)
                if prim.GetName() not in started:   # its first message is still on the way
                    started.add(prim.GetName())
                    progress.item(prim.GetName(), steps, "read")
                try:
                    result = future.result()
                except FaceRigError as exc:
                    failed(prim, exc)
                except BrokenProcessPool:
                    failed(prim, self._died(prim))
                else:
                    finished(prim, None, result)

    def _died(self, prim: Usd.Prim) -> FaceRigError:
        if any(f.done() and not f.cancelled() and f.exception() is None for f in self._ready):
            return FaceRigError(f"scan '{prim.GetName()}': the process aligning it died (out of memory?); align it "
                                "again with --jobs 1")
        # no worker ever started: most often a script that calls align_actor outside a __main__ guard, which
        # every spawned worker runs again as it imports it
        return FaceRigError(f"scan '{prim.GetName()}': the worker processes died as they started (a script that "
                            "aligns with jobs over 1 must do so under `if __name__ == \"__main__\":`, since each "
                            "worker imports the script again); align it again with --jobs 1")

    def _drain(self, progress: Progress, steps: int, started: set[str], running) -> None:
        names = {p.GetName() for p in running}
        while True:
            try:
                name, what = self._messages.get_nowait()
            except queue.Empty:
                return
            if name not in names:
                continue   # finished already
            if name not in started:
                started.add(name)
                progress.item(name, steps, "read")
            if what is not None:
                progress.step(name, what)

    def close(self) -> None:
        self._executor.shutdown(wait=True, cancel_futures=True)
        self._folder.cleanup()


_WORKER: dict = {}


def _worker_start(actor_dir: str, settings: AlignSettings, texture: bool, messages, share: int,
                  outside: bool = False) -> None:
    allow_outside(outside)            # --allow-outside reaches the workers: a spawned process starts without it
    if hasattr(os, "nice"):
        os.nice(5)   # the workers start while the parent aligns the neutral, which they all wait for
    limit_threads(share)
    stage = open_actor(actor_dir, load_payloads=False)
    _WORKER.update(stage=stage, messages=messages, references={},
                   aligner=_Aligner.build(stage, read_rig(stage), settings, texture, quiet()))


def _worker_ready() -> None:
    """Nothing: submitted once a worker, so that the pool starts them all at once (and that one dying at start
    can be told from one dying later)."""


def _worker_align(name: str, reference_file: str | None, neutral_offsets: np.ndarray | None) -> ScanAlignment:
    messages, references = _WORKER["messages"], _WORKER["references"]
    messages.put((name, None))
    reference = None
    if reference_file is not None:
        if reference_file not in references:
            with open(reference_file, "rb") as source:
                references[reference_file] = pickle.load(source)
        reference = references[reference_file]
    data = _read_loaded(_WORKER["stage"].GetPrimAtPath(f"{CAPTURE}/{name}"))
    result = _WORKER["aligner"].align(data, neutral=False, reference=reference, neutral_offsets=neutral_offsets,
                                      on_step=lambda what: messages.put((name, what)))
    result.surface = None
    return result


def _neighbour_pass(actor_dir: Path, stage: Usd.Stage, solver: RigSolver, layout: TextureLayout, rig: RigData,
                    kept: dict[str, tuple[ScanData | None, ScanAlignment]], results: dict[str, ScanAlignment],
                    neutral: str | None, settings: AlignSettings, parameters: dict, progress: Progress,
                    eye_contact: EyeContact | None = None) -> None:
    """The talk's flow to each scan's nearest scans and the neutral (:func:`neighbour_flow`) over every aligned
    textured scan (those of this run, and from disk the others, as references), then the refined scans' layers
    rewritten."""
    if neutral is None:
        progress.note("no neutral scan: the neighbour flow needs one, skipped")
        return
    for name, (data, result) in list(kept.items()):
        if data is None:   # aligned by a worker process: read again here
            data = _read_loaded(stage.GetPrimAtPath(f"{CAPTURE}/{name}"))
            if data.texture is None:
                del kept[name]
            else:
                kept[name] = (data, result)
    aligned = read_aligned(stage)
    scans: dict[str, NeighbourScan] = {}
    for prim in scan_prims(stage):
        name = prim.GetName()
        if name in kept:
            data, result = kept[name]
            points, transform = result.points, result.scan_to_rig
        elif name in aligned:
            transform = prim.GetAttribute("faceRig:scan:rigTransform").Get()
            data = _read_loaded(prim)
            points, transform = aligned[name], np.asarray(transform, dtype=np.float64).T
        else:
            continue
        if data.texture is None or data.corner_uv is None:
            continue
        scans[name] = NeighbourScan(points, ScanSurface(apply(transform, data.points), data.triangles),
                                    data.corner_uv, data.texture)
    if neutral not in scans:
        progress.note(f"the neutral '{neutral}' is not aligned with a texture: the neighbour flow is skipped")
        return
    refine = [name for name in kept if name != neutral]
    sites = {}
    for name in refine:
        result = kept[name][1]
        good = result.labels >= 0
        offsets = result.site_offsets[good]
        targets = result.locators_rig[result.labels[good]] - solver.transport(result.points, rig.sites[good], offsets)
        sites[name] = (rig.sites[good], targets)
    progress.item("neighbour flow", settings.neighbour_rounds, f"{len(refine)} scans, {len(scans)} in all")
    refined, left_out = neighbour_flow(solver, layout, scans, neutral, refine, sites=sites, rounds=settings.neighbour_rounds,
                             weight=settings.flow_weight, max_distance=settings.schedule.lock_distance[-1],
                             features_in_order=settings.neighbour_features, eye_contact=eye_contact,
                             on_round=lambda r: progress.step("neighbour flow", f"round {r}"))
    progress.finish("neighbour flow", "done")
    for name, points in refined.items():
        result = results[name]
        result.points = points
        if left_out.get(name):
            warning = (f"scan '{name}': the flow from {', '.join(sorted(left_out[name]))} did not converge; the "
                       "median of the neighbour flow left it out")
            result.warnings.append(warning)
            progress.note(warning)
        _write_aligned(actor_dir, result, rig, stage.GetPrimAtPath(f"{CAPTURE}/{name}").GetPath(), parameters,
                       *_regions_and_scale(stage, rig))


def _regions_and_scale(stage: Usd.Stage, rig: RigData) -> tuple[tuple[list[str], np.ndarray] | None, float]:
    """The rig's regions (None where it has none yet) and the stage's millimetres per unit."""
    try:
        regions = region_vertex_weights(stage, len(rig.points))
    except FaceRigError:
        regions = None
    return regions, mm_per_unit(stage)


def _stored_offsets(stage: Usd.Stage, neutral: str | None, count: int) -> np.ndarray | None:
    """The neutral's site offsets from its alignment on disk (None when it has none)."""
    aligned = stage.GetPrimAtPath(f"{ALIGNED}/{neutral}") if neutral else None
    value = aligned.GetAttribute("faceRig:alignment:siteOffsets").Get() if aligned else None
    if value is None or len(value) != count:
        return None
    return np.asarray(value, dtype=np.float64)


def _stored_reference(stage: Usd.Stage, layout: TextureLayout, neutral: str | None, settings: AlignSettings,
                      progress: Progress) -> TextureReference | None:
    """The neutral's texture reference from its alignment on disk (when this run does not align it)."""
    if neutral is None:
        progress.note("no neutral scan: the alignment is not refined by the texture")
        return None
    aligned = stage.GetPrimAtPath(f"{ALIGNED}/{neutral}")
    prim = stage.GetPrimAtPath(f"{CAPTURE}/{neutral}")
    transform = prim.GetAttribute("faceRig:scan:rigTransform").Get() if prim else None
    if not aligned or transform is None:
        progress.note(f"the neutral '{neutral}' is not aligned yet: the alignment is not refined by the texture")
        return None
    progress.note(f"texture reference from the aligned {neutral}")
    data = _read_loaded(prim)
    if data.texture is None or data.corner_uv is None:
        return None
    points = np.asarray(UsdGeom.Mesh(aligned).GetPointsAttr().Get(), dtype=np.float64)
    return _reference(layout, points, np.asarray(transform, dtype=np.float64).T, data, settings)


def _reference(layout: TextureLayout, aligned: np.ndarray, scan_to_rig: np.ndarray, scan: ScanData,
               settings: AlignSettings, surface: ScanSurface | None = None) -> TextureReference:
    """The neutral's texture reference; ``surface``: its scan at ``scan_to_rig`` when the alignment has it."""
    if surface is None:
        surface = ScanSurface(apply(scan_to_rig, scan.points), scan.triangles)
    return texture_reference(layout, aligned, surface, scan.corner_uv, scan.texture,
                             settings.schedule.lock_distance[-1],
                             cameras_around=settings.cameras_around if settings.camera_flow else None)
