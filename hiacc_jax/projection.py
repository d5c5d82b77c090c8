"""Public warps between the satellite map and the ground view (any channel count)."""

from __future__ import annotations

import jax.numpy as jnp

from hiacc_jax import geometry, warp
from hiacc_jax.constants import CAMERA_HEIGHT_M


def _metric_pose(pose_lon_lat_heading):
    pose = jnp.asarray(pose_lon_lat_heading, jnp.float32)
    if pose.shape != (3,):
        raise ValueError(
            f"pose must be (lon_m, lat_m, heading_deg) of shape (3,), got shape {pose.shape}"
        )
    return pose.at[2].set(jnp.deg2rad(pose[2]))


def project_sat_to_grd(
    sat_map,
    K,
    grd_hw: tuple[int, int],
    pose_lon_lat_heading,
    *,
    meters_per_pixel: float,
    camera_height_m: float = CAMERA_HEIGHT_M,
    origin: str = "center",
    border: str = "clean",
):
    """Warp a satellite map into the ground view through the ground-plane homography (Eq. 4).

    What the satellite shows from a pose, on the flat-ground assumption: every ground-view pixel
    below the horizon takes the satellite value at the point where its ray meets the ground.

    Args:
      sat_map: (A, A, C) satellite features or an RGB image, north-up rotated so that the *prior*
        heading points along +u (the aligned tile of the data pipeline), channels last.
      K: (3, 3) intrinsics of the ground view of size ``grd_hw``.
      grd_hw: static (H, W) of the ground view to produce.
      pose_lon_lat_heading: (3,) the camera pose relative to the prior at the map centre:
        longitudinal offset (m, forward), lateral offset (m, positive to the LEFT), heading
        (degrees, counter-clockwise as displayed), spec §2.4.
      meters_per_pixel: ground resolution of ``sat_map`` (0.1958 for a 512-px KITTI tile).
      camera_height_m: camera height above the ground plane.
      origin: map pixel of the prior, ``"center"`` ((A−1)/2) or ``"reference"`` (A/2).
      border: sampler border rule, ``"clean"`` or ``"reference"``.
    Returns:
      values (H, W, C), zero where invalid; valid (H, W) bool: below the horizon and inside the map.
    """
    sat_map = jnp.asarray(sat_map)
    if sat_map.ndim != 3 or sat_map.shape[0] != sat_map.shape[1]:
        raise ValueError(f"sat_map must be (A, A, C), got shape {sat_map.shape}")
    K = jnp.asarray(K, jnp.float32)
    if K.shape != (3, 3):
        raise ValueError(f"K must be (3, 3), got shape {K.shape}")
    pose_m = _metric_pose(pose_lon_lat_heading)
    xyz, below = geometry.ground_plane_points(K, grd_hw, camera_height_m)
    o = geometry.satellite_origin_px(sat_map.shape[0], origin)
    uv = geometry.sat_uv_from_ground_points(xyz, pose_m, meters_per_pixel, o, camera_height_m)
    values, inside = warp.bilinear_sample(sat_map, uv, border)
    valid = inside & below
    return values * valid[..., None].astype(values.dtype), valid


def project_grd_to_sat(
    grd_map,
    K,
    sat_side_px: int,
    pose_lon_lat_heading,
    *,
    meters_per_pixel: float,
    camera_height_m: float = CAMERA_HEIGHT_M,
    origin: str = "center",
    border: str = "clean",
):
    """Warp a ground-view map onto the satellite map's ground plane (G2SP, the ablation direction).

    Args mirror :func:`project_sat_to_grd`; ``grd_map`` is (H, W, C) with intrinsics ``K``.
    Returns values (A, A, C) and valid (A, A) bool (in front of the camera and inside the view).
    """
    grd_map = jnp.asarray(grd_map)
    if grd_map.ndim != 3:
        raise ValueError(f"grd_map must be (H, W, C), got shape {grd_map.shape}")
    pose_m = _metric_pose(pose_lon_lat_heading)
    o = geometry.satellite_origin_px(sat_side_px, origin)
    uv, in_front = geometry.ground_uv_from_sat_grid(
        (sat_side_px, sat_side_px), K, pose_m, meters_per_pixel, o, camera_height_m
    )
    values, inside = warp.bilinear_sample(grd_map, uv, border)
    valid = inside & in_front
    return values * valid[..., None].astype(values.dtype), valid
