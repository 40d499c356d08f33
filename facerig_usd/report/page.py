"""The actor's report page: ``report/index.html`` with its pictures beside it, written whole or not at all.

It shows, each from what the actor holds on disk: the build's summary (``build.json``); the scans' contact sheet
(each scan from the rig's front with its own texture, posed by its alignment); each aligned shape coloured by its
distance to the scan; each scan's maps; the PCA components (the BC7 textures, decoded) and the memory table; the
solved weight curves per take and region (matplotlib); the reference | realtime | FLIP sheets of the render with
their figures; and the validation findings. Pictures are orthographic views drawn with the z-buffer of
:func:`facerig_usd.geometry.raster.rasterize_nearest`.
"""
from __future__ import annotations

import html
import io
import json
import shutil
from pathlib import Path

import numpy as np

from facerig_usd.actor import ACTOR_PRIM
from facerig_usd.errors import FaceRigError
from facerig_usd.files import read_image, write_image
from facerig_usd.geometry.raster import interpolate, rasterize_nearest
from facerig_usd.progress import Progress, quiet

__all__ = ["write_report", "REPORT_FOLDER"]

REPORT_FOLDER = "report"
LIGHT = np.array([0.3, 0.4, 0.87]) / np.linalg.norm([0.3, 0.4, 0.87])


def front_view(points: np.ndarray, triangles: np.ndarray, size: int, *, colours: np.ndarray | None = None,
               texture: np.ndarray | None = None, corner_uv: np.ndarray | None = None,
               frame: tuple[np.ndarray, float] | None = None) -> np.ndarray:
    """An orthographic picture (size x size, RGB in [0, 1]) of a mesh seen from +Z with Y up, shaded by a
    headlight; coloured per vertex (``colours`` (N, 3)), by ``texture`` at ``corner_uv`` (T, 3, 2), or grey.
    ``frame``: the picture's centre (x, y) and half-width, to draw several meshes in one frame."""
    if frame is None:
        low, high = points[:, :2].min(0), points[:, :2].max(0)
        frame = ((low + high) / 2, 0.54 * float((high - low).max()))
    centre, half = frame
    xy = (points[:, :2] - centre) / half * (size / 2) + size / 2
    xy[:, 1] = size - xy[:, 1]
    ids, bary = rasterize_nearest(xy, points[:, 2], triangles, (size, size))
    image = np.full((size, size, 3), 0.13, np.float32)
    hit = ids >= 0
    if not hit.any():
        return image
    a, b, c = (points[triangles[:, k]] for k in range(3))
    normals = np.cross(b - a, c - a)
    normals /= np.linalg.norm(normals, axis=1, keepdims=True) + 1e-12
    shade = (0.35 + 0.65 * np.abs(normals @ LIGHT))[ids[hit]]
    if colours is not None:
        colour = interpolate(ids, bary, colours[triangles])[hit]
    elif texture is not None and corner_uv is not None:
        uv = interpolate(ids, bary, corner_uv)[hit]
        h, w = texture.shape[:2]
        x = np.clip((uv[:, 0] * w).astype(int), 0, w - 1)
        y = np.clip(((1 - uv[:, 1]) * h).astype(int), 0, h - 1)
        colour = texture[y, x, :3]
    else:
        colour = np.full((int(hit.sum()), 3), 0.75, np.float32)
    image[hit] = np.clip(colour * shade[:, None], 0, 1)
    return image


def _figure_png(figure, path: Path) -> None:
    import matplotlib.pyplot as plt

    buffer = io.BytesIO()
    figure.savefig(buffer, format="png", dpi=100, metadata={"Software": None})
    plt.close(figure)
    path.write_bytes(buffer.getvalue())


def _colour_map(values: np.ndarray, high: float) -> np.ndarray:
    from matplotlib import colormaps

    colours = colormaps["magma"](np.clip(values / high, 0, 1))[:, :3].astype(np.float32)
    colours[~(values >= 0)] = 0.45        # no measure (the scan does not reach there)
    return colours


def _display(image: np.ndarray, name: str) -> np.ndarray:
    """A map as a person looks at it: the diffuse sRGB-encoded, normals from [-1, 1], the rest as it is."""
    image = np.nan_to_num(image.astype(np.float32))
    if image.ndim == 2:
        image = image[..., None]
    if image.shape[2] == 1:
        image = np.repeat(image, 3, axis=2)
    image = image[..., :3]
    if "normal" in name:
        return np.clip(image * 0.5 + 0.5, 0, 1) if image.min() < -0.01 else np.clip(image, 0, 1)
    if "diffuse" in name:
        return np.clip(np.where(image <= 0.0031308, 12.92 * image, 1.055 * np.power(np.maximum(image, 0), 1 / 2.4)
                                - 0.055), 0, 1)
    low, high = np.percentile(image, 1), np.percentile(image, 99)
    return np.clip((image - low) / max(high - low, 1e-6), 0, 1) if image.max() > 1.5 or image.min() < -0.01 \
        else np.clip(image, 0, 1)


def _thumbnail(image: np.ndarray, size: int) -> np.ndarray:
    import cv2

    h, w = image.shape[:2]
    scale = size / max(h, w)
    if scale >= 1:
        return image
    return cv2.resize(image, (max(1, int(w * scale)), max(1, int(h * scale))), interpolation=cv2.INTER_AREA)


class _Page:
    def __init__(self, folder: Path, title: str) -> None:
        self.folder = folder
        self.parts = [f"<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'><title>{html.escape(title)}"
                      "</title><style>body{font-family:system-ui,sans-serif;margin:24px;background:#fafafa;color:#222}"
                      "h2{margin-top:36px;border-bottom:1px solid #ccc}figure{display:inline-block;margin:6px;"
                      "vertical-align:top;text-align:center}figcaption{font-size:12px;color:#555;max-width:340px}"
                      "table{border-collapse:collapse;font-size:13px}td,th{border:1px solid #ddd;padding:3px 8px;"
                      "text-align:left}td.n{text-align:right}th{background:#eee}"
                      "img{max-width:100%;border:1px solid #ddd;background:#222}p.note{color:#555;"
                      "font-size:13px;max-width:900px}</style></head><body>", f"<h1>{html.escape(title)}</h1>"]

    def heading(self, text: str, note: str = "") -> None:
        self.parts.append(f"<h2>{html.escape(text)}</h2>")
        if note:
            self.parts.append(f"<p class='note'>{html.escape(note)}</p>")

    def picture(self, name: str, pixels: np.ndarray | None, caption: str, *, source: Path | None = None) -> None:
        path = self.folder / name
        path.parent.mkdir(parents=True, exist_ok=True)
        if source is not None:
            shutil.copyfile(source, path)
        elif pixels is not None:
            write_image(path, pixels)
        self.parts.append(f"<figure><img src='{html.escape(name)}' alt='{html.escape(caption)}'>"
                          f"<figcaption>{html.escape(caption)}</figcaption></figure>")

    def plot(self, name: str, figure, caption: str) -> None:
        (self.folder / name).parent.mkdir(parents=True, exist_ok=True)
        _figure_png(figure, self.folder / name)
        self.parts.append(f"<figure><img src='{html.escape(name)}' alt='{html.escape(caption)}'>"
                          f"<figcaption>{html.escape(caption)}</figcaption></figure>")

    def table(self, header: list[str], rows: list[list]) -> None:
        cells = "".join(f"<th>{html.escape(str(h))}</th>" for h in header)
        body = "".join("<tr>" + "".join(
            f"<td{' class=n' if isinstance(c, (int, float)) or _numeric(c) else ''}>{html.escape(_text(c))}</td>"
            for c in row) + "</tr>" for row in rows)
        self.parts.append(f"<table><tr>{cells}</tr>{body}</table>")

    def text(self, text: str) -> None:
        self.parts.append(f"<p class='note'>{html.escape(text)}</p>")

    def finish(self) -> None:
        self.parts.append("</body></html>")
        (self.folder / "index.html").write_text("\n".join(self.parts), encoding="utf-8")


def _numeric(value) -> bool:
    try:
        float(str(value))
        return True
    except ValueError:
        return False


def _text(value) -> str:
    if isinstance(value, float):
        return f"{value:.4g}"
    if isinstance(value, list):
        return ", ".join(map(str, value))
    return str(value)


def _summary(page: _Page, actor_dir: Path) -> None:
    try:
        record = json.loads((actor_dir / "build.json").read_text())
    except (OSError, ValueError):
        return
    page.heading("Build", f"facerig-usd {record.get('version', '')}: {record.get('seconds', 0):.1f} s, peak "
                          f"{record.get('peak_gb', 0):.2f} GB of memory; 'made' are the parts this build made, "
                          "'current' those it found current")
    page.table(["stage", "seconds", "peak GB", "made", "current", "figures"],
               [[s["stage"], s["seconds"], s["peak_gb"], len(s["ran"]), len(s["skipped"]),
                 "; ".join(f"{k} {_text(v)}" for k, v in s.get("figures", {}).items())] for s in record["stages"]])
    if record.get("problems"):
        page.text("Problems: " + " | ".join(record["problems"]))


def _scans(page: _Page, stage, size: int, progress: Progress) -> None:
    from facerig_usd.actor import ALIGNED, read_rig, read_scan, scan_prims

    rig = read_rig(stage)
    prims = scan_prims(stage)
    if not prims:
        return
    low, high = rig.points[:, :2].min(0), rig.points[:, :2].max(0)
    frame = ((low + high) / 2, 0.6 * float((high - low).max()))   # one frame for every picture: they compare
    page.heading("Scans", "Each scan from the rig's front, posed by its alignment (scan to rig), with its own "
                          "texture.")
    aligned_pictures = []
    for prim in prims:
        name = prim.GetName()
        progress.step("report", f"scan {name}")
        prim.Load()
        try:
            data = read_scan(prim)
        finally:
            prim.Unload()
        transform = prim.GetAttribute("faceRig:scan:rigTransform").Get()
        points = data.points
        if transform is not None:
            matrix = np.asarray(transform, dtype=np.float64).T
            points = points @ matrix[:3, :3].T + matrix[:3, 3]
        texture = None
        if data.texture is not None:
            texture = data.texture.astype(np.float32)
            if data.texture_encoding == "linear":
                texture = _display(texture, "diffuse")
        picture = front_view(points, data.triangles, size, texture=texture, corner_uv=data.corner_uv, frame=frame)
        page.picture(f"scans/{name}.png", picture, f"{name}: {len(data.triangles):,} triangles"
                     + ("" if transform is not None else " (not aligned: as captured)"))
        aligned = stage.GetPrimAtPath(f"{ALIGNED}/{name}")
        if aligned:
            aligned_pictures.append((name, aligned))
    if not aligned_pictures:
        return
    from pxr import UsdGeom

    page.heading("Aligned shapes", "The base mesh fitted to each scan, coloured by its distance to the scan "
                                   "(mm; grey where the scan does not reach, so the distance is not known).")
    residuals = {}
    for name, prim in aligned_pictures:
        values = UsdGeom.PrimvarsAPI(prim).GetPrimvar("residual").Get()
        residuals[name] = np.asarray(values, np.float64) if values is not None else np.full(len(rig.points), -1.0)
    known = np.concatenate([r[r >= 0] for r in residuals.values()])
    high = float(np.percentile(known, 99)) if len(known) else 1.0
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    for name, prim in aligned_pictures:
        progress.step("report", f"aligned {name}")
        points = np.asarray(UsdGeom.Mesh(prim).GetPointsAttr().Get(), np.float64)
        picture = front_view(points, rig.triangles, size, colours=_colour_map(residuals[name], high), frame=frame)
        figure, axis = plt.subplots(figsize=(3.4, 3.0))
        shown = axis.imshow(picture, vmin=0, vmax=high, cmap="magma")
        axis.set_axis_off()
        figure.colorbar(shown, ax=axis, fraction=0.046, pad=0.03, label="mm to the scan")
        figure.tight_layout()
        seen = residuals[name][residuals[name] >= 0]
        caption = (f"{name}: mean {seen.mean():.3f} mm, p95 {np.percentile(seen, 95):.3f} mm over "
                   f"{len(seen) / len(points):.0%} of the vertices" if len(seen) else f"{name}: no distances")
        page.plot(f"aligned/{name}.png", figure, caption)


def _maps(page: _Page, actor_dir: Path, size: int) -> None:
    folder = actor_dir / "textures" / "maps"
    scans = sorted(p for p in folder.iterdir() if p.is_dir()) if folder.is_dir() else []
    if not scans:
        return
    page.heading("Maps", "Each scan's maps in the rig's UVs (the diffuse sRGB-encoded, normals as colours).")
    for scan in scans:
        for path in sorted(scan.glob("*.exr")):
            if path.stem in ("coverage",) or path.stem.endswith("_crop"):
                continue
            image = _thumbnail(_display(read_image(path, "map"), path.stem), size)
            page.picture(f"maps/{scan.name}_{path.stem}.png", image, f"{scan.name} {path.stem}")


def _compression(page: _Page, stage, actor_dir: Path, size: int) -> None:
    from facerig_usd.compress.budget import actor_memory_table

    folder = actor_dir / "textures" / "compress"
    if not folder.is_dir():
        return
    page.heading("Compression", "The PCA bases as the realtime rig samples them (BC7, decoded): each basis's mean "
                                "and components, three to a texture; the region masks; then the memory table.")
    for path in sorted(folder.glob("*.dds")):
        image = _thumbnail(read_image(path, "PCA texture"), size)
        image = image[..., :3] if image.ndim == 3 else image
        page.picture(f"compress/{path.stem}.png", np.clip(image, 0, 1), path.stem)
    try:
        table = actor_memory_table(stage)
    except FaceRigError as exc:
        page.text(f"No memory table: {exc}")
        return
    rows = [[r.name, r.role, f"{r.width} x {r.height}" if r.width else "", r.format, r.mips or "",
             f"{r.bytes / 2 ** 20:.3f}"] for r in table.rows]
    as_dict = table.as_dict()
    rows.append(["total", "", "", "", "", f"{as_dict['total_mib']:.3f}"])
    page.table(["texture", "what", "size", "format", "mips", "MiB"], rows)
    page.text(f"The talk's budget: {as_dict['budget_mib']} MiB; this rig is "
              f"{'within' if as_dict['within_budget'] else 'over'} it.")


def _weights(page: _Page, stage) -> None:
    from pxr import UsdSkel

    from facerig_usd.actor import REGIONAL_SEPARATOR
    from facerig_usd.solve.stage_tool import SOLVE

    solve = stage.GetPrimAtPath(SOLVE)
    takes = [p for p in solve.GetChildren() if p.GetChild("Animation")] if solve else []
    if not takes:
        return
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    page.heading("Solved weights", "Per take, the blendshape weights the solve found in each region, over the "
                                   "take's frames.")
    for take in takes:
        animation = UsdSkel.Animation(take.GetChild("Animation"))
        names = list(animation.GetBlendShapesAttr().Get() or [])
        attribute = animation.GetBlendShapeWeightsAttr()
        times = attribute.GetTimeSamples()
        if not names or not times:
            continue
        weights = np.array([np.asarray(attribute.Get(t), np.float64) for t in times])
        regions: dict[str, list[int]] = {}
        for index, name in enumerate(names):
            shape, _, region = name.partition(REGIONAL_SEPARATOR)
            regions.setdefault(region or "whole", []).append(index)
        count = len(regions)
        columns = min(4, count)
        rows = -(-count // columns)
        figure, axes = plt.subplots(rows, columns, figsize=(2.9 * columns, 2.1 * rows), squeeze=False,
                                    sharex=True, sharey=True)
        for axis, (region, indices) in zip(axes.ravel(), sorted(regions.items())):
            for index in indices:
                if np.abs(weights[:, index]).max() > 1e-3:
                    axis.plot(times, weights[:, index], lw=1.2,
                              label=names[index].partition(REGIONAL_SEPARATOR)[0])
            axis.set_title(region, fontsize=9)
            axis.set_ylim(-0.05, 1.05)
            axis.tick_params(labelsize=7)
            if axis.lines:
                axis.legend(fontsize=6, loc="upper right")
        for axis in axes.ravel()[count:]:
            axis.set_axis_off()
        figure.supxlabel("time code", fontsize=8)
        figure.tight_layout()
        page.plot(f"weights/{take.GetName()}.png", figure,
                  f"take {take.GetName()}: {len(times)} frames, {len(names)} regional shapes in {count} regions")


def _renders(page: _Page, actor_dir: Path) -> None:
    from facerig_usd.render.stage_tool import PATCH, compare_renders

    folder = actor_dir / "renders"
    if not (actor_dir / "layers" / "render.usda").is_file():
        return
    try:
        renders = compare_renders(actor_dir, write_sheets=False)
    except FaceRigError as exc:
        page.heading("Renders")
        page.text(f"No image diffs: {exc}")
        return
    page.heading("Renders", "Each realtime approximation against the Mitsuba reference, inside the skin mask: "
                            "reference | realtime | FLIP error. The noise floor is the reference against itself at "
                            "the next seed: an approximation 'within' it is as close to the reference as the "
                            "reference's own noise lets anything be. The skin patch (40 mm of skin, bumps under a "
                            "grazing light) is where the approximations separate; on the head they differ by about "
                            "1%.")
    for frame, methods in sorted(renders.items(), key=lambda item: item[0] == PATCH):
        floor = methods.get("reference_noise")
        page.text(f"{'The skin patch' if frame == PATCH else 'Frame ' + frame}:"
                  + (f" noise floor FLIP {floor['flip']:.4f}" if floor else " no noise floor (one seed)"))
        page.table(["approximation", "FLIP", "dE00 mean", "dE00 p95", "against the floor"],
                   [[method, diff["flip"], diff["de2000_mean"], diff["de2000_p95"],
                     "" if floor is None else ("above" if diff["above_noise_floor"] else "within")]
                    for method, diff in methods.items() if method != "reference_noise"])
        for sheet in sorted((folder / frame).glob("sheet_*.png")):
            method = sheet.stem[len("sheet_"):]
            flip = f", FLIP {methods[method]['flip']:.4f}" if method in methods else ""
            page.picture(f"renders/{frame}_{sheet.name}", None, f"{frame} {method}{flip}", source=sheet)


def _findings(page: _Page, actor_dir: Path) -> None:
    from facerig_usd.stage import open_actor
    from facerig_usd.validators import validate_stage

    findings = validate_stage(open_actor(actor_dir))   # as facerig validate sees it: the scans loaded
    page.heading("Validation", "OpenUSD's validators and the FaceRig rules on the actor stage.")
    if not findings:
        page.text("No findings: the stage is valid.")
        return
    page.table(["severity", "rule", "where", "message"],
               [[f.severity, f.id, f.path, f.message] for f in findings])


def write_report(actor_dir: Path | str, *, size: int = 256, progress: Progress | None = None) -> Path:
    """Write ``report/index.html`` and its pictures in the actor, replacing the folder whole; returns the page."""
    from facerig_usd.stage import ROOT_LAYER, actor_lock, open_actor, replace_folder

    actor_dir = Path(actor_dir).resolve()
    progress = progress or quiet()
    if not (actor_dir / ROOT_LAYER).is_file():
        raise FaceRigError(f"{actor_dir / ROOT_LAYER}: no such file (not an actor)")
    with actor_lock(actor_dir):
        stage = open_actor(actor_dir, load_payloads=False)
        actor = stage.GetPrimAtPath(ACTOR_PRIM).GetAttribute("faceRig:actor").Get() or actor_dir.name
        progress.item("report", 7, "summary")

        def write_files(folder: Path) -> None:
            page = _Page(folder, f"facerig-usd: {actor}")
            _summary(page, actor_dir)
            _scans(page, stage, size, progress)
            progress.step("report", "maps")
            _maps(page, actor_dir, size)
            progress.step("report", "compression")
            _compression(page, stage, actor_dir, size)
            progress.step("report", "weights")
            _weights(page, stage)
            _renders(page, actor_dir)
            progress.step("report", "validation")
            _findings(page, actor_dir)
            page.finish()

        replace_folder(actor_dir / REPORT_FOLDER, write_files, lambda: None)
        progress.finish("report", f"{actor_dir / REPORT_FOLDER / 'index.html'}")
    return actor_dir / REPORT_FOLDER / "index.html"

