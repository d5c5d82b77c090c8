"""Training losses over the LM's iterates (spec §10; the paper's Eq. 8 and its ablation).

Pure JAX: poses are normalised ``ξ = (ŝu, ŝv, θ̂)`` (:data:`hiacc_jax.pose.POSE_ORDER`); the
metric form of Eq. 8 uses :class:`hiacc_jax.pose.PoseScale`.
"""

from __future__ import annotations

import jax.numpy as jnp

from hiacc_jax.config import LOSS_FORMS, LMConfig
from hiacc_jax.pose import PoseScale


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


__all__ = ["pose_loss"]
