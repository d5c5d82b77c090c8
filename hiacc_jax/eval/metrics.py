"""Benchmark metrics (reference spec §11), plus medians and camera-position errors.

Pure numpy. Poses come in the normalised units of spec §2.4, one row per sample, in the order of
the data readers' ``pose`` field::

    pose[:, 0] = ŝu   longitudinal (forward) shift, metres = ŝu · shift_range_lon_m
    pose[:, 1] = ŝv   lateral shift, positive to the vehicle's left, metres = ŝv · shift_range_lat_m
    pose[:, 2] = θ̂    heading, degrees = θ̂ · rotation_range_deg, CCW as displayed

(The reference network returns ``(ŝv, ŝu, θ̂)``; reorder before calling.)

Two families of errors are computed and kept apart:

* **parameter errors** (spec §11, exactly as the reference): ``lateral = |sv − sv*|``,
  ``longitudinal = |su − su*|``, ``distance = ‖(sv, su) − (sv*, su*)‖``, the wrap-around azimuth
  error, and the "init" errors of the zero prediction. These compare pose *parameters*, each in its
  own heading frame: with a heading error a perfectly placed camera still shows a shift error.
* **camera-position errors** (``camera_`` prefix): the camera centre is computed from each pose in
  the fixed satellite frame (spec §2.4: ``u = su cos h − sv sin h``, ``v = −(sv cos h + su sin h)``,
  metres) and the difference is split into longitudinal / lateral components along the
  *ground-truth* heading. Reported beside the paper's numbers, never mixed in.

All percentages use strict ``<`` as the reference.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
from collections.abc import Mapping, Sequence

import numpy as np

from hiacc_jax.constants import ROTATION_RANGE_DEG, SHIFT_RANGE_LAT_M, SHIFT_RANGE_LON_M
from hiacc_jax.io import atomic_write_text
from hiacc_jax.pose import Pose, PoseScale

#: Thresholds of the paper's tables (metres and degrees); the joint metric pairs them in order.
DISTANCE_THRESHOLDS_M = (1.0, 3.0, 5.0)
ANGLE_THRESHOLDS_DEG = (1.0, 3.0, 5.0)


#: The benchmark's search ranges (20 m, 20 m, 10°): metres / degrees per normalised unit.
DEFAULT_SCALE = PoseScale(SHIFT_RANGE_LON_M, SHIFT_RANGE_LAT_M, ROTATION_RANGE_DEG)


def _as_poses(name: str, pose: np.ndarray) -> np.ndarray:
    arr = np.asarray(pose, dtype=np.float64)
    if arr.ndim == 1 and arr.shape[0] == 3:
        arr = arr[None]
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"{name} must have shape (N, 3) = (ŝu, ŝv, θ̂), got {arr.shape}")
    if arr.shape[0] == 0:
        raise ValueError(f"{name} is empty: no samples to evaluate")
    if not np.all(np.isfinite(arr)):
        bad = np.flatnonzero(~np.all(np.isfinite(arr), axis=1))
        raise ValueError(f"{name} has non-finite values in rows {bad[:10].tolist()}")
    return arr


def angle_error_deg(pred_deg: np.ndarray, gt_deg: np.ndarray) -> np.ndarray:
    """Wrap-around absolute angle difference in degrees, in [0, 180] (spec §11 exactly).

    ``x = |q − q*| mod 360``, replaced by ``360 − x`` where ``x > 180``.
    """
    diff = np.remainder(
        np.abs(np.asarray(pred_deg, np.float64) - np.asarray(gt_deg, np.float64)), 360.0
    )
    return np.where(diff > 180.0, 360.0 - diff, diff)


def pose_from_reference_order(out: np.ndarray) -> np.ndarray:
    """Reorder the reference network's test output ``(ŝv, ŝu, θ̂)`` (spec §8) to ``(ŝu, ŝv, θ̂)``."""
    arr = np.asarray(out)
    if arr.ndim < 1 or arr.shape[-1] != 3:
        raise ValueError(f"expected (..., 3) = (ŝv, ŝu, θ̂), got shape {arr.shape}")
    return arr[..., [1, 0, 2]]


def pose_to_metric(pose: np.ndarray, scale: PoseScale = DEFAULT_SCALE) -> np.ndarray:
    """Normalised poses (N, 3) → (N, 3) = (su m, sv m, heading deg), float64."""
    return Pose.from_normalized(_as_poses("pose", pose), scale).as_array()


def camera_position_sat_m(pose_metric: np.ndarray) -> np.ndarray:
    """Camera centre in the fixed satellite frame, metres, from metric poses (N, 3).

    Returns (N, 2) = (u, v) offsets from the satellite centre, metres (u right, v down), spec §2.4:
    ``u = su cos h − sv sin h``, ``v = −(sv cos h + su sin h)`` with ``h`` in radians.
    """
    return Pose.from_array(pose_metric).camera_px(1.0, 0.0)


def per_sample_errors(
    pred_pose: np.ndarray, gt_pose: np.ndarray, scale: PoseScale = DEFAULT_SCALE
) -> dict[str, np.ndarray]:
    """Per-sample errors, each (N,) float64.

    Args:
      pred_pose: (N, 3) predicted (ŝu, ŝv, θ̂), normalised units.
      gt_pose: (N, 3) ground truth, same units.
      scale: metres / degrees per normalised unit.

    Returns a dict with (metres or degrees):
      ``lateral_m, longitudinal_m, distance_m, angle_deg`` — parameter errors (spec §11);
      ``init_lateral_m, init_longitudinal_m, init_distance_m, init_angle_deg`` — the same for the
      zero prediction (``init_angle_deg`` is the wrapped error of 0°, equal to the reference's
      ``|q*|`` whenever ``|q*| ≤ 180°``);
      ``camera_longitudinal_m, camera_lateral_m`` — *signed* camera-centre error along / to the
      left of the ground-truth heading, and ``camera_distance_m``; ``init_camera_*`` likewise for
      the zero prediction.
    """
    pred = pose_to_metric(pred_pose, scale)
    gt = pose_to_metric(gt_pose, scale)
    if pred.shape != gt.shape:
        raise ValueError(f"pred_pose {pred.shape} and gt_pose {gt.shape} differ in shape")
    zero = np.zeros_like(gt)

    out: dict[str, np.ndarray] = {}
    for prefix, p in (("", pred), ("init_", zero)):
        d_lon = p[:, 0] - gt[:, 0]
        d_lat = p[:, 1] - gt[:, 1]
        out[prefix + "lateral_m"] = np.abs(d_lat)
        out[prefix + "longitudinal_m"] = np.abs(d_lon)
        out[prefix + "distance_m"] = np.sqrt(d_lat**2 + d_lon**2)
        out[prefix + "angle_deg"] = angle_error_deg(p[:, 2], gt[:, 2])

    h_gt = np.deg2rad(gt[:, 2])
    forward_uv = np.stack([np.cos(h_gt), -np.sin(h_gt)], axis=1)
    left_uv = np.stack([-np.sin(h_gt), -np.cos(h_gt)], axis=1)
    cam_gt = camera_position_sat_m(gt)
    for prefix, p in (("", pred), ("init_", zero)):
        err = camera_position_sat_m(p) - cam_gt
        out[prefix + "camera_longitudinal_m"] = np.sum(err * forward_uv, axis=1)
        out[prefix + "camera_lateral_m"] = np.sum(err * left_uv, axis=1)
        out[prefix + "camera_distance_m"] = np.linalg.norm(err, axis=1)
    return out


def _pct(mask: np.ndarray) -> float:
    return float(np.sum(mask) / mask.shape[0] * 100.0)


def _fmt_thr(x: float) -> str:
    return f"{x:g}"


def summarize(
    errors: Mapping[str, np.ndarray],
    distances_m: Sequence[float] = DISTANCE_THRESHOLDS_M,
    angles_deg: Sequence[float] = ANGLE_THRESHOLDS_DEG,
) -> dict[str, float]:
    """Aggregate per-sample errors (from :func:`per_sample_errors`) into a flat dict of floats.

    Keys (``X`` ∈ {"", "init_"}; ``d``, ``t`` thresholds written with ``%g``)::

      num_samples
      X mean_/median_ {distance_m, lateral_m, longitudinal_m, angle_deg}
      X distance_within_{d}m_pct, X lateral_within_{d}m_pct, X longitudinal_within_{d}m_pct
      X angle_within_{t}deg_pct
      X lateral_and_angle_within_{d}m_{t}deg_pct      (pairs (d_i, t_i), strict < on both)
      camera_ / init_camera_ {mean_, median_} {lateral_m, longitudinal_m, distance_m}   (|·|)
      camera_ / init_camera_ {lateral, longitudinal, distance}_within_{d}m_pct

    Percentages are in [0, 100] with strict ``<``.
    """
    if len(distances_m) != len(angles_deg):
        raise ValueError(
            f"distance and angle thresholds are paired for the joint metric; got "
            f"{len(distances_m)} distances and {len(angles_deg)} angles"
        )
    n = int(np.asarray(errors["lateral_m"]).shape[0])
    if n == 0:
        raise ValueError("no samples to summarize")
    res: dict[str, float] = {"num_samples": float(n)}
    for x in ("", "init_"):
        for q in ("distance_m", "lateral_m", "longitudinal_m", "angle_deg"):
            v = np.asarray(errors[x + q], np.float64)
            res[f"{x}mean_{q}"] = float(np.mean(v))
            res[f"{x}median_{q}"] = float(np.median(v))
        for d in distances_m:
            for q in ("distance", "lateral", "longitudinal"):
                res[f"{x}{q}_within_{_fmt_thr(d)}m_pct"] = _pct(np.asarray(errors[f"{x}{q}_m"]) < d)
        for t in angles_deg:
            res[f"{x}angle_within_{_fmt_thr(t)}deg_pct"] = _pct(
                np.asarray(errors[f"{x}angle_deg"]) < t
            )
        for d, t in zip(distances_m, angles_deg, strict=True):
            joint = (np.asarray(errors[f"{x}lateral_m"]) < d) & (
                np.asarray(errors[f"{x}angle_deg"]) < t
            )
            res[f"{x}lateral_and_angle_within_{_fmt_thr(d)}m_{_fmt_thr(t)}deg_pct"] = _pct(joint)
    for x in ("camera_", "init_camera_"):
        for q in ("lateral_m", "longitudinal_m", "distance_m"):
            v = np.abs(np.asarray(errors[x + q], np.float64))
            res[f"{x}mean_{q}"] = float(np.mean(v))
            res[f"{x}median_{q}"] = float(np.median(v))
        for d in distances_m:
            for q in ("lateral", "longitudinal", "distance"):
                v = np.abs(np.asarray(errors[f"{x}{q}_m"]))
                res[f"{x}{q}_within_{_fmt_thr(d)}m_pct"] = _pct(v < d)
    return res


def evaluate(
    pred_pose: np.ndarray, gt_pose: np.ndarray, scale: PoseScale = DEFAULT_SCALE
) -> tuple[dict[str, float], dict[str, np.ndarray]]:
    """:func:`per_sample_errors` then :func:`summarize`; returns (summary, per-sample errors)."""
    errors = per_sample_errors(pred_pose, gt_pose, scale)
    return summarize(errors), errors


# ----------------------------------------------------------------------------------------------
# Paper-style table


def format_paper_table(
    summaries: Mapping[str, Mapping[str, float]],
    style: str = "text",
    distances_m: Sequence[float] = DISTANCE_THRESHOLDS_M,
    angles_deg: Sequence[float] = ANGLE_THRESHOLDS_DEG,
    decimals: int = 2,
) -> str:
    """The paper's Table 1/2 layout: per split an init row and a prediction row.

    Columns: lateral within d m, longitudinal within d m (d ∈ distances_m), azimuth within t°
    (t ∈ angles_deg), percentages. ``summaries`` maps a split name ("Test1", "Test2", a Ford log)
    to a :func:`summarize` result. ``style`` is "text" (aligned columns) or "markdown".
    """
    if style not in ("text", "markdown"):
        raise ValueError(f"style must be 'text' or 'markdown', got {style!r}")
    if not summaries:
        raise ValueError("no summaries to tabulate")
    header = ["split", "rows"]
    header += [f"lat<{_fmt_thr(d)}m" for d in distances_m]
    header += [f"lon<{_fmt_thr(d)}m" for d in distances_m]
    header += [f"az<{_fmt_thr(t)}°" for t in angles_deg]
    rows: list[list[str]] = []
    for name, s in summaries.items():
        for x, label in (("init_", "init"), ("", "pred")):
            try:
                vals = [s[f"{x}lateral_within_{_fmt_thr(d)}m_pct"] for d in distances_m]
                vals += [s[f"{x}longitudinal_within_{_fmt_thr(d)}m_pct"] for d in distances_m]
                vals += [s[f"{x}angle_within_{_fmt_thr(t)}deg_pct"] for t in angles_deg]
            except KeyError as e:
                raise KeyError(
                    f"summary {name!r} lacks {e.args[0]!r}; was it made by summarize()?"
                ) from e
            rows.append([str(name), label] + [f"{v:.{decimals}f}" for v in vals])
    return _render(header, rows, style)


def format_error_table(
    summaries: Mapping[str, Mapping[str, float]], style: str = "text", decimals: int = 2
) -> str:
    """Means and medians per split: the parameter errors (spec §11) and, separately labelled,
    the camera-position errors in the fixed frame (``cam``); metres and degrees."""
    if style not in ("text", "markdown"):
        raise ValueError(f"style must be 'text' or 'markdown', got {style!r}")
    if not summaries:
        raise ValueError("no summaries to tabulate")
    cols = [
        ("lat", "lateral_m"),
        ("lon", "longitudinal_m"),
        ("dist", "distance_m"),
        ("az°", "angle_deg"),
        ("cam lat", "camera_lateral_m"),
        ("cam lon", "camera_longitudinal_m"),
        ("cam dist", "camera_distance_m"),
    ]
    header = ["split", "rows"] + [f"{stat} {c}" for c, _ in cols for stat in ("mean", "median")]
    rows = []
    for name, s in summaries.items():
        for x, label in (("init_", "init"), ("", "pred")):
            vals = []
            for _, key in cols:
                cam = key.startswith("camera_")
                for stat in ("mean", "median"):
                    k = f"{x}camera_{stat}_{key[7:]}" if cam else f"{x}{stat}_{key}"
                    if k not in s:
                        raise KeyError(f"summary {name!r} lacks {k!r}; was it made by summarize()?")
                    vals.append(f"{s[k]:.{decimals}f}")
            rows.append([str(name), label] + vals)
    return _render(header, rows, style)


def _render(header: list[str], rows: list[list[str]], style: str) -> str:
    if style == "markdown":
        sep = "|" + "|".join(["---"] * 2 + ["---:"] * (len(header) - 2)) + "|"
        lines = ["| " + " | ".join(header) + " |", sep]
        lines += ["| " + " | ".join(r) + " |" for r in rows]
        return "\n".join(lines) + "\n"
    widths = [max(len(r[i]) for r in [header] + rows) for i in range(len(header))]

    def fmt(r: list[str]) -> str:
        cells = [r[0].ljust(widths[0]), r[1].ljust(widths[1])]
        cells += [c.rjust(w) for c, w in zip(r[2:], widths[2:], strict=True)]
        return "  ".join(cells)

    lines = [fmt(header), "  ".join("-" * w for w in widths)] + [fmt(r) for r in rows]
    return "\n".join(lines) + "\n"


# ----------------------------------------------------------------------------------------------
# Writers (atomic: a crash mid-write leaves any earlier file intact)


def _json_safe(obj):
    if isinstance(obj, Mapping):
        return {str(k): _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_json_safe(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _json_safe(obj.tolist())
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None  # strict JSON has no NaN/inf
    return obj


def write_results_json(path: str | os.PathLike, results: Mapping) -> None:
    """Write ``results`` (e.g. {"Test1": summary, "config": {...}}) as strict JSON, atomically."""
    text = json.dumps(_json_safe(results), indent=2, sort_keys=False, allow_nan=False)
    atomic_write_text(path, text + "\n")


def write_results_csv(
    path: str | os.PathLike, summaries: Mapping[str, Mapping[str, float]]
) -> None:
    """One row per split: ``split`` then every summary key (the union, in first-seen order)."""
    if not summaries:
        raise ValueError("no summaries to write")
    keys: list[str] = []
    for s in summaries.values():
        keys += [k for k in s if k not in keys]
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["split"] + keys)
    for name, s in summaries.items():
        w.writerow([name] + [repr(float(s[k])) if k in s else "" for k in keys])
    atomic_write_text(path, buf.getvalue())


def write_per_sample_csv(
    path: str | os.PathLike,
    errors: Mapping[str, np.ndarray],
    pred_pose: np.ndarray | None = None,
    gt_pose: np.ndarray | None = None,
    names: Sequence[str] | None = None,
) -> None:
    """One row per sample: ``index``, optional ``name``, optional poses, then every error column."""
    cols = {k: np.asarray(v, np.float64) for k, v in errors.items()}
    n = {v.shape[0] for v in cols.values()}
    if len(n) != 1:
        raise ValueError(f"error columns have different lengths {sorted(n)}")
    (n,) = n
    extra: dict[str, np.ndarray] = {}
    for tag, pose in (("pred", pred_pose), ("gt", gt_pose)):
        if pose is not None:
            p = _as_poses(f"{tag}_pose", pose)
            if p.shape[0] != n:
                raise ValueError(f"{tag}_pose has {p.shape[0]} rows, errors have {n}")
            for j, c in enumerate(("su_norm", "sv_norm", "theta_norm")):
                extra[f"{tag}_{c}"] = p[:, j]
    if names is not None and len(names) != n:
        raise ValueError(f"{len(names)} names for {n} samples")
    header = ["index"] + (["name"] if names is not None else []) + list(extra) + list(cols)
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(header)
    for i in range(n):
        row = [str(i)] + ([names[i]] if names is not None else [])
        row += [repr(float(v[i])) for v in extra.values()]
        row += [repr(float(v[i])) for v in cols.values()]
        w.writerow(row)
    atomic_write_text(path, buf.getvalue())
