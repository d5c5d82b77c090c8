"""KITTI cross-view reader: ground image, intrinsics, aligned satellite tile and pose labels.

numpy + OpenCV only. The file layout and formats are in :mod:`hiacc_jax.data.kitti_layout`.

Conventions (reference spec §2.1, §2.4, §3.4). Satellite pixel coordinates `(u, v)` = (column,
row), integers at pixel centres; the tile's GPS fix and, after alignment, the prior camera position
sit at the geometric centre `c = (A - 1) / 2 = 255.5` of the 512² tile. The labels are the
normalised pose `(ŝu, ŝv, θ̂)`: `su = ŝu·shift_range_lon_m` (forward), `sv = ŝv·shift_range_lat_m`
(to the vehicle's left), heading noise `θ̂·rotation_range_deg` degrees, counter-clockwise as
displayed. The alignment maps a north-up tile pixel `p` to

    q = c + R(θ̂·rot) · ( R(−yaw) · (p − c) − o + (ŝu·S_u, −ŝv·S_v) )

where `R(a)` rotates an image offset counter-clockwise as displayed by `a` degrees (PIL's
`Image.rotate`), `o = (1.08, 0.26) m / mpp` is the camera's offset from the GPS point (forward,
right), `S_u = shift_range_lon_m / mpp`, `S_v = shift_range_lat_m / mpp`. Hence, with zero heading
noise, the true camera sits at `u = c + ŝu·S_u`, `v = c − ŝv·S_v`, and the heading points to +u.

Presets:

* ``"reference"`` reproduces the authors' staged pipeline (spec §3.4, §3.2, §3.5): nearest-neighbour
  rotation by −yaw, bilinear translation by the camera offset, bilinear translation by the offset
  noise, nearest-neighbour rotation by the heading noise, each step on uint8 with black fill (the
  first rotation blacks out the tile's corners before the shifts); intrinsics from P_rect_02 scaled
  by their constants `W/1242`, `H/375` (`fx, cx` by the first, `fy, cy` by the second).
* ``"default"`` composes the four steps into one bilinear warp of the float image (one
  interpolation, no nearest-neighbour jitter, corners filled from the tile where it has content;
  :func:`hiacc_jax.data.image_warp.warp_affine`, reproducible bit for bit, unlike OpenCV's float
  ``warpAffine``, so two runs of one training command see the same batches); intrinsics scaled
  with the image's actual size, pixel-centre consistent: `fx' = fx·sx`,
  `cx' = (cx + 0.5)·sx − 0.5` with `sx = W / W_image` (same for y); the image size must equal the
  calibration's `S_rect_02` (otherwise P_rect_02 does not describe the image and
  the reader raises).

Both presets resize the ground image with OpenCV `INTER_AREA` when downscaling (the reference uses
PIL's antialiased bilinear; the two differ by ~1.3/255 mean on the parity frame) and `INTER_LINEAR`
otherwise; `"default"` resizes the float image, `"reference"` the uint8 one.
"""

from __future__ import annotations

import math
import os
import threading
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from hiacc_jax import constants
from hiacc_jax.data.errors import CorruptFileError, DataError
from hiacc_jax.data.image_warp import affine_source_maps, warp_affine
from hiacc_jax.data.kitti_layout import (
    OXTS_YAW_INDEX,
    FramePaths,
    SplitEntry,
    calib_p_rect_02,
    calib_s_rect_02,
    frame_paths,
    read_calib,
    read_oxts,
    read_png_rgb,
    read_split_file,
)

PRESETS = ("default", "reference")
SPLITS = ("train", "test")


# ------------------------------------------------------------------------------------------------
# satellite alignment (spec §3.4)


def rotation_ccw_displayed(angle_deg: float) -> np.ndarray:
    """(2, 2) matrix rotating an image offset `(du, dv)` (u right, v down) counter-clockwise as
    displayed by `angle_deg` degrees (PIL `Image.rotate` convention): +u turns towards −v."""
    a = math.radians(angle_deg)
    cos_a, sin_a = math.cos(a), math.sin(a)
    return np.array([[cos_a, sin_a], [-sin_a, cos_a]], np.float64)


def satellite_alignment_steps(
    yaw_rad: float,
    pose: Sequence[float],
    *,
    shift_range_lon_m: float = constants.SHIFT_RANGE_LON_M,
    shift_range_lat_m: float = constants.SHIFT_RANGE_LAT_M,
    rotation_range_deg: float = constants.ROTATION_RANGE_DEG,
    meters_per_pixel: float = constants.KITTI_SAT_METERS_PER_PIXEL,
    sat_side_px: int = constants.KITTI_SAT_SIDE_PX,
) -> list[np.ndarray]:
    """The four steps of spec §3.4 as forward affines (2, 3), tile pixel -> output pixel.

    Pixel-centre coordinates; rotations about the geometric centre `(A − 1)/2`. Order: heading
    rotation by −yaw, camera–GPS offset, offset noise `pose[:2]`, heading noise `pose[2]`.
    """
    s_u, s_v, theta = (float(x) for x in pose)
    center = np.full(2, (sat_side_px - 1) / 2.0)

    def rotation(angle_deg: float) -> np.ndarray:
        r = rotation_ccw_displayed(angle_deg)
        return np.hstack([r, (center - r @ center)[:, None]])

    def translation(d_uv: np.ndarray) -> np.ndarray:
        return np.hstack([np.eye(2), np.asarray(d_uv, np.float64)[:, None]])

    camera_offset_px = (
        np.array([constants.CAMERA_GPS_SHIFT_FORWARD_M, constants.CAMERA_GPS_SHIFT_RIGHT_M])
        / meters_per_pixel
    )
    noise_px = np.array(
        [s_u * shift_range_lon_m / meters_per_pixel, -s_v * shift_range_lat_m / meters_per_pixel]
    )
    return [
        rotation(-math.degrees(yaw_rad)),
        translation(-camera_offset_px),
        translation(noise_px),
        rotation(theta * rotation_range_deg),
    ]


def compose_affines(steps: Sequence[np.ndarray]) -> np.ndarray:
    """Forward affine (2, 3) of applying `steps` (each (2, 3)) first to last."""
    total = np.eye(3)
    for step in steps:
        total = np.vstack([step, [0.0, 0.0, 1.0]]) @ total
    return total[:2]


def _warp(
    image: np.ndarray, forward: np.ndarray, interpolation: int, pil_border: bool
) -> np.ndarray:
    """Warp `image` (H, W, C) by the forward affine `forward` (2, 3), output the same size.

    Outside the image the output is 0. With `pil_border` (bilinear only) samples whose source lies
    within half a pixel outside the edge take the edge value, as PIL's bilinear transform does.
    """
    height, width = image.shape[:2]
    inverse = cv2.invertAffineTransform(forward)
    if not pil_border:
        return warp_affine(
            image, inverse, (width, height), interpolation=interpolation,
            border_mode=cv2.BORDER_CONSTANT, border_value=0,
        )
    out = warp_affine(
        image, inverse, (width, height), interpolation=interpolation,
        border_mode=cv2.BORDER_REPLICATE,
    )
    src_u, src_v = affine_source_maps(inverse, (width, height))
    outside = (src_u < -0.5) | (src_u >= width - 0.5) | (src_v < -0.5) | (src_v >= height - 0.5)
    out[outside] = 0
    return out


def align_satellite(
    sat_rgb_u8: np.ndarray,
    yaw_rad: float,
    pose: Sequence[float],
    *,
    preset: str = "default",
    shift_range_lon_m: float = constants.SHIFT_RANGE_LON_M,
    shift_range_lat_m: float = constants.SHIFT_RANGE_LAT_M,
    rotation_range_deg: float = constants.ROTATION_RANGE_DEG,
) -> np.ndarray:
    """Align a north-up tile to the (noisy) vehicle frame (spec §3.4; formula in module doc).

    Args:
      sat_rgb_u8: (A, A, 3) uint8 north-up tile centred on the GPS fix, A = 512.
      yaw_rad: heading, 0 = east, counter-clockwise positive (oxts field 5).
      pose: normalised labels (ŝu, ŝv, θ̂).
      preset: "default" (one bilinear warp of the float image) or "reference" (the authors'
        staged nearest/bilinear/bilinear/nearest uint8 pipeline).
    Returns: (A, A, 3) float32 in [0, 1], heading (before heading noise) along +u.
    """
    if preset not in PRESETS:
        raise ValueError(f"preset must be one of {PRESETS}, got {preset!r}")
    sat_rgb_u8 = np.asarray(sat_rgb_u8)
    side = sat_rgb_u8.shape[0]
    if sat_rgb_u8.dtype != np.uint8 or sat_rgb_u8.shape != (side, side, 3):
        raise ValueError(
            f"need a square (A, A, 3) uint8 tile, got {sat_rgb_u8.dtype} {sat_rgb_u8.shape}"
        )
    steps = satellite_alignment_steps(
        yaw_rad,
        pose,
        shift_range_lon_m=shift_range_lon_m,
        shift_range_lat_m=shift_range_lat_m,
        rotation_range_deg=rotation_range_deg,
        meters_per_pixel=constants.meters_per_pixel(side),
        sat_side_px=side,
    )
    if preset == "default":
        image = sat_rgb_u8.astype(np.float32) / np.float32(255.0)
        return _warp(image, compose_affines(steps), cv2.INTER_LINEAR, pil_border=False)
    image = sat_rgb_u8
    interpolations = (cv2.INTER_NEAREST, cv2.INTER_LINEAR, cv2.INTER_LINEAR, cv2.INTER_NEAREST)
    for step, interpolation in zip(steps, interpolations, strict=True):
        image = _warp(image, step, interpolation, pil_border=interpolation == cv2.INTER_LINEAR)
    return image.astype(np.float32) / np.float32(255.0)


# ------------------------------------------------------------------------------------------------
# ground image and intrinsics (spec §3.2, §3.5)


def resize_ground(image: np.ndarray, out_hw: tuple[int, int]) -> np.ndarray:
    """Resize (H, W, 3) to `out_hw`: INTER_AREA when shrinking both sides, else INTER_LINEAR.

    Both OpenCV modes use pixel-centre alignment (`x_src = (x + 0.5)/s − 0.5`), which is what
    :func:`scale_intrinsics` with `pixel_centre=True` assumes.
    """
    out_h, out_w = out_hw
    in_h, in_w = image.shape[:2]
    if (in_h, in_w) == (out_h, out_w):
        return image.copy()
    shrink = out_h <= in_h and out_w <= in_w
    return cv2.resize(
        image, (out_w, out_h), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR
    )


def intrinsics_from_p_rect(p_rect: np.ndarray) -> np.ndarray:
    """(3, 3) K from a (3, 4) rectified projection matrix (fx, fy, cx, cy; zero skew)."""
    p_rect = np.asarray(p_rect, np.float64).reshape(3, 4)
    return np.array(
        [[p_rect[0, 0], 0.0, p_rect[0, 2]], [0.0, p_rect[1, 1], p_rect[1, 2]], [0.0, 0.0, 1.0]]
    )


def scale_intrinsics(
    k: np.ndarray, src_hw: tuple[float, float], dst_hw: tuple[int, int], *, pixel_centre: bool
) -> np.ndarray:
    """Intrinsics (3, 3) of an image of size `src_hw` resized to `dst_hw`.

    `pixel_centre=True`: `fx' = fx·sx`, `cx' = (cx + 0.5)·sx − 0.5` (exact for a resize that maps
    pixel-area edges to edges, as OpenCV's does). `False`: `cx' = cx·sx` (the reference, §3.2).
    """
    k = np.asarray(k, np.float64)
    sy, sx = dst_hw[0] / src_hw[0], dst_hw[1] / src_hw[1]
    out = k.copy()
    out[0, 0], out[1, 1] = k[0, 0] * sx, k[1, 1] * sy
    if pixel_centre:
        out[0, 2] = (k[0, 2] + 0.5) * sx - 0.5
        out[1, 2] = (k[1, 2] + 0.5) * sy - 0.5
    else:
        out[0, 2], out[1, 2] = k[0, 2] * sx, k[1, 2] * sy
    return out


# ------------------------------------------------------------------------------------------------
# the dataset


class KittiCrossView:
    """The KITTI cross-view benchmark (spec §3): one item per split-list line.

    Args:
      root: dataset root holding `raw_data/` and `satmap/` (layout in `kitti_layout`).
      split_file: the split list; `split="train"`: a relative path a line; `split="test"`: path and
        the three fixed offsets (ŝu, ŝv, θ̂) in [-1, 1].
      grd_hw: (H, W) of the returned ground image.
      shift_range_lat_m, shift_range_lon_m, rotation_range_deg: metres/degrees of a unit label.
      preset: "default" or "reference" (see module doc).
      seed: training offsets are drawn from `np.random.default_rng([seed, epoch, index])`, so they
        are reproducible per (seed, epoch, index) in any worker and any order.

    Items (:meth:`item`, `ds[i]` = `ds.item(i, epoch=0)`) are dicts of numpy arrays:
      sat (512, 512, 3) float32 in [0, 1], aligned (heading +u, camera at the centre 255.5 before
        the label offset); grd (H, W, 3) float32 in [0, 1]; K (3, 3) float32 for the returned
        ground size; pose (3,) float32 (ŝu, ŝv, θ̂); yaw_rad () float32; grd_original_hw (2,)
        int32; K_original (3, 3) float32 (P_rect_02 at the calibration size); index () int64;
        path: the split-list path (str).
    Errors: a missing or corrupt image/oxts/calibration/tile raises a `DataError` subclass whose
    message starts with `<split_file>:<line> (<path>)` and names the bad file.
    """

    def __init__(
        self,
        root: str | os.PathLike,
        split_file: str | os.PathLike,
        *,
        split: str = "train",
        grd_hw: tuple[int, int] = constants.GRD_IMAGE_HW,
        shift_range_lat_m: float = constants.SHIFT_RANGE_LAT_M,
        shift_range_lon_m: float = constants.SHIFT_RANGE_LON_M,
        rotation_range_deg: float = constants.ROTATION_RANGE_DEG,
        preset: str = "default",
        seed: int = 0,
    ):
        if split not in SPLITS:
            raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
        if preset not in PRESETS:
            raise ValueError(f"preset must be one of {PRESETS}, got {preset!r}")
        grd_hw = tuple(int(x) for x in grd_hw)
        if len(grd_hw) != 2 or min(grd_hw) < 1:
            raise ValueError(f"grd_hw must be two positive ints, got {grd_hw}")
        if not (isinstance(seed, (int, np.integer)) and seed >= 0):
            raise ValueError(f"seed must be a non-negative int, got {seed!r}")
        self.root = Path(root)
        if not self.root.is_dir():
            raise DataError(f"dataset root {self.root} is not a directory")
        self.split_file = Path(split_file)
        self.split = split
        self.grd_hw = grd_hw
        self.shift_range_lat_m = float(shift_range_lat_m)
        self.shift_range_lon_m = float(shift_range_lon_m)
        self.rotation_range_deg = float(rotation_range_deg)
        self.preset = preset
        self.seed = int(seed)
        self.entries: list[SplitEntry] = read_split_file(
            self.split_file, with_offsets=split == "test"
        )
        self._calib_cache: dict[Path, tuple[np.ndarray, tuple[int, int] | None]] = {}
        self._calib_lock = threading.Lock()

    def __len__(self) -> int:
        return len(self.entries)

    def __getitem__(self, index: int) -> dict:
        return self.item(index, epoch=0)

    def _entry(self, index: int) -> SplitEntry:
        if not isinstance(index, (int, np.integer)) or not 0 <= index < len(self.entries):
            raise IndexError(f"index {index!r} out of range for {len(self.entries)} items")
        return self.entries[int(index)]

    def describe(self, index: int) -> str:
        """`<split_file>:<line> (<relative path>)` of item `index` (used in error messages)."""
        entry = self._entry(index)
        return f"{self.split_file}:{entry.line_no} ({entry.rel_path})"

    def paths(self, index: int) -> FramePaths:
        """The files item `index` reads."""
        return frame_paths(self.root, self._entry(index).rel_path)

    def pose_labels(self, index: int, *, epoch: int = 0) -> np.ndarray:
        """(3,) float32 labels (ŝu, ŝv, θ̂): the file's offsets (test) or seeded U(−1, 1) draws
        from `default_rng([seed, epoch, index])` (train)."""
        entry = self._entry(index)
        if entry.offsets is not None:
            return np.asarray(entry.offsets, np.float32)
        if not (isinstance(epoch, (int, np.integer)) and epoch >= 0):
            raise ValueError(f"epoch must be a non-negative int, got {epoch!r}")
        rng = np.random.default_rng([self.seed, int(epoch), int(index)])
        return rng.uniform(-1.0, 1.0, size=3).astype(np.float32)

    def item(self, index: int, *, epoch: int = 0) -> dict:
        """Load item `index`; `epoch` selects the training offsets (ignored for test)."""
        pose = self.pose_labels(index, epoch=epoch)
        try:
            return self._load(index, pose)
        except DataError as exc:
            raise type(exc)(f"{self.describe(index)}: {exc}") from exc

    def _calibration(self, path: Path) -> tuple[np.ndarray, tuple[int, int] | None]:
        with self._calib_lock:
            cached = self._calib_cache.get(path)
        if cached is not None:
            return cached
        calib = read_calib(path)
        p_rect = calib_p_rect_02(calib, path)
        s_rect = calib_s_rect_02(calib, path) if self.preset == "default" else None
        with self._calib_lock:
            self._calib_cache[path] = (p_rect, s_rect)
        return p_rect, s_rect

    def _load(self, index: int, pose: np.ndarray) -> dict:
        entry = self.entries[index]
        paths = frame_paths(self.root, entry.rel_path)
        p_rect, s_rect_hw = self._calibration(paths.calib_txt)
        yaw_rad = float(read_oxts(paths.oxts_txt)[OXTS_YAW_INDEX])
        grd_u8 = read_png_rgb(paths.grd_png, "ground image")
        sat_u8 = read_png_rgb(paths.sat_png, "satellite tile")

        side = constants.KITTI_SAT_SIDE_PX
        if sat_u8.shape[:2] != (side, side):
            raise CorruptFileError(
                f"satellite tile {paths.sat_png} is {sat_u8.shape[1]}x{sat_u8.shape[0]}, "
                f"expected {side}x{side}"
            )
        grd_hw0 = grd_u8.shape[:2]
        k_original = intrinsics_from_p_rect(p_rect)
        if self.preset == "reference":
            k = scale_intrinsics(
                k_original, constants.GRD_ORIGINAL_HW_REFERENCE, self.grd_hw, pixel_centre=False
            )
            grd = resize_ground(grd_u8, self.grd_hw).astype(np.float32) / np.float32(255.0)
        else:
            if s_rect_hw != grd_hw0:
                raise CorruptFileError(
                    f"ground image {paths.grd_png} is {grd_hw0[1]}x{grd_hw0[0]} but "
                    f"{paths.calib_txt} gives S_rect_02 {s_rect_hw[1]}x{s_rect_hw[0]}: P_rect_02 "
                    f"does not describe this image"
                )
            k = scale_intrinsics(k_original, grd_hw0, self.grd_hw, pixel_centre=True)
            grd = resize_ground(grd_u8.astype(np.float32) / np.float32(255.0), self.grd_hw)
        sat = align_satellite(
            sat_u8,
            yaw_rad,
            pose,
            preset=self.preset,
            shift_range_lon_m=self.shift_range_lon_m,
            shift_range_lat_m=self.shift_range_lat_m,
            rotation_range_deg=self.rotation_range_deg,
        )
        return {
            "sat": sat,
            "grd": grd,
            "K": k.astype(np.float32),
            "pose": pose,
            "yaw_rad": np.array(yaw_rad, np.float32),
            "grd_original_hw": np.array(grd_hw0, np.int32),
            "K_original": k_original.astype(np.float32),
            "index": np.array(index, np.int64),
            "path": entry.rel_path,
        }
