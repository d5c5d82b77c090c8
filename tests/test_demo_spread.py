"""benchmarks/demo_spread.py: the demo's headline over seeds (median and min–max), on fake runs."""

import importlib.util
import json
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def _module():
    spec = importlib.util.spec_from_file_location("demo_spread", REPO / "benchmarks/demo_spread.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _run(tmp_path, seed, lat):
    run = tmp_path / f"s{seed}"
    (run / "eval").mkdir(parents=True)
    (run / "config.json").write_text(json.dumps({"train": {"seed": seed}}))
    summary = {
        "median_lateral_m": lat,
        "median_longitudinal_m": 2 * lat,
        "median_angle_deg": 1.0,
        "lateral_within_1m_pct": 10.0 * seed,
        "longitudinal_within_1m_pct": 5.0,
        "init_median_lateral_m": 10.6,
    }
    res = {"splits": {"Test1": summary, "Test2": summary}, "config": {"train_seconds": 600 + seed}}
    (run / "eval" / "results.json").write_text(json.dumps(res))
    return run


def test_median_and_spread_over_seeds(tmp_path, capsys):
    mod = _module()
    runs = [_run(tmp_path, s, lat) for s, lat in ((0, 1.0), (1, 3.0), (2, 2.0))]
    assert mod.main([str(r) for r in runs] + ["--json", str(tmp_path / "o.json")]) == 0
    out = capsys.readouterr().out
    assert "seed 2" in out and "600-602 s" in out
    s = json.loads((tmp_path / "o.json").read_text())["spread"]["Test1"]
    assert s["median_lateral_m"]["median"] == 2.0
    assert (s["median_lateral_m"]["min"], s["median_lateral_m"]["max"]) == (1.0, 3.0)
    assert s["median_longitudinal_m"]["median"] == 4.0
    assert s["lateral_within_1m_pct"]["values"] == [0.0, 10.0, 20.0]
    assert s["median_lateral_m"]["init"] == 10.6


def test_a_run_without_results_is_named(tmp_path):
    mod = _module()
    (tmp_path / "empty").mkdir()
    with pytest.raises(SystemExit, match="empty.*results.json"):
        mod.main([str(tmp_path / "empty")])
