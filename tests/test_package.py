"""The package surface: every advertised name resolves; the data readers stay JAX-free."""

from __future__ import annotations

import importlib
import pkgutil
import re
import subprocess
import sys
from pathlib import Path

import pytest

import hiacc_jax

REPO = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("name", hiacc_jax.__all__)
def test_every_public_name_resolves(name):
    obj = getattr(hiacc_jax, name)
    assert obj is not None and getattr(obj, "__name__", name) == name


def test_unknown_name_raises_attribute_error():
    with pytest.raises(AttributeError, match="no attribute 'not_a_name'"):
        _ = hiacc_jax.not_a_name


def _data_modules() -> list[str]:
    import hiacc_jax.data

    found = pkgutil.walk_packages(hiacc_jax.data.__path__, "hiacc_jax.data.")
    return ["hiacc_jax.data", *sorted(m.name for m in found)]


DATA_MODULES = _data_modules()


def test_the_data_module_list_is_complete():
    # walk_packages must see the readers and the synthetic world, or the test below checks nothing
    for name in ("kitti", "kitti_layout", "loader", "ford", "satellite_tiles", "errors"):
        assert f"hiacc_jax.data.{name}" in DATA_MODULES, DATA_MODULES
    assert any(m.startswith("hiacc_jax.data.synthetic") for m in DATA_MODULES), DATA_MODULES


def test_data_modules_do_not_import_jax():
    # Data-loading worker processes import hiacc_jax.data only; no data module may pull in JAX.
    # One fresh process imports them in turn and names the first one after which JAX is loaded.
    code = (
        "import sys, importlib\n"
        f"for name in {DATA_MODULES!r}:\n"
        "    importlib.import_module(name)\n"
        "    bad = sorted(m for m in ('jax', 'flax', 'optax') if m in sys.modules)\n"
        "    if bad:\n"
        "        print(name, 'imports', bad); break\n"
        "else:\n"
        "    print('clean')\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "clean", out.stdout + out.stderr


def _readme_names() -> list[str]:
    """Every dotted ``hiacc_jax...`` / ``experiments...`` name the README and the pages under
    ``docs/`` show in backticks."""
    pages = [REPO / "README.md", *sorted((REPO / "docs").glob("*.md"))]
    text = "\n".join(page.read_text() for page in pages)
    names = re.findall(r"`((?:hiacc_jax|experiments)(?:\.[A-Za-z_][A-Za-z0-9_]*)+)", text)
    return sorted(set(names))


@pytest.mark.parametrize("name", _readme_names())
def test_every_name_the_readme_shows_exists(name):
    parts = name.split(".")
    for split in range(len(parts), 0, -1):
        try:
            obj = importlib.import_module(".".join(parts[:split]))
        except ModuleNotFoundError:
            continue
        for attr in parts[split:]:
            obj = getattr(obj, attr)
        return
    raise AssertionError(f"README or docs/ name {name}, which does not exist")
