"""Beyond the paper (issue 13): the dense loss through the dense search's cost volume, the full
image in the residual, the larger benchmark world, the ``beyond`` configs and the results table
over seeds."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments import ablations, configs, variants
from hiacc_jax import lm
from hiacc_jax.config import LMConfig
from hiacc_jax.eval import ablation_tables as tables
from hiacc_jax.losses import DenseLoss, dense_loss_batch
from hiacc_jax.pose import Pose, PoseScale
from tests.search_scenes import EXTENT_M, consistent_scene

GRD_HW = (64, 256)
LEVEL = 1  # a 32² map of the 128² scene: cells of 3.1 m


@pytest.fixture(scope="module")
def scene():
    truth = (4.0, -2.0, 3.0)  # lon m, lat m, heading deg
    sats, grds, K = consistent_scene(128, GRD_HW, truth, seed=0)
    hw = grds[LEVEL].shape[:2]
    K_l = jnp.asarray(K)
    return sats[LEVEL][None], grds[LEVEL][None], K_l[None], truth, hw


@pytest.mark.parametrize("overlap", [False, True])
def test_dense_loss_gradient_is_finite_and_prefers_the_truth(scene, overlap):
    """On a scene whose LM cost is 0 at the truth, the dense loss is lower with the true label
    than with a wrong one, and its gradient w.r.t. both feature maps is finite and nonzero;
    with the paper's cost and with the overlap-normalised one (LMConfig.overlap_norm)."""
    sat, grd, K, truth, _ = scene
    cfg = LMConfig(overlap_norm=overlap)
    dense = DenseLoss(level=LEVEL, heading_step_deg=3.0, temperature=0.05, sigma_m=1.5)
    scale = PoseScale.of(cfg)

    def loss(sat, grd, xi):
        return dense_loss_batch(sat, grd, K, xi, GRD_HW, EXTENT_M, cfg, dense)

    f = jax.jit(jax.value_and_grad(loss, argnums=(0, 1), has_aux=True))  # one compilation

    def label(lon, lat, hd):
        return Pose(lon, lat, hd).to_normalized(scale)[None].astype(jnp.float32)

    (right, n_ok), (g_sat, g_grd) = f(sat, grd, label(*truth))
    (wrong, _), _ = f(sat, grd, label(-8.0, 6.0, -6.0))
    assert int(n_ok) == 1 and float(right) < float(wrong)
    for g in (g_sat, g_grd):
        assert bool(jnp.all(jnp.isfinite(g))) and float(jnp.max(jnp.abs(g))) > 0
    # a descent step on the ground features lowers the loss (the gradient points somewhere useful)
    (lower, _), _ = f(sat, grd - 1e-3 * g_grd / jnp.max(jnp.abs(g_grd)), label(*truth))
    assert float(lower) < float(right)


def test_full_image_masks_rows_above_the_horizon(scene):
    """residual_row_start=0 uses every row; rows at or above the horizon (no ground point) are
    masked: zero weight and features, so the LM's cost, step and gradient stay finite."""
    sat, grd, K, truth, hw = scene
    cfg = LMConfig(residual_row_start=0.0, use_confidence=True)
    conf = jnp.full(hw + (1,), 0.5, jnp.float32)
    inp = lm.prepare_level(sat[0], grd[0], K[0], GRD_HW, EXTENT_M, cfg, conf)
    assert inp.xyz_cam.shape[0] == hw[0]  # every row
    above = inp.below_horizon == 0
    assert bool(jnp.any(above)) and bool(jnp.any(~above))  # the horizon lies inside the view
    assert float(jnp.max(jnp.abs(inp.grd_weight[above]))) == 0.0
    assert float(jnp.max(jnp.abs(inp.grd_feat[above]))) == 0.0

    def cost(g):
        i = lm.prepare_level(sat[0], g, K[0], GRD_HW, EXTENT_M, cfg, conf)
        H, gr, c, n = lm.normal_equations(jnp.asarray([0.1, -0.1, 0.2]), i, cfg)
        return c + jnp.sum(gr**2) + jnp.sum(H**2) * 1e-6

    val, grad = jax.jit(jax.value_and_grad(cost))(grd[0])
    assert np.isfinite(float(val)) and bool(jnp.all(jnp.isfinite(grad)))
    assert float(jnp.max(jnp.abs(grad))) > 0


def test_the_large_world_has_200_frames_over_10_drives_per_test_split(tmp_path):
    from hiacc_jax.data import synthetic as syn
    from hiacc_jax.data.synthetic.town import TownConfig

    large = configs.SyntheticConfig.large()
    assert large == configs.apply_overrides(configs.cpu(), list(variants.LARGE_WORLD)).synthetic
    split = large.split_frames()
    for name in ("test1", "test2"):
        assert sum(split[name]) >= 200 and len(split[name]) >= 10, (name, split[name])
    assert sum(map(sum, split.values())) == large.frames
    # the default world is untouched (its cache folder name too) and the large one is another
    import hashlib
    import json

    old = {k: v for k, v in dataclasses.asdict(configs.SyntheticConfig()).items()
           if k in ("frames", "seed", "frames_per_drive", "town_side_m", "town_margin_m",
                    "road_spacing_m")}  # the fields the default world was cached by
    digest = hashlib.sha1(json.dumps(old, sort_keys=True).encode()).hexdigest()[:10]
    assert configs.synthetic_key(configs.SyntheticConfig()) == f"world-300f-seed0-{digest}"
    assert configs.synthetic_key(large) != configs.synthetic_key(configs.SyntheticConfig())
    # split_frames is what write_dataset writes: a tiny world with the large world's cues
    tiny = dataclasses.replace(large, frames=10, frames_per_drive=3, town_side_m=80.0,
                               town_margin_m=52.0, road_spacing_m=(35.0, 50.0))
    syn.write_dataset(tmp_path, frames=tiny.frames, seed=tiny.seed,
                      frames_per_drive=tiny.frames_per_drive,
                      town=TownConfig(side_m=80.0, margin_m=52.0, road_spacing_m=(35.0, 50.0),
                                      street_poles=True, tree_jitter=0.35))
    for name, drives in tiny.split_frames().items():
        lines = (tmp_path / f"{name}_files.txt").read_text().split()
        lines = [x for x in lines if x.endswith(".png")]
        names = [x.split("/")[1] for x in lines]
        assert len(lines) == sum(drives) and len(set(names)) == len(drives), name


# ----------------------------------------------------------------------------------------------
# Configs and the table over seeds


def test_beyond_configs_resolve():
    for scale in variants.SCALES:
        for v in variants.FAMILIES["beyond"]:
            exp = configs.get_config(f"{scale}-beyond-{v}")
            assert exp.synthetic == configs.SyntheticConfig.large()
            assert exp.train.max_steps == configs.get_config(f"{scale}-loss-full").train.max_steps
            dense_eval = v != "paper"
            assert (exp.infer.search == "dense") == dense_eval
            # validation runs the paper's forward: a dense-evaluated variant takes its last
            # checkpoint, not the one that forward liked best
            assert exp.eval.checkpoint == ("latest" if dense_eval else "best")
            assert exp.infer.compare_search == (v == "paper")
            assert (exp.train.dense_loss_weight > 0) == ("dense" in v)
            assert (exp.model.lm.residual_row_start == 0.0) == ("fullimage" in v)
            near = (exp.train.lm_start_radius_m, exp.train.lm_start_radius_deg)
            assert near == ((5.0, 5.0) if v.startswith("dense_refine") else (0.0, 0.0))
            assert exp.model.lm.overlap_norm == v.endswith("overlap")
    # the paper's own configs are unchanged: no dense loss, bottom half
    for name in ("paper", "reference", "cpu"):
        exp = configs.get_config(name)
        assert exp.train.dense_loss_weight == 0.0 and exp.model.lm.residual_row_start == 0.5
        assert exp.train.lm_start_radius_m == 0.0 == exp.train.lm_start_radius_deg
        assert not exp.model.lm.overlap_norm


def _summary(x, init=1.0):
    s = {"num_samples": 210.0}
    for _, key in tables.PCT_COLUMNS + tables.MEDIAN_COLUMNS:
        s[key] = x
        s[f"init_{key}"] = init
    return s


def _records():
    out = []
    for seed, d in ((0, 0.0), (1, 2.0)):
        both = {"Test1": _summary(10.0 + d), "Test2": _summary(5.0 + d)}
        out.append({"variant": "paper", "seed": seed, "steps": 500, "summaries": both,
                    "summaries_dense": {"Test1": _summary(20.0 + d), "Test2": _summary(9.0)}})
        out.append({"variant": "dense", "seed": seed, "steps": 500,
                    "summaries": {"Test1": _summary(40.0 + 3 * d), "Test2": _summary(30.0)}})
    return out


def test_seed_table_layout_on_fake_summaries():
    rows = tables.seed_rows(_records(), "Test1")
    assert [r["variant"] for r in rows] == [
        "prior (no motion)", "paper", "paper + dense search", "dense"]
    # mean ± sample standard deviation: 10, 12 -> 11 ± 1.4; 40, 46 -> 43 ± 4.2
    assert rows[1]["lat<1m"] == "11.0 ± 1.4" and rows[3]["med lon m"] == "43.0 ± 4.2"
    assert rows[0]["lat<1m"] == "1.0 ± 0.0" and rows[2]["az<5°"] == "21.0 ± 1.4"
    assert all(r["seeds"] == 2 for r in rows) and rows[0]["samples"] == 210
    text = ablations.seed_tables(_records())
    assert "**Test1**" in text and "**Test2**" in text and "seeds [0, 1]" in text
    assert "500 training steps" in text and "| paper + dense search | 9.0 ± 0.0 |" in text
    assert "| paper + dense search | 21.0 ± 1.4 |" in text
    assert "| dense | 30.0 ± 0.0 |" in text  # Test2
    with pytest.raises(ValueError, match="seeds"):
        tables.seed_rows(_records()[:3], "Test1")  # dense has only seed 0
    with pytest.raises(ValueError, match="steps"):
        ablations.seed_tables([*_records()[:3], {**_records()[3], "steps": 400}])
    with pytest.raises(KeyError, match="Test3"):
        tables.seed_rows(_records(), "Test3")


def test_provenance_line_names_the_command_and_every_runs_training_time(monkeypatch):
    recs = [{"train_seconds": 600.4, "reused": True}, {"train_seconds": 800.0, "reused": False}]
    monkeypatch.setattr("sys.argv", ["ablations.py", "--family", "beyond", "--seeds", "0", "1"])
    line = ablations.provenance(recs, None, 3.2)
    assert line == (
        "Command: `python -m experiments.ablations --family beyond --seeds 0 1`; 2 runs (1 reused "
        "from earlier calls), this call 3 s; training 1400 s over the runs (600–800 s each)."
    )
    assert "--out-root '/tmp/a b'" in ablations.provenance(recs, ["--out-root", "/tmp/a b"], 0)


def test_readme_block_is_replaced(tmp_path):
    text = f"a\n{ablations.TABLE_BEGIN}\nold\n{ablations.TABLE_END}\nb\n"
    out = ablations.replace_block(text, "new")
    assert out == f"a\n{ablations.TABLE_BEGIN}\nnew\n{ablations.TABLE_END}\nb\n"
    with pytest.raises(ValueError, match="expected one"):
        ablations.replace_block("no markers", "new")
    with pytest.raises(ValueError, match="distinct"):
        ablations.run_seeds("beyond", tmp_path, [0, 0])


@pytest.mark.slow  # one compile of the U-Nets + LM + dense cost step: 477 s on the loaded 2 cores
@pytest.mark.parametrize("variant", ["dense_fullimage", "dense_refine_overlap"])
def test_named_beyond_config_takes_a_training_step(tiny_batch, variant):
    """cpu-beyond-dense_fullimage (the dense loss and the full image) and
    cpu-beyond-dense_refine_overlap (the dense loss, the LM started near the truth, the cost over
    the overlap) shrunk: one step is finite and moves the ground network."""
    from hiacc_jax import train as tr
    from hiacc_jax.config import UNetConfig

    exp = configs.get_config(f"cpu-beyond-{variant}")
    sat, grd, K = tiny_batch  # sat 32², ground 16×64
    mc = exp.model.replace(unet=UNetConfig.compact(16),
                           lm=exp.model.lm.replace(n_iters=1, levels=(2,)))
    tc = dataclasses.replace(exp.train, vgg16_weights=None, remat=False, dense_loss_level=2,
                             dense_loss_heading_step_deg=5.0)
    batch = {"sat": sat, "grd": grd, "K": K, "pose": jnp.asarray([[0.2, -0.1, 0.3]] * 2)}
    state = tr.init_train_state(mc, tc)
    before = jax.tree.map(np.asarray, state.params)
    state, metrics = tr.make_train_step(mc, tc)(state, batch)
    assert int(metrics["nonfinite"]) == 0 and float(metrics["grad_norm"]) > 0
    moved = [bool(np.any(np.asarray(a) != b)) for a, b in zip(
        jax.tree.leaves(state.params["features"]["grd_net"]),
        jax.tree.leaves(before["features"]["grd_net"]), strict=True)]
    assert sum(moved) > len(moved) // 2
    # the dense term is reported on its own, and the loss holds weight × it
    d = float(metrics["dense_loss"])
    assert d > 0 and float(metrics["loss"]) > tc.dense_loss_weight * d


# ----------------------------------------------------------------------------------------------
# The LM started near the truth in training (the dense_refine variant)


def test_lm_start_poses_lie_around_the_truth_within_the_radius():
    """Each DoF's start is the truth moved by at most its radius (metres along and across,
    degrees in heading), the draws fill that box, the region clips them, and a fixed DoF (zero
    range) starts at the truth."""
    from hiacc_jax import train as tr

    cfg = LMConfig()  # ±20 m, ±10°
    scale = PoseScale.of(cfg)
    truth = jnp.asarray([[0.1, -0.3, 0.5]] * 4000, jnp.float32)
    start = tr.lm_start_poses(jax.random.PRNGKey(3), truth, cfg, 5.0, 2.0)
    off = np.asarray(Pose.from_normalized(start - truth, scale).as_array())
    assert np.all(np.abs(off[:, :2]) <= 5.0 + 1e-4) and np.all(np.abs(off[:, 2]) <= 2.0 + 1e-4)
    # uniform over the box: |offset| quantiles near r/2 and the extremes reached
    np.testing.assert_allclose(np.median(np.abs(off), axis=0), [2.5, 2.5, 1.0], rtol=0.08)
    assert np.all(np.max(np.abs(off), axis=0) > [4.9, 4.9, 1.95])
    # the three DoFs are drawn independently (not one draw for all)
    assert abs(np.corrcoef(off[:, 0], off[:, 1])[0, 1]) < 0.1
    assert not np.allclose(off[:, 0], off[:, 2] * 2.5)
    # near the region's edge the starts are clipped to |ξ| ≤ 1
    edge = tr.lm_start_poses(jax.random.PRNGKey(4), jnp.full((500, 3), 0.95), cfg, 5.0, 5.0)
    assert float(jnp.max(edge)) == 1.0  # ±5 m is ±0.25 of the shifts, ±5° ±0.5 of the heading
    assert np.all(np.min(np.asarray(edge), axis=0) > np.asarray([0.7, 0.7, 0.45]) - 1e-6)
    # a known heading (range 0): the heading starts at the truth's
    fixed = tr.lm_start_poses(jax.random.PRNGKey(3), truth, cfg.replace(rotation_range_deg=0.0),
                              5.0, 5.0)
    np.testing.assert_array_equal(np.asarray(fixed[:, 2]), np.asarray(truth[:, 2]))
    # zero radius: the TrainConfig keeps the paper's start (no start poses at all)
    assert tr.lm_start_radius(configs.get_config("cpu").train) is None
    assert tr.lm_start_radius(configs.get_config("cpu-beyond-dense_refine").train) == (5.0, 5.0)
    with pytest.raises(ValueError, match="lm_start_radius_m"):
        dataclasses.replace(configs.get_config("cpu").train, lm_start_radius_m=-1.0)


def test_overlap_norm_is_refused_where_it_is_not_implemented():
    from hiacc_jax.config import ModelConfig

    with pytest.raises(ValueError, match="renormalize"):
        LMConfig(overlap_norm=True, renormalize=False)
    lm_cfg = LMConfig(overlap_norm=True)
    assert ModelConfig(lm=lm_cfg).lm.overlap_norm  # the LM with the paper's projection
    for kw in ({"optimizer": "adam"}, {"projection": "s2gp_polar"}):
        with pytest.raises(ValueError, match="overlap_norm"):
            ModelConfig(lm=lm_cfg, **kw)


def test_training_step_starts_the_lm_near_the_truth(tiny_batch):
    """With a start radius the step's LM starts at the truth (a radius of 1e-5 m / 1e-5°: the
    step's final pose is the model's own LM run from the truth, not from the prior), and the
    step is finite with a nonzero gradient; a zero radius builds no start at all."""
    from hiacc_jax import train as tr
    from hiacc_jax.config import UNetConfig
    from hiacc_jax.eval.prediction import reset_draws_for

    exp = configs.get_config("cpu-beyond-dense_refine_overlap")  # the start, the overlap's cost
    assert exp.model.lm.overlap_norm
    sat, grd, K = tiny_batch  # sat 32², ground 16×64
    mc = exp.model.replace(unet=UNetConfig.compact(8), lm=exp.model.lm.replace(n_iters=1))
    truth = jnp.asarray([[0.5, -0.4, 0.6], [-0.3, 0.45, -0.5]], jnp.float32)
    batch = {"sat": sat, "grd": grd, "K": K, "pose": truth}
    tc = dataclasses.replace(exp.train, vgg16_weights=None, remat=False, dense_loss_weight=0.0,
                             lm_start_radius_m=1e-5, lm_start_radius_deg=1e-5)
    paper_tc = dataclasses.replace(tc, lm_start_radius_m=0.0, lm_start_radius_deg=0.0)
    state = tr.init_train_state(mc, tc)
    params = jax.tree.map(np.asarray, state.params)
    draws = reset_draws_for(jax.random.fold_in(state.rng, 0), 2, mc)
    model = tr.build_model(mc)
    scale = PoseScale.of(mc.lm).as_array()

    @jax.jit  # one compilation for both starts (zeros: the prior, as the paper's step has it)
    def final_pose(init):
        return model.apply({"params": params}, sat, grd, K, init_pose=init,
                           reset_draws=draws).pose

    def errors(init):
        return np.mean(np.abs(np.asarray(final_pose(init)) - np.asarray(truth)), axis=0) * scale

    from_truth, from_prior = errors(truth), errors(jnp.zeros_like(truth))
    assert np.max(np.abs(from_truth - from_prior)) > 0.5  # the two starts are told apart
    _, m = tr.make_train_step(mc, tc)(state, batch)
    got = np.asarray([float(m["lon_m"]), float(m["lat_m"]), float(m["heading_deg"])])
    np.testing.assert_allclose(got, from_truth, atol=2e-3)
    assert int(m["nonfinite"]) == 0 and float(m["grad_norm"]) > 0
    assert tr.lm_start_radius(paper_tc) is None  # radius 0: the paper's step, no start poses
