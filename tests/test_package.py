"""The package surface: every advertised name resolves; the data readers stay JAX-free."""

from __future__ import annotations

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


def test_data_readers_do_not_import_jax():
    # Data-loading worker processes import hiacc_jax.data only; it must not pull in JAX.
    code = "import sys, hiacc_jax.data.kitti, hiacc_jax.data.loader; print('jax' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False", out.stdout + out.stderr
