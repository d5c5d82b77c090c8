"""Benchmark: variants of the training step, compiled in one process and stepped in turn.

CPU timings on a shared VM drift by 20-30 % within minutes (README, Performance), so two
settings timed in separate runs, even in separate processes run in turn
(``ab_train_step.py``), differ by more than most changes are worth. This compiles the training
step once per variant (the scale's config with the variant's ``a.b.c=value`` overrides, as
``python -m experiments.kitti`` takes them), runs each variant's first step (its loss printed:
variants that should not change the numbers show the same loss), then steps the variants in
turn, ``--rounds`` rounds of ``--steps`` steps each, every variant carrying its own state, and
prints per variant its fastest and median step and, round by round, how many times faster than
the first variant it ran (ratio of the round's medians).

    python benchmarks/ab_config_step.py [--scale cpu|full|small] [--rounds 5] [--steps 3]
        --variant "" --variant "model.unet.layout=NCHW" [--variant "train.remat=true ..."]
        [--json out.json]

A variant is a space-separated list of overrides; ``""`` is the scale's config itself. Scales
as ``profile_train.py``: ``cpu`` the ``cpu`` experiment's model and training config at batch 4
(satellite 256², ground 128×512), ``full`` the default model at batch 1 (512², 256×1024, 15 LM
steps), ``small`` tiny sizes (tests).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import jax  # noqa: E402
from common import train_batch  # noqa: E402
from profile_train import scale_setup  # noqa: E402

from experiments.configs import apply_overrides, cpu  # noqa: E402
from hiacc_jax.train import init_train_state, make_train_step  # noqa: E402


def variant_configs(scale: str, variant: str):
    """(model config, train config) of ``scale`` with ``variant``'s overrides applied."""
    mcfg, tcfg, *_ = scale_setup(scale)
    exp = dataclasses.replace(cpu(), model=mcfg, train=tcfg)
    exp = apply_overrides(exp, variant.split())
    return exp.model, exp.train


def run(scale: str, variants: list[str], rounds: int, steps: int) -> dict:
    if not variants:
        raise SystemExit('give at least one --variant ("" is the scale\'s config itself)')
    if rounds < 1 or steps < 1:
        raise SystemExit(f"--rounds and --steps must be >= 1, got {rounds}, {steps}")
    _, _, batch, sat_side, grd_hw = scale_setup(scale)
    configs = {}  # every variant is checked before any is compiled (compiling takes minutes)
    for v in variants:
        try:
            configs[v] = variant_configs(scale, v)
        except ValueError as e:
            raise SystemExit(f"variant {v!r}: {e}") from e
        if configs[v][1].batch_size != batch:
            raise SystemExit(f"variant {v!r} changes the batch size; compare at one batch size")
    data = train_batch(batch, sat_side, grd_hw)
    compiled, states, losses = {}, {}, {}
    for v in variants:
        mcfg, tcfg = configs[v]
        state = init_train_state(mcfg, tcfg)
        compiled[v] = make_train_step(mcfg, tcfg).lower(state, data).compile()
        states[v], metrics = compiled[v](state, data)
        losses[v] = float(metrics["loss"])
        if not math.isfinite(losses[v]):
            raise SystemExit(f"variant {v!r}: the first step's loss is {losses[v]}")
        print(f"{v or '(base)'}: first step's loss {losses[v]:.6f}", flush=True)
    times = {v: [[] for _ in range(rounds)] for v in variants}
    ratios = {v: [] for v in variants}  # per round: the first variant's median over this one's
    for r in range(rounds):
        for v in variants:
            for _ in range(steps):
                t0 = time.perf_counter()
                states[v], metrics = compiled[v](states[v], data)
                jax.block_until_ready(metrics)
                times[v][r].append(time.perf_counter() - t0)
        medians = {v: statistics.median(times[v][r]) for v in variants}
        for v in variants:
            ratios[v].append(medians[variants[0]] / medians[v])
        print(
            f"round {r + 1}: "
            + ", ".join(
                f"{v or '(base)'} {medians[v]:.3f} s ({ratios[v][-1]:.2f}x)" for v in variants
            ),
            flush=True,
        )
    rows = []
    for v in variants:
        flat = [t for rnd in times[v] for t in rnd]
        row = {
            "variant": v,
            "first_loss": losses[v],
            "min_s": min(flat),
            "median_s": statistics.median(flat),
            "times_s": times[v],
            "x_faster_than_first_per_round": ratios[v],
        }
        rows.append(row)
        print(
            f"{v or '(base)'}: fastest {row['min_s']:.3f} s, median {row['median_s']:.3f} s, "
            f"{statistics.median(ratios[v]):.2f}x the first variant's speed (median of {rounds} "
            f"rounds; {min(ratios[v]):.2f}-{max(ratios[v]):.2f})"
        )
    return {
        "device": f"{jax.devices()[0].device_kind} ({jax.default_backend()})",
        "scale": scale,
        "batch": batch,
        "rounds": rounds,
        "steps": steps,
        "variants": rows,
    }


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scale", choices=("cpu", "full", "small"), default="cpu")
    p.add_argument("--variant", action="append", default=[], help="space-separated overrides")
    p.add_argument("--rounds", type=int, default=5)
    p.add_argument("--steps", type=int, default=3, help="steps per variant per round")
    p.add_argument("--json", type=Path, help="write the results here too")
    args = p.parse_args(argv)
    out = run(args.scale, args.variant, args.rounds, args.steps)
    if args.json:
        args.json.write_text(json.dumps(out, indent=2) + "\n")
    return out


if __name__ == "__main__":
    main()
