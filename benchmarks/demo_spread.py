"""The CPU demo's headline over training seeds: median and spread of each run's test metrics.

Train the demo once per seed (the no-argument ``python -m experiments.kitti`` with another
``train.seed``), then summarise the runs' ``eval/results.json``:

    for s in 0 1 2; do python -m experiments.kitti train --run-dir runs/demo-s$s train.seed=$s; done
    python benchmarks/demo_spread.py runs/demo-s0 runs/demo-s1 runs/demo-s2 [--json out.json]

Prints one row per run and metric (test1 and test2: median lateral / longitudinal error in metres,
median heading error in degrees, lateral / longitudinal within 1 m in %), then the median and the
min–max over the runs, and the zero-motion prior's values (the same for every run).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from pathlib import Path

#: (results.json key, column title)
HEADLINE = (
    ("median_lateral_m", "med lat m"),
    ("median_longitudinal_m", "med lon m"),
    ("median_angle_deg", "med az °"),
    ("lateral_within_1m_pct", "lat<1m %"),
    ("longitudinal_within_1m_pct", "lon<1m %"),
)


def read_run(run_dir: Path, eval_dir: str = "eval") -> dict:
    """``{"step", "seed", "train_seconds", "splits": {split: summary}}`` of one trained run."""
    path = run_dir / eval_dir / "results.json"
    if not path.is_file():
        raise SystemExit(f"{path} does not exist (train and evaluate the run first)")
    try:
        res = json.loads(path.read_text())
        cfg = json.loads((run_dir / "config.json").read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise SystemExit(f"{run_dir}: unreadable results or config ({e})") from None
    return {
        "run": str(run_dir),
        "seed": cfg.get("train", {}).get("seed"),
        "train_seconds": res.get("config", {}).get("train_seconds"),
        "splits": res["splits"],
    }


def spread(runs: list[dict]) -> dict:
    """``{split: {key: {"median", "min", "max", "values", "init"}}}`` over ``runs``."""
    out: dict = {}
    for split in runs[0]["splits"]:
        out[split] = {}
        for key, _ in HEADLINE:
            vals = [float(r["splits"][split][key]) for r in runs]
            out[split][key] = {
                "median": statistics.median(vals),
                "min": min(vals),
                "max": max(vals),
                "values": vals,
                "init": float(runs[0]["splits"][split].get(f"init_{key}", float("nan"))),
            }
    return out


def format_table(runs: list[dict], s: dict) -> str:
    head = f"{'split':<6} {'row':<18}" + "".join(f"{t:>11}" for _, t in HEADLINE)
    lines = [head, "-" * len(head)]
    for split, metrics in s.items():
        lines.append(f"{split:<6} {'prior (init)':<18}" + "".join(
            f"{metrics[k]['init']:>11.2f}" for k, _ in HEADLINE))
        for i, r in enumerate(runs):
            lines.append(f"{split:<6} {'seed ' + str(r['seed']):<18}" + "".join(
                f"{metrics[k]['values'][i]:>11.2f}" for k, _ in HEADLINE))
        lines.append(f"{split:<6} {'median':<18}" + "".join(
            f"{metrics[k]['median']:>11.2f}" for k, _ in HEADLINE))
        lines.append(f"{split:<6} {'min-max':<18}" + "".join(
            f"{metrics[k]['min']:>5.1f}-{metrics[k]['max']:<5.1f}" for k, _ in HEADLINE))
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("runs", nargs="+", help="trained run directories")
    ap.add_argument("--eval-dir", default="eval", help="the evaluation folder inside each run")
    ap.add_argument("--json", default=None, help="also write the spread as JSON")
    args = ap.parse_args(argv)
    runs = [read_run(Path(r), args.eval_dir) for r in args.runs]
    splits = [set(r["splits"]) for r in runs]
    if any(sp != splits[0] for sp in splits):
        raise SystemExit(f"the runs were evaluated on different splits: {splits}")
    s = spread(runs)
    print(format_table(runs, s))
    secs = [r["train_seconds"] for r in runs if r["train_seconds"] is not None]
    if secs:
        print(f"training wall time per run: {min(secs):.0f}-{max(secs):.0f} s")
    if args.json:
        Path(args.json).write_text(json.dumps({"runs": runs, "spread": s}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
