"""The named ablation configs of experiments/ablations.py and their CLI (the ablation machinery
itself is tested in test_solvers.py, test_losses.py, test_baselines.py and
test_ablation_tables.py)."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments import ablations, configs
from experiments import cli as common
from experiments import kitti as cli
from experiments.variants import FAMILIES, SCALES, config_name
from hiacc_jax.config import ModelConfig, UNetConfig
from hiacc_jax.models.localizer import CrossViewLocalizer, init_model

# ----------------------------------------------------------------------------------------------
# Named configs


def test_every_ablation_name_resolves_and_differs_only_as_intended():
    base = {s: configs.describe(configs.get_config(s)) for s in SCALES}

    def flat(d, prefix=""):
        out = {}
        for k, v in d.items():
            if isinstance(v, dict):
                out.update(flat(v, f"{prefix}{k}."))
            else:
                out[f"{prefix}{k}"] = v
        return out

    expected = {
        ("schedule", "level_first"): {"model.lm.schedule"},
        ("loss", "no_longitudinal"): {"train.loss_form"},
        ("orientation", "known"): {"model.lm.rotation_range_deg"},
        ("search", "20m"): {"model.lm.shift_range_lon_m", "model.lm.shift_range_lat_m"},
        ("search", "10m"): {"model.lm.shift_range_lon_m", "model.lm.shift_range_lat_m"},
        ("optimizer", "sgd"): {"model.optimizer"},
        ("optimizer", "adam"): {"model.optimizer"},
        ("optimizer", "net"): {"model.optimizer"},
        ("projection", "s2gp_polar"): {"model.projection"},
        ("projection", "g2sp_homography"): {"model.projection"},
        ("projection", "g2sp_learned"): {"model.projection"},
    }
    world = {"synthetic.frames", "synthetic.town_side_m", "synthetic.street_poles",
             "synthetic.tree_jitter"}  # frames_per_drive 20 is the default's already
    full = {"model.lm.residual_row_start", "model.lm.use_confidence"}
    dense_eval = {"infer.search", "eval.checkpoint"}  # dense search of the latest checkpoint
    expected.update({
        ("beyond", "paper"): world | {"infer.compare_search"},
        ("beyond", "dense"): world | dense_eval | {"train.dense_loss_weight"},
        ("beyond", "fullimage"): world | dense_eval | full,
        ("beyond", "dense_fullimage"): world | dense_eval | {"train.dense_loss_weight"} | full,
        ("beyond", "dense_refine"): world | dense_eval | {
            "train.dense_loss_weight", "train.lm_start_radius_m", "train.lm_start_radius_deg"},
        ("beyond", "dense_refine_overlap"): world | dense_eval | {
            "train.dense_loss_weight", "train.lm_start_radius_m", "train.lm_start_radius_deg",
            "model.lm.overlap_norm"},
    })
    n = 0
    for scale in SCALES:
        b = flat(base[scale])
        for family, members in FAMILIES.items():
            for variant in members:
                name = config_name(scale, family, variant)
                exp = configs.get_config(name)
                assert exp.name == name
                d = flat(configs.describe(exp))
                changed = {k for k in d if d[k] != b[k]} - {"name", "description"}
                # the cpu scale trains every variant a fixed 500 steps at a constant learning
                # rate, validated every epoch (as its tables were measured), not the demo's recipe
                length = (
                    {"train.max_steps", "train.lr_schedule", "train.val_every_epochs",
                     "train.epochs", "eval.checkpoint"}
                    if scale == "cpu"
                    else set()
                )
                want = expected.get((family, variant), set()) | length
                latest = "eval.checkpoint" in expected.get((family, variant), set())
                if latest and scale == "cpu":  # the cpu demo's own choice: not a change there
                    want = want - {"eval.checkpoint"}
                assert changed == want, name
                assert exp.eval.checkpoint == ("latest" if latest else "best"), name
                if scale == "cpu":
                    t = exp.train
                    assert (t.max_steps, t.max_train_seconds, t.lr_schedule, t.val_every_epochs,
                            t.epochs) == (500, 0.0, "constant", 1, 40)
                n += 1
    assert n == len(configs.ablation_configs()) == 2 * sum(map(len, FAMILIES.values()))
    assert configs.get_config("cpu-search-10m").model.lm.shift_range_lat_m == 5.0
    assert configs.get_config("paper-optimizer-net").data.grd_hw == (256, 1024)
    with pytest.raises(ValueError, match="cpu-optimizer-adam"):
        configs.get_config("cpu-optimizer-rmsprop")
    for bad in (("gpu", "schedule", "level_first"), ("cpu", "dropout", "x"), ("cpu", "loss", "l2")):
        with pytest.raises(ValueError, match="unknown"):
            configs.ablation_config(*bad)


def test_cli_accepts_ablation_names():
    args = cli.parse_args(["train", "--config", "cpu-schedule-level_first", "train.max_steps=1"])
    assert args.config == "cpu-schedule-level_first" and args.overrides == ["train.max_steps=1"]
    with pytest.raises(SystemExit):
        cli.parse_args(["train", "--config", "cpu-schedule-spiral"])
    exp = configs.ablation_config("cpu", "optimizer", "net", ["train.max_steps=3"])
    assert exp.train.max_steps == 3 and exp.model.optimizer == "net"
    assert dataclasses.replace(exp, name="x").model == exp.model


def test_the_tracking_models_are_named_configs_whose_ranges_nest():
    """``cpu-track-20m`` / ``-10m`` / ``-5m``: the closed-loop cascade's models as named
    configs, each its cpu search-region variant with exactly the overrides the README's runs were
    trained with, on the default-style larger world; their ranges nest as the tracker asks
    (``tracking.check_cascade``, with the cpu demo as the first model)."""
    import types

    from experiments.variants import TRACKING_MODELS, TRACKING_WORLD
    from hiacc_jax.sequence import tracking

    got = {w: configs.get_config(f"cpu-track-{w}") for w in ("20m", "10m", "5m")}
    assert set(TRACKING_MODELS) == set(got)
    ranges = {w: (e.model.lm.shift_range_lon_m, e.model.lm.shift_range_lat_m,
                  e.model.lm.rotation_range_deg) for w, e in got.items()}  # fmt: skip
    assert ranges == {"20m": (10.0, 10.0, 10.0), "10m": (5.0, 5.0, 10.0), "5m": (2.5, 2.5, 5.0)}
    for w, exp in got.items():
        family, variant, extra = TRACKING_MODELS[w]
        assert exp.name == f"cpu-track-{w}" and f"lon ±{ranges[w][0]:g} m" in exp.description
        # the search variant plus exactly the tracking model's overrides, nothing else
        plain = configs.ablation_config("cpu", family, variant, extra)
        assert dataclasses.replace(exp, name=plain.name, description=plain.description) == plain
        assert set(TRACKING_WORLD) <= set(extra)
        assert exp.synthetic.frames == 1400 and exp.synthetic.town_side_m == 600.0
        assert not exp.synthetic.street_poles and exp.synthetic.tree_jitter == 0.0
        assert exp.train.max_steps == 500 and common.describe_overrides(exp) == "; no overrides"
        dense = w != "20m"
        assert (exp.train.dense_loss_weight == 10.0) is dense
        assert exp.model.lm.overlap_norm is dense
    # the ±5 m model is run by the dense search (--mid-dense): evaluated so, at its last step
    assert got["10m"].infer.search == "dense" and got["10m"].eval.checkpoint == "latest"
    assert got["10m"].train.lm_start_radius_m == 2.5 and got["5m"].train.lm_start_radius_m == 0
    assert got["5m"].eval.checkpoint == "best" and got["5m"].infer.search != "dense"
    seeded = configs.tracking_config("5m", ["train.seed=1"])
    assert seeded.train.seed == 1 and seeded.name == "cpu-track-5m"
    with pytest.raises(ValueError, match=r"unknown tracking model '40m'.*'10m', '20m', '5m'"):
        configs.tracking_config("40m")

    def loc(e):
        return types.SimpleNamespace(config=e.model)

    first = loc(configs.get_config("cpu"))
    tracking.check_cascade(first, [loc(got["10m"]), loc(got["20m"])], loc(got["5m"]))
    with pytest.raises(ValueError, match="mid_locs"):
        tracking.check_cascade(first, [loc(got["20m"]), loc(got["10m"])], loc(got["5m"]))
    args = cli.parse_args(["train", "--config", "cpu-track-10m", "train.seed=1"])
    assert args.config == "cpu-track-10m"


def test_finished_runs_are_found_by_their_resolved_config(tmp_path):
    import json

    def write(name, config):
        d = tmp_path / name
        d.mkdir()
        (d / ablations.DONE_FILE).write_text(json.dumps({"config": config, "summaries": {}}))

    _, key = ablations.variant_run_dir("cpu", "optimizer", "sgd", tmp_path)
    old = json.loads(json.dumps(key))
    del old["model"]["projection"]  # a record written before the field existed
    write("cpu-a", old)
    assert ablations.find_record(tmp_path, key, "cpu") is not None
    _, polar = ablations.variant_run_dir("cpu", "projection", "s2gp_polar", tmp_path)
    # the same record must not stand for a variant that changes the missing field
    assert ablations.find_record(tmp_path, polar, "cpu") is None
    records, missing = ablations.load_family("optimizer", tmp_path)
    assert [r["variant"] for r in records] == ["sgd"] and missing == ["lm", "adam", "net"]
    _, lm_key = ablations.variant_run_dir("cpu", "optimizer", "lm", tmp_path)
    write("cpu-b", lm_key)
    # the method's run serves every family
    records, missing = ablations.load_family("schedule", tmp_path)
    assert [r["variant"] for r in records] == ["iteration_first"] and missing == ["level_first"]
    assert records[0]["name"] == "cpu-schedule-iteration_first"
    _, trained_key = ablations.variant_run_dir("cpu", "optimizer", "lm", tmp_path, train=False)
    assert ablations.find_record(tmp_path, trained_key, "cpu") is None  # untrained is another run


def test_learned_model_wiring_and_named_config_train_step(tiny_batch):
    from hiacc_jax import train as tr

    for scale in SCALES:
        exp = configs.get_config(f"{scale}-projection-g2sp_learned")
        assert exp.model.projection == "g2sp_learned" and not exp.model.unet.overhead_reshape
        assert exp.model.grd_unet.overhead_reshape and not exp.model.unet.overhead_reshape
        H, W = exp.data.grd_hw
        assert W == 4 * H and exp.data.sat_side_px == 2 * H  # the sizes the reshape needs
    with pytest.raises(ValueError, match="overhead_reshape must be False"):
        ModelConfig(unet=UNetConfig.compact(16, overhead_reshape=True))
    sat, grd, K = tiny_batch  # sat 32², ground 16×64: overhead maps 4², 8², 16²
    # shrunk: compact widths, one LM step at the finest level (3 steps triple the compile time)
    mc = exp.model.replace(
        unet=UNetConfig.compact(16), lm=exp.model.lm.replace(n_iters=1, levels=(2,))
    )
    variables = init_model(mc, jax.random.PRNGKey(0))
    model = CrossViewLocalizer(mc)
    sf, gf, _ = jax.eval_shape(
        lambda v: model.apply(v, sat, grd, method=CrossViewLocalizer.extract), variables
    )
    assert all(
        gf[lv].shape == sf[lv].shape == (2, 4 * 2**lv, 4 * 2**lv, mc.unet.level_channels(lv))
        for lv in (0, 1, 2)
    )
    train_cfg = dataclasses.replace(exp.train, vgg16_weights=None, remat=False)
    state = tr.init_train_state(mc, train_cfg)
    before = jax.tree.map(np.asarray, state.params)
    batch = {"sat": sat, "grd": grd, "K": K, "pose": jnp.asarray([[0.2, -0.1, 0.3]] * 2)}
    state, metrics = tr.make_train_step(mc, train_cfg)(state, batch)
    assert np.isfinite(float(metrics["loss"])) and float(metrics["grad_norm"]) > 0
    moved = jax.tree.map(
        lambda a, b: bool(np.any(np.asarray(a) != b)), state.params["features"]["grd_net"],
        before["features"]["grd_net"],
    )  # fmt: skip
    assert moved["conv_dec2_3"]["kernel"] and moved["conv0"]["kernel"]
    with pytest.raises(ValueError, match="W == 4\\*H"):
        jax.eval_shape(model.apply, variables, sat, grd[:, :, :60], K)


def test_every_ablation_variant_has_the_papers_row():
    """The paper's KITTI Test1 numbers exist for every variant the paper tabulates (the
    known-orientation result is only a figure) and each row has the nine percentage columns."""
    from experiments.ablations import FAMILIES
    from hiacc_jax.eval.ablation_tables import PAPER_KITTI_TEST1, PCT_COLUMNS

    for family, variants in FAMILIES.items():
        if family in ("orientation", "beyond"):  # a figure only; not in the paper
            assert family not in PAPER_KITTI_TEST1
            continue
        for variant in variants:
            row = PAPER_KITTI_TEST1[family].get(variant)
            assert row is not None, (family, variant)
            assert len(row) == len(PCT_COLUMNS), (family, variant)
            assert all(0.0 <= v <= 100.0 for v in row), (family, variant)
    # G2SP NN (Table 3): laterally worse than the method, better in azimuth.
    paper = PAPER_KITTI_TEST1["projection"]
    nn, ours = paper["g2sp_learned"], paper["s2gp_homography"]
    assert nn[0] < ours[0] and nn[6] > ours[6]


def test_seed_tables_take_the_splits_every_run_was_evaluated_on():
    from experiments import ablations

    a = {"summaries": {"Test1": {}, "Test2": {}}}
    b = {"summaries": {"Test1": {}}}
    assert ablations.record_splits([a, a]) == ["Test1", "Test2"]
    assert ablations.record_splits([a, b]) == ["Test1"]
    with pytest.raises(ValueError, match="share no evaluated split"):
        ablations.record_splits([{"summaries": {"Test2": {}}}, b])
