"""The jitted core: features (U-Net or raw RGB), then per sample one of

* ``search="none"``, ``refinement="converged"``: every start refined coarse to fine over the LM
  levels by the accept/reject LM until converged (:func:`hiacc_jax.refine.refine`);
* ``search="none"``, ``refinement="schedule"``: the paper's coarse-to-fine LM, with an early exit
  (``early_stop``: a ``lax.while_loop`` over LM rounds that stops once every step of a round moved
  the pose by less than the tolerance) or the fixed schedule of :func:`hiacc_jax.lm.optimize_pose`,
  bit-for-bit the training-mode forward;
* ``search="dense"``: :func:`hiacc_jax.refine.search_and_refine` (dense cost, top-k minima, each
  refined, the lowest cost refined to convergence);

the best start, the covariance at the final pose (finest level). Arrays only (bare poses in
:data:`~hiacc_jax.pose.POSE_ORDER`); the named types are built at the API boundary. Everything
but the fixed schedule is for inference only (``while_loop``: not reverse-differentiable).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from hiacc_jax import geometry, lm, refine
from hiacc_jax.config import LMConfig, ModelConfig
from hiacc_jax.inference.types import InferenceOptions
from hiacc_jax.inference.uncertainty import laplace_covariance
from hiacc_jax.models.localizer import CrossViewLocalizer
from hiacc_jax.models.unet import global_l2_normalize
from hiacc_jax.pose import Pose, PoseScale

#: Number of times the jitted core has been traced (tests check that a second call does not).
TRACE_COUNT = {"core": 0}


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


def features(params, sat, grd, model_config: ModelConfig, feature_mode: str):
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


def step_small(delta_norm, cfg: LMConfig, tol):
    """(...) bool: every DoF of a normalised step (..., 3) below the metric tolerance ``tol`` (3,)
    (lon m, lat m, heading deg; a traced array, so a new tolerance does not recompile)."""
    scale = PoseScale.of(cfg).as_array(delta_norm.dtype)
    return jnp.all(jnp.abs(delta_norm) * scale <= tol.astype(delta_norm.dtype), axis=-1)


def lm_early_stop(inputs, init_pose, cfg: LMConfig, tol, damping_param):
    """The coarse-to-fine schedule of :func:`hiacc_jax.lm.optimize_pose` with an early exit.

    ``iteration_first``: rounds (one step per level) until a round's steps are all small or
    ``n_iters`` rounds ran. ``level_first``: per level, steps until one is small or ``n_iters``.
    Returns (final ξ (3,), ξ after each step (S, 3), step costs (S,), status (), n_steps (),
    converged ()).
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
                small = small & step_small(info.delta, cfg, tol)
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
                    step_small(info.delta, cfg, tol),
                )

            state = (jnp.int32(0), k, pose, poses, costs, status, jnp.bool_(False))
            _, k, pose, poses, costs, status, converged = jax.lax.while_loop(cond, body, state)
        n_steps = k
    poses = jnp.where((jnp.arange(S) >= n_steps)[:, None], pose, poses)
    return pose, poses, costs, status, n_steps, converged


def fixed_converged(delta, cfg: LMConfig, tol):
    """Converged flag of a fixed-count run from its (S, 3) steps: the last round all small."""
    last = len(cfg.levels) if cfg.schedule == "iteration_first" else 1
    return jnp.all(step_small(delta[-last:], cfg, tol))


# ----------------------------------------------------------------------------------------------
# The jitted core


def lm_config(model_config: ModelConfig, options: InferenceOptions) -> LMConfig:
    """The LM configuration the options ask for (``known_heading`` fixes the heading)."""
    cfg = model_config.lm
    return cfg.replace(estimate_heading=False) if options.known_heading else cfg


def origin_image_px(A: int, stride: int, convention: str) -> float:
    """Tile pixel of the LM's origin at a level of stride ``stride``: feature cell ``j`` covers tile
    pixels centred at ``s·j + (s − 1)/2`` (``(A − 1)/2`` for the default convention)."""
    return stride * geometry.satellite_origin_px(A // stride, convention) + (stride - 1) / 2


def refine_config(cfg: LMConfig, options: InferenceOptions) -> refine.RefineConfig:
    """The until-converged refinement of ``options`` (search="none": every LM level, coarse to
    fine; search="dense": ``options.refine_config`` as it is)."""
    rcfg = options.refine_config
    if options.search == "none":
        rcfg = dataclasses.replace(rcfg, levels=tuple(cfg.levels), candidate_levels=None)
    return rcfg


def dynamic_options(options: InferenceOptions) -> np.ndarray:
    """The options passed as traced values: (tol lon m, tol lat m, tol heading deg, κ)."""
    return np.asarray(
        [options.tolerance_m, options.tolerance_m, options.tolerance_deg, options.covariance_scale],
        np.float32,
    )


def static_options(options: InferenceOptions) -> InferenceOptions:
    """The options that shape the computation (the jit cache key): tolerances and κ are traced."""
    return options.replace(tolerance_m=0.0, tolerance_deg=0.0, covariance_scale=1.0)


_BAD_START = (
    lm.STATUS_DEGENERATE | lm.STATUS_NONFINITE | lm.STATUS_NO_VALID_PIXELS | lm.STATUS_LEFT_MAP
)
_BAD_SYSTEM = lm.STATUS_DEGENERATE | lm.STATUS_NONFINITE | lm.STATUS_NO_VALID_PIXELS


def core_impl(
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

    sat (B, A, A, 3), grd (B, H, W, 3) float32 in [0, 1]; K (B, 3, 3); init_pose_norm (B, 3) ξ;
    sat_extent_m (B,); dyn (4,) :func:`dynamic_options` (tolerances and κ; ``options``' own
    values of those are ignored). Returns a dict of arrays, the fields of
    :class:`~hiacc_jax.inference.types.LocalizationResult` with ``pose`` (B, 3) and ``poses``
    (B, S, 3) metric (m, m, deg), every pose array in POSE_ORDER.
    """
    TRACE_COUNT["core"] += 1
    dyn = jnp.asarray(dyn, jnp.float32)
    tol, kappa = dyn[:3], dyn[3]
    cfg = lm_config(model_config, options)
    sat_feats, grd_feats, grd_confs = features(params, sat, grd, model_config, feature_mode)
    if not cfg.use_confidence:
        grd_confs = None
    damping = params["damping"] if cfg.damping == "trainable" else jnp.zeros(3, jnp.float32)
    grd_hw = tuple(grd.shape[1:3])
    A = sat.shape[1]
    scale = PoseScale.of(cfg)
    start_offsets = jnp.asarray(
        Pose.from_array(np.asarray(options.starts, np.float32)).to_normalized(scale), jnp.float32
    )
    last_level = cfg.step_levels[-1]
    n_channels = sat_feats[last_level].shape[-1]

    rcfg = refine_config(cfg, options)

    def traces(res_cost, res_pose):
        """(L, M) / (L, M, 3) refinement traces as the result's (S,) step costs and (S, 3) poses."""
        costs = res_cost.reshape(-1)
        poses = res_pose.reshape(-1, 3)
        return poses, jnp.where(jnp.isfinite(costs), costs, jnp.nan)

    def one_start(sf, gf, gc, Kb, ext, inputs, start):
        if options.refinement == "converged":
            res = refine.refine(start, inputs, cfg, rcfg, tol)
            pose = res.pose_norm
            poses, costs = traces(res.cost_trace, res.pose_trace)
            status = jnp.where(jnp.isfinite(res.cost), 0, lm.STATUS_NO_VALID_PIXELS)
            status = status | jnp.where(lm.outside_map(pose, ext, cfg), lm.STATUS_LEFT_MAP, 0)
            n_steps, small = res.n_steps, res.converged
        elif options.early_stop:
            pose, poses, costs, status, n_steps, small = lm_early_stop(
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
            n_steps, small = jnp.int32(cfg.n_steps), fixed_converged(res.delta, cfg, tol)
        H, _, cost, n_valid = lm.normal_equations(pose, inputs[last_level], cfg)
        return pose, poses, costs, status.astype(jnp.int32), n_steps, small, H, cost, n_valid

    def one_sample(sf, gf, gc, Kb, ext, init):
        inputs = {
            level: lm.prepare_level(
                sf[level], gf[level], Kb, grd_hw, ext, cfg, None if gc is None else gc[level]
            )
            for level in cfg.levels
        }
        k = options.search_config.top_k if options.search == "dense" else 0
        search_out = {
            "candidates": jnp.zeros((k, 3), jnp.float32),
            "candidate_dense_cost": jnp.zeros((k,), jnp.float32),
            "candidate_cost": jnp.zeros((k,), jnp.float32),
            "ambiguity": jnp.float32(jnp.nan),
            "refined_ambiguity": jnp.float32(jnp.nan),
        }
        search_degenerate = jnp.bool_(False)
        if options.search == "dense":
            sr = refine.search_and_refine(sf, gf, Kb, grd_hw, ext, cfg, options.search_config,
                                          rcfg, gc, tol=tol, inputs=inputs)
            pose = sr.pose_norm
            poses, costs = traces(sr.cost_trace, sr.pose_trace)
            H, _, cost, n_valid = lm.normal_equations(pose, inputs[last_level], cfg)
            status = jnp.where(jnp.isfinite(sr.cost), 0, lm.STATUS_NO_VALID_PIXELS)
            status = status | jnp.where(lm.outside_map(pose, ext, cfg), lm.STATUS_LEFT_MAP, 0)
            status = status.astype(jnp.int32)
            n_steps, small = sr.n_steps, sr.converged
            best = jnp.int32(0)
            start_costs = jnp.where(jnp.isfinite(cost), cost, jnp.inf)[None]
            search_out = {
                "candidates": sr.candidates.as_array(),
                "candidate_dense_cost": sr.candidate_dense_cost,
                "candidate_cost": sr.candidate_cost,
                "ambiguity": sr.ambiguity,
                "refined_ambiguity": sr.refined_ambiguity,
            }
            search_degenerate = sr.degenerate
        else:
            starts = init[None, :] + start_offsets
            out = jax.vmap(lambda s: one_start(sf, gf, gc, Kb, ext, inputs, s))(starts)
            status, cost = out[3], out[7]
            usable = ((status & _BAD_START) == 0) & jnp.isfinite(cost)
            start_costs = jnp.where(usable, cost, jnp.inf)
            best = jnp.where(jnp.any(usable), jnp.argmin(start_costs), 0)
            pose, poses, costs, status, n_steps, small, H, cost, n_valid = (x[best] for x in out)
        # No ground signal on the used rows of a level (an all-black image): the cost does not
        # depend on the pose, so whatever the search or a refinement did, the answer is the prior
        # (the schedule's LM steps already refuse such a system, lm.lm_step).
        no_signal = ~jnp.all(
            jnp.stack([jnp.sum(inp.grd_sq * inp.grd_weight) > 0 for inp in inputs.values()])
        )
        pose = jnp.where(no_signal, init, pose)
        poses = jnp.where(no_signal, init, poses)
        status = status | jnp.where(no_signal, lm.STATUS_DEGENERATE, 0).astype(jnp.int32)
        cov, pd = laplace_covariance(H, cost, n_valid, n_channels, cfg.active_dofs, kappa, scale)
        degenerate = ~pd | (n_valid == 0) | ((status & _BAD_SYSTEM) != 0) | search_degenerate
        pose_m = Pose.from_normalized(pose, scale)
        stride = 2 ** (3 - last_level)
        cam_px = pose_m.camera_px(ext / A, origin_image_px(A, stride, cfg.satellite_origin))
        return {
            "pose": pose_m.as_array(),
            "poses": Pose.from_normalized(poses, scale).as_array(),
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
            **search_out,
        }

    return jax.vmap(one_sample)(sat_feats, grd_feats, grd_confs, K, sat_extent_m, init_pose_norm)


#: :func:`core_impl`, jitted; compiled once per input shape and static options.
core = jax.jit(core_impl, static_argnames=("model_config", "options", "feature_mode"))
