"""Inference API: localize a batch of ground views against satellite tiles (issue 6).

``Localizer`` holds the network parameters and the :class:`~hiacc_jax.models.localizer.ModelConfig`;
:func:`localize` (or ``Localizer.localize``) validates the inputs in numpy, then runs one jitted
function (compiled once per input shape and structural option set: ``early_stop``, ``starts``,
``known_heading``; the tolerances and ``covariance_scale`` are traced): features ->
coarse-to-fine LM (:mod:`hiacc_jax.lm`) -> pose, covariance and status per sample. Nothing here
imports the training code (a training run is only read, lazily, by
:meth:`Localizer.from_checkpoint`).

Frames and units (reference spec §2.4). The satellite tile is aligned as the data pipeline does:
the prior camera position at the tile's centre, the prior heading along ``+u``. The pose is the
camera offset from the tile centre **in the camera's own heading frame**: ``longitudinal_m``
forward, ``lateral_m`` positive to the vehicle's **left**, ``heading_deg`` counter-clockwise as
displayed. Results use the order :data:`POSE_ORDER` = (lateral m, longitudinal m, heading deg),
the reference's test-output order; the camera position is also given in tile pixels ``(u, v)``.

Options (:class:`InferenceOptions`, static):

* early stopping: a ``lax.while_loop`` over LM rounds that stops once every step of a round moved
  the pose by less than ``tolerance_m`` / ``tolerance_deg`` (inference only; the training forward
  keeps the fixed count under ``lax.scan``). Without it the fixed schedule of
  :func:`hiacc_jax.lm.optimize_pose` runs, bit-for-bit the training-mode forward.
* multi-start: ``starts`` = offsets (lon m, lat m, heading deg) from the prior; the start with the
  lowest final cost wins. The zero offset is always among them, so the result is never worse in
  final cost than the single start.
* known orientation: ``known_heading=True`` fixes the heading at the prior (2-DoF).

Pose uncertainty (Laplace approximation). With the residual ``e`` of the finest step's level at
the final pose, ``H = JᵀWJ`` (the undamped Gauss-Newton Hessian w.r.t. the normalised pose) and
``σ² = cost / (N_valid·C − k)`` (``k`` estimated DoF), the normalised covariance is
``κ·σ²·H⁻¹`` on the estimated DoF (zero rows/columns for fixed ones), converted to (m, m, deg)
with the diagonal Jacobian of the unit change. ``κ = covariance_scale`` is a calibration factor
(1 = the plain Laplace value; :func:`calibrate_covariance_scale` fits it on a validation split so
that 95 % of the errors fall inside the 95 % ellipsoid). Neighbouring feature pixels are strongly
correlated, so the plain value is overconfident and κ is typically large.

Export: :func:`export_localizer` serialises the jitted function (``jax.export``, StableHLO) and
the parameters into one ``.npz``; :func:`load_exported` returns an :class:`ExportedLocalizer`
with the same ``localize`` interface.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from hiacc_jax import geometry, lm
from hiacc_jax.config import LMConfig, ModelConfig, UNetConfig, from_dict, to_dict
from hiacc_jax.models.localizer import CrossViewLocalizer, init_model
from hiacc_jax.models.unet import global_l2_normalize

#: Order of the pose, its per-step trace and the covariance in :class:`LocalizationResult`.
POSE_ORDER = ("lateral_m", "longitudinal_m", "heading_deg")
#: 95 % quantiles of χ² with 1, 2, 3 degrees of freedom.
CHI2_95 = {1: 3.841458820694124, 2: 5.991464547107979, 3: 7.814727903251178}
FEATURE_MODES = ("unet", "rgb")
EXPORT_FORMAT = "hiacc_jax.inference.export/1"

#: Number of times the jitted core has been traced (tests check that a second call does not).
TRACE_COUNT = {"core": 0}


# ----------------------------------------------------------------------------------------------
# Options and results


@dataclass(frozen=True)
class InferenceOptions:
    """Inference options (hashable). ``early_stop``, ``starts`` and ``known_heading`` are part of
    the jit cache key; the tolerances and ``covariance_scale`` are passed as traced values.

    Attributes:
      early_stop: stop the LM once a round's steps are all below the tolerance (``while_loop``).
      tolerance_m, tolerance_deg: step size below which a step counts as converged (per DoF).
        Also defines ``converged`` without early stopping (the last round's steps).
      starts: initial offsets from the prior, each (lon m, lat m, heading deg); ``(0, 0, 0)`` is
        added first if absent. Use :func:`start_grid` for a grid.
      known_heading: keep the heading at the prior (2-DoF, the paper's Fig. 4 setting).
      covariance_scale: calibration factor κ of the Laplace covariance (see the module doc).
    """

    early_stop: bool = False
    tolerance_m: float = 0.02
    tolerance_deg: float = 0.01
    starts: tuple[tuple[float, float, float], ...] = ((0.0, 0.0, 0.0),)
    known_heading: bool = False
    covariance_scale: float = 1.0

    def __post_init__(self):
        starts = tuple(tuple(float(x) for x in s) for s in self.starts)
        if any(len(s) != 3 for s in starts):
            raise ValueError(
                "InferenceOptions.starts must be (lon m, lat m, heading deg) triples, "
                f"got {self.starts}"
            )
        if any(not all(math.isfinite(x) for x in s) for s in starts):
            raise ValueError(f"InferenceOptions.starts must be finite, got {self.starts}")
        if (0.0, 0.0, 0.0) not in starts:
            starts = ((0.0, 0.0, 0.0),) + starts
        else:  # the zero start first, order otherwise kept, duplicates dropped
            rest = [s for s in dict.fromkeys(starts) if s != (0.0, 0.0, 0.0)]
            starts = ((0.0, 0.0, 0.0), *rest)
        object.__setattr__(self, "starts", starts)
        for name in ("tolerance_m", "tolerance_deg"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"InferenceOptions.{name} must be finite and >= 0, got {v}")
        if not (math.isfinite(self.covariance_scale) and self.covariance_scale > 0):
            raise ValueError(
                f"InferenceOptions.covariance_scale must be > 0, got {self.covariance_scale}"
            )

    def replace(self, **changes) -> InferenceOptions:
        return dataclasses.replace(self, **changes)


def start_grid(lon_m=(-10.0, 0.0, 10.0), lat_m=(-10.0, 0.0, 10.0), heading_deg=(0.0,)):
    """A grid of start offsets (lon m, lat m, heading deg) for ``InferenceOptions.starts``."""
    return tuple((float(a), float(b), float(c)) for a in lon_m for b in lat_m for c in heading_deg)


@dataclass(frozen=True)
class LocalizationResult:
    """What :func:`localize` returns for a batch of ``B`` samples (numpy arrays).

    Attributes:
      pose: (B, 3) (lateral m, longitudinal m, heading deg): the camera offset from the tile
        centre in the camera's heading frame (lateral positive left, heading CCW as displayed).
      poses: (B, S, 3) the same after every LM step (after an early stop: the final pose repeated).
      pose_norm: (B, 3) the LM's normalised pose (ŝu, ŝv, θ̂) (lon, lat, heading; spec §2.4).
      camera_px: (B, 2) camera centre (u, v) in the satellite tile's pixels (column, row).
      cost: (B,) the finest step level's cost Σ w‖e‖² at the final pose.
      step_cost: (B, S) cost at each step's input pose (NaN for steps not run).
      covariance: (B, 3, 3) in (m, m, deg) and :data:`POSE_ORDER`; zero rows/columns for fixed
        DoF; NaN where ``degenerate``.
      n_valid: (B,) used ground pixels inside the map at the final pose (finest step level).
      n_steps: (B,) LM steps run (``S`` without early stopping).
      start_index: (B,) index into ``InferenceOptions.starts`` of the winning start.
      start_costs: (B, n_starts) final cost of every start (inf for a degenerate or off-map one).
      status: (B,) int32 LM status bits (:data:`hiacc_jax.lm.STATUS_NAMES`) of the winning start.
      converged: (B,) the last round's steps were all below the tolerance, and not degenerate.
      left_map: (B,) the camera position left the satellite tile.
      degenerate: (B,) a step was skipped (singular / non-finite system, no valid pixels) or the
        final Hessian is not positive definite on the estimated DoF.
    """

    pose: np.ndarray
    poses: np.ndarray
    pose_norm: np.ndarray
    camera_px: np.ndarray
    cost: np.ndarray
    step_cost: np.ndarray
    covariance: np.ndarray
    n_valid: np.ndarray
    n_steps: np.ndarray
    start_index: np.ndarray
    start_costs: np.ndarray
    status: np.ndarray
    converged: np.ndarray
    left_map: np.ndarray
    degenerate: np.ndarray

    @property
    def lateral_m(self) -> np.ndarray:
        return self.pose[:, 0]

    @property
    def longitudinal_m(self) -> np.ndarray:
        return self.pose[:, 1]

    @property
    def heading_deg(self) -> np.ndarray:
        return self.pose[:, 2]

    def describe_status(self, index: int) -> list[str]:
        """Names of the status bits of sample ``index``."""
        return lm.describe_status(int(self.status[index]))


# ----------------------------------------------------------------------------------------------
# Features


def rgb_pyramid(images: jax.Array, levels: Sequence[int]) -> dict[int, jax.Array]:
    """Raw-RGB "features": the image average-pooled to each level's stride ``2^(3−l)``, then
    globally L2-normalised per sample like the U-Net features. images (B, H, W, 3); H, W must be
    multiples of the coarsest stride. Returns ``{level: (B, H/s, W/s, 3)}``."""
    B, H, W, C = images.shape
    out = {}
    for level in levels:
        s = 2 ** (3 - level)
        if H % s or W % s:
            raise ValueError(
                f"rgb features: image {H}x{W} is not divisible by the level-{level} stride {s}"
            )
        pooled = images.reshape(B, H // s, s, W // s, s, C).mean(axis=(2, 4))
        out[level] = global_l2_normalize(pooled)
    return out


def _features(params, sat, grd, model_config: ModelConfig, feature_mode: str):
    """Per-level satellite/ground features and ground confidences (None for rgb)."""
    if feature_mode == "rgb":
        levels = model_config.lm.levels
        return rgb_pyramid(sat, levels), rgb_pyramid(grd, levels), None
    model = CrossViewLocalizer(model_config)
    sat_feats, grd_feats, grd_confs = model.apply(
        {"params": params}, sat, grd, method=CrossViewLocalizer.extract
    )
    return sat_feats, grd_feats, grd_confs


# ----------------------------------------------------------------------------------------------
# The LM with early stopping (one sample, one start)


def _step_small(delta_norm, cfg: LMConfig, tol):
    """(...) bool: every DoF of a normalised step below the metric tolerance ``tol`` (3,)
    (lon m, lat m, heading deg; a traced array, so a new tolerance does not recompile)."""
    scale = jnp.asarray(
        [cfg.shift_range_lon_m, cfg.shift_range_lat_m, cfg.rotation_range_deg], delta_norm.dtype
    )
    return jnp.all(jnp.abs(delta_norm) * scale <= tol.astype(delta_norm.dtype), axis=-1)


def _lm_early_stop(inputs, init_pose, cfg: LMConfig, tol, damping_param):
    """The coarse-to-fine schedule of :func:`hiacc_jax.lm.optimize_pose` with an early exit.

    ``iteration_first``: rounds (one step per level) until a round's steps are all small or
    ``n_iters`` rounds ran. ``level_first``: per level, steps until one is small or ``n_iters``.
    Returns (final pose (3,), poses (S, 3), step costs (S,), status (), n_steps (), converged ()).
    """
    S, L = cfg.n_steps, len(cfg.levels)
    dtype = init_pose.dtype
    zero_draw = jnp.zeros(2, dtype)
    poses0 = jnp.broadcast_to(init_pose, (S, 3))
    costs0 = jnp.full((S,), jnp.nan, dtype)

    def step(pose, level):
        return lm.lm_step(pose, inputs[level], cfg, damping_param, zero_draw, init_pose)

    if cfg.schedule == "iteration_first":

        def cond(state):
            r, _, _, _, _, done = state
            return (r < cfg.n_iters) & ~done

        def body(state):
            r, pose, poses, costs, status, _ = state
            small = jnp.bool_(True)
            for i, level in enumerate(cfg.levels):
                pose, info = step(pose, level)
                k = r * L + i
                poses = poses.at[k].set(pose)
                costs = costs.at[k].set(info.cost)
                status = status | info.status
                small = small & _step_small(info.delta, cfg, tol)
            return r + 1, pose, poses, costs, status, small

        state = (jnp.int32(0), init_pose, poses0, costs0, jnp.int32(0), jnp.bool_(False))
        r, pose, poses, costs, status, converged = jax.lax.while_loop(cond, body, state)
        n_steps = r * L
    else:
        pose, poses, costs, status, k = init_pose, poses0, costs0, jnp.int32(0), jnp.int32(0)
        converged = jnp.bool_(False)
        for level in cfg.levels:

            def cond(state):
                t, _, _, _, _, _, done = state
                return (t < cfg.n_iters) & ~done

            def body(state, level=level):
                t, k, pose, poses, costs, status, _ = state
                pose, info = step(pose, level)
                poses = poses.at[k].set(pose)
                costs = costs.at[k].set(info.cost)
                return (
                    t + 1,
                    k + 1,
                    pose,
                    poses,
                    costs,
                    status | info.status,
                    _step_small(info.delta, cfg, tol),
                )

            state = (jnp.int32(0), k, pose, poses, costs, status, jnp.bool_(False))
            _, k, pose, poses, costs, status, converged = jax.lax.while_loop(cond, body, state)
        n_steps = k
    poses = jnp.where((jnp.arange(S) >= n_steps)[:, None], pose, poses)
    return pose, poses, costs, status, n_steps, converged


def _fixed_converged(delta, cfg: LMConfig, tol):
    """Converged flag of a fixed-count run from its (S, 3) steps: the last round all small."""
    last = len(cfg.levels) if cfg.schedule == "iteration_first" else 1
    return jnp.all(_step_small(delta[-last:], cfg, tol))


# ----------------------------------------------------------------------------------------------
# The jitted core


def _lm_config(model_config: ModelConfig, options: InferenceOptions) -> LMConfig:
    cfg = model_config.lm
    return cfg.replace(estimate_heading=False) if options.known_heading else cfg


def _origin_image_px(A: int, stride: int, convention: str) -> float:
    """Tile pixel of the LM's origin at a level of stride ``stride``: feature cell ``j`` covers tile
    pixels centred at ``s·j + (s − 1)/2`` (``(A − 1)/2`` for the default convention)."""
    return stride * geometry.satellite_origin_px(A // stride, convention) + (stride - 1) / 2


def _dynamic_options(options: InferenceOptions) -> np.ndarray:
    """The options passed as traced values: (tol lon m, tol lat m, tol heading deg, κ)."""
    return np.asarray(
        [options.tolerance_m, options.tolerance_m, options.tolerance_deg, options.covariance_scale],
        np.float32,
    )


def _static_options(options: InferenceOptions) -> InferenceOptions:
    """The options that shape the computation (the jit cache key): tolerances and κ are traced."""
    return options.replace(tolerance_m=0.0, tolerance_deg=0.0, covariance_scale=1.0)


def _core_impl(
    params,
    sat,
    grd,
    K,
    init_pose_norm,
    sat_extent_m,
    dyn,
    *,
    model_config: ModelConfig,
    options: InferenceOptions,
    feature_mode: str,
) -> dict:
    """Features, LM (every start), best start, covariance. All arrays batched over B.

    sat (B, A, A, 3), grd (B, H, W, 3) float32 in [0, 1]; K (B, 3, 3); init_pose_norm (B, 3);
    sat_extent_m (B,); dyn (4,) :func:`_dynamic_options` (tolerances and κ; ``options``' own
    values of those are ignored). Returns a dict of arrays (see :class:`LocalizationResult`).
    """
    TRACE_COUNT["core"] += 1
    dyn = jnp.asarray(dyn, jnp.float32)
    tol, kappa = dyn[:3], dyn[3]
    cfg = _lm_config(model_config, options)
    sat_feats, grd_feats, grd_confs = _features(params, sat, grd, model_config, feature_mode)
    if not cfg.use_confidence:
        grd_confs = None
    damping = params["damping"] if cfg.damping == "trainable" else jnp.zeros(3, jnp.float32)
    grd_hw = tuple(grd.shape[1:3])
    A = sat.shape[1]
    scale_norm = np.asarray(
        [cfg.shift_range_lon_m, cfg.shift_range_lat_m, cfg.rotation_range_deg], np.float32
    )
    safe_scale = np.where(scale_norm > 0, scale_norm, 1.0)
    start_offsets = jnp.asarray(
        np.asarray(options.starts, np.float32) / safe_scale * (scale_norm > 0)
    )
    active = jnp.asarray(np.asarray(cfg.active_dofs, np.float32))
    k_active = float(np.sum(cfg.active_dofs))
    last_level = cfg.step_levels[-1]
    n_channels = sat_feats[last_level].shape[-1]

    def one_start(sf, gf, gc, Kb, ext, inputs, start):
        if options.early_stop:
            pose, poses, costs, status, n_steps, small = _lm_early_stop(
                inputs, start, cfg, tol, damping
            )
            status = status | jnp.where(lm.outside_map(pose, ext, cfg), lm.STATUS_LEFT_MAP, 0)
        else:
            res = lm.optimize_pose(
                sf,
                gf,
                Kb,
                grd_image_hw=grd_hw,
                cfg=cfg,
                sat_extent_m=ext,
                init_pose=start,
                grd_confs=gc,
                damping_param=damping,
            )
            pose, poses, costs, status = res.pose, res.poses, res.cost, res.status
            n_steps, small = jnp.int32(cfg.n_steps), _fixed_converged(res.delta, cfg, tol)
        H, _, cost, n_valid = lm.normal_equations(pose, inputs[last_level], cfg)
        return pose, poses, costs, status.astype(jnp.int32), n_steps, small, H, cost, n_valid

    def one_sample(sf, gf, gc, Kb, ext, init):
        inputs = {
            level: lm.prepare_level(
                sf[level], gf[level], Kb, grd_hw, ext, cfg, None if gc is None else gc[level]
            )
            for level in cfg.levels
        }
        starts = init[None, :] + start_offsets
        out = jax.vmap(lambda s: one_start(sf, gf, gc, Kb, ext, inputs, s))(starts)
        pose, poses, costs, status, n_steps, small, H, cost, n_valid = out
        bad_bits = (
            lm.STATUS_DEGENERATE
            | lm.STATUS_NONFINITE
            | lm.STATUS_NO_VALID_PIXELS
            | lm.STATUS_LEFT_MAP
        )
        usable = ((status & bad_bits) == 0) & jnp.isfinite(cost)
        start_costs = jnp.where(usable, cost, jnp.inf)
        best = jnp.where(jnp.any(usable), jnp.argmin(start_costs), 0)
        pick = lambda x: x[best]  # noqa: E731
        pose, poses, costs, status, n_steps, small, H, cost, n_valid = map(
            pick, (pose, poses, costs, status, n_steps, small, H, cost, n_valid)
        )
        # Laplace covariance on the estimated DoF (normalised units), κ·σ²·H⁻¹.
        H_act = H * active[:, None] * active[None, :] + jnp.diag(1.0 - active)
        eig = jnp.linalg.eigvalsh(H_act)
        pd = jnp.all(jnp.isfinite(H_act)) & (eig[0] > 1e-9 * jnp.maximum(eig[-1], 1e-30))
        dof = jnp.maximum(n_valid.astype(H.dtype) * n_channels - k_active, 1.0)
        sigma2 = cost / dof
        H_inv = jnp.linalg.inv(jnp.where(pd, H_act, jnp.eye(3, dtype=H.dtype)))
        cov_norm = kappa * sigma2 * H_inv * active[:, None] * active[None, :]
        # (lon, lat, heading) normalised -> (lat m, lon m, heading deg)
        J = jnp.asarray(
            np.array(
                [[0.0, scale_norm[1], 0.0], [scale_norm[0], 0.0, 0.0], [0.0, 0.0, scale_norm[2]]],
                np.float32,
            )
        )
        cov = J @ cov_norm @ J.T
        cov = jnp.where(pd & (n_valid > 0), 0.5 * (cov + cov.T), jnp.nan)
        degenerate = (
            ~pd
            | (n_valid == 0)
            | (
                (status & (lm.STATUS_DEGENERATE | lm.STATUS_NONFINITE | lm.STATUS_NO_VALID_PIXELS))
                != 0
            )
        )
        pose_m = geometry.denormalize_pose(
            pose, cfg.shift_range_lon_m, cfg.shift_range_lat_m, cfg.rotation_range_deg
        )
        stride = 2 ** (3 - last_level)
        cam_px = geometry.camera_position_px(
            pose_m, ext / A, _origin_image_px(A, stride, cfg.satellite_origin)
        )

        def to_out(p):  # (lon, lat, θ̂) normalised -> (lat m, lon m, heading deg)
            return jnp.stack(
                [p[..., 1] * scale_norm[1], p[..., 0] * scale_norm[0], p[..., 2] * scale_norm[2]],
                axis=-1,
            )

        return {
            "pose": to_out(pose),
            "poses": to_out(poses),
            "pose_norm": pose,
            "camera_px": cam_px,
            "cost": cost,
            "step_cost": costs,
            "covariance": cov,
            "n_valid": n_valid,
            "n_steps": n_steps,
            "start_index": best.astype(jnp.int32),
            "start_costs": start_costs,
            "status": status,
            "converged": small & ~degenerate,
            "left_map": (status & lm.STATUS_LEFT_MAP) != 0,
            "degenerate": degenerate,
        }

    return jax.vmap(one_sample)(sat_feats, grd_feats, grd_confs, K, sat_extent_m, init_pose_norm)


_core = jax.jit(_core_impl, static_argnames=("model_config", "options", "feature_mode"))


# ----------------------------------------------------------------------------------------------
# Validation (numpy, before tracing)


def _check_images(name: str, x, *, square: bool) -> np.ndarray:
    x = np.asarray(x)
    if x.ndim != 4 or x.shape[-1] != 3:
        raise ValueError(f"{name} must have shape (B, H, W, 3) (RGB, channels last), got {x.shape}")
    if square and x.shape[1] != x.shape[2]:
        raise ValueError(f"{name} must be square tiles (B, A, A, 3), got {x.shape}")
    if min(x.shape[1:3]) < 16:
        raise ValueError(f"{name}: images of {x.shape[1]}x{x.shape[2]} are too small (min 16 px)")
    if x.dtype == np.uint8:
        return x.astype(np.float32) / np.float32(255.0)
    if not np.issubdtype(x.dtype, np.floating):
        raise ValueError(f"{name} must be float in [0, 1] or uint8, got dtype {x.dtype}")
    x = x.astype(np.float32)
    finite = np.isfinite(x).reshape(x.shape[0], -1).all(axis=1)
    if not finite.all():
        raise ValueError(f"{name}: sample {int(np.argmin(finite))} contains NaN or inf")
    lo, hi = float(x.min()), float(x.max())
    if lo < -1e-6 or hi > 1.0 + 1e-6:
        raise ValueError(
            f"{name} values must lie in [0, 1] (float RGB, k/255), got range [{lo:.4g}, {hi:.4g}]"
            + ("; 0..255 images: pass uint8 or divide by 255" if hi > 1.5 else "")
        )
    return x


def _check_intrinsics(K, B: int, grd_hw) -> np.ndarray:
    K = np.asarray(K, np.float64)
    if K.shape == (3, 3):
        K = np.broadcast_to(K, (B, 3, 3))
    if K.shape != (B, 3, 3):
        raise ValueError(f"K must have shape ({B}, 3, 3) (or (3, 3) for all), got {K.shape}")
    H, W = grd_hw
    for b in range(B):
        k = K[b]
        where = f"K[{b}] = {k.tolist()}"
        if not np.all(np.isfinite(k)):
            raise ValueError(f"{where}: not finite")
        if not np.allclose(k[2], [0, 0, 1]) or abs(k[1, 0]) > 1e-9:
            raise ValueError(f"{where}: an intrinsic matrix has rows (fx s cx), (0 fy cy), (0 0 1)")
        fx, fy, cx, cy = k[0, 0], k[1, 1], k[0, 2], k[1, 2]
        if not (0.05 * W <= fx <= 20 * W and 0.05 * H <= fy <= 20 * W and 0.2 <= fy / fx <= 5):
            raise ValueError(
                f"{where}: implausible focal lengths fx={fx:.4g}, fy={fy:.4g} for a {H}x{W} image "
                "(is K scaled to the image size given?)"
            )
        if not (-0.5 <= cx <= W - 0.5):
            raise ValueError(f"{where}: principal point cx={cx:.4g} outside the image width {W}")
        if not (-0.5 <= cy < H - 1):
            raise ValueError(
                f"{where}: principal point cy={cy:.4g} leaves no ground rows below the horizon "
                f"in a {H}-row image"
            )
    return K.astype(np.float32)


def _per_sample(name: str, value, B: int) -> np.ndarray:
    v = np.asarray(value, np.float64)
    if v.ndim == 0:
        v = np.full((B,), float(v))
    if v.shape != (B,):
        raise ValueError(f"{name} must be a scalar or shape ({B},), got shape {v.shape}")
    if not np.all(np.isfinite(v)):
        raise ValueError(
            f"{name}: sample {int(np.argmin(np.isfinite(v)))} is not finite ({v.tolist()})"
        )
    return v


def _check_prior(prior_lon_m, prior_lat_m, prior_heading_deg, B: int, cfg: LMConfig) -> np.ndarray:
    """Normalised (B, 3) initial pose from the metric prior, within the search ranges."""
    out = []
    for name, value, rng in (
        ("prior_lon_m", prior_lon_m, cfg.shift_range_lon_m),
        ("prior_lat_m", prior_lat_m, cfg.shift_range_lat_m),
        ("prior_heading_deg", prior_heading_deg, cfg.rotation_range_deg),
    ):
        v = _per_sample(name, value, B)
        bad = np.flatnonzero(np.abs(v) > rng * (1 + 1e-6))
        if bad.size:
            raise ValueError(
                f"{name}[{int(bad[0])}] = {v[bad[0]]:.6g} is outside the search range ±{rng:g}"
                + (" (this DoF is fixed by a zero range)" if rng == 0 else "")
            )
        out.append(v / rng if rng > 0 else np.zeros_like(v))
    return np.stack(out, axis=1).astype(np.float32)


def prepare_inputs(
    config: ModelConfig,
    sat,
    grd,
    K,
    prior_lon_m=0.0,
    prior_lat_m=0.0,
    prior_heading_deg=0.0,
    sat_extent_m=None,
    feature_mode: str = "unet",
):
    """Validate and convert the inputs of :func:`localize` (numpy). Returns the core's arrays
    ``(sat, grd, K, init_pose_norm, sat_extent_m)``; raises ValueError naming the bad argument."""
    sat = _check_images("sat", sat, square=True)
    grd = _check_images("grd", grd, square=False)
    B = sat.shape[0]
    if grd.shape[0] != B:
        raise ValueError(f"sat and grd batch sizes differ: {B} vs {grd.shape[0]}")
    if feature_mode == "rgb":
        for name, x in (("sat", sat), ("grd", grd)):
            if x.shape[1] % 8 or x.shape[2] % 8:
                raise ValueError(
                    f"{name}: rgb features need sizes divisible by 8, got {x.shape[1:3]}"
                )
    K = _check_intrinsics(K, B, grd.shape[1:3])
    init = _check_prior(prior_lon_m, prior_lat_m, prior_heading_deg, B, config.lm)
    ext = _per_sample(
        "sat_extent_m", config.sat_extent_m if sat_extent_m is None else sat_extent_m, B
    )
    if np.any(ext <= 0):
        raise ValueError(f"sat_extent_m must be > 0 metres, got {ext.tolist()}")
    return sat, grd, K, init, ext.astype(np.float32)


def _to_result(out: Mapping) -> LocalizationResult:
    return LocalizationResult(
        **{f.name: np.asarray(out[f.name]) for f in dataclasses.fields(LocalizationResult)}
    )


# ----------------------------------------------------------------------------------------------
# The public API


@dataclass(frozen=True, eq=False)
class Localizer:
    """Network parameters + model configuration, ready to :meth:`localize`.

    Attributes:
      params: the ``"params"`` collection of :class:`CrossViewLocalizer` (``{}`` for rgb).
      config: the :class:`ModelConfig` (networks, LM, default satellite extent).
      feature_mode: ``"unet"`` (the networks) or ``"rgb"`` (raw RGB average-pooled to the levels:
        no network, for geometry checks on domain-gap-free data).
    """

    params: Any
    config: ModelConfig
    feature_mode: str = "unet"

    def __post_init__(self):
        if self.feature_mode not in FEATURE_MODES:
            raise ValueError(
                f"feature_mode must be one of {FEATURE_MODES}, got {self.feature_mode!r}"
            )
        if self.config.optimizer != "lm" or self.config.projection != "s2gp_homography":
            raise ValueError(
                "Localizer runs the method (LM with the S2GP homography); this ModelConfig is an "
                f"ablation (optimizer={self.config.optimizer!r}, "
                f"projection={self.config.projection!r}): evaluate it with "
                "`python -m experiments.kitti eval` (hiacc_jax.evaluate runs the model's forward)"
            )

    @classmethod
    def random(cls, config: ModelConfig | None = None, seed: int = 0) -> Localizer:
        """Untrained networks (``init_model``)."""
        config = ModelConfig() if config is None else config
        return cls(init_model(config, jax.random.key(seed))["params"], config)

    @classmethod
    def raw_rgb(cls, lm_config: LMConfig | None = None, **model_overrides) -> Localizer:
        """No network: raw RGB features (see ``feature_mode``)."""
        lm_config = LMConfig() if lm_config is None else lm_config
        unet = UNetConfig.compact(64, levels=tuple(sorted(set(lm_config.levels))))
        return cls({}, ModelConfig(unet=unet, lm=lm_config, **model_overrides), "rgb")

    @classmethod
    def from_reference(
        cls, source: str | os.PathLike, config: ModelConfig | None = None
    ) -> Localizer:
        """The authors' checkpoint (``.pth`` / ``.npz`` state_dict); default
        ``ModelConfig.reference()``."""
        from hiacc_jax.models.localizer import params_from_reference_checkpoint

        config = ModelConfig.reference() if config is None else config
        if not Path(source).is_file():
            raise FileNotFoundError(f"reference checkpoint {source} does not exist")
        return cls(params_from_reference_checkpoint(source, config)["params"], config)

    @classmethod
    def from_checkpoint(cls, run_dir: str | os.PathLike, which: str = "best") -> Localizer:
        """A training run directory written by :mod:`hiacc_jax.train` (its config.json and the
        ``best`` or ``latest`` orbax checkpoint)."""
        from hiacc_jax import train  # lazily: inference does not need the training code

        params, record = train.load_run_params(run_dir, which)
        config = from_dict(ModelConfig, record["model"])
        return cls(params, config)

    def localize(
        self,
        sat,
        grd,
        K,
        *,
        prior_lon_m=0.0,
        prior_lat_m=0.0,
        prior_heading_deg=0.0,
        sat_extent_m=None,
        options: InferenceOptions | None = None,
    ) -> LocalizationResult:
        """See :func:`localize`."""
        options = InferenceOptions() if options is None else options
        args = prepare_inputs(
            self.config,
            sat,
            grd,
            K,
            prior_lon_m,
            prior_lat_m,
            prior_heading_deg,
            sat_extent_m,
            self.feature_mode,
        )
        out = _core(
            self.params,
            *args,
            _dynamic_options(options),
            model_config=self.config,
            options=_static_options(options),
            feature_mode=self.feature_mode,
        )
        return _to_result(out)

    def export(self, path: str | os.PathLike, **kwargs) -> Path:
        """See :func:`export_localizer`."""
        return export_localizer(self, path, **kwargs)


def localize(
    localizer: Localizer,
    sat,
    grd,
    K,
    *,
    prior_lon_m=0.0,
    prior_lat_m=0.0,
    prior_heading_deg=0.0,
    sat_extent_m=None,
    options: InferenceOptions | None = None,
) -> LocalizationResult:
    """Localize a batch of ground images in their satellite tiles.

    Args:
      localizer: parameters and config.
      sat: (B, A, A, 3) aligned satellite tiles (prior camera at the centre, prior heading along
        +u), float RGB in [0, 1] or uint8.
      grd: (B, H, W, 3) ground images, float RGB in [0, 1] or uint8.
      K: (B, 3, 3) or (3, 3) intrinsics of the ground images at (H, W), pixels.
      prior_lon_m, prior_lat_m, prior_heading_deg: scalar or (B,) initial pose relative to the
        tile centre (metres forward / left, degrees CCW); must lie inside the search ranges of
        ``localizer.config.lm`` (default 0: the tile's alignment).
      sat_extent_m: scalar or (B,) side of the tiles in metres (default ``config.sat_extent_m``).
      options: :class:`InferenceOptions`.
    Returns:
      :class:`LocalizationResult`. The jitted core is compiled once per input shape and structural
      options (``early_stop``, ``starts``, ``known_heading``); new tolerances or
      ``covariance_scale`` do not recompile.
    Raises:
      ValueError naming the argument for malformed inputs (checked before tracing).
    """
    return localizer.localize(
        sat,
        grd,
        K,
        prior_lon_m=prior_lon_m,
        prior_lat_m=prior_lat_m,
        prior_heading_deg=prior_heading_deg,
        sat_extent_m=sat_extent_m,
        options=options,
    )


# ----------------------------------------------------------------------------------------------
# Uncertainty calibration


def mahalanobis_sq(errors, covariance, active=(True, True, True)) -> np.ndarray:
    """Squared Mahalanobis distances (N,) of errors (N, 3) (m, m, deg; :data:`POSE_ORDER`) under
    covariances (N, 3, 3), over the ``active`` components only."""
    errors, covariance = np.asarray(errors, np.float64), np.asarray(covariance, np.float64)
    idx = np.flatnonzero(np.asarray(active, bool))
    e = errors[:, idx]
    C = covariance[:, idx][:, :, idx]
    return np.einsum("ni,ni->n", e, np.linalg.solve(C, e[..., None])[..., 0])


def coverage_95(errors, covariance, active=(True, True, True)) -> float:
    """Fraction of errors inside the 95 % ellipsoid (χ² quantile with len(active) DoF)."""
    d2 = mahalanobis_sq(errors, covariance, active)
    return float(np.mean(d2 <= CHI2_95[int(np.sum(active))]))


def calibrate_covariance_scale(errors, covariance, active=(True, True, True)) -> float:
    """κ such that scaling the covariances by κ puts exactly 95 % of the errors inside the 95 %
    ellipsoid: κ = quantile_0.95(d²) / χ²_0.95. Fit it on a validation split."""
    d2 = mahalanobis_sq(errors, covariance, active)
    if not np.all(np.isfinite(d2)) or d2.size < 20:
        raise ValueError(
            f"need >= 20 finite Mahalanobis distances to calibrate, got {d2.size} "
            f"({int(np.sum(~np.isfinite(d2)))} not finite)"
        )
    return float(np.quantile(d2, 0.95) / CHI2_95[int(np.sum(active))])


# ----------------------------------------------------------------------------------------------
# Export (jax.export / StableHLO)


def export_localizer(
    localizer: Localizer,
    path: str | os.PathLike,
    *,
    sat_side: int,
    grd_hw: tuple[int, int],
    batch_size: int | None = None,
    options: InferenceOptions | None = None,
    platforms: Sequence[str] | None = None,
) -> Path:
    """Serialise the jitted inference function and the parameters into ``path`` (``.npz``).

    The function takes the flattened parameters as arguments (so the artefact is the StableHLO
    module + the weights, not weights baked in as constants). Shapes are fixed except the batch
    when ``batch_size`` is None (a symbolic dimension). ``platforms`` defaults to the current
    backend (e.g. ``("cpu", "cuda")`` for both).
    """
    from jax import export as jex

    options = InferenceOptions() if options is None else options
    leaves, treedef = jax.tree.flatten(localizer.params)
    leaves = [np.asarray(x) for x in leaves]

    def fn(flat_params, sat, grd, K, init, ext):
        params = jax.tree.unflatten(treedef, flat_params)
        return _core_impl(
            params,
            sat,
            grd,
            K,
            init,
            ext,
            _dynamic_options(options),
            model_config=localizer.config,
            options=_static_options(options),
            feature_mode=localizer.feature_mode,
        )

    B = jex.symbolic_shape("b")[0] if batch_size is None else int(batch_size)
    H, W = (int(x) for x in grd_hw)
    f32 = jnp.float32
    specs = (
        [jax.ShapeDtypeStruct(x.shape, x.dtype) for x in leaves],
        jax.ShapeDtypeStruct((B, sat_side, sat_side, 3), f32),
        jax.ShapeDtypeStruct((B, H, W, 3), f32),
        jax.ShapeDtypeStruct((B, 3, 3), f32),
        jax.ShapeDtypeStruct((B, 3), f32),
        jax.ShapeDtypeStruct((B,), f32),
    )
    kw = {} if platforms is None else {"platforms": tuple(platforms)}
    exported = jex.export(jax.jit(fn), **kw)(*specs)
    meta = {
        "format": EXPORT_FORMAT,
        "jax_version": jax.__version__,
        "model_config": to_dict(localizer.config),
        "options": to_dict(options),
        "feature_mode": localizer.feature_mode,
        "sat_side": int(sat_side),
        "grd_hw": [H, W],
        "batch_size": batch_size,
        "platforms": list(exported.platforms),
        "n_params": len(leaves),
    }
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    arrays = {f"param_{i:05d}": x for i, x in enumerate(leaves)}
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez(
        tmp,
        stablehlo=np.frombuffer(exported.serialize(), np.uint8),
        meta=np.asarray(json.dumps(meta)),
        **arrays,
    )
    os.replace(tmp, path)
    return path


class ExportedLocalizer:
    """An exported artefact loaded back (:func:`load_exported`); ``localize`` as :class:`Localizer`
    (the options are those fixed at export)."""

    def __init__(self, path: str | os.PathLike):
        from jax import export as jex

        self.path = Path(path)
        if not self.path.is_file():
            raise FileNotFoundError(f"exported localizer {self.path} does not exist")
        try:
            with np.load(self.path, allow_pickle=False) as z:
                meta = json.loads(str(z["meta"]))
                blob = bytearray(z["stablehlo"].tobytes())
                self.params = [
                    np.asarray(z[f"param_{i:05d}"]) for i in range(int(meta["n_params"]))
                ]
        except (KeyError, ValueError, OSError) as exc:
            raise ValueError(f"{self.path} is not an exported localizer: {exc}") from exc
        if meta.get("format") != EXPORT_FORMAT:
            raise ValueError(
                f"{self.path}: format {meta.get('format')!r}, expected {EXPORT_FORMAT!r}"
            )
        self.meta = meta
        self.config = from_dict(ModelConfig, meta["model_config"], self.path)
        self.options = from_dict(InferenceOptions, meta["options"], self.path)
        self.feature_mode = meta["feature_mode"]
        self.exported = jex.deserialize(blob)

    def localize(
        self,
        sat,
        grd,
        K,
        *,
        prior_lon_m=0.0,
        prior_lat_m=0.0,
        prior_heading_deg=0.0,
        sat_extent_m=None,
    ) -> LocalizationResult:
        args = prepare_inputs(
            self.config,
            sat,
            grd,
            K,
            prior_lon_m,
            prior_lat_m,
            prior_heading_deg,
            sat_extent_m,
            self.feature_mode,
        )
        sat, grd = args[0], args[1]
        want = (self.meta["sat_side"], tuple(self.meta["grd_hw"]))
        if (sat.shape[1], tuple(grd.shape[1:3])) != want:
            raise ValueError(
                f"{self.path} was exported for sat {want[0]}² and grd {want[1]}, got "
                f"sat {sat.shape[1:3]} and grd {grd.shape[1:3]}"
            )
        if self.meta["batch_size"] is not None and sat.shape[0] != self.meta["batch_size"]:
            raise ValueError(
                f"{self.path} was exported for batch {self.meta['batch_size']}, got {sat.shape[0]}"
            )
        return _to_result(self.exported.call(self.params, *args))


def load_exported(path: str | os.PathLike) -> ExportedLocalizer:
    """Load an artefact written by :func:`export_localizer`."""
    return ExportedLocalizer(path)
