"""Affine and perspective warps of host images that give the same bits on every call.

OpenCV's ``cv2.warpAffine`` and ``cv2.warpPerspective`` on float images are not reproducible: they
compute the source coordinates incrementally per block of rows, and the blocks follow how its
thread pool splits the image, so the same call returns results that differ in the last bit from one
call to the next (measured with opencv-python-headless 5.1.0: 90 of 200 identical calls from two
threads differed from the first, and a single-threaded call differed too). In a training loader
that made two runs of the same command train different models: a one-ulp change of one satellite
pixel is enough, training is chaotic.

Here the source coordinate of every output pixel is computed on its own in float64 (a pure
function of the pixel and the transform) and handed to ``cv2.remap`` with float maps, whose result
depends only on those coordinates (measured: 0 of 200 calls differ, single-threaded equal). It
differs from OpenCV's float warps by at most 6e-5 (float32 maps: about 1e-5 pixel of coordinate
rounding on a 512² tile; OpenCV's float warpAffine is within 2e-7 of exact bilinear, this within
1e-5) and costs about twice their time (14 vs 7 ms for a 512² RGB tile). Images are uint8 or float32
(OpenCV warps float64 through a 1/32-pixel table, so it is refused rather than silently coarse).
uint8 images keep OpenCV's fixed-point warps, which are reproducible (measured the same way) and
which the reference preset's parity is pinned to.

Conventions: ``src_from_dst`` maps output pixel ``(u, v)`` (integer = pixel centre) to the source
pixel it samples; bilinear interpolation; outside the source the border rule of OpenCV applies.
"""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np


def _out_size(out_wh: tuple[int, int]) -> tuple[int, int]:
    w, h = int(out_wh[0]), int(out_wh[1])
    if w < 1 or h < 1:
        raise ValueError(f"output size must be positive, got {w}x{h}")
    return w, h


def _pixel_grid(out_wh: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    w, h = _out_size(out_wh)
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    return u, v


def _check_dtype(img: np.ndarray) -> None:
    if img.dtype not in (np.uint8, np.float32):
        raise ValueError(
            f"image must be uint8 or float32, got {img.dtype} (OpenCV warps float64 through a "
            "1/32-pixel table)"
        )


def _remap(image, map_u, map_v, interpolation, border_mode, border_value):
    return cv2.remap(
        image,
        map_u.astype(np.float32),
        map_v.astype(np.float32),
        interpolation,
        borderMode=border_mode,
        borderValue=border_value,
    )


def _fixed_point(warp, img, M, out_wh, flags, border_mode, border_value):
    """OpenCV's own warp of a uint8 image (fixed point: reproducible)."""
    return warp(
        img, M, _out_size(out_wh), flags=flags, borderMode=border_mode, borderValue=border_value
    )


def _affine(src_from_dst) -> np.ndarray:
    A = np.asarray(src_from_dst, np.float64)
    if A.shape != (2, 3):
        raise ValueError(f"affine transform must be (2, 3), got {A.shape}")
    return A


def affine_source_maps(src_from_dst: np.ndarray, out_wh: tuple[int, int]):
    """(map_u, map_v) float64 (h, w): the source pixel each output pixel samples."""
    A = _affine(src_from_dst)
    u, v = _pixel_grid(out_wh)
    return A[0, 0] * u + A[0, 1] * v + A[0, 2], A[1, 0] * u + A[1, 1] * v + A[1, 2]


def warp_affine(
    image: np.ndarray,
    src_from_dst: np.ndarray,
    out_wh: tuple[int, int],
    *,
    interpolation: int = cv2.INTER_LINEAR,
    border_mode: int = cv2.BORDER_CONSTANT,
    border_value: float | Sequence[float] = 0,
) -> np.ndarray:
    """``cv2.warpAffine(image, src_from_dst, out_wh, flags=interpolation | WARP_INVERSE_MAP)``,
    reproducible bit for bit (module doc); ``image`` uint8 or float32, returned in its dtype."""
    img = np.asarray(image)
    _check_dtype(img)
    if img.dtype == np.uint8:
        return _fixed_point(
            cv2.warpAffine, img, _affine(src_from_dst), out_wh,
            interpolation | cv2.WARP_INVERSE_MAP, border_mode, border_value,
        )
    map_u, map_v = affine_source_maps(src_from_dst, out_wh)
    return _remap(img, map_u, map_v, interpolation, border_mode, border_value)


def warp_perspective(
    image: np.ndarray,
    dst_from_src: np.ndarray,
    out_wh: tuple[int, int],
    *,
    interpolation: int = cv2.INTER_LINEAR,
    border_mode: int = cv2.BORDER_CONSTANT,
    border_value: float | Sequence[float] = 0,
) -> np.ndarray:
    """``cv2.warpPerspective(image, dst_from_src, out_wh)`` (the homography maps source pixels to
    output pixels), reproducible bit for bit (module doc); ``image`` uint8 or float32."""
    img = np.asarray(image)
    H = np.asarray(dst_from_src, np.float64)
    if H.shape != (3, 3):
        raise ValueError(f"homography must be (3, 3), got {H.shape}")
    _check_dtype(img)
    if img.dtype == np.uint8:
        return _fixed_point(
            cv2.warpPerspective, img, H, out_wh, interpolation, border_mode, border_value
        )
    Hi = np.linalg.inv(H)
    u, v = _pixel_grid(out_wh)
    x = Hi[0, 0] * u + Hi[0, 1] * v + Hi[0, 2]
    y = Hi[1, 0] * u + Hi[1, 1] * v + Hi[1, 2]
    z = Hi[2, 0] * u + Hi[2, 1] * v + Hi[2, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        behind = z <= 0  # points on or behind the horizon sample nothing
        z = np.where(behind, 1.0, z)
        map_u = np.where(behind, -1e6, x / z)
        map_v = np.where(behind, -1e6, y / z)
    return _remap(img, map_u, map_v, interpolation, border_mode, border_value)
