"""The package as a wheel would ship it: every subpackage listed, so a non-editable install is whole."""
from __future__ import annotations

import tomllib
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def test_every_subpackage_is_in_the_wheel():
    settings = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]
    listed = set(settings["packages"])
    mapped = settings["package-dir"]
    on_disk = {".".join(init.parent.relative_to(REPO).parts) for init in (REPO / "facerig_usd").rglob("__init__.py")}
    for package, folder in mapped.items():
        assert (REPO / folder / "__init__.py").exists(), f"{package} maps to {folder}/, which is no package"
        on_disk.add(package)
    assert on_disk - listed == set(), "not in pyproject.toml's [tool.setuptools] packages"


def test_the_shaders_ship_as_package_data():
    """The realtime shaders are files, not modules: the wheel has them only through package-data."""
    from fnmatch import fnmatch

    settings = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]
    patterns = settings["package-data"]["facerig_usd.render"]
    shaders = [p.relative_to(REPO / "facerig_usd" / "render").as_posix()
               for p in (REPO / "facerig_usd" / "render" / "shaders").iterdir()]
    assert shaders and all(any(fnmatch(s, pattern) for pattern in patterns) for s in shaders)
