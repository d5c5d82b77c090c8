"""hiacc_jax.compilation: the project's jit options (CPU only), their opt-out, and unchanged numbers."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hiacc_jax import compilation as hc


def _channel_sums(x, g):
    return jnp.sum(x * g, axis=-1), jnp.sum(x * x, axis=-1)


def test_cpu_gets_the_options_other_backends_none(monkeypatch):
    monkeypatch.delenv("HIACC_XLA_CPU_OPTIONS", raising=False)
    assert hc.compiler_options("cpu") == hc.CPU_COMPILER_OPTIONS
    assert hc.compiler_options("gpu") is None
    monkeypatch.setenv("HIACC_XLA_CPU_OPTIONS", "default")
    assert hc.compiler_options("cpu") is None


@pytest.mark.skipif(jax.default_backend() != "cpu", reason="XLA:CPU option")
def test_reductions_are_not_library_fusions_and_values_are_unchanged(monkeypatch):
    monkeypatch.delenv("HIACC_XLA_CPU_OPTIONS", raising=False)
    rng = np.random.default_rng(0)
    x = jnp.asarray(rng.standard_normal((4096, 64)).astype(np.float32))
    g = jnp.asarray(rng.standard_normal((4096, 64)).astype(np.float32))
    ours = hc.jit(_channel_sums)
    plain = jax.jit(_channel_sums)
    assert "__ynn_fusion" not in ours.lower(x, g).compile().as_text()
    for a, b in zip(ours(x, g), plain(x, g)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-5)


def test_decorator_forms_and_explicit_options_pass_through():
    @hc.jit
    def f(x):
        return x * 2

    @hc.jit(static_argnums=1)
    def h(x, n):
        return x * n

    assert float(f(jnp.float32(2))) == 4.0
    assert float(h(jnp.float32(2), 3)) == 6.0
    k = hc.jit(lambda x: x + 1, compiler_options=None)
    assert float(k(jnp.float32(1))) == 2.0


def test_defining_a_jitted_function_does_not_start_a_backend():
    import subprocess
    import sys

    code = (
        "from hiacc_jax import compilation as c\n"
        "f = c.jit(lambda x: x + 1)\n"
        "from jax._src import xla_bridge as xb\n"
        "print(len(xb._backends))\n"
        "print(float(f(1.0)), len(xb._backends) > 0)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["0", "2.0", "True"], out.stdout + out.stderr
