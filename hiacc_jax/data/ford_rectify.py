"""A virtual level camera for the Ford multi-AV ground images (numpy + OpenCV only).

The model's satellite-to-ground projection (S2GP, spec §5-§6) back-projects ground pixels for a
*level* camera: optical axis parallel to the ground plane, image rows parallel to it, the camera
``camera_height_m`` above it. KITTI's left camera is such a camera; Ford's front-left camera is
pitched and rolled relative to the vehicle body (its ``R_body_cam``). The reference's Ford model
back-projects the tilted image as if it were level and only then applies ``R_FL``/``T_FL`` (a
quirk: the ground points it gets are not on the ground). Here the image itself is made level:

* **Virtual level camera** ``v``: centre at the real camera's centre, ``z_v`` the horizontal
  direction (in the body's x-y plane, i.e. parallel to the body's ground plane) of the real
  optical axis, ``y_v`` the body's down axis ``z_b``, ``x_v = y_v × z_v`` (to the right). So the
  camera keeps its yaw ``δ`` relative to the body (``δ = atan2(z_c·y_b, z_c·x_b)``, positive when
  the camera looks to the body's right) and loses its pitch and roll.
* **Rectification**: a rotation about the optical centre maps pixels by the homography
  ``p_v ~ H p_c`` with ``H = K_v · R_v_c · K⁻¹`` and ``R_v_c = R_body_vᵀ · R_body_cam``. It is
  exact for every scene point (no depth needed), so the rectified image is exactly what the
  virtual camera would see (up to resampling and the black border where it looks outside the real
  field of view).
* **Intrinsics** ``K_v``: by default the real camera's ``K`` at the output size (same focal
  lengths and principal point); any other pinhole ``K_v`` can be given.
* **Camera height**: the calibration gives the camera's position in the body frame, not the
  body's height above the road, so the height of the camera above the ground plane is not known
  from it. It is an explicit option (``camera_height_m``); the reference assumes KITTI's 1.65 m.
  If the body origin's height ``b`` above the road is known, the camera height is
  ``b − t_body_cam_m[2]`` (body z points down).
* **Labels** (:func:`camera_pose_labels`): the reader aligns the satellite tile with the *body*
  heading (and, in its ``"body"`` pose origin, centres it on the body point); the model estimates
  the pose of the (virtual) camera. The labels are converted so that they are the camera's:
  heading ``h_cam = h − δ``, and offsets in the camera's heading frame, including the camera's
  horizontal lever arm from the body point when the tile is centred on the body.

Frames: body x forward, y right, z down (Ford); camera x right, y down, z forward; satellite
labels as spec §2.4 (``ŝu`` forward, ``ŝv`` left, ``θ̂`` counter-clockwise as displayed).
Units: metres, radians unless a name says ``_deg``; pixels with integer pixel centres.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from hiacc_jax.constants import CAMERA_HEIGHT_M
from hiacc_jax.data.image_warp import warp_perspective

#: Below this horizontal norm of the optical axis (|cos pitch|) the camera looks (nearly)
#: straight up or down and has no heading to keep.
_MIN_HORIZONTAL = 0.2


def _rotation(name: str, R) -> np.ndarray:
    R = np.asarray(R, np.float64)
    if R.shape != (3, 3) or not np.all(np.isfinite(R)):
        raise ValueError(f"{name} must be a finite (3, 3) matrix, got shape {R.shape}")
    if not np.allclose(R.T @ R, np.eye(3), atol=1e-4) or np.linalg.det(R) < 0:
        raise ValueError(f"{name} is not a rotation matrix: {R.round(6).tolist()}")
    return R


def _intrinsics(name: str, K) -> np.ndarray:
    K = np.asarray(K, np.float64)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)):
        raise ValueError(f"{name} must be a finite (3, 3) matrix, got shape {K.shape}")
    if not (K[0, 0] > 0 and K[1, 1] > 0 and np.allclose(K[2], [0, 0, 1])):
        raise ValueError(f"{name} is not a pinhole camera matrix: {K.round(6).tolist()}")
    return K


@dataclass(frozen=True)
class LevelCamera:
    """The virtual level camera of a real camera (see the module docstring).

    R_body_virtual: (3, 3) virtual camera -> body (columns x_v, y_v, z_v in body coordinates).
    R_virtual_cam: (3, 3) real camera -> virtual camera (``R_body_virtualᵀ · R_body_cam``).
    yaw_body_rad: camera heading relative to the body, positive towards the body's right.
    pitch_down_rad: angle of the real optical axis below the body's horizontal plane.
    roll_rad: rotation of the real image about the optical axis relative to the level one,
      positive when the real camera's x axis (image right) points below the horizontal plane.
    """

    R_body_virtual: np.ndarray
    R_virtual_cam: np.ndarray
    yaw_body_rad: float
    pitch_down_rad: float
    roll_rad: float


def level_camera(R_body_cam) -> LevelCamera:
    """The virtual level camera at the centre of the camera with rotation ``R_body_cam``
    (camera -> body, ``X_b = R_body_cam · X_c + t``)."""
    R_bc = _rotation("R_body_cam", R_body_cam)
    z_b = R_bc[:, 2]  # the real optical axis in the body frame
    horiz = math.hypot(z_b[0], z_b[1])
    if horiz < _MIN_HORIZONTAL:
        raise ValueError(
            f"the camera looks {math.degrees(math.acos(min(horiz, 1.0))):.1f}° away from the "
            "body's horizontal plane: no level camera (heading) to rectify to"
        )
    yaw = math.atan2(z_b[1], z_b[0])
    c, s = math.cos(yaw), math.sin(yaw)
    R_bv = np.array([[-s, 0.0, c], [c, 0.0, s], [0.0, 1.0, 0.0]])  # columns x_v, y_v, z_v
    R_vc = R_bv.T @ R_bc
    pitch = math.atan2(z_b[2], horiz)  # body z is down: positive = looking down
    x_v = R_vc[:, 0]  # the real image's right axis in the virtual frame
    roll = math.atan2(x_v[1], x_v[0])
    return LevelCamera(R_bv, R_vc, yaw, pitch, roll)


def rectifying_homography(K, R_virtual_cam, K_virtual=None) -> np.ndarray:
    """(3, 3) ``H = K_v · R_v_c · K⁻¹``: a real-image pixel ``(u, v, 1)`` maps to ``H (u, v, 1)``
    (homogeneous) in the virtual image. ``K_virtual`` defaults to ``K``."""
    K = _intrinsics("K", K)
    K_v = K if K_virtual is None else _intrinsics("K_virtual", K_virtual)
    R = _rotation("R_virtual_cam", R_virtual_cam)
    return K_v @ R @ np.linalg.inv(K)


def rectify_image(image: np.ndarray, H: np.ndarray, out_hw: Sequence[int] | None = None):
    """Warp a real image into the virtual camera: ``out[p_v] = image[H⁻¹ p_v]`` (bilinear).

    Args:
      image: (h, w, C) float32 (or uint8) image of the real camera.
      H: (3, 3) from :func:`rectifying_homography` (real pixel -> virtual pixel).
      out_hw: (H, W) of the virtual image (default: the input size).
    Returns ``(virtual image (H, W, C) of the input dtype, valid (H, W) bool)``: ``valid`` marks
    the pixels that look inside the real image; the others are 0 (black).
    """
    img = np.asarray(image)
    if img.ndim != 3:
        raise ValueError(f"image must be (h, w, C), got shape {img.shape}")
    oh, ow = (img.shape[0], img.shape[1]) if out_hw is None else (int(out_hw[0]), int(out_hw[1]))
    H = np.asarray(H, np.float64)
    out = warp_perspective(img, H, (ow, oh), border_mode=cv2.BORDER_CONSTANT, border_value=0)
    if out.ndim == 2:
        out = out[..., None]
    ones = np.ones(img.shape[:2], np.float32)
    cover = warp_perspective(ones, H, (ow, oh), border_mode=cv2.BORDER_CONSTANT, border_value=0)
    return out, cover > 0.999


def camera_pose_labels(
    pose,
    yaw_body_rad: float,
    lever_fwd_left_m: Sequence[float] = (0.0, 0.0),
    *,
    shift_range_lon_m: float,
    shift_range_lat_m: float,
    rotation_range_deg: float,
) -> np.ndarray:
    """The body's labels ``pose = (ŝu, ŝv, θ̂)`` (spec §2.4, aligned with the body heading)
    converted to the labels of a camera yawed by ``yaw_body_rad`` (positive to the right) and
    sitting ``lever_fwd_left_m`` (forward, left; metres, body frame) from the tile's origin point.

    In the aligned tile (metres along (+u, −v)) the origin point is at ``Rot(h)(su, sv)`` and the
    camera at ``Rot(h)((su, sv) + lever)``; the camera looks along ``h_cam = h − δ``. Its labels
    are the offsets in its own heading frame, ``Rot(−h_cam)·Rot(h)((su, sv) + lever) =
    Rot(δ)((su, sv) + lever)``, and ``h_cam``. Returns (3,) float64 normalised.
    """
    p = np.asarray(pose, np.float64).reshape(3)
    if rotation_range_deg <= 0 and yaw_body_rad != 0:
        raise ValueError("a yawed camera needs a heading label: rotation_range_deg must be > 0")
    su = p[0] * shift_range_lon_m + float(lever_fwd_left_m[0])
    sv = p[1] * shift_range_lat_m + float(lever_fwd_left_m[1])
    c, s = math.cos(yaw_body_rad), math.sin(yaw_body_rad)
    su_c, sv_c = c * su - s * sv, s * su + c * sv
    for name, val, rng in (("lon", su_c, shift_range_lon_m), ("lat", sv_c, shift_range_lat_m)):
        if rng <= 0 and abs(val) > 1e-9:
            raise ValueError(f"the camera has a {name} offset {val:.3f} m but its range is 0")
    h_deg = p[2] * rotation_range_deg - math.degrees(yaw_body_rad)
    return np.array(
        [
            su_c / shift_range_lon_m if shift_range_lon_m > 0 else 0.0,
            sv_c / shift_range_lat_m if shift_range_lat_m > 0 else 0.0,
            h_deg / rotation_range_deg if rotation_range_deg > 0 else 0.0,
        ]
    )


class FordLevelCamera:
    """A :class:`~hiacc_jax.data.ford.FordMultiAV` reader seen through the virtual level camera.

    Args:
      reader: the Ford reader (any preset / pose origin).
      camera_height_m: height of the camera above the ground plane (not in the calibration; the
        reference assumes 1.65 m). Reported in each item; the model must use the same value
        (``LMConfig.camera_height_m``).
      K_virtual: (3, 3) intrinsics of the virtual camera at the reader's ``grd_hw``; default the
        reader's ``K``.

    Items: the reader's, with ``grd`` rectified (H, W, 3), ``K`` = ``K_v``, ``pose`` the
    camera's labels (:func:`camera_pose_labels`), and added ``pose_body`` (the reader's labels),
    ``R_body_virtual`` (3, 3), ``camera_yaw_body_deg``, ``camera_pitch_down_deg``,
    ``camera_roll_deg``, ``grd_valid_fraction`` (share of virtual pixels inside the real view).
    The ground image is rectified at the reader's output size (after its resize).
    """

    def __init__(self, reader, camera_height_m: float = CAMERA_HEIGHT_M, K_virtual=None):
        if not (math.isfinite(camera_height_m) and camera_height_m > 0):
            raise ValueError(f"camera_height_m must be > 0, got {camera_height_m!r}")
        self.reader = reader
        self.camera_height_m = float(camera_height_m)
        self.level = level_camera(reader.calib.R_body_cam)
        self.K = np.asarray(reader.K, np.float64)
        self.K_virtual = self.K if K_virtual is None else _intrinsics("K_virtual", K_virtual)
        self.H = rectifying_homography(self.K, self.level.R_virtual_cam, self.K_virtual)
        t = np.asarray(reader.calib.t_body_cam_m, np.float64)
        # Tile centred on the body point: the camera sits at its horizontal lever arm from it.
        self.lever_fwd_left_m = (t[0], -t[1]) if reader.pose_origin == "body" else (0.0, 0.0)

    def __len__(self) -> int:
        return len(self.reader)

    def describe(self, index: int) -> str:
        return self.reader.describe(index)

    def __getitem__(self, index: int) -> dict:
        return self.item(index, epoch=0)

    def camera_labels(self, body_pose) -> np.ndarray:
        r = self.reader
        return camera_pose_labels(
            body_pose,
            self.level.yaw_body_rad,
            self.lever_fwd_left_m,
            shift_range_lon_m=r.shift_range_lon_m,
            shift_range_lat_m=r.shift_range_lat_m,
            rotation_range_deg=r.rotation_range_deg,
        )

    def item(self, index: int, *, epoch: int = 0) -> dict:
        raw = self.reader.item(index, epoch=epoch)
        grd, valid = rectify_image(raw["grd"], self.H, raw["grd"].shape[:2])
        out = dict(raw)
        lv = self.level
        out.update(
            grd=np.clip(grd, 0.0, 1.0).astype(np.float32),
            K=self.K_virtual.astype(np.float32),
            pose=self.camera_labels(raw["pose"]).astype(np.float32),
            pose_body=np.asarray(raw["pose"], np.float32),
            R_body_virtual=lv.R_body_virtual.astype(np.float32),
            camera_yaw_body_deg=np.array(math.degrees(lv.yaw_body_rad), np.float32),
            camera_pitch_down_deg=np.array(math.degrees(lv.pitch_down_rad), np.float32),
            camera_roll_deg=np.array(math.degrees(lv.roll_rad), np.float32),
            camera_height_m=np.array(self.camera_height_m, np.float32),
            grd_valid_fraction=np.array(valid.mean(), np.float32),
        )
        return out


__all__ = [
    "FordLevelCamera",
    "LevelCamera",
    "camera_pose_labels",
    "level_camera",
    "rectify_image",
    "rectifying_homography",
]
