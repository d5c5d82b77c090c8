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
* the model: ``--run-dir`` (a training run: the checkpoint its evaluation recorded,
  ``eval.checkpoint``, best by default, and its data sizes; the default is the newest
  ``runs/*`` with a checkpoint, announced), ``--weights`` (the authors' checkpoint, reference
  config) or ``--raw-rgb`` (no network: raw RGB features, a pipeline check);
* the covariance scale κ: ``--covariance-scale`` (default 1, the plain Laplace value) or
  ``--calibrate-on val`` (fit κ on the run's validation split, ``<run>/splits/val.txt``, or any
  test-format list given as a path) so that 95 % of that split's errors fall in the 95 % ellipse;
* ``--closed-loop``: track each drive with :func:`hiacc_jax.sequence.tracking.track` instead (the
  tile cut around the filter's prediction), next to dead reckoning and the open-loop fusion;
  ``--fuse-coarse-prior`` fuses every frame's tile prior into the filter, ``--track-run-dir``
  adds a small-range model for the tracking frames (``--track-covariance-scale``, or its κ
  calibrated at its own region, ``--calibrate-closed-loop`` scaling it by its fixes'
  correlation time over a closed-loop pass on the ``--calibrate-on`` drives; with
  ``--per-dof-correlation`` one τ per DoF, ``--closed-loop-kappa`` κ per DoF from those
  closed-loop fixes, ``--fix-response`` their response to the truth's offset undone first, and
  ``--coverage-passes N`` N more passes scaling κ towards a 95 % filter coverage there, with
  ``--coverage-scale filter`` the whole filter's noise, process noise included, with
  ``position-heading`` its position and heading noise each by its own factor, with
  ``lon-lat-heading`` the position's split along and across the heading too);
  ``--mid-run-dir RUN [RUN ...]`` adds mid-range models between the two (e.g. ±5 m between
  ±20 m and ±2.5 m), each taking the frames whose region fits it but not the tracking model. In the
  closed loop a calibrated κ is multiplied by the calibration errors' correlation time τ
  (printed).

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
import math
import sys
import time
from pathlib import Path
from typing import NamedTuple

import numpy as np

from experiments import cli, configs
from hiacc_jax.eval.metrics import write_results_json
from hiacc_jax.io import atomic_write_text

#: ``--odometry-error-frames`` when not given: the odometry-error states constant over a drive.
ODOMETRY_ERROR_FRAMES = (3000.0, 3000.0)


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(
        prog="python -m experiments.sequence", description=__doc__.split("\n\n")[1]
    )
    model = ap.add_mutually_exclusive_group()
    model.add_argument(
        "--run-dir",
        default=None,
        help="training run directory (the checkpoint its eval.checkpoint names; best by default)",
    )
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
    ap.add_argument(
        "--calibrate-root",
        default=None,
        help="the data root of the --calibrate-on list (default: --data-root), e.g. another "
        "world's unseen town: a model's fixes in its training town (test1) are far better than "
        "in an unseen one (test2), so a κ fitted there trusts them too much on test2",
    )
    ap.add_argument("--sigma-velocity", type=float, default=0.1, help="odometry noise, m/s")
    ap.add_argument("--sigma-yaw-rate-deg", type=float, default=0.5, help="odometry noise, deg/s")
    ap.add_argument(
        "--reinit-after",
        type=int,
        default=3,
        help="re-initialise the filter after N consecutive gated-out frames (0: never)",
    )
    ap.add_argument(
        "--closed-loop",
        action="store_true",
        help="track each drive in closed loop (hiacc_jax.sequence.tracking) and compare with "
        "dead reckoning and open-loop fusion",
    )
    ap.add_argument(
        "--track-run-dir",
        default=None,
        help="closed loop: a second training run (its recorded checkpoint) for the tracking "
        "frames, e.g. one trained at ±5 m; the first model keeps the first fix and the "
        "lost-track search",
    )
    ap.add_argument(
        "--mid-run-dir",
        nargs="+",
        default=None,
        help="closed loop with --track-run-dir: mid-range training runs (their recorded "
        "checkpoints; from the smallest trained ranges up, e.g. one trained at ±5 m between a "
        "±20 m first model and a ±2.5 m tracking model): a frame whose region does not fit the "
        "tracking model runs the first of them it fits; κ calibrated at each one's own region "
        "with --calibrate-on (times its τ), else the first model's",
    )
    ap.add_argument("--n-sigma", type=float, default=3.0, help="closed loop: region = n·σ")
    ap.add_argument("--lost-after", type=int, default=5, help="closed loop: misses = lost")
    ap.add_argument("--confirm-fixes", type=int, default=2,
                    help="closed loop: agreeing dense fixes that start the track")  # fmt: skip
    ap.add_argument("--region-levels-m", type=float, nargs="+", default=None,
                    help="closed loop: allowed shift ranges (default 2.5 5 10 20)")  # fmt: skip
    ap.add_argument("--region-levels-deg", type=float, nargs="+", default=None,
                    help="closed loop: allowed rotation ranges (default 2.5 5 10)")  # fmt: skip
    ap.add_argument(
        "--track-covariance-scale",
        type=float,
        default=None,
        help="closed loop: κ of the --track-run-dir model (default: calibrated with "
        "--calibrate-on on its own region, else the first model's κ)",
    )
    ap.add_argument(
        "--calibrate-closed-loop",
        action="store_true",
        help="closed loop: track the --calibrate-on drives once and scale the --track-run-dir "
        "model's κ by its fixes' correlation time there (instead of at random priors)",
    )
    ap.add_argument(
        "--per-dof-correlation",
        action="store_true",
        help="with --calibrate-closed-loop: one correlation time per DoF (lon, lat, heading, "
        "in the camera's heading frame) scales that DoF's variance, instead of the largest "
        "scaling all three",
    )
    ap.add_argument(
        "--closed-loop-kappa",
        action="store_true",
        help="with --calibrate-closed-loop: the tracking model's κ per DoF from its closed-loop "
        "fixes on the calibration drives (95 %% of each DoF's errors inside its 95 %% interval), "
        "times each DoF's correlation time (implies --per-dof-correlation)",
    )
    ap.add_argument(
        "--fix-response",
        action="store_true",
        help="with --calibrate-closed-loop: measure how far the tracking model's fixes follow "
        "the truth's offset from the tile centre (slope α per DoF) on the calibration drives, "
        "undo it (offset / α) and track them again before the κ and τ are measured",
    )
    ap.add_argument(
        "--fix-bias",
        action="store_true",
        help="with --calibrate-closed-loop: model the tracking model's fix error as a slow "
        "Gauss-Markov bias (three more filter states, lon/lat/heading) plus a faster "
        "remainder, both fitted to its closed-loop fixes on the calibration drives, instead "
        "of scaling its κ by their correlation time",
    )
    ap.add_argument(
        "--coverage-passes",
        type=int,
        default=0,
        help="with --calibrate-closed-loop: track the calibration drives this many more times, "
        "each time scaling the tracking model's κ by the factor that would put 95 %% of the "
        "filter's errors there inside its 95 %% ellipsoid (default 0)",
    )
    ap.add_argument(
        "--coverage-scale",
        choices=tuple(COVERAGE_SCALE_PARTS),
        default="kappa",
        help="what a coverage pass scales: the tracking model's κ (default), or the whole "
        "filter's noise (every model's κ, the process noise and the bias/odometry-error "
        "states' σ; hiacc_jax.sequence.tracking.scale_filter_noise), which scales the "
        "covariances it reports even where the process noise sets them; position-heading: the "
        "whole filter's noise too, the position's and the heading's each by its own factor "
        "(their 95 %% ellipse and interval); lon-lat-heading: the same with the position's "
        "noise split along and across the heading, each by the factor of its 95 %% interval "
        "in the vehicle's frame",
    )
    ap.add_argument(
        "--no-full-model-tracking",
        action="store_true",
        help="closed loop with --track-run-dir: a tracking frame whose region does not fit the "
        "tracking model is not localized (the filter goes on with the odometry and the fused "
        "coarse priors) instead of running the first model in a small region",
    )
    ap.add_argument(
        "--mid-dense",
        type=int,
        nargs="*",
        metavar="I",
        default=None,
        help="closed loop with --mid-run-dir: the mid-range models (all, or those of the given "
        "0-based indices into --mid-run-dir) search their region densely and refine the best "
        "candidates (as the lost-track search) instead of the LM from the tile centre; "
        "ambiguous fixes are skipped; their κ is calibrated the same way",
    )
    ap.add_argument(
        "--max-ambiguity",
        type=float,
        default=0.8,
        help="closed loop: a dense fix (lost-track search, --mid-dense) whose refined ambiguity "
        "ratio (best against the best other minimum) is above this is not used (default 0.8)",
    )
    ap.add_argument(
        "--track-fit-fraction",
        type=float,
        default=1.0,
        help="closed loop: the --track-run-dir model takes a frame while the 3σ region is "
        "within this fraction of its trained ranges (default 1)",
    )
    ap.add_argument(
        "--border-fraction",
        type=float,
        default=None,
        help="closed loop: a tracking fix at this fraction of its search region (lon or lat) "
        "or beyond is skipped as 'at_border' (default: no such rule)",
    )
    ap.add_argument(
        "--region-sigma-cap",
        type=float,
        default=None,
        help="closed loop: a tracking fix's σ per DoF at most this multiple of a guess uniform "
        "over its search region (half-size/√3; default: no cap)",
    )
    ap.add_argument(
        "--odometry-error-sigma",
        type=float,
        nargs=2,
        metavar=("SCALE", "DEG_S"),
        default=None,
        help="closed loop: estimate the odometry's speed-scale error and yaw-rate bias as two "
        "more filter states, with these prior standard deviations (a fraction, deg/s; "
        "default: no such states, the odometry's errors white only)",
    )
    ap.add_argument(
        "--odometry-error-frames",
        type=float,
        nargs=2,
        metavar=("SCALE", "YAW_RATE"),
        default=None,
        help="closed loop, with --odometry-error-sigma: the two states' correlation times in "
        "frames (Gauss-Markov; default 3000 each: constant over a drive)",
    )
    ap.add_argument(
        "--fuse-coarse-prior",
        action="store_true",
        help="closed loop: fuse every frame's coarse prior (the benchmark's tile centre, uniform "
        "over the model's search ranges) into the filter; a lost track is re-acquired from the "
        "fused state once its 3σ region fits the model's ranges",
    )
    ap.add_argument("--warmup", type=int, default=10, help="closed loop: frames not in the table")
    ap.add_argument(
        "--odometry-noise",
        action="store_true",
        help="closed loop: add OdometryNoise (synthetic world defaults) to the read odometry",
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
        from hiacc_jax import checkpoints

        rec = checkpoints.read_run_config(run_dir)
        which = _recorded_checkpoint(rec)
        loc = Localizer.from_checkpoint(run_dir, which)
        sizes = _run_sizes(rec)
        if sizes["preset"] is None:
            raise SystemExit(f"--run-dir {run_dir}: its config.json has no data.preset")
        what = f"run {run_dir} ({loc.checkpoint})"
    if args.levels and not args.raw_rgb:
        raise SystemExit("--levels is for --raw-rgb (a network's levels are part of its config)")
    if args.n_iters is not None and not args.raw_rgb:
        cfg = dataclasses.replace(loc.config, lm=loc.config.lm.replace(n_iters=args.n_iters))
        loc = dataclasses.replace(loc, config=cfg)
    if args.sat_side:
        sizes["sat_side_px"] = args.sat_side
    if args.grd_hw:
        sizes["grd_hw"] = tuple(args.grd_hw)
    return loc, sizes, run_dir, what


def _run_sizes(rec: dict) -> dict:
    """The data sizes of a training run's recorded config (``checkpoints.read_run_config``):
    ``{"sat_side_px", "grd_hw", "preset", "root"}`` (root None when not recorded)."""
    data = rec["data"]
    return {
        "sat_side_px": int(data["sat_side_px"]),
        "grd_hw": tuple(data["grd_hw"]),
        "preset": data.get("preset"),
        "root": data.get("root") or None,
    }


def load_track_model(run_dir, sizes: dict, what: str, option: str = "--track-run-dir",
                     role: str = "tracking frames"):  # fmt: skip
    """``(Localizer, description)`` of ``--track-run-dir`` (or ``option``, e.g. a
    ``--mid-run-dir`` run, described as ``role``): the checkpoint the run recorded for its
    evaluation (:func:`_recorded_checkpoint`); a SystemExit naming both when its tile or ground
    size differs from the first model's (``sizes``)."""
    from hiacc_jax import checkpoints
    from hiacc_jax.inference import Localizer

    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise SystemExit(f"{option} {run_dir}: no such directory")
    rec = checkpoints.read_run_config(run_dir)
    if rec is None:
        raise SystemExit(f"{option} {run_dir}: no {checkpoints.CONFIG_FILE} (not a run)")
    got_sizes = _run_sizes(rec)
    got = (got_sizes["sat_side_px"], got_sizes["grd_hw"])
    want = (int(sizes["sat_side_px"]), tuple(sizes["grd_hw"]))
    if got != want:
        raise SystemExit(
            f"{option} {run_dir}: satellite side / ground size {got} differ from the "
            f"first model's {want}; the two models must take the same tiles and images"
        )
    which = _recorded_checkpoint(rec)
    loc = Localizer.from_checkpoint(run_dir, which)
    lm = loc.config.lm
    region = (f"lon ±{lm.shift_range_lon_m:g} m, lat ±{lm.shift_range_lat_m:g} m, "
              f"heading ±{lm.rotation_range_deg:g}°")
    return loc, f"{what}; {role}: run {run_dir} ({loc.checkpoint}, trained {region})"


def _recorded_checkpoint(rec: dict | None) -> str:
    """The checkpoint a run recorded for its evaluation (``eval.checkpoint``: ``best`` or
    ``latest``; ``best`` when the record has none, as runs before the field did): the one its own
    evaluation reported, so the tracker uses the model whose numbers the run printed (the cpu
    demo records ``latest``, and so do the beyond variants evaluated by the dense search: their
    validation, by the LM from the tile centre, does not rank those checkpoints)."""
    default = configs.EvalConfig().checkpoint
    which = ((rec or {}).get("eval") or {}).get("checkpoint", default)
    if which not in configs.EVAL_CHECKPOINTS:
        raise SystemExit(f"the run's config.json names eval.checkpoint={which!r}; "
                         f"expected one of {configs.EVAL_CHECKPOINTS}")
    return which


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
    if args.track_run_dir and not args.closed_loop:
        raise SystemExit("--track-run-dir is for --closed-loop")
    if args.mid_run_dir and not args.track_run_dir:
        raise SystemExit("--mid-run-dir is for a --track-run-dir model (it sits between the two)")
    if args.odometry_error_frames is not None and args.odometry_error_sigma is None:
        raise SystemExit("--odometry-error-frames is for --odometry-error-sigma (the states it "
                         "sets the correlation times of)")  # fmt: skip
    if args.mid_dense is not None:
        if not args.mid_run_dir:
            raise SystemExit("--mid-dense is for --mid-run-dir models")
        bad = sorted(i for i in args.mid_dense if not 0 <= i < len(args.mid_run_dir))
        if bad:
            raise SystemExit(f"--mid-dense {bad}: not an index into the "
                             f"{len(args.mid_run_dir)} --mid-run-dir models")  # fmt: skip
    if args.no_full_model_tracking and not args.track_run_dir:
        raise SystemExit("--no-full-model-tracking is for a --track-run-dir model")
    if args.track_covariance_scale is not None and not args.track_run_dir:
        raise SystemExit("--track-covariance-scale is for a --track-run-dir model")
    if args.calibrate_closed_loop and not (args.closed_loop and args.track_run_dir
                                           and args.calibrate_on):  # fmt: skip
        raise SystemExit("--calibrate-closed-loop needs --closed-loop, --track-run-dir and "
                         "--calibrate-on")  # fmt: skip
    if (args.per_dof_correlation or args.closed_loop_kappa or args.fix_response
            or args.fix_bias) and not args.calibrate_closed_loop:  # fmt: skip
        raise SystemExit("--per-dof-correlation, --closed-loop-kappa, --fix-response and "
                         "--fix-bias are for --calibrate-closed-loop")  # fmt: skip
    if args.fix_bias and (args.per_dof_correlation or args.closed_loop_kappa):
        raise SystemExit("--fix-bias replaces --per-dof-correlation and --closed-loop-kappa "
                         "(it fits the tracking model's κ per DoF itself)")  # fmt: skip
    args.per_dof_correlation = args.per_dof_correlation or args.closed_loop_kappa
    if args.coverage_passes < 0 or (args.coverage_passes and not args.calibrate_closed_loop):
        raise SystemExit("--coverage-passes must be >= 0 and is for --calibrate-closed-loop")
    if args.coverage_scale != "kappa" and not args.coverage_passes:
        raise SystemExit("--coverage-scale is for --coverage-passes N (N >= 1)")
    if args.calibrate_closed_loop and args.track_covariance_scale is not None:
        raise SystemExit("--calibrate-closed-loop replaces --track-covariance-scale")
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

    kappa, calib, calibrate, cal_list, cal_estimates = 1.0, None, None, None, None
    if args.calibrate_root and not args.calibrate_on:
        raise SystemExit("--calibrate-root is for --calibrate-on")
    cal_root = root
    if args.covariance_scale is not None:
        kappa = float(args.covariance_scale)
    elif args.calibrate_on:
        cal_list = calibration_split(args.calibrate_on, run_dir)
        fits, cal_estimates = {}, {}
        if args.calibrate_root and not Path(args.calibrate_root).is_dir():
            raise SystemExit(f"--calibrate-root {args.calibrate_root}: no such directory")
        cal_root = Path(args.calibrate_root) if args.calibrate_root else root

        def calibrate(model, name, model_options=None):
            """``(κ, τ)`` of ``model`` fitted on the calibration list at the model's own region
            (localized with ``model_options``, default ``options``): the single-frame covariance
            scale and its errors' correlation time (frames)."""
            if name in fits:
                return fits[name]["kappa"], fits[name]["correlation_time"]
            _, cal_inputs = sq.open_split(cal_root, cal_list, model, sizes)
            opts = options if model_options is None else model_options
            k, fit, cal_estimates[name] = sq.calibrate_covariance(
                model, cal_inputs, args.batch_size, opts, progress, return_estimates=True)
            fits[name] = {"split": str(cal_list), **fit}
            print(
                f"calibrated covariance scale κ = {k:.4g} ({name}) on {cal_list} ({fit['n']} "
                f"frames; coverage before {fit['coverage_before']:.3f}; error correlation "
                f"time τ = {fit['correlation_time']:.3g} frames)",
                flush=True,
            )
            return k, fit["correlation_time"]

        kappa, _ = calibrate(loc, "model")
        calib = fits["model"]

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
    if args.closed_loop:
        return run_closed_loop(args, argv, loc, sizes, what, root, synthetic, ds, inputs,
                               by_drive, kcfg, options, kappa, out, t0, calibrate,
                               cal_list, cal_estimates, cal_root)  # fmt: skip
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
    record = {
        "summaries": rows,
        "coverage": coverage,
        "calibration": calib,
        "per_drive": sq.per_drive_record(drives),
        "kalman": kcfg.__dict__,
        "figures": figures,
    }
    _write_results(out, "sequence", text, record, argv, what, root, synthetic, args.split, t0)
    return {
        "summaries": rows,
        "coverage": coverage,
        "drives": drives,
        "figures": figures,
        "out_dir": out,
        "synthetic": synthetic,
        "calibration": calib,
    }


#: ``--coverage-scale``: the parts of the calibration drives' errors whose factors a coverage
#: pass measures (:func:`hiacc_jax.sequence.tracking.coverage_scale`), as (the whole pose's, the
#: position's or the longitudinal; the lateral; the heading), None where the first one serves.
COVERAGE_SCALE_PARTS = {"kappa": ("pose", None, None), "filter": ("pose", None, None),
                        "position-heading": ("position", None, "heading"),
                        "lon-lat-heading": ("lon", "lat", "heading")}  # fmt: skip


def run_closed_loop(args, argv, loc, sizes, what, root, synthetic, ds, inputs, by_drive, kcfg,
                    options, kappa, out, t0, calibrate=None, cal_list=None,
                    cal_estimates=None, cal_root=None) -> dict:  # fmt: skip
    """``--closed-loop``: every selected drive tracked (:func:`hiacc_jax.sequence.tracking.track`)
    over its listed frames, next to dead reckoning from the true first pose and the open-loop
    fusion of the same frames; table, plots and a per-frame JSON in ``out``. ``cal_estimates``:
    ``{name: estimates}`` of ``calibrate``'s localizations of ``cal_list`` (the first model's is
    reused by the closed-loop calibration pass); ``cal_root``: their data root (default
    ``root``)."""
    from hiacc_jax import sequence as sq
    from hiacc_jax.sequence import figures
    from hiacc_jax.sequence import tracking as tr

    levels = {}
    if args.region_levels_m:
        levels["shift_levels_m"] = tuple(args.region_levels_m)
    if args.region_levels_deg:
        levels["rotation_levels_deg"] = tuple(args.region_levels_deg)
    # Every frame's fix goes into the filter, and consecutive frames' errors are correlated (the
    # same scene, the same wrong minimum), so a calibrated κ is scaled by the errors' correlation
    # time τ on the calibration list (a filter treating them as independent would understate its
    # variance by about τ); a κ given on the command line is used as it is.
    tau = {"model": 1.0, "tracking model": 1.0}
    coverage_scales, response, fix_bias = [], None, None
    kcfg_given = kcfg

    def kappa_times_tau(model, name, model_options=None):
        k, t = calibrate(model, name, model_options)
        tau[name] = t if math.isfinite(t) else 1.0
        return k * tau[name]

    kappa_fixes = kappa if calibrate is None else kappa_times_tau(loc, "model")
    track_loc, track_kappa, mid_locs, mid_kappa = None, None, (), None
    if args.track_run_dir:
        track_loc, what = load_track_model(args.track_run_dir, sizes, what)
        if args.track_covariance_scale is not None:
            track_kappa = float(args.track_covariance_scale)
        elif calibrate is not None:  # the tracking model's own κ, on its own (smaller) region
            track_kappa = kappa_times_tau(track_loc, "tracking model")
    for i, run_dir in enumerate(args.mid_run_dir or ()):
        m, what = load_track_model(run_dir, sizes, what, "--mid-run-dir", f"mid-range model {i}")
        mid_locs += (m,)
    # which mid-range models search densely (--mid-dense: all without indices)
    mid_dense = tuple(args.mid_dense is not None and (not args.mid_dense or i in args.mid_dense)
                      for i in range(len(mid_locs)))  # fmt: skip
    if mid_locs and calibrate is not None:  # each one's κ·τ at its own region
        mid_kappa = tuple(
            kappa_times_tau(m, f"mid-range model {i}",
                            tr.dense_search_options(m, options) if mid_dense[i] else None)
            for i, m in enumerate(mid_locs))  # fmt: skip
    odo_sigma = None if args.odometry_error_sigma is None else tuple(args.odometry_error_sigma)
    try:
        tcfg = tr.TrackerConfig(n_sigma=args.n_sigma, lost_after=args.lost_after,
                                kappa=kappa_fixes,
                                confirm_fixes=args.confirm_fixes, track_kappa=track_kappa,
                                track_fit_fraction=args.track_fit_fraction,
                                full_model_tracking=not args.no_full_model_tracking,
                                mid_dense=mid_dense if mid_dense else False,
                                max_ambiguity=args.max_ambiguity,
                                mid_kappa=mid_kappa, border_fraction=args.border_fraction,
                                region_sigma_cap=args.region_sigma_cap,
                                odometry_error_sigma=odo_sigma,
                                odometry_error_frames=None if odo_sigma is None
                                else tuple(args.odometry_error_frames or ODOMETRY_ERROR_FRAMES),
                                **levels)  # fmt: skip
        if mid_locs:  # the ranges must nest: refused before any drive is tracked
            tr.check_cascade(loc, mid_locs, track_loc)
    except ValueError as e:
        raise SystemExit(str(e)) from None
    models = _Models(loc, track_loc, mid_locs)
    if args.calibrate_closed_loop:
        # the tracking model's fixes in closed loop (tiles around the prediction) are far more
        # correlated from frame to frame than at the calibration list's random priors: track the
        # calibration drives once, and scale its single-frame κ by their correlation time
        cal_root = root if cal_root is None else cal_root
        cal_ds, cal_inputs = sq.open_split(cal_root, cal_list, loc, sizes)
        cal_drives = sq.items_by_drive(cal_ds)
        # the first model's estimates of the calibration list (same inputs, same options) are
        # the ones its κ was fitted on: the open-loop fusion of the pass reuses them
        first = (cal_estimates or {}).get("model")
        cal_split = _Split(cal_root, cal_ds, cal_inputs, cal_drives)
        cal_tracked = list(_track_drives(args, cal_split, models, kcfg, tcfg, options, kappa,
                                         sizes, estimates=first))  # fmt: skip
        tracked = [(d.result, d.truth) for d in cal_tracked]
        fused_cal = [d.fused for d in cal_tracked]
        if args.fix_response:
            # the fixes' response to the truth's offset from the tile centre; undone, and the
            # calibration drives tracked again with it before their κ and τ are measured
            alpha = tr.track_fix_response(tracked)
            response = [float(v) for v in np.where(np.isfinite(alpha), alpha, 1.0)]
            tcfg = dataclasses.replace(tcfg, track_response=tuple(response))
            print(f"closed-loop fix response α on {cal_list}: {_fmt_scale(response, '.3g')}",
                  flush=True)  # fmt: skip
            tracked = [(d.result, d.truth) for d in _track_drives(
                args, cal_split, models, kcfg, tcfg, options, kappa, sizes,
                fused=fused_cal)]  # fmt: skip
        tau_cl, n_fix = tr.track_fix_correlation_time(tracked, track_kappa,
                                                      per_dof=args.per_dof_correlation)  # fmt: skip
        if n_fix < 20:
            raise SystemExit(f"--calibrate-closed-loop: only {n_fix} tracking-model fixes on "
                             f"{cal_list}; need >= 20")  # fmt: skip
        kappa_single = calibrate(track_loc, "tracking model")[0]  # its fit, already made
        if args.fix_bias:
            # a slow bias state per DoF and the faster rest as the fixes' own noise
            sig, frm, kw = tr.track_fix_bias(tracked, track_kappa)
            fix_bias = {"sigma": [float(v) for v in np.where(np.isfinite(sig), sig, 0.0)],
                        "frames": [float(v) for v in np.where(np.isfinite(frm), frm, 1.0)],
                        "kappa_white": [float(v) for v in np.where(np.isfinite(kw), kw,
                                                                   kappa_single)]}  # fmt: skip
            track_kappa = tuple(fix_bias["kappa_white"])
            tau["tracking model"] = fix_bias["frames"]
            tcfg = dataclasses.replace(tcfg, track_kappa=track_kappa,
                                       track_bias_sigma=tuple(fix_bias["sigma"]),
                                       track_bias_frames=tuple(fix_bias["frames"]))  # fmt: skip
            print(f"closed-loop fix bias on {cal_list} ({n_fix} tracking-model fixes; lon, lat, "
                  f"heading): σ {_fmt_scale(fix_bias['sigma'], '.3g')} (m, m, deg), "
                  f"{_fmt_scale(fix_bias['frames'], '.3g')} frames; the rest κ "
                  f"{_fmt_scale(track_kappa, '.4g')}", flush=True)  # fmt: skip
        else:
            track_kappa = _kappa_times_closed_loop_tau(args, tracked, track_kappa, kappa_single,
                                                       tau, tau_cl, n_fix, cal_list)  # fmt: skip
            tcfg = dataclasses.replace(tcfg, track_kappa=track_kappa)
        # the filter's own consistency on the calibration drives: its fixes' κ·τ ignores how the
        # closed loop feeds a fix's error back into the next tile (measured on the development
        # drive: 95 % coverage 0.67 with κ per DoF from the closed-loop fixes, 1.00 with the
        # single-frame κ); track them
        # with the κ so far, and scale it by the factor that puts 95 % of the filter's errors
        # inside its 95 % ellipsoid there
        for i in range(args.coverage_passes):
            tracked = [(d.result, d.truth) for d in _track_drives(
                args, cal_split, models, kcfg, tcfg, options, kappa, sizes,
                fused=fused_cal)]  # fmt: skip
            cov_cal = [tr.coverage_95(r.x, r.P, t, args.warmup) for r, t in tracked]
            q, q_lat, q_hd = (None if p is None else tr.coverage_scale(tracked, args.warmup, p)
                              for p in COVERAGE_SCALE_PARTS[args.coverage_scale])  # fmt: skip
            q_lat = q if q_lat is None else q_lat
            q_hd = q if q_hd is None else q_hd
            if not all(math.isfinite(v) and v > 0 for v in (q, q_lat, q_hd)):
                raise SystemExit(f"--coverage-passes: no usable filter errors on {cal_list}")
            if args.coverage_scale != "kappa":
                kcfg, tcfg = tr.scale_filter_noise(kcfg, tcfg, q, q_hd, q_lat)
                track_kappa = tcfg.track_kappa
                by = {"position-heading": f"position {q:.3g}, heading {q_hd:.3g}",
                      "lon-lat-heading": f"lon {q:.3g}, lat {q_lat:.3g}, heading {q_hd:.3g}",
                      }.get(args.coverage_scale, f"{q:.3g} (σ by {math.sqrt(q):.3g})")  # fmt: skip
                what_scaled = (f"the filter's noise scaled by {by}: "
                               f"odometry σ {kcfg.sigma_velocity_mps:.3g} m/s, "
                               f"{math.degrees(kcfg.sigma_yaw_rate_radps):.3g} deg/s, "
                               f"tracking model κ")  # fmt: skip
            else:
                track_kappa = tr.scale_kappa(track_kappa, q)
                tcfg = dataclasses.replace(tcfg, track_kappa=track_kappa)
                what_scaled = f"κ scaled by {q:.3g}: tracking model κ"
            coverage_scales.append({"coverage_before": cov_cal, "scale": q,
                                    "scale_lat": q_lat, "scale_heading": q_hd,
                                    "scaled": args.coverage_scale})  # fmt: skip
            print(f"coverage pass {i + 1} on {cal_list}: 95 % coverage "
                  f"{', '.join(f'{c:.2f}' for c in cov_cal)} -> {what_scaled} = "
                  f"{_fmt_scale(track_kappa, '.4g')}", flush=True)  # fmt: skip
    # "coarse priors + odometry": the same filter fed every frame's coarse prior (ungated) and
    # no fix at all, what the closed loop's fixes must beat (on the synthetic benchmark the
    # priors' errors are independent from frame to frame, so they average down)
    errors = {"dead reckoning": [], "coarse priors + odometry": [], "open-loop fusion": [],
              "closed-loop tracking": []}  # fmt: skip
    # the baselines (open-loop fusion, coarse priors + odometry) keep the given process noise
    # when a coverage pass scaled the closed loop's
    prior_cfg = dataclasses.replace(kcfg_given, gate_chi2=None, reinit_after=None)
    ranges = _prior_ranges(loc)
    per_drive, fig_paths, cover, cover_pos = [], [], [], []
    out.mkdir(parents=True, exist_ok=True)
    for (day, drive, frames, t_s, truth, odo, maps, map_kind, cutter, fd, res) in (
            _track_drives(args, _Split(root, ds, inputs, by_drive), models, kcfg, tcfg, options,
                          kappa, sizes, open_kcfg=kcfg_given)):  # fmt: skip
        dead = sq.dead_reckoning(odo, truth[0])
        # the correction the odometry needed against the true motion: what the odometry-error
        # states should find
        odo_needed = [v if math.isfinite(v) else None
                      for v in tr.odometry_correction_from_truth(truth, odo)]  # fmt: skip
        R_priors = np.stack([sq.uniform_prior_covariance(p[2], *ranges) for p in fd.prior])
        priors_only = sq.run_filter(fd.prior, R_priors, odo, fd.prior[0], R_priors[0],
                                    prior_cfg).x  # fmt: skip
        e_po = sq.errors_in_camera_frame(priors_only, truth)
        e_cl = sq.errors_in_camera_frame(res.x, truth)
        e_dr = sq.errors_in_camera_frame(dead, truth)
        # the open-loop track in this drive's frame (its own origin: the first listed frame too)
        e_ol = sq.errors_in_camera_frame(fd.fused, fd.truth)
        errors["dead reckoning"].append(e_dr)
        errors["coarse priors + odometry"].append(e_po)
        errors["open-loop fusion"].append(e_ol)
        errors["closed-loop tracking"].append(e_cl)
        cover.append(tr.coverage_95(res.x, res.P, truth, args.warmup))
        cover_pos.append(tr.coverage_95(res.x, res.P, truth, args.warmup, position_only=True))
        # how far from 0.95 a consistent filter's coverage spreads over a drive with errors this
        # correlated (the errors' own correlation time, an AR(1) summary)
        tau_err = tr.error_correlation_frames(res.x, res.P, truth, args.warmup)
        n_cov = len(truth) - args.warmup
        usable = np.isfinite(tau_err) and n_cov > 0
        cover_range = (tr.consistent_coverage_range(tau_err, n_cov)
                       if usable else (math.nan, math.nan))  # fmt: skip
        # and how often such a filter would put this drive in issue 14's band (90–98 %)
        in_band = tr.consistent_in_band_probability(tau_err, n_cov)[0] if usable else math.nan
        sig = tr.filter_sigmas(res.P, truth)
        t_rel = t_s - t_s[0]
        fig_paths.append(str(figures.plot_track_errors(
            drive, t_rel, {"closed loop": e_cl, "open-loop fusion": e_ol, "dead reckoning": e_dr},
            sig, out / f"tracking_errors_{drive}.png", args.warmup)))  # fmt: skip
        lo, hi = truth[:, :2].min(0) - 30, truth[:, :2].max(0) + 30
        side = float(max(hi - lo))
        ctr = 0.5 * (lo + hi)
        map_img = None
        if map_kind == "orthophoto":
            from hiacc_jax.data.satellite_tiles import cut_aligned_tile

            k_ = tr.MERCATOR_TO_GROUND_AT_BENCHMARK
            n_px = int(side / 0.5)
            img, _ = cut_aligned_tile(
                maps, cutter.origin_mercator_m[0] + ctr[0] / k_,
                cutter.origin_mercator_m[1] + ctr[1] / k_, 0.0, n_px, 0.5 / k_)  # fmt: skip
            map_img = img
        extent = (ctr[0] - side / 2, ctr[0] + side / 2, ctr[1] - side / 2, ctr[1] + side / 2)
        fig_paths.append(str(figures.plot_track_map(
            drive, map_img, extent, {"truth": truth, "dead reckoning": dead,
                                     "open-loop fusion": fd.fused, "closed loop": res.x},
            out / f"tracking_map_{drive}.png")))  # fmt: skip
        lost_runs = _lost_runs(res)
        per_drive.append({
            "day": day, "drive": drive, "frames": frames, "map": map_kind,
            "t_s": t_rel.tolist(), "truth": truth.tolist(), "closed_loop": res.x.tolist(),
            "closed_loop_sigma": {k: v.tolist() for k, v in sig.items()},
            "prediction": res.x_pred.tolist(), "search_centre": res.search_centre.tolist(),
            "measurement": res.z.tolist(),
            "d2": res.d2.tolist(), "accepted": res.accepted.tolist(),
            "refined_ambiguity": np.where(np.isfinite(res.ambiguity), res.ambiguity,
                                          None).tolist(),  # fmt: skip
            "reinit": res.reinit.tolist(), "dense": res.dense.tolist(),
            "prior_fused": res.prior_fused.tolist(), "reacquired": res.reacquired.tolist(),
            "on_track_model": res.on_track_model.tolist(),
            "fix_bias_lon_lat_heading": np.where(np.isfinite(res.bias), res.bias,
                                                 None).tolist(),  # fmt: skip
            "ranges_lon_lat_heading": res.ranges.tolist(), "flags": res.flags,
            "dead_reckoning": dead.tolist(), "open_loop": fd.fused.tolist(),
            "priors_and_odometry": priors_only.tolist(),
            "errors": {n: sq.errors_record(e) for n, e in
                       (("closed_loop", e_cl), ("open_loop", e_ol), ("dead_reckoning", e_dr),
                        ("priors_and_odometry", e_po))},
            "coverage_95": cover[-1], "coverage_95_position": cover_pos[-1],
            "error_correlation_frames": tau_err,
            "coverage_95_consistent_10_90": list(cover_range),
            "coverage_95_consistent_in_band_90_98": in_band,
            "error_over_sigma_q50_q95": tr.error_over_sigma(e_cl, sig, args.warmup),
            "lost_runs_frames": lost_runs,
            "first_fix_frame": _first_fix(res), "mid_model": res.mid_model.tolist(),
            "odometry_correction_scale_yaw_rate_deg_s": np.where(
                np.isfinite(res.odometry_correction), res.odometry_correction, None).tolist(),
            "odometry_correction_needed": odo_needed,
        })  # fmt: skip
    rows = tr.error_rows(errors, args.warmup)
    text = [
        f"closed loop: model {what}; data {root} split {args.split}, {len(per_drive)} drive(s), "
        f"{sum(len(d['frames']) for d in per_drive)} frames; κ = {kappa:.4g} (open loop), "
        f"{tcfg.kappa:.4g} (closed loop: κ·τ, τ = {tau['model']:.3g})"
        + ("" if track_kappa is None else f", tracking model {_fmt_scale(track_kappa, '.4g')} "
           f"(τ = {_fmt_scale(tau['tracking model'], '.3g')})")
        + "".join(f", mid-range model {i} {_fmt_scale(k, '.4g')} "
                  f"(τ = {tau[f'mid-range model {i}']:.3g}"
                  f"{'; dense search' if mid_dense[i] else ''})"
                  for i, k in enumerate(mid_kappa or ()))  # fmt: skip
        + "; odometry noise "
        f"{'on' if args.odometry_noise else 'as read'}; coarse priors "
        f"{'fused' if args.fuse_coarse_prior else 'centre the lost-track search only'}",
        tr.format_error_rows(rows, args.warmup),
        _per_drive_lines(per_drive, errors, args.warmup),
        "closed-loop 95 % ellipsoid coverage per drive: " + ", ".join(f"{c:.2f}" for c in cover)
        + "; position only (95 % ellipse): " + ", ".join(f"{c:.2f}" for c in cover_pos),
        _coverage_context(per_drive, args.warmup),
        _error_over_sigma_line(per_drive),
        "dense searches per drive: " + ", ".join(str(sum(d["dense"])) for d in per_drive)
        + "; first accepted fix (frame) per drive: "
        + ", ".join("none" if d["first_fix_frame"] is None else str(d["first_fix_frame"])
                    for d in per_drive)  # fmt: skip
        + "; longest stretch without an accepted fix after it (frames) per drive: "
        + ", ".join(str(max(d["lost_runs_frames"], default=0)) for d in per_drive),
        *([] if tcfg.odometry_error_sigma is None else [_odometry_line(per_drive)]),
        f"figures: {', '.join(fig_paths)}",
    ]
    record = {
        "warmup_frames": args.warmup, "table": rows, "coverage_95": cover,
        "coverage_95_position": cover_pos,
        "tracker": dataclasses.asdict(tcfg), "kalman": kcfg.__dict__,
        "kalman_baselines": kcfg_given.__dict__,
        "kappa_open_loop": kappa, "correlation_time": tau, "coverage_scales": coverage_scales,
        "fix_response": response, "fix_bias": fix_bias,
        "odometry_noise": args.odometry_noise, "fuse_coarse_prior": args.fuse_coarse_prior,
        "per_drive": per_drive, "figures": fig_paths,
    }  # fmt: skip
    _write_results(out, "tracking", text, record, argv, what, root, synthetic, args.split, t0)
    return {"table": rows, "coverage": cover, "per_drive": per_drive, "figures": fig_paths,
            "out_dir": out, "synthetic": synthetic}  # fmt: skip


def _kappa_times_closed_loop_tau(args, tracked, track_kappa, kappa_single, tau, tau_cl, n_fix,
                                 cal_list):  # fmt: skip
    """The tracking model's κ from its closed-loop fixes on the calibration drives: the
    single-frame κ (or with ``--closed-loop-kappa`` one per DoF from the fixes) times their
    correlation time ``tau_cl`` (per DoF with ``--per-dof-correlation``); records τ in
    ``tau``."""
    from hiacc_jax.sequence import tracking as tr

    kappa_1 = kappa_single
    if args.closed_loop_kappa:  # κ per DoF from the same closed-loop fixes
        k_cl = tr.track_fix_variance_scale(tracked, track_kappa)
        kappa_1 = np.where(np.isfinite(k_cl), k_cl, kappa_single)
        print(f"closed-loop κ per DoF on {cal_list}: "
              f"{_fmt_scale(kappa_1, '.4g')} (single-frame κ {kappa_single:.4g})",
              flush=True)  # fmt: skip
    if args.per_dof_correlation:
        # per DoF (lon, lat, heading); an inactive or error-free DoF: independent (1)
        tau_cl = np.where(np.isfinite(tau_cl), np.maximum(tau_cl, 1.0), 1.0)
        track_kappa = tuple(float(v) for v in kappa_1 * tau_cl)
        tau["tracking model"] = [float(v) for v in tau_cl]
    elif math.isfinite(tau_cl):
        tau_cl = max(tau_cl, tau["tracking model"])
        track_kappa = kappa_1 * tau_cl
        tau["tracking model"] = tau_cl
    print(f"closed-loop calibration on {cal_list}: {n_fix} tracking-model fixes, correlation "
          f"time τ = {_fmt_scale(tau_cl, '.3g')} frames -> tracking model κ = "
          f"{_fmt_scale(track_kappa, '.4g')}", flush=True)  # fmt: skip
    return track_kappa


def _prior_ranges(loc) -> tuple[float, float, float]:
    """(lon m, lat m, heading deg): the model's search ranges, over which the benchmark's tile
    priors are uniform (their covariance: ``sequence.uniform_prior_covariance``)."""
    from hiacc_jax.pose import PoseScale

    scale = PoseScale.of(loc.config.lm)
    return (scale.lon_m, scale.lat_m, scale.heading_deg)


class _TrackedDrive(NamedTuple):
    """One drive tracked in closed loop by :func:`_track_drives`."""

    day: str
    drive: str
    frames: list
    t_s: object  # (F,) timestamps, s
    truth: object  # (F, 3) world camera poses
    odometry: object
    maps: object  # the TileCutter's maps
    map_kind: str
    cutter: object
    fused: object  # the open-loop DriveResult (its priors: the coarse priors)
    result: object  # the TrackResult


class _Split(NamedTuple):
    """A split's drives as :func:`_track_drives` reads them."""

    root: object  # the dataset root
    ds: object  # the split's dataset
    inputs: object  # its model inputs
    by_drive: dict  # (day, drive) -> the dataset's indices, in frame order


class _Models(NamedTuple):
    """The models of the closed loop (:func:`hiacc_jax.sequence.tracking.track`'s ``loc``,
    ``track_loc`` and ``mid_locs``)."""

    first: object  # the full-range model: the open-loop fixes and the dense searches
    track: object  # the tracking model (None: the first model)
    mid: tuple  # the mid-range models, smallest range first


def _track_drives(args, split: _Split, models: _Models, kcfg, tcfg, options, kappa, sizes,
                  fused=None, estimates=None, open_kcfg=None):  # fmt: skip
    """Each drive of ``split`` tracked in closed loop: yields a :class:`_TrackedDrive`.
    ``fused``: the open-loop :class:`~hiacc_jax.sequence.DriveResult` of these drives from an
    earlier call (the same model and κ; their coarse priors are what the tracker needs), else
    they are fused here (with ``open_kcfg``, default ``kcfg``), from ``estimates``
    (``localize_and_fuse``'s) when given, else localized first."""
    from hiacc_jax import sequence as sq
    from hiacc_jax.data.kitti_layout import OXTS_FIELDS
    from hiacc_jax.data.synthetic.world import OdometryNoise
    from hiacc_jax.sequence import tracking as tr

    root, ds, inputs, by_drive = split
    loc = models.first
    if fused is None:
        fused, _ = sq.localize_and_fuse(root, ds, inputs, by_drive, loc, open_kcfg or kcfg,
                                        options, batch_size=args.batch_size, kappa=kappa,
                                        progress=not args.quiet,
                                        estimates=estimates)  # fmt: skip
    ranges = _prior_ranges(loc)
    i_lat, i_lon = OXTS_FIELDS.index("lat"), OXTS_FIELDS.index("lon")
    for n_drive, ((day, drive), idx) in enumerate(by_drive.items()):
        frames = [ds.entries[i].rel_path.split("/")[2][:-4] for i in idx]
        names, oxts, t_s = sq.read_drive(root, day, drive, frames)
        origin = (float(oxts[0, i_lat]), float(oxts[0, i_lon]))
        truth = sq.camera_pose_from_oxts(oxts, origin)
        odo = sq.odometry_from_oxts(oxts, t_s)
        if args.odometry_noise:
            odo = tr.noisy_odometry(odo, OdometryNoise(), seed=1000 + n_drive)
        maps, map_kind = tr.drive_maps(root, day, drive, frames, oxts)
        cutter = tr.TileCutter(maps, origin, sizes["sat_side_px"])
        fd = next(d for d in fused if d.drive == drive and d.day == day)
        if len(fd.prior) != len(idx):
            raise AssertionError(f"{drive}: {len(fd.prior)} fused priors for {len(idx)} frames")
        # the frames' tile priors (the benchmark's coarse priors) as the open-loop fusion mapped
        # them, same origin (the drive's first listed frame): frame 0's is the start, and a lost
        # track searches around each frame's own, not around the drifted prediction
        x0 = fd.prior[0]
        P0 = sq.uniform_prior_covariance(x0[2], *ranges)
        prior_cov = None
        if args.fuse_coarse_prior:
            def prior_cov(k, p=fd.prior, r=ranges):
                return sq.uniform_prior_covariance(p[k][2], *r)

        def ground(k, idx=idx):
            it = inputs.item(int(idx[k]))
            return it["grd"], it["K"]

        res = tr.track(loc, ground, cutter, odo, x0, P0, kcfg, tcfg, options,
                       progress=not args.quiet,
                       coarse_prior=lambda k, p=fd.prior: p[k], track_loc=models.track,
                       coarse_prior_cov=prior_cov, mid_locs=models.mid)  # fmt: skip
        yield _TrackedDrive(day, drive, frames, t_s, truth, odo, maps, map_kind, cutter, fd, res)


def _write_results(out, stem, text, record, argv, what, root, synthetic, split, t0) -> None:
    """Print the report ``text`` (lines; the synthetic notice added on the synthetic world), write
    ``<stem>_report.txt`` and ``<stem>_results.json`` (the command, model, data and split first,
    then ``record``, then the wall time; strict JSON: a NaN or inf is written as null) and the
    closing line."""
    if synthetic:
        text = [*text, cli.SYNTHETIC_NOTICE.format(root=root)]
    report = "\n".join(text)
    print(report, flush=True)
    record = {
        "command": cli.command_line("experiments.sequence", argv),
        "model": what,
        "data_root": str(root),
        "synthetic": synthetic,
        "split": split,
        **record,
        "wall_s": round(time.perf_counter() - t0, 1),
    }
    # strict JSON (a NaN or inf as null), each file written whole or not at all
    write_results_json(out / f"{stem}_results.json", record)
    atomic_write_text(out / f"{stem}_report.txt", report + "\n")
    print(f"results in {out}; wall time {time.perf_counter() - t0:.0f} s", flush=True)


def _fmt_scale(v, spec: str) -> str:
    """A scalar κ or τ, or one per DoF (lon, lat, heading) as ``(a, b, c)``."""
    a = np.asarray(v, np.float64)
    if a.ndim == 0:
        return format(float(a), spec)
    return "(" + ", ".join(format(float(x), spec) for x in a) + ") (lon, lat, heading)"


def _per_drive_lines(per_drive: list, errors: dict, warmup: int) -> str:
    """The closed loop's and the no-fix baseline's rows per drive (the targets are per drive),
    with its coverages, first accepted fix and longest stretch without one after it."""
    from hiacc_jax.sequence import tracking as tr

    lines = ["per drive (medians / p95 after the warm-up; cover: 3-DoF ellipsoid / position "
             "ellipse; first fix; longest stretch without a fix after it):"]  # fmt: skip
    for j, d in enumerate(per_drive):
        for name in ("closed-loop tracking", "coarse priors + odometry"):
            r = tr.error_rows({name: [errors[name][j]]}, warmup)[name]
            line = (f"  {d['drive']:>22s} {name:24s} lat {r['median_lat_m']:5.2f} / "
                    f"{r['p95_lat_m']:5.2f}  lon {r['median_lon_m']:5.2f} / {r['p95_lon_m']:5.2f}"
                    f"  hd {r['median_heading_deg']:5.2f} / {r['p95_heading_deg']:5.2f}  "
                    f"<=1 m {r['within_1m']:.2f}")  # fmt: skip
            if name == "closed-loop tracking":
                first = d["first_fix_frame"]
                line += (f"  cover {d['coverage_95']:.2f} / {d['coverage_95_position']:.2f}  "
                         f"first fix {'none' if first is None else first}  longest "
                         f"{max(d['lost_runs_frames'], default=0)}")  # fmt: skip
            lines.append(line)
    return "\n".join(lines)


def _odometry_line(per_drive: list) -> str:
    """The odometry-error states' estimates at each drive's last frame, beside the correction
    the odometry needed against the true motion (``odometry_correction_from_truth``)."""
    parts = []
    for d in per_drive:
        last = d["odometry_correction_scale_yaw_rate_deg_s"][-1]
        c, w = (math.nan if v is None else v for v in last)
        c0, w0 = (math.nan if v is None else v for v in d["odometry_correction_needed"])
        parts.append(f"{c:+.4f}, {w:+.3f} deg/s (needed {c0:+.4f}, {w0:+.3f} deg/s)")
    return ("odometry corrections at the last frame per drive (speed scale, yaw rate): "
            + "; ".join(parts))  # fmt: skip


def _error_over_sigma_line(per_drive: list) -> str:
    """Per drive and DoF, the closed loop's median and 95th percentile of |error| / σ after the
    warm-up (``error_over_sigma_q50_q95``): which DoF's σ is too wide or too narrow."""
    parts = []
    for d in per_drive:
        r = d["error_over_sigma_q50_q95"]
        parts.append(f"{d['drive']}: " + ", ".join(
            f"{short} {r[name][0]:.2f} / {r[name][1]:.2f}"
            for short, name in (("lon", "lon_m"), ("lat", "lat_m"), ("hd", "heading_deg"))))
    return ("closed-loop |error| / filter σ per drive after the warm-up (median / 95th "
            "percentile; a consistent filter's: 0.67 / 1.96): " + "; ".join(parts))  # fmt: skip


def _coverage_context(per_drive: list, warmup: int) -> str:
    """The per-drive coverages beside the 10–90 % range a consistent filter would show with
    each drive's error correlation time, and the coverage pooled over the drives with its
    range (:func:`hiacc_jax.sequence.tracking.consistent_coverage_range`)."""
    from hiacc_jax.sequence import tracking as tr

    parts, taus, ns, hits, p_all = [], [], [], 0.0, 1.0
    for d in per_drive:
        tau, (lo, hi) = d["error_correlation_frames"], d["coverage_95_consistent_10_90"]
        if not np.isfinite(lo):  # run_closed_loop found no usable errors for its range
            parts.append(f"{d['coverage_95']:.2f} (no usable errors)")
            continue
        n = len(d["frames"]) - warmup
        p_in = d["coverage_95_consistent_in_band_90_98"]
        parts.append(f"{d['coverage_95']:.2f} (consistent {lo:.2f}–{hi:.2f}, in 0.90–0.98 with "
                     f"probability {p_in:.2f}; τ {tau:.0f})")  # fmt: skip
        taus.append(tau)
        ns.append(n)
        hits += d["coverage_95"] * n
        p_all *= p_in
    line = ("coverage per drive against a consistent filter's 10–90 % range with the drive's "
            "error correlation time τ (frames): " + ", ".join(parts))  # fmt: skip
    if taus:
        lo, hi = tr.consistent_coverage_range(taus, ns)
        line += (f"; pooled over {len(taus)} drive(s): {hits / sum(ns):.3f} (consistent "
                 f"{lo:.3f}–{hi:.3f}); a consistent filter would put all {len(taus)} drive(s) "
                 f"in 0.90–0.98 with probability {p_all:.3f}")  # fmt: skip
    return line


def _first_fix(res) -> int | None:
    """The first frame with an accepted measurement (None: none was)."""
    hits = np.flatnonzero(np.asarray(res.accepted, bool))
    return int(hits[0]) if len(hits) else None


def _lost_runs(res) -> list[int]:
    """Lengths (frames) of the stretches without an accepted measurement after the first one
    (the acquisition before it, e.g. with ``--no-full-model-tracking`` while no model's
    ranges fit the region, is :func:`_first_fix`'s, not a lost track); [] with none at all."""
    first = _first_fix(res)
    if first is None:
        return []
    runs, n = [], 0
    for a in res.accepted[first:]:
        if a:
            if n:
                runs.append(n)
            n = 0
        else:
            n += 1
    return runs + ([n] if n else [])


def main(argv: list[str] | None = None) -> int:
    """The command line: bad input ends with one ``error:`` line and exit status 2."""
    return cli.run_cli(run, argv)


if __name__ == "__main__":
    sys.exit(main())
