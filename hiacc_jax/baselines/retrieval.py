"""The fine-grained retrieval baseline of the paper's Table 1 setting, on the same backbone.

The search region (``±shift_range`` around the prior, normalised units ``[−1, 1]²``) is split
into an ``n × n`` grid of candidate positions (cell centres ``−1 + (2k+1)/n``; 4×4 in the paper,
up to 7×7 in its supplementary). Each candidate's descriptor is the satellite feature map of the
same U-Net sampled on a square patch of side ``patch_m`` centred on the candidate (north-up, the
map already rotated to the prior heading), globally average-pooled per level; the query's is
the ground feature map averaged over the used (below-horizon, bottom-half) pixels. The levels'
pooled vectors are concatenated and L2-normalised. Training is metric learning: with cosine
similarities ``s_k`` and ``k*`` the candidate nearest the true position, the weighted soft-margin
triplet loss ``mean_{k≠k*} log(1 + exp(α (s_k − s_{k*})))`` (α = 10, as in SAFA/DSM). The
prediction is the best candidate's position with the prior heading (retrieval estimates no
rotation), so its accuracy is bounded by the grid spacing, which is the point of the baseline.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax

from hiacc_jax import geometry, lm, warp
from hiacc_jax.config import LMConfig
from hiacc_jax.eval.kitti import kitti_test_splits
from hiacc_jax.eval.reports import evaluate_splits
from hiacc_jax.models.localizer import CrossViewLocalizer
from hiacc_jax.pose import Pose, PoseScale
from hiacc_jax.train import init_train_state
from hiacc_jax.train_data import epoch_batches, training_datasets


@dataclass(frozen=True)
class RetrievalConfig:
    """grid: candidates per side; patch_m: satellite patch side (m); patch_samples: samples per
    patch side; alpha: soft-margin scale; levels: feature levels pooled into the descriptor."""

    grid: int = 4
    patch_m: float = 40.0
    patch_samples: int = 8
    alpha: float = 10.0
    levels: tuple[int, ...] = (0, 1, 2)

    def __post_init__(self):
        if self.grid < 2:
            raise ValueError(f"RetrievalConfig.grid must be >= 2, got {self.grid}")
        if self.patch_m <= 0 or self.patch_samples < 1:
            raise ValueError("RetrievalConfig.patch_m must be > 0 and patch_samples >= 1")


def candidate_grid(n: int) -> np.ndarray:
    """(n², 2) normalised candidate shifts (ŝu, ŝv), cell centres of [−1, 1]²; ŝu slowest."""
    c = -1.0 + (2.0 * np.arange(n) + 1.0) / n
    su, sv = np.meshgrid(c, c, indexing="ij")
    return np.stack([su.ravel(), sv.ravel()], axis=-1).astype(np.float32)


def nearest_candidate(candidates, shift_norm):
    """Index of the candidate nearest each normalised shift ``(..., 2)``."""
    d = jnp.sum((shift_norm[..., None, :] - candidates) ** 2, axis=-1)
    return jnp.argmin(d, axis=-1)


def _unit(x):
    return x / jnp.maximum(jnp.linalg.norm(x, axis=-1, keepdims=True), 1e-12)


def satellite_descriptors(
    sat_feats, candidates, sat_extent_m, lm_cfg: LMConfig, rcfg: RetrievalConfig
):
    """(K, D) unit descriptors of the candidates' patches (one sample; ``sat_feats`` by level)."""
    cands = jnp.asarray(candidates)
    pose = Pose.from_normalized(
        jnp.concatenate([cands, jnp.zeros((len(candidates), 1), cands.dtype)], axis=-1),
        PoseScale.of(lm_cfg),
    )  # the candidates at the prior heading
    t = (jnp.arange(rcfg.patch_samples) + 0.5) / rcfg.patch_samples - 0.5  # (G,) in (−½, ½)
    parts = []
    for level in rcfg.levels:
        f = sat_feats[level]
        A = f.shape[0]
        mpp = jnp.asarray(sat_extent_m, f.dtype) / A
        origin = geometry.satellite_origin_px(A, lm_cfg.satellite_origin)
        centre = pose.camera_px(mpp, origin)  # (K, 2) map (u, v)
        off = t * rcfg.patch_m / mpp
        du, dv = jnp.meshgrid(off, off, indexing="ij")
        uv = centre[:, None, :] + jnp.stack([du.ravel(), dv.ravel()], -1)[None]
        values, inside = warp.bilinear_sample(f, uv, lm_cfg.border)  # (K, G², C)
        w = inside.astype(f.dtype)[..., None]
        parts.append(jnp.sum(values * w, 1) / jnp.maximum(jnp.sum(w, 1), 1.0))
    return _unit(jnp.concatenate(parts, axis=-1))


def ground_descriptor(grd_feats, K_image, grd_image_hw, lm_cfg: LMConfig, rcfg: RetrievalConfig):
    """(D,) unit descriptor of the ground view: features averaged over the used pixels."""
    parts = []
    for level in rcfg.levels:
        f = grd_feats[level]
        H, W = f.shape[:2]
        K_l = lm.level_intrinsics(K_image, grd_image_hw, (H, W), lm_cfg)
        _, below = geometry.ground_plane_points(K_l, (H, W), lm_cfg.camera_height_m)
        r0 = lm.first_used_row(H, lm_cfg)
        m = below[r0:].astype(f.dtype)[..., None]
        parts.append(jnp.sum(f[r0:] * m, (0, 1)) / jnp.maximum(jnp.sum(m), 1.0))
    return _unit(jnp.concatenate(parts, axis=-1))


def soft_margin_triplet(sims, positive, alpha: float = 10.0):
    """``mean_{k≠k*} log(1 + exp(α (s_k − s_{k*})))`` for one query; sims (K,), positive ()."""
    pos = sims[positive]
    neg = jnp.arange(sims.shape[0]) != positive
    terms = jax.nn.softplus(alpha * (sims - pos))
    return jnp.sum(jnp.where(neg, terms, 0.0)) / jnp.maximum(jnp.sum(neg), 1)


def similarities(model, params, sat, grd, K, lm_cfg, rcfg, sat_extent_m):
    """(B, K) cosine similarities of every query to every candidate."""
    sat_feats, grd_feats, _ = model.apply(
        {"params": params}, sat, grd, method=CrossViewLocalizer.extract
    )
    cands = jnp.asarray(candidate_grid(rcfg.grid))
    hw = tuple(grd.shape[1:3])

    def one(sf, gf, k):
        d_sat = satellite_descriptors(sf, cands, sat_extent_m, lm_cfg, rcfg)
        d_grd = ground_descriptor(gf, k, hw, lm_cfg, rcfg)
        return d_sat @ d_grd

    return jax.vmap(one)(sat_feats, grd_feats, K)


def make_steps(model_config, rcfg: RetrievalConfig, learning_rate: float):
    """Jitted ``(train_step(params, opt_state, batch) -> (params, opt_state, loss), forward)``;
    ``forward`` has :func:`hiacc_jax.eval.prediction.make_forward`'s signature (pose = the best
    candidate)."""
    model = CrossViewLocalizer(model_config)
    lm_cfg = model_config.lm
    extent = model_config.sat_extent_m
    cands = jnp.asarray(candidate_grid(rcfg.grid))
    tx = optax.adam(learning_rate)

    def loss_fn(params, batch):
        sims = similarities(
            model, params, batch["sat"], batch["grd"], batch["K"], lm_cfg, rcfg, extent
        )
        pos = nearest_candidate(cands, batch["pose"][:, :2])
        return jnp.mean(jax.vmap(soft_margin_triplet, (0, 0, None))(sims, pos, rcfg.alpha))

    @jax.jit
    def train_step(params, opt_state, batch):
        loss, grads = jax.value_and_grad(loss_fn)(params, batch)
        updates, opt_state = tx.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), opt_state, loss

    @jax.jit
    def forward(params, sat, grd, K, reset_draws):
        del reset_draws
        sims = similarities(model, params, sat, grd, K, lm_cfg, rcfg, extent)
        best = jnp.argmax(sims, axis=-1)
        pose = jnp.concatenate([cands[best], jnp.zeros((sat.shape[0], 1))], axis=-1)
        B = sat.shape[0]
        return {
            "pose": pose,
            "poses": pose[:, None, :],
            "status": jnp.zeros(B, jnp.int32),
            "cost": -jnp.max(sims, axis=-1)[:, None],
        }

    return train_step, forward, tx


def train_and_evaluate(
    exp,
    out_dir,
    rcfg: RetrievalConfig = RetrievalConfig(),
    *,
    max_steps: int | None = None,
    progress: bool = False,
    train: bool = True,
) -> dict:
    """Train the retrieval baseline on ``exp`` (an :class:`experiments.configs.ExperimentConfig`
    with ``data.root`` set) for ``max_steps`` (default: ``exp.train`` epochs) with the same
    U-Nets, data, batch size, learning rate and seed (at most ``exp.train.max_steps``;
    ``train=False``: no step), then evaluate its test splits with
    :func:`hiacc_jax.eval.reports.evaluate_splits`. Returns ``{"summaries", "train_seconds",
    "steps", "losses"}``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    mc, tc = exp.model, exp.train
    if mc.optimizer != "lm" or mc.projection != "s2gp_homography":
        raise ValueError("the retrieval baseline uses the method's model config (LM, S2GP-H)")
    train_ds, _ = training_datasets(mc, exp.data, tc, out / "splits")
    params = init_train_state(mc, tc).params
    train_step, forward, tx = make_steps(mc, rcfg, tc.learning_rate)
    opt_state = tx.init(params)
    steps_per_epoch = len(train_ds) // tc.batch_size
    total = max_steps if max_steps is not None else tc.epochs * steps_per_epoch
    if tc.max_steps:
        total = min(total, tc.max_steps)
    if not train:
        total = 0  # the seeded initialisation, evaluated untrained (a smoke run)
    elif total < 1 or steps_per_epoch < 1:
        raise ValueError(f"no training steps: {len(train_ds)} samples, batch {tc.batch_size}")
    losses, step, t0 = [], 0, time.perf_counter()
    epoch = 0
    while step < total:
        for host in epoch_batches(train_ds, tc, epoch, num_workers=exp.data.num_workers):
            batch = {k: jnp.asarray(host[k]) for k in ("sat", "grd", "K", "pose")}
            params, opt_state, loss = train_step(params, opt_state, batch)
            losses.append(float(loss))
            step += 1
            if progress and step % 10 == 0:
                print(f"retrieval step {step}/{total} loss {np.mean(losses[-10:]):.4f}", flush=True)
            if step >= total:
                break
        epoch += 1
    seconds = time.perf_counter() - t0
    splits = kitti_test_splits(
        exp.data.root,
        mc,
        sat_side_px=exp.data.sat_side_px,
        grd_hw=exp.data.grd_hw,
        preset=exp.data.preset,
        names=exp.eval.splits,
    )
    summaries = evaluate_splits(
        params,
        mc,
        splits,
        out / "eval",
        batch_size=exp.eval.batch_size,
        seed=tc.seed,
        num_workers=exp.data.num_workers,
        progress=progress,
        figure_samples=0,
        title=f"retrieval {rcfg.grid}x{rcfg.grid}",
        forward=forward,
        config_record={"retrieval": dict(vars(rcfg)), "steps": step, "train_seconds": seconds},
    )
    return {"summaries": summaries, "train_seconds": seconds, "steps": step, "losses": losses}
