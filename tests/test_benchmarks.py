"""The prepared accelerator check (``benchmarks/gpu_check.sh``) at its reduced sizes on this CPU:
it runs end to end (query, training and loader benchmarks) and its one JSON summary has every
key with plausible values."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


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
