"""Every prim path of an actor is named once, in ``facerig_usd/actor.py`` (``ACTOR_PRIM`` itself in
``stage.py``, which actor.py builds on): no other production module spells a path under ``/Actor``."""
from __future__ import annotations

import ast
import re

from conftest import REPO

PATH = re.compile(r"^/Actor(/[A-Za-z_][A-Za-z0-9_]*)*/?$")
OWNERS = {"facerig_usd/actor.py", "facerig_usd/stage.py"}


def _literals(tree: ast.AST):
    for node in ast.walk(tree):
        if isinstance(node, ast.Constant) and isinstance(node.value, str) and PATH.match(node.value):
            yield node.lineno, node.value
        elif isinstance(node, ast.JoinedStr) and node.values and isinstance(node.values[0], ast.Constant) \
                and str(node.values[0].value).startswith("/Actor") and " " not in str(node.values[0].value):
            yield node.lineno, str(node.values[0].value) + "..."


def test_no_production_module_but_actor_py_spells_an_actor_prim_path():
    found = []
    for folder in ("facerig_usd", "validators", "exporters"):
        for path in (REPO / folder).rglob("*.py"):
            relative = path.relative_to(REPO).as_posix()
            if relative in OWNERS:
                continue
            found += [f"{relative}:{line}: {text}" for line, text in _literals(ast.parse(path.read_text()))]
    assert found == [], "prim paths outside facerig_usd/actor.py:\n" + "\n".join(found)


def test_stage_py_spells_only_the_actor_prim():
    literals = [text for _, text in _literals(ast.parse((REPO / "facerig_usd" / "stage.py").read_text()))]
    assert literals == ["/Actor"]
