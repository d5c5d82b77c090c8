"""Sequence localization over whole drives: the localizer over a test list, its estimates mapped
into one world frame and fused with the drive's oxts odometry by the filter of
:mod:`hiacc_jax.sequence.kalman`, the covariance scale fitted on a validation list, and the error
and coverage summaries.

Errors are camera-position errors in the TRUE camera's heading frame (lateral positive left), for
the prior (the tile centre, "init"), the single frames and the fused track alike.

Poses: :class:`~hiacc_jax.pose.Pose` where one crosses a function boundary; the bare arrays of
the estimates (:func:`localize_items`: ``pose``, ``label``, ``covariance``) and of the frame
errors are in :data:`~hiacc_jax.pose.POSE_ORDER` = (lon, lat, heading), metres / degrees; the
summaries and records name each component by its field (``lon_m``, ``lat_m``, ``heading_deg``).
World-frame poses (the filter's states, ``DriveResult``'s arrays) are ``(E, N, ψ)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hiacc_jax.data.kitti_layout import OXTS_FIELDS
from hiacc_jax.pose import POSE_ORDER, Pose, PoseScale
from hiacc_jax.sequence import kalman as sq

_HEADING = POSE_ORDER.index("heading")
_POSITION = [POSE_ORDER.index("lon"), POSE_ORDER.index("lat")]


# ----------------------------------------------------------------------------------------------
# Localizing the frames of a test list


def open_split(root: Path, split_list: Path, loc, sizes: dict):
    """``(dataset, model inputs)`` of a test-format list for the localizer ``loc``: its search
    ranges, and ``sizes`` ``{"sat_side_px", "grd_hw", "preset"}``."""
    from hiacc_jax.data.kitti import KittiCrossView
    from hiacc_jax.eval.prediction import ModelInputs, reader_ranges

    ds = KittiCrossView(
        root,
        split_list,
        split="test",
        grd_hw=sizes["grd_hw"],
        preset=sizes["preset"],
        **reader_ranges(loc.config.lm),
    )
    return ds, ModelInputs(ds, sizes["sat_side_px"])


def localize_items(loc, inputs, indices, batch_size: int, options, progress: bool):
    """Run the localizer over dataset items. Returns ``{"pose" (N, 3), "covariance" (N, 3, 3),
    "label" (N, 3), "converged", "left_map", "degenerate" (N,)}``: the estimates, their
    covariances and the labels in :data:`~hiacc_jax.pose.POSE_ORDER` (lon, lat, heading), metres
    / degrees (``Pose.from_array`` names them). Batches are padded to ``batch_size`` (one
    compile)."""
    scale = PoseScale.of(loc.config.lm)  # the readers' labels are normalised by these ranges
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
        lab = Pose.from_normalized(stack["pose"].astype(np.float64), scale).as_array()
        for k, v in (
            ("pose", r.pose.as_array()),
            ("covariance", r.covariance),
            ("converged", r.converged),
            ("left_map", r.left_map),
            ("degenerate", r.degenerate),
            ("label", lab),
        ):
            out[k].append(np.asarray(v)[:n])
    return {k: np.concatenate(v) for k, v in out.items()}


def active_dofs(loc) -> tuple[bool, bool, bool]:
    """Estimated DoF in :data:`~hiacc_jax.pose.POSE_ORDER` (lon, lat, heading)."""
    return tuple(loc.config.lm.active_dofs)


def frame_errors(est: dict) -> tuple[np.ndarray, np.ndarray]:
    """``(errors (N, 3), ok (N,))`` of :func:`localize_items` estimates: pose − label in
    :data:`~hiacc_jax.pose.POSE_ORDER` (lon m, lat m, deg wrapped to [−180, 180); the order of
    their covariances), and the frames neither degenerate nor off the map."""
    err = est["pose"] - est["label"]
    err[:, _HEADING] = (err[:, _HEADING] + 180) % 360 - 180
    return err, ~est["degenerate"] & ~est["left_map"]


def calibrate_covariance(loc, inputs, batch_size: int, options, progress: bool,
                         return_estimates: bool = False):  # fmt: skip
    """``(κ, {"n", "kappa", "coverage_before", "correlation_time"})``: the covariance scale that
    puts 95 % of the errors of every item of ``inputs`` (a validation list, never the test set)
    inside their 95 % ellipse (:func:`hiacc_jax.inference.calibrate_covariance_scale`), and the
    errors' correlation time over consecutive frames (:func:`error_correlation_time`; NaN when
    ``inputs`` has no reader drives). ``return_estimates``: also the :func:`localize_items`
    estimates of every item (covariances unscaled), third, for :func:`localize_and_fuse`."""
    from hiacc_jax import inference as inf

    e = localize_items(loc, inputs, list(range(len(inputs))), batch_size, options, progress)
    err, ok = frame_errors(e)
    active = active_dofs(loc)
    kappa = inf.calibrate_covariance_scale(err[ok], e["covariance"][ok], active)
    ds = getattr(inputs, "dataset", None)
    tau = math.nan
    if ds is not None and hasattr(ds, "entries"):
        drive_of = np.empty(len(inputs), np.int64)
        for j, idx in enumerate(items_by_drive(ds).values()):
            drive_of[idx] = j
        tau = error_correlation_time(err[ok], e["covariance"][ok], drive_of[ok], active)
    info = {
        "n": int(ok.sum()),
        "kappa": kappa,
        "coverage_before": inf.coverage_95(err[ok], e["covariance"][ok], active),
        "correlation_time": tau,
    }
    return (kappa, info, e) if return_estimates else (kappa, info)


def error_correlation_times(errors, covariance, drive_ids, active=(True, True, True),
                            max_lag: int = 50) -> np.ndarray:  # fmt: skip
    """Integrated correlation time τ (frames) per DoF, (3,), of single-frame errors along their
    drives: per active DoF, the errors whitened by their own σ (``covariance``'s diagonal), the
    pooled autocorrelation ρ_k over pairs ``k`` items apart in the same drive (list order = frame
    order; the mean is not removed, so a bias counts as correlation), ``τ = 1 + 2 Σ ρ_k`` summed
    while ρ_k > 0 (k ≤ ``max_lag``). NaN for an inactive DoF (or one without finite, non-zero
    errors). 1.0 for independent errors."""
    errors = np.asarray(errors, np.float64)
    sd = np.sqrt(np.maximum(np.diagonal(np.asarray(covariance, np.float64), axis1=1, axis2=2),
                            1e-300))  # fmt: skip
    u = errors / sd
    drive_ids = np.asarray(drive_ids)
    taus = np.full(3, np.nan)
    for d in np.flatnonzero(np.asarray(active, bool)):
        v = u[:, d]
        if not np.all(np.isfinite(v)) or not np.any(v):
            continue
        tau = 1.0
        for k in range(1, max_lag + 1):
            same = drive_ids[k:] == drive_ids[:-k]
            if not same.any():
                break
            rho = float(np.sum(v[k:][same] * v[:-k][same]) / np.sum(v**2) * len(v) / same.sum())
            if not rho > 0:
                break
            tau += 2.0 * rho
        taus[d] = tau
    return taus


def error_correlation_time(errors, covariance, drive_ids, active=(True, True, True),
                           max_lag: int = 50) -> float:  # fmt: skip
    """The largest over the DoFs of :func:`error_correlation_times` (NaN when none has one). A
    filter fusing every frame's fix as independent understates its variance by about τ: the
    tracker scales the fixes' covariances by it."""
    taus = error_correlation_times(errors, covariance, drive_ids, active, max_lag)
    return float(np.nanmax(taus)) if np.isfinite(taus).any() else math.nan


def items_by_drive(ds) -> dict[tuple[str, str], list[int]]:
    """``{(day, drive): item indices}`` of a dataset's entries, in list order."""
    by_drive: dict[tuple[str, str], list[int]] = {}
    for i, entry in enumerate(ds.entries):
        day, drive, _ = entry.rel_path.split("/")
        by_drive.setdefault((day, drive), []).append(i)
    return by_drive


# ----------------------------------------------------------------------------------------------
# One drive


@dataclass
class DriveResult:
    """One fused drive. Every pose array is in the world frame, ``(E, N, ψ)`` (metres, radians;
    :mod:`hiacc_jax.sequence.kalman`), not a tile-frame pose: POSE_ORDER does not apply."""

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
    names, oxts, t_s = sq.read_drive(root, day, drive)
    pos = {f: i for i, f in enumerate(names)}
    missing = [f for f in frames if f not in pos]
    if missing:
        raise ValueError(f"{root}/raw_data/{day}/{drive}/oxts: no oxts for frames {missing[:3]}")
    idx = np.array([pos[f] for f in frames])
    lo, hi = int(idx.min()), int(idx.max())
    span = slice(lo, hi + 1)
    lat_i, lon_i = OXTS_FIELDS.index("lat"), OXTS_FIELDS.index("lon")
    origin = (float(oxts[lo, lat_i]), float(oxts[lo, lon_i]))
    truth_all = sq.camera_pose_from_oxts(oxts[span], origin)
    gps_all = sq.local_en_from_latlon(oxts[span, lat_i], oxts[span, lon_i], origin)
    odo = sq.odometry_from_oxts(oxts[span], t_s[span])
    k = idx - lo
    truth = truth_all[k]
    scale = PoseScale.of(loc.config.lm)
    prior = sq.tile_prior_from_truth(truth, Pose.from_array(est["label"]))
    cov = est["covariance"]  # POSE_ORDER, like est["pose"]
    usable = ~(est["degenerate"] | est["left_map"]) & np.all(np.isfinite(cov), axis=(1, 2))
    z, R = sq.estimate_to_world(
        prior, Pose.from_array(est["pose"]), np.where(usable[:, None, None], cov, 0.0)
    )
    R = np.where(usable[:, None, None], R, np.nan)
    F_ = hi - lo + 1
    z_all, R_all = np.full((F_, 3), np.nan), np.full((F_, 3, 3), np.nan)
    valid = np.zeros(F_, bool)
    z_all[k], R_all[k], valid[k] = z, R, usable
    # the initial state: the first frame's prior (the coarse position a system starts from),
    # uncertain over the search ranges (uniform: variance range²/3)
    ranges = (scale.lon_m, scale.lat_m, scale.heading_deg)
    P0 = sq.uniform_prior_covariance(prior[0, 2], *ranges)
    res = sq.run_filter(z_all, R_all, odo, prior[0], P0, kcfg, valid=valid)
    # Baseline: the benchmark's priors are independent per frame, so fusing them alone (each with
    # its uniform search-range covariance, heading-rotated) already averages their noise down.
    zp_all = np.full((F_, 3), np.nan)
    Rp_all = np.full((F_, 3, 3), np.nan)
    zp_all[k] = prior
    for j, kk in enumerate(k):
        Rp_all[kk] = sq.uniform_prior_covariance(prior[j, 2], *ranges)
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


def localize_and_fuse(
    root: Path,
    ds,
    inputs,
    by_drive: dict,
    loc,
    kcfg,
    options,
    *,
    batch_size: int,
    kappa: float = 1.0,
    progress: bool = True,
    estimates: dict | None = None,
):
    """Localize every item of ``by_drive`` (:func:`items_by_drive`, possibly a subset), scale the
    covariances by ``kappa`` and fuse each drive (:func:`fuse_drive`). ``estimates``: the
    :func:`localize_items` estimates of every item of ``inputs`` (in item order, covariances
    unscaled: :func:`calibrate_covariance` with ``return_estimates``) by the same model and
    options, used instead of localizing again.

    Returns ``(drives, est)``: a :class:`DriveResult` per drive and the :func:`localize_items`
    estimates of every item, drive after drive (covariances scaled)."""
    all_idx = [i for v in by_drive.values() for i in v]
    if estimates is None:
        est = localize_items(loc, inputs, all_idx, batch_size, options, progress)
    else:
        n = {len(v) for v in estimates.values()}
        if n != {len(inputs)}:
            raise ValueError(f"localize_and_fuse: estimates of {sorted(n)} items for "
                             f"{len(inputs)} inputs")  # fmt: skip
        est = {k: np.asarray(v)[all_idx] for k, v in estimates.items()}
    est["covariance"] = est["covariance"] * kappa
    pos = {i: j for j, i in enumerate(all_idx)}
    drives = []
    for (day, drive), idx in by_drive.items():
        sel = [pos[i] for i in idx]
        frames = [ds.entries[i].rel_path.split("/")[2][:-4] for i in idx]
        sub = {k: v[sel] for k, v in est.items()}
        drives.append(fuse_drive(root, day, drive, frames, sub, kcfg, loc))
    return drives, est


# ----------------------------------------------------------------------------------------------
# Numbers


def _take(pose: Pose, where) -> Pose:
    """The Pose of the selected elements of each field (a boolean or index array)."""
    return Pose(*(np.asarray(f)[where] for f in pose))


def error_summary(err: Pose) -> dict:
    """``{"n", "median_<field>", "mean_<field>"}`` of the absolute errors ``err``, a
    :class:`~hiacc_jax.pose.Pose` with (N,) fields (as from
    :func:`~hiacc_jax.sequence.kalman.errors_in_camera_frame`), over the elements finite in every
    field; ``<field>``: ``lon_m``, ``lat_m``, ``heading_deg``."""
    if not isinstance(err, Pose):
        raise TypeError(f"err must be a hiacc_jax.pose.Pose, got {type(err).__name__}")
    a = {name: np.abs(np.asarray(f, np.float64)) for name, f in err._asdict().items()}
    finite = np.all([np.isfinite(v) for v in a.values()], axis=0)
    out = {"n": int(finite.sum())}
    for name, v in a.items():
        v = v[finite]
        out[f"median_{name}"] = float(np.median(v)) if len(v) else math.nan
        out[f"mean_{name}"] = float(np.mean(v)) if len(v) else math.nan
    return out


def errors_record(err: Pose) -> dict:
    """``{"lon_m": [...], "lat_m": [...], "heading_deg": [...]}`` of a Pose (JSON-ready)."""
    return {name: np.asarray(f, np.float64).tolist() for name, f in err._asdict().items()}


def format_table(rows: dict) -> str:
    """The text table of ``{row name: error_summary}``: lateral first, as in the paper's tables
    (every column taken by its field name)."""
    head = f"{'':24s} {'n':>5s} | {'lat med':>8s} {'lon med':>8s} {'head med':>8s} | "
    head += f"{'lat mean':>8s} {'lon mean':>8s} {'head mean':>9s}"
    lines = [head, "-" * len(head)]
    for name, r in rows.items():
        lines.append(
            f"{name:24s} {r['n']:5d} | {r['median_lat_m']:8.3f} "
            f"{r['median_lon_m']:8.3f} {r['median_heading_deg']:8.3f} | "
            f"{r['mean_lat_m']:8.3f} "
            f"{r['mean_lon_m']:8.3f} {r['mean_heading_deg']:9.3f}"
        )
    lines.append("(metres / degrees; camera-position errors in the true camera's heading frame)")
    return "\n".join(lines)


def summarize(drives: list[DriveResult], est: dict, kappa: float, active) -> tuple[dict, dict]:
    """``(rows, coverage)`` over every drive: the error summaries of the prior, the single
    frames, the fused track and the fused priors; the 95 % coverages of the single-frame
    estimates (``est``, covariances scaled by ``kappa``; ``active``: :func:`active_dofs`) and of
    the fused track, and the counts of skipped, gated-out and re-initialised frames."""
    from hiacc_jax import inference as inf

    def cat(f):
        return np.concatenate([f(d) for d in drives])

    truth = cat(lambda d: d.truth)
    usable = cat(lambda d: d.usable)
    rows = {
        "init (tile centre)": error_summary(
            sq.errors_in_camera_frame(cat(lambda d: d.prior), truth)
        ),
        "single frame": error_summary(
            _take(sq.errors_in_camera_frame(cat(lambda d: d.z), truth), usable)
        ),
        "sequence-fused": error_summary(sq.errors_in_camera_frame(cat(lambda d: d.fused), truth)),
        "fused priors (no model)": error_summary(
            sq.errors_in_camera_frame(cat(lambda d: d.fused_priors), truth)
        ),
    }
    err, ok = frame_errors(est)  # POSE_ORDER, like the covariances and ``active``
    pos = np.asarray(_POSITION)
    coverage = {
        "single_frame_95": inf.coverage_95(err[ok], est["covariance"][ok], active),
        "single_frame_95_position": inf.coverage_95(
            err[ok][:, pos], est["covariance"][ok][:, pos][:, :, pos], (True, True)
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
    fe = cat(lambda d: d.fused) - truth  # world frame (E, N, ψ)
    fe[:, 2] = sq.wrap_angle(fe[:, 2])
    Pf = cat(lambda d: d.fused_P)
    d2 = np.einsum("ni,ni->n", fe, np.linalg.solve(Pf, fe[..., None])[..., 0])
    coverage["fused_95"] = float(np.mean(d2 <= inf.CHI2_95[3]))
    return rows, coverage


def per_drive_record(drives: list[DriveResult]) -> dict:
    """``{drive: {frames, single/fused summaries and errors, flags}}`` (JSON-ready); the errors
    of every listed frame by field: ``{"lon_m": [...], "lat_m": [...], "heading_deg": [...]}``."""

    def record(d: DriveResult) -> dict:
        single = sq.errors_in_camera_frame(d.z, d.truth)
        fused = sq.errors_in_camera_frame(d.fused, d.truth)
        return {
            "frames": d.frames,
            "single": error_summary(_take(single, d.usable)),
            "fused": error_summary(fused),
            "single_errors": errors_record(single),
            "fused_errors": errors_record(fused),
            "usable": d.usable.tolist(),
            "accepted": d.accepted.tolist(),
            "reinit": d.reinit.tolist(),
        }

    return {d.drive: record(d) for d in drives}
