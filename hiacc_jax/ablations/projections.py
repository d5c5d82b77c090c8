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

Everything is one sample; the ``_batched`` function is its ``vmap``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from hiacc_jax import constants, geometry, lm, warp
from hiacc_jax.ablations.schedule import by_level, run_schedule
from hiacc_jax.config import LMConfig

PROJECTIONS = ("s2gp_homography", "s2gp_polar", "g2sp_homography")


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
    pose_m = geometry.denormalize_pose(
        pose_norm, cfg.shift_range_lon_m, cfg.shift_range_lat_m, cfg.rotation_range_deg
    )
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
    """Coarse-to-fine LM with the ``"s2gp_polar"`` or ``"g2sp_homography"`` projection (one
    sample; arguments as :func:`hiacc_jax.lm.optimize_pose`). Returns an :class:`LMResult`."""
    if projection not in PROJECTIONS[1:]:
        raise ValueError(f"unknown projection {projection!r}; use one of {PROJECTIONS[1:]}")
    if cfg.reset == "reference":
        raise ValueError(
            f"projection {projection!r} does not take the reference's random reset draws; use "
            "LMConfig.reset='prior', 'clip' or 'none'"
        )
    if cfg.use_confidence:
        raise ValueError(f"projection {projection!r} does not weight by confidences")
    sat_feats, grd_feats = by_level(sat_feats), by_level(grd_feats)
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

        def step(pose, level):
            return lm.lm_step(pose, inputs[level], cfg, damping_param, draw, init_pose)
    else:
        K_levels = {
            lv: lm.level_intrinsics(K_image, grd_image_hw, grd_feats[lv].shape[:2], cfg)
            for lv in cfg.levels
        }

        def step(pose, level):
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

    final, poses, infos = run_schedule(step, init_pose, lambda c: c, cfg)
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
    sat_feats, grd_feats = by_level(sat_feats), by_level(grd_feats)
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
