"""Ford multi-AV seasonal dataset reader for cross-view localization (numpy + opencv only).

:class:`FordMultiAV` turns the frames of one log into items (aligned satellite tile, ground image,
intrinsics, labels). Where the files are and what a pose-file line holds is
:mod:`hiacc_jax.data.ford_layout`; the calibration files are read by
:mod:`hiacc_jax.data.ford_calib`.

Conventions
-----------
* Body frame (Ford): x forward, y right, z down. Heading ``ψ`` = yaw of the body quaternion,
  0 = north, clockwise positive (KITTI's oxts yaw: 0 = east, counter-clockwise positive).
* Camera frame: x right, y down, z forward; ``R_body_cam``, ``t_body_cam_m`` map camera points into
  the body frame, ``X_b = R_body_cam · X_c + t_body_cam_m`` (the front-left camera's ``R`` is close
  to ``[[0,0,1],[1,0,0],[0,1,0]]``). Unlike KITTI's camera, it is not assumed to be level: a model
  that wants the Ford geometry must apply these (the reference's Ford model does), or the image
  is rectified to a virtual level camera (:mod:`hiacc_jax.data.ford_rectify`, which also makes
  the labels the camera's).
* Camera: the front-left camera ("FL", 1656×860 in the V2 calibration) as the paper; others can be
  chosen with ``camera=``. Its height above the ground is not in the calibration relative to a
  ground plane; the reference reuses KITTI's 1.65 m (``camera_height_m`` in each item).
* Satellite output: ``sat_side_px``² at ``meters_per_pixel`` (default 512 px at 0.22 m/px, the
  reference's Ford values: 112.6 m). The tile's own resolution is computed from Web Mercator at the
  tile latitude (zoom 18, scale 2: ≈0.2209 m/px at 42.3°N); the reference assumes 0.22 m/px for the
  tile too (``preset="reference"`` or ``tile_meters_per_pixel=0.22``: a 0.4 % scale error in
  placing the vehicle inside its tile).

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

The tile is centred on the camera (``pose_origin="camera"``, like KITTI's left camera) in the
default preset; the reference centres Ford tiles on the body (GPS/IMU) point (``"body"``, the
reference preset). The default preset scales K pixel-centre consistently, the reference one as
the reference does (``cx·sx``); both scale from the calibration's image size.

Unlike the reference (PIL: a bilinear shift, a nearest-neighbour rotation, another bilinear shift, a
nearest rotation and a crop), both presets warp the satellite tile with one composed bilinear
affine map, and resize the ground image with OpenCV ``INTER_AREA`` (as the KITTI reader) instead of
PIL's antialiased bilinear filter: the reference preset reproduces the reference's geometry and
labels (turned by 90° to heading +u), not its pixels.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence

import cv2
import numpy as np

from hiacc_jax.constants import (
    CAMERA_HEIGHT_M,
    GRD_IMAGE_HW,
    ROTATION_RANGE_DEG,
    SHIFT_RANGE_LAT_M,
    SHIFT_RANGE_LON_M,
)
from hiacc_jax.data.errors import CorruptFileError, DataError, MissingFileError, SplitFileError
from hiacc_jax.data.ford_calib import quat_wxyz_to_rotmat, read_camera_calib, unit_quat
from hiacc_jax.data.ford_layout import (
    FORD_CAMERAS,
    FORD_SAT_SCALE,
    FORD_SAT_ZOOM,
    FORD_TEST_LOGS,
    FORD_TRAIN_LOGS,
    ground_image_name,
    image_dir,
    paper_frame_indices,
    pose_file_path,
    read_pose_file,
    sat_tile_path,
)
from hiacc_jax.data.image_warp import warp_affine
from hiacc_jax.data.kitti import resize_ground, scale_intrinsics
from hiacc_jax.data.kitti_layout import read_png_rgb
from hiacc_jax.mercator import latlon_to_world_pixel, web_mercator_meters_per_pixel

#: Output satellite resolution and side of the reference's Ford pipeline.
FORD_SAT_METERS_PER_PIXEL = 0.22
FORD_SAT_SIDE_PX = 512


def yaw_from_body_quat(q_wxyz: Sequence[float]) -> float:
    """Heading ψ in radians of the body x axis, 0 = north, clockwise positive (NED world)."""
    R = quat_wxyz_to_rotmat(q_wxyz)
    return math.atan2(R[1, 0], R[0, 0])


# ----------------------------------------------------------------------------------------------
# The dataset


PRESETS = ("default", "reference")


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
      shift_range_lat_m, shift_range_lon_m, rotation_range_deg: label units (spec §2.4).
      preset: "default" or "reference"; sets the defaults of the next three arguments.
      pose_origin: tile centred on the "camera" (default preset, KITTI-like) or on the "body"
        (GPS/IMU point; reference preset).
      tile_meters_per_pixel: tile resolution used to place the vehicle in its tile; None = Web
        Mercator at the tile's latitude (default preset), the reference preset uses 0.22.
      pixel_centre_K: K scaled pixel-centre consistently, ``cx' = (cx + 0.5)·sx − 0.5`` (default
        preset) or as the reference, ``cx' = cx·sx``; always from the calibration's image size.
      seed: training offsets are ``default_rng([seed, epoch, index]).uniform(-1, 1, 3)``.
      camera_height_m: reported in each item (the reference's assumption for Ford: 1.65 m).

    Items (:meth:`item`; ``ds[i]`` = ``ds.item(i, epoch=0)``): ``sat`` (S, S, 3) float32 in [0, 1];
    ``grd`` (H, W, 3) float32 in [0, 1]; ``K`` (3, 3) float32 for (H, W); ``K_original`` (3, 3)
    float32 at the calibration size; ``grd_original_hw`` (2,) int32 (the file's size); ``pose``
    (3,) float32 (ŝu, ŝv, θ̂); ``pose_ford`` (3,) float32 (fu, fv, fθ); ``R_body_cam`` (3, 3),
    ``t_body_cam_m`` (3,) float32; ``meters_per_pixel``, ``camera_height_m`` () float32;
    ``yaw_rad`` () float32, the body heading in KITTI's convention (0 = east, counter-clockwise);
    ``heading_ned_deg`` () float32, the same as Ford's ψ (0 = north, clockwise); ``index``,
    ``frame_index`` () int64; ``path`` (ground image, relative to root) and ``sat_path`` strings.

    Errors: missing or corrupt calibration, pose file, image or tile raise a
    :class:`~hiacc_jax.data.errors.DataError` subclass naming the file (and the pose-file line).
    """

    def __init__(
        self,
        root: str | os.PathLike,
        log_id: str | int,
        split: str = "train",
        *,
        frame_indices: Sequence[int] | str | None = None,
        camera: str = "FL",
        grd_hw: tuple[int, int] = GRD_IMAGE_HW,
        sat_side_px: int = FORD_SAT_SIDE_PX,
        meters_per_pixel: float = FORD_SAT_METERS_PER_PIXEL,
        shift_range_lat_m: float = SHIFT_RANGE_LAT_M,
        shift_range_lon_m: float = SHIFT_RANGE_LON_M,
        rotation_range_deg: float = ROTATION_RANGE_DEG,
        preset: str = "default",
        pose_origin: str | None = None,
        tile_meters_per_pixel: float | None = None,
        pixel_centre_K: bool | None = None,
        seed: int = 0,
        camera_height_m: float = CAMERA_HEIGHT_M,
    ):
        if split not in ("train", "test"):
            raise ValueError(f"split must be 'train' or 'test', got {split!r}")
        if preset not in PRESETS:
            raise ValueError(f"preset must be one of {PRESETS}, got {preset!r}")
        if camera not in FORD_CAMERAS:
            raise ValueError(f"camera must be one of {sorted(FORD_CAMERAS)}, got {camera!r}")
        reference = preset == "reference"
        pose_origin = pose_origin or ("body" if reference else "camera")
        if pose_origin not in ("camera", "body"):
            raise ValueError(f"pose_origin must be 'camera' or 'body', got {pose_origin!r}")
        if tile_meters_per_pixel is None and reference:
            tile_meters_per_pixel = FORD_SAT_METERS_PER_PIXEL
        if pixel_centre_K is None:
            pixel_centre_K = not reference
        if not (isinstance(seed, int | np.integer) and seed >= 0):
            raise ValueError(f"seed must be a non-negative int, got {seed!r}")
        grd_hw = tuple(int(x) for x in grd_hw)
        if len(grd_hw) != 2 or min(grd_hw) < 1 or sat_side_px < 1 or not meters_per_pixel > 0:
            raise ValueError(
                f"bad sizes: grd_hw={grd_hw}, sat_side_px={sat_side_px}, "
                f"meters_per_pixel={meters_per_pixel}"
            )
        root = os.fspath(root)
        if not os.path.isdir(root):
            raise DataError(f"Ford dataset root {root} is not a directory")
        table = FORD_TRAIN_LOGS if split == "train" else FORD_TEST_LOGS
        if isinstance(log_id, int | np.integer) and not isinstance(log_id, bool):
            if not 0 <= int(log_id) < len(table):
                raise ValueError(f"log index {log_id} out of range 0..{len(table) - 1} for {split}")
            log = table[int(log_id)][0]
        elif isinstance(log_id, str):
            log = log_id.replace("\\", "/").strip("/")
        else:
            raise TypeError(f"log_id must be a log path or an int, got {log_id!r}")
        log_dir = os.path.join(root, log)
        if not os.path.isdir(log_dir):
            raise MissingFileError(f"Ford log folder {log_dir} does not exist")

        self.root, self.log, self.split, self.camera = root, log, split, camera
        self.grd_hw = grd_hw
        self.sat_side_px = int(sat_side_px)
        self.meters_per_pixel = float(meters_per_pixel)
        self.shift_range_lat_m = float(shift_range_lat_m)
        self.shift_range_lon_m = float(shift_range_lon_m)
        self.rotation_range_deg = float(rotation_range_deg)
        self.preset = preset
        self.pose_origin = pose_origin
        self.tile_meters_per_pixel = tile_meters_per_pixel
        self.pixel_centre_K = bool(pixel_centre_K)
        self.seed = int(seed)
        self.camera_height_m = float(camera_height_m)

        self.calib = read_camera_calib(root, camera)
        self.pose_file = pose_file_path(root, log, split)
        all_frames = read_pose_file(self.pose_file, with_offsets=(split == "test"))
        if frame_indices is None:
            if split == "train":
                idx = paper_frame_indices(log, "train")
            else:
                idx = np.arange(len(all_frames))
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
        bad = idx[(idx < 0) | (idx >= len(all_frames))]
        if bad.size:
            raise SplitFileError(
                f"frame index {int(bad[0])} out of range: {self.pose_file} has "
                f"{len(all_frames)} lines"
            )
        self.frame_indices = idx
        self.frames = [all_frames[i] for i in idx]
        self.image_dir = image_dir(root, log, camera)
        self.K = scale_intrinsics(
            self.calib.K, self.calib.image_hw, self.grd_hw, pixel_centre=self.pixel_centre_K
        ).astype(np.float32)

    def __len__(self) -> int:
        return len(self.frames)

    def __getitem__(self, index: int) -> dict:
        return self.item(index, epoch=0)

    def _check_index(self, index: int) -> int:
        if not isinstance(index, int | np.integer) or not 0 <= index < len(self.frames):
            raise IndexError(f"index {index!r} out of range for {len(self.frames)} items")
        return int(index)

    def describe(self, index: int) -> str:
        """``<pose_file>:<line> (<frame name>)`` of item ``index`` (used in error messages)."""
        fr = self.frames[self._check_index(index)]
        return f"{self.pose_file}:{fr.line_index + 1} ({fr.name})"

    # -- paths -----------------------------------------------------------------------------
    def ground_path(self, index: int) -> str:
        name = self.frames[self._check_index(index)].name
        return os.path.join(self.image_dir, ground_image_name(name))

    def sat_path(self, index: int) -> str:
        fr = self.frames[self._check_index(index)]
        return sat_tile_path(self.root, self.log, fr.sat_lat_token, fr.sat_lon_token)

    def check_files(self) -> None:
        """Raise MissingFileError naming the first missing ground image or satellite tile."""
        for i in range(len(self)):
            for p, what in ((self.ground_path(i), "ground image"), (self.sat_path(i), "tile")):
                if not os.path.isfile(p):
                    raise MissingFileError(f"{self.describe(i)}: {what} {p} does not exist")

    # -- labels ----------------------------------------------------------------------------
    def pose_labels(self, index: int, *, epoch: int = 0) -> np.ndarray:
        """(3,) float64 (ŝu, ŝv, θ̂): the test file's offsets converted from the Ford convention
        (ŝu = fv, ŝv = fu, θ̂ = fθ), or draws from ``default_rng([seed, epoch, index])`` (train)."""
        fr = self.frames[self._check_index(index)]
        if fr.ford_offsets is not None:
            fu, fv, ft = fr.ford_offsets
            return np.array([fv, fu, ft])
        if not (isinstance(epoch, int | np.integer) and epoch >= 0):
            raise ValueError(f"epoch must be a non-negative int, got {epoch!r}")
        rng = np.random.default_rng([self.seed, int(epoch), int(index)])
        return rng.uniform(-1.0, 1.0, size=3)

    # -- geometry --------------------------------------------------------------------------
    def sat_affine(self, index: int, tile_hw: tuple[int, int], pose: np.ndarray) -> np.ndarray:
        """(2, 3) map from an output satellite pixel (x, y, 1) to a tile pixel (x, y).

        Output pixel -> metres about the centre (``meters_per_pixel``) -> undo the CCW heading
        noise -> undo the offset (aligned frame: forward, right) -> east/north via the heading ψ
        -> tile pixels (y south) about the reference point (camera or body) in the tile.
        """
        fr = self.frames[self._check_index(index)]
        sat_lat = float(fr.sat_lat_token)
        sat_lon = float(fr.sat_lon_token)
        merc_mpp = web_mercator_meters_per_pixel(sat_lat, FORD_SAT_ZOOM, FORD_SAT_SCALE)
        tile_mpp = merc_mpp if self.tile_meters_per_pixel is None else self.tile_meters_per_pixel
        gx, gy = latlon_to_world_pixel(
            fr.gps_lat_deg, fr.gps_lon_deg, FORD_SAT_ZOOM, FORD_SAT_SCALE
        )
        sx, sy = latlon_to_world_pixel(sat_lat, sat_lon, FORD_SAT_ZOOM, FORD_SAT_SCALE)
        # body offset in metres east/north of the tile centre
        east_m, north_m = (gx - sx) * merc_mpp, -(gy - sy) * merc_mpp
        q = unit_quat(fr.q_body_world_wxyz, self.describe(index))
        psi = yaw_from_body_quat(q)
        if self.pose_origin == "camera":
            cam_ned = quat_wxyz_to_rotmat(q) @ self.calib.t_body_cam_m
            north_m += cam_ned[0]
            east_m += cam_ned[1]
        th, tw = tile_hw
        ref = np.array([(tw - 1) / 2.0 + east_m / tile_mpp, (th - 1) / 2.0 - north_m / tile_mpp])
        if not (0.0 <= ref[0] <= tw - 1 and 0.0 <= ref[1] <= th - 1):
            raise CorruptFileError(
                f"{self.describe(index)}: the vehicle ({fr.gps_lat_deg}, {fr.gps_lon_deg}) lies "
                f"outside its satellite tile {self.sat_path(index)} "
                f"(pixel {ref.round(1).tolist()} of {tw}x{th})"
            )
        su = pose[0] * self.shift_range_lon_m
        sv = pose[1] * self.shift_range_lat_m
        phi = math.radians(pose[2] * self.rotation_range_deg)
        c_out = (self.sat_side_px - 1) / 2.0
        m = self.meters_per_pixel
        cp, sp, cs, ss = math.cos(phi), math.sin(phi), math.cos(psi), math.sin(psi)
        L_rot = np.array([[cp, -sp], [sp, cp]])  # inverse of the CCW-as-displayed rotation
        L_en = np.array([[ss, cs], [cs, -ss]])  # (forward, right) -> (east, north)
        L_px = np.array([[1.0 / tile_mpp, 0.0], [0.0, -1.0 / tile_mpp]])
        A = L_px @ L_en @ L_rot * m
        b = L_px @ L_en @ (L_rot @ np.array([-m * c_out, -m * c_out]) + np.array([-su, sv])) + ref
        return np.concatenate([A, b[:, None]], axis=1)

    # -- items -----------------------------------------------------------------------------
    def item(self, index: int, *, epoch: int = 0) -> dict:
        """Load item ``index``; ``epoch`` selects the training offsets (ignored for test)."""
        index = self._check_index(index)
        pose = self.pose_labels(index, epoch=epoch)
        try:
            return self._load(index, pose)
        except DataError as exc:
            msg = str(exc)
            if not msg.startswith(self.describe(index)):
                msg = f"{self.describe(index)}: {msg}"
            raise type(exc)(msg) from exc

    def _load(self, index: int, pose: np.ndarray) -> dict:
        fr = self.frames[index]
        gpath = self.ground_path(index)
        grd_u8 = read_png_rgb(gpath, "ground image")
        ch, cw = self.calib.image_hw
        gh, gw = grd_u8.shape[:2]
        if abs(gw / gh - cw / ch) > 0.01 * cw / ch:
            raise CorruptFileError(
                f"ground image {gpath} is {gw}x{gh}, not of the {cw}x{ch} aspect of the "
                f"{self.camera} calibration"
            )
        grd = resize_ground(grd_u8.astype(np.float32) / np.float32(255.0), self.grd_hw)

        spath = self.sat_path(index)
        tile = read_png_rgb(spath, "satellite tile").astype(np.float32) / np.float32(255.0)
        M = self.sat_affine(index, tile.shape[:2], pose)
        sat = warp_affine(
            tile,
            M,
            (self.sat_side_px, self.sat_side_px),
            border_mode=cv2.BORDER_CONSTANT,
            border_value=(0.0, 0.0, 0.0),
        )
        psi = yaw_from_body_quat(unit_quat(fr.q_body_world_wxyz, self.describe(index)))
        yaw_kitti = math.atan2(math.cos(psi), math.sin(psi))  # pi/2 - psi, wrapped
        return {
            "sat": np.clip(sat, 0.0, 1.0),
            "grd": np.clip(grd, 0.0, 1.0),
            "K": self.K.copy(),
            "K_original": self.calib.K.astype(np.float32),
            "grd_original_hw": np.array([gh, gw], np.int32),
            "pose": pose.astype(np.float32),
            "pose_ford": np.array([pose[1], pose[0], pose[2]], dtype=np.float32),
            "R_body_cam": self.calib.R_body_cam.astype(np.float32),
            "t_body_cam_m": self.calib.t_body_cam_m.astype(np.float32),
            "meters_per_pixel": np.array(self.meters_per_pixel, np.float32),
            "camera_height_m": np.array(self.camera_height_m, np.float32),
            "yaw_rad": np.array(yaw_kitti, np.float32),
            "heading_ned_deg": np.array(math.degrees(psi), np.float32),
            "index": np.array(index, np.int64),
            "frame_index": np.array(fr.line_index, np.int64),
            "path": os.path.relpath(gpath, self.root),
            "sat_path": os.path.relpath(spath, self.root),
        }
