"""``python -m experiments.sequence [--run-dir D | --weights W | --raw-rgb] [--data-root R]
[--split test1] [--drive NAME ...] [--out DIR]``: sequence localization over whole drives.

For every selected drive of a test split the per-frame estimates of :func:`hiacc_jax.localize`
(pose + Laplace covariance in each aligned tile's frame) are mapped into one world frame and
fused with the drive's oxts odometry by the extended Kalman filter of :mod:`hiacc_jax.sequence`
(the paper's conclusion: sequences resolve the longitudinal ambiguity). It prints the
single-frame vs fused errors (lateral / longitudinal / heading medians and means) next to a
baseline that fuses the tile priors alone (the benchmark's priors are independent per frame, so
averaging them already helps), the fraction of single-frame errors inside their 95 % ellipse,
and plots every drive's fused trajectory over the
satellite map next to the single-frame estimates (``<out>/sequence_<drive>.png``).

* no ``--data-root``: the run's own data root, else the synthetic world of ``experiments.kitti``
  (generated once, cached); results on a synthetic world (``synthetic_world.json``) say so;
* the model: ``--run-dir`` (a training run, its best checkpoint and its data sizes; the default
  is the newest ``runs/*`` with a checkpoint, announced), ``--weights`` (the authors' checkpoint,
  reference config) or ``--raw-rgb`` (no network: raw RGB features, a pipeline check);
* the covariance scale κ: ``--covariance-scale`` (default 1, the plain Laplace value) or
  ``--calibrate-on val`` (fit κ on the run's validation split, ``<run>/splits/val.txt``, or any
  test-format list given as a path) so that 95 % of that split's errors fall in the 95 % ellipse.

Errors are camera-position errors in the true camera's heading frame (lateral positive left),
for the prior (the tile centre, "init"), the single frames and the fused track alike. The table
shows lateral first (as the paper's tables do); the record ``sequence_results.json`` names every
component by its :class:`hiacc_jax.pose.Pose` field (``lon_m``, ``lat_m``, ``heading_deg``):
summaries ``median_<field>`` / ``mean_<field>``, per-drive errors ``{field: [per frame]}``.
Importable: :func:`run` returns the numbers; the maths is in :mod:`hiacc_jax.sequence` and the
figure in :mod:`hiacc_jax.sequence.figures`.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time
from pathlib import Path

from experiments import cli, configs


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(
        prog="python -m experiments.sequence", description=__doc__.split("\n\n")[1]
    )
    model = ap.add_mutually_exclusive_group()
    model.add_argument("--run-dir", default=None, help="training run directory (best checkpoint)")
    model.add_argument("--weights", default=None, help="the authors' .pth/.npz (reference model)")
    model.add_argument("--raw-rgb", action="store_true", help="no network: raw RGB features")
    ap.add_argument("--data-root", default=None, help="KITTI-layout root (default: synthetic)")
    ap.add_argument("--cache-dir", default=None, help="synthetic world cache directory")
    ap.add_argument("--split", default="test1", help="test list <root>/<split>_files.txt")
    ap.add_argument(
        "--drive", nargs="*", default=None, help="drive names (<day>_drive_NNNN_sync); default all"
    )
    ap.add_argument("--max-drives", type=int, default=None, help="only the first N drives")
    ap.add_argument("--sat-side", type=int, default=None, help="satellite side (default: run's)")
    ap.add_argument("--grd-hw", type=int, nargs=2, default=None, help="ground H W (default: run's)")
    ap.add_argument("--n-iters", type=int, default=None, help="LM rounds (default: the model's)")
    ap.add_argument(
        "--levels", type=int, nargs="+", default=None, help="raw RGB: LM feature levels (0 1 2)"
    )
    ap.add_argument("--batch-size", type=int, default=4)
    ap.add_argument("--starts", choices=("single", "grid"), default="single")
    scale = ap.add_mutually_exclusive_group()
    scale.add_argument("--covariance-scale", type=float, default=None)
    scale.add_argument("--calibrate-on", default=None, help="'val' or a test-format split list")
    ap.add_argument("--sigma-velocity", type=float, default=0.1, help="odometry noise, m/s")
    ap.add_argument("--sigma-yaw-rate-deg", type=float, default=0.5, help="odometry noise, deg/s")
    ap.add_argument(
        "--reinit-after",
        type=int,
        default=3,
        help="re-initialise the filter after N consecutive gated-out frames (0: never)",
    )
    ap.add_argument("--out", default=None, help="output directory (default runs/sequence-<time>)")
    ap.add_argument("--quiet", action="store_true")
    return ap.parse_args(argv)


# ----------------------------------------------------------------------------------------------
# Model and data


def _newest_run(base: Path = Path("runs")) -> Path | None:
    runs = [p for p in base.glob("*") if (p / "config.json").is_file() and (p / "best").is_dir()]
    return max(runs, key=lambda p: p.stat().st_mtime) if runs else None


def load_model(args):
    """(Localizer, data sizes dict, run dir or None, description)."""
    from hiacc_jax.config import LMConfig
    from hiacc_jax.inference import Localizer

    cpu = configs.get_config("cpu")
    sizes = {"sat_side_px": cpu.data.sat_side_px, "grd_hw": tuple(cpu.data.grd_hw)}
    sizes["preset"] = cpu.data.preset
    if args.raw_rgb:
        lm_kw = {} if args.n_iters is None else {"n_iters": args.n_iters}
        if args.levels:
            lm_kw["levels"] = tuple(args.levels)
        lm_cfg = LMConfig(**lm_kw)
        loc, run_dir, what = Localizer.raw_rgb(lm_cfg), None, "raw RGB features (no network)"
    elif args.weights:
        loc, run_dir = Localizer.from_reference(args.weights), None
        sizes = {"sat_side_px": 512, "grd_hw": (256, 1024), "preset": "reference"}
        what = f"weights {args.weights} (reference config)"
    else:
        run_dir = Path(args.run_dir) if args.run_dir else _newest_run()
        if run_dir is None:
            raise SystemExit(
                "no model: pass --run-dir (a run of `python -m experiments.kitti`), --weights "
                "(the authors' checkpoint) or --raw-rgb; no runs/* with a checkpoint was found"
            )
        if not args.run_dir:
            print(f"using the newest training run {run_dir} (pass --run-dir to choose)", flush=True)
        loc = Localizer.from_checkpoint(run_dir, "best")
        from hiacc_jax import checkpoints

        rec = checkpoints.read_run_config(run_dir)
        sizes = {
            "sat_side_px": int(rec["data"]["sat_side_px"]),
            "grd_hw": tuple(rec["data"]["grd_hw"]),
            "preset": rec["data"]["preset"],
            "root": rec["data"].get("root") or None,
        }
        what = f"run {run_dir} (best checkpoint)"
    if args.levels and not args.raw_rgb:
        raise SystemExit("--levels is for --raw-rgb (a network's levels are part of its config)")
    if args.n_iters is not None and not args.raw_rgb:
        cfg = dataclasses.replace(loc.config, lm=loc.config.lm.replace(n_iters=args.n_iters))
        loc = Localizer(loc.params, cfg, loc.feature_mode)
    if args.sat_side:
        sizes["sat_side_px"] = args.sat_side
    if args.grd_hw:
        sizes["grd_hw"] = tuple(args.grd_hw)
    return loc, sizes, run_dir, what


def _data_root(args, run_root: str | None = None) -> tuple[Path, bool]:
    if args.data_root:
        root = Path(args.data_root)
        if not root.is_dir():
            raise SystemExit(f"--data-root {root} is not a directory")
        return root, (root / "synthetic_world.json").is_file()  # the generator's marker
    if run_root:  # the run's own data (its validation list refers to it)
        root = Path(run_root)
        if not root.is_dir():
            raise SystemExit(f"the run's data root {root} is not a directory; pass --data-root")
        print(f"using the run's data root {root}", flush=True)
        synthetic = (root / "synthetic_world.json").is_file()
        return root, synthetic
    spec = configs.get_config("cpu").synthetic
    root, generated = configs.ensure_synthetic_dataset(spec, args.cache_dir, not args.quiet)
    print(("generated" if generated else "using cached") + f" synthetic world at {root}")
    return root, True


def calibration_split(arg: str, run_dir: Path | None) -> Path:
    if arg == "val":
        if run_dir is None:
            raise SystemExit("--calibrate-on val needs a training run (--run-dir)")
        path = Path(run_dir) / "splits" / "val.txt"
        if not path.is_file():
            raise SystemExit(f"--calibrate-on val: {path} does not exist")
        return path
    path = Path(arg)
    if not path.is_file():
        raise SystemExit(f"--calibrate-on {arg}: no such split list")
    return path


# ----------------------------------------------------------------------------------------------
# The CLI


def run(argv: list[str] | None = None) -> dict:
    """The CLI as a function; returns the summaries, coverages and per-drive results."""
    from hiacc_jax import constants
    from hiacc_jax import inference as inf
    from hiacc_jax import sequence as sq
    from hiacc_jax.sequence.figures import plot_drive

    args = parse_args(argv)
    t0 = time.perf_counter()
    if args.batch_size < 1:
        raise SystemExit(f"--batch-size must be >= 1, got {args.batch_size}")
    loc, sizes, run_dir, what = load_model(args)
    root, synthetic = _data_root(args, sizes.get("root"))
    split_list = root / f"{args.split}_files.txt"
    if not split_list.is_file():
        raise SystemExit(f"--split {args.split}: {split_list} does not exist")
    out = Path(args.out) if args.out else Path(f"runs/sequence-{time.strftime('%Y%m%d-%H%M%S')}")
    starts = inf.start_grid() if args.starts == "grid" else ((0.0, 0.0, 0.0),)
    options = inf.InferenceOptions(starts=starts)
    progress = not args.quiet

    kappa, calib = 1.0, None
    if args.covariance_scale is not None:
        kappa = float(args.covariance_scale)
    elif args.calibrate_on:
        cal_list = calibration_split(args.calibrate_on, run_dir)
        _, cal_inputs = sq.open_split(root, cal_list, loc, sizes)
        kappa, fit = sq.calibrate_covariance(loc, cal_inputs, args.batch_size, options, progress)
        calib = {"split": str(cal_list), **fit}
        print(
            f"calibrated covariance scale κ = {kappa:.4g} on {cal_list} ({fit['n']} frames; "
            f"coverage before {calib['coverage_before']:.3f})",
            flush=True,
        )

    ds, inputs = sq.open_split(root, split_list, loc, sizes)
    by_drive = sq.items_by_drive(ds)
    if args.drive:
        unknown = sorted(set(args.drive) - {d for _, d in by_drive})
        if unknown:
            raise SystemExit(
                f"--drive {unknown}: not in {split_list} (drives: {sorted(d for _, d in by_drive)})"
            )
        by_drive = {k: v for k, v in by_drive.items() if k[1] in args.drive}
    if args.max_drives is not None:
        by_drive = dict(list(by_drive.items())[: args.max_drives])
    kcfg = sq.KalmanConfig(
        reinit_after=args.reinit_after if args.reinit_after > 0 else None,
        sigma_velocity_mps=args.sigma_velocity,
        sigma_yaw_rate_radps=math.radians(args.sigma_yaw_rate_deg),
    )
    drives, est = sq.localize_and_fuse(
        root,
        ds,
        inputs,
        by_drive,
        loc,
        kcfg,
        options,
        batch_size=args.batch_size,
        kappa=kappa,
        progress=progress,
    )
    mpp = constants.KITTI_SAT_METERS_PER_PIXEL
    out.mkdir(parents=True, exist_ok=True)  # only now: a run refused above leaves no folder
    figures = [str(plot_drive(d, out / f"sequence_{d.drive}.png", mpp)) for d in drives]
    rows, coverage = sq.summarize(drives, est, kappa, sq.active_dofs(loc))

    text = [
        f"model: {what}; data: {root} split {args.split}, {len(drives)} drive(s), "
        f"{sum(len(d.frames) for d in drives)} frames; starts: {args.starts}; "
        f"covariance scale κ = {kappa:.4g}",
        sq.format_table(rows),
        f"fraction of single-frame errors inside their 95 % ellipse: "
        f"{coverage['single_frame_95']:.3f} (3-DoF; κ = 1: "
        f"{coverage['single_frame_95_uncalibrated']:.3f}), "
        f"{coverage['single_frame_95_position']:.3f} (position); "
        f"fused track inside its 95 % ellipsoid: {coverage['fused_95']:.3f}; "
        f"{coverage['degenerate_or_off_map']} degenerate/off-map frames skipped, "
        f"{coverage['rejected_by_gate']} rejected by the gate, "
        f"{coverage['reinitialised']} re-initialisations",
        f"figures: {', '.join(figures)}",
    ]
    if synthetic:
        text.append(cli.SYNTHETIC_NOTICE.format(root=root))
    report = "\n".join(text)
    print(report, flush=True)
    record = {
        "command": cli.command_line("experiments.sequence", argv),
        "model": what,
        "data_root": str(root),
        "synthetic": synthetic,
        "split": args.split,
        "summaries": rows,
        "coverage": coverage,
        "calibration": calib,
        "per_drive": sq.per_drive_record(drives),
        "kalman": kcfg.__dict__,
        "figures": figures,
        "wall_s": round(time.perf_counter() - t0, 1),
    }
    (out / "sequence_results.json").write_text(json.dumps(record, indent=1, default=float))
    (out / "sequence_report.txt").write_text(report + "\n")
    print(f"results in {out}; wall time {time.perf_counter() - t0:.0f} s", flush=True)
    return {
        "summaries": rows,
        "coverage": coverage,
        "drives": drives,
        "figures": figures,
        "out_dir": out,
        "synthetic": synthetic,
        "calibration": calib,
    }


def main(argv: list[str] | None = None) -> int:
    """The command line: bad input ends with one ``error:`` line and exit status 2."""
    return cli.run_cli(run, argv)


if __name__ == "__main__":
    sys.exit(main())
