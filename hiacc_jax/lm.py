"""Differentiable coarse-to-fine Levenberg-Marquardt pose optimizer (paper §3.2; spec §7-§8).

For one sample the optimizer minimises, at each feature level ``l``,

    e(ξ) = F̃_s2g(ξ) − F̃_g,      F_s2g(ξ)[p] = F_sat(uv_l(p; ξ))           (paper Eqs. 4-6)

over the normalised pose ``ξ = (ŝu, ŝv, θ̂)`` with damped Gauss-Newton steps

    ξ ← ξ − (H + D)⁻¹ g,   H = Jᵀ W J,  g = Jᵀ W e,  J = ∂F̃_s2g/∂ξ                   (Eq. 7)

(the paper prints ``+``; with ``e = F_s2g − F_g`` the minus is the correct sign, spec §13.2).
``D = λI`` (fixed or trainable λ) or ``λ·diag(H)`` (Marquardt). Features are re-normalised over the
used rows (the bottom half of the ground view by default) and the Jacobian treats the
normalisers as constants, as the reference does (spec §7.1-2).

The schedule is a fixed number of steps under ``lax.scan`` (reverse-mode differentiation cannot
pass a ``while_loop``): gradients of every iterate reach the features through all steps.

Degenerate systems never raise and never produce NaN: a step with no ground pixel inside the map,
a singular or non-finite system leaves the pose unchanged and sets a bit in ``status``.

Everything here is for one sample; :func:`optimize_pose_batched` is its ``vmap``.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from hiacc_jax import constants, geometry, warp
from hiacc_jax.config import LMConfig
from hiacc_jax.pose import Pose, PoseScale

# Status bits (OR-ed over steps in LMResult.status).
STATUS_OK = 0
STATUS_NO_VALID_PIXELS = 1  #: no used ground pixel projected inside the satellite map at a step
#: the damped system was singular, or the cost does not depend on the pose (the used ground
#: features are all zero, e.g. an all-black image); the step was skipped
STATUS_DEGENERATE = 2
STATUS_NONFINITE = 4  #: features or the system contained NaN/inf; the step was skipped
STATUS_RESET = 8  #: a shift left ±reset_bound and was reset
STATUS_INVALID_INIT = 16  #: the initial pose was not finite; the prior (0) was used instead
STATUS_LEFT_MAP = 32  #: the final camera position lies outside the satellite map
STATUS_LEFT_REGION = 64  #: the final pose lies outside the search region (|ξ| > 1, active DoF)

STATUS_NAMES = {
    STATUS_NO_VALID_PIXELS: "no_valid_pixels",
    STATUS_DEGENERATE: "degenerate",
    STATUS_NONFINITE: "nonfinite",
    STATUS_RESET: "reset",
    STATUS_INVALID_INIT: "invalid_init",
    STATUS_LEFT_MAP: "left_map",
    STATUS_LEFT_REGION: "left_region",
}


def describe_status(status: int) -> list[str]:
    """Names of the bits set in a status value."""
    return [name for bit, name in STATUS_NAMES.items() if int(status) & bit]


class LevelInputs(NamedTuple):
    """What one LM step at one feature level needs (one sample)."""

    sat_feat: jax.Array  # (A, A, C) satellite features, channels last
    grd_feat: jax.Array  # (Hc, W, C) used rows' ground features, horizon-masked, re-normalised
    grd_sq: jax.Array  # (Hc, W) Σ_c grd_feat²
    grd_weight: jax.Array  # (Hc, W) per-pixel residual weight (1 or the ground confidence)
    xyz_cam: jax.Array  # (Hc, W, 3) ground-plane points of the used rows, camera frame (m)
    below_horizon: jax.Array  # (Hc, W) float mask
    meters_per_pixel: jax.Array  # () α of the satellite map
    origin_px: float  # map pixel of the prior position


class StepInfo(NamedTuple):
    """Diagnostics of one LM step (one sample)."""

    cost: jax.Array  # () Σ w‖e‖² at the step's input pose
    hessian: jax.Array  # (3, 3) undamped Gauss-Newton Hessian JᵀWJ
    gradient: jax.Array  # (3,) JᵀWe
    delta: jax.Array  # (3,) the applied update (after the safety checks)
    n_valid: jax.Array  # () int32: used pixels that projected inside the map
    status: jax.Array  # () int32 bits


class LMResult(NamedTuple):
    """Output of :func:`optimize_pose` (one sample; a leading batch axis after vmap)."""

    pose: jax.Array  # (3,) final normalised pose (ŝu, ŝv, θ̂)
    poses: jax.Array  # (S, 3) pose after every step
    cost: jax.Array  # (S,)
    hessian: jax.Array  # (S, 3, 3)
    gradient: jax.Array  # (S, 3)
    delta: jax.Array  # (S, 3)
    n_valid: jax.Array  # (S,)
    step_status: jax.Array  # (S,) int32
    status: jax.Array  # () int32, OR over steps plus the final checks


# ----------------------------------------------------------------------------------------------
# One step


def _uv_fn(pose_norm, xyz_cam, mpp, origin_px, cfg: LMConfig):
    pose_m = pose_norm * PoseScale.of(cfg).as_array(pose_norm.dtype, heading_unit="rad", xp=jnp)
    return geometry.sat_uv_from_ground_points(xyz_cam, pose_m, mpp, origin_px, cfg.camera_height_m)


def _safe_norm(x, floor=1e-6):
    return _safe_norm_from_sq(jnp.sum(x * x), floor)


def _safe_norm_from_sq(sq, floor=1e-6):
    # sqrt has an infinite derivative at 0: guard it so an all-zero map gives a zero gradient.
    safe = jnp.where(sq > 0, sq, 1.0)
    return jnp.maximum(jnp.where(sq > 0, jnp.sqrt(safe), 0.0), floor)


def _add_tuples(xs, ys):
    return tuple(x + y for x, y in zip(xs, ys, strict=True))


@jax.custom_jvp
def channel_sums(products):
    """``tuple(jnp.sum(p, axis=-1) for p in products)`` as ONE variadic reduction.

    XLA:CPU emits a single loop for it, with every product fused in, where separate sums
    materialise the operands and re-read them once per sum: 10x faster for the LM's nine per-pixel
    sums at the finest level (32768 pixels x 64 channels) on the 2-core CPU. ``lax.reduce`` with a
    tuple has no differentiation rule, so the JVP (linear: the sums of the tangents) is given
    with ``jnp.sum``, which reverse mode transposes into broadcasts.
    """
    products = tuple(products)
    zeros = tuple(jnp.zeros((), p.dtype) for p in products)
    return tuple(jax.lax.reduce(products, zeros, _add_tuples, (products[0].ndim - 1,)))


@channel_sums.defjvp
def _channel_sums_jvp(primals, tangents):
    (products,), (dproducts,) = primals, tangents
    return channel_sums(products), tuple(jnp.sum(d, axis=-1) for d in dproducts)


def overlap_ground(g_n, inside, grd_sq):
    """``LMConfig.overlap_norm``: the ground features (P, C) re-normalised over the pixels
    ``inside`` (P,) the map at the pose, zero elsewhere, and their squared norms (P,), from the
    features' squared norms ``grd_sq`` (P,) (``LevelInputs.grd_sq``). The mask is a step function
    of the pose: no derivative flows through it."""
    keep = inside.astype(g_n.dtype)
    total = jnp.sum(keep * grd_sq)
    scale = jnp.where(total > 0, jax.lax.rsqrt(jnp.where(total > 0, total, 1.0)), 0.0)
    return g_n * (keep * scale)[:, None], keep * grd_sq * scale * scale


def normal_equations(pose_norm, inp: LevelInputs, cfg: LMConfig):
    """Gauss-Newton normal equations at ``pose_norm`` for one level.

    Returns ``(H (3,3), g (3,), cost (), n_valid ())`` with the residual and Jacobian of the module
    docstring.
    """
    P = inp.xyz_cam.shape[0] * inp.xyz_cam.shape[1]
    C = inp.sat_feat.shape[-1]
    xyz = inp.xyz_cam.reshape(P, 3)
    m = inp.below_horizon.reshape(P)
    w = inp.grd_weight.reshape(P)
    uv_of = lambda xi: _uv_fn(xi, xyz, inp.meters_per_pixel, inp.origin_px, cfg)  # noqa: E731
    uv = uv_of(pose_norm)

    g_n = inp.grd_feat.reshape(P, C)  # ground features, already re-normalised
    g_sq = inp.grd_sq.reshape(P)

    if cfg.jacobian == "fused":
        # Per-pixel channel sums; the (P, C) Jacobian is never formed:
        # J_k = dF/du·du/dξ_k + dF/dv·dv/dξ_k, so JᵀWJ and JᵀWe reduce to 9 sums per pixel.
        val, dfu, dfv, inside = warp.bilinear_sample_with_gradient(inp.sat_feat, uv, cfg.border)
        if cfg.overlap_norm:
            g_n, g_sq = overlap_ground(g_n, inside & (m > 0), g_sq)
        sums = channel_sums(
            (
                dfu * dfu,
                dfu * dfv,
                dfv * dfv,
                dfu * val,
                dfv * val,
                dfu * g_n,
                dfv * g_n,
                val * val,
                val * g_n,
            )
        )
        s_uu, s_uv, s_vv, s_u_val, s_v_val, s_u_g, s_v_g, s_val_val, s_val_g = (x * m for x in sums)
        n_s = _safe_norm_from_sq(jnp.sum(s_val_val)) if cfg.renormalize else 1.0
        inv = 1.0 / n_s
        duv = jax.jacfwd(uv_of)(pose_norm)  # (P, 2, 3)
        ju, jv = duv[:, 0, :], duv[:, 1, :]
        a = s_uu * (inv * inv) * w
        b = s_uv * (inv * inv) * w
        c = s_vv * (inv * inv) * w
        gu = (s_u_val * inv - s_u_g) * inv * w
        gv = (s_v_val * inv - s_v_g) * inv * w
        H = (
            jnp.einsum("p,pi,pj->ij", a, ju, ju)
            + jnp.einsum("p,pi,pj->ij", b, ju, jv)
            + jnp.einsum("p,pi,pj->ij", b, jv, ju)
            + jnp.einsum("p,pi,pj->ij", c, jv, jv)
        )
        g = ju.T @ gu + jv.T @ gv
        cost = jnp.sum(w * (s_val_val * (inv * inv) - 2.0 * s_val_g * inv + g_sq))
    else:

        def projected(xi):
            values, _ = warp.bilinear_sample(inp.sat_feat, uv_of(xi), cfg.border)
            return values * m[:, None]

        val = projected(pose_norm)
        _, inside = warp.bilinear_sample(inp.sat_feat, uv, cfg.border)
        if cfg.overlap_norm:
            g_n, _ = overlap_ground(g_n, inside & (m > 0), g_sq)
        n_s = _safe_norm(val) if cfg.renormalize else 1.0
        e = val / n_s - g_n
        J = jax.jacfwd(projected)(pose_norm) / n_s  # (P, C, 3)
        Jw = J * w[:, None, None]
        H = jnp.einsum("pci,pcj->ij", Jw, J)
        g = jnp.einsum("pci,pc->i", Jw, e)
        cost = jnp.sum(w[:, None] * e * e)

    n_valid = jnp.sum((inside & (m > 0)).astype(jnp.int32))
    return H, g, cost, n_valid


def _damped(H, cfg: LMConfig, damping_param):
    if cfg.damping == "fixed":
        return H + cfg.damping_value * jnp.eye(3, dtype=H.dtype)
    if cfg.damping == "trainable":
        lam = 10.0 ** (-6.0 + 11.0 * jax.nn.sigmoid(damping_param))
        return H + jnp.diag(lam.astype(H.dtype))
    return H + cfg.damping_value * jnp.diag(jnp.diag(H))


def lm_step(pose_norm, inp: LevelInputs, cfg: LMConfig, damping_param, reset_draw, prior_pose):
    """One damped Gauss-Newton step at one level (spec §7). Returns ``(new_pose, StepInfo)``.

    Args:
      pose_norm: (3,) current normalised pose.
      inp: the level's inputs.
      damping_param: (3,) trainable damping logits (used when ``cfg.damping == "trainable"``).
      reset_draw: (2,) replacement values for (ŝu, ŝv) under ``cfg.reset == "reference"``.
      prior_pose: (3,) the schedule's initial pose (for ``cfg.reset == "prior"``).
    """
    H, g, cost, n_valid = normal_equations(pose_norm, inp, cfg)
    Hd = _damped(H, cfg, damping_param)

    active = np.asarray(cfg.active_dofs)
    act = jnp.asarray(active, H.dtype)
    # Fixed degrees of freedom: identity rows/columns and zero gradient -> zero update.
    Hd = Hd * act[:, None] * act[None, :] + jnp.diag(1.0 - act)
    g_act = g * act

    finite = jnp.all(jnp.isfinite(Hd)) & jnp.all(jnp.isfinite(g_act))
    det = jnp.linalg.det(jnp.where(finite, Hd, jnp.eye(3, dtype=H.dtype)))
    scale = jnp.prod(jnp.maximum(jnp.abs(jnp.diag(Hd)), 1e-30))
    # No ground signal on the used rows: the (re-normalised) cost is the same at every pose, the
    # Gauss-Newton step would follow the satellite features alone.
    signal = jnp.sum(inp.grd_sq * inp.grd_weight) > 0
    solvable = finite & (jnp.abs(det) > 1e-12 * scale) & (n_valid > 0) & signal
    H_safe = jnp.where(solvable, Hd, jnp.eye(3, dtype=H.dtype))
    g_safe = jnp.where(solvable, g_act, 0.0)
    delta = -jnp.linalg.solve(H_safe, g_safe)
    new_pose = pose_norm + delta

    status = jnp.where(n_valid == 0, STATUS_NO_VALID_PIXELS, 0)
    status |= jnp.where(~finite, STATUS_NONFINITE, 0)
    status |= jnp.where(finite & (n_valid > 0) & ~solvable, STATUS_DEGENERATE, 0)

    if cfg.reset != "none" and active[0] and active[1]:
        shifts = new_pose[:2]
        if cfg.reset == "clip":
            out = jnp.abs(shifts) > cfg.reset_bound
        else:
            out = ~((shifts > -cfg.reset_bound) & (shifts < cfg.reset_bound))
        if cfg.reset == "reference":
            if not active[2]:
                out = jnp.zeros_like(out)  # the reference resets only in its 3-DoF branch
            replacement = reset_draw.astype(shifts.dtype)
        elif cfg.reset == "prior":
            replacement = prior_pose[:2]
        else:  # clip
            replacement = jnp.clip(shifts, -cfg.reset_bound, cfg.reset_bound)
        shifts = jnp.where(out, replacement, shifts)
        new_pose = jnp.concatenate([shifts, new_pose[2:]])
        status |= jnp.where(jnp.any(out), STATUS_RESET, 0)
    if cfg.reset != "none" and cfg.reset_heading and active[2]:
        heading = new_pose[2]
        out_h = jnp.abs(heading) > cfg.reset_bound
        if cfg.reset == "clip":
            replacement = jnp.clip(heading, -cfg.reset_bound, cfg.reset_bound)
        else:
            replacement = prior_pose[2]
        new_pose = new_pose.at[2].set(jnp.where(out_h, replacement, heading))
        status |= jnp.where(out_h, STATUS_RESET, 0)

    info = StepInfo(cost, H, g, new_pose - pose_norm, n_valid, status.astype(jnp.int32))
    return new_pose, info


# ----------------------------------------------------------------------------------------------
# Per-level inputs


def level_intrinsics(K_image, grd_image_hw, feat_hw, cfg: LMConfig):
    """Intrinsics of a ground feature map (spec §5; the default keeps cell centres, §14.2)."""
    if cfg.intrinsics == "reference":
        K_image = geometry.scale_intrinsics(
            jnp.asarray(constants.REFERENCE_K_256x1024, jnp.float32),
            constants.GRD_IMAGE_HW,
            grd_image_hw,
            cell_centers=False,
        )
    return geometry.scale_intrinsics(K_image, grd_image_hw, feat_hw, cfg.cell_center_intrinsics)


def first_used_row(H: int, cfg: LMConfig) -> int:
    return int(H * cfg.residual_row_start)


def prepare_level(
    sat_feat, grd_feat, K_image, grd_image_hw, sat_extent_m, cfg: LMConfig, grd_conf=None
) -> LevelInputs:
    """Ground-plane points, masks, row crop and satellite scale of one level (one sample).

    The used rows are ``v ≥ H·cfg.residual_row_start`` (the bottom half by default). With
    ``residual_row_start=0`` ("full image", the ``beyond`` family's ``fullimage``) every row is
    used, but a pixel at or above the horizon has no ground point (its ray never meets the
    plane): it stays masked (``below_horizon`` 0, feature and weight 0, so it adds nothing to the
    cost, the normal equations or their gradients). "Full image" is therefore every pixel whose
    ray meets the ground, weighted by the learned confidence when ``cfg.use_confidence``."""
    A = sat_feat.shape[0]
    if sat_feat.shape[1] != A:
        raise ValueError(f"satellite feature maps must be square, got {sat_feat.shape}")
    H, W = grd_feat.shape[0], grd_feat.shape[1]
    K_l = level_intrinsics(K_image, grd_image_hw, (H, W), cfg)
    xyz, below = geometry.ground_plane_points(K_l, (H, W), cfg.camera_height_m)
    below = below.astype(grd_feat.dtype)
    r0 = first_used_row(H, cfg)
    f_g = (grd_feat * below[..., None])[r0:]
    if cfg.renormalize:
        f_g = f_g / _safe_norm(f_g)
    if cfg.use_confidence:
        if grd_conf is None:
            raise ValueError("LMConfig.use_confidence=True needs ground confidences")
        weight = (grd_conf[..., 0] * below)[r0:]
    else:
        weight = jnp.ones((H - r0, W), grd_feat.dtype)
    return LevelInputs(
        sat_feat=sat_feat,
        grd_feat=f_g,
        grd_sq=jnp.sum(f_g * f_g, axis=-1),
        grd_weight=weight,
        xyz_cam=xyz[r0:],
        below_horizon=below[r0:],
        meters_per_pixel=jnp.asarray(sat_extent_m, sat_feat.dtype) / A,
        origin_px=geometry.satellite_origin_px(A, cfg.satellite_origin),
    )


# ----------------------------------------------------------------------------------------------
# Schedule


def optimize_pose(
    sat_feats: Sequence[jax.Array],
    grd_feats: Sequence[jax.Array],
    K_image: jax.Array,
    *,
    grd_image_hw: tuple[int, int],
    cfg: LMConfig,
    sat_extent_m=constants.KITTI_SAT_METERS_PER_PIXEL * constants.KITTI_SAT_SIDE_PX,
    init_pose=None,
    grd_confs: Sequence[jax.Array] | None = None,
    damping_param=None,
    reset_draws=None,
) -> LMResult:
    """Coarse-to-fine LM for one sample (spec §8).

    Args:
      sat_feats: per level satellite features (A_l, A_l, C_l), a sequence indexed by level or a
        ``{level: array}`` mapping (only ``cfg.levels`` are read),
        channels last, the map rotated so the prior heading points along +u.
      grd_feats: per level ground features (H_l, W_l, C_l).
      K_image: (3, 3) intrinsics of the ground image of size ``grd_image_hw`` (ignored by the
        ``reference`` intrinsics).
      grd_image_hw: static (H, W) of the ground image that ``K_image`` describes.
      cfg: static :class:`LMConfig`.
      sat_extent_m: side of the satellite map in metres (α_l = extent / A_l); 100.26 m for KITTI.
      init_pose: (3,) initial normalised pose (default 0, the prior). A non-finite pose is
        replaced by 0 and flagged ``STATUS_INVALID_INIT``.
      grd_confs: per level ground confidences (H_l, W_l, 1), for ``cfg.use_confidence``.
      damping_param: (3,) logits of the trainable damping (default 0 -> λ = 0.316).
      reset_draws: (S, 2) replacement shifts for ``cfg.reset == "reference"`` (S = cfg.n_steps);
        default zeros. Pass the reference's recorded draws to replay its trajectory.
    Returns:
      :class:`LMResult`.
    """
    sat_feats, grd_feats = by_level(sat_feats), by_level(grd_feats)
    grd_confs = None if grd_confs is None else by_level(grd_confs)
    check_levels(sat_feats, grd_feats, cfg)
    dtype = jnp.promote_types(jnp.result_type(sat_feats[cfg.levels[0]]), jnp.float32)
    if init_pose is None:
        init_pose = jnp.zeros(3, dtype)
    init_pose = jnp.asarray(init_pose, dtype)
    bad_init = ~jnp.all(jnp.isfinite(init_pose))
    init_pose = jnp.where(bad_init, 0.0, init_pose)
    if damping_param is None:
        damping_param = jnp.zeros(3, dtype)
    damping_param = jnp.asarray(damping_param, dtype).reshape(3)
    S = cfg.n_steps
    if reset_draws is None:
        reset_draws = jnp.zeros((S, 2), dtype)
    reset_draws = jnp.asarray(reset_draws, dtype)
    if reset_draws.shape != (S, 2):
        raise ValueError(f"reset_draws must have shape ({S}, 2), got {reset_draws.shape}")

    inputs = {
        level: prepare_level(
            sat_feats[level],
            grd_feats[level],
            K_image,
            grd_image_hw,
            sat_extent_m,
            cfg,
            None if grd_confs is None else grd_confs[level],
        )
        for level in cfg.levels
    }

    def one_step(pose, draw, level_inputs):
        return lm_step(pose, level_inputs, cfg, damping_param, draw, init_pose)

    if cfg.remat_steps:
        one_step = jax.checkpoint(one_step)

    def step(pose, level, draw):
        return one_step(pose, draw, inputs[level])

    final, poses, infos = run_schedule(step, init_pose, lambda pose: pose, cfg, xs=reset_draws)
    return result_from_steps(final, poses, infos, bad_init, sat_extent_m, cfg)


def result_from_steps(
    final, poses, infos: StepInfo, bad_init, sat_extent_m, cfg: LMConfig
) -> LMResult:
    """An :class:`LMResult` from a schedule's final pose, per-step poses and stacked
    :class:`StepInfo`: the status ORs every step's bits with the invalid-init, left-map and
    left-region checks.
    (Shared by every pose optimizer that runs the coarse-to-fine schedule.)"""
    status = jax.lax.reduce(infos.status, np.int32(0), jax.lax.bitwise_or, (0,))
    status |= jnp.where(bad_init, STATUS_INVALID_INIT, 0).astype(jnp.int32)
    status |= jnp.where(outside_map(final, sat_extent_m, cfg), STATUS_LEFT_MAP, 0).astype(jnp.int32)
    status |= jnp.where(outside_region(final, cfg), STATUS_LEFT_REGION, 0).astype(jnp.int32)
    return LMResult(
        pose=final,
        poses=poses,
        cost=infos.cost,
        hessian=infos.hessian,
        gradient=infos.gradient,
        delta=infos.delta,
        n_valid=infos.n_valid,
        step_status=infos.status,
        status=status,
    )


def check_levels(sat_feats, grd_feats, cfg: LMConfig) -> None:
    """Raise a ValueError naming the level when ``cfg.levels`` needs a level either
    ``{level: array}`` mapping lacks."""
    for level in cfg.levels:
        if level not in sat_feats or level not in grd_feats:
            raise ValueError(
                f"cfg.levels={cfg.levels} needs level {level}; got satellite levels "
                f"{sorted(sat_feats)} and ground levels {sorted(grd_feats)}"
            )


def by_level(feats) -> dict:
    """Per-level arrays as ``{level: array}`` from a mapping or a sequence indexed by level."""
    if isinstance(feats, Mapping):
        return dict(feats)
    return dict(enumerate(feats))


def run_schedule(step: Callable, carry, pose_of: Callable, cfg: LMConfig, xs=None):
    """The coarse-to-fine schedule of spec §8 for any per-level step, under ``lax.scan``.

    ``step(carry, level, x) -> (carry, info)`` is called for the ``cfg.n_steps`` steps in
    schedule order: ``"iteration_first"`` (one scan over the ``n_iters`` rounds, the levels
    unrolled inside: 0,1,2,0,1,2,...) or ``"level_first"`` (one scan of ``n_iters`` steps per
    level: 0,0,...,1,1,...). ``xs``: per-step inputs with a leading axis of ``cfg.n_steps`` in
    that order (e.g. the LM's reset draws), or None (``x`` is then None). Returns ``(final
    carry's pose, poses (S, 3), infos stacked over the S steps)``; ``pose_of(carry)`` extracts
    the pose. The LM (:func:`optimize_pose`) and the ablations' optimizers and projections all
    run through it.
    """
    S, L, n = cfg.n_steps, len(cfg.levels), cfg.n_iters
    if cfg.schedule == "iteration_first":
        per_round = (
            None if xs is None else jax.tree.map(lambda x: x.reshape(n, L, *x.shape[1:]), xs)
        )

        def body(c, x_round):
            outs = []
            for i, level in enumerate(cfg.levels):
                x = None if x_round is None else jax.tree.map(lambda v, i=i: v[i], x_round)
                c, info = step(c, level, x)
                outs.append((pose_of(c), info))
            return c, jax.tree.map(lambda *vs: jnp.stack(vs), *outs)

        carry, (poses, infos) = jax.lax.scan(body, carry, per_round, length=n)
        flat = lambda v: v.reshape(S, *v.shape[2:])  # noqa: E731
        return pose_of(carry), flat(poses), jax.tree.map(flat, infos)
    per_level = None if xs is None else jax.tree.map(lambda x: x.reshape(L, n, *x.shape[1:]), xs)
    parts = []
    for i, level in enumerate(cfg.levels):
        x_level = None if per_level is None else jax.tree.map(lambda v, i=i: v[i], per_level)

        def body(c, x, level=level):
            c, info = step(c, level, x)
            return c, (pose_of(c), info)

        carry, out = jax.lax.scan(body, carry, x_level, length=n)
        parts.append(out)
    poses, infos = jax.tree.map(lambda *vs: jnp.concatenate(vs), *parts)
    return pose_of(carry), poses, infos


def outside_map(pose_norm, sat_extent_m, cfg: LMConfig):
    """Whether the camera at ``pose_norm`` lies outside the satellite map (or is not finite)."""
    # Camera offset from the centre in metres, map axes.
    offset = Pose.from_normalized(pose_norm, PoseScale.of(cfg)).camera_px(1.0, 0.0)
    half = jnp.asarray(sat_extent_m, pose_norm.dtype) / 2
    return jnp.any(jnp.abs(offset) > half) | ~jnp.all(jnp.isfinite(pose_norm))


def outside_region(pose_norm, cfg: LMConfig):
    """Whether ``pose_norm`` lies outside the search region: ``|ξ| > 1`` on an active DoF (or is
    not finite)."""
    act = jnp.asarray(cfg.active_dofs)
    return jnp.any(act & (jnp.abs(pose_norm) > 1.0)) | ~jnp.all(jnp.isfinite(pose_norm))


def batch_defaults(sat_feats_by_level, cfg: LMConfig, sat_extent_m=None, init_pose=None):
    """``(B, sat_extent_m (B,), init_pose (B, 3))`` for a batched optimizer call: the batch size
    from the first used level, the KITTI tile side and the prior (zeros) where not given."""
    B = sat_feats_by_level[cfg.levels[0]].shape[0]
    if sat_extent_m is None:
        sat_extent_m = constants.KITTI_SAT_METERS_PER_PIXEL * constants.KITTI_SAT_SIDE_PX
    sat_extent_m = jnp.broadcast_to(jnp.asarray(sat_extent_m, jnp.float32), (B,))
    if init_pose is None:
        init_pose = jnp.zeros((B, 3), jnp.float32)
    return B, sat_extent_m, init_pose


def optimize_pose_batched(
    sat_feats,
    grd_feats,
    K_image,
    *,
    grd_image_hw,
    cfg,
    sat_extent_m=None,
    init_pose=None,
    grd_confs=None,
    damping_param=None,
    reset_draws=None,
):
    """:func:`optimize_pose` ``vmap``-ped over a leading batch axis of every array argument.

    ``damping_param`` (3,) is shared across the batch; ``sat_extent_m`` may be a scalar or (B,).
    """
    sat_feats, grd_feats = by_level(sat_feats), by_level(grd_feats)
    grd_confs = None if grd_confs is None else by_level(grd_confs)
    B, sat_extent_m, init_pose = batch_defaults(sat_feats, cfg, sat_extent_m, init_pose)
    if reset_draws is None:
        reset_draws = jnp.zeros((B, cfg.n_steps, 2), jnp.float32)
    if damping_param is None:
        damping_param = jnp.zeros(3, jnp.float32)

    def one(sf, gf, K, ext, init, gc, draws):
        return optimize_pose(
            sf,
            gf,
            K,
            grd_image_hw=grd_image_hw,
            cfg=cfg,
            sat_extent_m=ext,
            init_pose=init,
            grd_confs=gc,
            damping_param=damping_param,
            reset_draws=draws,
        )

    return jax.vmap(one)(
        sat_feats, grd_feats, K_image, sat_extent_m, init_pose, grd_confs, reset_draws
    )
