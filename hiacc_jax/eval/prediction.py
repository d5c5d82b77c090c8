"""Prediction over a dataset: reader items -> model inputs -> jitted forward -> per-sample poses.

1. :class:`ModelInputs` turns reader items (``KittiCrossView``: ``sat`` (512, 512, 3), ``grd``,
   ``K``, ``pose``, ``path``) into model inputs at the configured satellite side (the tile keeps
   its metric extent, 100.26 m for KITTI, whatever its pixel side).
2. :func:`predict` runs the jitted forward (:func:`make_forward`) batch by batch (the last batch
   padded to the batch size, the padding dropped), sharded over a device mesh when one is given,
   and collects the final pose, every LM iterate, the LM status and the labels:
   :class:`Predictions`.
3. :func:`evaluate_predictions` feeds them to :mod:`hiacc_jax.eval.metrics`.

The result files of several splits are written by :func:`hiacc_jax.eval.reports.evaluate_splits`.
Poses are normalised ``(ŝu, ŝv, θ̂)`` (spec §2.4, :data:`hiacc_jax.pose.POSE_ORDER`); ``ŝu``
longitudinal, ``ŝv`` lateral (positive to the vehicle's left), ``θ̂`` heading.
"""

from __future__ import annotations

import functools
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import cv2
import jax
import jax.numpy as jnp
import numpy as np

from hiacc_jax.config import ModelConfig
from hiacc_jax.data.loader import BatchLoader
from hiacc_jax.eval import metrics
from hiacc_jax.lm import STATUS_NAMES
from hiacc_jax.losses import pose_loss
from hiacc_jax.models.localizer import CrossViewLocalizer
from hiacc_jax.parallel import global_batch_array, shard_batch, to_host
from hiacc_jax.pose import PoseScale

# ----------------------------------------------------------------------------------------------
# Inputs


def reader_ranges(lm_cfg) -> dict:
    """The search ranges of an :class:`~hiacc_jax.config.LMConfig` as the readers' keyword
    arguments (``KittiCrossView``, ``FordMultiAV``: their labels are normalised by them)."""
    scale = PoseScale.of(lm_cfg)
    return {
        "shift_range_lon_m": scale.lon_m,
        "shift_range_lat_m": scale.lat_m,
        "rotation_range_deg": scale.heading_deg,
    }


class ModelInputs:
    """A reader's items as model inputs: the satellite tile resized to ``sat_side_px``.

    Args:
      dataset: a reader with ``__len__`` and ``item(index, epoch=)`` returning ``sat`` (A, A, 3)
        float32 [0, 1] (aligned, square), ``grd`` (H, W, 3), ``K`` (3, 3) for ``grd``, ``pose``
        (3,) normalised labels and ``path`` (str); ``KittiCrossView`` and the Ford reader do.
      sat_side_px: the satellite side fed to the network; ``None`` keeps the reader's side.
        Downscaling uses OpenCV ``INTER_AREA`` (an antialiased box filter).

    Items: ``sat (S, S, 3), grd, K, pose`` float32, ``index`` int64, ``path`` str.
    """

    def __init__(self, dataset: Any, sat_side_px: int | None = None):
        if sat_side_px is not None and not (isinstance(sat_side_px, int) and sat_side_px >= 8):
            raise ValueError(f"sat_side_px must be an int >= 8 or None, got {sat_side_px!r}")
        self.dataset = dataset
        self.sat_side_px = sat_side_px

    def __len__(self) -> int:
        return len(self.dataset)

    def describe(self, index: int) -> str:
        describe = getattr(self.dataset, "describe", None)
        return describe(index) if describe is not None else f"item {index}"

    def item(self, index: int, *, epoch: int = 0) -> dict:
        raw = self.dataset.item(index, epoch=epoch)
        sat = np.asarray(raw["sat"], np.float32)
        if sat.ndim != 3 or sat.shape[0] != sat.shape[1] or sat.shape[2] != 3:
            raise ValueError(
                f"{self.describe(index)}: satellite image has shape {sat.shape}, "
                "expected a square (A, A, 3)"
            )
        side = self.sat_side_px
        if side is not None and side != sat.shape[0]:
            interp = cv2.INTER_AREA if side < sat.shape[0] else cv2.INTER_LINEAR
            sat = cv2.resize(sat, (side, side), interpolation=interp)
        return {
            "sat": np.ascontiguousarray(sat, np.float32),
            "grd": np.asarray(raw["grd"], np.float32),
            "K": np.asarray(raw["K"], np.float32),
            "pose": np.asarray(raw["pose"], np.float32),
            "index": np.asarray(index, np.int64),
            "path": str(raw.get("path", f"item {index}")),
        }


# ----------------------------------------------------------------------------------------------
# Prediction


@dataclass
class Predictions:
    """Per-sample outputs of :func:`predict` (host numpy).

    pred_pose (N, 3), gt_pose (N, 3), init_pose (N, 3): normalised (ŝu, ŝv, θ̂);
    poses (N, S, 3): the pose after every LM step; status (N,) int32 LM status bits
    (:data:`hiacc_jax.lm.STATUS_NAMES`); cost (N, S); names: the split-list paths;
    seconds: wall time of the pass (data loading included); batches: number of batches.
    """

    pred_pose: np.ndarray
    gt_pose: np.ndarray
    init_pose: np.ndarray
    poses: np.ndarray
    status: np.ndarray
    cost: np.ndarray
    names: list[str]
    seconds: float
    batches: int

    def __len__(self) -> int:
        return self.pred_pose.shape[0]


def make_forward(model_config: ModelConfig, mesh: jax.sharding.Mesh | None = None) -> Callable:
    """Jitted ``forward(params, sat, grd, K, reset_draws) -> dict(pose, poses, status, cost)``.

    ``reset_draws`` (B, S, 2) feeds the reference reset rule (ignored by the other rules).
    With a mesh the outputs stay batch-sharded and ``params`` must be replicated.
    """
    return _cached_forward(model_config, mesh)


@functools.lru_cache(maxsize=16)
def _cached_forward(model_config: ModelConfig, mesh):
    model = CrossViewLocalizer(model_config)

    def forward(params, sat, grd, K, reset_draws):
        res = model.apply({"params": params}, sat, grd, K, reset_draws=reset_draws)
        return {"pose": res.pose, "poses": res.poses, "status": res.status, "cost": res.cost}

    return jax.jit(forward)


def reset_draws_for(rng: jax.Array, batch_size: int, model_config: ModelConfig) -> jax.Array:
    """(B, S, 2) U(−1, 1) replacement shifts for the reference reset rule (spec §14.4)."""
    return jax.random.uniform(rng, (batch_size, model_config.lm.n_steps, 2), jnp.float32, -1.0, 1.0)


def _pad_batch(batch: dict, size: int) -> tuple[dict, int]:
    n = len(batch["path"])
    if n == size:
        return batch, n
    out = {}
    for key, value in batch.items():
        if isinstance(value, list):
            out[key] = value + [value[-1]] * (size - n)
        else:
            pad = np.repeat(value[-1:], size - n, axis=0)
            out[key] = np.concatenate([value, pad], axis=0)
    return out, n


def predict(
    forward: Callable,
    params: Any,
    dataset: ModelInputs,
    model_config: ModelConfig,
    *,
    batch_size: int,
    mesh: jax.sharding.Mesh | None = None,
    seed: int = 0,
    num_workers: int = 2,
    progress: bool = False,
    desc: str = "eval",
) -> Predictions:
    """Run ``forward`` (from :func:`make_forward`) over ``dataset`` in index order.

    The last batch is padded to ``batch_size`` (so one compiled shape serves every batch) and the
    padding discarded. Reset draws (reference reset rule only) come from ``PRNGKey(seed)`` folded
    with the batch number, so a pass is reproducible.
    """
    n_dev = 1 if mesh is None else mesh.devices.size
    if batch_size % n_dev:
        raise ValueError(f"eval batch_size={batch_size} is not divisible by {n_dev} devices")
    loader = BatchLoader(
        dataset, batch_size, shuffle=False, num_workers=num_workers, progress=False
    )
    bar = None
    if progress:
        from hiacc_jax.progress import progress_bar

        bar = progress_bar(len(dataset), desc, "sample", every_pct=50)
    key = jax.random.PRNGKey(seed)
    outs: dict[str, list] = {k: [] for k in ("pose", "poses", "status", "cost")}
    gts, names = [], []
    t0 = time.perf_counter()
    n_batches = 0
    try:
        for b, host in enumerate(loader.epoch(0)):
            host, n = _pad_batch(host, batch_size)
            dev = shard_batch(host, mesh)
            draws = reset_draws_for(jax.random.fold_in(key, b), batch_size, model_config)
            if mesh is not None:
                draws = global_batch_array(np.asarray(draws), mesh)
            out = forward(params, dev["sat"], dev["grd"], dev["K"], draws)
            out = to_host(out)
            for k in outs:
                outs[k].append(np.asarray(out[k])[:n])
            gts.append(np.asarray(host["pose"])[:n])
            names += host["path"][:n]
            n_batches += 1
            if bar is not None:
                bar.update(n)
                bar.set_postfix(samples_per_s=f"{len(names) / (time.perf_counter() - t0):.2f}")
    finally:
        if bar is not None:
            bar.close()
    if not names:
        raise ValueError(f"{desc}: the dataset is empty")
    pred = np.concatenate(outs["pose"]).astype(np.float64)
    return Predictions(
        pred_pose=pred,
        gt_pose=np.concatenate(gts).astype(np.float64),
        init_pose=np.zeros_like(pred),
        poses=np.concatenate(outs["poses"]).astype(np.float64),
        status=np.concatenate(outs["status"]).astype(np.int32),
        cost=np.concatenate(outs["cost"]).astype(np.float64),
        names=names,
        seconds=time.perf_counter() - t0,
        batches=n_batches,
    )


def zero_motion_predictions(dataset: ModelInputs, model_config: ModelConfig) -> Predictions:
    """The zero-motion prior as :class:`Predictions` (every iterate at the prior; no network)."""
    gts, names = [], []
    for i in range(len(dataset)):
        item = dataset.item(i)
        gts.append(np.asarray(item["pose"], np.float64))
        names.append(item["path"])
    if not names:
        raise ValueError("zero-motion evaluation: the dataset is empty")
    gt = np.stack(gts)
    zeros = np.zeros_like(gt)
    S = model_config.lm.n_steps
    return Predictions(
        zeros,
        gt,
        zeros,
        np.zeros((len(gt), S, 3)),
        np.zeros(len(gt), np.int32),
        np.zeros((len(gt), S)),
        names,
        0.0,
        0,
    )


def evaluate_predictions(
    pred: Predictions, model_config: ModelConfig, loss_form: str = "reference"
) -> tuple[dict, dict]:
    """Spec §11 summary (+ medians, camera-frame errors, the LM status counts, the mean training
    loss over the iterates, time per batch) and the per-sample errors."""
    summary, errors = metrics.evaluate(pred.pred_pose, pred.gt_pose, PoseScale.of(model_config.lm))
    summary["loss"] = float(
        pose_loss(
            jnp.asarray(pred.poses, jnp.float32),
            jnp.asarray(pred.gt_pose, jnp.float32),
            model_config.lm,
            form=loss_form,
        )
    )
    for bit, name in STATUS_NAMES.items():
        summary[f"status_{name}_pct"] = float(np.mean((pred.status & bit) != 0) * 100.0)
    summary["seconds"] = float(pred.seconds)
    summary["seconds_per_batch"] = float(pred.seconds / max(pred.batches, 1))
    return summary, errors


__all__ = [
    "ModelInputs",
    "Predictions",
    "evaluate_predictions",
    "make_forward",
    "predict",
    "reader_ranges",
    "reset_draws_for",
    "zero_motion_predictions",
]
