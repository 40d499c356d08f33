"""The documents that a newcomer reads say what the code does: every environment variable it reads is in
docs/environment.md, and every document the README links to exists."""
from __future__ import annotations

import re

from conftest import REPO

READS = re.compile(r"""(?:environ\.get|getenv|environ\[|setdefault)\(?\s*["']([A-Z][A-Z0-9_]+)["']""")
NAMED = re.compile(r"""^[A-Z_]*VARIABLE\s*=\s*["']([A-Z][A-Z0-9_]+)["']""", re.M)


def _variables_read() -> dict[str, str]:
    found = {}
    for folder in ("facerig_usd", "validators", "exporters"):
        for path in (REPO / folder).rglob("*.py"):
            text = path.read_text()
            for name in READS.findall(text) + NAMED.findall(text):
                found.setdefault(name, path.relative_to(REPO).as_posix())
    return found


def test_every_environment_variable_the_code_reads_is_documented():
    variables = _variables_read()
    assert {"FACERIG_ICT_DIR", "FACERIG_TRACEBACK", "DRJIT_LIBLLVM_PATH"} <= set(variables)   # the scan works
    documented = set(re.findall(r"^\| `([A-Z][A-Z0-9_]+)`", (REPO / "docs" / "environment.md").read_text(), re.M))
    missing = {name: where for name, where in variables.items() if name not in documented}
    assert not missing, f"read by the code, missing from docs/environment.md: {missing}"


def test_the_readme_links_only_to_documents_that_exist():
    readme = (REPO / "README.md").read_text()
    links = re.findall(r"\]\(([^)#]+)\)", readme)
    assert links
    assert [link for link in links if not (REPO / link).exists()] == []
