"""Scenes for the dense search and the refinement: a textured ground plane in the KITTI layout.

``consistent_scene`` renders each level's ground "features" from that level's satellite map
(raw RGB average-pooled, then globally L2-normalised as inference's RGB pyramid does), so the LM
cost of every level is exactly 0 at the true pose: the test checks search and solver, not the
aliasing of a pooled render. ``pooled_scene`` is tests/lm_scenes.py's render-then-pool, normalised.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from hiacc_jax import constants, geometry, project_sat_to_grd
from tests.lm_scenes import EXTENT_M, pool, texture, textured_plane_scene

STRIDES = (8, 4, 2)  # levels 0, 1, 2


def l2_normalize(x):
    """Global L2 normalisation of one map (inference's ``rgb_pyramid`` does it per sample)."""
    x = jnp.asarray(x)
    return x / jnp.maximum(jnp.sqrt(jnp.sum(x * x)), 1e-12)


def kitti_K(grd_hw):
    K_full = np.asarray(constants.REFERENCE_K_256x1024, np.float32)
    return np.asarray(geometry.scale_intrinsics(K_full, constants.GRD_IMAGE_HW, grd_hw, True))


def consistent_scene(sat_side, grd_hw, pose_lon_lat_deg, seed=0, tex=None):
    """(sat_feats, grd_feats, K) per level; ground level l = the level-l satellite map seen from
    the pose through the level's intrinsics (cell centres kept, as the LM's)."""
    tex = texture(sat_side, seed) if tex is None else tex
    K = kitti_K(grd_hw)
    sats, grds = [], []
    for s in STRIDES:
        sat = pool(tex, s)
        hw = (grd_hw[0] // s, grd_hw[1] // s)
        K_l = geometry.scale_intrinsics(K, grd_hw, hw, True)
        grd, _ = project_sat_to_grd(sat, K_l, hw, pose_lon_lat_deg,
                                    meters_per_pixel=EXTENT_M / sat.shape[0])
        sats.append(l2_normalize(sat))
        grds.append(l2_normalize(grd))
    return sats, grds, jnp.asarray(K)


def pooled_scene(sat_side, grd_hw, pose_lon_lat_deg, seed=0):
    """tests/lm_scenes.py's scene (render at full size, then pool), features L2-normalised."""
    sats, grds, K, _ = textured_plane_scene(sat_side, grd_hw, pose_lon_lat_deg, seed)
    return [l2_normalize(x) for x in sats], [l2_normalize(x) for x in grds], K


def periodic_texture(side, period_px, seed=0):
    """A texture that repeats along +u (the road direction at heading 0) every ``period_px``."""
    tile = texture(side, seed)[:, :period_px]
    reps = -(-side // period_px)
    return np.tile(tile, (1, reps, 1))[:, :side]


def rgb_scene(truths, side=512, grd_hw=(256, 1024), seed=0, tex=None):
    """Raw-RGB inputs of ``localize``: one textured tile (side², RGB in [0, 1], KITTI's metric
    extent) and the ground view rendered from each truth ``(lon m, lat m, heading deg)``
    (flat ground, KITTI intrinsics scaled to ``grd_hw``, no domain gap). Returns
    ``(sat (N, side, side, 3), grd (N, H, W, 3), K (3, 3))``."""
    tex = texture(side, seed) if tex is None else tex
    tex = np.clip(0.5 + 0.25 * tex, 0.0, 1.0).astype(np.float32)
    K = kitti_K(grd_hw)
    grds = [
        np.asarray(project_sat_to_grd(tex, K, grd_hw, tuple(float(x) for x in t),
                                      meters_per_pixel=EXTENT_M / side)[0])
        for t in truths
    ]
    sat = np.broadcast_to(tex, (len(truths), *tex.shape)).copy()
    return sat, np.stack(grds).astype(np.float32), K
