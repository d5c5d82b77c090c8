"""The prepared accelerator check: query, training and input-pipeline throughput, one JSON summary.

Within ~8 minutes on one GPU (no downloads, nothing outside the machine):

1. the query benchmark (``bench_query.py``, the default model, full resolution) at batch 1, 8, 32;
2. the training benchmark (``bench_train.py``) at batch 3 and 8, float32 and bfloat16 (remat
   off);
3. the data loader: a synthetic world in the KITTI layout written here (``hiacc_jax.data.
   synthetic``), the training inputs at full resolution (sat 512², ground 256×1024) through
   :class:`~hiacc_jax.data.loader.BatchLoader` with 1, 2, 4, 8 worker threads, items/s against the
   training step's demand (samples/s of the fastest batch-3 step of 2.).

``--small`` (or ``HIACC_GPU_CHECK_SMALL=1``) runs the same at reduced sizes (CPU test: compact
model, sat 64², ground 32×128, batches 1,2 / 2, workers 1,2), unchanged otherwise. The last line
of stdout is the JSON summary (``--json`` writes it to a file too).

    bash benchmarks/gpu_check.sh [--small] [--json gpu_check.json] [--stages query,train,loader]

A device lease is short and may end mid-run, so the check keeps what it has measured:

* the summary starts with the interpreter's and the libraries' versions (``versions``: the GPU
  machine brings its own JAX, Flax, optax and orbax, not this project's pins);
* a stage that fails (a benchmark's non-zero exit, its timeout, an exception in the loader) is
  recorded under ``errors`` with its message, the other stages still run, and the check exits
  with status 1 after printing the summary;
* ``--json`` is rewritten after every stage (``"complete": false`` until the last), so a run cut
  off by the lease's time limit leaves the stages it finished;
* ``--stages`` reruns only some stages (the loader's demand then comes from no training stage and
  its ``keeps_up`` entries are left out);
* at full size the summary ends with ``targets``: issue 17's GPU targets (at most 20 ms per query
  at batch 1, at least 200 queries/s batched, at least 10 training steps/s at batch 3), each with
  the measured value and whether it is met.
"""

from __future__ import annotations

import argparse
import importlib.metadata
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
sys.path.insert(0, str(REPO))

FULL = {
    "query_batches": (1, 8, 32),
    "query_sizes": ["--sat", "512", "--grd", "256x1024", "--runs", "5"],
    "train_batches": (3, 8),
    "train_steps": 3,
    "workers": (1, 2, 4, 8),
    "loader_frames": 24,
    "loader_items": 48,
    "sat_side": 512,
    "grd_hw": (256, 1024),
    "timeout_s": {"query": 300, "train": 400},  # (the 8-minute budget on a GPU)
}
SMALL = {
    "query_batches": (1, 2),
    "query_sizes": ["--sat", "64", "--grd", "32x128", "--runs", "1"],
    "train_batches": (2,),
    "train_steps": 1,
    "workers": (1, 2),
    "loader_frames": 6,
    "loader_items": 6,
    "sat_side": 512,  # the loader always at full resolution (its cost is the point)
    "grd_hw": (256, 1024),
    "timeout_s": {"query": 1500, "train": 1500},  # (a loaded 2-core CPU)
}


#: The stages, in the order they run (the loader's demand comes from the training stage).
STAGES = ("query", "train", "loader")
#: The distributions whose versions the summary records (the GPU machine's own, not our pins).
VERSIONED = (
    "jax",
    "jaxlib",
    "flax",
    "optax",
    "orbax-checkpoint",
    "numpy",
    "opencv-python-headless",
)
#: Issue 17's GPU targets: (summary key, what, comparison, bound).
TARGETS = (
    ("query_batch1_ms", "ms per query at batch 1", "<=", 20.0),
    ("queries_per_s_batched", "queries/s at the best batch above 1", ">=", 200.0),
    ("train_batch3_steps_per_s", "training steps/s at batch 3 (best dtype)", ">=", 10.0),
)


class StageFailed(RuntimeError):
    """A benchmark subprocess exited non-zero or ran past its timeout."""


def versions() -> dict:
    out = {"python": platform.python_version()}
    for name in VERSIONED:
        try:
            out[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            out[name] = None
    return out


def _run_json(cmd: list[str], what: str, timeout: float) -> dict:
    t0 = time.perf_counter()
    env = {k: v for k, v in os.environ.items() if not k.startswith("HIACC_REF_")}
    try:
        proc = subprocess.run(
            cmd, capture_output=True, text=True, timeout=timeout, cwd=REPO, env=env
        )
    except subprocess.TimeoutExpired as e:
        raise StageFailed(f"{what} ran past its {timeout:.0f} s: {' '.join(cmd)}") from e
    if proc.returncode != 0:
        raise StageFailed(
            f"{what} failed (exit {proc.returncode}): {' '.join(cmd)}\n"
            f"{proc.stdout[-2000:]}\n{proc.stderr[-3000:]}"
        )
    print(f"[gpu_check] {what}: {time.perf_counter() - t0:.1f} s", file=sys.stderr, flush=True)
    return json.loads(proc.stdout.strip().splitlines()[-1])


def query(sizes: dict, out_dir: Path) -> dict:
    path = out_dir / "query.json"
    batches = ",".join(str(b) for b in sizes["query_batches"])
    cmd = [sys.executable, str(HERE / "bench_query.py"), "--batches", batches]
    cmd += sizes["query_sizes"] + ["--json", str(path)]
    _run_json(cmd, "query benchmark", sizes["timeout_s"]["query"])
    rows = json.loads(path.read_text())["rows"]
    return {
        str(r["batch"]): {k: r[k] for k in ("query_median_s", "per_query_s", "queries_per_s")}
        for r in rows
    }


def train(sizes: dict, small: bool, out_dir: Path) -> dict:
    path = out_dir / "train.json"
    cmd = [sys.executable, str(HERE / "bench_train.py"), "--remat", "off", "--json", str(path)]
    cmd += ["--batches", ",".join(str(b) for b in sizes["train_batches"])]
    cmd += ["--steps", str(sizes["train_steps"])] + (["--small"] if small else [])
    # (no reference timing here: _run_json drops HIACC_REF_*)
    _run_json(cmd, "training benchmark", sizes["timeout_s"]["train"])
    summary = json.loads(path.read_text())
    out = {}
    for r in summary["rows"]:
        key = f"batch{r['batch']}_{r['compute_dtype']}"
        out[key] = {
            k: r[k] for k in ("step_s", "steps_per_s", "samples_per_s", "compile_s") if k in r
        }
        for k in ("temp_GiB", "device_peak_GiB", "peak_rss_GiB"):
            if k in r:
                out[key][k] = r[k]
    return out


def loader(sizes: dict, demand_samples_per_s: float | None, out_dir: Path) -> dict:
    """Items/s of the training inputs through BatchLoader with each worker count, and whether
    each keeps up with ``demand_samples_per_s`` (None: no training stage measured it)."""
    from hiacc_jax.config import DataConfig, ModelConfig, TrainConfig
    from hiacc_jax.data import synthetic as syn
    from hiacc_jax.data.loader import BatchLoader
    from hiacc_jax.data.synthetic.town import TownConfig
    from hiacc_jax.train_data import training_datasets

    world = out_dir / "world"
    t0 = time.perf_counter()
    syn.write_dataset(
        world,
        frames=sizes["loader_frames"],
        seed=1,
        frames_per_drive=max(2, sizes["loader_frames"] // 3),
        town=TownConfig(side_m=120.0, margin_m=52.0, road_spacing_m=(35.0, 50.0)),
        split_fractions=(0.8, 0.1, 0.1),
    )
    write_s = time.perf_counter() - t0
    data = DataConfig(root=str(world), sat_side_px=sizes["sat_side"], grd_hw=sizes["grd_hw"])
    cfg = TrainConfig(batch_size=1)  # (the default validation carve: its train part is timed)
    train_ds, _ = training_datasets(ModelConfig(), data, cfg, out_dir / "splits")
    n = len(train_ds)
    out = {"world_frames": sizes["loader_frames"], "train_items": n, "write_world_s": write_s}
    for workers in sizes["workers"]:
        ld = BatchLoader(train_ds, 1, shuffle=True, seed=0, num_workers=workers)
        got, epoch = 0, 0
        t0 = time.perf_counter()
        while got < sizes["loader_items"]:
            for batch in ld.epoch(epoch):
                got += len(batch["sat"])
                if got >= sizes["loader_items"]:
                    break
            epoch += 1
        rate = got / (time.perf_counter() - t0)
        out[f"workers{workers}_items_per_s"] = round(rate, 2)
        if demand_samples_per_s is not None:
            out[f"workers{workers}_keeps_up"] = bool(rate >= demand_samples_per_s)
    out["demand_samples_per_s"] = (
        None if demand_samples_per_s is None else round(demand_samples_per_s, 3)
    )
    return out


def loader_demand(summary: dict, sizes: dict) -> float | None:
    """Samples/s of the fastest training step at the first training batch size, if measured."""
    first = f"batch{sizes['train_batches'][0]}_"
    rates = [v["samples_per_s"] for k, v in summary.get("train", {}).items() if k.startswith(first)]
    return max(rates) if rates else None


def targets(summary: dict) -> dict:
    """Issue 17's GPU targets against what the summary measured (None where a stage is missing)."""
    query = summary.get("query", {})
    train = summary.get("train", {})
    batched = [v["queries_per_s"] for k, v in query.items() if int(k) > 1]
    batch3 = [v["steps_per_s"] for k, v in train.items() if k.startswith("batch3_")]
    values = {
        "query_batch1_ms": 1e3 * query["1"]["per_query_s"] if "1" in query else None,
        "queries_per_s_batched": max(batched) if batched else None,
        "train_batch3_steps_per_s": max(batch3) if batch3 else None,
    }
    out = {}
    for key, what, op, bound in TARGETS:
        v = values[key]
        met = None if v is None else (v <= bound if op == "<=" else v >= bound)
        out[key] = {"what": what, "value": v, "target": f"{op} {bound:g}", "met": met}
    return out


def _stages(text: str) -> tuple[str, ...]:
    names = tuple(t for t in text.split(",") if t)
    bad = [t for t in names if t not in STAGES]
    if bad or not names:
        raise argparse.ArgumentTypeError(
            f"--stages takes a comma-separated subset of {','.join(STAGES)}, got {text!r}"
        )
    return tuple(t for t in STAGES if t in names)  # (always in the order they depend on)


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--small", action="store_true", help="reduced sizes (CPU test)")
    p.add_argument("--json", type=Path, help="the summary, rewritten after every stage")
    p.add_argument(
        "--stages", type=_stages, default=STAGES, help="comma-separated: query,train,loader"
    )
    args = p.parse_args(argv)
    small = args.small or os.environ.get("HIACC_GPU_CHECK_SMALL", "") not in ("", "0")
    sizes = SMALL if small else FULL
    import jax

    t_start = time.perf_counter()
    summary = {
        "device": f"{jax.devices()[0].device_kind} ({jax.default_backend()})",
        "jax": jax.__version__,
        "versions": versions(),
        "small": small,
        "stages": list(args.stages),
        "complete": False,
        "errors": {},
        "stage_s": {},
        "loadavg_before": list(os.getloadavg()),
    }

    def save() -> None:
        if args.json:
            args.json.write_text(json.dumps(summary, indent=2) + "\n")

    save()
    with tempfile.TemporaryDirectory(prefix="gpu_check-") as tmp:
        tmp = Path(tmp)
        for stage in args.stages:
            t0 = time.perf_counter()
            try:
                if stage == "query":
                    summary["query"] = query(sizes, tmp)
                elif stage == "train":
                    summary["train"] = train(sizes, small, tmp)
                else:
                    summary["loader"] = loader(sizes, loader_demand(summary, sizes), tmp)
            except Exception as e:  # recorded, reported and reflected in the exit status
                summary["errors"][stage] = f"{type(e).__name__}: {e}"[-6000:]
                print(f"[gpu_check] {stage} FAILED: {summary['errors'][stage]}", file=sys.stderr)
            summary["stage_s"][stage] = round(time.perf_counter() - t0, 1)
            save()
    if not small:
        summary["targets"] = targets(summary)
    summary["total_s"] = round(time.perf_counter() - t_start, 1)
    summary["loadavg_after"] = list(os.getloadavg())
    summary["complete"] = True
    save()
    print(json.dumps(summary), flush=True)
    if summary["errors"]:
        raise SystemExit(f"[gpu_check] failed stages: {', '.join(summary['errors'])}")
    return summary


if __name__ == "__main__":
    main()
