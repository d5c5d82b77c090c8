"""Deterministic noise for the synthetic world's textures (numpy + opencv).

`fbm` draws a multi-scale raster from a generator (the town's ground texture); `hash_noise` and
`value_noise` are stateless functions of position and seed (textures anchored in the world, the
same from every viewpoint and frame).
"""

from __future__ import annotations

import cv2
import numpy as np


def fbm(shape, rng: np.random.Generator, scales_px, weights) -> np.ndarray:
    """Multi-scale value noise (float32, roughly zero mean, unit-ish std) on a (h, w) grid."""
    h, w = shape
    out = np.zeros((h, w), np.float32)
    for sc, wt in zip(scales_px, weights, strict=True):
        gh, gw = max(int(h / sc) + 3, 2), max(int(w / sc) + 3, 2)
        g = rng.standard_normal((gh, gw)).astype(np.float32)
        up = cv2.resize(g, (int(gw * sc), int(gh * sc)), interpolation=cv2.INTER_CUBIC)
        out += wt * up[:h, :w]
    return out


def hash_noise(i, j, seed: int) -> np.ndarray:
    """Deterministic uniform [0, 1) values for integer lattice points (i, j) (int64 arrays)."""
    x = (np.asarray(i, np.int64) * np.int64(73856093)) ^ (
        np.asarray(j, np.int64) * np.int64(19349663)
    )
    x = (x ^ np.int64((int(seed) * 83492791 + 12345) % (1 << 62))).astype(np.uint64)
    x ^= x >> np.uint64(33)
    x *= np.uint64(0xFF51AFD7ED558CCD)
    x ^= x >> np.uint64(33)
    x *= np.uint64(0xC4CEB9FE1A85EC53)
    x ^= x >> np.uint64(33)
    return (x >> np.uint64(11)).astype(np.float64) / float(1 << 53)


def value_noise(x, y, cell: float, seed: int) -> np.ndarray:
    """Smooth value noise in [0, 1) at continuous points (x, y) (same units as `cell`)."""
    gx = np.asarray(x, np.float64) / cell
    gy = np.asarray(y, np.float64) / cell
    ix = np.floor(gx).astype(np.int64)
    iy = np.floor(gy).astype(np.int64)
    fx = gx - ix
    fy = gy - iy
    fx = fx * fx * (3 - 2 * fx)
    fy = fy * fy * (3 - 2 * fy)
    v00 = hash_noise(ix, iy, seed)
    v10 = hash_noise(ix + 1, iy, seed)
    v01 = hash_noise(ix, iy + 1, seed)
    v11 = hash_noise(ix + 1, iy + 1, seed)
    return (v00 * (1 - fx) + v10 * fx) * (1 - fy) + (v01 * (1 - fx) + v11 * fx) * fy
