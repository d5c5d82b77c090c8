"""The public API: :class:`Localizer` (parameters + configuration) and :func:`localize`.

Inputs are validated in numpy (:mod:`hiacc_jax.inference.checks`), then one jitted function
(:mod:`hiacc_jax.inference.core`) runs features -> coarse-to-fine LM -> pose, covariance and
status per sample. Nothing here imports the training code (a training run is only read, lazily,
by :meth:`Localizer.from_checkpoint`).
"""

from __future__ import annotations

import os
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import jax
import numpy as np

from hiacc_jax.config import LMConfig, ModelConfig, UNetConfig, from_dict
from hiacc_jax.inference import core
from hiacc_jax.inference.checks import prepare_inputs
from hiacc_jax.inference.export import export_localizer
from hiacc_jax.inference.types import FEATURE_MODES, InferenceOptions, LocalizationResult
from hiacc_jax.models.localizer import init_model
from hiacc_jax.pose import Pose

#: Memory a :func:`localize` call plans for its working set (features, LM), by default.
DEFAULT_MEMORY_BUDGET_BYTES = 2 * 1024**3
#: Working bytes per input pixel and sample, a deliberately high estimate: float32 activations of
#: up to 256 channels per pixel alive at once (the U-Nets at full resolution and the LM's
#: per-pixel sums) with XLA's temporaries.
BYTES_PER_PIXEL = 256 * 4


def default_max_batch(
    sat_shape, grd_shape, memory_budget_bytes: int = DEFAULT_MEMORY_BUDGET_BYTES
) -> int:
    """Chunk size of :func:`localize` when ``max_batch`` is not given: the samples whose
    estimated working set (:data:`BYTES_PER_PIXEL` per satellite and ground pixel) fits
    ``memory_budget_bytes`` (at least 1). 4 at the paper's 512² / 256x1024, 256 at 64² / 32x128.
    """
    pixels = int(np.prod(sat_shape[1:3])) + int(np.prod(grd_shape[1:3]))
    return max(1, int(memory_budget_bytes // (pixels * BYTES_PER_PIXEL)))


def _run_chunked(run, args, max_batch: int) -> dict:
    """``run(*args)`` over chunks of ``max_batch`` samples (axis 0 of every arg), the last one
    padded by repeating its first sample (one compiled shape) and the padding dropped."""
    B = args[0].shape[0]
    if B <= max_batch:
        return jax.device_get(run(*args))
    outs = []
    for start in range(0, B, max_batch):
        part = [a[start : start + max_batch] for a in args]
        n = part[0].shape[0]
        if n < max_batch:
            part = [np.concatenate([p, np.repeat(p[:1], max_batch - n, 0)]) for p in part]
        out = jax.device_get(run(*part))
        outs.append({k: np.asarray(v)[:n] for k, v in out.items()})
    return {k: np.concatenate([o[k] for o in outs]) for k in outs[0]}


@dataclass(frozen=True, eq=False)
class Localizer:
    """Network parameters + model configuration, ready to :meth:`localize`.

    Attributes:
      params: the ``"params"`` collection of
        :class:`~hiacc_jax.models.localizer.CrossViewLocalizer` (``{}`` for rgb).
      config: the :class:`~hiacc_jax.config.ModelConfig` (networks, LM, default satellite extent).
      feature_mode: ``"unet"`` (the networks) or ``"rgb"`` (raw RGB average-pooled to the levels:
        no network, for geometry checks on domain-gap-free data).
      checkpoint: which checkpoint of a training run the parameters are, as
        :meth:`from_checkpoint` read it (``"best checkpoint, step 500"``; ``"no best/: its
        latest checkpoint, step 480"``); None for parameters from anywhere else.
    """

    params: Any
    config: ModelConfig
    feature_mode: str = "unet"
    checkpoint: str | None = None

    def __post_init__(self):
        if self.feature_mode not in FEATURE_MODES:
            raise ValueError(
                f"feature_mode must be one of {FEATURE_MODES}, got {self.feature_mode!r}"
            )
        if self.config.optimizer != "lm" or self.config.projection != "s2gp_homography":
            raise ValueError(
                "Localizer runs the method (LM with the S2GP homography); this ModelConfig is an "
                f"ablation (optimizer={self.config.optimizer!r}, "
                f"projection={self.config.projection!r}): evaluate it with "
                "`python -m experiments.kitti eval` (the evaluation runs the model's forward)"
            )

    @classmethod
    def random(cls, config: ModelConfig | None = None, seed: int = 0) -> Localizer:
        """Untrained networks (``init_model``)."""
        config = ModelConfig() if config is None else config
        return cls(init_model(config, jax.random.key(seed))["params"], config)

    @classmethod
    def raw_rgb(cls, lm_config: LMConfig | None = None, **model_overrides) -> Localizer:
        """No network: raw RGB features (see ``feature_mode``)."""
        lm_config = LMConfig() if lm_config is None else lm_config
        unet = UNetConfig.compact(64, levels=tuple(sorted(set(lm_config.levels))))
        return cls({}, ModelConfig(unet=unet, lm=lm_config, **model_overrides), "rgb")

    @classmethod
    def from_reference(
        cls, source: str | os.PathLike, config: ModelConfig | None = None
    ) -> Localizer:
        """The authors' checkpoint (``.pth`` / ``.npz`` state_dict); default
        ``ModelConfig.reference()``."""
        from hiacc_jax.models.localizer import params_from_reference_checkpoint

        config = ModelConfig.reference() if config is None else config
        if not Path(source).is_file():
            raise FileNotFoundError(f"reference checkpoint {source} does not exist")
        return cls(params_from_reference_checkpoint(source, config)["params"], config)

    @classmethod
    def from_checkpoint(cls, run_dir: str | os.PathLike, which: str = "best") -> Localizer:
        """A training run directory (its config.json and the ``best`` or ``latest`` orbax
        checkpoint; :func:`hiacc_jax.checkpoints.load_run_checkpoint`). A run with no intact
        best checkpoint gives its latest one for ``"best"``, with a
        :class:`~hiacc_jax.checkpoints.CheckpointFallbackWarning` naming the run and the step;
        :attr:`checkpoint` says which was read."""
        from hiacc_jax import checkpoints  # lazily: orbax only when needed

        got = checkpoints.load_run_checkpoint(run_dir, which)
        if got.fell_back:
            warnings.warn(
                f"{run_dir}: no intact best checkpoint (best/); using its latest checkpoint, "
                f"step {got.step}",
                checkpoints.CheckpointFallbackWarning,
                stacklevel=2,
            )
        config = from_dict(ModelConfig, got.record["model"])
        return cls(got.params, config, checkpoint=got.describe())

    def localize(
        self,
        sat,
        grd,
        K,
        prior: Pose | None = None,
        *,
        prior_lon_m=None,
        prior_lat_m=None,
        prior_heading_deg=None,
        sat_extent_m=None,
        options: InferenceOptions | None = None,
        max_batch: int | None = None,
    ) -> LocalizationResult:
        """See :func:`localize`."""
        options = InferenceOptions() if options is None else options
        if max_batch is not None and (
            isinstance(max_batch, bool)
            or not isinstance(max_batch, (int, np.integer))
            or max_batch < 1
        ):
            raise ValueError(f"max_batch must be a positive integer or None, got {max_batch!r}")
        args = prepare_inputs(
            self.config,
            sat,
            grd,
            K,
            prior,
            prior_lon_m=prior_lon_m,
            prior_lat_m=prior_lat_m,
            prior_heading_deg=prior_heading_deg,
            sat_extent_m=sat_extent_m,
            feature_mode=self.feature_mode,
        )
        dyn = core.dynamic_options(options)
        static = core.static_options(options)

        def run(*chunk):
            return core.core(
                self.params,
                *chunk,
                dyn,
                model_config=self.config,
                options=static,
                feature_mode=self.feature_mode,
            )

        if max_batch is None:
            max_batch = default_max_batch(args[0].shape, args[1].shape)
        return LocalizationResult.from_arrays(_run_chunked(run, args, int(max_batch)))

    def export(self, path: str | os.PathLike, **kwargs) -> Path:
        """See :func:`~hiacc_jax.inference.export.export_localizer`."""
        return export_localizer(self, path, **kwargs)


def localize(
    localizer: Localizer,
    sat,
    grd,
    K,
    prior: Pose | None = None,
    *,
    prior_lon_m=None,
    prior_lat_m=None,
    prior_heading_deg=None,
    sat_extent_m=None,
    options: InferenceOptions | None = None,
    max_batch: int | None = None,
) -> LocalizationResult:
    """Localize a batch of ground images in their satellite tiles.

    Frames and units (reference spec §2.4, :mod:`hiacc_jax.pose`): the satellite tile is aligned
    as the data pipeline does, the prior camera position at the tile's centre and the prior
    heading along ``+u``. Poses are camera offsets from the tile centre in the camera's own
    heading frame: ``lon_m`` forward, ``lat_m`` positive to the vehicle's **left**,
    ``heading_deg`` counter-clockwise as displayed.

    Args:
      localizer: parameters and config.
      sat: (B, A, A, 3) aligned satellite tiles, float RGB in [0, 1] or uint8.
      grd: (B, H, W, 3) ground images, float RGB in [0, 1] or uint8.
      K: (B, 3, 3) or (3, 3) intrinsics of the ground images at (H, W), pixels.
      prior: a :class:`~hiacc_jax.pose.Pose` (fields scalar or (B,)): the initial pose relative to
        the tile centre; default 0 (the tile's alignment). Each field must lie inside its search
        range of ``localizer.config.lm``.
      prior_lon_m, prior_lat_m, prior_heading_deg: the same prior field by field (scalar or (B,),
        a missing one 0); not together with ``prior``.
      sat_extent_m: scalar or (B,) side of the tiles in metres (default ``config.sat_extent_m``).
      options: :class:`~hiacc_jax.inference.types.InferenceOptions`.
      max_batch: the samples run at once; a larger batch is split into chunks of this size
        (the last padded to it: one compiled shape) with the same result as one call. Default
        :func:`default_max_batch`: what fits :data:`DEFAULT_MEMORY_BUDGET_BYTES` (2 GiB) by a
        high per-pixel estimate, so a huge batch is split rather than exhausting memory.
    Returns:
      :class:`~hiacc_jax.inference.types.LocalizationResult`: ``pose`` a Pose of (B,) fields,
      ``covariance`` (B, 3, 3) in POSE_ORDER (lon, lat, heading), m/m/deg. The jitted core is
      compiled once per input shape and structural options (``early_stop``, ``starts``,
      ``known_heading``); new tolerances or ``covariance_scale`` do not recompile.
    Raises:
      ValueError naming the argument for malformed inputs (checked before tracing).
    """
    return localizer.localize(
        sat,
        grd,
        K,
        prior,
        prior_lon_m=prior_lon_m,
        prior_lat_m=prior_lat_m,
        prior_heading_deg=prior_heading_deg,
        sat_extent_m=sat_extent_m,
        options=options,
        max_batch=max_batch,
    )
