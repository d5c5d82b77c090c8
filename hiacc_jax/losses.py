"""Training losses: over the LM's iterates (spec §10; the paper's Eq. 8 and its ablation), and
beyond the paper, a dense cross-entropy over the dense search's cost volume.

Pure JAX: poses are normalised ``ξ = (ŝu, ŝv, θ̂)`` (:data:`hiacc_jax.pose.POSE_ORDER`); the
metric form of Eq. 8 uses :class:`hiacc_jax.pose.PoseScale`.

The dense loss (:func:`dense_pose_loss`, :func:`dense_loss_batch`). The paper's loss only shapes
the cost along the path the LM takes; nothing raises wrong minima elsewhere in the region, and a
paper-trained model's cost is nearly flat over the region (see the README, "Beyond the paper").
The dense loss treats the negated LM level cost over the whole search grid of
:func:`hiacc_jax.search.dense_cost` as logits, ``p(ξ) = softmax_ξ(−cost(ξ)/τ)`` over the valid
cells, and takes the cross-entropy ``−Σ_ξ t(ξ) log p(ξ)`` with a soft target around the
continuous truth ``ξ*``:

    t(ξ) ∝ exp(−½ (Δlon² + Δlat²)/σ_m² − ½ Δh²/σ_deg²)    over the valid cells,

so the truth's neighbourhood must win against every other pose of the region (as the dense
scores of CCVPE / HC-Net are trained). As ``σ → 0`` the target is the truth's nearest cell and
the loss ``cost(ξ*)/τ + logsumexp(−cost/τ)``, minimal over rearrangements of the costs exactly
when the truth's cell has the lowest cost.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp

from hiacc_jax import search
from hiacc_jax.config import LOSS_FORMS, LMConfig, check_numeric_fields
from hiacc_jax.pose import Pose, PoseScale


def pose_loss(
    poses, gt_pose, lm_cfg: LMConfig, *, form: str = "reference", weights=(100.0, 100.0, 100.0)
):
    """Training loss over every iterate of the LM.

    ``form="reference"`` (the authors' code, spec §10): for every step ``k``
    ``L_k = w_lat·mean_B|ŝv_k − ŝv*| + w_lon·mean_B|ŝu_k − ŝu*| + w_θ·mean_B|θ̂_k − θ̂*|``, and the
    loss is the mean of ``L_k`` over the steps (normalised units; ``w_θ = 0`` when the heading is
    not estimated). ``form="sum"`` (the paper's Eq. 8): ``Σ_k mean_B (‖R̂_k − R*‖₁ + ‖t̂_k − t*‖₁)``
    with ``R`` the 3×3 rotation (spec §2.4) and ``t = (sv, 0, −su)`` in metres; ``weights`` is not
    used there. ``form="no_longitudinal"`` is ``"reference"`` with ``w_lon = 0`` (the
    supplementary's "Ours w/o Long" ablation).

    Args:
      poses: (B, S, 3) normalised pose after each step; gt_pose: (B, 3).
      weights: (w_lat, w_lon, w_θ); ``w_lon = 0`` is the paper's "without longitudinal" ablation.
    """
    if form not in LOSS_FORMS:
        raise ValueError(f"unknown loss form {form!r}; use one of {LOSS_FORMS}")
    err = poses - gt_pose[:, None, :]
    if form in ("reference", "no_longitudinal"):
        w_lat, w_lon, w_rot = weights
        if form == "no_longitudinal":
            w_lon = 0.0
        if not lm_cfg.active_dofs[2]:
            w_rot = 0.0
        per_step = (
            w_lat * jnp.mean(jnp.abs(err[..., 1]), axis=0)
            + w_lon * jnp.mean(jnp.abs(err[..., 0]), axis=0)
            + w_rot * jnp.mean(jnp.abs(err[..., 2]), axis=0)
        )
        return jnp.mean(per_step)
    scale = PoseScale.of(lm_cfg).as_array(poses.dtype, heading_unit="rad", xp=jnp)
    p, g = poses * scale, gt_pose[:, None, :] * scale
    t_err = jnp.abs(p[..., 1] - g[..., 1]) + jnp.abs(p[..., 0] - g[..., 0])  # (sv, −su) components

    def rot(h):
        c, s = jnp.cos(h), jnp.sin(h)
        return jnp.stack([c, -s, s, c, jnp.ones_like(c)], axis=-1)  # the non-constant entries

    r_err = jnp.sum(jnp.abs(rot(p[..., 2]) - rot(g[..., 2])), axis=-1)
    return jnp.sum(jnp.mean(t_err + r_err, axis=0))


@dataclass(frozen=True)
class DenseLoss:
    """Static settings of the dense loss (hashable; from :class:`~hiacc_jax.config.TrainConfig`'s
    ``dense_loss_*`` fields by :meth:`from_train`).

    Attributes:
      weight: the dense term's weight next to the paper's iterate loss (> 0 here; 0 = no dense
        loss, the paper exactly: then no DenseLoss is built).
      temperature: τ of the softmax over ``−cost/τ`` (cost units: the LM's level cost, ``2 − 2
        cos`` in [0, 4] without confidences).
      sigma_m, sigma_deg: the target's spread in lon/lat metres and heading degrees; 0 = the
        nearest cell only (a one-hot target).
      level: the feature level the cost volume is computed on (the dense search's level).
      heading_step_deg, subpixel: the search grid (:class:`hiacc_jax.search.SearchConfig`).
    """

    weight: float = 1.0
    temperature: float = 0.02
    sigma_m: float = 1.0
    sigma_deg: float = 1.0
    level: int = 0
    heading_step_deg: float = 1.0
    subpixel: int = 1

    def __post_init__(self):
        check_numeric_fields(
            self,
            {
                "weight": "(0, inf)",
                "temperature": "(0, inf)",
                "sigma_m": "[0, inf)",
                "sigma_deg": "[0, inf)",
                "level": "[0, inf)",
                "heading_step_deg": "(0, inf)",
                "subpixel": "[1, inf)",
            },
        )

    @classmethod
    def from_train(cls, cfg) -> DenseLoss | None:
        """The dense loss of a TrainConfig, or None when ``dense_loss_weight == 0``."""
        if cfg.dense_loss_weight == 0:
            return None
        return cls(
            weight=float(cfg.dense_loss_weight),
            temperature=float(cfg.dense_loss_temperature),
            sigma_m=float(cfg.dense_loss_sigma_m),
            sigma_deg=float(cfg.dense_loss_sigma_deg),
            level=int(cfg.dense_loss_level),
            heading_step_deg=float(cfg.dense_loss_heading_step_deg),
            subpixel=int(cfg.dense_loss_subpixel),
        )

    def search_config(self) -> search.SearchConfig:
        return search.SearchConfig(
            level=self.level, heading_step_deg=self.heading_step_deg, subpixel=self.subpixel
        )


def dense_target(grid: Pose, valid, truth: Pose, sigma_m: float, sigma_deg: float):
    """The soft target ``t`` (same shape as ``valid``; sums to 1 over the valid cells, 0 elsewhere)
    around the metric ``truth`` (scalar fields) on the cost volume's ``grid`` (Pose, fields of the
    volume's shape). A zero sigma puts all the weight on the nearest valid cell(s) in that DoF;
    no valid cell: all zeros."""

    # A zero sigma is a tiny one: the softmax then keeps only the nearest cell(s).
    s_m, s_deg = max(sigma_m, 1e-3), max(sigma_deg, 1e-3)
    e = 0.5 * (((grid.lon_m - truth.lon_m) ** 2 + (grid.lat_m - truth.lat_m) ** 2) / s_m**2
               + ((grid.heading_deg - truth.heading_deg) / s_deg) ** 2)
    logits = jnp.where(valid, -e, -jnp.inf)
    flat = jax.nn.softmax(jnp.where(jnp.any(valid), logits, 0.0).reshape(-1))
    return jnp.where(valid, flat.reshape(valid.shape), 0.0)


def dense_pose_loss(cost, valid, target, temperature: float):
    """Cross-entropy ``−Σ t log softmax(−cost/τ)`` over the valid cells of one cost volume.

    Args:
      cost: (n_h, n_v, n_u) the LM level cost (any finite value where not valid);
      valid: same shape, bool; target: same shape, the target distribution (0 where not valid).
    Returns ``(loss (), ok ())``: ``ok`` False (and loss 0) when no cell is valid.
    """
    ok = jnp.any(valid)
    logits = jnp.where(valid, -jnp.where(valid, cost, 0.0) / temperature, -jnp.inf)
    logp = jax.nn.log_softmax(jnp.where(ok, logits, 0.0).reshape(-1)).reshape(cost.shape)
    loss = -jnp.sum(jnp.where(valid, target * logp, 0.0))
    return jnp.where(ok, loss, 0.0), ok


def dense_loss_batch(sat_feat, grd_feat, K, gt_pose, grd_image_hw, sat_extent_m,
                     lm_cfg: LMConfig, dense: DenseLoss, grd_conf=None):
    """The batch mean of :func:`dense_pose_loss` on each sample's dense cost volume.

    Args:
      sat_feat: (B, A, A, C) satellite features of ``dense.level`` (prior-aligned tiles);
      grd_feat: (B, H, W, C) ground features of that level; K: (B, 3, 3) at ``grd_image_hw``;
      gt_pose: (B, 3) normalised truth; grd_conf: (B, H, W, 1) when ``lm_cfg.use_confidence``.
    Returns ``(loss (), n_ok ())``: the mean over samples with a valid cell, and their number.
    """
    scfg = dense.search_config()
    scale = PoseScale.of(lm_cfg)
    truth = Pose.from_normalized(gt_pose, scale)

    def one(sf, gf, k, lon, lat, hd, gc):
        dc = search.dense_cost(sf, gf, k, grd_image_hw, sat_extent_m, lm_cfg, scfg, gc)
        t = dense_target(dc.grid, dc.valid, Pose(lon, lat, hd), dense.sigma_m, dense.sigma_deg)
        t = jax.lax.stop_gradient(t)
        return dense_pose_loss(dc.cost, dc.valid, t, dense.temperature)

    conf_axis = None if grd_conf is None else 0
    losses, ok = jax.vmap(one, in_axes=(0, 0, 0, 0, 0, 0, conf_axis))(
        sat_feat, grd_feat, K, truth.lon_m, truth.lat_m, truth.heading_deg, grd_conf
    )
    n_ok = jnp.sum(ok)
    return jnp.sum(losses) / jnp.maximum(n_ok, 1), n_ok


__all__ = ["DenseLoss", "dense_loss_batch", "dense_pose_loss", "dense_target", "pose_loss"]
