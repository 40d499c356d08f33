"""The actor folder: a root ``actor.usda`` that composes one layer per pipeline stage.

Layout (paths relative to the actor folder)::

    actor.usda                  root: stage metadata, /Actor (FaceRigCaptureSessionAPI), the stage layers
    layers/<stage>.usda         what one stage tool wrote, and only that tool
    scans/<expression>.usdc     one payload per scan, so the root opens without loading the scans
    textures/...                images a stage wrote

Every write goes through :func:`write_layer` (or :func:`write_asset_layer` for payloads): the layer is built in
memory, exported beside its destination under a name of this process's own (``.<name>.<pid>-<random>.facerig-tmp``)
and renamed over it, so a crash leaves the previous layer intact and no other file is touched. Each layer
records its provenance in ``customLayerData["faceRig"]``: the tool, the package version, the parameters and the
sha256 of every input layer, which is what :func:`is_current` compares to skip a stage whose inputs did not
change. Every path a tool writes is resolved inside the actor folder (:func:`resolve_inside`), and a tool holds
the actor's lock (:func:`actor_lock`, an ``flock`` on ``.facerig.lock``) while it writes.

Reading is contained too: :func:`open_actor` refuses sublayers, references and payloads outside the actor
folder and the capture session it was ingested from, unless :func:`outside_allowed` says otherwise.
"""
from __future__ import annotations

import contextlib
import contextvars
import errno
import fcntl
import hashlib
import json
import os
import re
import secrets
import shutil
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path
from typing import TypeVar

from pxr import Gf, Sdf, Tf, Usd, UsdGeom

from facerig_usd import __version__
from facerig_usd.errors import FaceRigError
from facerig_usd.files import regular_file
from facerig_usd.pipeline import STAGE_ORDER
from facerig_usd.schema import SCHEMA_VERSION

__all__ = ["ROOT_LAYER", "ACTOR_PRIM", "STAGE_ORDER", "LOCK_FILE", "TEMP_MARK", "create_actor", "open_actor",
           "actor_dir_of", "resolve_inside", "write_layer", "write_asset_layer", "layer_provenance", "is_current",
           "file_sha256", "stage_layer_path", "actor_lock", "outside_allowed", "allowed_roots", "check_inside",
           "is_actor", "stale_leftovers", "replace_folder", "stale_layers", "remove_layers", "set_time_range",
           "composition_assets", "is_outside_allowed", "allow_outside", "SPEC_MARK", "spec_sha256",
           "input_sha256", "source_digests", "STAT_CACHE", "read_layer_fresh", "farm_task",
           "register_parts", "sync_fix_layers", "export_atomic", "FIXES_ENTRY", "FIXES_FOLDER",
           "FIX_KEY", "EDIT_SCULPT", "fix_paths", "topology_sha256", "check_rig_topology", "is_composed"]

T = TypeVar("T")

ROOT_LAYER = "actor.usda"
ACTOR_PRIM = "/Actor"
LOCK_FILE = ".facerig.lock"
TEMP_MARK = ".facerig-tmp"
"""Part of the name of every temporary file a writer makes; a killed writer's leftovers are known by it."""

_allow_outside: contextvars.ContextVar[bool] = contextvars.ContextVar("facerig_allow_outside", default=False)
_held_locks: dict[Path, list] = {}  # actor folder -> [open lock file, depth]: the lock is reentrant in-process
_farm_task: contextvars.ContextVar[Path | None] = contextvars.ContextVar("facerig_farm_task", default=None)


@contextlib.contextmanager
def farm_task(actor_dir: Path | str) -> Iterator[None]:
    """Within this block (a farm worker's task), this process writes parts of ``actor_dir``
    (``layers/<stage>/<part>.usda``, each atomically) on behalf of the build that holds the actor's lock: it does
    not take the lock, does not register its parts in their stage's index (the build does, once the task is
    back) and may write no stage-level layer."""
    token = _farm_task.set(Path(actor_dir).resolve())
    try:
        yield
    finally:
        _farm_task.reset(token)


def register_parts(actor_dir: Path | str, stage_name: str, parts: list[str]) -> None:
    """Compose ``parts`` of ``stage_name`` (written by farm tasks) in the stage's index layer."""
    actor_dir = Path(actor_dir).resolve()
    with actor_lock(actor_dir):
        for part in parts:
            _register_part(actor_dir, stage_name, part)


@contextlib.contextmanager
def outside_allowed(allowed: bool = True) -> Iterator[None]:
    """Within this block, actors may compose layers and read files outside their folder and session."""
    token = _allow_outside.set(allowed)
    try:
        yield
    finally:
        _allow_outside.reset(token)


def is_outside_allowed() -> bool:
    """Whether :func:`outside_allowed` is in force here (a worker process is told it with :func:`allow_outside`)."""
    return _allow_outside.get()


def allow_outside(allowed: bool) -> None:
    """Set :func:`outside_allowed` for the rest of this thread: a worker process, told what its parent allows."""
    _allow_outside.set(allowed)


def replace_folder(folder: Path, write_files: Callable[[Path], None], then: Callable[[], T]) -> T:
    """Replace ``folder`` whole: ``write_files`` fills a fresh folder beside it (temporary names of this process's
    own), which is swapped for the old one; then ``then`` runs (it writes the layer that names the files) and
    its result is returned. A failure in either leaves the old folder as it was. Call with the actor's lock held."""
    folder = Path(folder)
    token = f"{os.getpid()}-{secrets.token_hex(4)}"
    fresh = folder.parent / f".{folder.name}.{token}{TEMP_MARK}"
    old = folder.parent / f".{folder.name}.{token}.old{TEMP_MARK}"
    try:
        fresh.mkdir(parents=True)
        write_files(fresh)
        if folder.exists():
            os.replace(folder, old)
        os.replace(fresh, folder)
        try:
            return then()
        except BaseException:
            shutil.rmtree(folder, ignore_errors=True)
            if old.exists():
                os.replace(old, folder)
            raise
    finally:
        shutil.rmtree(fresh, ignore_errors=True)
        shutil.rmtree(old, ignore_errors=True)


def is_actor(folder: Path) -> bool:
    return (Path(folder) / ROOT_LAYER).is_file()


def stale_leftovers(folder: Path) -> list[Path]:
    """The temporary files killed writers left under ``folder`` (call with the actor's lock held)."""
    folder = Path(folder)
    if not folder.is_dir():
        return []
    return sorted(p for p in folder.rglob(f".*{TEMP_MARK}*") if p.is_file())


@contextlib.contextmanager
def actor_lock(actor_dir: Path, *, create: bool = False) -> Iterator[Path]:
    """Hold the actor folder's write lock (reentrant within a process); a second process is refused with a
    message naming the holder. On first taking it, the temporary files that killed writers left are removed.
    The lock file is removed on release, so one left behind marks a writer that was killed. Only ``create``
    (an ingest making the actor) makes the folder; otherwise a folder that is not there is refused, and a typo
    in the path creates nothing."""
    actor_dir = Path(actor_dir).resolve()
    if not create and not actor_dir.is_dir():
        raise FaceRigError(f"{actor_dir / ROOT_LAYER}: no such file (no actor folder at {actor_dir}; make one with "
                           "facerig ingest)")
    if _farm_task.get() == actor_dir:   # a farm task: its client holds the lock for it
        yield actor_dir
        return
    held = _held_locks.get(actor_dir)
    if held is not None:
        held[1] += 1
        try:
            yield actor_dir
        finally:
            held[1] -= 1
        return
    lock_path = actor_dir / LOCK_FILE
    while True:
        try:
            actor_dir.mkdir(parents=True, exist_ok=True)
            handle = open(lock_path, "a+")
        except OSError as exc:
            raise FaceRigError(f"{actor_dir}: cannot write here ({exc.strerror})") from None
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            handle.seek(0)
            holder = handle.read().strip() or "unknown"
            handle.close()
            if exc.errno in (errno.EAGAIN, errno.EACCES):
                raise FaceRigError(f"{actor_dir}: another facerig process (pid {holder}) is writing this actor; "
                                   "wait for it to finish") from None
            raise FaceRigError(f"{actor_dir}: cannot lock the actor ({exc.strerror})") from None
        try:   # the holder before us may have removed the file between our open and our lock: lock the new one
            if os.stat(lock_path).st_ino == os.fstat(handle.fileno()).st_ino:
                break
        except FileNotFoundError:
            pass
        handle.close()
    handle.seek(0)
    handle.truncate()
    handle.write(str(os.getpid()))
    handle.flush()
    for leftover in stale_leftovers(actor_dir):
        leftover.unlink(missing_ok=True)
    _held_locks[actor_dir] = [handle, 1]
    try:
        yield actor_dir
    finally:
        del _held_locks[actor_dir]
        with contextlib.suppress(FileNotFoundError):
            lock_path.unlink()   # while still held; a killed process leaves it, and so says it did not finish
        handle.close()  # releases the flock


def resolve_inside(root: Path, relative: str | os.PathLike) -> Path:
    """``root / relative``, refused when it would leave ``root`` (``../x``, an absolute path, a symlink out)."""
    root = Path(root).resolve()
    candidate = (root / relative).resolve()
    if candidate != root and root not in candidate.parents:
        raise FaceRigError(f"{relative}: path leaves the actor folder {root}; refusing to write there")
    return candidate


_file_digests: dict[tuple[str, int, int, int], str] = {}


def file_sha256(path: Path) -> str:
    """The file's sha256, read once per process while its inode, size and mtime stay (an atomic rewrite changes
    them): a build compares every scan's part with the neutral's payload and texture, which are read once."""
    path = Path(path)
    info = path.stat()
    key = (str(path.resolve()), info.st_ino, info.st_size, info.st_mtime_ns)
    if key not in _file_digests:
        digest = hashlib.sha256()
        with open(path, "rb") as handle:
            for block in iter(lambda: handle.read(1 << 20), b""):
                digest.update(block)
        _file_digests[key] = digest.hexdigest()
    return _file_digests[key]


STAT_CACHE = ".facerig-stat.json"
"""Beside the root: the size, mtime and sha256 of each source file last hashed, so that a rerun hashes only the
files whose size or mtime changed (as git's index does)."""


def source_digests(actor_dir: Path, paths: list[Path]) -> dict[str, str]:
    """The sha256 of each file, keyed by its path relative to the actor folder (the form provenance records);
    a file whose size and mtime match :data:`STAT_CACHE` is not read again."""
    actor_dir = Path(actor_dir)
    cache_path = actor_dir / STAT_CACHE
    try:
        cache = json.loads(cache_path.read_text()) if cache_path.is_file() else {}
    except (OSError, ValueError):
        cache = {}
    out, changed = {}, False
    for path in paths:
        path = Path(path).resolve()
        relative = os.path.relpath(path, actor_dir).replace(os.sep, "/")
        try:
            info = path.stat()
        except OSError as exc:
            raise FaceRigError(f"{path}: {exc.strerror.lower() if exc.strerror else exc}") from None
        key = str(path)
        known = cache.get(key)
        if known and known["size"] == info.st_size and known["mtime_ns"] == info.st_mtime_ns:
            out[relative] = known["sha256"]
            continue
        out[relative] = file_sha256(path)
        cache[key] = {"size": info.st_size, "mtime_ns": info.st_mtime_ns, "sha256": out[relative]}
        changed = True
    if changed and actor_dir.is_dir():
        temporary = actor_dir / f".{STAT_CACHE}.{os.getpid()}{TEMP_MARK}"
        temporary.write_text(json.dumps(cache, indent=0, sort_keys=True))
        os.replace(temporary, cache_path)
    return out


def stage_layer_path(actor_dir: Path, stage_name: str, part: str | None = None) -> Path:
    """``layers/<stage>.usda``, or ``layers/<stage>/<part>.usda`` for one part of a stage (one scan's layer)."""
    if stage_name not in STAGE_ORDER:
        raise FaceRigError(f"unknown pipeline stage '{stage_name}' (known: {', '.join(STAGE_ORDER)})")
    if part is None:
        return resolve_inside(actor_dir, f"layers/{stage_name}.usda")
    if not part.isidentifier():
        raise FaceRigError(f"'{part}' cannot name a layer: use ASCII letters, digits and _")
    return resolve_inside(actor_dir, f"layers/{stage_name}/{part}.usda")


def actor_dir_of(stage: Usd.Stage) -> Path:
    return Path(stage.GetRootLayer().realPath).parent


def _set_stage_metadata(layer: Sdf.Layer, up_axis: str, meters_per_unit: float, fps: float) -> None:
    layer.pseudoRoot.SetInfo(UsdGeom.Tokens.upAxis, up_axis)
    layer.pseudoRoot.SetInfo(UsdGeom.Tokens.metersPerUnit, meters_per_unit)
    layer.timeCodesPerSecond = fps
    layer.framesPerSecond = fps
    layer.defaultPrim = ACTOR_PRIM.lstrip("/")


def _file_mode() -> int:
    """The mode a new file gets from the umask (0666 & ~umask), as any other program's files."""
    mask = os.umask(0)
    os.umask(mask)
    return 0o666 & ~mask


def _atomic_export(layer: Sdf.Layer, destination: Path) -> None:
    """Export ``layer`` to ``destination`` through a temporary file of this process's own in the same folder
    and a rename; only that temporary is ever removed. Layers already open at ``destination`` are reloaded."""
    try:
        destination.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise FaceRigError(f"{destination.parent}: cannot create the folder ({exc.strerror})") from None
    # the format comes from the last suffix, so the temporary keeps the destination's
    tmp = destination.parent / (f".{destination.name}.{os.getpid()}-{secrets.token_hex(4)}{TEMP_MARK}"
                                f"{destination.suffix}")
    try:
        try:
            exported = layer.Export(str(tmp))
        except Tf.ErrorException as exc:
            raise FaceRigError(f"{destination}: could not be written ({_first_line(exc)})") from None
        if not exported:
            raise FaceRigError(f"{destination}: could not be written")
        os.chmod(tmp, _file_mode())
        os.replace(tmp, destination)
    except PermissionError as exc:
        raise FaceRigError(f"{destination}: cannot be written ({exc.strerror})") from None
    finally:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
    opened = Sdf.Layer.Find(str(destination))
    if opened is not None:
        opened.Reload(force=True)


def create_actor(actor_dir: Path, actor: str, *, meters_per_unit: float = 0.001, up_axis: str = "Y",
                 fps: float = 30.0, capture_units: str = "mm", camera_count: int = 0,
                 camera_resolution: tuple[int, int] = (0, 0), overwrite: bool = False,
                 manifest: Path | None = None) -> Path:
    """Create an actor folder with its root ``actor.usda``; returns the root's path.

    Refuses to replace an existing actor unless ``overwrite``; the root keeps the stage layers it composes.
    ``manifest``: the capture session's manifest it is made from, recorded (``faceRig:manifest``) so that the
    actor may read the files of that session.
    """
    actor_dir = Path(actor_dir).resolve()
    root_path = actor_dir / ROOT_LAYER
    if root_path.exists() and not overwrite:
        raise FaceRigError(f"{root_path}: an actor already exists here (pass overwrite to replace its root)")
    if up_axis not in ("Y", "Z"):
        raise FaceRigError(f"upAxis must be 'Y' or 'Z', not '{up_axis}'")
    layer = Sdf.Layer.CreateAnonymous(".usda")
    _set_stage_metadata(layer, up_axis, meters_per_unit, fps)
    kept: list[str] = []
    if root_path.exists():
        try:
            existing = Sdf.Layer.FindOrOpen(str(root_path))
        except Tf.ErrorException:
            existing = None  # a truncated root from a killed run: replaced whole
        if existing is not None:  # held in a name: the list editor expires with its layer
            kept = [p for p in existing.subLayerPaths]
            if existing.HasStartTimeCode() and existing.HasEndTimeCode():   # the solve's; it may not run again
                layer.startTimeCode, layer.endTimeCode = existing.startTimeCode, existing.endTimeCode
    stage = Usd.Stage.Open(layer)   # before the sublayers: relative to an anonymous layer, they would not resolve
    prim = UsdGeom.Xform.Define(stage, ACTOR_PRIM).GetPrim()
    Usd.ModelAPI(prim).SetKind("component")
    prim.ApplyAPI("FaceRigCaptureSessionAPI")
    prim.GetAttribute("faceRig:schemaVersion").Set(SCHEMA_VERSION)
    prim.GetAttribute("faceRig:actor").Set(actor)
    prim.GetAttribute("faceRig:captureUnits").Set(capture_units)
    prim.GetAttribute("faceRig:cameraCount").Set(int(camera_count))
    prim.GetAttribute("faceRig:cameraResolution").Set(Gf.Vec2i(*(int(v) for v in camera_resolution)))
    if manifest is not None:
        prim.GetAttribute("faceRig:manifest").Set(Sdf.AssetPath(
            os.path.relpath(Path(manifest).resolve(), actor_dir).replace(os.sep, "/")))
    del prim, stage                 # no stage recomposes when the sublayers come back
    layer.subLayerPaths = kept
    with actor_lock(actor_dir, create=True):
        _atomic_export(layer, root_path)
    return root_path


def allowed_roots(root_layer: Sdf.Layer) -> list[Path]:
    """The folders an actor may read from: its own, and the capture session's that its root records in
    ``/Actor.faceRig:manifest`` (when that names a regular file)."""
    actor_dir = Path(root_layer.realPath).resolve().parent
    roots = [actor_dir]
    spec = root_layer.GetAttributeAtPath(f"{ACTOR_PRIM}.faceRig:manifest")
    value = spec.default if spec is not None else None
    if isinstance(value, Sdf.AssetPath) and value.path:
        manifest = (actor_dir / value.path).resolve()
        if manifest.is_file():
            roots.append(manifest.parent)
    return roots


def check_inside(path: Path | str, roots: list[Path], what: str) -> Path:
    """``path`` resolved (symlinks followed), refused unless it lies in one of ``roots`` or
    :func:`outside_allowed` is in force."""
    resolved = Path(path).resolve()
    if _allow_outside.get() or any(resolved == r or r in resolved.parents for r in roots):
        return resolved
    raise FaceRigError(f"{what} {path} lies outside the actor folder {roots[0]}"
                       + (f" and its capture session {roots[1]}" if len(roots) > 1 else "")
                       + "; refusing to read it (pass --allow-outside to allow this)")


def composition_assets(layer: Sdf.Layer) -> list[str]:
    """The asset paths ``layer`` composes (its sublayers, then every reference and payload of its prims and their
    variants), as ``Sdf.Layer.GetCompositionAssetDependencies`` gives them, gathered by a walk with a stack of its
    own: that call recurses in C++ and dies (SIGSEGV) on a layer of some 20,000 nested prims."""
    found = dict.fromkeys(p for p in layer.subLayerPaths if p)
    stack = list(layer.pseudoRoot.nameChildren.values())
    while stack:
        spec = stack.pop()
        for items in (spec.referenceList, spec.payloadList):
            for item in items.GetAddedOrExplicitItems():
                if item.assetPath:
                    found.setdefault(item.assetPath)
        for variant_set in spec.variantSets.values():
            stack.extend(v.primSpec for v in variant_set.variants.values() if v.primSpec)
        stack.extend(spec.nameChildren.values())
    return list(found)


def _check_layer_tree(layer: Sdf.Layer, roots: list[Path], seen: set[str]) -> None:
    """Every sublayer, reference and payload of ``layer`` and of the layers it composes: inside ``roots``,
    and each sublayer present and readable."""
    if layer.identifier in seen:
        return
    seen.add(layer.identifier)
    sublayers = set(layer.subLayerPaths)
    for dependency in composition_assets(layer):
        resolved = layer.ComputeAbsolutePath(dependency)
        kind = "sublayer" if dependency in sublayers else "referenced layer"
        check_inside(resolved, roots, f"{layer.realPath or layer.identifier}: {kind}")
        if not Path(resolved).exists():
            if kind == "sublayer":
                raise FaceRigError(f"{layer.realPath}: sublayer {dependency} is missing ({resolved})")
            continue  # a missing payload is reported by the validators
        try:
            child = Sdf.Layer.FindOrOpen(resolved)
        except Tf.ErrorException as exc:
            raise FaceRigError(f"{resolved}: {kind} of {layer.realPath} is not a readable USD layer "
                               f"({_first_line(exc)})") from None
        if child is None:
            raise FaceRigError(f"{resolved}: {kind} of {layer.realPath} is not a readable USD layer")
        _check_layer_tree(child, roots, seen)


def open_actor(path: Path | str, *, load_payloads: bool = True) -> Usd.Stage:
    """Open an actor stage (its folder or any root layer), checking what a tool needs before it reads.

    Raises FaceRigError naming the file for: a missing path, a file that is not a USD layer, a missing or
    unreadable sublayer, a sublayer, reference or payload outside the actor folder and its capture session
    (unless :func:`outside_allowed`), no defaultPrim, or a FaceRig schema version newer than this package
    knows. Symlinks in ``path`` are resolved first, so every tool sees each layer under one name.
    """
    path = Path(path).resolve()
    if path.is_dir():
        path = path / ROOT_LAYER
    if not path.exists():
        raise FaceRigError(f"{path}: no such file")
    regular_file(path, "actor root layer")
    try:
        layer = Sdf.Layer.FindOrOpen(str(path))
    except Tf.ErrorException as exc:
        raise FaceRigError(f"{path}: not a readable USD layer ({_first_line(exc)})") from None
    if layer is None:
        raise FaceRigError(f"{path}: not a readable USD layer")
    _check_layer_tree(layer, allowed_roots(layer), set())
    load = Usd.Stage.LoadAll if load_payloads else Usd.Stage.LoadNone
    try:
        stage = Usd.Stage.Open(layer, load)
    except Tf.ErrorException as exc:
        raise FaceRigError(f"{path}: cannot be composed ({_first_line(exc)})") from None
    default = stage.GetDefaultPrim()
    if not default:
        raise FaceRigError(f"{path}: no defaultPrim; an actor stage needs one (for example {ACTOR_PRIM})")
    if default.HasAPI("FaceRigCaptureSessionAPI"):
        version = default.GetAttribute("faceRig:schemaVersion").Get()
        if version is not None and version > SCHEMA_VERSION:
            raise FaceRigError(
                f"{path}: {default.GetPath()} was written with FaceRig schema version {version}; this "
                f"facerig-usd {__version__} knows versions up to {SCHEMA_VERSION}: upgrade facerig-usd")
    return stage


def _first_line(exc: Exception) -> str:
    """The human part of a Tf error, without the C++ locations: the message that names the file, line and column
    (a text parse error; its grammar-rule noise cut), with the parser's own explanation beside it, else the last
    message."""
    segments = [seg for seg in re.split(r"\n?\s*Error in '[^']*' at line \d+ in file [^:]* : ", str(exc))]
    messages = [seg.strip().strip("'").strip() for seg in segments[1:] if seg.strip().strip("'").strip()]
    if not messages:
        lines = [line.strip() for line in str(exc).splitlines() if line.strip()]
        return lines[-1] if lines else type(exc).__name__
    located = next((m for m in messages if re.search(r":\d+:\d+: ", m)), None)
    if located is None:
        return " ".join(messages[-1].split())
    located = re.sub(r"parse error matching .* at (''|'[^']*') in", r"parse error at \1 in", located, flags=re.S)
    others = [m for m in messages if m is not located and not re.search(r":\d+:\d+: ", m)]
    return " ".join(located.split()) + (f" ({' '.join(others[0].split())})" if others else "")


def _rewrite(layer: Sdf.Layer, destination: Path, edit: Callable[[Sdf.Layer], None]) -> None:
    """``layer`` copied, changed by ``edit``, and written over ``destination`` atomically (never edited in place:
    another reader may hold it open)."""
    updated = Sdf.Layer.CreateAnonymous(".usda")
    updated.TransferContent(layer)
    edit(updated)
    _atomic_export(updated, destination)


def _register_sublayer(actor_dir: Path, stage_name: str) -> None:
    """Make the root compose ``layers/<stage>.usda``, keeping STAGE_ORDER (later stages stronger)."""
    root_path = actor_dir / ROOT_LAYER
    root = Sdf.Layer.FindOrOpen(str(root_path))
    if root is None:
        raise FaceRigError(f"{root_path}: no actor root here (create it with `facerig ingest` first)")
    entry = f"./layers/{stage_name}.usda"
    paths = list(root.subLayerPaths)
    if entry in paths:
        return
    paths.append(entry)
    _rewrite(root, root_path, lambda updated: setattr(updated, "subLayerPaths", _stack_order(paths)))


FIXES_FOLDER = "layers/fixes"
"""Artists' fix layers (:mod:`facerig_usd.edit.fixes`), the strongest of the stack."""
FIXES_ENTRY = f"./{FIXES_FOLDER}/"
FIX_KEY = "faceRigFix"
"""The key of a fix layer's ``customLayerData`` that records what it was made on."""
EDIT_SCULPT = "edits/neutral.usdc"
"""The sculpted neutral that ``facerig edit neutral`` keeps (:mod:`facerig_usd.edit.stage_tool`)."""


def fix_paths(actor_dir: Path | str) -> list[Path]:
    """The fix layers in the actor's ``layers/fixes/``, in name order (weakest first)."""
    folder = Path(actor_dir) / FIXES_FOLDER
    return sorted(folder.glob("*.usda")) if folder.is_dir() else []


def topology_sha256(point_count: int, triangles) -> str:
    """A hash of a mesh's topology: its point count and its triangles' vertex indices."""
    import numpy as np

    digest = hashlib.sha256(np.int64(point_count).tobytes())
    digest.update(np.ascontiguousarray(triangles, np.int32).tobytes())
    return digest.hexdigest()


def check_rig_topology(actor_dir: Path | str, point_count: int, triangles) -> None:
    """FaceRigError naming every fix layer and the sculpted neutral made on a rig of another topology than this
    one (their per-vertex opinions would land on other vertices); nothing when the actor has none."""
    actor_dir = Path(actor_dir)
    now = topology_sha256(point_count, triangles)
    refused = []
    for path in fix_paths(actor_dir):
        layer = Sdf.Layer.FindOrOpen(str(path))
        recorded = dict(layer.customLayerData.get(FIX_KEY, {})).get("rigTopology") if layer is not None else None
        if recorded and recorded != now:
            refused.append(path.relative_to(actor_dir).as_posix())
    sculpt = actor_dir / EDIT_SCULPT
    recorded = layer_provenance(sculpt) if sculpt.is_file() else None
    if recorded and recorded["parameters"].get("rigTopology") not in (None, now):
        refused.append(EDIT_SCULPT)
    if refused:
        raise FaceRigError(f"{actor_dir}: the new rig's topology ({point_count} points, {len(triangles)} triangles) "
                           f"is not the one {', '.join(refused)} {'was' if len(refused) == 1 else 'were'} made on; "
                           "their per-vertex opinions would land on other vertices. Port them to the new rig or "
                           "move them out of the actor, then ingest again")


def _stack_order(paths: list[str]) -> list[str]:
    """The root's sublayers strongest first: the fix layers (a later name stronger), then the stage layers in
    STAGE_ORDER (a later stage stronger), then anything else the root composed."""
    rank = {f"./layers/{name}.usda": i for i, name in enumerate(STAGE_ORDER)}
    fixes = sorted((p for p in paths if p.startswith(FIXES_ENTRY)), reverse=True)
    stages = sorted((p for p in paths if not p.startswith(FIXES_ENTRY)), key=lambda p: -rank.get(p, -1))
    return fixes + stages


def sync_fix_layers(actor_dir: Path | str) -> list[str]:
    """Make the root compose exactly the fix layers in ``layers/fixes/`` (strongest of all; one an artist deleted
    is no longer composed); returns their entries. Writes the root only when that changes it."""
    actor_dir = Path(actor_dir)
    root_path = actor_dir / ROOT_LAYER
    root = Sdf.Layer.FindOrOpen(str(root_path))
    if root is None:
        raise FaceRigError(f"{root_path}: no actor root here")
    folder = actor_dir / FIXES_ENTRY
    present = [f"{FIXES_ENTRY}{p.name}" for p in sorted(folder.glob("*.usda"))] if folder.is_dir() else []
    paths = [p for p in root.subLayerPaths if not p.startswith(FIXES_ENTRY)] + present
    ordered = _stack_order(paths)
    if ordered != list(root.subLayerPaths):
        _rewrite(root, root_path, lambda updated: setattr(updated, "subLayerPaths", ordered))
    return present


def export_atomic(layer: Sdf.Layer, destination: Path) -> None:
    """Write ``layer`` to ``destination`` atomically (a reader sees the old file or the new, never half)."""
    _atomic_export(layer, Path(destination))


def set_time_range(actor_dir: Path, start: float | None, end: float | None) -> None:
    """Author ``startTimeCode``/``endTimeCode`` on the actor's root layer (a DCC reads the playback range only
    there: Blender copies these two and ignores the rest); None clears them."""
    root_path = Path(actor_dir) / ROOT_LAYER
    root = Sdf.Layer.FindOrOpen(str(root_path))
    if root is None:
        raise FaceRigError(f"{root_path}: no actor root here (create it with `facerig ingest` first)")
    if start is None or end is None:
        if not root.HasStartTimeCode() and not root.HasEndTimeCode():
            return
    elif root.HasStartTimeCode() and root.HasEndTimeCode() and \
            (root.startTimeCode, root.endTimeCode) == (float(start), float(end)):
        return
    def edit(updated: Sdf.Layer) -> None:
        if start is None or end is None:
            updated.ClearStartTimeCode()
            updated.ClearEndTimeCode()
        else:
            updated.startTimeCode, updated.endTimeCode = float(start), float(end)
    _rewrite(root, root_path, edit)


SPEC_MARK = "#"
"""An input named ``<file>#<prim path>`` is one prim's specs in that layer, not the whole file (see
:func:`spec_sha256`): the ingest layer holds every scan and every take, and a part that reads one scan must not
go stale when another scan or a take changes."""


_fresh_layers: dict[str, tuple[tuple[int, int], Sdf.Layer]] = {}


def read_layer_fresh(path: Path) -> Sdf.Layer | None:
    """The layer as the file holds it now (never a copy some stage of this process still holds, which may predate
    the file), read again only when the file's size or mtime changed; None when it is not there. Do not edit it."""
    try:
        info = Path(path).stat()
    except OSError:
        return None
    key, stamp = str(Path(path).resolve()), (info.st_mtime_ns, info.st_size)
    known = _fresh_layers.get(key)
    if known is None or known[0] != stamp:
        layer = Sdf.Layer.OpenAsAnonymous(key)
        if layer is None:
            return None
        _fresh_layers.pop(key, None)
        while len(_fresh_layers) >= 8:   # the oldest out: a take's layer may hold megabytes
            _fresh_layers.pop(next(iter(_fresh_layers)))
        known = _fresh_layers[key] = (stamp, layer)
    return known[1]


def spec_sha256(layer_path: Path, prim_path: str) -> str | None:
    """The sha256 of the specs a layer holds at ``prim_path`` and below (the prim exported alone into an empty
    layer); None when the layer or the prim is not there."""
    layer = read_layer_fresh(layer_path)
    if layer is None or not layer.GetPrimAtPath(prim_path):
        return None
    alone = Sdf.Layer.CreateAnonymous(".usda")
    Sdf.CreatePrimInLayer(alone, Sdf.Path(prim_path).GetParentPath())
    Sdf.CopySpec(layer, prim_path, alone, prim_path)
    return hashlib.sha256(alone.ExportToString().encode()).hexdigest()


def input_sha256(actor_dir: Path, name: str, path: Path | None = None) -> str | None:
    """The digest of the input ``name`` (a path relative to the actor folder, or ``<file>#<prim path>``) as a
    layer's provenance records it; None when it is not there. ``path``: where the file is, when not at
    ``actor_dir / name``."""
    file_part, mark, prim_path = name.partition(SPEC_MARK)
    target = Path(path) if path is not None else Path(actor_dir) / file_part
    if mark:
        return spec_sha256(target, prim_path)
    return file_sha256(target) if target.is_file() else None


def _provenance(tool: str, parameters: Mapping, inputs: Mapping[str, Path]) -> dict:
    digests = {}
    for name, path in sorted(inputs.items()):
        digest = input_sha256(Path(path).parent, name, Path(path))   # the path given: the folder is not used
        if digest is None:
            raise FaceRigError(f"{path}: an input of {tool} is not there ({name})")
        digests[name] = digest
    return {
        "tool": tool,
        "version": __version__,
        "schemaVersion": SCHEMA_VERSION,
        # JSON text: a VtDictionary cannot hold None or mixed lists, and the text compares exactly.
        "parameters": json.dumps(dict(parameters), sort_keys=True, default=str),
        "inputs": digests,
    }


def _layer_like(template: Sdf.Layer | None, name: str) -> Sdf.Layer:
    """An empty in-memory layer with the stage metadata of the actor's root ``template``."""
    layer = Sdf.Layer.CreateAnonymous(f"{name}.usda")
    if template is not None:
        _set_stage_metadata(layer, template.pseudoRoot.GetInfo(UsdGeom.Tokens.upAxis) or "Y",
                            template.pseudoRoot.GetInfo(UsdGeom.Tokens.metersPerUnit) or 0.01,
                            template.timeCodesPerSecond)
    return layer


def _export_with_provenance(layer: Sdf.Layer, destination: Path, tool: str, parameters: Mapping | None,
                            inputs: Mapping[str, Path] | None) -> None:
    data = dict(layer.customLayerData)
    data["faceRig"] = _provenance(tool, parameters or {}, inputs or {})
    layer.customLayerData = data
    _atomic_export(layer, destination)


@contextlib.contextmanager
def _layer_stage(stage_name: str, template: Sdf.Layer | None) -> Iterator[Usd.Stage]:
    layer = _layer_like(template, stage_name)
    # LoadNone: payloads authored here point at files relative to the destination, not to this anonymous layer.
    yield Usd.Stage.Open(layer, Usd.Stage.LoadNone)


def _register_part(actor_dir: Path, stage_name: str, part: str) -> None:
    """Make ``layers/<stage>.usda`` an index that sublayers ``layers/<stage>/<part>.usda`` (parts sorted)."""
    index_path = stage_layer_path(actor_dir, stage_name)
    existing = Sdf.Layer.FindOrOpen(str(index_path)) if index_path.exists() else None
    entry = f"./{stage_name}/{part}.usda"
    paths = list(existing.subLayerPaths) if existing is not None else []
    if entry not in paths or existing is None:
        index = _layer_like(Sdf.Layer.FindOrOpen(str(actor_dir / ROOT_LAYER)), stage_name)
        index.subLayerPaths = sorted(set(paths) | {entry})
        _export_with_provenance(index, index_path, stage_name, {"index": True}, {})
    _register_sublayer(actor_dir, stage_name)


@contextlib.contextmanager
def write_layer(actor_dir: Path, stage_name: str, *, parameters: Mapping | None = None,
                inputs: Mapping[str, Path] | None = None, part: str | None = None) -> Iterator[Usd.Stage]:
    """Build the layer of one pipeline stage and replace ``layers/<stage>.usda`` atomically on success.

    Yields a stage on an empty in-memory layer with the actor's metadata; author ``over``/``def`` prims under
    ``/Actor`` there. Read inputs from :func:`open_actor`. Nothing is written if the block raises.
    ``inputs`` maps a name to an input file whose hash goes into the provenance (default: every stage layer
    the root composes before this one; not the root itself, whose sublayer list changes as stages run).
    ``part`` writes ``layers/<stage>/<part>.usda`` instead, composed by the stage's index layer, so that a stage
    working per scan can rerun one scan without touching the others.
    """
    actor_dir = Path(actor_dir).resolve()
    destination = stage_layer_path(actor_dir, stage_name, part)
    root_path = actor_dir / ROOT_LAYER
    template = Sdf.Layer.FindOrOpen(str(root_path)) if root_path.exists() else None
    if template is None:
        raise FaceRigError(f"{root_path}: no actor root here")
    farm = _farm_task.get() == actor_dir
    if farm and part is None:
        raise FaceRigError(f"{destination}: a farm task writes only parts (layers/<stage>/<part>.usda), not the "
                           f"stage layer of {stage_name}")
    with actor_lock(actor_dir):
        if inputs is None:
            inputs = _upstream_layers(actor_dir, stage_name)
        with _layer_stage(stage_name, template) as stage:
            stage.OverridePrim(ACTOR_PRIM)
            yield stage
            layer = stage.GetRootLayer()
            actor_spec = layer.GetPrimAtPath(ACTOR_PRIM)
            if actor_spec and not actor_spec.typeName:
                actor_spec.specifier = Sdf.SpecifierOver  # the root defines /Actor; a stage layer only adds to it
            _export_with_provenance(layer, destination, stage_name, parameters, inputs)
        if part is None:
            _register_sublayer(actor_dir, stage_name)
        elif not farm:
            _register_part(actor_dir, stage_name, part)


@contextlib.contextmanager
def write_asset_layer(actor_dir: Path, relative: str, *, parameters: Mapping | None = None,
                      inputs: Mapping[str, Path] | None = None) -> Iterator[Usd.Stage]:
    """Like :func:`write_layer` for a payload or other asset layer at ``relative`` (not composed by the root)."""
    actor_dir = Path(actor_dir).resolve()
    destination = resolve_inside(actor_dir, relative)
    template = Sdf.Layer.FindOrOpen(str(actor_dir / ROOT_LAYER)) if (actor_dir / ROOT_LAYER).exists() else None
    with actor_lock(actor_dir), _layer_stage(destination.stem, template) as stage:
        yield stage
        _export_with_provenance(stage.GetRootLayer(), destination, destination.stem, parameters, inputs)


def _upstream_layers(actor_dir: Path, stage_name: str) -> dict[str, Path]:
    """Every stage layer before ``stage_name``, and the parts an index layer composes: rewriting one scan's
    part leaves its stage's index unchanged, so the index's hash alone would not see it."""
    inputs = {}
    for name in STAGE_ORDER[:STAGE_ORDER.index(stage_name)]:
        path = actor_dir / "layers" / f"{name}.usda"
        if not path.exists():
            continue
        inputs[f"layers/{name}.usda"] = path
        layer = Sdf.Layer.FindOrOpen(str(path))
        for entry in layer.subLayerPaths if layer is not None else []:
            if entry.startswith(f"./{name}/"):
                part = path.parent / entry
                if part.exists():
                    inputs[f"layers/{entry[2:]}"] = part
    return inputs


def layer_provenance(path: Path) -> dict | None:
    """The ``faceRig`` provenance of a written layer, or None when it has none; parameters decoded."""
    layer = Sdf.Layer.FindOrOpen(str(path))
    if layer is None:
        return None
    data = layer.customLayerData.get("faceRig")
    if data is None:
        return None
    data = dict(data)
    data["parameters"] = json.loads(data.get("parameters", "{}"))
    data["inputs"] = dict(data.get("inputs", {}))
    return data


def is_current(actor_dir: Path, stage_name: str, *, parameters: Mapping | None = None,
               inputs: Mapping[str, Path] | None = None, part: str | None = None) -> bool:
    """True when ``layers/<stage>.usda`` (``layers/<stage>/<part>.usda`` for one ``part``) exists and was made
    from these parameters and unchanged inputs."""
    actor_dir = Path(actor_dir)
    destination = stage_layer_path(actor_dir, stage_name, part)
    if not destination.exists() or not is_composed(actor_dir, stage_name, part):
        return False
    recorded = layer_provenance(destination)
    if recorded is None or recorded.get("version") != __version__:
        return False
    if inputs is None:
        inputs = _upstream_layers(actor_dir, stage_name)
    expected = _provenance(stage_name, parameters or {}, inputs)
    return (recorded["inputs"] == expected["inputs"]
            and recorded["parameters"] == json.loads(expected["parameters"]))


def is_composed(actor_dir: Path | str, stage_name: str, part: str | None = None) -> bool:
    """Whether the actor's root composes ``layers/<stage>.usda`` (and that index ``<stage>/<part>.usda``): a
    layer written by a writer killed before it registered it is on disk but not in the actor."""
    actor_dir = Path(actor_dir)
    root = read_layer_fresh(actor_dir / ROOT_LAYER)
    if root is None or f"./layers/{stage_name}.usda" not in root.subLayerPaths:
        return False
    if part is None:
        return True
    index = read_layer_fresh(actor_dir / "layers" / f"{stage_name}.usda")
    return index is not None and f"./{stage_name}/{part}.usda" in index.subLayerPaths


def _composed_stage_layers(actor_dir: Path) -> list[Path]:
    """The stage layers the actor's root composes (``layers/<stage>.usda``) and the parts each index composes."""
    root = Sdf.Layer.FindOrOpen(str(actor_dir / ROOT_LAYER))
    out = []
    for entry in list(root.subLayerPaths) if root is not None else []:
        path = actor_dir / entry
        if not entry.startswith("./layers/") or not path.is_file():
            continue
        out.append(path)
        layer = Sdf.Layer.FindOrOpen(str(path))
        for sub in list(layer.subLayerPaths) if layer is not None else []:
            if (path.parent / sub).is_file():
                out.append(path.parent / sub)
    return out


def stale_layers(actor_dir: Path | str) -> list[tuple[str, str]]:
    """``(layer, why)`` for every stage layer or part the actor composes whose inputs, as its provenance records
    them, have changed or gone since it was written (a re-ingest of another session, a hand-edited layer); the
    layer relative to the actor folder. Reads the provenance and the inputs' hashes; runs nothing."""
    actor_dir = Path(actor_dir).resolve()
    digests: dict[str, str | None] = {}

    def digest(name: str) -> str | None:
        if name not in digests:
            digests[name] = input_sha256(actor_dir, name)
        return digests[name]

    found = []
    for path in _composed_stage_layers(actor_dir):
        recorded = layer_provenance(path)
        if not recorded:
            continue
        gone, changed = [], []
        for name, expected in sorted(recorded["inputs"].items()):
            now = digest(name)
            if now is None:
                gone.append(name)
            elif now != expected:
                changed.append(name)
        if gone or changed:
            why = "; ".join(part for part in (f"{', '.join(changed)} changed" if changed else "",
                                               f"{', '.join(gone)} gone" if gone else "") if part)
            found.append((path.relative_to(actor_dir).as_posix(), f"{why} since it was written"))
    return sorted(found)


def remove_layers(actor_dir: Path | str, layers: list[str]) -> None:
    """Take ``layers`` (relative paths, stage layers or parts) out of the actor: each unregistered from the root or
    its stage's index, then deleted; an index left with no part goes too."""
    actor_dir = Path(actor_dir).resolve()
    with actor_lock(actor_dir):
        root_path = actor_dir / ROOT_LAYER
        doomed = set(layers)
        for relative in sorted(doomed):
            parts = relative.split("/")
            if len(parts) == 3:         # layers/<stage>/<part>.usda: out of its index
                index_path = actor_dir / "layers" / f"{parts[1]}.usda"
                index = Sdf.Layer.FindOrOpen(str(index_path)) if index_path.is_file() else None
                if index is not None:
                    kept = [p for p in index.subLayerPaths if p != f"./{parts[1]}/{parts[2]}"]
                    if not kept:
                        doomed.add(f"layers/{parts[1]}.usda")
                    elif kept != list(index.subLayerPaths):
                        _rewrite(index, index_path, lambda updated: setattr(updated, "subLayerPaths", kept))
        root = Sdf.Layer.FindOrOpen(str(root_path))
        entries = [f"./{r}" for r in doomed if r.count("/") == 1]
        if root is not None and any(e in root.subLayerPaths for e in entries):
            remaining = [p for p in root.subLayerPaths if p not in entries]
            _rewrite(root, root_path, lambda updated: setattr(updated, "subLayerPaths", remaining))
        for relative in sorted(doomed, key=lambda r: -r.count("/")):
            path = actor_dir / relative
            path.unlink(missing_ok=True)
            folder = path.with_suffix("")
            if relative.count("/") == 1 and folder.is_dir() and not any(folder.iterdir()):
                folder.rmdir()
