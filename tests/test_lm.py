"""The coarse-to-fine LM: convergence, batching, compilation, gradients, degenerate inputs."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from lm_scenes import EXTENT_M, random_features, textured_plane_scene

from hiacc_jax import constants, geometry, lm
from hiacc_jax.config import LMConfig

SMALL_IMAGE_HW = (32, 128)
K_SMALL = geometry.scale_intrinsics(
    jnp.asarray(constants.REFERENCE_K_256x1024, jnp.float32),
    constants.GRD_IMAGE_HW,
    SMALL_IMAGE_HW,
    True,
)


_optimize = jax.jit(lm.optimize_pose, static_argnames=("grd_image_hw", "cfg"))


def run(sats, grds, cfg, K=K_SMALL, image_hw=SMALL_IMAGE_HW, **kw):
    return _optimize(sats, grds, K, grd_image_hw=image_hw, cfg=cfg, sat_extent_m=EXTENT_M, **kw)


def metric_error(pose, truth):
    err = (np.asarray(pose) - truth) * np.array([20.0, 20.0, 10.0])
    return np.hypot(err[..., 0], err[..., 1]), np.abs(err[..., 2])


def test_converges_on_a_textured_ground_plane_from_3m_3deg():
    sats, grds, K, truth = textured_plane_scene(sat_side=128, grd_hw=(64, 256))
    cfg = LMConfig()
    # Starts 3 m and 3 degrees away, in four directions, solved as one batch.
    offsets = np.array(
        [[2.12, 2.12, 3.0], [-2.12, 2.12, -3.0], [3.0, 0.0, 3.0], [0.0, -3.0, -3.0]], np.float32
    )
    init = truth + offsets / np.array([20.0, 20.0, 10.0], np.float32)
    B = len(init)
    result = jax.jit(
        lambda s, g, K, i: lm.optimize_pose_batched(
            [jnp.broadcast_to(x, (B, *x.shape)) for x in s],
            [jnp.broadcast_to(x, (B, *x.shape)) for x in g],
            jnp.broadcast_to(K, (B, 3, 3)),
            grd_image_hw=(64, 256),
            cfg=cfg,
            sat_extent_m=EXTENT_M,
            init_pose=i,
        )
    )(sats, grds, K, jnp.asarray(init))
    dist, ang = metric_error(result.pose, truth)
    start_dist, _ = metric_error(init, truth)
    np.testing.assert_allclose(start_dist, 3.0, rtol=1e-3)
    assert np.all(dist <= 0.2), dist
    assert np.all(ang <= 0.2), ang
    assert np.all(np.asarray(result.status) == 0)


def test_vmap_over_a_batch_equals_a_loop():
    rng = np.random.default_rng(0)
    cfg = LMConfig(n_iters=2)
    samples = [random_features(rng) for _ in range(3)]
    inits = rng.uniform(-0.3, 0.3, (3, 3)).astype(np.float32)
    batched = jax.jit(lm.optimize_pose_batched, static_argnames=("grd_image_hw", "cfg"))(
        [jnp.stack([s[0][i] for s in samples]) for i in range(3)],
        [jnp.stack([s[1][i] for s in samples]) for i in range(3)],
        jnp.stack([K_SMALL] * 3),
        grd_image_hw=SMALL_IMAGE_HW,
        cfg=cfg,
        sat_extent_m=EXTENT_M,
        init_pose=jnp.asarray(inits),
    )
    for b, (sats, grds) in enumerate(samples):
        single = run(sats, grds, cfg, init_pose=inits[b])
        np.testing.assert_allclose(
            np.asarray(batched.poses[b]), np.asarray(single.poses), atol=1e-5
        )
        assert int(batched.status[b]) == int(single.status)


def test_no_recompilation_for_repeated_calls_with_the_same_shapes():
    traces = []
    cfg = LMConfig(n_iters=1)

    @jax.jit
    def f(sats, grds, init):
        traces.append(1)
        return run(sats, grds, cfg, init_pose=init).pose

    rng = np.random.default_rng(1)
    for _ in range(3):
        sats, grds = random_features(rng)
        jax.block_until_ready(f(sats, grds, jnp.asarray(rng.uniform(-0.2, 0.2, 3), jnp.float32)))
    assert len(traces) == 1


def test_gradient_of_the_final_pose_wrt_features_matches_finite_differences():
    with jax.enable_x64(True):
        rng = np.random.default_rng(3)
        sats, grds = random_features(rng, dtype=np.float64)
        cfg = LMConfig(n_iters=2, reset="none")
        K = K_SMALL.astype(jnp.float64)
        init = jnp.asarray([0.05, -0.04, 0.1], jnp.float64)
        w = jnp.asarray([1.0, -2.0, 0.5], jnp.float64)

        def objective(sat2, grd1):
            s = [sats[0], sats[1], sat2]
            g = [grds[0], grd1, grds[2]]
            return jnp.dot(w, run(s, g, cfg, K=K, init_pose=init).pose)

        g_sat, g_grd = jax.grad(objective, argnums=(0, 1))(sats[2], grds[1])
        assert np.all(np.isfinite(np.asarray(g_sat))) and np.abs(np.asarray(g_sat)).max() > 0
        eps = 1e-6
        f = jax.jit(objective)
        # Finite differences along a few random directions of each input.
        for arr, grad, which in ((sats[2], g_sat, 0), (grds[1], g_grd, 1)):
            for _ in range(3):
                d = jnp.asarray(rng.standard_normal(arr.shape))
                args_p = [sats[2], grds[1]]
                args_m = [sats[2], grds[1]]
                args_p[which] = arr + eps * d
                args_m[which] = arr - eps * d
                fd = (float(f(*args_p)) - float(f(*args_m))) / (2 * eps)
                np.testing.assert_allclose(float(jnp.vdot(grad, d)), fd, rtol=1e-4, atol=1e-9)


def test_no_nan_gradient_at_the_zero_pose_and_zero_features():
    rng = np.random.default_rng(4)
    sats, grds = random_features(rng)
    cfg = LMConfig(n_iters=1)
    grad = jax.jit(jax.grad(lambda s: jnp.sum(run(s, grds, cfg).poses)))
    for s in (sats, [jnp.zeros_like(x) for x in sats]):
        g = grad(s)
        assert all(np.all(np.isfinite(np.asarray(x))) for x in g)


@pytest.mark.parametrize("border,overlap", [("clean", False), ("reference", False),
                                            ("clean", True)])  # fmt: skip
def test_fused_and_jacfwd_jacobians_agree(border, overlap):
    rng = np.random.default_rng(5)
    sats, grds = random_features(rng)
    init = jnp.asarray([0.1, 0.05, -0.2])
    base = LMConfig(n_iters=2, border=border, overlap_norm=overlap)
    if overlap:  # the overlap's cost is another one here: part of the view leaves the map
        paper = run(sats, grds, base.replace(overlap_norm=False), init_pose=init)
        other = run(sats, grds, base, init_pose=init)
        assert np.max(np.abs(np.asarray(paper.cost) - np.asarray(other.cost))) > 2e-4
    assert base.jacobian == "fused"
    fused = run(sats, grds, base, init_pose=init)
    res = run(sats, grds, base.replace(jacobian="jacfwd"), init_pose=init)
    np.testing.assert_allclose(np.asarray(fused.poses), np.asarray(res.poses), atol=1e-5)
    np.testing.assert_allclose(
        np.asarray(fused.hessian), np.asarray(res.hessian), rtol=1e-4, atol=1e-7
    )
    g_f, g_j = np.asarray(fused.gradient), np.asarray(res.gradient)
    # Elementwise 1e-4 relative fails only where a component nearly cancels: bound by the norm.
    assert np.max(np.abs(g_f - g_j)) <= 1e-4 * np.max(np.abs(g_j)), (g_f, g_j)
    np.testing.assert_allclose(np.asarray(fused.cost), np.asarray(res.cost), rtol=1e-5)


def test_channel_sums_value_and_gradients_equal_separate_sums():
    from hiacc_jax.lm import channel_sums

    rng = np.random.default_rng(11)
    a, b = (jnp.asarray(rng.standard_normal((50, 7))) for _ in range(2))

    def fused(a, b):
        s1, s2 = channel_sums((a * b, a * a))
        return jnp.sum(jnp.sin(s1) * s2)

    def plain(a, b):
        return jnp.sum(jnp.sin(jnp.sum(a * b, -1)) * jnp.sum(a * a, -1))

    np.testing.assert_allclose(float(fused(a, b)), float(plain(a, b)), rtol=1e-5)
    for argnum in (0, 1):
        np.testing.assert_allclose(
            np.asarray(jax.grad(fused, argnum)(a, b)),
            np.asarray(jax.grad(plain, argnum)(a, b)),
            rtol=1e-5,
            atol=1e-6,
        )
    ja = jax.jacfwd(lambda a: jnp.stack(channel_sums((a * b,))))(a)
    jb = jax.jacfwd(lambda a: jnp.sum(a * b, -1)[None])(a)
    np.testing.assert_allclose(np.asarray(ja), np.asarray(jb), rtol=1e-6)
    batched = jax.vmap(lambda x: channel_sums((x * x,))[0])(a[:, None, :])
    np.testing.assert_allclose(np.asarray(batched)[:, 0], np.asarray(jnp.sum(a * a, -1)), rtol=1e-6)


def test_schedules_visit_levels_in_order():
    assert LMConfig().step_levels == (0, 1, 2) * 5
    assert LMConfig(schedule="level_first").step_levels == (0,) * 5 + (1,) * 5 + (2,) * 5
    rng = np.random.default_rng(6)
    sats, grds = random_features(rng)
    res = run(sats, grds, LMConfig(schedule="level_first", n_iters=2))
    assert res.poses.shape == (6, 3) and res.hessian.shape == (6, 3, 3)


# ----------------------------------------------------------------------------------------------
# Degenerate and bad inputs: flagged in status, never NaN, never raised inside jit.


def test_pose_far_outside_the_map_is_flagged_and_finite():
    rng = np.random.default_rng(7)
    sats, grds = random_features(rng)
    init = jnp.asarray([10.0, -10.0, 0.0])  # 200 m away: nothing projects into the 100 m map
    res = jax.jit(lambda s, g, i: run(s, g, LMConfig(reset="none"), init_pose=i))(sats, grds, init)
    assert np.all(np.isfinite(np.asarray(res.poses)))
    np.testing.assert_allclose(np.asarray(res.pose), np.asarray(init))
    status = int(res.status)
    assert status & lm.STATUS_NO_VALID_PIXELS and status & lm.STATUS_LEFT_MAP
    assert set(lm.describe_status(status)) >= {"no_valid_pixels", "left_map"}


def test_nan_initial_pose_falls_back_to_the_prior_and_is_flagged():
    rng = np.random.default_rng(8)
    sats, grds = random_features(rng)
    res = run(sats, grds, LMConfig(n_iters=1), init_pose=jnp.asarray([np.nan, 0.0, 0.0]))
    assert np.all(np.isfinite(np.asarray(res.poses)))
    assert int(res.status) & lm.STATUS_INVALID_INIT


def test_nonfinite_features_skip_the_step_and_are_flagged():
    rng = np.random.default_rng(9)
    sats, grds = random_features(rng)
    sats[0] = sats[0].at[3, 3, 0].set(jnp.nan)
    sats[0] = sats[0].at[4, 4, 0].set(jnp.inf)
    init = jnp.asarray([0.01, 0.02, 0.03])
    res = run(sats, grds, LMConfig(n_iters=1, levels=(0,)), init_pose=init)
    np.testing.assert_allclose(np.asarray(res.pose), np.asarray(init))
    assert int(res.status) & lm.STATUS_NONFINITE


def test_singular_marquardt_system_is_flagged_not_nan():
    rng = np.random.default_rng(10)
    sats, grds = random_features(rng)
    zeros = [jnp.zeros_like(x) for x in sats]  # J = 0 -> H = 0 -> H + λ·diag(H) singular
    res = run(zeros, grds, LMConfig(n_iters=1, damping="marquardt"))
    assert np.all(np.isfinite(np.asarray(res.poses)))
    assert int(res.status) & lm.STATUS_DEGENERATE


@pytest.mark.parametrize(
    "rule,expected_u", [("reference", 0.7), ("prior", 0.1), ("clip", 2.5), ("none", None)]
)
def test_reset_rules(rule, expected_u):
    rng = np.random.default_rng(11)
    sats, grds = random_features(rng)
    cfg = LMConfig(n_iters=1, levels=(0,), reset=rule, reset_bound=2.5)
    inp = lm.prepare_level(sats[0], grds[0], K_SMALL, SMALL_IMAGE_HW, EXTENT_M, cfg)
    pose = jnp.asarray([3.0, 0.2, 0.0])  # already outside ±2.5: the step cannot bring it back
    new, info = lm.lm_step(
        pose, inp, cfg, jnp.zeros(3), jnp.asarray([0.7, -0.3]), jnp.asarray([0.1, 0.0, 0.0])
    )
    if expected_u is None:
        assert float(new[0]) > 2.5 and not int(info.status) & lm.STATUS_RESET
    else:
        assert float(new[0]) == pytest.approx(expected_u)
        assert int(info.status) & lm.STATUS_RESET
    assert abs(float(new[1]) - 0.2) < 0.5  # the lateral shift was inside and is left to the step


def test_fixed_heading_and_fixed_shifts():
    rng = np.random.default_rng(12)
    sats, grds = random_features(rng)
    init = jnp.asarray([0.1, -0.1, 0.2])
    known = run(sats, grds, LMConfig(n_iters=2, estimate_heading=False), init_pose=init)
    np.testing.assert_allclose(np.asarray(known.poses[:, 2]), 0.2)
    assert np.any(np.abs(np.asarray(known.poses[:, :2]) - np.asarray(init[:2])) > 1e-6)
    heading_only = run(
        sats,
        grds,
        LMConfig(n_iters=2, shift_range_lat_m=0.0, shift_range_lon_m=0.0),
        init_pose=init,
    )
    np.testing.assert_allclose(
        np.asarray(heading_only.poses[:, :2]), np.broadcast_to(init[:2], (6, 2))
    )


def test_confidence_weights_of_one_equal_the_unweighted_solution():
    rng = np.random.default_rng(13)
    sats, grds = random_features(rng)
    ones = [jnp.ones((*g.shape[:2], 1)) for g in grds]
    a = run(sats, grds, LMConfig(n_iters=1))
    b = run(sats, grds, LMConfig(n_iters=1, use_confidence=True), grd_confs=ones)
    np.testing.assert_allclose(np.asarray(a.poses), np.asarray(b.poses), atol=1e-6)
    with pytest.raises(ValueError, match="confidence"):
        run(sats, grds, LMConfig(n_iters=1, use_confidence=True))


def test_trainable_damping_changes_the_step_and_has_a_gradient():
    rng = np.random.default_rng(14)
    sats, grds = random_features(rng)
    cfg = LMConfig(n_iters=1, damping="trainable")
    f = jax.jit(lambda p: jnp.sum(run(sats, grds, cfg, damping_param=p).pose ** 2))
    g = jax.jit(jax.grad(f))(jnp.zeros(3))
    assert np.all(np.isfinite(np.asarray(g))) and np.any(np.asarray(g) != 0)
    assert float(f(jnp.full(3, -3.0))) != pytest.approx(float(f(jnp.full(3, 3.0))))


def test_bad_configuration_and_inputs_are_rejected():
    with pytest.raises(ValueError, match="schedule"):
        LMConfig(schedule="random")
    with pytest.raises(ValueError, match="levels"):
        LMConfig(levels=())
    with pytest.raises(ValueError, match="residual_row_start"):
        LMConfig(residual_row_start=1.0)
    rng = np.random.default_rng(15)
    sats, grds = random_features(rng)
    with pytest.raises(ValueError, match="needs level 2"):
        run(sats[:2], grds[:2], LMConfig())
    with pytest.raises(ValueError, match="reset_draws"):
        run(sats, grds, LMConfig(), reset_draws=jnp.zeros((3, 2)))
    with pytest.raises(ValueError, match="square"):
        run([s[:, :-1] for s in sats], grds, LMConfig())


def test_remat_steps_changes_nothing_but_memory():
    """``remat_steps`` recomputes each step in the backward pass: the same value and the same
    gradients with respect to both feature pyramids and the initial pose (both schedules share
    the checkpointed step function; one level, three steps, to keep the compile short)."""
    rng = np.random.default_rng(11)
    sats, grds = random_features(rng)
    init = jnp.asarray([0.08, -0.05, 0.15])
    w = jnp.asarray([1.0, -0.7, 0.4])
    out = {}
    for remat in (False, True):
        cfg = LMConfig(n_iters=3, levels=(2,), remat_steps=remat)

        def objective(s, g, p, cfg=cfg):
            return jnp.sum(run(s, g, cfg, init_pose=p).poses * w)

        value, grads = jax.jit(jax.value_and_grad(objective, argnums=(0, 1, 2)))(sats, grds, init)
        out[remat] = (float(value), grads)
    assert out[True][0] == pytest.approx(out[False][0], rel=1e-6)
    (gs_t, gg_t, gp_t), (gs_f, gg_f, gp_f) = out[True][1], out[False][1]
    # the unused levels 0 and 1 get exactly zero gradients either way
    for a, b in zip(gs_t[:2] + gg_t[:2], gs_f[:2] + gg_f[:2], strict=True):
        assert not np.any(np.asarray(a)) and not np.any(np.asarray(b))
    for a, b in ((gs_t[2], gs_f[2]), (gg_t[2], gg_f[2]), (gp_t, gp_f)):
        a, b = np.asarray(a), np.asarray(b)
        assert np.abs(b).max() > 0
        assert np.max(np.abs(a - b)) <= 1e-5 * np.max(np.abs(b))


# ----------------------------------------------------------------------------------------------
# the search region (issue 16)


def test_heading_is_bounded_by_default_not_in_the_reference():
    """A step that leaves the rotation range: the default clips the heading at the region's edge
    (STATUS_RESET), the reference leaves it (its numbers are unchanged)."""
    rng = np.random.default_rng(11)
    sats, grds = random_features(rng)
    pose = jnp.asarray([0.1, 0.2, 1.6])  # heading already beyond ±1 (10 deg)
    for cfg, bounded in ((LMConfig(levels=(0,)), True), (LMConfig.reference(levels=(0,)), False)):
        inp = lm.prepare_level(sats[0], grds[0], K_SMALL, SMALL_IMAGE_HW, EXTENT_M, cfg)
        new, info = lm.lm_step(pose, inp, cfg, jnp.zeros(3), jnp.zeros(2), jnp.zeros(3))
        if bounded:
            assert abs(float(new[2])) == pytest.approx(1.0)
            assert int(info.status) & lm.STATUS_RESET
        else:
            assert abs(float(new[2])) > 1.0


def test_left_region_status_and_the_default_stays_inside():
    """A scene whose true heading (13 deg) lies beyond the rotation range, the LM started at the
    range edge: without a bound (reset='none', no heading bound) the estimate follows it out of
    the search region and STATUS_LEFT_REGION says so; the default keeps every iterate inside
    (|ξ| <= 1) and sets no such bit."""
    sats, grds, K, truth = textured_plane_scene(128, (64, 256), (2.0, -1.0, 13.0))
    init = jnp.asarray([truth[0], truth[1], 0.98])
    kw = dict(K=K, image_hw=(64, 256), init_pose=init)
    free = run(sats, grds, LMConfig(n_iters=3, reset="none", reset_heading=False), **kw)
    assert float(free.pose[2]) > 1.05  # it left the ±10 deg range
    assert int(free.status) & lm.STATUS_LEFT_REGION
    assert "left_region" in lm.describe_status(int(free.status))
    bounded = run(sats, grds, LMConfig(n_iters=3), **kw)
    assert np.all(np.abs(np.asarray(bounded.poses)) <= 1.0 + 1e-6)
    assert not int(bounded.status) & lm.STATUS_LEFT_REGION
    # a fixed DoF never counts
    fixed = LMConfig(n_iters=1, estimate_heading=False, reset="none")
    assert not bool(lm.outside_region(jnp.asarray([0.5, 0.5, 3.0]), fixed))
    assert bool(lm.outside_region(jnp.asarray([0.5, 1.5, 0.0]), fixed))


@pytest.mark.parametrize("cfg", [LMConfig(n_iters=2), LMConfig.reference(n_iters=2)])
def test_zero_ground_features_are_degenerate_and_keep_the_prior(cfg):
    """An all-black ground image (zero features on the used rows): the re-normalised cost is the
    same at every pose; every step is skipped as degenerate and the estimate is the prior."""
    rng = np.random.default_rng(5)
    sats, grds = random_features(rng)
    zeros = [jnp.zeros_like(g) for g in grds]
    init = jnp.asarray([0.2, -0.1, 0.05])
    res = run(sats, zeros, cfg, init_pose=init)
    assert int(res.status) & lm.STATUS_DEGENERATE
    np.testing.assert_array_equal(np.asarray(res.pose), np.asarray(init))
    assert np.all(np.asarray(res.step_status) & lm.STATUS_DEGENERATE)
