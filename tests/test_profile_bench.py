"""The training profiler and the per-layer convolution benchmark run and attribute their time
(``benchmarks/profile_train.py``, ``benchmarks/bench_conv_grad.py`` at their tiny scale)."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

import profile_train  # noqa: E402


def test_part_of_attributes_op_names():
    fwd = "jit(step)/jvp(CrossViewLocalizer)/CrossViewLocalizer.extract/features/sat_net"
    bwd = "jit(step)/transpose(jvp(CrossViewLocalizer))/CrossViewLocalizer.extract/features/grd_net"
    assert profile_train.part_of(fwd + "/conv12/conv_general_dilated") == (
        "features forward: convolutions"
    )
    assert profile_train.part_of(bwd + "/conv_dec2_1/while/body/closed_call/dot_general") == (
        "features backward: convolutions"
    )
    assert profile_train.part_of(bwd + "/max_pool_2x2/select_n") == "features backward: max-pools"
    assert profile_train.part_of(fwd + "/jit(relu)/max") == "features forward: rest"
    assert profile_train.part_of("jit(step)/transpose(jvp(CrossViewLocalizer))/vmap()/while") == (
        "LM + projection backward"
    )
    assert profile_train.part_of("jit(step)/mul") == "loss, optimizer, other"


def test_hlo_op_names_inherit_through_fusions_and_consumers():
    hlo = "\n".join(
        [
            "%fused_computation.1 (p: f32[4]) -> f32[4] {",
            '  %m = f32[4]{0} multiply(%p, %p), metadata={op_name="jit(step)/features/conv0/mul"}',
            "}",
            "ENTRY %main (a: f32[4]) -> f32[4] {",
            "  %iota.3 = s32[4]{0} iota(), iota_dimension=0",
            "  %fusion.2 = f32[4]{0} fusion(%a, %iota.3), kind=kLoop, calls=%fused_computation.1",
            "}",
        ]
    )
    names = profile_train.hlo_op_names(hlo)
    assert names["fusion.2"] == "jit(step)/features/conv0/mul"  # from its fused body
    assert names["iota.3"] == "jit(step)/features/conv0/mul"  # from its consumer


@pytest.mark.parametrize("script", ["profile_train.py", "bench_conv_grad.py"])
def test_scripts_run_at_the_small_scale(tmp_path, script):
    out = tmp_path / "out.json"
    args = ["--scale", "small", "--json", str(out)]
    args += ["--steps", "1", "--untraced-steps", "1"] if script == "profile_train.py" else []
    args += ["--runs", "1"] if script == "bench_conv_grad.py" else []
    proc = subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / script), *args],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    res = json.loads(out.read_text())
    if script == "profile_train.py":
        parts = res["parts_ms"]
        for part in ("features forward: convolutions", "features backward: convolutions"):
            assert parts.get(part, 0) > 0, parts
        assert res["wall_ms_per_step"] > 0
        assert parts.get("unattributed", 0) < 0.2 * res["op_ms_per_step"]
    else:
        assert len(res["layers"]) == 2 * 14  # 7 encoder, 4 decoder convolutions, 3 heads
        assert max(layer["dw_rel_diff"] for layer in res["layers"]) < 1e-4
