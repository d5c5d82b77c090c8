"""The one Web-Mercator module: golden values, round trips, and agreement between its forms."""

from __future__ import annotations

import math
import subprocess
import sys

import numpy as np
import pytest

from hiacc_jax import constants, mercator


def test_kitti_tile_resolution_is_the_benchmark_constant():
    # spec §1: 0.195828508653 m/px at 49.015 deg, zoom 18, scale 2
    assert mercator.web_mercator_meters_per_pixel(49.015) == pytest.approx(0.195828508653, 1e-11)
    assert constants.KITTI_SAT_METERS_PER_PIXEL == mercator.web_mercator_meters_per_pixel(
        constants.KITTI_SAT_LATITUDE_DEG, constants.KITTI_SAT_ZOOM, constants.KITTI_SAT_SCALE
    )
    # written out as the reference does
    want = 156543.03392 * math.cos(math.radians(49.015)) / 2**18 / 2
    assert constants.KITTI_SAT_METERS_PER_PIXEL == want  # bit-identical, not approximately
    assert mercator.pixel_mercator_m(18, 2) == 156543.03392 / 2**19
    assert mercator.web_mercator_meters_per_pixel(42.3) == pytest.approx(0.2209, abs=1e-4)


def test_world_pixels_agree_with_mercator_metres():
    """The tile providers' form (tan + sec) against the Mercator metres of the same points."""
    n = 256.0 * 2**18 * 2
    circ = 2 * math.pi * mercator.EARTH_RADIUS_M
    for lat, lon in ((42.294244, -83.223321), (49.015, 8.43), (-33.9, 151.2), (0.0, 0.0)):
        x_m, y_m = mercator.latlon_to_mercator_m(lat, lon)
        gx, gy = mercator.latlon_to_world_pixel(lat, lon)
        assert gx == pytest.approx((x_m / circ + 0.5) * n, abs=1e-6)
        assert gy == pytest.approx((0.5 - y_m / circ) * n, abs=1e-6)
    assert mercator.latlon_to_world_pixel(0.0, 0.0, zoom=0, scale=1) == (128.0, 128.0)
    assert mercator.latlon_to_world_pixel(0.0, -180.0, zoom=1, scale=1) == (0.0, 256.0)


def test_world_pixel_steps_are_tile_pixels_on_the_ground():
    # one world pixel east / south at 42.3 deg is one tile pixel of ground
    lat, lon = 42.3, -83.2
    x0, y0 = mercator.latlon_to_world_pixel(lat, lon)
    mpp = mercator.web_mercator_meters_per_pixel(lat)
    dlon = 10 * mpp / (mercator.EARTH_RADIUS_M * math.cos(math.radians(lat))) * 180 / math.pi
    x1, _ = mercator.latlon_to_world_pixel(lat, lon + dlon)
    assert x1 - x0 == pytest.approx(10.0, rel=1e-6)


def test_mercator_round_trip_and_range():
    lat, lon = np.array([49.015, -33.9, 60.1, 85.0]), np.array([8.43, 151.2, -10.0, 179.9])
    la, lo = mercator.mercator_m_to_latlon(*mercator.latlon_to_mercator_m(lat, lon))
    np.testing.assert_allclose(la, lat, atol=1e-11)
    np.testing.assert_allclose(lo, lon, atol=1e-11)
    x, _ = mercator.latlon_to_mercator_m(0.0, 180.0)
    assert float(x) == pytest.approx(math.pi * mercator.EARTH_RADIUS_M)
    with pytest.raises(ValueError, match="Web-Mercator range"):
        mercator.latlon_to_mercator_m(85.1, 0.0)


def test_imports_nothing_from_the_package():
    code = (
        "import sys; import hiacc_jax.mercator; "
        "print(sorted(m for m in sys.modules if m.startswith('hiacc_jax.')))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "['hiacc_jax.mercator']", out.stdout + out.stderr
