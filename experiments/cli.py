"""What the command lines of ``experiments`` share: splitting ``key=value`` overrides from the
options, the option checks, reading a run's record, choosing the parameters to evaluate, fresh
output folders, the evaluation and its printed tables, and :func:`run_cli`, the error wrapper
that turns bad input into one ``error:`` line and exit status 2.

Used by :mod:`experiments.kitti`, :mod:`experiments.ford` and :mod:`experiments.sequence`.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

SYNTHETIC_NOTICE = (
    "NOTE: this ran on the SYNTHETIC world ({root}), not on KITTI; these numbers describe the "
    "synthetic benchmark only. Pass --data-root for the real data."
)


def command_line(module: str, argv: list[str] | None) -> list[str]:
    """The command that reproduces a run: ``python -m <module> <argv>`` (``sys.argv`` by
    default)."""
    return ["python", "-m", module, *(argv if argv is not None else sys.argv[1:])]


def split_overrides(
    parser: argparse.ArgumentParser, argv: list[str]
) -> tuple[list[str], list[str]]:
    """``(options, overrides)`` of a command line: the bare ``key=value`` tokens are overrides
    wherever they stand (argparse cannot mix an optional positional with a variable-length one);
    a token that is the value of one of ``parser``'s options stays that option's value
    (``--run-dir runs/lr=1e-4``). An option of a variable number of values (``--logs 0 1``)
    takes the following tokens up to the next option or ``key=value`` token."""
    nargs = {}
    for action in parser._actions:  # argparse has no public view of its options' arities
        for name in action.option_strings:
            nargs[name] = action.nargs
    rest, overrides = [], []
    i = 0
    while i < len(argv):
        token = argv[i]
        i += 1
        if token == "--":
            rest += argv[i - 1 :]
            break
        if not _is_option(token):
            (overrides if "=" in token else rest).append(token)
            continue
        rest.append(token)
        if "=" in token:  # --option=value
            continue
        n = nargs.get(_option_name(token, nargs), 0)  # unknown: argparse reports it
        if n is None:
            n = 1
        elif n == "?":
            n = int(i < len(argv) and _is_value(argv[i]))
        if isinstance(n, int):
            rest += argv[i : i + n]
            i += n
            continue
        while i < len(argv) and _is_value(argv[i]):  # "*", "+"
            rest.append(argv[i])
            i += 1
    return rest, overrides


def _option_name(token: str, nargs: dict) -> str | None:
    """The option ``token`` names, exactly or as argparse's unique abbreviation of a long one."""
    if token in nargs:
        return token
    matches = [n for n in nargs if token.startswith("--") and n.startswith(token)]
    return matches[0] if len(matches) == 1 else None


def _is_option(token: str) -> bool:
    if not token.startswith("-") or token == "-":
        return False
    try:
        float(token)  # a negative number is a value
        return False
    except ValueError:
        return True


def _is_value(token: str) -> bool:
    """Whether ``token`` continues a variable-length option's values."""
    return not _is_option(token) and "=" not in token


def check_args_and_read_run(args) -> dict | None:
    """The option checks ``train`` and ``eval`` share, and the ``config.json`` of ``--run-dir``
    when the run is evaluated or resumed (None otherwise)."""
    from hiacc_jax import checkpoints

    if args.resume and not args.run_dir:
        raise SystemExit("--resume needs the --run-dir to continue")
    if args.mode == "train" and (args.weights or args.untrained or args.out):
        raise SystemExit(
            "--weights, --untrained and --out are eval options (train writes <run>/eval)"
        )
    if args.mode == "eval":  # before any data is read or generated
        check_model_source(args.weights, args.run_dir, args.untrained)
    if not (args.run_dir and (args.mode == "eval" or args.resume)):
        return None
    record = checkpoints.read_run_config(Path(args.run_dir))
    if record is None:
        raise SystemExit(
            f"--run-dir {args.run_dir} has no {checkpoints.CONFIG_FILE}: "
            "not a training run directory"
        )
    return record


def fresh_dir(path: Path, explicit: bool) -> Path:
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


def print_tables(title: str, summaries: dict, notice: str | None) -> str:
    """Print (and return) the compact summary table of ``summaries`` (at most 100 columns; the
    wide tables are in each evaluation folder's ``table.txt``), its legend and the ``notice``."""
    from hiacc_jax.eval.reports import format_tables

    text = format_tables(summaries, title, wide=False)
    text += "the paper's full tables (1/3/5 m and °, means, camera-frame errors): table.txt\n"
    if notice:
        text += "\n" + notice + "\n"
    print(text, flush=True)
    return text


def config_overrides(exp) -> list[str]:
    """``key=value`` of every field in which ``exp`` differs from its named config (the data
    root excepted), for the tables' titles; empty when ``exp.name`` is no named config."""
    from experiments import configs

    if exp.name not in configs.CONFIGS:
        return []
    base = configs.describe(configs.get_config(exp.name))
    now = configs.describe(exp)
    out = []
    for section, values in now.items():
        if not isinstance(values, dict) or not isinstance(base.get(section), dict):
            continue
        out += _diff(section, base[section], values)
    return out


def _diff(prefix: str, old: dict, new: dict) -> list[str]:
    out = []
    for key, value in new.items():
        name = f"{prefix}.{key}"
        if name == "data.root":
            continue
        before = old.get(key)
        if isinstance(value, dict) and isinstance(before, dict):
            out += _diff(name, before, value)
        elif value != before:
            shown = str(list(value) if isinstance(value, tuple) else value).replace(" ", "")
            out.append(f"{name}={shown}")
    return out


def describe_overrides(exp) -> str:
    """``"; overrides: a=1 b=2"`` against ``exp``'s named config, ``"; no overrides"``, or
    ``""`` when ``exp.name`` is no named config (a Ford experiment)."""
    from experiments import configs

    if exp.name not in configs.CONFIGS:
        return ""
    diff = config_overrides(exp)
    return f"; overrides: {' '.join(diff)}" if diff else "; no overrides"


def evaluation_options(exp, mesh, record: dict, progress: bool) -> dict:
    """The keyword arguments of every ``evaluate_splits`` call of one run."""
    return dict(
        batch_size=exp.eval.batch_size,
        mesh=mesh,
        seed=exp.train.seed,
        num_workers=exp.data.num_workers,
        progress=progress,
        figure_samples=exp.eval.figure_samples,
        config_record=record,
    )


def inference_options(infer):
    """The :class:`hiacc_jax.inference.InferenceOptions` of an
    :class:`~experiments.configs.InferConfig`."""
    from hiacc_jax.inference import InferenceOptions
    from hiacc_jax.refine import RefineConfig
    from hiacc_jax.search import SearchConfig

    return InferenceOptions(
        early_stop=infer.early_stop,
        tolerance_m=infer.tolerance_m,
        tolerance_deg=infer.tolerance_deg,
        search=infer.search,
        refinement=infer.refinement,
        search_config=SearchConfig(
            level=infer.search_level,
            heading_step_deg=infer.heading_step_deg,
            subpixel=infer.subpixel,
            top_k=infer.top_k,
        ),
        refine_config=RefineConfig(
            max_steps=infer.max_steps, candidate_max_steps=infer.candidate_max_steps
        ),
    )


def inference_forward(model_config, infer):
    """``forward(params, sat, grd, K, reset_draws) -> dict(pose, poses, status, cost)`` (the
    contract of :func:`hiacc_jax.eval.prediction.make_forward`, normalised poses) running the
    inference core with the options of ``infer`` (the prior at the tile centre, the model's
    satellite extent); ``reset_draws`` is unused (no reset rule runs there)."""
    import jax.numpy as jnp

    from hiacc_jax.inference import core
    from hiacc_jax.pose import Pose, PoseScale

    options = inference_options(infer)
    scale = PoseScale.of(core.lm_config(model_config, options))
    dyn = core.dynamic_options(options)
    static = core.static_options(options)

    def forward(params, sat, grd, K, reset_draws):
        del reset_draws
        B = sat.shape[0]
        out = core.core(
            params,
            sat,
            grd,
            K,
            jnp.zeros((B, 3), jnp.float32),
            jnp.full((B,), model_config.sat_extent_m, jnp.float32),
            dyn,
            model_config=model_config,
            options=static,
            feature_mode="unet",
        )
        poses = Pose.from_array(out["poses"]).to_normalized(scale)
        return {
            "pose": out["pose_norm"],
            "poses": poses,
            "status": out["status"],
            "cost": out["step_cost"],
        }

    return forward


def infer_variants(infer) -> dict:
    """``{row suffix: InferConfig}`` to evaluate: the one configured, or with
    ``compare_search`` both search modes (``""`` and ``"dense"``)."""
    if not infer.compare_search:
        return {"": infer}
    plain = dataclasses.replace(infer, search="none", compare_search=False)
    dense = dataclasses.replace(infer, search="dense", early_stop=False, compare_search=False)
    return {"": plain, "dense": dense}


def describe_infer(infer) -> str:
    if infer.training_forward:
        return "plain (the paper's schedule)"
    if infer.search == "dense":
        return f"dense search (top {infer.top_k}) + refinement until converged"
    if infer.refinement == "converged":
        return "plain, refined until converged"
    return "plain, the schedule with early stop"


def check_model_source(weights, run_dir, untrained) -> None:
    if sum(bool(x) for x in (weights, run_dir, untrained)) != 1:
        raise SystemExit("eval needs exactly one of --weights, --run-dir, --untrained")


def params_to_evaluate(exp, *, weights=None, run_dir=None, untrained=False, out=None):
    """``(params, title, out_dir)`` for exactly one of ``weights`` (the authors' ``.pth`` or an
    ``.npz``), ``run_dir`` (its best checkpoint) and ``untrained`` (the seeded initialisation);
    the output folder is ``out`` (must be new or empty) or a fresh default."""
    from hiacc_jax import train as tr

    check_model_source(weights, run_dir, untrained)
    if weights:
        from hiacc_jax.models.localizer import params_from_reference_checkpoint

        if not Path(weights).is_file():
            raise FileNotFoundError(f"--weights {weights} does not exist")
        params = params_from_reference_checkpoint(weights, exp.model)["params"]
        title = f"weights {Path(weights).name} ({exp.name})"
    elif run_dir:
        params, which = run_checkpoint(Path(run_dir), exp.eval.checkpoint)
        title = f"run {run_dir} ({which})"
    else:
        params = tr.init_train_state(
            exp.model, dataclasses.replace(exp.train, vgg16_weights="")
        ).params
        title = f"untrained ({exp.name})"
    default_out = (
        Path(run_dir) / "eval"
        if run_dir
        else Path(f"runs/eval-{exp.name}-{time.strftime('%Y%m%d-%H%M%S')}")
    )
    out_dir = fresh_dir(Path(out) if out else default_out, bool(out))
    return params, title, out_dir


def run_checkpoint(run_dir: Path, which: str):
    """``(params, description)`` of a run's ``"best"`` or ``"latest"`` checkpoint
    (``eval.checkpoint``), the description naming the step that was read (after any fall-back
    past a broken checkpoint, or from a missing ``best/`` to the latest)."""
    from hiacc_jax import checkpoints

    got = checkpoints.load_run_checkpoint(run_dir, which)
    return got.params, got.describe()


def print_run_dir(run_dir: Path, resume: bool) -> None:
    """The run directory, before training starts."""
    what = "continuing" if resume else "writing"
    print(f"run directory: {run_dir} ({what}; config.json, checkpoints, eval/)", flush=True)


def nothing_to_do(result, run_dir: Path, rows: dict) -> bool:
    """After a resume that trained no step (:attr:`TrainResult.stopped` ``nothing_to_do``):
    whether the run's evaluation is already in ``<run>/eval`` (then its summaries go into
    ``rows`` and nothing is evaluated again)."""
    import json

    if result.stopped != "nothing_to_do":
        return False
    done = run_dir / "eval" / "results.json"
    if not done.is_file():
        print("the run has no evaluation yet (eval/results.json): evaluating it", flush=True)
        return False
    for sub, row in (("eval_untrained", "untrained"), ("eval", "trained")):
        path = run_dir / sub / "results.json"
        if path.is_file():
            splits = json.loads(path.read_text()).get("splits", {})
            rows.update({f"{k} {row}": v for k, v in splits.items()})
    print(f"its evaluation is in {run_dir / 'eval'} (not repeated)", flush=True)
    return True


def params_after_training(result, exp, run_dir: Path, splits, mesh, common, rows: dict):
    """After training: evaluate the run's starting point (``eval.untrained_baseline``, rows
    ``<split> untrained``) and return ``(best params, title, out_dir)`` for the trained rows."""
    import jax

    from hiacc_jax import parallel
    from hiacc_jax import train as tr
    from hiacc_jax.eval import reports

    print(
        f"training stopped ({result.stopped}) at step {int(result.state.step)} after "
        f"{result.train_seconds:.0f} s",
        flush=True,
    )
    print(
        f"best checkpoint: step {result.best_step} (validation loss {result.best_val_loss:.3f}), "
        f"{run_dir / 'best'}",
        flush=True,
    )
    if exp.eval.untrained_baseline:
        # The run's starting point (seeded init, plus VGG16 encoders when given).
        params0 = jax.device_put(
            tr.init_train_state(exp.model, exp.train).params, parallel.replicated(mesh)
        )
        base = reports.evaluate_splits(
            params0,
            exp.model,
            splits,
            fresh_dir(run_dir / "eval_untrained", False),
            title=f"untrained ({exp.name}, step 0){describe_overrides(exp)}",
            row_label="untrained",
            **common,
        )
        rows.update({f"{k} untrained": v for k, v in base.items()})
    params, which = run_checkpoint(run_dir, exp.eval.checkpoint)
    title = f"trained ({exp.name}, {which})"
    return params, title, fresh_dir(run_dir / "eval", False)


def evaluate_and_print(params, exp, splits, out_dir, title, row, mesh, common, rows, notice, t0):
    """Evaluate ``params`` on ``splits`` into ``out_dir`` (rows ``<split> <row>``: ``trained``
    or ``model``), print every row's tables and the wall time since ``t0``."""
    import jax

    from hiacc_jax import parallel
    from hiacc_jax.eval import reports

    params = jax.device_put(params, parallel.replicated(mesh))
    variants = infer_variants(exp.infer)
    for suffix, infer in variants.items():
        forward = None if infer.training_forward else inference_forward(exp.model, infer)
        sub = out_dir / (suffix or "plain") if len(variants) > 1 else out_dir
        t1 = time.perf_counter()
        name = f"{row} {suffix}".strip()
        summaries = reports.evaluate_splits(
            params,
            exp.model,
            splits,
            sub,
            title=f"{title}; {describe_infer(infer)}{describe_overrides(exp)}",
            forward=forward,
            row_label=name,
            **common,
        )
        rows.update({f"{k} {name}": v for k, v in summaries.items()})
        print(
            f"{describe_infer(infer)}: {time.perf_counter() - t1:.0f} s for {len(splits)} splits",
            flush=True,
        )
    print_tables(f"{title}{describe_overrides(exp)}", rows, notice)
    print(f"results in {out_dir}; wall time {time.perf_counter() - t0:.0f} s", flush=True)


def run_cli(run_fn, argv: list[str] | None = None) -> int:
    """``run_fn(argv)`` as a command: errors in the input (a bad override or option, a missing
    or corrupt file, a folder that would be overwritten) end with one ``error:`` line and exit
    status 2. A ``SystemExit`` with a message is such an error; argparse's own exits (``--help``,
    its usage errors: an integer status) pass through."""
    try:
        run_fn(argv)
    except SystemExit as exc:
        if not isinstance(exc.code, str):
            raise
        print(f"error: {exc.code}", file=sys.stderr)
        return 2
    except (ValueError, FileNotFoundError, NotADirectoryError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


__all__ = [
    "SYNTHETIC_NOTICE",
    "check_args_and_read_run",
    "run_checkpoint",
    "check_model_source",
    "config_overrides",
    "describe_overrides",
    "command_line",
    "evaluate_and_print",
    "evaluation_options",
    "fresh_dir",
    "inference_forward",
    "inference_options",
    "infer_variants",
    "nothing_to_do",
    "params_after_training",
    "params_to_evaluate",
    "print_run_dir",
    "print_tables",
    "run_cli",
    "split_overrides",
]
