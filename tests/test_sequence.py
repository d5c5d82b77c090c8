"""Sequence localization: frames and signs against the data pipeline, odometry, the Kalman
filter."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hiacc_jax import constants
from hiacc_jax import sequence as sq
from hiacc_jax.data.kitti import align_satellite, rotation_ccw_displayed
from hiacc_jax.data.kitti_layout import OXTS_FIELDS, make_oxts_values
from hiacc_jax.data.satellite_tiles import MERCATOR_TO_GROUND_AT_BENCHMARK
from hiacc_jax.mercator import mercator_m_to_latlon
from hiacc_jax.pose import Pose

MPP = constants.KITTI_SAT_METERS_PER_PIXEL
C = (constants.KITTI_SAT_SIDE_PX - 1) / 2


def _dot_tile(col, row):
    tile = np.zeros((512, 512, 3), np.uint8)
    tile[row - 1 : row + 2, col - 1 : col + 2] = 255
    return tile


def _centroid(img):
    w = img[..., 0].astype(np.float64)
    v, u = np.mgrid[0 : w.shape[0], 0 : w.shape[1]]
    return np.array([(w * u).sum() / w.sum(), (w * v).sum() / w.sum()])


@pytest.mark.parametrize(
    "yaw, label",
    [(0.7, (0.3, -0.2, 0.5)), (-2.4, (-0.6, 0.45, -0.8)), (math.pi / 2, (0.0, 0.5, 0.0))],
)
def test_tile_frame_matches_the_data_pipeline(yaw, label):
    """A dot at a known world point, pushed through the reader's satellite alignment, lands where
    the tile prior of :func:`tile_prior_from_truth` says; the true camera maps back to itself."""
    col, row = 300, 200  # dot in the north-up tile centred on the GPS fix (world origin)
    world = np.array([(col - C) * MPP, (C - row) * MPP])
    aligned = align_satellite(_dot_tile(col, row), yaw, label)
    q = _centroid(aligned)
    cam = np.array([*(sq.rot2(yaw) @ np.asarray(sq.CAMERA_FROM_IMU_FL_M)), yaw])
    # the reader's labels are normalised ξ in POSE_ORDER (lon, lat, heading)
    est = Pose(lon_m=label[0] * 20, lat_m=label[1] * 20, heading_deg=label[2] * 10)
    prior = sq.tile_prior_from_truth(cam, est)
    # tile pixel -> world: +u along the prior heading, −v to its left
    local = np.array([(q[0] - C) * MPP, (C - q[1]) * MPP])
    np.testing.assert_allclose(prior[:2] + sq.rot2(prior[2]) @ local, world, atol=0.03)
    # the labels as an estimate give back the true camera
    np.testing.assert_allclose(sq.estimate_to_world(prior, est), cam, atol=1e-9)
    back = sq.world_to_estimate(prior, cam)
    assert isinstance(back, Pose)
    np.testing.assert_allclose(back.as_array(), est.as_array(), atol=1e-9)


def test_camera_px_is_where_the_camera_is_in_the_aligned_tile():
    """Pose.camera_px (used by inference's camera_px) agrees with the reader."""
    import jax.numpy as jnp

    yaw, label = 1.1, (0.4, 0.3, -0.6)
    cam_local = sq.rot2(yaw) @ np.asarray(sq.CAMERA_FROM_IMU_FL_M)  # camera rel. to the GPS fix
    col, row = C + cam_local[0] / MPP, C - cam_local[1] / MPP
    # a dot at the camera: bilinear splat of the sub-pixel position onto a 2x2 block
    tile = np.zeros((512, 512, 3), np.uint8)
    c0, r0 = int(math.floor(col)), int(math.floor(row))
    tile[r0 - 2 : r0 + 4, c0 - 2 : c0 + 4] = 255
    shift = np.array([c0 + 0.5 - col, r0 + 0.5 - row])  # the block's centre minus the camera
    q = _centroid(align_satellite(tile, yaw, label))
    pose_m = jnp.asarray([label[0] * 20, label[1] * 20, math.radians(label[2] * 10)])
    px = np.asarray(Pose.from_geometry(pose_m).camera_px(MPP, C))
    # the block's centre moves with the tile's rotation (yaw − heading noise)
    psi_p = yaw - float(pose_m[2])
    R_disp = rotation_ccw_displayed(-math.degrees(psi_p))
    np.testing.assert_allclose(q, px + R_disp @ shift, atol=0.05)


def test_estimate_to_world_signs():
    prior = np.array([10.0, 20.0, math.pi / 2])  # heading north
    # forward 1 m -> north; left 1 m -> west; heading +5 deg -> CCW
    np.testing.assert_allclose(
        sq.estimate_to_world(prior, Pose(lon_m=1, lat_m=0, heading_deg=0)),
        [10, 21, math.pi / 2],
        atol=1e-12,
    )
    np.testing.assert_allclose(
        sq.estimate_to_world(prior, Pose(lon_m=0, lat_m=1, heading_deg=0)),
        [9, 20, math.pi / 2],
        atol=1e-12,
    )
    np.testing.assert_allclose(
        sq.estimate_to_world(prior, Pose(lon_m=0, lat_m=0, heading_deg=5))[2],
        math.pi / 2 + math.radians(5),
    )
    # the covariance (POSE_ORDER) follows: a pure longitudinal variance becomes a north variance
    zero = Pose(lon_m=0, lat_m=0, heading_deg=0)
    _, R = sq.estimate_to_world(prior, zero, np.diag([4.0, 0.0, 0.0]))
    np.testing.assert_allclose(R, np.diag([0.0, 4.0, 0.0]), atol=1e-12)
    # the first-order covariance map equals a finite-difference Jacobian
    est = np.array([-3.0, 1.5, 4.0])  # POSE_ORDER: lon, lat, heading
    cov = np.array([[2.0, 0.1, -0.2], [0.1, 0.5, 0.05], [-0.2, 0.05, 1.5]])
    _, R = sq.estimate_to_world(prior, Pose.from_array(est), cov)
    J = np.zeros((3, 3))
    for i in range(3):
        d = np.zeros(3)
        d[i] = 1e-6
        J[:, i] = (
            sq.estimate_to_world(prior, Pose.from_array(est + d))
            - sq.estimate_to_world(prior, Pose.from_array(est - d))
        ) / 2e-6
    np.testing.assert_allclose(R, J @ cov @ J.T, rtol=1e-6, atol=1e-9)
    # a bare array is refused: its order would be a guess
    with pytest.raises(TypeError, match="Pose"):
        sq.estimate_to_world(prior, [0.0, 1.0, 0.0])


@pytest.mark.parametrize("heading_deg", [90.0, 30.0, -135.0])
def test_lateral_and_longitudinal_are_not_swapped(heading_deg):
    """Lateral is to the vehicle's left and longitudinal along its heading, in every direction of
    the sequence path: estimate -> world, world -> estimate, world errors -> camera frame."""
    psi = math.radians(heading_deg)
    fwd, left = np.array([math.cos(psi), math.sin(psi)]), np.array([-math.sin(psi), math.cos(psi)])
    prior = np.array([10.0, 20.0, psi])
    z = sq.estimate_to_world(prior, Pose(lon_m=0.0, lat_m=2.0, heading_deg=0.0))  # 2 m left
    np.testing.assert_allclose(z[:2], prior[:2] + 2.0 * left, atol=1e-12)
    z = sq.estimate_to_world(prior, Pose(lon_m=3.0, lat_m=0.0, heading_deg=0.0))  # 3 m ahead
    np.testing.assert_allclose(z[:2], prior[:2] + 3.0 * fwd, atol=1e-12)
    back = sq.world_to_estimate(prior, np.array([*(prior[:2] + 2.0 * left), psi]))
    assert (back.lon_m, back.lat_m, back.heading_deg) == pytest.approx((0.0, 2.0, 0.0), abs=1e-9)
    # a lateral variance stays lateral: all of it along the vehicle's left axis
    _, R = sq.estimate_to_world(
        prior, Pose(lon_m=0.0, lat_m=0.0, heading_deg=0.0), np.diag([0.0, 4.0, 0.0])
    )
    np.testing.assert_allclose(R[:2, :2], 4.0 * np.outer(left, left), atol=1e-12)
    # errors: a purely longitudinal world offset is a lon_m error, a lateral one a lat_m error
    truth = np.array([[5.0, -7.0, psi]] * 2)
    pose = truth.copy()
    pose[0, :2] += 1.5 * fwd
    pose[1, :2] -= 0.5 * left  # 0.5 m to the right
    err = sq.errors_in_camera_frame(pose, truth)
    assert isinstance(err, Pose)
    np.testing.assert_allclose(err.lon_m, [1.5, 0.0], atol=1e-12)
    np.testing.assert_allclose(err.lat_m, [0.0, -0.5], atol=1e-12)
    np.testing.assert_allclose(err.heading_deg, [0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(err.as_array(), [[1.5, 0.0, 0.0], [0.0, -0.5, 0.0]], atol=1e-12)
    summary = sq.error_summary(err)
    assert summary["mean_lon_m"] == pytest.approx(0.75)
    assert summary["mean_lat_m"] == pytest.approx(0.25)
    assert sq.errors_record(err)["lat_m"] == pytest.approx([0.0, -0.5])


def test_prediction_signs():
    cfg = sq.KalmanConfig()
    x, _ = sq.predict([0, 0, math.pi / 2], np.eye(3), 0.0, 1.0, 0.0, 1.0, cfg)  # 1 m/s to the left
    np.testing.assert_allclose(x, [-1, 0, math.pi / 2], atol=1e-12)
    x, _ = sq.predict([0, 0, 0], np.eye(3), 2.0, 0.0, 0.1, 1.0, cfg)  # forward, turning CCW
    assert x[2] == pytest.approx(0.1) and x[0] > 0 and x[1] > 0  # drifts to the left (north)


def _circle_oxts(n=40, radius=20.0, speed=5.0, dt=0.1, origin=(49.015, 8.4)):
    """IMU on a CCW circle: oxts records (F, 30) and timestamps."""
    from hiacc_jax.mercator import latlon_to_mercator_m

    w = speed / radius
    t = np.arange(n) * dt
    ang = w * t
    e, nn = radius * np.sin(ang), radius * (1 - np.cos(ang))
    x0, y0 = latlon_to_mercator_m(*origin)
    k = MERCATOR_TO_GROUND_AT_BENCHMARK
    lat, lon = mercator_m_to_latlon(x0 + e / k, y0 + nn / k)
    recs = np.stack(
        [
            make_oxts_values(lat=la, lon=lo, yaw=a, vf=speed, wu=w)
            for la, lo, a in zip(lat, lon, ang, strict=True)
        ]
    )
    return recs, t, np.stack([e, nn], 1)


def test_oxts_ground_truth_and_odometry_lever_arm():
    recs, t, gps_en = _circle_oxts()
    truth = sq.camera_pose_from_oxts(recs, origin_latlon=None)
    # local frame about the first fix: the GPS track comes back (metres) ...
    gps_back = sq.local_en_from_latlon(
        recs[:, OXTS_FIELDS.index("lat")], recs[:, OXTS_FIELDS.index("lon")]
    )
    np.testing.assert_allclose(gps_back, gps_en - gps_en[0], atol=1e-6)
    # ... and the camera is 1.08 m ahead and 0.26 m to the right of it
    yaw = recs[:, OXTS_FIELDS.index("yaw")]
    rel = np.einsum("fji,fj->fi", sq.rot2(yaw), truth[:, :2] - gps_back)
    np.testing.assert_allclose(rel, np.broadcast_to([1.08, -0.26], rel.shape), atol=1e-6)
    # odometry of the camera point = the camera's finite-difference velocity in its body frame
    odo = sq.odometry_from_oxts(recs, t)
    vel = (truth[2:, :2] - truth[:-2, :2]) / (t[2:] - t[:-2])[:, None]
    body = np.einsum("fji,fj->fi", sq.rot2(yaw[1:-1]), vel)
    np.testing.assert_allclose(body[:, 0], odo.v_forward_mps[1:-1], atol=2e-3)
    np.testing.assert_allclose(body[:, 1], odo.v_left_mps[1:-1], atol=2e-3)
    assert odo.v_left_mps[0] == pytest.approx(1.08 * 0.25)  # the lever arm: nonzero and leftward
    # dead reckoning with the filter's motion model follows the camera track
    dr = sq.dead_reckoning(odo, truth[0])
    np.testing.assert_allclose(dr[:, :2], truth[:, :2], atol=0.02)


def test_timestamps_and_errors():
    t = sq.parse_timestamps(
        ["2011-09-26 13:02:25.964389445", "2011-09-26 13:02:26.074351000", ""], "x"
    )
    np.testing.assert_allclose(t, [0.0, 0.109961555], atol=1e-6)
    with pytest.raises(ValueError, match="x:1"):
        sq.parse_timestamps(["garbage"], "x")
    with pytest.raises(ValueError, match="increase"):
        sq.odometry_from_oxts(np.zeros((2, 30)), [0.0, 0.0])


SIGMA = Pose(lon_m=3.0, lat_m=0.5, heading_deg=1.0)


def _simulate(seed, n=150, dt=0.1, sig=SIGMA):
    """Truth, noisy odometry and per-frame tile-frame estimates with known covariance."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) * dt
    v = 8.0 + 1.5 * np.sin(0.3 * t)
    w = 0.15 * np.sin(0.5 * t)
    truth = np.zeros((n, 3))
    for k in range(1, n):  # exact integration on a fine grid
        x = truth[k - 1].copy()
        for j in range(20):
            tau = t[k - 1] + (j + 0.5) * dt / 20
            vv, ww = 8.0 + 1.5 * np.sin(0.3 * tau), 0.15 * np.sin(0.5 * tau)
            x[:2] += vv * np.array([math.cos(x[2]), math.sin(x[2])]) * dt / 20
            x[2] += ww * dt / 20
        truth[k] = x
    cfg = sq.KalmanConfig(sigma_velocity_mps=0.1, sigma_yaw_rate_radps=math.radians(0.5))
    odo = sq.Odometry(
        t, v + rng.normal(0, 0.1, n), rng.normal(0, 0.1, n), w + rng.normal(0, math.radians(0.5), n)
    )
    # random tile priors (the search centres) and estimates = truth + N(0, diag(sig²))
    prior = truth + np.stack(
        [rng.uniform(-15, 15, n), rng.uniform(-15, 15, n), np.radians(rng.uniform(-8, 8, n))], 1
    )
    cov = np.diag(np.square(sig.as_array()))  # POSE_ORDER
    exact = sq.world_to_estimate(prior, truth)
    n_lat, n_lon, n_head = rng.normal(size=(n, 3)).T
    est = Pose(
        lon_m=exact.lon_m + n_lon * sig.lon_m,
        lat_m=exact.lat_m + n_lat * sig.lat_m,
        heading_deg=exact.heading_deg + n_head * sig.heading_deg,
    )
    z, R = sq.estimate_to_world(prior, est, np.broadcast_to(cov, (n, 3, 3)))
    return truth, odo, z, R, cfg


def _position_abs(err: Pose) -> np.ndarray:
    """(N, 2) absolute position errors (lat, lon): the median over both is order-free."""
    return np.abs(np.stack([err.lat_m, err.lon_m], axis=-1))


def test_kalman_filter_reduces_error_and_is_consistent():
    truth, odo, z, R, cfg = _simulate(0)
    res = sq.run_filter(z, R, odo, z[0], R[0], cfg)
    burn = 20
    e_single = np.abs(sq.errors_in_camera_frame(z, truth).as_array())[burn:]
    e_fused = np.abs(sq.errors_in_camera_frame(res.x, truth).as_array())[burn:]
    med_s = Pose.from_array(np.median(e_single, 0))
    med_f = Pose.from_array(np.median(e_fused, 0))
    # the single-frame medians are the simulated ones (0.674 σ) and fusion beats them clearly
    np.testing.assert_allclose(med_s.as_array(), 0.674 * SIGMA.as_array(), rtol=0.25)
    assert med_f.lon_m < 0.35 * med_s.lon_m, (med_f, med_s)  # longitudinal
    assert med_f.lat_m < 0.8 * med_s.lat_m, (med_f, med_s)  # lateral
    assert med_f.heading_deg < 0.6 * med_s.heading_deg, (med_f, med_s)
    assert res.accepted.mean() > 0.97
    # the filter's covariance is consistent with its errors (NEES inside the 95 % ellipsoid)
    err = res.x[burn:] - truth[burn:]
    err[:, 2] = sq.wrap_angle(err[:, 2])
    d2 = np.einsum("fi,fi->f", err, np.linalg.solve(res.P[burn:], err[..., None])[..., 0])
    assert 0.85 <= np.mean(d2 <= 7.815) <= 1.0


def test_kalman_gate_rejects_outliers_and_wrong_signs_fail():
    truth, odo, z, R, cfg = _simulate(1)
    z_bad = z.copy()
    z_bad[50:60, :2] += 40.0  # gross failures (a wrong local minimum)
    res = sq.run_filter(z_bad, R, odo, z[0], R[0], cfg)
    assert not res.accepted[50:60].any() and res.accepted[60:].mean() > 0.95
    assert np.median(_position_abs(sq.errors_in_camera_frame(res.x, truth))[50:60]) < 1.0
    # negative check: odometry with the lateral/yaw signs flipped is much worse
    flipped = sq.Odometry(odo.t_s, odo.v_forward_mps, -odo.v_left_mps, -odo.yaw_rate_radps)
    ok = sq.run_filter(z, R, odo, z[0], R[0], cfg)
    bad = sq.run_filter(z, R, flipped, z[0], R[0], cfg)
    err_ok = np.median(_position_abs(sq.errors_in_camera_frame(ok.x, truth))[20:])
    err_bad = np.median(_position_abs(sq.errors_in_camera_frame(bad.x, truth))[20:])
    assert err_bad > 1.5 * err_ok


def test_reinit_recovers_from_a_wrong_start_and_is_off_by_default():
    truth, odo, z, R, cfg = _simulate(2, n=60)
    z_bad = z.copy()
    z_bad[0, :2] += 30.0  # the first frame in a wrong minimum, and the filter started there
    locked = sq.run_filter(z_bad, R, odo, z_bad[0], R[0], cfg)
    assert locked.accepted[1:].mean() < 0.2 and not locked.reinit.any()
    err_locked = np.median(_position_abs(sq.errors_in_camera_frame(locked.x, truth))[10:])
    cfg3 = sq.KalmanConfig(
        sigma_velocity_mps=0.1, sigma_yaw_rate_radps=math.radians(0.5), reinit_after=3
    )
    res = sq.run_filter(z_bad, R, odo, z_bad[0], R[0], cfg3)
    assert res.reinit[3] and res.reinit.sum() == 1 and not res.accepted[1:4].any()
    assert res.accepted[4:].mean() > 0.9
    err = np.median(_position_abs(sq.errors_in_camera_frame(res.x, truth))[10:])
    assert err < 1.0 and err_locked > 10.0, (err, err_locked)
    with pytest.raises(ValueError, match="reinit_after"):
        sq.KalmanConfig(reinit_after=0)


def test_filter_input_errors():
    odo = sq.Odometry(np.arange(3.0), np.ones(3), np.zeros(3), np.zeros(3))
    with pytest.raises(ValueError, match="need z"):
        sq.run_filter(np.zeros((2, 3)), np.zeros((2, 3, 3)), odo, np.zeros(3), np.eye(3))
    with pytest.raises(ValueError, match="sigma_velocity"):
        sq.KalmanConfig(sigma_velocity_mps=-1)
    # a NaN measurement is skipped, not fused
    z = np.zeros((3, 3))
    z[1] = np.nan
    res = sq.run_filter(z, np.broadcast_to(np.eye(3), (3, 3, 3)), odo, np.zeros(3), np.eye(3))
    assert not res.accepted[1] and np.all(np.isfinite(res.x))


# ----------------------------------------------------------------------------------------------
# python -m experiments.sequence, end to end on a tiny synthetic drive


@pytest.fixture(scope="module")
def tiny_world(tmp_path_factory):
    from hiacc_jax.data.synthetic import write_dataset
    from hiacc_jax.data.synthetic.town import TownConfig

    root = tmp_path_factory.mktemp("world")
    write_dataset(
        root,
        frames=12,
        frames_per_drive=6,
        ground_scale=0.25,
        split_fractions=(0.17, 0.5, 0.33),
        town=TownConfig(side_m=120.0, margin_m=55.0),
        objects=False,
        photometric=False,
    )
    return root


def test_localize_and_fuse_takes_the_estimates_it_would_compute(tiny_world):
    """The closed-loop calibration pass reuses the first model's estimates of the calibration
    list (``estimates=``): the fused drives are those of localizing again."""
    from experiments import sequence as exp
    from hiacc_jax import inference as inf
    from hiacc_jax import sequence as sq

    args = exp.parse_args(["--raw-rgb", "--data-root", str(tiny_world), "--sat-side", "128",
                           "--grd-hw", "64", "256", "--levels", "1", "2", "--n-iters", "4",
                           "--batch-size", "3"])  # fmt: skip
    loc, sizes, _, _ = exp.load_model(args)
    ds, inputs = sq.open_split(tiny_world, tiny_world / "test1_files.txt", loc, sizes)
    by_drive = sq.items_by_drive(ds)
    options, kcfg = inf.InferenceOptions(), sq.KalmanConfig()
    est = sq.localize_items(loc, inputs, list(range(len(inputs))), 3, options, False)
    kw = dict(batch_size=3, kappa=50.0, progress=False)
    a, ea = sq.localize_and_fuse(tiny_world, ds, inputs, by_drive, loc, kcfg, options, **kw)
    b, eb = sq.localize_and_fuse(tiny_world, ds, inputs, by_drive, loc, kcfg, options, **kw,
                                 estimates=est)  # fmt: skip
    for k in ea:
        np.testing.assert_array_equal(ea[k], eb[k])
    np.testing.assert_array_equal(a[0].fused, b[0].fused)
    np.testing.assert_array_equal(a[0].fused_P, b[0].fused_P)
    with pytest.raises(ValueError, match="estimates of \\[5\\] items for 6 inputs"):
        sq.localize_and_fuse(tiny_world, ds, inputs, by_drive, loc, kcfg, options, **kw,
                             estimates={k: v[:5] for k, v in est.items()})  # fmt: skip


def test_experiment_end_to_end_on_a_tiny_drive(tiny_world, tmp_path, monkeypatch):
    import json

    from experiments import sequence as exp
    from hiacc_jax.data.kitti_layout import read_png_rgb, read_split_file

    out = tmp_path / "out"
    # the raw-RGB LM config and batch of tests/test_inference.py's scene: in one pytest process
    # the compiled function is shared (run alone, this test compiles it: ~10 s more)
    argv = ["--raw-rgb", "--data-root", str(tiny_world), "--sat-side", "128", "--grd-hw", "64",
            "256", "--levels", "1", "2", "--n-iters", "4", "--batch-size", "3",
            "--covariance-scale", "100", "--out", str(out), "--quiet"]  # fmt: skip
    r = exp.run(argv)
    entries = read_split_file(tiny_world / "test1_files.txt", with_offsets=True)
    assert len(entries) == 6 and len(r["drives"]) == 1 and r["synthetic"] is True
    d = r["drives"][0]
    assert d.frames == [e.rel_path.split("/")[2][:-4] for e in entries]
    # the prior's error is the label, through the oxts files, the world frame and back
    lab = np.abs(np.array([e.offsets for e in entries]) * [20.0, 20.0, 10.0])
    init = r["summaries"]["init (tile centre)"]
    assert init["n"] == 6
    # the offsets are normalised ξ in POSE_ORDER: column 0 longitudinal, column 1 lateral
    assert init["median_lat_m"] == pytest.approx(np.median(lab[:, 1]), abs=0.02)
    assert init["median_lon_m"] == pytest.approx(np.median(lab[:, 0]), abs=0.02)
    assert init["median_heading_deg"] == pytest.approx(np.median(lab[:, 2]), abs=0.01)
    # between frames whose measurement was gated out the fused track moves with the odometry:
    # the displacement in its own heading frame is the true one in the camera's (exact oxts)
    coast = [k for k in range(1, 6) if d.usable[k] and not d.accepted[k] and not d.reinit[k]]
    assert coast, (d.accepted, d.reinit)
    for k in coast:
        body_f = sq.rot2(d.fused[k - 1, 2]).T @ (d.fused[k, :2] - d.fused[k - 1, :2])
        body_t = sq.rot2(d.truth[k - 1, 2]).T @ (d.truth[k, :2] - d.truth[k - 1, :2])
        assert np.linalg.norm(body_t) > 0.3  # the vehicle moves
        np.testing.assert_allclose(body_f, body_t, atol=0.01)
        turn_f, turn_t = (sq.wrap_angle(x[k, 2] - x[k - 1, 2]) for x in (d.fused, d.truth))
        assert turn_f == pytest.approx(turn_t, abs=1e-3)
    # files: the record, the report and the figure
    rec = json.loads((out / "sequence_results.json").read_text())
    assert rec["summaries"]["sequence-fused"] == pytest.approx(r["summaries"]["sequence-fused"])
    assert rec["coverage"]["kappa"] == 100.0 and rec["command"][3:] == argv
    fig = read_png_rgb(r["figures"][0], "figure")
    assert fig.shape[0] > 300 and fig.shape[1] > 300 and fig.std() > 10
    assert "sequence-fused" in (out / "sequence_report.txt").read_text()
    # a refused run (here without --out, from an empty working directory) writes nothing
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit, match="not in"):
        exp.run(argv[:-3] + ["--drive", "2000_01_01_drive_9999_sync", "--quiet"])
    assert not (tmp_path / "runs").exists()
    with pytest.raises(SystemExit, match="does not exist"):
        exp.run(argv + ["--split", "nope"])


def test_results_json_is_strict(tmp_path):
    # a frame without a measurement carries NaN; the record says null (strict JSON, which
    # json.dumps's default would not be: a bare NaN token), numpy values as plain numbers
    import json
    import time

    from experiments import sequence as exp

    def refuse(token):
        raise AssertionError(f"non-strict JSON token {token}")

    record = {"d2": [1.5, float("nan"), np.float32(2.5)], "x": np.arange(3.0), "inf": math.inf,
              "flag": np.bool_(True)}  # fmt: skip
    exp._write_results(tmp_path, "tracking", ["a line"], record, ["--quiet"], "model", tmp_path,
                       False, "test2", time.perf_counter())  # fmt: skip
    text = (tmp_path / "tracking_results.json").read_text()
    rec = json.loads(text, parse_constant=refuse)
    assert rec["d2"] == [1.5, None, 2.5] and rec["x"] == [0.0, 1.0, 2.0]
    assert rec["inf"] is None and rec["flag"] is True and rec["split"] == "test2"
    assert (tmp_path / "tracking_report.txt").read_text() == "a line\n"
    assert not list(tmp_path.glob("*.tmp*"))


def test_error_correlation_time_of_independent_and_ar1_errors():
    from hiacc_jax.sequence.drive import error_correlation_time, error_correlation_times

    rng = np.random.default_rng(0)
    n, phi = 6000, 0.8
    white = rng.normal(size=(n, 3))
    ar = np.zeros((n, 3))
    for i in range(1, n):
        ar[i] = phi * ar[i - 1] + white[i]
    cov = np.broadcast_to(np.eye(3) * 4.0, (n, 3, 3))  # a common σ does not change τ
    one_drive = np.zeros(n, int)
    assert error_correlation_time(white, cov, one_drive) == pytest.approx(1.0, abs=0.1)
    # AR(1): τ = (1 + φ) / (1 − φ) = 9
    assert error_correlation_time(ar, cov, one_drive) == pytest.approx(9.0, rel=0.15)
    # pairs across drives do not count: many 2-frame drives see no lag beyond 1
    short = np.repeat(np.arange(n // 2), 2)
    assert error_correlation_time(ar, cov, short) == pytest.approx(1 + 2 * phi, rel=0.1)
    # only the active DoFs count: the correlated one inactive
    mixed = np.concatenate([white[:, :2], ar[:, 2:]], 1)
    assert error_correlation_time(mixed, cov, one_drive, (True, True, False)) < 1.2
    # per DoF: the AR(1) DoF alone is correlated; an inactive DoF is NaN
    taus = error_correlation_times(mixed, cov, one_drive)
    assert taus[:2] == pytest.approx([1.0, 1.0], abs=0.1)
    assert taus[2] == pytest.approx(9.0, rel=0.15)
    assert error_correlation_time(mixed, cov, one_drive) == taus[2]
    assert np.isnan(error_correlation_times(mixed, cov, one_drive, (True, True, False))[2])
    assert math.isnan(error_correlation_time(mixed, cov, one_drive, (False, False, False)))


def test_calibrate_root_reads_the_calibration_list_from_another_world(tiny_world, tmp_path):
    """``--calibrate-root``: the ``--calibrate-on`` list's frames come from that root (here a
    copy of the world whose test1 satellite tiles the data root no longer has)."""
    import shutil

    from experiments import sequence as exp

    cal_root = tmp_path / "cal_world"
    shutil.copytree(tiny_world, cal_root)
    data_root = tmp_path / "data_world"
    shutil.copytree(tiny_world, data_root)
    test1 = [line.split()[0] for line in (data_root / "test1_files.txt").read_text().split("\n")
             if line.strip()]  # fmt: skip
    gone = sorted(p for p in data_root.rglob("*.png") if any(
        str(p.relative_to(data_root)).endswith(rel) or rel in str(p) for rel in test1))
    assert gone
    for p in gone:
        p.unlink()
    # the κ fit needs >= 20 frames: the calibration list is test1's 6 lines four times
    cal_list = cal_root / "cal_files.txt"
    cal_list.write_text((cal_root / "test1_files.txt").read_text() * 4)
    base = ["--raw-rgb", "--sat-side", "128", "--grd-hw", "64", "256", "--levels", "1", "2",
            "--n-iters", "4", "--batch-size", "3", "--split", "test2", "--quiet"]  # fmt: skip
    argv = [*base, "--data-root", str(data_root), "--calibrate-on", str(cal_list),
            "--out", str(tmp_path / "out")]  # fmt: skip
    from hiacc_jax.data.errors import MissingFileError

    with pytest.raises(MissingFileError, match=f"{data_root}.*does not exist"):  # the data root's
        exp.run(argv)
    r = exp.run([*argv, "--calibrate-root", str(cal_root)])
    assert r["calibration"]["split"] == str(cal_list)
    assert r["calibration"]["n"] == 24 and len(r["drives"]) == 1
    with pytest.raises(SystemExit, match="--calibrate-root is for --calibrate-on"):
        exp.run([*base, "--data-root", str(data_root), "--calibrate-root", str(cal_root)])
    with pytest.raises(SystemExit, match="no such directory"):
        exp.run([*argv, "--calibrate-root", str(tmp_path / "nope")])
