"""The ARKit rules of a usdz package that usd-core 26.11 no longer checks in Python (its ``ComplianceChecker`` is
gone): Y up, a single usdc layer first in the archive, only the file types ARKit reads, and UsdPreviewSurface
shaders only. OpenUSD's own ``UsdzValidators`` check the package's layout (alignment, storage, encapsulation)."""
from __future__ import annotations

import zipfile
from pathlib import Path

from pxr import Usd, UsdGeom, UsdShade

__all__ = ["ARKIT_FILE_TYPES", "ARKIT_SHADER_IDS", "arkit_findings"]

ARKIT_FILE_TYPES = (".usdc", ".png", ".jpg", ".jpeg")
"""What an ARKit usdz may hold: the usdc layers and PNG or JPEG images (no usda, DDS, GLSL, JSON, ...)."""
ARKIT_SHADER_IDS = ("UsdPreviewSurface", "UsdUVTexture", "UsdPrimvarReader_float2", "UsdTransform2d")


def arkit_findings(usdz: Path | str) -> list[str]:
    """``'<site>: <message>'`` for each ARKit rule the package breaks; empty when it keeps them all."""
    usdz = Path(usdz)
    findings = []
    with zipfile.ZipFile(usdz) as archive:
        names = archive.namelist()
    if not names:
        return [f"{usdz}: the package is empty"]
    if not names[0].endswith(".usdc"):
        findings.append(f"{usdz}: its first file is {names[0]}, not a usdc layer")
    layers = [n for n in names if n.endswith((".usd", ".usda", ".usdc"))]
    if len(layers) != 1:
        findings.append(f"{usdz}: {len(layers)} USD layers ({', '.join(layers)}); ARKit takes a single usdc layer")
    for name in names:
        if not name.lower().endswith(ARKIT_FILE_TYPES):
            findings.append(f"{usdz}[{name}]: file type {Path(name).suffix or '(none)'} is not one ARKit reads")
    stage = Usd.Stage.Open(str(usdz))
    if UsdGeom.GetStageUpAxis(stage) != UsdGeom.Tokens.y:
        findings.append(f"{usdz}: upAxis is {UsdGeom.GetStageUpAxis(stage)}, ARKit needs Y")
    for prim in stage.Traverse():
        if prim.IsA(UsdShade.Shader):
            shader_id = UsdShade.Shader(prim).GetIdAttr().Get()
            if shader_id not in ARKIT_SHADER_IDS:
                findings.append(f"{prim.GetPath()}: shader id {shader_id} is not a UsdPreviewSurface node")
    return findings
