"""``usdz``: the ``usd`` asset packaged for ARKit and other usdz readers with
``UsdUtils.CreateNewARKitUsdzPackage``: Y up (a Z-up actor turned on its root), a single usdc layer first, PNG
textures only, UsdPreviewSurface shaders only. :func:`check` runs OpenUSD's ``UsdzValidators`` and
``UsdSkelValidators`` on the package and the ARKit rules of :mod:`facerig_usd.validators.arkit`."""
from __future__ import annotations

import shutil
import tempfile
from pathlib import Path

from pxr import Usd, UsdUtils

from facerig_usd.errors import FaceRigError
from facerig_usd.exporters.base import ExportOptions, ExportReport, prepare_output, replace_output, temporary_beside
from facerig_usd.exporters.rig import read_export_rig
from facerig_usd.exporters.usd import build_asset, notes_for, per_take_outputs, write_textures
from facerig_usd.stage import open_actor
from facerig_usd.validators import USDZ_VALIDATORS, validate_with, validator_names
from facerig_usd.validators.arkit import arkit_findings

__all__ = ["NAME", "DESCRIPTION", "SUFFIX", "export", "check"]

NAME = "usdz"
DESCRIPTION = ("the usd asset as an ARKit usdz package: Y up, one usdc layer first, PNG textures, "
               "UsdPreviewSurface only; checked by OpenUSD's UsdzValidators and UsdSkelValidators")
SUFFIX = ".usdz"


def check(usdz: Path) -> list[str]:
    """Every finding of OpenUSD's usdz and UsdSkel validators and of the ARKit rules on the package."""
    stage = Usd.Stage.Open(str(usdz))
    names = list(USDZ_VALIDATORS) + validator_names("UsdSkelValidators")
    findings = [str(f) for f in validate_with(stage, names)]
    return findings + arkit_findings(usdz)


def export(actor: Path, out: Path, options: ExportOptions) -> ExportReport:
    stage = open_actor(actor)
    report = ExportReport(NAME)
    for take, path in per_take_outputs(stage, Path(out), options):
        path = prepare_output(path if path.suffix else path.with_suffix(SUFFIX), options.overwrite, "usdz package")
        if path.suffix != ".usdz":
            raise FaceRigError(f"{path}: a usdz package's name must end in .usdz")
        rig = read_export_rig(stage, Path(actor), take=take, animation=options.animation, maps=options.textures)
        tmp = temporary_beside(path)
        with tempfile.TemporaryDirectory(prefix="facerig-usdz-") as folder:
            folder = Path(folder)
            textures = write_textures(rig, folder / "textures") if options.textures else {}
            asset = build_asset(rig, up_axis="Y", texture_prefix="./textures/", textures=textures)
            layer_path = folder / f"{rig.actor}.usdc"
            asset.GetRootLayer().Export(str(layer_path))
            try:
                if not UsdUtils.CreateNewARKitUsdzPackage(str(layer_path), str(tmp)) or not tmp.exists():
                    raise FaceRigError(f"{path}: UsdUtils could not package the asset")
                findings = check(tmp)
                if findings:
                    raise FaceRigError(f"{path}: the package fails its checks: {findings[0]}"
                                       + (f" (and {len(findings) - 1} more)" if len(findings) > 1 else ""))
                replace_output(tmp, path)
            finally:
                tmp.unlink(missing_ok=True)
        shutil.rmtree(folder, ignore_errors=True)
        report.outputs.append(str(path))
        report.bytes += path.stat().st_size
        report.take = rig.take.name if rig.take else None
        report.frames = len(rig.take.times) if rig.take else 0
        report.targets = len(rig.shapes)
        report.notes = notes_for(rig)
        report.figures = {"validator_errors": 0}
    return report
