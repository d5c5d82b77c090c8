"""Ford multi-AV reader on a tiny tree written here in the real layout."""

import math
import os
from pathlib import Path

import cv2
import numpy as np
import pytest

from hiacc_jax.data import ford as F
from hiacc_jax.data import ford_calib as FC
from hiacc_jax.data import ford_layout as FL
from hiacc_jax.data.errors import CorruptFileError, MissingFileError, SplitFileError

S_LAT, S_LON = "42.294244", "-83.223321"  # tile-centre tokens, used verbatim in the file name
S_LAT2, S_LON2 = "42.294744", "-83.223321"
TILE = 256  # tile side in px (the real ones are larger; only the centre matters)
CALIB_HW = (86, 166)  # calibration image size (the real FL camera: 860 x 1656)
T_BODY_CAM = (1.5, -0.4, -1.6)

INTRINSICS_ROS = """header: 
  seq: 0
  stamp: 
    secs: 0
    nsecs:         0
  frame_id: "camera_front_left"
height: 86
width: 166
distortion_model: "plumb_bob"
D: [-0.27, 0.06, 0.0, 0.0, 0.0]
K: [94.5, 0.0, 82.75, 0.0, 94.25,
  43.5, 0.0, 0.0, 1.0]   # wrapped like a long ROS dump
R: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
P: [94.5, 0.0, 82.75, 0.0, 0.0, 94.25, 43.5, 0.0, 0.0, 0.0, 1.0, 0.0]
binning_x: 0
binning_y: 0
roi: 
  x_offset: 0
  y_offset: 0
  height: 0
  width: 0
  do_rectify: False
"""  # noqa: W291 (ROS dumps have trailing spaces)

# cam z -> body x (forward), cam x -> body y (right), cam y -> body z (down): q = (.5, .5, .5, .5)
EXTRINSICS_ROS = """header: 
  seq: 0
  stamp: 
    secs: 1501822137
    nsecs: 245439091
  frame_id: "body"
child_frame_id: "camera_front_left"
transform: 
  translation: 
    x: {tx}
    y: {ty}
    z: {tz}
  rotation: 
    x: 0.5
    y: 0.5
    z: 0.5
    w: 0.5
"""  # noqa: W291


def _merc_m(lat, lon, lat0):
    """East/north metres of a scaled Mercator at lat0 (written independently of the module)."""
    s = math.cos(math.radians(lat0))
    r = 6378137.0
    return s * r * math.pi * lon / 180.0, s * r * math.log(math.tan(math.pi * (90.0 + lat) / 360.0))


def _tile_mpp(lat0):
    return 156543.03392 * math.cos(math.radians(lat0)) / 2**18 / 2


def _tile_px(east_m, north_m):
    mpp = _tile_mpp(float(S_LAT))
    return (TILE - 1) / 2 + east_m / mpp, (TILE - 1) / 2 - north_m / mpp


def _blob(img, ch, x, y, sigma=4.0):
    yy, xx = np.mgrid[0 : img.shape[0], 0 : img.shape[1]]
    g = np.exp(-((xx - x) ** 2 + (yy - y) ** 2) / (2 * sigma**2))
    img[..., ch] = np.maximum(img[..., ch], g * 255)


def _quat_yaw(psi_deg):
    h = math.radians(psi_deg) / 2
    return (math.cos(h), 0.0, 0.0, math.sin(h))


def _write_png(path, rgb):
    os.makedirs(os.path.dirname(path), exist_ok=True)
    assert cv2.imwrite(path, cv2.cvtColor(np.asarray(rgb, np.uint8), cv2.COLOR_RGB2BGR))


# frame specs: (body east m, body north m from the tile centre, yaw deg clockwise from north)
FRAMES = [(5.0, 3.0, 30.0), (-2.0, 1.0, -100.0), (0.0, 0.0, 0.0)]
TEST_OFFSETS = [(0.0, 0.0, 0.0), (0.6, -0.3, 0.7), (0.0, 0.0, 0.0)]  # Ford (fu, fv, ftheta)
L_AHEAD, L_RIGHT = 5.0, 4.0


def _dots_tile_px():
    """Tile pixels of frame 0's dots: red ahead of the camera, green to its right, blue: body."""
    e, n, psi = FRAMES[0]
    p = math.radians(psi)
    tx, ty, _ = T_BODY_CAM
    cam_e = e + math.sin(p) * tx + math.cos(p) * ty
    cam_n = n + math.cos(p) * tx - math.sin(p) * ty
    return [
        _tile_px(cam_e + L_AHEAD * math.sin(p), cam_n + L_AHEAD * math.cos(p)),
        _tile_px(cam_e + L_RIGHT * math.cos(p), cam_n - L_RIGHT * math.sin(p)),
        _tile_px(e, n),
    ]


def build_log(root, log="2017-08-04/V2/Log1", n_lines=None, images=True):
    """Write calibration, one log with FRAMES (and filler lines), its tiles and images."""
    cal = os.path.join(root, "Calibration-V2", "V2")
    os.makedirs(cal, exist_ok=True)
    with open(os.path.join(cal, "cameraFrontLeftIntrinsics.yaml"), "w") as f:
        f.write(INTRINSICS_ROS)
    with open(os.path.join(cal, "cameraFrontLeft_body.yaml"), "w") as f:
        f.write(EXTRINSICS_ROS.format(tx=T_BODY_CAM[0], ty=T_BODY_CAM[1], tz=T_BODY_CAM[2]))
    logdir = os.path.join(root, log)
    imgdir = os.path.join(logdir, log.replace("/", "-") + "-FL")
    lat0 = float(S_LAT)
    e0, n0 = _merc_m(float(S_LAT), float(S_LON), lat0)
    lines, test_lines = [], []
    tile = np.zeros((TILE, TILE, 3), np.float64)
    for ch, (x, y) in enumerate(_dots_tile_px()):
        _blob(tile, ch, x, y)
    _write_png(os.path.join(logdir, "SatelliteMaps_18", f"{S_LAT}_{S_LON}.png"), tile)
    _write_png(
        os.path.join(logdir, "SatelliteMaps_18", f"{S_LAT2}_{S_LON2}.png"),
        np.full((TILE, TILE, 3), (51, 102, 153), np.uint8),
    )
    n_lines = n_lines or len(FRAMES)
    r = 6378137.0 * math.cos(math.radians(lat0))
    for i in range(n_lines):
        e, n, psi = FRAMES[i % len(FRAMES)]
        # invert the scaled Mercator for the body's lat/lon
        lon = (e0 + e) / (r * math.pi / 180.0)
        lat = math.degrees(2 * math.atan(math.exp((n0 + n) / r))) - 90.0
        q = _quat_yaw(psi)
        slat, slon = (S_LAT2, S_LON2) if i % len(FRAMES) == 2 else (S_LAT, S_LON)
        if i % len(FRAMES) == 2:  # the second tile's centre is ~55.6 m further north
            e2, n2 = _merc_m(float(S_LAT2), float(S_LON2), lat0)
            lat = math.degrees(2 * math.atan(math.exp(n2 / r))) - 90.0
        name = f"{1501000000000000 + i}.txt"
        base = f"{name} {q[0]!r} {q[1]!r} {q[2]!r} {q[3]!r} {lat!r} {lon!r} {slat} {slon}"
        lines.append(base + "\n")
        if i < len(FRAMES):
            fu, fv, ft = TEST_OFFSETS[i]
            test_lines.append(f"{base} {fu} {fv} {ft}\n")
        if images and (i < len(FRAMES) or i in (4500, 4501, n_lines - 1)):
            g = np.full(
                (CALIB_HW[0] // 2, CALIB_HW[1] // 2, 3), (10 * (i % 20), 128, 200), np.uint8
            )
            _write_png(os.path.join(imgdir, name.replace(".txt", ".png")), g)
    with open(os.path.join(logdir, "grd_sat_quaternion_latlon.txt"), "w") as f:
        f.writelines(lines)
    with open(os.path.join(logdir, "grd_sat_quaternion_latlon_test.txt"), "w") as f:
        f.writelines(test_lines)
    return logdir


SMALL = dict(
    grd_hw=(16, 64),
    sat_side_px=128,
    meters_per_pixel=0.25,
    shift_range_lat_m=2.0,
    shift_range_lon_m=2.0,
    rotation_range_deg=10.0,
)


@pytest.fixture(scope="module")
def tree(tmp_path_factory):
    root = str(tmp_path_factory.mktemp("ford"))
    build_log(root)
    return root


def _centroid(channel):
    w = np.where(channel > 0.05, channel, 0.0)
    yy, xx = np.mgrid[0 : channel.shape[0], 0 : channel.shape[1]]
    return np.array([(w * xx).sum() / w.sum(), (w * yy).sum() / w.sum()])


def _expected(pose, c, mpp, origin_to_cam=(0.0, 0.0)):
    su, sv = pose[0] * 2.0, pose[1] * 2.0
    h = math.radians(pose[2] * 10.0)
    fwd = np.array([math.cos(h), -math.sin(h)])
    right = np.array([math.sin(h), math.cos(h)])
    origin = (
        c
        + np.array([su * math.cos(h) - sv * math.sin(h), -(sv * math.cos(h) + su * math.sin(h))])
        / mpp
    )
    cam = origin + (origin_to_cam[0] * fwd + origin_to_cam[1] * right) / mpp
    return origin, cam, fwd, right


def test_yaml_parsing_ros_opencv_and_block_lists(tmp_path):
    d = FC.parse_calib_yaml(INTRINSICS_ROS)
    assert d["height"] == 86 and d["width"] == 166 and d["roi"]["do_rectify"] is False
    assert d["K"] == [94.5, 0.0, 82.75, 0.0, 94.25, 43.5, 0.0, 0.0, 1.0]
    assert d["header"]["stamp"]["nsecs"] == 0 and d["header"]["frame_id"] == "camera_front_left"
    ocv = (
        "%YAML:1.0\n---\nimage_width: 166\nimage_height: 86\ncamera_matrix: !!opencv-matrix\n"
        "   rows: 3\n   cols: 3\n   dt: d\n"
        "   data: [ 94.5, 0., 82.75, 0., 94.25, 43.5, 0., 0., 1. ]\n"
    )
    p = tmp_path / "ocv.yaml"
    p.write_text(ocv)
    K, hw = FC.read_intrinsics_yaml(str(p))
    assert hw == (86, 166)
    np.testing.assert_array_equal(K, [[94.5, 0, 82.75], [0, 94.25, 43.5], [0, 0, 1]])
    block = "height: 86\nwidth: 166\nK:\n" + "".join(f"- {v}\n" for v in K.ravel())
    p.write_text(block)
    K2, _ = FC.read_intrinsics_yaml(str(p))
    np.testing.assert_array_equal(K2, K)
    p.write_text("height: 86\nwidth: 166\nK: [1, 2, 3]\n")
    with pytest.raises(ValueError, match=r"ocv\.yaml: camera matrix must have 9 numbers"):
        FC.read_intrinsics_yaml(str(p))
    p.write_text("height: 86\n  width: 166\n")
    with pytest.raises(ValueError, match=r"ocv\.yaml.*indentation"):
        FC.read_intrinsics_yaml(str(p))


def test_calibration_yaml_other_layouts_and_errors(tmp_path):
    p = tmp_path / "c.yaml"
    K_want = [[94.5, 0, 82.75], [0, 94.25, 43.5], [0, 0, 1]]
    # ROS camera_calibration: an untagged {rows, cols, data} mapping; lower-case 'k' works too
    p.write_text(
        "image_width: 166\nimage_height: 86\ncamera_matrix:\n  rows: 3\n  cols: 3\n"
        "  data: [94.5, 0, 82.75, 0, 94.25, 43.5, 0, 0, 1]\n"
    )
    K, hw = FC.read_intrinsics_yaml(str(p))
    np.testing.assert_array_equal(K, K_want)
    assert hw == (86, 166)
    # numbers with an exponent and no point are numbers (YAML 1.1 would make strings of them)
    p.write_text("height: 86\nwidth: 166\nk: [9.45e1, 0, 8275E-2, 0, 94.25, 43.5, 0, 0, 1e0]\n")
    np.testing.assert_array_equal(FC.read_intrinsics_yaml(str(p))[0], K_want)
    d = FC.parse_calib_yaml("a: 1e-05\nb: -2E+3\nc: 1.5e5\nd: '1e-05'\ne: 7\nf: x1e5\n")
    assert d == {"a": 1e-05, "b": -2000.0, "c": 150000.0, "d": "1e-05", "e": 7, "f": "x1e5"}
    # an OpenCV matrix whose data does not fill rows x cols
    p.write_text(
        "%YAML:1.0\n---\nimage_width: 166\nimage_height: 86\ncamera_matrix: !!opencv-matrix\n"
        "   rows: 3\n   cols: 3\n   dt: d\n   data: [ 94.5, 0., 82.75 ]\n"
    )
    with pytest.raises(CorruptFileError, match=r"c\.yaml:5:\d+: .*opencv-matrix"):
        FC.read_intrinsics_yaml(str(p))
    # not YAML at all, an unknown tag, an empty file, a binary file: all name the file
    for text, msg in (
        ("K: [1, 2\n", r"c\.yaml:2:1: expected ',' or ']'"),
        ("K: !!python/object:os.system 1\n", r"c\.yaml:1:4: .*constructor"),
        ("# only a comment\n", r"c\.yaml: empty YAML document"),
    ):
        p.write_text(text)
        with pytest.raises(CorruptFileError, match=msg):
            FC.read_intrinsics_yaml(str(p))
    p.write_bytes(b"\xff\xfe\x00K")
    with pytest.raises(CorruptFileError, match=r"c\.yaml is not UTF-8 text"):
        FC.read_intrinsics_yaml(str(p))
    p.write_text("- 1\n- 2\n")
    with pytest.raises(CorruptFileError, match=r"c\.yaml: expected a mapping at the top level"):
        FC.read_intrinsics_yaml(str(p))
    p.write_text("transform:\n  translation: {x: 1, y: 0, z: 0}\n")
    with pytest.raises(CorruptFileError, match=r"c\.yaml: missing key 'transform\.rotation'"):
        FC.read_extrinsics_yaml(str(p))


def test_calibration_intrinsics_and_extrinsics(tree):
    ds = F.FordMultiAV(tree, "2017-08-04/V2/Log1", "test", **SMALL)
    np.testing.assert_array_equal(ds.calib.K, [[94.5, 0, 82.75], [0, 94.25, 43.5], [0, 0, 1]])
    assert ds.calib.image_hw == CALIB_HW
    np.testing.assert_allclose(ds.calib.R_body_cam, [[0, 0, 1], [1, 0, 0], [0, 1, 0]], atol=1e-15)
    np.testing.assert_array_equal(ds.calib.t_body_cam_m, T_BODY_CAM)
    # camera z (optical axis) is the body's forward axis, camera y (down) is body z (down)
    np.testing.assert_allclose(ds.calib.R_body_cam @ [0, 0, 1], [1, 0, 0], atol=1e-15)
    item = ds[0]
    # K for the returned 16 x 64 image from the calibration size 166 x 86 (the file on disk is
    # half that size; K follows the calibration): pixel-centre consistent by default ...
    sx, sy = 64 / 166, 16 / 86
    np.testing.assert_allclose(
        item["K"],
        [
            [94.5 * sx, 0, (82.75 + 0.5) * sx - 0.5],
            [0, 94.25 * sy, (43.5 + 0.5) * sy - 0.5],
            [0, 0, 1],
        ],
        rtol=1e-6,
    )
    np.testing.assert_array_equal(item["K_original"], ds.calib.K.astype(np.float32))
    np.testing.assert_array_equal(item["grd_original_hw"], [43, 83])
    # ... and as the reference (cx * sx) in the reference preset
    ref = F.FordMultiAV(tree, "2017-08-04/V2/Log1", "test", preset="reference", **SMALL)
    np.testing.assert_allclose(
        ref.K, [[94.5 * sx, 0, 82.75 * sx], [0, 94.25 * sy, 43.5 * sy], [0, 0, 1]], rtol=1e-6
    )
    assert ref.pose_origin == "body" and ref.tile_meters_per_pixel == 0.22
    assert item["grd"].shape == (16, 64, 3) and item["grd"].dtype == np.float32
    assert item["sat"].shape == (128, 128, 3) and item["sat"].dtype == np.float32
    assert 0.0 <= item["sat"].min() and item["sat"].max() <= 1.0
    np.testing.assert_allclose(item["grd"][8, 30], np.array([0, 128, 200]) / 255, atol=1e-6)
    np.testing.assert_array_equal(item["R_body_cam"], ds.calib.R_body_cam.astype(np.float32))
    assert item["path"] == os.path.join(
        "2017-08-04", "V2", "Log1", "2017-08-04-V2-Log1-FL", "1501000000000000.png"
    )


def test_heading_from_quaternion():
    for psi in (0.0, 30.0, -100.0, 179.0):
        assert math.degrees(F.yaw_from_body_quat(_quat_yaw(psi))) == pytest.approx(psi)
    # yaw about NED z (down) turns the body x axis from north towards east
    R = FC.quat_wxyz_to_rotmat(_quat_yaw(90.0))
    np.testing.assert_allclose(R @ [1, 0, 0], [0, 1, 0], atol=1e-15)
    # with pitch and roll on top, the heading is still that of the projected body x axis
    rp = FC.quat_wxyz_to_rotmat((math.cos(0.1), math.sin(0.1), 0, 0))  # roll 0.2 rad
    q_yaw = FC.quat_wxyz_to_rotmat(_quat_yaw(40.0))
    Rw = q_yaw @ rp
    w = math.sqrt(1 + np.trace(Rw)) / 2
    q = (
        w,
        (Rw[2, 1] - Rw[1, 2]) / (4 * w),
        (Rw[0, 2] - Rw[2, 0]) / (4 * w),
        (Rw[1, 0] - Rw[0, 1]) / (4 * w),
    )
    assert math.degrees(F.yaw_from_body_quat(q)) == pytest.approx(40.0)


@pytest.mark.parametrize("split", ["test", "train"])
def test_sign_dot_ahead_lands_at_plus_u(tree, split):
    """A dot ahead of the vehicle ends up at +u, one to its right at +v (before the noise rotation),
    and with offsets everything moves as spec §2.4 says."""
    ds = F.FordMultiAV(
        tree,
        "2017-08-04/V2/Log1",
        split,
        frame_indices=[0, 1, 2] if split == "train" else None,
        seed=7,
        **SMALL,
    )
    c = (128 - 1) / 2
    mpp = 0.25
    item = ds[0]
    pose = item["pose"].astype(np.float64)
    if split == "test":
        np.testing.assert_array_equal(pose, [0, 0, 0])
    else:
        assert np.all(np.abs(pose) <= 1) and np.any(np.abs(pose) > 0.05)
    sat = item["sat"]
    origin, cam, fwd, right = _expected(pose, np.array([c, c]), mpp)
    body = cam - (T_BODY_CAM[0] * fwd + T_BODY_CAM[1] * right) / mpp
    np.testing.assert_allclose(_centroid(sat[..., 0]), cam + L_AHEAD * fwd / mpp, atol=0.25)
    np.testing.assert_allclose(_centroid(sat[..., 1]), cam + L_RIGHT * right / mpp, atol=0.25)
    np.testing.assert_allclose(_centroid(sat[..., 2]), body, atol=0.25)
    if split == "test":
        ahead = _centroid(sat[..., 0]) - c
        assert ahead[0] == pytest.approx(L_AHEAD / mpp, abs=0.25) and abs(ahead[1]) < 0.25
        assert item["heading_ned_deg"] == pytest.approx(30.0)

    # centred on the body instead (the reference's Ford choice)
    dsb = F.FordMultiAV(
        tree,
        "2017-08-04/V2/Log1",
        split,
        frame_indices=[0, 1, 2] if split == "train" else None,
        seed=7,
        pose_origin="body",
        **SMALL,
    )
    sat_b = dsb[0]["sat"]
    origin, cam, fwd, right = _expected(pose, np.array([c, c]), mpp, origin_to_cam=T_BODY_CAM[:2])
    np.testing.assert_allclose(_centroid(sat_b[..., 2]), origin, atol=0.25)
    np.testing.assert_allclose(_centroid(sat_b[..., 0]), cam + L_AHEAD * fwd / mpp, atol=0.25)


def test_matches_the_reference_ford_pipeline_turned_to_heading_right(tree):
    """Frame 1 seen through the reference's Ford steps, as point maps: shift the body to the
    centre, rotate CCW by the yaw (heading up), shift by (fu, fv)*S, rotate CCW by ftheta; then
    turn CW by 90 deg (heading up -> heading +u). The reader (body-centred) must agree."""
    kw = {**SMALL, "shift_range_lat_m": 2.0, "shift_range_lon_m": 1.0}
    ds = F.FordMultiAV(tree, "2017-08-04/V2/Log1", "test", pose_origin="body", **kw)
    sat = ds[1]["sat"]
    e, n, psi = FRAMES[1]
    fu, fv, ft = TEST_OFFSETS[1]
    scale = _tile_mpp(float(S_LAT)) / 0.25  # tile px -> output px

    def rot_ccw(d, deg):
        a = math.radians(deg)
        return np.array(
            [d[0] * math.cos(a) + d[1] * math.sin(a), -d[0] * math.sin(a) + d[1] * math.cos(a)]
        )

    body = np.array(_tile_px(e, n))
    c = (128 - 1) / 2
    for ch, dot in enumerate(_dots_tile_px()):
        d = rot_ccw((np.array(dot) - body) * scale, psi)
        d = d - np.array([fu * 2.0 / 0.25, fv * 1.0 / 0.25])
        d = rot_ccw(d, ft * 10.0)
        want = c + np.array([-d[1], d[0]])
        np.testing.assert_allclose(_centroid(sat[..., ch]), want, atol=0.25)


def test_fixed_test_offsets_are_converted_from_the_ford_convention(tree):
    ds = F.FordMultiAV(tree, "2017-08-04/V2/Log1", "test", **SMALL)
    it = ds[1]
    fu, fv, ft = TEST_OFFSETS[1]
    np.testing.assert_allclose(it["pose"], [fv, fu, ft], rtol=1e-7)  # (ŝu, ŝv, θ̂) = (fv, fu, fθ)
    np.testing.assert_allclose(it["pose_ford"], [fu, fv, ft], rtol=1e-7)
    assert ds[1]["pose"].tolist() == it["pose"].tolist()  # fixed, not drawn
    assert it["heading_ned_deg"] == pytest.approx(-100.0)


def test_tile_lookup_uses_the_line_tokens(tree):
    ds = F.FordMultiAV(tree, "2017-08-04/V2/Log1", "test", **SMALL)
    assert ds.sat_path(0).endswith(os.path.join("SatelliteMaps_18", f"{S_LAT}_{S_LON}.png"))
    it = ds[2]
    assert it["sat_path"] == os.path.join(
        "2017-08-04", "V2", "Log1", "SatelliteMaps_18", f"{S_LAT2}_{S_LON2}.png"
    )
    np.testing.assert_allclose(it["sat"][64, 64], np.array([51, 102, 153]) / 255, atol=1e-6)


def test_training_offsets_are_seeded_per_seed_epoch_index(tree):
    kw = dict(frame_indices="all", **SMALL)
    a = F.FordMultiAV(tree, "2017-08-04/V2/Log1", "train", seed=3, **kw)
    b = F.FordMultiAV(tree, "2017-08-04/V2/Log1", "train", seed=3, **kw)
    p0 = [a.pose_labels(i) for i in range(3)]
    np.testing.assert_array_equal(p0[1], b.pose_labels(1))
    np.testing.assert_array_equal(p0[1], np.random.default_rng((3, 0, 1)).uniform(-1, 1, 3))
    assert not np.allclose(p0[0], p0[1])
    p1 = a.pose_labels(1, epoch=1)
    assert not np.allclose(p1, p0[1])
    np.testing.assert_allclose(a.item(1, epoch=1)["pose"], p1, rtol=1e-6)
    c = F.FordMultiAV(tree, "2017-08-04/V2/Log1", "train", seed=4, **kw)
    assert not np.allclose(c.pose_labels(1), p0[1])
    np.testing.assert_allclose(a[1]["pose"], a.pose_labels(1), rtol=1e-6)


def test_paper_split_frame_ranges(tmp_path, tree):
    assert FL.paper_frame_indices("2017-10-26/V2/Log2", "train").size == 3150 + 3200 + 4000
    assert FL.paper_frame_indices("2017-08-04/V2/Log2", "test").size == 500 + 2000 + 1227
    log = "2017-10-26/V2/Log1"  # the paper's first training log: lines 4500..8499
    build_log(str(tmp_path), log=log, n_lines=8500)
    ds = F.FordMultiAV(str(tmp_path), log, "train", **SMALL)
    assert len(ds) == 4000
    assert ds.frame_indices[0] == 4500 and ds.frame_indices[-1] == 8499
    assert ds[0]["frame_index"] == 4500 and ds[0]["path"].endswith("1501000000004500.png")
    assert ds[len(ds) - 1]["path"].endswith("1501000000008499.png")
    assert len(F.FordMultiAV(str(tmp_path), 0, "train", **SMALL)) == 4000  # int: paper log 0
    # 2017-08-04/V2/Log1 is a test log only: training on it needs explicit frames
    with pytest.raises(ValueError, match="not one of the paper's train logs"):
        F.FordMultiAV(tree, "2017-08-04/V2/Log1", "train")
    with pytest.raises(ValueError, match="log index 6 out of range"):
        F.FordMultiAV(tree, 6, "test")


def test_test_split_reads_every_line_of_the_test_file(tree):
    ds = F.FordMultiAV(tree, 0, "test", **SMALL)  # paper test log 0 = 2017-08-04/V2/Log1
    assert len(ds) == len(FRAMES) and ds.log == "2017-08-04/V2/Log1"
    assert list(F.FordMultiAV(tree, 0, "test", frame_indices=[2], **SMALL).frame_indices) == [2]


def _tree(tmp_path):
    root = str(tmp_path)
    logdir = build_log(root)
    return root, logdir


def test_errors_name_the_bad_file(tmp_path):
    root, logdir = _tree(tmp_path)
    log = "2017-08-04/V2/Log1"
    cal = os.path.join(root, "Calibration-V2", "V2")
    pose_file = os.path.join(logdir, "grd_sat_quaternion_latlon.txt")
    ok = F.FordMultiAV(root, log, "test", **SMALL)

    with pytest.raises(
        SplitFileError, match="out of range: .*grd_sat_quaternion_latlon.txt has 3 lines"
    ):
        F.FordMultiAV(root, log, "train", frame_indices=[0, 5], **SMALL)
    with pytest.raises(MissingFileError, match="Log7"):
        F.FordMultiAV(root, "2017-08-04/V2/Log7", "train", frame_indices="all")

    img = ok.ground_path(1)
    data = Path(img).read_bytes()
    with open(img, "wb") as f:
        f.write(data[: len(data) // 2])
    with pytest.raises(CorruptFileError, match=r"1501000000000001\.png cannot be decoded"):
        ok[1]
    os.remove(img)
    with pytest.raises(
        MissingFileError, match=r"latlon_test\.txt:2 .*ground image.*01\.png does not"
    ):
        ok[1]
    with pytest.raises(MissingFileError, match=r"ground image.*1501000000000001\.png"):
        ok.check_files()
    _write_png(img, np.zeros((40, 40, 3), np.uint8))  # wrong aspect for the calibration
    with pytest.raises(CorruptFileError, match=r"1501000000000001\.png is 40x40"):
        ok[1]

    os.remove(os.path.join(logdir, "SatelliteMaps_18", f"{S_LAT2}_{S_LON2}.png"))
    with pytest.raises(MissingFileError, match=rf":3 .*satellite tile.*{S_LAT2}_{S_LON2}\.png"):
        ok[2]

    lines = Path(pose_file).read_text().splitlines()
    with open(pose_file, "w") as f:
        f.write("\n".join([lines[0], lines[1], lines[2] + " 0.5"]) + "\n")
    with pytest.raises(
        SplitFileError, match=r"grd_sat_quaternion_latlon\.txt:3: expected 9 fields, got 10"
    ):
        F.FordMultiAV(root, log, "train", frame_indices="all")
    far = lines[0].split()
    far[5] = repr(float(far[5]) + 0.01)  # ~1.1 km north of the tile
    with open(pose_file, "w") as f:
        f.write(" ".join(far) + "\n")
    with pytest.raises(
        CorruptFileError, match=r"latlon\.txt:1 .*the vehicle .* outside its satellite tile"
    ):
        F.FordMultiAV(root, log, "train", frame_indices="all", **SMALL)[0]

    test_file = os.path.join(logdir, "grd_sat_quaternion_latlon_test.txt")
    tl = Path(test_file).read_text().splitlines()
    Path(test_file).write_text("\n".join(tl) + "\n\n\n")  # trailing blank lines are harmless
    assert len(F.FordMultiAV(root, log, "test")) == 3
    Path(test_file).write_text("\n".join([tl[0], "", tl[1]]) + "\n")
    with pytest.raises(SplitFileError, match=r"latlon_test\.txt:2: empty line"):
        F.FordMultiAV(root, log, "test")
    Path(test_file).write_text(tl[0].rsplit(" ", 1)[0] + " 1.5\n")
    with pytest.raises(SplitFileError, match=r"latlon_test\.txt:1: offsets must be in \[-1, 1\]"):
        F.FordMultiAV(root, log, "test")

    intr = os.path.join(cal, "cameraFrontLeftIntrinsics.yaml")
    with open(intr, "w") as f:
        f.write(INTRINSICS_ROS.replace("K: [", "Kx: ["))
    with pytest.raises(
        CorruptFileError, match=r"cameraFrontLeftIntrinsics\.yaml: no camera matrix"
    ):
        F.FordMultiAV(root, log, "test")
    os.remove(intr)
    with pytest.raises(MissingFileError, match=r"cameraFrontLeftIntrinsics\.yaml does not exist"):
        F.FordMultiAV(root, log, "test")
    ext = os.path.join(cal, "cameraFrontLeft_body.yaml")
    with open(ext, "w") as f:
        f.write(EXTRINSICS_ROS.format(tx=1, ty=0, tz=0).replace("w: 0.5", "w: 0.9"))
    with pytest.raises(
        CorruptFileError, match=r"cameraFrontLeft_body\.yaml.*not a unit quaternion"
    ):
        FC.read_extrinsics_yaml(ext)
    with pytest.raises(ValueError, match="split"):
        F.FordMultiAV(root, log, "val")


def test_batched_loader_stacks_ford_items(tree):
    from hiacc_jax.data.loader import BatchLoader

    ds = F.FordMultiAV(tree, "2017-08-04/V2/Log1", "train", frame_indices="all", seed=1, **SMALL)
    batches = list(BatchLoader(ds, 2, shuffle=False, num_workers=0).epoch(3))
    assert [b["sat"].shape for b in batches] == [(2, 128, 128, 3), (1, 128, 128, 3)]
    assert batches[0]["K"].shape == (2, 3, 3) and batches[0]["path"][1].endswith("0001.png")
    np.testing.assert_allclose(batches[0]["pose"][1], ds.pose_labels(1, epoch=3), rtol=1e-6)


def test_utf8_bom_at_the_start_of_the_pose_file_is_not_part_of_the_frame_name(tmp_path):
    root, logdir = _tree(tmp_path)
    test_file = Path(logdir) / "grd_sat_quaternion_latlon_test.txt"
    test_file.write_bytes(b"\xef\xbb\xbf" + test_file.read_bytes())
    ds = F.FordMultiAV(root, "2017-08-04/V2/Log1", "test", **SMALL)
    assert ds.frames[0].name == "1501000000000000.txt"
    assert ds[0]["path"].endswith("1501000000000000.png")


def test_empty_ground_image_names_the_file(tmp_path):
    root, _ = _tree(tmp_path)
    ds = F.FordMultiAV(root, "2017-08-04/V2/Log1", "test", **SMALL)
    Path(ds.ground_path(0)).write_bytes(b"")
    with pytest.raises(CorruptFileError, match=r"1501000000000000\.png cannot be decoded"):
        ds[0]
