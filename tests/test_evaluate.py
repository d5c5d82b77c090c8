"""Evaluation: inputs, predictions (padding, order), metrics wiring, files, figure geometry."""

from __future__ import annotations

import json
import math
import os

import cv2
import jax
import numpy as np
import pytest

from hiacc_jax import parallel
from hiacc_jax.config import LMConfig, ModelConfig
from hiacc_jax.eval import figures, metrics, prediction, reports
from hiacc_jax.io import atomic_write_text
from hiacc_jax.models.localizer import init_model
from hiacc_jax.pose import PoseScale

TINY_MODEL = ModelConfig.compact(8, lm=LMConfig(n_iters=1))


class FakeReader:
    """A reader-shaped dataset of random images with known labels (no files)."""

    def __init__(self, n, side=64, grd_hw=(32, 128), seed=0):
        rng = np.random.default_rng(seed)
        self.sat = rng.random((n, side, side, 3), dtype=np.float32)
        self.grd = rng.random((n, *grd_hw, 3), dtype=np.float32)
        h, w = grd_hw
        self.K = np.array(
            [[0.55 * w, 0, (w - 1) / 2], [0, 0.55 * w, (h - 1) / 2], [0, 0, 1]], np.float32
        )
        self.pose = rng.uniform(-1, 1, (n, 3)).astype(np.float32)

    def __len__(self):
        return len(self.pose)

    def describe(self, i):
        return f"fake:{i}"

    def item(self, i, *, epoch=0):
        return {
            "sat": self.sat[i],
            "grd": self.grd[i],
            "K": self.K,
            "pose": self.pose[i],
            "path": f"fake/{i:04d}.png",
        }


def _predictions(gt, pred):
    n = len(gt)
    return prediction.Predictions(
        np.asarray(pred, float),
        np.asarray(gt, float),
        np.zeros((n, 3)),
        np.repeat(np.asarray(pred, float)[:, None], 3, axis=1),
        np.zeros(n, np.int32),
        np.zeros((n, 3)),
        [f"s{i}" for i in range(n)],
        1.0,
        1,
    )


# ----------------------------------------------------------------------------------------------
# inputs


def test_model_inputs_resize_and_keys():
    reader = FakeReader(2, side=128)
    reader.sat[0] = 0.25
    item = prediction.ModelInputs(reader, 64).item(0)
    assert item["sat"].shape == (64, 64, 3) and item["sat"].dtype == np.float32
    np.testing.assert_allclose(item["sat"], 0.25, atol=1e-6)  # area resize keeps a flat image
    assert set(parallel.MODEL_KEYS) <= set(item) and item["path"] == "fake/0000.png"
    assert prediction.ModelInputs(reader, None).item(1)["sat"].shape == (128, 128, 3)
    reader.sat = reader.sat[:, :, :100]
    with pytest.raises(ValueError, match="fake:0.*square"):
        prediction.ModelInputs(reader, 64).item(0)
    with pytest.raises(ValueError, match="sat_side_px"):
        prediction.ModelInputs(reader, 3)


# ----------------------------------------------------------------------------------------------
# metrics wiring (no network)


def test_evaluate_predictions_axes_are_not_swapped():
    """A 1 m longitudinal error (ŝu += 0.05 at 20 m range) must show as longitudinal, not lateral,
    and a 2° heading error (θ̂ += 0.2 at 10°) as azimuth."""
    gt = np.array([[0.1, -0.3, 0.2], [-0.5, 0.4, -0.1]])
    pred = gt + [0.05, 0.0, 0.0]
    s, _ = prediction.evaluate_predictions(_predictions(gt, pred), TINY_MODEL)
    assert s["mean_longitudinal_m"] == pytest.approx(1.0)
    assert s["mean_lateral_m"] == pytest.approx(0.0, abs=1e-9)
    assert s["lateral_within_1m_pct"] == 100 and s["longitudinal_within_1m_pct"] == 0
    pred = gt + [0.0, 0.0, 0.2]
    s, _ = prediction.evaluate_predictions(_predictions(gt, pred), TINY_MODEL)
    assert s["mean_angle_deg"] == pytest.approx(2.0)
    assert s["angle_within_1deg_pct"] == 0 and s["angle_within_3deg_pct"] == 100
    # the init (zero-motion) errors are those of the labels themselves
    assert s["init_mean_lateral_m"] == pytest.approx(np.mean(np.abs(gt[:, 1])) * 20)
    assert "loss" in s and s["seconds_per_batch"] == 1.0


def test_zero_motion_predictions_equal_init_rows():
    ds = prediction.ModelInputs(FakeReader(5), None)
    pred = prediction.zero_motion_predictions(ds, TINY_MODEL)
    s, _ = prediction.evaluate_predictions(pred, TINY_MODEL)
    for k in ("mean_lateral_m", "lateral_within_3m_pct", "angle_within_5deg_pct"):
        assert s[k] == s["init_" + k]
    np.testing.assert_allclose(pred.gt_pose, FakeReader(5).pose, rtol=1e-6)


# ----------------------------------------------------------------------------------------------
# the forward over a dataset


@pytest.fixture(scope="module")
def params():
    return init_model(TINY_MODEL, jax.random.PRNGKey(0))["params"]


def test_predict_pads_the_last_batch_and_keeps_order(params):
    ds = prediction.ModelInputs(FakeReader(3), None)
    mesh = parallel.make_mesh()
    fwd = prediction.make_forward(TINY_MODEL, mesh)
    assert prediction.make_forward(TINY_MODEL, mesh) is fwd  # one compilation per (model, mesh)
    rep = jax.device_put(params, parallel.replicated(mesh))
    pred = prediction.predict(fwd, rep, ds, TINY_MODEL, batch_size=2, mesh=mesh)
    assert (
        len(pred) == 3
        and pred.batches == 2
        and pred.names == [f"fake/{i:04d}.png" for i in range(3)]
    )
    assert pred.poses.shape == (3, TINY_MODEL.lm.n_steps, 3)
    np.testing.assert_array_equal(pred.poses[:, -1], pred.pred_pose)
    np.testing.assert_allclose(pred.gt_pose, FakeReader(3).pose, rtol=1e-6)
    # sample 2 alone (a padded batch) gives the same pose as in a full batch with sample 1
    solo = prediction.predict(
        fwd,
        rep,
        prediction.ModelInputs(_Subset(ds.dataset, [1, 2]), None),
        TINY_MODEL,
        batch_size=2,
        mesh=mesh,
    )
    np.testing.assert_allclose(solo.pred_pose, pred.pred_pose[1:], atol=1e-5)
    assert not np.allclose(pred.pred_pose, 0)  # the network did move the pose


class _Subset:
    def __init__(self, reader, idx):
        self.reader, self.idx = reader, idx

    def __len__(self):
        return len(self.idx)

    def item(self, i, *, epoch=0):
        return self.reader.item(self.idx[i], epoch=epoch)


def test_evaluate_splits_writes_every_file(params, tmp_path):
    splits = {
        "Test1": prediction.ModelInputs(FakeReader(3, seed=1), None),
        "Test2": prediction.ModelInputs(FakeReader(2, seed=2), None),
    }
    mesh = parallel.make_mesh()
    out = tmp_path / "eval"
    summaries = reports.evaluate_splits(
        jax.device_put(params, parallel.replicated(mesh)),
        TINY_MODEL,
        splits,
        out,
        batch_size=2,
        mesh=mesh,
        progress=False,
        figure_samples=2,
        config_record={"note": "test"},
    )
    assert set(summaries) == {"Test1", "Test2"}
    res = json.loads((out / "results.json").read_text())
    assert res["config"] == {"note": "test"}
    assert res["splits"]["Test1"]["num_samples"] == 3
    assert (out / "results.csv").read_text().splitlines()[0].startswith("split,")
    assert len((out / "results.csv").read_text().splitlines()) == 3
    rows = (out / "per_sample_test2.csv").read_text().splitlines()
    assert len(rows) == 3 and rows[1].split(",")[1] == "fake/0000.png"
    npz = np.load(out / "predictions_test1.npz")
    assert npz["poses"].shape == (3, TINY_MODEL.lm.n_steps, 3)
    img = cv2.imread(str(out / "figure_test1.png"))
    assert img is not None and img.shape[0] > 300 and img.std() > 10
    cdf = cv2.imread(str(out / "errors_test2.png"))
    assert cdf is not None and cdf.shape[1] > cdf.shape[0] and cdf.std() > 10
    table = (out / "table.txt").read_text()
    assert "Test1" in table and "lat<1m" in table and "median" in table
    # the files hold the compact and the wide tables, one init row per split
    assert "head<3° %" in table and "cam lat median m" in table
    for split in ("Test1", "Test2"):
        lines = [line.split() for line in table.splitlines() if line.startswith(split + " ")]
        assert [w[1] for w in lines] == ["init", "model"] * 3, split
    # the zero-motion evaluation needs no parameters and reproduces the init rows
    zm = reports.evaluate_splits(
        None, TINY_MODEL, splits, tmp_path / "zm", zero_motion=True, progress=False
    )
    assert zm["Test1"]["mean_lateral_m"] == summaries["Test1"]["init_mean_lateral_m"]
    # a second evaluation into the same folder is refused: the first one's files stay
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    with pytest.raises(ValueError, match="already holds results.json"):
        reports.evaluate_splits(None, TINY_MODEL, splits, out, zero_motion=True, progress=False)
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    reports.evaluate_splits(
        None, TINY_MODEL, splits, out, zero_motion=True, progress=False, overwrite=True
    )
    assert (
        json.loads((out / "results.json").read_text())["splits"]["Test1"]["mean_lateral_m"]
        == (summaries["Test1"]["init_mean_lateral_m"])
    )


def test_atomic_write_keeps_the_old_file_on_failure(tmp_path, monkeypatch):
    path = tmp_path / "r.txt"
    atomic_write_text(path, "old")

    def boom(*a, **k):
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", boom)
    with pytest.raises(OSError, match="disk full"):
        atomic_write_text(path, "new")
    assert path.read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["r.txt"]  # no temporary left behind


# ----------------------------------------------------------------------------------------------
# figure geometry


def test_pose_arrows_follow_the_pose_convention():
    """ŝu = 0.5 (10 m forward along +u), ŝv = 0.25 (5 m to the LEFT = −v), θ̂ = 1 (10° CCW as
    displayed: the arrow turns from +u towards −v)."""
    side = 256
    mpp = TINY_MODEL.sat_extent_m / side
    c = (side - 1) / 2
    tails, dirs = figures.pose_arrows_px(
        np.array([[0.5, 0.0, 0.0], [0.0, 0.25, 0.0], [0, 0, 1.0]]), side, TINY_MODEL
    )
    np.testing.assert_allclose(tails[0], [c + 10 / mpp, c], atol=1e-3)
    np.testing.assert_allclose(tails[1], [c, c - 5 / mpp], atol=1e-3)
    np.testing.assert_allclose(tails[2], [c, c], atol=1e-3)
    np.testing.assert_allclose(dirs[0], [1, 0], atol=1e-6)
    a = math.radians(10)
    np.testing.assert_allclose(dirs[2], [math.cos(a), -math.sin(a)], atol=1e-6)


def test_warp_at_the_true_pose_reproduces_a_rendered_ground_view():
    """The satellite image of a flat checkerboard warped into the camera at pose p equals the
    board seen from p; at another pose it does not (so the figure's warp uses the right pose)."""
    side = 128
    mpp = TINY_MODEL.sat_extent_m / side
    u = np.arange(side)
    board = (((u[:, None] * mpp // 4) + (u[None] * mpp // 4)) % 2).astype(np.float32)
    sat = np.repeat(board[..., None], 3, axis=2)
    grd_hw = (32, 128)
    K = np.array([[60.0, 0, 63.5], [0, 60.0, 15.5], [0, 0, 1]], np.float32)
    pose = np.array([0.2, -0.1, 0.5])
    s = figures.LocalizationSample(
        sat=sat,
        grd=np.zeros((*grd_hw, 3), np.float32),
        K=K,
        gt_pose=pose,
        init_pose=np.zeros(3),
        poses=pose[None],
    )
    warped, valid = figures.warp_satellite_to_ground(s, pose, TINY_MODEL)
    assert valid[-1].all() and not valid[0].any()  # ground below, sky above the horizon
    # ground truth by explicit ray casting of the bottom row's pixel centres
    pm = figures.metric_pose(pose, TINY_MODEL)
    h = float(pm[2])
    v_row = grd_hw[0] - 1
    cols = np.arange(grd_hw[1])
    x = (cols - K[0, 2]) / K[0, 0]
    y = (v_row - K[1, 2]) / K[1, 1]
    depth = TINY_MODEL.lm.camera_height_m / y
    xc, zc = x * depth, depth  # camera frame: x right, z forward
    # camera -> satellite: forward along (cos h, -sin h), right along (sin h, cos h) in (u, v)
    cu, cv = figures.pose_arrows_px(pose[None], side, TINY_MODEL)[0][0]
    uu = cu + (zc * math.cos(h) + xc * math.sin(h)) / mpp
    vv = cv + (-zc * math.sin(h) + xc * math.cos(h)) / mpp
    expect = board[
        np.clip(np.round(vv).astype(int), 0, side - 1),
        np.clip(np.round(uu).astype(int), 0, side - 1),
    ]
    got = warped[v_row, :, 0]
    inner = np.abs(got - 0.5) > 0.45  # away from the board's edges (bilinear blends there)
    assert inner.sum() > 40
    assert np.mean(np.abs(got[inner] - expect[inner]) < 0.5) > 0.97
    other, _ = figures.warp_satellite_to_ground(s, pose + [0.1, 0.1, 0.0], TINY_MODEL)
    assert np.mean(np.abs(other[v_row, :, 0][inner] - expect[inner]) < 0.5) < 0.8


def test_plot_localization_png_and_errors():
    reader = FakeReader(2)
    samples = [
        figures.LocalizationSample(
            sat=reader.sat[i],
            grd=reader.grd[i],
            K=reader.K,
            gt_pose=reader.pose[i],
            init_pose=np.zeros(3),
            poses=np.linspace(0, 1, 3)[:, None] * reader.pose[i],
            name=f"s{i}",
        )
        for i in range(2)
    ]
    png = figures.plot_localization(samples, TINY_MODEL, title="t")
    img = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
    assert img is not None and img.shape[0] > img.shape[1] * 0.5
    with pytest.raises(ValueError, match="at least one"):
        figures.plot_localization([], TINY_MODEL)
    bad = figures.LocalizationSample(
        sat=reader.sat[0][:, :10],
        grd=reader.grd[0],
        K=reader.K,
        gt_pose=np.zeros(3),
        init_pose=np.zeros(3),
        poses=np.zeros((1, 3)),
    )
    with pytest.raises(ValueError, match=r"\(A, A, 3\)"):
        figures.plot_localization([bad], TINY_MODEL)


def test_metrics_module_is_the_one_used():
    # evaluate_predictions must be the spec §11 metrics, not a re-implementation
    gt = np.array([[0.3, 0.2, 0.1]])
    pred = np.array([[0.1, 0.25, -0.2]])
    s, _ = prediction.evaluate_predictions(_predictions(gt, pred), TINY_MODEL)
    ref, _ = metrics.evaluate(pred, gt, PoseScale.of(TINY_MODEL.lm))
    for k, v in ref.items():
        assert s[k] == v


# ----------------------------------------------------------------------------------------------
# tables and figures of a report (issue 18)


def _summary(seed, n=20, noise=0.05, offset_seed=0):
    """A summary and the per-sample errors of predictions ``noise`` off known test offsets."""
    gt = np.random.default_rng(offset_seed).uniform(-1, 1, (n, 3))
    pred = gt + np.random.default_rng(seed).normal(0, noise, (n, 3))
    return metrics.evaluate(pred, gt, PoseScale.of(TINY_MODEL.lm))


def test_tables_state_the_prior_once_per_split_and_fit_100_columns():
    rows = {
        "Test1 untrained": _summary(1, noise=0.3)[0],
        "Test1 trained": _summary(2)[0],
        "Test1 trained dense": _summary(3)[0],
        "Test2 untrained": _summary(4, noise=0.3, offset_seed=9)[0],
        "Test2 trained": _summary(5, offset_seed=9)[0],
    }
    text = reports.format_tables(rows, "trained (cpu, best checkpoint, step 12); overrides: a=1")
    lines = text.splitlines()
    assert lines[0].startswith("trained (cpu, best checkpoint, step 12)")
    for split, labels in (
        ("Test1", ["init", "untrained", "trained", "trained dense"]),
        ("Test2", ["init", "untrained", "trained"]),
    ):
        got = [line[7:22].strip() for line in lines if line.startswith(split + " ")]
        assert got == labels * 3, (split, got)  # the compact table and the two wide ones
    compact = reports.format_tables(rows, wide=False)
    assert "cam lat" not in compact and "lat m" in compact and "head<1° %" in compact
    assert max(len(line) for line in compact.splitlines()) <= reports.CONSOLE_WIDTH
    assert "zero-motion prior" in compact and "'cam'" in compact  # the legend
    # the prior's values, in the model's columns, in the init row
    init = next(line for line in compact.splitlines() if line.startswith("Test2  init"))
    assert f"{rows['Test2 trained']['init_median_lateral_m']:.2f}" in init.split()
    # long split names (Ford logs) still fit: trailing share columns are dropped
    long = {f"2017-10-26-V2-Log{i} trained dense": _summary(i)[0] for i in range(2)}
    narrow = reports.format_summary_table(long)
    assert max(len(line) for line in narrow.splitlines()) <= reports.CONSOLE_WIDTH
    assert "lat m" in narrow and "lon<5m %" not in narrow
    # a model whose prior differs (other frames) gets its own init row
    mixed = {"Test1 a": _summary(1)[0], "Test1 b": _summary(1, offset_seed=3)[0]}
    labels = [line.split()[1] for line in reports.format_summary_table(mixed).splitlines()[3:]]
    assert labels == ["init", "init", "a", "b"]  # "init" and "init (b)" (split on spaces)
    assert "init (b)" in reports.format_summary_table(mixed)


def test_spread_picks_best_median_worst():
    err = np.array([5.0, 0.1, 3.0, 9.0, 1.0])
    assert reports.spread_picks(err, 3) == [(1, "best"), (2, "median"), (3, "worst")]
    assert reports.spread_picks(err, 2) == [(1, "best"), (3, "worst")]
    assert reports.spread_picks(err, 1) == [(1, "best")]
    assert [i for i, _ in reports.spread_picks(err, 9)] == [1, 4, 2, 0, 3]  # all, by error
    assert reports.spread_picks(err[:1], 3) == [(0, "best")]
    with pytest.raises(ValueError, match="non-empty"):
        reports.spread_picks(np.zeros(0), 3)


def _samples(n=3):
    reader = FakeReader(n)
    return [
        figures.LocalizationSample(
            sat=reader.sat[i],
            grd=reader.grd[i],
            K=reader.K,
            gt_pose=reader.pose[i],
            init_pose=np.zeros(3),
            poses=np.linspace(0.2, 0.9, 3)[:, None] * reader.pose[i],
            name=f"s{i}",
        )
        for i in range(n)
    ]


def test_localization_figure_panels_titles_scale_bar_and_markers():
    import matplotlib.pyplot as plt
    from matplotlib.offsetbox import AnchoredOffsetbox

    samples = _samples(3)
    fig = figures.localization_figure(samples, TINY_MODEL, title="t")
    try:
        main = fig.axes
        insets = [child for ax in main for child in ax.child_axes]
        assert len(main) == 6 and len(insets) == 3  # [satellite | ground] per sample, a zoom each
        assert all(main[2 * k].child_axes == [insets[k]] for k in range(3))
        scale = PoseScale.of(TINY_MODEL.lm)
        for k, s in enumerate(samples):
            ax = main[2 * k]
            err = metrics.per_sample_errors(s.poses[-1:], s.gt_pose[None], scale)
            title = ax.get_title()
            assert title.startswith(f"s{k}\n")
            assert f"lateral {err['lateral_m'][0]:.2f} m" in title
            assert f"longitudinal {err['longitudinal_m'][0]:.2f} m" in title
            assert f"heading {err['angle_deg'][0]:.2f}°" in title
            assert f"{err['init_lateral_m'][0]:.2f} m" in title  # the prior's
            bars = [a for a in ax.artists if isinstance(a, AnchoredOffsetbox)]
            assert len(bars) == 1  # the scale bar
            shapes = {
                line.get_label(): line.get_marker()
                for line in ax.get_lines()
                if not line.get_label().startswith("_")
            }
            assert shapes == {"iterate": ".", "init": "o", "truth": "*", "final": "X"}
            # the zoom is centred on the truth and smaller than the tile
            tu = figures.pose_arrows_px(s.gt_pose[None], s.sat.shape[0], TINY_MODEL)[0][0, 0]
            x0, x1 = insets[k].get_xlim()
            assert x0 < tu < x1 and (x1 - x0) < s.sat.shape[0] / 2
    finally:
        plt.close(fig)


def test_error_cdf_figure_prior_against_model():
    import matplotlib.pyplot as plt

    _, errors = _summary(1, n=30)
    fig = figures.error_cdf_figure(errors, title="run Test1")
    try:
        assert len(fig.axes) == 3
        for ax, key in zip(fig.axes, ("lateral_m", "longitudinal_m", "angle_deg"), strict=True):
            lines = ax.get_lines()
            assert [line.get_label().split(",")[0] for line in lines] == [
                "prior (zero motion)",
                "model",
            ]
            x, y = lines[1].get_data()
            np.testing.assert_allclose(np.sort(x), np.sort(errors[key]))
            assert y[-1] == pytest.approx(100.0)
            assert f"median {np.median(errors[key]):.2f}" in lines[1].get_label()
        assert "30 frames" in fig._suptitle.get_text()
    finally:
        plt.close(fig)
    with pytest.raises(KeyError, match="init_lateral_m"):
        figures.error_cdf_figure({"lateral_m": np.zeros(2)})
