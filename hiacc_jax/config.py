"""Static configuration of the pose optimizer (hashable, usable as a `jit` static argument)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from hiacc_jax import constants

SCHEDULES = ("iteration_first", "level_first")
DAMPINGS = ("fixed", "trainable", "marquardt")
RESETS = ("reference", "prior", "clip", "none")
INTRINSICS = ("per_sample", "reference")
JACOBIANS = ("fused", "jacfwd")
ORIGINS = ("center", "reference")
BORDERS = ("reference", "clean")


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
    * ``reset="prior"``: a shift that leaves ``±reset_bound`` is put back to the prior
      deterministically instead of to a fresh random draw (spec §14.4).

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
      reset: what happens to a shift outside ``(−reset_bound, reset_bound)`` after a step:
        ``"reference"`` a U(−1, 1) draw (injectable), ``"prior"`` the initial value, ``"clip"``
        clipped to the bound, ``"none"`` left alone.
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
    reset: str = "prior"
    reset_bound: float = 2.5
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
            raise ValueError(f"LMConfig.residual_row_start must be in [0, 1), got {self.residual_row_start}")
        if self.damping_value < 0:
            raise ValueError(f"LMConfig.damping_value must be >= 0, got {self.damping_value}")
        if min(self.shift_range_lon_m, self.shift_range_lat_m, self.rotation_range_deg) < 0:
            raise ValueError("LMConfig shift/rotation ranges must be >= 0")
        if self.reset_bound <= 0:
            raise ValueError(f"LMConfig.reset_bound must be > 0, got {self.reset_bound}")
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

    def pose_scale(self):
        """Metric units of one normalised unit: (m, m, rad)."""
        import math

        return (self.shift_range_lon_m, self.shift_range_lat_m, math.radians(self.rotation_range_deg))


#: The fixes the default preset applies on top of the reference, by field.
DEFAULT_FIXES = {
    "intrinsics": "per-sample ground intrinsics instead of the hard-coded KITTI K (spec §14.1)",
    "cell_center_intrinsics": "pixel-centre-consistent K scaling to feature levels (spec §14.2)",
    "satellite_origin": "prior position at the map centre (A-1)/2, not A/2 (spec §14.2)",
    "border": "bilinear sampling valid on the last row/column (spec §14.3)",
    "reset": "deterministic reset to the prior instead of a random draw (spec §14.4)",
}
