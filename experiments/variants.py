"""The paper's ablations as data: families, their variants and the ``key=value`` overrides each
variant applies on top of a scale's base config (``cpu`` or ``paper`` of
:mod:`experiments.configs`, which builds the named configs ``<scale>-<family>-<variant>`` from
this table). Nothing here imports the rest of ``experiments``.

The families (paper table in brackets; the first variant of each is the method itself):

``schedule``     iteration_first (the method) / level_first ("C2F Global", supp. Table "abla")
``loss``         full / no_longitudinal ("Ours w/o Long": w_lon = 0, supp. Table "abla")
``orientation``  unknown (±10° heading noise, 3-DoF) / known (no heading noise, 2-DoF; Fig. 5)
``search``       40m / 20m / 10m (search region side; shift ranges ±20/±10/±5 m, supp. Table
                 "search_region")
``optimizer``    lm / sgd / adam / net (Table 4; spec §9, :mod:`hiacc_jax.solvers.first_order`)
``projection``   s2gp_homography / s2gp_polar / g2sp_homography / g2sp_learned (Table 3; the
                 last is its learned "G2SP NN" row: the ground U-Net reshapes its maps into an
                 overhead grid, the pose moves it in-plane; :mod:`hiacc_jax.solvers.projections`.
                 It needs ground images W = 4H and satellite side 2H, as both scales have)
``beyond``       beyond the paper (no paper table): paper (the method, trained with its loss and
                 evaluated both plain and with dense search + refinement) / dense (the dense
                 cross-entropy over the dense search's cost volume added to the loss,
                 :class:`hiacc_jax.losses.DenseLoss`) / fullimage (every row of the ground view
                 in the residual, the learned confidence weighting the pixels) /
                 dense_fullimage (both) / dense_refine (the dense loss, and the iterate loss
                 with the LM started near the truth, ±5 m / ±5°, :data:`NEAR_START`, where a
                 dense search leaves the refinement at inference; the coarse-global then
                 fine-local training of CCVPE and HC-Net) / dense_refine_overlap (that, with
                 the cost normalised over the part of the view inside the map,
                 ``model.lm.overlap_norm``: the paper's cost favours poses that keep more of the
                 view inside the map, i.e. behind the prior). Every variant trains and is
                 evaluated on the larger world :data:`LARGE_WORLD` and the beyond variants are
                 evaluated with dense search + refinement (``infer.search=dense``)
"""

from __future__ import annotations

#: The larger synthetic benchmark world (:meth:`experiments.configs.SyntheticConfig.large`):
#: test1 and test2 210 frames over 11 drives each, with irregular longitudinal cues.
LARGE_WORLD: tuple[str, ...] = (
    "synthetic.frames=1400",
    "synthetic.frames_per_drive=20",
    "synthetic.town_side_m=600",
    "synthetic.street_poles=true",
    "synthetic.tree_jitter=0.35",
)
#: The beyond variants' evaluation: dense search over the whole region, then refinement, of the
#: run's last checkpoint. Not the validation-best one: validation runs the paper's forward from
#: the tile centre, which these variants are not evaluated with (measured: cpu-beyond-dense_refine
#: seed 0, validation loss 146.7 / 147.4 / 147.0 at steps 220 / 440 / 500, so "best" was step
#: 220; evaluated with dense search, Test1 lateral within 1 m 64.8 % there against 89.0 % at step
#: 500).
DENSE_EVAL: tuple[str, ...] = ("infer.search=dense", "eval.checkpoint=latest")
#: The dense term's weight: 10, so that its gradient is about as large as the iterate loss's
#: (measured on a cpu-beyond-dense checkpoint trained with weight 1, three training batches of
#: the large world: parameter-gradient norms 132-164 for the iterate loss, 11-21 for the dense
#: cross-entropy; at weight 1 it was a ~10 % perturbation of the paper's gradient).
DENSE_LOSS: tuple[str, ...] = ("train.dense_loss_weight=10.0",)
FULL_IMAGE: tuple[str, ...] = ("model.lm.residual_row_start=0", "model.lm.use_confidence=true")
#: The LM's iterates trained from near the truth (``TrainConfig.lm_start_radius_*``): ±5 m along
#: and across, ±5° in heading, about where the dense search leaves the refinement (the dense
#: variant's dense argmin: Test1 lateral within 3 m 77 %, longitudinal within 5 m 59 %, heading
#: within 5° 53 %; README, "Beyond the paper").
NEAR_START: tuple[str, ...] = ("train.lm_start_radius_m=5.0", "train.lm_start_radius_deg=5.0")
#: The cost over the overlap of the view and the map (``LMConfig.overlap_norm``). Measured on
#: dense_refine seed 0 (Test1, dense search + refinement): 38 % of the frames end more than 5 m
#: off along the road, nearly all of them behind the truth (at −8 to −20 m), and at 82 % of
#: them more of the view lies inside the map than at the truth.
OVERLAP: tuple[str, ...] = ("model.lm.overlap_norm=true",)

#: The closed-loop tracker's training world (``python -m experiments.sequence --closed-loop``):
#: the larger world in the default style (no street poles, no jittered trees), the style of the
#: long test drives (``python -m hiacc_jax.data.synthetic --long-test-drives``).
TRACKING_WORLD: tuple[str, ...] = ("synthetic.frames=1400", "synthetic.town_side_m=600")
#: The tracker's cascade of models below the ±20 m first model (README, "Closed-loop tracking"):
#: region width -> (the ``cpu`` search-region variant it starts from, overrides on top). ``20m``
#: (±10 m, ±10°) is that variant on the tracking world; ``10m`` (±5 m, ±10°) adds the dense loss,
#: the cost over the overlap, the LM started within ±2.5 m / ±5° of the truth and the dense
#: search's evaluation (how ``--mid-dense`` runs it); ``5m`` (±2.5 m, ±5°) the dense loss and
#: the overlap's cost (the tracking model runs the LM from the prediction). Config names
#: ``cpu-track-<width>``; a seed is ``train.seed=S``.
TRACKING_MODELS: dict[str, tuple[str, str, tuple[str, ...]]] = {
    "20m": ("search", "20m", TRACKING_WORLD),
    "10m": (
        "search",
        "10m",
        (
            *TRACKING_WORLD,
            *DENSE_LOSS,
            *OVERLAP,
            "train.lm_start_radius_m=2.5",
            "train.lm_start_radius_deg=5.0",
            *DENSE_EVAL,
        ),
    ),
    "5m": (
        "search",
        "10m",
        (
            *TRACKING_WORLD,
            "model.lm.shift_range_lon_m=2.5",
            "model.lm.shift_range_lat_m=2.5",
            "model.lm.rotation_range_deg=5",
            *DENSE_LOSS,
            *OVERLAP,
        ),
    ),
}


def tracking_config_name(width: str) -> str:
    return f"cpu-track-{width}"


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
    "beyond": {
        "paper": (*LARGE_WORLD, "infer.compare_search=true"),
        "dense": (*LARGE_WORLD, *DENSE_EVAL, *DENSE_LOSS),
        "fullimage": (*LARGE_WORLD, *DENSE_EVAL, *FULL_IMAGE),
        "dense_fullimage": (*LARGE_WORLD, *DENSE_EVAL, *DENSE_LOSS, *FULL_IMAGE),
        "dense_refine": (*LARGE_WORLD, *DENSE_EVAL, *DENSE_LOSS, *NEAR_START),
        "dense_refine_overlap": (*LARGE_WORLD, *DENSE_EVAL, *DENSE_LOSS, *NEAR_START, *OVERLAP),
    },
}

SCALES = ("cpu", "paper")

#: Training length of every ``cpu``-scale variant: a fixed number of steps, not the ``cpu``
#: config's 12-minute budget. Variants differ in step cost (on 2 CPU cores: the method ~1.0 s per
#: step, G2SP-H ~1.8 s, the learned "Net" optimizer ~3.1 s), so a time budget would give them
#: different amounts of training and make their rows depend on the machine's load; a fixed count
#: gives each the same number of updates on the same batches (the ``paper`` scale is epoch-based
#: already). 500 steps is about 45% of what the plain ``cpu`` config reaches in 12 minutes here.
#: The schedule, validation cadence and evaluated checkpoint are pinned to those the ablation
#: tables were measured with (the ``cpu`` demo itself moved to a cosine decay, validation every 4
#: epochs and its latest checkpoint).
CPU_ABLATION_TRAINING: tuple[str, ...] = (
    "train.max_steps=500",
    "train.max_train_seconds=0",
    "train.lr_schedule=constant",
    "train.val_every_epochs=1",
    "train.epochs=40",
    "eval.checkpoint=best",
)

#: Base overrides of each scale, applied before the family's.
SCALE_OVERRIDES: dict[str, tuple[str, ...]] = {"cpu": CPU_ABLATION_TRAINING, "paper": ()}

#: The method's own variant of every family (its first).
BASELINE = {family: next(iter(variants)) for family, variants in FAMILIES.items()}


def config_name(scale: str, family: str, variant: str) -> str:
    return f"{scale}-{family}-{variant}"


def check(scale: str, family: str, variant: str | None = None) -> None:
    """A ValueError naming the valid choices unless ``scale``, ``family`` (and ``variant``)
    exist."""
    if scale not in SCALES:
        raise ValueError(f"unknown ablation scale {scale!r}; choose one of {SCALES}")
    if family not in FAMILIES:
        raise ValueError(f"unknown ablation family {family!r}; choose one of {sorted(FAMILIES)}")
    if variant is not None and variant not in FAMILIES[family]:
        raise ValueError(
            f"unknown variant {variant!r} of ablation family {family!r}; choose one of "
            f"{list(FAMILIES[family])}"
        )


def variant_overrides(scale: str, family: str, variant: str) -> list[str]:
    """The overrides of one variant on its scale's base config: the scale's, then the family's."""
    check(scale, family, variant)
    return list(SCALE_OVERRIDES[scale]) + list(FAMILIES[family][variant])


def description(base: str, scale: str, family: str, variant: str, max_steps: int) -> str:
    """The config description of one variant, from its base config's ``base`` description."""
    length = (
        f", {max_steps} training steps instead of the time budget" if SCALE_OVERRIDES[scale] else ""
    )
    return f"{base}; ablation {family}={variant}{length}"


__all__ = [
    "BASELINE",
    "CPU_ABLATION_TRAINING",
    "DENSE_EVAL",
    "DENSE_LOSS",
    "FULL_IMAGE",
    "LARGE_WORLD",
    "NEAR_START",
    "OVERLAP",
    "FAMILIES",
    "TRACKING_MODELS",
    "TRACKING_WORLD",
    "SCALES",
    "SCALE_OVERRIDES",
    "check",
    "config_name",
    "description",
    "tracking_config_name",
    "variant_overrides",
]
