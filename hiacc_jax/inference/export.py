"""Export: the jitted core and the parameters as one ``.npz`` (``jax.export``, StableHLO), and
:class:`ExportedLocalizer`, which loads it back with the same ``localize`` interface and result
(:class:`~hiacc_jax.inference.types.LocalizationResult`, Pose fields) and needs no Flax code."""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from hiacc_jax.config import ModelConfig, from_dict, to_dict
from hiacc_jax.inference.checks import prepare_inputs
from hiacc_jax.inference.core import core_impl, dynamic_options, static_options
from hiacc_jax.inference.types import InferenceOptions, LocalizationResult
from hiacc_jax.pose import Pose

# /2: pose arrays in POSE_ORDER (lon, lat, heading); /1 artefacts had (lat, lon, heading).
EXPORT_FORMAT = "hiacc_jax.inference.export/2"


def export_localizer(
    localizer,
    path: str | os.PathLike,
    *,
    sat_side: int,
    grd_hw: tuple[int, int],
    batch_size: int | None = None,
    options: InferenceOptions | None = None,
    platforms: Sequence[str] | None = None,
) -> Path:
    """Serialise a :class:`~hiacc_jax.inference.api.Localizer`'s jitted inference function and
    parameters into ``path`` (``.npz``).

    The function takes the flattened parameters as arguments (so the artefact is the StableHLO
    module + the weights, not weights baked in as constants). Shapes are fixed except the batch
    when ``batch_size`` is None (a symbolic dimension). ``platforms`` defaults to the current
    backend (e.g. ``("cpu", "cuda")`` for both).
    """
    from jax import export as jex

    options = InferenceOptions() if options is None else options
    leaves, treedef = jax.tree.flatten(localizer.params)
    leaves = [np.asarray(x) for x in leaves]

    def fn(flat_params, sat, grd, K, init, ext):
        params = jax.tree.unflatten(treedef, flat_params)
        return core_impl(
            params,
            sat,
            grd,
            K,
            init,
            ext,
            dynamic_options(options),
            model_config=localizer.config,
            options=static_options(options),
            feature_mode=localizer.feature_mode,
        )

    B = jex.symbolic_shape("b")[0] if batch_size is None else int(batch_size)
    H, W = (int(x) for x in grd_hw)
    f32 = jnp.float32
    specs = (
        [jax.ShapeDtypeStruct(x.shape, x.dtype) for x in leaves],
        jax.ShapeDtypeStruct((B, sat_side, sat_side, 3), f32),
        jax.ShapeDtypeStruct((B, H, W, 3), f32),
        jax.ShapeDtypeStruct((B, 3, 3), f32),
        jax.ShapeDtypeStruct((B, 3), f32),
        jax.ShapeDtypeStruct((B,), f32),
    )
    kw = {} if platforms is None else {"platforms": tuple(platforms)}
    exported = jex.export(jax.jit(fn), **kw)(*specs)
    meta = {
        "format": EXPORT_FORMAT,
        "jax_version": jax.__version__,
        "model_config": to_dict(localizer.config),
        "options": to_dict(options),
        "feature_mode": localizer.feature_mode,
        "sat_side": int(sat_side),
        "grd_hw": [H, W],
        "batch_size": batch_size,
        "platforms": list(exported.platforms),
        "n_params": len(leaves),
    }
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    arrays = {f"param_{i:05d}": x for i, x in enumerate(leaves)}
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez(
        tmp,
        stablehlo=np.frombuffer(exported.serialize(), np.uint8),
        meta=np.asarray(json.dumps(meta)),
        **arrays,
    )
    os.replace(tmp, path)
    return path


class ExportedLocalizer:
    """An exported artefact loaded back (:func:`load_exported`); ``localize`` as
    :class:`~hiacc_jax.inference.api.Localizer` (the options are those fixed at export)."""

    def __init__(self, path: str | os.PathLike):
        from jax import export as jex

        self.path = Path(path)
        if not self.path.is_file():
            raise FileNotFoundError(f"exported localizer {self.path} does not exist")
        try:
            with np.load(self.path, allow_pickle=False) as z:
                meta = json.loads(str(z["meta"]))
                blob = bytearray(z["stablehlo"].tobytes())
                self.params = [
                    np.asarray(z[f"param_{i:05d}"]) for i in range(int(meta["n_params"]))
                ]
        except (KeyError, ValueError, OSError) as exc:
            raise ValueError(f"{self.path} is not an exported localizer: {exc}") from exc
        if meta.get("format") != EXPORT_FORMAT:
            raise ValueError(
                f"{self.path}: format {meta.get('format')!r}, expected {EXPORT_FORMAT!r}"
            )
        self.meta = meta
        self.config = from_dict(ModelConfig, meta["model_config"], self.path)
        self.options = from_dict(InferenceOptions, meta["options"], self.path)
        self.feature_mode = meta["feature_mode"]
        self.exported = jex.deserialize(blob)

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
    ) -> LocalizationResult:
        """See :func:`hiacc_jax.inference.localize` (without ``options``: fixed at export)."""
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
        sat, grd = args[0], args[1]
        want = (self.meta["sat_side"], tuple(self.meta["grd_hw"]))
        if (sat.shape[1], tuple(grd.shape[1:3])) != want:
            raise ValueError(
                f"{self.path} was exported for sat {want[0]}² and grd {want[1]}, got "
                f"sat {sat.shape[1:3]} and grd {grd.shape[1:3]}"
            )
        if self.meta["batch_size"] is not None and sat.shape[0] != self.meta["batch_size"]:
            raise ValueError(
                f"{self.path} was exported for batch {self.meta['batch_size']}, got {sat.shape[0]}"
            )
        return LocalizationResult.from_arrays(self.exported.call(self.params, *args))


def load_exported(path: str | os.PathLike) -> ExportedLocalizer:
    """Load an artefact written by :func:`export_localizer`."""
    return ExportedLocalizer(path)
