"""``localize`` with the dense search and the until-converged refinement (issue 12), through the
public API with raw RGB features (``Localizer.raw_rgb()``) on a textured plane in the KITTI
layout: region-wide recovery, convergence of the default options from a nearby prior,
chunking, NaN-freedom, degenerate and ambiguous tiles, export."""

from __future__ import annotations

import numpy as np
import pytest

from hiacc_jax import inference as I
from hiacc_jax.pose import Pose
from hiacc_jax.search import SearchConfig
from tests.search_scenes import periodic_texture, rgb_scene

DENSE = I.InferenceOptions(search="dense")
FULL = (512, (256, 1024))  # the benchmark's sizes: sat 512², ground 256×1024
SMALL = (128, (64, 256))


def _take(r, idx):
    """The samples ``idx`` of a LocalizationResult."""
    import dataclasses

    return I.LocalizationResult(
        **{f.name: _index(getattr(r, f.name), idx) for f in dataclasses.fields(r)}
    )


def _index(x, idx):
    return Pose(*(f[idx] for f in x)) if isinstance(x, Pose) else x[idx]


def _truths(n, seed):
    rng = np.random.default_rng(seed)
    return np.stack(
        [rng.uniform(-20, 20, n), rng.uniform(-20, 20, n), rng.uniform(-10, 10, n)], -1
    ).astype(np.float32)


@pytest.fixture(scope="module")
def full_scene():
    """Ten poses over the whole ±20 m / ±10° region at full resolution (raw RGB pooled to the
    levels; at smaller sizes the render-then-pool cost has its minimum up to 0.5° off the truth,
    measured, so this check needs the real sizes; the search itself is fast there)."""
    truth = _truths(10, seed=1)
    sat, grd, K = rgb_scene(truth, *FULL)
    # an 11th sample: a texture repeating along the road (+u) every 32 px (6.3 m)
    sat_p, grd_p, _ = rgb_scene(PERIODIC_TRUTH, *FULL, tex=periodic_texture(FULL[0], 32))
    sat, grd = np.concatenate([sat, sat_p]), np.concatenate([grd, grd_p])
    r = I.Localizer.raw_rgb().localize(sat, grd, K, options=DENSE)  # prior 0: the tile centre
    return truth, sat, grd, K, r


PERIODIC_TRUTH = np.array([[3.0, 2.0, 0.0]], np.float32)


def test_dense_search_recovers_every_pose_in_the_region(full_scene):
    truth, _, _, _, r = full_scene
    r = _take(r, slice(0, 10))
    err = np.abs(r.pose.as_array() - truth)
    assert np.all(err[:, :2] <= 0.2) and np.all(err[:, 2] <= 0.2), err
    assert r.converged.all() and not r.degenerate.any() and not r.left_map.any()
    k = DENSE.search_config.top_k
    assert r.candidates.lon_m.shape == (10, k) and r.candidate_dense_cost.shape == (10, k)
    # the best dense candidate already lies near the truth (coarse level: 1.57 m cells)
    best = r.candidates.as_array()[:, 0]
    assert np.all(np.abs(best - truth)[:, :2] <= 2.0) and np.all(np.abs(best - truth)[:, 2] <= 5)
    assert np.all(np.diff(r.candidate_dense_cost, axis=1) >= 0)  # best first
    assert np.all((r.ambiguity >= 0) & (r.ambiguity < 0.5))  # distinctive: one clear minimum
    assert np.all(np.isfinite(r.covariance)) and np.all(np.isfinite(r.cost))
    # the recorded steps: accepted costs never rise, the last recorded pose is the result
    for i in range(10):
        c = r.step_cost[i][np.isfinite(r.step_cost[i])]
        assert np.all(np.diff(c) <= 1e-7)
    np.testing.assert_allclose(r.poses.as_array()[:, -1], r.pose.as_array(), atol=1e-5)


def test_default_options_converge_from_a_nearby_prior(full_scene):
    """From a prior 2 m / 2 m / 3° off, ``InferenceOptions()`` (no search) converges to
    ≤ 0.2 m median, by tolerance, never accepting a cost increase."""
    truth, sat, grd, K, _ = full_scene
    sat, grd = sat[:10], grd[:10]
    rng = np.random.default_rng(7)
    prior = truth + rng.choice([-1.0, 1.0], size=truth.shape) * np.array([2.0, 2.0, 3.0])
    prior = np.clip(prior, [-20, -20, -10], [20, 20, 10]).astype(np.float32)
    loc = I.Localizer.raw_rgb()
    r = loc.localize(sat, grd, K, Pose.from_array(prior))
    err = np.abs(r.pose.as_array() - truth)
    assert np.median(err[:, :2]) <= 0.2 and np.median(err[:, 2]) <= 0.2, err
    assert r.converged.all()
    max_steps = I.InferenceOptions().refine_config.max_steps
    n_levels = len(loc.config.lm.levels)
    assert np.all(r.n_steps < max_steps * n_levels)
    assert r.step_cost.shape == (10, max_steps * n_levels)
    for row in r.step_cost.reshape(10 * n_levels, max_steps):  # per level: costs comparable
        c = row[np.isfinite(row)]
        assert np.all(np.diff(c) <= 1e-7), c
    assert r.candidates.lon_m.shape == (10, 0) and np.all(np.isnan(r.ambiguity))


@pytest.fixture(scope="module")
def small_scene():
    truth = _truths(3, seed=3)
    sat, grd, K = rgb_scene(truth, *SMALL)
    return truth, sat, grd, K


def test_chunked_search_equals_unchunked(small_scene):
    _, sat, grd, K = small_scene
    loc = I.Localizer.raw_rgb()
    a = loc.localize(sat, grd, K, options=DENSE.replace(search_config=SearchConfig(chunk=1)))
    b = loc.localize(sat, grd, K, options=DENSE.replace(search_config=SearchConfig(chunk=0)))
    np.testing.assert_allclose(a.candidate_dense_cost, b.candidate_dense_cost, rtol=1e-5)
    np.testing.assert_allclose(a.candidates.as_array(), b.candidates.as_array(), atol=1e-5)
    np.testing.assert_allclose(a.pose.as_array(), b.pose.as_array(), atol=1e-4)


def test_never_nan_and_a_blank_tile_is_degenerate(small_scene):
    _, sat, grd, K = small_scene
    loc = I.Localizer.raw_rgb()
    blank = np.full_like(sat, 0.5)
    r = loc.localize(blank, grd, K, options=DENSE)
    assert r.degenerate.all()
    for arr in (r.pose.as_array(), r.candidates.as_array(), r.ambiguity, r.refined_ambiguity):
        assert not np.any(np.isnan(arr))
    # a black ground view (no signal at all) is degenerate too, still without NaN
    r = loc.localize(sat, np.zeros_like(grd), K, options=DENSE)
    assert r.degenerate.all() and not np.any(np.isnan(r.pose.as_array()))


def test_a_periodic_road_is_reported_ambiguous(full_scene):
    """A texture repeating along the road has several equally good longitudinal minima: its
    ambiguity is near 1, the distinctive tiles' far below (the first test)."""
    *_, r = full_scene
    amb = float(r.ambiguity[10])
    assert amb > 0.9 and np.max(r.ambiguity[:10]) < 0.5, r.ambiguity
    # the two best candidates: one period apart along the road, the same lateral position
    c = r.candidates.as_array()[10]
    assert abs(c[0, 1] - c[1, 1]) < 1.5 and abs(c[0, 0] - c[1, 0]) > 4.0, c


def test_export_round_trip_with_the_search(small_scene, tmp_path):
    _, sat, grd, K = small_scene
    loc = I.Localizer.raw_rgb()
    path = I.export_localizer(loc, tmp_path / "dense.npz", sat_side=SMALL[0], grd_hw=SMALL[1],
                              options=DENSE)
    loaded = I.load_exported(path)
    assert loaded.options == DENSE
    got = loaded.localize(sat, grd, K)
    want = loc.localize(sat, grd, K, options=DENSE)
    for name in ("pose", "candidates"):
        np.testing.assert_allclose(getattr(got, name).as_array(), getattr(want, name).as_array(),
                                   atol=1e-4, err_msg=name)
    for name in ("candidate_dense_cost", "candidate_cost", "ambiguity", "cost", "covariance"):
        np.testing.assert_allclose(getattr(got, name), getattr(want, name), rtol=1e-4,
                                   atol=1e-6, err_msg=name)
    np.testing.assert_array_equal(got.degenerate, want.degenerate)


def test_options_are_validated():
    with pytest.raises(ValueError, match="search"):
        I.InferenceOptions(search="global")
    with pytest.raises(ValueError, match="refinement"):
        I.InferenceOptions(refinement="forever")
    with pytest.raises(ValueError, match="start grid"):
        I.InferenceOptions(search="dense", starts=I.start_grid())
    with pytest.raises(ValueError, match="early_stop"):
        I.InferenceOptions(search="dense", early_stop=True)
    assert I.InferenceOptions().search == "none" and I.InferenceOptions().until_converged
