"""Ford multi-AV evaluation and training glue around :mod:`hiacc_jax.evaluate` and
:mod:`hiacc_jax.train`.

Every Ford sample goes through :class:`~hiacc_jax.data.ford.FordMultiAV` (the tile aligned with
the body heading, KITTI-convention labels) and :class:`~hiacc_jax.data.ford_rectify.
FordLevelCamera` (the ground image rectified to a virtual level camera at the real camera's
centre, the labels made the camera's), so the unchanged level-camera model serves Ford as it
serves KITTI. The model's ``sat_extent_m`` must be the reader's tile side in metres (512 px at
0.22 m/px = 112.64 m for the paper's Ford pipeline) and ``lm.camera_height_m`` is the camera
height above the road the rectified view is interpreted with (not known from the calibration;
the reference assumes 1.65 m).

Splits: one per log, named ``<date>-V2-Log<N>`` (the log path with ``/`` replaced, so that it is
a file-name tag too). Training uses the paper's frame ranges of its training logs (or every line);
the validation split is the last ``val_fraction`` of each training log's selected frames, after a
gap of ``val_gap_frames`` frames (neighbouring frames are near-duplicates), with fixed seeded
offsets. The paper trains one model per (train log i, test log i) pair.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hiacc_jax import evaluate as ev
from hiacc_jax.config import ModelConfig, to_dict
from hiacc_jax.data import ford as F
from hiacc_jax.data.ford_rectify import FordLevelCamera

#: Side of the paper's Ford satellite input in metres (512 px at 0.22 m/px).
FORD_SAT_EXTENT_M = F.FORD_SAT_SIDE_PX * F.FORD_SAT_METERS_PER_PIXEL
FRAME_CHOICES = ("paper", "all")


@dataclass(frozen=True)
class FordConfig:
    """Which Ford logs and frames, and how they are read.

    Attributes:
      train_logs: training logs (``<date>/V2/Log<N>``), concatenated.
      test_logs: evaluated logs, one table row pair each.
      camera: the camera (``hiacc_jax.data.ford.FORD_CAMERAS``; the paper: ``"FL"``).
      train_frames: ``"paper"`` (the paper's frame ranges of each training log) or ``"all"``.
      test_frames: ``"all"`` (every line of the test file, as the reference) or ``"paper"`` (the
        paper's listed test ranges, which the reference leaves commented out).
      max_train_samples, max_test_samples: keep an evenly strided subset of at most this many
        frames per log (0 = all); for quick runs.
      val_gap_frames: frames dropped between the training and the validation part of a log.
      reader_sat_side_px: the reader's satellite side (resized to ``data.sat_side_px`` for the
        network with an area filter, the metric extent kept).
    """

    train_logs: tuple[str, ...] = (F.FORD_TRAIN_LOGS[0][0],)
    test_logs: tuple[str, ...] = (F.FORD_TEST_LOGS[0][0],)
    camera: str = "FL"
    train_frames: str = "paper"
    test_frames: str = "all"
    max_train_samples: int = 0
    max_test_samples: int = 0
    val_gap_frames: int = 50
    reader_sat_side_px: int = F.FORD_SAT_SIDE_PX

    def __post_init__(self):
        for name in ("train_logs", "test_logs"):
            logs = getattr(self, name)
            if isinstance(logs, str) or not all(isinstance(x, str) and x for x in logs):
                raise ValueError(f"FordConfig.{name} must be a list of log paths, got {logs!r}")
        if self.camera not in F.FORD_CAMERAS:
            raise ValueError(f"FordConfig.camera={self.camera!r} not in {sorted(F.FORD_CAMERAS)}")
        for name in ("train_frames", "test_frames"):
            if getattr(self, name) not in FRAME_CHOICES:
                raise ValueError(
                    f"FordConfig.{name}={getattr(self, name)!r} not in {FRAME_CHOICES}"
                )
        for name in ("max_train_samples", "max_test_samples", "val_gap_frames"):
            if int(getattr(self, name)) < 0:
                raise ValueError(f"FordConfig.{name} must be >= 0, got {getattr(self, name)}")
        if self.reader_sat_side_px < 8:
            raise ValueError(
                f"FordConfig.reader_sat_side_px must be >= 8, got {self.reader_sat_side_px}"
            )


def split_name(log: str) -> str:
    """``2017-08-04/V2/Log1`` -> ``2017-08-04-V2-Log1`` (table row and file-name tag)."""
    return log.replace("\\", "/").strip("/").replace("/", "-")


def _strided(idx: np.ndarray, max_samples: int) -> np.ndarray:
    if not max_samples or len(idx) <= max_samples:
        return idx
    return idx[np.unique(np.linspace(0, len(idx) - 1, max_samples).round().astype(np.int64))]


def _reader(root, log, split, model_config: ModelConfig, data, ford: FordConfig, **kw):
    lm = model_config.lm
    return F.FordMultiAV(
        root,
        log,
        split,
        camera=ford.camera,
        grd_hw=tuple(data.grd_hw),
        sat_side_px=ford.reader_sat_side_px,
        meters_per_pixel=model_config.sat_extent_m / ford.reader_sat_side_px,
        shift_range_lat_m=lm.shift_range_lat_m,
        shift_range_lon_m=lm.shift_range_lon_m,
        rotation_range_deg=lm.rotation_range_deg,
        preset=data.preset,
        **kw,
    )


def _level(reader, model_config: ModelConfig, data) -> ev.ModelInputs:
    return ev.ModelInputs(
        FordLevelCamera(reader, camera_height_m=model_config.lm.camera_height_m),
        data.sat_side_px,
    )


def ford_test_splits(
    root: str | os.PathLike, model_config: ModelConfig, data, ford: FordConfig
) -> dict[str, ev.ModelInputs]:
    """``{split_name(log): ModelInputs}`` over ``ford.test_logs`` (test files, fixed offsets)."""
    out = {}
    for log in ford.test_logs:
        reader = _reader(root, log, "test", model_config, data, ford, frame_indices="all")
        if ford.test_frames == "paper":
            idx = F.paper_frame_indices(log, "test")
        else:
            idx = reader.frame_indices
        idx = _strided(np.asarray(idx), ford.max_test_samples)
        if not np.array_equal(idx, reader.frame_indices):
            reader = _reader(root, log, "test", model_config, data, ford, frame_indices=idx)
        reader.check_files()
        out[split_name(log)] = _level(reader, model_config, data)
    return out


class ConcatInputs:
    """Several datasets one after the other (``describe`` / ``item`` of the right one)."""

    def __init__(self, parts: Sequence):
        if not parts:
            raise ValueError("no datasets to concatenate")
        self.parts = list(parts)
        self.offsets = np.cumsum([0] + [len(p) for p in self.parts])

    def __len__(self) -> int:
        return int(self.offsets[-1])

    def _locate(self, index: int):
        if not 0 <= int(index) < len(self):
            raise IndexError(f"index {index!r} out of range for {len(self)} items")
        k = int(np.searchsorted(self.offsets, int(index), side="right")) - 1
        return self.parts[k], int(index) - int(self.offsets[k])

    def describe(self, index: int) -> str:
        part, i = self._locate(index)
        return part.describe(i)

    def item(self, index: int, *, epoch: int = 0) -> dict:
        part, i = self._locate(index)
        return part.item(i, epoch=epoch)


def carve_validation_frames(
    frames: np.ndarray, fraction: float, gap: int, what: str
) -> tuple[np.ndarray, np.ndarray]:
    """(train, val) frame indices: the last ``ceil(fraction·n)`` frames for validation, the
    ``gap`` frames before them dropped. Too few frames for both is an error naming ``what``."""
    frames = np.asarray(frames, np.int64)
    n = len(frames)
    n_val = max(int(math.ceil(fraction * n)), 1)
    n_train = n - n_val - gap
    if n_train < 1:
        raise ValueError(
            f"{what}: {n} frames cannot give a validation part of {n_val} after a gap of {gap} "
            "frames and keep training frames; lower ford.val_gap_frames or train.val_fraction"
        )
    return frames[:n_train], frames[n - n_val :]


#: Seed offset of the validation offsets (never equal to a training epoch's draws).
_VAL_SEED_OFFSET = 7919


def ford_training_datasets(
    root: str | os.PathLike,
    model_config: ModelConfig,
    data,
    ford: FordConfig,
    cfg,
    split_dir: str | os.PathLike | None = None,
) -> tuple[ConcatInputs, ConcatInputs]:
    """(train, validation) inputs over ``ford.train_logs``; writes ``<split_dir>/train.txt`` and
    ``val.txt`` (``<log> <line index>`` per frame) when ``split_dir`` is given."""
    trains, vals, lines = [], [], {"train": [], "val": []}
    for log in ford.train_logs:
        full = _reader(root, log, "train", model_config, data, ford, frame_indices="all")
        if ford.train_frames == "paper":
            idx = F.paper_frame_indices(log, "train")
            bad = idx[idx >= len(full.frame_indices)]
            if bad.size:
                raise ValueError(
                    f"{full.pose_file} has {len(full.frame_indices)} lines but the paper's "
                    f"training frames of {log} reach line {int(bad.max())}; set "
                    "ford.train_frames=all to use every line"
                )
        else:
            idx = full.frame_indices
        idx = _strided(np.asarray(idx), ford.max_train_samples)
        tr_idx, val_idx = carve_validation_frames(
            idx, cfg.val_fraction, ford.val_gap_frames, full.pose_file
        )
        if cfg.val_max_samples:
            val_idx = val_idx[: cfg.val_max_samples]
        tr_reader = _reader(
            root, log, "train", model_config, data, ford, frame_indices=tr_idx, seed=cfg.seed
        )
        val_reader = _reader(
            root,
            log,
            "train",
            model_config,
            data,
            ford,
            frame_indices=val_idx,
            seed=cfg.seed + _VAL_SEED_OFFSET,
        )
        for r in (tr_reader, val_reader):
            r.check_files()
        trains.append(_level(tr_reader, model_config, data))
        # Validation always reads epoch 0 (ev.predict), so its offsets are fixed.
        vals.append(_level(val_reader, model_config, data))
        lines["train"] += [f"{log} {int(i)}\n" for i in tr_idx]
        lines["val"] += [f"{log} {int(i)}\n" for i in val_idx]
    if split_dir is not None:
        for name, text in lines.items():
            ev.atomic_write_text(Path(split_dir) / f"{name}.txt", "".join(text))
    return ConcatInputs(trains), ConcatInputs(vals)




def train_ford(model_config: ModelConfig, data, ford: FordConfig, cfg, run_dir, **kwargs):
    """:func:`hiacc_jax.train.train` on the Ford logs of ``ford`` (``data.root`` the Ford root).

    ``kwargs`` go to ``train.train`` (``resume``, ``mesh``, ``progress``, ``extra_record``, ...);
    ``extra_record`` gains the ``ford`` section. A resumed run must have the same ``ford``
    section (up to ``max_test_samples`` and ``test_logs``, which do not change training)."""
    from hiacc_jax import train as tr

    root = Path(data.root)
    if not root.is_dir():
        raise FileNotFoundError(f"Ford data root {root} is not a directory")
    ford_record = to_dict(ford)
    old = tr.read_run_config(Path(run_dir))
    if old is not None and isinstance(old.get("ford"), dict):
        keep = ("test_logs", "max_test_samples")
        a = {k: v for k, v in old["ford"].items() if k not in keep}
        b = {k: v for k, v in ford_record.items() if k not in keep}
        if a != b:
            diff = [
                f"ford.{k}: {a.get(k)!r} (run) vs {b.get(k)!r} (now)"
                for k in sorted(set(a) | set(b))
                if a.get(k) != b.get(k)
            ]
            raise ValueError(
                f"run directory {run_dir} holds a run with a different Ford config "
                f"({'; '.join(diff)}); choose another --run-dir"
            )
    extra = dict(kwargs.pop("extra_record", None) or {})
    extra["ford"] = ford_record

    def ford_datasets(model_config, data, cfg, split_dir):
        return ford_training_datasets(str(root), model_config, data, ford, cfg, split_dir)

    return tr.train(
        model_config, data, cfg, run_dir, extra_record=extra, datasets=ford_datasets, **kwargs
    )


__all__ = [
    "FORD_SAT_EXTENT_M",
    "ConcatInputs",
    "FordConfig",
    "carve_validation_frames",
    "ford_test_splits",
    "ford_training_datasets",
    "split_name",
    "train_ford",
]
