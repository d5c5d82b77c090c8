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
* :func:`train`: the loop (:func:`train_ford`: the same on Ford logs). Orbax checkpoints every
  ``checkpoint_every_steps`` and at each epoch end, the epoch end's written after its validation
  and marked ``validated`` (a kill during a validation resumes from the checkpoint before it and
  redoes it; the log is cut back to the restored step, so no line repeats)
  (the last ``keep_checkpoints`` kept, in ``<run>/checkpoints``), validation at the end of every
  ``val_every_epochs``-th epoch and at the last step, on a split carved deterministically from
  the training list by drive (never from a test split; the
  reference selects on test1, spec §14.13), the best by validation loss kept in ``<run>/best``.
  The resolved config is written to ``<run>/config.json`` before anything else; a run directory
  holding a different config is never overwritten, and an existing one is only continued with
  ``resume=True`` (the run directory and orbax: :mod:`hiacc_jax.checkpoints`; the training and
  validation inputs and the epoch order: :mod:`hiacc_jax.train_data`). A first start that fails
  before its first checkpoint removes what it wrote (a corrected retry into the same directory
  starts); a resume never removes anything.
* Non-finite training: the step computes a ``nonfinite`` flag (loss, gradients, parameters) and
  the loop raises :class:`NonFiniteTrainingError` at the first such step, before saving it, so
  ``best/`` and the checkpoints only ever hold finite parameters.

Multi-host: call ``jax.distributed.initialize()`` first in every process;
:func:`hiacc_jax.parallel.make_mesh` over
``jax.devices()`` then spans all hosts (see the README section written from this module's report).
"""

from __future__ import annotations

import dataclasses
import functools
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
import optax
from flax import struct

from hiacc_jax.checkpoints import (
    LOG_FILE,
    append_log,
    managers,
    mark_resumed,
    prepare_run_dir,
    read_run_config,
    remove_failed_start,
    restore_checkpoint,
    save_checkpoint,
    truncate_log,
)
from hiacc_jax.config import DataConfig, ModelConfig, TrainConfig, to_dict
from hiacc_jax.eval.ford import FordConfig
from hiacc_jax.eval.prediction import (
    ModelInputs,
    evaluate_predictions,
    make_forward,
    predict,
    reset_draws_for,
)
from hiacc_jax.losses import DenseLoss, dense_loss_batch, pose_loss
from hiacc_jax.models.localizer import CrossViewLocalizer, init_model
from hiacc_jax.models.unet import FeatureExtractor
from hiacc_jax.parallel import make_mesh, replicated, shard_batch
from hiacc_jax.pose import Pose, PoseScale
from hiacc_jax.progress import echo
from hiacc_jax.train_data import epoch_batches, ford_training_datasets, training_datasets

# ----------------------------------------------------------------------------------------------
# State, optimizer, step

#: Bits of the step's ``nonfinite`` metric (computed inside the jitted step, checked every step).
NONFINITE_LOSS, NONFINITE_GRADS, NONFINITE_PARAMS = 1, 2, 4


class NonFiniteTrainingError(FloatingPointError):
    """The loss, the gradients or the parameters of a training step became NaN/inf; training
    stopped before anything of that step was saved (``best/`` and the checkpoints stay finite)."""


def describe_nonfinite(bits: int) -> list[str]:
    names = ((NONFINITE_LOSS, "loss"), (NONFINITE_GRADS, "gradients"), (NONFINITE_PARAMS, "params"))
    return [name for bit, name in names if bits & bit]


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
    ``metrics``: ``loss``, ``grad_norm``, ``lr``, the final pose's mean absolute errors
    ``lat_m``, ``lon_m``, ``heading_deg`` (scalars) and ``nonfinite`` (int32 bits
    :data:`NONFINITE_LOSS` | :data:`NONFINITE_GRADS` | :data:`NONFINITE_PARAMS`: which of them is
    not finite after the update; 0 normally); with the dense loss (``cfg.dense_loss_weight > 0``)
    also ``dense_loss``, its unweighted cross-entropy (``loss`` includes ``weight ×`` it).

    The learning rate lives in the state, so the compiled step depends only on the model, the loss
    form, remat, Adam's β/ε and the mesh: steps for equal settings are shared (one compilation per
    process). A custom ``tx`` is never shared.
    """
    dense = DenseLoss.from_train(cfg)
    start = lm_start_radius(cfg)
    if tx is not None:
        return _build_train_step(model_config, cfg.remat, cfg.loss_form, tx, mesh, dense, start)
    return _cached_train_step(
        model_config, cfg.remat, cfg.loss_form, cfg.beta1, cfg.beta2, cfg.eps, mesh, dense, start
    )


@functools.lru_cache(maxsize=16)
def _cached_train_step(
    model_config, remat, loss_form, beta1, beta2, eps, mesh, dense=None, start=None
):
    tx = optax.inject_hyperparams(optax.adam)(learning_rate=0.0, b1=beta1, b2=beta2, eps=eps)
    return _build_train_step(model_config, remat, loss_form, tx, mesh, dense, start)


def lm_start_radius(cfg: TrainConfig) -> tuple[float, float] | None:
    """``(radius_m, radius_deg)`` of a TrainConfig's LM start around the truth, or None (both
    zero: the LM starts at the prior, the paper)."""
    r = (float(cfg.lm_start_radius_m), float(cfg.lm_start_radius_deg))
    return None if r == (0.0, 0.0) else r


def lm_start_poses(rng, gt_pose, lm_cfg, radius_m: float, radius_deg: float):
    """(B, 3) normalised LM starts for training beyond the paper: the truth ``gt_pose`` (B, 3,
    normalised) moved by independent uniform draws in ±``radius_m`` (longitudinal and lateral)
    and ±``radius_deg`` (heading), clipped to the search region ``|ξ| ≤ 1``. A DoF whose range
    is 0 (fixed, e.g. a known heading) starts at the truth's value.

    The refinement that follows a dense search at inference starts within a few metres of the
    truth, not at the tile centre up to the whole region away, which is where the paper's loss
    trains the iterates from; this trains them from where they will start."""
    half = jnp.asarray(
        Pose(radius_m, radius_m, radius_deg).to_normalized(PoseScale.of(lm_cfg)), jnp.float32
    )  # a fixed DoF (zero range) normalises to 0
    draw = jax.random.uniform(rng, gt_pose.shape, jnp.float32, -1.0, 1.0)
    return jnp.clip(gt_pose + draw * half, -1.0, 1.0)


def _is_feature_call(module, method_name: str) -> bool:
    return isinstance(module, FeatureExtractor) and method_name == "__call__"


def _build_train_step(
    model_config: ModelConfig, remat: bool, loss_form: str, tx, mesh,
    dense: DenseLoss | None = None, start: tuple[float, float] | None = None,
):
    """The jitted step; ``dense`` (beyond the paper) adds ``dense.weight ×`` the dense
    cross-entropy (:func:`hiacc_jax.losses.dense_loss_batch`) on the features of the forward
    itself (captured from the U-Nets' call, not recomputed); ``start`` (beyond the paper,
    ``(radius_m, radius_deg)``) starts the LM near the truth (:func:`lm_start_poses`, its own
    key folded from the step's). ``dense=None, start=None``: the paper's loss, the same
    computation as before either existed."""
    model = build_model(model_config, remat)
    lm = model_config.lm
    scale = PoseScale.of(lm).as_array(jnp.float32, xp=jnp)  # normalised -> m, m, deg
    if dense is not None and dense.level not in model_config.unet.levels:
        raise ValueError(
            f"TrainConfig.dense_loss_level={dense.level} is not a feature level "
            f"{model_config.unet.levels}"
        )

    def loss_fn(params, batch, rng):
        B = batch["sat"].shape[0]
        draws = reset_draws_for(rng, B, model_config)
        init = None
        if start is not None:
            init = lm_start_poses(jax.random.fold_in(rng, 1), batch["pose"], lm, *start)
        if dense is None:
            res = model.apply(
                {"params": params}, batch["sat"], batch["grd"], batch["K"], reset_draws=draws,
                init_pose=init,
            )
            loss = pose_loss(res.poses, batch["pose"], lm, form=loss_form)
            return loss, (res.pose, {})
        res, inter = model.apply(
            {"params": params}, batch["sat"], batch["grd"], batch["K"], reset_draws=draws,
            init_pose=init, capture_intermediates=_is_feature_call, mutable=["intermediates"],
        )
        sat_pyr, grd_pyr = inter["intermediates"]["features"]["__call__"][0]
        k = model_config.unet.levels.index(dense.level)
        d_loss, _ = dense_loss_batch(
            sat_pyr.feats[k], grd_pyr.feats[k], batch["K"], batch["pose"],
            tuple(batch["grd"].shape[1:3]), model_config.sat_extent_m, lm, dense,
            grd_pyr.confs[k] if lm.use_confidence else None,
        )
        loss = pose_loss(res.poses, batch["pose"], lm, form=loss_form) + dense.weight * d_loss
        return loss, (res.pose, {"dense_loss": d_loss})

    def step(state: TrainState, batch):
        rng = jax.random.fold_in(state.rng, state.step)
        (loss, (pose, terms)), grads = jax.value_and_grad(loss_fn, has_aux=True)(
            state.params, batch, rng
        )
        updates, opt_state = tx.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        err = jnp.mean(jnp.abs(pose - batch["pose"]), axis=0) * scale
        grad_norm = optax.tree.norm(grads)
        params_finite = jnp.all(
            jnp.stack([jnp.all(jnp.isfinite(x)) for x in jax.tree.leaves(params)])
        )
        nonfinite = (
            jnp.where(jnp.isfinite(loss), 0, NONFINITE_LOSS)
            | jnp.where(jnp.isfinite(grad_norm), 0, NONFINITE_GRADS)
            | jnp.where(params_finite, 0, NONFINITE_PARAMS)
        ).astype(jnp.int32)
        out = {
            "loss": loss,
            "grad_norm": grad_norm,
            "nonfinite": nonfinite,
            "lr": state.opt_state.hyperparams["learning_rate"],
            "lon_m": err[0],
            "lat_m": err[1],
            "heading_deg": err[2],
            **terms,
        }
        return state.replace(step=state.step + 1, params=params, opt_state=opt_state), out

    opts = train_compiler_options()
    if mesh is None:
        return jax.jit(step, donate_argnums=(0,), compiler_options=opts)
    rep = replicated(mesh)
    return jax.jit(step, donate_argnums=(0,), out_shardings=(rep, rep), compiler_options=opts)


#: XLA options of the compiled training step on CPUs: YNNPACK fusions for dots and
#: convolutions only. XLA:CPU (jaxlib 0.10) otherwise also hands the transposed LM's per-pixel
#: channel sums (the bilinear warp's gradient, ``f32[1, h*w]`` from ``(h*w, C)``) to YNNPACK's
#: reduce, which ran them at ~20-40 ms each at full resolution (about 1 s of a 4.9 s step);
#: XLA's own loop fusions do them in a few ms. Of the remaining types, elementwise YNN fusions
#: cost the CPU-scale step 10 % (0.312 vs 0.281 s, both compiled in one process and stepped in
#: turn) and were neutral at full resolution (4.77 vs 4.82 s). Measured with
#: ``benchmarks/profile_train.py`` and ``benchmarks/bench_train.py`` (README, "Training
#: speed"). Inference is compiled without it (no gain measured there). Values are equal up to
#: float32 summation order.
CPU_TRAIN_COMPILER_OPTIONS = {"xla_cpu_experimental_ynn_fusion_type": "LIBRARY_FUSION_TYPE_DOT"}


def train_compiler_options() -> dict | None:
    """:data:`CPU_TRAIN_COMPILER_OPTIONS` on the CPU backend, None (XLA's defaults) elsewhere."""
    return dict(CPU_TRAIN_COMPILER_OPTIONS) if jax.default_backend() == "cpu" else None


def replicate_state(state: TrainState, mesh: jax.sharding.Mesh | None) -> TrainState:
    if mesh is None:
        return state
    return jax.device_put(state, replicated(mesh))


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
    stopped: str  # "finished", "max_steps", "time", "nothing_to_do" (a resume at its target)
    train_seconds: float


def validate(
    params,
    model_config: ModelConfig,
    val_ds: ModelInputs,
    cfg: TrainConfig,
    mesh,
    forward,
    progress: bool,
) -> dict:
    """The validation summary of ``params`` (:func:`hiacc_jax.eval.prediction.evaluate_predictions`:
    ``loss``, ``median_lateral_m``, ``median_longitudinal_m``, ``median_angle_deg``, ...). Its bar
    is drawn on a terminal only: in a log, a validation is its one line (:func:`validation_line`).
    """
    from hiacc_jax.progress import interactive

    pred = predict(
        forward,
        params,
        val_ds,
        model_config,
        batch_size=cfg.eval_batch_size,
        mesh=mesh,
        seed=cfg.seed,
        num_workers=0,
        progress=progress and interactive(),
        desc="val",
    )
    summary, _ = evaluate_predictions(pred, model_config, cfg.loss_form)
    return summary


def validation_line(step: int, epoch: int, summary: Mapping, best: bool) -> str:
    """The one console line of a validation: its step, loss and median errors (m, deg)."""
    return (
        f"validation at step {step} (epoch {epoch}): loss {summary['loss']:.3f}, median lateral "
        f"{summary['median_lateral_m']:.2f} m, longitudinal {summary['median_longitudinal_m']:.2f}"
        f" m, heading {summary['median_angle_deg']:.2f} deg" + (" (best so far)" if best else "")
    )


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
        builder of the training and validation inputs (default
        :func:`hiacc_jax.train_data.training_datasets`, the KITTI lists of ``data``; the Ford
        logs use
        :func:`hiacc_jax.train_data.ford_training_datasets`). It must be deterministic: a resumed
        run rebuilds them.
    Returns a :class:`TrainResult`; the final state is also checkpointed.
    """
    run = Path(run_dir)
    mesh = make_mesh() if mesh is None else mesh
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
    created = not run.exists()
    continuing = prepare_run_dir(run, record, resume=resume)
    saved = [False]  # a first start that fails before its first checkpoint is undone
    try:
        return _train_loop(
            model_config,
            data,
            cfg,
            run,
            record,
            continuing,
            mesh,
            progress,
            on_step,
            datasets,
            saved,
        )
    except BaseException:
        if not continuing and not saved[0]:
            remove_failed_start(run, created)
        raise


def _train_loop(
    model_config, data, cfg, run, record, continuing, mesh, progress, on_step, datasets, saved
) -> TrainResult:
    build = training_datasets if datasets is None else datasets
    train_ds, val_ds = build(model_config, data, cfg, run / "splits")
    steps_per_epoch = len(train_ds) // cfg.batch_size
    if steps_per_epoch < 1:
        raise ValueError(f"{len(train_ds)} training samples < batch_size {cfg.batch_size}")
    total = cfg.run_steps(steps_per_epoch)
    n_epochs = cfg.run_epochs(steps_per_epoch)  # (the cosine schedule's length)

    def validation_point(s: int) -> bool:
        # Epoch ends of every ``val_every_epochs``-th epoch (the run's last step is validated too).
        return s % steps_per_epoch == 0 and (s // steps_per_epoch) % cfg.val_every_epochs == 0

    tx = make_optimizer(cfg)
    latest, best = managers(run, cfg.keep_checkpoints)
    state = replicate_state(init_train_state(model_config, cfg, tx), mesh)
    best_val, best_step = math.inf, -1
    log_path = run / LOG_FILE
    pending_validation = False
    validated_at_start = False  # the restored state's validation is on record (or redone below)
    if continuing:
        got = restore_checkpoint(latest, state, quarantine=True)
        if got is not None:
            state, meta = got
            validated_at_start = bool(meta.get("validated", False))
            state = replicate_state(state, mesh)
            if meta.get("steps_per_epoch") != steps_per_epoch:
                raise ValueError(
                    f"{run}: checkpoint has steps_per_epoch "
                    f"{meta.get('steps_per_epoch')}, the data now gives {steps_per_epoch}"
                )
            # An epoch-end checkpoint written before its validation finished (or by an older
            # version that saved before validating) is validated again.
            pending_validation = validation_point(int(meta["step"])) and not meta.get(
                "validated", False
            )
            validated_at_start = validated_at_start or pending_validation
        got_best = restore_checkpoint(best, state, quarantine=True)
        if got_best is not None:
            best_val = float(got_best[1]["val_loss"])
            best_step = int(got_best[1]["step"])
            # (a best step after the restored one: the kill came between its best/ and
            # checkpoints/ saves; the redone validation gives the same loss and keeps it)
        truncate_log(log_path, int(state.step), drop_validation=pending_validation)
        mark_resumed(run, record)

    step_fn = make_train_step(model_config, cfg, mesh=mesh)
    forward = make_forward(model_config, mesh)
    history: list[dict] = []
    t_start = time.perf_counter()
    step = int(state.step)
    stopped = "finished"

    def meta_for(val_loss=None, validated=False):
        m = {
            "step": int(state.step),
            "epoch": int(state.step) // steps_per_epoch,
            "position": int(state.step) % steps_per_epoch,
            "steps_per_epoch": steps_per_epoch,
            "validated": bool(validated),
        }
        if val_loss is not None:
            m["val_loss"] = float(val_loss)
        return m

    def save_latest(validated=False):
        save_checkpoint(latest, state, meta_for(validated=validated))
        saved[0] = True

    def run_validation():
        nonlocal best_val, best_step
        summary = validate(state.params, model_config, val_ds, cfg, mesh, forward, progress)
        entry = {"step": int(state.step), "val": summary}
        improved = summary["loss"] < best_val
        if improved:
            best_val, best_step = summary["loss"], int(state.step)
            save_checkpoint(best, state, meta_for(summary["loss"], validated=True))
            saved[0] = True
        echo(
            validation_line(int(state.step), int(state.step) // steps_per_epoch, summary, improved)
        )
        append_log(log_path, entry)
        history.append(entry)
        return summary

    def validate_and_save(replace=False):
        # Validation first, then the checkpoint that records it: a kill during the validation
        # resumes from an earlier checkpoint and redoes it.
        run_validation()
        if replace and int(state.step) in latest.all_steps():
            latest.delete(int(state.step))  # the same state, now recorded as validated
        save_latest(validated=True)

    def result(stopped: str, seconds: float) -> TrainResult:
        return TrainResult(
            state=state,
            run_dir=run,
            steps_per_epoch=steps_per_epoch,
            best_val_loss=best_val,
            best_step=best_step,
            history=history,
            stopped=stopped,
            train_seconds=seconds,
        )

    if step >= total and validated_at_start:
        # Nothing to add (a resume at or past its target): no validation is redone and no
        # record appended.
        if pending_validation:
            validate_and_save(replace=True)
        echo(
            f"training: nothing to do, the run is at step {step} of {total} "
            "(raise train.max_steps or train.epochs to continue it)"
        )
        return result("nothing_to_do", 0.0)
    every = f"every {cfg.val_every_epochs} epochs" if cfg.val_every_epochs > 1 else "every epoch"
    echo(
        f"training: steps {step}..{total} of {total} ({steps_per_epoch} steps per epoch of "
        f"{len(train_ds)} samples, batch {cfg.batch_size}); validation on {len(val_ds)} samples "
        f"{every} and at the last step"
        + (f"; stops after {cfg.max_train_seconds:g} s" if cfg.max_train_seconds else "")
        + ("; the bar starts after the first (compiling) step" if progress else "")
    )
    if pending_validation:
        validate_and_save(replace=True)

    bar = None

    def open_bar():
        # Opened after the first step: its rate and ETA do not count the compilation.
        from hiacc_jax.progress import progress_bar

        return progress_bar(total, "train", "step", initial=min(step, total))

    try:
        while step < total:
            epoch, position = divmod(step, steps_per_epoch)
            if position == 0:
                opt_state = state.opt_state
                if cfg.reset_optimizer_each_epoch and epoch > 0:
                    opt_state = tx.init(state.params)
                state = replicate_state(
                    state.replace(
                        opt_state=with_learning_rate(
                            opt_state, cfg.learning_rate_at(epoch, n_epochs)
                        )
                    ),
                    mesh,
                )
            n_batches = min(steps_per_epoch, position + total - step) - position
            batches = epoch_batches(train_ds, cfg, epoch, position, data.num_workers)
            t_window, k_window = time.perf_counter(), 0
            for k, host in enumerate(batches):
                if k >= n_batches:
                    break
                batch = shard_batch(host, mesh)
                state, m = step_fn(state, batch)
                step += 1
                bad = int(m["nonfinite"])
                if bad:
                    raise NonFiniteTrainingError(
                        f"{run}: step {step} (epoch {epoch}): the "
                        f"{' and '.join(describe_nonfinite(bad))} became non-finite "
                        f"(learning rate {float(m['lr']):g}); stopped without saving this step. "
                        f"Last checkpoint: {latest.latest_step()}, best: {best.latest_step()} "
                        "(both finite)"
                    )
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
                    append_log(log_path, entry)
                    history.append(entry)
                    if bar is not None:
                        bar.set_postfix(
                            loss=f"{m['loss']:.3f}",
                            lat_m=f"{m['lat_m']:.2f}",
                            samples_per_s=f"{rate:.2f}",
                        )
                if progress:
                    if bar is None:
                        bar = open_bar()
                    else:
                        bar.update(1)
                if step % cfg.checkpoint_every_steps == 0 and step % steps_per_epoch != 0:
                    save_latest()  # (an epoch end is saved below, after its validation if any)
                if on_step is not None:
                    on_step(step, m)
                if cfg.max_train_seconds and time.perf_counter() - t_start > cfg.max_train_seconds:
                    stopped = "time"
                    break
            if stopped == "time":
                break
            if validation_point(step):
                validate_and_save()
            elif step % steps_per_epoch == 0 and step < total:
                save_latest()  # an epoch end without validation (the last step: below)
        if (
            stopped == "finished"
            and cfg.max_steps
            and step >= cfg.max_steps < cfg.epochs * steps_per_epoch
        ):
            stopped = "max_steps"
        if not validation_point(step) or stopped == "time":
            if best_step != step:
                validate_and_save()
            else:
                save_latest(validated=True)
    finally:
        if bar is not None:
            bar.close()
    return result(stopped, time.perf_counter() - t_start)


def train_ford(
    model_config: ModelConfig,
    data: DataConfig,
    ford: FordConfig,
    cfg: TrainConfig,
    run_dir: str | os.PathLike,
    **kwargs,
) -> TrainResult:
    """:func:`train` on the Ford logs of ``ford`` (``data.root`` the Ford root).

    ``kwargs`` go to :func:`train` (``resume``, ``mesh``, ``progress``, ``extra_record``, ...);
    ``extra_record`` gains the ``ford`` section. A resumed run must have the same ``ford``
    section (up to ``max_test_samples`` and ``test_logs``, which do not change training)."""
    root = Path(data.root)
    if not root.is_dir():
        raise FileNotFoundError(f"Ford data root {root} is not a directory")
    ford_record = to_dict(ford)
    old = read_run_config(Path(run_dir))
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

    return train(
        model_config, data, cfg, run_dir, extra_record=extra, datasets=ford_datasets, **kwargs
    )
