"""The synthetic world: a seeded town (`town`) with its two renderers (`render`) and drives.

Frames and units: local east/north metres (E, N) on the ground plane; heading/yaw in radians,
0 = east, counter-clockwise positive (KITTI oxts field 5). The GPS/IMU point is the vehicle
position; the camera sits ``CAMERA_GPS_SHIFT_FORWARD_M`` = 1.08 m ahead of it and
``CAMERA_GPS_SHIFT_RIGHT_M`` = 0.26 m to its right (spec §1, §3.4). A satellite tile is centred on
the GPS fix at its geometric centre, pixel ((side-1)/2, (side-1)/2) (pixel centres are integers).

Lat/lon mapping (documented contract, shared with `satellite_tiles`): local metres are Web-Mercator
metres scaled by ``k = cos(49.015 deg)`` (the benchmark latitude), about the town origin
(lat0, lon0): ``E = k (X(lon) - X(lon0))``, ``N = k (Y(lat) - Y(lat0))`` with X, Y the EPSG:3857
coordinates (:mod:`hiacc_jax.mercator`). So a benchmark tile pixel (0.195828508653 m) is exactly
one zoom-18 scale-2 web-map pixel, and an orthophoto of the town georeferenced in EPSG:3857 cuts
into the same tiles.

Known approximations: object faces are quantised to the marching steps (5 cm to 5 m, then 1 % of
the depth) and to the raster cells (0.196 m, nearest); facades are textured by height and by the
street-frame coordinate a + b (buildings are street-aligned); the sky and far field beyond the
raster are flat colours.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from hiacc_jax.constants import (
    CAMERA_GPS_SHIFT_FORWARD_M,
    CAMERA_GPS_SHIFT_RIGHT_M,
    CAMERA_HEIGHT_M,
    KITTI_SAT_LATITUDE_DEG,
    KITTI_SAT_METERS_PER_PIXEL,
    KITTI_SAT_SIDE_PX,
)
from hiacc_jax.data.satellite_tiles import MERCATOR_TO_GROUND_AT_BENCHMARK, Georef, bilinear_sample
from hiacc_jax.data.synthetic.calib import kitti_camera
from hiacc_jax.data.synthetic.render import (
    ground_photometric,
    render_ground_view,
    satellite_photometric,
)
from hiacc_jax.data.synthetic.town import TownConfig, generate_town
from hiacc_jax.mercator import latlon_to_mercator_m, mercator_m_to_latlon

FRAME_DT_S = 0.1  # 10 Hz, as KITTI
#: The documented lat/lon <-> local metres mapping (also written to synthetic_world.json).
LATLON_MAPPING = (
    "E = k (X(lon) - X(lon0)), N = k (Y(lat) - Y(lat0)), X/Y = EPSG:3857 metres, "
    "k = cos(49.015 deg)"
)
#: The default town.
DEFAULT_TOWN = TownConfig()
#: A small town for tests and quick looks (tile half-side 50.1 m < margin).
SMALL_TOWN = TownConfig(side_m=120.0, margin_m=52.0, road_spacing_m=(45.0, 70.0))


@dataclass(frozen=True)
class CameraPose:
    """Ground camera pose: centre (E, N) metres, heading rad (0 = east, CCW), height metres."""

    position_en_m: tuple[float, float]
    heading_rad: float
    height_m: float = CAMERA_HEIGHT_M


def camera_pose_from_gps(gps_en_m, yaw_rad: float, height_m: float = CAMERA_HEIGHT_M) -> CameraPose:
    """The left colour camera of a vehicle whose GPS point is at `gps_en_m` with heading `yaw_rad`:
    1.08 m forward and 0.26 m to the right of it (spec §1), optical axis along the heading."""
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    f = np.array([c, s])
    r = np.array([s, -c])
    p = (
        np.asarray(gps_en_m, np.float64)
        + CAMERA_GPS_SHIFT_FORWARD_M * f
        + CAMERA_GPS_SHIFT_RIGHT_M * r
    )
    return CameraPose((float(p[0]), float(p[1])), float(yaw_rad), float(height_m))


@dataclass(frozen=True)
class Drive:
    """One drive: per frame GPS E/N (F, 2) m, yaw (F,) rad, speed (F,) m/s, yaw rate (F,) rad/s,
    forward and leftward acceleration (F,) m/s^2."""

    gps_en_m: np.ndarray
    yaw_rad: np.ndarray
    speed_mps: np.ndarray
    yaw_rate_radps: np.ndarray
    accel_fwd_mps2: np.ndarray
    accel_left_mps2: np.ndarray


class SyntheticWorld:
    """A seeded synthetic town with its renderers.

    Args:
      seed: the town's seed (layout, materials, the satellite day's look).
      config: `TownConfig` (size, margins, raster resolution).
      origin_latlon: (lat0, lon0) degrees of the local origin; default (49.015, a seed-dependent
        longitude near 8.4), so different towns sit at different places.
    """

    def __init__(self, seed: int, config: TownConfig = DEFAULT_TOWN, origin_latlon=None):
        if config.margin_m < KITTI_SAT_SIDE_PX / 2 * KITTI_SAT_METERS_PER_PIXEL + 1.0:
            raise ValueError(
                f"TownConfig.margin_m={config.margin_m} must exceed half a tile (~50.2 m)"
            )
        self.seed = int(seed)
        self.config = config
        self.town = generate_town(self.seed, config)
        if origin_latlon is None:
            origin_latlon = (KITTI_SAT_LATITUDE_DEG, 8.40 + 0.01 * (self.seed % 50))
        self.origin_latlon = (float(origin_latlon[0]), float(origin_latlon[1]))
        x0, y0 = latlon_to_mercator_m(*self.origin_latlon)
        self._origin_merc = (float(x0), float(y0))
        self._sat_cache: dict[tuple[bool, bool], np.ndarray] = {}

    # ---- lat/lon <-> local metres
    def en_to_latlon(self, e_m, n_m):
        """Local E/N metres -> (lat_deg, lon_deg) (see the module docstring)."""
        k = MERCATOR_TO_GROUND_AT_BENCHMARK
        return mercator_m_to_latlon(
            self._origin_merc[0] + np.asarray(e_m) / k, self._origin_merc[1] + np.asarray(n_m) / k
        )

    def latlon_to_en(self, lat_deg, lon_deg):
        """(lat_deg, lon_deg) -> local (E, N) metres."""
        x, y = latlon_to_mercator_m(lat_deg, lon_deg)
        k = MERCATOR_TO_GROUND_AT_BENCHMARK
        return (x - self._origin_merc[0]) * k, (y - self._origin_merc[1]) * k

    # ---- satellite
    def satellite_raster(self, objects: bool = True, photometric: bool = True) -> np.ndarray:
        """The whole town seen from above on the town's raster: uint8 (n, n, 3) if photometric,
        else float32 linear albedo. objects=False: bare ground (no roofs, cars, canopies,
        shadows)."""
        key = (bool(objects), bool(photometric))
        if key not in self._sat_cache:
            L = self.town.layers
            top = L["top_albedo"] if objects else L["ground_albedo"]
            if photometric:
                rng = np.random.default_rng(np.random.SeedSequence([self.seed, 7002, int(objects)]))
                h = L["sat_height"] if objects else np.zeros_like(L["sat_height"])
                self._sat_cache[key] = satellite_photometric(top, h, self.town.mpp, rng)
            else:
                self._sat_cache[key] = top
        return self._sat_cache[key]

    def orthophoto(
        self, objects: bool = True, photometric: bool = True
    ) -> tuple[np.ndarray, Georef]:
        """The town's raster as an orthophoto: (uint8 (n, n, 3) RGB, EPSG:3857 `Georef`)."""
        img = self.satellite_raster(objects, photometric)
        if img.dtype != np.uint8:
            img = np.clip(np.rint(img * 255), 0, 255).astype(np.uint8)
        k = MERCATOR_TO_GROUND_AT_BENCHMARK
        t = self.town
        g = Georef(
            x0_m=self._origin_merc[0] + t.e0 / k,
            y0_m=self._origin_merc[1] + t.n0 / k,
            pixel_x_m=t.mpp / k,
            pixel_y_m=t.mpp / k,
        )
        return img, g

    def render_satellite(
        self,
        center_en_m,
        side_px: int = KITTI_SAT_SIDE_PX,
        mpp: float = KITTI_SAT_METERS_PER_PIXEL,
        objects: bool = True,
        photometric: bool = True,
    ) -> np.ndarray:
        """North-up tile (side_px, side_px, 3) uint8 whose geometric centre is `center_en_m`.

        Pixel (i, j) centre: ``E = Ec + (j - (side-1)/2)·mpp``, ``N = Nc - (i - (side-1)/2)·mpp``;
        bilinear in the town raster. Raises ValueError if the tile leaves the raster."""
        half = (side_px - 1) / 2
        off = (np.arange(side_px, dtype=np.float64) - half) * mpp
        e = float(center_en_m[0]) + off[None, :]
        n = float(center_en_m[1]) - off[:, None]
        r, c = self.town.en_to_rc(
            np.broadcast_to(e, (side_px, side_px)), np.broadcast_to(n, (side_px, side_px))
        )
        src = self.satellite_raster(objects, photometric)
        vals, ok = bilinear_sample(src, r, c)
        if not ok.all():
            raise ValueError(f"satellite tile at E/N {tuple(center_en_m)} m leaves the town raster")
        if src.dtype != np.uint8:
            vals = vals * 255
        return np.clip(np.rint(vals), 0, 255).astype(np.uint8)

    # ---- ground
    def render_ground(
        self,
        pose: CameraPose,
        K: np.ndarray | None = None,
        hw: tuple[int, int] | None = None,
        objects: bool = True,
        photometric: bool = True,
        seed: int = 0,
    ) -> np.ndarray:
        """KITTI-like ground view (H, W, 3) uint8 from camera `pose`.

        K/hw default to the real calibration (P_rect_02 at S_rect_02). objects=False: the flat
        ground plane only. photometric=False: linear albedo quantised to uint8, no domain gap.
        `seed` draws the frame's photometric parameters."""
        if K is None or hw is None:
            K0, hw0 = kitti_camera()
            K = K0 if K is None else K
            hw = hw0 if hw is None else hw
        view = render_ground_view(
            self.town, pose.position_en_m, pose.heading_rad, pose.height_m, K, hw, objects
        )
        if not photometric:
            return np.clip(np.rint(view["rgb"] * 255), 0, 255).astype(np.uint8)
        rng = np.random.default_rng(np.random.SeedSequence([self.seed, 7003, int(seed)]))
        return ground_photometric(view, rng, detail_seed=self.seed * 31 + 17)

    # ---- vehicles
    def sample_drive(
        self, rng: np.random.Generator, n_frames: int, dt_s: float = FRAME_DT_S
    ) -> Drive:
        """A vehicle driving in a right-hand lane of a random road for `n_frames` frames."""
        t = self.town
        lim = self.config.side_m / 2
        for _attempt in range(200):
            weights = np.array([2.0 if not rd.straight else 1.0 for rd in t.roads])
            rd = t.roads[int(rng.choice(len(t.roads), p=weights / weights.sum()))]
            c = rd.centre_en if rng.random() < 0.5 else rd.centre_en[::-1]
            a, b = t.street_coords(c[:, 0], c[:, 1])
            inside = (
                (np.abs(a) < lim - 3)
                & (np.abs(b) < lim - 3)
                & (np.abs(c[:, 0]) < lim - 1)
                & (np.abs(c[:, 1]) < lim - 1)
            )
            idx = np.flatnonzero(inside)
            if idx.size < 2:
                continue
            # the longest contiguous inside run
            breaks = np.flatnonzero(np.diff(idx) > 1)
            runs = np.split(idx, breaks + 1)
            run = max(runs, key=len)
            seg = c[run[0] : run[-1] + 1]
            s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(seg, axis=0), axis=1))])
            v0 = rng.uniform(5.0, 12.0)
            acc = rng.uniform(-0.6, 0.6)
            tt = np.arange(n_frames) * dt_s
            v = np.maximum(v0 + acc * tt, 2.0)
            dist = np.concatenate([[0.0], np.cumsum(0.5 * (v[1:] + v[:-1]) * dt_s)])
            if dist[-1] + 4.0 > s[-1]:
                continue
            s0 = rng.uniform(1.0, s[-1] - dist[-1] - 2.0)
            lane = int(rng.integers(rd.lanes_per_dir))
            off = (lane + 0.5) * 3.25 + rng.uniform(-0.3, 0.3)

            pos, yaw = _along_polyline(seg, s, s0 + dist, off)
            if n_frames > 1:
                vel = np.gradient(pos, dt_s, axis=0)
                speed = np.linalg.norm(vel, axis=1)
                yaw_rate = np.gradient(np.unwrap(yaw), dt_s)
                a_f = np.gradient(speed, dt_s)
            else:
                speed, yaw_rate, a_f = v.copy(), np.zeros(1), np.zeros(1)
            return Drive(pos, yaw, speed, yaw_rate, a_f, speed * yaw_rate)
        raise RuntimeError(
            f"could not place a {n_frames}-frame drive in the town (seed {self.seed})"
        )

    def sample_long_drive(
        self,
        rng: np.random.Generator,
        n_frames: int,
        dt_s: float = FRAME_DT_S,
        stops: int = 1,
        stop_s: tuple[float, float] = (2.0, 4.0),
    ) -> Drive:
        """A long drive (e.g. 300 frames, 30 s) through the road network in a right-hand lane:
        turns onto crossing roads at junctions and ``stops`` full stops (brake at 2 m/s², wait
        ``stop_s`` seconds, accelerate at 1.5 m/s²) at random times, cruising at 6–10 m/s."""
        t = self.town
        lim = self.config.side_m / 2 - 3.0
        for _attempt in range(200):
            v_cruise = rng.uniform(6.0, 10.0)
            tt = np.arange(n_frames) * dt_s
            v = np.full(n_frames, v_cruise)
            v[: int(v_cruise / 1.5 / dt_s)] = np.minimum(
                v[: int(v_cruise / 1.5 / dt_s)], 1.0 + 1.5 * tt[: int(v_cruise / 1.5 / dt_s)]
            )
            for _ in range(stops):
                t_stop = rng.uniform(0.25, 0.7) * tt[-1]
                wait = rng.uniform(*stop_s)
                profile = np.where(
                    tt < t_stop,
                    np.minimum(v_cruise, 2.0 * (t_stop - tt)),
                    np.where(
                        tt < t_stop + wait, 0.0, np.minimum(v_cruise, 1.5 * (tt - t_stop - wait))
                    ),
                )
                v = np.minimum(v, profile)
            dist = np.concatenate([[0.0], np.cumsum(0.5 * (v[1:] + v[:-1]) * dt_s)])
            got = _route(t, rng, dist[-1] + 6.0, lim)
            if got is None:
                continue
            route, s = got
            off = 0.5 * 3.25 + rng.uniform(-0.2, 0.2)  # the first lane right of the centreline
            pos, yaw = _along_polyline(route, s, 2.0 + dist, off)
            vel = np.gradient(pos, dt_s, axis=0)
            speed = np.linalg.norm(vel, axis=1)
            yaw_rate = np.gradient(np.unwrap(yaw), dt_s)
            a_f = np.gradient(speed, dt_s)
            return Drive(pos, yaw, speed, yaw_rate, a_f, speed * yaw_rate)
        raise RuntimeError(
            f"could not route a {n_frames}-frame long drive in the town (seed {self.seed})"
        )


@dataclass(frozen=True)
class OdometryNoise:
    """Odometry errors written into the oxts velocities (forward speed ``vf`` and yaw rate
    ``wu``/``wz``; the GPS fix and yaw, the ground truth, stay exact), so that dead reckoning
    drifts: per frame white noise plus, per drive, a constant speed-scale error and yaw-rate
    bias, each drawn once (Gaussian with the given σ).

    With the defaults a 30-s drive at 8 m/s drifts by several metres: a yaw-rate bias of
    0.1 deg/s turns the heading by 3 deg and moves the end point by about ½·v·t²·b ≈ 6 m.
    """

    sigma_speed_mps: float = 0.05
    sigma_scale: float = 0.01
    sigma_yaw_rate_radps: float = math.radians(0.2)
    sigma_yaw_rate_bias_radps: float = math.radians(0.1)

    def __post_init__(self):
        for name, v in self.__dict__.items():
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"OdometryNoise.{name} must be finite and >= 0, got {v}")


def apply_odometry_noise(speed_mps, yaw_rate_radps, noise: OdometryNoise, rng):
    """``(speed (F,), yaw rate (F,))`` with the errors of ``noise`` (one drive), drawn from
    ``rng``: ``v·(1 + s) + n_v`` and ``ω + b + n_ω``."""
    v = np.asarray(speed_mps, np.float64)
    w = np.asarray(yaw_rate_radps, np.float64)
    scale = rng.normal(0.0, noise.sigma_scale)
    bias = rng.normal(0.0, noise.sigma_yaw_rate_bias_radps)
    v_n = v * (1.0 + scale) + rng.normal(0.0, noise.sigma_speed_mps, v.shape)
    w_n = w + bias + rng.normal(0.0, noise.sigma_yaw_rate_radps, w.shape)
    return v_n, w_n


def _polyline_intersections(p: np.ndarray, q: np.ndarray):
    """Arc lengths ``(s_p, s_q)`` of the crossings of polylines ``p`` (m, 2) and ``q`` (n, 2)."""
    a, b = p[:-1, None], p[1:, None]
    c, d = q[None, :-1], q[None, 1:]
    r, s = b - a, d - c
    den = r[..., 0] * s[..., 1] - r[..., 1] * s[..., 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = ((c - a)[..., 0] * s[..., 1] - (c - a)[..., 1] * s[..., 0]) / den
        u = ((c - a)[..., 0] * r[..., 1] - (c - a)[..., 1] * r[..., 0]) / den
    i, j = np.nonzero((t >= 0) & (t < 1) & (u >= 0) & (u < 1) & (np.abs(den) > 1e-9))
    sp = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])
    sq = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(q, axis=0), axis=1))])
    lp = np.linalg.norm(r[:, 0], axis=-1)
    lq = np.linalg.norm(s[0], axis=-1)
    return sp[i] + t[i, j] * lp[i], sq[j] + u[i, j] * lq[j]


def _resample(pts: np.ndarray, step_m: float = 0.5) -> np.ndarray:
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
    keep = np.concatenate([[True], np.diff(s) > 1e-9])
    pts, s = pts[keep], s[keep]
    q = np.arange(0.0, s[-1], step_m)
    return np.stack([np.interp(q, s, pts[:, 0]), np.interp(q, s, pts[:, 1])], 1)


def _sub(pts: np.ndarray, s0: float, s1: float, step_m: float = 0.5) -> np.ndarray:
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
    q = np.arange(s0, s1, step_m) if s1 > s0 else np.arange(s0, s1, -step_m)
    return np.stack([np.interp(q, s, pts[:, 0]), np.interp(q, s, pts[:, 1])], 1)


def _route(town, rng, length_m: float, lim: float, turn_radius_m: float = 8.0):
    """A centreline route (m, 2) of at least ``length_m`` through the road network: along a road,
    turning onto a crossing road (left or right, a quadratic arc of ``turn_radius_m`` across the
    junction) at junctions ahead, inside ``|E|, |N| < lim``; None if the walk gets stuck."""
    roads = [_resample(rd.centre_en) for rd in town.roads]
    cur = roads[int(rng.integers(len(roads)))]
    if rng.random() < 0.5:
        cur = cur[::-1]
    s_cur = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(cur, axis=0), axis=1))])
    pos = float(rng.uniform(0.0, max(s_cur[-1] - 40.0, 1.0)))
    pieces, total = [], 0.0
    for _ in range(30):
        s_cur = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(cur, axis=0), axis=1))])
        jn = []  # junctions ahead: (s on cur, road index, s on that road)
        for j, rd in enumerate(roads):
            if rd is cur or np.shares_memory(rd, cur):
                continue
            for a, b in zip(*_polyline_intersections(cur, rd), strict=True):
                if a > pos + turn_radius_m + 15.0 and a < s_cur[-1] - turn_radius_m:
                    jn.append((a, j, b))
        jn.sort()
        end = s_cur[-1] - 1.0
        if not jn:
            pieces.append(_sub(cur, pos, end))
            total += end - pos
            break
        a, j, b = jn[int(rng.integers(min(len(jn), 2)))]
        nxt = roads[j]
        s_n = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(nxt, axis=0), axis=1))])
        d = 1.0 if rng.random() < 0.5 else -1.0
        b1 = b + d * turn_radius_m
        if not (1.0 < b1 < s_n[-1] - 1.0):
            d, b1 = -d, b - d * turn_radius_m
        pieces.append(_sub(cur, pos, a - turn_radius_m))
        total += a - turn_radius_m - pos
        p0 = _sub(cur, a - turn_radius_m, a - turn_radius_m + 0.01)[0]
        pj = _sub(cur, a, a + 0.01)[0]
        p2 = _sub(nxt, b1, b1 + 0.01 * d)[0]
        t = np.linspace(0.0, 1.0, 24)[:, None]
        arc = (1 - t) ** 2 * p0 + 2 * (1 - t) * t * pj + t**2 * p2
        pieces.append(arc)
        total += float(np.linalg.norm(np.diff(arc, axis=0), axis=1).sum())
        cur = nxt if d > 0 else nxt[::-1]
        pos = b1 if d > 0 else s_n[-1] - b1
        if total >= length_m:
            s_c = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(cur, axis=0), axis=1))])
            pieces.append(_sub(cur, pos, s_c[-1] - 1.0))
            break
    route = _resample(np.concatenate(pieces))
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(route, axis=0), axis=1))])
    inside = np.all(np.abs(route) < lim, axis=1)
    if not inside.all():
        route, s = route[: int(np.argmin(inside))], s[: int(np.argmin(inside))]
    return (route, s) if len(s) > 1 and s[-1] >= length_m else None


def _along_polyline(pts: np.ndarray, s: np.ndarray, q: np.ndarray, right_offset_m: float):
    """Points at arc lengths `q` of polyline `pts` (arc lengths `s`), moved `right_offset_m` to the
    right of the direction of travel; returns ((F, 2) E/N metres, (F,) heading rad)."""

    def interp(x):
        return np.stack([np.interp(x, s, pts[:, 0]), np.interp(x, s, pts[:, 1])], 1)

    d = interp(q + 0.5) - interp(q - 0.5)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    right = np.stack([d[:, 1], -d[:, 0]], 1)
    return interp(q) + right_offset_m * right, np.arctan2(d[:, 1], d[:, 0])
