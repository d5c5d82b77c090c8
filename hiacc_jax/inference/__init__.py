"""Inference: localize a batch of ground views against satellite tiles (issue 6).

One concern per module, each importing only those above it:

* :mod:`~hiacc_jax.inference.types`: :class:`InferenceOptions`, :func:`start_grid`,
  :class:`LocalizationResult` (``pose`` / ``poses`` are :class:`~hiacc_jax.pose.Pose`);
* :mod:`~hiacc_jax.inference.checks`: input validation in numpy, before tracing
  (:func:`prepare_inputs`);
* :mod:`~hiacc_jax.inference.uncertainty`: the Laplace covariance and its calibration
  (:func:`calibrate_covariance_scale`, :func:`coverage_95`, :func:`mahalanobis_sq`);
* :mod:`~hiacc_jax.inference.core`: features, the early-stopping LM schedule, the jitted core;
* :mod:`~hiacc_jax.inference.export`: :func:`export_localizer`, :func:`load_exported`;
* :mod:`~hiacc_jax.inference.api`: :class:`Localizer`, :func:`localize`.

Options (:class:`InferenceOptions`, static): early stopping (a ``lax.while_loop`` over LM rounds;
inference only, the training forward keeps the fixed ``lax.scan`` count); multi-start (``starts``,
offsets in :data:`~hiacc_jax.pose.POSE_ORDER` from the prior; the start with the lowest final
cost wins, the zero offset always among them, so never worse in final cost than the single
start); known orientation (``known_heading=True`` fixes the heading at the prior, 2-DoF).
"""

from hiacc_jax.inference.api import Localizer, localize
from hiacc_jax.inference.checks import prepare_inputs
from hiacc_jax.inference.core import TRACE_COUNT, rgb_pyramid
from hiacc_jax.inference.export import (
    EXPORT_FORMAT,
    ExportedLocalizer,
    export_localizer,
    load_exported,
)
from hiacc_jax.inference.types import (
    FEATURE_MODES,
    InferenceOptions,
    LocalizationResult,
    start_grid,
)
from hiacc_jax.inference.uncertainty import (
    CHI2_95,
    calibrate_covariance_scale,
    coverage_95,
    laplace_covariance,
    mahalanobis_sq,
)

__all__ = [
    "CHI2_95",
    "EXPORT_FORMAT",
    "FEATURE_MODES",
    "TRACE_COUNT",
    "ExportedLocalizer",
    "InferenceOptions",
    "LocalizationResult",
    "Localizer",
    "calibrate_covariance_scale",
    "coverage_95",
    "export_localizer",
    "laplace_covariance",
    "load_exported",
    "localize",
    "mahalanobis_sq",
    "prepare_inputs",
    "rgb_pyramid",
    "start_grid",
]
