"""Benchmark: memory of one full-resolution training step, with and without ``train.remat``.

The paper's training step (satellite 512², ground 256×1024, the default VGG16 model, 15 unrolled
LM steps, Adam, loss of spec §10) at global batch ``--batch`` (the paper's 3). For each setting of
``TrainConfig.remat`` it compiles the jitted, donating step and prints XLA's own memory analysis
of the compiled program: the temporaries (activations kept for the backward pass and scratch),
the arguments (parameters, Adam state, batch) and the outputs. With ``--run`` it also executes
``--steps`` steps of each setting in a fresh process and reports the time per step and that
process's peak resident memory (on a GPU: the device's peak bytes in use, where the backend
reports it). Runs unchanged on a GPU (the device is printed).

    python benchmarks/bench_train_memory.py [--batch 3] [--run] [--steps 1] [--model default]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import jax  # noqa: E402
import numpy as np  # noqa: E402
from common import (  # noqa: E402
    memory_analysis_gib,
    model_config,
    peak_memory_gib,
    time_steps,
    train_batch,
)

from hiacc_jax import constants  # noqa: E402
from hiacc_jax.config import TrainConfig  # noqa: E402
from hiacc_jax.train import init_train_state, make_train_step  # noqa: E402


def analyse(model: str, batch: int, remat: bool, sat_side: int, grd_hw) -> dict:
    mcfg = model_config(model)
    tcfg = TrainConfig(batch_size=batch, remat=remat)
    state = init_train_state(mcfg, tcfg)
    step = make_train_step(mcfg, tcfg)
    t0 = time.perf_counter()
    compiled = step.lower(state, train_batch(batch, sat_side, grd_hw)).compile()
    compile_s = time.perf_counter() - t0
    return {"remat": remat, "compile_s": round(compile_s, 1), **memory_analysis_gib(compiled)}


def run_steps(model: str, batch: int, remat: bool, steps: int, sat_side: int, grd_hw) -> dict:
    mcfg = model_config(model)
    tcfg = TrainConfig(batch_size=batch, remat=remat)
    state = init_train_state(mcfg, tcfg)
    step = make_train_step(mcfg, tcfg)
    data = train_batch(batch, sat_side, grd_hw)
    first_s, times, state, metrics = time_steps(step, state, data, steps)
    return {
        "remat": remat,
        "first_call_s": round(first_s, 2),
        "step_s": [round(t, 2) for t in times],
        "loss_finite": bool(np.isfinite(float(metrics["loss"]))),
        **peak_memory_gib(),
    }


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--batch", type=int, default=3)
    p.add_argument("--model", default="default", help="default | reference | compact<divisor>")
    p.add_argument("--sat-side", type=int, default=constants.KITTI_SAT_SIDE_PX)
    p.add_argument("--grd-hw", default="256,1024", help="ground image H,W")
    p.add_argument("--run", action="store_true", help="also execute steps (one process each)")
    p.add_argument("--steps", type=int, default=1, help="timed steps after the first, with --run")
    p.add_argument("--worker", choices=("off", "on"), help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    grd_hw = tuple(int(x) for x in args.grd_hw.split(","))
    if args.worker:
        res = run_steps(
            args.model, args.batch, args.worker == "on", args.steps, args.sat_side, grd_hw
        )
        print(json.dumps(res))
        return
    print(
        f"device: {jax.devices()[0].device_kind} ({jax.default_backend()}), "
        f"model {args.model}, batch {args.batch}, sat {args.sat_side}², ground {grd_hw}, "
        f"XLA_FLAGS={os.environ.get('XLA_FLAGS', '')!r}"
    )
    for remat in (False, True):
        print(
            "compiled:",
            json.dumps(analyse(args.model, args.batch, remat, args.sat_side, grd_hw)),
            flush=True,
        )
    if args.run:
        for remat in ("off", "on"):
            cmd = [
                sys.executable,
                __file__,
                "--worker",
                remat,
                "--batch",
                str(args.batch),
                "--model",
                args.model,
                "--sat-side",
                str(args.sat_side),
                "--grd-hw",
                args.grd_hw,
                "--steps",
                str(args.steps),
            ]
            proc = subprocess.run(cmd, capture_output=True, text=True)
            if proc.returncode != 0:
                print(f"run remat={remat}: failed (exit {proc.returncode}):\n{proc.stderr[-2000:]}")
                continue
            print("run:", proc.stdout.strip().splitlines()[-1], flush=True)


if __name__ == "__main__":
    main()
