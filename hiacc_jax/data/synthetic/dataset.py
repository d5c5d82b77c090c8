"""The synthetic dataset writer: two towns as a KITTI cross-view layout on disk.

Layout (`write_dataset`; CLI ``python -m hiacc_jax.data.synthetic OUT --frames N --seed S``):
``raw_data/<day>/calib_cam_to_cam.txt`` (the real file; `calibration_text` for resized sets),
``raw_data/<day>/<day>_drive_NNNN_sync/{image_02,oxts}/data/NNNNNNNNNN.{png,txt}``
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
"""

from __future__ import annotations

import json
import math
import os
import shutil
import time
from dataclasses import asdict
from pathlib import Path

import cv2
import numpy as np

from hiacc_jax.constants import KITTI_SAT_SIDE_PX
from hiacc_jax.data.satellite_tiles import write_world_file
from hiacc_jax.data.synthetic.calib import calibration_text, kitti_camera
from hiacc_jax.data.synthetic.town import TownConfig
from hiacc_jax.data.synthetic.world import (
    DEFAULT_TOWN,
    FRAME_DT_S,
    LATLON_MAPPING,
    OdometryNoise,
    SyntheticWorld,
    apply_odometry_noise,
    camera_pose_from_gps,
)

#: Day folders of the two towns (train + test1 town, test2 town).
DAY_SAME_AREA = "2000_01_01"
DAY_CROSS_AREA = "2000_01_02"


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
    long_test_drives: bool = False,
    odometry_noise: OdometryNoise | None = None,
) -> dict:
    """Write a KITTI-layout synthetic dataset (see the module docstring). Returns a summary dict.

    Town A (seed-derived) holds train and test1 (disjoint drives), town B (another seed) test2.
    ground_scale != 1 renders resized ground images; the calibration written then has P_rect_02 and
    S_rect_02 rewritten to match (`calibration_text`), every other line real.
    objects=False / photometric=False write the flat world / no domain gap (for geometry checks).
    An existing dataset in `out_dir` is refused unless overwrite=True, which first deletes the
    generator's outputs there (raw_data/, satmap/, orthophoto/, the lists, the json).
    long_test_drives=True: the test1/test2 drives (``frames_per_drive`` frames each, e.g. 300)
    are routed through the road network with turns and a stop (`SyntheticWorld.sample_long_drive`);
    the training drives stay as they are. odometry_noise: errors written into the oxts speed and
    yaw-rate fields of every drive (`OdometryNoise`; GPS fix and yaw exact), seeded per drive.
    Both off (the default) leave every file as before.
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
            if long_test_drives and split != "train":
                drv = worlds[day].sample_long_drive(drive_rng, cnt)
            else:
                drv = worlds[day].sample_drive(drive_rng, cnt)
            plan.append((split, day, name, drv))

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
        speed, yaw_rate = drv.speed_mps, drv.yaw_rate_radps
        if odometry_noise is not None:
            odo_rng = np.random.default_rng(np.random.SeedSequence([int(seed), 4, len(jobs)]))
            speed, yaw_rate = apply_odometry_noise(speed, yaw_rate, odometry_noise, odo_rng)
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
                    speed[i],
                    yaw_rate[i],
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
    if long_test_drives:
        summary["long_test_drives"] = True
    if odometry_noise is not None:
        summary["odometry_noise"] = asdict(odometry_noise)
    (out / "synthetic_world.json").write_text(json.dumps(summary, indent=1))
    return summary


def _write_frames(out: Path, results, meta, progress: bool) -> None:
    it = zip(results, meta, strict=True)
    bar = None
    if progress:
        from hiacc_jax.progress import progress_bar

        bar = progress_bar(len(meta), "frames", "frame")
    try:
        for (grd, sat), (_split, rel) in it:
            day, drive, name = rel.split("/")
            _imwrite(out / "raw_data" / day / drive / "image_02" / "data" / name, grd)
            _imwrite(out / "satmap" / day / drive / name, sat)
            if bar is not None:
                bar.update(1)
    finally:
        if bar is not None:
            bar.close()
