"""Benchmark: the training step's time and peak memory, float32 and bfloat16, remat off and on.

The paper's training step (satellite 512², ground 256×1024, the default VGG16 model, 15 unrolled
LM steps, Adam, the loss of spec §10), jitted and donating, at each of the ``--batches`` global
batch sizes, for ``model.compute_dtype`` float32 and bfloat16 and ``train.remat`` off and on.
Every setting runs in a fresh process: compile (XLA's memory analysis of the compiled step), one
untimed step, then the median of ``--steps`` timed steps, the process's peak RSS (and the
device's peak bytes where the backend reports it). Runs unchanged on a GPU (the device is printed).

The reference (the authors' PyTorch code) is timed in the same run when ``HIACC_REF_PYTHON`` (a
Python with torch) and ``HIACC_REF_DIR`` (a checkout of the reference, the ``PEER_DIR`` of
``/work/shared/reference_bench``) and ``HIACC_REF_TIMER`` (its ``time_train_step.py``) are set:
its float32 step at each batch size, and the ratio ours / reference of the float32, remat-off
step. ``--small`` runs everything at a reduced size (compact model, sat 64², ground 32×128) to
test the script; ``--cpu-scale`` at the ``cpu`` experiment's (compact U-Nets, 3 LM rounds, sat
256², ground 128×512; use ``--batches 4``); no reference then.

    python benchmarks/bench_train.py [--batches 1,3] [--steps 3] [--small | --cpu-scale]
                                     [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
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

from hiacc_jax.config import TrainConfig  # noqa: E402
from hiacc_jax.train import init_train_state, make_train_step  # noqa: E402

#: ``--small``: the sizes of the CPU-scale tests (compact model, one LM step per level).
SMALL = {"model": "compact8", "sat_side": 64, "grd_hw": (32, 128)}
FULL = {"model": "default", "sat_side": 512, "grd_hw": (256, 1024)}
#: ``--cpu-scale``: the ``cpu`` experiment's model (compact U-Nets, 3 LM rounds) and sizes.
CPU_SCALE = {"model": "cpu", "sat_side": 256, "grd_hw": (128, 512)}
REF_ENV = ("HIACC_REF_PYTHON", "HIACC_REF_DIR", "HIACC_REF_TIMER")


def time_step(
    model: str, batch: int, dtype: str, remat: bool, steps: int, sat_side: int, grd_hw
) -> dict:
    """One setting in this process: compile, memory analysis, warm-up step, timed steps."""
    if model == "cpu":
        from experiments.configs import cpu

        mcfg = cpu().model.replace(compute_dtype=dtype)
    else:
        mcfg = model_config(model, dtype)
    tcfg = TrainConfig(batch_size=batch, remat=remat)
    state = init_train_state(mcfg, tcfg)
    step = make_train_step(mcfg, tcfg)
    data = train_batch(batch, sat_side, grd_hw)
    t0 = time.perf_counter()
    compiled = step.lower(state, data).compile()
    compile_s = time.perf_counter() - t0
    mem = memory_analysis_gib(compiled)
    _, times, state, metrics = time_steps(compiled, state, data, steps)
    loss = float(metrics["loss"])
    if not np.isfinite(loss):
        raise FloatingPointError(f"{model} batch {batch} {dtype} remat={remat}: loss {loss}")
    return {
        "batch": batch,
        "compute_dtype": dtype,
        "remat": remat,
        "compile_s": round(compile_s, 2),
        "step_s": round(statistics.median(times), 4),
        "step_s_all": [round(t, 4) for t in times],
        "steps_per_s": round(1.0 / statistics.median(times), 3),
        "samples_per_s": round(batch / statistics.median(times), 3),
        **mem,
        **peak_memory_gib(),
    }


def _worker(args, sizes) -> dict:
    return time_step(
        sizes["model"],
        args.batch,
        args.dtype,
        args.remat == "on",
        args.steps,
        sizes["sat_side"],
        sizes["grd_hw"],
    )


def reference_step(batch: int, steps: int) -> dict | None:
    """The reference's training step (``HIACC_REF_*``), or None when they are not all set."""
    env = {k: os.environ.get(k) for k in REF_ENV}
    if not any(env.values()):
        return None
    missing = [k for k, v in env.items() if not v]
    if missing:
        raise SystemExit(f"reference timing needs {', '.join(REF_ENV)}; missing {missing}")
    for key in ("HIACC_REF_PYTHON", "HIACC_REF_TIMER"):
        if not Path(env[key]).is_file():
            raise SystemExit(f"{key}={env[key]} is not a file")
    if not Path(env["HIACC_REF_DIR"]).is_dir():
        raise SystemExit(f"HIACC_REF_DIR={env['HIACC_REF_DIR']} is not a directory")
    cmd = [env["HIACC_REF_PYTHON"], env["HIACC_REF_TIMER"], "--batch", str(batch)]
    cmd += ["--steps", str(steps)]
    proc = subprocess.run(
        cmd, capture_output=True, text=True, env={**os.environ, "PEER_DIR": env["HIACC_REF_DIR"]}
    )
    if proc.returncode != 0:
        raise SystemExit(f"reference timing failed ({' '.join(cmd)}):\n{proc.stderr[-3000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def run(
    batches,
    steps: int,
    small: bool,
    dtypes=("float32", "bfloat16"),
    remats=(False, True),
    cpu_scale: bool = False,
):
    """Every setting in its own process; returns the summary dict (also printed as JSON lines)."""
    sizes = SMALL if small else CPU_SCALE if cpu_scale else FULL
    rows = []
    for batch in batches:
        for dtype in dtypes:
            for remat in remats:
                cmd = [sys.executable, __file__, "--worker", "--batch", str(batch)]
                cmd += ["--dtype", dtype, "--remat", "on" if remat else "off"]
                cmd += ["--steps", str(steps)] + (["--small"] if small else [])
                cmd += ["--cpu-scale"] if sizes is CPU_SCALE else []
                proc = subprocess.run(cmd, capture_output=True, text=True)
                if proc.returncode != 0:
                    raise SystemExit(
                        f"setting batch {batch} {dtype} remat={remat} failed "
                        f"(exit {proc.returncode}):\n{proc.stderr[-3000:]}"
                    )
                row = json.loads(proc.stdout.strip().splitlines()[-1])
                print(json.dumps(row), flush=True)
                rows.append(row)
    summary = {
        "device": f"{jax.devices()[0].device_kind} ({jax.default_backend()})",
        "sizes": {k: list(v) if isinstance(v, tuple) else v for k, v in sizes.items()},
        "loadavg": list(os.getloadavg()),
        "rows": rows,
    }
    if not small and not cpu_scale:
        refs = {}
        for batch in batches:
            ref = reference_step(batch, steps)
            if ref is None:
                break
            ours = next(
                r
                for r in rows
                if r["batch"] == batch and r["compute_dtype"] == "float32" and not r["remat"]
            )
            refs[str(batch)] = {
                "reference_step_s": ref["median_s"],
                "ours_float32_step_s": ours["step_s"],
                "ratio_ours_over_reference": round(ours["step_s"] / ref["median_s"], 3),
            }
            print(f"batch {batch}: ours / reference = {refs[str(batch)]}", flush=True)
        if refs:
            summary["reference"] = refs
    return summary


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--batches", default="1,3", help="comma-separated global batch sizes")
    p.add_argument("--steps", type=int, default=3, help="timed steps per setting (median)")
    p.add_argument("--small", action="store_true", help="reduced sizes (tests)")
    p.add_argument(
        "--cpu-scale",
        action="store_true",
        help="the cpu experiment's model and sizes (compact U-Nets, sat 256², ground 128x512)",
    )
    p.add_argument("--dtypes", default="float32,bfloat16")
    p.add_argument("--remat", default="off,on", help="off,on | off | on")
    p.add_argument("--json", type=Path, help="write the summary here too")
    p.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--batch", type=int, help=argparse.SUPPRESS)
    p.add_argument("--dtype", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    sizes = SMALL if args.small else CPU_SCALE if args.cpu_scale else FULL
    if args.worker:
        print(json.dumps(_worker(args, sizes)))
        return
    remats = tuple({"off": False, "on": True}[x] for x in args.remat.split(","))
    print(
        f"device: {jax.devices()[0].device_kind} ({jax.default_backend()}), sizes {sizes}, "
        f"XLA_FLAGS={os.environ.get('XLA_FLAGS', '')!r}",
        flush=True,
    )
    summary = run(
        [int(b) for b in args.batches.split(",")],
        args.steps,
        args.small,
        tuple(args.dtypes.split(",")),
        remats,
        args.cpu_scale,
    )
    if args.json:
        args.json.write_text(json.dumps(summary, indent=2) + "\n")
    print(json.dumps(summary))


if __name__ == "__main__":
    main()
