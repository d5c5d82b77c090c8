"""Closed-loop tracking (issue 14): the tile cut around a predicted pose, the search region, the
gate, the lost track and the loop itself on a textured-plane drive with raw RGB features."""

from __future__ import annotations

import dataclasses
import json
import math
import types
from pathlib import Path

import numpy as np
import pytest

from hiacc_jax import constants
from hiacc_jax.data.kitti import align_satellite
from hiacc_jax.data.satellite_tiles import (
    MERCATOR_TO_GROUND_AT_BENCHMARK,
    Georef,
    Orthophoto,
    cut_tile,
    frame_tile_orthophoto,
)
from hiacc_jax.mercator import latlon_to_mercator_m
from hiacc_jax.pose import Pose, PoseScale
from hiacc_jax.sequence import kalman as kf
from hiacc_jax.sequence import tracking as tr

ORIGIN = (49.015, 8.43)
MPP = constants.KITTI_SAT_METERS_PER_PIXEL
K_M = MERCATOR_TO_GROUND_AT_BENCHMARK


def _ortho(image_u8) -> Orthophoto:
    """A north-up orthophoto of ``image_u8`` (n, n, 3) centred on the world origin (E = N = 0), at
    the benchmark's ground resolution."""
    n = image_u8.shape[0]
    x0, y0 = latlon_to_mercator_m(*ORIGIN)
    px = MPP / K_M
    half = (n - 1) / 2
    return Orthophoto(image_u8, Georef(float(x0) - half * px, float(y0) + half * px, px, px))


def _dot_image(n, dots_en):
    img = np.zeros((n, n, 3), np.uint8)
    half = (n - 1) / 2
    rr, cc = np.mgrid[0:n, 0:n]
    for ch, (e, nn) in enumerate(dots_en):
        r, c = half - nn / MPP, half + e / MPP
        blob = 250 * np.exp(-((rr - r) ** 2 + (cc - c) ** 2) / (2 * 2.0**2))
        img[..., ch] = np.maximum(img[..., ch], blob.astype(np.uint8))
    return img


def _centroid(img2d):
    w = np.clip(img2d - 0.05, 0, None)
    rr, cc = np.mgrid[0 : img2d.shape[0], 0 : img2d.shape[1]]
    return np.array([(cc * w).sum() / w.sum(), (rr * w).sum() / w.sum()])  # (u, v)


@pytest.mark.parametrize(
    ("yaw_deg", "label"),
    [(0.0, (0.3, -0.2, 0.4)), (37.0, (-0.45, 0.15, -0.7)), (200.0, (0.1, 0.5, 0.0))],
)
def test_tile_cut_at_the_prior_is_the_readers_aligned_tile(yaw_deg, label):
    """Dot test: three dots (one per colour) on a map; the reader's aligned tile (north-up tile at
    the GPS fix, aligned by the labels) and the tracker's cut at the prior the labels define show
    each dot at the same pixel. Asymmetric offsets, several headings."""
    dots = [(14.0, -6.0), (-9.0, 17.0), (21.0, 12.0)]
    ortho = _ortho(_dot_image(1200, dots))
    gps = np.array([3.0, -2.0])
    yaw = math.radians(yaw_deg)
    x, y = latlon_to_mercator_m(*ORIGIN)
    north_up = cut_tile(ortho, float(x) + gps[0] / K_M, float(y) + gps[1] / K_M)
    reader = align_satellite(north_up, yaw, label)  # (512, 512, 3), camera at the centre
    cam = gps + kf.rot2(yaw) @ np.asarray(kf.CAMERA_FROM_IMU_FL_M)
    lab = Pose.from_normalized(np.asarray(label), PoseScale(20.0, 20.0, 10.0))
    prior = kf.tile_prior_from_truth(np.array([*cam, yaw]), lab)
    cut, valid = tr.TileCutter(ortho, ORIGIN, 512).cut(prior)
    assert valid == 1.0
    for ch in range(3):
        np.testing.assert_allclose(_centroid(cut[..., ch]), _centroid(reader[..., ch]), atol=0.15)


def test_frame_tile_orthophoto_round_trip():
    """A north-up tile taken as a map and cut again at its own centre, heading east, is itself."""
    rng = np.random.default_rng(0)
    tile = rng.integers(0, 255, (512, 512, 3)).astype(np.uint8)
    m = frame_tile_orthophoto(tile, *ORIGIN)
    cut, valid = tr.TileCutter(m, ORIGIN, 512).cut(np.zeros(3))
    # (the outermost pixels sit on the map's edge: float rounding may put them just outside)
    np.testing.assert_allclose(cut[1:-1, 1:-1] * 255, tile[1:-1, 1:-1], atol=2e-3)
    assert valid > 0.99
    # heading north (+90°): +u points north, so the cut is the tile turned clockwise by 90°
    cut_n, _ = tr.TileCutter(m, ORIGIN, 512).cut(np.array([0.0, 0.0, math.pi / 2]))
    np.testing.assert_allclose(cut_n[1:-1, 1:-1] * 255, np.rot90(tile, k=-1)[1:-1, 1:-1], atol=2e-3)


def test_search_ranges_follow_the_covariance_in_the_tile_frame():
    cfg = tr.TrackerConfig(shift_levels_m=(2.5, 5.0, 10.0, 20.0), rotation_levels_deg=(2.5, 10.0))
    trained = PoseScale(20.0, 20.0, 10.0)
    # uncertain along north (σ 2 m), sure east (σ 0.3 m), heading σ 0.5°
    P = np.diag([0.3**2, 2.0**2, math.radians(0.5) ** 2])
    # heading north: north is longitudinal; 3σ: lon 6 m -> 10, lat 0.9 m -> 2.5, 1.5° -> 2.5
    assert tr.search_ranges(P, math.pi / 2, trained, cfg) == PoseScale(10.0, 2.5, 2.5)
    # heading east: north is lateral
    assert tr.search_ranges(P, 0.0, trained, cfg) == PoseScale(2.5, 10.0, 2.5)
    # clipped to what the model was trained for
    big = np.diag([30.0**2, 30.0**2, 1.0])
    assert tr.search_ranges(big, 0.3, PoseScale(5.0, 5.0, 3.0), cfg) == PoseScale(5.0, 5.0, 3.0)
    S = tr.covariance_in_tile_frame(P, math.pi / 2)
    np.testing.assert_allclose(np.diag(S), [4.0, 0.09, 0.25], rtol=1e-9)


def test_lost_track_rule():
    cfg = tr.TrackerConfig(lost_after=3, lost_sigma_m=5.0)
    small, big = np.eye(3) * 0.1, np.diag([36.0, 1.0, 0.01])
    assert not tr.is_lost(2, small, cfg) and tr.is_lost(3, small, cfg) and tr.is_lost(0, big, cfg)
    with pytest.raises(ValueError, match="lost_after"):
        tr.TrackerConfig(lost_after=0)
    with pytest.raises(ValueError, match="shift_levels_m"):
        tr.TrackerConfig(shift_levels_m=(5.0, 2.0))


def test_measurement_flags():
    from types import SimpleNamespace

    def res(**kw):
        base = dict(degenerate=[False], left_map=[False], left_region=[False],
                    refined_ambiguity=[np.nan], pose=Pose(*np.zeros((3, 1))),
                    covariance=np.eye(3)[None])  # fmt: skip
        base.update(kw)
        return SimpleNamespace(**base)

    assert tr.measurement_flags(res()) == []
    assert tr.measurement_flags(res(left_region=[True])) == ["left_region"]
    assert tr.measurement_flags(res(refined_ambiguity=[0.95]), 0, 0.8) == ["ambiguous"]
    assert tr.measurement_flags(res(refined_ambiguity=[0.5]), 0, 0.8) == []
    nan_cov = np.full((1, 3, 3), np.nan)
    assert tr.measurement_flags(res(degenerate=[True], covariance=nan_cov)) == ["degenerate"]
    assert tr.measurement_flags(res(covariance=nan_cov)) == ["non_finite"]


# ----------------------------------------------------------------------------------------------
# The loop on a textured plane, raw RGB


SAT_SIDE, GRD_HW = 256, (64, 256)


@pytest.fixture(scope="module")
def plane_drive():
    """A 30-frame drive over a textured plane: a gentle left curve at 8 m/s, the ground views
    rendered from the aligned tile at each true pose; odometry with a 4 % speed error and a
    2 deg/s yaw-rate bias (dead reckoning drifts)."""
    from hiacc_jax import project_sat_to_grd
    from tests.lm_scenes import texture
    from tests.search_scenes import kitti_K

    tex = texture(1400, seed=3)
    img = np.clip(np.rint((0.5 + 0.22 * tex) * 255), 0, 255).astype(np.uint8)
    ortho = _ortho(img)
    cutter = tr.TileCutter(ortho, ORIGIN, SAT_SIDE)
    n, dt, v, w = 30, 0.1, 8.0, math.radians(6.0)
    t = np.arange(n) * dt
    psi = 0.4 + w * t
    pos = np.stack([(np.sin(psi) - np.sin(0.4)) * v / w, -(np.cos(psi) - np.cos(0.4)) * v / w], 1)
    truth = np.concatenate([pos - 15.0, psi[:, None]], 1)
    K = kitti_K(GRD_HW)
    mpp = constants.KITTI_SAT_EXTENT_M / SAT_SIDE
    grds = []
    for x in truth:
        sat, _ = cutter.cut(x)
        g, _ = project_sat_to_grd(sat, K, GRD_HW, (0.0, 0.0, 0.0), meters_per_pixel=mpp)
        grds.append(np.clip(np.asarray(g), 0, 1).astype(np.float32))
    odo_true = kf.Odometry(t, np.full(n, v), np.zeros(n), np.full(n, w))
    odo = kf.Odometry(t, np.full(n, v * 1.04), np.zeros(n), np.full(n, w + math.radians(2.0)))
    return cutter, truth, grds, K, odo_true, odo


def _loc():
    from hiacc_jax.config import LMConfig
    from hiacc_jax.inference import Localizer

    return Localizer.raw_rgb(LMConfig())


CFG = tr.TrackerConfig(shift_levels_m=(5.0, 20.0), rotation_levels_deg=(5.0, 10.0), lost_after=3)


START = np.array([6.0, -4.0, math.radians(3.0)])  # the coarse start of _run: 7 m / 3° off


def _run(plane_drive, measure=None, cfg=CFG, start_offset=START, **kw):
    """The tracker on the plane drive from ``truth[0] + start_offset``; ``kw`` go to
    :func:`tracking.track`. Returns (result, position error per frame, errors)."""
    cutter, truth, grds, K, _, odo = plane_drive
    x0 = truth[0] + np.asarray(start_offset)
    P0 = np.diag([8.0**2, 8.0**2, math.radians(5.0) ** 2])
    kcfg = kf.KalmanConfig(sigma_velocity_mps=0.4, sigma_yaw_rate_radps=math.radians(2.5))
    res = tr.track(_loc(), lambda k: (grds[k], K), cutter, odo, x0, P0, kcfg, cfg,
                   measure=measure, **kw)  # fmt: skip
    err = kf.errors_in_camera_frame(res.x, truth)
    return res, np.hypot(err.lon_m, err.lat_m), err


def test_closed_loop_follows_the_truth_with_noisy_odometry(plane_drive):
    cutter, truth, _, _, _, odo = plane_drive
    res, dist, err = _run(plane_drive)
    dead = kf.dead_reckoning(odo, truth[0])
    drift = kf.errors_in_camera_frame(dead, truth)
    assert np.hypot(drift.lon_m[-1], drift.lat_m[-1]) > 1.0  # odometry alone drifts
    # frames 0 and 1 search densely; their fixes agree, so the track starts at frame 1
    assert res.dense[:2].all() and res.dense.sum() == 2
    assert not res.reinit[0] and "unconfirmed" in res.flags[0] and res.reinit[1]
    assert dist[1:].max() <= 0.3, dist.round(2)
    assert np.abs(err.heading_deg[1:]).max() < 1.0
    assert res.accepted[1:].mean() > 0.9
    # the tracking frames ran a region smaller than the model's (5 m levels)
    assert np.all(res.ranges[2:, :2] == 5.0)


def test_a_wrong_measurement_is_gated(plane_drive):
    def shift(k, r, mode):
        if k != 15:
            return r
        p = r.pose
        return dataclasses.replace(r, pose=Pose(p.lon_m, p.lat_m + 4.0, p.heading_deg))

    res, dist, _ = _run(plane_drive, shift)
    assert not res.accepted[15] and "gated" in res.flags[15] and res.d2[15] > kf.CHI2_3_999
    assert dist[1:].max() <= 0.3 and res.dense.sum() == 2


def test_a_fix_at_the_region_border_is_skipped(plane_drive):
    """``border_fraction``: a tracking fix moved to 95 % of its region laterally (frame 15) is
    flagged ``at_border`` and skipped, so the covariance grows; the exact fixes are not."""
    base, _, _ = _run(plane_drive)  # the regions the tracker chooses, frame by frame

    def to_border(k, r, mode):
        if k != 15:
            return r
        p = r.pose
        lat = np.full_like(np.asarray(p.lat_m), 0.95 * base.ranges[15][1])
        return dataclasses.replace(r, pose=Pose(p.lon_m, lat, p.heading_deg))

    cfg = dataclasses.replace(CFG, border_fraction=0.9)
    res, dist, _ = _run(plane_drive, to_border, cfg=cfg)
    assert np.all(res.ranges[:16] == base.ranges[:16])  # same regions up to the forced fix
    assert res.flags[15] == ["at_border"] and not res.accepted[15] and np.isnan(res.d2[15])
    assert res.P[15][1, 1] > res.P[14][1, 1] and res.P[15][0, 0] > res.P[14][0, 0]
    assert not any("at_border" in f for i, f in enumerate(res.flags) if i != 15)
    assert res.accepted[2:].sum() == len(res.accepted) - 3
    assert dist[1:].max() <= 0.3, dist.round(2)
    # the dense frames keep their fixes whatever the rule (the region is the model's)
    assert res.reinit[1] and res.dense.sum() == 2
    with pytest.raises(ValueError, match="border_fraction must be in"):
        tr.TrackerConfig(border_fraction=1.5)


def test_a_region_capped_covariance_lets_right_fixes_pull_the_filter_back(plane_drive):
    """``region_sigma_cap``: with a tracking κ so large that the exact fixes barely count, the
    filter drifts with the odometry (1.3 m by the end); capping each fix's σ at its region's
    uniform σ (2.9 m at ±5 m) makes the same fixes count, and a tighter cap more so."""
    cfg = dataclasses.replace(CFG, track_kappa=1e6)
    loose, dist_loose, _ = _run(plane_drive, cfg=cfg)
    capped, dist_capped, _ = _run(plane_drive, cfg=dataclasses.replace(cfg, region_sigma_cap=1.0))
    tight, dist_tight, _ = _run(plane_drive, cfg=dataclasses.replace(cfg, region_sigma_cap=0.1))
    assert np.all(loose.ranges == capped.ranges) and capped.dense.sum() == 2
    assert dist_loose[-1] > 1.0, dist_loose.round(2)
    assert dist_capped[-1] < 0.75 * dist_loose[-1], (dist_loose.round(2), dist_capped.round(2))
    assert dist_tight[1:].max() <= 0.3, dist_tight.round(2)
    assert capped.P[20][0, 0] < loose.P[20][0, 0] and capped.P[20][1, 1] < loose.P[20][1, 1]
    # a capped fix's σ per DoF in the tile frame is at most its region's half-size / √3
    k = 20
    S = tr.covariance_in_tile_frame(capped.R[k], capped.x_pred[k][2])
    bound = np.asarray(capped.ranges[k]) / math.sqrt(3)
    assert np.all(np.sqrt(np.diag(S))[:2] <= bound[:2] * 1.05), (np.sqrt(np.diag(S)), bound)


def test_odometry_error_states_learn_the_odometrys_scale_and_bias(plane_drive):
    """``odometry_error_sigma``: the plane drive's odometry runs 4 % fast with a 2 deg/s
    yaw-rate bias. With fixes weak enough (κ = 1000) that the filter settles 0.6 m behind the
    truth, as far as their pull balances the drift, two states for the odometry's scale and
    bias learn both from the same fixes and take the lag away."""
    cutter, truth, _, _, _, odo = plane_drive
    c_true, d_true = tr.odometry_correction_from_truth(truth, odo)
    assert c_true == pytest.approx(1 / 1.04 - 1, abs=1e-3) and d_true == pytest.approx(-2.0, 1e-6)
    cfg = dataclasses.replace(CFG, track_kappa=1e3)
    base, dist_base, _ = _run(plane_drive, cfg=cfg)
    assert np.all(np.isnan(base.odometry_correction))
    cfg_odo = dataclasses.replace(cfg, odometry_error_sigma=(0.05, 3.0),
                                  odometry_error_frames=(1e4, 1e4))  # fmt: skip
    res, dist, _ = _run(plane_drive, cfg=cfg_odo)
    assert np.all(base.dense == res.dense) and res.dense.sum() == 2
    assert dist_base[-5:].min() > 0.4, dist_base.round(2)
    assert dist[-5:].max() < 0.5 * dist_base[-5:].min(), (dist_base.round(2), dist.round(2))
    c, d = res.odometry_correction[-1]
    assert c == pytest.approx(c_true, abs=0.012) and d == pytest.approx(d_true, abs=0.6)
    # before the track starts (frame 0: lost, dead reckoning) the states keep their prior
    assert np.all(res.odometry_correction[0] == 0.0)


def test_odometry_error_states_predict_with_the_motions_jacobian():
    """One prediction with the odometry states: the pose moves with the corrected odometry,
    the pose block grows as without the states (zero corrections), and the pose–state
    cross-covariances are the motion's derivatives (finite differences) times the states'
    variances; a reset keeps the states' estimates and drops their correlation with the pose."""
    kcfg = kf.KalmanConfig()
    x0, P0 = np.array([1.0, 2.0, 0.3]), np.diag([0.5, 0.4, 0.01])
    cfg = dataclasses.replace(CFG, odometry_error_sigma=(0.02, 0.5),
                              odometry_error_frames=(100.0, 200.0))  # fmt: skip
    f = tr._TrackFilter(x0, P0, cfg)
    vf, vl, w, dt = 8.0, 0.3, 0.1, 0.1
    f.predict(vf, vl, w, dt, kcfg)
    x_ref, P_ref = kf.predict(x0, P0, vf, vl, w, dt, kcfg)
    eps, var = 1e-6, np.array([0.02, math.radians(0.5)]) ** 2

    def moved(c, d):
        return kf.motion_model(x0, vf * (1 + c), vl * (1 + c), w + d, dt, kcfg)[0]

    J = np.stack([(moved(eps, 0) - moved(-eps, 0)) / (2 * eps),
                  (moved(0, eps) - moved(0, -eps)) / (2 * eps)], 1)  # fmt: skip
    phi = np.exp(-1.0 / np.array([100.0, 200.0]))
    assert np.allclose(f.x, x_ref, atol=1e-12)
    # the pose block: as without the states, plus the states' uncertainty through the motion
    assert np.allclose(f.P, P_ref + J @ np.diag(var) @ J.T, rtol=1e-6, atol=1e-12)
    assert np.allclose(f.S[:3, 3:], J * var * phi, rtol=1e-6, atol=1e-12)
    # a state's estimate moves the prediction
    f.s[3:] = [0.01, math.radians(1.0)]
    assert np.allclose(f.odometry_correction, [0.01, 1.0])
    x_before = f.x
    f.predict(vf, vl, w, dt, kcfg)
    c_, d_ = 0.01 * phi[0], math.radians(1.0) * phi[1]
    assert np.allclose(f.x, kf.motion_model(x_before, vf * (1 + 0.01), vl * (1 + 0.01),
                                            w + math.radians(1.0), dt, kcfg)[0])  # fmt: skip
    assert np.allclose(f.s[3:], [c_, d_])
    f.reset(np.zeros(3), np.eye(3))
    assert np.allclose(f.s[3:], [c_, d_]) and np.all(f.S[:3, 3:] == 0) and np.all(f.x == 0)
    # with the fix-bias model too: pose, fix bias (3), then the odometry states (2)
    both = dataclasses.replace(cfg, track_bias_sigma=(1.0, 1.0, 1.0),
                               track_bias_frames=(50.0, 50.0, 50.0))  # fmt: skip
    g = tr._TrackFilter(x0, P0, both)
    g.predict(vf, vl, w, dt, kcfg)
    assert g.S.shape == (8, 8) and np.allclose(g.S[:3, 6:], J * var * phi, rtol=1e-6)
    assert np.allclose(g.S[:3, 3:6], 0) and np.all(g.bias == 0)
    d2, ok = g.update(g.x + [0.5, 0.0, 0.0], np.eye(3) * 0.1, kcfg, np.eye(3))
    assert ok and np.any(g.bias != 0) and np.any(g.odometry_correction != 0)


def test_odometry_error_settings_are_checked():
    with pytest.raises(ValueError, match="go together"):
        tr.TrackerConfig(odometry_error_sigma=(0.02, 0.2))
    with pytest.raises(ValueError, match="odometry_error_sigma must be two finite values >= 0"):
        tr.TrackerConfig(odometry_error_sigma=(0.02, 0.2, 1.0), odometry_error_frames=(1, 1))
    with pytest.raises(ValueError, match="odometry_error_frames must be two finite values > 0"):
        tr.TrackerConfig(odometry_error_sigma=(0.02, 0.2), odometry_error_frames=(0.0, 1.0))
    with pytest.raises(ValueError, match="odometry_error_sigma"):
        tr.TrackerConfig(odometry_error_sigma=(-0.1, 0.2), odometry_error_frames=(1.0, 1.0))
    c = tr.TrackerConfig(odometry_error_sigma=[0.02, 0.2], odometry_error_frames=[3000, 3000])
    assert c.odometry_error_sigma == (0.02, 0.2) and c.odometry_error_frames == (3000.0, 3000.0)
    with pytest.raises(ValueError, match="truth must be"):
        tr.odometry_correction_from_truth(np.zeros((3, 3)), kf.Odometry(
            np.arange(4.0), np.ones(4), np.zeros(4), np.zeros(4)))  # fmt: skip
    # a standing vehicle: no scale to fit (NaN), the yaw-rate correction still defined
    still = kf.Odometry(np.arange(4.0) * 0.1, np.zeros(4), np.zeros(4), np.full(4, 0.01))
    c, d = tr.odometry_correction_from_truth(np.zeros((4, 3)), still)
    assert math.isnan(c) and d == pytest.approx(-math.degrees(0.01))


def test_region_bounded_covariance_caps_each_dof_and_keeps_the_correlations():
    from hiacc_jax.pose import PoseScale

    C = np.array([[100.0, 6.0, 0.5], [6.0, 1.0, 0.1], [0.5, 0.1, 9.0]])
    ranges = PoseScale(5.0, 2.5, 2.5)
    S = tr.region_bounded_covariance(C, ranges, 1.0)
    # lon (10 m) and heading (3°) above their bounds 2.89 m / 1.44°; lat (1 m) below 1.44 m
    assert np.allclose(np.diag(S), [25.0 / 3, 1.0, 6.25 / 3])
    corr = lambda M: M / np.sqrt(np.outer(np.diag(M), np.diag(M)))  # noqa: E731
    assert np.allclose(corr(S), corr(C))
    assert np.allclose(np.diag(tr.region_bounded_covariance(C, ranges, 2.0)),
                       [100.0 / 3, 1.0, 25.0 / 3])  # fmt: skip
    assert np.array_equal(tr.region_bounded_covariance(C, ranges, None), C)
    for bad in (0.0, -1.0, float("nan"), "1"):
        with pytest.raises(ValueError, match="region_sigma_cap must be"):
            tr.TrackerConfig(region_sigma_cap=bad)


def test_at_region_border_is_the_larger_position_fraction():
    r = types.SimpleNamespace(pose=Pose(np.array([1.0, -4.6]), np.array([-4.4, 0.1]),
                                        np.array([9.0, 0.0])))  # fmt: skip
    ranges = PoseScale(5.0, 5.0, 2.5)
    assert not tr.at_region_border(r, ranges, 0.9, 0)  # 0.2 and 0.88 of 5 m; heading ignored
    assert tr.at_region_border(r, ranges, 0.9, 1)  # |−4.6| ≥ 4.5
    assert tr.at_region_border(r, ranges, 0.88, 0)
    assert not tr.at_region_border(r, ranges, None, 1)


def test_a_partial_response_of_the_fixes_is_undone(plane_drive):
    """Tracking fixes that move only half of the way to the truth (offset × 0.5, as a model
    that stays near where its LM starts): with ``track_response`` = 0.5 each fix is corrected to
    offset / 0.5 (covariance / 0.25) and the track follows the truth as with exact fixes."""
    alpha = np.array([0.5, 0.5, 0.5])
    seen = {}

    def shrink(k, r, mode):
        if mode != "track":
            return r
        p = Pose.from_array(np.asarray(r.pose.as_array()) * alpha)
        seen[k] = np.asarray(p.as_array())[0]
        return dataclasses.replace(r, pose=p)

    cfg = dataclasses.replace(CFG, track_response=tuple(alpha))
    res, dist, _ = _run(plane_drive, shrink, cfg=cfg)
    ks = [k for k in seen if res.accepted[k]]
    assert len(ks) > 20
    for k in ks:
        got = kf.world_to_estimate(res.search_centre[k], res.z[k])
        assert np.asarray(got.as_array()) == pytest.approx(seen[k] / alpha, abs=1e-6)
    assert dist[2:].max() <= 0.3, dist.round(2)
    with pytest.raises(ValueError, match="track_response must be three values > 0"):
        tr.TrackerConfig(track_response=(0.5, 0.0, 1.0))


def test_the_closed_loop_with_fix_bias_states_follows_the_truth(plane_drive):
    # exact raw-RGB fixes and a slow, small bias model: the track as with the plain filter. (A
    # fast one, σ 0.5 m over 20 frames, lets the bias take the odometry's drift instead: the
    # track then drifted 0.7 m in 28 frames. The bias and the pose are told apart only by
    # their dynamics.)
    cfg = dataclasses.replace(CFG, track_bias_sigma=(0.2, 0.2, 0.2),
                              track_bias_frames=(200.0, 200.0, 200.0))  # fmt: skip
    res, dist, _ = _run(plane_drive, cfg=cfg)
    assert dist[2:].max() <= 0.3, dist.round(2)
    assert np.all(np.isfinite(res.bias)) and np.abs(res.bias).max() < 0.3
    assert res.accepted[2:].mean() > 0.9


def test_track_fix_response_is_the_slope_of_fix_on_true_offset():
    rng = np.random.default_rng(5)
    n = 3000
    centre = np.zeros((n, 3))
    centre[:, 0] = np.arange(n) * 1.0
    centre[:, 2] = 0.3
    d = rng.normal(size=(n, 3)) * np.array([0.8, 0.6, 0.5])  # truth's offset (lon, lat, deg)
    alpha = np.array([0.9, 0.2, 0.5])
    b = d * alpha + rng.normal(size=(n, 3)) * 0.3 + np.array([0.2, -0.1, 0.05])  # fix's offset
    truth = kf.estimate_to_world(centre, Pose.from_array(d))
    z = kf.estimate_to_world(centre, Pose.from_array(b))
    res = tr.TrackResult(*([None] * 13), on_track_model=np.ones(n, bool))
    res = dataclasses.replace(res, z=z, search_centre=centre)
    got = tr.track_fix_response([(res, truth)])
    assert got == pytest.approx(alpha, abs=0.03)  # the intercept (a bias) does not count
    assert tr.track_fix_response([(res, truth)], clip=(0.3, 2.0))[1] == 0.3
    few = dataclasses.replace(res, on_track_model=np.arange(n) < 10)
    assert np.isnan(tr.track_fix_response([(few, truth)])).all()


def test_a_lost_track_is_recovered_by_the_dense_search(plane_drive):
    def wrong(k, r, mode):  # frames 10..13 all 9 m off to the left: gated, then lost
        if mode != "track" or not 10 <= k <= 13:
            return r
        p = r.pose
        return dataclasses.replace(r, pose=Pose(p.lon_m, p.lat_m + 9.0, p.heading_deg))

    res, dist, _ = _run(plane_drive, wrong)
    assert not res.accepted[10:13].any()
    k_dense = np.flatnonzero(res.dense[1:]) + 1
    # lost after 3 misses: dense from frame 13; the second agreeing fix re-initialises
    assert list(k_dense) == [1, 13, 14], k_dense
    assert not res.reinit[13] and res.reinit[14]
    assert dist[14:].max() <= 0.3, dist.round(2)


def test_a_wrong_first_dense_fix_does_not_start_the_track(plane_drive):
    def wrong_first(k, r, mode):  # frame 0's dense fix 12 m off to the left
        if k != 0:
            return r
        p = r.pose
        return dataclasses.replace(r, pose=Pose(p.lon_m, p.lat_m + 12.0, p.heading_deg))

    res, dist, _ = _run(plane_drive, wrong_first)
    # frame 1's fix disagrees with frame 0's, frame 2's agrees with frame 1's: the track starts
    # at frame 2, on the truth
    assert list(np.flatnonzero(res.reinit)) == [2] and res.dense[:3].all()
    assert dist[2:].max() <= 0.3, dist.round(2)
    # trusting one fix (the rule before confirmation) starts the track 12 m off
    res1, dist1, _ = _run(plane_drive, wrong_first, dataclasses.replace(CFG, confirm_fixes=1))
    assert res1.reinit[0] and dist1[0] > 10.0, dist1.round(1)


def test_a_lost_track_searches_around_the_frames_coarse_prior(plane_drive):
    truth = plane_drive[1]
    start = np.array([30.0, -25.0, 0.0])  # the start 39 m off: out of the region's reach
    x0 = truth[0] + start
    offset = np.array([5.0, 4.0, math.radians(2.0)])  # each frame's own prior, 6.4 m off

    def run(coarse):
        res, dist, _ = _run(plane_drive, start_offset=start, coarse_prior=coarse)
        return res, dist

    res, dist = run(lambda k: truth[k] + offset)
    np.testing.assert_allclose(res.search_centre[0], truth[0] + offset)
    assert res.reinit[1] and dist[1:].max() <= 0.3, dist.round(2)
    np.testing.assert_allclose(res.search_centre[2:], res.x_pred[2:])  # tracking: the prediction
    res, dist = run(None)  # around the prediction, 39 m off: the truth is out of the region
    np.testing.assert_allclose(res.search_centre[0], x0)
    assert dist[:10].min() > 5.0, dist.round(1)


def test_a_second_model_takes_the_tracking_frames(plane_drive):
    from hiacc_jax.config import LMConfig
    from hiacc_jax.inference import Localizer

    small = Localizer.raw_rgb(
        LMConfig(shift_range_lon_m=2.5, shift_range_lat_m=2.5, rotation_range_deg=5.0)
    )
    res, dist, _ = _run(plane_drive, track_loc=small)
    # the first fix searches the full model's ±20 m; tracking runs the small model's ±2.5 m
    # (below CFG's smallest level, 5 m: clipped to what that model was trained for)
    np.testing.assert_array_equal(res.ranges[:2], [[20.0, 20.0, 10.0]] * 2)
    np.testing.assert_array_equal(res.ranges[2:, :2], 2.5)
    assert np.all(res.ranges[2:, 2] <= 5.0)
    assert dist[1:].max() <= 0.3
    # a region that must stay within 1 % of the small model's ranges never fits it: the full
    # model keeps every tracking frame, at CFG's smallest level (5 m)
    res, dist, _ = _run(plane_drive, track_loc=small,
                        cfg=dataclasses.replace(CFG, track_fit_fraction=0.01))  # fmt: skip
    np.testing.assert_array_equal(res.ranges[2:, :2], 5.0)
    assert dist[1:].max() <= 0.3
    # without full-model tracking those frames are not localized at all: no fix, no miss (the
    # track is not lost: it dead-reckons from the first fix)
    res, _, _ = _run(plane_drive, track_loc=small,
                     cfg=dataclasses.replace(CFG, track_fit_fraction=0.01,
                                             full_model_tracking=False))  # fmt: skip
    assert all(res.flags[k] == ["no_model_fits"] for k in range(2, 30))
    assert np.isnan(res.z[2:]).all() and not res.dense[2:].any() and not res.accepted[2:].any()
    assert res.reinit[1] and not res.on_track_model.any()
    with pytest.raises(ValueError, match="full_model_tracking must be a bool"):
        tr.TrackerConfig(full_model_tracking=0)
    with pytest.raises(ValueError, match="track_fit_fraction must be in"):
        tr.TrackerConfig(track_fit_fraction=1.5)


def test_a_mid_range_model_takes_the_frames_the_tracking_model_cannot(plane_drive):
    """The cascade: full ±20 m, mid ±5 m, tracking model with a ±0.1° heading range that no
    3σ region fits: every tracking frame runs the mid-range model, clipped to its ±5 m, with
    its own κ; the ranges must nest."""
    from hiacc_jax.config import LMConfig
    from hiacc_jax.inference import Localizer

    def raw(m, deg):
        return Localizer.raw_rgb(
            LMConfig(shift_range_lon_m=m, shift_range_lat_m=m, rotation_range_deg=deg))

    tiny, mid = raw(2.5, 0.1), raw(5.0, 5.0)
    res, dist, _ = _run(plane_drive, track_loc=tiny, mid_locs=[mid],
                        cfg=dataclasses.replace(CFG, mid_kappa=(1.0,)))  # fmt: skip
    np.testing.assert_array_equal(res.ranges[:2], [[20.0, 20.0, 10.0]] * 2)  # dense, lost
    np.testing.assert_array_equal(res.mid_model[:2], -1)
    np.testing.assert_array_equal(res.mid_model[2:], 0)
    assert not res.on_track_model.any() and res.accepted[2:].all()
    assert np.all(res.ranges[2:, :2] <= 5.0) and np.all(res.ranges[2:, 2] <= 5.0)
    assert dist[1:].max() <= 0.3
    # its κ scales its fixes' covariance: frame 2 is the first mid-range fix, from the same
    # prediction in both runs
    res4, _, _ = _run(plane_drive, track_loc=tiny, mid_locs=[mid],
                      cfg=dataclasses.replace(CFG, mid_kappa=(4.0,)))  # fmt: skip
    np.testing.assert_allclose(res4.R[2], 4.0 * res.R[2], rtol=1e-9)
    np.testing.assert_allclose(res4.R[1], res.R[1], rtol=1e-12)  # the full model's: its κ
    # a tracking model that fits takes over from the mid-range one
    res, _, _ = _run(plane_drive, track_loc=raw(2.5, 5.0), mid_locs=[mid])
    assert res.on_track_model[2:].all() and (res.mid_model == -1).all()
    # the ranges must nest, the κ count match, the tracking model exist
    with pytest.raises(ValueError, match=r"mid_locs\[0\]'s trained ranges .* exceed loc's"):
        _run(plane_drive, track_loc=tiny, mid_locs=[raw(30.0, 5.0)])
    with pytest.raises(ValueError, match=r"track_loc's trained ranges .* exceed mid_locs\[0\]"):
        _run(plane_drive, track_loc=raw(5.0, 5.0), mid_locs=[raw(2.5, 5.0)])
    with pytest.raises(ValueError, match="need a track_loc"):
        _run(plane_drive, mid_locs=[mid])
    with pytest.raises(ValueError, match="2 TrackerConfig.mid_kappa for 1 mid_locs"):
        _run(plane_drive, track_loc=tiny, mid_locs=[mid],
             cfg=dataclasses.replace(CFG, mid_kappa=(1.0, 2.0)))  # fmt: skip
    with pytest.raises(ValueError, match=r"mid_kappa\[0\] must be > 0"):
        tr.TrackerConfig(mid_kappa=(0.0,))
    with pytest.raises(ValueError, match="mid_kappa must be a sequence"):
        tr.TrackerConfig(mid_kappa=2.0)
    assert tr.TrackerConfig(mid_kappa=(np.array([1, 2, 3]), 2.0)).mid_kappa == ((1.0, 2.0, 3.0),
                                                                                2.0)  # fmt: skip


def test_mid_range_models_can_search_their_region_densely(plane_drive):
    """``mid_dense``: the mid-range frames run the dense search over the (clipped) region and
    refine its candidates, as the lost-track search does (a refined ambiguity ratio comes
    back; the LM from the tile centre has none), and an ambiguous mid-range fix is skipped."""
    from hiacc_jax.config import LMConfig
    from hiacc_jax.inference import Localizer

    def raw(m, deg):
        return Localizer.raw_rgb(
            LMConfig(shift_range_lon_m=m, shift_range_lat_m=m, rotation_range_deg=deg))

    tiny, mid = raw(2.5, 0.1), raw(5.0, 5.0)
    seen = {}

    def record(k, r, mode):
        seen[k] = (mode, float(np.asarray(r.refined_ambiguity)[0]))
        return r

    def make_ambiguous(k, r, mode):
        record(k, r, mode)
        if k != 12:
            return r
        return dataclasses.replace(r, refined_ambiguity=np.full_like(
            np.asarray(r.refined_ambiguity), 0.95))  # fmt: skip

    kw = dict(track_loc=tiny, mid_locs=[mid])
    lm_cfg = dataclasses.replace(CFG, mid_kappa=(1.0,))
    res_lm, _, _ = _run(plane_drive, record, cfg=lm_cfg, **kw)
    lm_amb = dict(seen)
    seen.clear()
    cfg = dataclasses.replace(lm_cfg, mid_dense=True)
    res, dist, _ = _run(plane_drive, record, cfg=cfg, **kw)
    mid_frames = np.flatnonzero(res.mid_model == 0)
    assert len(mid_frames) >= 20 and np.array_equal(mid_frames, np.flatnonzero(
        res_lm.mid_model == 0))  # fmt: skip
    assert all(seen[k][0] == "track" and np.isfinite(seen[k][1]) for k in mid_frames)
    assert all(np.isnan(lm_amb[k][1]) for k in mid_frames)
    # the ratio is on record per frame: the dense frames' (lost-track and mid-range), not the LM's
    np.testing.assert_array_equal(res.ambiguity[mid_frames], [seen[k][1] for k in mid_frames])
    assert np.isfinite(res.ambiguity[:2]).all() and np.isnan(res_lm.ambiguity[mid_frames]).all()
    assert not res.dense[mid_frames].any()  # ``dense`` stays the lost-track search's
    assert res.accepted[mid_frames].all() and dist[1:].max() <= 0.3, dist.round(2)
    assert np.all(res.ranges[mid_frames, :2] <= 5.0)
    # an ambiguous mid-range fix is a miss
    res_a, dist_a, _ = _run(plane_drive, make_ambiguous, cfg=cfg, **kw)
    assert res_a.flags[12] == ["ambiguous"] and not res_a.accepted[12]
    assert res_a.accepted[mid_frames[mid_frames != 12]].all() and dist_a[1:].max() <= 0.3
    # per mid-range model: (True,) is True for the one model; the count must match
    seen.clear()
    res_t, _, _ = _run(plane_drive, record, cfg=dataclasses.replace(cfg, mid_dense=(True,)), **kw)
    assert all(np.isfinite(seen[k][1]) for k in mid_frames)
    np.testing.assert_array_equal(res_t.x, res.x)
    with pytest.raises(ValueError, match="2 TrackerConfig.mid_dense for 1 mid_locs"):
        _run(plane_drive, cfg=dataclasses.replace(cfg, mid_dense=(True, False)), **kw)
    for bad in (1, (), (True, 1), "yes"):
        with pytest.raises(ValueError, match="mid_dense must be a bool or a non-empty tuple"):
            tr.TrackerConfig(mid_dense=bad)
    assert tr.TrackerConfig(mid_dense=[False, True]).mid_dense == (False, True)


def _noisy_priors(truth, half_m, half_deg, seed):
    """Coarse priors: the truth plus an error uniform within ±half_m along each of the truth's
    own (forward, left) axes and ±half_deg in heading (the benchmark's tile priors)."""
    rng = np.random.default_rng(seed)
    fwd_left = rng.uniform(-half_m, half_m, (len(truth), 2))
    c, s = np.cos(truth[:, 2]), np.sin(truth[:, 2])
    f, left = fwd_left[:, 0], fwd_left[:, 1]
    d_en = np.stack([c * f - s * left, s * f + c * left], 1)
    dpsi = np.radians(rng.uniform(-half_deg, half_deg, len(truth)))
    return truth + np.concatenate([d_en, dpsi[:, None]], 1)


def test_uniform_prior_covariance_is_the_uniform_variance_in_the_priors_frame():
    P = kf.uniform_prior_covariance(math.radians(90.0), 6.0, 3.0, 10.0)
    # heading +90 deg: forward = +N, left = -E
    np.testing.assert_allclose(P[:2, :2], np.diag([3.0**2 / 3, 6.0**2 / 3]) + 1e-6 * np.eye(2),
                               atol=1e-12)  # fmt: skip
    assert P[2, 2] == pytest.approx(math.radians(10.0) ** 2 / 3)
    assert np.all(np.linalg.eigvalsh(kf.uniform_prior_covariance(0.3, 0.0, 0.0, 0.0)) > 0)


def test_fused_coarse_priors_average_down_without_any_fix(plane_drive):
    """Every localizer result flagged: the filter lives on the odometry and the fused priors."""
    truth = plane_drive[1]
    priors = _noisy_priors(truth, 8.0, 5.0, seed=4)

    def flagged(k, r, mode):
        return dataclasses.replace(r, degenerate=np.ones_like(np.asarray(r.degenerate)))

    def cov(k):
        return kf.uniform_prior_covariance(priors[k][2], 8.0, 8.0, 5.0)

    res, dist, _ = _run(plane_drive, flagged, coarse_prior=lambda k: priors[k],
                        coarse_prior_cov=cov)  # fmt: skip
    assert res.prior_fused.all() and not res.accepted.any()
    prior_err = kf.errors_in_camera_frame(priors, truth)
    prior_dist = np.hypot(prior_err.lon_m, prior_err.lat_m)
    # 30 priors ~6 m off on average: the fused track ends at half that or better (the odometry's
    # bias and the filter's process noise limit how many frames it averages)
    assert dist[-10:].mean() < 0.5 * prior_dist.mean(), (dist[-10:].round(2), prior_dist.mean())
    res0, dist0, _ = _run(plane_drive, flagged, coarse_prior=lambda k: priors[k])
    assert not res0.prior_fused.any() and dist0[-10:].mean() > 2 * dist[-10:].mean()
    with pytest.raises(ValueError, match="coarse_prior_cov needs coarse_prior"):
        _run(plane_drive, flagged, coarse_prior_cov=cov)


def test_a_lost_track_is_reacquired_from_the_fused_priors(plane_drive):
    """Dense fixes all flagged ambiguous, so no fix can start the track; the first fused prior
    already brings the state's region within the full model's reach: tracked on it from frame
    0, then on the small model once the fixes have narrowed the region to its ±5 m."""
    from hiacc_jax.config import LMConfig
    from hiacc_jax.inference import Localizer

    truth = plane_drive[1]
    priors = _noisy_priors(truth, 6.0, 3.0, seed=5)
    small = Localizer.raw_rgb(
        LMConfig(shift_range_lon_m=5.0, shift_range_lat_m=5.0, rotation_range_deg=5.0)
    )

    def no_dense(k, r, mode):
        if mode != "dense":
            return r
        return dataclasses.replace(r, degenerate=np.ones_like(np.asarray(r.degenerate)))

    def cov(k):
        return kf.uniform_prior_covariance(priors[k][2], 6.0, 6.0, 3.0)

    kw = dict(coarse_prior=lambda k: priors[k], track_loc=small)
    res, dist, _ = _run(plane_drive, no_dense, start_offset=priors[0] - truth[0],
                        coarse_prior_cov=cov, **kw)  # fmt: skip
    assert list(np.flatnonzero(res.reacquired)) == [0] and not res.dense.any()
    assert not res.reinit.any() and res.prior_fused.all()
    assert np.all(res.ranges[0, :2] > 5.0)  # 3σ of one ±6 m prior: the full model's region
    k_small = int(np.argmax(np.all(res.ranges[:, :2] <= 5.0, axis=1)))
    assert 1 <= k_small <= 3 and np.all(res.ranges[k_small:, :2] <= 5.0), res.ranges[:5]
    assert dist[k_small + 2 :].max() <= 0.3, dist.round(2)
    res0, _, _ = _run(plane_drive, no_dense, start_offset=priors[0] - truth[0], **kw)
    assert res0.dense.all() and not res0.reacquired.any()  # without fusion: lost throughout


def test_track_fix_correlation_time_counts_the_tracking_models_fixes_only():
    rng = np.random.default_rng(1)
    n, phi, kappa = 3000, 0.9, 50.0
    e = np.zeros((n, 3))
    for i in range(1, n):
        e[i] = phi * e[i - 1] + rng.normal(size=3) * np.array([0.3, 0.3, 0.01])
    truth = np.zeros((n, 3))
    R = np.broadcast_to(np.diag([0.09, 0.09, 1e-4]) * kappa, (n, 3, 3)).copy()
    on = np.ones(n, bool)
    on[::2] = False  # every other frame on the full model: lag-1 pairs of track fixes are 2 apart
    z = e.copy()
    z[::7] = np.nan  # frames without a measurement
    res = tr.TrackResult(*([None] * 13), on_track_model=on)
    res = dataclasses.replace(res, z=z, R=R)
    tau, count = tr.track_fix_correlation_time([(res, truth)], kappa)
    keep = on & np.isfinite(z[:, 0])
    assert count == int(keep.sum())
    # the kept fixes are an AR(1) sampled at every other frame: about (1 + φ²) / (1 − φ²)
    assert tau == pytest.approx((1 + phi**2) / (1 - phi**2), rel=0.3)
    assert tr.track_fix_correlation_time([(dataclasses.replace(res, on_track_model=~on & False),
                                           truth)], kappa)[1] == 0  # fmt: skip


def test_per_dof_correlation_time_is_in_the_cameras_heading_frame():
    # a drive heading north (ψ = 90°): a persistent error in E is a lateral one (left = −E),
    # white errors in N (longitudinal) and heading
    rng = np.random.default_rng(2)
    n, phi = 4000, 0.9
    ar = np.zeros(n)
    for i in range(1, n):
        ar[i] = phi * ar[i - 1] + rng.normal() * 0.3
    truth = np.zeros((n, 3))
    truth[:, 1] = np.arange(n) * 1.0
    truth[:, 2] = math.pi / 2
    z = truth + np.stack([ar, rng.normal(size=n) * 0.3, rng.normal(size=n) * 0.005], -1)
    kappa = (2.0, 3.0, 4.0)
    C = np.diag([0.09, 0.09, np.degrees(0.005) ** 2])  # POSE_ORDER (lon, lat, heading deg)
    Ck = tr.scale_covariance(C, kappa)
    R = np.stack([kf.estimate_to_world(t, Pose(0.0, 0.0, 0.0), Ck)[1] for t in truth[:3]])
    R = np.broadcast_to(R[0], (n, 3, 3)).copy()
    res = tr.TrackResult(*([None] * 13), on_track_model=np.ones(n, bool))
    res = dataclasses.replace(res, z=z, R=R)
    tau, count = tr.track_fix_correlation_time([(res, truth)], kappa, per_dof=True)
    assert count == n and tau.shape == (3,)
    assert tau[1] == pytest.approx((1 + phi) / (1 - phi), rel=0.25)  # lateral
    assert tau[0] == pytest.approx(1.0, abs=0.15) and tau[2] == pytest.approx(1.0, abs=0.15)
    # the scalar form: the largest over (E, N, ψ), here E's
    tau_max, _ = tr.track_fix_correlation_time([(res, truth)], 2.0)
    assert tau_max == pytest.approx(tau[1], rel=0.05)
    with pytest.raises(ValueError, match="needs per_dof=True"):
        tr.track_fix_correlation_time([(res, truth)], kappa)
    none = dataclasses.replace(res, on_track_model=np.zeros(n, bool))
    tau0, count0 = tr.track_fix_correlation_time([(none, truth)], kappa, per_dof=True)
    assert count0 == 0 and np.isnan(tau0).all()
    assert tr.track_fix_correlation_time([], 1.0) == (pytest.approx(math.nan, nan_ok=True), 0)


def test_track_fix_variance_scale_makes_each_dof_consistent():
    # fixes on a drive heading east (ψ = 0: lon = E, lat = N) whose errors are 2× / 0.5× / 1×
    # the Laplace covariance's σ in (lon, lat, heading)
    rng = np.random.default_rng(3)
    n = 5000
    truth = np.zeros((n, 3))
    truth[:, 0] = np.arange(n) * 1.0
    sd = np.array([0.4, 0.2, math.radians(0.5)])  # the Laplace σ (lon m, lat m, heading rad)
    z = truth + rng.normal(size=(n, 3)) * sd * np.array([2.0, 0.5, 1.0])
    C = np.diag([sd[0] ** 2, sd[1] ** 2, math.degrees(sd[2]) ** 2])
    kappa = 7.0
    R = kf.estimate_to_world(truth[0], Pose(0.0, 0.0, 0.0), C * kappa)[1]
    res = tr.TrackResult(*([None] * 13), on_track_model=np.ones(n, bool))
    res = dataclasses.replace(res, z=z, R=np.broadcast_to(R, (n, 3, 3)).copy())
    k = tr.track_fix_variance_scale([(res, truth)], kappa)
    assert k == pytest.approx([4.0, 0.25, 1.0], rel=0.1)
    few = dataclasses.replace(res, on_track_model=np.arange(n) < 10)
    assert np.isnan(tr.track_fix_variance_scale([(few, truth)], kappa)).all()


def test_coverage_scale_is_the_factor_that_makes_the_filter_consistent():
    rng = np.random.default_rng(4)
    n = 4000
    P = np.diag([0.25, 0.04, 1e-4])
    truth = np.zeros((n, 3))
    truth[:, 2] = 3.1  # errors across ±π wrap
    x = truth + rng.normal(size=(n, 3)) * np.sqrt(np.diag(P)) * 2.0  # 4× the filter's variance
    res = tr.TrackResult(*([None] * 13))
    res = dataclasses.replace(res, x=x, P=np.broadcast_to(P, (n, 3, 3)).copy())
    assert tr.coverage_scale([(res, truth)]) == pytest.approx(4.0, rel=0.08)
    u = 7.814727903251178 / 4.0  # χ²₃'s cdf there: erf(√(u/2)) − √(2u/π) e^(−u/2) = 0.418
    cdf = math.erf(math.sqrt(u / 2)) - math.sqrt(2 * u / math.pi) * math.exp(-u / 2)
    assert tr.coverage_95(x, res.P, truth) == pytest.approx(cdf, abs=0.025)
    scaled = dataclasses.replace(res, P=res.P * 4.0)
    assert tr.coverage_95(x, scaled.P, truth) == pytest.approx(0.95, abs=0.01)
    assert tr.coverage_scale([(scaled, truth)]) == pytest.approx(1.0, rel=0.08)
    # the position ellipse (χ²₂): the 2-D marginal, blind to the heading error
    u2 = 5.991464547107979 / 4.0  # χ²₂'s cdf: 1 − e^(−u/2)
    assert tr.coverage_95(x, res.P, truth, position_only=True) == pytest.approx(
        1 - math.exp(-u2 / 2), abs=0.025)
    off_heading = x.copy()
    off_heading[:, 2] += 1.0  # 100 σ off in heading only
    assert tr.coverage_95(off_heading, scaled.P, truth) < 0.01
    assert tr.coverage_95(off_heading, scaled.P, truth, position_only=True) == pytest.approx(
        0.95, abs=0.01)
    # the warm-up is left out: wild first frames do not count
    wild = x.copy()
    wild[:100] += 50.0
    assert tr.coverage_scale([(dataclasses.replace(scaled, x=wild), truth)], warmup=100) == (
        pytest.approx(tr.coverage_scale([(dataclasses.replace(scaled, x=wild[100:],
                                                               P=scaled.P[100:]),
                                          truth[100:])])))  # fmt: skip
    assert math.isnan(tr.coverage_scale([]))


def test_error_over_sigma_says_which_dof_is_too_wide_or_too_narrow():
    from types import SimpleNamespace

    rng = np.random.default_rng(5)
    n = 20000
    sig = {"lon_m": np.full(n, 0.5), "lat_m": np.full(n, 0.2), "heading_deg": np.full(n, 1.0)}
    # lon errors twice its σ (too narrow), lat as its σ (consistent), heading half (too wide)
    e = SimpleNamespace(lon_m=rng.normal(size=n) * 1.0, lat_m=rng.normal(size=n) * 0.2,
                        heading_deg=rng.normal(size=n) * 0.5)  # fmt: skip
    r = tr.error_over_sigma(e, sig)
    assert r["lon_m"] == pytest.approx([2 * 0.6745, 2 * 1.960], rel=0.04)
    assert r["lat_m"] == pytest.approx([0.6745, 1.960], rel=0.04)
    assert r["heading_deg"] == pytest.approx([0.5 * 0.6745, 0.5 * 1.960], rel=0.04)
    # the warm-up is left out; frames without a σ (0 or NaN) or an error do not count
    wild = SimpleNamespace(lon_m=np.r_[np.full(100, 50.0), e.lon_m[:1000]],
                           lat_m=np.r_[np.full(100, 50.0), e.lat_m[:1000]],
                           heading_deg=np.r_[np.full(100, 50.0), e.heading_deg[:1000]])
    sig2 = {k: np.r_[v[:100], v[:1000]] for k, v in sig.items()}
    sig2["lat_m"][500] = 0.0
    sig2["lat_m"][501] = np.nan
    wild.lon_m[600] = np.nan
    r2 = tr.error_over_sigma(wild, sig2, warmup=100)
    assert r2["lat_m"][1] < 3.0 and r2["lon_m"][1] < 6.0 and r2["heading_deg"][1] < 2.0
    assert all(math.isfinite(v) for q in r2.values() for v in q)
    none = tr.error_over_sigma(e, {k: np.full(n, np.nan) for k in sig})
    assert all(math.isnan(v) for q in none.values() for v in q)


def _drive_north(n, dt=0.1, v=8.0):
    """A straight drive north (ψ = 90°: lateral left = −E) at ``v`` m/s: (truth (n, 3), exact
    odometry)."""
    t = np.arange(n) * dt
    truth = np.stack([np.zeros(n), v * t, np.full(n, math.pi / 2)], -1)
    return truth, kf.Odometry(t, np.full(n, v), np.zeros(n), np.zeros(n))


def _filter_drive(filt, truth, odo, kcfg, fixes, R, bias_model: bool):
    """Run ``filt`` over the drive with world fixes ``fixes`` (n, 3) of covariance ``R``;
    returns the filtered poses (n, 3)."""
    xs = [filt.x]
    for k in range(1, len(truth)):
        vf, vl, w, dt = tr._odometry_step(odo, k)
        filt.predict(vf, vl, w, dt, kcfg)
        J = kf.estimate_jacobian(truth[k], Pose(0.0, 0.0, 0.0)) if bias_model else None
        filt.update(fixes[k], R, kcfg, J)
        xs.append(filt.x)
    return np.stack(xs)


def test_fix_bias_states_separate_a_persistent_fix_error_from_the_pose():
    # fixes 3 m to the LEFT of the truth on a drive north (z_E = E − 3), with white noise; the
    # odometry is exact, the start known to 0.3 m: the plain filter (fix covariance widened,
    # as κ·τ does) is pulled over to the fixes, the bias states take the offset instead
    rng = np.random.default_rng(7)
    n = 200
    truth, odo = _drive_north(n)
    kcfg = kf.KalmanConfig(sigma_velocity_mps=0.05, gate_chi2=None)
    white = np.array([0.3, 0.3, math.radians(0.3)])
    fixes = truth + rng.normal(size=(n, 3)) * white
    fixes[:, 0] -= 3.0
    P0 = np.diag([0.3**2, 0.3**2, math.radians(0.5) ** 2])
    R = np.diag(white**2)
    plain = tr._TrackFilter(truth[0], P0, tr.TrackerConfig())
    x_plain = _filter_drive(plain, truth, odo, kcfg, fixes, R * 25.0, False)
    cfg = tr.TrackerConfig(track_bias_sigma=(3.0, 3.0, 1.0), track_bias_frames=(1e3, 1e3, 1e3))
    biased = tr._TrackFilter(truth[0], P0, cfg)
    x_bias = _filter_drive(biased, truth, odo, kcfg, fixes, R, True)
    e_plain = kf.errors_in_camera_frame(x_plain, truth)
    e_bias = kf.errors_in_camera_frame(x_bias, truth)
    assert np.median(e_plain.lat_m[100:]) > 2.0  # pulled over to the fixes (left, +lat)
    assert np.abs(e_bias.lat_m[100:]).max() < 0.6
    assert np.abs(e_bias.lon_m[100:]).max() < 0.6
    # the bias is estimated in the tile frame: +3 m lateral (left), nothing along or in heading
    assert biased.bias[1] == pytest.approx(3.0, abs=0.4)
    assert abs(biased.bias[0]) < 0.4 and abs(biased.bias[2]) < 0.3
    assert np.isnan(plain.bias).all()
    with pytest.raises(ValueError, match="needs the bias model"):
        plain.update(fixes[1], R, kcfg, np.eye(3))


def _noisy_filter_configs():
    """A Kalman config and a tracker config with every noise the filter can be told about."""
    kcfg = kf.KalmanConfig(sigma_velocity_mps=0.4, sigma_yaw_rate_radps=math.radians(1.0),
                           gate_chi2=None)  # fmt: skip
    cfg = tr.TrackerConfig(kappa=3.0, track_kappa=(2.0, 3.0, 4.0), mid_kappa=(5.0, (1.0, 2.0, 3.0)),
                           track_bias_sigma=(1.0, 1.0, 0.5), track_bias_frames=(50.0, 50.0, 50.0),
                           odometry_error_sigma=(0.02, 0.2),
                           odometry_error_frames=(3000.0, 3000.0))  # fmt: skip
    return kcfg, cfg


def _assert_sigmas_scaled(kcfg, kq, cq, r, rh):
    """The σ of :func:`_noisy_filter_configs`' process noise and states, as scaled: the
    position's by ``r``, the heading's by ``rh``."""
    assert kq.sigma_velocity_mps == pytest.approx(0.4 * r)
    assert kq.sigma_yaw_rate_radps == pytest.approx(math.radians(1.0) * rh)
    assert kq.sigma_walk_m == pytest.approx(kcfg.sigma_walk_m * r)
    assert kq.sigma_walk_rad == pytest.approx(kcfg.sigma_walk_rad * rh)
    assert cq.track_bias_sigma == pytest.approx((r, r, 0.5 * rh))
    assert cq.odometry_error_sigma == pytest.approx((0.02 * r, 0.2 * rh))


def _filter_pair(truth, odo, fixes, R, P0, given, scaled, s):
    """The tracker's filter run twice over one drive: with the ``given`` ``(kcfg, cfg)``, and with
    the ``scaled`` pair and the start's and fixes' covariances scaled by ``s sᵀ`` (``s``: σ
    factors per DoF). ``(ref, scaled filter, (poses, scaled poses, covariances, scaled))``."""
    (kcfg, cfg), (kq, cq) = given, scaled
    ref = tr._TrackFilter(truth[0], P0, cfg)
    sc = tr._TrackFilter(truth[0], P0 * np.outer(s, s), cq)
    out = ([], [], [], [])
    for k in range(1, len(truth)):
        vf, vl, w, dt = tr._odometry_step(odo, k)
        ref.predict(vf, vl, w, dt, kcfg)
        sc.predict(vf, vl, w, dt, kq)
        J = kf.estimate_jacobian(truth[k], Pose(0.0, 0.0, 0.0))
        ref.update(fixes[k], R, kcfg, J)
        sc.update(fixes[k], R * np.outer(s, s), kq, J)
        for lst, v in zip(out, (ref.x, sc.x, ref.P, sc.P), strict=True):
            lst.append(v)
    return ref, sc, out


def test_scaling_the_filter_noise_scales_its_covariances_and_keeps_its_track():
    # every noise scaled by q (and the start's covariance and the fixes' with it, as the caller
    # would): the same poses and q times the covariances, with the bias and odometry-error
    # states on; scaling the fixes' covariance alone does not do that when the odometry's
    # process noise dominates
    rng = np.random.default_rng(9)
    n = 80
    truth, odo = _drive_north(n)
    odo = kf.Odometry(odo.t_s, odo.v_forward_mps * 1.02 + rng.normal(size=n) * 0.2,
                      rng.normal(size=n) * 0.1, rng.normal(size=n) * 0.02 + 0.003)  # fmt: skip
    kcfg, cfg = _noisy_filter_configs()
    fixes = truth + rng.normal(size=(n, 3)) * np.array([0.5, 0.5, 0.01])
    R = np.diag([0.25, 0.25, 1e-4])
    P0 = np.diag([4.0, 4.0, 1e-3])
    q = 0.3
    kq, cq = tr.scale_filter_noise(kcfg, cfg, q)
    # what is scaled: κ by q, σ by √q; the rest as given
    assert cq.kappa == pytest.approx(0.9) and cq.track_kappa == pytest.approx((0.6, 0.9, 1.2))
    assert cq.mid_kappa[0] == pytest.approx(1.5)
    assert cq.mid_kappa[1] == pytest.approx((0.3, 0.6, 0.9))
    r = math.sqrt(q)
    _assert_sigmas_scaled(kcfg, kq, cq, r, r)
    assert cq.track_bias_frames == cfg.track_bias_frames and kq.gate_chi2 is None
    assert cq.odometry_error_frames == cfg.odometry_error_frames
    ref, sc, (xs_ref, xs_sc, P_ref, P_sc) = _filter_pair(truth, odo, fixes, R, P0, (kcfg, cfg),
                                                         (kq, cq), np.full(3, r))  # fmt: skip
    np.testing.assert_allclose(xs_sc, xs_ref, rtol=0, atol=1e-9)
    np.testing.assert_allclose(np.array(P_sc), q * np.array(P_ref), rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(sc.odometry_correction, ref.odometry_correction, atol=1e-12)
    # the fixes' covariance alone scaled: the steady covariance moves far less than q
    only_r = tr._TrackFilter(truth[0], P0 * q, cfg)
    for k in range(1, n):
        vf, vl, w, dt = tr._odometry_step(odo, k)
        only_r.predict(vf, vl, w, dt, kcfg)
        only_r.update(fixes[k], R * q, kcfg, kf.estimate_jacobian(truth[k], Pose(0.0, 0.0, 0.0)))
    assert only_r.P[1, 1] > 1.5 * q * P_ref[-1][1, 1]
    # None fields stay None; a bad scale is refused
    _, plain = tr.scale_filter_noise(kcfg, tr.TrackerConfig(), 2.0)
    assert plain.track_kappa is None and plain.mid_kappa is None
    assert plain.track_bias_sigma is None and plain.odometry_error_sigma is None
    for bad in (0.0, -1.0, math.nan, math.inf):
        with pytest.raises(ValueError, match="scale must be finite and > 0"):
            tr.scale_filter_noise(kcfg, cfg, bad)


def _standing_still(heading_rad: float, seed: int, n: int = 60):
    """``(rng, truth, odometry)`` of a vehicle standing at one pose for ``n`` frames (10 Hz),
    its odometry's yaw rate noisy."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) * 0.1
    truth = np.tile([3.0, -2.0, heading_rad], (n, 1))
    return rng, truth, kf.Odometry(t, np.zeros(n), np.zeros(n), rng.normal(size=n) * 0.01)


def _assert_blocks_scale(truth, odo, given, scaled, s, rng, R, P0):
    """Noisy fixes of a standing vehicle filtered with the ``given`` and the ``scaled`` configs
    (:func:`_filter_pair`): the same poses, and the covariances scaled by ``s sᵀ``. Returns the
    two filters."""
    fixes = truth + rng.normal(size=truth.shape) * np.array([0.5, 0.5, 0.01])
    ref, sc, (xs_ref, xs_sc, P_ref, P_sc) = _filter_pair(truth, odo, fixes, R, P0, given, scaled,
                                                         s)  # fmt: skip
    np.testing.assert_allclose(xs_sc, xs_ref, rtol=0, atol=1e-9)
    np.testing.assert_allclose(np.array(P_sc), np.array(P_ref) * np.outer(s, s), rtol=1e-9,
                               atol=1e-15)  # fmt: skip
    return ref, sc


def test_position_and_heading_noise_scale_apart():
    """``scale_filter_noise(..., q, q_heading)``: the position's noise by q, the heading's by
    q_heading, field by field; for a vehicle standing still (position and heading decoupled)
    the poses are unchanged and the covariance's blocks scale by q, q_heading and √(q·q_h)."""
    rng, truth, odo = _standing_still(0.4, seed=10)
    kcfg, cfg = _noisy_filter_configs()
    q, qh = 0.3, 2.0
    kq, cq = tr.scale_filter_noise(kcfg, cfg, q, qh)
    r, rh = math.sqrt(q), math.sqrt(qh)
    assert cq.kappa == pytest.approx(0.9)  # the first model's one κ: the position's factor
    assert cq.track_kappa == pytest.approx((0.6, 0.9, 8.0))
    assert cq.mid_kappa[0] == pytest.approx((1.5, 1.5, 10.0))  # a scalar κ becomes three
    assert cq.mid_kappa[1] == pytest.approx((0.3, 0.6, 6.0))
    _assert_sigmas_scaled(kcfg, kq, cq, r, rh)
    # one factor for both: exactly the one-factor scaling
    assert tr.scale_filter_noise(kcfg, cfg, q, q) == tr.scale_filter_noise(kcfg, cfg, q)
    with pytest.raises(ValueError, match="heading scale must be finite and > 0"):
        tr.scale_filter_noise(kcfg, cfg, q, math.nan)
    # standing still: the blocks scale apart, the poses stay
    R, P0 = np.diag([0.25, 0.25, 1e-4]), np.diag([4.0, 4.0, 1e-3])
    ref, sc = _assert_blocks_scale(truth, odo, (kcfg, cfg), (kq, cq), np.array([r, r, rh]), rng,
                                   R, P0)  # fmt: skip
    assert sc.P[2, 2] / ref.P[2, 2] == pytest.approx(qh)
    assert sc.P[0, 0] / ref.P[0, 0] == pytest.approx(q)


def test_longitudinal_and_lateral_noise_scale_apart():
    """``scale_filter_noise(..., q, q_heading, q_lat)``: the longitudinal noise by q, the lateral
    by q_lat, the heading's by q_heading, field by field (what is the same along and across —
    the velocity σ, the position walk, the first model's κ — by √(q·q_lat)); q_lat = q is the
    position-heading scaling exactly; for a vehicle standing still facing east (lon = E,
    lat = N) with no velocity noise or position walk, the poses are unchanged and the
    covariance scales by s sᵀ, s = (√q, √q_lat, √q_heading)."""
    rng, truth, odo = _standing_still(0.0, seed=12)
    kcfg, cfg = _noisy_filter_configs()
    q, ql, qh = 0.3, 0.8, 2.0
    kq, cq = tr.scale_filter_noise(kcfg, cfg, q, qh, ql)
    r, rl, rh, q_pos = math.sqrt(q), math.sqrt(ql), math.sqrt(qh), math.sqrt(q * ql)
    assert cq.kappa == pytest.approx(3.0 * q_pos)
    assert cq.track_kappa == pytest.approx((0.6, 2.4, 8.0))
    assert cq.mid_kappa[0] == pytest.approx((1.5, 4.0, 10.0))
    assert cq.mid_kappa[1] == pytest.approx((0.3, 1.6, 6.0))
    assert kq.sigma_velocity_mps == pytest.approx(0.4 * math.sqrt(q_pos))  # forward and sideways
    assert kq.sigma_walk_m == pytest.approx(kcfg.sigma_walk_m * math.sqrt(q_pos))
    assert kq.sigma_yaw_rate_radps == pytest.approx(math.radians(1.0) * rh)
    assert cq.track_bias_sigma == pytest.approx((r, rl, 0.5 * rh))
    assert cq.odometry_error_sigma == pytest.approx((0.02 * r, 0.2 * rh))
    assert tr.scale_filter_noise(kcfg, cfg, q, qh, q) == tr.scale_filter_noise(kcfg, cfg, q, qh)
    with pytest.raises(ValueError, match="lateral scale must be finite and > 0"):
        tr.scale_filter_noise(kcfg, cfg, q, qh, 0.0)
    kcfg = dataclasses.replace(kcfg, sigma_velocity_mps=0.0, sigma_walk_m=0.0)
    kq, cq = tr.scale_filter_noise(kcfg, cfg, q, qh, ql)
    _assert_blocks_scale(truth, odo, (kcfg, cfg), (kq, cq), np.array([r, rl, rh]), rng,
                         np.diag([0.25, 0.36, 1e-4]), np.diag([4.0, 3.0, 1e-3]))  # fmt: skip


def test_coverage_scale_measures_along_and_across_the_heading():
    # errors drawn in the vehicle's frame (lon σ 0.5 m, lat 1 m, heading 0.1 rad) at random
    # headings; the filter's covariance says lon 1 m, lat 1 m, heading 0.1 rad: the lon factor
    # is 1/4, the lat and heading ones 1; in the world's (E, N) the position's factor mixes
    # the two, and the NEES of "lon" / "lat" is the error along / across the truth's heading
    # over its σ, squared
    rng = np.random.default_rng(13)
    n = 4000
    psi = rng.uniform(-math.pi, math.pi, n)
    c, s = np.cos(psi), np.sin(psi)
    rot = np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)  # (forward, left) in (E, N)
    ev = rng.normal(size=(n, 3)) * np.array([0.5, 1.0, 0.1])
    truth = np.stack([np.zeros(n), np.zeros(n), psi], -1)
    x = truth + np.concatenate([np.einsum("nij,nj->ni", rot, ev[:, :2]), ev[:, 2:]], -1)
    P = np.zeros((n, 3, 3))
    P[:, :2, :2] = rot @ rot.transpose(0, 2, 1)  # lon and lat σ 1 m
    P[:, 0, 2] = P[:, 2, 0] = 0.0
    P[:, 2, 2] = 0.01
    res = types.SimpleNamespace(x=x, P=P)
    lon, lat, hd = (tr.coverage_scale([(res, truth)], part=p) for p in ("lon", "lat", "heading"))
    assert lon == pytest.approx(0.25, rel=0.08)
    assert lat == pytest.approx(1.0, rel=0.08) and hd == pytest.approx(1.0, rel=0.08)
    assert lon < tr.coverage_scale([(res, truth)], part="position") < lat
    np.testing.assert_allclose(tr.filter_nees(x, P, truth, "lon"), ev[:, 0] ** 2, rtol=1e-9)
    np.testing.assert_allclose(tr.filter_nees(x, P, truth, "lat"), ev[:, 1] ** 2, rtol=1e-9)
    bad = P.copy()
    bad[0] = np.nan
    assert np.isnan(tr.filter_nees(x, bad, truth, "lon")[0])


def test_coverage_scale_measures_the_position_and_the_heading_apart():
    # the filter's position σ twice the errors', its heading σ right: the position's factor is
    # 1/4, the heading's 1, the 3-DoF one in between
    rng = np.random.default_rng(11)
    n = 4000
    P = np.broadcast_to(np.diag([1.0, 4.0, 0.01]), (n, 3, 3))
    truth = np.zeros((n, 3))
    x = rng.normal(size=(n, 3)) * np.array([0.5, 1.0, 0.1])
    res = types.SimpleNamespace(x=x, P=P)
    pos = tr.coverage_scale([(res, truth)], part="position")
    hd = tr.coverage_scale([(res, truth)], part="heading")
    pose = tr.coverage_scale([(res, truth)])
    assert pos == pytest.approx(0.25, rel=0.08) and hd == pytest.approx(1.0, rel=0.08)
    assert pos < pose < hd
    assert tr.coverage_scale([(res, truth)], part="pose") == pose
    with pytest.raises(ValueError, match="part must be one of"):
        tr.coverage_scale([(res, truth)], part="lateral")
    # the NEES of each part: a diagonal P, so the sums of the squared errors over σ²
    nees = {part: tr.filter_nees(x, P, truth, part) for part in ("pose", "position", "heading")}
    assert np.allclose(nees["heading"], (x[:, 2] / 0.1) ** 2)
    assert np.allclose(nees["position"], x[:, 0] ** 2 + x[:, 1] ** 2 / 4.0)
    assert np.allclose(nees["pose"], nees["position"] + nees["heading"])
    with pytest.raises(ValueError, match="part must be one of"):
        tr.filter_nees(x, P, truth, "lateral")


def test_zero_fix_bias_is_the_plain_filter():
    # σ_b = 0: the six-state filter gives the three-state one's poses and covariances
    rng = np.random.default_rng(8)
    n = 60
    truth, odo = _drive_north(n)
    odo = kf.Odometry(odo.t_s, odo.v_forward_mps + rng.normal(size=n) * 0.3,
                      rng.normal(size=n) * 0.1, rng.normal(size=n) * 0.02)  # fmt: skip
    kcfg = kf.KalmanConfig()
    fixes = truth + rng.normal(size=(n, 3)) * np.array([0.5, 0.5, 0.01])
    fixes[30] += np.array([20.0, 0.0, 0.0])  # one gated out
    R = np.diag([0.25, 0.25, 1e-4])
    P0 = np.diag([4.0, 4.0, 1e-3])
    a = tr._TrackFilter(truth[0] + 1.0, P0, tr.TrackerConfig())
    b = tr._TrackFilter(truth[0] + 1.0, P0, tr.TrackerConfig(track_bias_sigma=(0.0, 0.0, 0.0),
                                                             track_bias_frames=(5.0, 5.0, 5.0)))
    for k in range(1, n):
        vf, vl, w, dt = tr._odometry_step(odo, k)
        a.predict(vf, vl, w, dt, kcfg)
        b.predict(vf, vl, w, dt, kcfg)
        J = kf.estimate_jacobian(fixes[k], Pose(0.0, 0.0, 0.0))
        ra, rb = a.update(fixes[k], R, kcfg), b.update(fixes[k], R, kcfg, J)
        assert ra[1] == rb[1] and ra[0] == pytest.approx(rb[0], rel=1e-9)
        assert np.allclose(a.x, b.x, atol=1e-9) and np.allclose(a.P, b.P, atol=1e-12)
    assert not a.update(fixes[30] + 50.0, R, kcfg)[1]
    assert np.all(b.bias == 0.0)
    with pytest.raises(ValueError, match="go together"):
        tr.TrackerConfig(track_bias_sigma=(1.0, 1.0, 1.0))
    with pytest.raises(ValueError, match="track_bias_frames must be three finite values > 0"):
        tr.TrackerConfig(track_bias_sigma=(1.0, 1.0, 1.0), track_bias_frames=(1.0, 0.0, 1.0))
    with pytest.raises(ValueError, match="track_bias_sigma must be three finite values >= 0"):
        tr.TrackerConfig(track_bias_sigma=(1.0, -1.0, 1.0), track_bias_frames=(1.0, 1.0, 1.0))


def test_track_fix_bias_recovers_a_slow_bias_and_its_white_rest():
    # twelve drives north; lateral fix errors: an AR(1) bias (σ 1.5 m, τ 20 frames) plus white
    # noise of the Laplace σ (0.5 m); longitudinal and heading errors white at their σ ×
    # (2, 1): the fit finds the lateral bias, none elsewhere, and the white parts' κ. The
    # lateral white part, a tenth of the variance, is the least determined: over seeds 9–14
    # its κ came out 0.55–2.3 (σ 1.45–1.54 m, τ 15–21 frames)
    rng = np.random.default_rng(9)
    n, tau, sb = 600, 20.0, 1.5
    phi = math.exp(-1.0 / tau)
    sd = np.array([0.4, 0.5, 0.3])  # Laplace σ (lon m, lat m, heading deg)
    C = np.diag(sd**2)
    kappa = 3.0
    tracked = []
    for _ in range(12):
        truth, _ = _drive_north(n)
        b = np.zeros(n)
        b[0] = rng.normal() * sb
        for i in range(1, n):
            b[i] = phi * b[i - 1] + rng.normal() * sb * math.sqrt(1 - phi**2)
        lat = b + rng.normal(size=n) * sd[1]
        lon = rng.normal(size=n) * sd[0] * 2.0
        hd = rng.normal(size=n) * sd[2]
        z = truth.copy()
        z[:, 0] -= lat  # left of a drive north = −E
        z[:, 1] += lon
        z[:, 2] += np.radians(hd)
        R = kf.estimate_to_world(truth[0], Pose(0.0, 0.0, 0.0), C * kappa)[1]
        res = tr.TrackResult(*([None] * 13), on_track_model=np.ones(n, bool))
        res = dataclasses.replace(res, z=z, R=np.broadcast_to(R, (n, 3, 3)).copy())
        tracked.append((res, truth))
    sigma, frames, kw = tr.track_fix_bias(tracked, kappa)
    assert sigma[1] == pytest.approx(sb, rel=0.15)
    assert frames[1] == pytest.approx(tau, rel=0.35)
    assert 0.4 < kw[1] < 2.5  # not the whole error's κ (10)
    assert sigma[0] < 0.2 * sd[0] * 2.0 and sigma[2] < 0.2 * sd[2]
    assert kw[0] == pytest.approx(4.0, rel=0.1) and kw[2] == pytest.approx(1.0, rel=0.1)
    few = [(dataclasses.replace(tracked[0][0], on_track_model=np.arange(n) < 10), tracked[0][1])]
    assert all(np.isnan(v).all() for v in tr.track_fix_bias(few, kappa))


def _ar1_track(tau, n, sigma=(0.5, 0.3, 0.014), seed=0):
    """A made-up drive whose filter errors are an AR(1) process of correlation time ``tau``
    frames with the filter's (constant, correlated) covariance (σ 0.5 m, 0.3 m, 0.8°): (x, P,
    truth)."""
    rng = np.random.default_rng(seed)
    L = np.diag(sigma) @ np.array([[1.0, 0.0, 0.0], [0.4, 0.9, 0.0], [0.1, 0.2, 0.95]])
    phi = math.exp(-1.0 / tau) if tau > 0 else 0.0
    w = np.zeros((n, 3))
    w[0] = rng.standard_normal(3)
    for t in range(1, n):
        w[t] = phi * w[t - 1] + math.sqrt(1 - phi**2) * rng.standard_normal(3)
    truth = np.stack([np.linspace(0, 200, n), np.linspace(5, -40, n), np.linspace(-3, 3, n)], 1)
    P = np.broadcast_to(L @ L.T, (n, 3, 3)).copy()
    return truth + w @ L.T, P, truth


def test_whitened_errors_square_to_the_nees_and_give_the_correlation_time():
    x, P, truth = _ar1_track(20.0, 4000)
    w = tr.whitened_errors(x, P, truth)
    assert np.allclose(np.sum(w * w, axis=1), tr.filter_nees(x, P, truth))
    assert np.allclose(w.std(axis=0), 1.0, atol=0.2)  # unit variance per DoF
    assert tr.error_correlation_frames(x, P, truth) == pytest.approx(20.0, rel=0.2)
    xw, Pw, tw = _ar1_track(0.0, 4000, seed=1)
    assert tr.error_correlation_frames(xw, Pw, tw) < 0.5  # white errors
    assert math.isnan(tr.error_correlation_frames(x[:2], P[:2], truth[:2]))
    bad = P.copy()
    bad[5] = -np.eye(3)
    assert np.isnan(tr.whitened_errors(x, bad, truth)[5]).all()


def test_consistent_coverage_spreads_with_the_errors_correlation_time():
    white = tr.consistent_coverage_range(0.0, 290)
    assert 0.92 < white[0] < 0.95 < white[1] < 0.98
    lo, hi = tr.consistent_coverage_range(45.0, 290)
    assert lo < 0.9 and hi == 1.0  # one drive: often outside 0.90–0.98, or even 1.00
    pooled = tr.consistent_coverage_range([45.0] * 10, [290] * 10)
    assert lo < pooled[0] < 0.95 < pooled[1] < hi
    assert tr.consistent_coverage_range(45.0, 290) == (lo, hi)  # seeded
    # and it is what the made-up drives show: their own coverages fall in the range 80 % of
    # the time (checked over 40 drives with the estimated correlation time)
    inside = []
    for seed in range(40):
        x, P, truth = _ar1_track(30.0, 290, seed=seed)
        a, b = tr.consistent_coverage_range(tr.error_correlation_frames(x, P, truth), 290,
                                            draws=1000)  # fmt: skip
        inside.append(a <= tr.coverage_95(x, P, truth) <= b)
    assert 0.6 <= np.mean(inside) <= 0.97, np.mean(inside)
    for args in ((-1.0, 290), (math.nan, 290), (5.0, 0), ([5.0, 6.0], [290])):
        with pytest.raises(ValueError, match="consistent_coverage_range"):
            tr.consistent_coverage_range(*args)


def test_consistent_in_band_probability_falls_with_the_errors_correlation_time():
    p = tr.consistent_in_band_probability([0.0, 5.0, 24.0, 61.0, 178.0], [290] * 5)
    assert p[0] > 0.98  # white errors: one drive's coverage is within 0.93-0.97 nearly always
    assert all(a > b for a, b in zip(p, p[1:], strict=False)), p  # more memory, wider spread
    assert 0.25 < p[3] < 0.42 and p[4] < 0.25, p
    one = tr.consistent_in_band_probability(61.0, 290)
    assert one == tr.consistent_in_band_probability(61.0, 290)  # seeded
    assert one[0] == pytest.approx(p[3], abs=0.03)  # other draws, the same law (σ ≈ 0.0075)
    # it is the fraction of the range function's draws inside the band: the same simulation
    lo, hi = tr.consistent_coverage_range(61.0, 290, quantiles=(0.0, 1.0))
    assert lo < 0.90 and hi > 0.98  # some consistent drives fall outside on both sides
    # the band's edges are inclusive and a full band holds every draw
    assert tr.consistent_in_band_probability(61.0, 290, band=(0.0, 1.0)) == (1.0,)
    assert tr.consistent_in_band_probability(0.0, 100, band=(0.5, 0.5)) == (0.0,)
    for args, kw in (((-1.0, 290), {}), ((5.0, 0), {}), (([5.0, 6.0], [290]), {}),
                     ((5.0, 290), {"band": (0.98, 0.9)})):  # fmt: skip
        with pytest.raises(ValueError, match="consistent_in_band_probability"):
            tr.consistent_in_band_probability(*args, **kw)


def test_coverage_band_scales_are_the_factors_that_put_a_drive_in_the_band():
    from hiacc_jax.inference.uncertainty import CHI2_95

    rng = np.random.default_rng(14)
    nees = np.sum((rng.normal(size=(400, 3)) * 2.0) ** 2, axis=1)  # σ 2× the filter's
    lo, hi = tr.coverage_band_scales(nees)
    assert 2.5 < lo < 4.0 < hi < 6.5  # around the factor 4 that makes it consistent

    def cover(q):
        return float(np.mean(nees / q <= CHI2_95[3]))

    # the interval is exact: inside at its ends (lo included, hi excluded), outside beyond
    assert 0.90 <= cover(lo) <= 0.98 and 0.90 <= cover(hi * (1 - 1e-9)) <= 0.98
    assert cover(lo * (1 - 1e-9)) < 0.90 and cover(hi * (1 + 1e-9)) > 0.98
    assert tr.coverage_band_scales(np.append(nees, np.nan)) == (lo, hi)  # NaN dropped
    _, top = tr.coverage_band_scales(nees, (0.9, 1.0))
    assert top == math.inf
    # too few frames for a narrow band; none; a bad band
    assert all(math.isnan(v) for v in tr.coverage_band_scales([1.0, 2.0, 3.0], (0.5, 0.6)))
    assert all(math.isnan(v) for v in tr.coverage_band_scales([]))
    with pytest.raises(ValueError, match="band must satisfy"):
        tr.coverage_band_scales(nees, (0.98, 0.90))


def test_best_per_dof_scales_finds_the_factors_and_counts_what_none_can_fix():
    rng = np.random.default_rng(15)

    def drive(sig, n=300):
        return (rng.normal(size=(n, 3)) * np.asarray(sig)) ** 2

    # two drives whose lon σ is 2× the filter's (factor 4), lat and heading right: both in band
    grid = np.exp(np.linspace(math.log(0.25), math.log(16.0), 25))
    q, n_in, cover = tr.best_per_dof_scales([drive([2.0, 1.0, 1.0]), drive([2.0, 1.0, 1.0])],
                                            factors=grid)  # fmt: skip
    assert n_in == 2 and np.all((cover >= 0.90) & (cover <= 0.98)) and q[0] > 1.0
    _, n_unscaled, _ = tr.best_per_dof_scales([drive([2.0, 1.0, 1.0])] * 2, factors=[1.0])
    assert n_unscaled == 0  # as they are, both too narrow
    # one drive needs every σ doubled, the other every σ halved: no rescaling serves both
    q, n_in, cover = tr.best_per_dof_scales([drive([2.0, 2.0, 2.0]), drive([0.5, 0.5, 0.5])],
                                            factors=grid)  # fmt: skip
    assert n_in == 1 and len(cover) == 2
    with pytest.raises(ValueError, match=r"drive 1: expected \(F, 3\)"):
        tr.best_per_dof_scales([drive([1.0, 1.0, 1.0]), np.ones((5, 2))])
    with pytest.raises(ValueError, match="drive 0 has no usable frame"):
        tr.best_per_dof_scales([np.full((4, 3), np.nan)])
    with pytest.raises(ValueError, match="factors must be"):
        tr.best_per_dof_scales([drive([1.0, 1.0, 1.0])], factors=[1.0, -1.0])


def test_coverage_bound_command_reads_closed_loop_records(tmp_path, capsys):
    from experiments import coverage_bound as cb

    rng = np.random.default_rng(16)

    def record(path, sigmas, warmup=10, n=310):
        drives = []
        for k, sig in enumerate(sigmas):
            e = rng.normal(size=(n, 3)) * np.asarray(sig)
            err = {f: e[:, i].tolist() for i, f in enumerate(cb.FIELDS)}
            err["lon_m"][3] = None  # a skipped frame (inside the warm-up)
            drives.append({"day": "2000_01_01", "drive": f"d{k}", "coverage_95": 0.5,
                           "errors": {"closed_loop": err},
                           "closed_loop_sigma": {f: [1.0] * n for f in cb.FIELDS}})  # fmt: skip
        path.write_text(json.dumps({"warmup_frames": warmup, "per_drive": drives}))
        return path

    a = record(tmp_path / "a.json", [[2.0, 1.0, 1.0]])
    b = record(tmp_path / "b.json", [[2.0, 1.0, 1.0], [1.0, 1.0, 1.0]])
    rec = json.loads(b.read_text())
    rec["per_drive"][1]["coverage_95"] = None  # how the strict JSON writes an undefined one
    b.write_text(json.dumps(rec))
    out = cb.run([str(a), str(b)])
    assert math.isnan(out["drives"][2]["coverage_95"])
    assert [len(r["q_band"]) for r in out["drives"]] == [2, 2, 2]
    assert out["drives"][0]["drive"] == f"{a}: 2000_01_01/d0"
    assert out["drives"][0]["coverage_95_sigmas"] < 0.8  # σ 2× too narrow in lon
    q_lo, q_hi = out["drives"][2]["q_band"]
    assert q_lo < 1.0 < q_hi  # the consistent drive needs no factor
    assert out["one_factor"]["in_band"] in (1, 2) and out["per_dof"]["in_band"] >= 1
    text = capsys.readouterr().out
    assert "one factor for all 3 drives" in text and "per-DoF factors (lon, lat, heading)" in text
    # what is not such a record is refused, naming the file
    (tmp_path / "bad.json").write_text(json.dumps({"per_drive": []}))
    with pytest.raises(SystemExit, match="bad.json: not a closed-loop record"):
        cb.run([str(tmp_path / "bad.json")])
    (tmp_path / "broken.json").write_text("{")
    with pytest.raises(SystemExit, match="broken.json: cannot read"):
        cb.run([str(tmp_path / "broken.json")])
    with pytest.raises(SystemExit, match="--band"):
        cb.run([str(a), "--band", "0.98", "0.9"])
    empty = json.loads(a.read_text())
    empty["per_drive"][0]["closed_loop_sigma"]["lat_m"] = [None] * 310
    (tmp_path / "empty.json").write_text(json.dumps(empty))
    with pytest.raises(SystemExit, match="empty.json: 2000_01_01/d0: no frame with a finite"):
        cb.run([str(tmp_path / "empty.json")])


def test_scale_covariance_per_dof_keeps_the_correlations():
    C = np.array([[4.0, 1.0, 0.2], [1.0, 1.0, 0.1], [0.2, 0.1, 0.25]])
    assert np.allclose(tr.scale_covariance(C, 3.0), 3.0 * C)
    S = tr.scale_covariance(C, (4.0, 9.0, 1.0))
    assert np.allclose(np.diag(S), np.diag(C) * (4.0, 9.0, 1.0))
    corr = lambda M: M / np.sqrt(np.outer(np.diag(M), np.diag(M)))  # noqa: E731
    assert np.allclose(corr(S), corr(C))
    assert np.allclose(tr.scale_covariance(np.stack([C, 2 * C]), (4.0, 9.0, 1.0))[1], 2 * S)


@pytest.mark.parametrize("recorded", [None, "best", "latest", "newest"])
def test_the_tracker_takes_the_checkpoint_each_run_evaluated(tmp_path, monkeypatch, recorded):
    """``--run-dir``, ``--track-run-dir`` and ``--mid-run-dir`` load the checkpoint the run's
    evaluation recorded (``eval.checkpoint``; the cpu demo and the dense-search beyond variants
    record ``latest``), ``best`` for a record without one; anything else is refused, naming it."""
    from experiments import sequence as exp
    from hiacc_jax.config import ModelConfig
    from hiacc_jax.inference import Localizer

    rec = {"data": {"sat_side_px": 128, "grd_hw": [32, 128], "preset": "default"}}
    if recorded is not None:
        rec["eval"] = {"checkpoint": recorded}
    (tmp_path / "config.json").write_text(json.dumps(rec))
    asked = []

    def fake(run_dir, which="best"):
        asked.append((Path(run_dir), which))
        return types.SimpleNamespace(config=ModelConfig(), checkpoint=f"{which} checkpoint, step 7")

    monkeypatch.setattr(Localizer, "from_checkpoint", staticmethod(fake))
    sizes = {"sat_side_px": 128, "grd_hw": (32, 128)}
    if recorded == "newest":
        with pytest.raises(SystemExit, match="eval.checkpoint='newest'"):
            exp.load_track_model(tmp_path, sizes, "m")
        with pytest.raises(SystemExit, match="eval.checkpoint='newest'"):
            exp.load_model(exp.parse_args(["--run-dir", str(tmp_path)]))
        assert asked == []
        return
    want = recorded or "best"
    _, what = exp.load_track_model(tmp_path, sizes, "m", "--mid-run-dir", "mid-range model 0")
    assert asked == [(tmp_path, want)] and f"({want} checkpoint, step 7, trained lon ±" in what
    _, got_sizes, run_dir, what = exp.load_model(exp.parse_args(["--run-dir", str(tmp_path)]))
    assert asked[1] == (tmp_path, want) and what == f"run {tmp_path} ({want} checkpoint, step 7)"
    assert got_sizes["grd_hw"] == (32, 128)


def test_track_run_dir_must_match_the_first_models_sizes(tmp_path):
    from experiments import sequence as exp

    (tmp_path / "config.json").write_text(
        json.dumps({"data": {"sat_side_px": 128, "grd_hw": [32, 128]}})
    )
    sizes = {"sat_side_px": 256, "grd_hw": (64, 256)}
    with pytest.raises(SystemExit, match=r"\(128, \(32, 128\)\) differ .* \(256, \(64, 256\)\)"):
        exp.load_track_model(tmp_path, sizes, "m")
    (tmp_path / "not_a_run").mkdir()
    with pytest.raises(SystemExit, match="no config.json"):
        exp.load_track_model(tmp_path / "not_a_run", sizes, "m")
    with pytest.raises(SystemExit, match="no such directory"):
        exp.load_track_model(tmp_path / "missing", sizes, "m")
    with pytest.raises(SystemExit, match="--track-run-dir is for --closed-loop"):
        exp.run(["--raw-rgb", "--track-run-dir", str(tmp_path)])
    with pytest.raises(SystemExit, match="--mid-run-dir is for a --track-run-dir model"):
        exp.run(["--raw-rgb", "--closed-loop", "--mid-run-dir", str(tmp_path)])
    with pytest.raises(SystemExit, match="--mid-run-dir .*: satellite side / ground size"):
        exp.load_track_model(tmp_path, sizes, "m", "--mid-run-dir", "mid-range model 0")
    with pytest.raises(SystemExit, match="--odometry-error-frames is for --odometry-error-sigma"):
        exp.run(["--raw-rgb", "--closed-loop", "--odometry-error-frames", "10", "10"])
    with pytest.raises(SystemExit, match="--mid-dense is for --mid-run-dir models"):
        exp.run(["--raw-rgb", "--closed-loop", "--track-run-dir", str(tmp_path), "--mid-dense"])
    with pytest.raises(SystemExit, match=r"--mid-dense \[-1, 1\]: not an index into the 1"):
        exp.run(["--raw-rgb", "--closed-loop", "--track-run-dir", str(tmp_path),
                 "--mid-run-dir", str(tmp_path), "--mid-dense", "0", "1", "-1"])  # fmt: skip
    with pytest.raises(SystemExit, match="--no-full-model-tracking is for a --track-run-dir"):
        exp.run(["--raw-rgb", "--closed-loop", "--no-full-model-tracking"])
    with pytest.raises(SystemExit, match="--track-covariance-scale is for a --track-run-dir"):
        exp.run(["--raw-rgb", "--closed-loop", "--track-covariance-scale", "2"])
    with pytest.raises(SystemExit, match="--calibrate-closed-loop needs --closed-loop"):
        exp.run(["--raw-rgb", "--closed-loop", "--calibrate-closed-loop", "--calibrate-on", "val"])
    with pytest.raises(SystemExit, match="replaces --track-covariance-scale"):
        exp.run(["--raw-rgb", "--closed-loop", "--calibrate-closed-loop", "--calibrate-on", "val",
                 "--track-run-dir", str(tmp_path), "--track-covariance-scale", "2"])  # fmt: skip
    with pytest.raises(SystemExit, match="--coverage-passes must be >= 0"):
        exp.run(["--raw-rgb", "--closed-loop", "--coverage-passes", "1"])
    with pytest.raises(SystemExit, match="--coverage-scale is for --coverage-passes N"):
        exp.run(["--raw-rgb", "--closed-loop", "--coverage-scale", "filter"])
    for flag in ("--per-dof-correlation", "--closed-loop-kappa", "--fix-response", "--fix-bias"):
        with pytest.raises(SystemExit, match="--fix-bias are for --calibrate-closed-loop"):
            exp.run(["--raw-rgb", "--closed-loop", flag])
    for flag in ("--per-dof-correlation", "--closed-loop-kappa"):
        with pytest.raises(SystemExit, match="--fix-bias replaces --per-dof-correlation"):
            exp.run(["--raw-rgb", "--closed-loop", "--calibrate-closed-loop", "--calibrate-on",
                     "val", "--track-run-dir", str(tmp_path), "--fix-bias", flag])  # fmt: skip
    with pytest.raises(ValueError, match="track_kappa must be > 0"):
        tr.TrackerConfig(track_kappa=0.0)
    with pytest.raises(ValueError, match="three values > 0"):
        tr.TrackerConfig(track_kappa=(1.0, 2.0))
    with pytest.raises(ValueError, match="three values > 0"):
        tr.TrackerConfig(track_kappa=(1.0, float("nan"), 2.0))
    assert tr.TrackerConfig(track_kappa=np.array([1.0, 2.0, 3.0])).track_kappa == (1.0, 2.0, 3.0)


def test_tracker_config_checks_the_confirmation():
    with pytest.raises(ValueError, match="confirm_fixes=4 cannot exceed confirm_window=3"):
        tr.TrackerConfig(confirm_fixes=4, confirm_window=3)
    with pytest.raises(ValueError, match="confirm_fixes must be an int"):
        tr.TrackerConfig(confirm_fixes=2.0)
    with pytest.raises(ValueError, match="confirm_radius_m"):
        tr.TrackerConfig(confirm_radius_m=float("nan"))


# ----------------------------------------------------------------------------------------------
# python -m experiments.sequence --closed-loop, end to end on a tiny synthetic world


@pytest.fixture(scope="module")
def tiny_world_ortho(tmp_path_factory):
    from hiacc_jax.data.synthetic import write_dataset
    from hiacc_jax.data.synthetic.town import TownConfig

    root = tmp_path_factory.mktemp("world_ortho")
    write_dataset(root, frames=12, frames_per_drive=6, ground_scale=0.25,
                  split_fractions=(0.17, 0.5, 0.33), town=TownConfig(side_m=120.0, margin_m=55.0),
                  objects=False, photometric=False, orthophotos=True)  # fmt: skip
    return root


@pytest.mark.slow  # ~30 s: the whole command on a tiny world
def test_closed_loop_command_end_to_end(tiny_world_ortho, tmp_path):
    import json

    from experiments import sequence as exp
    from hiacc_jax.data.kitti_layout import read_png_rgb

    out = tmp_path / "out"
    argv = ["--raw-rgb", "--data-root", str(tiny_world_ortho), "--sat-side", "128", "--grd-hw",
            "64", "256", "--levels", "1", "2", "--n-iters", "4", "--batch-size", "3",
            "--covariance-scale", "100", "--closed-loop", "--warmup", "2", "--odometry-noise",
            "--region-levels-m", "20", "--region-levels-deg", "10",
            "--out", str(out), "--quiet"]  # fmt: skip
    r = exp.run(argv)
    assert r["synthetic"] and len(r["per_drive"]) == 1
    d = r["per_drive"][0]
    assert d["map"] == "orthophoto" and len(d["frames"]) == 6 and d["dense"][0]
    rows = r["table"]
    assert set(rows) == {"dead reckoning", "coarse priors + odometry", "open-loop fusion",
                         "closed-loop tracking"}  # fmt: skip
    assert all(v["n"] == 4 for v in rows.values())
    # dead reckoning starts at the truth: its first error is 0
    assert d["errors"]["dead_reckoning"]["lat_m"][0] == pytest.approx(0.0, abs=1e-6)
    rec = json.loads((out / "tracking_results.json").read_text())
    for name, row in rows.items():
        assert rec["table"][name] == pytest.approx(row)
    # |error| / σ per DoF: on record and in the report
    eos = rec["per_drive"][0]["error_over_sigma_q50_q95"]
    assert set(eos) == {"lon_m", "lat_m", "heading_deg"} and all(len(q) == 2 for q in eos.values())
    assert "closed-loop |error| / filter σ per drive" in (out / "tracking_report.txt").read_text()
    # the drive's coverage beside a consistent filter's range at its errors' correlation time
    pd0 = rec["per_drive"][0]
    lo, hi = pd0["coverage_95_consistent_10_90"]
    assert pd0["error_correlation_frames"] >= 0 and 0 <= lo <= hi <= 1
    assert "pooled over 1 drive(s)" in (out / "tracking_report.txt").read_text()
    # and how often a consistent filter would put the drive in the band at that correlation time
    p_in = pd0["coverage_95_consistent_in_band_90_98"]
    assert p_in == pytest.approx(
        tr.consistent_in_band_probability(pd0["error_correlation_frames"], 6 - 2)[0]
    )
    assert f"in 0.90–0.98 with probability {p_in:.2f}" in (out / "tracking_report.txt").read_text()
    assert "would put all 1 drive(s) in 0.90–0.98" in (out / "tracking_report.txt").read_text()
    assert rec["command"][3:] == argv
    assert len(rec["per_drive"][0]["closed_loop"]) == 6
    # the no-fix baseline starts at the first frame's coarse prior (the open-loop track's)
    po = np.array(rec["per_drive"][0]["priors_and_odometry"])
    assert po.shape == (6, 3) and np.all(np.isfinite(po))
    assert po[0] == pytest.approx(rec["per_drive"][0]["search_centre"][0], abs=1e-9)  # lost at 0
    # every frame's search centre and the tracker's settings are on record
    assert len(rec["per_drive"][0]["search_centre"]) == 6
    assert rec["tracker"]["confirm_fixes"] == 2
    # the 3-DoF ellipsoid's and the position ellipse's coverage, per drive and in the report
    assert len(rec["coverage_95_position"]) == 1 and 0.0 <= rec["coverage_95_position"][0] <= 1.0
    assert rec["per_drive"][0]["coverage_95_position"] == rec["coverage_95_position"][0]
    report = (out / "tracking_report.txt").read_text()
    assert "position only (95 % ellipse)" in report
    # one closed-loop row and one no-fix row per drive, with its first fix
    drive = rec["per_drive"][0]["drive"]
    rows_d = [ln for ln in report.splitlines() if ln.strip().startswith(drive)]
    assert len(rows_d) == 2 and "first fix" in rows_d[0] and "coarse priors" in rows_d[1]
    assert "closed-loop tracking" in (out / "tracking_report.txt").read_text()
    assert len(r["figures"]) == 2
    for f in r["figures"]:
        img = read_png_rgb(f, "figure")
        assert img.shape[0] > 300 and img.std() > 10
    assert not any(rec["per_drive"][0]["prior_fused"]) and not rec["fuse_coarse_prior"]
    # the same with every frame's coarse prior fused: on record per frame
    out2 = tmp_path / "out_fused"
    argv2 = [*argv[: argv.index("--out")], "--fuse-coarse-prior", "--border-fraction", "0.9",
             "--region-sigma-cap", "1.5", "--odometry-error-sigma", "0.02", "0.2",
             "--out", str(out2), "--quiet"]  # fmt: skip
    r2 = exp.run(argv2)
    rec2 = json.loads((out2 / "tracking_results.json").read_text())
    assert rec2["fuse_coarse_prior"] and all(rec2["per_drive"][0]["prior_fused"])
    # the border rule, off by default, is on record with the tracker's settings
    assert rec["tracker"]["border_fraction"] is None and rec2["tracker"]["border_fraction"] == 0.9
    assert rec["tracker"]["region_sigma_cap"] is None
    assert rec2["tracker"]["region_sigma_cap"] == 1.5
    assert len(r2["per_drive"][0]["reacquired"]) == 6
    assert "coarse priors fused" in (out2 / "tracking_report.txt").read_text()
    # the odometry-error states: settings, per-frame estimates, the line with what was needed
    assert rec["tracker"]["odometry_error_sigma"] is None
    assert rec2["tracker"]["odometry_error_sigma"] == [0.02, 0.2]
    assert rec2["tracker"]["odometry_error_frames"] == [3000.0, 3000.0]
    est = rec2["per_drive"][0]["odometry_correction_scale_yaw_rate_deg_s"]
    assert len(est) == 6 and all(v is None for v in rec["per_drive"][0][
        "odometry_correction_scale_yaw_rate_deg_s"][-1])  # fmt: skip
    assert all(np.isfinite(v) for v in est[-1])
    needed = rec2["per_drive"][0]["odometry_correction_needed"]
    assert needed == rec["per_drive"][0]["odometry_correction_needed"] and len(needed) == 2
    assert "odometry corrections at the last frame" in (out2 / "tracking_report.txt").read_text()
    assert "odometry corrections" not in (out / "tracking_report.txt").read_text()


@pytest.mark.slow  # ~1-2 min each: a 1-step model, a 90-frame world, the calibrated closed loop
@pytest.mark.parametrize("coverage_scale",
                         ["kappa", "filter", "position-heading", "lon-lat-heading"])
def test_calibrated_closed_loop_command_end_to_end(tmp_path, coverage_scale):
    """``--calibrate-closed-loop --closed-loop-kappa --coverage-passes 1`` with a second model:
    the calibration passes run on the calibration list's drives, their κ, τ and coverage scale
    are on record, and the tracking model's κ per DoF is the one the report prints; with
    ``--coverage-scale filter`` the pass scaled the closed loop's process noise too, and the
    baselines kept the given one."""
    from conftest import TINY_WORLD_AND_MODEL

    from experiments import kitti as kitti_cli
    from experiments import sequence as exp
    from hiacc_jax.data.synthetic import write_dataset
    from hiacc_jax.data.synthetic.town import TownConfig

    run = tmp_path / "run"
    kitti_cli.run(["train", "--cache-dir", str(tmp_path / "cache"), "--run-dir", str(run),
                   "--quiet", *TINY_WORLD_AND_MODEL, "train.batch_size=1", "train.max_steps=1",
                   "train.eval_batch_size=2", "train.val_fraction=0.3", "eval.batch_size=2",
                   "eval.untrained_baseline=false", 'eval.splits=["test1"]'])  # fmt: skip
    root = tmp_path / "world"
    write_dataset(root, frames=90, frames_per_drive=30, ground_scale=0.25,
                  split_fractions=(0.34, 0.33, 0.33), town=TownConfig(side_m=160.0, margin_m=55.0),
                  objects=False, photometric=False, orthophotos=True)  # fmt: skip
    out = tmp_path / "out"
    argv = ["--run-dir", str(run), "--track-run-dir", str(run), "--data-root", str(root),
            "--split", "test2", "--calibrate-on", str(root / "test1_files.txt"),
            "--closed-loop", "--fuse-coarse-prior", "--calibrate-closed-loop",
            "--closed-loop-kappa", "--coverage-passes", "1", "--warmup", "2",
            "--mid-run-dir", str(run), "--mid-dense", "--max-ambiguity", "0.7",
            "--batch-size", "3", "--out", str(out), "--quiet",
            "--coverage-scale", coverage_scale]  # fmt: skip
    r = exp.run(argv)
    rec = json.loads((out / "tracking_results.json").read_text())
    # the mid-range model (here the same run: the tracking model, of the same ranges, fits
    # first) has its own κ·τ, calibrated at its region, and its frames on record
    # (one κ; three, lon / lat / heading, once a position-heading or lon-lat-heading pass
    # scaled it)
    split = coverage_scale in ("position-heading", "lon-lat-heading")
    (mk,) = rec["tracker"]["mid_kappa"]
    mk = np.atleast_1d(mk)
    assert len(mk) == (3 if split else 1)
    assert np.all(np.isfinite(mk) & (mk > 0)) and "mid-range model 0" in rec["correlation_time"]
    assert rec["per_drive"][0]["mid_model"] == [-1] * 30
    # --mid-dense: its κ calibrated with the dense search, on record and in the report
    assert rec["tracker"]["mid_dense"] == [True] and rec["tracker"]["max_ambiguity"] == 0.7
    amb = rec["per_drive"][0]["refined_ambiguity"]
    assert len(amb) == 30 and all(v is None or 0.0 <= v <= 1.0 for v in amb)
    assert len(r["per_drive"]) == 1 and len(rec["per_drive"][0]["closed_loop"]) == 30
    # one coverage pass: the coverage it saw on the calibration drive and its scale
    (cs,) = rec["coverage_scales"]
    assert len(cs["coverage_before"]) == 1 and 0.0 <= cs["coverage_before"][0] <= 1.0
    assert math.isfinite(cs["scale"]) and cs["scale"] > 0 and cs["scaled"] == coverage_scale
    given, used = rec["kalman_baselines"], rec["kalman"]
    assert given["sigma_velocity_mps"] == 0.1  # the command line's default
    whole = coverage_scale != "kappa"  # position-heading: each part by its own factor
    if coverage_scale != "lon-lat-heading":
        assert cs["scale_lat"] == cs["scale"]
    # what is the same along and across the heading: by the lon and lat factors' geometric mean
    root_q = (cs["scale"] * cs["scale_lat"]) ** 0.25 if whole else 1.0
    root_qh = math.sqrt(cs["scale_heading"]) if whole else 1.0
    if not split:
        assert cs["scale_heading"] == cs["scale"]
    for name in ("sigma_velocity_mps", "sigma_walk_m"):
        assert used[name] == pytest.approx(given[name] * root_q, rel=1e-12)
    for name in ("sigma_yaw_rate_radps", "sigma_walk_rad"):
        assert used[name] == pytest.approx(given[name] * root_qh, rel=1e-12)
    # the tracking model's κ: three values (lon, lat, heading), each its DoF's closed-loop κ
    # times its correlation time, times the coverage scale
    tk = rec["tracker"]["track_kappa"]
    tau = rec["correlation_time"]["tracking model"]
    assert len(tk) == 3 and len(tau) == 3 and all(t >= 1.0 for t in tau)
    assert all(math.isfinite(v) and v > 0 for v in tk)
    report = (out / "tracking_report.txt").read_text()
    assert "(lon, lat, heading)" in report and "closed-loop tracking" in report
    assert "mid-range model 0" in report and "; dense search)" in report


def test_lost_runs_start_at_the_first_fix():
    from types import SimpleNamespace

    from experiments import sequence as exp

    acc = np.array([0, 0, 0, 1, 1, 0, 0, 1, 0], bool)  # acquisition 3 frames, then 2 and 1 missed
    res = SimpleNamespace(accepted=acc)
    assert exp._first_fix(res) == 3 and exp._lost_runs(res) == [2, 1]
    res = SimpleNamespace(accepted=np.zeros(5, bool))
    assert exp._first_fix(res) is None and exp._lost_runs(res) == []


def test_offset_response_measures_how_far_the_fixes_follow_the_truth():
    rng = np.random.default_rng(11)
    o = rng.uniform(-1.5, 1.5, (400, 3))
    e = o * np.array([1.0, 0.2, 0.0]) + rng.normal(size=(400, 3)) * 0.05
    e[3] = np.nan
    st = tr.offset_response(o, e)
    assert st["lon"]["slope"] == pytest.approx(1.0, abs=0.03)
    assert st["lat"]["slope"] == pytest.approx(0.2, abs=0.03)
    assert st["heading"]["slope"] == pytest.approx(0.0, abs=0.03)
    assert st["lon"]["n"] == 399
    # a fix that follows the truth beats "no offset" nearly always; one that stays at the
    # centre is the no-offset answer (its error is the offset's own size)
    assert st["lon"]["fix_better"] > 0.9 and st["heading"]["fix_better"] < 0.6
    ok = np.isfinite(e[:, 2])
    assert st["heading"]["zero_error_median"] == pytest.approx(np.median(np.abs(o[ok, 2])))
    assert st["heading"]["fix_error_median"] == pytest.approx(
        np.median(np.abs(e[ok, 2] - o[ok, 2])))  # fmt: skip
    with pytest.raises(ValueError, match="differ"):
        tr.offset_response(o, e[:10])


@pytest.mark.slow  # ~30 s: raw RGB on the tiny world's test2 frames, LM and dense
def test_fix_response_command_end_to_end(tiny_world_ortho, tmp_path):
    import json

    from experiments import fix_response as exp

    out = tmp_path / "fr"
    argv = ["--raw-rgb", "--data-root", str(tiny_world_ortho), "--sat-side", "128", "--grd-hw",
            "64", "256", "--levels", "1", "2", "--n-iters", "2", "--split", "test2",
            "--every", "1", "--offset-m", "1.0", "--out", str(out), "--quiet"]  # fmt: skip
    with pytest.raises(SystemExit, match="need >= 10"):  # the tiny world's few test2 frames
        exp.run(argv)
    with pytest.raises(SystemExit, match="--offset-m must be > 0"):
        exp.run([*argv, "--offset-m", "0"])
    with pytest.raises(SystemExit, match="one of --run-dir and --raw-rgb"):
        exp.run(argv[1:])
    r = exp.run([*argv, "--draws", "4"])
    assert r["n"] >= 10
    rec = json.loads((out / "fix_response.json").read_text())
    assert set(rec["stats"]) == {"lm", "dense"} and len(rec["offsets"]) == r["n"]
    for mode, st in rec["stats"].items():
        assert set(st) == {"lon", "lat", "heading"}
        o, e = np.array(rec["offsets"]), np.array(rec["estimates"][mode])
        assert np.abs(o[:, :2]).max() <= 1.0 and np.abs(o[:, 2]).max() <= 3.0
        # the table is the statistic of the recorded offsets and estimates
        assert st["lat"] == pytest.approx(tr.offset_response(o, e)["lat"])
    assert rec["region"] == {"lon_m": 2.5, "lat_m": 2.5, "heading_deg": 5.0}
    assert "fix better" in (out / "fix_response.txt").read_text()
