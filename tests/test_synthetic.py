"""Tests of the synthetic world: layout, determinism, geometry of both renderers, drives."""

from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from hiacc_jax.constants import KITTI_SAT_METERS_PER_PIXEL as MPP
from hiacc_jax.data import synthetic as syn
from hiacc_jax.data.synthetic.calib import KITTI_CALIB_CAM_TO_CAM_TXT, left_color_camera
from hiacc_jax.data.synthetic.render import CANOPY, GROUND, OBJECT, SKY, render_ground_view
from hiacc_jax.data.synthetic.town import OBJ_BUILDING, OBJ_NONE, Town, TownConfig, generate_town

DATA = Path(__file__).parent / "data" / "synthetic"
TINY = TownConfig(side_m=80.0, margin_m=52.0, road_spacing_m=(35.0, 50.0))
CLI_ARGS = [
    "--frames",
    "8",
    "--seed",
    "11",
    "--frames-per-drive",
    "3",
    "--town-side",
    "80",
    "--ground-scale",
    "0.25",
    "--quiet",
]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("synth") / "kitti"
    assert syn.main([str(out), *CLI_ARGS]) == 0
    return out


@pytest.fixture(scope="module")
def world():
    return syn.SyntheticWorld(4, syn.SMALL_TOWN)


def _read_rgb(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    assert img is not None, path
    return img[..., ::-1]


# ----------------------------------------------------------------------------------------------
# calibration and layout


def test_embedded_calibration_is_the_real_file():
    assert KITTI_CALIB_CAM_TO_CAM_TXT == (DATA / "calib_cam_to_cam.txt").read_text()
    K, hw = syn.kitti_camera()
    assert hw == (370, 1224)  # S_rect_02
    np.testing.assert_allclose(K, [[707.0493, 0, 604.0814], [0, 707.0493, 180.5066], [0, 0, 1]])
    K4, hw4 = syn.kitti_camera(0.25)
    assert hw4 == (92, 306)
    sx, sy = 306 / 1224, 92 / 370
    np.testing.assert_allclose(
        K4,
        [
            [K[0, 0] * sx, 0, (K[0, 2] + 0.5) * sx - 0.5],
            [0, K[1, 1] * sy, (K[1, 2] + 0.5) * sy - 0.5],
            [0, 0, 1],
        ],
    )
    # a resized set's calibration: P_rect_02 / S_rect_02 rewritten, every other line real
    assert syn.calibration_text(1.0) == KITTI_CALIB_CAM_TO_CAM_TXT
    text = syn.calibration_text(0.25)
    real = KITTI_CALIB_CAM_TO_CAM_TXT.splitlines()
    changed = [a.split(":")[0] for a, b in zip(real, text.splitlines(), strict=True) if a != b]
    assert changed == ["S_rect_02", "P_rect_02"]
    K_back, hw_back = left_color_camera(text)
    np.testing.assert_allclose(K_back, K4, rtol=1e-6)
    assert hw_back == hw4


def test_layout_is_kitti(dataset):
    root = dataset
    lists = {
        s: (root / f"{s}_files.txt").read_text().splitlines() for s in ("train", "test1", "test2")
    }
    assert [len(v) for v in lists.values()] == [6, 1, 1]
    paths = {}
    for split, lines in lists.items():
        for line in lines:
            fields = line.split(" ")
            assert len(fields) == (1 if split == "train" else 4), line
            if split != "train":
                offs = np.array([float(t) for t in fields[1:]])
                assert np.all(np.abs(offs) <= 1.0)
            rel = fields[0]
            assert len(rel) == 38 + 14 and rel[10] == "/" and rel[37] == "/", rel  # reader slicing
            paths[rel] = split
    assert len(paths) == 8  # no frame in two lists
    days = {split: {p[:10] for p, s in paths.items() if s == split} for split in lists}
    assert days["train"] == days["test1"] == {syn.DAY_SAME_AREA}
    assert days["test2"] == {syn.DAY_CROSS_AREA}
    train_drives = {p[:38] for p, s in paths.items() if s == "train"}
    assert not train_drives & {p[:38] for p, s in paths.items() if s != "train"}
    for rel in paths:
        day, drive, name = rel[:10], rel[:38], rel[38:]
        calib = root / "raw_data" / day / "calib_cam_to_cam.txt"
        assert calib.read_text() == syn.calibration_text(0.25)
        grd = _read_rgb(root / "raw_data" / drive / "image_02" / "data" / name)
        assert grd.shape == (92, 306, 3)
        sat = _read_rgb(root / "satmap" / drive / name)
        assert sat.shape == (512, 512, 3)
        oxts = (
            root / "raw_data" / drive / "oxts" / "data" / name.replace(".png", ".txt")
        ).read_text()
        fields = oxts.split()
        assert len(fields) == 30 and oxts.endswith("\n") and "\n" not in oxts[:-1]
        vals = [float(t) for t in fields]
        assert abs(vals[0] - 49.015) < 0.01 and -math.pi <= vals[5] <= math.pi
    for drive in {p[:38] for p in paths}:
        stamps = (root / "raw_data" / drive / "oxts" / "timestamps.txt").read_text().splitlines()
        frames = sorted(p.name for p in (root / "raw_data" / drive / "oxts" / "data").iterdir())
        assert frames == [f"{i:010d}.txt" for i in range(len(frames))] and len(stamps) == len(
            frames
        )
    meta = json.loads((root / "synthetic_world.json").read_text())
    towns = meta["towns"]
    assert towns[syn.DAY_SAME_AREA]["seed"] != towns[syn.DAY_CROSS_AREA]["seed"]


def test_deterministic_by_seed(dataset, tmp_path):
    again = tmp_path / "again"
    assert syn.main([str(again), *CLI_ARGS]) == 0
    files = sorted(p.relative_to(dataset) for p in dataset.rglob("*") if p.is_file())
    assert files == sorted(p.relative_to(again) for p in again.rglob("*") if p.is_file())
    for rel in files:
        if rel.name == "synthetic_world.json":
            a, b = (json.loads((r / rel).read_text()) for r in (dataset, again))
            a.pop("seconds"), b.pop("seconds")
            assert a == b
        else:
            assert (dataset / rel).read_bytes() == (again / rel).read_bytes(), rel


def test_seeds_give_different_towns():
    a, a2, b = (syn.SyntheticWorld(s, TINY) for s in (1, 1, 2))
    for key in ("obj_height", "top_albedo", "ground_albedo"):
        np.testing.assert_array_equal(a.town.layers[key], a2.town.layers[key])
    assert np.mean(a.town.layers["obj_height"] != b.town.layers["obj_height"]) > 0.1
    assert np.abs(a.town.layers["top_albedo"] - b.town.layers["top_albedo"]).mean() > 0.03
    assert a.origin_latlon != b.origin_latlon


def _town_digest(town: Town) -> str:
    """sha256 of all a town holds: frame, roads, every raster (name, dtype, shape, bytes)."""
    h = hashlib.sha256()
    for v in (town.angle_rad, town.e0, town.n0, town.mpp, town.size_px):
        h.update(repr(v).encode())

    def add(a):
        a = np.ascontiguousarray(a)
        h.update(f"{a.dtype}{a.shape}".encode())
        h.update(a.tobytes())

    for road in town.roads:
        add(road.centre_en)
        h.update(repr((road.lanes_per_dir, road.parking, road.straight)).encode())
    for name in sorted(town.layers):
        h.update(name.encode())
        add(town.layers[name])
    return h.hexdigest()


# Digests of the towns made by generate_town before it was cut into one function per layer
# (commit b95082c): the refactor, and any later one, must keep every byte.
TOWN_DIGESTS = [
    (TINY, 0, "a730ee7cc5c4d15b2ed58fa69f655c68accfbcf7b9114e374ca43524f4ef6b16"),
    (TINY, 21, "fd4e661a0f8471d4ee1a0715062531261b076d7da1c74876027be8ac9a2f7310"),
    (syn.SMALL_TOWN, 4, "454e1628cbaec6b24fe46f66113ab01b157e61da82830c9a7febb949b8f16f51"),
    (
        TownConfig(side_m=160.0, curved_road=False, tree_density=2.0, car_density=0.5),
        1,
        "585a441d7b72b45bc9765d2a2effb17f11c8d57dea764592fba6c33371a8be99",
    ),
]


@pytest.mark.parametrize(("config", "seed", "digest"), TOWN_DIGESTS)
def test_town_of_a_seed_is_byte_identical(config, seed, digest):
    assert _town_digest(generate_town(seed, config)) == digest


def test_test2_town_differs_from_train_town(dataset):
    meta = json.loads((dataset / "synthetic_world.json").read_text())["towns"]
    same = syn.SyntheticWorld(meta[syn.DAY_SAME_AREA]["seed"], TownConfig(side_m=80.0))
    cross = syn.SyntheticWorld(meta[syn.DAY_CROSS_AREA]["seed"], TownConfig(side_m=80.0))
    # the written tiles are the two towns' renders at the oxts positions
    for split, w in (("train", same), ("test2", cross)):
        rel = (dataset / f"{split}_files.txt").read_text().split()[0]
        fields = (
            (dataset / "raw_data" / rel[:38] / "oxts" / "data" / rel[38:].replace(".png", ".txt"))
            .read_text()
            .split()
        )
        e, n = w.latlon_to_en(float(fields[0]), float(fields[1]))
        tile = w.render_satellite((float(e), float(n)))
        np.testing.assert_array_equal(tile, _read_rgb(dataset / "satmap" / rel))
    assert same.town.angle_rad != cross.town.angle_rad


# ----------------------------------------------------------------------------------------------
# geometry


def _homography_warp(tile, K, hw, yaw, swap=False):
    """Independent warp of a north-up tile centred on the GPS fix into the ground view.

    Ground plane y = 1.65 m in the camera frame; camera 1.08 m forward and 0.26 m right of the fix.
    `swap` exchanges the longitudinal and lateral axes (a deliberately wrong convention)."""
    c, s = math.cos(yaw), math.sin(yaw)
    f, r = np.array([c, s]), np.array([s, -c])
    fwd, right = 1.08, 0.26
    if swap:
        f, r, fwd, right = r, f, right, fwd
    d = fwd * f + right * r
    h, c0 = 1.65, (tile.shape[0] - 1) / 2
    # [col, row, 1] ~ M [x/z, y/z, 1] for a camera-frame ground point (x, h, z)
    M = np.array(
        [
            [r[0] / MPP, (c0 + d[0] / MPP) / h, f[0] / MPP],
            [-r[1] / MPP, (c0 - d[1] / MPP) / h, -f[1] / MPP],
            [0.0, 1.0 / h, 0.0],
        ]
    )
    Hm = M @ np.linalg.inv(K)
    vv, uu = np.mgrid[0 : hw[0], 0 : hw[1]].astype(np.float64)
    p = np.einsum("ij,jhw->ihw", Hm, np.stack([uu, vv, np.ones_like(uu)]))
    col, row = p[0] / p[2], p[1] / p[2]
    side = tile.shape[0]
    inside = (vv > K[1, 2] + 1) & (col >= 0) & (col <= side - 1) & (row >= 0) & (row <= side - 1)
    r0 = np.clip(np.floor(row), 0, side - 2).astype(int)
    q0 = np.clip(np.floor(col), 0, side - 2).astype(int)
    fr, fc = (row - r0)[..., None], (col - q0)[..., None]
    t = tile.astype(np.float64)
    out = (t[r0, q0] * (1 - fc) + t[r0, q0 + 1] * fc) * (1 - fr) + (
        t[r0 + 1, q0] * (1 - fc) + t[r0 + 1, q0 + 1] * fc
    ) * fr
    return out, inside


def test_flat_world_ground_view_is_the_satellite_homography(world):
    K, hw = syn.kitti_camera()
    rng = np.random.default_rng(3)
    for _ in range(2):
        drv = world.sample_drive(rng, 1)
        gps, yaw = drv.gps_en_m[0], float(drv.yaw_rad[0])
        grd = world.render_ground(
            syn.camera_pose_from_gps(gps, yaw), K, hw, objects=False, photometric=False
        )
        tile = world.render_satellite(gps, objects=False, photometric=False)
        errs = {}
        for name, (y, swap) in {
            "right": (yaw, False),
            "swap": (yaw, True),
            "flip": (-yaw, False),
        }.items():
            warped, inside = _homography_warp(tile, K, hw, y, swap)
            assert inside.sum() > 0.4 * inside.size
            errs[name] = np.abs(warped - grd)[inside].mean()
        assert errs["right"] < 6.0, errs
        assert errs["swap"] > 3 * errs["right"] and errs["flip"] > 3 * errs["right"], errs


def test_objects_break_the_flat_ground(world):
    K, hw = syn.kitti_camera(0.5)
    rng = np.random.default_rng(5)
    drv = world.sample_drive(rng, 1)
    pose = syn.camera_pose_from_gps(drv.gps_en_m[0], float(drv.yaw_rad[0]))
    flat = render_ground_view(
        world.town, pose.position_en_m, pose.heading_rad, 1.65, K, hw, objects=False
    )
    full = render_ground_view(
        world.town, pose.position_en_m, pose.heading_rad, 1.65, K, hw, objects=True
    )
    assert not np.any(flat["kind"] == OBJECT)
    assert np.mean(full["kind"] == OBJECT) > 0.02
    below = np.arange(hw[0])[:, None] > K[1, 2] + 1
    occluded = below & (full["kind"] != GROUND)
    assert np.all(full["depth"][occluded] <= flat["depth"][occluded] + 1e-3)
    sat_flat = world.render_satellite(drv.gps_en_m[0], objects=False, photometric=False)
    sat_full = world.render_satellite(drv.gps_en_m[0], objects=True, photometric=False)
    assert np.abs(sat_flat.astype(int) - sat_full).mean() > 3


def _box_town(mpp=0.1, side_m=60.0):
    n = int(side_m / mpp)
    half = (n - 1) / 2 * mpp
    z = np.zeros((n, n), np.float32)
    layers = dict(
        ground_albedo=np.full((n, n, 3), 0.3, np.float32),
        top_albedo=np.full((n, n, 3), 0.3, np.float32),
        obj_height=z.copy(),
        obj_type=np.zeros((n, n), np.uint8),
        obj_color=np.full((n, n, 3), 0.8, np.float32),
        canopy_top=z.copy(),
        canopy_bottom=z.copy(),
    )
    t = Town(
        config=TownConfig(),
        angle_rad=0.0,
        e0=-half,
        n0=half,
        mpp=mpp,
        roads=[],
        size_px=n,
        layers=layers,
    )
    return t


def test_ray_marcher_golden_box_and_canopy():
    """Camera at the origin looking north; a 5 m box from N = 10 m and a canopy band at N = 20 m."""
    t = _box_town()
    L = t.layers

    def region(e0, e1, n0, n1):
        r0, c0 = t.en_to_rc(e0, n1)
        r1, c1 = t.en_to_rc(e1, n0)
        return slice(int(round(r0)), int(round(r1)) + 1), slice(int(round(c0)), int(round(c1)) + 1)

    box = region(-6.0, -2.0, 10.0, 14.0)  # left of the axis
    L["obj_height"][box] = 5.0
    L["obj_type"][box] = OBJ_BUILDING
    can = region(2.0, 6.0, 20.0, 24.0)  # right of the axis: canopy 3..6 m, no trunk
    L["canopy_top"][can] = 6.0
    L["canopy_bottom"][can] = 3.0
    K = np.array([[100.0, 0, 100.0], [0, 100.0, 60.0], [0, 0, 1]])
    v = render_ground_view(t, (0.0, 0.0), math.pi / 2, 1.65, K, (120, 200), objects=True)
    # box column: u where x/z = -4/10.. -> column 100 - 40 = 60 sees the box's front face at z = 10
    col = 100 + int(round(100 * -4.0 / 10.0))
    top_row = 60 + 100 * (1.65 - 5.0) / 10.0  # 26.5
    bot_row = 60 + 100 * 1.65 / 10.0  # 76.5
    rows = np.arange(120)
    face = (rows > top_row + 1) & (rows < bot_row - 1)
    assert np.all(v["kind"][face, col] == OBJECT)
    np.testing.assert_allclose(v["depth"][face, col], 10.0, atol=0.15)  # 1 % steps + cells
    assert np.all(v["kind"][rows < top_row - 1, col] == SKY)
    assert np.all(v["kind"][rows > bot_row + 1, col] == GROUND)
    # canopy column: u = 100 + 100*4/20 = 120; band rows 60 + 100 (1.65 - 6 .. 3) / 20
    col = 120
    c_top, c_bot = 60 + 100 * (1.65 - 6.0) / 20.0, 60 + 100 * (1.65 - 3.0) / 20.0  # 38.25, 53.25
    band = (rows > c_top + 1) & (rows < c_bot - 1)
    assert np.all(v["kind"][band, col] == CANOPY)
    np.testing.assert_allclose(v["depth"][band, col], 20.0, atol=0.3)
    # under the canopy the far ground is visible: rows between the band and the horizon are sky
    assert np.all(v["kind"][(rows > c_bot + 1) & (rows < 60), col] == SKY)
    assert np.all(v["kind"][rows > 61, col] == GROUND)
    # with objects off the same view is bare ground and sky
    flat = render_ground_view(t, (0.0, 0.0), math.pi / 2, 1.65, K, (120, 200), objects=False)
    assert set(np.unique(flat["kind"])) == {SKY, GROUND}


def test_satellite_tile_centre_and_north_up(world):
    t = world.town
    i, j = 400, 500
    e, n = t.e0 + j * t.mpp, t.n0 - i * t.mpp
    tile = world.render_satellite((e, n), side_px=5, mpp=t.mpp, objects=True, photometric=False)
    expect = np.clip(
        np.rint(world.satellite_raster(True, False)[i - 2 : i + 3, j - 2 : j + 3] * 255), 0, 255
    )
    np.testing.assert_array_equal(tile, expect)  # centre at (side-1)/2, rows south, cols east
    with pytest.raises(ValueError, match="leaves the town raster"):
        world.render_satellite((1e4, 0.0))


def test_drives_follow_roads_with_consistent_oxts(world):
    rng = np.random.default_rng(7)
    for _ in range(3):
        d = world.sample_drive(rng, 12)
        r, c = world.town.en_to_rc(d.gps_en_m[:, 0], d.gps_en_m[:, 1])
        types = world.town.layers["obj_type"][np.rint(r).astype(int), np.rint(c).astype(int)]
        assert np.all(types == OBJ_NONE)  # on the carriageway, not on kerbs/buildings
        step = np.diff(d.gps_en_m, axis=0)
        heading = np.arctan2(step[:, 1], step[:, 0])
        dyaw = np.angle(np.exp(1j * (heading - d.yaw_rad[:-1])))
        assert np.all(np.abs(dyaw) < 0.1)  # yaw: 0 = east, CCW, along the motion
        np.testing.assert_allclose(
            np.linalg.norm(step, axis=1) / syn.FRAME_DT_S, d.speed_mps[:-1], rtol=0.1
        )
        assert np.all((d.speed_mps > 1.5) & (d.speed_mps < 15))
    lat, lon = world.en_to_latlon(12.5, -30.0)
    e, n = world.latlon_to_en(lat, lon)
    assert abs(e - 12.5) < 1e-6 and abs(n + 30.0) < 1e-6


def test_oxts_line_fields():
    line = syn.oxts_line(49.0, 8.4, 0.5, 10.0, 0.1, 0.2, 1.0)
    v = [float(t) for t in line.split()]
    assert len(v) == 30
    assert v[5] == 0.5 and v[8] == 10.0 and v[9] == 0.0 and v[22] == 0.1
    assert math.isclose(v[6], 10 * math.sin(0.5)) and math.isclose(v[7], 10 * math.cos(0.5))


def test_camera_pose_offset():
    p = syn.camera_pose_from_gps((0.0, 0.0), 0.0)  # heading east: right is south
    np.testing.assert_allclose(p.position_en_m, (1.08, -0.26))
    p = syn.camera_pose_from_gps((0.0, 0.0), math.pi / 2)  # heading north: right is east
    np.testing.assert_allclose(p.position_en_m, (0.26, 1.08), atol=1e-12)


def test_existing_dataset_is_not_mixed(dataset, tmp_path):
    with pytest.raises(FileExistsError, match="already holds a dataset"):
        syn.main([str(dataset), *CLI_ARGS])
    out = tmp_path / "d"
    syn.write_dataset(out, frames=5, seed=1, frames_per_drive=5, town=TINY, ground_scale=0.1)
    stale = out / "raw_data" / syn.DAY_SAME_AREA / "stale.txt"
    stale.write_text("x")
    syn.write_dataset(out, frames=3, seed=1, town=TINY, ground_scale=0.1, overwrite=True)
    assert not stale.exists()
    assert len((out / "train_files.txt").read_text().splitlines()) == 1


def test_cli_split_fractions_as_ratios(tmp_path, capsys):
    """--split-fractions takes ratios (the README's long worlds: 1/13 6/13 6/13) and writes those
    parts of --frames to the three lists; parts that do not sum to 1, a negative part or a word
    are refused naming the value, and nothing is written."""
    out = tmp_path / "w"
    args = "--seed 11 --frames-per-drive 3 --town-side 80 --ground-scale 0.25 --frames 7".split()
    split = ["--split-fractions", "1/7", "3/7", "3/7"]
    assert syn.main([str(out), *args, *split, "--quiet"]) == 0
    counts = [
        len((out / f"{name}_files.txt").read_text().splitlines())
        for name in ("train", "test1", "test2")
    ]
    assert counts == [1, 3, 3]
    same = tmp_path / "py"  # the Python call the README's worlds were written with
    syn.write_dataset(
        same,
        frames=7,
        seed=11,
        frames_per_drive=3,
        town=TownConfig(side_m=80.0),
        ground_scale=0.25,
        split_fractions=(1 / 7, 3 / 7, 3 / 7),
    )

    def digests(root):
        return {
            str(f.relative_to(root)): hashlib.sha256(f.read_bytes()).hexdigest()
            for f in sorted(root.rglob("*"))
            if f.is_file() and f.suffix != ".json"
        }

    assert digests(out) == digests(same)
    for bad, says in (
        (["0.5", "0.3", "0.3"], "must sum to 1"),
        (["-0.5", "0.75", "0.75"], "'-0.5' is negative"),
        (["half", "1/4", "1/4"], "'half' is not a number"),
    ):
        with pytest.raises(SystemExit) as e:
            syn.main([str(tmp_path / "bad"), "--split-fractions", *bad, "--quiet"])
        assert e.value.code == 2
        assert says in capsys.readouterr().err
        assert not (tmp_path / "bad").exists()


def test_bad_input_errors():
    with pytest.raises(ValueError, match="margin_m"):
        syn.SyntheticWorld(0, TownConfig(side_m=80.0, margin_m=20.0))
    with pytest.raises(ValueError, match="frames=2"):
        syn.write_dataset("/nonexistent-never-written", frames=2)


def _warp_aligned(sat, K, hw, pose, swap=False, lat_sign=1.0):
    """Warp a reader-aligned tile (heading +u, prior camera at 255.5) into the ground view at the
    labelled pose (spec §2.4: camera at c + (su cos h - sv sin h, -(sv cos h + su sin h)) / mpp,
    forward (cos h, -sin h)); independent of the reader's and the world's code."""
    su, sv, th = pose[0] * 20.0, lat_sign * pose[1] * 20.0, pose[2] * 10.0 * math.pi / 180
    c = (sat.shape[0] - 1) / 2
    cam = np.array(
        [
            c + (su * math.cos(th) - sv * math.sin(th)) / MPP,
            c - (sv * math.cos(th) + su * math.sin(th)) / MPP,
        ]
    )
    f, r = np.array([math.cos(th), -math.sin(th)]), np.array([math.sin(th), math.cos(th)])
    if swap:
        f, r = r, f
    vv, uu = np.mgrid[0 : hw[0], 0 : hw[1]].astype(np.float64)
    ray = np.einsum("ij,jhw->ihw", np.linalg.inv(K), np.stack([uu, vv, np.ones_like(uu)]))
    z = 1.65 / np.where(ray[1] > 1e-9, ray[1], np.nan)
    x = z * ray[0]
    col = cam[0] + (z * f[0] + x * r[0]) / MPP
    row = cam[1] + (z * f[1] + x * r[1]) / MPP
    side = sat.shape[0]
    ok = (vv > K[1, 2] + 1) & (col >= 0) & (col <= side - 1) & (row >= 0) & (row <= side - 1)
    col, row = np.where(ok, col, 0), np.where(ok, row, 0)
    r0 = np.clip(np.floor(row), 0, side - 2).astype(int)
    q0 = np.clip(np.floor(col), 0, side - 2).astype(int)
    fr, fc = (row - r0)[..., None], (col - q0)[..., None]
    out = (sat[r0, q0] * (1 - fc) + sat[r0, q0 + 1] * fc) * (1 - fr) + (
        sat[r0 + 1, q0] * (1 - fc) + sat[r0 + 1, q0 + 1] * fc
    ) * fr
    return out, ok


def test_kitti_reader_reads_flat_world_consistently(tmp_path):
    """End to end with the project's KITTI reader: its aligned tile, warped at the file's labels,
    reproduces the flat-world ground view; swapped axes or a flipped lateral sign do not."""
    from hiacc_jax.data.kitti import KittiCrossView

    out = tmp_path / "flat"
    syn.write_dataset(
        out, frames=10, seed=2, frames_per_drive=2, town=TINY, objects=False, photometric=False
    )
    errs = {"right": [], "swap": [], "lat_flip": []}
    for name in ("test1_files.txt", "test2_files.txt"):
        ds = KittiCrossView(out, out / name, split="test")
        for i in range(len(ds)):
            it = ds[i]
            sat, grd = it["sat"].astype(np.float64), it["grd"].astype(np.float64)
            K, hw = it["K"].astype(np.float64), grd.shape[:2]
            for key, kw in (
                ("right", {}),
                ("swap", {"swap": True}),
                ("lat_flip", {"lat_sign": -1.0}),
            ):
                warped, ok = _warp_aligned(sat, K, hw, it["pose"].astype(np.float64), **kw)
                assert ok.mean() > 0.3
                errs[key].append(255 * np.abs(warped - grd)[ok].mean())
    right = np.mean(errs["right"])
    assert right < 12.0, errs
    assert np.mean(errs["swap"]) > 3 * right and np.mean(errs["lat_flip"]) > 1.5 * right, errs


def test_domain_gap_is_seeded_and_keeps_structure(world):
    K, hw = syn.kitti_camera(0.5)
    drv = world.sample_drive(np.random.default_rng(9), 1)
    pose = syn.camera_pose_from_gps(drv.gps_en_m[0], float(drv.yaw_rad[0]))
    raw = world.render_ground(pose, K, hw, photometric=False).astype(float)
    a = world.render_ground(pose, K, hw, seed=1).astype(float)
    a2 = world.render_ground(pose, K, hw, seed=1).astype(float)
    b = world.render_ground(pose, K, hw, seed=2).astype(float)
    np.testing.assert_array_equal(a, a2)
    assert np.abs(a - b).mean() > 2 and np.abs(a - raw).mean() > 3
    corr = np.corrcoef(a.mean(-1).ravel(), raw.mean(-1).ravel())[0, 1]
    assert corr > 0.6, corr  # same scene, other look
    sat_raw = world.render_satellite(drv.gps_en_m[0], photometric=False).astype(float)
    sat = world.render_satellite(drv.gps_en_m[0]).astype(float)
    assert np.abs(sat - sat_raw).mean() > 3
    assert np.corrcoef(sat.mean(-1).ravel(), sat_raw.mean(-1).ravel())[0, 1] > 0.6


@pytest.mark.slow
def test_default_town_full_size_frames():
    """The default town (400 m) at the real image size: objects, canopies, and the flat check."""
    w = syn.SyntheticWorld(0)
    K, hw = syn.kitti_camera()
    rng = np.random.default_rng(0)
    for _ in range(3):
        drv = w.sample_drive(rng, 1)
        gps, yaw = drv.gps_en_m[0], float(drv.yaw_rad[0])
        pose = syn.camera_pose_from_gps(gps, yaw)
        v = render_ground_view(w.town, pose.position_en_m, yaw, 1.65, K, hw, objects=True)
        assert np.isin(v["kind"], (OBJECT, CANOPY)).mean() > 0.05
        img = w.render_ground(pose)
        assert img.shape == (370, 1224, 3) and img.std() > 20
        flat = w.render_ground(pose, objects=False, photometric=False)
        tile = w.render_satellite(gps, objects=False, photometric=False)
        warped, inside = _homography_warp(tile, K, hw, yaw)
        assert np.abs(warped - flat)[inside].mean() < 6.0


# ----------------------------------------------------------------------------------------------
# Long drives and odometry noise (issue 14)


def test_long_drive_turns_stops_and_stays_in_town(world):
    from hiacc_jax.data.synthetic.world import FRAME_DT_S

    drv = world.sample_long_drive(np.random.default_rng(5), 150)
    assert drv.gps_en_m.shape == (150, 2)
    lim = world.config.side_m / 2
    assert np.all(np.abs(drv.gps_en_m) < lim)
    turned = np.degrees(abs(np.unwrap(drv.yaw_rad)[-1] - drv.yaw_rad[0]))
    assert turned > 45.0, turned  # at least one turn onto a crossing road
    assert (drv.speed_mps < 0.05).sum() >= 15  # a stop of >= 1.5 s
    step = np.linalg.norm(np.diff(drv.gps_en_m, axis=0), axis=1)
    assert step.max() < 12.0 * FRAME_DT_S  # no jumps
    # the oxts yaw rate and speed describe the motion: integrating them follows the drive
    yaw = drv.yaw_rad[0] + np.concatenate([[0.0], np.cumsum(
        0.5 * (drv.yaw_rate_radps[1:] + drv.yaw_rate_radps[:-1]) * FRAME_DT_S)])  # fmt: skip
    assert np.abs(np.unwrap(drv.yaw_rad) - yaw).max() < math.radians(3.0)


def test_odometry_noise_drifts_dead_reckoning():
    from hiacc_jax.data.synthetic.world import OdometryNoise, apply_odometry_noise

    v, w = np.full(300, 8.0), np.zeros(300)
    v0, w0 = apply_odometry_noise(v, w, OdometryNoise(0, 0, 0, 0), np.random.default_rng(0))
    np.testing.assert_array_equal(v0, v)
    np.testing.assert_array_equal(w0, w)
    ends = []
    for seed in range(20):
        vn, wn = apply_odometry_noise(v, w, OdometryNoise(), np.random.default_rng(seed))
        psi = np.cumsum(wn) * 0.1
        p = np.cumsum(np.stack([vn * np.cos(psi), vn * np.sin(psi)], 1) * 0.1, 0)
        ends.append(np.linalg.norm(p[-1] - [240.0, 0.0]))
    assert np.median(ends) > 2.0, ends  # several metres over 30 s
    with pytest.raises(ValueError, match="sigma_scale"):
        OdometryNoise(sigma_scale=-1.0)
