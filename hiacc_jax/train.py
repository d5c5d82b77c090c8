"""Training end to end through the unrolled LM (paper §3.3; spec §10), data parallel, resumable.

* :class:`TrainState` holds everything a resume needs: the step, the parameters, the optimizer
  state (with the learning rate inside it) and the base RNG key. The epoch and the position inside
  it are functions of the step (``epoch = step // steps_per_epoch``), and the data order is a
  function of ``(seed, epoch)`` (:class:`~hiacc_jax.data.loader.BatchLoader` order and the
  reader's per-``(seed, epoch, index)`` offsets), and the step's RNG is ``fold_in(rng, step)``: a
  run resumed at step ``k`` sees exactly the batches and draws of an uninterrupted one.
* :func:`make_train_step`: one jitted update (``donate_argnums=(0,)``), optax Adam (β 0.9/0.999),
  the loss of spec §10 (``loss_form="reference"``, the mean over the iterates, or ``"sum"``, the
  paper's Eq. 8) differentiated through every LM step into both U-Nets. With a mesh, the batch is
  sharded over its ``data`` axis and the state replicated; the gradient all-reduce is inserted by
  XLA. ``remat=True`` puts every LM step under ``jax.checkpoint`` (``LMConfig.remat_steps``):
  the backward pass keeps each step's input pose and recomputes its projection and normal
  equations. Measured with ``benchmarks/bench_train_memory.py`` (XLA:CPU, default model, full
  resolution, batch 1): the LM part of the step's temporaries falls from 1.04 GiB to 0.27 GiB.
  The U-Nets are not checkpointed: wrapping them in ``jax.checkpoint`` (whole, or each branch on
  its own) did not lower the compiled step's peak there (1.68 -> 1.82 GiB), so it is not done.
* :func:`train`: the loop. Orbax checkpoints every ``checkpoint_every_steps`` and at each epoch end
  (the last ``keep_checkpoints`` kept, in ``<run>/checkpoints``), validation at each epoch end on a
  split carved deterministically from the training list by drive (never from a test split; the
  reference selects on test1, spec §14.13), the best by validation loss kept in ``<run>/best``.
  The resolved config is written to ``<run>/config.json`` before anything else; a run directory
  holding a different config is never overwritten, and an existing one is only continued with
  ``resume=True``.

Multi-host: call ``jax.distributed.initialize()`` first in every process; :func:`make_mesh` over
``jax.devices()`` then spans all hosts (see the README section written from this module's report).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import os
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from hiacc_jax import evaluate as ev
from hiacc_jax.config import DataConfig, ModelConfig, TrainConfig, from_dict, to_dict
from hiacc_jax.data.kitti import KittiCrossView
from hiacc_jax.data.kitti_layout import read_split_file
from hiacc_jax.data.loader import BatchLoader
from hiacc_jax.models.localizer import CrossViewLocalizer, init_model, pose_loss

CONFIG_FILE = "config.json"
#: Config keys that may change when a run is resumed (they do not change what a step computes).
RUNTIME_KEYS = frozenset(
    {
        "epochs",
        "max_steps",
        "max_train_seconds",
        "checkpoint_every_steps",
        "keep_checkpoints",
        "num_workers",
        "log_every_steps",
        "eval_batch_size",
    }
)


# ----------------------------------------------------------------------------------------------
# Configuration


# ----------------------------------------------------------------------------------------------
# State, optimizer, step


class TrainState(struct.PyTreeNode):
    """step () int32 (optimizer steps taken), params, opt_state (optax, holds the lr), rng (2,)
    uint32 base key (the step's key is ``fold_in(rng, step)``)."""

    step: jax.Array
    params: Any
    opt_state: Any
    rng: jax.Array


def make_optimizer(cfg: TrainConfig) -> optax.GradientTransformation:
    """Adam with the learning rate as an injected hyper-parameter (set per epoch, checkpointed)."""
    return optax.inject_hyperparams(optax.adam)(
        learning_rate=cfg.learning_rate, b1=cfg.beta1, b2=cfg.beta2, eps=cfg.eps
    )


def with_learning_rate(opt_state, lr: float):
    """``opt_state`` of :func:`make_optimizer` with its learning rate replaced."""
    hyper = dict(opt_state.hyperparams)
    hyper["learning_rate"] = jnp.asarray(lr, jnp.asarray(hyper["learning_rate"]).dtype)
    return opt_state._replace(hyperparams=hyper)


def build_model(model_config: ModelConfig, remat: bool = False) -> nn.Module:
    """The model a training step differentiates; ``remat`` checkpoints every LM step."""
    if remat:
        model_config = model_config.replace(
            lm=dataclasses.replace(model_config.lm, remat_steps=True)
        )
    return CrossViewLocalizer(model_config)


def init_train_state(
    model_config: ModelConfig, cfg: TrainConfig, tx=None, params=None
) -> TrainState:
    """Fresh state: ``init_model`` params (or ``params``), ImageNet VGG16 encoders when
    ``cfg.vgg16_weights`` is set, Adam at epoch 0's learning rate."""
    tx = make_optimizer(cfg) if tx is None else tx
    rng = jax.random.PRNGKey(cfg.seed)
    init_rng, state_rng = jax.random.split(rng)
    if params is None:
        params = init_model(model_config, init_rng)["params"]
    if cfg.vgg16_weights:
        from hiacc_jax.models.weights import import_torchvision_vgg16

        path = Path(cfg.vgg16_weights)
        if not path.is_file():
            raise FileNotFoundError(f"TrainConfig.vgg16_weights: {path} does not exist")
        params = dict(params)
        params["features"] = import_torchvision_vgg16(path, params["features"])
    params = jax.tree.map(jnp.asarray, params)
    opt_state = with_learning_rate(tx.init(params), cfg.learning_rate_at(0))
    return TrainState(
        step=jnp.asarray(0, jnp.int32), params=params, opt_state=opt_state, rng=state_rng
    )


def make_train_step(
    model_config: ModelConfig, cfg: TrainConfig, tx=None, mesh: jax.sharding.Mesh | None = None
) -> Callable:
    """Jitted ``step(state, batch) -> (state, metrics)``; ``state`` is donated.

    ``batch``: dict of ``sat (B, A, A, 3)``, ``grd (B, H, W, 3)``, ``K (B, 3, 3)``, ``pose (B, 3)``
    (normalised labels), on the devices (batch-sharded over ``mesh`` when given).
    ``metrics``: ``loss``, ``grad_norm``, ``lr`` and the final pose's mean absolute errors
    ``lat_m``, ``lon_m``, ``heading_deg`` (scalars).

    The learning rate lives in the state, so the compiled step depends only on the model, the loss
    form, remat, Adam's β/ε and the mesh: steps for equal settings are shared (one compilation per
    process). A custom ``tx`` is never shared.
    """
    if tx is not None:
        return _build_train_step(model_config, cfg.remat, cfg.loss_form, tx, mesh)
    return _cached_train_step(
        model_config, cfg.remat, cfg.loss_form, cfg.beta1, cfg.beta2, cfg.eps, mesh
    )


@functools.lru_cache(maxsize=16)
def _cached_train_step(model_config, remat, loss_form, beta1, beta2, eps, mesh):
    tx = optax.inject_hyperparams(optax.adam)(learning_rate=0.0, b1=beta1, b2=beta2, eps=eps)
    return _build_train_step(model_config, remat, loss_form, tx, mesh)


def _build_train_step(model_config: ModelConfig, remat: bool, loss_form: str, tx, mesh):
    model = build_model(model_config, remat)
    lm = model_config.lm
    scale = jnp.asarray([lm.shift_range_lon_m, lm.shift_range_lat_m, lm.rotation_range_deg])

    def loss_fn(params, batch, rng):
        B = batch["sat"].shape[0]
        draws = ev.reset_draws_for(rng, B, model_config)
        res = model.apply(
            {"params": params}, batch["sat"], batch["grd"], batch["K"], reset_draws=draws
        )
        loss = pose_loss(res.poses, batch["pose"], lm, form=loss_form)
        return loss, res.pose

    def step(state: TrainState, batch):
        rng = jax.random.fold_in(state.rng, state.step)
        (loss, pose), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params, batch, rng)
        updates, opt_state = tx.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        err = jnp.mean(jnp.abs(pose - batch["pose"]), axis=0) * scale
        out = {
            "loss": loss,
            "grad_norm": optax.tree.norm(grads),
            "lr": state.opt_state.hyperparams["learning_rate"],
            "lon_m": err[0],
            "lat_m": err[1],
            "heading_deg": err[2],
        }
        return state.replace(step=state.step + 1, params=params, opt_state=opt_state), out

    if mesh is None:
        return jax.jit(step, donate_argnums=(0,))
    rep = ev.replicated(mesh)
    return jax.jit(step, donate_argnums=(0,), out_shardings=(rep, rep))


def replicate_state(state: TrainState, mesh: jax.sharding.Mesh | None) -> TrainState:
    if mesh is None:
        return state
    return jax.device_put(state, ev.replicated(mesh))


# ----------------------------------------------------------------------------------------------
# Splits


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
    ev.atomic_write_text(train_txt, "".join(p + "\n" for p in train_lines))
    ev.atomic_write_text(
        val_txt,
        "".join(
            f"{p} {o[0]:.8f} {o[1]:.8f} {o[2]:.8f}\n"
            for p, o in zip(val_paths, offsets, strict=True)
        ),
    )
    return train_txt, val_txt


def training_datasets(
    model_config: ModelConfig, data: DataConfig, cfg: TrainConfig, split_dir: str | os.PathLike
) -> tuple[ev.ModelInputs, ev.ModelInputs]:
    """(train, validation) :class:`~hiacc_jax.evaluate.ModelInputs` over the carved lists."""
    root = Path(data.root)
    if not root.is_dir():
        raise FileNotFoundError(f"data root {root} is not a directory")
    train_txt, val_txt = carve_validation(
        root / data.train_list, split_dir, fraction=cfg.val_fraction, seed=cfg.seed
    )
    lm = model_config.lm
    common = dict(
        grd_hw=tuple(data.grd_hw),
        shift_range_lat_m=lm.shift_range_lat_m,
        shift_range_lon_m=lm.shift_range_lon_m,
        rotation_range_deg=lm.rotation_range_deg,
        preset=data.preset,
    )
    train_ds = KittiCrossView(root, train_txt, split="train", seed=cfg.seed, **common)
    val_ds = KittiCrossView(root, val_txt, split="test", **common)
    if cfg.val_max_samples:
        val_ds.entries = val_ds.entries[: cfg.val_max_samples]
    return ev.ModelInputs(train_ds, data.sat_side_px), ev.ModelInputs(val_ds, data.sat_side_px)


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
# Checkpoints


def _managers(run_dir: Path, keep: int):
    import orbax.checkpoint as ocp

    def manager(sub, k):
        # Synchronous saves: the next (donating) step must not overwrite buffers being written.
        opts = ocp.CheckpointManagerOptions(
            max_to_keep=k, create=True, enable_async_checkpointing=False
        )
        return ocp.CheckpointManager(
            (run_dir / sub).absolute(), options=opts, item_names=("state", "meta")
        )

    return manager("checkpoints", keep), manager("best", 1)


def _save(mngr, state: TrainState, meta: dict) -> None:
    import orbax.checkpoint as ocp

    step = int(state.step)
    if step in mngr.all_steps():
        return
    mngr.save(
        step,
        args=ocp.args.Composite(state=ocp.args.StandardSave(state), meta=ocp.args.JsonSave(meta)),
        force=True,
    )
    mngr.wait_until_finished()


def restore_checkpoint(mngr, template: TrainState, step: int | None = None):
    """(state, meta) of ``step`` (default the latest) restored into ``template``'s structure and
    shardings, or None when the manager holds no checkpoint."""
    import orbax.checkpoint as ocp

    step = mngr.latest_step() if step is None else step
    if step is None:
        return None
    abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, template)
    got = mngr.restore(
        step,
        args=ocp.args.Composite(
            state=ocp.args.StandardRestore(abstract), meta=ocp.args.JsonRestore()
        ),
    )
    return got["state"], dict(got["meta"])


def load_run_params(run_dir: str | os.PathLike, which: str = "best") -> tuple[Any, dict]:
    """Parameters of a run's ``"best"`` or ``"latest"`` checkpoint and the run's config dict."""
    run = Path(run_dir)
    record = read_run_config(run)
    if record is None:
        raise FileNotFoundError(f"{run / CONFIG_FILE} does not exist: not a training run directory")
    model_config = from_dict(ModelConfig, record["model"])
    train_cfg = from_dict(TrainConfig, record["train"])
    template = init_train_state(model_config, dataclasses.replace(train_cfg, vgg16_weights=""))
    latest, best = _managers(run, train_cfg.keep_checkpoints)
    order = {"best": (best, latest), "latest": (latest,)}
    if which not in order:
        raise ValueError(f"which must be 'best' or 'latest', got {which!r}")
    for mngr in order[which]:
        got = restore_checkpoint(mngr, template)
        if got is not None:
            return got[0].params, record
    raise FileNotFoundError(f"{run}: no checkpoint under checkpoints/ or best/")


# ----------------------------------------------------------------------------------------------
# Run directory


def read_run_config(run_dir: Path) -> dict | None:
    path = Path(run_dir) / CONFIG_FILE
    if not path.is_file():
        return None
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path} is not valid JSON: {exc}") from exc


def _identity(record: Mapping) -> dict:
    out = {}
    for section, values in record.items():
        if section in ("model", "data", "train") and isinstance(values, Mapping):
            out[section] = {k: v for k, v in values.items() if k not in RUNTIME_KEYS}
    return out


def _diff(a: Mapping, b: Mapping, prefix: str = "") -> list[str]:
    keys = sorted(set(a) | set(b))
    out = []
    for k in keys:
        va, vb = a.get(k, "<absent>"), b.get(k, "<absent>")
        if isinstance(va, Mapping) and isinstance(vb, Mapping):
            out += _diff(va, vb, f"{prefix}{k}.")
        elif va != vb:
            out.append(f"{prefix}{k}: {va!r} (run) vs {vb!r} (now)")
    return out


def prepare_run_dir(run_dir: str | os.PathLike, record: dict, *, resume: bool) -> bool:
    """Create or check the run directory; returns True when an existing run is continued.

    A new directory gets ``config.json`` (atomically). An existing run is continued only with
    ``resume=True`` and only if its config equals ``record`` up to :data:`RUNTIME_KEYS`; otherwise
    a ValueError names the differing keys. Nothing already written is ever replaced.
    """
    run = Path(run_dir)
    old = read_run_config(run)
    if old is None:
        if run.exists() and any(run.iterdir()):
            raise ValueError(
                f"run directory {run} exists, is not empty and has no {CONFIG_FILE}; "
                "choose another --run-dir"
            )
        run.mkdir(parents=True, exist_ok=True)
        ev.atomic_write_text(run / CONFIG_FILE, json.dumps(record, indent=2) + "\n")
        return False
    diff = _diff(_identity(old), _identity(record))
    if diff:
        raise ValueError(
            f"run directory {run} holds a run with a different config "
            f"({'; '.join(diff)}); choose another --run-dir"
        )
    if not resume:
        raise ValueError(
            f"run directory {run} already holds a run; pass --resume (resume=True) "
            "to continue it or choose another --run-dir"
        )
    merged = dict(record)
    merged["resumed"] = int(old.get("resumed", 0)) + 1
    ev.atomic_write_text(run / CONFIG_FILE, json.dumps(merged, indent=2) + "\n")
    return True


def _append_log(path: Path, entry: dict) -> None:
    with open(path, "a", encoding="utf-8") as f:
        f.write(json.dumps(entry) + "\n")
        f.flush()


# ----------------------------------------------------------------------------------------------
# The loop


@dataclass
class TrainResult:
    state: TrainState
    run_dir: Path
    steps_per_epoch: int
    best_val_loss: float
    best_step: int
    history: list[dict]
    stopped: str  # "finished", "max_steps", "time"
    train_seconds: float


def validate(
    params,
    model_config: ModelConfig,
    val_ds: ev.ModelInputs,
    cfg: TrainConfig,
    mesh,
    forward,
    progress: bool,
) -> dict:
    pred = ev.predict(
        forward,
        params,
        val_ds,
        model_config,
        batch_size=cfg.eval_batch_size,
        mesh=mesh,
        seed=cfg.seed,
        num_workers=0,
        progress=progress,
        desc="val",
    )
    summary, _ = ev.evaluate_predictions(pred, model_config, cfg.loss_form)
    return summary


def train(
    model_config: ModelConfig,
    data: DataConfig,
    cfg: TrainConfig,
    run_dir: str | os.PathLike,
    *,
    resume: bool = False,
    mesh: jax.sharding.Mesh | None = None,
    progress: bool = True,
    on_step: Callable[[int, dict], None] | None = None,
    extra_record: Mapping | None = None,
    datasets: Callable | None = None,
) -> TrainResult:
    """Train ``model_config`` on ``data`` with ``cfg``, writing into ``run_dir``.

    Args:
      mesh: device mesh for data parallelism (default: every local device).
      on_step: called after every step with ``(step, metrics)`` on the host (after the step's
        checkpoint, if any); an exception from it stops training (tests use it to simulate a kill).
      extra_record: more entries for ``config.json`` (e.g. the command line).
      datasets: ``datasets(model_config, data, cfg, split_dir) -> (train, validation)``, the
        builder of the training and validation inputs (default :func:`training_datasets`, the
        KITTI lists of ``data``; the Ford logs use
        :func:`hiacc_jax.eval.ford.ford_training_datasets`). It must be deterministic: a resumed
        run rebuilds them.
    Returns a :class:`TrainResult`; the final state is also checkpointed.
    """
    run = Path(run_dir)
    mesh = ev.make_mesh() if mesh is None else mesh
    n_dev = mesh.devices.size
    for name, b in (("batch_size", cfg.batch_size), ("eval_batch_size", cfg.eval_batch_size)):
        if b % n_dev:
            raise ValueError(f"TrainConfig.{name}={b} is not divisible by the {n_dev} devices")
    record = {
        "model": to_dict(model_config),
        "data": to_dict(data),
        "train": to_dict(cfg),
        **dict(extra_record or {}),
    }
    continuing = prepare_run_dir(run, record, resume=resume)

    build = training_datasets if datasets is None else datasets
    train_ds, val_ds = build(model_config, data, cfg, run / "splits")
    steps_per_epoch = len(train_ds) // cfg.batch_size
    if steps_per_epoch < 1:
        raise ValueError(f"{len(train_ds)} training samples < batch_size {cfg.batch_size}")
    total = cfg.epochs * steps_per_epoch
    if cfg.max_steps:
        total = min(total, cfg.max_steps)

    tx = make_optimizer(cfg)
    latest, best = _managers(run, cfg.keep_checkpoints)
    state = replicate_state(init_train_state(model_config, cfg, tx), mesh)
    best_val, best_step = math.inf, -1
    if continuing:
        got = restore_checkpoint(latest, state)
        if got is not None:
            state, meta = got
            state = replicate_state(state, mesh)
            if meta.get("steps_per_epoch") != steps_per_epoch:
                raise ValueError(
                    f"{run}: checkpoint has steps_per_epoch "
                    f"{meta.get('steps_per_epoch')}, the data now gives {steps_per_epoch}"
                )
        got_best = restore_checkpoint(best, state)
        if got_best is not None:
            best_val = float(got_best[1]["val_loss"])
            best_step = int(got_best[1]["step"])

    step_fn = make_train_step(model_config, cfg, mesh=mesh)
    forward = ev.make_forward(model_config, mesh)
    log_path = run / "train_log.jsonl"
    history: list[dict] = []
    t_start = time.perf_counter()
    step = int(state.step)
    stopped = "finished"

    def meta_for(val_loss=None):
        m = {
            "step": int(state.step),
            "epoch": int(state.step) // steps_per_epoch,
            "position": int(state.step) % steps_per_epoch,
            "steps_per_epoch": steps_per_epoch,
        }
        if val_loss is not None:
            m["val_loss"] = float(val_loss)
        return m

    def run_validation():
        nonlocal best_val, best_step
        summary = validate(state.params, model_config, val_ds, cfg, mesh, forward, progress)
        entry = {"step": int(state.step), "val": summary}
        _append_log(log_path, entry)
        history.append(entry)
        if summary["loss"] < best_val:
            best_val, best_step = summary["loss"], int(state.step)
            _save(best, state, meta_for(summary["loss"]))
        return summary

    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(
            total=total, initial=min(step, total), desc="train", unit="step", dynamic_ncols=True
        )
    try:
        while step < total:
            epoch, position = divmod(step, steps_per_epoch)
            if position == 0:
                opt_state = state.opt_state
                if cfg.reset_optimizer_each_epoch and epoch > 0:
                    opt_state = tx.init(state.params)
                state = replicate_state(
                    state.replace(
                        opt_state=with_learning_rate(opt_state, cfg.learning_rate_at(epoch))
                    ),
                    mesh,
                )
            n_batches = min(steps_per_epoch, position + total - step) - position
            batches = epoch_batches(train_ds, cfg, epoch, position, data.num_workers)
            t_window, k_window = time.perf_counter(), 0
            for k, host in enumerate(batches):
                if k >= n_batches:
                    break
                batch = ev.shard_batch(host, mesh)
                state, m = step_fn(state, batch)
                step += 1
                if step % cfg.log_every_steps == 0 or step == total:
                    m = {key: float(v) for key, v in jax.device_get(m).items()}
                    # Throughput over the steps since the last log line (data loading and, for
                    # the first window, the compilation included).
                    now = time.perf_counter()
                    rate = (k + 1 - k_window) * cfg.batch_size / max(now - t_window, 1e-9)
                    t_window, k_window = now, k + 1
                    entry = {
                        "step": step,
                        "epoch": epoch,
                        **m,
                        "samples_per_s": rate,
                        "elapsed_s": time.perf_counter() - t_start,
                    }
                    _append_log(log_path, entry)
                    history.append(entry)
                    if bar is not None:
                        bar.set_postfix(
                            loss=f"{m['loss']:.3f}",
                            lat_m=f"{m['lat_m']:.2f}",
                            samples_per_s=f"{rate:.2f}",
                        )
                if bar is not None:
                    bar.update(1)
                if step % cfg.checkpoint_every_steps == 0:
                    _save(latest, state, meta_for())
                if on_step is not None:
                    on_step(step, m)
                if cfg.max_train_seconds and time.perf_counter() - t_start > cfg.max_train_seconds:
                    stopped = "time"
                    break
            if stopped == "time":
                break
            if step % steps_per_epoch == 0:
                _save(latest, state, meta_for())
                run_validation()
        if (
            stopped == "finished"
            and cfg.max_steps
            and step >= cfg.max_steps < cfg.epochs * steps_per_epoch
        ):
            stopped = "max_steps"
        if step % steps_per_epoch != 0 or stopped == "time":
            _save(latest, state, meta_for())
            if best_step != step:
                run_validation()
    finally:
        if bar is not None:
            bar.close()
    return TrainResult(
        state=state,
        run_dir=run,
        steps_per_epoch=steps_per_epoch,
        best_val_loss=best_val,
        best_step=best_step,
        history=history,
        stopped=stopped,
        train_seconds=time.perf_counter() - t_start,
    )
