"""Fault injection (issue 16): kills at chosen points of a training run and its resume, broken
checkpoints, failed first starts, non-finite training, bad numeric config values.

A tiny synthetic world and the tiny model of ``tests/test_train.py`` (its compilations are
shared). The default suite kills in process (an exception raised at the chosen point: the same
files are left behind as by a kill, nothing after it runs); the ``slow`` tests kill a training
subprocess with SIGKILL, including in the middle of an orbax checkpoint write.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import shutil
import subprocess
import sys
import textwrap
import typing
from pathlib import Path

import jax
import numpy as np
import pytest
from test_train import TINY_MODEL, TINY_TOWN, tiny_train_config

from hiacc_jax import checkpoints, config, parallel
from hiacc_jax import train as tr
from hiacc_jax.config import DataConfig, LMConfig, ModelConfig, TrainConfig, UNetConfig
from hiacc_jax.data import synthetic as syn
from hiacc_jax.data.errors import MissingFileError
from hiacc_jax.eval.ford import FordConfig
from hiacc_jax.inference.types import InferenceOptions
from hiacc_jax.sequence.kalman import KalmanConfig
from hiacc_jax.sequence.tracking import TrackerConfig

REPO = Path(__file__).resolve().parents[1]
TINY_SAT, TINY_GRD = 64, (32, 128)


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("world")
    syn.write_dataset(root, frames=10, seed=5, frames_per_drive=3, town=TINY_TOWN)
    return root


@pytest.fixture(scope="module")
def data_cfg(world) -> DataConfig:
    return DataConfig(root=str(world), sat_side_px=TINY_SAT, grd_hw=TINY_GRD, num_workers=0)


class _Killed(Exception):
    """Stands for a kill: raised at the chosen point, nothing after it runs."""


def _train(data_cfg, run, cfg=None, **kw):
    cfg = tiny_train_config() if cfg is None else cfg
    return tr.train(TINY_MODEL, data_cfg, cfg, run, mesh=parallel.make_mesh(), progress=False, **kw)


def _leaves(tree):
    return [np.asarray(x) for x in jax.tree.leaves(jax.device_get(tree))]


def _assert_same(a, b):
    la, lb = _leaves(a), _leaves(b)
    assert len(la) == len(lb)
    for x, y in zip(la, lb, strict=True):
        np.testing.assert_array_equal(x, y)


def _log(run: Path) -> list[dict]:
    return [json.loads(x) for x in (run / checkpoints.LOG_FILE).read_text().splitlines()]


def _val_history(run: Path) -> list[tuple[int, float]]:
    return [(e["step"], e["val"]["loss"]) for e in _log(run) if "val" in e]


@pytest.fixture(scope="module")
def full(data_cfg, tmp_path_factory):
    """The uninterrupted run: 2 epochs of 3 steps, checkpoints every 2 steps (+ epoch ends)."""
    run = tmp_path_factory.mktemp("full") / "run"
    res = _train(data_cfg, run)
    assert res.steps_per_epoch == 3 and int(res.state.step) == 6
    return run, res


def _assert_like_full(run: Path, full_run: Path):
    """Bit-identical best and latest parameters, validation history and step log."""
    for which in ("best", "latest"):
        a, _ = checkpoints.load_run_params(full_run, which)
        b, _ = checkpoints.load_run_params(run, which)
        _assert_same(a, b)
    assert sorted(p.name for p in (run / "best").iterdir()) == sorted(
        p.name for p in (full_run / "best").iterdir()
    )
    assert _val_history(run) == _val_history(full_run)
    steps = [e["step"] for e in _log(run) if "loss" in e]
    assert steps == [e["step"] for e in _log(full_run) if "loss" in e] == list(range(1, 7))
    for a, b in zip(
        [e for e in _log(run) if "loss" in e],
        [e for e in _log(full_run) if "loss" in e],
        strict=True,
    ):
        assert a["loss"] == b["loss"]


# ----------------------------------------------------------------------------------------------
# kills during validation, after the last checkpoint (in process)


@pytest.mark.parametrize("n_call", [1, 2], ids=["epoch0_validation", "epoch1_validation"])
def test_kill_during_validation_resumes_bit_identically(
    data_cfg, full, tmp_path, monkeypatch, n_call
):
    """A kill inside the n-th epoch-end validation: the resumed run redoes that validation (its
    checkpoint is written after it), the epoch-0 entry is not lost, the log does not repeat."""
    real = tr.validate
    calls = []

    def dying(*a, **k):
        calls.append(1)
        if len(calls) == n_call:
            raise _Killed
        return real(*a, **k)

    monkeypatch.setattr(tr, "validate", dying)
    run = tmp_path / "cut"
    with pytest.raises(_Killed):
        _train(data_cfg, run)
    monkeypatch.setattr(tr, "validate", real)
    # the epoch end of the killed validation has no checkpoint yet
    assert 3 * n_call not in [int(p.name) for p in (run / "checkpoints").iterdir()]
    resumed = _train(data_cfg, run, resume=True)
    assert int(resumed.state.step) == 6
    _assert_like_full(run, full[0])
    assert resumed.best_step == full[1].best_step
    assert resumed.best_val_loss == full[1].best_val_loss


def test_kill_after_the_last_checkpoint(data_cfg, full, tmp_path):
    """Killed after the final step's checkpoint and validation: the resume does nothing more and
    the run equals the uninterrupted one; a second resume neither."""

    def kill(step, _m):
        if step == 5:
            raise _Killed

    run = tmp_path / "cut"
    # a kill at step 5 leaves checkpoints 2, 3 (epoch end, validated) and 4
    with pytest.raises(_Killed):
        _train(data_cfg, run, on_step=kill)
    _train(data_cfg, run, resume=True)
    again = _train(data_cfg, run, resume=True)
    assert [h for h in again.history if "loss" in h] == []  # nothing redone
    _assert_like_full(run, full[0])
    assert json.loads((run / "config.json").read_text())["resumed"] == 2


# ----------------------------------------------------------------------------------------------
# a broken newest checkpoint


def _truncate_tensorstore(step_dir: Path):
    files = [p for p in (step_dir / "state").rglob("*") if p.is_file() and "d" in p.parts]
    assert files
    for p in files:
        data = p.read_bytes()
        p.write_bytes(data[: len(data) // 2])


def _empty_meta(step_dir: Path):
    (step_dir / "meta" / "metadata").write_text("")


def _empty_state_metadata(step_dir: Path):
    (step_dir / "state" / "_METADATA").write_text("")


CORRUPTIONS = {
    "truncated_tensorstore": _truncate_tensorstore,
    "empty_meta_json": _empty_meta,
    "empty_state_metadata": _empty_state_metadata,
}


@pytest.mark.parametrize("how", sorted(CORRUPTIONS))
def test_resume_falls_back_past_a_broken_newest_checkpoint(data_cfg, full, tmp_path, how):
    """Killed at step 5 (checkpoints 3 and 4 kept), checkpoint 4 broken: the resume warns naming
    it, moves it to broken/, continues from 3 and ends bit-identical to the uninterrupted run;
    ``load_run_params(run, "latest")`` falls back the same way (read-only)."""

    def kill(step, _m):
        if step == 5:
            raise _Killed

    run = tmp_path / "cut"
    with pytest.raises(_Killed):
        _train(data_cfg, run, on_step=kill)
    assert sorted(int(p.name) for p in (run / "checkpoints").iterdir()) == [3, 4]
    CORRUPTIONS[how](run / "checkpoints" / "4")
    with pytest.warns(checkpoints.BrokenCheckpointWarning, match=r"checkpoints/4"):
        params, _ = checkpoints.load_run_params(run, "latest")
    assert (run / "checkpoints" / "4").is_dir()  # loading never moves anything
    from experiments.cli import run_checkpoint

    with pytest.warns(checkpoints.BrokenCheckpointWarning, match=r"checkpoints/4"):
        got = checkpoints.load_run_checkpoint(run, "latest")
    assert (got.source, got.step) == ("latest", 3)  # the step really read, not the newest folder
    _assert_same(got.params, params)
    with pytest.warns(checkpoints.BrokenCheckpointWarning, match=r"checkpoints/4"):
        _, title = run_checkpoint(run, "latest")
    assert title == "latest checkpoint, step 3"
    from hiacc_jax.inference import Localizer

    with pytest.warns(checkpoints.BrokenCheckpointWarning, match=r"checkpoints/4"):
        loc = Localizer.from_checkpoint(run, "latest")
    _assert_same(loc.params, params)  # checkpoint 3's
    with pytest.warns(checkpoints.BrokenCheckpointWarning, match=r"checkpoints/4.*moved to"):
        resumed = _train(data_cfg, run, resume=True)
    assert (run / "broken" / "checkpoints-4").is_dir()
    assert [h["step"] for h in resumed.history if "loss" in h] == [4, 5, 6]
    _assert_like_full(run, full[0])


def test_a_run_without_best_gives_its_latest_checkpoint_with_a_warning(full, tmp_path):
    """``best/`` removed: ``Localizer.from_checkpoint(run)`` reads the latest checkpoint, warns
    naming the run and the step, and says so in ``checkpoint`` (as the CLI's title does); with
    ``best/`` there, the best one, no warning."""
    import warnings

    from experiments.cli import run_checkpoint
    from hiacc_jax.inference import Localizer

    def quietly(*args):  # a CheckpointFallbackWarning here fails the test
        with warnings.catch_warnings():
            warnings.simplefilter("error", checkpoints.CheckpointFallbackWarning)
            return Localizer.from_checkpoint(*args)

    loc = quietly(full[0])
    best = checkpoints.load_run_checkpoint(full[0], "best")
    assert best.source == "best" and loc.checkpoint == f"best checkpoint, step {best.step}"
    _assert_same(loc.params, best.params)
    run = tmp_path / "no-best"
    shutil.copytree(full[0], run)
    shutil.rmtree(run / "best")
    latest, _ = checkpoints.load_run_params(full[0], "latest")
    fallback = checkpoints.CheckpointFallbackWarning
    with pytest.warns(fallback, match=rf"{run}: no intact best.*step 6"):
        loc = Localizer.from_checkpoint(run)
    assert loc.checkpoint == "no best/: its latest checkpoint, step 6"
    _assert_same(loc.params, latest)
    assert run_checkpoint(run, "best")[1] == loc.checkpoint
    loc = quietly(run, "latest")  # what was asked for
    assert loc.checkpoint == "latest checkpoint, step 6"


def test_no_intact_checkpoint_is_a_clear_error_and_keeps_the_counter(data_cfg, full, tmp_path):
    """Every checkpoint broken: load_run_params and the resume raise a ValueError naming the run
    (no raw traceback), and config.json's resume counter is not bumped by the failed resume."""
    run = tmp_path / "copy"
    shutil.copytree(full[0], run)
    for sub in ("checkpoints", "best"):
        for d in (run / sub).iterdir():
            _empty_meta(d)
            _truncate_tensorstore(d)
    with pytest.warns(checkpoints.BrokenCheckpointWarning):
        with pytest.raises(ValueError, match=rf"{run}.*no intact checkpoint"):
            checkpoints.load_run_params(run, "latest")
    from hiacc_jax.inference import Localizer

    with pytest.warns(checkpoints.BrokenCheckpointWarning):
        with pytest.raises(ValueError, match="no intact checkpoint"):
            Localizer.from_checkpoint(run, "latest")
    before = json.loads((run / "config.json").read_text())
    with pytest.warns(checkpoints.BrokenCheckpointWarning):
        with pytest.raises(ValueError, match="no intact checkpoint"):
            _train(data_cfg, run, resume=True)
    assert json.loads((run / "config.json").read_text()) == before
    assert "resumed" not in before


# ----------------------------------------------------------------------------------------------
# a failed first start


def test_failed_first_start_is_undone_and_the_retry_works(data_cfg, tmp_path):
    """A dataset error after config.json was written (a missing training list): the start's
    files go, so the corrected retry into the same directory starts."""
    run = tmp_path / "runs" / "x"
    bad = dataclasses.replace(data_cfg, train_list="nope.txt")
    with pytest.raises(MissingFileError, match="nope.txt"):
        _train(bad, run, tiny_train_config(epochs=1, max_steps=1))
    assert not run.exists()
    # an existing directory that the start did not create stays (empty)
    run.mkdir(parents=True)
    with pytest.raises(MissingFileError, match="nope.txt"):
        _train(bad, run, tiny_train_config(epochs=1, max_steps=1))
    assert run.is_dir() and not any(run.iterdir())
    res = _train(data_cfg, run, tiny_train_config(epochs=1, max_steps=1))
    assert int(res.state.step) == 1 and (run / "config.json").is_file()


def test_failed_first_ford_start_is_undone(tmp_path):
    """The Ford path goes through the same train(): a Ford root without the log is undone."""
    root = tmp_path / "ford"
    root.mkdir()
    run = tmp_path / "run"
    data = DataConfig(root=str(root), sat_side_px=TINY_SAT, grd_hw=TINY_GRD, num_workers=0)
    ford = FordConfig(train_logs=("2017-10-26/V2/Log1",), test_logs=("2017-08-04/V2/Log1",))
    with pytest.raises((FileNotFoundError, ValueError)):
        tr.train_ford(TINY_MODEL, data, ford, tiny_train_config(), run, progress=False)
    assert not run.exists()


def test_a_resumed_run_is_never_removed(data_cfg, full, tmp_path):
    """The undo is for first starts only: a failing resume leaves the run as it was."""
    run = tmp_path / "copy"
    shutil.copytree(full[0], run)
    names = sorted(str(p.relative_to(run)) for p in run.rglob("*"))

    def failing(*_a):
        raise FileNotFoundError("the data went away")

    with pytest.raises(FileNotFoundError, match="went away"):
        _train(data_cfg, run, resume=True, datasets=failing)
    assert sorted(str(p.relative_to(run)) for p in run.rglob("*")) == names


# ----------------------------------------------------------------------------------------------
# non-finite training


class _Poisoned:
    """The training inputs with NaN labels from ``epoch`` on (an injected NaN)."""

    def __init__(self, ds, epoch):
        self.ds, self.epoch = ds, epoch

    def __len__(self):
        return len(self.ds)

    def __getattr__(self, name):
        return getattr(self.ds, name)

    def item(self, index, epoch=0):
        it = dict(self.ds.item(index, epoch=epoch))
        if epoch >= self.epoch:
            it["pose"] = np.full_like(it["pose"], np.nan)
        return it


def test_non_finite_training_stops_and_keeps_the_finite_best(data_cfg, full, tmp_path):
    """NaN labels from epoch 1: the step after epoch 0 makes loss, gradients and parameters
    non-finite; training stops with an error naming the step, nothing of it is saved, best/ and
    the checkpoints are epoch 0's (bit-identical to the uninterrupted run's step 3)."""
    from hiacc_jax.train_data import training_datasets

    def poisoned(model_config, data, cfg, split_dir):
        train, val = training_datasets(model_config, data, cfg, split_dir)
        return _Poisoned(train, 1), val

    run = tmp_path / "nan"
    with pytest.raises(tr.NonFiniteTrainingError, match=r"step 4 \(epoch 1\): the loss"):
        _train(data_cfg, run, datasets=poisoned)
    assert [p.name for p in (run / "best").iterdir()] == ["3"]
    assert sorted(int(p.name) for p in (run / "checkpoints").iterdir()) == [2, 3]
    params, _ = checkpoints.load_run_params(run, "best")
    assert all(np.all(np.isfinite(x)) for x in _leaves(params))
    assert _val_history(run) == _val_history(full[0])[:1]


def test_huge_learning_rate_stops_training(data_cfg, tmp_path):
    """learning_rate=1e30: Adam's first update puts the parameters at ~1e30; the next steps
    overflow. The trainer stops with the error instead of saving NaN parameters as best."""
    run = tmp_path / "huge"
    with pytest.raises(tr.NonFiniteTrainingError, match="non-finite"):
        _train(data_cfg, run, tiny_train_config(learning_rate=1e30, epochs=3))
    if (run / "best").is_dir():
        for d in (run / "best").iterdir():
            params, _ = checkpoints.load_run_params(run, "best")
            assert all(np.all(np.isfinite(x)) for x in _leaves(params)), d


# ----------------------------------------------------------------------------------------------
# bad numeric config values


def _numeric_fields(cls):
    """The fields annotated float, int or either ``| None`` (what check_numeric_fields checks)."""
    hints = typing.get_type_hints(cls)
    return [
        (cls, f.name, hints[f.name])
        for f in dataclasses.fields(cls)
        if config._numeric_kind(hints[f.name])[0] is not None
    ]


CONFIG_CLASSES = (
    LMConfig,
    UNetConfig,
    ModelConfig,
    DataConfig,
    TrainConfig,
    FordConfig,
    InferenceOptions,
    TrackerConfig,
    KalmanConfig,
)
NUMERIC = [x for cls in CONFIG_CLASSES for x in _numeric_fields(cls)]


@pytest.mark.parametrize("cls,name,kind", NUMERIC, ids=[f"{c.__name__}.{n}" for c, n, _ in NUMERIC])
@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf], ids=["nan", "inf", "-inf"])
def test_every_numeric_config_field_rejects_non_finite(cls, name, kind, value):
    with pytest.raises(ValueError, match=rf"{cls.__name__}\.{name}"):
        cls(**{name: value})


#: (class, field, a value out of its range)
OUT_OF_RANGE = [
    (LMConfig, "n_iters", 0),
    (LMConfig, "damping_value", -0.1),
    (LMConfig, "residual_row_start", 1.0),
    (LMConfig, "reset_bound", 0.0),
    (LMConfig, "shift_range_lon_m", -1.0),
    (LMConfig, "shift_range_lat_m", -1.0),
    (LMConfig, "rotation_range_deg", 181.0),
    (LMConfig, "camera_height_m", 0.0),
    (ModelConfig, "sat_extent_m", 0.0),
    (DataConfig, "sat_side_px", 0),
    (DataConfig, "num_workers", -1),
    (TrainConfig, "seed", -1),
    (TrainConfig, "learning_rate", 0.0),
    (TrainConfig, "learning_rate", -1e-4),
    (TrainConfig, "beta1", 1.0),
    (TrainConfig, "beta2", -0.1),
    (TrainConfig, "eps", -1e-8),
    (TrainConfig, "val_fraction", 0.0),
    (TrainConfig, "val_max_samples", -1),
    (TrainConfig, "max_steps", -3),
    (TrainConfig, "max_train_seconds", -1.0),
    (TrainConfig, "batch_size", 0),
    (TrainConfig, "epochs", 0),
    (TrainConfig, "checkpoint_every_steps", 0),
    (TrainConfig, "keep_checkpoints", 0),
    (TrainConfig, "eval_batch_size", 0),
    (TrainConfig, "log_every_steps", 0),
    (TrainConfig, "batch_size", 1.5),
    (TrainConfig, "epochs", "2"),
    (FordConfig, "max_train_samples", -1),
    (FordConfig, "max_test_samples", -1),
    (FordConfig, "val_gap_frames", -1),
    (FordConfig, "reader_sat_side_px", 4),
    (InferenceOptions, "tolerance_m", -0.1),
    (InferenceOptions, "tolerance_deg", -0.1),
    (InferenceOptions, "covariance_scale", 0.0),
    (TrackerConfig, "n_sigma", 0.0),
    (TrackerConfig, "max_ambiguity", 1.5),
    (TrackerConfig, "border_fraction", 1.5),
    (TrackerConfig, "border_fraction", 0.0),
    (TrackerConfig, "region_sigma_cap", 0.0),
    (TrackerConfig, "region_sigma_cap", "1"),
    (KalmanConfig, "sigma_velocity_mps", -0.1),
    (KalmanConfig, "sigma_walk_rad", -1e-3),
    (KalmanConfig, "gate_chi2", 0.0),
    (KalmanConfig, "reinit_after", 0),
    (KalmanConfig, "reinit_after", 1.5),
]


@pytest.mark.parametrize(
    "cls,name,value", OUT_OF_RANGE, ids=[f"{c.__name__}.{n}={v!r}" for c, n, v in OUT_OF_RANGE]
)
def test_numeric_config_fields_reject_out_of_range(cls, name, value):
    with pytest.raises(ValueError, match=rf"{cls.__name__}\.{name}"):
        cls(**{name: value})


def test_bad_values_are_refused_from_json_too():
    """A config read back from a run directory is validated the same way."""
    with pytest.raises(ValueError, match=r"TrainConfig\.learning_rate"):
        config.from_dict(TrainConfig, {"learning_rate": float("nan")})
    with pytest.raises(ValueError, match=r"LMConfig\.reset_bound"):
        config.from_dict(ModelConfig, {"lm": {"reset_bound": float("inf")}})
    assert config.from_dict(TrainConfig, config.to_dict(TrainConfig())) == TrainConfig()


# ----------------------------------------------------------------------------------------------
# SIGKILL of a training subprocess (slow)

_KILL_SCRIPT = textwrap.dedent(
    """
    import os, signal, sys
    from pathlib import Path
    sys.path.insert(0, {tests!r})
    from test_train import TINY_MODEL, tiny_train_config
    from hiacc_jax import parallel
    from hiacc_jax import train as tr
    from hiacc_jax.config import DataConfig
    point, at, run, resume = sys.argv[1], int(sys.argv[2]), sys.argv[3], sys.argv[4] == "1"
    data = DataConfig(root={root!r}, sat_side_px=64, grd_hw=(32, 128), num_workers=0)

    def die():
        sys.stdout.flush()
        os.kill(os.getpid(), signal.SIGKILL)

    on_step = None
    if point == "step":
        on_step = lambda step, _m: die() if step == at else None
    elif point == "validation":
        real, calls = tr.validate, []
        def validate(*a, **k):
            calls.append(1)
            if len(calls) == at:
                die()
            return real(*a, **k)
        tr.validate = validate
    elif point == "checkpoint_write":
        # inside orbax's save of checkpoints/<at>: its files written, the final rename not done
        from orbax.checkpoint._src.path import async_path
        real_rename = async_path.rename
        async def rename(src, dst):
            if Path(str(dst)).name == str(at) and Path(str(dst)).parent.name == "checkpoints":
                die()
            return await real_rename(src, dst)
        async_path.rename = rename
    tr.train(TINY_MODEL, data, tiny_train_config(), run, mesh=parallel.make_mesh(),
             progress=False, resume=resume, on_step=on_step)
    print("DONE")
    """
)


def _run_script(script, *args):
    return subprocess.run(
        [sys.executable, "-c", script, *map(str, args)],
        cwd=REPO,
        env={**os.environ, "JAX_PLATFORMS": "cpu"},
        capture_output=True,
        text=True,
        timeout=600,
    )


@pytest.mark.slow
@pytest.mark.parametrize(
    "point,at",
    [("step", 5), ("checkpoint_write", 4), ("validation", 1), ("validation", 2), ("step", 6)],
    ids=["mid_epoch", "checkpoint_write", "epoch0_validation", "epoch1_validation", "last_step"],
)
def test_sigkill_and_resume_is_bit_identical(data_cfg, full, tmp_path, point, at):
    """SIGKILL of a training subprocess at a chosen point, then ``--resume`` in a new process:
    best/latest parameters, validation history, step log and the test1 evaluation equal the
    uninterrupted run's."""
    script = _KILL_SCRIPT.format(tests=str(REPO / "tests"), root=data_cfg.root)
    run = tmp_path / "cut"
    killed = _run_script(script, point, at, run, 0)
    assert killed.returncode == -9, killed.stdout + killed.stderr
    done = _run_script(script, "none", 0, run, 1)
    assert done.returncode == 0 and "DONE" in done.stdout, done.stdout + done.stderr
    _assert_like_full(run, full[0])
    from hiacc_jax.eval import prediction
    from hiacc_jax.eval.kitti import kitti_test_splits

    a, _ = checkpoints.load_run_params(full[0], "best")
    b, _ = checkpoints.load_run_params(run, "best")
    fwd = prediction.make_forward(TINY_MODEL)
    ds = kitti_test_splits(
        data_cfg.root, TINY_MODEL, sat_side_px=TINY_SAT, grd_hw=TINY_GRD, names=("test2",)
    )["Test2"]
    pa, pb = (
        prediction.predict(fwd, p, ds, TINY_MODEL, batch_size=2, num_workers=0) for p in (a, b)
    )
    for k in ("pred_pose", "poses", "status", "cost"):
        np.testing.assert_array_equal(getattr(pa, k), getattr(pb, k))
