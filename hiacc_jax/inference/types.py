"""What goes in and what comes out: :class:`InferenceOptions`, :func:`start_grid`,
:class:`LocalizationResult` (numpy arrays; nothing here is traced)."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from hiacc_jax.config import check_numeric_fields
from hiacc_jax.lm import STATUS_DEGENERATE, STATUS_LEFT_REGION, describe_status
from hiacc_jax.pose import POSE_ORDER, Pose
from hiacc_jax.refine import RefineConfig
from hiacc_jax.search import SearchConfig

FEATURE_MODES = ("unet", "rgb")
#: ``InferenceOptions.search``: the local LM from the starts, or the dense search + refinement.
SEARCH_MODES = ("none", "dense")
#: ``InferenceOptions.refinement`` (search="none"): the paper's schedule (fixed count, or
#: ``early_stop``) or the accept/reject LM run until converged (:mod:`hiacc_jax.refine`).
REFINEMENTS = ("schedule", "converged")


@dataclass(frozen=True)
class InferenceOptions:
    """Inference options (hashable). Every field but the tolerances and ``covariance_scale``
    is part of the jit cache key; those are passed as traced values.

    Attributes:
      search: ``"none"`` (the LM from the prior + ``starts``) or ``"dense"`` (the dense search
        over the whole region around the tile centre, :mod:`hiacc_jax.search`, its
        ``search_config.top_k`` distinct minima refined until converged, lowest cost wins;
        :func:`hiacc_jax.refine.search_and_refine`). The dense search does not use the prior
        (the region is the tile's, centred on the coarse prior by the data pipeline) nor
        ``starts``.
      refinement: with ``search="none"``: ``"converged"`` (coarse to fine over every LM level,
        each level the accept/reject LM of :mod:`hiacc_jax.refine` until a step is below the
        tolerances or ``refine_config.max_steps``; a step that raises the cost is never
        accepted) or ``"schedule"`` (the paper's fixed schedule, bit for bit the training
        forward, or its early-stopping version with ``early_stop``).
      early_stop: (``refinement="schedule"``) stop the LM once a round's steps are all below the
        tolerance (``while_loop``).
      tolerance_m, tolerance_deg: step size below which a step counts as converged (per DoF).
        Also defines ``converged`` without early stopping (the last round's steps), and the
        stopping rule of the until-converged refinement (both search modes).
      starts: initial offsets from the prior, each a :data:`~hiacc_jax.pose.POSE_ORDER` triple
        ``(lon m, lat m, heading deg)``; ``(0, 0, 0)`` is added first if absent. Use
        :func:`start_grid` for a grid.
      known_heading: keep the heading at the prior (2-DoF, the paper's Fig. 4 setting).
      covariance_scale: calibration factor κ of the Laplace covariance
        (:mod:`hiacc_jax.inference.uncertainty`).
      search_config: :class:`~hiacc_jax.search.SearchConfig` (grid steps: ``heading_step_deg``,
        ``subpixel``; ``level``; ``top_k``; NMS radii; chunking).
      refine_config: :class:`~hiacc_jax.refine.RefineConfig` (``max_steps`` per level, damping;
        its ``tol_m``/``tol_deg`` are replaced by ``tolerance_m``/``tolerance_deg``; ``levels``
        and ``candidate_levels`` apply to the dense search's refinement, the plain
        ``"converged"`` refinement runs over every LM level).

    The defaults are the measured best on the synthetic benchmark among the options that
    converge (README, "Using the localizer from other code").
    """

    early_stop: bool = False
    tolerance_m: float = 0.02
    tolerance_deg: float = 0.01
    starts: tuple[tuple[float, float, float], ...] = ((0.0, 0.0, 0.0),)
    known_heading: bool = False
    covariance_scale: float = 1.0
    search: str = "none"
    refinement: str = "converged"
    search_config: SearchConfig = SearchConfig()
    refine_config: RefineConfig = RefineConfig()

    def __post_init__(self):
        check_numeric_fields(
            self,
            {
                "tolerance_m": "[0, inf)",
                "tolerance_deg": "[0, inf)",
                "covariance_scale": "(0, inf)",
            },
        )
        starts = tuple(tuple(float(x) for x in s) for s in self.starts)
        if any(len(s) != 3 for s in starts):
            raise ValueError(
                "InferenceOptions.starts must be (lon m, lat m, heading deg) triples "
                f"(POSE_ORDER {POSE_ORDER}), got {self.starts}"
            )
        if any(not all(math.isfinite(x) for x in s) for s in starts):
            raise ValueError(f"InferenceOptions.starts must be finite, got {self.starts}")
        if (0.0, 0.0, 0.0) not in starts:
            starts = ((0.0, 0.0, 0.0),) + starts
        else:  # the zero start first, order otherwise kept, duplicates dropped
            rest = [s for s in dict.fromkeys(starts) if s != (0.0, 0.0, 0.0)]
            starts = ((0.0, 0.0, 0.0), *rest)
        object.__setattr__(self, "starts", starts)
        for name in ("tolerance_m", "tolerance_deg"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"InferenceOptions.{name} must be finite and >= 0, got {v}")
        if not (math.isfinite(self.covariance_scale) and self.covariance_scale > 0):
            raise ValueError(
                f"InferenceOptions.covariance_scale must be > 0, got {self.covariance_scale}"
            )
        if self.search not in SEARCH_MODES:
            raise ValueError(f"InferenceOptions.search must be one of {SEARCH_MODES}, got "
                             f"{self.search!r}")
        if self.refinement not in REFINEMENTS:
            raise ValueError(f"InferenceOptions.refinement must be one of {REFINEMENTS}, got "
                             f"{self.refinement!r}")
        if not isinstance(self.search_config, SearchConfig):
            raise ValueError("InferenceOptions.search_config must be a SearchConfig")
        if not isinstance(self.refine_config, RefineConfig):
            raise ValueError("InferenceOptions.refine_config must be a RefineConfig")
        if self.search == "dense" and len(starts) > 1:
            raise ValueError("InferenceOptions: search='dense' replaces the start grid; "
                             "leave starts at the default")
        if self.search == "dense" and self.early_stop:
            raise ValueError("InferenceOptions: early_stop is a setting of the paper's schedule "
                             "(search='none', refinement='schedule')")

    def replace(self, **changes) -> InferenceOptions:
        return dataclasses.replace(self, **changes)

    @property
    def until_converged(self) -> bool:
        """Whether the accept/reject LM runs until converged (dense search or refinement)."""
        return self.search == "dense" or self.refinement == "converged"


def start_grid(lon_m=(-10.0, 0.0, 10.0), lat_m=(-10.0, 0.0, 10.0), heading_deg=(0.0,)):
    """A grid of start offsets ``(lon m, lat m, heading deg)`` (:data:`~hiacc_jax.pose.POSE_ORDER`)
    for ``InferenceOptions.starts``."""
    return tuple((float(a), float(b), float(c)) for a in lon_m for b in lat_m for c in heading_deg)


@dataclass(frozen=True)
class LocalizationResult:
    """What :func:`~hiacc_jax.inference.localize` returns for a batch of ``B`` samples (numpy).

    The pose is the camera offset from the tile centre in the camera's heading frame
    (:mod:`hiacc_jax.pose`): ``lon_m`` forward, ``lat_m`` positive to the vehicle's **left**,
    ``heading_deg`` counter-clockwise as displayed. Every bare pose array here is in
    :data:`~hiacc_jax.pose.POSE_ORDER` = (lon, lat, heading).

    Attributes:
      pose: :class:`~hiacc_jax.pose.Pose` with (B,) fields (m, m, deg): the final pose.
      poses: :class:`~hiacc_jax.pose.Pose` with (B, S) fields: the pose after every LM step
        (after an early stop: the final pose repeated).
      pose_norm: (B, 3) the LM's normalised pose ξ = (ŝu, ŝv, θ̂) (POSE_ORDER; spec §2.4).
      camera_px: (B, 2) camera centre (u, v) in the satellite tile's pixels (column, row).
      cost: (B,) the finest step level's cost Σ w‖e‖² at the final pose.
      step_cost: (B, S) cost at each step's input pose (NaN for steps not run).
      covariance: (B, 3, 3) in POSE_ORDER, units (m, m, deg); zero rows/columns for fixed DoF;
        NaN where ``degenerate``.
      n_valid: (B,) used ground pixels inside the map at the final pose (finest step level).
      n_steps: (B,) LM steps run (``S`` without early stopping).
      start_index: (B,) index into ``InferenceOptions.starts`` of the winning start.
      start_costs: (B, n_starts) final cost of every start (inf for a degenerate or off-map one).
      status: (B,) int32 LM status bits (:data:`hiacc_jax.lm.STATUS_NAMES`) of the winning start.
      converged: (B,) the last round's steps were all below the tolerance, and not degenerate.
      left_map: (B,) the camera position left the satellite tile.
      left_region: (B,) the final pose lies outside the search region (``|ξ| > 1`` on an
        estimated DoF: beyond the shift or rotation range; the default LM keeps it inside).
      degenerate: (B,) a step was skipped (singular / non-finite system, no valid pixels, a cost
        that does not depend on the pose such as an all-black ground image) or the final Hessian
        is not positive definite on the estimated DoF; with ``search="dense"`` also a flat cost
        volume or a blank satellite map (:func:`hiacc_jax.search.is_degenerate`).
      candidates: :class:`~hiacc_jax.pose.Pose` with (B, k) fields: the dense cost's ``top_k``
        distinct minima, best first (k = 0 with ``search="none"``).
      candidate_dense_cost: (B, k) their dense costs (+inf: fewer than k minima).
      candidate_cost: (B, k) each candidate's cost after its refinement (the candidate levels).
      ambiguity: (B,) c₁/c₂ of the two best dense minima, in [0, 1]: near 0 one clear minimum
        (a confident fix), near 1 two equally good poses (ambiguous); NaN with ``search="none"``.
      refined_ambiguity: (B,) the same ratio after refinement (the winner against the best
        refined candidate outside its NMS box); NaN with ``search="none"``.
    """

    pose: Pose
    poses: Pose
    pose_norm: np.ndarray
    camera_px: np.ndarray
    cost: np.ndarray
    step_cost: np.ndarray
    covariance: np.ndarray
    n_valid: np.ndarray
    n_steps: np.ndarray
    start_index: np.ndarray
    start_costs: np.ndarray
    status: np.ndarray
    converged: np.ndarray
    left_map: np.ndarray
    left_region: np.ndarray
    degenerate: np.ndarray
    candidates: Pose
    candidate_dense_cost: np.ndarray
    candidate_cost: np.ndarray
    ambiguity: np.ndarray
    refined_ambiguity: np.ndarray

    @classmethod
    def from_arrays(cls, out: Mapping) -> LocalizationResult:
        """From the jitted core's dict of arrays (``pose`` (B, 3), ``poses`` (B, S, 3),
        ``candidates`` (B, k, 3) metric in POSE_ORDER; the other fields as they are)."""
        derived = ("left_region",)
        arrays = {
            f.name: np.asarray(out[f.name])
            for f in dataclasses.fields(cls)
            if f.name not in derived or f.name in out
        }
        status = arrays["status"].astype(np.int64)
        if "left_region" not in arrays:
            # every path (early stop included) judges the final ξ the same way
            xi = arrays["pose_norm"]
            arrays["left_region"] = ((status & STATUS_LEFT_REGION) != 0) | np.any(
                ~np.isfinite(xi) | (np.abs(xi) > 1.0 + 1e-6), axis=-1
            )
        # the documented contract, whatever set the flag: NaN covariance, not converged
        degenerate = arrays["degenerate"] | ((status & STATUS_DEGENERATE) != 0)
        arrays["degenerate"] = degenerate
        arrays["converged"] = arrays["converged"] & ~degenerate
        cov = np.array(arrays["covariance"], dtype=np.float32, copy=True)
        cov[degenerate] = np.nan
        arrays["covariance"] = cov
        for name in ("pose", "poses", "candidates"):
            arrays[name] = Pose.from_array(arrays[name])
        return cls(**arrays)

    @property
    def lateral_m(self) -> np.ndarray:
        return self.pose.lat_m

    @property
    def longitudinal_m(self) -> np.ndarray:
        return self.pose.lon_m

    @property
    def heading_deg(self) -> np.ndarray:
        return self.pose.heading_deg

    def describe_status(self, index: int) -> list[str]:
        """Names of the status bits of sample ``index``."""
        return describe_status(int(self.status[index]))
