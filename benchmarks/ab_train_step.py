"""Benchmark: this checkout's training step against another checkout's, in turn, same machine.

Issue 17 asks for the training step "at least 2x faster" than it was. CPU timings on a shared VM
drift by 20-30 % within the hour, so the two versions are timed alternately, each setting in a
fresh process (``rounds`` times: baseline, this checkout, baseline, ...), and the ratio is taken
per round. Each side runs with its own defaults (model config, layout, compiler options): what a
user of that version got.

    git worktree add /tmp/before <commit>        # e.g. the commit before issue 17's work
    python benchmarks/ab_train_step.py --baseline-checkout /tmp/before [--scale full|cpu|small]
        [--rounds 2] [--steps 3] [--json out.json]

Scales: ``full`` the default model at full resolution (sat 512², ground 256x1024, 15 LM steps,
Adam), batch 1; ``cpu`` the ``cpu`` experiment's model (compact U-Nets, 3 LM rounds; sat 256²,
ground 128x512), batch 4; ``small`` a compact model with one LM round at test sizes, batch 1.
The worker uses only APIs that every version since the first training step has
(``ModelConfig``, ``TrainConfig``, ``init_train_state``, ``make_train_step``), and checks that
it imported the package from the checkout it was given.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parents[1]
SCALES = ("full", "cpu", "small")


def _worker(repo: Path, scale: str, steps: int) -> dict:
    sys.path.insert(0, str(repo))
    import hiacc_jax

    src = Path(hiacc_jax.__file__).resolve()
    if repo.resolve() not in src.parents:
        raise SystemExit(f"imported hiacc_jax from {src}, not from {repo}")
    from common import time_steps, train_batch

    from hiacc_jax.config import LMConfig, ModelConfig, TrainConfig
    from hiacc_jax.train import init_train_state, make_train_step

    if scale == "full":
        mcfg, batch, sat, grd = ModelConfig(), 1, 512, (256, 1024)
    elif scale == "cpu":
        from experiments.configs import cpu

        mcfg, batch, sat, grd = cpu().model, 4, 256, (128, 512)
    else:
        mcfg, batch, sat, grd = ModelConfig.compact(8, lm=LMConfig(n_iters=1)), 1, 64, (32, 128)
    data = train_batch(batch, sat, grd)
    tcfg = TrainConfig(batch_size=batch)
    state = init_train_state(mcfg, tcfg)
    step = make_train_step(mcfg, tcfg)
    first, times, state, metrics = time_steps(step, state, data, steps)
    return {
        "checkout": str(repo),
        "package": str(src.parent),
        "first_call_s": round(first, 2),
        "step_s": [round(t, 4) for t in times],
        "median_s": round(statistics.median(times), 4),
        "loss": float(metrics["loss"]),
    }


def _run_worker(repo: Path, scale: str, steps: int) -> dict:
    cmd = [sys.executable, __file__, "--worker", str(repo), "--scale", scale]
    cmd += ["--steps", str(steps)]
    # run from outside both checkouts, so that neither is importable from the working directory
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd=tempfile.gettempdir())
    if proc.returncode != 0:
        raise SystemExit(
            f"{repo} ({scale}) failed (exit {proc.returncode}):\n{proc.stderr[-3000:]}"
        )
    return json.loads(proc.stdout.strip().splitlines()[-1])


def compare(baseline: Path, scale: str, rounds: int, steps: int) -> dict:
    rows = []
    for r in range(rounds):
        base = _run_worker(baseline, scale, steps)
        ours = _run_worker(HERE, scale, steps)
        ratio = base["median_s"] / ours["median_s"]
        rows.append({"round": r + 1, "baseline": base, "this": ours, "speedup": round(ratio, 3)})
        print(
            f"round {r + 1}: baseline {base['median_s']:.3f} s, this checkout "
            f"{ours['median_s']:.3f} s per step -> {ratio:.2f}x faster "
            f"(loss {base['loss']:.4f} / {ours['loss']:.4f})",
            flush=True,
        )
    speedups = [row["speedup"] for row in rows]
    return {
        "scale": scale,
        "steps": steps,
        "baseline_checkout": str(baseline),
        "this_checkout": str(HERE),
        "rounds": rows,
        "speedup_min": min(speedups),
        "speedup_median": statistics.median(speedups),
    }


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--baseline-checkout", help="a checkout (e.g. a git worktree) to compare with")
    p.add_argument("--scale", choices=SCALES, default="full")
    p.add_argument("--rounds", type=int, default=2, help="baseline/this pairs, alternating")
    p.add_argument("--steps", type=int, default=3, help="timed steps after the first, per process")
    p.add_argument("--json", help="write the rows here")
    p.add_argument("--worker", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.rounds < 1 or args.steps < 1:
        raise SystemExit(f"--rounds and --steps must be >= 1, got {args.rounds}, {args.steps}")
    if args.worker:
        print(json.dumps(_worker(Path(args.worker), args.scale, args.steps)))
        return
    if not args.baseline_checkout:
        raise SystemExit("--baseline-checkout is required (a checkout holding hiacc_jax/)")
    baseline = Path(args.baseline_checkout).resolve()
    if not (baseline / "hiacc_jax" / "__init__.py").is_file():
        raise SystemExit(f"--baseline-checkout {baseline}: no hiacc_jax/__init__.py there")
    res = compare(baseline, args.scale, args.rounds, args.steps)
    print(
        f"{args.scale}: this checkout {res['speedup_median']:.2f}x faster than the baseline "
        f"(median of {args.rounds} rounds; lowest {res['speedup_min']:.2f}x)"
    )
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
