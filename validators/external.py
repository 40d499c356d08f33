"""The readers we did not write, driven from Python: the Khronos glTF validator (Node), Blender's own USD and glTF
importers (``bpy`` in its own venv), and three.js's GLTFLoader in headless Chromium.

Each is found where ``.ci/install`` puts it, or where an environment variable says:

- ``FACERIG_NODE_MODULES``: the ``node_modules`` holding ``gltf-validator`` and ``three`` (default
  ``<repo>/.ci/node/node_modules``);
- ``FACERIG_BLENDER_PYTHON``: a Python that imports ``bpy`` (default ``<repo>/.venv-blender/bin/python``);
- ``FACERIG_CHROMIUM``: the browser (default ``chromium`` on the PATH).

:func:`missing` says in words why a reader cannot run here, so a test can skip with that reason.
"""
from __future__ import annotations

import base64
import functools
import json
import os
import shutil
import subprocess
import tempfile
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import numpy as np

from facerig_usd.errors import FaceRigError

__all__ = ["READERS", "node_modules", "blender_python", "chromium", "missing", "gltf_validate", "blender_probe", "page_probe",
           "three_probe"]

READERS = Path(__file__).parent / "readers"
_REPO = Path(__file__).resolve().parents[1]
if not (_REPO / "pyproject.toml").exists():      # installed, not editable: no repository around it
    _REPO = Path.cwd()


def node_modules() -> Path:
    return Path(os.environ.get("FACERIG_NODE_MODULES", _REPO / ".ci" / "node" / "node_modules"))


def blender_python() -> Path:
    return Path(os.environ.get("FACERIG_BLENDER_PYTHON", _REPO / ".venv-blender" / "bin" / "python"))


def chromium() -> str | None:
    return os.environ.get("FACERIG_CHROMIUM") or shutil.which("chromium") or shutil.which("chromium-browser")


@functools.lru_cache(maxsize=None)
def missing(reader: str) -> str | None:
    """Why ``reader`` ("gltf-validator", "blender", "three", "chromium") cannot run on this machine; None when it can. Found
    once a process: asking Blender's Python whether it imports bpy takes a second or two."""
    if reader in ("gltf-validator", "three"):
        if shutil.which("node") is None and reader == "gltf-validator":
            return "no node on the PATH (.ci/install installs nodejs)"
        package = "gltf-validator" if reader == "gltf-validator" else "three"
        if not (node_modules() / package / "package.json").exists():
            return f"no {package} in {node_modules()} (run .ci/install, or set FACERIG_NODE_MODULES)"
        if reader == "three" and chromium() is None:
            return "no chromium on the PATH (.ci/install installs Debian's chromium; or set FACERIG_CHROMIUM)"
        return None
    if reader == "chromium":
        return None if chromium() else ("no chromium on the PATH (.ci/install installs Debian's chromium; or set "
                                        "FACERIG_CHROMIUM)")
    if reader == "blender":
        python = blender_python()
        if not python.exists():
            return (f"no Blender Python at {python} (.ci/install makes .venv-blender with bpy 5.0.1 where a wheel "
                    "exists for the machine; or set FACERIG_BLENDER_PYTHON)")
        probe = subprocess.run([str(python), "-c", "import bpy"], capture_output=True, text=True)
        if probe.returncode != 0:
            return f"{python} cannot import bpy: {probe.stderr.strip().splitlines()[-1:] or '?'}"
        return None
    raise FaceRigError(f"no outside reader named '{reader}' (known: gltf-validator, blender, three, chromium)")


def _require(reader: str) -> None:
    why = missing(reader)
    if why:
        raise FaceRigError(f"{reader}: {why}")


def gltf_validate(glb: Path | str) -> dict:
    """The Khronos glTF validator's whole report on ``glb`` (``report['issues']['numErrors']``, ...)."""
    _require("gltf-validator")
    env = dict(os.environ, NODE_PATH=str(node_modules()))
    run = subprocess.run(["node", str(READERS / "gltf_validate.mjs"), str(glb)], capture_output=True, text=True,
                         env=env, timeout=300)
    if run.returncode != 0:
        raise FaceRigError(f"{glb}: the glTF validator failed: {run.stderr.strip()[-2000:]}")
    return json.loads(run.stdout)


def blender_probe(file: Path | str, kind: str, mesh: str, frames: list[int], fps: float | None = None
                  ) -> tuple[dict, dict[int, np.ndarray]]:
    """Import ``file`` (``kind`` "usd" or "gltf") with Blender's own importer in a fresh factory scene: its
    report (frame range, fps, meshes with their shape keys, the named mesh's shape-key curves) and that mesh's
    evaluated world-space points (Blender's axes and units) at each of ``frames``."""
    _require("blender")
    with tempfile.TemporaryDirectory(prefix="facerig-blender-") as folder:
        request = {"file": str(Path(file).absolute()), "kind": kind, "mesh": mesh, "frames": list(map(int, frames)),
                   "npz": str(Path(folder) / "points.npz"), "fps": fps}
        (Path(folder) / "request.json").write_text(json.dumps(request))
        run = subprocess.run([str(blender_python()), str(READERS / "blender_probe.py"),
                              str(Path(folder) / "request.json")], capture_output=True, text=True, timeout=600)
        lines = [line for line in run.stdout.splitlines() if line.startswith("FACERIG-PROBE ")]
        if run.returncode != 0 or not lines:
            raise FaceRigError(f"{file}: Blender's {kind} import failed: {(run.stderr or run.stdout).strip()[-2000:]}")
        report = json.loads(lines[-1][len("FACERIG-PROBE "):])
        points = {}
        if Path(request["npz"]).exists():
            with np.load(request["npz"]) as data:
                points = {int(k.split("_")[1]): data[k] for k in data.files}
    return report, points


class _Handler(BaseHTTPRequestHandler):
    routes: dict[str, Path] = {}
    three: Path = Path()
    result: dict = {}
    done: threading.Event

    def log_message(self, *args) -> None:       # quiet: the test reads the result, not the access log
        pass

    def do_GET(self) -> None:
        path = self.path.split("?")[0]
        if path in self.routes:
            file = self.routes[path]
        elif path.startswith("/three/"):
            file = (self.three / path[len("/three/"):]).resolve()
            if self.three.resolve() not in file.parents:
                return self.send_error(403)
        else:
            return self.send_error(404)
        if not file.is_file():
            return self.send_error(404)
        self.send_file(file)

    def send_file(self, file: Path) -> None:
        kind = {".html": "text/html", ".js": "text/javascript", ".json": "application/json", ".png": "image/png",
                ".glb": "model/gltf-binary"}.get(file.suffix, "application/octet-stream")
        data = file.read_bytes()
        self.send_response(200)
        self.send_header("Content-Type", kind)
        self.send_header("Content-Length", str(len(data)))
        self.end_headers()
        self.wfile.write(data)

    def do_POST(self) -> None:
        body = self.rfile.read(int(self.headers.get("Content-Length", 0)))
        type(self).result.update(json.loads(body or b"{}"))
        self.send_response(204)
        self.end_headers()
        type(self).done.set()


def _browse(url: str, profile: Path, window: str, done: threading.Event, timeout: float,
            flags: tuple[str, ...] = ()) -> tuple[bool, str]:
    """Headless Chromium on ``url`` until the page posts its result (``done``) or ``timeout``; whether it did,
    and what Chromium said on stderr."""
    browser = subprocess.Popen(
        [chromium(), "--headless", "--no-sandbox", *flags, "--disable-background-networking", "--disable-extensions",
         "--no-first-run", "--no-default-browser-check", f"--user-data-dir={profile}", f"--window-size={window}",
         url], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        finished = done.wait(timeout)
    finally:
        browser.kill()
        _, stderr = browser.communicate()
    return finished, stderr


class _PageHandler(BaseHTTPRequestHandler):
    page: Path = Path()
    result: dict = {}
    missing: list = []
    done: threading.Event

    def log_message(self, *args) -> None:
        pass

    def do_GET(self) -> None:
        path = self.path.split("?")[0]
        if path == "/":
            file = READERS / "page_probe.html"
        elif path.startswith("/page/"):
            file = (self.page / path[len("/page/"):]).resolve()
            if self.page.resolve() not in file.parents:
                return self.send_error(403)
        else:
            file = None
        if file is None or not file.is_file():
            if path != "/favicon.ico":    # the browser asks for one whatever the page says
                type(self).missing.append(path)
            return self.send_error(404)
        self.send_file(file)

    send_file = _Handler.send_file
    do_POST = _Handler.do_POST


def _console_lines(stderr: str) -> list[str]:
    return [line for line in stderr.splitlines() if ":CONSOLE" in line]


def page_probe(folder: Path | str, screenshot: Path | str | None = None, width: int = 1280,
               timeout: float = 90.0) -> dict:
    """Load ``folder``/index.html (a static page) in headless Chromium: its images (how many, which did not load
    or decode), the requests that found nothing, the console's messages, its headings, and a screenshot of the
    whole page (written to ``screenshot`` as PNG when given)."""
    _require("chromium")
    folder = Path(folder)
    with tempfile.TemporaryDirectory(prefix="facerig-page-") as temporary:
        temporary = Path(temporary)
        handler = type("Handler", (_PageHandler,), {"page": folder, "result": {}, "missing": [],
                                                    "done": threading.Event()})
        server = ThreadingHTTPServer(("127.0.0.1", 0), handler)
        threading.Thread(target=server.serve_forever, daemon=True).start()
        port = server.server_address[1]
        flags = ("--disable-gpu", "--hide-scrollbars", "--enable-logging=stderr", "--v=0")
        finished, stderr = _browse(f"http://127.0.0.1:{port}/", temporary / "profile", f"{width + 40},900",
                                   handler.done, timeout, flags)
        try:
            if not finished:
                raise FaceRigError(f"{folder}/index.html: Chromium posted no result within {timeout:g} s "
                                   f"(chromium said: {stderr.strip()[-1500:]})")
            result = dict(handler.result)
            result["missing"] = list(handler.missing)
            result["console"] = _console_lines(stderr)
            if screenshot is not None:
                height = int(min(max(result.get("height", 900), 200), 16000))
                shot = subprocess.run([chromium(), "--headless", "--no-sandbox", *flags, "--no-first-run",
                                       f"--user-data-dir={temporary / 'shot'}", f"--window-size={width},{height}",
                                       f"--screenshot={Path(screenshot).resolve()}",
                                       f"http://127.0.0.1:{port}/page/index.html"],
                                      capture_output=True, text=True, timeout=timeout)
                result["console"] += _console_lines(shot.stderr)
                result["missing"] = list(handler.missing)
                if not Path(screenshot).is_file():
                    raise FaceRigError(f"{folder}/index.html: Chromium wrote no screenshot ({shot.stderr[-800:]})")
        finally:
            server.shutdown()
            server.server_close()
    return result


def three_probe(glb: Path | str, times: list[float], position_time: float, vertices: list[int],
                size: int = 512, screenshot: Path | str | None = None, timeout: float = 120.0) -> dict:
    """Load ``glb`` with three.js's GLTFLoader in headless Chromium (the page served on 127.0.0.1, its findings
    posted back): the console errors, the animations, the head's morph target count and names, its morph
    weights at each of ``times`` (seconds), the world positions of ``vertices`` at ``position_time``, and a
    ``size``-pixel screenshot at that time (written to ``screenshot`` as PNG when given)."""
    _require("three")
    with tempfile.TemporaryDirectory(prefix="facerig-three-") as folder:
        folder = Path(folder)
        request = {"glb": "/model.glb", "times": list(map(float, times)), "positionTime": float(position_time),
                   "vertices": list(map(int, vertices)), "size": int(size)}
        (folder / "request.json").write_text(json.dumps(request))
        handler = type("Handler", (_Handler,), {
            "routes": {"/": READERS / "three_probe.html", "/request.json": folder / "request.json",
                       "/model.glb": Path(glb)},
            "three": node_modules() / "three", "result": {}, "done": threading.Event()})
        server = ThreadingHTTPServer(("127.0.0.1", 0), handler)
        thread = threading.Thread(target=server.serve_forever, daemon=True)
        thread.start()
        try:
            finished, stderr = _browse(f"http://127.0.0.1:{server.server_address[1]}/", folder / "profile",
                                       f"{size},{size}", handler.done, timeout,
                                       ("--disable-gpu-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader"))
        finally:
            server.shutdown()
            server.server_close()
        if not finished:
            raise FaceRigError(f"{glb}: three.js in Chromium posted no result within {timeout:g} s "
                               f"(chromium said: {stderr.strip()[-1500:]})")
        result = dict(handler.result)
    shot = result.pop("screenshot", None)
    if shot and screenshot:
        Path(screenshot).write_bytes(base64.b64decode(shot.split(",", 1)[1]))
    result["screenshot_bytes"] = len(base64.b64decode(shot.split(",", 1)[1])) if shot else 0
    return result
