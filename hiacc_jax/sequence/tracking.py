"""Closed-loop tracking over a drive (issue 14): the filter's prediction is the localizer's prior.

For every frame ``k``:

1. predict the camera pose ``x⁻ = (E, N, ψ)`` and ``P⁻`` from frame ``k−1`` with the odometry
   (:func:`hiacc_jax.sequence.kalman.predict`);
2. cut the satellite tile around ``x⁻`` and rotate it so that ``ψ⁻`` points along ``+u``
   (:class:`TileCutter`: one orthophoto per drive, or on the KITTI benchmark each frame's own 512²
   north-up tile as a small map; :func:`hiacc_jax.data.satellite_tiles.cut_aligned_tile`); the
   tile is then exactly the reader's aligned tile for a prior at ``x⁻``, so the localizer's
   estimate is the camera's offset from ``x⁻`` in its heading frame;
3. localize with a search region that follows ``P⁻`` (:func:`search_ranges`: ``n_sigma``·σ per
   DoF in the tile frame, rounded up to one of a few levels so that few shapes compile, clipped
   to the ranges the model was trained for). The inference API has no per-call region: the
   region is the ``LMConfig``'s shift/rotation ranges, so each level is its own
   :class:`~hiacc_jax.inference.Localizer` with those ranges (:func:`localizer_with_ranges`,
   the same parameters);
4. skip a measurement flagged degenerate, off the map, outside the region or (dense search)
   ambiguous (:func:`measurement_flags`), else map it to the world frame with its covariance
   scaled by κ (:func:`hiacc_jax.sequence.kalman.estimate_to_world`) and update the filter, which
   gates it on the innovation's Mahalanobis distance (:func:`hiacc_jax.sequence.kalman.update`);
5. the track is lost (:func:`is_lost`) after ``lost_after`` missed frames in a row or when the
   position σ exceeds ``lost_sigma_m``; then (and from the first frame) every frame runs a dense
   search (``InferenceOptions(search="dense")``) over the model's full region around the frame's
   own coarse prior when the caller has one (GNSS, the benchmark's tile: ``coarse_prior``), else
   around ``x⁻``, until the track is confirmed: an unflagged dense fix is a candidate, carried
   forward by the odometry, and the state re-initialises at the newest fix (``x = z``,
   ``P = R``) once ``confirm_fixes`` candidates of the last ``confirm_window`` frames agree with
   each other (within ``confirm_radius_m`` and ``confirm_heading_deg``: the M-of-N track
   initiation of target tracking). One dense fix alone is not trusted: a wrong minimum of the
   cost is a confident wrong fix, and a tracker initialised there follows it (measured on a long
   synthetic drive: a first fix 22 m off, never recovered); frames apart rarely share a wrong
   minimum, though neighbouring frames can (same drive: a pair of wrong fixes agreed). Until
   then the state is dead-reckoned from the last estimate.

With ``coarse_prior_cov`` (GNSS, or the benchmark's tile centres with their uniform error) every
frame's coarse prior is also fused into the filter, ungated, right after step 1, and a lost track
is re-acquired from the fused state as soon as its ``n_sigma`` region fits the full model:
the priors' independent errors average down while the fixes narrow the region. With a second,
small-range model (``track_loc``) the tracking frames run on it only while the region fits
``track_fit_fraction`` of its ranges, on the full model before; its fixes get their own κ
(``track_kappa``), which in closed loop must account for their frame-to-frame correlation
(:func:`track_fix_correlation_time`). Between the two, a cascade of mid-range models
(``mid_locs``, e.g. ±5 m between a ±20 m first model and a ±2.5 m tracking model) takes the
frames whose region fits one of them but not the tracking model: the smallest that fits.

numpy only (the localizer is called through its public API). World poses are ``(E, N, ψ)``
arrays (:mod:`hiacc_jax.sequence.kalman`); tile-frame poses :class:`~hiacc_jax.pose.Pose`,
their bare arrays in :data:`~hiacc_jax.pose.POSE_ORDER` = (lon, lat, heading), m / m / deg.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from hiacc_jax import constants
from hiacc_jax.config import check_numeric_fields
from hiacc_jax.data.satellite_tiles import (
    MERCATOR_TO_GROUND_AT_BENCHMARK,
    TILE_PIXEL_MERCATOR_M,
    Orthophoto,
    cut_aligned_tile,
)
from hiacc_jax.mercator import latlon_to_mercator_m
from hiacc_jax.pose import Pose, PoseScale
from hiacc_jax.sequence import kalman as kf

_DEG = 180.0 / math.pi


# ----------------------------------------------------------------------------------------------
# The tile around a predicted pose


class TileCutter:
    """Aligned tiles around world camera poses from north-up georeferenced maps.

    Args:
      maps: one :class:`~hiacc_jax.data.satellite_tiles.Orthophoto` for the whole drive, or one
        per frame (KITTI: each frame's north-up tile as a small map,
        :func:`~hiacc_jax.data.satellite_tiles.frame_tile_orthophoto`).
      origin_latlon: (lat, lon) degrees of the world frame's origin (E = N = 0): the frame of
        :func:`hiacc_jax.sequence.kalman.local_en_from_latlon` (Web-Mercator metres × k).
      sat_side_px: side of the tiles fed to the localizer; the tile is cut at the benchmark's
        512 px over its 100.3 m and area-resized, as :class:`hiacc_jax.eval.prediction.
        ModelInputs` resizes the reader's tiles.
    """

    def __init__(self, maps, origin_latlon, sat_side_px: int):
        self.maps = [maps] if isinstance(maps, Orthophoto) else list(maps)
        if not self.maps or not all(isinstance(m, Orthophoto) for m in self.maps):
            raise TypeError("maps must be an Orthophoto or a non-empty sequence of them")
        x0, y0 = latlon_to_mercator_m(*origin_latlon)
        self.origin_mercator_m = (float(x0), float(y0))
        self.sat_side_px = int(sat_side_px)

    def cut(self, pose_world, frame: int = 0) -> tuple[np.ndarray, float]:
        """``(tile (S, S, 3) float32 [0, 1], valid fraction)`` of the aligned tile whose centre is
        the camera position of ``pose_world`` (3,) = (E, N, ψ) and whose ``+u`` is its heading;
        ``frame`` picks the map when there is one per frame."""
        m = self.maps[0] if len(self.maps) == 1 else self.maps[frame]
        k = MERCATOR_TO_GROUND_AT_BENCHMARK
        e, n, psi = (float(v) for v in pose_world)
        x = self.origin_mercator_m[0] + e / k
        y = self.origin_mercator_m[1] + n / k
        side = constants.KITTI_SAT_SIDE_PX
        tile, valid = cut_aligned_tile(m, x, y, psi, side, TILE_PIXEL_MERCATOR_M)
        if self.sat_side_px != side:
            interp = cv2.INTER_AREA if self.sat_side_px < side else cv2.INTER_LINEAR
            tile = cv2.resize(tile, (self.sat_side_px, self.sat_side_px), interpolation=interp)
        return tile, float(valid.mean())


# ----------------------------------------------------------------------------------------------
# The search region, the flags, the lost track


@dataclass(frozen=True)
class TrackerConfig:
    """Closed-loop settings.

    Attributes:
      n_sigma: the search region is ``n_sigma``·σ of the prediction per DoF.
      shift_levels_m, rotation_levels_deg: the allowed region half-sizes (each rounded up to the
        next level, clipped to the model's trained ranges; each level compiles once).
      lost_after: this many missed frames in a row (gated out or flagged) = lost track.
      lost_sigma_m: a position σ (largest axis) above this = lost track.
      max_ambiguity: a dense fix with ``refined_ambiguity`` above this is not used.
      confirm_fixes: this many mutually agreeing dense fixes (re)initialise the track (1: the
        first unflagged fix does); confirm_window: over the last this many frames;
        confirm_radius_m, confirm_heading_deg: what "agreeing" means, after carrying the older
        fix forward by the odometry.
      min_valid_fraction: a cut tile with less of its area on the map is not localized.
      kappa: covariance scale κ of the localizer's Laplace covariance (calibrated on a
        validation split; :func:`hiacc_jax.sequence.drive.calibrate_covariance`).
      track_fit_fraction: the tracking model (:func:`track`'s ``track_loc``) takes a frame
        only while the ``n_sigma`` region is within this fraction of its trained ranges (1: up
        to its edge; smaller keeps it away from the offsets at its range's edge, where a model
        trained for that range can find a confident wrong minimum one lane over).
      track_kappa: κ of the tracking frames run on the tracking model (:func:`track`'s
        ``track_loc``), calibrated on its own region; None: ``kappa``. A float scales the
        Laplace covariance; three floats (lon, lat, heading: :data:`~hiacc_jax.pose.POSE_ORDER`)
        scale each DoF's variance (``C_ij √(κ_i κ_j)``, the correlations kept): a per-DoF
        correlation time (:func:`track_fix_correlation_time` with ``per_dof=True``).
      track_response: the tracking model's response α (lon, lat, heading) to the offset of the
        truth from the tile centre (:func:`track_fix_response`); given, each of its fixes is
        corrected to ``offset / α`` with covariance ``C_ij / (α_i α_j)`` before κ: for a model
        whose estimate moves only a fraction α of the true offset, which would otherwise report
        much of the prediction back as a confident fix. None: α = 1.
      track_bias_sigma, track_bias_frames: a Gauss–Markov model of the tracking model's fix
        error bias (lon m, lat m, heading deg; :func:`track_fix_bias`): the filter carries the
        bias ``b`` (tile frame, the same order and units) as three more states, ``b_k = φ b_{k−1}
        + w`` with ``φ = exp(−1/track_bias_frames)`` per frame and stationary standard deviation
        ``track_bias_sigma``, and a tracking-model fix measures ``x + J b`` (``J`` the Jacobian of
        :func:`hiacc_jax.sequence.kalman.estimate_to_world`); its covariance (``track_kappa``)
        is then the rest of the error, not the whole. In closed loop the tiles are cut around
        predictions that the earlier fixes made, so a wrong minimum persists over tens of frames
        (measured: fix errors correlated over 12–50 frames, means up to 4.6 m laterally on a
        drive): white measurement noise, however scaled, is the wrong model for it. None (both):
        no bias states.
      full_model_tracking: with a tracking model (:func:`track`'s ``track_loc``), a tracking
        frame whose region does not fit it runs the full model (True), or is not localized at
        all (False: the filter goes on with the odometry and the fused coarse priors until the
        region fits; flagged ``"no_model_fits"``, not a miss). The full model's fixes in small
        regions can be worse than none (measured: the ±20 m demo model's lateral fixes 5–10 m
        off for 7 s of a drive's acquisition, where the priors alone converge).
      mid_dense: the mid-range models of :func:`track`'s ``mid_locs`` search their whole
        (clipped) region densely and refine the best candidates
        (:func:`dense_search_options`, as the lost-track search does) instead of starting the LM
        at the tile centre, and a fix flagged ambiguous (``max_ambiguity``) is skipped. In the
        acquisition the prediction can be further off than its σ says, and the LM from the
        tile centre then moves only part of the way (measured on the third world's first drive:
        a ±10 m model's fixes 5–10 m short along the road for 15 frames, each accepted, the
        track 6–7 m behind). With it (all mid-range models), on the ten closed-loop
        long-drive runs of docs/tracking.md (with ``odometry_error_sigma`` (0.02, 0.2) and
        ``border_fraction`` 0.9): p95 below 3 m on 9 of 10 (8 without), the longest stretch
        without a fix 12 frames (23), pooled coverage 0.956 (0.976); the ±10 m model alone
        (``(False, True)``) was no better. A tuple of bools chooses per mid-range model (same
        order as ``mid_locs``). False (default): the LM from the tile centre.
      mid_kappa: κ of each mid-range model of :func:`track`'s ``mid_locs`` (same order; each a
        float or three per DoF, as ``track_kappa``); None: ``kappa`` for all of them.
      border_fraction: a tracking-frame fix whose longitudinal or lateral offset from the tile
        centre is at least this fraction of its search region's half-size on that axis is not
        used (flagged ``"at_border"``, a miss): the estimate stopped at the region's edge, so
        the truth may lie beyond it, and a skipped fix lets the covariance, and with it the next
        region, grow. Measured on ten closed-loop long-drive runs (issue 14): fixes at ≥ 0.9 of
        the region were 0–112 per 290 frames with median errors 2–3.5 m on nine of them,
        against 0.3–0.6 m for the others. Skipping them (0.9) took the runs' p95 below 3 m
        on 8 of 10 (7 without), coverage in 90–98 % on 2 (3 without), and left one drive 56
        frames without a fix at the smallest region (docs/tracking.md). None (default): no such
        rule.
      region_sigma_cap: a tracking-frame fix's standard deviation per DoF is at most this
        multiple of the σ of a guess uniform over its search region (half-size / √3: ±5 m →
        2.89 m), the correlations kept (:func:`region_bounded_covariance`). A κ calibrated for
        correlated fixes (scaled by their correlation time) can give a small-region fix a σ
        larger than its whole region (measured: ~11 m for a ±5 m model's longitudinal fixes),
        so that right fixes after a wrong acquisition pull the filter back only over tens of
        frames. Measured with 1.0 on the third world's two drives and two seeds (docs/tracking.md):
        one acquisition's p95 3.60 → 0.79 m, another's wrong mid-range fixes locked the track
        9 m off for the whole drive, and the ellipses became too narrow on all four. None
        (default): no cap.
      odometry_error_sigma, odometry_error_frames: states for the odometry's own errors (two
        more states, estimated from the fixes with the pose): a speed-scale correction ``c``
        (true body velocity = odometry velocity · (1 + c)) and a yaw-rate correction ``d``
        (true yaw rate = odometry yaw rate + d, in deg/s here), each a Gauss–Markov process
        per frame with stationary standard deviation ``odometry_error_sigma`` (scale, deg/s)
        and correlation time ``odometry_error_frames`` (frames). An odometer's scale error and
        a gyro's bias are constant over minutes, so without these states the prediction runs
        ahead or behind the truth frame after frame and the filter settles where the fixes'
        pull balances that drift: measured on the third world's first drive (seed 1), the
        closed loop lagged 1.2–2 m longitudinally over frames 100–300 while the tracking
        model's fixes there were within ~0.5 m of the truth. With (0.02, 0.2) on the ten
        long-drive runs of the day's recommended command (docs/tracking.md): that drive's median
        1.89 → 0.81 m, medians below 1 m on all ten (nine before), the coverage pooled over
        them 0.850 → 0.915; where the odometry needs little correction the states absorb some
        of the fixes' correlated error (development drive medians +0.06–0.14 m). None (both,
        default): the odometry's errors are white noise only (``KalmanConfig.sigma_*``).
    """

    n_sigma: float = 3.0
    shift_levels_m: tuple[float, ...] = (2.5, 5.0, 10.0, 20.0)
    rotation_levels_deg: tuple[float, ...] = (2.5, 5.0, 10.0)
    lost_after: int = 5
    lost_sigma_m: float = 8.0
    max_ambiguity: float = 0.8
    min_valid_fraction: float = 0.5
    kappa: float = 1.0
    confirm_fixes: int = 2
    confirm_window: int = 10
    confirm_radius_m: float = 3.0
    confirm_heading_deg: float = 3.0
    track_kappa: float | tuple[float, float, float] | None = None
    track_fit_fraction: float = 1.0
    track_response: tuple[float, float, float] | None = None
    track_bias_sigma: tuple[float, float, float] | None = None
    track_bias_frames: tuple[float, float, float] | None = None
    full_model_tracking: bool = True
    mid_dense: bool | tuple[bool, ...] = False
    mid_kappa: tuple[float | tuple[float, float, float], ...] | None = None
    border_fraction: float | None = None
    region_sigma_cap: float | None = None
    odometry_error_sigma: tuple[float, float] | None = None
    odometry_error_frames: tuple[float, float] | None = None

    def __post_init__(self):
        if not isinstance(self.full_model_tracking, bool):
            v = self.full_model_tracking
            raise ValueError(f"TrackerConfig.full_model_tracking must be a bool, got {v!r}")
        md = self.mid_dense
        if not isinstance(md, bool):
            if not (isinstance(md, (tuple, list)) and md and all(isinstance(v, bool)
                                                                  for v in md)):  # fmt: skip
                raise ValueError("TrackerConfig.mid_dense must be a bool or a non-empty tuple of "
                                 f"bools (one per mid-range model), got {md!r}")  # fmt: skip
            object.__setattr__(self, "mid_dense", tuple(md))
        for sigma, frames in (("track_bias_sigma", "track_bias_frames"),
                              ("odometry_error_sigma", "odometry_error_frames")):  # fmt: skip
            if (getattr(self, sigma) is None) != (getattr(self, frames) is None):
                raise ValueError(
                    f"TrackerConfig.{sigma} and {frames} go together (both or None)"
                )
        for name, positive, n, what in (
            ("track_bias_sigma", False, 3, "lon, lat, heading"),
            ("track_bias_frames", True, 3, "lon, lat, heading"),
            ("odometry_error_sigma", False, 2, "speed scale, yaw rate deg/s"),
            ("odometry_error_frames", True, 2, "speed scale, yaw rate"),
        ):
            v = getattr(self, name)
            if v is None:
                continue
            a = np.asarray(v, np.float64)
            ok = a.shape == (n,) and np.all(np.isfinite(a))
            if not (ok and np.all(a > 0 if positive else a >= 0)):
                raise ValueError(
                    f"TrackerConfig.{name} must be {['two', 'three'][n - 2]} finite values "
                    f"{'> 0' if positive else '>= 0'} ({what}), got {v!r}"
                )
            object.__setattr__(self, name, tuple(float(x) for x in a))
        if not (math.isfinite(self.track_fit_fraction) and 0 < self.track_fit_fraction <= 1):
            raise ValueError(
                f"TrackerConfig.track_fit_fraction must be in (0, 1], got {self.track_fit_fraction}"
            )
        if self.track_kappa is not None:
            object.__setattr__(self, "track_kappa", _checked_kappa(self.track_kappa,
                                                                   "track_kappa"))  # fmt: skip
        if self.mid_kappa is not None:
            if isinstance(self.mid_kappa, (str, bytes)) or not hasattr(self.mid_kappa, "__len__"):
                raise ValueError(f"TrackerConfig.mid_kappa must be a sequence of κ (one per "
                                 f"mid-range model) or None, got {self.mid_kappa!r}")  # fmt: skip
            object.__setattr__(self, "mid_kappa", tuple(
                _checked_kappa(v, f"mid_kappa[{i}]") for i, v in enumerate(self.mid_kappa)))
        if self.track_response is not None:
            a = np.asarray(self.track_response, np.float64)
            if a.shape != (3,) or not (np.all(np.isfinite(a)) and np.all(a > 0)):
                raise ValueError(
                    "TrackerConfig.track_response must be three values > 0 (lon, lat, heading) "
                    f"or None, got {self.track_response!r}"
                )
            object.__setattr__(self, "track_response", tuple(float(v) for v in a))
        check_numeric_fields(
            self,
            {
                "n_sigma": "(0, inf)",
                "lost_sigma_m": "(0, inf)",
                "kappa": "(0, inf)",
                "lost_after": "[1, inf)",
                "max_ambiguity": "[0, 1]",
                "min_valid_fraction": "[0, 1]",
                "confirm_fixes": "[1, inf)",
                "confirm_window": "[1, inf)",
                "confirm_radius_m": "(0, inf)",
                "confirm_heading_deg": "(0, inf)",
                "border_fraction": "(0, 1]",
                "region_sigma_cap": "(0, inf)",
            },
        )
        for name in ("lost_after", "confirm_fixes", "confirm_window"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool):
                raise ValueError(f"TrackerConfig.{name} must be an int >= 1, got {v!r}")
        if self.confirm_fixes > self.confirm_window:
            raise ValueError(
                f"TrackerConfig.confirm_fixes={self.confirm_fixes} cannot exceed "
                f"confirm_window={self.confirm_window} (the candidates are kept that long)"
            )
        for name in ("shift_levels_m", "rotation_levels_deg"):
            v = tuple(getattr(self, name))
            if not v or any(not (math.isfinite(x) and x > 0) for x in v) or list(v) != sorted(v):
                raise ValueError(f"TrackerConfig.{name} must be increasing and > 0, got {v}")


def _checked_kappa(value, name: str):
    """A κ of :class:`TrackerConfig`: a float > 0, or three > 0 (lon, lat, heading) as a tuple
    (hashable and JSON-friendly); a ValueError naming the field otherwise."""
    tk = np.asarray(value, np.float64)
    if tk.shape not in ((), (3,)) or not (np.all(np.isfinite(tk)) and np.all(tk > 0)):
        raise ValueError(
            f"TrackerConfig.{name} must be > 0, three values > 0 (lon, lat, heading) or None, "
            f"got {value!r}"
        )
    return tuple(float(v) for v in tk) if tk.shape == (3,) else value


def covariance_in_tile_frame(P_world, heading_rad: float) -> np.ndarray:
    """(3, 3) covariance in :data:`~hiacc_jax.pose.POSE_ORDER` (lon m, lat m, heading deg) of a
    world covariance ``P_world`` (3, 3) over (E, N, ψ rad), in the frame of a tile aligned at
    heading ``heading_rad`` (lon = forward, lat = left: ``(lon, lat) = R(ψ)ᵀ (dE, dN)``)."""
    c, s = math.cos(heading_rad), math.sin(heading_rad)
    J = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, _DEG]])
    return J @ np.asarray(P_world, np.float64) @ J.T


def _level(want: float, levels: Sequence[float], top: float) -> float:
    for lv in levels:
        if lv >= want and lv <= top:
            return float(lv)
    return float(top)


def search_ranges(P_world, heading_rad: float, trained: PoseScale, cfg: TrackerConfig):
    """The search region (a :class:`~hiacc_jax.pose.PoseScale`) for a prediction with covariance
    ``P_world`` (3, 3) (E, N, ψ) at heading ``heading_rad``: per DoF ``n_sigma``·σ in the tile
    frame, rounded up to the next of ``cfg``'s levels, at most the ``trained`` range."""
    sd = _region_half_sizes(P_world, heading_rad, cfg)
    return PoseScale(
        _level(sd[0], cfg.shift_levels_m, trained.lon_m),
        _level(sd[1], cfg.shift_levels_m, trained.lat_m),
        _level(sd[2], cfg.rotation_levels_deg, trained.heading_deg),
    )


def _region_half_sizes(P_world, heading_rad: float, cfg: TrackerConfig) -> np.ndarray:
    """``n_sigma``·σ of ``P_world`` per DoF in the tile frame (lon m, lat m, heading deg)."""
    S = covariance_in_tile_frame(P_world, heading_rad)
    return np.sqrt(np.maximum(np.diag(S), 0.0)) * cfg.n_sigma


def _fits(P_world, heading_rad: float, trained: PoseScale, cfg: TrackerConfig,
          fraction: float = 1.0) -> bool:  # fmt: skip
    """Whether the ``n_sigma``·σ region of ``P_world`` lies within ``fraction`` × the
    ``trained`` ranges."""
    sd = _region_half_sizes(P_world, heading_rad, cfg) / fraction
    return bool(sd[0] <= trained.lon_m and sd[1] <= trained.lat_m and sd[2] <= trained.heading_deg)


def localizer_with_ranges(loc, ranges: PoseScale):
    """The localizer ``loc`` with its search region (``LMConfig`` ranges) set to ``ranges``: the
    same parameters (the inference API takes the region from the config only)."""
    lm = loc.config.lm.replace(
        shift_range_lon_m=ranges.lon_m,
        shift_range_lat_m=ranges.lat_m,
        rotation_range_deg=ranges.heading_deg,
    )
    return dataclasses.replace(loc, config=dataclasses.replace(loc.config, lm=lm))


def scale_covariance(cov, kappa) -> np.ndarray:
    """``cov`` (..., 3, 3) scaled by κ: a scalar multiplies it, three values (one per DoF, in
    ``cov``'s order) scale each variance, ``C_ij √(κ_i κ_j)`` (the correlations kept)."""
    cov = np.asarray(cov, np.float64)
    k = np.asarray(kappa, np.float64)
    if k.ndim == 0:
        return cov * k
    s = np.sqrt(k)
    return cov * s[:, None] * s[None, :]


def region_bounded_covariance(cov, ranges: PoseScale, cap: float | None) -> np.ndarray:
    """``cov`` (3, 3) (lon, lat, heading: m, m, deg) with each DoF's σ at most ``cap`` × the σ
    of a guess uniform over ``ranges`` (half-size / √3), the correlations kept (both rows and
    columns of a capped DoF scaled); ``cap`` None: ``cov`` unchanged."""
    cov = np.asarray(cov, np.float64)
    if cap is None:
        return cov
    bound = cap * np.array([ranges.lon_m, ranges.lat_m, ranges.heading_deg]) / math.sqrt(3.0)
    sd = np.sqrt(np.maximum(np.diag(cov), 0.0))
    d = np.where(sd > bound, bound / np.maximum(sd, 1e-300), 1.0)
    return cov * d[:, None] * d[None, :]


def measurement_flags(result, index: int = 0, max_ambiguity: float = 1.0) -> list[str]:
    """Why sample ``index`` of a :class:`~hiacc_jax.inference.LocalizationResult` must not update
    the filter (empty: usable): ``degenerate``, ``left_map``, ``left_region``, ``ambiguous``
    (dense search: ``refined_ambiguity`` above ``max_ambiguity``), ``non_finite``.

    The refined ratio, not the dense one: with raw RGB features the dense costs' c₁/c₂ was 0.95
    on a correct, unique fix of the textured plane of tests/test_tracking.py (the refined ratio
    0.11); a repeated texture drives both towards 1."""
    out = []
    for name in ("degenerate", "left_map", "left_region"):
        if bool(np.asarray(getattr(result, name))[index]):
            out.append(name)
    amb = float(np.asarray(result.refined_ambiguity)[index])
    if math.isfinite(amb) and amb > max_ambiguity:
        out.append("ambiguous")
    pose = np.asarray(result.pose.as_array())[index]
    cov = np.asarray(result.covariance)[index]
    if not (np.all(np.isfinite(pose)) and np.all(np.isfinite(cov))) and "degenerate" not in out:
        out.append("non_finite")
    return out


def at_region_border(result, ranges: PoseScale, fraction: float | None, index: int = 0) -> bool:
    """Whether sample ``index``'s estimate lies at ≥ ``fraction`` of the search region
    ``ranges`` from the tile centre, longitudinally or laterally (False for ``fraction`` None;
    :attr:`TrackerConfig.border_fraction`)."""
    if fraction is None:
        return False
    lon, lat = (float(v) for v in np.asarray(result.pose.as_array())[index][:2])
    return abs(lon) >= fraction * ranges.lon_m or abs(lat) >= fraction * ranges.lat_m


def is_lost(missed_in_a_row: int, P_world, cfg: TrackerConfig) -> bool:
    """Lost track: ``cfg.lost_after`` missed frames in a row, or a position σ (the covariance's
    largest axis) above ``cfg.lost_sigma_m``."""
    P2 = np.asarray(P_world, np.float64)[:2, :2]
    sigma = math.sqrt(max(float(np.linalg.eigvalsh(0.5 * (P2 + P2.T))[-1]), 0.0))
    return missed_in_a_row >= cfg.lost_after or not sigma <= cfg.lost_sigma_m


class _Candidates:
    """The unconfirmed dense fixes of a lost track (world poses (E, N, ψ)), each carried forward
    frame by frame by the odometry (mean only), with the frame it was taken at."""

    def __init__(self, cfg: TrackerConfig):
        self.cfg = cfg
        self.items: list[tuple[int, np.ndarray]] = []

    def predict(self, vf, vl, w, dt, kcfg) -> None:
        zero = np.zeros((3, 3))
        self.items = [(k, kf.predict(z, zero, vf, vl, w, dt, kcfg)[0]) for k, z in self.items]

    def confirmed(self, k: int, z) -> bool:
        """Add the fix ``z`` of frame ``k``; True when it and ``confirm_fixes − 1`` kept ones
        agree (then the candidates are cleared)."""
        c = self.cfg
        self.items = [(j, y) for j, y in self.items if k - j < c.confirm_window]
        z = np.asarray(z, np.float64)
        agree = sum(
            1
            for _, y in self.items
            if math.hypot(y[0] - z[0], y[1] - z[1]) <= c.confirm_radius_m
            and abs(math.degrees(float(kf.wrap_angle(y[2] - z[2])))) <= c.confirm_heading_deg
        )
        if agree + 1 >= c.confirm_fixes:
            self.items = []
            return True
        self.items.append((k, z.copy()))
        return False


# ----------------------------------------------------------------------------------------------
# The loop


@dataclass
class TrackResult:
    """One tracked drive. World arrays (E, N, ψ); per frame k of F:

    x, P: the filtered state; x_pred, P_pred: the prediction; search_centre: the pose the tile
    was cut around (the prediction, or the frame's coarse prior for a lost track's dense search);
    z, R: the measurement in the world frame (NaN where none); d2: its innovation distance;
    accepted: it updated the filter; reinit: the state was (re)initialised by a dense fix
    (confirmed by ``confirm_fixes`` agreeing ones; an unconfirmed one is flagged "unconfirmed");
    dense: the lost-track dense search ran (the full model over its whole region; a
    ``TrackerConfig.mid_dense`` frame's search is not counted here); ranges (F, 3): the region
    used (lon m, lat m, heading deg);
    flags: why a measurement was skipped ("gated" for a gate rejection); prior_fused: the
    frame's coarse prior updated the filter (``coarse_prior_cov``); reacquired: a lost track
    resumed tracking from the fused state (no dense fix); on_track_model: the frame ran on the
    tracking model (``track_loc``, its region fitting); mid_model (F,) int: the index into
    ``mid_locs`` of the mid-range model the frame ran on, −1 where none did; bias (F, 3): the
    filtered fix bias (lon m, lat m, heading deg; NaN without
    ``TrackerConfig.track_bias_sigma``); odometry_correction (F, 2): the filtered odometry
    speed-scale correction and yaw-rate correction in deg/s (NaN without
    ``TrackerConfig.odometry_error_sigma``); ambiguity (F,): the localizer's refined ambiguity
    ratio of the frame's dense search (the lost-track search or ``TrackerConfig.mid_dense``;
    what ``max_ambiguity`` is compared with), NaN where the LM from the tile centre ran or
    nothing was localized.
    """

    x: np.ndarray
    P: np.ndarray
    x_pred: np.ndarray
    P_pred: np.ndarray
    search_centre: np.ndarray
    z: np.ndarray
    R: np.ndarray
    d2: np.ndarray
    accepted: np.ndarray
    reinit: np.ndarray
    dense: np.ndarray
    ranges: np.ndarray
    flags: list[list[str]]
    prior_fused: np.ndarray | None = None
    reacquired: np.ndarray | None = None
    on_track_model: np.ndarray | None = None
    bias: np.ndarray | None = None
    mid_model: np.ndarray | None = None
    odometry_correction: np.ndarray | None = None
    ambiguity: np.ndarray | None = None


def _odometry_step(odo: kf.Odometry, k: int):
    return (
        0.5 * (odo.v_forward_mps[k - 1] + odo.v_forward_mps[k]),
        0.5 * (odo.v_left_mps[k - 1] + odo.v_left_mps[k]),
        0.5 * (odo.yaw_rate_radps[k - 1] + odo.yaw_rate_radps[k]),
        odo.t_s[k] - odo.t_s[k - 1],
    )


def _record(out: TrackResult, k: int, filt: _TrackFilter) -> None:
    """Frame ``k``'s filtered state into ``out``."""
    out.x[k], out.P[k] = filt.x, filt.P
    out.bias[k], out.odometry_correction[k] = filt.bias, filt.odometry_correction


class _TrackFilter:
    """The tracker's state: the camera pose ``x`` (E, N, ψ) with covariance ``P``; with a
    fix-bias model (``TrackerConfig.track_bias_*``) the tracking model's fix bias ``b`` (lon m,
    lat m, heading deg, tile frame), and with an odometry-error model
    (``TrackerConfig.odometry_error_*``) the odometry's speed-scale and yaw-rate corrections
    ``(c, d)`` (d in rad/s here), all estimated jointly with the pose (state order: pose, b,
    (c, d)). Without either every step is :func:`hiacc_jax.sequence.kalman.predict` /
    :func:`~hiacc_jax.sequence.kalman.update` exactly."""

    def __init__(self, x0, P0, cfg: TrackerConfig):
        x0, P0 = np.asarray(x0, np.float64).copy(), np.asarray(P0, np.float64).copy()
        self.biased = cfg.track_bias_sigma is not None
        self.odometry_states = cfg.odometry_error_sigma is not None
        self.pose_only = not (self.biased or self.odometry_states)
        if self.pose_only:
            self.s, self.S = x0, P0
            return
        var, phi = [np.zeros(0)], [np.zeros(0)]
        if self.biased:
            var.append(np.asarray(cfg.track_bias_sigma, np.float64) ** 2)
            phi.append(np.exp(-1.0 / np.asarray(cfg.track_bias_frames, np.float64)))
        if self.odometry_states:
            sd = np.asarray(cfg.odometry_error_sigma, np.float64) * np.array([1.0, math.pi / 180])
            var.append(sd**2)
            phi.append(np.exp(-1.0 / np.asarray(cfg.odometry_error_frames, np.float64)))
        var, self.phi = np.concatenate(var), np.concatenate(phi)
        self.q_extra = var * (1.0 - self.phi**2)  # the stationary variance kept
        self.io = 3 + (3 if self.biased else 0)  # where (c, d) start
        self.s = np.concatenate([x0, np.zeros(len(var))])
        self.S = np.zeros((3 + len(var), 3 + len(var)))
        self.S[:3, :3], self.S[3:, 3:] = P0, np.diag(var)

    @property
    def x(self) -> np.ndarray:
        return self.s[:3].copy()

    @property
    def P(self) -> np.ndarray:
        return self.S[:3, :3].copy()

    @property
    def bias(self) -> np.ndarray:
        """(3,) the fix bias (lon m, lat m, heading deg); NaN without the bias model."""
        return self.s[3:6].copy() if self.biased else np.full(3, np.nan)

    @property
    def odometry_correction(self) -> np.ndarray:
        """(2,) the odometry's speed-scale correction and yaw-rate correction (deg/s); NaN
        without the odometry-error model."""
        if not self.odometry_states:
            return np.full(2, np.nan)
        c, d = self.s[self.io : self.io + 2]
        return np.array([c, math.degrees(d)])

    def predict(self, vf, vl, w, dt, kcfg: kf.KalmanConfig) -> None:
        if self.pose_only:
            self.s, self.S = kf.predict(self.s, self.S, vf, vl, w, dt, kcfg)
            return
        c, d = self.s[self.io : self.io + 2] if self.odometry_states else (0.0, 0.0)
        vf_c, vl_c, w_c = vf * (1.0 + c), vl * (1.0 + c), w + d
        x_new, F, Q, G = kf.motion_model_with_inputs(self.s[:3], vf_c, vl_c, w_c, dt, kcfg)
        n = len(self.s)
        A = np.zeros((n, n))
        A[:3, :3], A[3:, 3:] = F, np.diag(self.phi)
        if self.odometry_states:  # ∂x'/∂c, ∂x'/∂d through the corrected inputs
            A[:3, self.io] = G[:, 0] * vf + G[:, 1] * vl
            A[:3, self.io + 1] = G[:, 2]
        S = A @ self.S @ A.T
        S[:3, :3] += Q
        S[3:, 3:] += np.diag(self.q_extra)
        self.s = np.concatenate([x_new, self.phi * self.s[3:]])
        self.S = 0.5 * (S + S.T)

    def update(self, z, R, kcfg: kf.KalmanConfig, bias_jacobian=None):
        """Update with a pose measurement ``z`` (E, N, ψ), covariance ``R``; ``bias_jacobian``
        (3, 3): the fix measures ``x + J b`` (a tracking-model fix), None: ``x`` alone.
        Returns ``(d², accepted)`` as :func:`hiacc_jax.sequence.kalman.update`."""
        H = None
        if not self.pose_only:
            H = np.zeros((3, len(self.s)))
            H[:, :3] = np.eye(3)
        if bias_jacobian is not None:
            if not self.biased:
                raise ValueError("_TrackFilter.update: a bias Jacobian needs the bias model")
            H[:, 3:6] = bias_jacobian
        self.s, self.S, d2, ok = kf.update(self.s, self.S, z, R, kcfg, H)
        return d2, ok

    def reset(self, x, P) -> None:
        """(Re)initialise the pose at ``x``, ``P`` (a confirmed dense fix); the fix bias and the
        odometry corrections keep their estimates, uncorrelated with the new pose."""
        if self.pose_only:
            self.s, self.S = np.asarray(x, np.float64).copy(), np.asarray(P, np.float64).copy()
            return
        self.s[:3] = x
        self.S[:3, :3] = P
        self.S[:3, 3:] = 0.0
        self.S[3:, :3] = 0.0


def check_cascade(loc, mid_locs: Sequence, track_loc) -> None:
    """The cascade of :func:`track`: the models' trained ranges (``LMConfig``) must nest, the
    tracking model's ≤ each mid-range model's (listed from the smallest up) ≤ the full model's,
    per DoF; a ValueError naming the pair otherwise (a model that could never take a frame, or
    one tried before a smaller one). Without mid-range models nothing is asked of the pair."""
    if not mid_locs:
        return
    chain = [("track_loc", track_loc)] + [(f"mid_locs[{i}]", m) for i, m in enumerate(mid_locs)]
    chain = [(n, PoseScale.of(m.config.lm)) for n, m in [*chain, ("loc", loc)]]
    for (na, a), (nb, b) in zip(chain[:-1], chain[1:], strict=True):
        if not (a.lon_m <= b.lon_m and a.lat_m <= b.lat_m and a.heading_deg <= b.heading_deg):
            raise ValueError(
                f"track: {na}'s trained ranges {a} exceed {nb}'s {b}; mid_locs go from the "
                "smallest ranges up, between track_loc's and loc's"
            )


def dense_search_options(loc, options):
    """``options`` (:class:`~hiacc_jax.inference.InferenceOptions`) turned into a dense search
    over ``loc``'s whole region from one start (the search replaces the starts), without early
    stopping; on the coarsest of ``loc``'s LM levels when ``search_config.level`` is not one of
    them (e.g. raw RGB on levels (1, 2))."""
    dense = options.replace(search="dense", starts=((0.0, 0.0, 0.0),), early_stop=False)
    levels = tuple(loc.config.lm.levels)
    if dense.search_config.level not in levels:
        sc = dataclasses.replace(dense.search_config, level=min(levels))
        dense = dense.replace(search_config=sc)
    return dense


def track(
    loc,
    ground: Callable[[int], tuple[np.ndarray, np.ndarray]],
    cutter: TileCutter,
    odometry: kf.Odometry,
    x0,
    P0,
    kcfg: kf.KalmanConfig | None = None,
    cfg: TrackerConfig | None = None,
    options=None,
    measure: Callable | None = None,
    progress: bool = False,
    coarse_prior: Callable[[int], np.ndarray] | None = None,
    track_loc=None,
    coarse_prior_cov: Callable[[int], np.ndarray] | None = None,
    mid_locs: Sequence = (),
) -> TrackResult:
    """Track a drive of F frames in closed loop (module docstring).

    Args:
      loc: a :class:`~hiacc_jax.inference.Localizer`; its ``LMConfig`` ranges are the largest
        region (what it was trained for), used by the dense search.
      ground: ``k -> (grd (H, W, 3) float32 [0, 1], K (3, 3))`` of frame k.
      cutter: the :class:`TileCutter` of the drive.
      odometry: the drive's camera-point odometry (F frames).
      x0, P0: the coarse initial pose (3,) (E, N, ψ) and its covariance (3, 3): where frame 0's
        dense search is centred.
      kcfg: the filter's noise model and gate (``reinit_after`` is not used: :func:`is_lost`).
      options: :class:`~hiacc_jax.inference.InferenceOptions` of the tracking (``search="none"``)
        frames; the dense ones use ``options.replace(search="dense")`` minus the starts, on
        the coarsest of the model's LM levels when ``search_config.level`` is not one of them.
      measure: test hook ``(k, result, mode) -> result`` applied to every localizer result.
      coarse_prior: ``k -> (3,)`` world pose (E, N, ψ) of frame k's own coarse prior (what the
        vehicle has without the tracker: GNSS, or on the benchmark the frame's tile centre),
        where the dense search of a lost track is centred. None: at the prediction ``x⁻``,
        which after a long loss may have drifted out of reach of the region (measured on a
        long synthetic drive: a track lost for 18 s re-initialised 60 m off).
      track_loc: the localizer of the tracking frames (the pair-of-models option of issue 14: a
        model trained for the small regions the tracker meets, e.g. ±5 m, next to ``loc`` trained
        for the full region of the first fix and the lost-track search); its regions are clipped
        to its own trained ranges. It must take the same tile and ground sizes. None: ``loc``.
        While the region the prediction needs (``n_sigma``·σ) exceeds ``cfg.track_fit_fraction``
        × its ranges, the tracking frames run ``loc`` instead (the region clipped to ``loc``'s).
      coarse_prior_cov: ``k -> (3, 3)`` world covariance of ``coarse_prior(k)`` (GNSS's, or the
        benchmark's uniform one over the search ranges:
        :func:`hiacc_jax.sequence.kalman.uniform_prior_covariance`). Given, every frame's coarse
        prior is fused into the filter as a measurement (ungated: it is the anchor that a wrong
        fix cannot talk the filter out of), after the prediction and before the localizer; a
        lost track is then also re-acquired without a dense fix as soon as the fused state's
        ``n_sigma`` region fits ``loc``'s trained ranges (``reacquired``), and tracked on
        ``loc`` until its region fits ``track_loc``: the priors' independent errors average down
        over the frames while the fixes narrow it. None: the coarse priors only centre a lost
        track's dense search.
      mid_locs: a cascade of mid-range localizers between ``loc`` and ``track_loc`` (needs
        ``track_loc``), listed from the smallest trained ranges up, each at least
        ``track_loc``'s and at most ``loc``'s: a tracking frame whose region does not fit
        ``track_loc`` runs the first of them whose ranges it fits (the same
        ``track_fit_fraction``; the region clipped to that model's ranges; κ
        ``cfg.mid_kappa[i]``), and only when none fits the full model (or none, with
        ``cfg.full_model_tracking=False``). A ±20 m model's fixes in a 5–10 m region can be
        worse than none, while the ±2.5 m model takes over only once σ ≤ 1.25 m (``n_sigma``
        2): the acquisition in between is what a ±5 m model is for.
    """
    from hiacc_jax import inference as inf

    options = inf.InferenceOptions() if options is None else options
    kcfg = kf.KalmanConfig() if kcfg is None else kcfg
    cfg = TrackerConfig() if cfg is None else cfg
    if options.search != "none":
        raise ValueError("track: options.search must be 'none' (the dense search is the fallback)")
    if coarse_prior_cov is not None and coarse_prior is None:
        raise ValueError("track: coarse_prior_cov needs coarse_prior (the poses it belongs to)")
    prior_kcfg = dataclasses.replace(kcfg, gate_chi2=None)
    dense_options = dense_search_options(loc, options)
    trained = PoseScale.of(loc.config.lm)
    mid_locs = tuple(mid_locs)
    if mid_locs and track_loc is None:
        raise ValueError("track: mid_locs need a track_loc (they sit between it and loc)")
    track_loc = loc if track_loc is None else track_loc
    trained_track = PoseScale.of(track_loc.config.lm)
    trained_mid = [PoseScale.of(m.config.lm) for m in mid_locs]
    check_cascade(loc, mid_locs, track_loc)
    # whether each mid-range model searches densely (one bool for all of them, or one each)
    mid_dense = ((cfg.mid_dense,) * len(mid_locs) if isinstance(cfg.mid_dense, bool)
                 else cfg.mid_dense)  # fmt: skip
    if len(mid_dense) != len(mid_locs):
        raise ValueError(f"track: {len(mid_dense)} TrackerConfig.mid_dense for "
                         f"{len(mid_locs)} mid_locs")  # fmt: skip
    if cfg.mid_kappa is not None and len(cfg.mid_kappa) != len(mid_locs):
        raise ValueError(f"track: {len(cfg.mid_kappa)} TrackerConfig.mid_kappa for "
                         f"{len(mid_locs)} mid_locs")  # fmt: skip
    # (region, model key) -> that model with the region (the dense search always runs ``loc``);
    # key "track", "full" or the mid model's index
    cache: dict[tuple[PoseScale, object], object] = {(trained_track, "track"): track_loc}
    cache.update({(t, i): m for i, (t, m) in enumerate(zip(trained_mid, mid_locs, strict=True))})
    F_ = len(odometry)
    out = TrackResult(
        x=np.zeros((F_, 3)),
        P=np.zeros((F_, 3, 3)),
        x_pred=np.zeros((F_, 3)),
        P_pred=np.zeros((F_, 3, 3)),
        search_centre=np.zeros((F_, 3)),
        z=np.full((F_, 3), np.nan),
        R=np.full((F_, 3, 3), np.nan),
        d2=np.full(F_, np.nan),
        accepted=np.zeros(F_, bool),
        reinit=np.zeros(F_, bool),
        dense=np.zeros(F_, bool),
        ranges=np.zeros((F_, 3)),
        flags=[[] for _ in range(F_)],
        prior_fused=np.zeros(F_, bool),
        reacquired=np.zeros(F_, bool),
        on_track_model=np.zeros(F_, bool),
        bias=np.full((F_, 3), np.nan),
        mid_model=np.full(F_, -1, np.int64),
        odometry_correction=np.full((F_, 2), np.nan),
        ambiguity=np.full(F_, np.nan),
    )
    filt = _TrackFilter(x0, P0, cfg)
    lost, missed = True, 0
    candidates = _Candidates(cfg)
    it = range(F_)
    if progress:
        from tqdm import tqdm

        it = tqdm(it, desc="track", unit="frame")
    for k in it:
        if k > 0:
            vf, vl, w, dt = _odometry_step(odometry, k)
            filt.predict(vf, vl, w, dt, kcfg)
            candidates.predict(vf, vl, w, dt, kcfg)
        out.x_pred[k], out.P_pred[k] = filt.x, filt.P
        grd, K = ground(k)
        prior_k = None
        if coarse_prior is not None:
            prior_k = np.asarray(coarse_prior(k), np.float64).reshape(3)
            if not np.all(np.isfinite(prior_k)):
                raise ValueError(f"track: coarse_prior({k}) = {prior_k} is not finite")
        if coarse_prior_cov is not None:
            R_prior = np.asarray(coarse_prior_cov(k), np.float64).reshape(3, 3)
            _, out.prior_fused[k] = filt.update(prior_k, R_prior, prior_kcfg)
            if not out.prior_fused[k]:
                raise ValueError(f"track: coarse_prior_cov({k}) is not a usable covariance")
            if lost and _fits(filt.P, filt.x[2], trained, cfg):
                lost, missed, out.reacquired[k] = False, 0, True
        x, P = filt.x, filt.P
        centre = x
        if lost and prior_k is not None:
            centre = prior_k
        out.search_centre[k] = centre
        sat, valid = cutter.cut(centre, k)
        if valid < cfg.min_valid_fraction:
            out.flags[k].append("tile_off_map")
            lost = lost or is_lost(missed + 1, P, cfg)
            missed += 1
            _record(out, k, filt)
            continue
        if lost:
            ranges, mode, opts, model = trained, "dense", dense_options, loc
        else:
            # the tracking model while the region fits it, else the smallest mid-range model
            # that it fits, else the full model
            small = track_loc is loc or _fits(P, x[2], trained_track, cfg, cfg.track_fit_fraction)
            key, base, base_ranges = ("track", track_loc, trained_track) if small else (
                "full", loc, trained)  # fmt: skip
            if not small:
                for i, t in enumerate(trained_mid):
                    if _fits(P, x[2], t, cfg, cfg.track_fit_fraction):
                        key, base, base_ranges = i, mid_locs[i], t
                        break
            if key == "full" and not cfg.full_model_tracking:  # no fix until a region fits
                out.flags[k].append("no_model_fits")
                _record(out, k, filt)
                lost = is_lost(missed, P, cfg)
                continue
            ranges, mode, opts = search_ranges(P, x[2], base_ranges, cfg), "track", options
            if (ranges, key) not in cache:
                cache[(ranges, key)] = localizer_with_ranges(base, ranges)
            model = cache[(ranges, key)]
            out.on_track_model[k] = small
            if not isinstance(key, str):
                out.mid_model[k] = key
                if mid_dense[key]:
                    opts = dense_search_options(model, options)
        out.ranges[k] = ranges
        out.dense[k] = mode == "dense"
        r = model.localize(sat[None], grd[None], np.asarray(K)[None], options=opts)
        if measure is not None:
            r = measure(k, r, mode)
        out.ambiguity[k] = float(np.asarray(r.refined_ambiguity)[0])
        flags = measurement_flags(r, 0, cfg.max_ambiguity)
        if mode == "track" and not flags and at_region_border(r, ranges, cfg.border_fraction):
            flags.append("at_border")
        out.flags[k].extend(flags)
        if not flags:
            kappa = cfg.kappa
            est, cov = np.asarray(r.pose.as_array()[0], np.float64), r.covariance[0]
            if out.on_track_model[k]:
                if cfg.track_kappa is not None:
                    kappa = cfg.track_kappa
                if cfg.track_response is not None:  # the model's partial response undone
                    a = np.asarray(cfg.track_response)
                    est, cov = est / a, np.asarray(cov, np.float64) / np.outer(a, a)
            elif out.mid_model[k] >= 0 and cfg.mid_kappa is not None:
                kappa = cfg.mid_kappa[out.mid_model[k]]
            cov = scale_covariance(cov, kappa)
            if mode == "track":
                cov = region_bounded_covariance(cov, ranges, cfg.region_sigma_cap)
            z, R = kf.estimate_to_world(centre, Pose.from_array(est), cov)
            out.z[k], out.R[k] = z, R
            if mode == "dense" and candidates.confirmed(k, z):  # (re)initialise at the fix
                filt.reset(z, R + np.eye(3) * 1e-9)
                out.reinit[k], out.accepted[k] = True, True
                lost, missed = False, 0
            elif mode == "dense":
                out.flags[k].append("unconfirmed")
            else:
                J = None
                if filt.biased and out.on_track_model[k]:  # its fix measures x + J b
                    J = kf.estimate_jacobian(centre, Pose.from_array(est))
                out.d2[k], out.accepted[k] = filt.update(z, R, kcfg, J)
                if not out.accepted[k]:
                    out.flags[k].append("gated")
        x, P = filt.x, filt.P
        if not out.accepted[k]:
            missed += 1
            lost = lost or is_lost(missed, P, cfg)
        elif not out.reinit[k]:
            missed = 0
            lost = is_lost(0, P, cfg)
        _record(out, k, filt)
    return out


def _track_fixes(tracked, kappa, per_dof: bool):
    """``(errors (n, 3), covariances (n, 3, 3), drive ids (n,))`` of the tracking model's fixes
    (:func:`track_fix_correlation_time`): world frame (E, N, ψ) or, ``per_dof``, the true
    camera's heading frame in POSE_ORDER (lon m, lat m, heading deg); covariances without κ."""
    k = np.asarray(kappa, np.float64)
    if k.ndim and not per_dof:
        raise ValueError("track_fix_correlation_time: a per-DoF kappa needs per_dof=True")
    errs, covs, ids = [], [], []
    for j, (res, truth) in enumerate(tracked):
        sel = np.asarray(res.on_track_model, bool) & np.all(np.isfinite(res.z), axis=1)
        t = np.asarray(truth, np.float64)[sel]
        if per_dof:
            ec = kf.errors_in_camera_frame(res.z[sel], t)
            e = np.stack([np.asarray(ec.lon_m), np.asarray(ec.lat_m),
                          np.asarray(ec.heading_deg)], axis=-1)  # fmt: skip
            C = np.array([covariance_in_tile_frame(R, h) for R, h in zip(res.R[sel], t[:, 2],
                                                                         strict=True)])  # fmt: skip
            C = scale_covariance(C.reshape(-1, 3, 3), 1.0 / k)
        else:
            e = res.z[sel] - t
            e[:, 2] = kf.wrap_angle(e[:, 2])
            C = res.R[sel] / k
        errs.append(e.reshape(-1, 3))
        covs.append(C.reshape(-1, 3, 3))
        ids.append(np.full(int(sel.sum()), j))
    if not errs:
        return np.zeros((0, 3)), np.zeros((0, 3, 3)), np.zeros(0, np.int64)
    return np.concatenate(errs), np.concatenate(covs), np.concatenate(ids)


def track_fix_correlation_time(tracked, kappa, per_dof: bool = False):
    """``(τ, n)``: the correlation time (in consecutive fixes, i.e. frames where every frame
    has one; :func:`hiacc_jax.sequence.drive.error_correlation_time`) of the tracking model's
    fixes over tracked drives, and their count.

    ``tracked``: ``(TrackResult, truth (F, 3) world)`` per drive; the fixes are the frames that
    ran on the tracking model (``on_track_model``) with a measurement, their errors ``z − truth``
    whitened by ``R / kappa`` (the covariances before the tracker's κ). In closed loop the tiles
    are cut around the prediction, so consecutive fixes share their offset and their errors far
    more than at a calibration list's independent random priors.

    ``per_dof=False``: τ is the largest over the world frame's (E, N, ψ). ``per_dof=True``: τ is
    (3,), one per DoF of :data:`~hiacc_jax.pose.POSE_ORDER` (lon, lat, heading), the errors and
    covariances in the true camera's heading frame (:func:`hiacc_jax.sequence.kalman.
    errors_in_camera_frame`, :func:`covariance_in_tile_frame`): a lateral bias that persists
    along a lane then does not inflate the longitudinal and heading fixes too. ``kappa``: a
    float, or three values in that order (per-DoF κ, ``per_dof=True`` only)."""
    from hiacc_jax.sequence.drive import error_correlation_time, error_correlation_times

    e, C, ids = _track_fixes(tracked, kappa, per_dof)
    if len(e) == 0:
        return (np.full(3, np.nan) if per_dof else math.nan), 0
    fn = error_correlation_times if per_dof else error_correlation_time
    return fn(e, C, ids), len(e)


def track_fix_variance_scale(tracked, kappa) -> np.ndarray:
    """Per-DoF κ (3,) in :data:`~hiacc_jax.pose.POSE_ORDER` (lon, lat, heading) that makes the
    tracking model's closed-loop fixes consistent one DoF at a time: κ_i = quantile₀.₉₅(e_i² /
    C_ii) / χ²₁(95 %) (3.841), the errors and covariances (before the tracker's ``kappa``) in the
    true camera's heading frame, as :func:`track_fix_correlation_time` with ``per_dof=True``.
    The single-frame κ (one scale for the 3-DoF ellipsoid, at a calibration list's random
    priors) cannot correct a Laplace covariance whose DoFs are off by different factors. NaN
    for a DoF without fixes (or fewer than 20)."""
    from hiacc_jax.inference.uncertainty import CHI2_95

    e, C, _ = _track_fixes(tracked, kappa, True)
    out = np.full(3, np.nan)
    if len(e) < 20:
        return out
    for d in range(3):
        v = e[:, d] ** 2 / np.maximum(C[:, d, d], 1e-300)
        v = v[np.isfinite(v)]
        if len(v) >= 20 and np.any(v > 0):
            out[d] = float(np.quantile(v, 0.95) / CHI2_95[1])
    return out


def track_fix_response(tracked, clip=(0.1, 2.0)) -> np.ndarray:
    """The tracking model's response α (3,) per DoF of :data:`~hiacc_jax.pose.POSE_ORDER` (lon,
    lat, heading) in closed loop: the least-squares slope of its fixes' offsets from the tile
    centre on the truth's offset from it (both in the centre's heading frame,
    :func:`hiacc_jax.sequence.kalman.world_to_estimate`), over the frames that ran on the
    tracking model with a measurement, clipped to ``clip``. α = 1: the fix follows the truth;
    α < 1: it stays nearer the tile centre (where the LM starts) than the truth is. In closed
    loop the truth's offset is the prediction's error, which the earlier fixes' errors made, so
    the slope is biased low where the filter follows correlated fixes closely: measured for ±5 m
    models on tracked synthetic test drives −0.05 to 0.22 laterally, but 0.9–1.2 on the calibration
    pass (the wider offsets of the single-frame κ·τ filter), which is what ``--fix-response``
    uses. NaN for a DoF with fewer than 20 fixes or no spread of the offsets."""
    b_all, d_all = [], []
    for res, truth in tracked:
        sel = np.asarray(res.on_track_model, bool) & np.all(np.isfinite(res.z), axis=1)
        c = np.asarray(res.search_centre, np.float64)[sel]
        b = kf.world_to_estimate(c, res.z[sel])
        d = kf.world_to_estimate(c, np.asarray(truth, np.float64)[sel])
        b_all.append(np.asarray(b.as_array(), np.float64).reshape(-1, 3))
        d_all.append(np.asarray(d.as_array(), np.float64).reshape(-1, 3))
    out = np.full(3, np.nan)
    if not b_all:
        return out
    b, d = np.concatenate(b_all), np.concatenate(d_all)
    for i in range(3):
        x, y = d[:, i], b[:, i]
        ok = np.isfinite(x) & np.isfinite(y)
        if ok.sum() >= 20:
            out[i] = float(np.clip(_slope(x[ok], y[ok]), *clip))  # NaN (no spread) stays NaN
    return out


def _slope(x, y) -> float:
    """The least-squares slope of ``y`` on ``x`` (with an intercept); NaN when ``x`` has no
    spread."""
    xc = x - x.mean() if len(x) else x
    sxx = float(np.sum(xc * xc))
    return float(np.sum(xc * (y - y.mean())) / sxx) if sxx > 0 else math.nan


def _lag_moments(e, ids, max_lag: int):
    """``m[L]`` = mean of ``e_t e_{t+L}`` over the consecutive pairs of each drive (``ids``),
    L = 0..max_lag (NaN where no pair): the raw (not demeaned) second moments, since a drive's
    persistent offset is the bias itself."""
    series = [e[ids == j] for j in np.unique(ids)]
    m = np.full(max_lag + 1, np.nan)
    for L in range(max_lag + 1):
        num, den = 0.0, 0
        for v in series:
            if len(v) > L:
                num += float(np.sum(v[: len(v) - L] * v[L:]))
                den += len(v) - L
        if den:
            m[L] = num / den
    return m


def track_fix_bias(tracked, kappa, max_lag: int = 30, frames_range=(1.0, 1000.0),
                   max_rho: float = 0.8, separation: float = 3.0):  # fmt: skip
    """A Gauss–Markov bias model of the tracking model's closed-loop fix errors, per DoF of
    :data:`~hiacc_jax.pose.POSE_ORDER` (lon, lat, heading): ``(sigma (3,), frames (3,),
    kappa_white (3,))`` for ``TrackerConfig.track_bias_sigma``, ``track_bias_frames`` and
    ``track_kappa``.

    The errors of the fixes (:func:`track_fix_correlation_time`'s, in the true camera's heading
    frame; covariances ``C`` before the tracker's ``kappa``) are modelled as ``e_t = b_t + v_t``,
    two independent AR(1) processes: the bias ``b`` (variance ``σ_b²``, lag factor ``φ``) and a
    faster rest ``v`` (``σ_v²``, ``ρ ≤ max_rho``, its time constant at most 1/``separation`` of
    the bias's), fitted to the raw lag moments ``m_L = σ_b² φ^L + σ_v² ρ^L`` at lags
    0..``max_lag`` (least squares over a grid of ``φ`` and ``ρ``, the two variances
    non-negative for each). The bias becomes filter states; the rest stays the fixes' own
    noise, its variance inflated by ``(1 + ρ)/(1 − ρ)`` for its remaining correlation (what
    correlated errors do to an average): ``kappa_white = σ_v² (1 + ρ)/(1 − ρ) / median(C_ii)``
    (the median: an earlier version with the mean, and another lag fit, gave a lateral κ of 14
    on the development world's calibration pass, where this one gives 178, and its closed loop
    lost the track for 108 frames). ``frames`` = −1/ln φ, within ``frames_range`` (1 where no
    bias is found). The split is weakly determined where the bias
    dominates (the tests' synthetic errors: the rest's κ within a factor 2.5). NaN for a DoF
    with fewer than 20 fixes."""
    e, C, ids = _track_fixes(tracked, kappa, True)
    sigma, frames, kw = np.full(3, np.nan), np.full(3, np.nan), np.full(3, np.nan)
    if len(e) < 20:
        return sigma, frames, kw
    taus = np.geomspace(frames_range[0], frames_range[1], 80)
    rhos = np.linspace(0.0, max_rho, 33)
    for d in range(3):
        ok = np.isfinite(e[:, d]) & np.isfinite(C[:, d, d])
        if ok.sum() < 20:
            continue
        m = _lag_moments(e[ok, d], ids[ok], max_lag)
        L = np.arange(len(m))[np.isfinite(m)]
        y = m[L]
        best = (math.inf, 0.0, frames_range[0], float(y[0]), 0.0)
        for tau in taus:
            phi = math.exp(-1.0 / tau)
            for rho in rhos[rhos <= math.exp(-separation / tau)]:  # τ_v ≤ τ / separation
                A = np.stack([phi**L, rho**L], -1)
                coef = _nonnegative_lstsq_2(A, y)
                sse = float(np.sum((A @ coef - y) ** 2))
                if sse < best[0]:
                    best = (sse, float(coef[0]), float(tau), float(coef[1]), float(rho))
        _, sb2, tau, sv2, rho = best
        sigma[d], frames[d] = math.sqrt(sb2), tau if sb2 > 0 else 1.0
        kw[d] = float(sv2 * (1 + rho) / (1 - rho) / max(np.median(C[ok, d, d]), 1e-300))
    return sigma, frames, kw


def _nonnegative_lstsq_2(A, y) -> np.ndarray:
    """argmin ‖A c − y‖ over c ≥ 0 for a two-column ``A`` (the unconstrained solution, else
    the best one-column one)."""
    c = np.linalg.lstsq(A, y, rcond=None)[0]
    if np.all(c >= 0):
        return c
    best, best_sse = np.zeros(2), float(np.sum(y**2))
    for j in range(2):
        a = A[:, j]
        cj = max(float(a @ y) / max(float(a @ a), 1e-300), 0.0)
        sse = float(np.sum((a * cj - y) ** 2))
        if sse < best_sse:
            best, best_sse = np.eye(2)[j] * cj, sse
    return best


def offset_response(offsets, estimates) -> dict:
    """How estimates (n, 3) follow known offsets (n, 3) of the truth from the tile centre, both
    in :data:`~hiacc_jax.pose.POSE_ORDER` (lon m, lat m, heading deg): per DoF ``{"slope"``
    (least squares of estimate on offset; 1: the estimate follows the truth, 0: it stays at the
    centre), ``"fix_error_median"`` (median |estimate − offset|), ``"zero_error_median"``
    (median |offset|: the error of answering "no offset", the centre), ``"fix_better"``
    (fraction of samples with |estimate − offset| < |offset|)``}``; non-finite rows dropped."""
    o = np.asarray(offsets, np.float64).reshape(-1, 3)
    e = np.asarray(estimates, np.float64).reshape(-1, 3)
    if o.shape != e.shape:
        raise ValueError(f"offset_response: offsets {o.shape} and estimates {e.shape} differ")
    out = {}
    for d, name in enumerate(("lon", "lat", "heading")):
        ok = np.isfinite(o[:, d]) & np.isfinite(e[:, d])
        x, y = o[ok, d], e[ok, d]
        err = np.abs(y - x)
        out[name] = {"slope": _slope(x, y),
                     "fix_error_median": float(np.median(err)) if len(x) else math.nan,
                     "zero_error_median": float(np.median(np.abs(x))) if len(x) else math.nan,
                     "fix_better": float(np.mean(err < np.abs(x))) if len(x) else math.nan,
                     "n": int(ok.sum())}  # fmt: skip
    return out


# ----------------------------------------------------------------------------------------------
# Odometry noise (a simulated drift for clean oxts, e.g. KITTI's RTK velocities)


def noisy_odometry(odo: kf.Odometry, noise, seed: int) -> kf.Odometry:
    """``odo`` with :class:`hiacc_jax.data.synthetic.world.OdometryNoise` applied to its forward
    speed and yaw rate (lateral velocity kept), drawn from ``seed``."""
    from hiacc_jax.data.synthetic.world import apply_odometry_noise

    rng = np.random.default_rng(seed)
    v, w = apply_odometry_noise(odo.v_forward_mps, odo.yaw_rate_radps, noise, rng)
    return kf.Odometry(odo.t_s, v, odo.v_left_mps, w)


# ----------------------------------------------------------------------------------------------
# A benchmark drive (KITTI layout: the synthetic world or KITTI) in closed loop


def odometry_correction_from_truth(truth_world, odo: kf.Odometry) -> tuple[float, float]:
    """The speed-scale and yaw-rate corrections ``(c, d deg/s)`` that, in the least-squares
    sense, take the odometry ``odo``'s steps (as the tracker integrates them: mean velocities
    between frames) to the true ones of ``truth_world`` (F, 3) (E, N, ψ), i.e. true body
    velocity ≈ odometry velocity · (1 + c) and true yaw rate ≈ odometry yaw rate + d: what
    :class:`TrackerConfig`'s odometry-error states should estimate on that drive. NaN where
    the drive gives nothing to fit (no motion, or no step with a positive time)."""
    x = np.asarray(truth_world, np.float64)
    F_ = len(odo.t_s)
    if x.shape != (F_, 3) or F_ < 2 or not np.all(np.isfinite(x)):
        raise ValueError(f"odometry_correction_from_truth: truth must be ({F_}, 3) finite poses "
                         f"of the odometry's frames (at least 2), got {x.shape}")  # fmt: skip
    v_odo, v_true, w_err = [], [], []
    for k in range(1, F_):
        vf, vl, w, dt = _odometry_step(odo, k)
        if not dt > 0:
            continue
        dpsi = float(kf.wrap_angle(x[k, 2] - x[k - 1, 2]))
        psi_m = x[k - 1, 2] + 0.5 * dpsi
        c, s = math.cos(psi_m), math.sin(psi_m)
        dE, dN = x[k, 0] - x[k - 1, 0], x[k, 1] - x[k - 1, 1]
        v_true += [(c * dE + s * dN) / dt, (-s * dE + c * dN) / dt]
        v_odo += [vf, vl]
        w_err.append(dpsi / dt - w)
    v_odo, v_true = np.asarray(v_odo), np.asarray(v_true)
    d = math.degrees(float(np.mean(w_err))) if w_err else math.nan
    if not float(v_odo @ v_odo) > 0:  # (also: no step at all)
        return math.nan, d
    return float(v_odo @ v_true / (v_odo @ v_odo)) - 1.0, d


def drive_maps(root, day: str, drive: str, frames, oxts):
    """The maps of a drive for :class:`TileCutter`: ``<root>/orthophoto/<day>.png`` (+ world
    file; the synthetic world's ``--orthophotos``) if it exists, else each frame's own 512²
    north-up tile ``satmap/<day>/<drive>/<frame>.png`` as a small map at its GPS fix (KITTI),
    so a cut around a prediction a few metres from the fix has black (invalid) corners."""
    from pathlib import Path

    from hiacc_jax.data.kitti_layout import OXTS_FIELDS, read_png_rgb
    from hiacc_jax.data.satellite_tiles import frame_tile_orthophoto, read_orthophoto

    ortho = Path(root) / "orthophoto" / f"{day}.png"
    if ortho.is_file():
        return read_orthophoto(ortho), "orthophoto"
    i_lat, i_lon = OXTS_FIELDS.index("lat"), OXTS_FIELDS.index("lon")
    maps = []
    for f, o in zip(frames, oxts, strict=True):
        p = Path(root) / "satmap" / day / drive / f"{f}.png"
        maps.append(frame_tile_orthophoto(read_png_rgb(p, "satellite tile"), o[i_lat], o[i_lon],
                                          str(p)))  # fmt: skip
    return maps, "frame tiles"


def error_rows(errors: dict, warmup: int) -> dict:
    """``{name: {"n", "median_<f>", "p95_<f>", "within_1m"}}`` of absolute errors after
    ``warmup`` frames per drive; ``errors``: ``{name: [Pose of (F_d,) fields per drive]}``;
    ``within_1m``: the fraction with a position error (hypot of lat, lon) <= 1 m."""
    rows = {}
    for name, per_drive in errors.items():
        cat = {f: np.concatenate([np.abs(np.asarray(getattr(e, f))[warmup:]) for e in per_drive])
               for f in ("lat_m", "lon_m", "heading_deg")}  # fmt: skip
        ok = np.all([np.isfinite(v) for v in cat.values()], axis=0)
        r = {"n": int(ok.sum())}
        for f, v in cat.items():
            r[f"median_{f}"] = float(np.median(v[ok])) if ok.any() else math.nan
            r[f"p95_{f}"] = float(np.percentile(v[ok], 95)) if ok.any() else math.nan
        dist = np.hypot(cat["lat_m"], cat["lon_m"])[ok]
        r["within_1m"] = float(np.mean(dist <= 1.0)) if ok.any() else math.nan
        rows[name] = r
    return rows


def format_error_rows(rows: dict, warmup: int) -> str:
    head = (f"{'':28s} {'n':>5s} | {'lat med':>7s} {'lat p95':>7s} | {'lon med':>7s} "
            f"{'lon p95':>7s} | {'hd med':>6s} {'hd p95':>6s} | {'<=1 m':>5s}")  # fmt: skip
    lines = [head, "-" * len(head)]
    for name, r in rows.items():
        lines.append(
            f"{name:28s} {r['n']:5d} | {r['median_lat_m']:7.2f} {r['p95_lat_m']:7.2f} | "
            f"{r['median_lon_m']:7.2f} {r['p95_lon_m']:7.2f} | {r['median_heading_deg']:6.2f} "
            f"{r['p95_heading_deg']:6.2f} | {r['within_1m']:5.2f}"
        )
    lines.append(f"(metres / degrees, after the first {warmup} frames of each drive; errors in "
                 "the true camera's heading frame; <=1 m: position error)")  # fmt: skip
    return "\n".join(lines)


def filter_sigmas(P_world, truth_world) -> dict:
    """``{"lat_m", "lon_m", "heading_deg"}`` (F,) standard deviations of filter covariances
    (F, 3, 3) (E, N, ψ) in the true camera's heading frame (the frame of the errors)."""
    S = np.stack([covariance_in_tile_frame(P, t[2]) for P, t in zip(P_world, truth_world,
                                                                   strict=True)])  # fmt: skip
    sd = np.sqrt(np.maximum(np.diagonal(S, axis1=1, axis2=2), 0.0))
    return {"lon_m": sd[:, 0], "lat_m": sd[:, 1], "heading_deg": sd[:, 2]}


def error_over_sigma(errors, sigmas: dict, warmup: int = 0, quantiles=(0.5, 0.95)) -> dict:
    """Per DoF, quantiles of the filter's |error| / σ after ``warmup``: ``errors`` with fields
    ``lon_m``, ``lat_m``, ``heading_deg`` (F,) (:func:`hiacc_jax.sequence.errors_in_camera_frame`
    of the track), ``sigmas`` the same keys (:func:`filter_sigmas`). ``{field: [q, ...]}``, NaN
    where no frame is usable. A consistent filter's median is 0.674 and 95th percentile 1.960
    per DoF; below them its σ of that DoF is too wide, above too narrow — which DoF makes a 3-DoF
    coverage (:func:`coverage_95`) high or low."""
    out = {}
    for name in ("lon_m", "lat_m", "heading_deg"):
        e = np.abs(np.asarray(getattr(errors, name), np.float64))[warmup:]
        sd = np.asarray(sigmas[name], np.float64)[warmup:]
        with np.errstate(divide="ignore", invalid="ignore"):
            z = e / sd
        z = z[np.isfinite(z)]
        out[name] = ([float(np.quantile(z, q)) for q in quantiles] if z.size
                     else [math.nan] * len(quantiles))  # fmt: skip
    return out


#: The parts of the error a NEES (:func:`filter_nees`) or a coverage (:func:`coverage_scale`) is
#: of, with their numbers of DoFs: the 3-DoF error, the position (E, N), the heading, and the
#: position's components along (``"lon"``) and across (``"lat"``) the true heading.
COVERAGE_PARTS = {"pose": 3, "position": 2, "heading": 1, "lon": 1, "lat": 1}

# the world-frame parts as masks of (E, N, ψ); "lon" / "lat" are the vehicle frame's axes
_WORLD_PART_MASKS = {"pose": (True, True, True), "position": (True, True, False),
                     "heading": (False, False, True)}  # fmt: skip


def filter_nees(x, P, truth, part: str = "pose") -> np.ndarray:
    """(F,) squared Mahalanobis distances of the filter's 3-DoF errors ``x − truth`` (heading
    wrapped) under its covariances ``P`` (F, 3, 3): the normalised estimation error squared
    (:func:`hiacc_jax.inference.uncertainty.mahalanobis_sq`). ``part``
    (:data:`COVERAGE_PARTS`): of the 3-DoF error (``"pose"``), of the position error (E, N)
    under ``P``'s position block (its 2-D marginal), of the heading alone, or of the position
    error's component along (``"lon"``) or across (``"lat"``) the true heading under its
    variance in that frame (:func:`filter_sigmas`). NaN where it is not defined."""
    from hiacc_jax.inference.uncertainty import mahalanobis_sq

    if part not in COVERAGE_PARTS:
        raise ValueError(f"part must be one of {sorted(COVERAGE_PARTS)}, got {part!r}")
    if part in _WORLD_PART_MASKS:
        return mahalanobis_sq(_filter_errors(x, truth), P, _WORLD_PART_MASKS[part])
    field = f"{part}_m"
    e = getattr(kf.errors_in_camera_frame(x, truth), field)
    sd = filter_sigmas(P, truth)[field]
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(sd > 0, (e / sd) ** 2, math.nan)


def _filter_errors(x, truth) -> np.ndarray:
    """(F, 3) ``x − truth`` (E, N, ψ) in float64, the heading difference wrapped."""
    e = np.asarray(x, np.float64) - np.asarray(truth, np.float64)
    e[:, 2] = kf.wrap_angle(e[:, 2])
    return e


def coverage_95(x, P, truth, warmup: int = 0, position_only: bool = False) -> float:
    """Fraction of frames (after ``warmup``) whose 3-DoF error lies in the filter's 95 %
    ellipsoid (χ²₃ 95 % = 7.815); ``position_only``: whose position error lies in its 95 %
    position ellipse (the 2-D marginal, χ²₂ 95 % = 5.991)."""
    from hiacc_jax.inference.uncertainty import CHI2_95

    part = "position" if position_only else "pose"
    d2 = filter_nees(x, P, truth, part)[warmup:]
    return float(np.mean(d2 <= CHI2_95[COVERAGE_PARTS[part]]))


def coverage_scale(tracked, warmup: int = 0, part: str = "pose") -> float:
    """The factor by which the filter's covariances would have to be scaled for their 95 %
    ellipsoid to hold 95 % of the errors, over tracked drives ``(TrackResult, truth)`` (frames
    after ``warmup`` of each): quantile₀.₉₅(NEES) / χ²₃(95 %). Above 1: too narrow. NaN without
    frames. ``part`` (:data:`COVERAGE_PARTS`): ``"pose"`` the 3-DoF ellipsoid, ``"position"``
    the position's 95 % ellipse (its 2-D marginal, χ²₂), ``"heading"`` its 95 % interval (χ²₁),
    ``"lon"`` / ``"lat"`` the 95 % intervals of the position error along / across the true
    heading (χ²₁): the factors of the parts :func:`scale_filter_noise` can scale apart."""
    from hiacc_jax.inference.uncertainty import CHI2_95

    if part not in COVERAGE_PARTS:
        raise ValueError(f"coverage_scale: part must be one of {sorted(COVERAGE_PARTS)}, "
                         f"got {part!r}")  # fmt: skip
    d2 = [filter_nees(res.x, res.P, truth, part)[warmup:] for res, truth in tracked]
    d2 = np.concatenate(d2) if d2 else np.zeros(0)
    d2 = d2[np.isfinite(d2)]
    return float(np.quantile(d2, 0.95) / CHI2_95[COVERAGE_PARTS[part]]) if d2.size else math.nan


def scale_kappa(kappa, q):
    """A :class:`TrackerConfig` κ times ``q`` (a float, or three per DoF: lon, lat, heading):
    a float for a scalar κ and a scalar ``q``, else a tuple of three (any sequence or array);
    None left None."""
    if kappa is None:
        return None
    k = np.asarray(kappa, np.float64) * np.asarray(q, np.float64)
    return tuple(float(v) for v in k) if k.ndim else float(k)


def scale_filter_noise(kcfg: kf.KalmanConfig, cfg: TrackerConfig, q: float,
                       q_heading: float | None = None, q_lat: float | None = None):  # fmt: skip
    """``(kcfg, cfg)`` with every noise the filter is told about scaled by ``q`` as a
    covariance: the measurements' κ (``kappa``, ``track_kappa``, ``mid_kappa``) by ``q``, the
    process noise (odometry velocity and yaw rate, the random walks) and the σ of the fix-bias
    and odometry-error states by ``√q``. The gate (``gate_chi2``), the correlation times and
    what the caller passes besides (the initial covariance, fused coarse priors' covariances)
    are left as they are.

    Where those are scaled too (or are negligible), the filter's gains are unchanged and every
    covariance it computes is ``q`` times larger for the same measurements: the one-parameter
    family :func:`coverage_scale` measures the factor of. In :func:`track` the search regions
    (``n_sigma``·σ) and the gate see the scaled covariances, so the fixes, and with them the
    errors, can change too. Scaling only a κ does not scale the covariances where the process
    noise sets them (steady tracking with odometry).

    ``q_heading`` (None: ``q``) scales the heading's noise apart from the position's: ``q`` then
    scales the position's (odometry speed σ, position walk, the lon / lat κ of the tracking and
    mid-range models, the fix-bias states' lon / lat σ, the odometry's speed-scale error σ) and
    ``q_heading`` the heading's (yaw-rate σ, heading walk, the heading κ, the fix-bias heading
    σ, the yaw-rate bias σ); a scalar κ becomes three per DoF. Not an exact family any more: the
    heading's error moves the position as the vehicle drives, so the position's covariance
    takes some of the heading's scale. The first model's κ (``kappa``, one number; its fixes
    are the first fix and the lost-track searches) is scaled by ``q``.

    ``q_lat`` (None: ``q``) splits the position in the vehicle's frame: ``q`` then scales the
    longitudinal noise (the lon κ, the fix-bias lon σ, the odometry's speed-scale error σ) and
    ``q_lat`` the lateral noise (the lat κ, the fix-bias lat σ); what is the same along and
    across the heading — the odometry velocity σ (:func:`~hiacc_jax.sequence.kalman.predict`
    applies it forward and sideways alike), the position walk, the first model's one κ — takes
    their geometric mean ``√(q·q_lat)``. The lateral error grows with the heading's too, so
    this family is looser still."""
    q = float(q)
    qh = q if q_heading is None else float(q_heading)
    ql = q if q_lat is None else float(q_lat)
    for name, v in (("scale", q), ("heading scale", qh), ("lateral scale", ql)):
        if not (math.isfinite(v) and v > 0):
            raise ValueError(f"scale_filter_noise: the {name} must be finite and > 0, got {v!r}")
    q_pos = math.sqrt(q * ql)  # what is the same along and across the heading
    r, rl, rh, rp = math.sqrt(q), math.sqrt(ql), math.sqrt(qh), math.sqrt(q_pos)
    q_kappa = q if qh == q == ql else (q, ql, qh)  # per DoF only when they differ

    def sigmas(values, factors):
        if values is None:
            return None
        return tuple(float(v) * f for v, f in zip(values, factors, strict=True))

    kcfg = dataclasses.replace(
        kcfg,
        sigma_velocity_mps=kcfg.sigma_velocity_mps * rp,
        sigma_yaw_rate_radps=kcfg.sigma_yaw_rate_radps * rh,
        sigma_walk_m=kcfg.sigma_walk_m * rp,
        sigma_walk_rad=kcfg.sigma_walk_rad * rh,
    )
    cfg = dataclasses.replace(
        cfg,
        kappa=float(cfg.kappa) * q_pos,
        track_kappa=scale_kappa(cfg.track_kappa, q_kappa),
        mid_kappa=None if cfg.mid_kappa is None else tuple(scale_kappa(k, q_kappa)
                                                           for k in cfg.mid_kappa),  # fmt: skip
        track_bias_sigma=sigmas(cfg.track_bias_sigma, (r, rl, rh)),
        odometry_error_sigma=sigmas(cfg.odometry_error_sigma, (r, rh)),
    )
    return kcfg, cfg


def whitened_errors(x, P, truth) -> np.ndarray:
    """(F, 3) filter errors ``x − truth`` (E, N, ψ; heading wrapped) whitened by the filter's
    covariances ``P`` (F, 3, 3): ``L⁻¹ e`` with ``P = L Lᵀ``. A consistent filter's are unit
    Gaussian per frame; their squared norm is :func:`filter_nees`. NaN rows where ``P`` is not
    positive definite or an input is not finite."""
    e = _filter_errors(x, truth)
    out = np.full_like(e, np.nan)
    for i, (ei, Pi) in enumerate(zip(e, np.asarray(P, np.float64), strict=True)):
        if not (np.all(np.isfinite(ei)) and np.all(np.isfinite(Pi))):
            continue
        try:
            out[i] = np.linalg.solve(np.linalg.cholesky(0.5 * (Pi + Pi.T)), ei)
        except np.linalg.LinAlgError:
            continue
    return out


def error_correlation_frames(x, P, truth, warmup: int = 0) -> float:
    """Correlation time (frames) of a tracked drive's whitened filter errors after ``warmup``
    (:func:`whitened_errors`): ``τ = −1 / ln ρ`` with ``ρ`` their lag-1 autocorrelation, pooled
    over the three DoFs (each DoF's mean removed). 0 when ``ρ ≤ 0`` (white errors); NaN with
    fewer than 3 usable frames. An AR(1) summary of the errors' memory, for
    :func:`consistent_coverage_range`. Removing the means makes it low for a short drive
    (about 22 for a true 30 over 290 frames) and lower still for a biased one, so the range
    it leads to is, if anything, narrower than a consistent filter's."""
    w = whitened_errors(x, P, truth)[warmup:]
    w = w[np.all(np.isfinite(w), axis=1)]
    if len(w) < 3:
        return math.nan
    a = w - w.mean(axis=0)
    den = float(np.sum(a * a))
    if den <= 0:
        return math.nan
    rho = float(np.sum(a[1:] * a[:-1]) / den)
    if rho <= 0:
        return 0.0
    return float(-1.0 / math.log(min(rho, 1.0 - 1e-9)))


def _consistent_inputs(name: str, tau_frames, n_frames):
    taus = np.atleast_1d(np.asarray(tau_frames, np.float64))
    ns = np.atleast_1d(np.asarray(n_frames, np.int64))
    if taus.shape != ns.shape or taus.ndim != 1:
        raise ValueError(f"{name}: {taus.shape[0]} correlation times for "
                         f"{ns.shape[0]} drives")  # fmt: skip
    if not (np.all(np.isfinite(taus)) and np.all(taus >= 0) and np.all(ns >= 1)):
        raise ValueError(f"{name}: correlation times must be finite and "
                         f">= 0 and frames >= 1, got {taus.tolist()}, {ns.tolist()}")  # fmt: skip
    return taus, ns


def _consistent_hits(taus, ns, draws: int, seed: int) -> np.ndarray:
    """(drives, draws): frames inside the 95 % ellipsoid per drive and draw, for errors drawn as
    3-DoF unit Gaussian AR(1) processes (``φ = exp(−1/τ)``, τ = 0 white), one seeded generator
    used drive after drive."""
    from hiacc_jax.inference.uncertainty import CHI2_95

    rng = np.random.default_rng(seed)
    out = np.zeros((len(taus), draws))
    for k, (tau, n) in enumerate(zip(taus, ns, strict=True)):
        phi = math.exp(-1.0 / tau) if tau > 0 else 0.0
        e = rng.standard_normal((draws, 3))
        for _ in range(int(n)):
            out[k] += np.sum(e * e, axis=1) <= CHI2_95[3]
            e = phi * e + math.sqrt(1.0 - phi * phi) * rng.standard_normal((draws, 3))
    return out


def consistent_coverage_range(tau_frames, n_frames, quantiles=(0.1, 0.9), draws: int = 4000,
                              seed: int = 0) -> tuple[float, ...]:  # fmt: skip
    """Quantiles of the 95 % ellipsoid coverage that a *consistent* filter would show over
    drives of ``n_frames`` frames whose errors have correlation time ``tau_frames`` (one value
    each, or sequences of one per drive: the coverage pooled over those drives, frames
    weighted): the errors drawn as 3-DoF unit Gaussian AR(1) processes (``φ = exp(−1/τ)``, τ = 0
    white), ``draws`` times, seeded. One drive's coverage averages strongly correlated frames,
    so it spreads far from 0.95 even when the covariance is right: with τ = 45 frames over 290
    frames the 10–90 % range is 0.87–1.00, about 40 % of drives fall in 0.90–0.98 and about a
    fifth show 1.00 (white errors: 0.93–0.97)."""
    taus, ns = _consistent_inputs("consistent_coverage_range", tau_frames, n_frames)
    q = np.asarray(quantiles, np.float64)
    if not (q.ndim == 1 and np.all((q >= 0) & (q <= 1))):
        raise ValueError(f"consistent_coverage_range: quantiles must be in [0, 1], got {quantiles}")
    inside = _consistent_hits(taus, ns, draws, seed).sum(axis=0)
    return tuple(float(v) for v in np.quantile(inside / ns.sum(), q))


def consistent_in_band_probability(tau_frames, n_frames, band=(0.90, 0.98), draws: int = 4000,
                                   seed: int = 0) -> tuple[float, ...]:  # fmt: skip
    """Per drive, the probability that a *consistent* filter's 95 % ellipsoid coverage of that
    drive lies in ``band`` (inclusive), for drives of ``n_frames`` frames whose errors have
    correlation time ``tau_frames`` (scalars or one per drive), drawn as in
    :func:`consistent_coverage_range`. Drives are independent, so the probability that *every*
    drive lies in the band is the product. It says how often a per-drive coverage target can be
    met even with the covariance exactly right: for 290-frame drives and the band 0.90–0.98,
    about 0.91 with τ = 5 frames, 0.56 with τ = 24, 0.33 with τ = 61, 0.15 with τ = 178."""
    taus, ns = _consistent_inputs("consistent_in_band_probability", tau_frames, n_frames)
    lo, hi = (float(v) for v in band)
    if not 0.0 <= lo <= hi <= 1.0:
        raise ValueError(f"consistent_in_band_probability: band must satisfy 0 <= lo <= hi <= 1, "
                         f"got {band}")  # fmt: skip
    cover = _consistent_hits(taus, ns, draws, seed) / ns[:, None]
    # frames are counted, so compare with a hair of slack against 0.9 * 290 in floating point
    inside = (cover >= lo - 1e-12) & (cover <= hi + 1e-12)
    return tuple(float(v) for v in inside.mean(axis=1))


def coverage_band_scales(nees, band=(0.90, 0.98), dof: int = 3) -> tuple[float, float]:
    """The factors ``q`` of one drive's filter covariances (``P → q P``) that put its 95 %
    coverage inside ``band``: ``nees`` (F,) its NEES values (:func:`filter_nees`; non-finite
    ones dropped), ``dof`` their degrees of freedom. The coverage at ``q`` is the fraction of
    ``nees / q ≤ χ²_dof(95 %)``, so the factors form the interval ``[lo, hi)`` between two order
    statistics over ``χ²``; ``(nan, nan)`` when none does (too few frames for the band) or
    without frames, ``hi = inf`` when the band's top is 1."""
    from hiacc_jax.inference.uncertainty import CHI2_95

    b_lo, b_hi = (float(v) for v in band)
    if not 0.0 <= b_lo <= b_hi <= 1.0:
        raise ValueError(f"coverage_band_scales: band must satisfy 0 <= lo <= hi <= 1, got {band}")
    d = np.asarray(nees, np.float64)
    d = np.sort(d[np.isfinite(d)])
    n, c = len(d), CHI2_95[dof]
    if n == 0:
        return math.nan, math.nan
    k_lo, k_hi = math.ceil(b_lo * n - 1e-9), math.floor(b_hi * n + 1e-9)  # frames inside
    if k_lo > k_hi:
        return math.nan, math.nan
    lo = d[k_lo - 1] / c if k_lo > 0 else 0.0
    hi = d[k_hi] / c if k_hi < n else math.inf
    return (float(lo), float(hi)) if lo < hi else (math.nan, math.nan)


def best_per_dof_scales(z2_by_drive, band=(0.90, 0.98), factors=None):
    """The per-DoF factors ``(q_lon, q_lat, q_heading)`` of the filter's variances that put the
    most drives' 3-DoF 95 % coverage inside ``band``, searched over ``factors`` per DoF (default
    46 log-spaced from 0.02 to 50), with each DoF's σ alone (no correlations):
    ``z2_by_drive`` a sequence of (F_d, 3) squared errors over σ per DoF (lon, lat, heading),
    one per drive (non-finite rows dropped; a drive without a finite one is refused). Returns
    ``(factors (3,), drives in the band, coverage per drive at those factors)``: what no
    rescaling of those σ — even one chosen on these drives themselves — can beat, a bound for
    a calibration measured elsewhere. Ties go
    to the first found (smallest factors)."""
    from hiacc_jax.inference.uncertainty import CHI2_95

    g = (np.exp(np.linspace(math.log(0.02), math.log(50.0), 46)) if factors is None
         else np.asarray(factors, np.float64))  # fmt: skip
    if g.ndim != 1 or g.size == 0 or not np.all(np.isfinite(g) & (g > 0)):
        raise ValueError("best_per_dof_scales: factors must be a non-empty 1-D array of finite "
                         "values > 0")  # fmt: skip
    zs = []
    for i, z in enumerate(z2_by_drive):
        z = np.asarray(z, np.float64)
        if z.ndim != 2 or z.shape[1] != 3:
            raise ValueError(f"best_per_dof_scales: drive {i}: expected (F, 3) squared errors "
                             f"over σ, got shape {z.shape}")  # fmt: skip
        z = z[np.all(np.isfinite(z), axis=1)]
        if not len(z):
            raise ValueError(f"best_per_dof_scales: drive {i} has no usable frame")
        zs.append(z)
    if not zs:
        raise ValueError("best_per_dof_scales: no drive")
    z = np.concatenate(zs)
    starts = np.cumsum([0] + [len(v) for v in zs[:-1]])
    counts = np.array([len(v) for v in zs], np.float64)
    b_lo, b_hi = band
    best = (-1, None, None)
    for a in g:
        for b in g:
            s = z[:, 0] / a + z[:, 1] / b
            inside = (s[:, None] + z[:, 2:3] / g[None, :]) <= CHI2_95[3]  # (F, len(g))
            cover = np.add.reduceat(inside, starts, axis=0) / counts[:, None]  # (drives, len(g))
            n_in = np.sum((cover >= b_lo) & (cover <= b_hi), axis=0)
            j = int(np.argmax(n_in))
            if n_in[j] > best[0]:
                best = (int(n_in[j]), np.array([a, b, g[j]]), cover[:, j])
    return best[1], best[0], best[2]
