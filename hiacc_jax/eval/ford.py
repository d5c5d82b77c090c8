"""Ford multi-AV inputs: the config of logs and frames, the readers, the test splits.

Every Ford sample goes through :class:`~hiacc_jax.data.ford.FordMultiAV` (the tile aligned with
the body heading, KITTI-convention labels) and :class:`~hiacc_jax.data.ford_rectify.
FordLevelCamera` (the ground image rectified to a virtual level camera at the real camera's
centre, the labels made the camera's), so the unchanged level-camera model serves Ford as it
serves KITTI. The model's ``sat_extent_m`` must be the reader's tile side in metres (512 px at
0.22 m/px = 112.64 m for the paper's Ford pipeline) and ``lm.camera_height_m`` is the camera
height above the road the rectified view is interpreted with (not known from the calibration;
the reference assumes 1.65 m).

Splits: one per log, named ``<date>-V2-Log<N>`` (the log path with ``/`` replaced, so that it is
a file-name tag too). The training side (the paper's frame ranges of the training logs, the
validation part carved from their end) is :func:`hiacc_jax.train_data.ford_training_datasets`,
and :func:`hiacc_jax.train.train_ford` trains on it. The paper trains one model per
(train log i, test log i) pair.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

from hiacc_jax.config import ModelConfig, check_numeric_fields
from hiacc_jax.data import ford as F
from hiacc_jax.data.ford_rectify import FordLevelCamera
from hiacc_jax.eval.prediction import ModelInputs, reader_ranges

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
        check_numeric_fields(
            self,
            {
                "max_train_samples": "[0, inf)",
                "max_test_samples": "[0, inf)",
                "val_gap_frames": "[0, inf)",
                "reader_sat_side_px": "[8, inf)",
            },
        )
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


def strided_frames(idx: np.ndarray, max_samples: int) -> np.ndarray:
    if not max_samples or len(idx) <= max_samples:
        return idx
    return idx[np.unique(np.linspace(0, len(idx) - 1, max_samples).round().astype(np.int64))]


def ford_reader(root, log, split, model_config: ModelConfig, data, ford: FordConfig, **kw):
    """The Ford reader of one log at the model's tile extent and search ranges (``kw``: frame
    indices, seed)."""
    return F.FordMultiAV(
        root,
        log,
        split,
        camera=ford.camera,
        grd_hw=tuple(data.grd_hw),
        sat_side_px=ford.reader_sat_side_px,
        meters_per_pixel=model_config.sat_extent_m / ford.reader_sat_side_px,
        **reader_ranges(model_config.lm),
        preset=data.preset,
        **kw,
    )


def level_inputs(reader, model_config: ModelConfig, data) -> ModelInputs:
    """``reader`` rectified to the level camera, as model inputs."""
    return ModelInputs(
        FordLevelCamera(reader, camera_height_m=model_config.lm.camera_height_m),
        data.sat_side_px,
    )


def ford_test_splits(
    root: str | os.PathLike, model_config: ModelConfig, data, ford: FordConfig
) -> dict[str, ModelInputs]:
    """``{split_name(log): ModelInputs}`` over ``ford.test_logs`` (test files, fixed offsets)."""
    out = {}
    for log in ford.test_logs:
        reader = ford_reader(root, log, "test", model_config, data, ford, frame_indices="all")
        if ford.test_frames == "paper":
            idx = F.paper_frame_indices(log, "test")
        else:
            idx = reader.frame_indices
        idx = strided_frames(np.asarray(idx), ford.max_test_samples)
        if not np.array_equal(idx, reader.frame_indices):
            reader = ford_reader(root, log, "test", model_config, data, ford, frame_indices=idx)
        reader.check_files()
        out[split_name(log)] = level_inputs(reader, model_config, data)
    return out


__all__ = [
    "FORD_SAT_EXTENT_M",
    "FRAME_CHOICES",
    "FordConfig",
    "ford_reader",
    "ford_test_splits",
    "level_inputs",
    "split_name",
    "strided_frames",
]
