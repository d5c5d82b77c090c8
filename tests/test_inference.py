"""The inference API: parity with the training forward, compilation, options, covariance, export,
validation."""

from __future__ import annotations

import ast
import json
import math
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from lm_scenes import texture

from hiacc_jax import constants, geometry, lm, project_sat_to_grd
from hiacc_jax import inference as I
from hiacc_jax.config import LMConfig, ModelConfig, UNetConfig
from hiacc_jax.inference import core as inference_core
from hiacc_jax.models.localizer import CrossViewLocalizer
from hiacc_jax.pose import POSE_ORDER, Pose

EXTENT_M = constants.KITTI_SAT_METERS_PER_PIXEL * constants.KITTI_SAT_SIDE_PX
K_TINY = np.array([[72.9, 0, 62.0], [0, 60.3, 15.6], [0, 0, 1]], np.float32)  # 32x128 ground view
#: The paper's schedule (the default is the until-converged refinement): these tests pin it.
SCHEDULE = I.InferenceOptions(refinement="schedule")


# ----------------------------------------------------------------------------------------------
# Networks (compact U-Net, random weights)


def _unet_case(levels):
    cfg = ModelConfig(
        unet=UNetConfig.compact(16, levels=levels), lm=LMConfig(levels=levels, n_iters=1)
    )
    loc = I.Localizer.random(cfg, seed=0)
    rng = np.random.default_rng(0)
    sat = rng.uniform(size=(2, 64, 64, 3)).astype(np.float32)
    grd = rng.uniform(size=(2, 32, 128, 3)).astype(np.float32)
    before = I.TRACE_COUNT["core"]
    result = loc.localize(sat, grd, K_TINY, options=SCHEDULE)
    return loc, sat, grd, result, I.TRACE_COUNT["core"] - before


@pytest.fixture(scope="module")
def unet_case():
    # one level keeps the compile short; the three-level schedule: the slow test below
    return _unet_case((2,))


def _check_training_forward_parity(loc, sat, grd, result):
    K = jnp.broadcast_to(jnp.asarray(K_TINY), (2, 3, 3))
    model = CrossViewLocalizer(loc.config)
    ref = jax.jit(model.apply)({"params": loc.params}, jnp.asarray(sat), jnp.asarray(grd), K)
    assert np.abs(np.asarray(ref.pose)).max() > 1e-3  # the LM moved: the comparison means something
    np.testing.assert_allclose(result.pose_norm, np.asarray(ref.pose), atol=1e-5)
    scale = np.array([20.0, 20.0, 10.0])
    ref_steps = np.asarray(ref.poses) * scale  # (lon, lat, deg)
    for i, field in enumerate(Pose._fields):  # the model's ξ is (lon, lat, heading) too
        np.testing.assert_allclose(
            getattr(result.poses, field), ref_steps[..., i], atol=2e-4, err_msg=field
        )
        np.testing.assert_allclose(
            getattr(result.pose, field), getattr(result.poses, field)[:, -1], atol=1e-6
        )
    np.testing.assert_array_equal(result.status, np.asarray(ref.status))
    assert isinstance(result.pose, Pose) and isinstance(result.poses, Pose)
    assert result.pose.lat_m.shape == (2,) and result.poses.lat_m.shape == (
        2,
        loc.config.lm.n_steps,
    )
    assert result.covariance.shape == (2, 3, 3)
    # the reported cost is the finest level's at the final pose
    assert np.all(np.isfinite(result.cost)) and np.all(result.cost > 0)


def test_same_pose_as_the_training_forward(unet_case):
    loc, sat, grd, result, _ = unet_case
    _check_training_forward_parity(loc, sat, grd, result)


@pytest.mark.slow
def test_same_pose_as_the_training_forward_three_levels():
    loc, sat, grd, result, _ = _unet_case((0, 1, 2))
    _check_training_forward_parity(loc, sat, grd, result)


def test_no_recompilation_on_a_second_call(unet_case):
    loc, sat, grd, result, first_traces = unet_case
    assert first_traces == 1  # the first call traced once
    before, cache = I.TRACE_COUNT["core"], inference_core.core._cache_size()
    # new values, per-sample K: no new trace, no new executable
    again = loc.localize(
        sat[::-1].copy(), grd[::-1].copy(), np.stack([K_TINY, K_TINY]), options=SCHEDULE
    )
    assert I.TRACE_COUNT["core"] == before and inference_core.core._cache_size() == cache
    np.testing.assert_allclose(  # batch-order independent
        again.pose.as_array()[::-1], result.pose.as_array(), atol=1e-5
    )


def test_exported_artefact_reproduces_the_live_function(unet_case, tmp_path):
    loc, sat, grd, result, _ = unet_case
    path = loc.export(  # symbolic batch
        tmp_path / "loc.npz", sat_side=64, grd_hw=(32, 128), options=SCHEDULE
    )
    loaded = I.load_exported(path)
    assert loaded.config == loc.config and loaded.options == SCHEDULE
    out = loaded.localize(sat, grd, K_TINY)
    assert isinstance(out.pose, Pose) and isinstance(out.poses, Pose)  # the same result type
    for name in ("pose", "poses", "covariance", "camera_px", "cost"):
        a, b = getattr(out, name), getattr(result, name)
        if isinstance(a, Pose):
            a, b = a.as_array(), b.as_array()
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5, err_msg=name)
    np.testing.assert_array_equal(out.status, result.status)
    one = loaded.localize(sat[1:], grd[1:], K_TINY)  # another batch size, same artefact
    np.testing.assert_allclose(one.pose.as_array(), result.pose.as_array()[1:], atol=1e-5)
    with pytest.raises(ValueError, match="exported for sat"):
        loaded.localize(np.zeros((1, 32, 32, 3), np.float32), grd[:1], K_TINY)
    with pytest.raises(FileNotFoundError, match="nope.npz"):
        I.load_exported(tmp_path / "nope.npz")
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="junk.npz"):
        I.load_exported(tmp_path / "junk.npz")
    # an artefact of the old (lat, lon, heading) output layout is refused, not misread
    with np.load(path) as z:
        arrays = dict(z)
    meta = json.loads(str(arrays["meta"]))
    arrays["meta"] = np.asarray(json.dumps({**meta, "format": "hiacc_jax.inference.export/1"}))
    np.savez(tmp_path / "old.npz", **arrays)
    with pytest.raises(ValueError, match="export/1"):
        I.load_exported(tmp_path / "old.npz")


# ----------------------------------------------------------------------------------------------
# Raw-RGB "features" on a textured ground plane (known truth)

# (lon m, lat m, heading deg); sample 0 is 3.6 m from the prior, 1 and 2 far enough to be lost
TRUTHS_LON_LAT_DEG = [(3.0, -2.0, 0.5), (14.0, -9.0, 2.0), (-12.0, 11.0, -3.0)]
# Levels 1-2 only: raw RGB pooled to stride 8 (level 0) on a 64x256 view is biased in the
# longitudinal shift (it pulls each round back by ~2 m), which would hide what these tests check.
RGB_LM = LMConfig(levels=(1, 2), n_iters=4)


def _scene(truths=TRUTHS_LON_LAT_DEG, side=128, grd_hw=(64, 256), seed=0):
    tex = np.clip(0.5 + 0.25 * texture(side, seed), 0, 1).astype(np.float32)
    K = np.asarray(
        geometry.scale_intrinsics(
            np.asarray(constants.REFERENCE_K_256x1024, np.float32),
            constants.GRD_IMAGE_HW,
            grd_hw,
            True,
        )
    )
    grds = [
        np.asarray(project_sat_to_grd(tex, K, grd_hw, t, meters_per_pixel=EXTENT_M / side)[0])
        for t in truths
    ]
    return np.broadcast_to(tex, (len(truths), *tex.shape)).copy(), np.stack(grds), K


@pytest.fixture(scope="module")
def rgb_case():
    loc = I.Localizer.raw_rgb(RGB_LM)
    sat, grd, K = _scene()
    single = loc.localize(sat, grd, K, options=SCHEDULE)
    return loc, sat, grd, K, single


TRUTHS = np.asarray(TRUTHS_LON_LAT_DEG)  # (N, 3) in POSE_ORDER


def test_recovers_a_nearby_pose(rgb_case):
    _, _, _, _, r = rgb_case
    err = Pose(*(np.abs(p - t) for p, t in zip(r.pose, Pose.from_array(TRUTHS), strict=True)))
    # the heading is weakly observed by raw RGB in a 64x256 view: 0.16 deg off after 8 steps
    assert err.lat_m[0] < 0.15 and err.lon_m[0] < 0.2 and err.heading_deg[0] < 0.4, err
    assert np.abs(r.pose.as_array()[1:] - TRUTHS[1:])[:, :2].max() > 5  # the far ones are lost
    # camera position in tile pixels, closed form (spec §2.4; origin (A−1)/2 = 63.5):
    # Δu = (lon cos h − lat sin h)/α, Δv = −(lat cos h + lon sin h)/α
    lon, lat, h = r.pose.lon_m[0], r.pose.lat_m[0], math.radians(r.pose.heading_deg[0])
    alpha = EXTENT_M / 128
    expected_px = [
        63.5 + (lon * math.cos(h) - lat * math.sin(h)) / alpha,
        63.5 - (lat * math.cos(h) + lon * math.sin(h)) / alpha,
    ]
    np.testing.assert_allclose(r.camera_px[0], expected_px, atol=1e-4)
    # a forward offset moves the camera along +u, a left offset along −v
    assert r.camera_px[0, 0] > 63.5 + 2.5 / (EXTENT_M / 128) and r.camera_px[0, 1] > 63.5 + 1.5 / (
        EXTENT_M / 128
    )
    assert not r.left_map.any() and not r.degenerate.any()
    np.testing.assert_array_equal(r.n_steps, RGB_LM.n_steps)
    np.testing.assert_array_equal(r.start_index, 0)


def test_a_lateral_offset_comes_out_lateral_with_its_sign(rgb_case):
    """Guards against lateral/longitudinal mix-ups (and sign flips) at the public boundary.

    Each ground view is rendered from the centre of a tile whose texture is shifted by whole
    pixels, so the truth follows from the tile's axes alone (not from the renderer's pose
    convention): a texture rolled down by d rows puts the camera d rows *up* (−v) in the unshifted
    tile, which with the prior heading along +u is d·α to the vehicle's left."""
    loc, sat, _, K, _ = rgb_case
    tex = sat[0]
    d, alpha = 4, EXTENT_M / 128  # 3.13 m
    shifted = [
        np.roll(tex, d, axis=0),  # camera d px up: left
        np.roll(tex, -d, axis=0),  # camera d px down: right
        np.roll(tex, d, axis=1),  # camera d px toward −u: behind
    ]
    grd = np.stack(
        [
            np.asarray(
                project_sat_to_grd(t, K, (64, 256), (0.0, 0.0, 0.0), meters_per_pixel=alpha)[0]
            )
            for t in shifted
        ]
    )
    r = loc.localize(sat, grd, K, options=SCHEDULE)  # the rgb case's shapes: no new compile
    expected = Pose(
        lon_m=np.array([0.0, 0.0, -d * alpha]),
        lat_m=np.array([d * alpha, -d * alpha, 0.0]),
        heading_deg=np.zeros(3),
    )
    np.testing.assert_allclose(r.pose.lat_m, expected.lat_m, atol=0.2)
    np.testing.assert_allclose(r.pose.lon_m, expected.lon_m, atol=0.2)
    np.testing.assert_allclose(r.pose.heading_deg, 0.0, atol=0.4)
    np.testing.assert_array_equal(r.lateral_m, r.pose.lat_m)
    np.testing.assert_array_equal(r.longitudinal_m, r.pose.lon_m)
    np.testing.assert_array_equal(r.heading_deg, r.pose.heading_deg)
    # every bare array is in POSE_ORDER (lon, lat, heading)
    assert POSE_ORDER == ("lon", "lat", "heading")
    np.testing.assert_allclose(r.pose_norm[:, 1] * 20.0, r.pose.lat_m, atol=1e-5)
    np.testing.assert_allclose(r.pose.as_array()[:, 1], r.pose.lat_m)
    # the camera in the tile: left = up (−v), behind = −u
    np.testing.assert_allclose(r.camera_px[:, 0], [63.5, 63.5, 63.5 - d], atol=0.3)
    np.testing.assert_allclose(r.camera_px[:, 1], [63.5 - d, 63.5 + d, 63.5], atol=0.3)
    # the covariance is in the same order: a pure-lateral variance sits at [1, 1]
    cov = r.covariance[0]
    assert np.all(np.isfinite(cov)) and cov[1, 1] > 0 and cov[0, 0] > 0


def test_prior_as_a_pose_equals_the_keyword_form(rgb_case):
    loc, sat, grd, K, _ = rgb_case
    lon, lat = np.array([1.0, -2.0, 0.5]), np.array([-1.5, 0.0, 2.0])
    a = loc.localize(sat, grd, K, Pose(lon, lat, 0.5), options=SCHEDULE)
    b = I.localize(loc, sat, grd, K, prior_lon_m=lon, prior_lat_m=lat, prior_heading_deg=0.5,
                   options=SCHEDULE)
    np.testing.assert_array_equal(a.pose.as_array(), b.pose.as_array())
    _, _, _, init, _ = I.prepare_inputs(loc.config, sat, grd, K, Pose(lon, lat, 0.5))
    np.testing.assert_allclose(init, np.stack([lon / 20, lat / 20, np.full(3, 0.05)], 1), 1e-6)


def test_status_flags_left_map_and_degenerate(rgb_case):
    loc, sat, grd, K, r = rgb_case
    sat2 = sat.copy()
    sat2[1] = 0.5  # a blank tile: no gradient, singular Hessian
    before = I.TRACE_COUNT["core"]
    # sample 2: a 30 m tile with the prior 18 m ahead: the camera is outside the map
    f = loc.localize(
        sat2, grd, K, prior_lon_m=[0.0, 0.0, 18.0], sat_extent_m=[EXTENT_M, EXTENT_M, 30.0],
        options=SCHEDULE,
    )
    assert I.TRACE_COUNT["core"] == before  # per-sample extents and priors are traced values
    np.testing.assert_array_equal(f.left_map, [False, False, True])
    np.testing.assert_array_equal(f.degenerate, [False, True, True])
    np.testing.assert_array_equal(f.converged[1:], False)
    assert f.n_valid[2] == 0 and "left_map" in f.describe_status(2)
    assert np.all(np.isnan(f.covariance[1:])) and np.all(np.isfinite(f.covariance[0]))
    assert f.camera_px[2, 0] > 128  # off the tile, to the right (+u = forward)
    np.testing.assert_allclose(  # the others are unaffected
        f.pose.as_array()[0], r.pose.as_array()[0], atol=1e-5
    )


def test_multi_start_is_never_worse_and_escapes_local_minima(rgb_case):
    loc, sat, grd, K, single = rgb_case
    multi = loc.localize(sat, grd, K, options=SCHEDULE.replace(starts=I.start_grid()))
    assert np.all(multi.cost <= single.cost * (1 + 1e-5)), (multi.cost, single.cost)
    np.testing.assert_allclose(
        multi.start_costs[:, 0], single.cost, rtol=1e-5
    )  # start 0 = the single start
    np.testing.assert_allclose(multi.pose.as_array()[0], single.pose.as_array()[0], atol=0.1)
    err_single = np.abs(single.pose.as_array() - TRUTHS)[:, :2]
    err_multi = np.abs(multi.pose.as_array() - TRUTHS)[:, :2]
    # the far samples: the single start is lost (> 5 m), a grid start finds the truth (< 0.5 m)
    assert np.all(err_single[1:].max(axis=1) > 5) and np.all(err_multi.max(axis=1) < 0.5), (
        err_single,
        err_multi,
    )
    assert np.all(multi.start_index[1:] != 0)
    np.testing.assert_array_equal(multi.start_costs[np.arange(3), multi.start_index], multi.cost)
    assert np.all(multi.start_costs.min(axis=1) == multi.cost)


@pytest.mark.slow
def test_early_stopping(rgb_case):
    loc, sat, grd, K, single = rgb_case
    S = RGB_LM.n_steps
    # tolerance 0: runs every step, exactly the fixed schedule
    full = loc.localize(
        sat, grd, K, options=SCHEDULE.replace(early_stop=True, tolerance_m=0.0, tolerance_deg=0.0)
    )
    np.testing.assert_array_equal(full.n_steps, S)
    np.testing.assert_allclose(full.poses.as_array(), single.poses.as_array(), atol=1e-5)
    before = I.TRACE_COUNT["core"]
    # a loose tolerance stops early: fewer steps, the final pose repeated, costs NaN after the stop
    loose = loc.localize(
        sat,
        grd,
        K,
        options=SCHEDULE.replace(early_stop=True, tolerance_m=0.25, tolerance_deg=0.2),
    )
    assert I.TRACE_COUNT["core"] == before  # the tolerance is a traced value
    n = int(loose.n_steps[0])
    assert n < S and n % 2 == 0 and loose.converged[0], (n, loose.converged)
    loose_poses, loose_pose = loose.poses.as_array(), loose.pose.as_array()
    single_poses = single.poses.as_array()
    np.testing.assert_allclose(loose_poses[0, n:], np.broadcast_to(loose_pose[0], (S - n, 3)))
    assert np.all(np.isnan(loose.step_cost[0, n:])) and np.all(np.isfinite(loose.step_cost[0, :n]))
    np.testing.assert_allclose(loose_poses[0, :n], single_poses[0, :n], atol=1e-5)
    # the stop is right: the last round's steps were below the tolerance, the one before not
    steps = np.abs(np.diff(np.concatenate([np.zeros((1, 3)), single_poses[0]]), axis=0))
    tol = np.array([0.25, 0.25, 0.2])  # (lon m, lat m, heading deg)
    assert np.all(steps[n - 2 : n] <= tol) and not np.all(steps[n - 4 : n - 2] <= tol)
    assert abs(loose_pose[0] - TRUTHS[0])[:2].max() < 0.3


def test_covariance_is_spd_and_equals_the_laplace_formula(rgb_case):
    loc, sat, grd, K, r = rgb_case
    cov = r.covariance[0]
    np.testing.assert_allclose(cov, cov.T, atol=1e-12)
    assert np.linalg.eigvalsh(cov).min() > 0
    # recompute σ²·H⁻¹ at the final pose from the LM's own normal equations, then (m, m, deg)
    cfg = loc.config.lm

    @jax.jit
    def system(s, g, pose):
        fs, fg = I.rgb_pyramid(s[None], (2,))[2][0], I.rgb_pyramid(g[None], (2,))[2][0]
        inp = lm.prepare_level(fs, fg, jnp.asarray(K), grd.shape[1:3], EXTENT_M, cfg)
        return lm.normal_equations(pose, inp, cfg)

    H, _, cost, n_valid = system(
        jnp.asarray(sat[0]), jnp.asarray(grd[0]), jnp.asarray(r.pose_norm[0])
    )
    sigma2 = float(cost) / (int(n_valid) * 3 - 3)
    D = np.diag([20.0, 20.0, 10.0])  # ξ (lon, lat, θ̂) -> (lon m, lat m, deg), POSE_ORDER
    expected = D @ (sigma2 * np.linalg.inv(np.asarray(H, np.float64))) @ D.T
    np.testing.assert_allclose(cov, expected, rtol=2e-3)
    assert float(cost) == pytest.approx(float(r.cost[0]), rel=1e-5) and int(n_valid) == r.n_valid[0]
    # κ scales it, without recompiling
    before = I.TRACE_COUNT["core"]
    scaled = loc.localize(sat, grd, K, options=SCHEDULE.replace(covariance_scale=4.0))
    assert I.TRACE_COUNT["core"] == before
    np.testing.assert_allclose(scaled.covariance, 4.0 * r.covariance, rtol=1e-5)
    np.testing.assert_array_equal(scaled.pose.as_array(), r.pose.as_array())


@pytest.mark.slow
def test_known_heading_keeps_the_prior_heading(rgb_case):
    loc, sat, grd, K, _ = rgb_case
    prior = np.array([0.5, 0.0, -1.5])
    r = loc.localize(
        sat, grd, K, Pose(0.0, 0.0, prior), options=SCHEDULE.replace(known_heading=True)
    )
    np.testing.assert_allclose(r.pose.heading_deg, prior, atol=1e-5)
    np.testing.assert_allclose(
        r.poses.heading_deg, np.broadcast_to(prior[:, None], r.poses.heading_deg.shape), atol=1e-5
    )
    np.testing.assert_array_equal(r.covariance[:, 2], 0.0)
    np.testing.assert_array_equal(r.covariance[:, :, 2], 0.0)
    assert np.linalg.eigvalsh(r.covariance[0, :2, :2]).min() > 0
    err = np.abs(r.pose.as_array()[0, :2] - TRUTHS[0, :2])
    assert err.max() < 0.15, err  # the true heading, known: the shifts come out right


def test_options_and_start_grid():
    o = I.InferenceOptions(starts=((5, 0, 0), (0, 0, 0), (5, 0, 0)))
    assert o.starts == ((0.0, 0.0, 0.0), (5.0, 0.0, 0.0))
    assert I.InferenceOptions(starts=((1, 2, 3),)).starts[0] == (0.0, 0.0, 0.0)
    assert len(I.start_grid()) == 9 and (0.0, 0.0, 0.0) in I.start_grid()
    with pytest.raises(ValueError, match="covariance_scale"):
        I.InferenceOptions(covariance_scale=0)
    with pytest.raises(ValueError, match="triples"):
        I.InferenceOptions(starts=((1, 2),))
    with pytest.raises(ValueError, match="feature_mode"):
        I.Localizer({}, ModelConfig(), "sift")


#: The package's modules, each importing only those before it.
INFERENCE_LAYERS = ("types", "checks", "uncertainty", "core", "export", "api")


def test_inference_modules_import_only_the_layers_below():
    root = Path(I.__file__).parent
    assert sorted(p.stem for p in root.glob("*.py")) == sorted((*INFERENCE_LAYERS, "__init__"))
    for i, name in enumerate(INFERENCE_LAYERS):
        tree = ast.parse((root / f"{name}.py").read_text())
        used = set()
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom) and node.module:
                mods = [node.module] + [f"{node.module}.{a.name}" for a in node.names]
            elif isinstance(node, ast.Import):
                mods = [a.name for a in node.names]
            else:
                continue
            prefix = "hiacc_jax.inference."
            used |= {m[len(prefix) :].split(".")[0] for m in mods if m.startswith(prefix)}
        above = used - set(INFERENCE_LAYERS[:i])
        assert not above, f"inference.{name} imports {sorted(above)}, not below it"


def test_inference_does_not_import_the_training_code():
    code = (
        "import sys, hiacc_jax.inference; "
        "bad = [m for m in ('hiacc_jax.train', 'optax', 'orbax', 'orbax.checkpoint') "
        "if m in sys.modules]; "
        "print(bad); sys.exit(1 if bad else 0)"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stdout + proc.stderr


# ----------------------------------------------------------------------------------------------
# Calibration helpers


def test_calibration_recovers_a_known_scale():
    rng = np.random.default_rng(0)
    cov = np.array([[0.5, 0.1, 0.0], [0.1, 4.0, 0.3], [0.0, 0.3, 1.0]])
    errors = rng.multivariate_normal(np.zeros(3), 9.0 * cov, size=20000)
    covs = np.broadcast_to(cov, (20000, 3, 3))
    assert I.coverage_95(errors, covs) < 0.5
    kappa = I.calibrate_covariance_scale(errors, covs)
    assert kappa == pytest.approx(9.0, rel=0.05)
    assert I.coverage_95(errors, kappa * covs) == pytest.approx(0.95, abs=0.005)
    assert I.coverage_95(
        errors[:, :2], 9.0 * covs[:, :2, :2][:, :, :], active=(True, True)
    ) == pytest.approx(0.95, abs=0.01)
    with pytest.raises(ValueError, match="20 finite"):
        I.calibrate_covariance_scale(errors[:5], covs[:5])


# ----------------------------------------------------------------------------------------------
# Validation (before tracing)


@pytest.fixture(scope="module")
def tiny_inputs():
    rng = np.random.default_rng(1)
    return rng.uniform(size=(2, 64, 64, 3)).astype(np.float32), rng.uniform(
        size=(2, 32, 128, 3)
    ).astype(np.float32)


@pytest.mark.parametrize(
    "change, match",
    [
        (dict(sat=np.zeros((2, 64, 32, 3), np.float32)), "sat must be square"),
        (dict(sat=np.zeros((2, 64, 64), np.float32)), r"sat must have shape \(B, H, W, 3\)"),
        (dict(grd=np.zeros((3, 32, 128, 3), np.float32)), "batch sizes differ"),
        (
            dict(grd=np.full((2, 32, 128, 3), 200.0, np.float32)),
            r"grd values must lie in \[0, 1\].*uint8",
        ),
        (dict(grd=np.zeros((2, 32, 128, 3), np.int32)), "grd must be float"),
        (dict(grd=np.full((2, 32, 128, 3), np.nan, np.float32)), "grd: sample 0 contains NaN"),
        (dict(K=np.eye(3)), "implausible focal"),
        (dict(K=np.zeros((2, 3, 3))), "rows"),
        (dict(K=np.ones((4, 3))), r"K must have shape \(2, 3, 3\)"),
        (
            dict(K=K_TINY * np.array([[1, 1, 1], [1, 1, 3], [1, 1, 1]], np.float32)),
            "no ground rows",
        ),
        (dict(prior_lon_m=np.array([0.0, np.nan])), r"prior_lon_m: sample 1 is not finite"),
        (dict(prior_lat_m=25.0), r"prior_lat_m\[0\] = 25 is outside the search range ±20"),
        (dict(prior_heading_deg=[0.0, -11.0]), r"prior_heading_deg\[1\] = -11"),
        (dict(prior_lon_m=[1.0, 2.0, 3.0]), r"prior_lon_m must be a scalar or shape \(2,\)"),
        (dict(sat_extent_m=-5.0), "sat_extent_m must be > 0"),
        (dict(prior=Pose(0.0, 25.0, 0.0)), r"prior\.lat_m\[0\] = 25 is outside the search range"),
        (dict(prior=Pose(0.0, [0.0, np.inf], 0.0)), r"prior\.lat_m: sample 1 is not finite"),
        (dict(prior=Pose(0.0, 0.0, 0.0), prior_lat_m=1.0), "not both"),
        (dict(prior=np.zeros(3)), "must be a hiacc_jax.pose.Pose"),
    ],
)
def test_bad_inputs_are_rejected_before_tracing(tiny_inputs, change, match):
    sat, grd = tiny_inputs
    args = dict(sat=sat, grd=grd, K=K_TINY)
    args.update({k: v for k, v in change.items() if k in args})
    kwargs = {k: v for k, v in change.items() if k not in args}
    loc = I.Localizer.raw_rgb(LMConfig(n_iters=1))
    before = I.TRACE_COUNT["core"]
    with pytest.raises(ValueError, match=match):
        loc.localize(args["sat"], args["grd"], args["K"], **kwargs)
    assert I.TRACE_COUNT["core"] == before


def test_zero_range_dof_needs_a_zero_prior_and_uint8_is_accepted(tiny_inputs, tmp_path):
    sat, grd = tiny_inputs
    cfg = ModelConfig(unet=UNetConfig.compact(16), lm=LMConfig(rotation_range_deg=0.0))
    with pytest.raises(ValueError, match="fixed by a zero range"):
        I.prepare_inputs(cfg, sat, grd, K_TINY, prior_heading_deg=1.0)
    s, g, K, init, ext = I.prepare_inputs(
        cfg, (sat * 255).astype(np.uint8), grd, K_TINY, prior_lon_m=10.0
    )
    assert s.dtype == np.float32 and s.max() <= 1.0 and K.shape == (2, 3, 3)
    np.testing.assert_allclose(init, [[0.5, 0, 0], [0.5, 0, 0]])
    np.testing.assert_allclose(ext, EXTENT_M, rtol=1e-6)
    with pytest.raises(FileNotFoundError, match="missing.pth"):
        I.Localizer.from_reference("missing.pth")
    with pytest.raises(FileNotFoundError, match="not a training run"):
        I.Localizer.from_checkpoint(tmp_path)


@pytest.mark.parametrize(
    "change", [{"optimizer": "sgd"}, {"projection": "g2sp_learned"}, {"projection": "s2gp_polar"}]
)
def test_ablation_models_are_refused_not_run_as_the_method(change):
    """``localize`` runs the LM with the S2GP homography; an ablation's ModelConfig would silently
    get the method's optimizer, so it is refused up front."""
    with pytest.raises(ValueError, match="ablation"):
        I.Localizer({}, ModelConfig(**change))


# ----------------------------------------------------------------------------------------------
# issue 16: flags for a pose-independent cost and the search region; chunked batches


def test_all_black_ground_image_is_degenerate_and_returns_the_prior(rgb_case):
    """Zero ground features: the cost does not depend on the pose. The result is the prior,
    flagged degenerate, with a NaN covariance (not a 24 m move with a finite one)."""
    loc, sat, grd, K, r = rgb_case
    grd2 = grd.copy()
    grd2[0] = 0.0
    # the paper's schedule (the fixture's options) and the default until-converged refinement
    for options in (SCHEDULE, I.InferenceOptions()):
        f = loc.localize(sat, grd2, K, prior_lat_m=[5.0, 0.0, 0.0], options=options)
        assert f.degenerate[0] and not f.converged[0] and not f.left_region[0], options
        assert f.pose.lat_m[0] == pytest.approx(5.0) and f.pose.lon_m[0] == 0.0
        assert f.pose.heading_deg[0] == 0.0
        assert np.all(np.isnan(f.covariance[0])) and "degenerate" in f.describe_status(0)
    f = loc.localize(sat, grd2, K, prior_lat_m=[5.0, 0.0, 0.0], options=SCHEDULE)
    np.testing.assert_allclose(f.pose.as_array()[1:], r.pose.as_array()[1:], atol=1e-5)


def test_left_region_flag(rgb_case):
    """The default LM keeps the estimate inside the search region; a final ξ outside it (or the
    LM's STATUS_LEFT_REGION) sets ``left_region``."""
    _, _, _, _, r = rgb_case
    np.testing.assert_array_equal(r.left_region, False)
    assert np.all(np.abs(r.pose_norm) <= 1.0)
    out = {f: getattr(r, f) for f in ("pose_norm", "camera_px", "cost", "step_cost")}
    out.update({f: getattr(r, f) for f in ("covariance", "n_valid", "n_steps", "start_index")})
    out.update({f: getattr(r, f) for f in ("start_costs", "converged", "left_map", "degenerate")})
    out.update({f: getattr(r, f) for f in ("candidate_dense_cost", "candidate_cost")})
    out.update({f: getattr(r, f) for f in ("ambiguity", "refined_ambiguity")})
    out["pose"], out["poses"] = r.pose.as_array(), r.poses.as_array()
    out["candidates"] = r.candidates.as_array()
    out["pose_norm"] = r.pose_norm.copy()
    out["pose_norm"][1, 1] = -1.85  # lateral -37 m
    out["status"] = r.status.copy()
    out["status"][2] |= lm.STATUS_LEFT_REGION
    again = I.LocalizationResult.from_arrays(out)
    np.testing.assert_array_equal(again.left_region, [False, True, True])


def test_max_batch_chunks_give_the_unchunked_result(rgb_case):
    """``max_batch=1`` and ``2`` (a padded last chunk) equal one call over the whole batch (up
    to float rounding: XLA compiles each batch size on its own, measured <= 3e-8 in ξ); the
    flags exactly; ``max_batch`` >= B is the one call itself."""
    loc, sat, grd, K, r = rgb_case
    for mb in (1, 2):
        c = loc.localize(sat, grd, K, max_batch=mb, options=SCHEDULE)
        for field in ("status", "degenerate", "converged", "left_map", "left_region", "n_valid"):
            np.testing.assert_array_equal(getattr(c, field), getattr(r, field), err_msg=field)
        for field in ("pose_norm", "covariance", "cost", "step_cost"):
            np.testing.assert_allclose(
                getattr(c, field), getattr(r, field), rtol=1e-5, atol=1e-6, err_msg=field
            )
    c = I.localize(loc, sat, grd, K, max_batch=3, options=SCHEDULE)
    np.testing.assert_array_equal(c.pose_norm, r.pose_norm)
    for bad in (0, -1, 1.5, True):
        with pytest.raises(ValueError, match="max_batch"):
            loc.localize(sat, grd, K, max_batch=bad)
    from hiacc_jax.inference.api import default_max_batch

    assert default_max_batch((1, 512, 512, 3), (1, 256, 1024, 3)) == 4
    assert default_max_batch((1, 64, 64, 3), (1, 32, 128, 3)) == 256
    assert default_max_batch((1, 8192, 8192, 3), (1, 256, 1024, 3)) == 1
