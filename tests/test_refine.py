"""Until-converged refinement and dense search + multi-start refinement on made scenes."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hiacc_jax import lm, refine, search
from hiacc_jax.config import LMConfig
from hiacc_jax.pose import Pose, PoseScale
from tests.search_scenes import EXTENT_M, consistent_scene, pooled_scene

CFG = LMConfig()
SCALE = PoseScale.of(CFG)


def _poses(n, seed):
    rng = np.random.default_rng(seed)
    return np.stack([rng.uniform(-20, 20, n), rng.uniform(-20, 20, n), rng.uniform(-10, 10, n)], -1)


def _stacked_scenes(sat_side, grd_hw, poses, make=consistent_scene):
    scenes = [make(sat_side, grd_hw, tuple(p), seed=i) for i, p in enumerate(poses)]
    sats = [jnp.stack([s[0][lvl] for s in scenes]) for lvl in range(3)]
    grds = [jnp.stack([s[1][lvl] for s in scenes]) for lvl in range(3)]
    return sats, grds, scenes[0][2]


def _errors(pose: Pose, truth):
    return np.abs(np.stack([np.asarray(x) for x in pose], -1) - truth)


def _recover(sat_side, grd_hw, search_level, n=10, seed=1, make=consistent_scene):
    truth = _poses(n, seed)
    sats, grds, K = _stacked_scenes(sat_side, grd_hw, truth, make)
    scfg = search.SearchConfig(level=search_level)
    rcfg = refine.RefineConfig()
    run = jax.jit(jax.vmap(
        lambda s, g: refine.search_and_refine(s, g, K, grd_hw, EXTENT_M, CFG, scfg, rcfg)
    ))
    r = run(sats, grds)
    return truth, r


def test_search_and_refine_recovers_poses_anywhere_in_region():
    """10 of 10 poses drawn over the whole ±20 m / ±10° region, to ≤ 0.2 m / 0.2 m / 0.2°."""
    truth, r = _recover(128, (64, 256), search_level=2)
    err = _errors(r.pose, truth)
    assert np.all(err[:, :2] <= 0.2) and np.all(err[:, 2] <= 0.2), err
    assert np.all(np.asarray(r.converged)) and not np.any(np.asarray(r.degenerate))
    assert not np.any(np.asarray(r.left_region))
    # Distinctive scenes: one clear minimum, before and after refinement.
    assert np.all(np.asarray(r.ambiguity) < 0.5) and np.all(np.asarray(r.refined_ambiguity) < 0.5)
    assert np.all(np.isfinite(np.asarray(r.candidate_dense_cost)[:, 0]))


@pytest.mark.slow
@pytest.mark.parametrize("make", [consistent_scene, pooled_scene], ids=["consistent", "pooled"])
def test_search_and_refine_full_resolution(make):
    """Sat 512², ground 256×1024, searched on the coarsest level (64², 1.57 m cells); also the
    render-then-pool scene of tests/lm_scenes.py (its cost minimum is not exactly the truth)."""
    truth, r = _recover(512, (256, 1024), search_level=0, make=make)
    err = _errors(r.pose, truth)
    assert np.all(err[:, :2] <= 0.2) and np.all(err[:, 2] <= 0.2), err


@pytest.fixture(scope="module")
def offset_scenes():
    truth = _poses(10, seed=2)
    truth = truth * np.array([0.5, 0.5, 0.5])  # keep the perturbed priors inside the region
    sats, grds, K = _stacked_scenes(128, (64, 256), truth)
    rng = np.random.default_rng(7)
    sign = rng.choice([-1.0, 1.0], size=truth.shape)
    start = truth + sign * np.array([2.0, 2.0, 3.0])  # 2 m / 2 m / 3° off
    return truth, start, sats, grds, K


@pytest.mark.parametrize("levels", [None, (0, 1, 2)])
def test_refine_alone_converges_from_offset_prior(offset_scenes, levels):
    truth, start, sats, grds, K = offset_scenes
    rcfg = refine.RefineConfig(levels=levels)
    lv = rcfg.levels_for(CFG)

    def one(s, g, x0):
        inputs = refine.prepare_inputs(s, g, K, (64, 256), EXTENT_M, CFG, lv)
        return refine.refine(x0, inputs, CFG, rcfg)

    x0 = jnp.asarray(Pose.from_array(start).to_normalized(SCALE), jnp.float32)
    res = jax.jit(jax.vmap(one))(sats, grds, x0)
    err = _errors(Pose.from_normalized(res.pose_norm, SCALE), truth)
    assert np.median(err[:, :2]) <= 0.2 and np.median(err[:, 2]) <= 0.2, err
    assert np.all(np.asarray(res.converged))
    # Accepted costs never rise (per level; +inf marks iterations after the stop).
    tr = np.asarray(res.cost_trace)
    for row in tr.reshape(-1, tr.shape[-1]):
        done = row[np.isfinite(row)]
        assert np.all(np.diff(done) <= 0), done
    # Converged by tolerance before max_steps on these easy cases.
    assert np.all(np.asarray(res.n_steps) < rcfg.max_steps * len(lv))


def test_refine_rejects_cost_increase_and_recovers():
    """A huge initial step (λ tiny) from far off is rejected, not taken: the cost never rises and
    λ grows until a step is accepted."""
    sats, grds, K = consistent_scene(128, (64, 256), (3.0, -2.0, 4.0), seed=4)
    inp = lm.prepare_level(sats[2], grds[2], K, (64, 256), EXTENT_M, CFG)
    rcfg = refine.RefineConfig(lambda_init=1e-9, max_steps=40)
    x0 = jnp.asarray(Pose(15.0, 8.0, 8.0).to_normalized(SCALE), jnp.float32)
    pose, cost, n, n_acc, conv, trace, _ = jax.jit(
        lambda x: refine.refine_level(x, inp, CFG, rcfg)
    )(x0)
    c0 = float(lm.normal_equations(x0, inp, CFG)[2])
    tr = np.asarray(trace)[: int(n)]
    assert np.all(np.diff(np.concatenate([[c0], tr])) <= 0)
    assert int(n_acc) < int(n)  # some steps were rejected
    assert float(cost) < c0


@pytest.mark.parametrize("overlap", [False, True])
def test_residual_vector_matches_lm_cost(overlap):
    sats, grds, K = consistent_scene(128, (64, 256), (3.0, -2.0, 4.0), seed=4)
    cfg = dataclasses.replace(CFG, overlap_norm=overlap)
    grd = grds[1] + 0.02 * jnp.asarray(np.random.default_rng(1).normal(size=grds[1].shape))
    inp = lm.prepare_level(sats[1], grd.astype(jnp.float32), K, (64, 256), EXTENT_M, cfg)
    for p in ((0.0, 0.0, 0.0), (3.0, -2.0, 4.0), (-11.0, 7.0, -6.0), (19.0, -18.0, 9.0)):
        xi = jnp.asarray(Pose(*p).to_normalized(SCALE), jnp.float32)
        e = refine.residual_vector(xi, inp, cfg)
        want = float(lm.normal_equations(xi, inp, cfg)[2])
        assert float(jnp.sum(e * e)) == pytest.approx(want, rel=1e-5, abs=1e-6)
