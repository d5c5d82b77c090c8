"""Ford multi-AV seasonal dataset reader for cross-view localization (numpy + opencv only).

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
reference's own convention (see "Labels" below). The frame index of a line is its 0-based line
number; the paper's per-log train frame ranges (``FORD_TRAIN_LOGS``) index these lines.

Conventions
-----------
* Body frame (Ford): x forward, y right, z down. Heading ``ψ`` = yaw of the body quaternion,
  0 = north, clockwise positive (KITTI's oxts yaw: 0 = east, counter-clockwise positive).
* Camera frame: x right, y down, z forward; ``R_body_cam``, ``t_body_cam_m`` map camera points into
  the body frame, ``X_b = R_body_cam · X_c + t_body_cam_m`` (the front-left camera's ``R`` is close
  to ``[[0,0,1],[1,0,0],[0,1,0]]``). Unlike KITTI's camera, it is not assumed to be level: a model
  that wants the Ford geometry must apply these (the reference's Ford model does).
* Camera: the front-left camera ("FL", 1656×860 in the V2 calibration) as the paper; others can be
  chosen with ``camera=``. Its height above the ground is not in the calibration relative to a
  ground plane; the reference reuses KITTI's 1.65 m (``camera_height_m`` in each item).
* Satellite output: ``sat_side_px``² at ``meters_per_pixel`` (default 512 px at 0.22 m/px, the
  reference's Ford values: 112.6 m). The tile's own resolution is computed from Web Mercator at the
  tile latitude (zoom 18, scale 2: ≈0.2209 m/px at 42.3°N); the reference assumes 0.22 m/px for the
  tile too, which ``tile_meters_per_pixel=0.22`` reproduces (a 0.4 % scale error in placing the
  vehicle inside a tile).

Labels
------
Items follow the KITTI convention of spec §2.4 so that one model and one metric module serve both
datasets: after alignment the heading ψ points along +u (right) before the heading noise, the
vehicle's left is −v, and ``pose = (ŝu, ŝv, θ̂)`` where ``ŝu·shift_range_lon_m`` is the forward
offset of the true position from the tile centre (in the true heading frame, before the noise
rotation), ``ŝv·shift_range_lat_m`` the offset to the vehicle's left, and the map is rotated
counter-clockwise (as displayed) by ``θ̂·rotation_range_deg`` about its centre. So the true camera
sits at ``Δu = (su cos h − sv sin h)/α``, ``Δv = −(sv cos h + su sin h)/α`` and looks along
``(cos h, −sin h)``.

The Ford reference instead turns the map heading-up (−v) and labels ``(fu, fv, fθ)`` with the
true position at ``(−fu, −fv)·S`` before the rotation, i.e. ``fu`` = offset to the left (lateral),
``fv`` = offset forward (longitudinal). Hence ``ŝu = fv, ŝv = fu, θ̂ = fθ``; the fixed test
offsets of the test file are converted so, and ``pose_ford`` gives ``(fu, fv, fθ)``.

The tile is centred on the camera (``pose_origin="camera"``, like KITTI's left camera) by default;
the reference centres Ford tiles on the body (GPS/IMU) point: ``pose_origin="body"``.

Unlike the reference (PIL: a bilinear shift, a nearest-neighbour rotation, another bilinear shift, a
nearest rotation and a crop), the satellite crop is one composed affine warp (bilinear), and the
ground image is resized with ``cv2.INTER_AREA`` instead of PIL's antialiased bilinear filter.
"""

from __future__ import annotations

import math
import os
import re
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from hiacc_jax.constants import (
    CAMERA_HEIGHT_M,
    GRD_IMAGE_HW,
    ROTATION_RANGE_DEG,
    SHIFT_RANGE_LAT_M,
    SHIFT_RANGE_LON_M,
)

SATMAP_DIR = "SatelliteMaps_18"
DATA_FILE = "grd_sat_quaternion_latlon.txt"
DATA_FILE_TEST = "grd_sat_quaternion_latlon_test.txt"
CALIB_DIR = os.path.join("Calibration-V2", "V2")
#: Zoom and scale of the satellite tiles (Google static maps).
FORD_SAT_ZOOM = 18
FORD_SAT_SCALE = 2
#: Output satellite resolution and side of the reference's Ford pipeline.
FORD_SAT_METERS_PER_PIXEL = 0.22
FORD_SAT_SIDE_PX = 512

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
# A small YAML reader for the calibration files (ROS message dumps and OpenCV FileStorage yaml):
# nested block mappings, block and flow sequences (flow ones may span lines), scalars, comments.


class YamlError(ValueError):
    pass


def _strip_comment(line: str) -> str:
    out, quote = [], None
    for i, ch in enumerate(line):
        if quote:
            if ch == quote:
                quote = None
        elif ch in "'\"":
            quote = ch
        elif ch == "#" and (i == 0 or line[i - 1] in " \t"):
            break
        out.append(ch)
    return "".join(out).rstrip()


def _scalar(tok: str):
    tok = tok.strip()
    tok = re.sub(r"^!!?[\w:.-]+\s*", "", tok)  # tags such as !!opencv-matrix, !!float
    if len(tok) >= 2 and tok[0] == tok[-1] and tok[0] in "'\"":
        return tok[1:-1]
    low = tok.lower()
    if low in ("true", "yes", "on"):
        return True
    if low in ("false", "no", "off"):
        return False
    if low in ("", "~", "null"):
        return None
    try:
        return int(tok)
    except ValueError:
        pass
    try:
        return float(tok)
    except ValueError:
        return tok


def _flow_list(text: str) -> list:
    inner = text.strip()
    if not (inner.startswith("[") and inner.endswith("]")):
        raise YamlError(f"malformed flow sequence {text!r}")
    inner = inner[1:-1].strip()
    if "[" in inner or "{" in inner:
        raise YamlError(f"nested flow collections are not supported: {text!r}")
    return [] if not inner else [_scalar(t) for t in inner.split(",") if t.strip() != ""]


def parse_simple_yaml(text: str, source: str = "<string>"):
    """Parse the YAML subset of the calibration files into dicts, lists and scalars."""
    lines: list[tuple[int, str, int]] = []  # (indent, content, line number)
    raw = text.splitlines()
    i = 0
    while i < len(raw):
        line = _strip_comment(raw[i].replace("\t", "    "))
        lineno = i + 1
        i += 1
        s = line.strip()
        if not s or s.startswith("%") or s in ("---", "..."):
            continue
        # join a flow sequence that spans several lines
        while s.count("[") > s.count("]"):
            if i >= len(raw):
                raise YamlError(f"{source}:{lineno}: unterminated '['")
            s += " " + _strip_comment(raw[i]).strip()
            i += 1
        lines.append((len(line) - len(line.lstrip(" ")), s, lineno))

    def parse_block(pos: int, indent: int):
        if pos >= len(lines):
            return None, pos
        if lines[pos][1].startswith("- ") or lines[pos][1] == "-":
            out_list = []
            while pos < len(lines) and lines[pos][0] == indent and lines[pos][1].startswith("-"):
                item = lines[pos][1][1:].strip()
                if not item:
                    raise YamlError(f"{source}:{lines[pos][2]}: nested block sequences unsupported")
                out_list.append(_flow_list(item) if item.startswith("[") else _scalar(item))
                pos += 1
            return out_list, pos
        out: dict = {}
        while pos < len(lines) and lines[pos][0] == indent:
            _, s, lineno = lines[pos]
            m = re.match(r"^(\"[^\"]*\"|'[^']*'|[^:]+?)\s*:(?:\s+(.*))?$", s)
            if not m:
                raise YamlError(f"{source}:{lineno}: expected 'key: value', got {s!r}")
            key = str(_scalar(m.group(1)))
            rest = (m.group(2) or "").strip()
            rest_untagged = re.sub(r"^!!?[\w:.-]+\s*", "", rest)
            pos += 1
            if rest_untagged:
                out[key] = (
                    _flow_list(rest_untagged) if rest_untagged.startswith("[") else _scalar(rest)
                )
            elif pos < len(lines) and (
                lines[pos][0] > indent
                or (lines[pos][0] == indent and lines[pos][1].startswith("-"))
            ):
                out[key], pos = parse_block(pos, lines[pos][0])
            else:
                out[key] = None
        if pos < len(lines) and lines[pos][0] > indent:
            raise YamlError(f"{source}:{lines[pos][2]}: unexpected indentation")
        return out, pos

    if not lines:
        raise YamlError(f"{source}: empty YAML document")
    result, pos = parse_block(0, lines[0][0])
    if pos != len(lines):
        raise YamlError(f"{source}:{lines[pos][2]}: unexpected indentation")
    return result


def read_yaml_file(path: str):
    if not os.path.isfile(path):
        raise FileNotFoundError(f"calibration file not found: {path}")
    with open(path, encoding="utf-8", errors="strict") as f:
        text = f.read()
    try:
        return parse_simple_yaml(text, source=path)
    except YamlError as e:
        raise ValueError(f"cannot parse calibration yaml {path}: {e}") from e


# ----------------------------------------------------------------------------------------------
# Calibration


def quat_wxyz_to_rotmat(q: Sequence[float]) -> np.ndarray:
    """Unit quaternion (w, x, y, z) → (3, 3) rotation matrix (float64, active rotation)."""
    w, x, y, z = (float(v) for v in q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def _unit_quat(q: Sequence[float], what: str) -> np.ndarray:
    q = np.asarray(q, dtype=np.float64)
    n = float(np.linalg.norm(q))
    if not np.all(np.isfinite(q)) or abs(n - 1.0) > 1e-2:
        raise ValueError(f"{what}: quaternion {q.tolist()} is not a unit quaternion (norm {n:.6g})")
    return q / n


@dataclass(frozen=True)
class FordCameraCalib:
    """Calibration of one Ford camera.

    K: (3, 3) pixel intrinsics for an image of ``image_hw`` (height, width) pixels.
    R_body_cam, t_body_cam_m: camera → body (x fwd, y right, z down), metres.
    """

    K: np.ndarray
    image_hw: tuple[int, int]
    R_body_cam: np.ndarray
    t_body_cam_m: np.ndarray


def _get(d, keys: Sequence[str], path: str):
    cur = d
    for k in keys:
        if not isinstance(cur, dict) or k not in cur:
            raise ValueError(f"{path}: missing key '{'.'.join(keys)}'")
        cur = cur[k]
    return cur


def read_intrinsics_yaml(path: str) -> tuple[np.ndarray, tuple[int, int]]:
    """(K (3, 3) float64, (height, width)) from a ROS CameraInfo / camera_calibration yaml."""
    d = read_yaml_file(path)
    if not isinstance(d, dict):
        raise ValueError(f"{path}: expected a mapping at the top level")
    k = None
    for key in ("K", "k", "camera_matrix"):
        if key in d:
            k = d[key]
            break
    if k is None:
        raise ValueError(f"{path}: no camera matrix (key 'K', 'k' or 'camera_matrix')")
    if isinstance(k, dict):
        k = _get(k, ["data"], path)
    try:
        K = np.asarray(k, dtype=np.float64).reshape(3, 3)
    except (ValueError, TypeError) as e:
        raise ValueError(f"{path}: camera matrix must have 9 numbers, got {k!r}") from e
    hw = None
    for hk, wk in (("height", "width"), ("image_height", "image_width")):
        if hk in d and wk in d:
            hw = (d[hk], d[wk])
            break
    if hw is None or not all(isinstance(v, int) and v > 0 for v in hw):
        raise ValueError(f"{path}: needs positive integer 'height' and 'width', got {hw!r}")
    if not (K[0, 0] > 0 and K[1, 1] > 0 and np.allclose(K[2], [0, 0, 1])):
        raise ValueError(f"{path}: not a pinhole camera matrix: {K.tolist()}")
    return K, (int(hw[0]), int(hw[1]))


def read_extrinsics_yaml(path: str) -> tuple[np.ndarray, np.ndarray]:
    """(R_body_cam (3, 3), t_body_cam_m (3,)) from a ROS TransformStamped yaml (camera → body)."""
    d = read_yaml_file(path)
    tr = _get(d, ["transform", "translation"], path)
    rot = _get(d, ["transform", "rotation"], path)
    try:
        t = np.array([float(_get(tr, [a], path)) for a in "xyz"])
        q = [float(_get(rot, [a], path)) for a in "wxyz"]
    except (TypeError, ValueError) as e:
        raise ValueError(f"{path}: translation/rotation must be numbers: {e}") from e
    return quat_wxyz_to_rotmat(_unit_quat(q, path)), t


def read_camera_calib(root: str, camera: str = "FL") -> FordCameraCalib:
    """Read ``Calibration-V2/V2/camera<Name>{Intrinsics,_body}.yaml`` under ``root``."""
    if camera not in FORD_CAMERAS:
        raise ValueError(f"camera must be one of {sorted(FORD_CAMERAS)}, got {camera!r}")
    stem = FORD_CAMERAS[camera]
    K, hw = read_intrinsics_yaml(os.path.join(root, CALIB_DIR, f"camera{stem}Intrinsics.yaml"))
    R, t = read_extrinsics_yaml(os.path.join(root, CALIB_DIR, f"camera{stem}_body.yaml"))
    return FordCameraCalib(K=K, image_hw=hw, R_body_cam=R, t_body_cam_m=t)


# ----------------------------------------------------------------------------------------------
# Geography


def web_mercator_meters_per_pixel(
    lat_deg: float, zoom: int = FORD_SAT_ZOOM, scale: int = FORD_SAT_SCALE
) -> float:
    """Ground resolution of a Web-Mercator tile at ``lat_deg`` (m/px)."""
    return 156543.03392 * math.cos(math.radians(lat_deg)) / 2**zoom / scale


def latlon_to_world_pixel(
    lat_deg: float, lon_deg: float, zoom: int = FORD_SAT_ZOOM, scale: int = FORD_SAT_SCALE
) -> tuple[float, float]:
    """Web-Mercator world pixel coordinates (x east, y south) at the tiles' zoom and scale."""
    n = 256.0 * 2**zoom * scale
    phi = math.radians(lat_deg)
    x = (lon_deg + 180.0) / 360.0 * n
    y = (1.0 - math.log(math.tan(phi) + 1.0 / math.cos(phi)) / math.pi) / 2.0 * n
    return x, y


def yaw_from_body_quat(q_wxyz: Sequence[float]) -> float:
    """Heading ψ in radians of the body x axis, 0 = north, clockwise positive (NED world)."""
    R = quat_wxyz_to_rotmat(q_wxyz)
    return math.atan2(R[1, 0], R[0, 0])


# ----------------------------------------------------------------------------------------------
# Images


def _read_rgb(path: str, what: str) -> np.ndarray:
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{what} not found: {path}")
    buf = np.fromfile(path, dtype=np.uint8)
    img = cv2.imdecode(buf, cv2.IMREAD_COLOR) if buf.size else None
    if img is None:
        raise ValueError(f"{what} is corrupt or not an image: {path}")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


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
        raise FileNotFoundError(f"Ford pose file not found: {path}")
    want = 12 if with_offsets else 9
    frames = []
    with open(path, encoding="utf-8") as f:
        for i, line in enumerate(f):
            fields = line.split()
            if not fields:
                raise ValueError(f"{path}:{i + 1}: empty line")
            if len(fields) != want:
                raise ValueError(
                    f"{path}:{i + 1}: expected {want} fields, got {len(fields)}: {line.strip()!r}"
                )
            try:
                nums = [float(v) for v in fields[1:]]
            except ValueError as e:
                raise ValueError(f"{path}:{i + 1}: non-numeric field ({e})") from e
            if not all(math.isfinite(v) for v in nums):
                raise ValueError(f"{path}:{i + 1}: non-finite field")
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
        raise ValueError(f"Ford pose file is empty: {path}")
    return frames


# ----------------------------------------------------------------------------------------------
# The dataset


class FordMultiAV:
    """Ford multi-AV cross-view samples of one log, as dicts of numpy arrays.

    Args:
      root: dataset root (holding ``Calibration-V2`` and the ``<date>/V2/Log<N>`` folders).
      log_id: a log path like ``"2017-08-04/V2/Log1"``, or an int i: the paper's i-th log of
        ``split`` (``FORD_TRAIN_LOGS`` / ``FORD_TEST_LOGS``).
      split: "train" (``grd_sat_quaternion_latlon.txt``, offsets drawn per (seed, epoch, index))
        or "test" (``grd_sat_quaternion_latlon_test.txt`` with its fixed offsets).
      frame_indices: None = the paper's choice (train: its frame ranges of the log; test: every
        line of the test file, as the reference), "all", or a sequence of 0-based line indices.
      camera: "FL" (paper) or another key of ``FORD_CAMERAS``.
      grd_hw: (H, W) of the returned ground image; ``K`` is scaled to it.
      sat_side_px, meters_per_pixel: returned satellite side (px) and resolution (m/px).
      tile_meters_per_pixel: None = Web Mercator at the tile's latitude; 0.22 = the reference.
      shift_range_lat_m, shift_range_lon_m, rotation_range_deg: label units (spec §2.4).
      seed, epoch: training offsets are ``default_rng((seed, epoch, index)).uniform(-1, 1, 3)``.
      pose_origin: "camera" (tile centred on the camera, KITTI-like) or "body" (the reference).
      camera_height_m: reported in each item (the reference's assumption for Ford: 1.65 m).

    Items: ``sat`` (S, S, 3) float32 in [0, 1]; ``grd`` (H, W, 3) float32 in [0, 1]; ``K`` (3, 3)
    float32 for (H, W); ``pose`` (3,) float32 (ŝu, ŝv, θ̂); ``pose_ford`` (3,) float32 (fu, fv, fθ);
    ``R_body_cam`` (3, 3), ``t_body_cam_m`` (3,) float32; ``meters_per_pixel``, ``camera_height_m``,
    ``heading_deg`` (body ψ, clockwise from north) float32 scalars; ``frame_index`` int64 scalar;
    ``path`` (ground image, relative to root) and ``sat_path`` strings.
    """

    def __init__(
        self,
        root: str,
        log_id: str | int,
        split: str = "train",
        *,
        frame_indices: Sequence[int] | str | None = None,
        camera: str = "FL",
        grd_hw: tuple[int, int] = GRD_IMAGE_HW,
        sat_side_px: int = FORD_SAT_SIDE_PX,
        meters_per_pixel: float = FORD_SAT_METERS_PER_PIXEL,
        tile_meters_per_pixel: float | None = None,
        shift_range_lat_m: float = SHIFT_RANGE_LAT_M,
        shift_range_lon_m: float = SHIFT_RANGE_LON_M,
        rotation_range_deg: float = ROTATION_RANGE_DEG,
        seed: int = 0,
        epoch: int = 0,
        pose_origin: str = "camera",
        camera_height_m: float = CAMERA_HEIGHT_M,
    ):
        if split not in ("train", "test"):
            raise ValueError(f"split must be 'train' or 'test', got {split!r}")
        if pose_origin not in ("camera", "body"):
            raise ValueError(f"pose_origin must be 'camera' or 'body', got {pose_origin!r}")
        if not os.path.isdir(root):
            raise FileNotFoundError(f"Ford root not found: {root}")
        table = FORD_TRAIN_LOGS if split == "train" else FORD_TEST_LOGS
        if isinstance(log_id, int | np.integer) and not isinstance(log_id, bool):
            if not 0 <= int(log_id) < len(table):
                raise ValueError(f"log index {log_id} out of range 0..{len(table) - 1} for {split}")
            log = table[int(log_id)][0]
        elif isinstance(log_id, str):
            log = log_id.strip("/").replace("\\", "/")
        else:
            raise TypeError(f"log_id must be a log path or an int, got {log_id!r}")
        log_dir = os.path.join(root, log)
        if not os.path.isdir(log_dir):
            raise FileNotFoundError(f"Ford log folder not found: {log_dir}")
        if len(grd_hw) != 2 or min(grd_hw) <= 0 or sat_side_px <= 0 or meters_per_pixel <= 0:
            raise ValueError(
                f"bad sizes: grd_hw={grd_hw}, sat_side_px={sat_side_px}, "
                f"meters_per_pixel={meters_per_pixel}"
            )

        self.root, self.log, self.split, self.camera = root, log, split, camera
        self.grd_hw = (int(grd_hw[0]), int(grd_hw[1]))
        self.sat_side_px = int(sat_side_px)
        self.meters_per_pixel = float(meters_per_pixel)
        self.tile_meters_per_pixel = tile_meters_per_pixel
        self.shift_range_lat_m = float(shift_range_lat_m)
        self.shift_range_lon_m = float(shift_range_lon_m)
        self.rotation_range_deg = float(rotation_range_deg)
        self.seed, self.epoch = int(seed), int(epoch)
        self.pose_origin = pose_origin
        self.camera_height_m = float(camera_height_m)

        self.calib = read_camera_calib(root, camera)
        self.pose_file = os.path.join(log_dir, DATA_FILE if split == "train" else DATA_FILE_TEST)
        all_frames = read_pose_file(self.pose_file, with_offsets=(split == "test"))
        if frame_indices is None:
            idx = (
                paper_frame_indices(log, "train")
                if split == "train"
                else np.arange(len(all_frames))
            )
        elif isinstance(frame_indices, str):
            if frame_indices != "all":
                raise ValueError(
                    f"frame_indices must be None, 'all' or a list, got {frame_indices!r}"
                )
            idx = np.arange(len(all_frames))
        else:
            idx = np.asarray(frame_indices, dtype=np.int64).reshape(-1)
        if idx.size == 0:
            raise ValueError(f"no frames selected from {self.pose_file}")
        if idx.min() < 0 or idx.max() >= len(all_frames):
            raise ValueError(
                f"frame index {int(idx.max()) if idx.max() >= len(all_frames) else int(idx.min())} "
                f"out of range: {self.pose_file} has {len(all_frames)} lines"
            )
        self.frame_indices = idx
        self.frames = [all_frames[i] for i in idx]
        self.image_dir = os.path.join(log_dir, log.replace("/", "-") + "-" + camera)

        h, w = self.grd_hw
        K = self.calib.K.copy()
        K[0] *= w / self.calib.image_hw[1]
        K[1] *= h / self.calib.image_hw[0]
        self.K = K.astype(np.float32)

    def __len__(self) -> int:
        return len(self.frames)

    def set_epoch(self, epoch: int) -> None:
        """Select the training offsets of ``epoch`` (no effect on the test split)."""
        self.epoch = int(epoch)

    # -- paths -----------------------------------------------------------------------------
    def ground_path(self, i: int) -> str:
        name = self.frames[i].name
        stem = name[:-4] if name.endswith(".txt") else os.path.splitext(name)[0]
        return os.path.join(self.image_dir, stem + ".png")

    def sat_path(self, i: int) -> str:
        fr = self.frames[i]
        return os.path.join(
            self.root, self.log, SATMAP_DIR, f"{fr.sat_lat_token}_{fr.sat_lon_token}.png"
        )

    def check_files(self) -> None:
        """Raise FileNotFoundError naming the first missing ground image or satellite tile."""
        for i in range(len(self)):
            for p, what in (
                (self.ground_path(i), "ground image"),
                (self.sat_path(i), "satellite tile"),
            ):
                if not os.path.isfile(p):
                    raise FileNotFoundError(
                        f"{what} of {self.pose_file} line "
                        f"{self.frames[i].line_index + 1} not found: {p}"
                    )

    # -- labels ----------------------------------------------------------------------------
    def pose_normalised(self, i: int) -> np.ndarray:
        """(ŝu, ŝv, θ̂) of item i, float64: seeded draw (train) or the file's offsets (test)."""
        fr = self.frames[i]
        if fr.ford_offsets is not None:
            fu, fv, ft = fr.ford_offsets
            return np.array([fv, fu, ft])
        rng = np.random.default_rng((self.seed, self.epoch, int(i)))
        return rng.uniform(-1.0, 1.0, size=3)

    # -- geometry --------------------------------------------------------------------------
    def sat_affine(self, i: int, tile_hw: tuple[int, int], pose: np.ndarray) -> np.ndarray:
        """(2, 3) map from output satellite pixel (x, y, 1) to tile pixel (x, y) for item i."""
        fr = self.frames[i]
        sat_lat = float(fr.sat_lat_token)
        sat_lon = float(fr.sat_lon_token)
        merc_mpp = web_mercator_meters_per_pixel(sat_lat)
        tile_mpp = (
            merc_mpp if self.tile_meters_per_pixel is None else float(self.tile_meters_per_pixel)
        )
        gx, gy = latlon_to_world_pixel(fr.gps_lat_deg, fr.gps_lon_deg)
        sx, sy = latlon_to_world_pixel(sat_lat, sat_lon)
        # body offset in metres east/north of the tile centre, then in tile pixels
        east_m, north_m = (gx - sx) * merc_mpp, -(gy - sy) * merc_mpp
        q = _unit_quat(fr.q_body_world_wxyz, f"{self.pose_file} line {fr.line_index + 1}")
        psi = yaw_from_body_quat(q)
        if self.pose_origin == "camera":
            cam_ned = quat_wxyz_to_rotmat(q) @ self.calib.t_body_cam_m
            north_m += cam_ned[0]
            east_m += cam_ned[1]
        th, tw = tile_hw
        ref = np.array([(tw - 1) / 2.0 + east_m / tile_mpp, (th - 1) / 2.0 - north_m / tile_mpp])
        if not (0.0 <= ref[0] <= tw - 1 and 0.0 <= ref[1] <= th - 1):
            raise ValueError(
                f"{self.pose_file} line {fr.line_index + 1}: the vehicle ({fr.gps_lat_deg}, "
                f"{fr.gps_lon_deg}) lies outside its satellite tile {self.sat_path(i)} "
                f"(pixel {ref.round(1).tolist()} of {tw}x{th})"
            )
        su = pose[0] * self.shift_range_lon_m
        sv = pose[1] * self.shift_range_lat_m
        phi = math.radians(pose[2] * self.rotation_range_deg)
        c_out = (self.sat_side_px - 1) / 2.0
        m = self.meters_per_pixel
        # output px -> metres about the centre -> undo the CCW noise rotation -> undo the shift
        # (aligned frame: a_u forward, a_v right) -> east/north -> tile pixels (y south)
        L_rot = np.array([[math.cos(phi), -math.sin(phi)], [math.sin(phi), math.cos(phi)]])
        L_en = np.array([[math.sin(psi), math.cos(psi)], [math.cos(psi), -math.sin(psi)]])
        L_px = np.array([[1.0 / tile_mpp, 0.0], [0.0, -1.0 / tile_mpp]])
        A = L_px @ L_en @ L_rot * m
        b = L_px @ L_en @ (L_rot @ np.array([-m * c_out, -m * c_out]) + np.array([-su, sv])) + ref
        return np.concatenate([A, b[:, None]], axis=1)

    # -- items -----------------------------------------------------------------------------
    def __getitem__(self, i: int) -> dict:
        if not -len(self) <= i < len(self):
            raise IndexError(f"index {i} out of range for {len(self)} frames")
        i = int(i) % len(self)
        fr = self.frames[i]
        gpath = self.ground_path(i)
        grd = _read_rgb(gpath, f"ground image ({self.pose_file} line {fr.line_index + 1})")
        ch, cw = self.calib.image_hw
        gh, gw = grd.shape[:2]
        if abs(gw / gh - cw / ch) > 0.01 * cw / ch:
            raise ValueError(
                f"ground image {gpath} is {gw}x{gh}, not the {cw}x{ch} aspect of the "
                f"{self.camera} calibration"
            )
        h, w = self.grd_hw
        interp = cv2.INTER_AREA if (h < gh or w < gw) else cv2.INTER_LINEAR
        grd = cv2.resize(grd, (w, h), interpolation=interp).astype(np.float32) / 255.0

        spath = self.sat_path(i)
        tile = _read_rgb(spath, f"satellite tile ({self.pose_file} line {fr.line_index + 1})")
        pose = self.pose_normalised(i)
        M = self.sat_affine(i, tile.shape[:2], pose)
        tile = tile.astype(np.float32) / 255.0
        sat = cv2.warpAffine(
            tile,
            M,
            (self.sat_side_px, self.sat_side_px),
            flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=(0.0, 0.0, 0.0),
        )
        psi_deg = math.degrees(yaw_from_body_quat(_unit_quat(fr.q_body_world_wxyz, self.pose_file)))
        return {
            "sat": np.clip(sat, 0.0, 1.0),
            "grd": grd,
            "K": self.K.copy(),
            "pose": pose.astype(np.float32),
            "pose_ford": np.array([pose[1], pose[0], pose[2]], dtype=np.float32),
            "R_body_cam": self.calib.R_body_cam.astype(np.float32),
            "t_body_cam_m": self.calib.t_body_cam_m.astype(np.float32),
            "meters_per_pixel": np.float32(self.meters_per_pixel),
            "camera_height_m": np.float32(self.camera_height_m),
            "heading_deg": np.float32(psi_deg),
            "frame_index": np.int64(fr.line_index),
            "path": os.path.relpath(gpath, self.root),
            "sat_path": os.path.relpath(spath, self.root),
        }
