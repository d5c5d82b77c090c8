"""What several benchmark scripts share: the default model's feature-pyramid shapes at full
resolution, random L2-normalised pyramids of those shapes, and a median wall-clock timer.

Imported by the scripts beside it (``python benchmarks/bench_*.py`` puts this folder on the path).
"""

from __future__ import annotations

import statistics
import time

import numpy as np

#: Per LM level (0, 1, 2) of the default VGG16 U-Nets at full resolution (sat 512², ground
#: 256×1024): satellite side, ground feature size, channels.
SAT_SIDES = (64, 128, 256)
GRD_HW = ((32, 128), (64, 256), (128, 512))
CHANNELS = (256, 128, 64)


def random_feature_pyramid(rng: np.random.Generator, batch: int):
    """``(sats, grds)``: per level (B, A, A, C) / (B, h, w, C) float32 JAX arrays, each sample
    globally L2-normalised like the network's features (draws from ``rng`` in level order)."""
    import jax.numpy as jnp

    sats, grds = [], []
    for A, (h, w), c in zip(SAT_SIDES, GRD_HW, CHANNELS, strict=True):
        s = rng.standard_normal((batch, A, A, c)).astype(np.float32)
        g = rng.standard_normal((batch, h, w, c)).astype(np.float32)
        s /= np.linalg.norm(s.reshape(batch, -1), axis=1)[:, None, None, None]
        g /= np.linalg.norm(g.reshape(batch, -1), axis=1)[:, None, None, None]
        sats.append(jnp.asarray(s))
        grds.append(jnp.asarray(g))
    return sats, grds


def median_seconds(fn, *args, runs: int = 3) -> float:
    """Median wall time of ``fn(*args)`` over ``runs`` calls after one warm-up (compile) call,
    each waited for with ``jax.block_until_ready``."""
    import jax

    jax.block_until_ready(fn(*args))
    ts = []
    for _ in range(runs):
        t = time.perf_counter()
        jax.block_until_ready(fn(*args))
        ts.append(time.perf_counter() - t)
    return statistics.median(ts)
