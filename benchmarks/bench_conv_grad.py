"""Benchmark: every U-Net convolution's forward, input gradient and weight gradient, per layer.

For each 3x3 convolution of both branches (``conv_shapes``) at the chosen scale, in the layout
the U-Nets run in on this backend: the forward pass, XLA's input gradient, XLA's weight gradient
and the blocked weight gradient of :mod:`hiacc_jax.models.conv` (``--rows`` output rows per
block), each jitted and timed alone (median of ``--runs`` after a warm-up), plus the blocked
gradient's largest relative difference from XLA's. The totals show what the weight gradient costs
the training step and what "blocked" saves.

    python benchmarks/bench_conv_grad.py [--scale full|cpu|small] [--rows 8] [--runs 5]
                                         [--dtype float32|bfloat16] [--options train|xla]

``--options``: the XLA options every kernel and the matrix product are compiled with. ``train``
(the default) is what the training step compiles with (``hiacc_jax.train.train_compiler_options``:
on CPUs, YNNPACK fusions for dots and convolutions); ``xla`` is XLA's own defaults, what a plain
``jax.jit`` gets. On XLA:CPU the two differ most in XLA's own weight gradient: a convolution
with the output gradient as an image-sized kernel, which the ``train`` options hand to YNNPACK
(on a 2-core AMD EPYC, 2026-12-25, the 256x1024 64->64 layer: ~170 ms with them, 450-960 ms
without), so compare the weight-gradient methods under ``train``.

``--dtype bfloat16`` feeds every kernel bfloat16 activations, kernels and output gradients (what
``model.compute_dtype=bfloat16`` runs; the blocked gradient accumulates in float32, XLA's
returns bfloat16, so the relative difference is bfloat16's rounding, ~1e-2). The run also times a
square matrix product in that dtype (float32 accumulation, the best of ``--runs``;
``common.measured_matmul_gflops``) as the backend's product rate, so that two runs, one per
dtype, show whether bfloat16 pays on this backend and where: in the products, the convolutions,
or neither.

``full``: the default VGG16 U-Nets, satellite 512², ground 256×1024, batch 1; ``cpu``: the
``cpu`` experiment's compact U-Nets, 256² / 128×512, batch 4; ``small``: tiny (tests).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
from common import measured_matmul_gflops, median_seconds  # noqa: E402

from hiacc_jax.config import UNetConfig  # noqa: E402
from hiacc_jax.models.conv import blocked_weight_grad, conv3x3  # noqa: E402
from hiacc_jax.models.unet import conv_shapes, count_conv_flops, resolve_layout  # noqa: E402
from hiacc_jax.train import train_compiler_options  # noqa: E402

SCALES = {
    "full": (UNetConfig(), 1, ((512, 512), (256, 1024))),
    "cpu": (UNetConfig.compact(8), 4, ((256, 256), (128, 512))),
    "small": (UNetConfig.compact(8), 1, ((32, 32), (16, 64))),
}


DTYPES = {"float32": jnp.float32, "bfloat16": jnp.bfloat16}

#: ``--options``: the XLA options of the training step, or XLA's defaults (None).
OPTIONS = {"train": train_compiler_options, "xla": lambda: None}

#: Side of the square matrix product timed as the backend's product rate.
MATMUL_SIDE = {"full": 2048, "cpu": 2048, "small": 256}


def _compiled(fn, args, options):
    return jax.jit(fn).lower(*args).compile(options)


def layer_times(layout, n, h, w, ci, co, rows, runs, dtype="float32", options=None) -> dict:
    k = jax.random.split(jax.random.key(h * w + ci * co), 3)
    xs = (n, ci, h, w) if layout == "NCHW" else (n, h, w, ci)
    gs = (n, co, h, w) if layout == "NCHW" else (n, h, w, co)
    dt = DTYPES[dtype]
    x, g = jax.random.normal(k[0], xs, dt), jax.random.normal(k[2], gs, dt)
    kernel = (0.05 * jax.random.normal(k[1], (3, 3, ci, co))).astype(dt)

    def conv(a, b):  # XLA's convolution and XLA's own transposes
        return conv3x3(a, b, layout, weight_grad="xla")

    fwd = _compiled(conv, (x, kernel), options)
    dx = _compiled(
        lambda a, b, c: jax.vjp(lambda t: conv(t, b), a)[1](c)[0], (x, kernel, g), options
    )
    dw = _compiled(
        lambda a, b, c: jax.vjp(lambda t: conv(a, t), b)[1](c)[0], (x, kernel, g), options
    )
    blk = _compiled(lambda a, c: blocked_weight_grad(a, c, layout, rows=rows), (x, g), options)
    ref, got = dw(x, kernel, g), blk(x, g)
    ref, got = ref.astype(jnp.float32), got.astype(jnp.float32)
    rel = float(jnp.max(jnp.abs(ref - got)) / (jnp.max(jnp.abs(ref)) + 1e-30))
    return {
        "fwd_ms": 1e3 * median_seconds(fwd, x, kernel, runs=runs),
        "dx_ms": 1e3 * median_seconds(dx, x, kernel, g, runs=runs),
        "dw_xla_ms": 1e3 * median_seconds(dw, x, kernel, g, runs=runs),
        "dw_blocked_ms": 1e3 * median_seconds(blk, x, g, runs=runs),
        "dw_rel_diff": rel,
    }


def run(scale: str, rows: int, runs: int, dtype: str = "float32", options: str = "train") -> dict:
    if dtype not in DTYPES:
        raise SystemExit(f"--dtype must be one of {sorted(DTYPES)}, got {dtype!r}")
    if options not in OPTIONS:
        raise SystemExit(f"--options must be one of {sorted(OPTIONS)}, got {options!r}")
    compiler_options = OPTIONS[options]()
    cfg, n, sizes = SCALES[scale]
    layout = resolve_layout(cfg.layout)
    side = MATMUL_SIDE[scale]
    mm_rate = measured_matmul_gflops((side,), runs, dtype, compiler_options)["gflops"]
    print(f"XLA options ({options}): {compiler_options or 'XLA defaults'}")
    print(f"{dtype}, layout {layout}: a {side}x{side} matrix product runs at {mm_rate:.0f} GFLOP/s")
    gflop = n * sum(count_conv_flops(cfg, hw) for hw in sizes) / 1e9
    rows_out, totals = [], {}
    for branch, hw in zip(("sat", "grd"), sizes, strict=True):
        for name, h, w, ci, co in conv_shapes(cfg, hw):
            t = layer_times(layout, n, h, w, ci, co, rows, runs, dtype, compiler_options)
            row = {"branch": branch, "layer": name, "shape": [n, h, w, ci, co], **t}
            rows_out.append(row)
            for key in ("fwd_ms", "dx_ms", "dw_xla_ms", "dw_blocked_ms"):
                totals[key] = totals.get(key, 0.0) + t[key]
            print(
                f"{branch} {name:12s} {n}x{h}x{w} {ci:>3d}->{co:<3d} fwd {t['fwd_ms']:7.1f}  "
                f"dx {t['dx_ms']:7.1f}  dw xla {t['dw_xla_ms']:7.1f}  "
                f"blocked {t['dw_blocked_ms']:7.1f} ms  (rel diff {t['dw_rel_diff']:.1e})",
                flush=True,
            )
    print(
        "total: "
        + "  ".join(f"{k[:-3]} {v:.0f} ms" for k, v in totals.items())
        + f"  -> weight gradient {totals['dw_xla_ms'] / totals['dw_blocked_ms']:.2f}x faster"
    )
    rates = {k[:-3]: gflop / (v / 1e3) for k, v in totals.items()}
    print(
        f"GFLOP/s ({gflop:.1f} GFLOP per pass): "
        + "  ".join(f"{k} {v:.0f}" for k, v in rates.items())
        + f"  (matrix product {mm_rate:.0f})"
    )
    return {
        "device": f"{jax.devices()[0].device_kind} ({jax.default_backend()})",
        "scale": scale,
        "layout": layout,
        "dtype": dtype,
        "options": options,
        "compiler_options": compiler_options,
        "rows": rows,
        "matmul": {"side": side, "gflops": round(mm_rate, 1)},
        "gflop_per_pass": round(gflop, 3),
        "gflops": {k: round(v, 1) for k, v in rates.items()},
        "loadavg": list(os.getloadavg()),
        "totals_ms": {k: round(v, 1) for k, v in totals.items()},
        "layers": rows_out,
    }


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scale", choices=sorted(SCALES), default="full")
    p.add_argument("--rows", type=int, default=8, help="output rows per block")
    p.add_argument("--runs", type=int, default=5, help="timed runs per kernel (median)")
    p.add_argument("--dtype", choices=sorted(DTYPES), default="float32")
    p.add_argument(
        "--options",
        choices=sorted(OPTIONS),
        default="train",
        help="XLA options: the training step's (train) or XLA's defaults (xla)",
    )
    p.add_argument("--json", type=Path, help="write the results here too")
    args = p.parse_args(argv)
    summary = run(args.scale, args.rows, args.runs, args.dtype, args.options)
    if args.json:
        args.json.write_text(json.dumps(summary, indent=2) + "\n")


if __name__ == "__main__":
    main()
