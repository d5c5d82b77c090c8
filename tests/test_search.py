"""Dense pose search: the cost volume is the LM's own cost, chunking is exact, never NaN,
degenerate and ambiguous scenes are reported, top-k minima are distinct."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hiacc_jax import lm, search
from hiacc_jax.config import LMConfig
from hiacc_jax.pose import Pose, PoseScale
from tests.search_scenes import EXTENT_M, consistent_scene, l2_normalize, periodic_texture

CFG = LMConfig()
GRD_HW = (64, 256)
dense_cost = jax.jit(search.dense_cost, static_argnums=(3, 5, 6))


def _lm_costs(dc, inp, cfg, cells):
    """The LM's cost (lm.normal_equations) at the grid poses of ``cells`` (n, 3)."""
    scale = PoseScale.of(cfg)
    poses = Pose(*(x[tuple(cells.T)] for x in dc.grid))
    xi = jnp.asarray(poses.to_normalized(scale))
    costs = jax.jit(lambda x, i: jax.vmap(lambda p: lm.normal_equations(p, i, cfg)[2])(x))
    return costs(xi, inp)  # compiled, not op by op


@pytest.fixture(scope="module")
def scene():
    sats, grds, K = consistent_scene(128, GRD_HW, (-4.0, 2.0, 3.0), seed=0)
    return sats, grds, K


@pytest.mark.parametrize(
    "subpixel,use_conf,overlap", [(1, False, False), (2, True, False), (1, False, True),
                                  (2, True, True)])  # fmt: skip
def test_dense_cost_equals_lm_cost_at_grid_poses(scene, subpixel, use_conf, overlap):
    """The dense cost is the LM's cost at every grid pose, the paper's (ground features
    normalised over the whole view) and the overlap-normalised one (LMConfig.overlap_norm)."""
    sats, grds, K = scene
    level = 1
    cfg = dataclasses.replace(CFG, use_confidence=use_conf, overlap_norm=overlap)
    conf = None
    if use_conf:
        rng = np.random.default_rng(3)
        conf = jnp.asarray(rng.uniform(0.2, 1.0, grds[level].shape[:2] + (1,)), jnp.float32)
    scfg = search.SearchConfig(level=level, subpixel=subpixel, heading_step_deg=2.5,
                               exact_border=True)
    grd = grds[level]
    if overlap:  # features on every ground pixel (the scene's are 0 where the truth's view
        # leaves the map, so only a view with energy everywhere tells the two costs apart)
        noise = np.random.default_rng(5).normal(size=grd.shape).astype(np.float32)
        grd = l2_normalize(grd + 0.3 * jnp.asarray(noise) / np.sqrt(noise.size))
    dc = dense_cost(sats[level], grd, K, GRD_HW, EXTENT_M, cfg, scfg, conf)
    assert dc.cost.shape == (9, dc.shift_px.size, dc.shift_px.size)
    inp = lm.prepare_level(sats[level], grd, K, GRD_HW, EXTENT_M, cfg, conf)
    cells = np.argwhere(np.asarray(dc.valid))
    assert len(cells) > 100
    rng = np.random.default_rng(0)
    pick = cells[rng.choice(len(cells), 150, replace=False)]
    n_in = np.asarray(dc.n_valid)[tuple(cells.T)]
    partial = cells[n_in < n_in.max()]  # poses with part of the view outside the map
    assert len(partial) > 50
    pick = np.concatenate([pick, partial[rng.choice(len(partial), 50, replace=False)]])
    want = np.asarray(_lm_costs(dc, inp, cfg, pick))
    got = np.asarray(dc.cost)[tuple(pick.T)]
    np.testing.assert_allclose(got, want, atol=2e-5, rtol=1e-5)
    assert np.ptp(want) > 0.5  # the check compares a cost that varies
    if overlap:  # ... and one that differs from the paper's where the view leaves the map
        paper = np.asarray(_lm_costs(dc, inp, dataclasses.replace(cfg, overlap_norm=False),
                                     pick[-50:]))
        assert np.max(np.abs(paper - want[-50:])) > 5e-3


def test_approximate_border_is_exact_inside_and_bounded(scene):
    """One bilinear splat: equal where the footprint does not straddle the map's edge band."""
    sats, grds, K = scene
    level = 1
    kw = dict(level=level, heading_step_deg=5.0)
    exact = dense_cost(sats[level], grds[level], K, GRD_HW, EXTENT_M, CFG,
                       search.SearchConfig(exact_border=True, **kw))
    approx = dense_cost(sats[level], grds[level], K, GRD_HW, EXTENT_M, CFG,
                        search.SearchConfig(exact_border=False, **kw))
    both = np.asarray(exact.valid & approx.valid)
    err = np.abs(np.asarray(exact.cost - approx.cost))[both]
    assert np.median(err) < 1e-2
    assert err.max() > 1e-4  # the approximation does differ somewhere (else the test is moot)


def test_chunked_equals_unchunked_and_vmap_jit(scene):
    sats, grds, K = scene
    level = 1
    kw = dict(level=level, heading_step_deg=2.5, subpixel=2)

    def run(chunk):
        scfg = search.SearchConfig(chunk=chunk, **kw)
        return dense_cost(sats[level], grds[level], K, GRD_HW, EXTENT_M, CFG, scfg)

    a, b = run(0), run(5)
    np.testing.assert_array_equal(np.asarray(a.valid), np.asarray(b.valid))
    np.testing.assert_allclose(np.asarray(a.cost), np.asarray(b.cost), rtol=0, atol=1e-6)

    scfg = search.SearchConfig(chunk=4, **kw)
    batched = jax.jit(jax.vmap(
        lambda s, g, e: search.dense_cost(s, g, K, GRD_HW, e, CFG, scfg).cost
    ))
    sat2 = jnp.stack([sats[level], sats[level][::-1]])
    grd2 = jnp.stack([grds[level], grds[level]])
    out = np.asarray(batched(sat2, grd2, jnp.full((2,), EXTENT_M)))
    one = dense_cost(sat2[1], grd2[1], K, GRD_HW, EXTENT_M, CFG, scfg).cost
    np.testing.assert_allclose(out[0], np.asarray(b.cost), atol=1e-5)
    np.testing.assert_allclose(out[1], np.asarray(one), atol=1e-5)


def test_never_nan_blank_tile_degenerate(scene):
    sats, grds, K = scene
    level = 1
    scfg = search.SearchConfig(level=level, heading_step_deg=5.0)
    rng = np.random.default_rng(1)
    tiles = {
        "zero": jnp.zeros_like(sats[level]),
        "constant": l2_normalize(jnp.ones_like(sats[level])),
        "random": l2_normalize(rng.standard_normal(sats[level].shape).astype(np.float32)),
        "textured": sats[level],
    }
    flags = {}
    for name, tile in tiles.items():
        dc = dense_cost(tile, grds[level], K, GRD_HW, EXTENT_M, CFG, scfg)
        cost = np.asarray(dc.cost)
        assert not np.isnan(cost).any(), name
        assert np.all(np.isfinite(cost) == np.asarray(dc.valid)), name
        cand = search.top_k_minima(dc.cost, dc.grid, 3, 5.0, 10.0)
        amb = float(search.ambiguity(cand.cost))
        assert 0.0 <= amb <= 1.0 and np.isfinite(amb)
        flags[name] = bool(search.is_degenerate(dc, scfg))
    assert flags == {"zero": True, "constant": True, "random": False, "textured": False}
    # A zero tile: no pose has a nonzero projected feature -> every cost is +inf.
    dc = dense_cost(tiles["zero"], grds[level], K, GRD_HW, EXTENT_M, CFG, scfg)
    assert not np.any(np.asarray(dc.valid))


def test_poses_outside_region_masked_and_grid_poses_right(scene):
    sats, grds, K = scene
    level = 1
    cfg = dataclasses.replace(CFG, shift_range_lon_m=12.0, shift_range_lat_m=6.0)
    scfg = search.SearchConfig(level=level, heading_step_deg=5.0)
    dc = dense_cost(sats[level], grds[level], K, GRD_HW, EXTENT_M, cfg, scfg)
    lon, lat = np.asarray(dc.grid.lon_m), np.asarray(dc.grid.lat_m)
    valid = np.asarray(dc.valid)
    assert np.all(np.abs(lon[valid]) <= 12.0 + 1e-4) and np.all(np.abs(lat[valid]) <= 6.0 + 1e-4)
    assert valid.sum() > 0.5 * ((np.abs(lon) <= 12) & (np.abs(lat) <= 6)).sum()
    # Each cell's pose puts the camera at origin + shift (the translation that was correlated).
    A = sats[level].shape[0]
    o = (A - 1) / 2
    uv = np.asarray(dc.grid.camera_px(EXTENT_M / A, o))
    sv, su = np.meshgrid(np.asarray(dc.shift_px), np.asarray(dc.shift_px), indexing="ij")
    np.testing.assert_allclose(uv[..., 0] - o, np.broadcast_to(su, uv.shape[:-1]), atol=1e-4)
    np.testing.assert_allclose(uv[..., 1] - o, np.broadcast_to(sv, uv.shape[:-1]), atol=1e-4)
    np.testing.assert_array_equal(np.asarray(dc.heading_deg), [-10, -5, 0, 5, 10])


def test_top_k_minima_distinct_and_ordered():
    n_h, n = 5, 21
    hd = np.linspace(-10, 10, n_h)
    x = np.arange(n) - 10.0
    H, V, U = np.meshgrid(hd, x, x, indexing="ij")
    grid = Pose(jnp.asarray(U), jnp.asarray(-V), jnp.asarray(H))
    cost = 1.0 + 0.01 * (U**2 + V**2) + 0.001 * H**2
    cost = np.minimum(cost, 0.3 + 0.02 * ((U - 8) ** 2 + (V + 6) ** 2 + (H - 5) ** 2))
    cost = np.minimum(cost, 0.8 + 0.05 * ((U + 7) ** 2 + (V - 7) ** 2 + (H + 5) ** 2))
    cost[0, 0, 0] = np.inf
    c = search.top_k_minima(jnp.asarray(cost, jnp.float32), grid, 4, 3.0, 5.0)
    np.testing.assert_allclose(np.asarray(c.cost)[:3], [0.3, 0.8, 1.0], atol=1e-6)
    np.testing.assert_allclose(np.asarray(c.pose.lon_m)[:3], [8, -7, 0])
    np.testing.assert_allclose(np.asarray(c.pose.lat_m)[:3], [6, -7, 0])
    np.testing.assert_allclose(np.asarray(c.pose.heading_deg)[:3], [5, -5, 0])
    assert not bool(c.valid[3]) and np.isinf(float(c.cost[3]))
    assert float(search.ambiguity(c.cost)) == pytest.approx(0.3 / 0.8)


@pytest.fixture(scope="module")
def search_level2():
    return search.SearchConfig(level=2, heading_step_deg=1.0)


def test_periodic_scene_ambiguous_distinctive_not(search_level2):
    """A texture repeating every 12.5 m along the road: two equally good minima one period apart."""
    pose = (1.0, 2.0, 0.0)
    out = {}
    for name, tex in (("periodic", periodic_texture(128, 16)), ("distinctive", None)):
        sats, grds, K = consistent_scene(128, GRD_HW, pose, seed=0, tex=tex)
        dc = dense_cost(sats[2], grds[2], K, GRD_HW, EXTENT_M, CFG, search_level2)
        c = search.top_k_minima(dc.cost, dc.grid, 3, 5.0, 10.0)
        out[name] = (float(search.ambiguity(c.cost)), np.asarray(c.pose.lon_m))
    amb_p, lon_p = out["periodic"]
    amb_d, lon_d = out["distinctive"]
    assert amb_p > 0.6 and amb_d < 0.2, (amb_p, amb_d)
    assert abs(lon_d[0] - pose[0]) < 1.6
    # The periodic scene's two best minima are one period (12.5 m) apart along the road.
    assert abs(abs(lon_p[1] - lon_p[0]) - 12.53) < 1.6


def test_overlap_norm_removes_the_pull_towards_poses_that_keep_the_view_inside_the_map(scene):
    """Features with a shared positive component (as ReLU features have) and no structure: the
    paper's cost charges every ground pixel that falls outside the map its whole feature, so it
    falls steadily towards the poses behind the prior (the footprint reaches ahead; from there
    more of it is inside the map) and its minimum sits at the back of the region. Normalised
    over the overlap (LMConfig.overlap_norm) the same cost shows no such trend."""
    sats, grds, K = scene
    level = 2  # its rows reach farthest: the most of the view leaves the map
    rng = np.random.default_rng(7)
    sat = 1.0 + 0.3 * rng.random(sats[level].shape).astype(np.float32)
    grd = 1.0 + 0.3 * rng.random(grds[level].shape).astype(np.float32)
    sat, grd = l2_normalize(sat), l2_normalize(grd)
    scfg = search.SearchConfig(level=level, heading_step_deg=5.0)
    trend = {}
    for overlap in (False, True):
        cfg = dataclasses.replace(CFG, overlap_norm=overlap)
        dc = dense_cost(sat, grd, K, GRD_HW, EXTENT_M, cfg, scfg, None)
        valid = np.asarray(dc.valid)
        lon, cost = np.asarray(dc.grid.lon_m)[valid], np.asarray(dc.cost)[valid]
        back, front = cost[lon < -10].mean(), cost[lon > 10].mean()
        trend[overlap] = front - back
        best = np.unravel_index(np.argmin(np.where(valid, np.asarray(dc.cost), np.inf)),
                                valid.shape)
        if not overlap:
            assert float(np.asarray(dc.grid.lon_m)[best]) < -5.0  # behind the prior
    assert trend[False] > 0.02  # the front costs more than the back with the paper's cost
    assert abs(trend[True]) < 0.1 * trend[False]  # not with the overlap's
