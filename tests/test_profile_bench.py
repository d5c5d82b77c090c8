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


@pytest.mark.parametrize(
    "script, dtype",
    [
        ("profile_train.py", None),
        ("bench_conv_grad.py", "float32"),
        ("bench_conv_grad.py", "bfloat16"),
    ],
)
def test_scripts_run_at_the_small_scale(tmp_path, script, dtype):
    out = tmp_path / "out.json"
    args = ["--scale", "small", "--json", str(out)]
    args += ["--steps", "1", "--untraced-steps", "1"] if script == "profile_train.py" else []
    # float32 under the training step's XLA options (the default), bfloat16 under XLA's own
    options = "xla" if dtype == "bfloat16" else None
    args += ["--runs", "1", "--dtype", dtype] if script == "bench_conv_grad.py" else []
    args += ["--options", options] if script == "bench_conv_grad.py" and options else []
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
        assert res["dtype"] == dtype
        from hiacc_jax.train import train_compiler_options

        assert res["options"] == (options or "train")
        assert res["compiler_options"] == (None if options else train_compiler_options())
        # float32: the same sum in another order; bfloat16: XLA's gradient is rounded to bfloat16
        tol = 1e-4 if dtype == "float32" else 3e-2
        assert max(layer["dw_rel_diff"] for layer in res["layers"]) < tol
        assert res["matmul"]["gflops"] > 0
        assert set(res["gflops"]) == {"fwd", "dx", "dw_xla", "dw_blocked"}
        assert all(v > 0 for v in res["gflops"].values())


_CPUINFO = """processor\t: {i}
model name\t: Test CPU
cpu MHz\t\t: {mhz}
siblings\t: {siblings}
cpu cores\t: {cores}
flags\t\t: {flags}
"""


def _cpuinfo(n, mhz="2445.414", siblings=2, cores=2, flags="fpu sse2 avx fma avx2"):
    return "\n".join(
        _CPUINFO.format(i=i, mhz=mhz, siblings=siblings, cores=cores, flags=flags) for i in range(n)
    )


def test_cpu_nominal_peak_counts_cores_clock_and_vector_width():
    import common

    # 2 cores x 2445.414 MHz x 32 float32 FLOP/cycle (AVX2 + FMA, two pipes) = 156.5 GFLOP/s.
    p = common.cpu_nominal_peak(_cpuinfo(2), cpus=2)
    want = {"gflops": 156.5, "cores": 2.0, "mhz": 2445.414, "flops_per_cycle": 32, "isa": "fma"}
    assert p == want
    # AVX-512: 64 FLOP/cycle; the largest listed clock counts.
    text = _cpuinfo(1, mhz="3000.0", flags="sse2 avx fma avx512f") + "\n" + _cpuinfo(1, mhz="1500")
    assert common.cpu_nominal_peak(text, cpus=2)["gflops"] == 2 * 3.0 * 64
    # SMT: 4 logical CPUs on 2 cores share the pipes.
    smt = common.cpu_nominal_peak(_cpuinfo(4, siblings=4, cores=2), cpus=4)
    assert smt["cores"] == 2.0 and smt["gflops"] == 156.5
    # No clock, or no vector flag it knows: no nominal peak rather than a guess.
    assert common.cpu_nominal_peak("processor\t: 0\nflags\t: avx2 fma\n", cpus=2) is None
    assert common.cpu_nominal_peak(_cpuinfo(2, flags="neon asimd"), cpus=2) is None


def test_bench_features_reports_fractions_of_the_peaks_it_prints(tmp_path, capsys):
    import bench_features

    args = ["--sat", "32", "--grd", "16x64", "--compact", "8", "--runs", "1", "--batches", ""]
    args += ["--variants", "default", "--layouts", "NHWC", "--matmul-sides", "64,128"]
    res = bench_features.main([*args, "--peak-gflops", "50", "--json", str(tmp_path / "r.json")])
    out = capsys.readouterr().out
    assert "peaks: given 50 GFLOP/s; measured" in out
    (row,) = res["rows"]
    mm = res["info"]["peak_matmul"]
    assert sorted(mm["per_side"]) == ["128", "64"] and mm["gflops"] == max(mm["per_side"].values())
    assert list(row["fraction_of"]) == ["50 (given)", f"{mm['gflops']:g} (matmul)"]
    assert row["fraction_of_peak"] == pytest.approx(row["achieved_gflops"] / 50)
    assert row["fraction_of"][f"{mm['gflops']:g} (matmul)"] == pytest.approx(
        row["achieved_gflops"] / mm["gflops"]
    )
    assert f"% of {mm['gflops']:g} (matmul)" in out
    assert json.loads((tmp_path / "r.json").read_text())["info"]["peak_nominal"]["given"] is True
    # Without --peak-gflops on a CPU: the nominal peak from /proc/cpuinfo comes first.
    res = bench_features.main([*args, "--matmul-sides", ""])
    nominal = res["info"]["peak_nominal"]
    if nominal is not None:  # Linux with a clock in /proc/cpuinfo
        assert list(res["rows"][0]["fraction_of"]) == [f"{nominal['gflops']:g} (nominal)"]
    with pytest.raises(SystemExit, match="must be positive"):
        bench_features.main([*args, "--peak-gflops", "0"])


def test_bench_features_splits_the_backward_passes(capsys):
    """`--gradients`: the images' and the parameters' gradients timed, and the split into the
    forward, the input-gradient path and the weight gradients adds back up to them."""
    import bench_features

    args = ["--sat", "32", "--grd", "16x64", "--compact", "8", "--runs", "2", "--batches", ""]
    args += ["--variants", "default", "--layouts", "NHWC", "--matmul-sides", "", "--gradients"]
    (row,) = bench_features.main(args)["rows"]
    g = row["gradients"]
    split = g["split_s"]
    assert split["forward"] == row["both_branches"]["median_s"]
    assert split["forward"] + split["input_gradient_path"] == pytest.approx(
        g["grad_images"]["median_s"]
    )
    assert sum(split.values()) == pytest.approx(g["grad_params"]["median_s"])
    assert g["grad_images"]["median_s"] > 0 and g["grad_params"]["median_s"] > 0
    assert "weight gradients" in capsys.readouterr().out
    (plain,) = bench_features.main(args[:-1])["rows"]
    assert "gradients" not in plain


def test_ab_train_step_refuses_a_baseline_without_the_package(tmp_path):
    import ab_train_step

    with pytest.raises(SystemExit, match="no hiacc_jax/__init__.py"):
        ab_train_step.main(["--baseline-checkout", str(tmp_path)])
    with pytest.raises(SystemExit, match="--baseline-checkout is required"):
        ab_train_step.main([])
    with pytest.raises(SystemExit, match="must be >= 1"):
        ab_train_step.main(["--baseline-checkout", str(ROOT), "--rounds", "0"])


@pytest.mark.slow  # ~50 s: two processes, each compiling the tiny training step
def test_ab_train_step_times_both_checkouts_in_turn(tmp_path):
    """This checkout against itself at the tiny scale: both workers import the package from
    the checkout they were given and take the same steps (same loss)."""
    out = tmp_path / "ab.json"
    proc = subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / "ab_train_step.py"), "--baseline-checkout",
         str(ROOT), "--scale", "small", "--rounds", "1", "--steps", "1", "--json", str(out)],
        capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    res = json.loads(out.read_text())
    (row,) = res["rounds"]
    for side in ("baseline", "this"):
        assert Path(row[side]["package"]) == ROOT / "hiacc_jax"
        assert row[side]["median_s"] > 0
    assert row["baseline"]["loss"] == row["this"]["loss"]
    assert res["speedup_median"] == row["speedup"] > 0


def test_config_variants_step_in_turn_in_one_process(monkeypatch):
    """`ab_config_step.py`: each variant's own config (an override that keeps the numbers gives
    the same first loss, one that changes them does not), a timing per round and variant, and a
    refusal naming a bad override, before any variant is compiled."""
    import ab_config_step

    res = ab_config_step.run(
        "small", ["", "train.remat=true", "model.lm.n_iters=2"], rounds=2, steps=1
    )
    base, remat, more_lm = res["variants"]
    assert base["first_loss"] == remat["first_loss"]  # remat: same numbers, less memory
    assert more_lm["first_loss"] != base["first_loss"]  # a second LM round: other iterates
    for row in res["variants"]:
        assert len(row["times_s"]) == 2 and all(len(r) == 1 for r in row["times_s"])
        assert row["min_s"] > 0 and len(row["x_faster_than_first_per_round"]) == 2
    assert base["x_faster_than_first_per_round"] == [1.0, 1.0]
    _, remat_train = ab_config_step.variant_configs("small", "train.remat=true")
    assert remat_train.remat

    def no_compiling(*args, **kwargs):
        raise AssertionError("a variant was compiled before every variant was checked")

    monkeypatch.setattr(ab_config_step, "make_train_step", no_compiling)
    with pytest.raises(SystemExit, match="model.unet.nope"):
        ab_config_step.run("small", ["", "model.unet.nope=1"], rounds=1, steps=1)
    with pytest.raises(SystemExit, match="batch size"):
        ab_config_step.run("small", ["", "train.batch_size=3"], rounds=1, steps=1)
