"""The data a training run sees: the validation splits carved from the training data, the
training inputs and the order of an epoch's batches (KITTI lists and Ford logs).

Validation never comes from a test split (the reference selects on test1, spec §14.13):

* KITTI: whole drives of the training list are held out (:func:`carve_validation`), their frames
  with fixed seeded offsets in the test-list format; the lists are written to the run directory.
* Ford: the last ``val_fraction`` of each training log's selected frames, after a gap of
  ``ford.val_gap_frames`` frames (neighbouring frames are near-duplicates), with fixed seeded
  offsets (:func:`ford_training_datasets`); the paper's frame ranges of the training logs or
  every line (``ford.train_frames``).

The order of an epoch is a function of ``(seed, epoch)`` (:func:`epoch_batches`), so a resumed
run sees exactly the batches of an uninterrupted one.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from hiacc_jax.config import DataConfig, ModelConfig, TrainConfig
from hiacc_jax.data import ford as F
from hiacc_jax.data.kitti import KittiCrossView
from hiacc_jax.data.kitti_layout import read_split_file
from hiacc_jax.data.loader import BatchLoader
from hiacc_jax.eval.ford import FordConfig, ford_reader, level_inputs, strided_frames
from hiacc_jax.eval.prediction import ModelInputs, reader_ranges
from hiacc_jax.io import atomic_write_text

# ----------------------------------------------------------------------------------------------
# KITTI


def carve_validation(
    train_list: str | os.PathLike, out_dir: str | os.PathLike, *, fraction: float, seed: int
) -> tuple[Path, Path]:
    """Hold out whole drives of the training list for validation (deterministic in ``seed``).

    Writes ``<out_dir>/train.txt`` (the remaining paths) and ``<out_dir>/val.txt`` (the held-out
    paths with fixed offsets U(−1, 1), seeded, in the test-list format) and returns both paths.
    Frames of one drive are near-duplicates, so the split is by drive: ``ceil(fraction · drives)``
    drives (at least one) are held out. Fewer than two drives is an error.
    """
    entries = read_split_file(train_list, with_offsets=False)
    drives = sorted({e.rel_path.split("/")[1] for e in entries})
    if len(drives) < 2:
        raise ValueError(
            f"{train_list}: {len(drives)} drive(s); a validation split needs at least two drives "
            "(whole drives are held out so that validation frames are not neighbours of training "
            "frames)"
        )
    n_val = min(max(int(math.ceil(fraction * len(drives))), 1), len(drives) - 1)
    rng = np.random.default_rng([int(seed), 20220614])
    val_drives = {drives[i] for i in rng.permutation(len(drives))[:n_val]}
    train_lines, val_paths = [], []
    for e in entries:
        (val_paths if e.rel_path.split("/")[1] in val_drives else train_lines).append(e.rel_path)
    offsets = rng.uniform(-1.0, 1.0, (len(val_paths), 3))
    out = Path(out_dir)
    train_txt, val_txt = out / "train.txt", out / "val.txt"
    atomic_write_text(train_txt, "".join(p + "\n" for p in train_lines))
    atomic_write_text(
        val_txt,
        "".join(
            f"{p} {o[0]:.8f} {o[1]:.8f} {o[2]:.8f}\n"
            for p, o in zip(val_paths, offsets, strict=True)
        ),
    )
    return train_txt, val_txt


def training_datasets(
    model_config: ModelConfig, data: DataConfig, cfg: TrainConfig, split_dir: str | os.PathLike
) -> tuple[ModelInputs, ModelInputs]:
    """(train, validation) :class:`~hiacc_jax.eval.prediction.ModelInputs` over the carved lists."""
    root = Path(data.root)
    if not root.is_dir():
        raise FileNotFoundError(f"data root {root} is not a directory")
    train_txt, val_txt = carve_validation(
        root / data.train_list, split_dir, fraction=cfg.val_fraction, seed=cfg.seed
    )
    common = dict(
        grd_hw=tuple(data.grd_hw),
        **reader_ranges(model_config.lm),
        preset=data.preset,
    )
    train_ds = KittiCrossView(root, train_txt, split="train", seed=cfg.seed, **common)
    val_ds = KittiCrossView(root, val_txt, split="test", **common)
    if cfg.val_max_samples:
        val_ds.entries = val_ds.entries[: cfg.val_max_samples]
    return ModelInputs(train_ds, data.sat_side_px), ModelInputs(val_ds, data.sat_side_px)


class _Remaining:
    """The items of one epoch from batch position ``start`` on, in the epoch's order."""

    def __init__(self, dataset, indices: np.ndarray):
        self.dataset = dataset
        self.indices = indices

    def __len__(self):
        return len(self.indices)

    def describe(self, i):
        return self.dataset.describe(int(self.indices[i]))

    def item(self, i, *, epoch=0):
        return self.dataset.item(int(self.indices[i]), epoch=epoch)


def epoch_batches(
    dataset, cfg: TrainConfig, epoch: int, start_batch: int = 0, num_workers: int = 2
):
    """Batches ``start_batch..`` of ``epoch`` (order ``default_rng([seed, epoch])``, drop-last)."""
    order_loader = BatchLoader(
        dataset, cfg.batch_size, shuffle=True, seed=cfg.seed, drop_last=True, num_workers=0
    )
    batches = order_loader.batch_indices(epoch)[start_batch:]
    flat = np.concatenate(batches) if batches else np.zeros(0, np.int64)
    rest = _Remaining(dataset, flat)
    loader = BatchLoader(
        rest,
        cfg.batch_size,
        shuffle=False,
        drop_last=True,
        num_workers=num_workers,
        item_fn=lambda i, _e: rest.item(i, epoch=epoch),
    )
    return loader.epoch(epoch)


# ----------------------------------------------------------------------------------------------
# Ford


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
        full = ford_reader(root, log, "train", model_config, data, ford, frame_indices="all")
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
        idx = strided_frames(np.asarray(idx), ford.max_train_samples)
        tr_idx, val_idx = carve_validation_frames(
            idx, cfg.val_fraction, ford.val_gap_frames, full.pose_file
        )
        if cfg.val_max_samples:
            val_idx = val_idx[: cfg.val_max_samples]
        tr_reader = ford_reader(
            root, log, "train", model_config, data, ford, frame_indices=tr_idx, seed=cfg.seed
        )
        val_reader = ford_reader(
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
        trains.append(level_inputs(tr_reader, model_config, data))
        # Validation always reads epoch 0 (eval.prediction.predict), so its offsets are fixed.
        vals.append(level_inputs(val_reader, model_config, data))
        lines["train"] += [f"{log} {int(i)}\n" for i in tr_idx]
        lines["val"] += [f"{log} {int(i)}\n" for i in val_idx]
    if split_dir is not None:
        for name, text in lines.items():
            atomic_write_text(Path(split_dir) / f"{name}.txt", "".join(text))
    return ConcatInputs(trains), ConcatInputs(vals)


__all__ = [
    "ConcatInputs",
    "carve_validation",
    "carve_validation_frames",
    "epoch_batches",
    "ford_training_datasets",
    "training_datasets",
]
