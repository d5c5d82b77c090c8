"""The prepared accelerator check (``benchmarks/gpu_check.sh``).

At its reduced sizes on this CPU (``slow``): it runs end to end (query, training and loader
benchmarks) and its one JSON summary has every key with plausible values. In the default suite,
with the stages replaced by stand-ins: what a failed stage, a rerun of some stages and the
targets leave in the summary, and that the summary file is rewritten after every stage.
"""

from __future__ import annotations

import importlib.metadata
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "benchmarks"))

import gpu_check  # noqa: E402


def _positive(x) -> bool:
    return isinstance(x, (int, float)) and math.isfinite(x) and x > 0


@pytest.mark.slow  # compiles the query and two training steps (minutes on 2 cores)
def test_gpu_check_small_prints_one_json_summary(tmp_path):
    env = {
        **os.environ,
        "PYTHON": sys.executable,
        "HIACC_GPU_CHECK_SMALL": "1",
        "JAX_PLATFORMS": "cpu",
    }
    proc = subprocess.run(
        ["bash", str(REPO / "benchmarks" / "gpu_check.sh"), "--json", str(tmp_path / "s.json")],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=3000,
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    summary = json.loads(proc.stdout.strip().splitlines()[-1])
    assert summary == json.loads((tmp_path / "s.json").read_text())
    assert summary["small"] is True and "cpu" in summary["device"].lower()
    assert summary["complete"] is True and summary["errors"] == {}
    assert summary["versions"]["jax"] == summary["jax"] and "targets" not in summary
    assert sorted(summary["query"]) == ["1", "2"]
    for row in summary["query"].values():
        assert all(_positive(row[k]) for k in ("query_median_s", "per_query_s", "queries_per_s"))
    assert sorted(summary["train"]) == ["batch2_bfloat16", "batch2_float32"]
    for row in summary["train"].values():
        assert _positive(row["step_s"]) and _positive(row["samples_per_s"])
        assert abs(row["steps_per_s"] * row["step_s"] - 1) < 0.01
        assert _positive(row["peak_rss_GiB"])
    ld = summary["loader"]
    assert ld["train_items"] >= 1 and _positive(ld["demand_samples_per_s"])
    for w in (1, 2):
        assert _positive(ld[f"workers{w}_items_per_s"])
        assert ld[f"workers{w}_keeps_up"] == (
            ld[f"workers{w}_items_per_s"] >= ld["demand_samples_per_s"]
        )
    assert _positive(summary["total_s"])


_QUERY = {
    "1": {"query_median_s": 0.012, "per_query_s": 0.012, "queries_per_s": 83.3},
    "8": {"query_median_s": 0.032, "per_query_s": 0.004, "queries_per_s": 250.0},
}
_TRAIN = {
    "batch3_float32": {"step_s": 0.2, "steps_per_s": 5.0, "samples_per_s": 15.0},
    "batch3_bfloat16": {"step_s": 0.125, "steps_per_s": 8.0, "samples_per_s": 24.0},
}


def _stand_ins(monkeypatch, json_path, fail=()):
    """Replace the three stages; each records what the summary file held when it started."""
    seen = {}

    def stage(name, result):
        def run(*args):
            seen[name] = json.loads(json_path.read_text())
            seen[name + "_args"] = args
            if name in fail:
                raise gpu_check.StageFailed(f"{name} benchmark failed (exit 1): stand-in")
            return result

        return run

    monkeypatch.setattr(gpu_check, "query", stage("query", _QUERY))
    monkeypatch.setattr(gpu_check, "train", stage("train", _TRAIN))
    monkeypatch.setattr(gpu_check, "loader", stage("loader", {"workers1_items_per_s": 30.0}))
    return seen


def test_a_failed_stage_is_recorded_and_the_others_still_run(tmp_path, monkeypatch, capsys):
    out = tmp_path / "s.json"
    seen = _stand_ins(monkeypatch, out, fail=("train",))
    with pytest.raises(SystemExit, match="failed stages: train"):
        gpu_check.main(["--json", str(out)])
    summary = json.loads(out.read_text())
    assert summary == json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["complete"] is True and list(summary["errors"]) == ["train"]
    assert "stand-in" in summary["errors"]["train"] and "train" not in summary
    assert summary["query"] == _QUERY and summary["loader"] == {"workers1_items_per_s": 30.0}
    assert seen["loader_args"][1] is None  # no training stage: no demand to keep up with
    # the file is rewritten after every stage: each stage saw the ones before it
    assert seen["query"]["complete"] is False and "query" not in seen["query"]
    assert seen["train"]["query"] == _QUERY and seen["loader"]["errors"] == summary["errors"]
    t = summary["targets"]  # full size: issue 17's GPU targets, None where a stage is missing
    assert t["query_batch1_ms"]["value"] == pytest.approx(12.0) and t["query_batch1_ms"]["met"]
    assert t["queries_per_s_batched"] == {
        "what": "queries/s at the best batch above 1",
        "value": 250.0,
        "target": ">= 200",
        "met": True,
    }
    assert t["train_batch3_steps_per_s"]["value"] is None
    assert t["train_batch3_steps_per_s"]["met"] is None


def test_stages_rerun_in_their_order_and_the_targets_judge_the_best(tmp_path, monkeypatch):
    out = tmp_path / "s.json"
    seen = _stand_ins(monkeypatch, out)
    summary = gpu_check.main(["--json", str(out), "--stages", "loader,train"])
    assert summary["stages"] == ["train", "loader"] and "query" not in seen
    assert summary["errors"] == {} and summary == json.loads(out.read_text())
    assert seen["loader_args"][1] == 24.0  # the fastest batch-3 step's samples/s
    t = summary["targets"]
    assert t["train_batch3_steps_per_s"]["value"] == 8.0  # the better of the two dtypes
    assert t["train_batch3_steps_per_s"]["met"] is False
    assert t["query_batch1_ms"]["met"] is None
    for bad in ("", "query,gpu", "train,,nope"):
        with pytest.raises(SystemExit):
            gpu_check.main(["--stages", bad])


def test_loader_demand_and_versions():
    sizes = gpu_check.SMALL
    assert gpu_check.loader_demand({}, sizes) is None
    train = {
        "batch2_float32": {"samples_per_s": 7.0},
        "batch2_bfloat16": {"samples_per_s": 9.0},
        "batch3_float32": {"samples_per_s": 99.0},
    }
    assert gpu_check.loader_demand({"train": train}, sizes) == 9.0
    v = gpu_check.versions()
    assert v["jax"] == importlib.metadata.version("jax") and v["python"].count(".") == 2
    assert set(v) == {"python", *gpu_check.VERSIONED}
