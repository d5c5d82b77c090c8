"""Pure camera and satellite geometry (paper §3.1, Eqs. 1-4; reference spec §2, §5, §6.1).

Every function here is for ONE sample; `jax.vmap` it for batches. Nothing here imports Flax.

Frames and units
----------------
* Satellite map (features or image) of side ``A`` pixels: ``u`` = column (right), ``v`` = row
  (down); integer coordinates are pixel centres. The map is rotated so that the prior heading points
  along ``+u``; ``+v`` is then the vehicle's right. The world origin (prior camera position) is the
  map pixel ``origin_px`` (``(A - 1) / 2`` = the geometric centre by default, ``A / 2`` in the
  reference code, spec §14.2).
* World frame, metres: ``X`` along ``+v``, ``Y`` down, ``Z`` along ``+u``; ground plane ``Y = 0``.
  Orthographic satellite camera (Eq. 1): ``u = Z / alpha + origin``, ``v = X / alpha + origin``.
* Camera frame, metres: ``x`` right, ``y`` down, ``z`` forward; no pitch or roll; the ground plane
  is ``y = camera_height_m``.
* Pose ``(shift_lon_m, shift_lat_m, heading_rad)`` = ``(su, sv, h)``: the camera offset from the
  prior expressed in the camera's own heading frame, ``su`` forward (longitudinal), ``sv`` lateral
  and **positive to the vehicle's left**, ``h`` counter-clockwise as displayed (spec §2.4).
  ``P_world = R(h) (P_cam - T0)`` with ``T0 = (sv, camera_height, -su)`` (Eq. 2 with t = -T0).

The LM works on the *normalised* pose ``xi = (su / range_lon, sv / range_lat, h / range_rot)``;
every conversion (normalised, degrees, the camera centre in the map's pixels) is in
:mod:`hiacc_jax.pose` (``xi * PoseScale.of(cfg).as_array(heading_unit="rad")`` is this module's
form).
"""

from __future__ import annotations

import jax.numpy as jnp

from hiacc_jax.constants import CAMERA_HEIGHT_M

#: Below this the ray's downward component is replaced by it (reference `grd_img2cam`, spec §5).
RAY_Y_EPS = 1e-7


def _as_float(x):
    """As an array of at least float32 precision (float64 stays float64 when x64 is enabled)."""
    x = jnp.asarray(x)
    return x.astype(jnp.promote_types(x.dtype, jnp.float32))


# ----------------------------------------------------------------------------------------------
# Pose rotation


def rotation_world_from_cam(heading_rad):
    """``R(h)`` of spec §2.4: rotation about the (downward) y axis, (3, 3)."""
    c, s = jnp.cos(heading_rad), jnp.sin(heading_rad)
    zero, one = jnp.zeros_like(c), jnp.ones_like(c)
    return jnp.stack(
        [jnp.stack([c, zero, -s]), jnp.stack([zero, one, zero]), jnp.stack([s, zero, c])]
    )


def camera_forward_px(heading_rad):
    """Unit direction of the camera's optical axis in the satellite map, ``(cos h, -sin h)``."""
    return jnp.stack([jnp.cos(heading_rad), -jnp.sin(heading_rad)], axis=-1)


# ----------------------------------------------------------------------------------------------
# Intrinsics and feature levels


def satellite_meters_per_pixel(sat_image_meters_per_pixel, sat_image_side_px, sat_feature_side_px):
    """Metres per pixel of a satellite feature map: ``α_l = mpp_image · S / A_l`` (spec §1)."""
    return sat_image_meters_per_pixel * sat_image_side_px / sat_feature_side_px


def satellite_origin_px(side_px: int, convention: str = "center") -> float:
    """Map pixel of the prior camera position.

    ``"center"``: ``(A − 1) / 2``, the geometric centre about which the data pipeline rotates the
    tile; for a stride-``s`` feature map whose cell ``j`` covers image pixels centred at
    ``s·j + (s − 1)/2`` this is exactly the image centre ``(S − 1)/2``.
    ``"reference"``: ``A / 2`` as the authors' code (off by half a cell, spec §14.2).
    """
    if convention == "center":
        return (side_px - 1) / 2.0
    if convention == "reference":
        return side_px / 2.0
    raise ValueError(
        f"unknown satellite origin convention {convention!r}; use 'center' or 'reference'"
    )


def scale_intrinsics(K, src_hw, dst_hw, cell_centers: bool = True):
    """Intrinsics of an image (or feature map) of size ``dst_hw`` seeing the view of ``src_hw``.

    ``cell_centers=True`` keeps pixel centres consistent under resizing and pooling:
    ``f' = f·s``, ``c' = (c + 0.5)·s − 0.5`` (a cell of a stride-``k`` map is centred at image pixel
    ``k·j + (k − 1)/2``). ``False`` is the reference's plain scaling ``row0·W'/W``, ``row1·H'/H``
    (spec §5; half-pixel inconsistent, spec §14.2). K: (3, 3); sizes are static (H, W) ints.
    """
    K = jnp.asarray(K)
    sy = dst_hw[0] / src_hw[0]
    sx = dst_hw[1] / src_hw[1]
    if cell_centers:
        fx, fy = K[0, 0] * sx, K[1, 1] * sy
        cx, cy = (K[0, 2] + 0.5) * sx - 0.5, (K[1, 2] + 0.5) * sy - 0.5
        skew = K[0, 1] * sx
        return jnp.array([[fx, skew, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], dtype=K.dtype)
    scale = jnp.array([sx, sy, 1.0], dtype=K.dtype)[:, None]
    return K * scale


# ----------------------------------------------------------------------------------------------
# Ground plane (spec §5)


def ground_plane_points(K, grd_hw, camera_height_m: float = CAMERA_HEIGHT_M):
    """Back-project every pixel of an ``H × W`` ground view onto the ground plane.

    Args:
      K: (3, 3) intrinsics of that view (per sample).
      grd_hw: static (H, W).
      camera_height_m: height of the camera above the ground plane.
    Returns:
      ``xyz_cam`` (H, W, 3): the ground point of each pixel's ray in the camera frame (metres;
      ``y = camera_height_m``); pixels at or above the horizon give points behind the camera.
      ``below_horizon`` (H, W) bool: ``z > 0``.
    """
    H, W = grd_hw
    K = _as_float(K)
    v, u = jnp.meshgrid(jnp.arange(H, dtype=K.dtype), jnp.arange(W, dtype=K.dtype), indexing="ij")
    pix = jnp.stack([u, v, jnp.ones_like(u)], axis=-1)
    ray = pix @ jnp.linalg.inv(K).T
    ry = jnp.where(jnp.abs(ray[..., 1]) > RAY_Y_EPS, ray[..., 1], RAY_Y_EPS)
    xyz = ray * (camera_height_m / ry)[..., None]
    return xyz, xyz[..., 2] > 0


# ----------------------------------------------------------------------------------------------
# Satellite-to-ground projection (S2GP, Eq. 4; spec §6.1)


def sat_uv_from_ground_points(
    xyz_cam, pose_metric, meters_per_pixel, origin_px, camera_height_m: float = CAMERA_HEIGHT_M
):
    """Satellite-map coordinates of camera-frame ground points at a pose.

    The ground-plane homography of the paper (Eq. 4): ``d = P_cam − T0``,
    ``u = origin + (sin h·d_x + cos h·d_z)/α``, ``v = origin + (cos h·d_x − sin h·d_z)/α``.

    Args:
      xyz_cam: (..., 3) ground points in the camera frame (metres).
      pose_metric: (3,) ``(su_m, sv_m, heading_rad)``.
      meters_per_pixel: α of the map; origin_px: map pixel of the prior camera position.
    Returns:
      (..., 2) ``(u, v)`` in map pixels.
    """
    su, sv, h = pose_metric[0], pose_metric[1], pose_metric[2]
    c, s = jnp.cos(h), jnp.sin(h)
    dx = xyz_cam[..., 0] - sv
    dz = xyz_cam[..., 2] + su
    u = origin_px + (s * dx + c * dz) / meters_per_pixel
    v = origin_px + (c * dx - s * dz) / meters_per_pixel
    return jnp.stack([u, v], axis=-1)


def sat_uv_jacobian_analytic(xyz_cam, pose_metric, meters_per_pixel, pose_scale=(1.0, 1.0, 1.0)):
    """Closed-form ``∂(u, v)/∂pose`` of :func:`sat_uv_from_ground_points` (spec §6.1).

    ``pose_scale`` multiplies the columns (e.g. ``(20, 20, 10·π/180)`` for the normalised pose).
    Returns (..., 2, 3): rows ``(u, v)``, columns ``(su, sv, h)``. Used to test ``jax.jacfwd``.
    """
    su, sv, h = pose_metric[0], pose_metric[1], pose_metric[2]
    c, s = jnp.cos(h), jnp.sin(h)
    dx = xyz_cam[..., 0] - sv
    dz = xyz_cam[..., 2] + su
    a = meters_per_pixel
    ones = jnp.ones_like(dx)
    du = jnp.stack([c * ones, -s * ones, c * dx - s * dz], axis=-1) / a
    dv = jnp.stack([-s * ones, -c * ones, -s * dx - c * dz], axis=-1) / a
    return jnp.stack([du, dv], axis=-2) * jnp.asarray(pose_scale, dx.dtype)


# ----------------------------------------------------------------------------------------------
# Ground-to-satellite projection (G2SP, for the ablations; spec §15)


def ground_uv_from_sat_grid(
    sat_hw, K, pose_metric, meters_per_pixel, origin_px, camera_height_m: float = CAMERA_HEIGHT_M
):
    """Ground-view pixel of every satellite-map pixel, assumed on the ground plane.

    The inverse direction of :func:`sat_uv_from_ground_points`: world point
    ``(X, 0, Z) = ((v − o)α, 0, (u − o)α)``, camera point ``P_cam = R(h)ᵀ P_world + T0``, pixel
    ``K P_cam / z``.

    Returns:
      ``uv_grd`` (A_h, A_w, 2) ground-view pixel coordinates and ``in_front`` (A_h, A_w) bool
      (``z > 0``: the point is in front of the camera; whether it falls inside the image is the
      sampler's business).
    """
    Ah, Aw = sat_hw
    K = _as_float(K)
    v, u = jnp.meshgrid(jnp.arange(Ah, dtype=K.dtype), jnp.arange(Aw, dtype=K.dtype), indexing="ij")
    X = (v - origin_px) * meters_per_pixel
    Z = (u - origin_px) * meters_per_pixel
    su, sv, h = pose_metric[0], pose_metric[1], pose_metric[2]
    c, s = jnp.cos(h), jnp.sin(h)
    # R(h)^T applied to (X, 0, Z), then + T0.
    x_cam = c * X + s * Z + sv
    y_cam = jnp.full_like(X, camera_height_m)
    z_cam = -s * X + c * Z - su
    in_front = z_cam > 1e-3
    z_safe = jnp.where(in_front, z_cam, 1.0)
    pts = jnp.stack([x_cam, y_cam, z_safe], axis=-1) @ K.T
    uv = pts[..., :2] / pts[..., 2:3]
    return uv, in_front
