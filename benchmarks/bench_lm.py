"""Benchmark: the 15 LM steps for one query at full resolution (issue: core engine, speed target).

Satellite features 64²/128²/256² with 256/128/64 channels, ground features 32×128/64×256/128×512
(bottom halves used), random L2-normalised features, batch 1, jitted, median of N runs after a
warm-up. The reference (PyTorch, no_grad, 2 threads) takes 1.92 s for this on the 2-core CPU;
the target is ≤ 0.3 s.

    python benchmarks/bench_lm.py [--runs 5] [--preset default|reference] [--jacobian fused|jacfwd]

"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np
from common import random_feature_pyramid

from hiacc_jax import constants
from hiacc_jax.config import LMConfig
from hiacc_jax.lm import optimize_pose_batched


def make_inputs(batch: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    sats, grds = random_feature_pyramid(rng, batch)
    K = np.asarray(constants.REFERENCE_K_256x1024, np.float32)
    K = jnp.asarray(np.broadcast_to(K, (batch, 3, 3)).copy())
    init = jnp.asarray(rng.uniform(-0.3, 0.3, (batch, 3)).astype(np.float32))
    return sats, grds, K, init


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--batch", type=int, default=1)
    ap.add_argument("--preset", choices=("default", "reference"), default="default")
    ap.add_argument("--jacobian", choices=("fused", "jacfwd"), default="fused")
    ap.add_argument("--json", help="write the result here")
    args = ap.parse_args(argv)

    cfg = LMConfig.reference() if args.preset == "reference" else LMConfig()
    cfg = cfg.replace(jacobian=args.jacobian)
    sats, grds, K, init = make_inputs(args.batch)

    @jax.jit
    def run(sats, grds, K, init):
        return optimize_pose_batched(
            sats, grds, K, grd_image_hw=constants.GRD_IMAGE_HW, cfg=cfg, init_pose=init
        ).pose

    t0 = time.perf_counter()
    jax.block_until_ready(run(sats, grds, K, init))
    compile_s = time.perf_counter() - t0
    times, cpu = [], []
    for _ in range(args.runs):
        t0, c0 = time.perf_counter(), os.times()
        jax.block_until_ready(run(sats, grds, K, init))
        t1, c1 = time.perf_counter(), os.times()
        times.append(t1 - t0)
        cpu.append(c1.user - c0.user + c1.system - c0.system)
    result = {
        "what": "15 LM steps, full resolution",
        "batch": args.batch,
        "preset": args.preset,
        "jacobian": args.jacobian,
        "device": str(jax.devices()[0]),
        "cpu_count": os.cpu_count(),
        "first_call_s": round(compile_s, 3),
        "cpu_time_median_s": round(statistics.median(cpu), 4),
        "median_s": round(statistics.median(times), 4),
        "min_s": round(min(times), 4),
        "max_s": round(max(times), 4),
        "runs": args.runs,
        "loadavg": os.getloadavg(),
    }
    print(json.dumps(result, indent=2))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(result, f, indent=2)
    return result


if __name__ == "__main__":
    main()
