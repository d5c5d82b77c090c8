"""The end-to-end model: images -> feature pyramids -> coarse-to-fine LM -> pose (paper §3).

Flax holds the two U-Nets (and the optional trainable damping); the pose optimizer is the pure
:mod:`hiacc_jax.lm`. The forward returns the whole :class:`~hiacc_jax.lm.LMResult`, so training
uses the pose after every step (the loss of spec §10) and inference the last one.
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from hiacc_jax import constants
from hiacc_jax.config import PROJECTIONS, ModelConfig
from hiacc_jax.lm import LMResult, optimize_pose_batched
from hiacc_jax.models.unet import FeatureExtractor, init_feature_extractor
from hiacc_jax.solvers.first_order import init_net_params, optimize_pose_first_order_batched
from hiacc_jax.solvers.projections import optimize_pose_projected_batched


class CrossViewLocalizer(nn.Module):
    """Satellite + ground U-Nets and the LM pose optimizer.

    Parameters: ``features/{sat_net,grd_net}`` (the U-Nets) and, with ``lm.damping ==
    "trainable"``, ``damping`` (3,) logits (the reference's ``damping`` tensor, init 0); with
    ``optimizer == "net"``, ``refine/level<l>`` (the learned update of each level).
    """

    config: ModelConfig

    def setup(self):
        self.features = FeatureExtractor(
            self.config.unet, grd_config=self.config.grd_unet, dtype=self.config.compute_dtype
        )
        if self.config.lm.damping == "trainable":
            self.damping = self.param("damping", nn.initializers.zeros, (3,), jnp.float32)
        if self.config.optimizer == "net":
            self.refine = self.param("refine", lambda rng: _init_refiners(self.config, rng))

    def extract(self, sat, grd):
        """Feature pyramids as ``({level: (B, A_l, A_l, C_l)}, {level: ...}, {level: conf})``."""
        sat_pyr, grd_pyr = self.features(sat, grd)
        levels = self.config.unet.levels
        sat_feats = dict(zip(levels, sat_pyr.feats, strict=True))
        grd_feats = dict(zip(levels, grd_pyr.feats, strict=True))
        grd_confs = dict(zip(levels, grd_pyr.confs, strict=True))
        return sat_feats, grd_feats, grd_confs

    def __call__(
        self, sat, grd, K, *, init_pose=None, reset_draws=None, sat_extent_m=None
    ) -> LMResult:
        """Localize a batch.

        Args:
          sat: (B, A, A, 3) aligned satellite tiles, RGB in [0, 1] (prior heading along +u).
          grd: (B, H, W, 3) ground images, RGB in [0, 1].
          K: (B, 3, 3) intrinsics of the ground images at (H, W).
          init_pose: (B, 3) initial normalised pose (default zeros: the prior).
          reset_draws: (B, S, 2) replacement shifts for the reference reset rule.
          sat_extent_m: () or (B,) satellite map side in metres (default ``config.sat_extent_m``).
        Returns:
          :class:`LMResult` with a leading batch axis; ``pose`` (B, 3) normalised (ŝu, ŝv, θ̂).
        """
        if sat.ndim != 4 or grd.ndim != 4 or sat.shape[-1] != 3 or grd.shape[-1] != 3:
            raise ValueError(
                f"expected sat (B, A, A, 3) and grd (B, H, W, 3), got {sat.shape}, {grd.shape}"
            )
        if K.shape != (grd.shape[0], 3, 3):
            raise ValueError(f"K must be (B, 3, 3) = ({grd.shape[0]}, 3, 3), got {K.shape}")
        sat_feats, grd_feats, grd_confs = self.extract(sat, grd)
        cfg = self.config.lm
        if self.config.optimizer != "lm":
            return optimize_pose_first_order_batched(
                sat_feats,
                grd_feats,
                K,
                grd_image_hw=tuple(grd.shape[1:3]),
                cfg=cfg,
                optimizer=self.config.optimizer,
                sat_extent_m=self.config.sat_extent_m if sat_extent_m is None else sat_extent_m,
                init_pose=init_pose,
                net_params=(
                    _refiners_by_level(self.refine) if self.config.optimizer == "net" else None
                ),
            )
        if self.config.projection != PROJECTIONS[0]:
            return optimize_pose_projected_batched(
                sat_feats,
                grd_feats,
                K,
                grd_image_hw=tuple(grd.shape[1:3]),
                cfg=cfg,
                projection=self.config.projection,
                sat_extent_m=self.config.sat_extent_m if sat_extent_m is None else sat_extent_m,
                init_pose=init_pose,
                damping_param=self.damping if cfg.damping == "trainable" else None,
            )
        return optimize_pose_batched(
            sat_feats,
            grd_feats,
            K,
            grd_image_hw=tuple(grd.shape[1:3]),
            cfg=cfg,
            sat_extent_m=self.config.sat_extent_m if sat_extent_m is None else sat_extent_m,
            init_pose=init_pose,
            grd_confs=grd_confs if cfg.use_confidence else None,
            damping_param=self.damping if cfg.damping == "trainable" else None,
            reset_draws=reset_draws,
        )


def _init_refiners(config: ModelConfig, rng) -> dict:
    """``{"level<l>": init_net_params(...)}`` for the levels the optimizer uses."""
    keys = jax.random.split(rng, len(config.lm.levels))
    return {
        f"level{level}": init_net_params(key, config.unet.level_channels(level))
        for level, key in zip(config.lm.levels, keys, strict=True)
    }


def _refiners_by_level(refine: dict) -> dict:
    return {int(name[len("level") :]): params for name, params in refine.items()}


def init_model(config: ModelConfig, rng, sat_hw=(512, 512), grd_hw=constants.GRD_IMAGE_HW) -> dict:
    """Random variables ``{"params": ...}`` of ``CrossViewLocalizer(config)``.

    The U-Net weights come from :func:`init_feature_extractor` (one RNG draw for the whole tree:
    fast to compile on a CPU); the sizes only matter for shape checking.
    """
    del sat_hw, grd_hw  # parameters do not depend on the image sizes
    params = {"features": init_feature_extractor(config.unet, rng)["params"]}
    if config.lm.damping == "trainable":
        params["damping"] = jnp.zeros((3,), jnp.float32)
    if config.optimizer == "net":
        params["refine"] = _init_refiners(config, jax.random.fold_in(rng, 1))
    return {"params": params}


def params_from_reference_checkpoint(source, config: ModelConfig) -> dict:
    """Model variables from the authors' ``state_dict`` (``.pth`` or ``.npz``, spec §4 keys)."""
    from hiacc_jax.models.weights import import_reference_weights

    imported = import_reference_weights(source, config.unet)
    params = {"features": imported.params}
    if config.lm.damping == "trainable":
        if imported.damping is None:
            raise ValueError(
                f"{source}: the checkpoint has no 'damping' tensor, but lm.damping='trainable'"
            )
        params["damping"] = jnp.asarray(imported.damping, jnp.float32).reshape(3)
    return {"params": params}
