"""Evaluation over a dataset: per-sample predictions -> spec §11 metrics -> table, files, figure.

The pipeline for one split:

1. :class:`ModelInputs` turns reader items (``KittiCrossView``: ``sat`` (512, 512, 3), ``grd``,
   ``K``, ``pose``, ``path``) into model inputs at the configured satellite side (the tile keeps
   its metric extent, 100.26 m for KITTI, whatever its pixel side).
2. :func:`predict` runs the jitted forward batch by batch (the last batch padded to the batch size,
   the padding dropped), sharded over a device mesh when one is given, and collects the final pose,
   every LM iterate, the LM status and the labels: :class:`Predictions`.
3. :func:`evaluate_predictions` feeds them to :mod:`hiacc_jax.eval.metrics`.
4. :func:`evaluate_splits` does 1-3 for several splits and writes into ``out_dir``:
   ``results.json`` (summaries + the resolved config), ``results.csv`` (one row per split),
   ``per_sample_<split>.csv`` (errors and poses per sample), ``predictions_<split>.npz`` (every
   iterate), ``table.txt`` (the paper-style table and the mean/median table) and
   ``figure_<split>.png`` (:func:`hiacc_jax.viz.plot_localization`). Every file is written
   atomically: an interrupted evaluation never leaves a half-written result.

Poses are normalised ``(ŝu, ŝv, θ̂)`` (spec §2.4) throughout; ``ŝu`` longitudinal, ``ŝv`` lateral
(positive to the vehicle's left), ``θ̂`` heading.
"""

from __future__ import annotations

import functools
import io
import os
import tempfile
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import jax
import jax.numpy as jnp
import numpy as np

from hiacc_jax.config import ModelConfig
from hiacc_jax.data.loader import BatchLoader
from hiacc_jax.eval import metrics
from hiacc_jax.models.localizer import CrossViewLocalizer, pose_loss

#: The arrays a batch holds for the model (everything else in a reader item stays on the host).
MODEL_KEYS = ("sat", "grd", "K", "pose")


# ----------------------------------------------------------------------------------------------
# Inputs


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
# Devices


def make_mesh(devices: Sequence[jax.Device] | None = None) -> jax.sharding.Mesh:
    """A 1-D ``("data",)`` mesh over ``devices`` (default: every device of every process, i.e.
    the local ones without ``jax.distributed``).

    The same device list gives the same Mesh object, so the jitted steps and forwards cached per
    mesh (:func:`make_forward`, :func:`hiacc_jax.train.make_train_step`) are compiled once per
    process (a Mesh's hash is not a function of its devices alone)."""
    devices = tuple(jax.devices() if devices is None else devices)
    if not devices:
        raise ValueError("no devices for the mesh")
    return _mesh_for(devices)


@functools.lru_cache(maxsize=8)
def _mesh_for(devices: tuple) -> jax.sharding.Mesh:
    return jax.sharding.Mesh(np.asarray(devices), ("data",))


def batch_sharding(mesh: jax.sharding.Mesh) -> jax.sharding.NamedSharding:
    """Leading (batch) axis split over the mesh's ``data`` axis."""
    return jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("data"))


def replicated(mesh: jax.sharding.Mesh) -> jax.sharding.NamedSharding:
    return jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec())


def shard_batch(
    batch: Mapping[str, np.ndarray],
    mesh: jax.sharding.Mesh | None,
    keys: Sequence[str] = MODEL_KEYS,
) -> dict:
    """The model arrays of a host batch on the devices, batch axis sharded over ``mesh``."""
    n_dev = 1 if mesh is None else mesh.devices.size
    out = {}
    for key in keys:
        value = np.asarray(batch[key])
        if value.shape[0] % n_dev:
            raise ValueError(
                f"batch of {value.shape[0]} samples cannot be split over {n_dev} devices; "
                "use a batch size divisible by the device count"
            )
        out[key] = jnp.asarray(value) if mesh is None else global_batch_array(value, mesh)
    return out


def global_batch_array(value: np.ndarray, mesh: jax.sharding.Mesh) -> jax.Array:
    """The global batch ``value`` (every process holds all of it) as one array sharded over the
    mesh's ``data`` axis: each addressable device receives exactly its rows.

    With one process this equals ``jax.device_put(value, batch_sharding(mesh))``; with several
    (``jax.distributed``) each process places only its own devices' rows, so every process must
    build the same global batch (the loaders are deterministic in the seed and the epoch)."""
    value = np.asarray(value)
    sharding = batch_sharding(mesh)
    rows = sharding.addressable_devices_indices_map(value.shape)
    shards = [jax.device_put(value[idx], dev) for dev, idx in rows.items()]
    return jax.make_array_from_single_device_arrays(value.shape, sharding, shards)


def to_host(tree):
    """Device arrays -> numpy, whole (global) arrays also when they span several processes."""
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        return multihost_utils.process_allgather(tree, tiled=True)
    return jax.device_get(tree)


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
        from tqdm.auto import tqdm

        bar = tqdm(total=len(dataset), desc=desc, unit="sample", dynamic_ncols=True)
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


def pose_ranges(model_config: ModelConfig) -> metrics.PoseRanges:
    lm = model_config.lm
    return metrics.PoseRanges(lm.shift_range_lon_m, lm.shift_range_lat_m, lm.rotation_range_deg)


def evaluate_predictions(
    pred: Predictions, model_config: ModelConfig, loss_form: str = "reference"
) -> tuple[dict, dict]:
    """Spec §11 summary (+ medians, camera-frame errors, the LM status counts, the mean training
    loss over the iterates, time per batch) and the per-sample errors."""
    summary, errors = metrics.evaluate(pred.pred_pose, pred.gt_pose, pose_ranges(model_config))
    summary["loss"] = float(
        pose_loss(
            jnp.asarray(pred.poses, jnp.float32),
            jnp.asarray(pred.gt_pose, jnp.float32),
            model_config.lm,
            form=loss_form,
        )
    )
    from hiacc_jax.lm import STATUS_NAMES

    for bit, name in STATUS_NAMES.items():
        summary[f"status_{name}_pct"] = float(np.mean((pred.status & bit) != 0) * 100.0)
    summary["seconds"] = float(pred.seconds)
    summary["seconds_per_batch"] = float(pred.seconds / max(pred.batches, 1))
    return summary, errors


# ----------------------------------------------------------------------------------------------
# Files


def _atomic_write_bytes(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix="." + path.name + ".", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    """Write ``text`` to ``path`` through a temporary file and a rename (never half-written)."""
    _atomic_write_bytes(Path(path), text.encode("utf-8"))


def write_predictions_npz(path: str | os.PathLike, pred: Predictions) -> None:
    buf = io.BytesIO()
    np.savez(
        buf,
        pred_pose=pred.pred_pose,
        gt_pose=pred.gt_pose,
        init_pose=pred.init_pose,
        poses=pred.poses,
        status=pred.status,
        cost=pred.cost,
        names=np.asarray(pred.names, dtype=str),
    )
    _atomic_write_bytes(Path(path), buf.getvalue())


def format_tables(summaries: Mapping[str, Mapping[str, float]], title: str = "") -> str:
    """The paper-style table (percentages) and the mean/median error table, as text."""
    head = f"{title}\n" if title else ""
    return (
        head + metrics.format_paper_table(summaries) + "\n" + metrics.format_error_table(summaries)
    )


def evaluate_splits(
    params: Any,
    model_config: ModelConfig,
    splits: Mapping[str, ModelInputs],
    out_dir: str | os.PathLike,
    *,
    batch_size: int = 1,
    mesh: jax.sharding.Mesh | None = None,
    seed: int = 0,
    num_workers: int = 2,
    progress: bool = True,
    figure_samples: int = 3,
    config_record: Mapping | None = None,
    title: str = "",
    forward: Callable | None = None,
    zero_motion: bool = False,
    overwrite: bool = False,
) -> dict[str, dict]:
    """Evaluate every split, write the result files into ``out_dir`` and return the summaries.

    Args:
      params: model parameters (replicated over ``mesh`` when given); ignored with ``zero_motion``.
      splits: split name ("Test1", a Ford log, ...) -> :class:`ModelInputs`.
      figure_samples: samples per split drawn in ``figure_<split>.png`` (0: no figure).
      config_record: the resolved configuration, stored in ``results.json``.
      zero_motion: evaluate the zero-motion prior (every prediction 0) instead of the model.
      overwrite: replace the results of an earlier evaluation in ``out_dir``; without it a
        folder that already holds ``results.json`` is refused before anything is computed.
    """
    from hiacc_jax import viz

    out = Path(out_dir)
    if (out / "results.json").exists() and not overwrite:
        raise ValueError(
            f"{out} already holds results.json (an earlier evaluation); choose another output "
            "directory (or pass overwrite=True)"
        )
    out.mkdir(parents=True, exist_ok=True)
    if forward is None and not zero_motion:
        forward = make_forward(model_config, mesh)
    summaries: dict[str, dict] = {}
    for name, ds in splits.items():
        if zero_motion:
            pred = zero_motion_predictions(ds, model_config)
        else:
            pred = predict(
                forward,
                params,
                ds,
                model_config,
                batch_size=batch_size,
                mesh=mesh,
                seed=seed,
                num_workers=num_workers,
                progress=progress,
                desc=name,
            )
        summary, errors = evaluate_predictions(pred, model_config)
        summaries[name] = summary
        tag = name.lower().replace(" ", "_")
        metrics.write_per_sample_csv(
            out / f"per_sample_{tag}.csv", errors, pred.pred_pose, pred.gt_pose, names=pred.names
        )
        write_predictions_npz(out / f"predictions_{tag}.npz", pred)
        if figure_samples > 0 and not zero_motion:
            picks = np.linspace(0, len(pred) - 1, min(figure_samples, len(pred))).round()
            samples = []
            for i in sorted({int(x) for x in picks}):
                item = ds.item(i)
                samples.append(
                    viz.LocalizationSample(
                        sat=item["sat"],
                        grd=item["grd"],
                        K=item["K"],
                        gt_pose=pred.gt_pose[i],
                        init_pose=pred.init_pose[i],
                        poses=pred.poses[i],
                        name=pred.names[i],
                    )
                )
            png = viz.plot_localization(samples, model_config, title=f"{title} {name}".strip())
            _atomic_write_bytes(out / f"figure_{tag}.png", png)
    metrics.write_results_json(
        out / "results.json", {"splits": summaries, "config": dict(config_record or {})}
    )
    metrics.write_results_csv(out / "results.csv", summaries)
    atomic_write_text(out / "table.txt", format_tables(summaries, title))
    return summaries


def kitti_test_splits(
    root: str | os.PathLike,
    model_config: ModelConfig,
    *,
    sat_side_px: int | None,
    grd_hw: tuple[int, int],
    preset: str = "default",
    names: Sequence[str] = ("test1", "test2"),
) -> dict[str, ModelInputs]:
    """``{"Test1": ..., "Test2": ...}`` over ``<root>/<name>_files.txt`` (KITTI layout)."""
    from hiacc_jax.data.kitti import KittiCrossView

    lm = model_config.lm
    out = {}
    for name in names:
        ds = KittiCrossView(
            root,
            Path(root) / f"{name}_files.txt",
            split="test",
            grd_hw=tuple(grd_hw),
            shift_range_lat_m=lm.shift_range_lat_m,
            shift_range_lon_m=lm.shift_range_lon_m,
            rotation_range_deg=lm.rotation_range_deg,
            preset=preset,
        )
        out[name.capitalize()] = ModelInputs(ds, sat_side_px)
    return out


__all__ = [
    "MODEL_KEYS",
    "ModelInputs",
    "Predictions",
    "atomic_write_text",
    "batch_sharding",
    "evaluate_predictions",
    "evaluate_splits",
    "format_tables",
    "global_batch_array",
    "kitti_test_splits",
    "make_forward",
    "make_mesh",
    "predict",
    "replicated",
    "reset_draws_for",
    "shard_batch",
    "to_host",
    "write_predictions_npz",
    "zero_motion_predictions",
]
