"""Named configurations of the paper's ablations, and a runner the notebooks call.

Every variant is the ``cpu`` or the ``paper`` config (:mod:`experiments.configs`) with a few
``key=value`` overrides, named ``<scale>-<family>-<variant>``, e.g.

    python -m experiments.kitti train --config cpu-schedule-level_first
    python -m experiments.kitti train --config paper-optimizer-sgd --data-root KITTI

The families (paper table in brackets; the first variant of each is the method itself):

``schedule``     iteration_first (the method) / level_first ("C2F Global", supp. Table "abla")
``loss``         full / no_longitudinal ("Ours w/o Long": w_lon = 0, supp. Table "abla")
``orientation``  unknown (±10° heading noise, 3-DoF) / known (no heading noise, 2-DoF; Fig. 5)
``search``       40m / 20m / 10m (search region side; shift ranges ±20/±10/±5 m, supp. Table
                 "search_region")
``optimizer``    lm / sgd / adam / net (Table 4; spec §9, :mod:`hiacc_jax.ablations.optimizers`)
``projection``   s2gp_homography / s2gp_polar / g2sp_homography / g2sp_learned (Table 3; the
                 last is its learned "G2SP NN" row: the ground U-Net reshapes its maps into an
                 overhead grid, the pose moves it in-plane; :mod:`hiacc_jax.ablations.projections`.
                 It needs ground images W = 4H and satellite side 2H, as both scales have)

:func:`run_family` trains and evaluates every variant of a family through
:func:`experiments.kitti.run` (the same code path as the CLI) and returns the table rows; a
variant whose run directory already holds a finished evaluation of the identical resolved config
is read back instead of re-run (the method's row is shared by every family).
"""

from __future__ import annotations

import json
from pathlib import Path

#: family -> variant -> overrides on top of the scale's base config.
FAMILIES: dict[str, dict[str, tuple[str, ...]]] = {
    "schedule": {
        "iteration_first": (),
        "level_first": ("model.lm.schedule=level_first",),
    },
    "loss": {
        "full": (),
        "no_longitudinal": ("train.loss_form=no_longitudinal",),
    },
    "orientation": {
        "unknown": (),
        "known": ("model.lm.rotation_range_deg=0",),
    },
    "search": {
        "40m": (),
        "20m": ("model.lm.shift_range_lon_m=10", "model.lm.shift_range_lat_m=10"),
        "10m": ("model.lm.shift_range_lon_m=5", "model.lm.shift_range_lat_m=5"),
    },
    "optimizer": {
        "lm": (),
        "sgd": ("model.optimizer=sgd",),
        "adam": ("model.optimizer=adam",),
        "net": ("model.optimizer=net",),
    },
    "projection": {
        "s2gp_homography": (),
        "s2gp_polar": ("model.projection=s2gp_polar",),
        "g2sp_homography": ("model.projection=g2sp_homography",),
        "g2sp_learned": ("model.projection=g2sp_learned",),
    },
}

SCALES = ("cpu", "paper")

#: Training length of every ``cpu``-scale variant: a fixed number of steps, not the ``cpu``
#: config's 12-minute budget. Variants differ in step cost (on 2 CPU cores: the method ~1.0 s per
#: step, G2SP-H ~1.8 s, the learned "Net" optimizer ~3.1 s), so a time budget would give them
#: different amounts of training and make their rows depend on the machine's load; a fixed count
#: gives each the same number of updates on the same batches (the ``paper`` scale is epoch-based
#: already). 500 steps is about 45% of what the plain ``cpu`` config reaches in 12 minutes here.
CPU_ABLATION_TRAINING: tuple[str, ...] = ("train.max_steps=500", "train.max_train_seconds=0")

#: Base overrides of each scale, applied before the family's.
SCALE_OVERRIDES: dict[str, tuple[str, ...]] = {"cpu": CPU_ABLATION_TRAINING, "paper": ()}

BASELINE = {family: next(iter(variants)) for family, variants in FAMILIES.items()}


def config_name(scale: str, family: str, variant: str) -> str:
    return f"{scale}-{family}-{variant}"


def _check(scale: str, family: str, variant: str | None = None) -> None:
    if scale not in SCALES:
        raise ValueError(f"unknown ablation scale {scale!r}; choose one of {SCALES}")
    if family not in FAMILIES:
        raise ValueError(f"unknown ablation family {family!r}; choose one of {sorted(FAMILIES)}")
    if variant is not None and variant not in FAMILIES[family]:
        raise ValueError(
            f"unknown variant {variant!r} of ablation family {family!r}; choose one of "
            f"{list(FAMILIES[family])}"
        )


def ablation_config(scale: str, family: str, variant: str, overrides=()):
    """The :class:`~experiments.configs.ExperimentConfig` of one variant (plus ``overrides``)."""
    import dataclasses

    from experiments import configs

    _check(scale, family, variant)
    base = configs.get_config(scale)
    exp = configs.apply_overrides(
        base, list(SCALE_OVERRIDES[scale]) + list(FAMILIES[family][variant])
    )
    length = (
        f", {exp.train.max_steps} training steps instead of the time budget"
        if SCALE_OVERRIDES[scale]
        else ""
    )
    exp = dataclasses.replace(
        exp,
        name=config_name(scale, family, variant),
        description=f"{base.description}; ablation {family}={variant}{length}",
    )
    return configs.apply_overrides(exp, list(overrides))


def named_configs() -> dict:
    """``{name: builder}`` of every ablation variant, for :data:`experiments.configs.CONFIGS`."""
    out = {}
    for scale in SCALES:
        for family, variants in FAMILIES.items():
            for variant in variants:
                out[config_name(scale, family, variant)] = lambda s=scale, f=family, v=variant: (
                    ablation_config(s, f, v)
                )
    return out


# ----------------------------------------------------------------------------------------------
# Running a family

DONE_FILE = "ablation_result.json"


def variant_run_dir(
    scale, family, variant, out_root, *, overrides=(), data_root=None, train=True
) -> tuple[Path, dict]:
    """``(run directory, resolved config key)`` of one variant under ``out_root``."""
    import hashlib

    from experiments import configs

    exp = ablation_config(scale, family, variant, overrides)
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
    from experiments import configs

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
    _check(scale, family)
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
    """Train and evaluate one variant via :func:`experiments.kitti.run` (``train=False``:
    evaluate the untrained, seeded initialisation only: a smoke run, not a result).

    The run goes to ``<out_root>/<scale>-<digest of the resolved config>``; with
    ``reuse`` a finished run of the identical resolved config there is read back, and an
    interrupted one is resumed (``--resume``). The method's own variant of every family
    resolves to the same config, so it is trained once.

    Returns ``{"name", "family", "variant", "run_dir", "summaries": {"Test1": {...}, ...},
    "train_seconds", "reused"}``.
    """
    from experiments import kitti as cli

    run_dir, resolved_key = variant_run_dir(
        scale, family, variant, out_root, overrides=overrides, data_root=data_root, train=train
    )
    name = config_name(scale, family, variant)
    done = run_dir / DONE_FILE
    found = find_record(out_root, resolved_key, scale) if reuse else None
    if found is not None:
        found.update(family=family, variant=variant, name=name, reused=True)
        return found
    if train:
        argv = ["train", "--config", name, "--run-dir", str(run_dir)]
        if (run_dir / "config.json").is_file():
            argv.append("--resume")  # an interrupted run of this very config: continue it
    else:
        argv = ["eval", "--config", name, "--untrained", "--out", str(run_dir)]
    argv += ["--quiet"]
    if data_root:
        argv += ["--data-root", str(data_root)]
    if cache_dir:
        argv += ["--cache-dir", str(cache_dir)]
    argv += list(overrides) + ["eval.untrained_baseline=false"]
    result = cli.run(argv)
    suffix = " trained" if train else " model"
    summaries = {
        key[: -len(suffix)]: value
        for key, value in result["summaries"].items()
        if key.endswith(suffix)
    }
    if not summaries:
        raise RuntimeError(
            f"{name}: experiments.kitti.run returned no rows ({list(result['summaries'])})"
        )
    record = {
        "name": name,
        "trained": bool(train),
        "train_seconds": _train_seconds(result),
        "family": family,
        "variant": variant,
        "run_dir": str(run_dir),
        "summaries": summaries,
        "command": ["python", "-m", "experiments.kitti", *argv],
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
    """The fine-grained retrieval baseline (:mod:`hiacc_jax.ablations.retrieval`) on the
    method's config of ``scale`` (same U-Nets, data, batch, learning rate, seed, training
    length), ``grid × grid`` candidates; a record like :func:`run_variant`'s with the variant
    ``retrieval_<g>x<g>``. Finished runs are reused by resolved config."""
    import dataclasses

    from experiments import configs
    from hiacc_jax.ablations import retrieval

    rcfg = retrieval.RetrievalConfig(grid=grid)
    family, method = "optimizer", BASELINE["optimizer"]
    exp = ablation_config(scale, family, method, overrides)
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


def _train_seconds(result: dict) -> float:
    """Training time recorded by :func:`experiments.kitti.run` in ``<out>/results.json``."""
    path = Path(result["out_dir"]) / "results.json"
    if result.get("run_dir") is None or not path.is_file():
        return 0.0
    return float(json.loads(path.read_text())["config"].get("train_seconds", 0.0))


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
    _check(scale, family)
    names = list(FAMILIES[family]) if variants is None else list(variants)
    for v in names:
        _check(scale, family, v)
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


__all__ = [
    "BASELINE",
    "CPU_ABLATION_TRAINING",
    "FAMILIES",
    "SCALE_OVERRIDES",
    "SCALES",
    "ablation_config",
    "config_name",
    "find_record",
    "load_family",
    "named_configs",
    "run_family",
    "run_retrieval",
    "run_variant",
    "variant_run_dir",
]
