"""KITTI cross-view reader: layout, labels, intrinsics, alignment geometry, parity, errors.

Trees are written by the tests in the real layout with the real calibration file and real
split-list lines (copied into tests/data/kitti/). Parity uses a ≤ 1.5 MB subset of the reference
dump's `data/*` (tests/data/kitti/reference_data_subset.npz, built by make_reference_subset.py),
and the full dump from $HIACC_PARITY_DIR (default <repo>/../shared/parity) when present.
"""

from __future__ import annotations

import math
import shutil
from pathlib import Path

import numpy as np
import pytest
from conftest import parity_dir

from hiacc_jax import constants
from hiacc_jax.data import kitti_layout as layout
from hiacc_jax.data.errors import CorruptFileError, DataError, MissingFileError, SplitFileError
from hiacc_jax.data.kitti import KittiCrossView, align_satellite
from hiacc_jax.data.loader import BatchLoader

DATA = Path(__file__).parent / "data" / "kitti"
CALIB_TEXT = (DATA / "calib_cam_to_cam.txt").read_text()
TRAIN_LINES = (DATA / "train_files_head.txt").read_text().splitlines()
TEST_LINES = (DATA / "test1_files_head.txt").read_text().splitlines()
MPP = 0.195828508653  # spec §1
C = 255.5  # geometric centre of a 512 tile (pixel-centre coordinates)
GRD_HW = (64, 256)
PARITY_DIR = parity_dir()  # the one resolved form (tests/conftest.py)


def smooth_image(h: int, w: int, seed: int) -> np.ndarray:
    """(h, w, 3) uint8 with low-frequency structure (cheap to encode, not symmetric)."""
    rng = np.random.default_rng(seed)
    v, u = np.mgrid[0:h, 0:w] / max(h, w)
    chans = [
        127
        + 100
        * np.sin(2 * np.pi * (rng.uniform(1, 3) * u + rng.uniform(1, 3) * v) + rng.uniform(0, 6))
        for _ in range(3)
    ]
    return np.clip(np.stack(chans, -1), 0, 255).astype(np.uint8)


def write_tree(
    root: Path,
    rel_paths,
    *,
    grd_hw=(370, 1224),
    yaw_of=lambda n: 0.3 * n - 1.0,
    calib_text=CALIB_TEXT,
    grd=None,
    sat=None,
) -> Path:
    """Write frames for `rel_paths` under root (real calibration copied to every day)."""
    for n, rel in enumerate(rel_paths):
        day = rel.split("/")[0]
        layout.write_frame(
            root,
            rel,
            smooth_image(*grd_hw, seed=n) if grd is None else grd,
            smooth_image(512, 512, seed=100 + n) if sat is None else sat,
            layout.make_oxts_values(
                lat=49.0 + n * 1e-4, lon=8.4, alt=110.0, yaw=yaw_of(n), navstat=4, numsats=10
            ),
            calib_text=calib_text
            if not (root / "raw_data" / day / "calib_cam_to_cam.txt").exists()
            else None,
        )
    return root


@pytest.fixture(scope="module")
def tree(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("kitti")
    rels = [line.split()[0] for line in TRAIN_LINES + TEST_LINES]
    write_tree(root, rels)
    shutil.copy(DATA / "train_files_head.txt", root / "train.txt")
    shutil.copy(DATA / "test1_files_head.txt", root / "test1.txt")
    return root


def single_frame_tree(root: Path, **kwargs) -> tuple[Path, Path]:
    """A one-frame test-split tree using the first real test1 line; returns (root, split file)."""
    write_tree(root, [TEST_LINES[0].split()[0]], **kwargs)
    split = root / "test.txt"
    split.write_text(TEST_LINES[0] + "\n")
    return root, split


# ------------------------------------------------------------------------------------------------
# split lists


def test_split_files_parse_real_lines_and_reject_bad_ones(tmp_path):
    train = layout.read_split_file(DATA / "train_files_head.txt", with_offsets=False)
    test = layout.read_split_file(DATA / "test1_files_head.txt", with_offsets=True)
    assert [e.rel_path for e in train] == TRAIN_LINES
    assert test[0].offsets == (-0.3455326, -0.9653194, -0.0077375486)
    assert [e.line_no for e in test] == [1, 2, 3, 4]

    # no trailing newline: the last character (a digit) is kept, unlike the reference
    f = tmp_path / "no_newline.txt"
    f.write_text("\n".join(TEST_LINES))
    assert layout.read_split_file(f, with_offsets=True)[-1].offsets[2] == -0.2835659

    cases = {
        "fields": (TEST_LINES[0] + "\n" + TEST_LINES[1].rsplit(" ", 1)[0] + "\n", ":2:", "4 field"),
        "train_as_test": (TRAIN_LINES[0] + "\n", ":1:", "4 field"),
        "number": (TEST_LINES[0].replace("-0.3455326", "abc") + "\n", ":1:", "not numbers"),
        "range": (TEST_LINES[0].replace("-0.3455326", "1.5") + "\n", ":1:", "[-1, 1]"),
        "path": ("2011_09_26/0000000048.png 0 0 0\n", ":1:", "<day>/<drive>"),
    }
    for name, (text, where, what) in cases.items():
        f = tmp_path / f"{name}.txt"
        f.write_text(text)
        with pytest.raises(SplitFileError) as info:
            layout.read_split_file(f, with_offsets=True)
        assert f"{f}{where}" in str(info.value) and what in str(info.value), name
    with pytest.raises(SplitFileError, match=r"test_as_train.txt:1: .*1 field"):
        (tmp_path / "test_as_train.txt").write_text(TEST_LINES[0])
        layout.read_split_file(tmp_path / "test_as_train.txt", with_offsets=False)


def test_layout_writer_round_trips(tmp_path):
    rel = TRAIN_LINES[0]
    grd, sat = smooth_image(370, 1224, 1), smooth_image(512, 512, 2)
    oxts = layout.make_oxts_values(lat=49.01, lon=8.43, yaw=-2.6087069803847, vf=7.5)
    paths = layout.write_frame(tmp_path, rel, grd, sat, oxts, CALIB_TEXT)
    assert (
        paths.grd_png
        == tmp_path / "raw_data/2011_09_26/2011_09_26_drive_0002_sync/image_02/data/0000000048.png"
    )
    assert (
        paths.oxts_txt
        == tmp_path / "raw_data/2011_09_26/2011_09_26_drive_0002_sync/oxts/data/0000000048.txt"
    )
    assert paths.calib_txt == tmp_path / "raw_data/2011_09_26/calib_cam_to_cam.txt"
    assert paths.sat_png == tmp_path / "satmap/2011_09_26/2011_09_26_drive_0002_sync/0000000048.png"
    np.testing.assert_array_equal(layout.read_png_rgb(paths.grd_png), grd)
    np.testing.assert_array_equal(layout.read_png_rgb(paths.sat_png), sat)
    np.testing.assert_array_equal(layout.read_oxts(paths.oxts_txt), oxts)
    assert len(paths.oxts_txt.read_text().split()) == 30
    calib = layout.read_calib(paths.calib_txt)
    assert layout.calib_s_rect_02(calib, "x") == (370, 1224)
    np.testing.assert_array_equal(
        layout.calib_p_rect_02(calib, "x")[0], [707.0493, 0, 604.0814, 45.75831]
    )


# ------------------------------------------------------------------------------------------------
# the reader on a written tree


@pytest.mark.parametrize("preset", ["default", "reference"])
def test_reader_shapes_dtypes_and_intrinsics(tree, preset):
    ds = KittiCrossView(tree, tree / "test1.txt", split="test", grd_hw=GRD_HW, preset=preset)
    assert len(ds) == 4
    item = ds[1]
    assert item["sat"].shape == (512, 512, 3) and item["sat"].dtype == np.float32
    assert item["grd"].shape == (*GRD_HW, 3) and item["grd"].dtype == np.float32
    assert 0.0 <= item["sat"].min() and item["sat"].max() <= 1.0
    assert 0.0 <= item["grd"].min() and item["grd"].max() <= 1.0
    assert item["pose"].shape == (3,) and item["pose"].dtype == np.float32
    assert item["K"].shape == (3, 3) and item["K"].dtype == np.float32
    assert item["path"] == TEST_LINES[1].split()[0]
    np.testing.assert_array_equal(item["grd_original_hw"], [370, 1224])
    # yaw from the oxts file the tree wrote for this frame (index 4 + 1 in the written order)
    assert item["yaw_rad"] == np.float32(0.3 * (len(TRAIN_LINES) + 1) - 1.0)

    fx, cx, fy, cy = 707.0493, 604.0814, 707.0493, 180.5066  # P_rect_02 of the real calib file
    h, w = GRD_HW
    if preset == "default":  # actual size 1224x370, pixel-centre consistent
        sx, sy = w / 1224, h / 370
        expected = [
            [fx * sx, 0, (cx + 0.5) * sx - 0.5],
            [0, fy * sy, (cy + 0.5) * sy - 0.5],
            [0, 0, 1],
        ]
    else:  # the reference's constant 1242x375
        sx, sy = w / 1242, h / 375
        expected = [[fx * sx, 0, cx * sx], [0, fy * sy, cy * sy], [0, 0, 1]]
    np.testing.assert_allclose(item["K"], expected, rtol=1e-6)
    np.testing.assert_allclose(item["K_original"], [[fx, 0, cx], [0, fy, cy], [0, 0, 1]], rtol=1e-7)

    # the ground image is the written one, resized: a block mean is preserved, orientation kept
    raw = layout.read_png_rgb(ds.paths(1).grd_png).astype(np.float64) / 255
    np.testing.assert_allclose(item["grd"].mean((0, 1)), raw.mean((0, 1)), atol=2e-3)
    np.testing.assert_allclose(
        item["grd"][: h // 2, : w // 2].mean((0, 1)), raw[:185, :612].mean((0, 1)), atol=5e-3
    )


def test_test_labels_equal_file_offsets(tree):
    for preset in ("default", "reference"):
        ds = KittiCrossView(tree, tree / "test1.txt", split="test", grd_hw=GRD_HW, preset=preset)
        for i, line in enumerate(TEST_LINES):
            expected = np.array([float(x) for x in line.split()[1:]], np.float32)
            np.testing.assert_array_equal(ds[i]["pose"], expected)
            np.testing.assert_array_equal(ds.item(i, epoch=7)["pose"], expected)  # epoch ignored


def test_training_offsets_reproducible_per_seed_epoch_index(tree):
    def make(seed):
        return KittiCrossView(tree, tree / "train.txt", split="train", grd_hw=GRD_HW, seed=seed)

    a, b = make(5), make(5)
    # order independent: b loads in reverse, as a different worker would
    poses_a = {(e, i): a.item(i, epoch=e)["pose"] for e in (0, 1) for i in range(len(a))}
    poses_b = {(e, i): b.item(i, epoch=e)["pose"] for e in (1, 0) for i in reversed(range(len(b)))}
    for key in poses_a:
        np.testing.assert_array_equal(poses_a[key], poses_b[key])
    assert all(np.all(np.abs(p) <= 1) for p in poses_a.values())
    for i in range(len(a)):
        assert not np.allclose(poses_a[0, i], poses_a[1, i])  # differs across epochs
        assert not np.allclose(poses_a[0, i], make(6).pose_labels(i, epoch=0))  # and seeds
    assert len({tuple(p) for p in poses_a.values()}) == len(poses_a)  # and indices
    np.testing.assert_array_equal(a[2]["pose"], poses_a[0, 2])
    # the image is aligned with the drawn label
    item = a.item(2, epoch=1)
    raw_sat = layout.read_png_rgb(a.paths(2).sat_png)
    yaw = layout.read_oxts(a.paths(2).oxts_txt)[layout.OXTS_YAW_INDEX]
    np.testing.assert_array_equal(item["sat"], align_satellite(raw_sat, yaw, item["pose"]))


# ------------------------------------------------------------------------------------------------
# alignment geometry: dot tests against spec §3.4 / §2.4


def dot_image(p_uv, sigma=2.0) -> np.ndarray:
    v, u = np.mgrid[0:512, 0:512]
    g = 255 * np.exp(-((u - p_uv[0]) ** 2 + (v - p_uv[1]) ** 2) / (2 * sigma**2))
    return np.repeat(np.round(g).astype(np.uint8)[..., None], 3, -1)


def centroid(img) -> np.ndarray:
    w = img[..., 0].astype(np.float64)
    w = np.where(w > 0.02 * w.max(), w, 0)
    v, u = np.mgrid[0:512, 0:512]
    return np.array([(w * u).sum() / w.sum(), (w * v).sum() / w.sum()])


def camera_raw_position(yaw):
    """Raw north-up pixel of the left camera: GPS at the centre + 1.08 m forward + 0.26 m right."""
    fwd = np.array([math.cos(yaw), -math.sin(yaw)])  # yaw 0 = east = +u, CCW as seen from above
    right = np.array([math.sin(yaw), math.cos(yaw)])  # +90° clockwise on screen (v down)
    return C + (1.08 * fwd + 0.26 * right) / MPP


def expected_camera_uv(pose, rot_range=10.0, shift=20.0):
    """Spec §2.4: Δu = (su cos h − sv sin h)/α, Δv = −(sv cos h + su sin h)/α."""
    su, sv, h = pose[0] * shift, pose[1] * shift, math.radians(pose[2] * rot_range)
    return np.array(
        [
            C + (su * math.cos(h) - sv * math.sin(h)) / MPP,
            C - (sv * math.cos(h) + su * math.sin(h)) / MPP,
        ]
    )


# Where a dot may land relative to the exact geometry. "default" is one bilinear warp (measured
# ≤ 0.02 px). "reference" reproduces the authors' two nearest-neighbour rotations, whose rounding
# moves a whole dot by up to ~0.5 px (locally a constant sub-pixel translation, so a wider dot does
# not average it out); PIL's own pipeline shows the same 0.5 px (measured max 0.49–0.51 px over 40
# random poses). test_reference_preset_matches_pil_staged_pipeline checks it against PIL at 0.25 px.
DOT_TOLERANCE_PX = {"default": 0.25, "reference": 0.75}
_rng = np.random.default_rng(2024)
DOT_CASES = [
    (0.7, (-0.3455326, -0.9653194, -0.0077375486)),
    (-2.6, (0.37390798, 0.36219868, -0.75242347)),
    (3.0, (0.933891, 0.42439047, 0.95673674)),
    (1.2, (0.0, 0.0, 0.0)),
    (-0.4, (-0.8, 0.6, 1.0)),
] + [(float(_rng.uniform(-np.pi, np.pi)), tuple(_rng.uniform(-1, 1, 3))) for _ in range(6)]


@pytest.mark.parametrize("preset", ["default", "reference"])
@pytest.mark.parametrize("yaw,pose", DOT_CASES)
def test_dot_lands_where_the_reference_geometry_puts_it(preset, yaw, pose):
    tol = DOT_TOLERANCE_PX[preset]
    # a dot at the camera position lands at the labelled camera pixel (§2.4)
    out = align_satellite(dot_image(camera_raw_position(yaw)), yaw, pose, preset=preset)
    assert np.linalg.norm(centroid(out) - expected_camera_uv(pose)) < tol
    # a dot elsewhere: vehicle-frame offset (fwd, right) from the camera, then shift, then rotate
    # the map about the centre by θ̂·10° counter-clockwise as displayed (§3.4 steps 3–5)
    fwd, right = 9.0, -14.0  # metres
    p = (
        camera_raw_position(yaw)
        + (
            fwd * np.array([math.cos(yaw), -math.sin(yaw)])
            + right * np.array([math.sin(yaw), math.cos(yaw)])
        )
        / MPP
    )
    d = np.array([fwd / MPP + pose[0] * 20 / MPP, right / MPP - pose[1] * 20 / MPP])
    h = math.radians(pose[2] * 10)
    q = C + np.array(
        [d[0] * math.cos(h) + d[1] * math.sin(h), -d[0] * math.sin(h) + d[1] * math.cos(h)]
    )
    out = align_satellite(dot_image(p), yaw, pose, preset=preset)
    assert np.linalg.norm(centroid(out) - q) < tol


def pil_staged_alignment(sat_u8, yaw, pose):
    """Spec §3.4 steps 2–5 run with PIL (the reference's library), as an oracle."""
    image = pytest.importorskip("PIL.Image")
    s = 20 / MPP
    im = image.fromarray(sat_u8).rotate(-math.degrees(yaw))  # nearest, about the centre
    im = im.transform(im.size, image.AFFINE, (1, 0, 1.08 / MPP, 0, 1, 0.26 / MPP), image.BILINEAR)
    gx, gy = -pose[0], -pose[1]
    im = im.transform(im.size, image.AFFINE, (1, 0, gx * s, 0, 1, -gy * s), image.BILINEAR)
    return np.asarray(im.rotate(pose[2] * 10)).astype(np.float32) / 255


def test_reference_preset_matches_pil_staged_pipeline():
    raw = np.load(DATA / "reference_data_subset.npz")["raw_sat_hwc"]
    for yaw, pose in DOT_CASES[::2]:
        ours = align_satellite(raw, yaw, pose, preset="reference")
        mad = np.abs(ours - pil_staged_alignment(raw, yaw, pose)).mean()
        assert mad < 2 / 255, (yaw, pose, mad * 255)  # measured 0.62–0.82 / 255
        dot = dot_image(camera_raw_position(yaw))
        ours = centroid(align_satellite(dot, yaw, pose, preset="reference"))
        theirs = centroid(pil_staged_alignment(dot, yaw, pose))
        assert np.linalg.norm(ours - theirs) < 0.25, (yaw, pose)  # measured ≤ 0.08 px


@pytest.mark.parametrize("preset", ["default", "reference"])
def test_dot_ahead_of_the_vehicle_ends_up_at_plus_u(preset):
    for yaw in (0.0, 1.0, 2.5, -1.9):
        ahead = C + 40 * np.array([math.cos(yaw), -math.sin(yaw)])  # 40 px along the heading
        uv = centroid(align_satellite(dot_image(ahead), yaw, (0, 0, 0), preset=preset))
        assert uv[0] > C + 30 and abs(uv[1] - C) < 2, (yaw, uv)


def test_dot_through_the_reader(tmp_path):
    yaw, pose = 2.2, (0.2, -0.5, 0.6)
    root, split = single_frame_tree(
        tmp_path, yaw_of=lambda n: yaw, sat=dot_image(camera_raw_position(yaw))
    )
    split.write_text(f"{TEST_LINES[0].split()[0]} {pose[0]} {pose[1]} {pose[2]}\n")
    for preset in ("default", "reference"):
        item = KittiCrossView(root, split, split="test", grd_hw=GRD_HW, preset=preset)[0]
        error_px = np.linalg.norm(centroid(item["sat"]) - expected_camera_uv(pose))
        assert error_px < DOT_TOLERANCE_PX[preset], (preset, error_px)


# ------------------------------------------------------------------------------------------------
# parity with the reference dump's data/*


def parity_tree(root: Path, raw_sat, raw_grd, yaw, p_rect) -> tuple[Path, Path]:
    """The dump's frame under the three real test1 paths whose offsets the dump used."""
    calib = layout.calib_text_with(CALIB_TEXT, P_rect_02=p_rect, S_rect_02=[1242, 375])
    rels = [line.split()[0] for line in TEST_LINES[:3]]
    write_tree(root, rels, grd=raw_grd, sat=raw_sat, yaw_of=lambda n: yaw, calib_text=calib)
    split = root / "test.txt"
    split.write_text("\n".join(TEST_LINES[:3]))
    return root, split


def check_parity(ds, labels, k_ref, sat_ref_hwc, grd_ref_hwc, sat_index, grd_cols):
    for i in range(3):
        item = ds[i]
        np.testing.assert_array_equal(item["pose"], labels[i])
        np.testing.assert_allclose(item["K"], k_ref[i], rtol=1e-5, atol=0)
        sat_mad = np.abs(item["sat"][sat_index] - sat_ref_hwc[i] / 255.0).mean()
        grd_mad = np.abs(item["grd"][:, grd_cols] - grd_ref_hwc / 255.0).mean()
        assert sat_mad < 2 / 255, (i, sat_mad * 255)
        assert grd_mad < 2 / 255, (i, grd_mad * 255)


def test_parity_with_reference_subset(tmp_path):
    s = np.load(DATA / "reference_data_subset.npz")
    np.testing.assert_array_equal(s["labels"], s["list_offsets"])
    c0, c1 = s["raw_grd_cols"]
    raw_grd = np.zeros((*s["raw_grd_hw"], 3), np.uint8)
    raw_grd[:, c0:c1] = s["raw_grd_band_hwc"]
    root, split = parity_tree(
        tmp_path, s["raw_sat_hwc"], raw_grd, float(s["yaw_rad"]), s["P_rect_02"]
    )
    ds = KittiCrossView(root, split, split="test", preset="reference")
    np.testing.assert_array_equal(
        np.array([[float(x) for x in ln.split()[1:]] for ln in TEST_LINES[:3]], np.float32),
        s["list_offsets"],
    )
    stride = int(s["sat_stride"])
    o0, o1 = s["grd_cols"]
    check_parity(
        ds,
        s["labels"],
        s["K"],
        s["sat_u8_chw_strided"].transpose(0, 2, 3, 1),
        s["grd_u8_chw_cols"].transpose(1, 2, 0),
        (slice(None, None, stride), slice(None, None, stride)),
        slice(o0, o1),
    )


def test_parity_with_full_reference_dump(tmp_path):
    dump_path = PARITY_DIR / "peer_dump.npz"
    if not dump_path.exists():
        pytest.skip(f"reference dump {dump_path} not present (set HIACC_PARITY_DIR)")
    d = np.load(dump_path)
    root, split = parity_tree(
        tmp_path,
        d["data/raw_sat_hwc"],
        d["data/raw_grd_hwc"],
        float(d["data/yaw_rad"]),
        d["data/P_rect_02"],
    )
    ds = KittiCrossView(root, split, split="test", preset="reference")
    check_parity(
        ds,
        d["data/labels"],
        d["data/K"],
        d["data/sat_u8_chw"].transpose(0, 2, 3, 1),
        d["data/grd_u8_chw"].transpose(1, 2, 0),
        (slice(None), slice(None)),
        slice(None),
    )


# ------------------------------------------------------------------------------------------------
# errors name the file (and the list line)


def _break(paths: layout.FramePaths, what: str) -> Path:
    if what == "truncated_grd":
        data = paths.grd_png.read_bytes()
        paths.grd_png.write_bytes(data[: len(data) // 2])
        return paths.grd_png
    if what == "truncated_sat":
        data = paths.sat_png.read_bytes()
        paths.sat_png.write_bytes(data[:-12])  # only the IEND chunk missing
        return paths.sat_png
    if what == "oxts_fields":
        paths.oxts_txt.write_text(" ".join(paths.oxts_txt.read_text().split()[:6]) + "\n")
        return paths.oxts_txt
    if what == "no_p_rect":
        paths.calib_txt.write_text(CALIB_TEXT.replace("P_rect_02", "P_rect_0X"))
        return paths.calib_txt
    if what == "sat_size":
        layout.write_png_rgb(paths.sat_png, smooth_image(256, 512, 0))
        return paths.sat_png
    target = {
        "grd": paths.grd_png,
        "oxts": paths.oxts_txt,
        "calib": paths.calib_txt,
        "sat": paths.sat_png,
    }[what]
    target.unlink()
    return target


@pytest.mark.parametrize(
    "what,error",
    [
        ("grd", MissingFileError),
        ("oxts", MissingFileError),
        ("calib", MissingFileError),
        ("sat", MissingFileError),
        ("truncated_grd", CorruptFileError),
        ("truncated_sat", CorruptFileError),
        ("oxts_fields", CorruptFileError),
        ("no_p_rect", CorruptFileError),
        ("sat_size", CorruptFileError),
    ],
)
def test_bad_files_raise_errors_naming_file_and_line(tmp_path, what, error):
    root, split = single_frame_tree(tmp_path)
    ds = KittiCrossView(root, split, split="test", grd_hw=GRD_HW)
    bad = _break(ds.paths(0), what)
    with pytest.raises(error) as info:
        ds[0]
    message = str(info.value)
    assert str(bad) in message and f"{split}:1 ({TEST_LINES[0].split()[0]})" in message, message
    # the loader re-raises it in the main thread with the same information
    with pytest.raises(DataError) as info:
        next(iter(BatchLoader(ds, batch_size=1, num_workers=2)))
    assert str(bad) in str(info.value) and f"{split}:1" in str(info.value)


def test_default_preset_rejects_image_size_not_matching_s_rect(tmp_path):
    root, split = single_frame_tree(tmp_path, grd_hw=(375, 1242))  # calib says 1224x370
    with pytest.raises(CorruptFileError, match=r"1242x375 .*S_rect_02 1224x370"):
        KittiCrossView(root, split, split="test", grd_hw=GRD_HW)[0]
    # the reference preset ignores S_rect_02 (their constant 1242x375)
    item = KittiCrossView(root, split, split="test", grd_hw=GRD_HW, preset="reference")[0]
    np.testing.assert_allclose(item["K"][0, 0], 707.0493 * 256 / 1242, rtol=1e-6)


def test_split_file_and_index_errors(tmp_path, tree):
    with pytest.raises(MissingFileError, match="nope.txt"):
        KittiCrossView(tree, tmp_path / "nope.txt", split="test")
    with pytest.raises(SplitFileError, match=r"train.txt:1: .*4 field"):
        KittiCrossView(tree, tree / "train.txt", split="test")
    with pytest.raises(IndexError):
        KittiCrossView(tree, tree / "train.txt")[len(TRAIN_LINES)]
    assert constants.KITTI_SAT_METERS_PER_PIXEL == pytest.approx(MPP, rel=1e-12)


def test_loader_batches_reader_items(tree):
    ds = KittiCrossView(tree, tree / "train.txt", split="train", grd_hw=GRD_HW, seed=1)
    loader = BatchLoader(ds, batch_size=3, shuffle=True, seed=2, num_workers=2)
    batches = list(loader.epoch(4))
    assert [len(b["path"]) for b in batches] == [3, 1]
    first = batches[0]
    assert first["sat"].shape == (3, 512, 512, 3) and first["grd"].shape == (3, *GRD_HW, 3)
    assert first["K"].shape == (3, 3, 3) and first["pose"].shape == (3, 3)
    order = loader.order(4)
    assert first["path"] == [TRAIN_LINES[i] for i in order[:3]]
    for j, i in enumerate(order[:3]):  # the batch holds exactly the epoch-4 items
        np.testing.assert_array_equal(first["pose"][j], ds.pose_labels(int(i), epoch=4))


# ------------------------------------------------------------------------------------------------
# values that parse but cannot be right (issue 16)


@pytest.mark.parametrize(
    "index,value",
    [(0, float("nan")), (0, 0.0), (5, -707.0493), (5, 0.0), (3, float("inf")), (11, float("nan"))],
)
def test_p_rect_02_with_bad_focal_lengths_or_non_finite_entries_is_rejected(tmp_path, index, value):
    p = layout.calib_p_rect_02(layout.parse_calib_text(CALIB_TEXT, "real"), "real").ravel()
    p[index] = value
    root, split = single_frame_tree(tmp_path)
    ds = KittiCrossView(root, split, split="test", grd_hw=GRD_HW)
    calib = ds.paths(0).calib_txt
    calib.write_text(layout.calib_text_with(CALIB_TEXT, P_rect_02=p))  # the writer would refuse
    with pytest.raises(CorruptFileError) as info:
        ds[0]
    assert f"{calib}" in str(info.value) and "P_rect_02" in str(info.value), str(info.value)


@pytest.mark.parametrize("what", ["grd", "sat"])
@pytest.mark.parametrize("content", [b"", b"not an image at all"])
def test_empty_or_undecodable_png_names_the_file(tmp_path, what, content):
    root, split = single_frame_tree(tmp_path)
    ds = KittiCrossView(root, split, split="test", grd_hw=GRD_HW)
    bad = ds.paths(0).grd_png if what == "grd" else ds.paths(0).sat_png
    bad.write_bytes(content)
    with pytest.raises(CorruptFileError, match="cannot be decoded") as info:
        ds[0]
    assert str(bad) in str(info.value)
    with pytest.raises(CorruptFileError, match=r"empty|cannot be decoded"):
        layout.read_png_rgb(bad)


def test_utf8_bom_at_the_start_of_a_split_list_is_not_part_of_the_path(tmp_path):
    root, split = single_frame_tree(tmp_path)
    rel = TEST_LINES[0].split()[0]
    split.write_bytes(b"\xef\xbb\xbf" + (TEST_LINES[0] + "\n").encode())
    assert layout.read_split_file(split, with_offsets=True)[0].rel_path == rel
    assert KittiCrossView(root, split, split="test", grd_hw=GRD_HW)[0]["path"] == rel
    train = tmp_path / "train_bom.txt"
    train.write_text("\ufeff" + rel + "\n", encoding="utf-8")
    assert layout.read_split_file(train, with_offsets=False)[0].rel_path == rel


@pytest.mark.parametrize(
    "field,value",
    [
        ("yaw", 1e30),
        ("yaw", float("nan")),
        ("yaw", float("-inf")),
        ("yaw", 7.0),
        ("lat", float("nan")),
        ("lat", 91.0),
        ("lon", 1e3),
        ("vf", float("inf")),
        ("vl", 1e30),
        ("wu", float("nan")),
        ("wu", 50.0),
    ],
)
def test_impossible_oxts_values_are_rejected_naming_file_and_field(tmp_path, field, value):
    values = layout.make_oxts_values(lat=49.0, lon=8.4, yaw=0.5, vf=10.0, wu=0.1)
    values[layout.OXTS_FIELDS.index(field)] = value
    path = tmp_path / "0000000000.txt"
    path.write_text(layout.format_oxts(values))
    with pytest.raises(CorruptFileError) as info:
        layout.read_oxts(path)
    assert str(path) in str(info.value) and f"'{field}'" in str(info.value), str(info.value)


def test_plausible_oxts_values_are_kept(tmp_path):
    values = layout.make_oxts_values(
        lat=-89.9, lon=-179.9, yaw=-math.pi, vf=-3.0, vl=0.4, wu=-1.5, vn=1e9, ax=float("nan")
    )  # fields nobody reads (vn, ax) are not judged
    path = tmp_path / "0000000000.txt"
    path.write_text(layout.format_oxts(values))
    np.testing.assert_array_equal(layout.read_oxts(path), values)
