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
for the prior (the tile centre, "init"), the single frames and the fused track alike.
Importable: :func:`run` returns the numbers.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from experiments import configs

SYNTHETIC_NOTICE = (
    "NOTE: this ran on the SYNTHETIC world ({root}), not on KITTI; these numbers describe the "
    "synthetic benchmark only. Pass --data-root for the real data."
)
POSE_NAMES = ("lateral_m", "longitudinal_m", "heading_deg")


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
        from hiacc_jax import train as tr

        rec = tr.read_run_config(run_dir)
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


def open_split(root: Path, split_list: Path, loc, sizes):
    from hiacc_jax.data.kitti import KittiCrossView
    from hiacc_jax.evaluate import ModelInputs

    lm = loc.config.lm
    ds = KittiCrossView(
        root,
        split_list,
        split="test",
        grd_hw=sizes["grd_hw"],
        shift_range_lat_m=lm.shift_range_lat_m,
        shift_range_lon_m=lm.shift_range_lon_m,
        rotation_range_deg=lm.rotation_range_deg,
        preset=sizes["preset"],
    )
    return ds, ModelInputs(ds, sizes["sat_side_px"])


def localize_items(loc, inputs, indices, batch_size: int, options, progress: bool):
    """Run the localizer over dataset items; returns (pose (N, 3), cov (N, 3, 3), flags dict,
    labels (N, 3) in (lat m, lon m, deg)). Batches are padded to ``batch_size`` (one compile)."""
    lm = loc.config.lm
    out = {k: [] for k in ("pose", "covariance", "converged", "left_map", "degenerate", "label")}
    chunks = [indices[i : i + batch_size] for i in range(0, len(indices), batch_size)]
    it = chunks
    if progress:
        from tqdm import tqdm

        it = tqdm(chunks, desc="localize", unit="batch")
    for chunk in it:
        items = [inputs.item(int(i)) for i in chunk]
        n = len(items)
        items += [items[-1]] * (batch_size - n)
        stack = {k: np.stack([it_[k] for it_ in items]) for k in ("sat", "grd", "K", "pose")}
        r = loc.localize(stack["sat"], stack["grd"], stack["K"], options=options)
        lab = stack["pose"].astype(np.float64)
        lab = np.stack(
            [
                lab[:, 1] * lm.shift_range_lat_m,
                lab[:, 0] * lm.shift_range_lon_m,
                lab[:, 2] * lm.rotation_range_deg,
            ],
            1,
        )
        for k, v in (
            ("pose", r.pose),
            ("covariance", r.covariance),
            ("converged", r.converged),
            ("left_map", r.left_map),
            ("degenerate", r.degenerate),
            ("label", lab),
        ):
            out[k].append(np.asarray(v)[:n])
    return {k: np.concatenate(v) for k, v in out.items()}


def _active(loc) -> tuple[bool, bool, bool]:
    """Estimated DoF in :data:`hiacc_jax.inference.POSE_ORDER` (lateral, longitudinal, heading)."""
    lon, lat, head = loc.config.lm.active_dofs
    return (lat, lon, head)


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
# One drive


@dataclass
class DriveResult:
    drive: str
    day: str
    frames: list[str]  # the listed (measured) frames
    truth: np.ndarray  # (N, 3) world camera poses (E, N, ψ) at the listed frames
    prior: np.ndarray  # (N, 3) tile priors
    z: np.ndarray  # (N, 3) single-frame estimates, world
    R: np.ndarray  # (N, 3, 3) their covariances, world
    fused: np.ndarray  # (N, 3) filtered poses at the listed frames
    fused_P: np.ndarray  # (N, 3, 3)
    fused_priors: np.ndarray  # (N, 3) the same filter fed the tile priors only (no model)
    accepted: np.ndarray  # (N,) measurement passed the gate
    usable: np.ndarray  # (N,) measurement given to the filter (not degenerate / off the map)
    reinit: np.ndarray  # (N,) the filter was re-initialised at this frame
    gps_en: np.ndarray  # (N, 2) GPS fixes (tile centres), world
    sat_paths: list[str]


def fuse_drive(root: Path, day: str, drive: str, frames: list[str], est: dict, kcfg, loc):
    """Map one drive's estimates to the world frame and run the filter over every oxts frame
    from the first listed frame to the last (measurements only at the listed ones)."""
    from hiacc_jax import sequence as sq

    names, oxts, t_s = sq.read_drive(root, day, drive)
    pos = {f: i for i, f in enumerate(names)}
    missing = [f for f in frames if f not in pos]
    if missing:
        raise SystemExit(f"{root}/raw_data/{day}/{drive}/oxts: no oxts for frames {missing[:3]}")
    idx = np.array([pos[f] for f in frames])
    lo, hi = int(idx.min()), int(idx.max())
    span = slice(lo, hi + 1)
    lat_i, lon_i = sq._I_LAT, sq._I_LON
    origin = (float(oxts[lo, lat_i]), float(oxts[lo, lon_i]))
    truth_all = sq.camera_pose_from_oxts(oxts[span], origin)
    gps_all = sq.local_en_from_latlon(oxts[span, lat_i], oxts[span, lon_i], origin)
    odo = sq.odometry_from_oxts(oxts[span], t_s[span])
    k = idx - lo
    truth = truth_all[k]
    lm = loc.config.lm
    lab = est["label"]  # (lat m, lon m, deg)
    label_metric = np.stack([lab[:, 1], lab[:, 0], np.radians(lab[:, 2])], 1)
    prior = sq.tile_prior_from_truth(truth, label_metric)
    cov = est["covariance"]
    usable = ~(est["degenerate"] | est["left_map"]) & np.all(np.isfinite(cov), axis=(1, 2))
    z, R = sq.estimate_to_world(prior, est["pose"], np.where(usable[:, None, None], cov, 0.0))
    R = np.where(usable[:, None, None], R, np.nan)
    F_ = hi - lo + 1
    z_all, R_all = np.full((F_, 3), np.nan), np.full((F_, 3, 3), np.nan)
    valid = np.zeros(F_, bool)
    z_all[k], R_all[k], valid[k] = z, R, usable
    # the initial state: the first frame's prior (the coarse position a system starts from),
    # uncertain over the search ranges (uniform: variance range²/3)
    s_lon, s_lat = lm.shift_range_lon_m, lm.shift_range_lat_m
    s_rot = math.radians(lm.rotation_range_deg)
    c, s = math.cos(prior[0, 2]), math.sin(prior[0, 2])
    rot = np.array([[c, -s], [s, c]])
    P0 = np.zeros((3, 3))
    P0[:2, :2] = rot @ np.diag([s_lon**2 / 3, s_lat**2 / 3]) @ rot.T
    P0[2, 2] = max(s_rot**2 / 3, 1e-8)
    P0[:2, :2] += np.eye(2) * 1e-6
    res = sq.run_filter(z_all, R_all, odo, prior[0], P0, kcfg, valid=valid)
    # Baseline: the benchmark's priors are independent per frame, so fusing them alone (each with
    # its uniform search-range covariance, heading-rotated) already averages their noise down.
    zp_all = np.full((F_, 3), np.nan)
    Rp_all = np.full((F_, 3, 3), np.nan)
    zp_all[k] = prior
    for j, kk in enumerate(k):
        c_, s_ = math.cos(prior[j, 2]), math.sin(prior[j, 2])
        rj = np.array([[c_, -s_], [s_, c_]])
        Rp = np.zeros((3, 3))
        Rp[:2, :2] = rj @ np.diag([s_lon**2 / 3, s_lat**2 / 3]) @ rj.T + np.eye(2) * 1e-6
        Rp[2, 2] = P0[2, 2]
        Rp_all[kk] = Rp
    base = sq.run_filter(zp_all, Rp_all, odo, prior[0], P0, kcfg, valid=np.isfinite(zp_all[:, 0]))
    sat_paths = [str(root / "satmap" / day / drive / f"{f}.png") for f in frames]
    return DriveResult(
        drive,
        day,
        list(frames),
        truth,
        prior,
        z,
        R,
        res.x[k],
        res.P[k],
        base.x[k],
        res.accepted[k],
        usable,
        res.reinit[k],
        gps_all[k],
        sat_paths,
    )


# ----------------------------------------------------------------------------------------------
# Numbers and the figure


def error_summary(err: np.ndarray) -> dict:
    a = np.abs(np.asarray(err, np.float64))
    a = a[np.all(np.isfinite(a), axis=1)]
    out = {"n": int(len(a))}
    for j, name in enumerate(POSE_NAMES):
        out[f"median_{name}"] = float(np.median(a[:, j])) if len(a) else math.nan
        out[f"mean_{name}"] = float(np.mean(a[:, j])) if len(a) else math.nan
    return out


def format_table(rows: dict) -> str:
    head = f"{'':24s} {'n':>5s} | {'lat med':>8s} {'lon med':>8s} {'head med':>8s} | "
    head += f"{'lat mean':>8s} {'lon mean':>8s} {'head mean':>9s}"
    lines = [head, "-" * len(head)]
    for name, r in rows.items():
        lines.append(
            f"{name:24s} {r['n']:5d} | {r['median_lateral_m']:8.3f} "
            f"{r['median_longitudinal_m']:8.3f} {r['median_heading_deg']:8.3f} | "
            f"{r['mean_lateral_m']:8.3f} "
            f"{r['mean_longitudinal_m']:8.3f} {r['mean_heading_deg']:9.3f}"
        )
    lines.append("(metres / degrees; camera-position errors in the true camera's heading frame)")
    return "\n".join(lines)


def plot_drive(d: DriveResult, path: Path, mpp: float) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from hiacc_jax.data.kitti_layout import read_png_rgb

    fig, ax = plt.subplots(figsize=(7, 7))
    drawn: list[np.ndarray] = []
    for i, p in enumerate(d.sat_paths):  # tiles along the drive, a new one every ~40 m
        if drawn and min(np.linalg.norm(d.gps_en[i] - q) for q in drawn) < 40.0:
            continue
        img = read_png_rgb(p, "satellite tile")
        h = img.shape[0] / 2 * mpp
        e0, n0 = d.gps_en[i]
        ax.imshow(img, extent=(e0 - h, e0 + h, n0 - h, n0 + h), origin="upper", zorder=0)
        drawn.append(d.gps_en[i])
    ax.plot(d.truth[:, 0], d.truth[:, 1], "-", color="lime", lw=2, label="ground truth", zorder=2)
    ax.plot(d.prior[:, 0], d.prior[:, 1], ".", color="white", ms=4, label="prior", zorder=2)
    ok = d.usable
    ax.plot(d.z[ok, 0], d.z[ok, 1], "x", color="red", ms=6, label="single frame", zorder=3)
    ax.plot(
        d.fused[:, 0],
        d.fused[:, 1],
        "-o",
        color="deepskyblue",
        ms=3,
        lw=1.5,
        label="fused (Kalman)",
        zorder=4,
    )
    t = np.linspace(0, 2 * np.pi, 60)
    circle = np.stack([np.cos(t), np.sin(t)])
    r95 = math.sqrt(5.991464547107979)
    for x, P in zip(d.fused, d.fused_P, strict=True):  # 95 % position ellipses
        w, V = np.linalg.eigh(P[:2, :2])
        e = V @ (np.sqrt(np.maximum(w, 0))[:, None] * circle) * r95
        ax.plot(x[0] + e[0], x[1] + e[1], "-", color="deepskyblue", lw=0.5, alpha=0.6, zorder=4)
    pts = np.concatenate([d.truth[:, :2], d.fused[:, :2], d.prior[:, :2]])
    c, half = pts.mean(0), max(np.ptp(pts, 0).max() / 2 + 10, 20)
    ax.set_xlim(c[0] - half, c[0] + half)
    ax.set_ylim(c[1] - half, c[1] + half)
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.set_title(f"{d.drive}: fused vs single-frame estimates")
    ax.legend(loc="upper right", fontsize=8)
    ax.set_aspect("equal")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


# ----------------------------------------------------------------------------------------------
# The CLI


def run(argv: list[str] | None = None) -> dict:
    """The CLI as a function; returns the summaries, coverages and per-drive results."""
    from hiacc_jax import constants
    from hiacc_jax import inference as inf
    from hiacc_jax import sequence as sq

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
    out.mkdir(parents=True, exist_ok=True)
    starts = inf.start_grid() if args.starts == "grid" else ((0.0, 0.0, 0.0),)
    options = inf.InferenceOptions(starts=starts)
    progress = not args.quiet

    kappa, calib = 1.0, None
    if args.covariance_scale is not None:
        kappa = float(args.covariance_scale)
    elif args.calibrate_on:
        cal_list = calibration_split(args.calibrate_on, run_dir)
        _, cal_inputs = open_split(root, cal_list, loc, sizes)
        e = localize_items(
            loc, cal_inputs, list(range(len(cal_inputs))), args.batch_size, options, progress
        )
        ok = ~e["degenerate"] & ~e["left_map"]
        err = e["pose"][ok] - e["label"][ok]
        err[:, 2] = (err[:, 2] + 180) % 360 - 180
        kappa = inf.calibrate_covariance_scale(err, e["covariance"][ok], _active(loc))
        calib = {
            "split": str(cal_list),
            "n": int(ok.sum()),
            "kappa": kappa,
            "coverage_before": inf.coverage_95(err, e["covariance"][ok], _active(loc)),
        }
        print(
            f"calibrated covariance scale κ = {kappa:.4g} on {cal_list} ({int(ok.sum())} frames; "
            f"coverage before {calib['coverage_before']:.3f})",
            flush=True,
        )

    ds, inputs = open_split(root, split_list, loc, sizes)
    by_drive: dict[tuple[str, str], list[int]] = {}
    for i, entry in enumerate(ds.entries):
        day, drive, _ = entry.rel_path.split("/")
        by_drive.setdefault((day, drive), []).append(i)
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
    all_idx = [i for v in by_drive.values() for i in v]
    est = localize_items(loc, inputs, all_idx, args.batch_size, options, progress)
    est["covariance"] = est["covariance"] * kappa
    pos = {i: j for j, i in enumerate(all_idx)}

    drives, figures = [], []
    for (day, drive), idx in by_drive.items():
        sel = [pos[i] for i in idx]
        frames = [ds.entries[i].rel_path.split("/")[2][:-4] for i in idx]
        sub = {k: v[sel] for k, v in est.items()}
        d = fuse_drive(root, day, drive, frames, sub, kcfg, loc)
        drives.append(d)
        figures.append(
            str(plot_drive(d, out / f"sequence_{drive}.png", constants.KITTI_SAT_METERS_PER_PIXEL))
        )

    cat = lambda f: np.concatenate([f(d) for d in drives])  # noqa: E731
    truth = cat(lambda d: d.truth)
    usable = cat(lambda d: d.usable)
    rows = {
        "init (tile centre)": error_summary(
            sq.errors_in_camera_frame(cat(lambda d: d.prior), truth)
        ),
        "single frame": error_summary(sq.errors_in_camera_frame(cat(lambda d: d.z), truth)[usable]),
        "sequence-fused": error_summary(sq.errors_in_camera_frame(cat(lambda d: d.fused), truth)),
        "fused priors (no model)": error_summary(
            sq.errors_in_camera_frame(cat(lambda d: d.fused_priors), truth)
        ),
    }
    err = est["pose"] - est["label"]
    err[:, 2] = (err[:, 2] + 180) % 360 - 180
    ok = ~est["degenerate"] & ~est["left_map"]
    active = _active(loc)
    coverage = {
        "single_frame_95": inf.coverage_95(err[ok], est["covariance"][ok], active),
        "single_frame_95_position": inf.coverage_95(
            err[ok][:, :2], est["covariance"][ok][:, :2, :2], (True, True)
        ),
        "single_frame_95_uncalibrated": inf.coverage_95(
            err[ok], est["covariance"][ok] / kappa, active
        ),
        "kappa": kappa,
        "n": int(ok.sum()),
        "degenerate_or_off_map": int((~ok).sum()),
        "rejected_by_gate": int(cat(lambda d: d.usable & ~d.accepted).sum()),
        "reinitialised": int(cat(lambda d: d.reinit).sum()),
    }
    fe = cat(lambda d: d.fused) - truth
    fe[:, 2] = sq.wrap_angle(fe[:, 2])
    Pf = cat(lambda d: d.fused_P)
    d2 = np.einsum("ni,ni->n", fe, np.linalg.solve(Pf, fe[..., None])[..., 0])
    coverage["fused_95"] = float(np.mean(d2 <= inf.CHI2_95[3]))

    text = [
        f"model: {what}; data: {root} split {args.split}, {len(drives)} drive(s), "
        f"{len(truth)} frames; starts: {args.starts}; covariance scale κ = {kappa:.4g}",
        format_table(rows),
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
        text.append(SYNTHETIC_NOTICE.format(root=root))
    report = "\n".join(text)
    print(report, flush=True)
    per_drive = {
        d.drive: {
            "frames": d.frames,
            "single": error_summary(sq.errors_in_camera_frame(d.z, d.truth)[d.usable]),
            "fused": error_summary(sq.errors_in_camera_frame(d.fused, d.truth)),
            "single_errors": sq.errors_in_camera_frame(d.z, d.truth).tolist(),
            "fused_errors": sq.errors_in_camera_frame(d.fused, d.truth).tolist(),
            "usable": d.usable.tolist(),
            "accepted": d.accepted.tolist(),
            "reinit": d.reinit.tolist(),
        }
        for d in drives
    }
    record = {
        "command": [
            "python",
            "-m",
            "experiments.sequence",
            *(argv if argv is not None else sys.argv[1:]),
        ],
        "model": what,
        "data_root": str(root),
        "synthetic": synthetic,
        "split": args.split,
        "summaries": rows,
        "coverage": coverage,
        "calibration": calib,
        "per_drive": per_drive,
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
    run(argv)
    return 0


if __name__ == "__main__":
    sys.exit(main())
