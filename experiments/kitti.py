"""``python -m experiments.kitti [train|eval] [--config paper|reference|cpu] [--data-root R]
[--weights model.pth] [--run-dir D] [--compare-search] [key=value ...]``

* no arguments (the demo; the same as ``train``): generate the synthetic world once (cached),
  train the ``cpu`` config (a fixed number of steps, about 10 minutes on 2 cores), evaluate test1
  and test2 (and the untrained model as a baseline), print the tables; it says plainly that it
  ran on synthetic data.
* ``train``: train a config (``--resume`` continues ``--run-dir``), then evaluate its best
  (validation) checkpoint on the test splits.
* ``eval``: evaluate ``--weights`` (the authors' ``.pth``/``.npz``; use ``--config reference``),
  a run's best checkpoint (``--run-dir``: the run's own config and data unless ``--config`` /
  ``--data-root`` say otherwise), or the untrained model (``--untrained``). ``infer.*``
  overrides choose how it localizes (:class:`~experiments.configs.InferConfig`: default the
  paper's schedule; ``infer.search=dense``, ``infer.refinement=converged``, ``infer.top_k=4``,
  ...); ``--compare-search`` prints the plain method and dense+refine side by side.

Nothing written is replaced: a run directory is continued only with ``--resume`` (same config up
to runtime keys; a resume with no steps left says so and re-evaluates nothing that is already
in ``<run>/eval``), an evaluation goes to a fresh folder (``<run>/eval``, else the next free
``eval-2``, ``eval-3``, ...), and an explicit ``--out`` that already holds files is refused.

The console shows one line per phase: the synthetic world (generated, with its time, or cached at
PATH), the run directory, the training (a bar over the steps it will run; plain lines every 10 %
when the output is not a terminal), each validation (step, loss, median errors), the best
checkpoint, and each split's evaluation, then the tables. Bad input ends with one ``error:`` line
(exit status 2) from :func:`main`.

Everything is importable: :func:`train_and_evaluate` and :func:`evaluate` take an
:class:`~experiments.configs.ExperimentConfig` and return the summaries; :func:`run` parses a
command line and calls them. The logic lives in :mod:`hiacc_jax.train`, :mod:`hiacc_jax.evaluate`
and :mod:`experiments.configs`.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

from experiments import cli, configs


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(
        prog="python -m experiments.kitti",
        description="Train and/or evaluate the localizer on KITTI (or the synthetic world). "
        "Without a mode: the demo, i.e. train the cpu config on the synthetic world "
        "(generated once, cached), then evaluate test1/test2 and print the tables.",
    )
    ap.add_argument(
        "mode",
        nargs="?",
        choices=("train", "eval"),
        default="train",
        help="train (the default: train, then evaluate the best checkpoint) or eval",
    )
    bases = ", ".join(configs.BASE_CONFIGS)
    ap.add_argument(
        "--config",
        default=None,
        metavar="NAME",
        help=f"named config: {bases}, an ablation variant <scale>-<family>-<variant> "
        f"({len(configs.ablation_configs())} of them, experiments/variants.py) or a closed-loop "
        f"tracking model ({', '.join(configs.tracking_configs())}); default: cpu; eval of a "
        "--run-dir uses the run's own",
    )
    ap.add_argument(
        "--data-root",
        default=None,
        help="KITTI-layout root; default: the synthetic world (generated once)",
    )
    ap.add_argument(
        "--cache-dir",
        default=None,
        help=f"where the synthetic world is cached (default {configs.default_cache_dir()})",
    )
    ap.add_argument(
        "--weights", default=None, help="eval: the authors' checkpoint (.pth needs torch, or .npz)"
    )
    ap.add_argument(
        "--vgg16",
        default=None,
        help="train: torchvision vgg16-397923af.pth for the encoders' initialisation",
    )
    ap.add_argument(
        "--run-dir", default=None, help="training run directory (default runs/<config>-<time>)"
    )
    ap.add_argument("--resume", action="store_true", help="train: continue --run-dir")
    ap.add_argument("--untrained", action="store_true", help="eval: the randomly initialised model")
    ap.add_argument(
        "--out",
        default=None,
        help="eval: output directory, new or empty (default: <run-dir>/eval, or the next free "
        "<run-dir>/eval-2, eval-3, ... when it holds results; without --run-dir "
        "runs/eval-<config>-<time>)",
    )
    ap.add_argument("--quiet", action="store_true", help="no progress bars (the phase lines stay)")
    ap.add_argument(
        "--compare-search",
        action="store_true",
        help="eval: the plain method and dense search + refinement side by side "
        "(infer.compare_search=true; other infer.* options apply to both)",
    )
    ap.add_argument(
        "--distributed",
        action="store_true",
        help="multi-host: call jax.distributed.initialize() first (cluster from the environment)",
    )
    ap.epilog = (
        "key=value overrides (anywhere on the line): e.g. train.max_steps=1200 model.lm.n_iters=2"
    )
    rest, overrides = cli.split_overrides(ap, list(sys.argv[1:] if argv is None else argv))
    args = ap.parse_args(rest)
    if args.config is not None and args.config not in configs.CONFIGS:
        ap.error(
            f"--config {args.config!r} is not a named config; choose {bases} or an ablation "
            "variant (experiments/variants.py)"
        )
    args.overrides = overrides
    return args


def resolve_data_root(
    exp: configs.ExperimentConfig,
    data_root: str | None = None,
    *,
    cache_dir: str | None = None,
    run_record: dict | None = None,
    progress: bool = True,
) -> tuple[str, bool]:
    """The dataset root and whether it is the synthetic world.

    ``data_root`` (``--data-root``) wins. Otherwise, for an existing run (``run_record``, its
    ``config.json``): the synthetic world it was trained on (regenerated from its recorded spec
    into the cache if it is gone) or the real root it was trained on. Otherwise the synthetic
    world of ``exp`` (generated once into ``cache_dir``).
    """
    if data_root:
        root = Path(data_root)
        if not root.is_dir():
            raise SystemExit(f"--data-root {root} is not a directory")
        return str(root.absolute()), False
    if run_record is not None and not run_record.get("synthetic", False):
        root = Path(run_record.get("data", {}).get("root", ""))
        if not root.is_dir():
            raise SystemExit(
                f"the run was trained on {str(root)!r}, which is not a directory now; "
                "pass --data-root"
            )
        return str(root.absolute()), False
    if run_record is not None:
        root = Path(run_record.get("data", {}).get("root", ""))
        if (root / "synthetic_world.json").is_file():
            print(f"synthetic world: the run's, at {root}", flush=True)
            return str(root.absolute()), True
        if not isinstance(run_record.get("synthetic_world"), dict):
            raise SystemExit(
                f"the run's synthetic world {str(root)!r} is gone and the run does not record "
                "how it was generated; pass --data-root"
            )
        # Gone (a cleared cache): regenerated below from the recorded spec (``exp.synthetic``).
    root, _ = configs.ensure_synthetic_dataset(exp.synthetic, cache_dir, progress=progress)
    return str(root.absolute()), True


def _prepare(exp, data_root, cache_dir, run_record, progress, command):
    """``exp`` on its data root, the notice, the mesh, the test splits and the results record."""
    from hiacc_jax import parallel
    from hiacc_jax.eval import kitti as kitti_eval

    root, synthetic = resolve_data_root(
        exp, data_root, cache_dir=cache_dir, run_record=run_record, progress=progress
    )
    exp = dataclasses.replace(exp, data=dataclasses.replace(exp.data, root=root))
    notice = cli.SYNTHETIC_NOTICE.format(root=root) if synthetic else None
    mesh = parallel.make_mesh()
    splits = kitti_eval.kitti_test_splits(
        root,
        exp.model,
        sat_side_px=exp.data.sat_side_px,
        grd_hw=exp.data.grd_hw,
        preset=exp.data.preset,
        names=exp.eval.splits,
    )
    record = {"experiment": configs.describe(exp), "synthetic": synthetic, "command": command}
    return exp, synthetic, notice, mesh, splits, record


def train_and_evaluate(
    exp: configs.ExperimentConfig,
    *,
    run_dir: str | Path | None = None,
    resume: bool = False,
    data_root: str | None = None,
    cache_dir: str | None = None,
    run_record: dict | None = None,
    progress: bool = True,
    command: list[str] | None = None,
) -> dict:
    """Train ``exp`` into ``run_dir`` (default ``runs/<name>-<time>``; ``resume`` continues it),
    then evaluate its best (validation) checkpoint on ``exp.eval.splits`` (and, with
    ``exp.eval.untrained_baseline``, its starting point).

    Data: ``data_root``, else the data of ``run_record`` (a run's ``config.json``), else the
    synthetic world of ``exp`` (see :func:`resolve_data_root`). ``command``: the command line
    recorded in the run's ``config.json`` and ``results.json``.

    Returns ``{"summaries": {row: summary}, "run_dir", "out_dir", "synthetic",
    "train_seconds"}`` (rows ``<split> trained`` and ``<split> untrained``).
    """
    from hiacc_jax import train as tr

    t0 = time.perf_counter()
    exp, synthetic, notice, mesh, splits, record = _prepare(
        exp, data_root, cache_dir, run_record, progress, command
    )
    common = cli.evaluation_options(exp, mesh, record, progress)
    rows: dict[str, dict] = {}
    run_dir = Path(run_dir or f"runs/{exp.name}-{time.strftime('%Y%m%d-%H%M%S')}")
    train_list = Path(exp.data.root) / exp.data.train_list
    if not train_list.is_file():  # before the run directory is written
        from hiacc_jax.data.errors import MissingFileError

        raise MissingFileError(f"the training list {train_list} does not exist")
    described = configs.describe(exp)
    cli.print_run_dir(run_dir, resume)
    result = tr.train(
        exp.model,
        exp.data,
        exp.train,
        run_dir,
        resume=resume,
        mesh=mesh,
        progress=progress,
        extra_record={
            "experiment": exp.name,
            "eval": described["eval"],
            "infer": described["infer"],
            "synthetic": synthetic,
            "synthetic_world": described["synthetic"] if synthetic else None,
            "command": command,
        },
    )
    if cli.nothing_to_do(result, run_dir, rows):
        cli.print_tables(f"run {run_dir} (best, step {result.best_step})", rows, notice)
        return {
            "summaries": rows,
            "run_dir": run_dir,
            "out_dir": run_dir / "eval",
            "synthetic": synthetic,
            "train_seconds": 0.0,
        }
    params, title, out_dir = cli.params_after_training(
        result, exp, run_dir, splits, mesh, common, rows
    )
    record["train_seconds"] = result.train_seconds
    cli.evaluate_and_print(
        params, exp, splits, out_dir, title, "trained", mesh, common, rows, notice, t0
    )
    return {
        "summaries": rows,
        "run_dir": run_dir,
        "out_dir": out_dir,
        "synthetic": synthetic,
        "train_seconds": result.train_seconds,
    }


def evaluate(
    exp: configs.ExperimentConfig,
    *,
    weights: str | None = None,
    run_dir: str | Path | None = None,
    untrained: bool = False,
    out: str | Path | None = None,
    data_root: str | None = None,
    cache_dir: str | None = None,
    run_record: dict | None = None,
    progress: bool = True,
    command: list[str] | None = None,
) -> dict:
    """Evaluate exactly one of ``weights`` (the authors' ``.pth``/``.npz``), ``run_dir`` (its
    best checkpoint) and ``untrained`` on ``exp.eval.splits`` into ``out`` (new or empty; default
    ``<run_dir>/eval`` or ``runs/eval-<name>-<time>``, else the next free ``-2``, ``-3``, ...).

    Data as in :func:`train_and_evaluate`. Returns ``{"summaries": {row: summary}, "run_dir":
    None, "out_dir", "synthetic"}`` (rows ``<split> model``).
    """
    t0 = time.perf_counter()
    cli.check_model_source(weights, run_dir, untrained)  # before any data is read
    exp, synthetic, notice, mesh, splits, record = _prepare(
        exp, data_root, cache_dir, run_record, progress, command
    )
    common = cli.evaluation_options(exp, mesh, record, progress)
    rows: dict[str, dict] = {}
    params, title, out_dir = cli.params_to_evaluate(
        exp, weights=weights, run_dir=run_dir, untrained=untrained, out=out
    )
    cli.evaluate_and_print(
        params, exp, splits, out_dir, title, "model", mesh, common, rows, notice, t0
    )
    return {"summaries": rows, "run_dir": None, "out_dir": out_dir, "synthetic": synthetic}


def experiment_from_args(args, run_record: dict | None) -> configs.ExperimentConfig:
    """The config a command line names: ``--config`` (default ``cpu``), or the run's own when a
    run is evaluated or resumed without ``--config``; then the overrides and ``--vgg16``."""
    if run_record is not None and not args.config:
        # The run's own configuration (every section it recorded), then the overrides.
        exp = configs.experiment_from_record(run_record)
    else:
        exp = configs.get_config(args.config or "cpu")
    exp = configs.apply_overrides(exp, args.overrides)
    if getattr(args, "compare_search", False):
        exp = dataclasses.replace(exp, infer=dataclasses.replace(exp.infer, compare_search=True))
    if args.vgg16:
        exp = dataclasses.replace(
            exp, train=dataclasses.replace(exp.train, vgg16_weights=args.vgg16)
        )
    return exp


def run(argv: list[str] | None = None) -> dict:
    """The CLI as a function: parse, then :func:`train_and_evaluate` or :func:`evaluate`;
    returns their result."""
    args = parse_args(argv)
    run_record = cli.check_args_and_read_run(args)
    if args.distributed:
        import jax

        jax.distributed.initialize()
    exp = experiment_from_args(args, run_record)
    common = dict(
        data_root=args.data_root,
        cache_dir=args.cache_dir,
        run_record=run_record if not args.config else None,
        progress=not args.quiet,
        command=cli.command_line("experiments.kitti", argv),
    )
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
    """The command line (:func:`experiments.cli.run_cli` of :func:`run`)."""
    return cli.run_cli(run, argv)


if __name__ == "__main__":
    sys.exit(main())
