"""The LM's alternatives (hiacc_jax.solvers): SGD / ADAM / Net pose updates (spec §9; Table 4)
and the other projections (S2GP polar, G2SP homography, G2SP learned; Table 3), alone and
through the model."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from lm_scenes import textured_plane_scene

from hiacc_jax import geometry, lm, warp
from hiacc_jax.config import LMConfig, ModelConfig, UNetConfig
from hiacc_jax.losses import pose_loss
from hiacc_jax.models.localizer import CrossViewLocalizer, init_model
from hiacc_jax.pose import Pose, PoseScale
from hiacc_jax.solvers import first_order as opt
from hiacc_jax.solvers import projections as prj

SAT, GRD = 64, (32, 128)


@pytest.fixture(scope="module")
def scene():
    sats, grds, K, truth = textured_plane_scene(SAT, GRD, (-3.0, 1.5, 2.0), seed=1)
    # globally L2-normalised maps, like the network's features
    sats = [s / jnp.linalg.norm(s) for s in sats]
    grds = [g / jnp.linalg.norm(g) for g in grds]
    return sats, grds, K, truth


def _level_inputs(scene, level, cfg):
    sats, grds, K, _ = scene
    plain = cfg.replace(renormalize=False)
    return lm.prepare_level(sats[level], grds[level], K, GRD, 100.0, plain), plain


# ----------------------------------------------------------------------------------------------
# Update rules


def test_sgd_update_is_minus_lr_times_gradient():
    g = jnp.asarray([1.0, -2.0, 3.0])
    np.testing.assert_allclose(opt.sgd_update(g), [-0.01, 0.02, -0.03], rtol=1e-6)
    np.testing.assert_allclose(opt.sgd_update(g, 0.5), [-0.5, 1.0, -1.5], rtol=1e-6)


def test_adam_bias_correction_by_hand():
    fo = opt.FirstOrderConfig()
    g1 = jnp.asarray([0.2, -3.0, 0.0])
    zero = jnp.zeros(3)
    d1, m1, v1 = opt.adam_update(g1, zero, zero, jnp.asarray(0), fo)
    # step 0: m̂ = g, v̂ = g² -> Δ = −lr·g/(|g| + ε) = −lr·sign(g); a zero gradient moves nothing
    np.testing.assert_allclose(d1, [-0.01, 0.01, 0.0], atol=1e-7)
    np.testing.assert_allclose(m1, 0.1 * g1, rtol=1e-6)
    np.testing.assert_allclose(v1, 0.001 * g1**2, rtol=1e-5)
    g2 = jnp.asarray([0.4, 1.0, 0.0])
    d2, m2, v2 = opt.adam_update(g2, m1, v1, jnp.asarray(1), fo)
    m_hand = 0.9 * 0.1 * np.asarray(g1) + 0.1 * np.asarray(g2)
    v_hand = 0.999 * 0.001 * np.asarray(g1) ** 2 + 0.001 * np.asarray(g2) ** 2
    m_hat, v_hat = m_hand / (1 - 0.9**2), v_hand / (1 - 0.999**2)
    expect = -0.01 * m_hat / (np.sqrt(v_hat) + 1e-8)
    np.testing.assert_allclose(d2, expect, rtol=1e-5, atol=1e-9)
    np.testing.assert_allclose(m2, m_hand, rtol=1e-6)
    # without the bias correction the first step would be −lr·0.1·g/(√0.001·|g|) ≈ −0.0316·sign
    assert abs(float(d1[1])) < 0.0101
    # the guarded square root keeps the gradient finite at v = 0
    grad = jax.grad(lambda g: jnp.sum(opt.adam_update(g, zero, zero, jnp.asarray(0), fo)[0]))(
        jnp.zeros(3)
    )
    assert np.all(np.isfinite(grad))


def test_net_shapes_params_and_range():
    p = opt.init_net_params(jax.random.PRNGKey(0), 5)
    shapes = {k: v.shape for k, v in p.items()}
    assert shapes == {
        "conv_w": (3, 3, 5, 64),
        "conv_b": (64,),
        "fc1_w": (64, 16),
        "fc1_b": (16,),
        "fc2_w": (16, 3),
        "fc2_b": (3,),
    }
    assert sum(v.size for v in p.values()) == 9 * 5 * 64 + 64 + 64 * 16 + 16 + 16 * 3 + 3
    bound = 1 / math.sqrt(45)
    assert float(jnp.max(jnp.abs(p["conv_w"]))) <= bound and float(jnp.std(p["conv_w"])) > bound / 3
    x = jax.random.normal(jax.random.PRNGKey(1), (6, 10, 5))
    d = opt.net_update(p, x)
    assert d.shape == (3,) and bool(jnp.all(jnp.abs(d) < 1))
    # ReLU input: only the positive part of the residual matters
    np.testing.assert_allclose(opt.net_update(p, jnp.maximum(x, 0)), d, rtol=1e-6)
    # a hand forward of the same layers (explicit 3×3 correlation)
    xp = jnp.pad(jnp.maximum(x, 0), ((1, 1), (1, 1), (0, 0)))
    conv = sum(
        jnp.einsum("hwc,co->hwo", xp[i : i + 6, j : j + 10], p["conv_w"][i, j])
        for i in range(3)
        for j in range(3)
    )
    h = jnp.maximum(jnp.mean(conv + p["conv_b"], (0, 1)), 0)
    h = jnp.maximum(h @ p["fc1_w"] + p["fc1_b"], 0)
    np.testing.assert_allclose(d, jnp.tanh(h @ p["fc2_w"] + p["fc2_b"]), rtol=1e-4, atol=1e-6)
    with pytest.raises(ValueError, match=r"\(H, W, 5\)"):
        opt.net_update(p, jnp.zeros((4, 4, 3)))


# ----------------------------------------------------------------------------------------------
# One step on a real projection


def test_sgd_step_is_minus_lr_times_cost_gradient(scene):
    """The SGD step equals −0.01·∇‖F_s2g(ξ) − F_g‖² (finite differences of lm's own cost)."""
    cfg = LMConfig()
    inp, plain = _level_inputs(scene, 1, cfg)
    xi = jnp.asarray([0.05, -0.03, 0.1])
    carry = opt._Carry(xi, jnp.zeros(3), jnp.zeros(3), jnp.asarray(0))
    step = jax.jit(
        lambda c, i: opt.first_order_step(c, i, plain, "sgd", opt.FirstOrderConfig(), None)
    )
    new, info = step(carry, inp)  # compiled, not op by op (4.5 s -> 1.6 s here)

    @jax.jit
    def cost(x):
        return lm.normal_equations(x, inp, plain)[2]

    eps = 1e-3
    fd = np.array(
        [(cost(xi + eps * e) - cost(xi - eps * e)) / (2 * eps) for e in np.eye(3, dtype=np.float32)]
    )
    assert np.linalg.norm(fd) > 1e-4  # a real gradient, not zeros
    np.testing.assert_allclose(np.asarray(new.pose - xi), -0.01 * fd, rtol=0.03, atol=1e-7)
    np.testing.assert_allclose(info.delta, new.pose - xi, atol=1e-8)
    # the residual the Net sees is the same one: Σ r² = the LM cost without re-normalisation
    r = jax.jit(lambda x: opt.projected_residual(x, inp, plain))(xi)
    np.testing.assert_allclose(float(jnp.sum(r * r)), float(cost(xi)), rtol=1e-4)


def test_first_order_schedules_and_fixed_heading(scene):
    sats, grds, K, _ = scene
    for schedule in ("iteration_first", "level_first"):
        cfg = LMConfig(levels=(1, 2), n_iters=2, schedule=schedule)
        run = jax.jit(
            lambda s, g, k, cfg=cfg: opt.optimize_pose_first_order(
                s, g, k, grd_image_hw=GRD, cfg=cfg, optimizer="adam", sat_extent_m=100.0
            )
        )
        res = run(sats, grds, K)
        assert res.poses.shape == (4, 3) and res.delta.shape == (4, 3)
        assert int(res.status) & ~lm.STATUS_LEFT_MAP == 0
        # step 0 of ADAM is −lr·sign(g) per degree of freedom (bias correction)
        np.testing.assert_allclose(res.delta[0], -0.01 * np.sign(res.gradient[0]), atol=1e-5)
        np.testing.assert_allclose(res.poses[-1], res.pose)
        # the steps visit the levels in the schedule's order: each level has its own pixel count
        counts = {lv: grds[lv].shape[0] * grds[lv].shape[1] for lv in (1, 2)}
        for n, lv in zip(np.asarray(res.n_valid), cfg.step_levels, strict=True):
            assert 0.25 * counts[lv] < n <= counts[lv] // 2 + 1, (schedule, lv, n)
    known = LMConfig(n_iters=1, rotation_range_deg=0.0)
    res = jax.jit(
        lambda s, g, k: opt.optimize_pose_first_order(
            s, g, k, grd_image_hw=GRD, cfg=known, optimizer="sgd", sat_extent_m=100.0
        )
    )(sats, grds, K)
    assert np.all(np.asarray(res.poses[:, 2]) == 0.0)
    assert np.all(np.abs(np.asarray(res.poses[-1, :2])) > 0)


def test_first_order_rejects_bad_arguments(scene):
    sats, grds, K, _ = scene
    with pytest.raises(ValueError, match="unknown optimizer"):
        opt.optimize_pose_first_order(
            sats, grds, K, grd_image_hw=GRD, cfg=LMConfig(), optimizer="rmsprop"
        )
    with pytest.raises(ValueError, match="net_params"):
        opt.optimize_pose_first_order(
            sats, grds, K, grd_image_hw=GRD, cfg=LMConfig(), optimizer="net"
        )
    with pytest.raises(ValueError, match="levels"):
        opt.optimize_pose_first_order(
            sats,
            grds,
            K,
            grd_image_hw=GRD,
            cfg=LMConfig(),
            optimizer="net",
            net_params={0: opt.init_net_params(jax.random.PRNGKey(0), 3)},
        )
    with pytest.raises(ValueError, match="ModelConfig.optimizer"):
        ModelConfig(optimizer="newton")


@pytest.mark.slow
def test_lm_beats_sgd_on_the_textured_plane(scene):
    """Table 4's ordering on a clean scene: 15 LM steps land closer than 15 SGD steps."""
    sats, grds, K, truth = scene
    cfg = LMConfig()
    kw = dict(grd_image_hw=GRD, cfg=cfg, sat_extent_m=100.0)
    lm_res = lm.optimize_pose(sats, grds, K, **kw)
    sgd_res = opt.optimize_pose_first_order(sats, grds, K, optimizer="sgd", **kw)
    err = lambda p: float(np.linalg.norm(np.asarray(p)[:2] - truth[:2]))  # noqa: E731
    assert err(lm_res.pose) < 0.5 * err(np.zeros(3))
    assert err(lm_res.pose) < err(sgd_res.pose)


# ----------------------------------------------------------------------------------------------
# Through the model
def test_net_refiners_get_gradients_through_the_schedule(scene):
    """The loss on the unrolled Net updates reaches every level's refiner and the features."""
    sats, grds, K, truth = scene
    cfg = LMConfig(levels=(2,), n_iters=2)
    params = {
        lv: opt.init_net_params(jax.random.PRNGKey(lv), grds[lv].shape[-1]) for lv in (0, 1, 2)
    }

    @jax.jit
    def grads(params, sats):
        def loss(params, sats):
            res = opt.optimize_pose_first_order(
                sats,
                grds,
                K,
                grd_image_hw=GRD,
                cfg=cfg,
                optimizer="net",
                sat_extent_m=100.0,
                net_params=params,
            )
            return jnp.mean(jnp.abs(res.poses - truth))

        return jax.grad(loss, argnums=(0, 1))(params, sats)

    g_params, g_sats = grads(params, sats)
    for lv in (2,):
        assert float(jnp.sum(jnp.abs(g_params[lv]["fc2_w"]))) > 0, lv
        assert float(jnp.sum(jnp.abs(g_params[lv]["conv_w"]))) > 0, lv
        assert float(jnp.sum(jnp.abs(g_sats[lv]))) > 0, lv
    assert float(jnp.sum(jnp.abs(g_sats[0]))) == 0  # an unused level gets nothing


@pytest.mark.slow
def test_model_with_the_net_optimizer(tiny_batch):
    """Net parameters live in the model (one refiner per level), and the loss reaches them and
    the U-Nets through the unrolled updates."""
    sat, grd, K = tiny_batch
    mc = ModelConfig(unet=UNetConfig.compact(16), lm=LMConfig(n_iters=1), optimizer="net")
    variables = init_model(mc, jax.random.PRNGKey(0))
    model = CrossViewLocalizer(mc)
    refine = variables["params"]["refine"]
    assert sorted(refine) == ["level0", "level1", "level2"]
    for level in (0, 1, 2):
        assert refine[f"level{level}"]["conv_w"].shape[2] == mc.unet.level_channels(level)
    shapes = jax.eval_shape(model.init, jax.random.PRNGKey(1), sat, grd, K)
    assert jax.tree.structure(shapes) == jax.tree.structure(variables)  # flax init agrees
    gt = jnp.asarray([[0.1, -0.2, 0.3]] * 2)

    @jax.jit
    def loss_and_grad(params):
        def loss(p):
            r = model.apply({"params": p}, sat, grd, K)
            return pose_loss(r.poses, gt, mc.lm), r.poses

        return jax.value_and_grad(loss, has_aux=True)(params)

    (value, poses), grads = loss_and_grad(variables["params"])
    assert poses.shape == (2, 3, 3) and np.all(np.isfinite(np.asarray(poses)))
    assert np.all(np.abs(np.asarray(poses)) < 3)  # three tanh steps
    assert all(np.all(np.isfinite(np.asarray(g))) for g in jax.tree.leaves(grads))
    assert float(jnp.sum(jnp.abs(grads["refine"]["level2"]["fc2_w"]))) > 0
    feat = sum(float(jnp.sum(jnp.abs(g))) for g in jax.tree.leaves(grads["features"]))
    assert feat > 0


def test_model_dispatches_to_the_first_order_optimizer(tiny_batch):
    sat, grd, K = tiny_batch
    mc = ModelConfig(unet=UNetConfig.compact(16), lm=LMConfig(n_iters=1), optimizer="sgd")
    variables = init_model(mc, jax.random.PRNGKey(0))
    assert "refine" not in variables["params"]
    model = CrossViewLocalizer(mc)

    @jax.jit
    def both(params):
        res = model.apply({"params": params}, sat, grd, K)
        sf, gf, _ = model.apply({"params": params}, sat, grd, method=CrossViewLocalizer.extract)
        direct = opt.optimize_pose_first_order_batched(
            sf,
            gf,
            K,
            grd_image_hw=(16, 64),
            cfg=mc.lm,
            optimizer="sgd",
            sat_extent_m=mc.sat_extent_m,
        )
        return res.poses, direct.poses

    got, direct = both(variables["params"])
    np.testing.assert_allclose(got, direct, atol=1e-7)
    assert float(jnp.max(jnp.abs(got))) > 0


def test_default_model_config_is_unchanged():
    assert ModelConfig().optimizer == "lm"
    assert "refine" not in init_model(ModelConfig.compact(16), jax.random.PRNGKey(0))["params"]


# ----------------------------------------------------------------------------------------------
# Projection variants (Table 3)


def test_polar_points_geometry():
    K = jnp.asarray([[50.0, 0.0, 31.5], [0.0, 50.0, 8.0], [0.0, 0.0, 1.0]])
    pts = np.asarray(prj.polar_points(K, (8, 64), 40.0, 1.65))
    rho = np.hypot(pts[..., 0], pts[..., 2])
    np.testing.assert_allclose(rho[:, 0], 40.0 * (8 - np.arange(8) - 0.5) / 8, rtol=1e-5)
    assert np.all(np.diff(rho[:, 5]) < 0)  # top rows far, bottom rows near
    np.testing.assert_allclose(pts[..., 1], 1.65)
    # each column is its pin-hole ray's azimuth: x/z = (j − c_x)/f_x
    j = np.arange(64)
    np.testing.assert_allclose(pts[3, :, 0] / pts[3, :, 2], (j - 31.5) / 50.0, rtol=1e-4, atol=1e-6)


def test_g2sp_residual_is_smallest_at_the_true_pose(scene):
    sats, grds, K, truth = scene
    cfg = LMConfig()
    level = 2
    K_l = lm.level_intrinsics(K, GRD, grds[level].shape[:2], cfg)

    def cost(xi):
        e, valid = prj.g2sp_residual(jnp.asarray(xi), sats[level], grds[level], K_l, 100.0, cfg)
        return float(jnp.sum(e * e)), int(jnp.sum(valid))

    at_truth, n_truth = cost(truth)
    assert n_truth > 100
    for wrong in (np.zeros(3), truth + [0.1, 0, 0], truth + [0, 0.1, 0], truth + [0, 0, 0.5]):
        assert cost(wrong)[0] > 1.05 * at_truth, wrong  # a shallow basin, but the minimum
    # only satellite pixels landing in the used rows of the ground view count
    _, fewer = prj.g2sp_residual(
        jnp.asarray(truth),
        sats[level],
        grds[level],
        K_l,
        100.0,
        cfg.replace(residual_row_start=0.75),
    )
    assert 0 < int(jnp.sum(fewer)) < n_truth


@pytest.mark.parametrize(
    "projection", ["g2sp_homography", pytest.param("s2gp_polar", marks=pytest.mark.slow)]
)
def test_projected_lm_runs_the_schedule(projection, scene):
    sats, grds, K, truth = scene
    cfg = LMConfig()
    res = jax.jit(
        lambda s, g, k: prj.optimize_pose_projected(
            s, g, k, grd_image_hw=GRD, cfg=cfg, projection=projection, sat_extent_m=100.0
        )
    )(sats, grds, K)
    assert res.poses.shape == (15, 3) and int(res.status) & lm.STATUS_NONFINITE == 0
    np.testing.assert_allclose(res.poses[-1], res.pose)
    if projection == "g2sp_homography":
        # the geometry is right for this scene (rendered by the homography): it gets closer
        err = lambda p: float(np.linalg.norm(np.asarray(p)[:2] - truth[:2]))  # noqa: E731
        assert err(res.pose) < 0.6 * err(np.zeros(3))
    else:
        # every ground pixel (all rows, no horizon mask) is used at every step
        sizes = {lv: grds[lv].shape[0] * grds[lv].shape[1] for lv in (0, 1, 2)}
        assert [int(n) for n in res.n_valid] == [sizes[lv] for lv in cfg.step_levels]


def test_polar_lm_recovers_a_polar_rendered_pose():
    """Self-consistency: ground features made by the polar transform at a pose are matched back."""
    rng = np.random.default_rng(3)
    from lm_scenes import texture

    tex = jnp.asarray(texture(64, 4))
    K = jnp.asarray([[40.0, 0.0, 31.5], [0.0, 40.0, 4.0], [0.0, 0.0, 1.0]])
    cfg = LMConfig(levels=(0,), n_iters=8)
    truth = jnp.asarray([0.08, -0.05, 0.1])
    pose_m = truth * jnp.asarray([20.0, 20.0, math.radians(10.0)])
    pts = prj.polar_points(K, (16, 64), 50.0, cfg.camera_height_m)
    from hiacc_jax import geometry, warp

    origin = geometry.satellite_origin_px(64, "center")
    uv = geometry.sat_uv_from_ground_points(pts, pose_m, 100.0 / 64, origin, cfg.camera_height_m)
    grd, _ = warp.bilinear_sample(tex, uv)
    del rng
    res = prj.optimize_pose_projected(
        [tex],
        [grd],
        K,
        grd_image_hw=(16, 64),
        cfg=cfg,
        projection="s2gp_polar",
        sat_extent_m=100.0,
    )
    np.testing.assert_allclose(res.pose, truth, atol=0.02)


def test_projection_config_validation_and_model_wiring(tiny_batch):
    with pytest.raises(ValueError, match="ModelConfig.projection"):
        ModelConfig(projection="cylindrical")
    with pytest.raises(ValueError, match="LM only"):
        ModelConfig(projection="s2gp_polar", optimizer="sgd")
    with pytest.raises(ValueError, match="reset"):
        prj.optimize_pose_projected(
            [jnp.zeros((8, 8, 2))],
            [jnp.zeros((4, 8, 2))],
            jnp.eye(3),
            grd_image_hw=(4, 8),
            cfg=LMConfig(levels=(0,), reset="reference"),
            projection="g2sp_homography",
        )
    sat, grd, K = tiny_batch
    for projection in ("s2gp_polar", "g2sp_homography"):
        mc = ModelConfig(unet=UNetConfig.compact(16), lm=LMConfig(n_iters=1), projection=projection)
        variables = init_model(mc, jax.random.PRNGKey(0))
        out = jax.eval_shape(CrossViewLocalizer(mc).apply, variables, sat, grd, K)
        assert out.poses.shape == (2, 3, 3)


# ----------------------------------------------------------------------------------------------
# G2SP learned ("G2SP NN", Table 3's first row)

LEARNED_CFG = LMConfig(levels=(0,), n_iters=8)  # ranges 20 m / 20 m / 10°


def test_learned_inplane_mapping_hand_points():
    """q = R(h)(p − o) + T + o, T = (−su/α, sv/α): 2 m forward samples the ground map 2 px to
    the left of p, 2 m to the left 2 px below; +90° turns p − o = (1, 0) into (0, 1)."""
    A, o, mpp = 8, 3.5, 1.0
    cfg = LMConfig()

    def q(xi, cfg=cfg):
        return np.asarray(prj.inplane_uv(A, jnp.asarray(xi, jnp.float32), mpp, o, cfg))

    u, v = np.meshgrid(np.arange(A, dtype=np.float32), np.arange(A, dtype=np.float32))
    np.testing.assert_allclose(q([0, 0, 0]), np.stack([u, v], -1), atol=1e-6)
    np.testing.assert_allclose(q([0.1, 0, 0]), np.stack([u - 2, v], -1), atol=1e-5)  # lon 2 m
    np.testing.assert_allclose(q([0, 0.1, 0]), np.stack([u, v + 2], -1), atol=1e-5)  # lat 2 m
    turn = cfg.replace(rotation_range_deg=90.0)
    got = q([0, 0, 1.0], turn)
    np.testing.assert_allclose(got[3, 5], [4.0, 5.0], atol=1e-5)  # p − o = (1.5, −0.5)
    np.testing.assert_allclose(got[0, 0], [7.0, 0.0], atol=1e-5)  # (−3.5, −3.5) -> (3.5, −3.5)
    # with a 2× map scale the shifts are in pixels of α
    np.testing.assert_allclose(
        np.asarray(prj.inplane_uv(A, jnp.asarray([0.1, -0.1, 0.0]), 2.0, o, cfg)),
        np.stack([u - 1, v - 1], -1),
        atol=1e-5,
    )


@pytest.mark.parametrize("xi", [(0.3, -0.2, 0.7), (-0.15, 0.4, -1.3), (0.0, 0.25, 2.0)])
def test_learned_mapping_puts_the_ground_map_centre_on_the_camera(xi):
    """In the library's frames: the ground map's centre lands on Pose.camera_px and
    its +u axis along geometry.camera_forward_px (a lateral/longitudinal swap or a sign flip of
    any term moves them)."""
    A, o, mpp = 16, 7.5, 0.8
    cfg = LMConfig()
    grid = np.asarray(prj.inplane_uv(A, jnp.asarray(xi), mpp, o, cfg), np.float64)
    q0, du, dv = grid[0, 0], grid[0, 1] - grid[0, 0], grid[1, 0] - grid[0, 0]  # q is affine in p
    pose = Pose.from_normalized(np.asarray(xi), PoseScale(20.0, 20.0, 10.0))
    cam = np.asarray(pose.camera_px(mpp, o), np.float64)
    fwd = np.asarray(geometry.camera_forward_px(pose.heading_rad), np.float64)
    at = lambda p: q0 + p[0] * du + p[1] * dv  # noqa: E731
    np.testing.assert_allclose(at(cam), [o, o], atol=1e-4)
    np.testing.assert_allclose(at(cam + fwd) - at(cam), [1.0, 0.0], atol=1e-5)


def test_learned_jacobians_match_autodiff():
    A, o = 12, 5.5
    cfg = LMConfig()
    xi = jnp.asarray([0.2, -0.3, 0.6])
    J = prj.inplane_uv_jacobian(A, xi, 0.7, o, cfg)
    J_ad = jax.jacfwd(lambda x: prj.inplane_uv(A, x, 0.7, o, cfg))(xi)
    np.testing.assert_allclose(J, J_ad, rtol=1e-5, atol=1e-5)
    rng = np.random.default_rng(4)
    sat = jnp.asarray(rng.normal(size=(A, A, 3)).astype(np.float32))
    grd = jnp.asarray(rng.normal(size=(A, A, 3)).astype(np.float32))
    for c in (cfg, cfg.replace(renormalize=False), cfg.replace(border="reference")):
        H, g, cost, n = prj.g2sp_learned_normal_equations(xi, sat, grd, 9.0, c)
        e, valid = prj.g2sp_learned_residual(xi, sat, grd, 9.0, c)
        Je = jax.jacfwd(lambda x, c=c: prj.g2sp_learned_residual(x, sat, grd, 9.0, c)[0])(xi)
        assert 0 < int(n) == int(jnp.sum(valid)) < A * A  # some samples fall off the map
        np.testing.assert_allclose(H, Je.T @ Je, rtol=2e-4, atol=1e-6)
        np.testing.assert_allclose(g, Je.T @ e, rtol=2e-4, atol=1e-6)
        np.testing.assert_allclose(cost, jnp.sum(e * e), rtol=2e-4, atol=1e-6)
    # the reference's unmasked residual r = F_grd(q) − F_sat over every pixel gives the same
    # system without re-normalisation (J is zero where q leaves the map)
    plain = cfg.replace(renormalize=False)
    o_px = geometry.satellite_origin_px(A, plain.satellite_origin)

    def sampled(x):
        q = prj.inplane_uv(A, x, 9.0 / A, o_px, plain)
        return warp.bilinear_sample(grd, q, plain.border)[0]

    r_ref = (sampled(xi) - sat).reshape(-1)
    J_ref = jax.jacfwd(lambda x: sampled(x).reshape(-1))(xi)
    H, g, _, _ = prj.g2sp_learned_normal_equations(xi, sat, grd, 9.0, plain)
    np.testing.assert_allclose(H, J_ref.T @ J_ref, rtol=2e-4, atol=1e-6)
    np.testing.assert_allclose(g, J_ref.T @ r_ref, rtol=2e-4, atol=1e-6)
    with pytest.raises(ValueError, match=r"same shape.*\(12, 12, 3\).*\(6, 24, 3\)"):
        prj.g2sp_learned_residual(xi, sat, grd.reshape(6, 24, 3), 9.0, cfg)


def _overhead_view(tex, xi, extent_m, cfg):
    """The ground map made exactly: g(q) = tex(p(q)), p(q) = R(h)ᵀ(q − o − T) + o, computed here
    from the camera pose (Pose.camera_px / geometry.camera_forward_px), not inplane_uv."""
    A = tex.shape[0]
    mpp, o = extent_m / A, geometry.satellite_origin_px(A, cfg.satellite_origin)
    pose = Pose.from_normalized(jnp.asarray(xi), PoseScale(20.0, 20.0, cfg.rotation_range_deg))
    cam = pose.camera_px(mpp, o)
    fwd = geometry.camera_forward_px(pose.heading_rad)  # ground map +u
    left = jnp.stack([fwd[1], -fwd[0]])  # ground map +v: the camera's right
    right = -left
    r = jnp.arange(A, dtype=jnp.float32) - o
    p = cam + r[None, :, None] * fwd + r[:, None, None] * right
    values, _ = warp.bilinear_sample(tex, p)
    return values


def test_learned_lm_recovers_a_made_overhead_view():
    from lm_scenes import texture

    tex = jnp.asarray(texture(64, 7))
    truth = jnp.asarray([0.12, -0.08, 0.6])  # 2.4 m forward, 1.6 m right, 6° counter-clockwise
    grd = _overhead_view(tex, truth, 100.0, LEARNED_CFG)
    run = jax.jit(
        lambda s, g: prj.optimize_pose_projected(
            [s], [g], jnp.eye(3), grd_image_hw=(16, 64), cfg=LEARNED_CFG,
            projection="g2sp_learned", sat_extent_m=100.0,
        )
    )  # fmt: skip
    res = run(tex, grd)
    assert int(res.status) == 0
    np.testing.assert_allclose(res.pose, truth, atol=0.01)
    # (the ground map is a resampled texture, so the residual at the truth is small, not zero)
    assert float(res.cost[-1]) < 0.1 * float(res.cost[0])
    # the swapped (lat ↔ lon) or mirrored scene is recovered as such, not as the truth
    swapped = jnp.asarray([-0.08, 0.12, 0.6])
    res_swap = run(tex, _overhead_view(tex, swapped, 100.0, LEARNED_CFG))
    np.testing.assert_allclose(res_swap.pose, swapped, atol=0.01)


def test_learned_batched_jit_and_gradients():
    from lm_scenes import texture

    tex = jnp.asarray(texture(32, 2))
    truths = jnp.asarray([[0.1, 0.05, -0.4], [0.0, 0.0, 0.0]])
    cfg = LMConfig(levels=(0,), n_iters=2)
    grd = jnp.stack([_overhead_view(tex, t, 60.0, cfg) for t in truths])
    sat = jnp.stack([tex, tex])

    @jax.jit
    def loss_and_grads(sat, grd):
        def loss(sat, grd):
            res = prj.optimize_pose_projected_batched(
                {0: sat}, {0: grd}, jnp.stack([jnp.eye(3)] * 2), grd_image_hw=(8, 32),
                cfg=cfg, projection="g2sp_learned", sat_extent_m=60.0,
            )  # fmt: skip
            return jnp.mean(jnp.abs(res.poses - truths[:, None])), res

        return jax.value_and_grad(loss, argnums=(0, 1), has_aux=True)(sat, grd)

    (value, res), (g_sat, g_grd) = loss_and_grads(sat, grd)
    assert res.poses.shape == (2, 2, 3) and np.all(np.asarray(res.status) == 0)
    np.testing.assert_allclose(res.pose[1], 0.0, atol=1e-4)  # the zero pose, zero residual
    for g in (g_sat, g_grd):
        assert np.all(np.isfinite(np.asarray(g))) and float(jnp.sum(jnp.abs(g))) > 0
    # the sample at the zero pose with a zero residual has a finite gradient too
    assert np.all(np.isfinite(np.asarray(g_grd[1]))) and np.all(np.isfinite(np.asarray(g_sat[1])))
    # vmap agrees with one sample at a time
    one = jax.jit(
        lambda s, g: prj.optimize_pose_projected(
            [s], [g], jnp.eye(3), grd_image_hw=(8, 32), cfg=cfg,
            projection="g2sp_learned", sat_extent_m=60.0,
        )
    )(sat[0], grd[0])  # fmt: skip
    np.testing.assert_allclose(res.poses[0], one.poses, atol=1e-5)
