"""Sequence localization: an extended Kalman filter over a drive (paper §5: "resolve the
longitudinal ambiguity with sequences"; issue 6).

numpy only. It fuses the per-frame estimates of :mod:`hiacc_jax.inference` (pose + Laplace
covariance in the frame of each aligned satellite tile) with odometry from the drive's oxts
velocities.

Frames and units
----------------
* World: a fixed local metric frame, ``E`` east, ``N`` north (metres), heading ``ψ`` in radians,
  0 = east, counter-clockwise positive (oxts yaw convention). :func:`local_en_from_latlon` maps
  oxts lat/lon into it with the benchmark's Web-Mercator scale (a tile pixel is exactly
  0.195828508653 m there).
* State ``x = (E, N, ψ)`` of the **camera** (the left colour camera, 1.08 m ahead of and 0.26 m
  to the right of the GPS/IMU point). World poses are bare ``(..., 3)`` arrays in the order
  ``(E, N, ψ)``: a different frame from the tile-frame pose, and not in
  :data:`~hiacc_jax.pose.POSE_ORDER` (which orders the tile-frame pose only).
* Tile frame of one frame (reference spec §2.4, :mod:`hiacc_jax.data.kitti`): the aligned tile's
  centre is the prior camera position ``p_p`` and its ``+u`` axis points along the prior heading
  ``ψ_p``. A tile-frame pose is a :class:`~hiacc_jax.pose.Pose` ``(lon_m, lat_m, heading_deg)``
  (longitudinal forward, lateral **left**-positive, heading CCW); an estimate is the camera at
  ``ψ = ψ_p + h``, ``p = p_p + R(ψ)·(lon_m, lat_m)`` with ``R`` the CCW rotation:
  ``(lon_m, lat_m)`` is the offset from the tile centre in the camera's own heading frame. Where a
  bare array of it remains (a covariance) it is in :data:`~hiacc_jax.pose.POSE_ORDER` =
  ``(lon, lat, heading)``, metres and degrees.
  For a test-list frame with true camera pose ``(p*, ψ*)`` and labels ``(lon*, lat*, h*)`` the
  prior is ``ψ_p = ψ* − h*``, ``p_p = p* − R(ψ*)·(lon*, lat*)`` (:func:`tile_prior_from_truth`).
* Errors (:func:`errors_in_camera_frame`) are a :class:`~hiacc_jax.pose.Pose` too: the position
  error in the TRUE camera's heading frame, named ``lon_m`` / ``lat_m``.

Odometry: the oxts body velocities ``vf`` (forward), ``vl`` (left) and yaw rate ``wu`` refer to
the IMU; the camera at body offset ``r = (1.08, −0.26)`` (forward, left) moves with
``v_cam = v + ω × r = (vf + 0.26·ω, vl + 1.08·ω)``. The motion model integrates the mean of two
consecutive readings over ``dt`` at the mid-point heading.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path

import numpy as np

from hiacc_jax import constants
from hiacc_jax.config import check_numeric_fields
from hiacc_jax.data.kitti_layout import OXTS_FIELDS
from hiacc_jax.pose import Pose

#: Camera offset from the GPS/IMU point in the body frame (forward, left), metres.
CAMERA_FROM_IMU_FL_M = (constants.CAMERA_GPS_SHIFT_FORWARD_M, -constants.CAMERA_GPS_SHIFT_RIGHT_M)
#: χ² 99.9 % quantile with 3 degrees of freedom (default measurement gate).
CHI2_3_999 = 16.266236196238129

_I_LAT, _I_LON, _I_YAW = (
    OXTS_FIELDS.index("lat"),
    OXTS_FIELDS.index("lon"),
    OXTS_FIELDS.index("yaw"),
)
_I_VF, _I_VL, _I_WU = OXTS_FIELDS.index("vf"), OXTS_FIELDS.index("vl"), OXTS_FIELDS.index("wu")


def rot2(angle_rad):
    """CCW rotation matrices (..., 2, 2) of angles (...,) in radians."""
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)


def wrap_angle(a):
    """Angles wrapped to [−π, π)."""
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


# ----------------------------------------------------------------------------------------------
# Odometry and ground truth from oxts


def local_en_from_latlon(lat_deg, lon_deg, origin_latlon=None) -> np.ndarray:
    """(F, 2) E/N metres of lat/lon (F,) about ``origin_latlon`` (default the first fix):
    Web-Mercator metres scaled by cos(49.015°), the benchmark tiles' metric (see
    ``data.synthetic``)."""
    from hiacc_jax.data.satellite_tiles import MERCATOR_TO_GROUND_AT_BENCHMARK
    from hiacc_jax.mercator import latlon_to_mercator_m

    lat, lon = np.asarray(lat_deg, np.float64), np.asarray(lon_deg, np.float64)
    if origin_latlon is None:
        origin_latlon = (float(lat.reshape(-1)[0]), float(lon.reshape(-1)[0]))
    x, y = latlon_to_mercator_m(lat, lon)
    x0, y0 = latlon_to_mercator_m(*origin_latlon)
    k = MERCATOR_TO_GROUND_AT_BENCHMARK
    return np.stack([(x - x0) * k, (y - y0) * k], axis=-1)


@dataclass(frozen=True)
class Odometry:
    """Camera-point body velocities of a drive's F frames.

    Attributes: t_s (F,) timestamps (s); v_forward_mps, v_left_mps (F,) of the camera point;
    yaw_rate_radps (F,) CCW.
    """

    t_s: np.ndarray
    v_forward_mps: np.ndarray
    v_left_mps: np.ndarray
    yaw_rate_radps: np.ndarray

    def __len__(self) -> int:
        return len(self.t_s)


def odometry_from_oxts(
    oxts: np.ndarray, t_s, camera_from_imu_fl_m=CAMERA_FROM_IMU_FL_M
) -> Odometry:
    """Odometry of the camera point from oxts records (F, 30) and timestamps (F,) seconds."""
    oxts = np.asarray(oxts, np.float64)
    t = np.asarray(t_s, np.float64)
    if oxts.ndim != 2 or oxts.shape[1] != len(OXTS_FIELDS) or t.shape != (oxts.shape[0],):
        raise ValueError(
            f"need oxts (F, {len(OXTS_FIELDS)}) and t_s (F,), got {oxts.shape}, {t.shape}"
        )
    if np.any(np.diff(t) <= 0):
        k = int(np.argmax(np.diff(t) <= 0))
        raise ValueError(f"timestamps must increase: t[{k}]={t[k]} then t[{k + 1}]={t[k + 1]}")
    w = oxts[:, _I_WU]
    fwd, left = camera_from_imu_fl_m
    return Odometry(t, oxts[:, _I_VF] - left * w, oxts[:, _I_VL] + fwd * w, w)


def camera_pose_from_oxts(oxts: np.ndarray, origin_latlon=None) -> np.ndarray:
    """(F, 3) world camera poses (E, N, ψ) from the oxts GPS fix and yaw (the ground truth)."""
    oxts = np.asarray(oxts, np.float64)
    gps = local_en_from_latlon(oxts[:, _I_LAT], oxts[:, _I_LON], origin_latlon)
    yaw = oxts[:, _I_YAW]
    cam = gps + np.einsum("fij,j->fi", rot2(yaw), np.asarray(CAMERA_FROM_IMU_FL_M))
    return np.concatenate([cam, yaw[:, None]], axis=1)


def parse_timestamps(lines, source) -> np.ndarray:
    """KITTI ``timestamps.txt`` lines ``YYYY-MM-DD HH:MM:SS.fffffffff`` -> seconds from the
    first."""
    out = []
    for i, line in enumerate(lines):
        line = line.strip()
        if not line:
            continue
        try:
            date, frac = line.split(".") if "." in line else (line, "0")
            t = datetime.strptime(date, "%Y-%m-%d %H:%M:%S")
            out.append(t.timestamp() + float("0." + frac))
        except ValueError:
            raise ValueError(f"{source}:{i + 1}: not a timestamp: {line!r}") from None
    t = np.asarray(out, np.float64)
    return t - t[0] if t.size else t


def read_drive(root: str | os.PathLike, day: str, drive: str, frames=None):
    """Read a drive's oxts records and timestamps from the KITTI layout.

    Returns ``(frame names (F,), oxts (F, 30), t_s (F,))`` for ``frames`` (file stems, default all
    frames with an oxts file), in frame order."""
    from hiacc_jax.data.kitti_layout import read_oxts

    base = Path(root) / "raw_data" / day / drive / "oxts"
    stamps = base / "timestamps.txt"
    if not stamps.is_file():
        raise FileNotFoundError(f"oxts timestamps {stamps} do not exist")
    t_all = parse_timestamps(stamps.read_text().splitlines(), stamps)
    if frames is None:
        frames = sorted(p.stem for p in (base / "data").glob("*.txt"))
    frames = sorted(frames, key=int)
    idx = [int(f) for f in frames]
    if not frames or max(idx) >= len(t_all):
        raise ValueError(
            f"{stamps}: {len(t_all)} timestamps, frames {frames[:3]}...{frames[-1:]} asked"
        )
    oxts = np.stack([read_oxts(base / "data" / f"{f}.txt") for f in frames])
    return list(frames), oxts, t_all[idx]


# ----------------------------------------------------------------------------------------------
# Tile frame <-> world


def _require_pose(value, what: str) -> Pose:
    if not isinstance(value, Pose):
        raise TypeError(
            f"{what} must be a hiacc_jax.pose.Pose (lon_m, lat_m, heading_deg), got "
            f"{type(value).__name__}; a bare (..., 3) array in POSE_ORDER: Pose.from_array(a)"
        )
    return value


def tile_prior_from_truth(camera_pose_world, label: Pose):
    """World pose (..., 3) = (E, N, ψ) of an aligned tile's prior (centre, +u direction) from the
    true camera pose (..., 3) = (E, N, ψ) and the frame's label, a :class:`~hiacc_jax.pose.Pose`
    (metres, degrees) with (...,) fields: the camera's offset from the tile centre."""
    label = _require_pose(label, "label")
    cam = np.asarray(camera_pose_world, np.float64)
    lab = np.asarray(label.as_geometry(), np.float64)  # (lon m, lat m, heading rad)
    psi_p = cam[..., 2] - lab[..., 2]
    p_p = cam[..., :2] - np.einsum("...ij,...j->...i", rot2(cam[..., 2]), lab[..., :2])
    return np.concatenate([p_p, psi_p[..., None]], axis=-1)


def estimate_to_world(prior_pose_world, estimate: Pose, covariance=None):
    """World camera pose (and covariance) of a localizer estimate.

    Args:
      prior_pose_world: (..., 3) the tile's prior (E, N, ψ) (see :func:`tile_prior_from_truth`).
      estimate: :class:`~hiacc_jax.pose.Pose` with (...,) fields (m, m, deg), the camera's offset
        from the tile centre (``LocalizationResult.pose``).
      covariance: (..., 3, 3) its covariance in :data:`~hiacc_jax.pose.POSE_ORDER`
        (lon, lat, heading), m / m / deg (``LocalizationResult.covariance``).
    Returns:
      z (..., 3) = (E, N, ψ rad) and, if a covariance is given, R (..., 3, 3) over (E, N, ψ) =
      J Σ Jᵀ with J the Jacobian of the map (first order).
    """
    estimate = _require_pose(estimate, "estimate")
    prior = np.asarray(prior_pose_world, np.float64)
    su = np.asarray(estimate.lon_m, np.float64)
    sv = np.asarray(estimate.lat_m, np.float64)
    h = np.radians(np.asarray(estimate.heading_deg, np.float64))
    psi = prior[..., 2] + h
    c, s = np.cos(psi), np.sin(psi)
    e = prior[..., 0] + c * su - s * sv
    n = prior[..., 1] + s * su + c * sv
    z = np.stack([e, n, psi], axis=-1)
    if covariance is None:
        return z
    J = estimate_jacobian(prior, estimate)
    R = J @ np.asarray(covariance, np.float64) @ np.swapaxes(J, -1, -2)
    return z, 0.5 * (R + np.swapaxes(R, -1, -2))


def estimate_jacobian(prior_pose_world, estimate: Pose) -> np.ndarray:
    """(..., 3, 3) Jacobian of :func:`estimate_to_world` at ``estimate``: rows (E, N, ψ rad),
    columns in :data:`~hiacc_jax.pose.POSE_ORDER` (d/d lon_m, d/d lat_m, d/d heading_deg)."""
    estimate = _require_pose(estimate, "estimate")
    prior = np.asarray(prior_pose_world, np.float64)
    su = np.asarray(estimate.lon_m, np.float64)
    sv = np.asarray(estimate.lat_m, np.float64)
    psi = prior[..., 2] + np.radians(np.asarray(estimate.heading_deg, np.float64))
    c, s = np.cos(psi), np.sin(psi)
    d = math.pi / 180
    zero, one = np.zeros_like(psi), np.ones_like(psi)
    return np.stack(
        [
            np.stack([c, -s, (-s * su - c * sv) * d], -1),
            np.stack([s, c, (c * su - s * sv) * d], -1),
            np.stack([zero, zero, one * d], -1),
        ],
        -2,
    )


def world_to_estimate(prior_pose_world, pose_world) -> Pose:
    """Inverse of :func:`estimate_to_world` (without covariance): the
    :class:`~hiacc_jax.pose.Pose` (m, m, deg; (...,) fields) of world poses (..., 3) = (E, N, ψ)
    relative to the tile priors (..., 3)."""
    prior = np.asarray(prior_pose_world, np.float64)
    x = np.asarray(pose_world, np.float64)
    h = wrap_angle(x[..., 2] - prior[..., 2])
    d = x[..., :2] - prior[..., :2]
    local = np.einsum("...ji,...j->...i", rot2(x[..., 2]), d)  # R(ψ)ᵀ d = (lon, lat)
    return Pose(lon_m=local[..., 0], lat_m=local[..., 1], heading_deg=np.degrees(h))


def errors_in_camera_frame(pose_world, truth_world) -> Pose:
    """Errors of world poses (..., 3) = (E, N, ψ) against the truth (..., 3), as a
    :class:`~hiacc_jax.pose.Pose` with (...,) fields: the position error expressed in the TRUE
    camera's heading frame (``lon_m`` forward, ``lat_m`` positive left) and the heading error in
    degrees, wrapped to [−180, 180). ``.as_array()`` gives them in
    :data:`~hiacc_jax.pose.POSE_ORDER`."""
    x, t = np.asarray(pose_world, np.float64), np.asarray(truth_world, np.float64)
    d = np.einsum("...ji,...j->...i", rot2(t[..., 2]), x[..., :2] - t[..., :2])
    return Pose(
        lon_m=d[..., 0],
        lat_m=d[..., 1],
        heading_deg=np.degrees(wrap_angle(x[..., 2] - t[..., 2])),
    )



def uniform_prior_covariance(heading_rad: float, lon_m: float, lat_m: float, heading_deg: float):
    """(3, 3) world covariance (E, N, ψ) of a coarse prior whose error is uniform within
    ``±lon_m`` forward, ``±lat_m`` left (in its own heading frame, ``heading_rad``) and
    ``±heading_deg``: variance range²/3 per axis, the position part rotated into (E, N); with
    a 1e-6 m² floor on the position axes and 1e-8 rad² on the heading (a zero range stays
    invertible). The benchmark's tile priors are such priors over the model's search ranges."""
    c, s = math.cos(heading_rad), math.sin(heading_rad)
    rot = np.array([[c, -s], [s, c]])  # the prior's (forward, left) axes in (E, N)
    P = np.zeros((3, 3))
    P[:2, :2] = rot @ np.diag([lon_m**2 / 3, lat_m**2 / 3]) @ rot.T + np.eye(2) * 1e-6
    P[2, 2] = max(math.radians(heading_deg) ** 2 / 3, 1e-8)
    return P

# ----------------------------------------------------------------------------------------------
# The filter


@dataclass(frozen=True)
class KalmanConfig:
    """Noise model of the filter.

    Attributes:
      sigma_velocity_mps: odometry velocity noise, per body axis.
      sigma_yaw_rate_radps: odometry yaw-rate noise.
      sigma_walk_m, sigma_walk_rad: extra random walk per second (unmodelled motion).
      gate_chi2: reject a measurement whose innovation's squared Mahalanobis distance exceeds
        this (None: accept all). Default: χ²₃ 99.9 %.
      reinit_after: after this many consecutive gated-out measurements, re-initialise the state
        at the latest one (``x = z``, ``P = R + P_pred``): recovery from a wrong start (e.g. the
        first frame in a wrong local minimum), at the price of following a run of that many
        consistent outliers. None (default): never.
    """

    sigma_velocity_mps: float = 0.1
    sigma_yaw_rate_radps: float = math.radians(0.5)
    sigma_walk_m: float = 0.05
    sigma_walk_rad: float = math.radians(0.05)
    gate_chi2: float | None = CHI2_3_999
    reinit_after: int | None = None

    def __post_init__(self):
        check_numeric_fields(
            self,
            {
                "sigma_velocity_mps": "[0, inf)",
                "sigma_yaw_rate_radps": "[0, inf)",
                "sigma_walk_m": "[0, inf)",
                "sigma_walk_rad": "[0, inf)",
                "gate_chi2": "(0, inf)",
                "reinit_after": "[1, inf)",
            },
        )


def motion_model(x, v_forward, v_left, yaw_rate, dt, cfg: KalmanConfig):
    """The motion model over ``dt`` seconds with camera-point body velocities (mid-point
    heading): ``(x', F, Q)``, the predicted pose (3,) (E, N, ψ), its Jacobian ∂x'/∂x (3, 3)
    and the process noise (3, 3) (the odometry noise through its Jacobian, plus the random
    walk), so that ``P' = F P Fᵀ + Q``."""
    return motion_model_with_inputs(x, v_forward, v_left, yaw_rate, dt, cfg)[:3]


def motion_model_with_inputs(x, v_forward, v_left, yaw_rate, dt, cfg: KalmanConfig):
    """:func:`motion_model`'s ``(x', F, Q)`` and ``G`` (3, 3), the Jacobian of ``x'`` with
    respect to the odometry inputs (v_f, v_l, ω): how the prediction moves with a correction
    of the odometry (e.g. states for its scale and bias)."""
    x = np.asarray(x, np.float64)
    psi_m = x[2] + 0.5 * yaw_rate * dt
    c, s = math.cos(psi_m), math.sin(psi_m)
    dp = np.array([c * v_forward - s * v_left, s * v_forward + c * v_left]) * dt
    x_new = np.array([x[0] + dp[0], x[1] + dp[1], x[2] + yaw_rate * dt])
    dpsi = np.array([-dp[1], dp[0]])  # ∂dp/∂ψ
    F = np.eye(3)
    F[:2, 2] = dpsi
    G = np.zeros((3, 3))
    G[:2, 0] = np.array([c, s]) * dt
    G[:2, 1] = np.array([-s, c]) * dt
    G[:2, 2] = dpsi * 0.5 * dt
    G[2, 2] = dt
    Qu = np.diag(
        [cfg.sigma_velocity_mps**2, cfg.sigma_velocity_mps**2, cfg.sigma_yaw_rate_radps**2]
    )
    Qw = np.diag([cfg.sigma_walk_m**2, cfg.sigma_walk_m**2, cfg.sigma_walk_rad**2]) * abs(dt)
    return x_new, F, G @ Qu @ G.T + Qw, G


def predict(x, P, v_forward, v_left, yaw_rate, dt, cfg: KalmanConfig):
    """EKF prediction over ``dt`` seconds with camera-point body velocities (mid-point heading;
    :func:`motion_model`).

    x (3,) (E, N, ψ), P (3, 3). Returns (x', P')."""
    x_new, F, Q = motion_model(x, v_forward, v_left, yaw_rate, dt, cfg)
    P_new = F @ P @ F.T + Q
    return x_new, 0.5 * (P_new + P_new.T)


def update(x, P, z, R, cfg: KalmanConfig, H=None):
    """Kalman update with a pose measurement z (3,) (E, N, ψ), covariance R (3, 3).

    ``H`` (3, n): the measurement's Jacobian for a state x (n,) whose first three entries are
    the pose (z ≈ H x; e.g. a fix that also measures a bias state); None: the identity, z
    measures x (3,) directly (bit for bit the same arithmetic as without it).

    Returns (x', P', d², accepted): the innovation's squared Mahalanobis distance and whether it
    passed the gate (a rejected or non-finite measurement leaves x, P unchanged)."""
    z, R = np.asarray(z, np.float64), np.asarray(R, np.float64)
    if not (np.all(np.isfinite(z)) and np.all(np.isfinite(R))):
        return x, P, math.inf, False
    n = len(x)
    H = np.eye(3, n) if H is None else np.asarray(H, np.float64)
    y = z - H @ x
    y[2] = wrap_angle(y[2])
    S = H @ P @ H.T + R
    try:
        d2 = float(y @ np.linalg.solve(S, y))
    except np.linalg.LinAlgError:
        return x, P, math.inf, False
    if cfg.gate_chi2 is not None and d2 > cfg.gate_chi2:
        return x, P, d2, False
    Kg = np.linalg.solve(S, H @ P).T  # P Hᵀ S⁻¹ (P, S symmetric)
    x_new = x + Kg @ y
    x_new[2] = wrap_angle(x_new[2])
    I_KH = np.eye(n) - Kg @ H
    P_new = I_KH @ P @ I_KH.T + Kg @ R @ Kg.T  # Joseph form
    return x_new, 0.5 * (P_new + P_new.T), d2, True


@dataclass(frozen=True)
class FilterResult:
    """x (F, 3) filtered camera poses (E, N, ψ); P (F, 3, 3); x_pred, P_pred the predictions
    (before each frame's update; frame 0: the initial state); d2 (F,) innovation distances;
    accepted (F,) bool; reinit (F,) bool, the state was re-initialised at this frame's
    measurement (``KalmanConfig.reinit_after``)."""

    x: np.ndarray
    P: np.ndarray
    x_pred: np.ndarray
    P_pred: np.ndarray
    d2: np.ndarray
    accepted: np.ndarray
    reinit: np.ndarray


def run_filter(
    z, R, odometry: Odometry, x0, P0, cfg: KalmanConfig = KalmanConfig(), valid=None
) -> FilterResult:
    """Filter a drive: for every frame k, predict from k−1 with the odometry, then update with z[k].

    Args:
      z: (F, 3) per-frame world measurements (E, N, ψ); R: (F, 3, 3) their covariances.
      odometry: the drive's :class:`Odometry` (F frames).
      x0, P0: initial state (3,) and covariance (3, 3) at frame 0, before its measurement.
      valid: (F,) bool, measurements to use (default all finite ones).
    """
    z, R = np.asarray(z, np.float64), np.asarray(R, np.float64)
    F_ = len(odometry)
    if z.shape != (F_, 3) or R.shape != (F_, 3, 3):
        raise ValueError(
            f"need z ({F_}, 3) and R ({F_}, 3, 3) for {F_} odometry frames, "
            f"got {z.shape}, {R.shape}"
        )
    valid = np.ones(F_, bool) if valid is None else np.asarray(valid, bool)
    xs, Ps, xps, Pps = (
        np.zeros((F_, 3)),
        np.zeros((F_, 3, 3)),
        np.zeros((F_, 3)),
        np.zeros((F_, 3, 3)),
    )
    d2s, acc, reinit = np.full(F_, np.nan), np.zeros(F_, bool), np.zeros(F_, bool)
    rejected_run = 0
    x, P = np.asarray(x0, np.float64).copy(), np.asarray(P0, np.float64).copy()
    o = odometry
    for k in range(F_):
        if k > 0:
            dt = o.t_s[k] - o.t_s[k - 1]
            x, P = predict(
                x,
                P,
                0.5 * (o.v_forward_mps[k - 1] + o.v_forward_mps[k]),
                0.5 * (o.v_left_mps[k - 1] + o.v_left_mps[k]),
                0.5 * (o.yaw_rate_radps[k - 1] + o.yaw_rate_radps[k]),
                dt,
                cfg,
            )
        xps[k], Pps[k] = x, P
        if valid[k]:
            x, P, d2s[k], acc[k] = update(x, P, z[k], R[k], cfg)
            if acc[k]:
                rejected_run = 0
            elif np.isfinite(d2s[k]):
                rejected_run += 1
                if cfg.reinit_after is not None and rejected_run >= cfg.reinit_after:
                    x, P = z[k].copy(), 0.5 * (R[k] + R[k].T) + P
                    reinit[k], rejected_run = True, 0
        xs[k], Ps[k] = x, P
    return FilterResult(xs, Ps, xps, Pps, d2s, acc, reinit)


def dead_reckoning(odometry: Odometry, x0) -> np.ndarray:
    """(F, 3) poses integrated from ``x0`` with the odometry alone (the filter's motion model)."""
    x = np.asarray(x0, np.float64).copy()
    out = [x.copy()]
    o = odometry
    cfg = KalmanConfig()
    for k in range(1, len(o)):
        x, _ = predict(
            x,
            np.eye(3),
            0.5 * (o.v_forward_mps[k - 1] + o.v_forward_mps[k]),
            0.5 * (o.v_left_mps[k - 1] + o.v_left_mps[k]),
            0.5 * (o.yaw_rate_radps[k - 1] + o.yaw_rate_radps[k]),
            o.t_s[k] - o.t_s[k - 1],
            cfg,
        )
        out.append(x.copy())
    return np.stack(out)
