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


# ----------------------------------------------------------------------------------------------
# The dense loss (beyond the paper)


def _grid(n_h=3, n=5, step_m=1.0, step_deg=2.0):
    from hiacc_jax.pose import Pose

    h, v, u = np.meshgrid(np.arange(n_h) - n_h // 2, np.arange(n) - n // 2,
                          np.arange(n) - n // 2, indexing="ij")
    return Pose(jnp.asarray(u * step_m, jnp.float32), jnp.asarray(-v * step_m, jnp.float32),
                jnp.asarray(h * step_deg, jnp.float32))


def test_dense_target_sums_to_one_and_peaks_at_the_truth():
    from hiacc_jax.losses import dense_target
    from hiacc_jax.pose import Pose

    grid = _grid()
    valid = jnp.ones(grid.lon_m.shape, bool).at[0, 0, 0].set(False)
    truth = Pose(1.2, -0.9, 1.6)
    t = dense_target(grid, valid, truth, 1.0, 1.0)
    assert float(jnp.sum(t)) == pytest.approx(1.0, rel=1e-5) and float(t[0, 0, 0]) == 0.0
    # the nearest cell (lon 1, lat -1, heading 2) holds the largest weight
    assert np.unravel_index(int(jnp.argmax(t)), t.shape) == (2, 3, 3)
    one_hot = dense_target(grid, valid, truth, 0.0, 0.0)
    assert float(one_hot[2, 3, 3]) == pytest.approx(1.0) and float(jnp.sum(one_hot)) == 1.0
    assert float(jnp.sum(dense_target(grid, jnp.zeros_like(valid), truth, 1.0, 1.0))) == 0.0


@pytest.mark.parametrize("sigma", [0.0, 1.0])
def test_dense_loss_is_minimal_when_the_truths_cell_has_the_lowest_cost(sigma):
    """A hand-made cost volume: over every placement of the same costs (the lowest one moved to
    each cell in turn), the loss is smallest when the lowest cost sits on the truth's cell."""
    from hiacc_jax.losses import dense_pose_loss, dense_target
    from hiacc_jax.pose import Pose

    grid = _grid()
    valid = jnp.ones(grid.lon_m.shape, bool)
    truth = Pose(0.0, 0.0, 0.0)  # cell (1, 2, 2)
    t = dense_target(grid, valid, truth, sigma, sigma)
    rng = np.random.default_rng(0)
    base = rng.uniform(0.6, 0.7, grid.lon_m.shape).astype(np.float32)
    base.flat[np.argmin(base)] = 0.3  # one clear minimum
    lo = int(np.argmin(base))
    losses = []
    for cell in range(base.size):
        c = base.copy().reshape(-1)
        c[[lo, cell]] = c[[cell, lo]]
        losses.append(float(dense_pose_loss(jnp.asarray(c.reshape(base.shape)), valid, t, 0.02)[0]))
    truth_cell = int(np.ravel_multi_index((1, 2, 2), base.shape))
    assert int(np.argmin(losses)) == truth_cell
    assert losses[truth_cell] < sorted(losses)[1]
    # invalid cells do not count, whatever their cost; no valid cell: loss 0 and not ok
    inf_cost = jnp.asarray(base).at[0, 0, 0].set(jnp.inf)
    few = valid.at[0, 0, 0].set(False)
    loss, ok = dense_pose_loss(inf_cost, few, dense_target(grid, few, truth, sigma, sigma), 0.02)
    assert np.isfinite(float(loss)) and bool(ok)
    loss, ok = dense_pose_loss(jnp.asarray(base), jnp.zeros_like(valid), t, 0.02)
    assert float(loss) == 0.0 and not bool(ok)


def test_dense_loss_settings_from_the_train_config():
    from hiacc_jax.config import TrainConfig
    from hiacc_jax.losses import DenseLoss

    assert DenseLoss.from_train(TrainConfig()) is None  # weight 0: the paper's loss exactly
    d = DenseLoss.from_train(TrainConfig(dense_loss_weight=0.5, dense_loss_temperature=0.1))
    assert d.weight == 0.5 and d.temperature == 0.1 and d.search_config().level == 0
    with pytest.raises(ValueError, match="dense_loss_temperature"):
        TrainConfig(dense_loss_temperature=0.0)
    with pytest.raises(ValueError, match="temperature"):
        DenseLoss(temperature=-1.0)
