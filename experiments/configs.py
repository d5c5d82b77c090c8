"""Named experiment configurations for ``python -m experiments.kitti`` and ``key=value`` overrides.

``paper``      The paper's recipe (Adam 1e-4, batch 3, 2 epochs, full resolution: satellite 512²,
               ground 256×1024, VGG16 U-Nets, 5 rounds × 3 levels of LM) with the default model,
               i.e. the authors' geometric and network quirks fixed (``ModelConfig()``).
               Expected: hours per epoch on a GPU; not a CPU job.
``reference``  The authors' code exactly (``ModelConfig.reference()``, the reference data
               pipeline, lr ``1e-4·(1 − epoch/100)`` with a fresh Adam every epoch); use it to
               evaluate their released checkpoints:
               ``python -m experiments.kitti eval --config reference --weights model.pth
               --data-root KITTI``.
``cpu``        CPU scale: compact U-Nets (widths / 8), satellite 256², ground 128×512, 3 LM rounds,
               batch 4, a fixed ``CPU_DEMO_STEPS`` training steps (about 10 minutes on 2 idle
               cores) under a cosine learning-rate decay, validated every 4 epochs; with no
               ``--data-root`` it trains on the synthetic world (300 frames, generated once).
               Command: ``python -m experiments.kitti`` (the no-argument default).
``<scale>-<family>-<variant>``  every ablation variant of :mod:`experiments.variants` (scale
               ``cpu`` or ``paper``), built by :func:`ablation_config`.

Overrides are dotted paths into :class:`ExperimentConfig`, values parsed as JSON when they parse
(``train.epochs=3``, ``model.lm.n_iters=2``, ``data.grd_hw=[64,256]``, ``train.remat=true``) and as
strings otherwise (``data.preset=reference``).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import shutil
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from experiments import variants
from hiacc_jax.config import (
    DataConfig,
    LMConfig,
    ModelConfig,
    TrainConfig,
    UNetConfig,
    from_dict,
    to_dict,
)


@dataclass(frozen=True)
class SyntheticConfig:
    """The synthetic world generated when no ``--data-root`` is given (cached by these values).

    frames: total over train/test1/test2 (70/15/15 %); frames_per_drive: drive length;
    seed: world seed; town_side_m: built square side; workers: rendering processes.
    street_poles, tree_jitter: longitudinal cues of :class:`~hiacc_jax.data.synthetic.town.
    TownConfig` (lamp and sign poles at irregular gaps; street trees at jittered, not periodic,
    spacing); off in the default world, on in :meth:`large`.
    Ground views are rendered at the real calibration's 1224×370 (the reader checks the image
    against ``S_rect_02``) and resized by the reader to ``data.grd_hw``.
    """

    frames: int = 300
    seed: int = 0
    frames_per_drive: int = 20
    town_side_m: float = 400.0
    town_margin_m: float = 60.0
    road_spacing_m: tuple[float, float] = (55.0, 110.0)
    workers: int = 2
    street_poles: bool = False
    tree_jitter: float = 0.0

    @classmethod
    def large(cls) -> SyntheticConfig:
        """The larger benchmark world (issue "Beyond the paper"): 1400 frames in drives of 20,
        i.e. test1 and test2 210 frames over 11 drives each (train 980 over 49), a 600 m town,
        with poles and jittered street trees. Selected by the overrides
        :data:`experiments.variants.LARGE_WORLD` (the ``beyond`` family uses it)."""
        return cls(frames=1400, frames_per_drive=20, town_side_m=600.0, street_poles=True,
                   tree_jitter=0.35)

    def split_frames(self) -> dict[str, list[int]]:
        """``{split: [frames of each drive]}`` that :func:`hiacc_jax.data.synthetic.write_dataset`
        writes for this world (its 70/15/15 rounding, drives of ``frames_per_drive``; tested
        against a written world)."""
        n2 = max(int(round(self.frames * 0.15)), 1)
        n1 = max(int(round(self.frames * 0.15)), 1)
        n0 = self.frames - n1 - n2
        k = self.frames_per_drive
        return {
            split: [min(k, n - i) for i in range(0, n, k)]
            for split, n in (("train", n0), ("test1", n1), ("test2", n2))
        }


@dataclass(frozen=True)
class EvalConfig:
    """Evaluation: splits (``<root>/<split>_files.txt``), batch, figure samples per split,
    whether ``train`` also evaluates the untrained model as a baseline, and which checkpoint of a
    run is evaluated (``train`` afterwards, ``eval --run-dir``): ``"best"`` (lowest validation
    loss, ``<run>/best``) or ``"latest"`` (the run's last checkpoint; the ``cpu`` demo, whose
    cosine schedule ends at a small learning rate and whose 40 validation frames could not tell
    its checkpoints apart: README, Quick start)."""

    splits: tuple[str, ...] = ("test1", "test2")
    batch_size: int = 4
    figure_samples: int = 3
    untrained_baseline: bool = False
    checkpoint: str = "best"

    def __post_init__(self):
        if self.checkpoint not in EVAL_CHECKPOINTS:
            raise ValueError(
                f"eval.checkpoint must be one of {EVAL_CHECKPOINTS}, got {self.checkpoint!r}"
            )


EVAL_CHECKPOINTS = ("best", "latest")


INFER_SEARCH = ("none", "dense")
INFER_REFINEMENT = ("schedule", "converged")


@dataclass(frozen=True)
class InferConfig:
    """How ``eval`` localizes: the fields of :class:`hiacc_jax.inference.InferenceOptions`, flat
    (``infer.search=dense infer.top_k=4 ...``; :func:`experiments.cli.inference_options`).

    The default is the paper's method as trained (``refinement="schedule"``, no early stop: the
    training forward itself, bit for bit); any other setting runs the inference core
    (:mod:`hiacc_jax.inference.core`). ``compare_search`` (``--compare-search``) evaluates both
    ``search="none"`` and ``search="dense"`` with the other settings and prints both tables.

    search: ``"none"`` | ``"dense"``; refinement: ``"schedule"`` | ``"converged"`` (search
    ``"none"``); early_stop: the schedule's early exit; tolerance_m, tolerance_deg: convergence
    tolerances; max_steps: iterations per level of the until-converged refinement;
    candidate_max_steps: per candidate (dense); top_k, heading_step_deg, subpixel, search_level:
    the dense search (:class:`hiacc_jax.search.SearchConfig`).
    """

    search: str = "none"
    refinement: str = "schedule"
    early_stop: bool = False
    tolerance_m: float = 0.02
    tolerance_deg: float = 0.01
    max_steps: int = 20
    candidate_max_steps: int = 6
    top_k: int = 3
    heading_step_deg: float = 1.0
    subpixel: int = 1
    search_level: int = 0
    compare_search: bool = False

    def __post_init__(self):
        if self.search not in INFER_SEARCH:
            raise ValueError(f"infer.search must be one of {INFER_SEARCH}, got {self.search!r}")
        if self.refinement not in INFER_REFINEMENT:
            raise ValueError(
                f"infer.refinement must be one of {INFER_REFINEMENT}, got {self.refinement!r}"
            )

    @property
    def training_forward(self) -> bool:
        """Whether this is the paper's forward exactly (evaluated with the training forward)."""
        return self.search == "none" and self.refinement == "schedule" and not self.early_stop


@dataclass(frozen=True)
class ExperimentConfig:
    name: str
    model: ModelConfig = ModelConfig()
    data: DataConfig = DataConfig()
    train: TrainConfig = TrainConfig()
    eval: EvalConfig = EvalConfig()
    infer: InferConfig = InferConfig()
    synthetic: SyntheticConfig = SyntheticConfig()
    description: str = ""


def paper() -> ExperimentConfig:
    return ExperimentConfig(
        name="paper",
        model=ModelConfig(),
        data=DataConfig(sat_side_px=512, grd_hw=(256, 1024), preset="default"),
        train=TrainConfig(
            batch_size=3,
            epochs=2,
            learning_rate=1e-4,
            checkpoint_every_steps=1000,
            eval_batch_size=3,
        ),
        eval=EvalConfig(batch_size=3),
        description="paper recipe, default (fixed) model, full resolution",
    )


def reference() -> ExperimentConfig:
    return ExperimentConfig(
        name="reference",
        model=ModelConfig.reference(),
        data=DataConfig(sat_side_px=512, grd_hw=(256, 1024), preset="reference"),
        train=TrainConfig(
            batch_size=3,
            epochs=2,
            learning_rate=1e-4,
            lr_schedule="reference",
            reset_optimizer_each_epoch=True,
            checkpoint_every_steps=1000,
            eval_batch_size=3,
        ),
        eval=EvalConfig(batch_size=3),
        description="the authors' code exactly (model, data pipeline, lr schedule)",
    )


#: The CPU demo's training length: a fixed number of steps (so its result does not depend on the
#: machine's speed or load), chosen to take about 10 minutes on 2 idle cores.
CPU_DEMO_STEPS = 900


def cpu() -> ExperimentConfig:
    return ExperimentConfig(
        name="cpu",
        model=ModelConfig(unet=UNetConfig.compact(8), lm=LMConfig(n_iters=3)),
        data=DataConfig(sat_side_px=256, grd_hw=(128, 512), preset="default", num_workers=2),
        train=TrainConfig(
            batch_size=4,
            epochs=100,
            learning_rate=1e-3,
            lr_schedule="cosine",
            checkpoint_every_steps=100,
            max_steps=CPU_DEMO_STEPS,
            eval_batch_size=4,
            log_every_steps=5,
            val_fraction=0.1,
            val_every_epochs=4,
        ),
        eval=EvalConfig(batch_size=4, untrained_baseline=True, checkpoint="latest"),
        description="CPU scale: compact U-Nets, satellite 256², ground 128x512, 3 LM rounds, "
        f"{CPU_DEMO_STEPS} training steps (cosine decay)",
    )


BASE_CONFIGS = {"paper": paper, "reference": reference, "cpu": cpu}


def get_config(name: str) -> ExperimentConfig:
    if name not in CONFIGS:
        raise ValueError(f"unknown config {name!r}; choose one of {sorted(CONFIGS)}")
    return CONFIGS[name]()


def ablation_config(scale: str, family: str, variant: str, overrides=()) -> ExperimentConfig:
    """The config of one ablation variant (:mod:`experiments.variants`), plus ``overrides``: the
    ``scale`` base config with the variant's overrides, named ``<scale>-<family>-<variant>``."""
    variants.check(scale, family, variant)
    base = BASE_CONFIGS[scale]()
    exp = apply_overrides(base, variants.variant_overrides(scale, family, variant))
    exp = dataclasses.replace(
        exp,
        name=variants.config_name(scale, family, variant),
        description=variants.description(
            base.description, scale, family, variant, exp.train.max_steps
        ),
    )
    return apply_overrides(exp, list(overrides))


def ablation_configs() -> dict:
    """``{name: builder}`` of every ablation variant (all are in :data:`CONFIGS`)."""
    out = {}
    for scale in variants.SCALES:
        for family, members in variants.FAMILIES.items():
            for variant in members:
                out[variants.config_name(scale, family, variant)] = (
                    lambda s=scale, f=family, v=variant: ablation_config(s, f, v)
                )
    return out


def tracking_config(width: str, overrides=()) -> ExperimentConfig:
    """A closed-loop tracking model's config (:data:`experiments.variants.TRACKING_MODELS`):
    its ``cpu`` search-region variant with the model's overrides, named ``cpu-track-<width>``,
    plus ``overrides``."""
    if width not in variants.TRACKING_MODELS:
        raise ValueError(
            f"unknown tracking model {width!r}; choose one of {sorted(variants.TRACKING_MODELS)}"
        )
    family, variant, extra = variants.TRACKING_MODELS[width]
    exp = ablation_config("cpu", family, variant, extra)
    lm = exp.model.lm
    exp = dataclasses.replace(
        exp,
        name=variants.tracking_config_name(width),
        description=f"{exp.description}; closed-loop tracking model for lon ±"
        f"{lm.shift_range_lon_m:g} m, lat ±{lm.shift_range_lat_m:g} m, heading "
        f"±{lm.rotation_range_deg:g}° ({' '.join(extra)})",
    )
    return apply_overrides(exp, list(overrides))


def tracking_configs() -> dict:
    """``{name: builder}`` of every closed-loop tracking model (all are in :data:`CONFIGS`)."""
    return {
        variants.tracking_config_name(w): (lambda w=w: tracking_config(w))
        for w in variants.TRACKING_MODELS
    }


# ----------------------------------------------------------------------------------------------
# Overrides


def _parse_value(text: str) -> Any:
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def _coerce(current: Any, value: Any, where: str) -> Any:
    if isinstance(current, bool):
        if not isinstance(value, bool):
            raise ValueError(f"{where}: expected true/false, got {value!r}")
        return value
    if isinstance(current, float):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ValueError(f"{where}: expected a number, got {value!r}")
        return float(value)
    if isinstance(current, int):
        if isinstance(value, bool) or not isinstance(value, int):
            raise ValueError(f"{where}: expected an integer, got {value!r}")
        return value
    if isinstance(current, tuple):
        if not isinstance(value, (list, tuple)):
            raise ValueError(f"{where}: expected a list, got {value!r}")

        def tup(v):
            return tuple(tup(x) for x in v) if isinstance(v, (list, tuple)) else v

        return tup(value)
    if isinstance(current, str):
        return value if isinstance(value, str) else json.dumps(value)
    return value


def _replace_path(obj: Any, path: list[str], value: Any, full: str) -> Any:
    if not dataclasses.is_dataclass(obj):
        raise ValueError(f"override {full!r}: {'.'.join(path)} does not name a config field")
    names = [f.name for f in dataclasses.fields(obj)]
    head = path[0]
    if head not in names:
        raise ValueError(
            f"override {full!r}: {type(obj).__name__} has no field {head!r} "
            f"(fields: {', '.join(names)})"
        )
    current = getattr(obj, head)
    if len(path) == 1:
        if dataclasses.is_dataclass(current):
            raise ValueError(f"override {full!r}: {head!r} is a section; set one of its fields")
        new = _coerce(current, value, full)
    else:
        new = _replace_path(current, path[1:], value, full)
    return dataclasses.replace(obj, **{head: new})


def apply_overrides(exp: ExperimentConfig, overrides: list[str]) -> ExperimentConfig:
    """``exp`` with every ``a.b.c=value`` of ``overrides`` applied (left to right).

    Errors name the bad override: a missing ``=``, an unknown field (listing the valid ones), a
    value of the wrong type, or a value the config's own validation rejects.
    """
    for text in overrides:
        if "=" not in text:
            raise ValueError(f"override {text!r} is not key=value")
        key, raw = text.split("=", 1)
        path = [p for p in key.strip().split(".") if p]
        if not path:
            raise ValueError(f"override {text!r} has an empty key")
        try:
            exp = _replace_path(exp, path, _parse_value(raw), text)
        except (TypeError, ValueError) as e:
            if str(e).startswith("override"):
                raise
            raise ValueError(f"override {text!r}: {e}") from e
    return exp


def describe(exp: ExperimentConfig) -> dict:
    return to_dict(exp)


def experiment_from_record(record: dict) -> ExperimentConfig:
    """The :class:`ExperimentConfig` of a training run's ``config.json`` (see
    :mod:`hiacc_jax.train`): its ``model``, ``data``, ``train`` sections and, when recorded, its
    ``eval`` and ``infer`` sections (how the run is evaluated: a run of a dense-evaluated
    config is evaluated with dense search again), its synthetic world (``synthetic_world``) and
    its name (``experiment``). Sections it lacks keep the ``cpu`` config's values. Unknown keys in
    a section raise."""
    for key in ("model", "data", "train"):
        if not isinstance(record.get(key), dict):
            raise ValueError(f"run config lacks its {key!r} section")
    kw = dict(
        model=from_dict(ModelConfig, record["model"]),
        data=from_dict(DataConfig, record["data"]),
        train=from_dict(TrainConfig, record["train"]),
    )
    if isinstance(record.get("eval"), dict):
        kw["eval"] = from_dict(EvalConfig, record["eval"])
    if isinstance(record.get("infer"), dict):
        kw["infer"] = from_dict(InferConfig, record["infer"])
    if isinstance(record.get("synthetic_world"), dict):
        kw["synthetic"] = from_dict(SyntheticConfig, record["synthetic_world"])
    base = cpu()
    return dataclasses.replace(
        base, name=str(record.get("experiment", "run")), description="from a run's config", **kw
    )


# ----------------------------------------------------------------------------------------------
# The synthetic world, generated once


def default_cache_dir() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "hiacc_jax" / "synthetic"


def synthetic_key(spec: SyntheticConfig) -> str:
    """Folder name of a synthetic world: the values that change its content (not ``workers``)."""
    # Fields added after the default world was cached count only when they differ from their
    # default, so the worlds cached before them keep their folders.
    later = {"street_poles": False, "tree_jitter": 0.0}
    content = {
        k: v
        for k, v in dataclasses.asdict(spec).items()
        if k != "workers" and not (k in later and v == later[k])
    }
    digest = hashlib.sha1(json.dumps(content, sort_keys=True).encode()).hexdigest()[:10]
    return f"world-{spec.frames}f-seed{spec.seed}-{digest}"


def ensure_synthetic_dataset(
    spec: SyntheticConfig, cache_dir: str | os.PathLike | None = None, progress: bool = True
) -> tuple[Path, bool]:
    """The synthetic world's root for ``spec``, generated once; returns ``(root, generated_now)``.

    Generation writes into a temporary sibling folder and renames it when complete, so an
    interrupted generation is never mistaken for a finished one. Prints one line: ``synthetic
    world: cached at ROOT``, or ``... generating N frames into ROOT`` before and ``... generated
    at ROOT in S s`` after a generation (``progress``: the frames bar between them).
    """
    from hiacc_jax.data.synthetic import write_dataset
    from hiacc_jax.data.synthetic.town import TownConfig

    cache = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    root = cache / synthetic_key(spec)
    if (root / "synthetic_world.json").is_file():
        print(f"synthetic world: cached at {root}", flush=True)
        return root, False
    print(
        f"synthetic world: generating {spec.frames} frames into {root} (once; cached for later "
        "runs)",
        flush=True,
    )
    t0 = time.perf_counter()
    cache.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=root.name + ".partial-", dir=cache))
    try:
        write_dataset(
            tmp,
            frames=spec.frames,
            seed=spec.seed,
            frames_per_drive=spec.frames_per_drive,
            town=TownConfig(
                side_m=spec.town_side_m,
                margin_m=spec.town_margin_m,
                road_spacing_m=tuple(spec.road_spacing_m),
                street_poles=bool(spec.street_poles),
                tree_jitter=float(spec.tree_jitter),
            ),
            ground_scale=1.0,
            workers=spec.workers,
            progress=progress,
        )
        try:
            os.replace(tmp, root)
        except OSError:
            if not (root / "synthetic_world.json").is_file():  # not a concurrent twin
                raise
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    print(f"synthetic world: generated at {root} in {time.perf_counter() - t0:.0f} s", flush=True)
    return root, True


#: Every named config: the base ones, every ablation variant and the tracking models.
CONFIGS = {**BASE_CONFIGS, **ablation_configs(), **tracking_configs()}


__all__ = [
    "BASE_CONFIGS",
    "CONFIGS",
    "EvalConfig",
    "InferConfig",
    "ExperimentConfig",
    "SyntheticConfig",
    "ablation_config",
    "ablation_configs",
    "apply_overrides",
    "default_cache_dir",
    "describe",
    "ensure_synthetic_dataset",
    "experiment_from_record",
    "get_config",
    "synthetic_key",
    "tracking_config",
    "tracking_configs",
]
