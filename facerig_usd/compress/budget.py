"""The talk's memory slide ("Total Diffuse/Normal/AO Texture Memory: Diffuse, Normals, AO, + PCA for all 3,
plus tiny regions weights, everything BC7 compressed, total 8.7 MB"), from what an actor holds: every texture
the realtime rig samples (read from the DDS headers: size, format, mips, bytes of blocks) and the region weights
a frame sets as shader constants. The talk's MB are MiB: its "single 2k map is 5.33MB with BC7" is 2048^2 bytes
with a full mip chain, 5.33 MiB.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

from pxr import Usd

from facerig_usd.compress.bc7 import dds_info
from facerig_usd.errors import FaceRigError

__all__ = ["TALK_BUDGET_MIB", "MemoryRow", "MemoryTable", "actor_memory_table"]

TALK_BUDGET_MIB = 8.7
MIB = 1 << 20


@dataclass
class MemoryRow:
    name: str
    role: str
    width: int
    height: int
    format: str
    mips: int
    bytes: int

    def as_dict(self) -> dict:
        return asdict(self)


@dataclass
class MemoryTable:
    rows: list[MemoryRow]

    @property
    def total_bytes(self) -> int:
        return sum(row.bytes for row in self.rows)

    @property
    def budget_bytes(self) -> int:
        return int(TALK_BUDGET_MIB * MIB)

    def as_dict(self) -> dict:
        return {"rows": [row.as_dict() for row in self.rows], "total_bytes": self.total_bytes,
                "total_mib": self.total_bytes / MIB, "budget_mib": TALK_BUDGET_MIB,
                "within_budget": self.total_bytes <= self.budget_bytes}

    def text(self) -> str:
        lines = [f"{'texture':<22} {'what':<34} {'size':>11} {'format':<15} {'mips':>4} {'MiB':>7}"]
        for row in self.rows:
            size = f"{row.width} x {row.height}" if row.width else ""
            lines.append(f"{row.name:<22} {row.role:<34} {size:>11} {row.format:<15} "
                         f"{row.mips or '':>4} {row.bytes / MIB:>7.3f}")
        verdict = "within" if self.total_bytes <= self.budget_bytes else "OVER"
        lines.append(f"{'total':<22} {'':<34} {'':>11} {'':<15} {'':>4} {self.total_bytes / MIB:>7.3f}  "
                     f"({verdict} the talk's {TALK_BUDGET_MIB} MiB)")
        return "\n".join(lines)


def _texture_row(asset, role: str, where: str) -> MemoryRow:
    if not asset or not asset.resolvedPath:
        raise FaceRigError(f"{where}: texture @{getattr(asset, 'path', '')}@ does not exist")
    info = dds_info(asset.resolvedPath)
    return MemoryRow(Path(asset.resolvedPath).name, role, info.width, info.height, info.format_name, info.mips,
                     info.payload_bytes)


def actor_memory_table(stage: Usd.Stage) -> MemoryTable:
    """Every texture of the stage's BC7 PCA bases (means, bases) and region masks once, and each frame's region
    weights (float32 shader constants: sample channels x regions x components per basis)."""
    rows: dict[str, MemoryRow] = {}
    constants = 0
    masks: dict[str, MemoryRow] = {}
    for prim in stage.Traverse():
        if prim.GetTypeName() == "FaceRigPCABasis" and prim.GetAttribute("encoding").Get() == "bc7":
            channel = prim.GetAttribute("channel").Get()
            mean = prim.GetAttribute("meanTexture").Get()
            where = str(prim.GetPath())
            if mean and mean.resolvedPath not in rows:
                rows[mean.resolvedPath] = _texture_row(mean, f"regular map ({channel} mean)", where)
            elif mean:
                rows[mean.resolvedPath].role = rows[mean.resolvedPath].role.rstrip(")") + f", {channel})"
            for i, asset in enumerate(prim.GetAttribute("basisTextures").Get() or []):
                rows[asset.resolvedPath or asset.path] = _texture_row(asset, f"{channel} PCA, zoomed ({i + 1})",
                                                                      where)
            constants += 4 * ((prim.GetAttribute("sampleChannels").Get() or 1)
                              * (prim.GetAttribute("regionCount").Get() or 0)
                              * (prim.GetAttribute("componentCount").Get() or 0))
        for attr in prim.GetAttributes():
            name = attr.GetName()
            if name.startswith("faceRegion:") and name.endswith(":maskTexture"):
                asset = attr.Get()
                if asset and asset.path.endswith(".dds") and asset.resolvedPath not in masks:
                    masks[asset.resolvedPath] = _texture_row(asset, "region masks", str(prim.GetPath()))
    table = list(rows.values()) + list(masks.values())
    if constants:
        table.append(MemoryRow("region weights", "a frame's shader constants (float32)", 0, 0, "float32", 0,
                               constants))
    return MemoryTable(table)
