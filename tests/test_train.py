"""Training: the step (smoke, loss decrease), resume exactness, run directories, validation carve,
data parallelism (2 CPU devices in a subprocess)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hiacc_jax import checkpoints, config, parallel, train_data
from hiacc_jax import train as tr
from hiacc_jax.config import DataConfig, LMConfig, ModelConfig, TrainConfig, UNetConfig
from hiacc_jax.data import synthetic as syn
from hiacc_jax.data.synthetic.town import TownConfig
from hiacc_jax.eval import prediction

REPO = Path(__file__).resolve().parents[1]
TINY_TOWN = TownConfig(side_m=80.0, margin_m=52.0, road_spacing_m=(35.0, 50.0))
#: One tiny model for every test here (one compilation of the step and the forward per process).
TINY_MODEL = ModelConfig.compact(8, lm=LMConfig(n_iters=1))
TINY_SAT, TINY_GRD = 64, (32, 128)


def tiny_train_config(**kw) -> TrainConfig:
    base = dict(
        batch_size=1,
        epochs=2,
        learning_rate=1e-3,
        val_fraction=0.3,
        eval_batch_size=2,  # the forward of tests/test_evaluate.py (one compilation)
        log_every_steps=1,
        checkpoint_every_steps=2,
        keep_checkpoints=2,
    )
    base.update(kw)
    return TrainConfig(**base)


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("world")
    # 10 frames: 6 train (2 drives of 3), 2 test1, 2 test2; full-size ground images (the
    # reader checks them against the calibration) resized by the reader.
    syn.write_dataset(root, frames=10, seed=5, frames_per_drive=3, town=TINY_TOWN)
    return root


@pytest.fixture(scope="module")
def data_cfg(world) -> DataConfig:
    return DataConfig(root=str(world), sat_side_px=TINY_SAT, grd_hw=TINY_GRD, num_workers=0)


def _batch(data_cfg, n=1, epoch=0):
    ds = train_data.training_datasets(
        TINY_MODEL, data_cfg, tiny_train_config(), Path(data_cfg.root) / "_s"
    )[0]
    items = [ds.item(i, epoch=epoch) for i in range(n)]
    return {k: np.stack([it[k] for it in items]) for k in parallel.MODEL_KEYS}


# ----------------------------------------------------------------------------------------------
# the step


def test_one_step_smoke(data_cfg):
    """One step of the real configuration shrunk (the default model at compact width, tiny
    images, one LM round): finite loss, every parameter of both branches moves, step counted."""
    cfg = tiny_train_config()
    mesh = parallel.make_mesh()
    state = tr.replicate_state(tr.init_train_state(TINY_MODEL, cfg), mesh)
    # (a separate copy: a numpy view of the state's own buffers would pin them against donation)
    before = jax.tree.map(np.asarray, tr.init_train_state(TINY_MODEL, cfg).params)
    step = tr.make_train_step(TINY_MODEL, cfg, mesh=mesh)
    old = state
    state, m = step(state, parallel.shard_batch(_batch(data_cfg), mesh))
    m = jax.device_get(m)
    assert int(state.step) == 1
    # the step donates its input state: the old buffers are reused for the new state
    assert all(leaf.is_deleted() for leaf in jax.tree.leaves(old.params))
    assert np.isfinite(m["loss"]) and m["loss"] > 0 and m["grad_norm"] > 0
    assert float(m["lr"]) == pytest.approx(1e-3)
    after = jax.tree.map(np.asarray, state.params)
    moved = jax.tree.map(lambda a, b: bool(np.any(a != b)), before, after)
    flat = jax.tree_util.tree_flatten_with_path(moved)[0]
    # The confidence heads are unused with use_confidence=False (no gradient): all else moves.
    stuck = [
        jax.tree_util.keystr(p) for p, v in flat if not v and "conf" not in jax.tree_util.keystr(p)
    ]
    assert not stuck, stuck
    assert {"sat_net", "grd_net"} <= set(state.params["features"])


def _ynn_fusions_with_reductions(hlo_text: str) -> int:
    import re

    lines = [ln for ln in hlo_text.splitlines() if re.match(r"\s*%ynn_fusion[.\d]* = ", ln)]
    return sum("reduce" in ln.split("op_name=", 1)[-1] for ln in lines)


@pytest.mark.skipif(jax.default_backend() != "cpu", reason="a CPU compiler option")
def test_cpu_train_step_keeps_reductions_out_of_ynnpack(data_cfg):
    """The step is compiled with tr.CPU_TRAIN_COMPILER_OPTIONS: no YNNPACK fusion of a
    reduction, while XLA's default set (the option with the reduce type added back) makes
    some; the loss agrees to float32 summation order."""
    cfg = tiny_train_config()
    state = tr.init_train_state(TINY_MODEL, cfg)
    batch = jax.tree.map(jnp.asarray, _batch(data_cfg))
    lowered = tr.make_train_step(TINY_MODEL, cfg).lower(state, batch)
    ours = lowered.compile()
    key = "xla_cpu_experimental_ynn_fusion_type"
    with_reduce = tr.CPU_TRAIN_COMPILER_OPTIONS[key] + ",LIBRARY_FUSION_TYPE_REDUCE"
    other = lowered.compile(compiler_options={key: with_reduce})
    assert _ynn_fusions_with_reductions(ours.as_text()) == 0
    assert _ynn_fusions_with_reductions(other.as_text()) > 0
    loss_a = float(ours(tr.init_train_state(TINY_MODEL, cfg), batch)[1]["loss"])
    loss_b = float(other(tr.init_train_state(TINY_MODEL, cfg), batch)[1]["loss"])
    assert loss_a == pytest.approx(loss_b, rel=1e-5)


def test_loss_decreases_on_a_fixed_batch(data_cfg):
    """A few dozen steps on one synthetic batch: the loss of spec §10 must go down (it cannot if
    the gradient through the unrolled LM has the wrong sign or does not reach the networks)."""
    cfg = tiny_train_config()
    mesh = parallel.make_mesh()
    state = tr.replicate_state(tr.init_train_state(TINY_MODEL, cfg), mesh)
    step = tr.make_train_step(TINY_MODEL, cfg, mesh=mesh)
    batch = parallel.shard_batch(_batch(data_cfg), mesh)
    losses = []
    for _ in range(30):
        state, m = step(state, batch)
        losses.append(float(m["loss"]))
    assert np.mean(losses[-5:]) < 0.7 * losses[0], losses


@pytest.mark.slow
def test_loss_forms_and_remat_in_the_step(data_cfg):
    """The step's loss is pose_loss of the forward's iterates in the configured form (the sum
    form is the paper's Eq. 8, not the reference mean); remat changes nothing but memory: same
    loss, same gradient (hence the same Adam moments), same new parameters."""
    from hiacc_jax.losses import pose_loss

    batch = _batch(data_cfg, n=1)
    params0 = tr.init_train_state(TINY_MODEL, tiny_train_config()).params
    fwd = prediction.make_forward(TINY_MODEL)
    draws = prediction.reset_draws_for(jax.random.PRNGKey(0), 1, TINY_MODEL)
    poses = fwd(params0, batch["sat"], batch["grd"], batch["K"], draws)["poses"]
    out = {}
    for form, remat in (("reference", False), ("sum", False), ("sum", True)):
        cfg = tiny_train_config(loss_form=form, remat=remat)
        state = tr.init_train_state(TINY_MODEL, cfg)
        state, m = tr.make_train_step(TINY_MODEL, cfg)(state, parallel.shard_batch(batch, None))
        expect = float(pose_loss(poses, jnp.asarray(batch["pose"]), TINY_MODEL.lm, form=form))
        assert float(m["loss"]) == pytest.approx(expect, rel=1e-4), (form, remat)
        assert "dense_loss" not in m  # the paper's step: no dense term
        out[form, remat] = (float(m["loss"]), jax.device_get(state))
    assert out["sum", False][0] != pytest.approx(out["reference", False][0], rel=1e-2)
    a, b = out["sum", False][1], out["sum", True][1]
    mu_a = jax.tree.leaves(a.opt_state.inner_state[0].mu)
    mu_b = jax.tree.leaves(b.opt_state.inner_state[0].mu)
    for x, y in zip(mu_a, mu_b, strict=True):
        scale = max(float(np.max(np.abs(x))), 1e-12)
        assert float(np.max(np.abs(np.asarray(x) - np.asarray(y)))) <= 1e-4 * scale
    assert tr.build_model(TINY_MODEL, remat=True).config.lm.remat_steps
    assert not tr.build_model(TINY_MODEL).config.lm.remat_steps


def test_optimizer_is_adam_with_the_papers_betas():
    """Two updates of make_optimizer against Adam written out (β1 0.9, β2 0.999, ε 1e-8, bias
    correction): a different optimizer or different β would give different updates."""
    cfg = TrainConfig(learning_rate=1e-4)
    assert (cfg.beta1, cfg.beta2, cfg.eps) == (0.9, 0.999, 1e-8)
    tx = tr.make_optimizer(cfg)
    params = {"w": jnp.array([0.5, -1.0, 2.0])}
    state = tx.init(params)
    grads = [np.array([0.3, -2.0, 1e-3]), np.array([-0.1, 0.5, 4.0])]
    m = v = np.zeros(3)
    for t, g in enumerate(grads, start=1):
        upd, state = tx.update({"w": jnp.asarray(g, jnp.float32)}, state, params)
        m = 0.9 * m + 0.1 * g
        v = 0.999 * v + 0.001 * g * g
        expect = -1e-4 * (m / (1 - 0.9**t)) / (np.sqrt(v / (1 - 0.999**t)) + 1e-8)
        np.testing.assert_allclose(np.asarray(upd["w"]), expect, rtol=1e-5)


def test_vgg16_initialisation_when_its_file_is_given(tmp_path):
    """TrainConfig.vgg16_weights puts torchvision VGG16's features.{0..14} into both encoders
    (the rest stays at the seeded init); a missing file is an error naming it."""
    from hiacc_jax.models.localizer import init_model

    rng = np.random.default_rng(0)
    convs = {0: (64, 3), 2: (64, 64), 5: (128, 64), 7: (128, 128), 10: (256, 128)}
    convs.update({12: (256, 256), 14: (256, 256)})
    sd = {}
    for idx, (o, i) in convs.items():
        sd[f"features.{idx}.weight"] = rng.standard_normal((o, i, 3, 3)).astype(np.float32)
        sd[f"features.{idx}.bias"] = rng.standard_normal(o).astype(np.float32)
    path = tmp_path / "vgg16.npz"
    np.savez(path, **sd)
    model = ModelConfig()
    state = tr.init_train_state(model, TrainConfig(vgg16_weights=str(path)))
    plain = tr.init_train_state(model, TrainConfig()).params
    feats = state.params["features"]
    for branch in ("sat_net", "grd_net"):
        for idx in convs:
            np.testing.assert_array_equal(
                np.asarray(feats[branch][f"conv{idx}"]["kernel"]),
                sd[f"features.{idx}.weight"].transpose(2, 3, 1, 0),
            )
        dec = [k for k in feats[branch] if k.startswith("conv_dec")]
        assert dec
        for k in dec:  # decoders keep the seeded init
            np.testing.assert_array_equal(
                np.asarray(feats[branch][k]["kernel"]),
                np.asarray(plain["features"][branch][k]["kernel"]),
            )
    # the seeded init is init_model's with the first half of the split key
    ref = init_model(model, jax.random.split(jax.random.PRNGKey(0))[0])["params"]
    np.testing.assert_array_equal(
        np.asarray(ref["features"]["sat_net"]["conv0"]["kernel"]),
        np.asarray(plain["features"]["sat_net"]["conv0"]["kernel"]),
    )
    with pytest.raises(FileNotFoundError, match="nope.pth"):
        tr.init_train_state(model, TrainConfig(vgg16_weights=str(tmp_path / "nope.pth")))


def test_learning_rate_schedule_and_reset():
    ref = tiny_train_config(lr_schedule="reference", learning_rate=1e-4)
    assert ref.learning_rate_at(0) == pytest.approx(1e-4)
    assert ref.learning_rate_at(1) == pytest.approx(0.99e-4)
    assert tiny_train_config().learning_rate_at(7) == pytest.approx(1e-3)
    tx = tr.make_optimizer(ref)
    s = tr.with_learning_rate(tx.init({"w": jnp.zeros(2)}), 0.5)
    assert float(s.hyperparams["learning_rate"]) == 0.5
    cos = tiny_train_config(lr_schedule="cosine", learning_rate=1e-3, epochs=4)
    assert [cos.learning_rate_at(e) for e in range(4)] == pytest.approx(
        [1e-3, 1e-3 * (1 + 2**-0.5) / 2, 0.5e-3, 1e-3 * (1 - 2**-0.5) / 2]
    )
    # a run cut by max_steps: the schedule spans the epochs it really takes
    assert tiny_train_config(epochs=40, max_steps=7).run_epochs(3) == 3
    assert tiny_train_config(epochs=2).run_epochs(3) == 2
    assert cos.learning_rate_at(1, n_epochs=2) == pytest.approx(0.5e-3)
    with pytest.raises(ValueError, match="lr_schedule"):
        TrainConfig(lr_schedule="linear")
    with pytest.raises(ValueError, match="val_every_epochs"):
        TrainConfig(val_every_epochs=0)
    with pytest.raises(ValueError, match="loss_form"):
        TrainConfig(loss_form="l2")


# ----------------------------------------------------------------------------------------------
# resume


class _Killed(Exception):
    pass


def test_kill_and_resume_gives_the_same_parameters(data_cfg, tmp_path):
    """Killed after step 5 (checkpoints every 2 steps, 3 steps per epoch: the resume starts
    mid-epoch at step 4 and redoes step 5), resumed: bit-identical to an uninterrupted run."""
    cfg = tiny_train_config()
    mesh = parallel.make_mesh()
    full = tr.train(TINY_MODEL, data_cfg, cfg, tmp_path / "full", mesh=mesh, progress=False)
    assert full.steps_per_epoch == 3 and int(full.state.step) == 6

    def kill(step, _metrics):
        if step == 5:
            raise _Killed

    with pytest.raises(_Killed):
        tr.train(
            TINY_MODEL, data_cfg, cfg, tmp_path / "cut", mesh=mesh, progress=False, on_step=kill
        )
    with pytest.raises(ValueError, match="--resume"):
        tr.train(TINY_MODEL, data_cfg, cfg, tmp_path / "cut", mesh=mesh, progress=False)
    resumed = tr.train(
        TINY_MODEL, data_cfg, cfg, tmp_path / "cut", mesh=mesh, progress=False, resume=True
    )
    assert int(resumed.state.step) == 6
    # the resumed process ran steps 5 and 6 only
    assert [h["step"] for h in resumed.history if "loss" in h] == [5, 6]
    flat_a = jax.tree_util.tree_leaves(jax.device_get(full.state))
    flat_b = jax.tree_util.tree_leaves(jax.device_get(resumed.state))
    for a, b in zip(flat_a, flat_b, strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert resumed.best_val_loss == full.best_val_loss and resumed.best_step == full.best_step
    assert int(json.loads((tmp_path / "cut" / "config.json").read_text())["resumed"]) == 1
    assert sorted(int(p.name) for p in (tmp_path / "cut" / "checkpoints").iterdir()) == [4, 6]
    # a resume from the step-4 checkpoint really restored step 4 (not a fresh start)
    params6, _ = checkpoints.load_run_params(tmp_path / "cut", "latest")
    fresh = tr.init_train_state(TINY_MODEL, cfg).params
    assert any(
        np.any(np.asarray(a) != np.asarray(b))
        for a, b in zip(jax.tree.leaves(params6), jax.tree.leaves(fresh), strict=True)
    )


def test_best_checkpoint_is_the_lowest_validation_loss(data_cfg, tmp_path, capsys):
    cfg = tiny_train_config(epochs=3)
    res = tr.train(
        TINY_MODEL, data_cfg, cfg, tmp_path / "r", mesh=parallel.make_mesh(), progress=True
    )
    out = capsys.readouterr()
    bars = out.err  # the progress bars (plain lines: not a terminal), with loss and throughput
    assert "train:" in bars and "loss=" in bars and "samples_per_s=" in bars
    assert "\x1b" not in bars and "9/9 step (100 %)" in bars
    # each validation is one line (its bar is drawn on a terminal only)
    assert [line.split(":")[0] for line in out.out.splitlines() if "validation at" in line] == [
        f"validation at step {s} (epoch {s // 3})" for s in (3, 6, 9)
    ]
    vals = [(h["step"], h["val"]["loss"]) for h in res.history if "val" in h]
    assert [s for s, _ in vals] == [3, 6, 9]
    step, loss = min(vals, key=lambda t: t[1])
    assert res.best_step == step and res.best_val_loss == pytest.approx(loss)
    assert [p.name for p in (tmp_path / "r" / "best").iterdir()] == [str(step)]
    log = [
        json.loads(line) for line in (tmp_path / "r" / "train_log.jsonl").read_text().splitlines()
    ]
    assert [e["step"] for e in log if "loss" in e] == list(range(1, 10))
    assert all(e["samples_per_s"] > 0 and np.isfinite(e["loss"]) for e in log if "loss" in e)


def test_validation_every_k_epochs_and_at_the_last_step(data_cfg, tmp_path):
    """``val_every_epochs=2`` with 3 steps per epoch and ``max_steps=8``: validations at the end
    of epoch 2 (step 6) and at the last step (8) only; a run killed at step 7 and resumed gives
    the same parameters, validations and best checkpoint; the cosine schedule spans the 3 epochs
    the run takes."""
    cfg = tiny_train_config(
        epochs=10, max_steps=8, val_every_epochs=2, lr_schedule="cosine", checkpoint_every_steps=2
    )
    mesh = parallel.make_mesh()
    full = tr.train(TINY_MODEL, data_cfg, cfg, tmp_path / "full", mesh=mesh, progress=False)
    assert full.stopped == "max_steps" and int(full.state.step) == 8
    assert [h["step"] for h in full.history if "val" in h] == [6, 8]
    lrs = {h["step"]: h["lr"] for h in full.history if "lr" in h}
    assert lrs[1] == pytest.approx(1e-3) and lrs[4] == pytest.approx(0.75e-3)
    assert lrs[7] == pytest.approx(0.25e-3)

    def kill(step, _metrics):
        if step == 7:
            raise _Killed

    with pytest.raises(_Killed):
        tr.train(TINY_MODEL, data_cfg, cfg, tmp_path / "cut", mesh=mesh, progress=False,
                 on_step=kill)
    resumed = tr.train(
        TINY_MODEL, data_cfg, cfg, tmp_path / "cut", mesh=mesh, progress=False, resume=True
    )
    for a, b in zip(jax.tree_util.tree_leaves(jax.device_get(full.state)),
                    jax.tree_util.tree_leaves(jax.device_get(resumed.state)), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert [h["step"] for h in resumed.history if "val" in h] == [8]
    assert resumed.best_step == full.best_step and resumed.best_val_loss == full.best_val_loss
    log = [json.loads(x) for x in (tmp_path / "cut" / "train_log.jsonl").read_text().splitlines()]
    assert [e["step"] for e in log if "val" in e] == [6, 8]


# ----------------------------------------------------------------------------------------------
# run directory and splits (no JAX compilation)


def test_run_dir_config_is_written_and_protected(tmp_path):
    rec = {"model": {"a": 1}, "data": {"root": "x"}, "train": {"seed": 0, "epochs": 2}}
    run = tmp_path / "run"
    assert checkpoints.prepare_run_dir(run, rec, resume=False) is False
    assert json.loads((run / "config.json").read_text()) == rec
    with pytest.raises(ValueError, match="--resume"):
        checkpoints.prepare_run_dir(run, rec, resume=False)
    other = {**rec, "train": {"seed": 1, "epochs": 2}}
    with pytest.raises(ValueError, match=r"train\.seed: 0 \(run\) vs 1 \(now\)"):
        checkpoints.prepare_run_dir(run, other, resume=True)
    assert json.loads((run / "config.json").read_text()) == rec  # untouched
    longer = {**rec, "train": {"seed": 0, "epochs": 5}}  # a runtime key may change on resume
    assert checkpoints.prepare_run_dir(run, longer, resume=True) is True
    stray = tmp_path / "stray"
    stray.mkdir()
    (stray / "precious.txt").write_text("keep")
    with pytest.raises(ValueError, match="not empty"):
        checkpoints.prepare_run_dir(stray, rec, resume=False)
    assert (stray / "precious.txt").read_text() == "keep"


def test_a_run_written_before_a_field_existed_resumes_while_it_keeps_its_default(tmp_path):
    """A field added to the code after a run was written (absent from its config.json) does
    not stop the resume when the resumed config holds that field's default (the behaviour the
    run had); set to anything else, it differs and the resume is refused, by name."""
    rec = {"model": config.to_dict(TINY_MODEL), "data": config.to_dict(DataConfig()),
           "train": config.to_dict(tiny_train_config())}  # fmt: skip
    old = json.loads(json.dumps(rec))
    del old["train"]["lm_start_radius_m"], old["model"]["lm"]["n_iters"]
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.json").write_text(json.dumps(old))
    # the tiny model's LM runs 1 round, not the default's: an absent n_iters is not taken as 1
    assert TINY_MODEL.lm.n_iters != LMConfig().n_iters
    with pytest.raises(ValueError, match=r"model\.lm\.n_iters: '<absent>' \(run\)") as err:
        checkpoints.prepare_run_dir(run, rec, resume=True)
    assert "lm_start_radius" not in str(err.value)  # absent and at its default: not a difference
    (run / "config.json").write_text(json.dumps({**old, "model": rec["model"]}))
    assert checkpoints.prepare_run_dir(run, rec, resume=True) is True
    moved = {**rec, "train": {**rec["train"], "lm_start_radius_m": 5.0}}
    with pytest.raises(ValueError, match=r"train\.lm_start_radius_m: '<absent>' \(run\) vs 5\.0"):
        checkpoints.prepare_run_dir(run, moved, resume=True)
    assert json.loads((run / "config.json").read_text())["train"] == old["train"]  # untouched


def test_config_round_trip():
    for cfg in (TINY_MODEL, ModelConfig.reference(), ModelConfig(unet=UNetConfig.compact(4))):
        again = config.from_dict(ModelConfig, json.loads(json.dumps(config.to_dict(cfg))))
        assert again == cfg and hash(again) == hash(cfg)
    with pytest.raises(ValueError, match="unknown config keys"):
        config.from_dict(TrainConfig, {"batch": 3})


def _split_file(tmp_path, drives: int, per: int) -> Path:
    lines = [
        f"2011_09_26/2011_09_26_drive_{d:04d}_sync/{i:010d}.png"
        for d in range(drives)
        for i in range(per)
    ]
    p = tmp_path / "train_files.txt"
    p.write_text("\n".join(lines) + "\n")
    return p


def test_carve_validation_by_drive(tmp_path):
    src = _split_file(tmp_path, drives=10, per=4)
    a = train_data.carve_validation(src, tmp_path / "a", fraction=0.2, seed=3)
    b = train_data.carve_validation(src, tmp_path / "b", fraction=0.2, seed=3)
    assert a[0].read_text() == b[0].read_text() and a[1].read_text() == b[1].read_text()
    train = a[0].read_text().split()
    val = [line.split() for line in a[1].read_text().splitlines()]
    assert len(val) == 8 and len(train) == 32  # two whole drives out of ten
    val_paths = {v[0] for v in val}
    assert not val_paths & set(train)
    assert len({p.split("/")[1] for p in val_paths} & {p.split("/")[1] for p in train}) == 0
    offs = np.array([[float(x) for x in v[1:]] for v in val])
    assert offs.shape == (8, 3) and np.all(np.abs(offs) <= 1) and np.std(offs) > 0.2
    c = train_data.carve_validation(src, tmp_path / "c", fraction=0.2, seed=4)
    assert c[1].read_text() != a[1].read_text()
    with pytest.raises(ValueError, match="at least two drives"):
        train_data.carve_validation(
            _split_file(tmp_path, drives=1, per=5), tmp_path / "d", fraction=0.2, seed=0
        )


# ----------------------------------------------------------------------------------------------
# data parallel


_TWO_DEVICE_SCRIPT = textwrap.dedent(
    """
    import jax, numpy as np
    assert jax.device_count() == 2, jax.devices()
    from hiacc_jax import parallel
    from hiacc_jax import train as tr
    from hiacc_jax.config import LMConfig, ModelConfig, TrainConfig
    model = ModelConfig.compact(8, lm=LMConfig(n_iters=1))
    cfg = TrainConfig(batch_size=2, learning_rate=1e-3)
    rng = np.random.default_rng(0)
    A, H, W = 64, 32, 128
    K = np.array([[70.0, 0, 63.5], [0, 70.0, 15.5], [0, 0, 1]], np.float32)
    batch = {"sat": rng.random((2, A, A, 3), dtype=np.float32),
             "grd": rng.random((2, H, W, 3), dtype=np.float32),
             "K": np.stack([K, K]), "pose": rng.uniform(-1, 1, (2, 3)).astype(np.float32)}
    out = {}
    for n in (1, 2):
        mesh = parallel.make_mesh(jax.devices()[:n])
        state = tr.replicate_state(tr.init_train_state(model, cfg), mesh)
        step = tr.make_train_step(model, cfg, mesh=mesh)
        sharded = parallel.shard_batch(batch, mesh)
        if n == 2:
            assert len(sharded["sat"].sharding.device_set) == 2
        state, m = step(state, sharded)
        if n == 2:
            leaf = jax.tree.leaves(state.params)[0]
            assert leaf.sharding.is_fully_replicated and len(leaf.sharding.device_set) == 2
        adam = jax.device_get(state.opt_state.inner_state[0])
        out[n] = (float(m["loss"]), float(m["grad_norm"]),
                  [np.asarray(x) for x in jax.tree.leaves(jax.device_get(state.params))],
                  [np.asarray(x) for x in jax.tree.leaves(adam.mu)])
    (l1, g1, p1, mu1), (l2, g2, p2, mu2) = out[1], out[2]
    np.testing.assert_allclose(l2, l1, rtol=1e-5)
    np.testing.assert_allclose(g2, g1, rtol=1e-5)
    # Adam's first moment after one step is 0.1 * gradient: the gradients agree leaf by leaf
    worst_g = 0.0
    worst_p = 0.0
    for a, b, pa, pb in zip(mu1, mu2, p1, p2):
        scale = max(float(np.max(np.abs(a))), 1e-12)
        worst_g = max(worst_g, float(np.max(np.abs(a - b))) / scale)
        # Adam's first update is lr * g / (|g| + eps): only near-zero gradients may flip it
        big = np.abs(a) > 1e-3 * scale
        if big.any():
            worst_p = max(worst_p, float(np.max(np.abs(pa - pb)[big])))
    assert worst_g < 1e-4, worst_g
    assert worst_p < 1e-6, worst_p
    try:
        three = {k: v[:1].repeat(3, 0) for k, v in batch.items()}
        parallel.shard_batch(three, parallel.make_mesh())
        raise AssertionError("3 samples over 2 devices must be refused")
    except ValueError as e:
        assert "divisible" in str(e)
    print("OK", l1, l2, worst_g, worst_p)
    """
)


@pytest.mark.slow
def test_two_device_step_equals_one_device_step():
    """On 2 forced CPU devices (subprocess): the batch-sharded step with replicated parameters
    gives the loss, the gradients and the update of the 1-device step on the same global batch."""
    env = {
        **os.environ,
        "XLA_FLAGS": "--xla_force_host_platform_device_count=2",
        "JAX_PLATFORMS": "cpu",
    }
    proc = subprocess.run(
        [sys.executable, "-c", _TWO_DEVICE_SCRIPT],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "OK" in proc.stdout
