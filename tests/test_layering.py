"""The packages import in data-flow order: the shared helpers import no stage, a stage imports only shared
helpers and the stages before it, and nothing in production imports the synthetic-data generator."""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

from conftest import REPO
from facerig_usd.pipeline import STAGES as PIPELINE

SHARED = {"errors", "files", "geometry", "stage", "actor", "schema", "schemas", "progress", "driven", "jit", "pipeline"}
STAGES = [spec.package for spec in PIPELINE]   # data-flow order, as the pipeline declares it: later after earlier
TOOLS = {"cli", "info", "validators", "exporters", "samples", "build"}


def _modules() -> dict[str, Path]:
    found = {}
    for root, package in ((REPO / "facerig_usd", "facerig_usd"), (REPO / "validators", "facerig_usd.validators"),
                          (REPO / "exporters", "facerig_usd.exporters")):
        for path in root.rglob("*.py"):
            parts = path.relative_to(root).with_suffix("").parts
            name = ".".join((package, *parts)).removesuffix(".__init__")
            found[name] = path
    return found


def _imports(path: Path, module: str) -> set[str]:
    tree = ast.parse(path.read_text())
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = module.rsplit(".", node.level if not path.name == "__init__.py" else node.level - 1)[0]
                names.add(f"{base}.{node.module}" if node.module else base)
            elif node.module:
                names.add(node.module)
    return {n for n in names if n.startswith("facerig_usd")}


def _part(name: str) -> str:
    parts = name.split(".")
    return parts[1] if len(parts) > 1 else ""


MODULES = _modules()


def test_the_walk_sees_the_packages():
    parts = {_part(m) for m in MODULES}
    assert set(STAGES) | {"geometry", "samples", "validators"} <= parts


@pytest.mark.parametrize("module", sorted(MODULES))
def test_imports_follow_the_data_flow(module):
    part = _part(module)
    for imported in _imports(MODULES[module], module):
        target = _part(imported)
        if target in ("", part):
            continue
        if part == "geometry":
            assert target in {"errors", "files"}, f"{module} (shared geometry) imports {imported}"
        elif part in SHARED:
            assert target in SHARED, f"{module} (shared) imports the stage or tool {imported}"
        elif part in STAGES:
            allowed = SHARED | set(STAGES[:STAGES.index(part)])
            assert target in allowed, f"{module} (stage {part}) imports {imported}, which is not before it"
        if part not in ("samples", "cli"):
            assert target != "samples", f"production module {module} imports the synthetic-data generator"
