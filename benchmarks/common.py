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


def wall_seconds(fn, *args, runs: int = 3) -> list[float]:
    """Wall times of ``runs`` calls of ``fn(*args)`` after one warm-up (compile) call, each
    waited for with ``jax.block_until_ready``."""
    import jax

    jax.block_until_ready(fn(*args))
    ts = []
    for _ in range(runs):
        t = time.perf_counter()
        jax.block_until_ready(fn(*args))
        ts.append(time.perf_counter() - t)
    return ts


def median_seconds(fn, *args, runs: int = 3) -> float:
    """Median of :func:`wall_seconds`."""
    return statistics.median(wall_seconds(fn, *args, runs=runs))


def model_config(name: str, compute_dtype: str = "float32"):
    """``default`` | ``reference`` | ``compact<divisor>`` as a :class:`ModelConfig`."""
    from hiacc_jax.config import ModelConfig

    if name == "default":
        cfg = ModelConfig()
    elif name == "reference":
        cfg = ModelConfig.reference()
    elif name.startswith("compact"):
        cfg = ModelConfig.compact(int(name[len("compact") :] or 8))
    else:
        raise SystemExit(f"--model must be default, reference or compact<divisor>, got {name!r}")
    return cfg.replace(compute_dtype=compute_dtype)


def train_batch(batch: int, sat_side: int, grd_hw: tuple[int, int], seed: int = 0) -> dict:
    """A random training batch (``sat``, ``grd`` in [0, 1], the reference intrinsics scaled to
    ``grd_hw``, normalised ``pose`` labels) as JAX arrays."""
    import jax.numpy as jnp

    from hiacc_jax import constants

    rng = np.random.default_rng(seed)
    K = np.array(constants.REFERENCE_K_256x1024, np.float32).copy()
    K[0] *= grd_hw[1] / 1024.0
    K[1] *= grd_hw[0] / 256.0
    return {
        "sat": jnp.asarray(rng.uniform(size=(batch, sat_side, sat_side, 3)).astype(np.float32)),
        "grd": jnp.asarray(rng.uniform(size=(batch, *grd_hw, 3)).astype(np.float32)),
        "K": jnp.asarray(np.broadcast_to(K, (batch, 3, 3)).copy()),
        "pose": jnp.asarray(rng.uniform(-1, 1, size=(batch, 3)).astype(np.float32)),
    }


def time_steps(step, state, data, steps: int):
    """``(first_s, times, state, metrics)``: one call of the training step ``step(state,
    data)`` (for a jitted step its compilation; for a compiled one a warm-up), then ``steps``
    timed calls, each waited for with ``jax.block_until_ready``; the state is carried."""
    import jax

    t0 = time.perf_counter()
    state, metrics = step(state, data)
    jax.block_until_ready(metrics)
    first_s = time.perf_counter() - t0
    times = []
    for _ in range(steps):
        t0 = time.perf_counter()
        state, metrics = step(state, data)
        jax.block_until_ready(metrics)
        times.append(time.perf_counter() - t0)
    return first_s, times, state, metrics


def memory_analysis_gib(compiled) -> dict:
    """XLA's memory analysis of a compiled program in GiB (temporaries, arguments, outputs,
    aliased, code), or ``{"memory_analysis": "not reported by this backend"}``."""
    mem = compiled.memory_analysis()
    if mem is None:
        return {"memory_analysis": "not reported by this backend"}
    out = {}
    for field in (
        "temp_size_in_bytes",
        "argument_size_in_bytes",
        "output_size_in_bytes",
        "alias_size_in_bytes",
        "generated_code_size_in_bytes",
    ):
        value = getattr(mem, field, None)
        if value is not None:
            out[field.replace("_size_in_bytes", "_GiB")] = round(value / 1024**3, 3)
    return out


def peak_memory_gib() -> dict:
    """This process's peak RSS and, where the backend reports it, the device's peak bytes."""
    import resource

    import jax

    out = {"peak_rss_GiB": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024**2, 2)}
    dev = jax.devices()[0]
    stats = dev.memory_stats() if hasattr(dev, "memory_stats") else None
    if stats and "peak_bytes_in_use" in stats:
        out["device_peak_GiB"] = round(stats["peak_bytes_in_use"] / 1024**3, 2)
    return out


#: float32 FLOPs per cycle per core of the widest fused multiply-add the CPU's flags advertise,
#: assuming two FMA pipes of that width (AVX2 + FMA: Intel since Haswell, AMD since Zen 2; AVX-512:
#: Intel Xeon with two 512-bit FMA units, AMD Zen 5). A CPU with one 512-bit pipe, or Zen 4's
#: double-pumped 256-bit pipes, reaches half the AVX-512 figure: the nominal peak is an upper bound.
FLOPS_PER_CYCLE = (("avx512f", 64), ("fma", 32), ("avx", 16), ("sse2", 8))


def cpu_nominal_peak(cpuinfo: str | None = None, cpus: int | None = None) -> dict | None:
    """The CPU's nominal float32 peak from ``/proc/cpuinfo`` (or ``cpuinfo``, its text):
    ``cores × clock × FLOPs per cycle`` (:data:`FLOPS_PER_CYCLE`), or None where the file, the
    clock or the flags are missing (not Linux, or an unknown layout).

    ``cpus`` is the number of logical CPUs this process may use (default: its affinity); with
    SMT (``siblings`` > ``cpu cores``) two logical CPUs share one core's pipes, so the count is
    scaled by ``cpu cores / siblings``. The clock is the largest ``cpu MHz`` listed: in a VM the
    base clock the hypervisor reports, so a CPU that boosts above it has a higher real peak.
    """
    import os
    from pathlib import Path

    if cpuinfo is None:
        try:
            cpuinfo = Path("/proc/cpuinfo").read_text()
        except OSError:
            return None
    fields: dict[str, list[str]] = {}
    for line in cpuinfo.splitlines():
        key, sep, value = line.partition(":")
        if sep:
            fields.setdefault(key.strip(), []).append(value.strip())
    try:
        mhz = max(float(v) for v in fields["cpu MHz"])
        flags = set(fields["flags"][0].split())
    except (KeyError, ValueError, IndexError):
        return None
    per_cycle, isa = next(((n, f) for f, n in FLOPS_PER_CYCLE if f in flags), (None, None))
    if per_cycle is None:
        return None
    if cpus is None:
        cpus = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    cores = float(cpus)
    try:
        siblings, per_package = int(fields["siblings"][0]), int(fields["cpu cores"][0])
        if siblings > per_package > 0:
            cores = cpus * per_package / siblings
    except (KeyError, ValueError, IndexError):
        pass
    return {
        "gflops": round(cores * mhz * 1e-3 * per_cycle, 1),
        "cores": cores,
        "mhz": mhz,
        "flops_per_cycle": per_cycle,
        "isa": isa,
    }


def measured_matmul_gflops(
    sides=(2048, 4096), runs: int = 3, dtype: str = "float32", compiler_options=None
) -> dict:
    """The best rate of a square XLA matrix product in ``dtype`` (float32 accumulation) on the
    default device (GFLOP/s), the attainable peak a dense convolution can be compared with; per
    side and the best. ``compiler_options``: XLA options to compile it with (None: XLA's)."""
    import jax
    import jax.numpy as jnp

    per_side = {}
    for n in sides:
        a = jax.random.normal(jax.random.key(n), (n, n), jnp.dtype(dtype))
        mm = jax.jit(lambda m: jnp.dot(m, m, preferred_element_type=jnp.float32))
        mm = mm.lower(a).compile(compiler_options)
        best = min(wall_seconds(mm, a, runs=runs))
        per_side[str(n)] = round(2 * n**3 / best / 1e9, 1)
    return {"gflops": max(per_side.values()), "per_side": per_side}
