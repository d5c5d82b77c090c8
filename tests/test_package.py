"""The package surface: every advertised name resolves; the data readers stay JAX-free."""

from __future__ import annotations

import pkgutil
import subprocess
import sys

import pytest

import hiacc_jax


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


@pytest.mark.parametrize("module", DATA_MODULES)
def test_data_modules_do_not_import_jax(module):
    # Data-loading worker processes import hiacc_jax.data only; no data module may pull in JAX.
    code = (
        f"import sys, importlib; importlib.import_module({module!r}); "
        "print(sorted(m for m in ('jax', 'flax', 'optax') if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]", out.stdout + out.stderr
