"""Ford multi-AV through the level-camera model: rectification, camera labels, the CLI.

The tiny Ford tree is written by ``tests/test_data_ford.py``'s ``build_log`` (the reader's real
layout); here its front-left camera is replaced by one that is yawed, pitched and rolled relative
to the body.
"""

from __future__ import annotations

import json
import math
import os
import re

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from test_data_ford import (
    CALIB_HW,
    EXTRINSICS_ROS,
    FRAMES,
    S_LAT,
    S_LON,
    T_BODY_CAM,
    TILE,
    _blob,
    _centroid,
    _tile_px,
    _write_png,
    build_log,
)

from hiacc_jax.config import TrainConfig
from hiacc_jax.data import ford as F
from hiacc_jax.data import ford_rectify as FR

TEST_LOG = "2017-08-04/V2/Log1"
TRAIN_LOG = "2017-10-26/V2/Log1"
YAW_DEG, PITCH_DEG, ROLL_DEG = 8.0, 6.0, -4.0  # to the right, down, image right axis up
HEIGHT_M = 1.65


def level_frame(yaw_rad):
    """Virtual level camera -> body, written independently of the module: looks along the body's
    horizontal direction ``yaw`` (to the right), image down = body down."""
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    z = np.array([c, s, 0.0])
    y = np.array([0.0, 0.0, 1.0])
    return np.stack([np.cross(y, z), y, z], axis=1)


def tilt(pitch_rad, roll_rad):
    """Real camera -> level camera: pitched down by ``pitch`` (about x), rolled about z."""
    cp, sp = math.cos(pitch_rad), math.sin(pitch_rad)
    R_pitch = np.array([[1, 0, 0], [0, cp, sp], [0, -sp, cp]])  # columns: x, y, z of the camera
    cr, sr = math.cos(roll_rad), math.sin(roll_rad)
    R_roll = np.array([[cr, -sr, 0], [sr, cr, 0], [0, 0, 1]])
    return R_pitch @ R_roll


def tilted_R_body_cam(yaw_deg=YAW_DEG, pitch_deg=PITCH_DEG, roll_deg=ROLL_DEG):
    return level_frame(math.radians(yaw_deg)) @ tilt(
        math.radians(pitch_deg), math.radians(roll_deg)
    )


def write_extrinsics(root, R_body_cam):
    x, y, z, w = (float(v) for v in Rotation.from_matrix(R_body_cam).as_quat())
    text = EXTRINSICS_ROS.format(tx=T_BODY_CAM[0], ty=T_BODY_CAM[1], tz=T_BODY_CAM[2])
    text = re.sub(
        r"rotation: \n    x: 0.5\n    y: 0.5\n    z: 0.5\n    w: 0.5\n",
        f"rotation: \n    x: {x!r}\n    y: {y!r}\n    z: {z!r}\n    w: {w!r}\n",
        text,
    )
    assert repr(x) in text
    path = os.path.join(root, "Calibration-V2", "V2", "cameraFrontLeft_body.yaml")
    with open(path, "w") as f:
        f.write(text)


@pytest.fixture(scope="module")
def tree(tmp_path_factory):
    root = str(tmp_path_factory.mktemp("ford_tilted"))
    build_log(root, TEST_LOG)
    build_log(root, TRAIN_LOG)
    write_extrinsics(root, tilted_R_body_cam())
    return root


def test_pitch_sign_of_the_test_camera():
    """The helper's camera really looks down and to the right (guards the test itself)."""
    z = tilted_R_body_cam()[:, 2]
    assert z[2] == pytest.approx(math.sin(math.radians(PITCH_DEG)))  # body z is down
    assert math.degrees(math.atan2(z[1], z[0])) == pytest.approx(YAW_DEG)


def test_level_camera_angles_and_frames(tree):
    calib = F.read_camera_calib(tree, "FL")
    np.testing.assert_allclose(calib.R_body_cam, tilted_R_body_cam(), atol=1e-12)
    lv = FR.level_camera(calib.R_body_cam)
    assert math.degrees(lv.yaw_body_rad) == pytest.approx(YAW_DEG)
    assert math.degrees(lv.pitch_down_rad) == pytest.approx(PITCH_DEG)
    assert lv.roll_rad < 0  # the image's right axis tilts up (ROLL_DEG < 0)
    np.testing.assert_allclose(lv.R_body_virtual, level_frame(math.radians(YAW_DEG)), atol=1e-12)
    np.testing.assert_allclose(
        lv.R_virtual_cam, tilt(math.radians(PITCH_DEG), math.radians(ROLL_DEG)), atol=1e-12
    )
    # the untilted calibration of test_data_ford is already level
    lv0 = FR.level_camera([[0, 0, 1], [1, 0, 0], [0, 1, 0]])
    np.testing.assert_allclose(lv0.R_virtual_cam, np.eye(3), atol=1e-15)
    assert lv0.yaw_body_rad == 0 and lv0.pitch_down_rad == 0
    with pytest.raises(ValueError, match="horizontal plane"):
        FR.level_camera([[1, 0, 0], [0, 1, 0], [0, 0, 1]])  # optical axis = body down
    with pytest.raises(ValueError, match="not a rotation"):
        FR.level_camera(np.eye(3) * 2)


def _ground_points():
    """Ground points in the virtual camera frame (right, down = height, forward), metres."""
    return np.array([[1.0, HEIGHT_M, 6.0], [-2.5, HEIGHT_M, 9.0], [0.3, HEIGHT_M, 4.0]])


def _project(K, X):
    p = (K @ X.T).T
    return p[:, :2] / p[:, 2:]


def test_rectification_maps_ground_points_to_the_level_camera():
    """Project ground points with the real (tilted) camera, map the pixels with H, and compare
    with the virtual level camera's projection and the model's level back-projection."""
    K = np.array([[94.5, 0, 82.75], [0, 94.25, 43.5], [0, 0, 1]])
    R_bc = tilted_R_body_cam()
    t = np.array(T_BODY_CAM)
    X_v = _ground_points()
    G_body = t + X_v @ level_frame(math.radians(YAW_DEG)).T  # the points in the body frame
    X_c = (G_body - t) @ R_bc  # R_bcᵀ (G − t), row-wise
    p_c = _project(K, X_c)
    lv = FR.level_camera(R_bc)
    H = FR.rectifying_homography(K, lv.R_virtual_cam)
    q = np.c_[p_c, np.ones(len(p_c))] @ H.T
    p_v = q[:, :2] / q[:, 2:]
    np.testing.assert_allclose(p_v, _project(K, X_v), atol=1e-9)
    # The level-camera back-projection (spec §5) of p_v at the camera height gives the points.
    ray = np.c_[p_v, np.ones(len(p_v))] @ np.linalg.inv(K).T
    np.testing.assert_allclose(ray * (HEIGHT_M / ray[:, 1:2]), X_v, atol=1e-9)
    # The check is sensitive: a flipped pitch or a lateral/longitudinal swap misses by pixels.
    flipped = FR.rectifying_homography(
        K, FR.level_camera(tilted_R_body_cam(pitch_deg=-PITCH_DEG)).R_virtual_cam
    )
    q = np.c_[p_c, np.ones(len(p_c))] @ flipped.T
    assert np.min(np.linalg.norm(q[:, :2] / q[:, 2:] - p_v, axis=1)) > 5
    swapped = _project(K, X_v[:, [2, 1, 0]])
    assert np.min(np.linalg.norm(swapped - p_v, axis=1)) > 5


def test_rectified_image_of_the_reader(tree):
    """A blob drawn where the real camera sees a ground point lands, after the reader and the
    rectification, where the virtual level camera sees it."""
    X_v = _ground_points()[:1]
    K_cal = np.array([[94.5, 0, 82.75], [0, 94.25, 43.5], [0, 0, 1]])
    X_c = X_v @ tilt(math.radians(PITCH_DEG), math.radians(ROLL_DEG))  # R_vcᵀ X_v
    ((u, v),) = _project(K_cal, X_c)
    img = np.zeros((*CALIB_HW, 3))
    _blob(img, 0, u, v, sigma=1.5)
    img[..., 2] = 255  # blue everywhere: marks where the real camera sees
    stamp = "1501000000000000"
    _write_png(
        os.path.join(tree, TEST_LOG, TEST_LOG.replace("/", "-") + "-FL", stamp + ".png"), img
    )
    reader = F.FordMultiAV(tree, TEST_LOG, "test", grd_hw=CALIB_HW, sat_side_px=64)
    np.testing.assert_allclose(reader.K, K_cal, atol=1e-5)  # no resize: K is the calibration's
    level = FR.FordLevelCamera(reader, camera_height_m=HEIGHT_M)
    item = level[0]
    np.testing.assert_allclose(_centroid(item["grd"][..., 0]), _project(K_cal, X_v)[0], atol=0.3)
    # without the rectification the blob is elsewhere (by the pitch: ~10 px)
    raw = reader[0]
    assert np.linalg.norm(_centroid(raw["grd"][..., 0]) - _project(K_cal, X_v)[0]) > 5
    np.testing.assert_array_equal(item["K"], reader.K)
    assert item["camera_height_m"] == pytest.approx(HEIGHT_M)
    assert item["camera_pitch_down_deg"] == pytest.approx(PITCH_DEG, abs=1e-4)
    # the virtual camera looks partly outside the real view: black there, and reported
    outside = item["grd"][..., 2] < 0.5
    assert 0.0 < outside.mean() < 0.3
    assert item["grd_valid_fraction"] == pytest.approx(1 - outside.mean(), abs=0.02)
    with pytest.raises(ValueError, match="camera_height_m"):
        FR.FordLevelCamera(reader, camera_height_m=0.0)


L_AHEAD = 8.0


def _write_camera_tile(root, frame=1):
    """Tile with a red dot L_AHEAD m along the camera's horizontal heading and a green dot at the
    camera centre, for ``FRAMES[frame]`` (computed from the world geometry, not the module)."""
    e, n, psi_deg = FRAMES[frame]
    psi = math.radians(psi_deg)
    fwd = np.array([math.sin(psi), math.cos(psi)])  # east, north
    right = np.array([math.cos(psi), -math.sin(psi)])
    cam = np.array([e, n]) + T_BODY_CAM[0] * fwd + T_BODY_CAM[1] * right
    head = psi + math.radians(YAW_DEG)  # clockwise from north: the camera looks right of the body
    ahead = cam + L_AHEAD * np.array([math.sin(head), math.cos(head)])
    tile = np.zeros((TILE, TILE, 3))
    _blob(tile, 0, *_tile_px(*ahead), sigma=3.0)
    _blob(tile, 1, *_tile_px(*cam), sigma=3.0)
    _write_png(os.path.join(root, TEST_LOG, "SatelliteMaps_18", f"{S_LAT}_{S_LON}.png"), tile)


@pytest.mark.parametrize("preset", ["default", "reference"])
def test_camera_labels_put_the_camera_and_its_heading_on_the_map(tree, preset):
    """The corrected labels, read with spec §2.4, put the camera on its dot and its heading
    through the dot ahead of it: the tile is aligned with the body, the camera is yawed and (in
    the reference preset) the tile is centred on the body point."""
    _write_camera_tile(tree)
    side, mpp = 200, 0.2
    ranges = dict(shift_range_lat_m=4.0, shift_range_lon_m=4.0, rotation_range_deg=10.0)
    reader = F.FordMultiAV(
        tree,
        TEST_LOG,
        "test",
        grd_hw=(16, 64),
        sat_side_px=side,
        meters_per_pixel=mpp,
        preset=preset,
        tile_meters_per_pixel=F.web_mercator_meters_per_pixel(float(S_LAT)),
        **ranges,
    )
    level = FR.FordLevelCamera(reader)
    item = level[1]
    body = item["pose_body"].astype(np.float64)
    np.testing.assert_allclose(body, [-0.3, 0.6, 0.7], atol=1e-6)  # the test file's offsets
    su, sv = item["pose"][0] * 4.0, item["pose"][1] * 4.0
    h = math.radians(item["pose"][2] * 10.0)
    c = (side - 1) / 2
    cam = (
        c
        + np.array([su * math.cos(h) - sv * math.sin(h), -(sv * math.cos(h) + su * math.sin(h))])
        / mpp
    )
    ahead = cam + L_AHEAD * np.array([math.cos(h), -math.sin(h)]) / mpp
    sat = item["sat"]
    np.testing.assert_allclose(_centroid(sat[..., 1]), cam, atol=0.3)
    np.testing.assert_allclose(_centroid(sat[..., 0]), ahead, atol=0.3)
    assert item["pose"][2] == pytest.approx(0.7 - YAW_DEG / 10.0, abs=1e-6)
    # the body's labels would miss: the heading by the yaw, the position by the lever arm
    hb = math.radians(body[2] * 10.0)
    ahead_body = cam + L_AHEAD * np.array([math.cos(hb), -math.sin(hb)]) / mpp
    assert np.linalg.norm(_centroid(sat[..., 0]) - ahead_body) > 4


def test_camera_pose_labels_closed_form():
    r = dict(shift_range_lon_m=20.0, shift_range_lat_m=10.0, rotation_range_deg=10.0)
    np.testing.assert_allclose(FR.camera_pose_labels([0.1, -0.2, 0.3], 0.0, **r), [0.1, -0.2, 0.3])
    # yaw 90° to the right: the body's forward offset is the camera's left offset
    out = FR.camera_pose_labels([0.5, 0.0, 0.0], math.pi / 2, **r)
    np.testing.assert_allclose(out, [0.0, 1.0, -9.0], atol=1e-12)
    # a lever arm 1.5 m forward, 0.4 m to the right (left = -0.4) with no offset and no yaw
    out = FR.camera_pose_labels([0.0, 0.0, 0.0], 0.0, (1.5, -0.4), **r)
    np.testing.assert_allclose(out, [1.5 / 20, -0.4 / 10, 0.0])


# ----------------------------------------------------------------------------------------------
# The CLI

TINY = [
    "model.lm.n_iters=1",
    "data.sat_side_px=64",
    "data.grd_hw=[32,128]",
    "data.num_workers=0",
    "ford.reader_sat_side_px=128",
    "ford.train_frames=all",
    "ford.val_gap_frames=0",
    "train.batch_size=1",
    "train.eval_batch_size=2",
    "train.val_fraction=0.3",
    "train.max_steps=2",
    "train.epochs=1",
    "eval.batch_size=2",
    "eval.figure_samples=1",
    "eval.untrained_baseline=false",
]


def test_cli_train_then_eval(tree, tmp_path, capsys):
    from experiments import ford as cli

    run_dir = tmp_path / "run"
    out = cli.run(
        [
            "train",
            "--data-root",
            tree,
            "--logs",
            TRAIN_LOG,
            "--test-logs",
            TEST_LOG,
            "--run-dir",
            str(run_dir),
            "--quiet",
            *TINY,
        ]
    )
    text = capsys.readouterr().out
    name = "2017-08-04-V2-Log1"
    assert f"{name} trained" in out["summaries"]
    # the console's compact table (one init row per log; the wide tables are in table.txt)
    assert re.search(r"split\s+model\s+n\s+lat m\s+lon m\s+head °\s+lat<1m %", text)
    assert re.search(rf"^{name}\s+init\s", text, re.M)
    assert re.search(rf"^{name}\s+trained\s", text, re.M)
    assert max(len(line) for line in text.splitlines() if line.startswith(name)) <= 100
    assert "1.65 m above the road (assumed" in text
    record = json.loads((run_dir / "config.json").read_text())
    assert record["ford"]["train_logs"] == [TRAIN_LOG] and record["ford"]["test_logs"] == [TEST_LOG]
    assert record["model"]["sat_extent_m"] == pytest.approx(112.64)
    assert (run_dir / "splits" / "train.txt").read_text() == f"{TRAIN_LOG} 0\n{TRAIN_LOG} 1\n"
    assert (run_dir / "splits" / "val.txt").read_text() == f"{TRAIN_LOG} 2\n"
    ev_dir = out["out_dir"]
    assert ev_dir == run_dir / "eval"
    wide = (ev_dir / "table.txt").read_text()
    assert re.search(r"lat<1m %\s+lat<3m %\s+lat<5m %\s+lon<1m %", wide) and "head<5° %" in wide
    assert re.search(rf"^{name}\s+trained\s", wide, re.M) and "lat median m" in wide
    for f in (
        "results.json",
        "results.csv",
        "table.txt",
        f"per_sample_{name.lower()}.csv",
        f"predictions_{name.lower()}.npz",
        f"figure_{name.lower()}.png",
    ):
        assert (ev_dir / f).is_file(), f
    res = json.loads((ev_dir / "results.json").read_text())
    s = res["splits"][name]
    assert s["num_samples"] == 3
    # the zero-motion errors are the camera labels' (yaw 8° on top of the file's headings)
    heads = np.array([0.0, 0.7, 0.0]) * 10 - YAW_DEG
    assert s["init_mean_angle_deg"] == pytest.approx(np.mean(np.abs(heads)), abs=1e-4)
    rows = (ev_dir / f"per_sample_{name.lower()}.csv").read_text().splitlines()
    assert len(rows) == 4 and "1501000000000001.png" in rows[2]
    assert rows[0].startswith("index,name,pred_su_norm")
    assert (ev_dir / "results.csv").read_text().splitlines()[1].startswith(name + ",")

    # eval of the run: its own config and data root, a fresh folder
    out2 = cli.run(["eval", "--run-dir", str(run_dir), "--quiet", "--logs", "0"])
    assert out2["out_dir"] == run_dir / "eval-2"
    s2 = json.loads((run_dir / "eval-2" / "results.json").read_text())["splits"][name]
    assert s2["mean_angle_deg"] == pytest.approx(s["mean_angle_deg"], abs=1e-5)

    # the same parameters as a weights file (the authors' state_dict names)
    from hiacc_jax.checkpoints import load_run_params
    from hiacc_jax.models.weights import export_reference_state_dict

    params, _ = load_run_params(run_dir, "best")
    npz = tmp_path / "w.npz"
    np.savez(npz, **export_reference_state_dict(params["features"]))
    out3 = cli.run(
        [
            "eval",
            "--weights",
            str(npz),
            "--data-root",
            tree,
            "--quiet",
            "--out",
            str(tmp_path / "w_eval"),
            "--logs",
            "0",
            *TINY,
        ]
    )
    s3 = out3["summaries"][f"{name} model"]
    assert s3["mean_lateral_m"] == pytest.approx(s["mean_lateral_m"], abs=1e-4)
    assert s3["mean_angle_deg"] == pytest.approx(s["mean_angle_deg"], abs=1e-4)


def test_cli_errors(tree, tmp_path, capsys):
    from experiments import ford as cli

    base = [
        "eval",
        "--untrained",
        "--data-root",
        tree,
        "--quiet",
        "--out",
        str(tmp_path / "o"),
        *TINY,
    ]
    assert cli.main([*base, "--logs", "9"]) == 2
    assert "paper has test logs 0..5" in capsys.readouterr().err
    assert cli.main([*base, "ford.camera=XX"]) == 2
    assert "FordConfig.camera='XX'" in capsys.readouterr().err
    assert cli.main([*base, "--camera-height-m", "-1"]) == 2
    assert "camera height must be > 0" in capsys.readouterr().err
    img = os.path.join(tree, TEST_LOG, TEST_LOG.replace("/", "-") + "-FL", "1501000000000001.png")
    moved = img + ".away"
    os.replace(img, moved)
    try:
        assert cli.main([*base, "--logs", TEST_LOG]) == 2
        err = capsys.readouterr().err
        assert err.startswith("error: ") and "1501000000000001.png does not exist" in err
        assert "grd_sat_quaternion_latlon_test.txt:2" in err
    finally:
        os.replace(moved, img)
    with pytest.raises(SystemExit, match="--data-root is required"):
        cli.run(["eval", "--untrained", "--quiet"])
    assert not (tmp_path / "o").exists()


def test_validation_carve_and_a_resumed_run_with_other_logs(tree, tmp_path):
    from hiacc_jax import train as tr
    from hiacc_jax.eval import ford as fe
    from hiacc_jax.train_data import carve_validation_frames

    train, val = carve_validation_frames(np.arange(100), 0.1, 5, "log")
    np.testing.assert_array_equal(train, np.arange(85))
    np.testing.assert_array_equal(val, np.arange(90, 100))
    with pytest.raises(ValueError, match="log: 3 frames.*val_gap_frames"):
        carve_validation_frames(np.arange(3), 0.3, 2, "log")
    assert fe.split_name("2017-08-04/V2/Log1/") == "2017-08-04-V2-Log1"

    from experiments import ford as cli

    f0 = fe.FordConfig()
    pair = cli.select_logs(f0, "train", ["1"], None)
    assert pair.train_logs == ("2017-10-26/V2/Log2",) and pair.test_logs == ("2017-08-04/V2/Log2",)
    ev_logs = cli.select_logs(f0, "eval", ["2", "3"], None)
    assert ev_logs.test_logs == ("2017-08-04/V2/Log3", "2017-08-04/V2/Log4")
    assert ev_logs.train_logs == f0.train_logs
    own = cli.select_logs(f0, "train", ["a/V2/Log9"], ["5"])
    assert own.train_logs == ("a/V2/Log9",) and own.test_logs == ("2017-10-26/V2/Log6",)
    with pytest.raises(ValueError, match="not both"):
        cli.select_logs(f0, "eval", ["1", "a/V2/Log9"], None)
    with pytest.raises(ValueError, match="train option"):
        cli.select_logs(f0, "eval", None, ["1"])

    from experiments import ford as cli

    exp = configs_for_test(cli, tree)
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    old = fe.FordConfig(train_logs=("2017-10-26/V2/Log2",))
    (run_dir / "config.json").write_text(json.dumps({"ford": {**vars(old)}}))
    with pytest.raises(ValueError, match="different Ford config.*train_logs"):
        tr.train_ford(exp.model, exp.data, exp.ford, TrainConfig(), run_dir, resume=True)


def configs_for_test(cli, tree):
    import dataclasses

    from experiments import configs

    exp = configs.apply_overrides(cli.get_config("cpu"), TINY)
    return dataclasses.replace(exp, data=dataclasses.replace(exp.data, root=tree))
