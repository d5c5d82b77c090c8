"""Benchmark: ``hiacc_jax.localize`` per option set (compile time, steady-state latency).

A batch of random images (or, with ``--data-root``, the first frames of a test split) through the
CPU-scale model (``experiments.configs`` ``cpu``: compact U-Nets, satellite 256², ground
128×512, 3 LM rounds) with random weights, or a trained run (``--run-dir``). For each option set:
the first call (trace + compile + run) and the median of ``--runs`` further calls, and the mean
number of LM steps run (early stopping). Smallest setting: ``--batch 1 --runs 1 --only fixed``.

    python benchmarks/bench_inference.py [--run-dir D] [--data-root R --split test1]
                                         [--batch 4] [--runs 3]
                                         [--only fixed,early,grid,known,converged,dense]

Prints one JSON line per option set.

``--dense-report``: issue 12's speed report at full resolution (sat 512², ground 256×1024, the
default VGG16 U-Nets of ``ModelConfig()``, random weights; inputs: a textured plane rendered in
the KITTI layout), batch 1 and 4 (``--batches``): the features, the dense search, the
refinement (plain: every level until converged; dense: the top-k candidates and the winner),
the whole query (``localize``) for the plain method (the paper's schedule and the default
until-converged refinement) and for dense+refine, the ratio dense+refine / plain, and the dense
search's time and XLA temp memory as the grid gets 2× and 4× finer (heading step and
translation step both; batch 1). Median of ``--runs`` after a warm-up call.

    PYTHONPATH=. python benchmarks/bench_inference.py --dense-report [--batches 1 4] [--runs 2]
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import numpy as np
from common import median_seconds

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


def _temp_mib(fn, *args):
    import jax

    try:
        ma = jax.jit(fn).lower(*args).compile().memory_analysis()
        return round((ma.temp_size_in_bytes + ma.output_size_in_bytes) / 2**20, 1)
    except Exception:  # noqa: BLE001 - not every backend reports it
        return float("nan")


def dense_report(batches, runs) -> None:
    """Issue 12's full-resolution timings (module docstring); one JSON line per measurement."""
    import jax
    import jax.numpy as jnp

    from hiacc_jax import refine, search
    from hiacc_jax.config import ModelConfig
    from hiacc_jax.inference import core
    from tests.search_scenes import rgb_scene

    cfg = ModelConfig()
    lm_cfg = cfg.lm
    loc = inf.Localizer.random(cfg, seed=0)
    hw, ext = (256, 1024), cfg.sat_extent_m
    plain = inf.InferenceOptions()
    schedule = inf.InferenceOptions(refinement="schedule")
    dense = inf.InferenceOptions(search="dense")

    scfg, rcfg = dense.search_config, dense.refine_config
    plain_rcfg = core.refine_config(lm_cfg, plain)

    def emit(**kw):
        print(json.dumps(kw), flush=True)

    for batch in batches:
        rng = np.random.default_rng(batch)
        truth = np.stack([rng.uniform(-15, 15, batch), rng.uniform(-15, 15, batch),
                          rng.uniform(-8, 8, batch)], -1)
        sat, grd, K = rgb_scene(truth, 512, hw)
        Kb = jnp.asarray(np.broadcast_to(K, (batch, 3, 3)))
        feats = jax.jit(lambda p, s, g: core.features(p, s, g, cfg, "unet"))
        t_feat = median_seconds(feats, loc.params, jnp.asarray(sat), jnp.asarray(grd), runs=runs)
        sf, gf, _ = feats(loc.params, jnp.asarray(sat), jnp.asarray(grd))

        def dense_fn(sf, gf, Kb):
            return jax.vmap(lambda a, b, k: search.dense_cost(
                a[scfg.level], b[scfg.level], k, hw, ext, lm_cfg, scfg).cost)(sf, gf, Kb)

        def sar_fn(sf, gf, Kb):
            return jax.vmap(lambda a, b, k: refine.search_and_refine(
                a, b, k, hw, ext, lm_cfg, scfg, rcfg).pose_norm)(sf, gf, Kb)

        def plain_fn(sf, gf, Kb):
            def one(a, b, k):
                inputs = refine.prepare_inputs(a, b, k, hw, ext, lm_cfg, lm_cfg.levels)
                return refine.refine(jnp.zeros(3, jnp.float32), inputs, lm_cfg, plain_rcfg)
            return jax.vmap(one)(sf, gf, Kb)

        t_dense = median_seconds(jax.jit(dense_fn), sf, gf, Kb, runs=runs)
        t_sar = median_seconds(jax.jit(sar_fn), sf, gf, Kb, runs=runs)
        t_plain_ref = median_seconds(jax.jit(plain_fn), sf, gf, Kb, runs=runs)
        steps = float(np.mean(np.asarray(jax.jit(plain_fn)(sf, gf, Kb).n_steps)))
        q = {}
        for name, opt in (("plain_schedule", schedule), ("plain_converged", plain),
                          ("dense_refine", dense)):
            q[name] = median_seconds(
                lambda o=opt, s=sat, g=grd, k=K: loc.localize(s, g, k, options=o).cost, runs=runs
            )
        emit(batch=batch, sat=512, grd_hw=list(hw), features_s=round(t_feat, 3),
             dense_search_s=round(t_dense, 3),
             dense_refinement_s=round(t_sar - t_dense, 3),
             plain_converged_refinement_s=round(t_plain_ref, 3),
             plain_converged_mean_steps=steps,
             query_plain_schedule_s=round(q["plain_schedule"], 3),
             query_plain_converged_s=round(q["plain_converged"], 3),
             query_dense_refine_s=round(q["dense_refine"], 3),
             ratio_dense_vs_plain_schedule=round(q["dense_refine"] / q["plain_schedule"], 3),
             ratio_dense_vs_plain_converged=round(q["dense_refine"] / q["plain_converged"], 3))
        if batch != batches[0]:
            continue
        for finer in (1, 2, 4):
            fcfg = search.SearchConfig(heading_step_deg=scfg.heading_step_deg / finer,
                                       subpixel=scfg.subpixel * finer)

            def fine_fn(sf, gf, Kb, fcfg=fcfg):
                return jax.vmap(lambda a, b, k: search.dense_cost(
                    a[fcfg.level], b[fcfg.level], k, hw, ext, lm_cfg, fcfg).cost)(sf, gf, Kb)

            shape = jax.eval_shape(fine_fn, sf, gf, Kb).shape
            emit(batch=batch, dense_grid_finer=finer, heading_step_deg=fcfg.heading_step_deg,
                 translation_step_cells=1 / fcfg.subpixel, grid=list(shape[1:]),
                 dense_search_s=round(median_seconds(jax.jit(fine_fn), sf, gf, Kb, runs=1), 3),
                 temp_mib=_temp_mib(fine_fn, sf, gf, Kb))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--run-dir", default=None)
    ap.add_argument("--data-root", default=None)
    ap.add_argument("--split", default="test1")
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--only", default="fixed,early,grid,known,converged,dense")
    ap.add_argument("--dense-report", action="store_true",
                    help="issue 12's full-resolution report (module docstring)")
    ap.add_argument("--batches", type=int, nargs="+", default=[1, 4])
    args = ap.parse_args(argv)
    if args.dense_report:
        dense_report(tuple(args.batches), max(args.runs, 1))
        return 0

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
    schedule = inf.InferenceOptions(refinement="schedule")
    option_sets = {
        "fixed": schedule,
        "early": schedule.replace(early_stop=True),
        "grid": schedule.replace(starts=inf.start_grid()),
        "known": schedule.replace(known_heading=True),
        "converged": inf.InferenceOptions(),
        "dense": inf.InferenceOptions(search="dense"),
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
