"""Metrics on hand-made predictions with known answers (spec §11)."""

import csv
import json
import math

import numpy as np
import pytest

from hiacc_jax.eval import metrics as M
from hiacc_jax.pose import PoseScale

# Power-of-two ranges make normalised → metric conversions exact, so strict-< boundaries are exact.
EXACT = PoseScale(lon_m=16.0, lat_m=32.0, heading_deg=8.0)


def _pose(lon_m, lat_m, deg, r=EXACT):
    return np.array([lon_m / r.lon_m, lat_m / r.lat_m, deg / r.heading_deg])


def test_angle_error_wraps_at_180():
    got = M.angle_error_deg(
        np.array([179.0, -179.0, 350.0, 10.0, 180.0, 540.0, 0.0]),
        np.array([-179.0, 179.0, 10.0, 350.0, 0.0, 0.0, -200.0]),
    )
    np.testing.assert_allclose(got, [2.0, 2.0, 20.0, 20.0, 180.0, 180.0, 160.0], atol=1e-12)


def test_lateral_longitudinal_swapped_on_purpose_come_out_different():
    # Only the longitudinal component (ŝu, index 0) is wrong, by 10 m; lateral is exact.
    gt = np.zeros((4, 3))
    pred = gt.copy()
    pred[:, 0] = 0.5  # 10 m along the heading with the default 20 m range
    s, e = M.evaluate(pred, gt)
    np.testing.assert_allclose(e["longitudinal_m"], 10.0)
    np.testing.assert_allclose(e["lateral_m"], 0.0)
    assert s["lateral_within_1m_pct"] == 100.0
    assert s["longitudinal_within_1m_pct"] == 0.0
    assert s["longitudinal_within_5m_pct"] == 0.0
    assert s["mean_longitudinal_m"] == pytest.approx(10.0)
    assert s["mean_lateral_m"] == 0.0
    # The swapped situation must give the mirrored numbers.
    pred2 = gt.copy()
    pred2[:, 1] = 0.5
    s2 = M.summarize(M.per_sample_errors(pred2, gt))
    assert s2["lateral_within_1m_pct"] == 0.0 and s2["longitudinal_within_1m_pct"] == 100.0
    # Ranges are applied per axis: a lat range of 40 m doubles the lateral error only.
    r = M.DEFAULT_SCALE._replace(lon_m=20.0, lat_m=40.0)
    e3 = M.per_sample_errors(pred2, gt, r)
    np.testing.assert_allclose(e3["lateral_m"], 20.0)
    np.testing.assert_allclose(M.per_sample_errors(pred, gt, r)["longitudinal_m"], 10.0)


def test_exact_percentages_means_medians_and_strict_boundary():
    # (lon err m, lat err m, angle err deg) per sample; boundaries 1, 3, 5 hit exactly.
    errs = [(0.5, 1.0, 1.0), (2.0, 0.5, 0.5), (6.0, 3.0, 4.0), (0.0, 5.0, 6.0)]
    gt = np.stack([_pose(2.0, -4.0, 8.0 * 0.25)] * 4)
    pred = np.stack([gt[i] + _pose(*errs[i]) for i in range(4)])
    s, e = M.evaluate(pred, gt, EXACT)
    np.testing.assert_array_equal(e["lateral_m"], [1.0, 0.5, 3.0, 5.0])
    np.testing.assert_array_equal(e["longitudinal_m"], [0.5, 2.0, 6.0, 0.0])
    np.testing.assert_array_equal(e["angle_deg"], [1.0, 0.5, 4.0, 6.0])
    # strict <: an error of exactly 1 m / 1° is not "within 1"
    assert s["lateral_within_1m_pct"] == 25.0
    assert s["lateral_within_3m_pct"] == 50.0
    assert s["lateral_within_5m_pct"] == 75.0
    assert s["longitudinal_within_1m_pct"] == 50.0
    assert s["longitudinal_within_3m_pct"] == 75.0
    assert s["longitudinal_within_5m_pct"] == 75.0
    assert s["angle_within_1deg_pct"] == 25.0
    assert s["angle_within_3deg_pct"] == 50.0
    assert s["angle_within_5deg_pct"] == 75.0
    # joint: lateral < d and angle < t for (1,1), (3,3), (5,5)
    assert s["lateral_and_angle_within_1m_1deg_pct"] == 25.0  # sample 1 only
    assert s["lateral_and_angle_within_3m_3deg_pct"] == 50.0  # samples 0, 1
    assert s["lateral_and_angle_within_5m_5deg_pct"] == 75.0  # lateral 5.0 of sample 3 fails
    dist = np.hypot([1.0, 0.5, 3.0, 5.0], [0.5, 2.0, 6.0, 0.0])
    np.testing.assert_allclose(e["distance_m"], dist)
    assert s["distance_within_5m_pct"] == 50.0  # 1.118, 2.06 ; 6.7 and 5.0 (boundary) fail
    assert s["mean_lateral_m"] == pytest.approx(9.5 / 4)
    assert s["median_lateral_m"] == pytest.approx(2.0)
    assert s["mean_longitudinal_m"] == pytest.approx(8.5 / 4)
    assert s["median_longitudinal_m"] == pytest.approx(1.25)
    assert s["mean_angle_deg"] == pytest.approx(11.5 / 4)
    assert s["median_angle_deg"] == pytest.approx(2.5)
    assert s["mean_distance_m"] == pytest.approx(dist.mean())
    assert s["median_distance_m"] == pytest.approx(np.median(dist))
    assert s["num_samples"] == 4.0


def test_joint_metric_counts_each_pair():
    # sample 0: lat 1 (not < 1): fails (1,1), passes (3,3); sample 1 passes all pairs.
    errs = [(0.0, 1.0, 1.0), (0.0, 0.5, 0.5), (0.0, 0.5, 4.0), (0.0, 4.0, 0.5)]
    gt = np.zeros((4, 3))
    pred = np.stack([_pose(*x) for x in errs])
    s = M.summarize(M.per_sample_errors(pred, gt, EXACT))
    assert s["lateral_and_angle_within_1m_1deg_pct"] == 25.0
    assert s["lateral_and_angle_within_3m_3deg_pct"] == 50.0
    assert s["lateral_and_angle_within_5m_5deg_pct"] == 100.0


def test_init_counterparts_are_errors_of_the_zero_prediction():
    gt = np.stack([_pose(-2.0, 0.5, -4.0), _pose(4.0, -6.0, 2.0), _pose(0.0, 0.0, 0.5)])
    pred = np.zeros_like(gt)  # the zero prediction: pred and init must coincide
    s, e = M.evaluate(np.full_like(gt, 0.1), gt, EXACT)
    np.testing.assert_array_equal(e["init_lateral_m"], [0.5, 6.0, 0.0])
    np.testing.assert_array_equal(e["init_longitudinal_m"], [2.0, 4.0, 0.0])
    np.testing.assert_array_equal(e["init_angle_deg"], [4.0, 2.0, 0.5])
    np.testing.assert_allclose(e["init_distance_m"], [math.hypot(2, 0.5), math.hypot(4, 6), 0.0])
    assert s["init_lateral_within_1m_pct"] == pytest.approx(200 / 3)
    assert s["init_angle_within_1deg_pct"] == pytest.approx(100 / 3)
    s0 = M.summarize(M.per_sample_errors(pred, gt, EXACT))
    for k in (
        "lateral_within_3m_pct",
        "mean_distance_m",
        "median_angle_deg",
        "angle_within_3deg_pct",
    ):
        assert s0[k] == s0["init_" + k]
    # the init heading error wraps like the prediction's: q* = -170 deg of a 360 range
    r = M.DEFAULT_SCALE._replace(heading_deg=360.0)
    e2 = M.per_sample_errors(np.zeros((1, 3)), np.array([[0.0, 0.0, 200.0 / 360.0]]), r)
    np.testing.assert_allclose(e2["init_angle_deg"], 160.0)


def test_camera_position_error_of_a_pure_heading_error():
    # gt: 20 m ahead of the centre, heading 0; pred: same parameters, heading +5 deg.
    # Parameter errors are zero, but the camera moved by 2*20*sin(2.5 deg) on a circle.
    gt = np.array([[1.0, 0.0, 0.0]])
    pred = np.array([[1.0, 0.0, 0.5]])
    e = M.per_sample_errors(pred, gt)  # default 20 m / 20 m / 10 deg
    assert e["lateral_m"][0] == 0.0 and e["longitudinal_m"][0] == 0.0
    h = math.radians(5.0)
    np.testing.assert_allclose(e["camera_distance_m"], 40.0 * math.sin(h / 2), rtol=1e-12)
    np.testing.assert_allclose(e["camera_longitudinal_m"], 20.0 * (math.cos(h) - 1.0), rtol=1e-12)
    # h > 0 turns the heading CCW as displayed (towards -v), so the camera moves to the left (+).
    np.testing.assert_allclose(e["camera_lateral_m"], 20.0 * math.sin(h), rtol=1e-12)


def test_camera_position_error_vanishes_for_same_centre_other_heading():
    rng = np.random.default_rng(3)
    gt = rng.uniform(-1, 1, size=(16, 3))
    r = M.DEFAULT_SCALE
    gm = gt * [20, 20, 10]
    h_gt = np.deg2rad(gm[:, 2])
    # camera centre of gt (u right, v down), written out independently of the module
    cu = gm[:, 0] * np.cos(h_gt) - gm[:, 1] * np.sin(h_gt)
    cv = -(gm[:, 1] * np.cos(h_gt) + gm[:, 0] * np.sin(h_gt))
    h = h_gt + np.deg2rad(rng.uniform(-7, 7, size=16))
    # invert u = su c - sv s, -v = su s + sv c
    su = cu * np.cos(h) - cv * np.sin(h)
    sv = -cu * np.sin(h) - cv * np.cos(h)
    pred = np.stack([su / 20, sv / 20, np.rad2deg(h) / 10], axis=1)
    e = M.per_sample_errors(pred, gt, r)
    np.testing.assert_allclose(e["camera_distance_m"], 0.0, atol=1e-9)
    assert np.all(e["distance_m"] > 0.0)  # the parameter errors do see a shift
    # and a known offset along the gt heading shows up as longitudinal only
    fwd = np.stack([np.cos(h_gt), -np.sin(h_gt)], 1) * 2.0
    cu2, cv2 = cu + fwd[:, 0], cv + fwd[:, 1]
    su2 = cu2 * np.cos(h) - cv2 * np.sin(h)
    sv2 = -cu2 * np.sin(h) - cv2 * np.cos(h)
    e2 = M.per_sample_errors(np.stack([su2 / 20, sv2 / 20, pred[:, 2]], 1), gt, r)
    np.testing.assert_allclose(e2["camera_longitudinal_m"], 2.0, atol=1e-9)
    np.testing.assert_allclose(e2["camera_lateral_m"], 0.0, atol=1e-9)
    s = M.summarize(e2)
    assert s["camera_longitudinal_within_3m_pct"] == 100.0
    assert s["camera_longitudinal_within_1m_pct"] == 0.0
    assert s["camera_lateral_within_1m_pct"] == 100.0


def test_bad_input_is_rejected_with_a_clear_message():
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        M.per_sample_errors(np.zeros((3, 2)), np.zeros((3, 2)))
    with pytest.raises(ValueError, match="differ in shape"):
        M.per_sample_errors(np.zeros((3, 3)), np.zeros((2, 3)))
    with pytest.raises(ValueError, match="empty"):
        M.per_sample_errors(np.zeros((0, 3)), np.zeros((0, 3)))
    with pytest.raises(ValueError, match="non-finite"):
        M.per_sample_errors(np.array([[0, 0, np.nan]]), np.zeros((1, 3)))


def _two_summaries():
    gt = np.zeros((4, 3))
    p1 = np.stack(
        [_pose(0.5, 0.5, 0.5), _pose(2.0, 0.5, 2.0), _pose(4.0, 4.0, 4.0), _pose(9, 9, 9)]
    )
    s1 = M.summarize(M.per_sample_errors(p1, gt + _pose(0, 0, 0), EXACT))
    s2 = M.summarize(
        M.per_sample_errors(p1[::-1] * 0.0, np.stack([_pose(2.0, 0.5, 1.5)] * 4), EXACT)
    )
    return {"Test1": s1, "Test2": s2}


def test_paper_table_text_and_markdown():
    sums = _two_summaries()
    md = M.format_paper_table(sums, style="markdown")
    lines = md.strip().splitlines()
    assert lines[0].startswith("| split | rows | lat<1m | lat<3m | lat<5m | lon<1m")
    assert len(lines) == 2 + 4
    # Test1 pred row: lat 0.5,0.5,4,9 -> 50, 50, 75 ; lon 0.5,2,4,9 -> 25, 50, 75; az -> 25, 50, 75
    assert lines[3] == (
        "| Test1 | pred | 50.00 | 50.00 | 75.00 | 25.00 | 50.00 | 75.00 | 25.00 | 50.00 | 75.00 |"
    )
    # Test2 is the zero prediction, so both of its rows equal its init values: lat .5 lon 2 az 1.5
    assert lines[4] == (
        "| Test2 | init | 100.00 | 100.00 | 100.00 | 0.00 | 100.00 | 100.00 "
        "| 0.00 | 100.00 | 100.00 |"
    )
    assert lines[5].replace("pred", "init") == lines[4]
    txt = M.format_paper_table(sums, style="text", decimals=1)
    tl = txt.splitlines()
    assert tl[0].split()[:3] == ["split", "rows", "lat<1m"]
    assert tl[3].split() == [
        "Test1",
        "pred",
        "50.0",
        "50.0",
        "75.0",
        "25.0",
        "50.0",
        "75.0",
        "25.0",
        "50.0",
        "75.0",
    ]
    with pytest.raises(ValueError, match="style"):
        M.format_paper_table(sums, style="latex")
    with pytest.raises(KeyError, match="Test9"):
        M.format_paper_table({"Test9": {"num_samples": 1.0}})


def test_writers_roundtrip_and_are_atomic(tmp_path, monkeypatch):
    sums = _two_summaries()
    jpath = tmp_path / "out" / "results.json"
    M.write_results_json(jpath, {"config": {"seed": 1}, **sums, "nan": float("nan")})
    back = json.loads(jpath.read_text())
    assert back["Test1"]["lateral_within_1m_pct"] == sums["Test1"]["lateral_within_1m_pct"]
    assert back["config"] == {"seed": 1} and back["nan"] is None

    cpath = tmp_path / "results.csv"
    M.write_results_csv(cpath, sums)
    rows = list(csv.DictReader(cpath.read_text().splitlines()))
    assert [r["split"] for r in rows] == ["Test1", "Test2"]
    assert (
        float(rows[0]["longitudinal_within_5m_pct"]) == sums["Test1"]["longitudinal_within_5m_pct"]
    )

    gt = np.zeros((3, 3))
    pred = np.array([[0.1, 0.2, 0.3], [0.0, 0.0, 0.0], [-0.5, 0.25, 1.0]])
    e = M.per_sample_errors(pred, gt)
    spath = tmp_path / "per_sample.csv"
    M.write_per_sample_csv(spath, e, pred, gt, names=["a.png", "b.png", "c.png"])
    rows = list(csv.DictReader(spath.read_text().splitlines()))
    assert [r["name"] for r in rows] == ["a.png", "b.png", "c.png"]
    assert float(rows[2]["lateral_m"]) == e["lateral_m"][2]
    assert float(rows[0]["pred_sv_norm"]) == 0.2
    with pytest.raises(ValueError, match="2 names for 3"):
        M.write_per_sample_csv(spath, e, names=["a", "b"])

    # A crash while writing leaves the earlier file intact and no temporary file behind.
    before = jpath.read_text()

    def boom(*a, **k):
        raise OSError("disk full")

    monkeypatch.setattr(M.os, "replace", boom)
    with pytest.raises(OSError, match="disk full"):
        M.write_results_json(jpath, {"other": 1})
    assert jpath.read_text() == before
    assert sorted(p.name for p in jpath.parent.iterdir()) == ["results.json"]


def test_error_table_keeps_camera_errors_apart():
    gt = np.array([[1.0, 0.0, 0.0], [0.0, 0.5, 0.0]])
    pred = np.array([[1.0, 0.0, 0.5], [0.0, 0.5, 0.0]])  # sample 0: heading error only (5 deg)
    s = M.summarize(M.per_sample_errors(pred, gt))
    md = M.format_error_table({"Ford Log1": s}, style="markdown", decimals=3).splitlines()
    head = [c.strip() for c in md[0].strip("|").split("|")]
    row = dict(zip(head, [c.strip() for c in md[3].strip("|").split("|")], strict=True))
    assert row["split"] == "Ford Log1" and row["rows"] == "pred"
    assert row["mean lat"] == "0.000" and row["mean lon"] == "0.000"  # parameters: no error
    assert row["mean az°"] == "2.500" and row["median az°"] == "2.500"
    assert row["mean cam dist"] == f"{40 * math.sin(math.radians(2.5)) / 2:.3f}"
    assert row["mean cam lat"] == f"{20 * math.sin(math.radians(5)) / 2:.3f}"


def test_pose_from_reference_order():
    out = np.array([[0.1, 0.2, 0.3], [-0.4, 0.5, -0.6]])  # (ŝv, ŝu, θ̂) as the reference returns
    np.testing.assert_array_equal(
        M.pose_from_reference_order(out), [[0.2, 0.1, 0.3], [0.5, -0.4, -0.6]]
    )
    with pytest.raises(ValueError, match="ŝv, ŝu"):
        M.pose_from_reference_order(np.zeros((2, 2)))
