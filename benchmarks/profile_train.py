"""Profile: where the training step's time goes, from a ``jax.profiler`` trace of the real step.

Compiles the training step (:func:`hiacc_jax.train.make_train_step`) at the chosen scale, runs
it twice untraced, then traces ``--steps`` steps with ``jax.profiler.trace`` (a Perfetto JSON
trace) and attributes every executed XLA operation of the step to a part of the model through
the compiled module's HLO metadata (``op_name``; for fusions without it, the most common
``op_name`` inside the fused computation):

* ``features forward`` / ``features backward``: the two U-Nets, split further into
  convolutions, max-pools and the rest (activations, resizes, concatenations, normalisation);
* ``LM + projection forward`` / ``... backward``: everything under the per-sample ``vmap``
  (projection, bilinear warp, normal equations, solve), forward and transposed;
* ``loss, optimizer, other``: what is left (the loss, the gradient check, Adam).

Printed: the wall time per step, the summed operation time per step and its share per part
(operations on the two XLA worker threads overlap, so the sum exceeds the wall time), and the
most expensive operation kinds.

    python benchmarks/profile_train.py [--scale cpu|full|small] [--steps 2] [--json out.json]

``cpu``: the ``cpu`` experiment's model and training config at batch 4 (satellite 256², ground
128×512); ``full``: the default model, batch 1, satellite 512², ground 256×1024, 15 LM steps;
``small``: tiny sizes (tests). ``--conv-weight-grad xla|blocked`` overrides the model's.
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import glob
import gzip
import json
import os
import re
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import jax  # noqa: E402
from common import train_batch  # noqa: E402

from hiacc_jax.config import LMConfig, ModelConfig, TrainConfig  # noqa: E402
from hiacc_jax.models.unet import resolve_layout  # noqa: E402
from hiacc_jax.train import init_train_state, make_train_step  # noqa: E402


def scale_setup(scale: str):
    """(model config, train config, batch, satellite side, ground (H, W)) of a scale."""
    if scale == "cpu":
        from experiments.configs import cpu

        cfg = cpu()
        return cfg.model, cfg.train, cfg.train.batch_size, 256, (128, 512)
    if scale == "full":
        return ModelConfig(), TrainConfig(batch_size=1), 1, 512, (256, 1024)
    if scale == "small":
        mcfg = ModelConfig.compact(8).replace(lm=LMConfig(n_iters=1))
        return mcfg, TrainConfig(batch_size=2), 2, 64, (32, 128)
    raise SystemExit(f"--scale must be cpu, full or small, got {scale!r}")


_INSTR = re.compile(r"^\s*(?:ROOT )?%([\w.\-]+) = ")
_COMP = re.compile(r"^(?:ENTRY )?%([\w.\-]+) .*\{\s*$")
_OPNAME = re.compile(r'op_name="([^"]*)"')
_CALLS = re.compile(r"calls=%([\w.\-]+)")
_OPERAND = re.compile(r"%([\w.\-]+)")
_ATTRS = re.compile(r", (?:calls|to_apply|body|condition|metadata|backend_config)=")


def hlo_op_names(hlo_text: str) -> dict[str, str]:
    """Instruction name -> the ``op_name`` it is attributed to (own, else its fused body's)."""
    own, calls, body = {}, {}, collections.defaultdict(list)
    operands, users = collections.defaultdict(list), collections.defaultdict(list)
    comp = None
    for line in hlo_text.splitlines():
        m = _COMP.match(line)
        if m and " = " not in line.split("{")[0]:
            comp = m.group(1)
            continue
        m = _INSTR.match(line)
        if not m:
            continue
        name = m.group(1)
        op = _OPNAME.search(line)
        if op:
            own[name] = op.group(1)
            if comp is not None:
                body[comp].append(op.group(1))
        c = _CALLS.search(line)
        if c:
            calls[name] = c.group(1)
        rhs = _ATTRS.split(line.split(" = ", 1)[1], maxsplit=1)[0]
        for m in _OPERAND.findall(rhs):
            operands[name].append(m)
            users[m].append(name)
    out = dict(own)
    for name, comp_name in calls.items():
        if name not in out and body.get(comp_name):
            out[name] = collections.Counter(body[comp_name]).most_common(1)[0][0]
    # what is still unnamed (index iotas, zero broadcasts, layout copies) takes the name of the
    # nearest named consumer, else of the nearest named operand
    for graph in (users, operands):
        frontier = [n for n in graph if n not in out]
        for _ in range(8):
            nxt = []
            for n in frontier:
                named = [out[m] for m in graph.get(n, ()) if m in out]
                if named:
                    out[n] = named[0]
                else:
                    nxt.append(n)
            if len(nxt) == len(frontier):
                break
            frontier = nxt
    return out


_CONTAINER = re.compile(r"^(while|conditional|call)(\.\d+)?$|^ThunkExecutor|^SlinkyThreadPool")
_CONV_SCOPE = re.compile(r"/(conv\d+|conv_dec\d_\d|conf\d)/")


def part_of(op_name: str) -> str:
    """The model part an ``op_name`` belongs to (module docstring)."""
    direction = "backward" if "transpose(" in op_name else "forward"
    if "/features/" in op_name:
        if _CONV_SCOPE.search(op_name):
            kind = "convolutions"
        elif "/max_pool_2x2" in op_name:
            kind = "max-pools"
        else:
            kind = "rest"
        return f"features {direction}: {kind}"
    if "vmap(" in op_name:
        return f"LM + projection {direction}"
    return "loss, optimizer, other"


def trace_events(trace_dir: str) -> list[dict]:
    files = glob.glob(f"{trace_dir}/**/perfetto_trace.json.gz", recursive=True)
    if not files:
        raise SystemExit(f"no perfetto trace written under {trace_dir}")
    data = json.load(gzip.open(files[0]))
    return data["traceEvents"] if isinstance(data, dict) else data


def profile(
    scale: str, steps: int, weight_grad: str | None, untraced_steps: int = 5, layout=None
) -> dict:
    mcfg, tcfg, batch, sat_side, grd_hw = scale_setup(scale)
    if weight_grad:
        mcfg = mcfg.replace(unet=dataclasses.replace(mcfg.unet, conv_weight_grad=weight_grad))
    if layout:
        mcfg = mcfg.replace(unet=dataclasses.replace(mcfg.unet, layout=layout))
    state = init_train_state(mcfg, tcfg)
    data = train_batch(batch, sat_side, grd_hw)
    compiled = make_train_step(mcfg, tcfg).lower(state, data).compile()
    names = hlo_op_names(compiled.as_text())
    untraced = []
    for i in range(2 + untraced_steps):
        t0 = time.perf_counter()
        state, metrics = compiled(state, data)
        jax.block_until_ready(metrics)
        if i >= 2:
            untraced.append(time.perf_counter() - t0)
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        with jax.profiler.trace(tmp, create_perfetto_trace=True):
            for _ in range(steps):
                state, metrics = compiled(state, data)
                jax.block_until_ready(metrics)
        wall = (time.perf_counter() - t0) / steps
        events = trace_events(tmp)
    threads = {
        (e["pid"], e["tid"]): e["args"]["name"]
        for e in events
        if e.get("ph") == "M" and e.get("name") == "thread_name"
    }
    parts, kinds = collections.Counter(), collections.Counter()
    part_kinds = collections.defaultdict(collections.Counter)
    for e in events:
        if e.get("ph") != "X" or "XLAEigen" not in threads.get((e["pid"], e["tid"]), ""):
            continue
        if _CONTAINER.match(e["name"]):  # spans that enclose other operations, or waits
            continue
        part = part_of(names[e["name"]]) if e["name"] in names else "unattributed"
        parts[part] += e["dur"] / 1e3 / steps
        part_kinds[part][re.sub(r"(\.\d+)+$", "", e["name"])] += e["dur"] / 1e3 / steps
        kinds[re.sub(r"(\.\d+)+$", "", e["name"])] += e["dur"] / 1e3 / steps
    total = sum(parts.values())
    return {
        "device": f"{jax.devices()[0].device_kind} ({jax.default_backend()})",
        "scale": scale,
        "batch": batch,
        "conv_weight_grad": getattr(mcfg.unet, "conv_weight_grad", "xla"),
        "layout": resolve_layout(mcfg.unet.layout),
        "steps": steps,
        "loadavg": list(os.getloadavg()),
        "wall_ms_per_step": round(1e3 * statistics.median(untraced), 1),
        "wall_ms_per_step_traced": round(1e3 * wall, 1),
        "op_ms_per_step": round(total, 1),
        "parts_ms": {k: round(v, 1) for k, v in parts.most_common()},
        "top_kinds_ms": {k: round(v, 1) for k, v in kinds.most_common(12)},
        "top_kinds_per_part_ms": {
            p: {k: round(v, 1) for k, v in c.most_common(4)} for p, c in part_kinds.items()
        },
    }


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scale", default="cpu", choices=("cpu", "full", "small"))
    p.add_argument("--steps", type=int, default=2, help="traced steps")
    p.add_argument("--untraced-steps", type=int, default=5, help="timed steps before tracing")
    p.add_argument("--conv-weight-grad", choices=("xla", "blocked"), help="override the model's")
    p.add_argument("--layout", choices=("NHWC", "NCHW"), help="override the model's")
    p.add_argument("--json", type=Path, help="write the summary here too")
    args = p.parse_args(argv)
    s = profile(args.scale, args.steps, args.conv_weight_grad, args.untraced_steps, args.layout)
    print(
        f"{s['device']}, scale {s['scale']} (batch {s['batch']}), conv weight gradient "
        f"{s['conv_weight_grad']}, layout {s['layout']}: {s['wall_ms_per_step']:.0f} ms per step "
        f"(median of {args.untraced_steps} untraced), "
        f"{s['op_ms_per_step']:.0f} ms of operations per step on the XLA threads"
    )
    for k, v in s["parts_ms"].items():
        top = ", ".join(f"{n} {t:.0f}" for n, t in s["top_kinds_per_part_ms"][k].items())
        print(f"  {v:9.1f} ms  {100 * v / s['op_ms_per_step']:5.1f} %  {k}  ({top})")
    print(
        "  most expensive operation kinds: "
        + ", ".join(f"{k} {v:.0f} ms" for k, v in s["top_kinds_ms"].items())
    )
    if args.json:
        args.json.write_text(json.dumps(s, indent=2) + "\n")


if __name__ == "__main__":
    main()
