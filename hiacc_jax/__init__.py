"""hiacc-jax: highly accurate cross-view vehicle localization (Shi & Li, CVPR 2022) in JAX.

The public names are imported lazily, so ``hiacc_jax.data`` (numpy-only readers) can be used in
data-loading processes without importing JAX.
"""

import importlib

__version__ = "0.1.0"

_EXPORTS = {
    "LMConfig": "hiacc_jax.config",
    "ModelConfig": "hiacc_jax.config",
    "Pose": "hiacc_jax.pose",
    "PoseScale": "hiacc_jax.pose",
    "POSE_ORDER": "hiacc_jax.pose",
    "LMResult": "hiacc_jax.lm",
    "describe_status": "hiacc_jax.lm",
    "optimize_pose": "hiacc_jax.lm",
    "optimize_pose_batched": "hiacc_jax.lm",
    "project_sat_to_grd": "hiacc_jax.projection",
    "project_grd_to_sat": "hiacc_jax.projection",
    "CrossViewLocalizer": "hiacc_jax.models.localizer",
    "Localizer": "hiacc_jax.inference",
    "LocalizationResult": "hiacc_jax.inference",
    "InferenceOptions": "hiacc_jax.inference",
    "localize": "hiacc_jax.inference",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name):
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'hiacc_jax' has no attribute {name!r}")


def __dir__():
    return sorted(list(globals()) + __all__)
