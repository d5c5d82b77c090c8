"""Test scenes for the LM: a textured ground plane seen from a known pose, raw RGB as features."""

from __future__ import annotations

import cv2
import jax.numpy as jnp
import numpy as np

from hiacc_jax import constants, geometry, project_sat_to_grd

EXTENT_M = constants.KITTI_SAT_METERS_PER_PIXEL * constants.KITTI_SAT_SIDE_PX


def texture(side: int, seed: int = 0) -> np.ndarray:
    """A smooth multi-scale random RGB texture (side, side, 3), float32, zero mean."""
    rng = np.random.default_rng(seed)
    tex = np.zeros((side, side, 3), np.float32)
    scale = side / 256.0
    for sigma, amp in ((12, 1.0), (5, 0.6), (2, 0.4)):
        n = rng.standard_normal((side, side, 3)).astype(np.float32)
        n = cv2.GaussianBlur(n, (0, 0), sigma * scale)
        tex += amp * n / n.std()
    return tex


def pool(x: np.ndarray, s: int) -> np.ndarray:
    H, W, C = x.shape
    return x[: H // s * s, : W // s * s].reshape(H // s, s, W // s, s, C).mean((1, 3))


def textured_plane_scene(
    sat_side=256, grd_hw=(128, 512), pose_lon_lat_deg=(-4.0, 2.0, 3.0), seed=0
):
    """Satellite texture + the ground view rendered from ``pose`` on the flat-ground model.

    Returns (sat_feats, grd_feats, K, true normalised pose) with features = the RGB images
    average-pooled by 8/4/2 (the three levels' strides).
    """
    tex = texture(sat_side, seed)
    K_full = np.asarray(constants.REFERENCE_K_256x1024, np.float32)
    K = np.asarray(geometry.scale_intrinsics(K_full, constants.GRD_IMAGE_HW, grd_hw, True))
    grd, _ = project_sat_to_grd(
        tex, K, grd_hw, pose_lon_lat_deg, meters_per_pixel=EXTENT_M / sat_side
    )
    grd = np.asarray(grd)
    sats = [jnp.asarray(pool(tex, s)) for s in (8, 4, 2)]
    grds = [jnp.asarray(pool(grd, s)) for s in (8, 4, 2)]
    lon, lat, deg = pose_lon_lat_deg
    truth = np.array(
        [
            lon / constants.SHIFT_RANGE_LON_M,
            lat / constants.SHIFT_RANGE_LAT_M,
            deg / constants.ROTATION_RANGE_DEG,
        ],
        np.float32,
    )
    return sats, grds, jnp.asarray(K), truth


def random_features(
    rng,
    sat_sides=(8, 16, 32),
    grd_hws=((4, 16), (8, 32), (16, 64)),
    channels=(4, 3, 2),
    dtype=np.float32,
):
    sats = [
        jnp.asarray(rng.standard_normal((a, a, c)).astype(dtype))
        for a, c in zip(sat_sides, channels, strict=True)
    ]
    grds = [
        jnp.asarray(rng.standard_normal((*hw, c)).astype(dtype))
        for hw, c in zip(grd_hws, channels, strict=True)
    ]
    return sats, grds
