"""``python -m experiments.ford [train|eval] --data-root FORD [--logs 0 1 | --logs LOG ...]
[--config cpu|paper] [--weights W | --run-dir D | --untrained] [--camera-height-m 1.65]
[key=value ...]``

* ``train``: train a config on the training logs (``--logs i``: the paper's i-th training log,
  evaluated on its i-th test log; or log paths, with ``--test-logs``), then evaluate the best
  (validation) checkpoint on the test logs.
* ``eval``: evaluate ``--weights`` (``.npz``/``.pth`` of this model), a run's best checkpoint
  (``--run-dir``: its own config and data unless told otherwise) or the untrained model on the
  test logs (``--logs i``: the paper's i-th test log, or log paths).

Every ground image is rectified to a virtual level camera at the real camera's centre
(:mod:`hiacc_jax.data.ford_rectify`) and the labels are the camera's; the camera height above the
road is ``--camera-height-m`` (= ``model.lm.camera_height_m``; not in the calibration, the
reference assumes 1.65 m). Output: the paper's Ford table per log (lateral / longitudinal within
1/3/5 m, azimuth within 1/3/5°, with the zero-motion ``init`` rows) and the mean/median table,
``results.json``, ``results.csv``, ``per_sample_<log>.csv``, ``predictions_<log>.npz``,
``table.txt`` and figures in the output folder (never overwritten). Bad input ends with one
``error:`` line (exit status 2).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from experiments import cli, configs
from hiacc_jax.config import DataConfig, ModelConfig, TrainConfig, from_dict
from hiacc_jax.data import ford as F
from hiacc_jax.eval.ford import FORD_SAT_EXTENT_M, FordConfig


@dataclass(frozen=True)
class FordExperiment:
    """A Ford experiment: the KITTI experiment's sections plus ``ford`` (logs and frames).
    ``data.root`` is the Ford root; ``data.train_list`` is unused."""

    name: str
    model: ModelConfig
    data: DataConfig
    train: TrainConfig
    eval: configs.EvalConfig
    ford: FordConfig = FordConfig()
    description: str = ""
    infer: configs.InferConfig = configs.InferConfig()


def _from_kitti(exp: configs.ExperimentConfig, description: str) -> FordExperiment:
    return FordExperiment(
        name=f"ford-{exp.name}",
        model=dataclasses.replace(exp.model, sat_extent_m=FORD_SAT_EXTENT_M),
        data=exp.data,
        train=exp.train,
        eval=dataclasses.replace(exp.eval, splits=()),
        description=description,
        infer=exp.infer,
    )


def paper() -> FordExperiment:
    """The paper's recipe (``experiments.configs.paper``) on Ford: satellite 512² over 112.64 m."""
    return _from_kitti(configs.paper(), "paper recipe on Ford, default (fixed) model")


def cpu() -> FordExperiment:
    """CPU scale (``experiments.configs.cpu``): compact U-Nets, satellite 256², ground 128×512."""
    return _from_kitti(
        configs.cpu(), f"CPU scale on Ford: compact U-Nets, {configs.CPU_DEMO_STEPS} training steps"
    )


CONFIGS = {"paper": paper, "cpu": cpu}


def get_config(name: str) -> FordExperiment:
    if name not in CONFIGS:
        raise ValueError(f"unknown Ford config {name!r}; choose one of {sorted(CONFIGS)}")
    return CONFIGS[name]()


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(
        prog="python -m experiments.ford", description=__doc__.split("\n\n")[0].replace("``", "")
    )
    ap.add_argument("mode", nargs="?", choices=("train", "eval"), default="eval")
    ap.add_argument("--config", default=None, choices=sorted(CONFIGS), help="default: cpu")
    ap.add_argument("--data-root", default=None, help="Ford multi-AV root (Calibration-V2, logs)")
    ap.add_argument(
        "--logs",
        nargs="+",
        default=None,
        help="paper log pair indices (train: train log i, tested on test log i; eval: test log "
        "i) or log paths like 2017-08-04/V2/Log1 (train: training logs; eval: test logs)",
    )
    ap.add_argument("--test-logs", nargs="+", default=None, help="train: the logs to test on")
    ap.add_argument(
        "--camera-height-m",
        type=float,
        default=None,
        help="camera height above the road (model.lm.camera_height_m; the reference: 1.65)",
    )
    ap.add_argument("--weights", default=None, help="eval: parameters (.npz, or .pth)")
    ap.add_argument("--vgg16", default=None, help="train: torchvision VGG16 for the encoders")
    ap.add_argument("--run-dir", default=None, help="training run directory")
    ap.add_argument("--resume", action="store_true", help="train: continue --run-dir")
    ap.add_argument("--untrained", action="store_true", help="eval: the initialised model")
    ap.add_argument("--out", default=None, help="eval: output directory")
    ap.add_argument("--quiet", action="store_true", help="no progress bars")
    ap.epilog = "key=value overrides: e.g. ford.max_test_samples=200 train.epochs=1"
    rest, overrides = cli.split_overrides(ap, list(sys.argv[1:] if argv is None else argv))
    args = ap.parse_args(rest)
    args.overrides = overrides
    return args


def _paper_log(token: str, split: str) -> str | None:
    """The paper's log of index ``token`` in ``split``, or None when ``token`` is a path."""
    if not token.isdigit():
        return None
    table = F.FORD_TRAIN_LOGS if split == "train" else F.FORD_TEST_LOGS
    i = int(token)
    if not 0 <= i < len(table):
        raise ValueError(f"--logs {token}: the paper has {split} logs 0..{len(table) - 1}")
    return table[i][0]


def select_logs(ford: FordConfig, mode: str, logs, test_logs) -> FordConfig:
    """``ford`` with the logs of ``--logs`` / ``--test-logs`` (see :func:`parse_args`)."""
    changes = {}
    if logs:
        split = "train" if mode == "train" else "test"
        names = [_paper_log(t, split) for t in logs]
        if any(n is None for n in names) and not all(n is None for n in names):
            raise ValueError("--logs: give either paper log indices or log paths, not both")
        if names[0] is None:
            changes["train_logs" if mode == "train" else "test_logs"] = tuple(logs)
        else:
            changes["train_logs" if mode == "train" else "test_logs"] = tuple(names)
            if mode == "train" and not test_logs:
                changes["test_logs"] = tuple(_paper_log(t, "test") for t in logs)
    if test_logs:
        if mode != "train":
            raise ValueError("--test-logs is a train option (eval: --logs names the test logs)")
        changes["test_logs"] = tuple(_paper_log(t, "test") or t for t in test_logs)
    return dataclasses.replace(ford, **changes)


def experiment_from_record(record: dict) -> FordExperiment:
    """The :class:`FordExperiment` of a Ford run's ``config.json``."""

    if not isinstance(record.get("ford"), dict):
        raise ValueError("the run's config.json has no 'ford' section: not a Ford run")
    base = configs.experiment_from_record(record)
    return FordExperiment(
        name=base.name,
        model=base.model,
        data=base.data,
        train=base.train,
        eval=base.eval,
        ford=from_dict(FordConfig, record["ford"]),
        description="from a run's config",
        infer=base.infer,
    )


def _prepare(exp: FordExperiment, progress: bool, command: list[str] | None):
    """``exp`` on its checked data root, the mesh, the test logs and the results record."""
    from hiacc_jax import parallel
    from hiacc_jax.eval import ford as fe

    root = Path(exp.data.root)
    if not root.is_dir():
        raise SystemExit(f"Ford data root {root} is not a directory")
    root = root.absolute()
    exp = dataclasses.replace(exp, data=dataclasses.replace(exp.data, root=str(root)))
    mesh = parallel.make_mesh()
    splits = fe.ford_test_splits(root, exp.model, exp.data, exp.ford)
    record = {"experiment": configs.describe(exp), "command": command}
    return exp, mesh, splits, record


def _notice(exp: FordExperiment) -> str:
    return (
        f"Ford multi-AV, camera {exp.ford.camera} rectified to a level camera "
        f"{exp.model.lm.camera_height_m:g} m above the road (assumed, not calibrated)"
    )


def train_and_evaluate(
    exp: FordExperiment,
    *,
    run_dir: str | Path | None = None,
    resume: bool = False,
    progress: bool = True,
    command: list[str] | None = None,
) -> dict:
    """Train ``exp`` on its training logs (``exp.ford``, root ``exp.data.root``) into
    ``run_dir`` (default ``runs/<name>-<time>``; ``resume`` continues it), then evaluate the best
    (validation) checkpoint on its test logs. Returns ``{"summaries", "run_dir", "out_dir"}``
    (rows ``<log> trained``)."""
    from hiacc_jax import train as train_mod

    t0 = time.perf_counter()
    exp, mesh, splits, record = _prepare(exp, progress, command)
    common = cli.evaluation_options(exp, mesh, record, progress)
    rows: dict[str, dict] = {}
    run_dir = Path(run_dir or f"runs/{exp.name}-{time.strftime('%Y%m%d-%H%M%S')}")
    result = train_mod.train_ford(
        exp.model,
        exp.data,
        exp.ford,
        exp.train,
        run_dir,
        resume=resume,
        mesh=mesh,
        progress=progress,
        extra_record={
            "experiment": exp.name,
            "eval": configs.describe(exp)["eval"],
            "command": command,
        },
    )
    params, title, out_dir = cli.params_after_training(
        result, exp, run_dir, splits, mesh, common, rows
    )
    record["train_seconds"] = result.train_seconds
    cli.evaluate_and_print(
        params, exp, splits, out_dir, title, "trained", mesh, common, rows, _notice(exp), t0
    )
    return {"summaries": rows, "run_dir": run_dir, "out_dir": out_dir}


def evaluate(
    exp: FordExperiment,
    *,
    weights: str | None = None,
    run_dir: str | Path | None = None,
    untrained: bool = False,
    out: str | Path | None = None,
    progress: bool = True,
    command: list[str] | None = None,
) -> dict:
    """Evaluate exactly one of ``weights``, ``run_dir`` (its best checkpoint) and ``untrained``
    on the test logs of ``exp`` into ``out`` (new or empty; default a fresh folder). Returns
    ``{"summaries", "run_dir": None, "out_dir"}`` (rows ``<log> model``)."""
    t0 = time.perf_counter()
    cli.check_model_source(weights, run_dir, untrained)  # before any data is read
    exp, mesh, splits, record = _prepare(exp, progress, command)
    common = cli.evaluation_options(exp, mesh, record, progress)
    rows: dict[str, dict] = {}
    params, title, out_dir = cli.params_to_evaluate(
        exp, weights=weights, run_dir=run_dir, untrained=untrained, out=out
    )
    cli.evaluate_and_print(
        params, exp, splits, out_dir, title, "model", mesh, common, rows, _notice(exp), t0
    )
    return {"summaries": rows, "run_dir": None, "out_dir": out_dir}


def experiment_from_args(args, run_record: dict | None) -> FordExperiment:
    """The experiment a command line names: ``--config`` or the run's own, the overrides,
    ``--camera-height-m``, ``--vgg16``, the logs and the data root."""
    if run_record is not None and not args.config:
        exp = experiment_from_record(run_record)
    else:
        exp = get_config(args.config or "cpu")
    exp = configs.apply_overrides(exp, args.overrides)
    if args.camera_height_m is not None:
        # checked here, before the override, for an error that names the option
        if not args.camera_height_m > 0:
            raise ValueError(f"the camera height must be > 0 m, got {args.camera_height_m}")
        exp = configs.apply_overrides(exp, [f"model.lm.camera_height_m={args.camera_height_m!r}"])
    if args.vgg16:
        exp = dataclasses.replace(
            exp, train=dataclasses.replace(exp.train, vgg16_weights=args.vgg16)
        )
    exp = dataclasses.replace(exp, ford=select_logs(exp.ford, args.mode, args.logs, args.test_logs))
    if args.data_root:
        root = Path(args.data_root)
    elif run_record is not None and run_record.get("data", {}).get("root"):
        root = Path(run_record["data"]["root"])
    else:
        raise SystemExit("--data-root is required: the Ford multi-AV root (Calibration-V2, logs)")
    return dataclasses.replace(exp, data=dataclasses.replace(exp.data, root=str(root)))


def run(argv: list[str] | None = None) -> dict:
    """The CLI as a function: parse, then :func:`train_and_evaluate` or :func:`evaluate`;
    returns ``{"summaries", "run_dir", "out_dir"}``."""
    args = parse_args(argv)
    run_record = cli.check_args_and_read_run(args)
    exp = experiment_from_args(args, run_record)
    common = dict(progress=not args.quiet, command=cli.command_line("experiments.ford", argv))
    if args.mode == "train":
        return train_and_evaluate(exp, run_dir=args.run_dir, resume=args.resume, **common)
    return evaluate(
        exp,
        weights=args.weights,
        run_dir=args.run_dir,
        untrained=args.untrained,
        out=args.out,
        **common,
    )


def main(argv: list[str] | None = None) -> int:
    """The command line: bad input ends with one ``error:`` line and exit status 2."""
    return cli.run_cli(run, argv)


if __name__ == "__main__":
    sys.exit(main())
