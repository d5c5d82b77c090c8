"""The training losses (hiacc_jax.losses): the reference form by hand, the paper's Eq. 8, the
loss without the longitudinal term."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest

from hiacc_jax.config import LMConfig
from hiacc_jax.losses import pose_loss


def test_pose_loss_reference_form_by_hand():
    poses = jnp.asarray([[[0.1, 0.2, 0.3], [0.0, 0.0, 0.0]]])  # B=1, S=2
    gt = jnp.zeros((1, 3))
    # step 0: 100·(0.2 + 0.1 + 0.3) = 60; step 1: 0 -> mean 30
    assert float(pose_loss(poses, gt, LMConfig())) == pytest.approx(30.0, rel=1e-6)
    # heading not estimated: its term drops out
    no_heading = LMConfig(estimate_heading=False)
    assert float(pose_loss(poses, gt, no_heading)) == pytest.approx(15.0, rel=1e-6)
    # no longitudinal term (ablation): 100·(0.2 + 0.3) / 2
    no_lon = pose_loss(poses, gt, LMConfig(), weights=(100, 0, 100))
    assert float(no_lon) == pytest.approx(25.0, rel=1e-6)
    # the sum form in metres and rotation-matrix entries
    t = 0.2 * 20 + 0.1 * 20
    h = np.radians(3.0)
    r = 2 * abs(np.cos(h) - 1) + 2 * abs(np.sin(h))
    assert float(pose_loss(poses, gt, LMConfig(), form="sum")) == pytest.approx(t + r, rel=1e-5)
    with pytest.raises(ValueError):
        pose_loss(poses, gt, LMConfig(), form="bogus")


def test_loss_without_longitudinal_term():
    rng = np.random.default_rng(0)
    poses = jnp.asarray(rng.normal(size=(4, 6, 3)).astype(np.float32))
    gt = jnp.asarray(rng.normal(size=(4, 3)).astype(np.float32))
    cfg = LMConfig()
    a = pose_loss(poses, gt, cfg, form="no_longitudinal")
    b = pose_loss(poses, gt, cfg, form="reference", weights=(100.0, 0.0, 100.0))
    assert float(a) == pytest.approx(float(b), rel=1e-6)
    moved = poses.at[..., 0].add(5.0)  # only the longitudinal component
    assert float(pose_loss(moved, gt, cfg, form="no_longitudinal")) == pytest.approx(
        float(a), rel=1e-6
    )
    assert float(pose_loss(moved, gt, cfg)) > float(pose_loss(poses, gt, cfg)) + 1.0
