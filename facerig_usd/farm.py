"""The per-scan parts of a build on a ``dask.distributed`` cluster (the talk: "Could be put on a farm").

``facerig build --scheduler tcp://HOST:PORT`` sends each scan's alignment and maps, once the neutral's are made,
to a running cluster; ``--dask-local N`` starts one of N worker processes on this machine. The workers share the
actor folder as a file system and nothing else: each task opens the actor, makes one scan's part and writes only
``layers/<stage>/<scan>.usda`` (and, for maps, ``textures/maps/<scan>/``), atomically, under
:func:`facerig_usd.stage.farm_task`. The build, which holds the actor's lock throughout, composes the parts in
their index and writes the stage-level layers (the shapes). A part depends on nothing but its inputs on disk, so
it is the same on whichever worker it runs, and a task whose worker dies is run again elsewhere (dask's
``allowed-failures``) with the same result.

A cluster several machines serve: ``dask scheduler`` on one host, ``dask worker tcp://HOST:8786`` on each (with
facerig-usd installed in the same version), the session and the actor on a file system every host mounts at the
same path; then ``facerig build SESSION -o ACTOR --scheduler tcp://HOST:8786``.
"""
from __future__ import annotations

import contextlib
import secrets
from collections.abc import Iterator
from pathlib import Path

from facerig_usd.errors import FaceRigError
from facerig_usd.progress import Progress

__all__ = ["connect", "run_parts"]


@contextlib.contextmanager
def connect(scheduler: str | None = None, local_workers: int | None = None) -> Iterator[object]:
    """A ``distributed.Client`` on the cluster at ``scheduler``, or on a local cluster of ``local_workers``
    processes started here (and stopped at the end)."""
    try:
        from distributed import Client, LocalCluster
    except ImportError:
        raise FaceRigError("the farm needs dask.distributed: pip install 'facerig-usd[farm]'") from None
    if scheduler:
        try:
            client = Client(scheduler, timeout="20s")
        except OSError as exc:
            raise FaceRigError(f"--scheduler {scheduler}: no dask scheduler answers there ({exc})") from None
        try:
            yield client
        finally:
            client.close()
        return
    cluster = LocalCluster(n_workers=int(local_workers or 1), threads_per_worker=1, processes=True,
                           dashboard_address=None, silence_logs=40)
    client = Client(cluster)
    try:
        yield client
    finally:
        client.close()
        cluster.close()


def _task(actor_dir: str, stage: str, name: str, settings, outside: bool) -> tuple[bool, list[str], dict | None]:
    """One scan's part of ``stage`` made on a worker: whether it was made, its problems, its summary."""
    from facerig_usd.stage import allow_outside, farm_task

    allow_outside(outside)
    with farm_task(actor_dir):
        if stage == "align":
            from facerig_usd.align.stage_tool import align_actor, alignment_summary

            results, problems = align_actor(actor_dir, scans=[name], settings=settings, jobs=1, shapes=False)
            return name in results, problems, alignment_summary(results[name]) if name in results else None
        if stage == "maps":
            from facerig_usd.maps.stage_tool import make_maps

            results, problems = make_maps(actor_dir, scans=[name], settings=settings)
            return name in results, problems, results.get(name)
    raise FaceRigError(f"no farm task for the stage '{stage}'")


def run_parts(client, actor_dir: Path, stage: str, names: list[str], settings, progress: Progress
              ) -> tuple[list[str], list[str], list[dict]]:
    """Make the parts ``names`` of ``stage`` on the cluster and compose them; returns the parts made, the problems
    and the parts' summaries."""
    from distributed import as_completed

    from facerig_usd.stage import is_outside_allowed, register_parts, stale_leftovers

    token = secrets.token_hex(4)
    futures = {}
    for name in names:
        progress.item(name, 1, "sent to the farm")
        future = client.submit(_task, str(actor_dir), stage, name, settings, is_outside_allowed(),
                               key=f"facerig-{stage}-{name}-{token}", pure=False)
        futures[future] = name
    made, problems, summaries = [], [], []
    for future in as_completed(futures):
        name = futures[future]
        try:
            done, part_problems, summary = future.result()
        except FaceRigError as exc:
            done, part_problems, summary = False, [str(exc)], None
        except Exception as exc:   # the task's worker died more often than the cluster allows, or a bug there
            done, part_problems, summary = False, [f"scan '{name}': the farm could not make it ({exc})"], None
        problems += part_problems
        if done:
            made.append(name)
            summaries.append(summary)
        progress.finish(name, "made on the farm" if done else "failed on the farm")
    made.sort(key=names.index)
    register_parts(actor_dir, stage, made)
    for leftover in stale_leftovers(actor_dir):   # what a killed worker was writing
        leftover.unlink(missing_ok=True)
    return made, problems, summaries
