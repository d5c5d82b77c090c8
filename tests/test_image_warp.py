"""hiacc_jax.data.image_warp: host-image warps that are reproducible bit for bit.

OpenCV's float warps are not (they follow its thread pool's row split: 90 of 200 calls differed
on the development machine); these tests call the same warp from two threads many times and
require every result to be identical.
"""

from __future__ import annotations

import concurrent.futures as cf

import cv2
import numpy as np
import pytest

from hiacc_jax.data.image_warp import affine_source_maps, warp_affine, warp_perspective
from hiacc_jax.data.kitti import align_satellite

RNG = np.random.default_rng(7)
IMAGE = RNG.random((192, 256, 3)).astype(np.float32)
AFFINE = cv2.getRotationMatrix2D((127.3, 95.6), 13.7, 1.02)  # src_from_dst
HOMOGRAPHY = np.array([[1.01, 0.02, 3.3], [0.01, 0.98, -2.1], [1e-4, 2e-4, 1.0]])


def _all_equal_under_threads(fn, calls=60) -> bool:
    first = fn()
    with cf.ThreadPoolExecutor(2) as pool:
        outs = list(pool.map(lambda _: fn(), range(calls)))
    return all(np.array_equal(first, o) for o in outs)


def test_warp_affine_is_reproducible_and_matches_opencv():
    img = IMAGE
    ours = lambda: warp_affine(img, AFFINE, (256, 192))  # noqa: E731
    assert _all_equal_under_threads(ours)
    cv = cv2.warpAffine(
        img, AFFINE, (256, 192), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
        borderMode=cv2.BORDER_CONSTANT, borderValue=0,
    )
    out = ours()
    assert out.dtype == np.float32 and out.shape == img.shape
    np.testing.assert_allclose(out, cv, atol=1e-4)


def test_warp_affine_samples_the_stated_source_pixel():
    # a pure translation by whole pixels: output (u, v) = input (u + 5, v - 3)
    A = np.array([[1.0, 0.0, 5.0], [0.0, 1.0, -3.0]])
    out = warp_affine(IMAGE, A, (256, 192))
    np.testing.assert_array_equal(out[3:, :-5], IMAGE[:-3, 5:])
    assert np.all(out[:3] == 0) and np.all(out[:, -5:] == 0)  # outside: the border value
    u, v = affine_source_maps(A, (256, 192))
    assert u[0, 0] == 5.0 and v[0, 0] == -3.0 and u.shape == (192, 256)


def test_warp_perspective_is_reproducible_and_matches_opencv():
    ours = lambda: warp_perspective(IMAGE, HOMOGRAPHY, (256, 192))  # noqa: E731
    assert _all_equal_under_threads(ours)
    cv = cv2.warpPerspective(IMAGE, HOMOGRAPHY, (256, 192), flags=cv2.INTER_LINEAR)
    np.testing.assert_allclose(ours(), cv, atol=1e-4)


def test_uint8_keeps_opencv_fixed_point_warps():
    u8 = (IMAGE * 255).astype(np.uint8)
    cv = cv2.warpAffine(u8, AFFINE, (256, 192), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)
    np.testing.assert_array_equal(warp_affine(u8, AFFINE, (256, 192)), cv)
    cvp = cv2.warpPerspective(u8, HOMOGRAPHY, (256, 192), flags=cv2.INTER_LINEAR)
    np.testing.assert_array_equal(warp_perspective(u8, HOMOGRAPHY, (256, 192)), cvp)


def test_bad_transforms_are_refused():
    with pytest.raises(ValueError, match=r"\(2, 3\)"):
        warp_affine(IMAGE, np.eye(3), (256, 192))
    with pytest.raises(ValueError, match=r"\(3, 3\)"):
        warp_perspective(IMAGE, np.eye(2), (256, 192))
    with pytest.raises(ValueError, match="float64"):
        warp_affine(IMAGE.astype(np.float64), AFFINE, (256, 192))
    with pytest.raises(ValueError, match="positive"):
        warp_affine(IMAGE, AFFINE, (0, 192))


def test_satellite_alignment_is_reproducible():
    """The training loader's satellite warp (default preset): the same bits from every call, so
    two runs of one training command see the same batches."""
    tile = (RNG.random((512, 512, 3)) * 255).astype(np.uint8)
    fn = lambda: align_satellite(tile, 0.7, (0.31, -0.42, 0.57))  # noqa: E731
    assert _all_equal_under_threads(fn, calls=30)

