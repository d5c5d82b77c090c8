"""Geometry-projection variants of the paper's Table 3 (spec §15), each inside the same
coarse-to-fine Levenberg-Marquardt schedule.

* ``"s2gp_homography"``: the method (:mod:`hiacc_jax.lm`): satellite features sampled at the
  ground-plane point of every used ground-view pixel.
* ``"s2gp_polar"``: the satellite map is polar-transformed about the current camera position
  instead: ground-view column ``j`` is the azimuth of its pin-hole ray,
  ``a_j = atan((j − c_x)/f_x)``, and row ``i`` of the ``H`` rows a radius linear in the row,
  ``ρ_i = R·(H − i − ½)/H`` with ``R`` half the satellite extent (top row far, bottom row at the
  camera), the panorama-style mapping of the polar-transform literature, which ignores the
  pin-hole depth of each row. The sample point in the camera frame is
  ``(ρ_i sin a_j, h_cam, ρ_i cos a_j)``, mapped by the same rigid pose to the map
  (:func:`hiacc_jax.geometry.sat_uv_from_ground_points`), so the LM step, its fused Jacobian
  and the re-normalisation are those of :func:`hiacc_jax.lm.lm_step`. As in the reference,
  the polar variant uses the whole ground map (no bottom-half crop, no horizon mask). The
  reference's ``θ = u/W·π/4`` spans only 45° (spec §14.11); here the columns span the camera's
  real horizontal field of view.
* ``"g2sp_homography"``: ground-to-satellite: every satellite-map pixel is put on the ground
  plane, moved into the camera by the pose and projected with ``K``
  (:func:`hiacc_jax.geometry.ground_uv_from_sat_grid`); the ground features sampled there are
  compared with the satellite features, ``e(ξ) = F̃_g2s(ξ) − F̃_sat``, over the satellite pixels
  that land in front of the camera inside the used rows of the ground view (the bottom half by
  default, as S2GP uses). Both sides are re-normalised over those pixels (the norms held
  constant in the Jacobian, as in spec §7.1-2); ``J = ∂F̃_g2s/∂ξ`` by ``jax.jacfwd``; the damping,
  the fixed degrees of freedom, the safety checks and the status bits are those of the LM.
  The reset rule of ``LMConfig.reset`` is applied as :func:`hiacc_jax.lm.lm_step` does
  (``"reference"`` draws are not supported here: the prior is used instead, and that is
  refused up front rather than silently).
* ``"g2sp_learned"`` (Table 3's "G2SP NN"; the reference's ``LM_G2SP`` with ``--proj nn``): no
  geometry at all on the ground side. The ground U-Net reshapes its encoder maps into square
  "overhead" grids of the satellite level's side (``UNetConfig.overhead_reshape``), so the
  network has to *learn* the ground-to-overhead mapping; the pose then acts as an in-plane rigid
  motion of that ground map onto the satellite grid. For satellite pixel ``p = (u, v)`` of a
  level with side ``A``, ``α`` metres per pixel and the prior at ``o``
  (:func:`hiacc_jax.geometry.satellite_origin_px`, ``LMConfig.satellite_origin``), the ground
  map is sampled at

      q(p; ξ) = R(h)·(p − o) + T + o,   R(h) = [[cos h, −sin h], [sin h, cos h]],
      T = (−su/α, +sv/α),   (su, sv, h) = (ŝu·range_lon, ŝv·range_lat, θ̂·range_rot·π/180)

  (:func:`inplane_uv`; the reference's ``inplane_grd_to_map`` with ``o = A/2``). In the
  library's frames (README "Frames and signs"): inverting, ``p = R(h)ᵀ(q − o − T) + o``, so the
  ground map's centre ``q = o`` lands on the satellite pixel
  ``o + ((su cos h − sv sin h)/α, −(sv cos h + su sin h)/α)`` =
  :meth:`hiacc_jax.pose.Pose.camera_px`, and its ``+u`` axis on ``(cos h, −sin h)`` =
  :func:`hiacc_jax.geometry.camera_forward_px`: the ground map is meant to be the overhead view in
  the camera's own frame, camera at its centre, forward along ``+u``, the vehicle's left along
  ``−v`` (a positive ``ŝu`` moves the camera forward, a positive ``ŝv`` to its left, a positive
  ``θ̂`` turns it counter-clockwise as displayed, as for every other projection). The residual is
  ``e(ξ) = F̃_grd(q(p; ξ)) − F̃_sat(p)`` over the satellite pixels whose ``q`` falls inside the
  ground map (bilinear, ``LMConfig.border``); both sides re-normalised over those pixels with the
  norms held constant in the Jacobian (spec §7.1-2). ``J`` is analytic:
  ``∂q/∂ŝu = (−range_lon/α, 0)``, ``∂q/∂ŝv = (0, range_lat/α)``,
  ``∂q/∂θ̂ = (range_rot·π/180)·[[−sin h, −cos h], [cos h, −sin h]]·(p − o)``, chained with the
  bilinear interpolant's spatial derivatives; the normal equations are reduced per pixel
  (:func:`hiacc_jax.lm.channel_sums`) without forming the (A·A·C, 3) Jacobian. The damping, fixed
  degrees of freedom, status bits and reset rule are those of the LM (``"reference"`` reset
  draws refused as above). The row crop (``residual_row_start``), the horizon mask and ``K`` do
  not apply: the whole ground map takes part. The reference does not re-normalise here and
  keeps the satellite features of the pixels whose ``q`` leaves the map in its residual; ``J`` is
  zero there, so its steps are those of ``LMConfig.renormalize=False`` (with
  ``satellite_origin="reference"``, ``o = A/2``, and ``border="reference"``); only its cost
  differs.

Everything is one sample; the ``_batched`` function is its ``vmap``.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from hiacc_jax import constants, geometry, lm, warp
from hiacc_jax.config import PROJECTIONS, LMConfig
from hiacc_jax.pose import PoseScale

# ----------------------------------------------------------------------------------------------
# S2GP with the polar transform


def polar_points(K_level, feat_hw, radius_m: float, camera_height_m: float):
    """Camera-frame sample points of the polar transform, (H, W, 3) metres (module docstring)."""
    H, W = feat_hw
    K_level = jnp.asarray(K_level, jnp.float32)
    j = jnp.arange(W, dtype=jnp.float32)
    azimuth = jnp.arctan((j - K_level[0, 2]) / K_level[0, 0])  # (W,), + to the right
    rho = radius_m * (H - jnp.arange(H, dtype=jnp.float32) - 0.5) / H  # (H,)
    x = rho[:, None] * jnp.sin(azimuth)[None, :]
    z = rho[:, None] * jnp.cos(azimuth)[None, :]
    return jnp.stack([x, jnp.full_like(x, camera_height_m), z], axis=-1)


def prepare_polar_level(
    sat_feat, grd_feat, K_image, grd_image_hw, sat_extent_m, cfg: LMConfig
) -> lm.LevelInputs:
    """:class:`hiacc_jax.lm.LevelInputs` of the polar variant: every ground row, no horizon
    mask, the polar sample points in place of the ground-plane points."""
    whole = cfg.replace(residual_row_start=0.0, use_confidence=False)
    inp = lm.prepare_level(sat_feat, grd_feat, K_image, grd_image_hw, sat_extent_m, whole)
    H, W = grd_feat.shape[:2]
    K_l = lm.level_intrinsics(K_image, grd_image_hw, (H, W), whole)
    f_g = grd_feat
    if cfg.renormalize:
        f_g = f_g / jnp.maximum(jnp.sqrt(jnp.sum(f_g * f_g)), 1e-6)
    return inp._replace(
        grd_feat=f_g,
        grd_sq=jnp.sum(f_g * f_g, axis=-1),
        xyz_cam=polar_points(
            K_l, (H, W), jnp.asarray(sat_extent_m, jnp.float32) / 2, cfg.camera_height_m
        ),
        below_horizon=jnp.ones((H, W), grd_feat.dtype),
    )


# ----------------------------------------------------------------------------------------------
# G2SP with the ground-plane homography


def g2sp_residual(pose_norm, sat_feat, grd_feat, K_level, sat_extent_m, cfg: LMConfig):
    """``(e (A·A·C,), valid (A, A))`` of the G2SP variant at ``pose_norm`` (module docstring).

    ``grd_feat`` is the whole (H, W, C) ground map with ``K_level`` its intrinsics; only samples
    in rows ``v ≥ H·cfg.residual_row_start`` count.
    """
    A = sat_feat.shape[0]
    H = grd_feat.shape[0]
    mpp = jnp.asarray(sat_extent_m, sat_feat.dtype) / A
    origin = geometry.satellite_origin_px(A, cfg.satellite_origin)
    pose_norm = jnp.asarray(pose_norm)
    pose_m = pose_norm * PoseScale.of(cfg).as_array(pose_norm.dtype, heading_unit="rad", xp=jnp)
    uv, in_front = geometry.ground_uv_from_sat_grid(
        (A, A), K_level, pose_m, mpp, origin, cfg.camera_height_m
    )
    values, inside = warp.bilinear_sample(grd_feat, uv, cfg.border)
    rows_ok = uv[..., 1] >= lm.first_used_row(H, cfg)
    valid = inside & in_front & rows_ok
    m = jax.lax.stop_gradient(valid.astype(sat_feat.dtype))[..., None]
    f_g2s = values * m
    f_sat = sat_feat * m
    if cfg.renormalize:
        n_g = jax.lax.stop_gradient(jnp.maximum(jnp.sqrt(jnp.sum(f_g2s * f_g2s)), 1e-6))
        n_s = jnp.maximum(jnp.sqrt(jnp.sum(f_sat * f_sat)), 1e-6)
        f_g2s, f_sat = f_g2s / n_g, f_sat / n_s
    return (f_g2s - f_sat).reshape(-1), valid


def g2sp_step(
    pose, sat_feat, grd_feat, K_level, sat_extent_m, cfg: LMConfig, damping_param, prior_pose
):
    """One damped Gauss-Newton step of the G2SP variant. Returns ``(new_pose, StepInfo)``."""

    def res(xi):
        return g2sp_residual(xi, sat_feat, grd_feat, K_level, sat_extent_m, cfg)[0]

    e, valid = g2sp_residual(pose, sat_feat, grd_feat, K_level, sat_extent_m, cfg)
    J = jax.jacfwd(res)(pose)  # (D, 3)
    H = J.T @ J
    g = J.T @ e
    cost = jnp.sum(e * e)
    n_valid = jnp.sum(valid.astype(jnp.int32))
    return _solve_and_update(pose, H, g, cost, n_valid, cfg, damping_param, prior_pose)


# ----------------------------------------------------------------------------------------------
# G2SP with the learned overhead map ("G2SP NN")


def _inplane_scales(pose_norm, meters_per_pixel, cfg: LMConfig):
    pose_norm = jnp.asarray(pose_norm)
    pose_m = pose_norm * PoseScale.of(cfg).as_array(pose_norm.dtype, heading_unit="rad", xp=jnp)
    return pose_m, jnp.asarray(meters_per_pixel, pose_m.dtype)


def inplane_uv(side_px: int, pose_norm, meters_per_pixel, origin_px, cfg: LMConfig):
    """Ground-map pixel ``q (A, A, 2)`` = (column, row) sampled for every satellite pixel
    ``p`` (row-major, ``q[v, u]`` belongs to ``p = (u, v)``) at ``pose_norm`` (3,) (module
    docstring: ``q = R(h)(p − o) + T + o``, ``T = (−su/α, sv/α)``); ``meters_per_pixel`` α of
    the level, ``origin_px`` the prior's map pixel ``o``."""
    pose_m, mpp = _inplane_scales(pose_norm, meters_per_pixel, cfg)
    su, sv, h = pose_m[0], pose_m[1], pose_m[2]
    c, s = jnp.cos(h), jnp.sin(h)
    rng = jnp.arange(side_px, dtype=pose_m.dtype) - origin_px
    du, dv = rng[None, :], rng[:, None]  # p − o, broadcast to (A, A)
    qu = c * du - s * dv - su / mpp + origin_px
    qv = s * du + c * dv + sv / mpp + origin_px
    return jnp.stack(jnp.broadcast_arrays(qu, qv), axis=-1)


def inplane_uv_jacobian(side_px: int, pose_norm, meters_per_pixel, origin_px, cfg: LMConfig):
    """``∂q/∂ξ (A, A, 2, 3)`` of :func:`inplane_uv`, analytic (module docstring)."""
    pose_m, mpp = _inplane_scales(pose_norm, meters_per_pixel, cfg)
    h = pose_m[2]
    c, s = jnp.cos(h), jnp.sin(h)
    scale = PoseScale.of(cfg)
    kappa = math.radians(scale.heading_deg)  # rad per normalised heading unit
    rng = jnp.arange(side_px, dtype=pose_m.dtype) - origin_px
    du, dv = jnp.broadcast_arrays(rng[None, :], rng[:, None])
    zero = jnp.zeros_like(du)
    dq_du = jnp.stack([zero - scale.lon_m / mpp, zero, kappa * (-s * du - c * dv)], -1)
    dq_dv = jnp.stack([zero, zero + scale.lat_m / mpp, kappa * (c * du - s * dv)], -1)
    return jnp.stack([dq_du, dq_dv], axis=-2)


def _check_overhead(sat_feat, grd_feat):
    A = sat_feat.shape[0]
    if sat_feat.shape[1] != A or grd_feat.shape != sat_feat.shape:
        raise ValueError(
            "projection 'g2sp_learned' needs a square satellite map and a ground overhead map of "
            f"the same shape (A, A, C) (UNetConfig.overhead_reshape on a W = 4H ground image with "
            f"satellite side = 2H); got satellite {sat_feat.shape}, ground {grd_feat.shape}"
        )
    return A


def g2sp_learned_residual(pose_norm, sat_feat, grd_feat, sat_extent_m, cfg: LMConfig):
    """``(e (A·A·C,), valid (A, A))`` of the learned G2SP variant at ``pose_norm`` (3,).

    ``sat_feat`` and ``grd_feat`` (the ground overhead map) are (A, A, C). The norms are held
    constant (``stop_gradient``), so ``jax.jacfwd`` of ``e`` is the Jacobian the LM step uses;
    :func:`g2sp_learned_normal_equations` computes the same system without forming it.
    """
    A = _check_overhead(sat_feat, grd_feat)
    mpp = jnp.asarray(sat_extent_m, sat_feat.dtype) / A
    origin = geometry.satellite_origin_px(A, cfg.satellite_origin)
    q = inplane_uv(A, pose_norm, mpp, origin, cfg)
    values, valid = warp.bilinear_sample(grd_feat, q, cfg.border)
    m = jax.lax.stop_gradient(valid.astype(sat_feat.dtype))[..., None]
    f_g, f_s = values * m, sat_feat * m
    if cfg.renormalize:
        n_g = jax.lax.stop_gradient(lm._safe_norm(f_g))
        n_s = jax.lax.stop_gradient(lm._safe_norm(f_s))
        f_g, f_s = f_g / n_g, f_s / n_s
    return (f_g - f_s).reshape(-1), valid


def g2sp_learned_normal_equations(pose_norm, sat_feat, grd_feat, sat_extent_m, cfg: LMConfig):
    """``(H (3, 3), g (3,), cost (), n_valid ())`` of :func:`g2sp_learned_residual`: ``JᵀJ``,
    ``Jᵀe``, ``‖e‖²`` from ten per-pixel channel sums and the analytic ``∂q/∂ξ``."""
    A = _check_overhead(sat_feat, grd_feat)
    P, C = A * A, sat_feat.shape[-1]
    mpp = jnp.asarray(sat_extent_m, sat_feat.dtype) / A
    origin = geometry.satellite_origin_px(A, cfg.satellite_origin)
    q = inplane_uv(A, pose_norm, mpp, origin, cfg).reshape(P, 2)
    dq = inplane_uv_jacobian(A, pose_norm, mpp, origin, cfg).reshape(P, 2, 3)
    val, dfu, dfv, inside = warp.bilinear_sample_with_gradient(grd_feat, q, cfg.border)
    f_s = sat_feat.reshape(P, C)
    m = inside.astype(sat_feat.dtype)
    sums = lm.channel_sums((
        dfu * dfu, dfu * dfv, dfv * dfv, dfu * val, dfv * val,
        dfu * f_s, dfv * f_s, val * val, val * f_s, f_s * f_s,
    ))  # fmt: skip
    s_uu, s_uv, s_vv, s_u_val, s_v_val, s_u_s, s_v_s, s_val_val, s_val_s, s_ss = (
        x * m for x in sums
    )
    if cfg.renormalize:
        inv_g = 1.0 / lm._safe_norm_from_sq(jnp.sum(s_val_val))
        inv_s = 1.0 / lm._safe_norm_from_sq(jnp.sum(s_ss))
    else:
        inv_g = inv_s = 1.0
    ju, jv = dq[:, 0, :], dq[:, 1, :]
    k2 = inv_g * inv_g
    H = (
        jnp.einsum("p,pi,pj->ij", s_uu * k2, ju, ju)
        + jnp.einsum("p,pi,pj->ij", s_uv * k2, ju, jv)
        + jnp.einsum("p,pi,pj->ij", s_uv * k2, jv, ju)
        + jnp.einsum("p,pi,pj->ij", s_vv * k2, jv, jv)
    )
    gu = (s_u_val * inv_g - s_u_s * inv_s) * inv_g
    gv = (s_v_val * inv_g - s_v_s * inv_s) * inv_g
    g = ju.T @ gu + jv.T @ gv
    cost = jnp.sum(s_val_val * k2 - 2.0 * s_val_s * (inv_g * inv_s) + s_ss * (inv_s * inv_s))
    return H, g, cost, jnp.sum(inside.astype(jnp.int32))


def g2sp_learned_step(
    pose, sat_feat, grd_feat, sat_extent_m, cfg: LMConfig, damping_param, prior_pose
):
    """One damped Gauss-Newton step of the learned G2SP variant. Returns ``(new_pose,
    StepInfo)``."""
    H, g, cost, n_valid = g2sp_learned_normal_equations(pose, sat_feat, grd_feat, sat_extent_m, cfg)
    return _solve_and_update(pose, H, g, cost, n_valid, cfg, damping_param, prior_pose)


def _solve_and_update(pose, H, g, cost, n_valid, cfg: LMConfig, damping_param, prior_pose):
    # The damping, fixed degrees of freedom, safety checks and reset rule of lm.lm_step.
    if cfg.damping == "fixed":
        Hd = H + cfg.damping_value * jnp.eye(3, dtype=H.dtype)
    elif cfg.damping == "trainable":
        Hd = H + jnp.diag((10.0 ** (-6.0 + 11.0 * jax.nn.sigmoid(damping_param))).astype(H.dtype))
    else:
        Hd = H + cfg.damping_value * jnp.diag(jnp.diag(H))
    active = np.asarray(cfg.active_dofs)
    act = jnp.asarray(active, H.dtype)
    Hd = Hd * act[:, None] * act[None, :] + jnp.diag(1.0 - act)
    g_act = g * act
    finite = jnp.all(jnp.isfinite(Hd)) & jnp.all(jnp.isfinite(g_act))
    eye = jnp.eye(3, dtype=H.dtype)
    det = jnp.linalg.det(jnp.where(finite, Hd, eye))
    scale = jnp.prod(jnp.maximum(jnp.abs(jnp.diag(Hd)), 1e-30))
    solvable = finite & (jnp.abs(det) > 1e-12 * scale) & (n_valid > 0)
    delta = -jnp.linalg.solve(jnp.where(solvable, Hd, eye), jnp.where(solvable, g_act, 0.0))
    new_pose = pose + delta
    status = jnp.where(n_valid == 0, lm.STATUS_NO_VALID_PIXELS, 0)
    status |= jnp.where(~finite, lm.STATUS_NONFINITE, 0)
    status |= jnp.where(finite & (n_valid > 0) & ~solvable, lm.STATUS_DEGENERATE, 0)
    if cfg.reset != "none" and active[0] and active[1]:
        shifts = new_pose[:2]
        out = ~((shifts > -cfg.reset_bound) & (shifts < cfg.reset_bound))
        if cfg.reset == "clip":
            replacement = jnp.clip(shifts, -cfg.reset_bound, cfg.reset_bound)
        else:  # "prior" ("reference" is refused up front)
            replacement = prior_pose[:2]
        shifts = jnp.where(out, replacement, shifts)
        new_pose = jnp.concatenate([shifts, new_pose[2:]])
        status |= jnp.where(jnp.any(out), lm.STATUS_RESET, 0)
    info = lm.StepInfo(cost, H, g, new_pose - pose, n_valid, status.astype(jnp.int32))
    return new_pose, info


# ----------------------------------------------------------------------------------------------
# The schedule


def optimize_pose_projected(
    sat_feats,
    grd_feats,
    K_image,
    *,
    grd_image_hw: tuple[int, int],
    cfg: LMConfig,
    projection: str,
    sat_extent_m=constants.KITTI_SAT_METERS_PER_PIXEL * constants.KITTI_SAT_SIDE_PX,
    init_pose=None,
    damping_param=None,
) -> lm.LMResult:
    """Coarse-to-fine LM with the ``"s2gp_polar"``, ``"g2sp_homography"`` or ``"g2sp_learned"``
    projection (one sample; arguments as :func:`hiacc_jax.lm.optimize_pose`). Returns an
    :class:`LMResult`. For ``"g2sp_learned"`` ``grd_feats`` are the ground overhead maps
    (A_l, A_l, C_l) and ``K_image``, ``grd_image_hw`` are not used."""
    if projection not in PROJECTIONS[1:]:
        raise ValueError(f"unknown projection {projection!r}; use one of {PROJECTIONS[1:]}")
    if cfg.reset == "reference":
        raise ValueError(
            f"projection {projection!r} does not take the reference's random reset draws; use "
            "LMConfig.reset='prior', 'clip' or 'none'"
        )
    if cfg.use_confidence:
        raise ValueError(f"projection {projection!r} does not weight by confidences")
    sat_feats, grd_feats = lm.by_level(sat_feats), lm.by_level(grd_feats)
    lm.check_levels(sat_feats, grd_feats, cfg)
    dtype = jnp.promote_types(jnp.result_type(sat_feats[cfg.levels[0]]), jnp.float32)
    init_pose = jnp.zeros(3, dtype) if init_pose is None else jnp.asarray(init_pose, dtype)
    bad_init = ~jnp.all(jnp.isfinite(init_pose))
    init_pose = jnp.where(bad_init, 0.0, init_pose)
    damping_param = jnp.zeros(3, dtype) if damping_param is None else jnp.asarray(damping_param)

    if projection == "s2gp_polar":
        inputs = {
            lv: prepare_polar_level(
                sat_feats[lv], grd_feats[lv], K_image, grd_image_hw, sat_extent_m, cfg
            )
            for lv in cfg.levels
        }
        draw = jnp.zeros(2, dtype)

        def step(pose, level, _x):
            return lm.lm_step(pose, inputs[level], cfg, damping_param, draw, init_pose)
    elif projection == "g2sp_learned":
        for lv in cfg.levels:
            _check_overhead(sat_feats[lv], grd_feats[lv])

        def step(pose, level, _x):
            return g2sp_learned_step(
                pose,
                sat_feats[level],
                grd_feats[level],
                sat_extent_m,
                cfg,
                damping_param,
                init_pose,
            )
    else:
        K_levels = {
            lv: lm.level_intrinsics(K_image, grd_image_hw, grd_feats[lv].shape[:2], cfg)
            for lv in cfg.levels
        }

        def step(pose, level, _x):
            return g2sp_step(
                pose,
                sat_feats[level],
                grd_feats[level],
                K_levels[level],
                sat_extent_m,
                cfg,
                damping_param,
                init_pose,
            )

    final, poses, infos = lm.run_schedule(step, init_pose, lambda c: c, cfg)
    return lm.result_from_steps(final, poses, infos, bad_init, sat_extent_m, cfg)


def optimize_pose_projected_batched(
    sat_feats,
    grd_feats,
    K_image,
    *,
    grd_image_hw,
    cfg,
    projection,
    sat_extent_m=None,
    init_pose=None,
    damping_param=None,
):
    """:func:`optimize_pose_projected` ``vmap``-ped over a leading batch axis."""
    sat_feats, grd_feats = lm.by_level(sat_feats), lm.by_level(grd_feats)
    _, sat_extent_m, init_pose = lm.batch_defaults(sat_feats, cfg, sat_extent_m, init_pose)

    def one(sf, gf, K, ext, init):
        return optimize_pose_projected(
            sf,
            gf,
            K,
            grd_image_hw=grd_image_hw,
            cfg=cfg,
            projection=projection,
            sat_extent_m=ext,
            init_pose=init,
            damping_param=damping_param,
        )

    return jax.vmap(one)(sat_feats, grd_feats, K_image, sat_extent_m, init_pose)
