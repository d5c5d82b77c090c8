"""The project's ``jax.jit``: the same function, with XLA options measured to matter on CPUs.

On XLA:CPU (jaxlib 0.10) reductions are by default offloaded to YNNPACK "library fusions". For
the LM's per-pixel channel sums that is about 2x slower than XLA's own loop fusions: on the
2-core CPU the 15 LM steps at full resolution took 0.84 s of CPU time with the defaults and
0.42 s with YNNPACK kept for convolutions only, while the U-Nets' time did not change
(``python benchmarks/bench_lm.py --xla-options default`` vs ``--xla-options project``). So every jitted entry point of
the project (inference, training and evaluation steps, the benchmarks) compiles with
:data:`CPU_COMPILER_OPTIONS` on CPUs. Other backends get no extra options.

Set ``HIACC_XLA_CPU_OPTIONS=default`` to compile with XLA's defaults instead. If this jaxlib does
not know an option, :func:`compiler_options` warns once and uses XLA's defaults.
"""

from __future__ import annotations

import functools
import os
import warnings

import jax
import jax.numpy as jnp

#: XLA:CPU options: YNNPACK fusions for convolutions only (not for reductions).
CPU_COMPILER_OPTIONS = {
    "xla_cpu_experimental_ynn_fusion_type": "LIBRARY_FUSION_TYPE_INDIVIDUAL_CONVOLUTION",
}


@functools.lru_cache(maxsize=None)
def _supported(backend: str) -> bool:
    try:
        jax.jit(lambda x: x + 1, compiler_options=CPU_COMPILER_OPTIONS).lower(
            jnp.zeros((), jnp.float32)
        ).compile()
        return True
    except Exception as err:  # an unknown option name or value in another jaxlib
        warnings.warn(
            f"hiacc_jax: this jaxlib rejects the XLA:CPU options {CPU_COMPILER_OPTIONS} ({err}); "
            "compiling with XLA's defaults (the LM is then about 2x slower on CPUs)",
            RuntimeWarning,
            stacklevel=3,
        )
        return False


def compiler_options(backend: str | None = None) -> dict | None:
    """The options :func:`jit` passes for ``backend`` (default: JAX's default backend)."""
    backend = backend or jax.default_backend()
    if backend != "cpu" or os.environ.get("HIACC_XLA_CPU_OPTIONS", "") == "default":
        return None
    return dict(CPU_COMPILER_OPTIONS) if _supported(backend) else None


class _Jitted:
    """``jax.jit(fun, ...)`` created on first use, so that defining one (e.g. at import time)
    neither initialises a JAX backend nor fixes the options before the backend is known."""

    def __init__(self, fun, kwargs):
        self._fun, self._kwargs, self._jitted = fun, kwargs, None
        functools.update_wrapper(self, fun)

    def _get(self):
        if self._jitted is None:
            kwargs = dict(self._kwargs)
            if "compiler_options" not in kwargs:
                kwargs["compiler_options"] = compiler_options()
            self._jitted = jax.jit(self._fun, **kwargs)
        return self._jitted

    def __call__(self, *args, **kwargs):
        return self._get()(*args, **kwargs)

    def __getattr__(self, name):  # lower, trace, eval_shape, clear_cache, ...
        if name.startswith("__"):
            raise AttributeError(name)
        return getattr(self._get(), name)


def jit(fun=None, **kwargs):
    """``jax.jit(fun, **kwargs)`` plus :func:`compiler_options` (unless given explicitly).

    Usable as ``jit(f, static_argnames=...)`` or as a decorator ``@jit`` / ``@jit(donate_argnums=0)``.
    The underlying ``jax.jit`` object is made on the first call (or attribute access).
    """
    if fun is None:
        return functools.partial(jit, **kwargs)
    return _Jitted(fun, kwargs)
