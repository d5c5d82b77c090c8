"""``python -m experiments.kitti``: configs, overrides, the synthetic cache, train -> eval end to
end on a tiny synthetic world, evaluation of imported weights."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import TINY_WORLD_AND_MODEL

from experiments import configs
from experiments import kitti as cli

REPO = Path(__file__).resolve().parents[1]
#: A tiny world and the tiny model of tests/test_train.py (same shapes: compilations are shared).
TINY = [
    *TINY_WORLD_AND_MODEL,
    "train.batch_size=1",
    "train.eval_batch_size=2",
    "train.val_fraction=0.3",
    "train.learning_rate=0.001",
    "eval.batch_size=2",
    "eval.figure_samples=1",
]


def test_named_configs_and_overrides():
    cpu = configs.get_config("cpu")
    assert cpu.data.sat_side_px == 256 and cpu.data.grd_hw == (128, 512)
    assert cpu.model.unet.encoder_widths == (8, 16, 32)
    paper = configs.get_config("paper")
    assert paper.data.grd_hw == (256, 1024) and paper.train.batch_size == 3
    assert paper.train.learning_rate == 1e-4 and paper.train.epochs == 2
    ref = configs.get_config("reference")
    assert ref.model.lm.intrinsics == "reference" and ref.data.preset == "reference"
    assert ref.train.lr_schedule == "reference" and ref.train.reset_optimizer_each_epoch
    exp = configs.apply_overrides(
        cpu,
        [
            "train.epochs=3",
            "model.lm.n_iters=2",
            "data.grd_hw=[64,256]",
            "train.remat=true",
            "data.preset=reference",
            "train.learning_rate=1",
        ],
    )
    assert exp.train.epochs == 3 and exp.model.lm.n_iters == 2 and exp.data.grd_hw == (64, 256)
    assert exp.train.remat is True and exp.data.preset == "reference"
    assert isinstance(exp.train.learning_rate, float)
    assert cpu.train.epochs != 3  # frozen, not mutated
    for bad, msg in (
        ("train.epoch=3", "no field 'epoch'.*epochs"),
        ("train.epochs=x", "integer"),
        ("train.remat=1", "true/false"),
        ("model.lm=3", "section"),
        ("model.lm.schedule=spiral", "schedule"),
        ("epochs", "key=value"),
        ("train.batch_size=0", "batch_size"),
    ):
        with pytest.raises(ValueError, match=msg):
            configs.apply_overrides(cpu, [bad])
    with pytest.raises(ValueError, match="unknown config"):
        configs.get_config("gpu")


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    """The tiny world generated once into a cache folder (shared by the CLI runs below)."""
    base = tmp_path_factory.mktemp("cache")
    spec = configs.apply_overrides(configs.get_config("cpu"), TINY).synthetic
    root, generated = configs.ensure_synthetic_dataset(spec, base, progress=False)
    assert generated
    return base, root


def test_synthetic_world_is_generated_once(cache):
    base, root = cache
    assert (root / "synthetic_world.json").is_file() and root.name == configs.synthetic_key(
        configs.apply_overrides(configs.get_config("cpu"), TINY).synthetic
    )
    stamp = (root / "train_files.txt").stat().st_mtime_ns
    spec = configs.apply_overrides(configs.get_config("cpu"), TINY).synthetic
    again, generated = configs.ensure_synthetic_dataset(spec, base, progress=False)
    assert again == root and not generated
    assert (root / "train_files.txt").stat().st_mtime_ns == stamp
    assert [p.name for p in base.iterdir()] == [root.name]  # no partial folder left
    other = configs.apply_overrides(configs.get_config("cpu"), TINY + ["synthetic.seed=6"])
    assert configs.synthetic_key(other.synthetic) != root.name
    # `workers` does not change the world, so it does not change the key
    faster = configs.apply_overrides(configs.get_config("cpu"), TINY + ["synthetic.workers=4"])
    assert configs.synthetic_key(faster.synthetic) == root.name


def test_interrupted_generation_leaves_no_world(tmp_path, monkeypatch):
    """A generation killed half-way leaves neither a world nor a partial folder in the cache."""
    import hiacc_jax.data.synthetic as syn

    def killed(root, **kw):
        (Path(root) / "train_files.txt").write_text("half\n")
        raise KeyboardInterrupt

    monkeypatch.setattr(syn, "write_dataset", killed)
    spec = configs.apply_overrides(configs.get_config("cpu"), TINY).synthetic
    with pytest.raises(KeyboardInterrupt):
        configs.ensure_synthetic_dataset(spec, tmp_path, progress=False)
    assert list(tmp_path.iterdir()) == []


@pytest.fixture(scope="module")
def trained(tmp_path_factory, cache):
    """The tiny run, trained and evaluated once, with its console output (stdout, stderr: not a
    terminal, so its bars are plain lines)."""
    import contextlib
    import io

    base = tmp_path_factory.mktemp("cli")
    run_dir = base / "run"
    argv = ["train", "--cache-dir", str(cache[0]), "--run-dir", str(run_dir), *TINY]
    stdout, stderr = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(stdout), contextlib.redirect_stderr(stderr):
        out = cli.run(argv)
    out["console"] = (stdout.getvalue(), stderr.getvalue())
    return base, run_dir, argv, out


def test_console_shows_each_phase_once_in_plain_lines(trained, cache):
    base, run_dir, _, out = trained
    stdout, stderr = out["console"]
    assert "\x1b" not in stdout + stderr and "\r" not in stdout + stderr  # not a terminal
    lines = stdout.splitlines()

    def once(prefix):
        hits = [i for i, line in enumerate(lines) if line.startswith(prefix)]
        assert len(hits) == 1, (prefix, hits, stdout)
        return hits[0]

    world = once(f"synthetic world: cached at {cache[1]}")
    run = once(f"run directory: {run_dir} (writing")
    start = once("training: steps 0..")
    total = int(lines[start].split("..")[1].split()[0])
    vals = [line for line in lines if line.startswith("validation at step ")]
    steps = [int(v.split()[3]) for v in vals]
    assert steps == sorted(set(steps)) and steps[-1] == total  # each once, the last step too
    assert all(
        "median lateral" in v and " m, heading " in v and v.endswith(("deg", ")")) for v in vals
    )
    best = once("best checkpoint: step ")
    best_step = int(lines[best].split()[3])
    assert best_step in steps and f"validation at step {best_step} " in stdout
    evals = [
        once(f"evaluation of {who} on {split}: ")
        # the cpu demo evaluates its latest checkpoint (eval.checkpoint="latest")
        for who in ("untrained (cpu, step 0)", f"trained (cpu, latest checkpoint, step {total})")
        for split in ("Test1", "Test2")
    ]
    assert world < run < start < best < min(evals)
    # the training bar: plain lines up to exactly the steps it runs (never past, never short)
    bar = [line for line in stderr.splitlines() if line.startswith("train: ")]
    assert bar and bar[-1].startswith(f"train: {total}/{total} step (100 %)")
    assert len(bar) <= 11 and all("/" + str(total) + " step" in line for line in bar)
    assert not any(line.startswith("val: ") for line in stderr.splitlines())  # one line each
    # the tables: one init row per split, within 100 columns, the step and overrides in the title
    table = [line for line in lines if line.startswith(("split ", "Test1 ", "Test2 "))]
    assert max(len(line) for line in table) <= 100
    for split in ("Test1", "Test2"):
        labels = [line.split()[1] for line in table if line.startswith(split + " ")]
        assert labels == ["init", "untrained", "trained"], (split, labels)
    title = next(line for line in lines if line.startswith("trained (cpu, latest checkpoint"))
    assert f"step {total})" in title and "overrides: " in stdout
    assert "synthetic.frames=10" in stdout and "zero-motion prior" in stdout


def test_cli_train_then_eval_end_to_end(trained, capsys):
    base, run_dir, argv, out = trained
    assert out["synthetic"] is True
    rows = out["summaries"]
    assert set(rows) == {"Test1 untrained", "Test2 untrained", "Test1 trained", "Test2 trained"}
    record = json.loads((run_dir / "config.json").read_text())
    assert record["synthetic"] is True and record["model"]["lm"]["n_iters"] == 1
    assert record["command"][:3] == ["python", "-m", "experiments.kitti"]
    assert record["synthetic_world"]["frames"] == 10 and record["eval"]["batch_size"] == 2
    assert record["infer"]["search"] == "none"  # how the run is evaluated, for eval --run-dir
    for sub in ("eval", "eval_untrained"):
        for name in (
            "results.json",
            "results.csv",
            "table.txt",
            "per_sample_test1.csv",
            "per_sample_test2.csv",
            "predictions_test1.npz",
        ):
            assert (run_dir / sub / name).is_file(), (sub, name)
    assert (run_dir / "eval" / "figure_test2.png").stat().st_size > 10_000
    assert any((run_dir / "best").iterdir()) and any((run_dir / "checkpoints").iterdir())
    written = {p: p.read_bytes() for p in (run_dir / "eval").iterdir()}
    # eval of the run's best checkpoint, with nothing but the run directory: the run's own
    # config and world (no other world generated), the numbers written after training, and
    # the earlier results kept (the new ones go to eval-2)
    capsys.readouterr()
    again = cli.run(["eval", "--run-dir", str(run_dir), "--quiet", "--cache-dir", str(base / "c2")])
    printed = capsys.readouterr()
    assert "SYNTHETIC" in printed.out and "lat<1m" in printed.out
    step = int(out["console"][0].split("training: steps 0..")[1].split()[0])
    assert f"run {run_dir} (latest checkpoint, step {step})" in printed.out, printed.out
    assert "overrides:" in printed.out, printed.out
    assert f"synthetic world: the run's, at {cache_root(record)}" in printed.out
    assert not any(line.startswith(("Test1: ", "Test2: ")) for line in printed.err.splitlines())
    assert not (base / "c2").exists()
    assert (
        again["out_dir"] == run_dir / "eval-2" and (run_dir / "eval-2" / "results.json").is_file()
    )
    assert {p: p.read_bytes() for p in (run_dir / "eval").iterdir()} == written
    for split in ("Test1", "Test2"):
        a, b = rows[f"{split} trained"], again["summaries"][f"{split} model"]
        for k in ("mean_lateral_m", "mean_longitudinal_m", "mean_angle_deg", "loss", "num_samples"):
            assert a[k] == pytest.approx(b[k], abs=1e-6), (split, k)
    # the untrained row is a different model: training moved it
    assert rows["Test1 untrained"]["loss"] != rows["Test1 trained"]["loss"]
    # an explicit --out that holds results is refused before anything is computed
    with pytest.raises(SystemExit, match="never overwritten"):
        cli.run(["eval", "--run-dir", str(run_dir), "--quiet", "--out", str(run_dir / "eval")])
    assert {p: p.read_bytes() for p in (run_dir / "eval").iterdir()} == written


def cache_root(record):
    return record["data"]["root"]


def test_eval_of_the_best_checkpoint_on_request(trained, capsys, tmp_path):
    """``eval.checkpoint=best`` evaluates ``<run>/best`` (named with its step in the title) instead
    of the demo's latest checkpoint; another value is refused with the choices."""
    base, run_dir, _, out = trained
    step = int(out["console"][0].split("best checkpoint: step ")[1].split()[0])
    capsys.readouterr()
    got = cli.run(["eval", "--run-dir", str(run_dir), "--quiet", "--out", str(tmp_path / "b"),
                   "eval.checkpoint=best"])
    assert f"run {run_dir} (best checkpoint, step {step})" in capsys.readouterr().out
    assert set(got["summaries"]) == {"Test1 model", "Test2 model"}
    with pytest.raises(ValueError, match="eval.checkpoint must be one of"):
        cli.run(["eval", "--run-dir", str(run_dir), "--quiet", "eval.checkpoint=final"])


def test_resume_with_no_steps_left_does_nothing_again(trained, capsys):
    """A resume at its target step redoes no validation, appends no record and evaluates
    nothing again (the run's evaluation is already in <run>/eval)."""
    base, run_dir, argv, out = trained
    log = (run_dir / "train_log.jsonl").read_bytes()
    before = sorted(p.name for p in run_dir.iterdir())
    capsys.readouterr()
    again = cli.run([*argv, "--resume", "--quiet"])
    printed = capsys.readouterr().out
    assert "training: nothing to do, the run is at step" in printed
    assert "validation at step" not in printed and "evaluation of" not in printed
    assert f"its evaluation is in {run_dir / 'eval'}" in printed
    assert (run_dir / "train_log.jsonl").read_bytes() == log
    assert sorted(p.name for p in run_dir.iterdir()) == before  # no eval-N, no new checkpoint
    for row in ("Test1 trained", "Test2 untrained"):
        assert again["summaries"][row]["mean_lateral_m"] == pytest.approx(
            out["summaries"][row]["mean_lateral_m"]
        )


def test_cli_refuses_to_overwrite_a_run(trained):
    base, run_dir, argv, _ = trained
    before = (run_dir / "config.json").read_text()
    with pytest.raises(ValueError, match="--resume"):
        cli.run(argv)
    changed = [
        a if not a.startswith("train.learning_rate") else "train.learning_rate=0.01" for a in argv
    ]
    with pytest.raises(ValueError, match="learning_rate"):
        cli.run(changed + ["--resume"])
    assert (run_dir / "config.json").read_text() == before


def test_cli_eval_imported_weights(trained, cache, tmp_path):
    """``eval --weights`` reads an authors'-format state_dict (here written from known params)
    and evaluates exactly those parameters."""
    from hiacc_jax import checkpoints
    from hiacc_jax.models.weights import export_reference_state_dict

    base, run_dir, _, out = trained
    params, _ = checkpoints.load_run_params(run_dir, "latest")  # what the demo evaluated
    sd = export_reference_state_dict(params["features"])
    path = tmp_path / "model.npz"
    np.savez(path, **sd)
    got = cli.run(
        [
            "eval",
            "--weights",
            str(path),
            "--out",
            str(tmp_path / "ev"),
            "--quiet",
            "--cache-dir",
            str(cache[0]),
            *TINY,
        ]
    )
    for split in ("Test1", "Test2"):
        a, b = out["summaries"][f"{split} trained"], got["summaries"][f"{split} model"]
        assert a["mean_lateral_m"] == pytest.approx(b["mean_lateral_m"], abs=1e-6)
    with pytest.raises(SystemExit, match="exactly one"):
        cli.run(["eval", "--quiet", "--cache-dir", str(cache[0]), *TINY])


def test_main_reports_bad_input_in_one_line(capsys, tmp_path):
    assert cli.main(["train", "train.epoch=3", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: override 'train.epoch=3'") and "epochs" in err
    with pytest.raises(SystemExit, match="not a directory"):
        cli.run(["eval", "--untrained", "--data-root", str(tmp_path / "absent"), "--quiet"])
    with pytest.raises(SystemExit, match="not a training run directory"):
        cli.run(["eval", "--run-dir", str(tmp_path), "--quiet"])
    with pytest.raises(SystemExit, match="--resume needs"):
        cli.run(["train", "--resume", "--quiet"])
    with pytest.raises(SystemExit, match="eval options"):
        cli.run(["train", "--weights", "model.pth", "--quiet"])
    assert list(tmp_path.iterdir()) == []


def test_distributed_flag_initialises_first(monkeypatch, tmp_path):
    import jax

    calls = []

    def initialize(*a, **k):
        calls.append(a)
        raise RuntimeError("stop after initialize")

    monkeypatch.setattr(jax.distributed, "initialize", initialize)
    with pytest.raises(RuntimeError, match="stop after initialize"):
        cli.run(["eval", "--untrained", "--distributed", "--data-root", str(tmp_path)])
    assert calls == [()]


def test_cli_help_runs():
    proc = subprocess.run(
        [sys.executable, "-m", "experiments.kitti", "--help"],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0 and "--data-root" in proc.stdout and "key=value" in proc.stdout
    text = " ".join(proc.stdout.split())
    assert "cpu-schedule-level_first" not in text and "--config NAME" in text  # no name list
    assert "Without a mode: the demo" in text  # what no mode does
    assert "<run-dir>/eval-2, eval-3" in text  # what --out really defaults to


# ----------------------------------------------------------------------------------------------
# Robustness of the command lines


def test_option_values_containing_equals_are_not_overrides():
    from experiments import ford

    args = cli.parse_args(["train", "--run-dir", "runs/lr=1e-4", "train.epochs=3", "--quiet"])
    assert args.run_dir == "runs/lr=1e-4" and args.overrides == ["train.epochs=3"]
    args = cli.parse_args(["eval", "--out=o/a=b", "--weights", "w=1.npz", "model.lm.n_iters=2"])
    assert (args.out, args.weights) == ("o/a=b", "w=1.npz")
    assert args.overrides == ["model.lm.n_iters=2"] and args.mode == "eval"
    args = cli.parse_args(["train.epochs=2", "--run", "r=1"])  # argparse's abbreviation
    assert args.run_dir == "r=1" and args.overrides == ["train.epochs=2"] and args.mode == "train"
    # a variable-length option takes its values up to the next option or override
    args = ford.parse_args(
        ["eval", "--logs", "0", "1", "ford.max_test_samples=2", "--run-dir", "a=b", "x.y=1"]
    )
    assert args.logs == ["0", "1"] and args.run_dir == "a=b"
    assert args.overrides == ["ford.max_test_samples=2", "x.y=1"]
    args = ford.parse_args(["eval", "--camera-height-m", "-1", "train.epochs=1"])
    assert args.camera_height_m == -1.0 and args.overrides == ["train.epochs=1"]


def test_every_bad_input_ends_with_one_error_line(capsys, tmp_path):
    from experiments import ford
    from experiments import sequence as seq

    absent = str(tmp_path / "absent")
    cases = [
        (cli, ["eval", "--untrained", "--data-root", absent, "--quiet"], "not a directory"),
        (cli, ["eval", "--run-dir", str(tmp_path), "--quiet"], "not a training run directory"),
        (cli, ["eval", "--quiet", "--cache-dir", absent, *TINY], "exactly one of"),
        (cli, ["train", "--resume", "--quiet"], "--resume needs"),
        (cli, ["train", "--out", absent, "--quiet"], "eval options"),
        (ford, ["eval", "--untrained", "--quiet"], "--data-root is required"),
        (ford, ["eval", "--untrained", "--data-root", absent, "--quiet"], "not a directory"),
        (seq, ["--raw-rgb", "--data-root", absent, "--quiet"], "not a directory"),
    ]
    for module, argv, msg in cases:
        assert module.main(argv) == 2, argv
        err = capsys.readouterr().err
        assert err.startswith("error: ") and msg in err and err.count("\n") == 1, (argv, err)
    assert list(tmp_path.iterdir()) == []
    # argparse's own exits are left alone
    with pytest.raises(SystemExit) as exc:
        cli.main(["--config", "gpu"])
    assert exc.value.code == 2


def test_eval_without_a_model_checks_before_generating_anything(tmp_path):
    with pytest.raises(SystemExit, match="exactly one of"):
        cli.run(["eval", "--quiet", "--cache-dir", str(tmp_path / "cache"), *TINY])
    assert not (tmp_path / "cache").exists()


def test_a_failed_first_start_can_be_retried_in_the_same_run_dir(cache, tmp_path):
    run_dir = tmp_path / "run"
    argv = ["train", "--cache-dir", str(cache[0]), "--run-dir", str(run_dir), "--quiet", *TINY]
    argv += ["train.max_steps=1", "eval.untrained_baseline=false", 'eval.splits=["test1"]']
    with pytest.raises(ValueError, match="missing.txt"):
        cli.run([*argv, "data.train_list=missing.txt"])
    assert not (run_dir / "config.json").exists()
    out = cli.run(argv)  # the corrected retry
    assert set(out["summaries"]) == {"Test1 trained"}
    assert json.loads((run_dir / "config.json").read_text())["data"]["train_list"] == (
        "train_files.txt"
    )


def test_eval_takes_the_inference_options_and_compares_the_search(cache, tmp_path, capsys):
    """``infer.*`` overrides reach the evaluation; ``--compare-search`` evaluates the plain
    method and dense search + refinement side by side (two rows per split, two result folders)."""
    exp = configs.apply_overrides(
        configs.get_config("cpu"), ["infer.search=dense", "infer.top_k=2", "infer.max_steps=5"]
    )
    assert exp.infer.search == "dense" and exp.infer.top_k == 2
    assert configs.get_config("cpu").infer.training_forward  # default: the paper's forward
    for bad, msg in (("infer.search=global", "infer.search"), ("infer.topk=2", "top_k")):
        with pytest.raises(ValueError, match=msg):
            configs.apply_overrides(configs.get_config("cpu"), [bad])
    out = tmp_path / "ev"
    got = cli.run(
        [
            "eval",
            "--untrained",
            "--compare-search",
            "--out",
            str(out),
            "--quiet",
            "--cache-dir",
            str(cache[0]),
            *TINY,
            "infer.refinement=converged",
            "infer.top_k=2",
            "infer.max_steps=4",
            "infer.candidate_max_steps=2",
            'eval.splits=["test1"]',
        ]
    )
    rows = got["summaries"]
    for row in ("Test1 model", "Test1 model dense"):
        assert np.isfinite(rows[row]["mean_lateral_m"]), row
    assert (out / "plain" / "results.json").is_file() and (out / "dense" / "results.json").is_file()
    printed = capsys.readouterr().out
    assert "dense search (top 2)" in printed
    rows = [line.split()[:3] for line in printed.splitlines() if line.startswith("Test1 ")]
    assert [r[1] for r in rows] == ["init", "model", "model"]  # the prior once
    assert rows[1][2].isdigit() and rows[2][2] == "dense"


def test_a_runs_record_brings_its_evaluation_settings_back():
    """``eval --run-dir`` evaluates a run as its config says: the recorded ``infer`` section (a
    dense-evaluated beyond variant: dense search again) and ``eval`` section come back; a run
    recorded before ``infer`` was (no section) gets the defaults, the paper's forward."""
    exp = configs.get_config("cpu-beyond-dense_refine")
    d = configs.describe(exp)
    record = {k: d[k] for k in ("model", "data", "train", "eval", "infer")}
    back = configs.experiment_from_record(record)
    assert back.infer == exp.infer and back.infer.search == "dense"
    assert back.eval.checkpoint == "latest" and back.train == exp.train
    old = configs.experiment_from_record({k: d[k] for k in ("model", "data", "train")})
    assert old.infer == configs.InferConfig() and old.infer.search == "none"
    with pytest.raises((TypeError, ValueError), match="nonsense"):
        configs.experiment_from_record({**record, "infer": {**d["infer"], "nonsense": 1}})
