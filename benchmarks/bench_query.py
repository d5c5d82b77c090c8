"""Benchmark: one whole query (both U-Nets + the 15 coarse-to-fine LM steps), full resolution.

Satellite 512x512, ground 256x1024, the default model (`ModelConfig()`: VGG16 U-Nets, default LM)
with random weights (speed does not depend on them), jitted, inference mode (no gradients).
Reports the median and spread of `--runs` timed calls after a warm-up, the features-only time of
the same call for the split, the throughput at the `--batches` sizes, and the process's peak RSS.
Runs unchanged on a GPU (the device is printed). The reference (PyTorch, no_grad, 2 threads) takes
6.45 s per query on the 2-core CPU; the target is <= 3.3 s (<= 20 ms on an H100).

    python benchmarks/bench_query.py [--runs 5] [--batches 1,4] [--preset default|reference]

It times the model's forward (:class:`~hiacc_jax.models.localizer.CrossViewLocalizer`); the
public API's own overhead (input checks, covariance, several starts) is what
``benchmarks/bench_inference.py`` measures.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from common import wall_seconds  # noqa: E402

from hiacc_jax import constants  # noqa: E402
from hiacc_jax.config import ModelConfig  # noqa: E402
from hiacc_jax.models.localizer import CrossViewLocalizer, init_model  # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--batches", default="1,4", help="comma-separated batch sizes")
    ap.add_argument("--preset", choices=("default", "reference"), default="default")
    ap.add_argument("--sat", type=int, default=512)
    ap.add_argument("--grd", default="256x1024")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)

    cfg = ModelConfig.reference() if args.preset == "reference" else ModelConfig()
    gh, gw = (int(x) for x in args.grd.lower().split("x"))
    variables = init_model(cfg, jax.random.key(0), sat_hw=(args.sat, args.sat), grd_hw=(gh, gw))
    model = CrossViewLocalizer(cfg)

    @jax.jit
    def query(variables, sat, grd, K):
        return model.apply(variables, sat, grd, K).pose

    @jax.jit
    def features(variables, sat, grd):
        return model.apply(variables, sat, grd, method=CrossViewLocalizer.extract)

    rng = np.random.default_rng(0)
    K0 = np.asarray(constants.REFERENCE_K_256x1024, np.float32).copy()
    K0[:2] *= np.array([gw / 1024.0, gh / 256.0], np.float32)[:, None]
    rows = []
    print(
        json.dumps(
            {
                "device": str(jax.devices()[0]),
                "jax": jax.__version__,
                "cpu_count": os.cpu_count(),
                "loadavg_before": os.getloadavg(),
            }
        )
    )
    for batch in (int(b) for b in args.batches.split(",")):
        sat = jnp.asarray(rng.uniform(size=(batch, args.sat, args.sat, 3)).astype(np.float32))
        grd = jnp.asarray(rng.uniform(size=(batch, gh, gw, 3)).astype(np.float32))
        K = jnp.asarray(np.broadcast_to(K0, (batch, 3, 3)).copy())
        t0 = time.perf_counter()
        jax.block_until_ready(query(variables, sat, grd, K))
        first = time.perf_counter() - t0
        tq = wall_seconds(query, variables, sat, grd, K, runs=args.runs)
        tf = wall_seconds(features, variables, sat, grd, runs=args.runs)
        row = {
            "batch": batch,
            "preset": args.preset,
            "query_median_s": round(statistics.median(tq), 4),
            "query_min_s": round(min(tq), 4),
            "query_max_s": round(max(tq), 4),
            "features_median_s": round(statistics.median(tf), 4),
            "per_query_s": round(statistics.median(tq) / batch, 4),
            "queries_per_s": round(batch / statistics.median(tq), 3),
            "first_call_s": round(first, 2),
            "runs": args.runs,
        }
        rows.append(row)
        print(json.dumps(row), flush=True)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    summary = {"rows": rows, "peak_rss_mib": round(peak), "loadavg_after": os.getloadavg()}
    print(json.dumps({k: summary[k] for k in ("peak_rss_mib", "loadavg_after")}))
    if args.json:
        args.json.write_text(json.dumps(summary, indent=2))
    return summary


if __name__ == "__main__":
    main()
