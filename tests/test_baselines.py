"""The fine-grained retrieval baseline (hiacc_jax.baselines.retrieval; Table 1 setting)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hiacc_jax import geometry
from hiacc_jax.baselines import retrieval as ret
from hiacc_jax.config import LMConfig, ModelConfig, UNetConfig
from hiacc_jax.models.localizer import init_model
from hiacc_jax.pose import Pose

SAT, GRD = 64, (32, 128)


def test_candidate_grid_and_nearest():
    g = ret.candidate_grid(4)
    assert g.shape == (16, 2)
    np.testing.assert_allclose(sorted(set(g[:, 0].tolist())), [-0.75, -0.25, 0.25, 0.75])
    assert np.all(g[:4, 0] == -0.75) and np.all(np.diff(g[:4, 1]) > 0)
    idx = ret.nearest_candidate(jnp.asarray(g), jnp.asarray([[0.3, -0.9], [-0.1, 0.6]]))
    np.testing.assert_array_equal(g[np.asarray(idx)], [[0.25, -0.75], [-0.25, 0.75]])
    assert ret.candidate_grid(7).shape == (49, 2)
    with pytest.raises(ValueError, match="grid"):
        ret.RetrievalConfig(grid=1)


def test_soft_margin_triplet_by_hand():
    sims = jnp.asarray([0.2, 0.9, 0.5])
    got = float(ret.soft_margin_triplet(sims, jnp.asarray(1), 10.0))
    expect = (np.log1p(np.exp(10 * (0.2 - 0.9))) + np.log1p(np.exp(10 * (0.5 - 0.9)))) / 2
    assert got == pytest.approx(expect, rel=1e-5)
    # a negative above the positive costs more than one below it
    assert float(ret.soft_margin_triplet(sims, jnp.asarray(0), 10.0)) > got


def test_satellite_patch_descriptor_finds_a_marked_candidate():
    """A feature bump at one candidate's patch makes that candidate's descriptor the closest to
    a query carrying the bump's channel profile."""
    cfg = LMConfig()
    rcfg = ret.RetrievalConfig(grid=4, patch_m=10.0, levels=(0,))
    A, C = 64, 4
    rng = np.random.default_rng(0)
    base = rng.uniform(0.0, 0.1, (A, A, C)).astype(np.float32)
    cands = ret.candidate_grid(4)
    target = 6
    pose_m = np.array([cands[target, 0] * 20, cands[target, 1] * 20, 0.0], np.float32)
    mpp = 100.0 / A
    u, v = np.asarray(
        Pose.from_geometry(jnp.asarray(pose_m)).camera_px(mpp, geometry.satellite_origin_px(A))
    )
    r = int(5.0 / mpp)
    base[int(v) - r : int(v) + r, int(u) - r : int(u) + r] += np.array([0, 0, 1, 0], np.float32)
    d_sat = ret.satellite_descriptors({0: jnp.asarray(base)}, cands, 100.0, cfg, rcfg)
    assert d_sat.shape == (16, C)
    np.testing.assert_allclose(jnp.linalg.norm(d_sat, axis=-1), 1.0, rtol=1e-5)
    query = jnp.asarray([0.05, 0.05, 1.0, 0.05])
    assert int(jnp.argmax(d_sat @ (query / jnp.linalg.norm(query)))) == target


@pytest.mark.slow
def test_retrieval_training_step_lowers_the_loss(tiny_batch):
    sat, grd, K = tiny_batch
    mc = ModelConfig(unet=UNetConfig.compact(16), lm=LMConfig(n_iters=1))
    rcfg = ret.RetrievalConfig(grid=4)
    train_step, forward, tx = ret.make_steps(mc, rcfg, 1e-2)
    params = init_model(mc, jax.random.PRNGKey(0))["params"]
    batch = {
        "sat": sat,
        "grd": grd,
        "K": K,
        "pose": jnp.asarray([[0.6, -0.6, 0.0], [-0.3, 0.2, 0]]),
    }
    opt_state = tx.init(params)
    losses = []
    for _ in range(3):
        params, opt_state, loss = train_step(params, opt_state, batch)
        losses.append(float(loss))
    assert losses[-1] < losses[0]
    out = forward(params, sat, grd, K, None)
    cands = ret.candidate_grid(4)
    assert out["pose"].shape == (2, 3) and out["poses"].shape == (2, 1, 3)
    for p in np.asarray(out["pose"]):
        assert p[2] == 0.0 and np.min(np.abs(cands - p[:2]).sum(-1)) < 1e-6
