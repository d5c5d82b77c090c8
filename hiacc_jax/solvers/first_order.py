"""First-order and learned pose optimizers of the paper's optimizer ablation (Table 4; spec §9).

They replace the Levenberg-Marquardt step of :mod:`hiacc_jax.lm` inside the same coarse-to-fine
schedule (``LMConfig.schedule``, ``levels``, ``n_iters``) and see the same bottom-half, horizon-
masked inputs, but **without** the re-normalisation of spec §7.1-2 (they get the globally
normalised network features):

* ``"sgd"``:  ``r = F_s2g(ξ) − F_g``, ``g_k = Σ_{p,c} 2·r·∂F_s2g/∂ξ_k``, ``ξ ← ξ − lr·g``
  (``lr = 0.01``).
* ``"adam"``: the same ``g``; ``m ← β1·m + (1−β1)·g``, ``v ← β2·v + (1−β2)·g²``,
  ``m̂ = m/(1−β1^(t+1))``, ``v̂ = v/(1−β2^(t+1))``, ``ξ ← ξ − lr·m̂/(√v̂ + ε)`` with ``t`` the step
  index (0, 1, ..., S−1) and ``m = v = 0`` before step 0; β1 = 0.9, β2 = 0.999, ε = 1e-8.
  The reference computes ``t = iter·L + level``, which equals the step index in the
  iteration-first schedule and repeats indices in the level-first one (spec §14.8); here ``t``
  is always the step index.
* ``"net"`` (the paper's "Net", reference ``NNrefine``): ``x = ReLU(F_s2g(ξ) − F_g)`` (Hc, W, C),
  3×3 convolution with bias C→64 (zero padding 1), spatial mean, ReLU, Linear 64→16, ReLU,
  Linear 16→3, tanh; ``ξ ← ξ + Δ``. One network per feature level (the reference picks it by the
  channel count, which is one per level here); weights are model parameters trained end to end.

``F_s2g`` and its pose derivative come from :func:`hiacc_jax.lm.normal_equations` with
``renormalize=False`` (``g = Jᵀr``, so the SGD/ADAM gradient is ``2·g``). No reset rule is
applied (the reference applies none for these optimizers). Fixed degrees of freedom
(``LMConfig.active_dofs``) get a zero update. A step with no valid pixel or a non-finite
gradient/update leaves the pose unchanged and sets the :mod:`hiacc_jax.lm` status bits, exactly
as the LM does; nothing raises inside ``jit``.

The result is an :class:`hiacc_jax.lm.LMResult`, so training, evaluation and the notebooks
treat every optimizer alike (``hessian`` holds the undamped Gauss-Newton ``JᵀJ`` at each step's
input pose, ``gradient`` ``Jᵀr``; both are diagnostics the first-order methods do not use).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from hiacc_jax import constants, geometry, lm, warp
from hiacc_jax.config import OPTIMIZERS, LMConfig
from hiacc_jax.pose import PoseScale

#: Hidden widths of the "Net" refiner (reference ``NNrefine``).
NET_CONV_OUT = 64
NET_HIDDEN = 16


@dataclass(frozen=True)
class FirstOrderConfig:
    """Hyper-parameters of SGD and ADAM (spec §9; reference defaults)."""

    learning_rate: float = 0.01
    beta1: float = 0.9
    beta2: float = 0.999
    eps: float = 1e-8


class _Carry(NamedTuple):
    pose: jax.Array  # (3,)
    m: jax.Array  # (3,) ADAM first moment
    v: jax.Array  # (3,) ADAM second moment
    t: jax.Array  # () int32 step index


# ----------------------------------------------------------------------------------------------
# Update rules (pure, one sample)


def sgd_update(grad, learning_rate: float = 0.01):
    """``Δ = −lr·g`` (spec §9)."""
    return -learning_rate * grad


def adam_update(grad, m, v, t, cfg: FirstOrderConfig = FirstOrderConfig()):
    """One bias-corrected ADAM update (spec §9). ``t`` is the 0-based step index.

    Returns ``(delta, m_new, v_new)``. The square root is guarded so a zero second moment (a
    degree of freedom whose gradient is exactly 0) gives a zero update and a finite gradient.
    """
    m_new = cfg.beta1 * m + (1.0 - cfg.beta1) * grad
    v_new = cfg.beta2 * v + (1.0 - cfg.beta2) * grad * grad
    tt = (t + 1).astype(grad.dtype)
    m_hat = m_new / (1.0 - cfg.beta1**tt)
    v_hat = v_new / (1.0 - cfg.beta2**tt)
    positive = v_hat > 0
    root = jnp.where(positive, jnp.sqrt(jnp.where(positive, v_hat, 1.0)), 0.0)
    return -cfg.learning_rate * m_hat / (root + cfg.eps), m_new, v_new


def init_net_params(rng, channels: int) -> dict:
    """Parameters of one "Net" refiner for ``channels`` input channels.

    PyTorch's default initialisation (``U(−1/√fan_in, 1/√fan_in)`` for weights and biases), as
    the reference's ``nn.Conv2d``/``nn.Linear`` get. Layout: ``conv_w`` (3, 3, C, 64) HWIO,
    ``fc1_w`` (64, 16), ``fc2_w`` (16, 3) as ``x @ w``.
    """
    if channels < 1:
        raise ValueError(f"Net refiner needs >= 1 input channel, got {channels}")
    keys = jax.random.split(rng, 6)

    def uniform(key, shape, fan_in):
        bound = 1.0 / math.sqrt(fan_in)
        return jax.random.uniform(key, shape, jnp.float32, -bound, bound)

    fan_conv = 9 * channels
    return {
        "conv_w": uniform(keys[0], (3, 3, channels, NET_CONV_OUT), fan_conv),
        "conv_b": uniform(keys[1], (NET_CONV_OUT,), fan_conv),
        "fc1_w": uniform(keys[2], (NET_CONV_OUT, NET_HIDDEN), NET_CONV_OUT),
        "fc1_b": uniform(keys[3], (NET_HIDDEN,), NET_CONV_OUT),
        "fc2_w": uniform(keys[4], (NET_HIDDEN, 3), NET_HIDDEN),
        "fc2_b": uniform(keys[5], (3,), NET_HIDDEN),
    }


def net_update(params: dict, residual):
    """The "Net" update ``Δ`` (3,) in (−1, 1) from a residual map ``F_s2g − F_g`` (H, W, C)."""
    if residual.ndim != 3 or residual.shape[-1] != params["conv_w"].shape[2]:
        raise ValueError(
            f"Net refiner expects an (H, W, {params['conv_w'].shape[2]}) residual, got "
            f"{residual.shape}"
        )
    x = jax.nn.relu(residual)[None]
    y = jax.lax.conv_general_dilated(
        x,
        params["conv_w"].astype(x.dtype),
        window_strides=(1, 1),
        padding=((1, 1), (1, 1)),
        dimension_numbers=("NHWC", "HWIO", "NHWC"),
    )[0]
    y = y + params["conv_b"]
    h = jax.nn.relu(jnp.mean(y, axis=(0, 1)))
    h = jax.nn.relu(h @ params["fc1_w"] + params["fc1_b"])
    return jnp.tanh(h @ params["fc2_w"] + params["fc2_b"])


# ----------------------------------------------------------------------------------------------
# One step and the schedule (one sample)


def projected_residual(pose_norm, inp: lm.LevelInputs, cfg: LMConfig):
    """``F_s2g(ξ)·m − F_g`` over the used rows, (Hc, W, C) (no re-normalisation)."""
    Hc, W = inp.xyz_cam.shape[:2]
    pose_norm = jnp.asarray(pose_norm)
    pose_m = pose_norm * PoseScale.of(cfg).as_array(pose_norm.dtype, heading_unit="rad", xp=jnp)
    uv = geometry.sat_uv_from_ground_points(
        inp.xyz_cam.reshape(-1, 3), pose_m, inp.meters_per_pixel, inp.origin_px, cfg.camera_height_m
    )
    values, _ = warp.bilinear_sample(inp.sat_feat, uv, cfg.border)
    values = values.reshape(Hc, W, -1) * inp.below_horizon[..., None]
    return values - inp.grd_feat


def first_order_step(
    carry: _Carry,
    inp: lm.LevelInputs,
    cfg: LMConfig,
    optimizer: str,
    fo: FirstOrderConfig,
    net_params,
):
    """One SGD / ADAM / Net step at one level. Returns ``(carry, StepInfo)``."""
    pose = carry.pose
    H, g, cost, n_valid = lm.normal_equations(pose, inp, cfg)
    act = jnp.asarray(np.asarray(cfg.active_dofs), pose.dtype)
    m, v = carry.m, carry.v
    if optimizer == "sgd":
        delta = sgd_update(2.0 * g, fo.learning_rate)
    elif optimizer == "adam":
        grad = 2.0 * g * act
        delta, m_new, v_new = adam_update(grad, m, v, carry.t, fo)
    elif optimizer == "net":
        delta = net_update(net_params, projected_residual(pose, inp, cfg))
    else:
        raise ValueError(f"unknown optimizer {optimizer!r}; use one of {OPTIMIZERS[1:]}")
    delta = delta * act
    finite = jnp.all(jnp.isfinite(delta)) & jnp.all(jnp.isfinite(g))
    ok = finite & (n_valid > 0)
    delta = jnp.where(ok, delta, 0.0)
    if optimizer == "adam":
        m = jnp.where(ok, m_new, m)
        v = jnp.where(ok, v_new, v)
    status = jnp.where(n_valid == 0, lm.STATUS_NO_VALID_PIXELS, 0)
    status |= jnp.where(~finite, lm.STATUS_NONFINITE, 0)
    info = lm.StepInfo(cost, H, g, delta, n_valid, status.astype(jnp.int32))
    return _Carry(pose + delta, m, v, carry.t + 1), info


def optimize_pose_first_order(
    sat_feats,
    grd_feats,
    K_image,
    *,
    grd_image_hw: tuple[int, int],
    cfg: LMConfig,
    optimizer: str,
    sat_extent_m=constants.KITTI_SAT_METERS_PER_PIXEL * constants.KITTI_SAT_SIDE_PX,
    init_pose=None,
    net_params=None,
    first_order: FirstOrderConfig = FirstOrderConfig(),
) -> lm.LMResult:
    """The coarse-to-fine schedule of :func:`hiacc_jax.lm.optimize_pose` with an SGD, ADAM or
    Net step (module docstring). One sample.

    Args:
      sat_feats, grd_feats: per level (A_l, A_l, C_l) / (H_l, W_l, C_l), a ``{level: array}``
        mapping or a sequence indexed by level.
      K_image: (3, 3) intrinsics of the ground image of static size ``grd_image_hw``.
      cfg: the schedule, levels, ranges and geometry (``renormalize``, ``damping`` and ``reset``
        are not used).
      optimizer: ``"sgd"``, ``"adam"`` or ``"net"``.
      net_params: ``{level: params}`` of :func:`init_net_params` (``"net"`` only).
    Returns:
      :class:`hiacc_jax.lm.LMResult`.
    """
    if optimizer not in OPTIMIZERS[1:]:
        raise ValueError(f"unknown optimizer {optimizer!r}; use one of {OPTIMIZERS[1:]}")
    if optimizer == "net":
        if net_params is None:
            raise ValueError("optimizer='net' needs net_params ({level: init_net_params(...)})")
        missing = [lv for lv in cfg.levels if lv not in net_params]
        if missing:
            raise ValueError(f"net_params has no refiner for levels {missing}")
    sat_feats, grd_feats = lm.by_level(sat_feats), lm.by_level(grd_feats)
    lm.check_levels(sat_feats, grd_feats, cfg)
    plain = cfg.replace(renormalize=False, use_confidence=False)
    dtype = jnp.promote_types(jnp.result_type(sat_feats[cfg.levels[0]]), jnp.float32)
    init_pose = jnp.zeros(3, dtype) if init_pose is None else jnp.asarray(init_pose, dtype)
    bad_init = ~jnp.all(jnp.isfinite(init_pose))
    init_pose = jnp.where(bad_init, 0.0, init_pose)
    inputs = {
        level: lm.prepare_level(
            sat_feats[level], grd_feats[level], K_image, grd_image_hw, sat_extent_m, plain
        )
        for level in cfg.levels
    }

    def step(carry, level, _x):
        params = None if net_params is None else net_params[level]
        return first_order_step(carry, inputs[level], plain, optimizer, first_order, params)

    zeros = jnp.zeros(3, dtype)
    carry = _Carry(init_pose, zeros, zeros, jnp.asarray(0, jnp.int32))
    final, poses, infos = lm.run_schedule(step, carry, lambda c: c.pose, cfg)
    return lm.result_from_steps(final, poses, infos, bad_init, sat_extent_m, cfg)


def optimize_pose_first_order_batched(
    sat_feats,
    grd_feats,
    K_image,
    *,
    grd_image_hw,
    cfg,
    optimizer,
    sat_extent_m=None,
    init_pose=None,
    net_params=None,
    first_order=FirstOrderConfig(),
):
    """:func:`optimize_pose_first_order` ``vmap``-ped over a leading batch axis (``net_params``
    shared)."""
    sat_feats, grd_feats = lm.by_level(sat_feats), lm.by_level(grd_feats)
    _, sat_extent_m, init_pose = lm.batch_defaults(sat_feats, cfg, sat_extent_m, init_pose)

    def one(sf, gf, K, ext, init):
        return optimize_pose_first_order(
            sf,
            gf,
            K,
            grd_image_hw=grd_image_hw,
            cfg=cfg,
            optimizer=optimizer,
            sat_extent_m=ext,
            init_pose=init,
            net_params=net_params,
            first_order=first_order,
        )

    return jax.vmap(one)(sat_feats, grd_feats, K_image, sat_extent_m, init_pose)
