"""Web Mercator (EPSG:3857): the projection and the web-map tile resolution, written once.

Math and numpy only, importing nothing from ``hiacc_jax``, so that :mod:`hiacc_jax.constants` and
every data reader can use it.

* Mercator metres of WGS84 lat/lon (φ, λ in radians): ``x = R·λ``, ``y = R·ln(tan(π/4 + φ/2))``,
  ``R = 6378137 m``; x east, y north.
* A web-map pixel at zoom ``z`` and scale ``s`` (``s = 2``: "retina" tiles) is
  ``156543.03392 / 2**z / s`` Mercator metres wide, the constant being the zoom-0 256-px pixel at
  the equator as the tile providers round ``2πR / 256``. On the ground it covers that many metres
  times ``cos φ`` (the Mercator scale factor), e.g. 0.195828508653 m at the KITTI benchmark's
  49.015°N and ≈0.2209 m at the Ford logs' 42.3°N (zoom 18, scale 2, both datasets' tiles).
* World pixels (x east, y south) count web-map pixels of the whole world from its north-west
  corner: ``256·2**z·s`` of them around the equator.
"""

from __future__ import annotations

import math

import numpy as np

#: WGS84 / Web Mercator sphere radius (metres).
EARTH_RADIUS_M = 6378137.0
#: A 256-px zoom-0 web-map pixel at the equator, as the tile providers round 2πR/256 (metres).
ZOOM0_PIXEL_M = 156543.03392
#: Zoom and scale of the satellite tiles of both datasets (Google static maps, zoom 18, scale 2).
TILE_ZOOM = 18
TILE_SCALE = 2
#: Latitudes beyond this are outside the square web map (degrees).
MAX_LATITUDE_DEG = 85.06


def pixel_mercator_m(zoom: int = TILE_ZOOM, scale: int = TILE_SCALE) -> float:
    """Side of one web-map pixel at ``zoom`` and ``scale`` in Mercator metres."""
    return ZOOM0_PIXEL_M / 2**zoom / scale


def ground_per_mercator_m(lat_deg: float) -> float:
    """Ground metres per Mercator metre at latitude ``lat_deg`` (degrees): ``cos φ``."""
    return math.cos(math.radians(lat_deg))


def web_mercator_meters_per_pixel(
    lat_deg: float, zoom: int = TILE_ZOOM, scale: int = TILE_SCALE
) -> float:
    """Ground resolution (m/px) of a web-map tile at ``zoom``, ``scale``, latitude ``lat_deg``."""
    return pixel_mercator_m(zoom, scale) * ground_per_mercator_m(lat_deg)


def latlon_to_mercator_m(lat_deg, lon_deg):
    """Web-Mercator (EPSG:3857) coordinates of WGS84 lat/lon.

    Args: lat_deg, lon_deg: arrays or floats, degrees.
    Returns: (x_m, y_m) Mercator metres (x east, y north), same shapes, float64.
    """
    lat = np.radians(np.asarray(lat_deg, dtype=np.float64))
    lon = np.radians(np.asarray(lon_deg, dtype=np.float64))
    if np.any(np.abs(lat) >= math.radians(MAX_LATITUDE_DEG)):
        raise ValueError(f"latitude outside the Web-Mercator range: {lat_deg}")
    x = EARTH_RADIUS_M * lon
    y = EARTH_RADIUS_M * np.log(np.tan(math.pi / 4 + lat / 2))
    return x, y


def mercator_m_to_latlon(x_m, y_m):
    """Inverse of `latlon_to_mercator_m`: Mercator metres -> (lat_deg, lon_deg), float64."""
    x = np.asarray(x_m, dtype=np.float64)
    y = np.asarray(y_m, dtype=np.float64)
    lon = x / EARTH_RADIUS_M
    lat = 2.0 * np.arctan(np.exp(y / EARTH_RADIUS_M)) - math.pi / 2
    return np.degrees(lat), np.degrees(lon)


def latlon_to_world_pixel(
    lat_deg: float, lon_deg: float, zoom: int = TILE_ZOOM, scale: int = TILE_SCALE
) -> tuple[float, float]:
    """World pixel (x east, y south; floats) of lat/lon (degrees) at ``zoom`` and ``scale``.

    The projection of `latlon_to_mercator_m` in the tile providers' form, ``ln(tan φ + sec φ)`` for
    ``ln(tan(π/4 + φ/2))``: the two agree to ~1e-8 px but not bit for bit, and the Ford reader
    places its tiles with this one.
    """
    n = 256.0 * 2**zoom * scale
    phi = math.radians(lat_deg)
    x = (lon_deg + 180.0) / 360.0 * n
    y = (1.0 - math.log(math.tan(phi) + 1.0 / math.cos(phi)) / math.pi) / 2.0 * n
    return x, y
