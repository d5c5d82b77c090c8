"""The on-disk layout of the Ford multi-AV seasonal dataset: paths, logs, frame lists (numpy only).

Layout (the authors' README; satellite tiles placed inside each log folder)::

    <root>/Calibration-V2/V2/camera<Camera>_body.yaml         camera -> body extrinsics (ROS yaml)
    <root>/Calibration-V2/V2/camera<Camera>Intrinsics.yaml    K, height, width (ROS CameraInfo yaml)
    <root>/<date>/V2/Log<N>/<date>-V2-Log<N>-FL/<stamp>.png   ground images, one folder per camera
    <root>/<date>/V2/Log<N>/SatelliteMaps_18/<s_lat>_<s_lon>.png   north-up tiles (zoom 18, scale 2)
    <root>/<date>/V2/Log<N>/grd_sat_quaternion_latlon.txt          all frames of the log
    <root>/<date>/V2/Log<N>/grd_sat_quaternion_latlon_test.txt     test frames with fixed offsets

A line of ``grd_sat_quaternion_latlon.txt`` is ``name q0 q1 q2 q3 g_lat g_lon s_lat s_lon``:
``name`` is the ground frame (``<stamp>.txt``; its image is ``<stamp>.png``), ``q = (w, x, y, z)``
the body-to-world rotation (world = NED: x north, y east, z down), ``g_lat, g_lon`` the body's GPS
fix and ``s_lat, s_lon`` the centre of its satellite tile, whose file name is made of these two
tokens exactly as written. The test file adds three fields, the fixed offsets in the Ford
reference's own convention (see :mod:`hiacc_jax.data.ford`). The frame index of a line is its
0-based line number; the paper's per-log train frame ranges (``FORD_TRAIN_LOGS``) index these lines.

The calibration files are read by :mod:`hiacc_jax.data.ford_calib`, the items made by
:class:`hiacc_jax.data.ford.FordMultiAV`.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass

import numpy as np

from hiacc_jax.data.errors import MissingFileError, SplitFileError

SATMAP_DIR = "SatelliteMaps_18"
DATA_FILE = "grd_sat_quaternion_latlon.txt"
DATA_FILE_TEST = "grd_sat_quaternion_latlon_test.txt"
CALIB_DIR = os.path.join("Calibration-V2", "V2")
#: Zoom and scale of the satellite tiles (Google static maps).
FORD_SAT_ZOOM = 18
FORD_SAT_SCALE = 2

#: Camera short names → calibration file stem and image-folder suffix.
FORD_CAMERAS = {
    "FL": "FrontLeft",
    "FR": "FrontRight",
    "SL": "SideLeft",
    "SR": "SideRight",
    "RL": "RearLeft",
    "RR": "RearRight",
}

# The paper's logs and frame ranges (half-open [start, stop) line ranges), index i of the train
# list pairs with index i of the test list (one model per pair, README `--train_log_start i`).
# 2017-08-04/V2/Log3 appears in both, with disjoint frames.
FORD_TRAIN_LOGS: tuple[tuple[str, tuple[tuple[int, int], ...]], ...] = (
    ("2017-10-26/V2/Log1", ((4500, 8500),)),
    ("2017-10-26/V2/Log2", ((0, 3150), (6000, 9200), (11000, 15000))),
    ("2017-08-04/V2/Log3", ((0, 1500),)),
    ("2017-10-26/V2/Log4", ((0, 7466),)),
    ("2017-08-04/V2/Log5", ((0, 3200), (5300, 9900), (10500, 11130))),
    ("2017-08-04/V2/Log6", ((1000, 3500), (4500, 5000), (7000, 7857))),
)
# The reference's test loader reads every line of the test file (its use of these ranges is
# commented out); they are kept here for reference and for `frame_indices=` use.
FORD_TEST_LOGS: tuple[tuple[str, tuple[tuple[int, int], ...]], ...] = (
    ("2017-08-04/V2/Log1", ((100, 200), (5000, 5500), (7000, 8500))),
    ("2017-08-04/V2/Log2", ((2500, 3000), (8500, 10500), (12500, 13727))),
    ("2017-08-04/V2/Log3", ((3500, 5000),)),
    ("2017-08-04/V2/Log4", ((1500, 2500), (4000, 4500), (7000, 9011))),
    ("2017-10-26/V2/Log5", ((0, 3500),)),
    ("2017-10-26/V2/Log6", ((2000, 2500), (3500, 4000))),
)


def paper_frame_indices(log: str, split: str) -> np.ndarray:
    """The paper's frame (line) indices of ``log`` for ``split`` ∈ {"train", "test"}, int64."""
    table = {"train": FORD_TRAIN_LOGS, "test": FORD_TEST_LOGS}.get(split)
    if table is None:
        raise ValueError(f"split must be 'train' or 'test', got {split!r}")
    for name, ranges in table:
        if name == log:
            return np.concatenate([np.arange(a, b, dtype=np.int64) for a, b in ranges])
    raise ValueError(
        f"{log!r} is not one of the paper's {split} logs {[n for n, _ in table]}; "
        f"pass frame_indices='all' or a list of line indices"
    )


# ----------------------------------------------------------------------------------------------
# Paths


def calib_paths(root: str, camera: str) -> tuple[str, str]:
    """(intrinsics yaml, camera → body extrinsics yaml) of ``camera`` (a key of FORD_CAMERAS)."""
    if camera not in FORD_CAMERAS:
        raise ValueError(f"camera must be one of {sorted(FORD_CAMERAS)}, got {camera!r}")
    stem = FORD_CAMERAS[camera]
    return (
        os.path.join(root, CALIB_DIR, f"camera{stem}Intrinsics.yaml"),
        os.path.join(root, CALIB_DIR, f"camera{stem}_body.yaml"),
    )


def pose_file_path(root: str, log: str, split: str) -> str:
    """The pose file of ``log``: all frames ("train") or the test frames with offsets ("test")."""
    return os.path.join(root, log, DATA_FILE if split == "train" else DATA_FILE_TEST)


def image_dir(root: str, log: str, camera: str) -> str:
    """The folder of ``camera``'s ground images of ``log``: ``<log>/<date>-V2-Log<N>-<camera>``."""
    return os.path.join(root, log, log.replace("/", "-") + "-" + camera)


def ground_image_name(frame_name: str) -> str:
    """Image file name of a pose-file frame name: ``<stamp>.txt`` → ``<stamp>.png``."""
    stem = frame_name[:-4] if frame_name.endswith(".txt") else os.path.splitext(frame_name)[0]
    return stem + ".png"


def sat_tile_path(root: str, log: str, sat_lat_token: str, sat_lon_token: str) -> str:
    """The satellite tile of a frame, named by the pose line's tile-centre tokens verbatim."""
    return os.path.join(root, log, SATMAP_DIR, f"{sat_lat_token}_{sat_lon_token}.png")


# ----------------------------------------------------------------------------------------------
# The pose file


@dataclass(frozen=True)
class FordFrame:
    """One line of a Ford pose file."""

    line_index: int
    name: str
    q_body_world_wxyz: tuple[float, float, float, float]
    gps_lat_deg: float
    gps_lon_deg: float
    sat_lat_token: str
    sat_lon_token: str
    ford_offsets: tuple[float, float, float] | None  # (fu, fv, fθ) of the test file


def read_pose_file(path: str, with_offsets: bool) -> list[FordFrame]:
    """Parse a ``grd_sat_quaternion_latlon[_test].txt`` file (9 or 12 fields a line)."""
    if not os.path.isfile(path):
        raise MissingFileError(f"Ford pose file {path} does not exist")
    want = 12 if with_offsets else 9
    frames = []
    with open(path, encoding="utf-8-sig") as f:  # a BOM is not part of the first frame name
        lines = f.read().splitlines()
    while lines and not lines[-1].strip():  # trailing blank lines shift no frame index
        lines.pop()
    for i, line in enumerate(lines):
        fields = line.split()
        if not fields:
            raise SplitFileError(f"{path}:{i + 1}: empty line")
        if len(fields) != want:
            raise SplitFileError(
                f"{path}:{i + 1}: expected {want} fields, got {len(fields)}: {line.strip()!r}"
            )
        try:
            nums = [float(v) for v in fields[1:]]
        except ValueError as e:
            raise SplitFileError(f"{path}:{i + 1}: non-numeric field ({e})") from e
        if not all(math.isfinite(v) for v in nums):
            raise SplitFileError(f"{path}:{i + 1}: non-finite field")
        if with_offsets and not all(-1.0 <= v <= 1.0 for v in nums[8:11]):
            raise SplitFileError(f"{path}:{i + 1}: offsets must be in [-1, 1]: {nums[8:11]}")
        frames.append(
            FordFrame(
                line_index=i,
                name=fields[0],
                q_body_world_wxyz=tuple(nums[0:4]),
                gps_lat_deg=nums[4],
                gps_lon_deg=nums[5],
                sat_lat_token=fields[7],
                sat_lon_token=fields[8],
                ford_offsets=tuple(nums[8:11]) if with_offsets else None,
            )
        )
    if not frames:
        raise SplitFileError(f"Ford pose file {path} lists no frames")
    return frames
