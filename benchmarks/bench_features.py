"""Feature-extraction speed of both U-Net branches at full resolution (issue 4, "Speed").

One query = one satellite image (512x512) and one ground image (256x1024), batch 1, both
branches in one jitted call. Reports, per (variant, layout): the median and spread of
`--runs` timed calls after one warm-up (plus each branch alone), the FLOPs (analytic, dense
3x3 taps, and XLA's own count), the achieved GFLOP/s and its fraction of the peaks printed
first (the CPU's nominal peak from /proc/cpuinfo or `--peak-gflops`, and the best square float32
XLA matrix product measured in the same run, `--matmul-sides`), the
throughput at the `--batches` sizes, the compiled memory footprint and the process's peak RSS.
Optionally (`--torch-baseline`) the same network in PyTorch on the same machine.

`--gradients` also times, per row, the backward passes training runs, from one scalar of both
branches' features (the sum of their sines): its gradient with respect to the images only (the
forward, then every layer's input gradient and the activations' derivatives, no weight
gradients) and with respect to the parameters (the training case: the weight gradients on top).
The differences give the split that `profile_train.py` cannot: on XLA:CPU a convolution's work
runs in the intra-op thread pool without a named trace event, so the profile under-counts
convolutions. Printed as forward / input-gradient path / weight gradients, in seconds.

Runs unchanged on a GPU (the device is reported). Examples::

    python benchmarks/bench_features.py                       # both variants x both layouts
    python benchmarks/bench_features.py --variants default --layouts NHWC --batches 4,8,16
    XLA_FLAGS=--xla_cpu_use_xnnpack=true python benchmarks/bench_features.py --layouts NHWC

The weights are random (speed does not depend on them). Other processes on the machine distort
CPU timings: the load average before and after is printed; compare rows of one run only.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
from common import cpu_nominal_peak, measured_matmul_gflops  # noqa: E402

from hiacc_jax.config import UNetConfig  # noqa: E402
from hiacc_jax.models.unet import (  # noqa: E402
    FeatureExtractor,
    count_conv_flops,
    init_feature_extractor,
)


def _hw(text: str) -> tuple[int, int]:
    parts = text.lower().split("x")
    if len(parts) == 1:
        parts = parts * 2
    if len(parts) != 2 or not all(p.isdigit() for p in parts):
        raise argparse.ArgumentTypeError(f"expected HxW or N, got {text!r}")
    return int(parts[0]), int(parts[1])


def _cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def _time(fn, *args, runs: int) -> tuple[list[float], list[float]]:
    """Wall-clock and process-CPU seconds of `runs` calls after one warm-up call."""
    jax.block_until_ready(fn(*args))
    wall, cpu = [], []
    for _ in range(runs):
        c0, t0 = time.process_time(), time.perf_counter()
        jax.block_until_ready(fn(*args))
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return wall, cpu


def _summary(times: tuple[list[float], list[float]]) -> dict:
    # CPU seconds (all threads) are less distorted by other processes than wall-clock seconds.
    wall, cpu = times
    return {
        "median_s": statistics.median(wall),
        "min_s": min(wall),
        "max_s": max(wall),
        "median_cpu_s": statistics.median(cpu),
        "runs": len(wall),
    }


def _cost(compiled) -> dict:
    out = {}
    try:
        cost = compiled.cost_analysis()
        cost = cost[0] if isinstance(cost, list) else cost
        if cost and "flops" in cost:
            out["xla_flops"] = float(cost["flops"])
    except Exception as err:  # not every backend implements it
        out["xla_flops_error"] = repr(err)
    try:
        mem = compiled.memory_analysis()
        if mem is not None:
            out["memory_bytes"] = {
                k: int(getattr(mem, k))
                for k in (
                    "argument_size_in_bytes",
                    "output_size_in_bytes",
                    "temp_size_in_bytes",
                    "generated_code_size_in_bytes",
                )
                if hasattr(mem, k)
            }
    except Exception as err:
        out["memory_error"] = repr(err)
    return out


def bench_config(
    cfg: UNetConfig,
    sat_hw,
    grd_hw,
    runs: int,
    batches: list[int],
    peaks: dict[str, float],
    gradients: bool = False,
) -> dict:
    """One (variant, layout) row; ``peaks``: name -> GFLOP/s, the first the primary peak."""
    model = FeatureExtractor(cfg)
    variables = init_feature_extractor(cfg, jax.random.key(0))

    def both(v, sat, grd):
        return model.apply(v, sat, grd)

    def sat_only(v, sat):
        return model.apply(v, sat, method=FeatureExtractor.sat)

    def grd_only(v, grd):
        return model.apply(v, grd, method=FeatureExtractor.grd)

    def images(b):
        k1, k2 = jax.random.split(jax.random.key(b))
        return (
            jax.random.uniform(k1, (b, *sat_hw, 3), jnp.float32),
            jax.random.uniform(k2, (b, *grd_hw, 3), jnp.float32),
        )

    sat, grd = images(1)
    t0 = time.perf_counter()
    compiled = jax.jit(both).lower(variables, sat, grd).compile()
    compile_s = time.perf_counter() - t0
    flops = count_conv_flops(cfg, sat_hw) + count_conv_flops(cfg, grd_hw)
    res = {
        "config": {
            "variant": cfg.variant,
            "layout": cfg.layout,
            "encoder_widths": cfg.encoder_widths,
            "levels": cfg.levels,
        },
        "compile_s": compile_s,
        "analytic_flops": flops,
        **_cost(compiled),
    }
    res["both_branches"] = _summary(_time(compiled, variables, sat, grd, runs=runs))
    med = res["both_branches"]["median_s"]
    res["achieved_gflops"] = flops / med / 1e9
    res["fraction_of"] = {name: res["achieved_gflops"] / value for name, value in peaks.items()}
    res["fraction_of_peak"] = next(iter(res["fraction_of"].values()))
    if gradients:
        res["gradients"] = gradient_split(both, variables, sat, grd, runs, med)
    res["sat_branch"] = _summary(_time(jax.jit(sat_only), variables, sat, runs=runs))
    res["grd_branch"] = _summary(_time(jax.jit(grd_only), variables, grd, runs=runs))
    res["throughput"] = {}
    for b in batches:
        sb, gb = images(b)
        try:
            fn = jax.jit(both).lower(variables, sb, gb).compile()
            t = _summary(_time(fn, variables, sb, gb, runs=max(2, runs // 2)))
        except Exception as err:  # e.g. out of device memory at large batches
            res["throughput"][str(b)] = {"error": repr(err)[:300]}
            break
        t["queries_per_s"] = b / t["median_s"]
        t.update(_cost(fn))
        res["throughput"][str(b)] = t
    return res


def torch_baseline(sat_hw, grd_hw, runs: int) -> dict:
    """The same two U-Nets in PyTorch, NCHW, as the reference runs them (incl. dead dec3/conf3)."""
    import torch
    from torch import nn

    threads = int(os.environ.get("TORCH_THREADS", os.cpu_count() or 1))
    torch.set_num_threads(threads)

    def conv(i, o, bias):
        return nn.Conv2d(i, o, 3, 1, 1, bias=bias)

    class Net(nn.Module):
        def __init__(self):
            super().__init__()
            enc = [(3, 64), (64, 64), (64, 128), (128, 128), (128, 256), (256, 256), (256, 256)]
            self.enc = nn.ModuleList(conv(i, o, True) for i, o in enc)
            self.dec = nn.ModuleList(
                nn.ModuleList([conv(i, m, False), conv(m, o, False)])
                for i, m, o in [(384, 128, 128), (192, 64, 64), (128, 32, 16)]
            )
            self.conf = nn.ModuleList(conv(c, 1, False) for c in (256, 128, 64, 16))

        def forward(self, x):
            r, p = torch.relu, nn.functional.max_pool2d
            e = self.enc
            x2 = e[1](r(e[0](x)))
            x3 = p(x2, 2)
            x8 = p(e[3](r(e[2](r(x3)))), 2)
            x = p(e[6](r(e[5](r(e[4](r(x8)))))), 2)
            outs = [x]
            for block, skip in zip(self.dec, (x8, x3, x2), strict=True):
                up = nn.functional.interpolate(x, size=skip.shape[-2:], mode="nearest")
                x = block[1](r(block[0](r(torch.cat([up, skip], 1)))))
                outs.append(x)
            confs = [
                torch.sigmoid(-torch.sigmoid(c(r(f)))) for c, f in zip(self.conf, outs, strict=True)
            ]
            feats = [nn.functional.normalize(f.flatten(1), dim=1) for f in outs[:3]]
            return feats, confs[:3]

    sat_net, grd_net = Net().eval(), Net().eval()
    sat = torch.rand(1, 3, *sat_hw)
    grd = torch.rand(1, 3, *grd_hw)
    with torch.no_grad():
        sat_net(sat), grd_net(grd)
        wall, cpu = [], []
        for _ in range(runs):
            c0, t0 = time.process_time(), time.perf_counter()
            sat_net(sat), grd_net(grd)
            wall.append(time.perf_counter() - t0)
            cpu.append(time.process_time() - c0)
    return {"torch": torch.__version__, "threads": threads, **_summary((wall, cpu))}


def peaks_to_compare(given: float | None, matmul_sides: str, info: dict):
    """``({name: GFLOP/s}, words)``: the given or the CPU's nominal peak, then the measured
    matrix-product rate; both recorded in ``info`` (``peak_nominal``, ``peak_matmul``)."""
    peaks, words = {}, []
    if given is not None:
        if not given > 0:
            raise SystemExit(f"--peak-gflops must be positive, got {given}")
        peaks[f"{given:g} (given)"] = given
        info["peak_nominal"] = {"gflops": given, "given": True}
        words.append(f"given {given:g} GFLOP/s")
    elif jax.default_backend() == "cpu":
        nominal = cpu_nominal_peak()
        info["peak_nominal"] = nominal
        if nominal is None:
            words.append("no nominal peak (/proc/cpuinfo lacks the clock or the flags)")
        else:
            peaks[f"{nominal['gflops']:g} (nominal)"] = nominal["gflops"]
            words.append(
                f"nominal {nominal['gflops']:g} GFLOP/s = {nominal['cores']:g} cores x "
                f"{nominal['mhz']:.0f} MHz x {nominal['flops_per_cycle']} float32 FLOP/cycle "
                f"({nominal['isa']}, two FMA pipes assumed; the clock is the listed one, a "
                "boosting CPU peaks higher)"
            )
    sides = [int(v) for v in matmul_sides.split(",") if v.strip()]
    if sides:
        mm = measured_matmul_gflops(sides)
        info["peak_matmul"] = mm
        peaks[f"{mm['gflops']:g} (matmul)"] = mm["gflops"]
        words.append(
            f"measured {mm['gflops']:g} GFLOP/s (best square float32 XLA matmul of sides "
            f"{', '.join(mm['per_side'])}: {', '.join(map(str, mm['per_side'].values()))})"
        )
    if not peaks:
        raise SystemExit("no peak to compare with: give --peak-gflops or --matmul-sides")
    return peaks, "; ".join(words)


def gradient_split(both, variables, sat, grd, runs: int, forward_s: float) -> dict:
    """Median times of the features' scalar's gradient w.r.t. the images and w.r.t. the
    parameters, and the split they give: forward, input-gradient path, weight gradients."""

    def scalar(v, s, g):
        sat_p, grd_p = both(v, s, g)
        return sum(jnp.sum(jnp.sin(f)) for f in (*sat_p.feats, *grd_p.feats))

    d_images = jax.jit(jax.grad(scalar, argnums=(1, 2)))
    d_params = jax.jit(jax.grad(scalar))
    t_img = _summary(_time(d_images, variables, sat, grd, runs=runs))
    t_par = _summary(_time(d_params, variables, sat, grd, runs=runs))
    return {
        "grad_images": t_img,
        "grad_params": t_par,
        "split_s": {
            "forward": forward_s,
            "input_gradient_path": t_img["median_s"] - forward_s,
            "weight_gradients": t_par["median_s"] - t_img["median_s"],
        },
    }


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sat", type=_hw, default=(512, 512), help="satellite HxW (default 512)")
    ap.add_argument("--grd", type=_hw, default=(256, 1024), help="ground HxW (default 256x1024)")
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--variants", default="reference,default")
    ap.add_argument("--layouts", default="NHWC,NCHW")
    ap.add_argument("--compact", type=int, default=0, help="use UNetConfig.compact(divisor=N)")
    ap.add_argument("--batches", default="4", help="comma-separated batch sizes for throughput")
    ap.add_argument(
        "--peak-gflops",
        type=float,
        help="the peak to compare with (default: the CPU's nominal peak from /proc/cpuinfo, "
        "cores x clock x FLOPs per cycle; on other backends none)",
    )
    ap.add_argument(
        "--matmul-sides",
        default="2048,4096",
        help="square float32 XLA matrix products timed as the attainable peak ('' for none)",
    )
    ap.add_argument("--torch-baseline", action="store_true")
    ap.add_argument(
        "--gradients",
        action="store_true",
        help="also time the gradients w.r.t. the images and w.r.t. the parameters",
    )
    ap.add_argument("--json", type=Path, help="write all results here")
    args = ap.parse_args(argv)
    batches = [int(b) for b in args.batches.split(",") if b.strip()]

    info = {
        "devices": [str(d) for d in jax.devices()],
        "backend": jax.default_backend(),
        "jax": jax.__version__,
        "cpu": _cpu_name(),
        "cpu_count": os.cpu_count(),
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "loadavg_before": os.getloadavg(),
        "sat_hw": args.sat,
        "grd_hw": args.grd,
    }
    peaks, peak_words = peaks_to_compare(args.peak_gflops, args.matmul_sides, info)
    print(json.dumps(info), flush=True)
    print(f"peaks: {peak_words}", flush=True)
    results = {"info": info, "rows": []}
    for variant in args.variants.split(","):
        for layout in args.layouts.split(","):
            kw = {"variant": variant.strip(), "layout": layout.strip()}
            cfg = UNetConfig.compact(args.compact, **kw) if args.compact else UNetConfig(**kw)
            row = bench_config(
                cfg, args.sat, args.grd, args.runs, batches, peaks, gradients=args.gradients
            )
            results["rows"].append(row)
            b = row["both_branches"]
            thr = ", ".join(
                f"batch {k}: {v.get('queries_per_s', float('nan')):.2f} q/s"
                for k, v in row["throughput"].items()
            )
            temp = row.get("memory_bytes", {}).get("temp_size_in_bytes", 0) / 2**20
            print(
                f"{variant:9s} {layout}: both {b['median_s']:.3f} s "
                f"[{b['min_s']:.3f}-{b['max_s']:.3f}] cpu {b['median_cpu_s']:.2f} s "
                f"(sat {row['sat_branch']['median_s']:.3f}, "
                f"grd {row['grd_branch']['median_s']:.3f}); {row['analytic_flops'] / 1e9:.1f} "
                f"GFLOP -> {row['achieved_gflops']:.1f} GFLOP/s = "
                + ", ".join(f"{100 * v:.0f}% of {k}" for k, v in row["fraction_of"].items())
                + f"; {thr}; "
                f"XLA temp {temp:.0f} MiB; compile {row['compile_s']:.1f} s",
                flush=True,
            )
            if args.gradients:
                g = row["gradients"]
                split = g["split_s"]
                print(
                    f"{variant:9s} {layout}: gradient w.r.t. the images "
                    f"{g['grad_images']['median_s']:.3f} s, w.r.t. the parameters "
                    f"{g['grad_params']['median_s']:.3f} s -> forward {split['forward']:.3f} s, "
                    f"input-gradient path {split['input_gradient_path']:.3f} s, "
                    f"weight gradients {split['weight_gradients']:.3f} s",
                    flush=True,
                )
    if args.torch_baseline:
        results["torch_baseline"] = torch_baseline(args.sat, args.grd, args.runs)
        t = results["torch_baseline"]
        print(
            f"torch {t['torch']} ({t['threads']} threads, NCHW, incl. dead dec3): both "
            f"{t['median_s']:.3f} s [{t['min_s']:.3f}-{t['max_s']:.3f}] "
            f"cpu {t['median_cpu_s']:.2f} s",
            flush=True,
        )
    info["loadavg_after"] = os.getloadavg()
    info["peak_rss_mib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(
        f"load average after: {info['loadavg_after']}; peak RSS of this process "
        f"(all rows): {info['peak_rss_mib']:.0f} MiB",
        flush=True,
    )
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(results, indent=1, default=str))
    return results


if __name__ == "__main__":
    main()
