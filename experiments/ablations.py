"""The runner of the paper's ablations, which the notebooks call.

Every variant is a named config ``<scale>-<family>-<variant>`` (:mod:`experiments.variants`
holds the families and their overrides, :func:`experiments.configs.ablation_config` builds them),
runnable like any other config:

    python -m experiments.kitti train --config cpu-schedule-level_first
    python -m experiments.kitti train --config paper-optimizer-sgd --data-root KITTI

:func:`run_family` trains and evaluates every variant of a family through
:func:`experiments.kitti.train_and_evaluate` (the code the CLI calls) and returns the table rows;
a variant whose run directory already holds a finished evaluation of the identical resolved
config is read back instead of re-run (the method's row is shared by every family).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from pathlib import Path

from experiments import configs, kitti
from experiments.variants import BASELINE, FAMILIES, check, config_name

# ----------------------------------------------------------------------------------------------
# Running a family

DONE_FILE = "ablation_result.json"


def variant_run_dir(
    scale, family, variant, out_root, *, overrides=(), data_root=None, train=True
) -> tuple[Path, dict]:
    """``(run directory, resolved config key)`` of one variant under ``out_root``."""
    exp = configs.ablation_config(scale, family, variant, overrides)
    resolved = configs.describe(exp)
    key = {k: v for k, v in resolved.items() if k not in ("name", "description")}
    key["data_root"] = data_root or ""
    key["trained"] = bool(train)
    digest = hashlib.sha1(json.dumps(key, sort_keys=True).encode()).hexdigest()[:10]
    return Path(out_root) / f"{scale}-{digest}", key


def _flat(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


#: Fields that choose how a number is computed, not which number (``LMConfig.jacobian``: the
#: same normal equations by different contractions); a run is reused across them.
IMPLEMENTATION_ONLY = frozenset({"model.lm.jacobian"})


def _same_config(recorded: dict, key: dict, scale: str) -> bool:
    """``recorded`` (a finished run's config) is ``key`` up to :data:`IMPLEMENTATION_ONLY`; a
    field the record lacks (added to the code after the run) must hold its default, i.e. the
    value of the ``scale`` base config."""
    rec, cur = _flat(recorded), _flat(key)
    for name in IMPLEMENTATION_ONLY:
        rec.pop(name, None)
        cur.pop(name, None)
    if any(k not in cur or cur[k] != v for k, v in rec.items()):
        return False
    missing = set(cur) - set(rec)
    if not missing:
        return True
    base = _flat(configs.describe(configs.get_config(scale)))
    return all(k in base and base[k] == cur[k] for k in missing)


def find_record(out_root, key: dict, scale: str) -> dict | None:
    """The finished record under ``out_root`` whose resolved config is ``key`` (or None)."""
    for done in sorted(Path(out_root).glob(f"{scale}-*/{DONE_FILE}")):
        record = json.loads(done.read_text())
        if _same_config(record.get("config", {}), key, scale):
            return record
    return None


def load_family(family, out_root, *, scale="cpu", overrides=(), data_root=None, train=True):
    """The finished records of ``family`` under ``out_root`` (nothing is run) and the names of
    the variants without one: ``(records, missing)``."""
    check(scale, family)
    records, missing = [], []
    for variant in FAMILIES[family]:
        run_dir, key = variant_run_dir(
            scale, family, variant, out_root, overrides=overrides, data_root=data_root, train=train
        )
        record = find_record(out_root, key, scale)
        if record is None:
            missing.append(variant)
            continue
        record.update(family=family, variant=variant, name=config_name(scale, family, variant))
        records.append(record)
    return records, missing


def run_variant(
    scale: str,
    family: str,
    variant: str,
    out_root: str | Path,
    *,
    overrides=(),
    data_root: str | None = None,
    cache_dir: str | None = None,
    reuse: bool = True,
    train: bool = True,
) -> dict:
    """Train and evaluate one variant via :func:`experiments.kitti.train_and_evaluate`
    (``train=False``: :func:`experiments.kitti.evaluate` of the untrained, seeded initialisation
    only: a smoke run, not a result).

    The run goes to ``<out_root>/<scale>-<digest of the resolved config>``; with
    ``reuse`` a finished run of the identical resolved config there is read back, and an
    interrupted one is resumed. The method's own variant of every family resolves to the same
    config, so it is trained once. The record's ``command`` is the equivalent command line.

    Returns ``{"name", "family", "variant", "run_dir", "summaries": {"Test1": {...}, ...},
    "train_seconds", "reused"}``.
    """
    run_dir, resolved_key = variant_run_dir(
        scale, family, variant, out_root, overrides=overrides, data_root=data_root, train=train
    )
    name = config_name(scale, family, variant)
    done = run_dir / DONE_FILE
    found = find_record(out_root, resolved_key, scale) if reuse else None
    if found is not None:
        found.update(family=family, variant=variant, name=name, reused=True)
        found.setdefault(
            "steps", int(configs.ablation_config(scale, family, variant, overrides).train.max_steps)
        )
        return found
    extra = [*overrides, "eval.untrained_baseline=false"]
    exp = configs.ablation_config(scale, family, variant, extra)
    resume = train and (run_dir / "config.json").is_file()  # an interrupted run of this config
    if train:
        argv = ["train", "--config", name, "--run-dir", str(run_dir)]
        argv += ["--resume"] if resume else []
    else:
        argv = ["eval", "--config", name, "--untrained", "--out", str(run_dir)]
    argv += ["--quiet"]
    if data_root:
        argv += ["--data-root", str(data_root)]
    if cache_dir:
        argv += ["--cache-dir", str(cache_dir)]
    argv += extra
    command = ["python", "-m", "experiments.kitti", *argv]
    common = dict(data_root=data_root, cache_dir=cache_dir, progress=False, command=command)
    if train:
        result = kitti.train_and_evaluate(exp, run_dir=run_dir, resume=resume, **common)
    else:
        result = kitti.evaluate(exp, untrained=True, out=run_dir, **common)
    suffix = " trained" if train else " model"
    summaries = {
        key[: -len(suffix)]: value
        for key, value in result["summaries"].items()
        if key.endswith(suffix)
    }
    # infer.compare_search: the same training also evaluated with dense search + refinement
    dense_suffix = f"{suffix} dense"
    summaries_dense = {
        key[: -len(dense_suffix)]: value
        for key, value in result["summaries"].items()
        if key.endswith(dense_suffix)
    }
    if not summaries:
        raise RuntimeError(
            f"{name}: experiments.kitti returned no rows ({list(result['summaries'])})"
        )
    record = {
        "name": name,
        "trained": bool(train),
        "train_seconds": float(result.get("train_seconds", 0.0)),
        "family": family,
        "variant": variant,
        "run_dir": str(run_dir),
        "summaries": summaries,
        **({"summaries_dense": summaries_dense} if summaries_dense else {}),
        "steps": int(exp.train.max_steps),
        "command": command,
        "config": resolved_key,
        "synthetic": bool(result["synthetic"]),
        "reused": False,
    }
    done.write_text(json.dumps(record, indent=1, sort_keys=True))
    return record


def run_retrieval(
    out_root: str | Path,
    *,
    grid: int = 4,
    scale: str = "cpu",
    overrides=(),
    data_root: str | None = None,
    cache_dir: str | None = None,
    train: bool = True,
    reuse: bool = True,
) -> dict:
    """The fine-grained retrieval baseline (:mod:`hiacc_jax.baselines.retrieval`) on the
    method's config of ``scale`` (same U-Nets, data, batch, learning rate, seed, training
    length), ``grid × grid`` candidates; a record like :func:`run_variant`'s with the variant
    ``retrieval_<g>x<g>``. Finished runs are reused by resolved config."""
    from hiacc_jax.baselines import retrieval

    rcfg = retrieval.RetrievalConfig(grid=grid)
    family, method = "optimizer", BASELINE["optimizer"]
    exp = configs.ablation_config(scale, family, method, overrides)
    run_dir, key = variant_run_dir(
        scale, family, method, out_root, overrides=overrides, data_root=data_root, train=train
    )
    key["retrieval"] = dataclasses.asdict(rcfg)
    key["retrieval"]["levels"] = list(rcfg.levels)
    name = f"{scale}-retrieval-{grid}x{grid}"
    run_dir = run_dir.with_name(f"{run_dir.name}-retrieval{grid}")
    found = find_record(out_root, key, scale) if reuse else None
    if found is not None:
        return {**found, "reused": True}
    if data_root:
        root = Path(data_root)
        if not root.is_dir():
            raise FileNotFoundError(f"data_root {root} is not a directory")
        synthetic = False
    else:
        root, _ = configs.ensure_synthetic_dataset(exp.synthetic, cache_dir, progress=False)
        synthetic = True
    exp = dataclasses.replace(exp, data=dataclasses.replace(exp.data, root=str(root)))
    out = retrieval.train_and_evaluate(exp, run_dir, rcfg, train=train)
    record = {
        "name": name,
        "family": "retrieval",
        "variant": f"retrieval_{grid}x{grid}",
        "trained": bool(train),
        "train_seconds": out["train_seconds"],
        "steps": out["steps"],
        "run_dir": str(run_dir),
        "summaries": out["summaries"],
        "command": ["python", "-c", f"experiments.ablations.run_retrieval(grid={grid}, ...)"],
        "config": key,
        "synthetic": synthetic,
        "reused": False,
    }
    (run_dir / DONE_FILE).write_text(json.dumps(record, indent=1, sort_keys=True))
    return record


def run_family(
    family: str,
    out_root: str | Path,
    *,
    scale: str = "cpu",
    variants=None,
    overrides=(),
    data_root: str | None = None,
    cache_dir: str | None = None,
    reuse: bool = True,
    train: bool = True,
) -> list[dict]:
    """:func:`run_variant` for every variant of ``family`` (or the given subset), in order."""
    check(scale, family)
    names = list(FAMILIES[family]) if variants is None else list(variants)
    for v in names:
        check(scale, family, v)
    return [
        run_variant(
            scale,
            family,
            v,
            out_root,
            overrides=overrides,
            data_root=data_root,
            cache_dir=cache_dir,
            reuse=reuse,
            train=train,
        )
        for v in names
    ]


def run_seeds(
    family: str,
    out_root: str | Path,
    seeds=(0, 1),
    *,
    scale: str = "cpu",
    variants=None,
    overrides=(),
    **kw,
) -> list[dict]:
    """:func:`run_family` once per training seed (``train.seed=<s>`` after ``overrides``); each
    record gains its ``seed``. Finished runs are reused as in :func:`run_variant`."""
    seeds = [int(s) for s in seeds]
    if not seeds or len(set(seeds)) != len(seeds) or min(seeds) < 0:
        raise ValueError(f"seeds must be distinct integers >= 0, got {seeds}")
    out = []
    for seed in seeds:
        recs = run_family(family, out_root, scale=scale, variants=variants,
                          overrides=[*overrides, f"train.seed={seed}"], **kw)
        out += [{**r, "seed": seed} for r in recs]
    return out


def record_splits(records: list[dict]) -> list[str]:
    """The splits every record was evaluated on, in the first record's order (the runs'
    ``eval.splits``: a run evaluated on test1 only has no Test2 row)."""
    if not records:
        raise ValueError("no records")
    names = [s for s in records[0]["summaries"] if all(s in r["summaries"] for r in records)]
    if not names:
        raise ValueError("the records share no evaluated split")
    return names


def seed_tables(records: list[dict], splits=None) -> str:
    """The markdown tables (one per split; default :func:`record_splits`) of
    :func:`hiacc_jax.eval.ablation_tables.seed_rows`, each headed with its split, the seeds and
    the training steps."""
    from hiacc_jax.eval import ablation_tables as tables

    splits = record_splits(records) if splits is None else splits

    seeds = sorted({r["seed"] for r in records})
    steps = sorted({r.get("steps", 0) for r in records})
    if len(steps) != 1:
        raise ValueError(f"the records were trained for different numbers of steps: {steps}")
    parts = []
    for split in splits:
        rows = tables.seed_rows(records, split)
        parts.append(f"**{split}** (mean ± sample standard deviation over seeds {seeds}; "
                     f"{steps[0]} training steps each)\n\n" + tables.format_rows(rows))
    return "\n\n".join(parts)


def provenance(records: list[dict], argv: list[str] | None, wall_s: float) -> str:
    """The line under the tables: the command as typed (``sys.argv`` when ``argv`` is None), the
    runs, this call's wall time and the training time of every run (measured when it trained,
    reused runs included: a table assembled from finished runs still says what they cost)."""
    import shlex
    import sys

    args = sys.argv[1:] if argv is None else list(argv)
    cmd = " ".join(["python -m experiments.ablations", *map(shlex.quote, args)])
    train_s = [float(r.get("train_seconds", 0.0)) for r in records]
    reused = sum(bool(r.get("reused")) for r in records)
    return (
        f"Command: `{cmd}`; {len(records)} runs ({reused} reused from earlier calls), this call "
        f"{wall_s:.0f} s; training {sum(train_s):.0f} s over the runs "
        f"({min(train_s):.0f}–{max(train_s):.0f} s each)."
    )


#: The README block :func:`main` rewrites (``--readme``): between these two lines.
TABLE_BEGIN = "<!-- beyond-table:begin (written by python -m experiments.ablations) -->"
TABLE_END = "<!-- beyond-table:end -->"


def replace_block(text: str, block: str, begin: str = TABLE_BEGIN, end: str = TABLE_END) -> str:
    """``text`` with what lies between the ``begin`` and ``end`` lines replaced by ``block``."""
    if text.count(begin) != 1 or text.count(end) != 1 or text.index(begin) > text.index(end):
        raise ValueError(f"expected one {begin!r} line followed by one {end!r} line")
    head, rest = text.split(begin, 1)
    _, tail = rest.split(end, 1)
    return f"{head}{begin}\n{block}\n{end}{tail}"


def main(argv: list[str] | None = None) -> None:
    """``python -m experiments.ablations --family beyond --seeds 0 1 [--readme README.md]``:
    train and evaluate every variant of a family for every seed (finished runs reused), print
    the mean ± spread tables for test1 and test2, and write them to ``--table`` and/or into the
    README's block between :data:`TABLE_BEGIN` and :data:`TABLE_END`."""
    import argparse
    import time

    from experiments.variants import FAMILIES as _families

    p = argparse.ArgumentParser(prog="python -m experiments.ablations", description=main.__doc__)
    p.add_argument("--family", default="beyond", choices=sorted(_families))
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    p.add_argument("--scale", default="cpu", choices=["cpu", "paper"])
    p.add_argument("--variants", nargs="+", default=None)
    p.add_argument("--out-root", default="runs/ablations")
    p.add_argument("--data-root", default=None)
    p.add_argument("--cache-dir", default=None)
    p.add_argument("--untrained", action="store_true",
                   help="evaluate the untrained initialisations only (a smoke run, not a result)")
    p.add_argument("--table", default=None, help="write the markdown tables to this file")
    p.add_argument("--readme", default=None, help="rewrite the README's beyond-table block")
    p.add_argument("overrides", nargs="*",
                   help="key=value overrides for every variant (before the options, or after --)")
    args = p.parse_args(argv)
    t0 = time.perf_counter()
    records = run_seeds(
        args.family, args.out_root, args.seeds, scale=args.scale, variants=args.variants,
        overrides=args.overrides, data_root=args.data_root, cache_dir=args.cache_dir,
        train=not args.untrained,
    )
    text = seed_tables(records)
    wall = time.perf_counter() - t0
    block = f"{text}\n\n{provenance(records, argv, wall)}" + (
        " UNTRAINED models: a smoke run, not a result." if args.untrained else ""
    )
    print(block)
    if args.table:
        Path(args.table).write_text(block + "\n")
    if args.readme:
        path = Path(args.readme)
        path.write_text(replace_block(path.read_text(), block))


__all__ = [
    "DONE_FILE",
    "IMPLEMENTATION_ONLY",
    "TABLE_BEGIN",
    "TABLE_END",
    "find_record",
    "load_family",
    "main",
    "provenance",
    "replace_block",
    "run_family",
    "run_retrieval",
    "run_seeds",
    "run_variant",
    "record_splits",
    "seed_tables",
    "variant_run_dir",
]


if __name__ == "__main__":
    main()
