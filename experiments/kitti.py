"""``python -m experiments.kitti [train|eval] [--config paper|reference|cpu] [--data-root R]
[--weights model.pth] [--run-dir D] [key=value ...]``

* no arguments: generate the synthetic world once (cached), train the ``cpu`` config (about 12
  minutes on 2 cores), evaluate test1 and test2 (and the untrained model as a baseline), print the
  paper-style table; it says plainly that it ran on synthetic data.
* ``train``: train a config (``--resume`` continues ``--run-dir``), then evaluate its best
  (validation) checkpoint on the test splits.
* ``eval``: evaluate ``--weights`` (the authors' ``.pth``/``.npz``; use ``--config reference``),
  a run's best checkpoint (``--run-dir``: the run's own config and data unless ``--config`` /
  ``--data-root`` say otherwise), or the untrained model (``--untrained``).

Nothing written is replaced: a run directory is continued only with ``--resume`` (same config up
to runtime keys), an evaluation goes to a fresh folder (``<run>/eval``, else ``eval-2``, ...), and
an explicit ``--out`` that already holds files is refused. Bad input ends with one ``error:`` line
(exit status 2) from :func:`main`.

Everything is importable: :func:`run` returns the summaries; the logic lives in
:mod:`hiacc_jax.train`, :mod:`hiacc_jax.evaluate` and :mod:`experiments.configs`.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

from experiments import configs

SYNTHETIC_NOTICE = (
    "NOTE: this ran on the SYNTHETIC world ({root}), not on KITTI; these numbers describe the "
    "synthetic benchmark only. Pass --data-root for the real data."
)


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(
        prog="python -m experiments.kitti", description=__doc__.split("\n\n")[0].replace("``", "")
    )
    ap.add_argument("mode", nargs="?", choices=("train", "eval"), default="train")
    ap.add_argument(
        "--config",
        default=None,
        choices=sorted(configs.CONFIGS),
        help="named config (default: cpu; eval of a --run-dir uses the run's own)",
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
    ap.add_argument("--out", default=None, help="eval: output directory (default <run-dir>/eval)")
    ap.add_argument("--quiet", action="store_true", help="no progress bars")
    ap.add_argument(
        "--distributed",
        action="store_true",
        help="multi-host: call jax.distributed.initialize() first (cluster from the environment)",
    )
    ap.epilog = "key=value overrides (anywhere on the line): e.g. train.epochs=3 model.lm.n_iters=2"
    argv = list(sys.argv[1:] if argv is None else argv)
    # key=value tokens are overrides wherever they stand (argparse cannot mix an optional
    # positional with a variable-length one).
    overrides = [a for a in argv if "=" in a and not a.startswith("-")]
    rest = [a for a in argv if not ("=" in a and not a.startswith("-"))]
    args = ap.parse_args(rest)
    args.overrides = overrides
    return args


def _data_root(exp, args, record: dict | None = None) -> tuple[str, bool]:
    """The dataset root and whether it is the synthetic world.

    ``--data-root`` wins. Otherwise, for an existing run (``record``, its ``config.json``): the
    synthetic world it was trained on (regenerated from its recorded spec into the cache if it
    is gone) or the real root it was trained on. Otherwise the synthetic world of ``exp``.
    """
    if args.data_root:
        root = Path(args.data_root)
        if not root.is_dir():
            raise SystemExit(f"--data-root {root} is not a directory")
        return str(root.absolute()), False
    if record is not None and not record.get("synthetic", False):
        root = Path(record.get("data", {}).get("root", ""))
        if not root.is_dir():
            raise SystemExit(
                f"the run was trained on {str(root)!r}, which is not a directory now; "
                "pass --data-root"
            )
        return str(root.absolute()), False
    if record is not None:
        root = Path(record.get("data", {}).get("root", ""))
        if (root / "synthetic_world.json").is_file():
            return str(root.absolute()), True
        if not isinstance(record.get("synthetic_world"), dict):
            raise SystemExit(
                f"the run's synthetic world {str(root)!r} is gone and the run does not record "
                "how it was generated; pass --data-root"
            )
        # Gone (a cleared cache): regenerated below from the recorded spec (``exp.synthetic``).
    root, generated = configs.ensure_synthetic_dataset(
        exp.synthetic, args.cache_dir, progress=not args.quiet
    )
    print(
        ("generated" if generated else "using cached") + f" synthetic world at {root}", flush=True
    )
    return str(root.absolute()), True


def _fresh_dir(path: Path, explicit: bool) -> Path:
    """``path`` if it is absent or empty; otherwise an error (``explicit``, the user named it) or
    the first free ``<path>-2``, ``<path>-3``, ... (results already written are never replaced).
    """
    if not path.exists() or (path.is_dir() and not any(path.iterdir())):
        return path
    if explicit:
        raise SystemExit(
            f"--out {path} already holds files; results are never overwritten: choose another --out"
        )
    for k in range(2, 10_000):
        cand = path.with_name(f"{path.name}-{k}")
        if not cand.exists() or (cand.is_dir() and not any(cand.iterdir())):
            return cand
    raise SystemExit(f"no free output directory next to {path}")


def _print_tables(title: str, summaries: dict, notice: str | None) -> str:
    from hiacc_jax.evaluate import format_tables

    text = format_tables(summaries, title)
    if notice:
        text += "\n" + notice + "\n"
    print(text, flush=True)
    return text


def _evaluation_options(exp, args, mesh, record: dict) -> dict:
    """The keyword arguments of every ``evaluate_splits`` call of one command."""
    return dict(
        batch_size=exp.eval.batch_size,
        mesh=mesh,
        seed=exp.train.seed,
        num_workers=exp.data.num_workers,
        progress=not args.quiet,
        figure_samples=exp.eval.figure_samples,
        config_record=record,
    )


def _params_to_evaluate(args, exp):
    """Eval mode: ``(params, title, out_dir)`` for exactly one of ``--weights``, ``--run-dir``,
    ``--untrained``; the output folder is ``--out`` (must be new or empty) or a fresh default."""
    from hiacc_jax import train as tr

    if sum(bool(x) for x in (args.weights, args.run_dir, args.untrained)) != 1:
        raise SystemExit("eval needs exactly one of --weights, --run-dir, --untrained")
    if args.weights:
        from hiacc_jax.models.localizer import params_from_reference_checkpoint

        if not Path(args.weights).is_file():
            raise FileNotFoundError(f"--weights {args.weights} does not exist")
        params = params_from_reference_checkpoint(args.weights, exp.model)["params"]
        title = f"weights {Path(args.weights).name} ({exp.name})"
    elif args.run_dir:
        params, _ = tr.load_run_params(args.run_dir, "best")
        title = f"run {args.run_dir} (best)"
    else:
        params = tr.init_train_state(
            exp.model, dataclasses.replace(exp.train, vgg16_weights="")
        ).params
        title = f"untrained ({exp.name})"
    default_out = (
        Path(args.run_dir) / "eval"
        if args.run_dir
        else Path(f"runs/eval-{exp.name}-{time.strftime('%Y%m%d-%H%M%S')}")
    )
    out_dir = _fresh_dir(Path(args.out) if args.out else default_out, bool(args.out))
    return params, title, out_dir


def _params_after_training(result, exp, run_dir: Path, splits, mesh, common, rows: dict):
    """Train mode: evaluate the run's starting point (``eval.untrained_baseline``, rows
    ``<split> untrained``) and return ``(best params, title, out_dir)`` for the trained rows."""
    import jax

    from hiacc_jax import evaluate as ev
    from hiacc_jax import train as tr

    print(
        f"training stopped ({result.stopped}) at step {int(result.state.step)} after "
        f"{result.train_seconds:.0f} s; best validation loss {result.best_val_loss:.3f} "
        f"at step {result.best_step}",
        flush=True,
    )
    if exp.eval.untrained_baseline:
        # The run's starting point (seeded init, plus VGG16 encoders when given).
        params0 = jax.device_put(
            tr.init_train_state(exp.model, exp.train).params, ev.replicated(mesh)
        )
        base = ev.evaluate_splits(
            params0,
            exp.model,
            splits,
            _fresh_dir(run_dir / "eval_untrained", False),
            title="untrained",
            **common,
        )
        rows.update({f"{k} untrained": v for k, v in base.items()})
    params, _ = tr.load_run_params(run_dir, "best")
    title = f"trained ({exp.name}, step {result.best_step})"
    return params, title, _fresh_dir(run_dir / "eval", False)


def _evaluate_and_print(params, exp, splits, out_dir, title, mode, mesh, common, rows, notice, t0):
    """Evaluate ``params`` on ``splits`` into ``out_dir`` (rows ``<split> trained`` or
    ``<split> model``), print every row's tables and the wall time since ``t0``."""
    import jax

    from hiacc_jax import evaluate as ev

    params = jax.device_put(params, ev.replicated(mesh))
    summaries = ev.evaluate_splits(params, exp.model, splits, out_dir, title=title, **common)
    rows.update(
        {f"{k} {'trained' if mode == 'train' else 'model'}": v for k, v in summaries.items()}
    )
    _print_tables(f"{title}; rows 'init' = the zero-motion prior", rows, notice)
    print(f"results in {out_dir}; wall time {time.perf_counter() - t0:.0f} s", flush=True)


def _check_args_and_read_run(args) -> dict | None:
    """The option checks both commands share, and the ``config.json`` of ``--run-dir`` when the
    run is evaluated or resumed (None otherwise)."""
    from hiacc_jax import train as tr

    if args.resume and not args.run_dir:
        raise SystemExit("--resume needs the --run-dir to continue")
    if args.mode == "train" and (args.weights or args.untrained or args.out):
        raise SystemExit(
            "--weights, --untrained and --out are eval options (train writes <run>/eval)"
        )
    if not (args.run_dir and (args.mode == "eval" or args.resume)):
        return None
    record = tr.read_run_config(Path(args.run_dir))
    if record is None:
        raise SystemExit(
            f"--run-dir {args.run_dir} has no {tr.CONFIG_FILE}: not a training run directory"
        )
    return record


def run(argv: list[str] | None = None) -> dict:
    """The CLI as a function; returns ``{"summaries": {row name: summary}, "run_dir": ...}``."""
    import jax

    from hiacc_jax import evaluate as ev
    from hiacc_jax import train as tr

    args = parse_args(argv)
    t0 = time.perf_counter()
    run_record = _check_args_and_read_run(args)
    if args.distributed:
        jax.distributed.initialize()
    if run_record is not None and not args.config:
        # The run's own configuration (every section it recorded), then the overrides.
        exp = configs.experiment_from_record(run_record)
    else:
        exp = configs.get_config(args.config or "cpu")
    exp = configs.apply_overrides(exp, args.overrides)
    if args.vgg16:
        exp = dataclasses.replace(
            exp, train=dataclasses.replace(exp.train, vgg16_weights=args.vgg16)
        )
    root, synthetic = _data_root(exp, args, run_record if not args.config else None)
    exp = dataclasses.replace(exp, data=dataclasses.replace(exp.data, root=root))
    notice = SYNTHETIC_NOTICE.format(root=root) if synthetic else None

    mesh = ev.make_mesh()
    splits = ev.kitti_test_splits(
        root,
        exp.model,
        sat_side_px=exp.data.sat_side_px,
        grd_hw=exp.data.grd_hw,
        preset=exp.data.preset,
        names=exp.eval.splits,
    )
    record = {
        "experiment": configs.describe(exp),
        "synthetic": synthetic,
        "command": [
            "python",
            "-m",
            "experiments.kitti",
            *(argv if argv is not None else sys.argv[1:]),
        ],
    }
    common = _evaluation_options(exp, args, mesh, record)
    rows: dict[str, dict] = {}

    if args.mode == "train":
        stamp = time.strftime("%Y%m%d-%H%M%S")
        run_dir = Path(args.run_dir or f"runs/{exp.name}-{stamp}")
        result = tr.train(
            exp.model,
            exp.data,
            exp.train,
            run_dir,
            resume=args.resume,
            mesh=mesh,
            progress=not args.quiet,
            extra_record={
                "experiment": exp.name,
                "eval": configs.describe(exp)["eval"],
                "synthetic": synthetic,
                "synthetic_world": configs.describe(exp)["synthetic"] if synthetic else None,
                "command": record["command"],
            },
        )
        params, title, out_dir = _params_after_training(
            result, exp, run_dir, splits, mesh, common, rows
        )
        record["train_seconds"] = result.train_seconds
    else:
        params, title, out_dir = _params_to_evaluate(args, exp)
        run_dir = None
    _evaluate_and_print(
        params, exp, splits, out_dir, title, args.mode, mesh, common, rows, notice, t0
    )
    return {"summaries": rows, "run_dir": run_dir, "out_dir": out_dir, "synthetic": synthetic}


def run_cli(run_fn, argv: list[str] | None = None) -> int:
    """``run_fn(argv)`` as a command: errors in the input (a bad override, a missing or corrupt
    file, a folder that would be overwritten) end with one ``error:`` line and exit status 2."""
    try:
        run_fn(argv)
    except (ValueError, FileNotFoundError, NotADirectoryError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


def main(argv: list[str] | None = None) -> int:
    """The command line (:func:`run_cli` of :func:`run`)."""
    return run_cli(run, argv)


if __name__ == "__main__":
    sys.exit(main())
