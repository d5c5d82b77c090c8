"""Parity of the core engine with the reference implementation's dump (spec §5-§8).

Every size and constant is derived from the dump (``meta/*`` and array shapes), so the tests hold
for any dump the same reference produces. Poses ≤ 1e-5 absolute; features, Jacobians and LM
quantities ≤ 1e-4 relative (to the largest magnitude of the reference array); the probe exactly.
"""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hiacc_jax import geometry, lm, warp
from hiacc_jax.config import LMConfig
from hiacc_jax.pose import PoseScale

POSE_ATOL = 1e-5
REL = 1e-4


def assert_rel(actual, expected, rel=REL, what=""):
    actual, expected = np.asarray(actual, np.float64), np.asarray(expected, np.float64)
    assert actual.shape == expected.shape, f"{what}: shape {actual.shape} != {expected.shape}"
    scale = max(np.max(np.abs(expected)), 1e-30)
    err = np.max(np.abs(actual - expected)) / scale
    assert err <= rel, f"{what}: relative error {err:.3g} > {rel}"


class Setup:
    """Everything the reference run used, read from the dump."""

    def __init__(self, d):
        args = json.loads(str(d["meta/args_json"]))
        self.d = d
        self.grd_hw = tuple(int(x) for x in d["meta/grd_hw"])
        self.sat_side = int(d["meta/sat_side"])
        # α_l = mpp_512 · 512 / A_l (spec §1): the map covers mpp_512 · 512 metres.
        self.extent_m = float(d["meta/meter_per_pixel_512"]) * 512
        self.cfg = LMConfig.reference(
            shift_range_lon_m=float(args["shift_range_lon"]),
            shift_range_lat_m=float(args["shift_range_lat"]),
            rotation_range_deg=float(args["rotation_range"]),
            damping_value=float(args["damping"]),
            n_iters=int(args["N_iters"]),
            levels=tuple(range(args["level"])),
            schedule="level_first" if args["level_first"] else "iteration_first",
        )
        self.K_image = jnp.asarray(d["inputs/K_image"])
        self.pose = jnp.asarray(d["fixed/pose"][0])

    def levels_with(self, prefix):
        return sorted(
            int(k[len(prefix) :])
            for k in self.d
            if k.startswith(prefix) and k[len(prefix) :].isdigit()
        )

    def sat(self, level):
        return jnp.asarray(self.d[f"features/sat_feat_level{level}"][0].transpose(1, 2, 0))

    def grd(self, level):
        return jnp.asarray(self.d[f"features/grd_feat_level{level}"][0].transpose(1, 2, 0))

    def grd_level_hw(self, level):
        return self.d[f"geometry/xyz_grd_level{level}"].shape[:2]


@pytest.fixture(scope="module")
def setup(core_dump):
    return Setup(core_dump)


def _sat_side(s: Setup, level):
    # The satellite feature side of a level: from the features if present, else the stride.
    key = f"features/sat_feat_level{level}"
    if key in s.d:
        return s.d[key].shape[-1]
    return s.sat_side // 2 ** (3 - level)


def test_level_intrinsics_and_ground_points(setup):
    for level in setup.levels_with("geometry/K_level"):
        hw = setup.grd_level_hw(level)
        K_l = lm.level_intrinsics(setup.K_image, setup.grd_hw, hw, setup.cfg)
        assert_rel(K_l, setup.d[f"geometry/K_level{level}"], 1e-6, f"K level {level}")
        xyz, below = geometry.ground_plane_points(K_l, hw, setup.cfg.camera_height_m)
        assert_rel(xyz, setup.d[f"geometry/xyz_grd_level{level}"], REL, f"xyz level {level}")
        np.testing.assert_array_equal(
            np.asarray(below), setup.d[f"geometry/grd_mask_level{level}"] > 0
        )


def test_satellite_uv_and_jacobian(setup):
    cfg = setup.cfg
    scale = tuple(PoseScale.of(cfg).as_array(np.float64, heading_unit="rad"))  # m, m, rad
    for level in setup.levels_with("fixed/sat_uv_level"):
        A = _sat_side(setup, level)
        mpp = setup.extent_m / A
        origin = geometry.satellite_origin_px(A, cfg.satellite_origin)
        xyz = jnp.asarray(setup.d[f"geometry/xyz_grd_level{level}"])
        uv = lm._uv_fn(setup.pose, xyz, mpp, origin, cfg)
        ref_uv = setup.d[f"fixed/sat_uv_level{level}"][0]
        # uv are pixel coordinates of magnitude ~A: compare absolutely at float32 resolution.
        np.testing.assert_allclose(np.asarray(uv), ref_uv, atol=1e-4 * max(A, np.abs(ref_uv).max()))
        ref_jac = setup.d[f"fixed/duv_dpose_level{level}"][:, 0]  # (3, H, W, 2)
        jac = jax.jacfwd(
            lambda p, xyz=xyz, mpp=mpp, origin=origin: lm._uv_fn(p, xyz, mpp, origin, cfg)
        )(setup.pose)  # (H, W, 2, 3)
        assert_rel(jnp.moveaxis(jac, -1, 0), ref_jac, REL, f"duv/dpose level {level} (jacfwd)")
        pose_m = setup.pose * PoseScale.of(cfg).as_array(
            setup.pose.dtype, heading_unit="rad", xp=jnp
        )
        analytic = geometry.sat_uv_jacobian_analytic(xyz, pose_m, mpp, scale)
        assert_rel(
            jnp.moveaxis(analytic, -1, 0), ref_jac, REL, f"duv/dpose level {level} (analytic)"
        )


def test_projected_features_and_jacobians(setup):
    cfg = setup.cfg
    for level in setup.levels_with("fixed/proj_feat_level"):
        if f"features/sat_feat_level{level}" not in setup.d:
            continue
        ref = setup.d[f"fixed/proj_feat_level{level}"][0]  # (C', H, W), C' may be a subset
        C = ref.shape[0]
        sat = setup.sat(level)[..., :C]
        A = sat.shape[0]
        xyz = jnp.asarray(setup.d[f"geometry/xyz_grd_level{level}"])
        m = jnp.asarray(setup.d[f"geometry/grd_mask_level{level}"])
        origin = geometry.satellite_origin_px(A, cfg.satellite_origin)

        def projected(p, xyz=xyz, A=A, origin=origin, sat=sat, m=m):
            uv = lm._uv_fn(p, xyz, setup.extent_m / A, origin, cfg)
            values, _ = warp.bilinear_sample(sat, uv, cfg.border)
            return values * m[..., None]

        assert_rel(jnp.moveaxis(projected(setup.pose), -1, 0), ref, REL, f"projected level {level}")
        J = jax.jacfwd(projected)(setup.pose)  # (H, W, C, 3)
        ref_J = setup.d[f"fixed/proj_jac_level{level}"][:, 0]  # (3, C, H, W)
        assert_rel(jnp.transpose(J, (3, 2, 0, 1)), ref_J, REL, f"projected Jacobian level {level}")
        # The fused path's spatial derivatives give the same Jacobian by the chain rule.
        uv = lm._uv_fn(setup.pose, xyz, setup.extent_m / A, origin, cfg)
        _, dfu, dfv, _ = warp.bilinear_sample_with_gradient(sat, uv, cfg.border)
        duv = jax.jacfwd(
            lambda p, xyz=xyz, A=A, origin=origin: lm._uv_fn(
                p, xyz, setup.extent_m / A, origin, cfg
            )
        )(setup.pose)
        J_chain = (
            dfu[..., None] * duv[..., None, 0, :] + dfv[..., None] * duv[..., None, 1, :]
        ) * m[..., None, None]
        assert_rel(
            jnp.transpose(J_chain, (3, 2, 0, 1)), ref_J, REL, f"chain-rule Jacobian level {level}"
        )


@pytest.mark.parametrize("jacobian", ["fused", "jacfwd"])
def test_one_lm_step_per_level(setup, jacobian):
    cfg = setup.cfg.replace(jacobian=jacobian)
    for level in setup.levels_with("fixed/lm_pose_out_level"):
        if f"features/sat_feat_level{level}" not in setup.d:
            continue
        inp = lm.prepare_level(
            setup.sat(level), setup.grd(level), setup.K_image, setup.grd_hw, setup.extent_m, cfg
        )
        draw = jnp.asarray(setup.d[f"fixed/lm_reset_draws_level{level}"][0])
        new_pose, info = lm.lm_step(setup.pose, inp, cfg, jnp.zeros(3), draw, jnp.zeros(3))
        assert_rel(
            info.hessian, setup.d[f"fixed/lm_hessian_level{level}"][0], REL, f"H level {level}"
        )
        assert_rel(
            info.gradient, setup.d[f"fixed/lm_gradient_level{level}"][0], REL, f"g level {level}"
        )
        assert_rel(
            info.delta, setup.d[f"fixed/lm_delta_level{level}"][0], REL, f"delta level {level}"
        )
        assert_rel(info.cost, setup.d[f"fixed/lm_cost_level{level}"][0], REL, f"cost level {level}")
        np.testing.assert_allclose(
            np.asarray(new_pose), setup.d[f"fixed/lm_pose_out_level{level}"][0], atol=POSE_ATOL
        )


@pytest.mark.parametrize("key", ["forward_iter_first", "forward_level_first"])
def test_fifteen_step_trajectories(full_dump, key):
    s = Setup(full_dump)
    d = full_dump
    schedule = "level_first" if key == "forward_level_first" else "iteration_first"
    cfg = s.cfg.replace(schedule=schedule)
    np.testing.assert_array_equal(np.asarray(cfg.step_levels), d[f"{key}/level"])
    levels = range(max(cfg.levels) + 1)
    result = jax.jit(
        lambda sats, grds, K, draws: lm.optimize_pose(
            sats,
            grds,
            K,
            grd_image_hw=s.grd_hw,
            cfg=cfg,
            sat_extent_m=s.extent_m,
            init_pose=jnp.asarray(d["inputs/init_pose"][0]),
            reset_draws=draws,
        )
    )(
        [s.sat(i) for i in levels],
        [s.grd(i) for i in levels],
        s.K_image,
        jnp.asarray(d[f"{key}/reset_draws"][:, 0]),
    )
    np.testing.assert_allclose(np.asarray(result.poses), d[f"{key}/pose_out"][:, 0], atol=POSE_ATOL)
    # The reference's test-mode output is (ŝv, ŝu, θ̂) reordered to (u, v, θ) in the dump.
    np.testing.assert_allclose(np.asarray(result.pose), d[f"{key}/final_pose"][0], atol=POSE_ATOL)
    assert not d[f"{key}/reset_happened"].any() or (int(result.status) & lm.STATUS_RESET)


def test_grid_sample_probe_exact(core_dump):
    d = core_dump
    image = jnp.asarray(d["probe/grid_sample_image"])[..., None]
    points = jnp.asarray(d["probe/grid_sample_points"])
    values, dfu, dfv, _ = warp.bilinear_sample_with_gradient(image, points, "reference")
    np.testing.assert_array_equal(np.asarray(values[:, 0]), d["probe/grid_sample_values"])
    np.testing.assert_array_equal(np.asarray(dfu[:, 0]), d["probe/grid_sample_d_dix"])
    np.testing.assert_array_equal(np.asarray(dfv[:, 0]), d["probe/grid_sample_d_diy"])
    plain, _ = warp.bilinear_sample(image, points, "reference")
    np.testing.assert_array_equal(np.asarray(plain[:, 0]), d["probe/grid_sample_values"])
