"""Pose uncertainty: the Laplace covariance of the LM's solution and its calibration.

With the residual ``e`` of the finest step's level at the final pose, ``H = JᵀWJ`` (the undamped
Gauss-Newton Hessian w.r.t. the normalised pose ξ) and ``σ² = cost / (N_valid·C − k)`` (``k``
estimated DoF), the normalised covariance is ``κ·σ²·H⁻¹`` on the estimated DoF (zero rows/columns
for fixed ones), converted to (m, m, deg) with the diagonal Jacobian ``diag(PoseScale)`` of the
unit change; every array is in :data:`~hiacc_jax.pose.POSE_ORDER` = (lon, lat, heading).
``κ = covariance_scale`` is a calibration factor (1 = the plain Laplace value;
:func:`calibrate_covariance_scale` fits it on a validation split so that 95 % of the errors fall
inside the 95 % ellipsoid). Neighbouring feature pixels are strongly correlated, so the plain
value is overconfident and κ is typically large.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from hiacc_jax.pose import PoseScale

#: 95 % quantiles of χ² with 1, 2, 3 degrees of freedom.
CHI2_95 = {1: 3.841458820694124, 2: 5.991464547107979, 3: 7.814727903251178}


def laplace_covariance(H, cost, n_valid, n_channels: int, active, kappa, scale: PoseScale):
    """κ·σ²·H⁻¹ in metric units, for one sample (traceable).

    Args:
      H: (3, 3) Gauss-Newton Hessian JᵀWJ w.r.t. ξ at the final pose (POSE_ORDER).
      cost: () Σ w‖e‖² there; n_valid: () pixels that contributed; n_channels: C.
      active: (3,) bool, the estimated DoF (POSE_ORDER).
      kappa: () calibration factor; scale: metric size of one normalised unit.
    Returns:
      (covariance (3, 3) in (m, m, deg), NaN unless ``pd`` and ``n_valid > 0``;
      pd () whether H is positive definite on the estimated DoF).
    """
    act = jnp.asarray(np.asarray(active, np.float32))
    mask = act[:, None] * act[None, :]
    H_act = H * mask + jnp.diag(1.0 - act)
    eig = jnp.linalg.eigvalsh(H_act)
    pd = jnp.all(jnp.isfinite(H_act)) & (eig[0] > 1e-9 * jnp.maximum(eig[-1], 1e-30))
    dof = jnp.maximum(n_valid.astype(H.dtype) * n_channels - float(np.sum(active)), 1.0)
    sigma2 = cost / dof
    H_inv = jnp.linalg.inv(jnp.where(pd, H_act, jnp.eye(3, dtype=H.dtype)))
    cov_norm = kappa * sigma2 * H_inv * mask
    J = jnp.asarray(np.diag(scale.as_array()))  # ξ -> (m, m, deg)
    cov = J @ cov_norm @ J.T
    return jnp.where(pd & (n_valid > 0), 0.5 * (cov + cov.T), jnp.nan), pd


def mahalanobis_sq(errors, covariance, active=(True, True, True)) -> np.ndarray:
    """Squared Mahalanobis distances (N,) of errors (N, 3) under covariances (N, 3, 3), over the
    ``active`` components only. Errors, covariances and ``active`` share one order and units:
    :data:`~hiacc_jax.pose.POSE_ORDER` (m, m, deg) for a :class:`LocalizationResult`."""
    errors, covariance = np.asarray(errors, np.float64), np.asarray(covariance, np.float64)
    idx = np.flatnonzero(np.asarray(active, bool))
    e = errors[:, idx]
    C = covariance[:, idx][:, :, idx]
    return np.einsum("ni,ni->n", e, np.linalg.solve(C, e[..., None])[..., 0])


def coverage_95(errors, covariance, active=(True, True, True)) -> float:
    """Fraction of errors inside the 95 % ellipsoid (χ² quantile with len(active) DoF)."""
    d2 = mahalanobis_sq(errors, covariance, active)
    return float(np.mean(d2 <= CHI2_95[int(np.sum(active))]))


def calibrate_covariance_scale(errors, covariance, active=(True, True, True)) -> float:
    """κ such that scaling the covariances by κ puts exactly 95 % of the errors inside the 95 %
    ellipsoid: κ = quantile_0.95(d²) / χ²_0.95. Fit it on a validation split."""
    d2 = mahalanobis_sq(errors, covariance, active)
    if not np.all(np.isfinite(d2)) or d2.size < 20:
        raise ValueError(
            f"need >= 20 finite Mahalanobis distances to calibrate, got {d2.size} "
            f"({int(np.sum(~np.isfinite(d2)))} not finite)"
        )
    return float(np.quantile(d2, 0.95) / CHI2_95[int(np.sum(active))])
