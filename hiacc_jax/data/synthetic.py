"""The synthetic world: a procedural 2.5-D town rendered as satellite tiles and KITTI-like views.

The project's embedded default data (issue 3, item 4). A town (`synthetic_town`) is a height field
plus albedo rasters: roads with lane markings, zebra crossings and raised sidewalks, buildings with
heights and window-textured facades, trees (canopy seen from above, trunk from the road), parked
cars, parks, fields and parking lots with texture at several scales; long straight repetitive
roads and a distinctive curved road. It is rendered two ways:

* satellite: north-up orthographic tiles (default 512 px at the benchmark's 0.195828508653 m/px)
  of the top albedo (roofs, car tops, canopies), with the satellite day's photometric pipeline
  (sun shadows, colour balance, haze, blur, JPEG), fixed per town;
* ground: the KITTI left colour camera (real calibration P_rect_02 at S_rect_02 = 1224x370),
  1.65 m above the ground, optical axis horizontal along the heading, ray-marched column by column
  (`synthetic_render`), with a per-frame photometric pipeline (exposure, white balance, gamma,
  vignetting, haze, blur, noise, JPEG) and fine world-anchored ground texture the satellite lacks.
  Some parked cars are absent on the satellite's day.

Frames and units: local east/north metres (E, N) on the ground plane; heading/yaw in radians,
0 = east, counter-clockwise positive (KITTI oxts field 5). The GPS/IMU point is the vehicle
position; the camera sits ``CAMERA_GPS_SHIFT_FORWARD_M`` = 1.08 m ahead of it and
``CAMERA_GPS_SHIFT_RIGHT_M`` = 0.26 m to its right (spec §1, §3.4). A satellite tile is centred on
the GPS fix at its geometric centre, pixel ((side-1)/2, (side-1)/2) (pixel centres are integers).

Lat/lon mapping (documented contract, shared with `satellite_tiles`): local metres are Web-Mercator
metres scaled by ``k = cos(49.015 deg)`` (the benchmark latitude), about the town origin
(lat0, lon0): ``E = k (X(lon) - X(lon0))``, ``N = k (Y(lat) - Y(lat0))`` with X, Y the EPSG:3857
coordinates. So a benchmark tile pixel (0.195828508653 m) is exactly one zoom-18 scale-2 web-map
pixel, and an orthophoto of the town georeferenced in EPSG:3857 cuts into the same tiles.

Dataset layout (`write_dataset`; CLI ``python -m hiacc_jax.data.synthetic OUT --frames N
--seed S``): ``raw_data/<day>/calib_cam_to_cam.txt`` (the real file; `calibration_text` for
resized sets), ``raw_data/<day>/<day>_drive_NNNN_sync/{image_02,oxts}/data/NNNNNNNNNN.{png,txt}``
(+ ``timestamps.txt``), ``satmap/<day>/<drive>/NNNNNNNNNN.png``, ``train_files.txt`` (a path a
line), ``test1_files.txt`` (same town, other drives) and ``test2_files.txt`` (another town,
generated from another seed), the test lines with three fixed offsets U(-1, 1) (lon, lat, theta),
seeded; test2's first offsets repeat test1's, as in KITTI. Day ``2000_01_01`` is the train/test1
town, ``2000_01_02`` the test2 town. Drives are 10 Hz sequences in a right-hand lane; oxts fields:
lat, lon, alt (115 m), roll = pitch = 0, yaw, vn, ve, vf (speed), vl = vu = 0, ax = af, ay = al
(centripetal, leftward), az = au = 9.81 (gravity included, as KITTI), wz = wu (yaw rate), other
rates 0, then accuracies 0.05 / 0.02 and ``4 10 4 4 0``. Optional: ``orthophoto/<day>.png`` + a
Web-Mercator world file (``--orthophotos``) for `satellite_tiles`; ``--no-objects`` (flat world)
and ``--no-photometric`` (no domain gap) for geometry checks.

Python API: ``w = SyntheticWorld(seed)``; ``w.render_satellite(center_en_m, side_px, mpp,
objects=True, photometric=True)``; ``w.render_ground(camera_pose_from_gps(gps_en_m, yaw), K, hw,
objects=True, photometric=True, seed=frame_seed)``; ``w.sample_drive(rng, n_frames)``;
``w.orthophoto()``; ``w.en_to_latlon`` / ``w.latlon_to_en``.

Known approximations: object faces are quantised to the marching steps (5 cm to 5 m, then 1 % of
the depth) and to the raster cells (0.196 m, nearest); facades are textured by height and by the
street-frame coordinate a + b (buildings are street-aligned); the sky and far field beyond the
raster are flat colours.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np

from hiacc_jax.constants import (
    CAMERA_GPS_SHIFT_FORWARD_M,
    CAMERA_GPS_SHIFT_RIGHT_M,
    CAMERA_HEIGHT_M,
    KITTI_SAT_LATITUDE_DEG,
    KITTI_SAT_METERS_PER_PIXEL,
    KITTI_SAT_SIDE_PX,
)
from hiacc_jax.data.satellite_tiles import (
    MERCATOR_TO_GROUND_AT_BENCHMARK,
    Georef,
    bilinear_sample,
    write_world_file,
)
from hiacc_jax.data.synthetic_calib import KITTI_CALIB_CAM_TO_CAM_TXT, left_color_camera
from hiacc_jax.data.synthetic_render import (
    ground_photometric,
    render_ground_view,
    satellite_photometric,
)
from hiacc_jax.data.synthetic_town import TownConfig, generate_town
from hiacc_jax.mercator import latlon_to_mercator_m, mercator_m_to_latlon

#: Day folders of the two towns (train + test1 town, test2 town).
DAY_SAME_AREA = "2000_01_01"
DAY_CROSS_AREA = "2000_01_02"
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


def kitti_camera(scale: float = 1.0) -> tuple[np.ndarray, tuple[int, int]]:
    """K (3, 3) and (H, W) of the real calibration's left colour camera, optionally resized.

    For scale != 1 the image is (round(H·scale), round(W·scale)) and K is rescaled pixel-centre
    consistently: ``f' = f·s``, ``c' = (c + 0.5)·s - 0.5`` per axis, with s = W'/W (resp. H'/H)."""
    K, (h, w) = left_color_camera()
    if scale == 1.0:
        return K, (h, w)
    if not 0 < scale <= 4:
        raise ValueError(f"ground scale {scale} must be in (0, 4]")
    h2, w2 = max(int(round(h * scale)), 8), max(int(round(w * scale)), 8)
    K = K.copy()
    for axis, s in ((0, w2 / w), (1, h2 / h)):
        K[axis, axis] *= s
        K[axis, 2] = (K[axis, 2] + 0.5) * s - 0.5
    return K, (h2, w2)


def calibration_text(scale: float = 1.0) -> str:
    """The ``calib_cam_to_cam.txt`` written per day: the real file for scale 1; otherwise the real
    file with P_rect_02 and S_rect_02 rewritten for the resized ground image (`kitti_camera`)."""
    if scale == 1.0:
        return KITTI_CALIB_CAM_TO_CAM_TXT
    K, (h, w) = kitti_camera(scale)
    lines = []
    for line in KITTI_CALIB_CAM_TO_CAM_TXT.splitlines():
        key = line.split(":")[0]
        if key == "S_rect_02":
            line = f"S_rect_02: {float(w):e} {float(h):e}"
        elif key == "P_rect_02":
            p = np.array([float(t) for t in line.split(":")[1].split()]).reshape(3, 4)
            t = p[:, 3].copy()
            for axis, s in ((0, K[0, 0] / p[0, 0]), (1, K[1, 1] / p[1, 1])):
                t[axis] = t[axis] * s + (K[axis, 2] - p[axis, 2] * s) * t[2]
            p[:, :3] = K
            p[:, 3] = t
            line = "P_rect_02: " + " ".join(f"{v:e}" for v in p.ravel())
        lines.append(line)
    return "\n".join(lines) + "\n"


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


def _along_polyline(pts: np.ndarray, s: np.ndarray, q: np.ndarray, right_offset_m: float):
    """Points at arc lengths `q` of polyline `pts` (arc lengths `s`), moved `right_offset_m` to the
    right of the direction of travel; returns ((F, 2) E/N metres, (F,) heading rad)."""

    def interp(x):
        return np.stack([np.interp(x, s, pts[:, 0]), np.interp(x, s, pts[:, 1])], 1)

    d = interp(q + 0.5) - interp(q - 0.5)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    right = np.stack([d[:, 1], -d[:, 0]], 1)
    return interp(q) + right_offset_m * right, np.arctan2(d[:, 1], d[:, 0])


# ----------------------------------------------------------------------------------------------
# Dataset writer


def oxts_line(
    lat: float,
    lon: float,
    yaw: float,
    speed: float,
    yaw_rate: float,
    a_f: float,
    a_l: float,
    alt: float = 115.0,
) -> str:
    """One KITTI oxts line (30 fields): lat lon alt roll pitch yaw vn ve vf vl vu ax ay az af al au
    wx wy wz wf wl wu pos_accuracy vel_accuracy navstat numsats posmode velmode orimode."""
    g = 9.81
    vn, ve = speed * math.sin(yaw), speed * math.cos(yaw)
    vals = [
        lat,
        lon,
        alt,
        0.0,
        0.0,
        yaw,
        vn,
        ve,
        speed,
        0.0,
        0.0,
        a_f,
        a_l,
        g,
        a_f,
        a_l,
        g,
        0.0,
        0.0,
        yaw_rate,
        0.0,
        0.0,
        yaw_rate,
        0.05,
        0.02,
    ]
    return " ".join(repr(float(v)) for v in vals) + " 4 10 4 4 0\n"


def _timestamp(day: str, seconds: float) -> str:
    y, m, d = day.split("_")
    hh = 12 + int(seconds // 3600)
    mm = int(seconds % 3600 // 60)
    ss = seconds % 60
    return f"{y}-{m}-{d} {hh:02d}:{mm:02d}:{ss:012.9f}"


_WORKER_WORLDS: dict[str, SyntheticWorld] = {}
_OUTPUTS = (
    "raw_data",
    "satmap",
    "orthophoto",
    "train_files.txt",
    "test1_files.txt",
    "test2_files.txt",
    "synthetic_world.json",
)


def _render_frame(job):
    day, seed, gps, yaw, K, hw, sat_side, objects, photometric = job
    w = _WORKER_WORLDS[day]
    pose = camera_pose_from_gps(gps, yaw)
    grd = w.render_ground(pose, K, hw, objects=objects, photometric=photometric, seed=seed)
    sat = w.render_satellite(gps, sat_side, objects=objects, photometric=photometric)
    return grd, sat


def _imwrite(path: Path, rgb: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)):
        raise OSError(f"cannot write {path}")


def write_dataset(
    out_dir: str | os.PathLike,
    frames: int = 300,
    seed: int = 0,
    frames_per_drive: int = 20,
    town: TownConfig = DEFAULT_TOWN,
    ground_scale: float = 1.0,
    split_fractions: tuple[float, float, float] = (0.7, 0.15, 0.15),
    workers: int = 1,
    orthophotos: bool = False,
    progress: bool = False,
    objects: bool = True,
    photometric: bool = True,
    overwrite: bool = False,
) -> dict:
    """Write a KITTI-layout synthetic dataset (see the module docstring). Returns a summary dict.

    Town A (seed-derived) holds train and test1 (disjoint drives), town B (another seed) test2.
    ground_scale != 1 renders resized ground images; the calibration written then has P_rect_02 and
    S_rect_02 rewritten to match (`calibration_text`), every other line real.
    objects=False / photometric=False write the flat world / no domain gap (for geometry checks).
    An existing dataset in `out_dir` is refused unless overwrite=True, which first deletes the
    generator's outputs there (raw_data/, satmap/, orthophoto/, the lists, the json).
    """
    if frames < 3:
        raise ValueError(f"frames={frames}: need at least 3 (train, test1, test2)")
    if frames_per_drive < 1:
        raise ValueError(f"frames_per_drive={frames_per_drive} must be >= 1")
    out = Path(out_dir)
    outputs = [out / n for n in _OUTPUTS]
    present = [p for p in outputs if p.exists()]
    if present and not overwrite:
        raise FileExistsError(
            f"{out} already holds a dataset ({present[0].name}); pass overwrite=True (--overwrite)"
        )
    for p in present:
        shutil.rmtree(p) if p.is_dir() else p.unlink()
    t_start = time.time()
    n2 = max(int(round(frames * split_fractions[2])), 1)
    n1 = max(int(round(frames * split_fractions[1])), 1)
    n0 = frames - n1 - n2
    if n0 < 1:
        raise ValueError(f"frames={frames} leaves no training frame")
    seq = np.random.SeedSequence([int(seed), 1])
    town_seeds = [int(s) for s in seq.generate_state(2)]
    worlds = {
        DAY_SAME_AREA: SyntheticWorld(town_seeds[0], town),
        DAY_CROSS_AREA: SyntheticWorld(town_seeds[1], town),
    }
    K, hw = kitti_camera(ground_scale)
    drive_rng = np.random.default_rng(np.random.SeedSequence([int(seed), 2]))

    def chunks(n):
        return [min(frames_per_drive, n - i) for i in range(0, n, frames_per_drive)]

    plan = []  # (split, day, drive_name, Drive)
    for split, day, counts, first in (
        ("train", DAY_SAME_AREA, chunks(n0), 1),
        ("test1", DAY_SAME_AREA, chunks(n1), 1 + len(chunks(n0))),
        ("test2", DAY_CROSS_AREA, chunks(n2), 1),
    ):
        for k, cnt in enumerate(counts):
            name = f"{day}_drive_{first + k:04d}_sync"
            plan.append((split, day, name, worlds[day].sample_drive(drive_rng, cnt)))

    for day, w in worlds.items():
        d = out / "raw_data" / day
        d.mkdir(parents=True, exist_ok=True)
        (d / "calib_cam_to_cam.txt").write_text(calibration_text(ground_scale))
        if orthophotos:
            img, g = w.orthophoto(objects, photometric)
            od = out / "orthophoto"
            _imwrite(od / f"{day}.png", img)
            write_world_file(od / f"{day}.pgw", g)

    jobs, meta = [], []
    frame_seed = 0
    for split, day, name, drv in plan:
        w = worlds[day]
        lat, lon = w.en_to_latlon(drv.gps_en_m[:, 0], drv.gps_en_m[:, 1])
        ddir = out / "raw_data" / day / name
        stamps = [_timestamp(day, i * FRAME_DT_S) for i in range(len(drv.yaw_rad))]
        for sub in ("oxts", "image_02"):
            (ddir / sub / "data").mkdir(parents=True, exist_ok=True)
            (ddir / sub / "timestamps.txt").write_text("\n".join(stamps) + "\n")
        for i in range(len(drv.yaw_rad)):
            fname = f"{i:010d}"
            (ddir / "oxts" / "data" / f"{fname}.txt").write_text(
                oxts_line(
                    lat[i],
                    lon[i],
                    drv.yaw_rad[i],
                    drv.speed_mps[i],
                    drv.yaw_rate_radps[i],
                    drv.accel_fwd_mps2[i],
                    drv.accel_left_mps2[i],
                )
            )
            jobs.append(
                (
                    day,
                    frame_seed,
                    drv.gps_en_m[i],
                    float(drv.yaw_rad[i]),
                    K,
                    hw,
                    KITTI_SAT_SIDE_PX,
                    objects,
                    photometric,
                )
            )
            meta.append((split, f"{day}/{name}/{fname}.png"))
            frame_seed += 1

    _WORKER_WORLDS.clear()
    _WORKER_WORLDS.update(worlds)
    for w in worlds.values():  # build the cached rasters before forking
        w.satellite_raster(objects, photometric)
    if workers > 1:
        import multiprocessing as mp

        with mp.get_context("fork").Pool(workers) as pool:
            results = pool.imap(_render_frame, jobs, chunksize=4)
            _write_frames(out, results, meta, progress)
    else:
        _write_frames(out, map(_render_frame, jobs), meta, progress)
    _WORKER_WORLDS.clear()

    off_rng = np.random.default_rng(np.random.SeedSequence([int(seed), 3]))
    lists = {s: [p for sp, p in meta if sp == s] for s in ("train", "test1", "test2")}
    offsets = off_rng.uniform(-1, 1, (max(len(lists["test1"]), len(lists["test2"])), 3))
    (out / "train_files.txt").write_text("".join(p + "\n" for p in lists["train"]))
    for s in ("test1", "test2"):
        (out / f"{s}_files.txt").write_text(
            "".join(
                f"{p} {o[0]:.8f} {o[1]:.8f} {o[2]:.8f}\n"
                for p, o in zip(lists[s], offsets, strict=False)
            )
        )
    summary = {
        "generator": "hiacc_jax.data.synthetic",
        "seed": int(seed),
        "frames": {s: len(v) for s, v in lists.items()},
        "frames_per_drive": frames_per_drive,
        "objects": bool(objects),
        "photometric": bool(photometric),
        "ground_hw": list(hw),
        "K": np.asarray(K).tolist(),
        "towns": {
            day: {
                "seed": w.seed,
                "origin_latlon_deg": w.origin_latlon,
                "config": asdict(w.config),
                "latlon_mapping": LATLON_MAPPING,
            }
            for day, w in worlds.items()
        },
        "seconds": round(time.time() - t_start, 1),
    }
    (out / "synthetic_world.json").write_text(json.dumps(summary, indent=1))
    return summary


def _write_frames(out: Path, results, meta, progress: bool) -> None:
    it = zip(results, meta, strict=True)
    if progress:
        from tqdm import tqdm

        it = tqdm(it, total=len(meta), desc="frames", unit="frame")
    for (grd, sat), (_split, rel) in it:
        day, drive, name = rel.split("/")
        _imwrite(out / "raw_data" / day / drive / "image_02" / "data" / name, grd)
        _imwrite(out / "satmap" / day / drive / name, sat)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m hiacc_jax.data.synthetic", description=__doc__.split("\n")[0]
    )
    ap.add_argument("out", help="output root (KITTI layout is written under it)")
    ap.add_argument("--frames", type=int, default=300, help="total frames over train/test1/test2")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--frames-per-drive", type=int, default=20)
    ap.add_argument(
        "--town-side", type=float, default=TownConfig.side_m, help="built square side (m)"
    )
    ap.add_argument(
        "--ground-scale", type=float, default=1.0, help="ground image scale vs 1224x370"
    )
    ap.add_argument("--workers", type=int, default=1, help="rendering processes")
    ap.add_argument(
        "--orthophotos", action="store_true", help="also write orthophoto/<day>.png + .pgw"
    )
    ap.add_argument(
        "--no-objects", action="store_true", help="flat world: nothing above the ground"
    )
    ap.add_argument("--no-photometric", action="store_true", help="no domain gap (raw albedo)")
    ap.add_argument("--overwrite", action="store_true", help="replace a dataset already in OUT")
    ap.add_argument("--quiet", action="store_true")
    args = ap.parse_args(argv)
    summary = write_dataset(
        args.out,
        frames=args.frames,
        seed=args.seed,
        frames_per_drive=args.frames_per_drive,
        town=TownConfig(side_m=args.town_side),
        ground_scale=args.ground_scale,
        workers=args.workers,
        orthophotos=args.orthophotos,
        progress=not args.quiet,
        objects=not args.no_objects,
        photometric=not args.no_photometric,
        overwrite=args.overwrite,
    )
    print(json.dumps({k: summary[k] for k in ("frames", "ground_hw", "seconds")}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
