"""Every static configuration (frozen, validated, hashable: usable as a ``jit`` static argument).

:class:`LMConfig` (the pose optimizer), :class:`UNetConfig` (one feature branch),
:class:`ModelConfig` (networks + optimizer), :class:`DataConfig` (what is fed), :class:`TrainConfig`
(the recipe); :func:`to_dict` / :func:`from_dict` are their one JSON (de)serialisation, used by run
directories, checkpoints and exported localizers alike.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
import typing
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from hiacc_jax import constants

SCHEDULES = ("iteration_first", "level_first")
DAMPINGS = ("fixed", "trainable", "marquardt")
RESETS = ("reference", "prior", "clip", "none")
INTRINSICS = ("per_sample", "reference")
JACOBIANS = ("fused", "jacfwd")
ORIGINS = ("center", "reference")
BORDERS = ("reference", "clean")
OPTIMIZERS = ("lm", "sgd", "adam", "net")
PROJECTIONS = ("s2gp_homography", "s2gp_polar", "g2sp_homography", "g2sp_learned")
LOSS_FORMS = ("reference", "sum", "no_longitudinal")
LR_SCHEDULES = ("constant", "reference", "cosine")
UNET_VARIANTS = ("reference", "default")
UNET_LAYOUTS = ("auto", "NHWC", "NCHW")
UNET_PRECISIONS = ("default", "high", "highest")
UNET_CONV_WEIGHT_GRADS = ("auto", "xla", "blocked")


def _parse_interval(spec: str):
    lo_c, body, hi_c = spec[0], spec[1:-1], spec[-1]
    if lo_c not in "[(" or hi_c not in "])":
        raise ValueError(f"bad interval {spec!r}")
    lo, hi = (float(x) for x in body.split(","))
    return lo, hi, lo_c == "[", hi_c == "]"


def _numeric_kind(hint) -> tuple[type | None, bool]:
    """``(float or int, optional)`` for a field annotated ``float``/``int`` or that ``| None``;
    ``(None, False)`` for any other annotation."""
    if hint in (float, int):
        return hint, False
    args = typing.get_args(hint)
    if len(args) == 2 and type(None) in args:
        (kind,) = (a for a in args if a is not type(None))
        if kind in (float, int):
            return kind, True
    return None, False


def check_numeric_fields(obj, ranges: Mapping[str, str] | None = None) -> None:
    """Reject non-finite and out-of-range numeric fields of the config dataclass ``obj``.

    Every field annotated ``float`` or ``int`` must be a finite real number (NaN/inf never pass:
    ``x <= 0`` alone misses NaN); one annotated ``float | None`` or ``int | None`` may also be
    None (then its range is not checked). ``ranges`` maps field names to intervals such as
    ``"(0, inf)"`` or ``"[0, 1)"``. A ValueError names the class, the field and the value."""
    cls = type(obj).__name__
    hints = typing.get_type_hints(type(obj))
    ranges = dict(ranges or {})
    for f in dataclasses.fields(obj):
        kind, optional = _numeric_kind(hints.get(f.name))
        if kind is None:
            continue
        v = getattr(obj, f.name)
        spec = ranges.pop(f.name, None)
        if optional and v is None:
            continue
        what = f"{'an integer' if kind is int else 'a number'}{' or None' if optional else ''}"
        if isinstance(v, bool) or not isinstance(v, numbers.Real):
            raise ValueError(f"{cls}.{f.name} must be {what}, got {v!r}")
        if not math.isfinite(float(v)):
            raise ValueError(f"{cls}.{f.name} must be finite, got {v!r}")
        if kind is int and float(v) != int(v):
            raise ValueError(f"{cls}.{f.name} must be {what}, got {v!r}")
        if spec is not None:
            lo, hi, lo_in, hi_in = _parse_interval(spec)
            ok = (v >= lo if lo_in else v > lo) and (v <= hi if hi_in else v < hi)
            if not ok:
                none = " or None" if optional else ""
                raise ValueError(f"{cls}.{f.name} must be in {spec}{none}, got {v!r}")
    if ranges:
        raise ValueError(f"{cls}: ranges given for unknown numeric fields {sorted(ranges)}")


@dataclass(frozen=True)
class LMConfig:
    """Choices of the coarse-to-fine Levenberg-Marquardt pose optimizer (paper §3.2; spec §7-§8).

    The default fixes the geometric bugs of the authors' code (spec §14); :meth:`reference`
    reproduces that code number for number. The named fixes (see :data:`DEFAULT_FIXES`):

    * ``intrinsics="per_sample"``: use each sample's ground-camera intrinsics instead of one
      hard-coded KITTI K (spec §14.1: 2 % focal and ~7 px ``cy`` off on the 2011_09_26 days).
    * ``cell_center_intrinsics=True``: scale K to each feature level keeping pixel centres
      consistent (``c' = (c + 0.5)·s − 0.5``), as pooling places them (spec §14.2).
    * ``satellite_origin="center"``: the prior camera position is the map's geometric centre
      ``(A − 1)/2``, about which the data pipeline rotates the tile; the reference uses ``A/2``,
      0.78 m / 0.39 m / 0.20 m off at levels 0/1/2 (spec §14.2).
    * ``border="clean"``: bilinear sampling interpolates on the last row/column instead of
      returning 0 there (spec §14.3).
    * ``reset="clip"``, ``reset_bound=1``, ``reset_heading=True``: a shift or heading that
      leaves the search region (``|ξ| > 1``) is clipped to its edge, deterministically, instead of
      a fresh random draw for shifts beyond ±2.5 and no bound on the heading (spec §14.4).

    Attributes:
      levels: feature levels used, coarse to fine (indices into the feature lists).
      n_iters: rounds; the schedule runs ``n_iters × len(levels)`` steps, no early exit.
      schedule: ``"iteration_first"`` (rounds outside, levels inside: 0,1,2,0,1,2,...; the paper's
        method) or ``"level_first"`` ("C2F Global": 0,0,0,0,0,1,...).
      damping: ``"fixed"`` (``H + λI``), ``"trainable"`` (``λ_k = 10^(−6 + 11·sigmoid(p_k))``, ``p``
        passed in), ``"marquardt"`` (``H + λ·diag(H)``).
      damping_value: λ for ``fixed`` and ``marquardt``.
      use_confidence: weight residuals by the (horizon-masked) ground confidence.
      residual_row_start: fraction of the ground feature rows dropped at the top; 0.5 keeps the
        bottom half (rows ``v ≥ H//2``) as the reference does.
      renormalize: re-normalise projected and ground features over the used rows (spec §7.1-2).
      overlap_norm: beyond the paper (default False: the paper's cost). The paper's residual
        keeps a ground pixel whose point falls outside the satellite map at the pose (its
        projected feature is 0, its residual the whole ground feature), so a pose that puts
        more of the view inside the map costs less whatever the map shows: with the camera's
        footprint reaching ahead, poses behind the prior are favoured (on the CPU-scale
        synthetic tiles the used ground pixels inside the map fall from 99 % at −20 m to 81 % at
        +20 m along the road). True: the ground features are re-normalised over the pixels
        inside the map at the pose, and the pixels outside leave the residual, i.e. the cost is
        ``2 − 2·cos`` over the overlap (``w ≡ 1``) at every pose (:func:`hiacc_jax.lm.
        normal_equations`, :func:`hiacc_jax.search.dense_cost`). Needs ``renormalize``.
      reset: what happens to a shift outside ``(−reset_bound, reset_bound)`` after a step:
        ``"reference"`` a U(−1, 1) draw (injectable), ``"prior"`` the initial value, ``"clip"``
        clipped to the bound (``|ŝ| > bound`` only), ``"none"`` left alone.
      reset_bound: in normalised units; the default 1 is the search region (the shift ranges),
        so a default estimate never leaves it; the reference's 2.5 (50 m) lets it.
      reset_heading: apply the rule to the heading too (``"clip"``: clipped to ±``reset_bound``;
        ``"prior"``/``"reference"``: the initial heading); the reference never bounds it.
      intrinsics: ``"per_sample"`` or ``"reference"`` (the hard-coded 256×1024 KITTI K).
      jacobian: how JᵀWJ and JᵀWe are formed; both give the same numbers up to float rounding.
        ``"fused"`` (default): 9 per-pixel channel sums from the sampler's value and spatial
        gradient (one gather of the four corners, one variadic reduction,
        :func:`hiacc_jax.lm.channel_sums`) and ``jax.jacfwd`` of the projection; J is never
        materialised. ``"jacfwd"``: ``jax.jacfwd`` of the whole projected feature map (the
        straightforward form; materialises the (P, C, 3) J; about 25x slower).
      shift_range_lon_m, shift_range_lat_m, rotation_range_deg: units of the normalised pose; a
        zero range fixes that degree of freedom (spec §7.10).
      estimate_heading: ``False`` fixes the heading (known orientation, 2-DoF).
      camera_height_m: camera height above the ground plane.
      remat_steps: ``jax.checkpoint`` every LM step: reverse mode keeps only each step's input
        pose and recomputes its projection and normal equations during the backward pass
        (memory for compute; the same numbers). For training at full resolution.
    """

    levels: tuple[int, ...] = (0, 1, 2)
    n_iters: int = 5
    schedule: str = "iteration_first"
    damping: str = "fixed"
    damping_value: float = 0.1
    use_confidence: bool = False
    residual_row_start: float = 0.5
    renormalize: bool = True
    overlap_norm: bool = False
    reset: str = "clip"
    reset_bound: float = 1.0
    reset_heading: bool = True
    border: str = "clean"
    satellite_origin: str = "center"
    intrinsics: str = "per_sample"
    cell_center_intrinsics: bool = True
    jacobian: str = "fused"
    shift_range_lon_m: float = constants.SHIFT_RANGE_LON_M
    shift_range_lat_m: float = constants.SHIFT_RANGE_LAT_M
    rotation_range_deg: float = constants.ROTATION_RANGE_DEG
    estimate_heading: bool = True
    camera_height_m: float = constants.CAMERA_HEIGHT_M
    remat_steps: bool = False

    def __post_init__(self):
        check_numeric_fields(
            self,
            {
                "n_iters": "[1, inf)",
                "damping_value": "[0, inf)",
                "residual_row_start": "[0, 1)",
                "reset_bound": "(0, inf)",
                "shift_range_lon_m": "[0, inf)",
                "shift_range_lat_m": "[0, inf)",
                "rotation_range_deg": "[0, 180]",
                "camera_height_m": "(0, inf)",
            },
        )
        for name, allowed in (
            ("schedule", SCHEDULES),
            ("damping", DAMPINGS),
            ("reset", RESETS),
            ("intrinsics", INTRINSICS),
            ("jacobian", JACOBIANS),
            ("satellite_origin", ORIGINS),
            ("border", BORDERS),
        ):
            value = getattr(self, name)
            if value not in allowed:
                raise ValueError(f"LMConfig.{name}={value!r} is not one of {allowed}")
        if not self.levels or len(set(self.levels)) != len(self.levels):
            raise ValueError(f"LMConfig.levels must be distinct and non-empty, got {self.levels}")
        if self.n_iters < 1:
            raise ValueError(f"LMConfig.n_iters must be >= 1, got {self.n_iters}")
        if not 0.0 <= self.residual_row_start < 1.0:
            raise ValueError(
                f"LMConfig.residual_row_start must be in [0, 1), got {self.residual_row_start}"
            )
        if self.damping_value < 0:
            raise ValueError(f"LMConfig.damping_value must be >= 0, got {self.damping_value}")
        if min(self.shift_range_lon_m, self.shift_range_lat_m, self.rotation_range_deg) < 0:
            raise ValueError("LMConfig shift/rotation ranges must be >= 0")
        if self.reset_bound <= 0:
            raise ValueError(f"LMConfig.reset_bound must be > 0, got {self.reset_bound}")
        if self.overlap_norm and not self.renormalize:
            raise ValueError("LMConfig.overlap_norm=True needs renormalize=True")
        object.__setattr__(self, "levels", tuple(int(level) for level in self.levels))

    @classmethod
    def reference(cls, **overrides) -> LMConfig:
        """The authors' code exactly: hard-coded K, plain K scaling, origin ``A/2``, the reference
        border rule, random reset, λ = 0.1, bottom-half crop (spec §5-§8)."""
        base = dict(
            intrinsics="reference",
            cell_center_intrinsics=False,
            satellite_origin="reference",
            border="reference",
            reset="reference",
            reset_bound=2.5,
            reset_heading=False,
        )
        base.update(overrides)
        return cls(**base)

    def replace(self, **changes) -> LMConfig:
        return dataclasses.replace(self, **changes)

    @property
    def n_steps(self) -> int:
        return self.n_iters * len(self.levels)

    @property
    def step_levels(self) -> tuple[int, ...]:
        """The feature level of every step, in order."""
        if self.schedule == "iteration_first":
            return tuple(level for _ in range(self.n_iters) for level in self.levels)
        return tuple(level for level in self.levels for _ in range(self.n_iters))

    @property
    def active_dofs(self) -> tuple[bool, bool, bool]:
        """Which of (longitudinal, lateral, heading) are optimised."""
        return (
            self.shift_range_lon_m > 0,
            self.shift_range_lat_m > 0,
            self.rotation_range_deg > 0 and self.estimate_heading,
        )


#: The fixes the default preset applies on top of the reference, by field.
DEFAULT_FIXES = {
    "intrinsics": "per-sample ground intrinsics instead of the hard-coded KITTI K (spec §14.1)",
    "cell_center_intrinsics": "pixel-centre-consistent K scaling to feature levels (spec §14.2)",
    "satellite_origin": "prior position at the map centre (A-1)/2, not A/2 (spec §14.2)",
    "border": "bilinear sampling valid on the last row/column (spec §14.3)",
    "reset": "shifts clipped at the search region instead of a random draw (spec §14.4)",
    "reset_bound": "the bound is the search region (±1), not ±2.5 (50 m)",
    "reset_heading": "the heading is bounded to the search region too",
}


@dataclass(frozen=True)
class UNetConfig:
    """Static configuration of one U-Net branch (hashable: usable as a jit static argument).

    Attributes:
      variant: "reference" (the authors' numerics) or "default" (the three fixes listed in
        :mod:`hiacc_jax.models.unet`'s docstring).
      encoder_widths: output channels of the three VGG blocks (conv0/2, conv5/7, conv10/12/14);
        level 0 has `encoder_widths[2]` channels.
      decoder_widths: (mid, out) channels of dec1, dec2, dec3; level l >= 1 has
        `decoder_widths[l - 1][1]` channels.
      levels: the feature levels to return, strictly increasing, from {0, 1, 2, 3}
        (0 = coarsest, stride 8).
      layout: the layout the convolutions run in ("NHWC" or "NCHW"; the interface is NHWC
        either way). "auto" (default) is NHWC on every backend: on the 2-core AMD EPYC
        (Zen 5) development machine with jaxlib 0.10, whose convolutions run through YNNPACK,
        NHWC was faster than NCHW for the full-resolution training step (4.6 s vs 5.1 s) and
        for the U-Nets' forward pass (0.90 s vs 1.00 s), and equal at the CPU scale. (An
        earlier 2-core Intel machine had measured NHWC 1.5x slower on the 256x1024 ground
        image, so "auto" was NCHW on CPUs until then; set "NCHW" explicitly where that holds.)
      precision: lax precision of the convolutions ("default", "high", "highest"); matters on
        GPUs (TF32), not on CPUs.
      overhead_reshape: reshape the encoder maps x2/x3/x8/x15 from (H, W) to (2H, W/2) before the
        decoder (:mod:`hiacc_jax.models.unet`; the ground branch of the ``"g2sp_learned"``
        projection). Needs images with ``W == 4 * H``, ``H % 8 == 0``. Default False.
      conv_weight_grad: how the convolutions' weight gradient is computed
        (:mod:`hiacc_jax.models.conv`): "xla" (XLA's transpose of the convolution), "blocked"
        (row blocks as matrix products, 1.3-2.4x faster on XLA:CPU for the wide full-resolution
        layers), or "auto" (default: "blocked" on CPUs for layers of at least 2048 channel
        pairs, "xla" for narrower ones and on other backends). Values and input
        gradients are the same either way; weight gradients equal up to float32 summation
        order. Forward-mode differentiation through the network needs "xla".
    """

    variant: str = "default"
    encoder_widths: tuple[int, int, int] = (64, 128, 256)
    decoder_widths: tuple[tuple[int, int], tuple[int, int], tuple[int, int]] = (
        (128, 128),
        (64, 64),
        (32, 16),
    )
    levels: tuple[int, ...] = (0, 1, 2)
    layout: str = "auto"
    precision: str = "default"
    overhead_reshape: bool = False
    conv_weight_grad: str = "auto"

    def __post_init__(self):
        check_numeric_fields(self)
        if self.conv_weight_grad not in UNET_CONV_WEIGHT_GRADS:
            raise ValueError(
                f"UNetConfig.conv_weight_grad must be one of {UNET_CONV_WEIGHT_GRADS}, "
                f"got {self.conv_weight_grad!r}"
            )
        if not isinstance(self.overhead_reshape, bool):
            raise ValueError(
                f"UNetConfig.overhead_reshape must be a bool, got {self.overhead_reshape!r}"
            )
        if self.variant not in UNET_VARIANTS:
            raise ValueError(
                f"UNetConfig.variant must be one of {UNET_VARIANTS}, got {self.variant!r}"
            )
        if self.layout not in UNET_LAYOUTS:
            raise ValueError(
                f"UNetConfig.layout must be one of {UNET_LAYOUTS}, got {self.layout!r}"
            )
        if self.precision not in UNET_PRECISIONS:
            raise ValueError(
                f"UNetConfig.precision must be one of {UNET_PRECISIONS}, got {self.precision!r}"
            )
        levels = tuple(self.levels)
        if (
            not levels
            or any(not isinstance(lv, int) or lv not in (0, 1, 2, 3) for lv in levels)
            or list(levels) != sorted(set(levels))
        ):
            raise ValueError(
                f"UNetConfig.levels must increase strictly, values in (0, 1, 2, 3), got {levels!r}"
            )
        enc = tuple(self.encoder_widths)
        dec = tuple(tuple(d) for d in self.decoder_widths)
        if len(enc) != 3 or any(int(w) < 1 for w in enc):
            raise ValueError(f"UNetConfig.encoder_widths must be 3 positive ints, got {enc!r}")
        if len(dec) != 3 or any(len(d) != 2 or min(d) < 1 for d in dec):
            raise ValueError(
                f"UNetConfig.decoder_widths must be 3 (mid, out) pairs of ints > 0, got {dec!r}"
            )
        # Normalise to tuples so that equal configs hash equally.
        object.__setattr__(self, "levels", levels)
        object.__setattr__(self, "encoder_widths", enc)
        object.__setattr__(self, "decoder_widths", dec)

    # Presets -------------------------------------------------------------------------------
    @classmethod
    def reference(cls, **overrides) -> UNetConfig:
        """The authors' VGGUnet numerics: VGG16 widths, levels 0/1/2, reference quirks."""
        return cls(variant="reference", **overrides)

    @classmethod
    def default(cls, **overrides) -> UNetConfig:
        """VGG16 widths, levels 0/1/2, with the fixes of :mod:`hiacc_jax.models.unet`."""
        return cls(variant="default", **overrides)

    @classmethod
    def compact(cls, divisor: int = 8, **overrides) -> UNetConfig:
        """The same structure with every width divided by `divisor` (CPU training, demos, tests).

        `divisor=8` gives encoder widths 8/16/32 and level channels 32/16/8 (level 3: 2);
        about 64x fewer FLOPs than VGG16.
        """
        if not isinstance(divisor, int) or divisor < 1 or 64 % divisor:
            raise ValueError(f"compact divisor must be a positive divisor of 64, got {divisor!r}")
        base = cls()
        enc = tuple(w // divisor for w in base.encoder_widths)
        dec = tuple((max(m // divisor, 1), max(o // divisor, 1)) for m, o in base.decoder_widths)
        return cls(encoder_widths=enc, decoder_widths=dec, **overrides)

    # Derived -------------------------------------------------------------------------------
    @property
    def max_level(self) -> int:
        return self.levels[-1]

    def level_channels(self, level: int) -> int:
        """Channels of the feature map at `level`."""
        return self.encoder_widths[2] if level == 0 else self.decoder_widths[level - 1][1]

    @staticmethod
    def level_stride(level: int) -> int:
        """Stride (input pixels per feature pixel) of `level`: 8, 4, 2, 1."""
        return 2 ** (3 - level)

    @staticmethod
    def level_hw(level: int, image_hw: tuple[int, int]) -> tuple[int, int]:
        """Feature-map size at `level` for an input of `image_hw` (floor-mode pooling)."""
        h, w = image_hw
        for _ in range(3 - level):
            h, w = h // 2, w // 2
        return h, w


#: ``ModelConfig.compute_dtype`` values (the U-Nets' arithmetic).
COMPUTE_DTYPES = ("float32", "bfloat16")


@dataclass(frozen=True)
class ModelConfig:
    """The networks and the optimizer (hashable: a jit static argument).

    Attributes:
      unet: both branches' :class:`UNetConfig` (same architecture, separate weights).
      lm: the pose optimizer; its levels must be among ``unet.levels``.
      sat_extent_m: default side of the satellite map in metres (per call overridable).
      optimizer: the pose update inside the coarse-to-fine schedule: ``"lm"`` (the method) or
        the ablation's ``"sgd"``, ``"adam"``, ``"net"`` (:mod:`hiacc_jax.solvers.first_order`).
      projection: ``"s2gp_homography"`` (the method) or the ablation's ``"s2gp_polar"``,
        ``"g2sp_homography"``, ``"g2sp_learned"`` (:mod:`hiacc_jax.solvers.projections`; LM
        only). ``"g2sp_learned"`` ("G2SP NN") gives the ground branch
        ``UNetConfig.overhead_reshape=True`` (set here, not in ``unet``, which stays the
        satellite branch's config): ground images must then be ``W = 4H`` with ``H % 8 == 0``
        and the satellite tile side ``2H`` (e.g. 256x1024 with 512, 128x512 with 256).
      compute_dtype: the U-Nets' arithmetic, ``"float32"`` or ``"bfloat16"`` (mixed precision:
        parameters and optimizer state stay float32, the convolutions run in bfloat16, the
        features and confidences are cast back to float32 before the L2 normalisation, and
        everything after them, projection, normal equations, solve and loss, is float32).
    """

    unet: UNetConfig = UNetConfig.default()
    lm: LMConfig = LMConfig()
    sat_extent_m: float = constants.KITTI_SAT_EXTENT_M
    optimizer: str = "lm"
    projection: str = "s2gp_homography"
    compute_dtype: str = "float32"

    def __post_init__(self):
        check_numeric_fields(self, {"sat_extent_m": "(0, inf)"})
        if self.compute_dtype not in COMPUTE_DTYPES:
            raise ValueError(
                f"ModelConfig.compute_dtype={self.compute_dtype!r} is not one of {COMPUTE_DTYPES}"
            )
        if self.optimizer not in OPTIMIZERS:
            raise ValueError(f"ModelConfig.optimizer={self.optimizer!r} is not one of {OPTIMIZERS}")
        if self.projection not in PROJECTIONS:
            raise ValueError(
                f"ModelConfig.projection={self.projection!r} is not one of {PROJECTIONS}"
            )
        if self.lm.overlap_norm and (self.optimizer != "lm" or self.projection != PROJECTIONS[0]):
            raise ValueError(
                "LMConfig.overlap_norm=True is implemented for the LM with the paper's projection "
                f"only, not optimizer={self.optimizer!r}, projection={self.projection!r}"
            )
        if self.projection != PROJECTIONS[0] and self.optimizer != "lm":
            raise ValueError(
                f"ModelConfig.projection={self.projection!r} is implemented for the LM only, "
                f"not optimizer={self.optimizer!r}"
            )
        if self.unet.overhead_reshape:
            raise ValueError(
                "ModelConfig.unet.overhead_reshape must be False (it would reshape the satellite "
                "branch too); projection='g2sp_learned' turns it on for the ground branch"
            )
        missing = [level for level in self.lm.levels if level not in self.unet.levels]
        if missing:
            raise ValueError(
                f"LMConfig.levels {self.lm.levels} uses levels {missing} that UNetConfig.levels "
                f"{self.unet.levels} does not compute"
            )

    @classmethod
    def reference(cls, **overrides) -> ModelConfig:
        """The authors' model and optimizer exactly (VGG16 U-Nets, quirks included; spec §4, §7)."""
        return cls(unet=UNetConfig.reference(), lm=LMConfig.reference(), **overrides)

    @classmethod
    def compact(cls, divisor: int = 8, **overrides) -> ModelConfig:
        """The default model with every network width divided by ``divisor`` (CPU scale)."""
        return cls(unet=UNetConfig.compact(divisor), **overrides)

    def replace(self, **changes) -> ModelConfig:
        return dataclasses.replace(self, **changes)

    @property
    def grd_unet(self) -> UNetConfig:
        """The ground branch's :class:`UNetConfig`: ``unet``, with ``overhead_reshape`` for the
        ``"g2sp_learned"`` projection."""
        if self.projection == "g2sp_learned":
            return dataclasses.replace(self.unet, overhead_reshape=True)
        return self.unet


@dataclass(frozen=True)
class DataConfig:
    """Where the KITTI-layout data is and how it is fed.

    Attributes:
      root: dataset root (``raw_data/``, ``satmap/``, the split lists).
      train_list: training split list, relative to ``root`` (the validation split is carved from
        it, :func:`carve_validation`).
      sat_side_px: satellite side fed to the network (the 512-px tile is resized; its metric
        extent stays 100.26 m).
      grd_hw: ground image size fed to the network.
      preset: the reader's preset, ``"default"`` or ``"reference"``.
      num_workers: loader threads.
    """

    root: str = ""
    train_list: str = "train_files.txt"
    sat_side_px: int = 512
    grd_hw: tuple[int, int] = (256, 1024)
    preset: str = "default"
    num_workers: int = 2

    def __post_init__(self):
        check_numeric_fields(self, {"sat_side_px": "[1, inf)", "num_workers": "[0, inf)"})
        hw = tuple(self.grd_hw)
        if len(hw) != 2 or any(
            isinstance(x, bool) or not isinstance(x, numbers.Integral) or x < 1 for x in hw
        ):
            raise ValueError(f"DataConfig.grd_hw must be two integers >= 1, got {self.grd_hw!r}")
        object.__setattr__(self, "grd_hw", tuple(int(x) for x in hw))


@dataclass(frozen=True)
class TrainConfig:
    """The training recipe (spec §10; the paper: Adam lr 1e-4, β 0.9/0.999, batch 3, 2 epochs).

    Attributes:
      seed: parameter init, data order, training offsets and LM reset draws.
      batch_size: global batch (split over the devices; must divide by their number).
      epochs: passes over the training split (drop-last batches).
      learning_rate, beta1, beta2, eps: Adam.
      lr_schedule: ``"constant"``; ``"reference"``: ``lr·(1 − epoch/100)`` per epoch (spec §10);
        ``"cosine"``: ``lr·(1 + cos(π·epoch/E))/2`` per epoch, E = the epochs the run takes
        (``epochs``, or fewer when ``max_steps`` ends it first), so a fixed-length run ends with a
        small learning rate and its last checkpoints differ little (the CPU demo).
      reset_optimizer_each_epoch: a fresh Adam state every epoch, as the reference does.
      loss_form: ``"reference"`` (mean over the iterates, weights 100) or ``"sum"`` (paper Eq. 8).
      remat: ``jax.checkpoint`` the feature networks (memory for compute).
      val_fraction: fraction of the training drives held out for validation.
      val_max_samples: cap on validation samples (the first ones of the carved list); 0 = all.
      val_every_epochs: validate (and consider for ``best/``) at the end of every k-th epoch,
        and always at the run's last step.
      vgg16_weights: torchvision ``vgg16-397923af.pth`` (or ``.npz``) for both encoders.
      checkpoint_every_steps, keep_checkpoints: orbax cadence and how many recent ones to keep.
      max_steps: stop after this many steps in total (0 = no limit).
      max_train_seconds: stop (with a checkpoint and a validation) after this much training time
        in this process (0 = no limit).
      eval_batch_size: batch of the validation passes.
      log_every_steps: cadence of ``train_log.jsonl`` lines.
      dense_loss_weight: weight of the dense cross-entropy over the dense search's cost volume
        (:class:`hiacc_jax.losses.DenseLoss`, beyond the paper) added to the iterate loss; 0 (the
        default) is the paper's loss exactly.
      dense_loss_temperature, dense_loss_sigma_m, dense_loss_sigma_deg, dense_loss_level,
      dense_loss_heading_step_deg, dense_loss_subpixel: its softmax temperature, target spread
        (m, degrees), feature level and search grid (:class:`hiacc_jax.losses.DenseLoss`).
      lm_start_radius_m, lm_start_radius_deg: beyond the paper, where the LM's iterates start in
        training: 0 and 0 (the default) the prior (the tile centre, the paper); otherwise the
        truth moved by a uniform draw in ±``lm_start_radius_m`` along and across the road and
        ±``lm_start_radius_deg`` in heading, per sample and step (clipped to the search
        region), i.e. about where a dense search leaves the refinement at inference
        (:func:`hiacc_jax.train.lm_start_poses`).
    """

    seed: int = 0
    batch_size: int = 3
    epochs: int = 2
    learning_rate: float = 1e-4
    beta1: float = 0.9
    beta2: float = 0.999
    eps: float = 1e-8
    lr_schedule: str = "constant"
    reset_optimizer_each_epoch: bool = False
    loss_form: str = "reference"
    remat: bool = False
    val_fraction: float = 0.1
    val_max_samples: int = 0
    val_every_epochs: int = 1
    vgg16_weights: str = ""
    checkpoint_every_steps: int = 500
    keep_checkpoints: int = 3
    max_steps: int = 0
    max_train_seconds: float = 0.0
    eval_batch_size: int = 4
    log_every_steps: int = 10
    dense_loss_weight: float = 0.0
    dense_loss_temperature: float = 0.02
    dense_loss_sigma_m: float = 1.0
    dense_loss_sigma_deg: float = 1.0
    dense_loss_level: int = 0
    dense_loss_heading_step_deg: float = 1.0
    dense_loss_subpixel: int = 1
    lm_start_radius_m: float = 0.0
    lm_start_radius_deg: float = 0.0

    def __post_init__(self):
        check_numeric_fields(
            self,
            {
                "lm_start_radius_m": "[0, inf)",
                "lm_start_radius_deg": "[0, inf)",
                "dense_loss_weight": "[0, inf)",
                "dense_loss_temperature": "(0, inf)",
                "dense_loss_sigma_m": "[0, inf)",
                "dense_loss_sigma_deg": "[0, inf)",
                "dense_loss_level": "[0, inf)",
                "dense_loss_heading_step_deg": "(0, inf)",
                "dense_loss_subpixel": "[1, inf)",
                "seed": "[0, inf)",
                "learning_rate": "(0, inf)",
                "beta1": "[0, 1)",
                "beta2": "[0, 1)",
                "eps": "[0, inf)",
                "val_fraction": "(0, 1)",
                "val_max_samples": "[0, inf)",
                "val_every_epochs": "[1, inf)",
                "max_steps": "[0, inf)",
                "max_train_seconds": "[0, inf)",
                "batch_size": "[1, inf)",
                "epochs": "[1, inf)",
                "checkpoint_every_steps": "[1, inf)",
                "keep_checkpoints": "[1, inf)",
                "eval_batch_size": "[1, inf)",
                "log_every_steps": "[1, inf)",
            },
        )
        if self.lr_schedule not in LR_SCHEDULES:
            raise ValueError(f"TrainConfig.lr_schedule={self.lr_schedule!r} not in {LR_SCHEDULES}")
        if self.loss_form not in LOSS_FORMS:
            raise ValueError(f"TrainConfig.loss_form={self.loss_form!r} not in {LOSS_FORMS}")
        for name in (
            "batch_size",
            "epochs",
            "checkpoint_every_steps",
            "keep_checkpoints",
            "eval_batch_size",
            "log_every_steps",
        ):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"TrainConfig.{name} must be >= 1, got {getattr(self, name)}")
        if not 0.0 < self.val_fraction < 1.0:
            raise ValueError(f"TrainConfig.val_fraction must be in (0, 1), got {self.val_fraction}")
        if self.learning_rate <= 0:
            raise ValueError(f"TrainConfig.learning_rate must be > 0, got {self.learning_rate}")

    def learning_rate_at(self, epoch: int, n_epochs: int | None = None) -> float:
        """The learning rate of ``epoch`` (0-based); ``n_epochs``: how many epochs the run takes
        (``"cosine"`` only; default ``epochs``)."""
        if self.lr_schedule == "reference":
            return self.learning_rate * (1.0 - epoch / 100.0)
        if self.lr_schedule == "cosine":
            n = max(int(n_epochs if n_epochs is not None else self.epochs), 1)
            return self.learning_rate * 0.5 * (1.0 + math.cos(math.pi * min(epoch, n) / n))
        return self.learning_rate

    def run_steps(self, steps_per_epoch: int) -> int:
        """The steps a run takes in all: ``epochs`` of them, or fewer with ``max_steps``."""
        total = self.epochs * steps_per_epoch
        return min(total, self.max_steps) if self.max_steps else total

    def run_epochs(self, steps_per_epoch: int) -> int:
        """The epochs a run takes (the last may be partial)."""
        return -(-self.run_steps(steps_per_epoch) // steps_per_epoch)


def to_dict(obj) -> Any:
    """A (nested) dataclass as JSON-ready dicts/lists."""
    if dataclasses.is_dataclass(obj):
        return {f.name: to_dict(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, (list, tuple)):
        return [to_dict(v) for v in obj]
    return obj


def _tuplify(v):
    return tuple(_tuplify(x) for x in v) if isinstance(v, list) else v


def from_dict(cls, data: Mapping, source: Any = None):
    """Inverse of :func:`to_dict` for frozen dataclasses (lists become tuples; nested config
    dataclasses rebuilt from their dicts).

    Unknown keys raise ValueError (a config written by another version is not read silently);
    ``source`` (a file name) is named in that error."""
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        where = f"{source}: " if source is not None else ""
        raise ValueError(
            f"{where}{cls.__name__}: unknown config keys {unknown} (written by another version?)"
        )
    kwargs = {}
    for key, value in data.items():
        hint = hints.get(key)
        if isinstance(hint, type) and dataclasses.is_dataclass(hint) and isinstance(value, Mapping):
            kwargs[key] = from_dict(hint, value, source)
        else:
            kwargs[key] = _tuplify(value)
    return cls(**kwargs)
