"""Benchmark: ``hiacc_jax.localize`` per option set (compile time, steady-state latency).

A batch of random images (or, with ``--data-root``, the first frames of a test split) through the
CPU-scale model (``experiments.configs`` ``cpu``: compact U-Nets, satellite 256², ground
128×512, 3 LM rounds) with random weights, or a trained run (``--run-dir``). For each option set:
the first call (trace + compile + run) and the median of ``--runs`` further calls, and the mean
number of LM steps run (early stopping). Smallest setting: ``--batch 1 --runs 1 --only fixed``.

    python benchmarks/bench_inference.py [--run-dir D] [--data-root R --split test1]
                                         [--batch 4] [--runs 3] [--only fixed,early,grid,known]

Prints one JSON line per option set.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import numpy as np

from hiacc_jax import inference as inf


def make_inputs(args, loc, sizes):
    if args.data_root:
        from pathlib import Path

        from hiacc_jax.sequence import open_split

        root = Path(args.data_root)
        _, inputs = open_split(root, root / f"{args.split}_files.txt", loc, sizes)
        items = [inputs.item(i) for i in range(args.batch)]
        return (
            np.stack([it["sat"] for it in items]),
            np.stack([it["grd"] for it in items]),
            np.stack([it["K"] for it in items]),
        )
    rng = np.random.default_rng(0)
    A, (H, W) = sizes["sat_side_px"], sizes["grd_hw"]
    K = np.array([[0.6 * W, 0, W / 2 - 0.5], [0, 0.6 * W, 0.45 * H], [0, 0, 1]], np.float32)
    return (
        rng.uniform(size=(args.batch, A, A, 3)).astype(np.float32),
        rng.uniform(size=(args.batch, H, W, 3)).astype(np.float32),
        K,
    )


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--run-dir", default=None)
    ap.add_argument("--data-root", default=None)
    ap.add_argument("--split", default="test1")
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--only", default="fixed,early,grid,known")
    args = ap.parse_args(argv)

    from experiments import configs

    exp = configs.get_config("cpu")
    sizes = {
        "sat_side_px": exp.data.sat_side_px,
        "grd_hw": tuple(exp.data.grd_hw),
        "preset": exp.data.preset,
    }
    if args.run_dir:
        from hiacc_jax.checkpoints import load_run_params
        from hiacc_jax.config import ModelConfig, from_dict

        params, rec = load_run_params(args.run_dir, "best")  # what Localizer.from_checkpoint reads
        loc = inf.Localizer(params, from_dict(ModelConfig, rec["model"]))
        sizes = {
            "sat_side_px": int(rec["data"]["sat_side_px"]),
            "grd_hw": tuple(rec["data"]["grd_hw"]),
            "preset": rec["data"]["preset"],
        }
        model = f"run {args.run_dir}"
    else:
        loc = inf.Localizer.random(exp.model, seed=0)
        model = "cpu config, random weights"
    sat, grd, K = make_inputs(args, loc, sizes)
    option_sets = {
        "fixed": inf.InferenceOptions(),
        "early": inf.InferenceOptions(early_stop=True),
        "grid": inf.InferenceOptions(starts=inf.start_grid()),
        "known": inf.InferenceOptions(known_heading=True),
    }
    for name in args.only.split(","):
        options = option_sets[name]
        t = time.perf_counter()
        r = loc.localize(sat, grd, K, options=options)
        first = time.perf_counter() - t
        times = []
        for _ in range(args.runs):
            t = time.perf_counter()
            r = loc.localize(sat, grd, K, options=options)
            times.append(time.perf_counter() - t)
        print(
            json.dumps(
                {
                    "options": name,
                    "model": model,
                    "batch": args.batch,
                    "sat_side": sizes["sat_side_px"],
                    "grd_hw": list(sizes["grd_hw"]),
                    "first_call_s": round(first, 3),
                    "median_call_s": round(statistics.median(times), 4),
                    "per_sample_ms": round(1000 * statistics.median(times) / args.batch, 1),
                    "mean_lm_steps": float(np.mean(r.n_steps)),
                    "n_starts": len(options.starts),
                }
            ),
            flush=True,
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
