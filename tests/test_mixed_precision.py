"""Mixed precision (``ModelConfig.compute_dtype="bfloat16"``): bfloat16 U-Nets, float32
parameters, optimizer state, features and everything after them."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hiacc_jax import train as tr
from hiacc_jax.config import LMConfig, ModelConfig, TrainConfig
from hiacc_jax.models.localizer import CrossViewLocalizer, init_model
from hiacc_jax.models.unet import FeatureExtractor

#: The tiny model (compact width, 1 LM step per level, 3 in all) at 64 px / 32x128.
F32 = ModelConfig.compact(16, lm=LMConfig(n_iters=1))
BF16 = F32.replace(compute_dtype="bfloat16")
#: bfloat16 keeps 8 significant bits (relative 2^-8 = 0.4 %). Random weights on random images
#: make a poorly conditioned LM, whose later steps amplify the difference; measured on this
#: batch, compiled (max |bf16 - f32| in normalised pose units): 0.0056 after the first step,
#: 0.010 after the second, 0.058 after the third; loss 36.76 vs 35.60 (3.3 %).
FEAT_ATOL = 0.02  # on L2-normalised feature maps (entries ~ 1/sqrt(N))
FIRST_POSE_ATOL = 0.01  # the first LM step from the zero pose
POSE_ATOL = 0.1  # every step
LOSS_RTOL = 0.05


def _batch(seed=0, B=2):
    rng = np.random.default_rng(seed)
    sat = rng.uniform(0, 1, (B, 64, 64, 3)).astype(np.float32)
    grd = rng.uniform(0, 1, (B, 32, 128, 3)).astype(np.float32)
    K = np.tile(np.array([[60.0, 0, 64], [0, 60.0, 16], [0, 0, 1]], np.float32), (B, 1, 1))
    pose = rng.uniform(-0.5, 0.5, (B, 3)).astype(np.float32)
    return {"sat": sat, "grd": grd, "K": K, "pose": pose}


def test_compute_dtype_is_validated_and_overridable():
    with pytest.raises(ValueError, match="compute_dtype='float16'"):
        F32.replace(compute_dtype="float16")
    from experiments import configs

    exp = configs.apply_overrides(configs.get_config("cpu"), ["model.compute_dtype=bfloat16"])
    assert exp.model.compute_dtype == "bfloat16"
    # the presets compute in float32 (parity with the reference)
    assert ModelConfig.reference().compute_dtype == "float32"
    assert configs.get_config("paper").model.compute_dtype == "float32"


def test_bf16_features_poses_and_loss_agree_with_float32():
    params = init_model(F32, jax.random.PRNGKey(0))["params"]
    b = _batch()
    out = {}
    for name, cfg in (("f32", F32), ("bf16", BF16)):
        # compiled, as training and inference run it (and ~2.5x faster than op by op here)
        res = jax.jit(CrossViewLocalizer(cfg).apply)({"params": params}, b["sat"], b["grd"], b["K"])
        extract = jax.jit(FeatureExtractor(cfg.unet, dtype=cfg.compute_dtype).apply)
        feats = extract({"params": params["features"]}, b["sat"], b["grd"])
        loss = tr.pose_loss(res.poses, b["pose"], cfg.lm, form="reference")
        out[name] = (res, feats, loss)
    (r32, f32, l32), (r16, f16, l16) = out["f32"], out["bf16"]
    for pyr32, pyr16 in zip(f32, f16, strict=True):
        for a, c in zip(pyr32.feats + pyr32.confs, pyr16.feats + pyr16.confs, strict=True):
            assert c.dtype == jnp.float32  # cast back before the normalisation
            np.testing.assert_allclose(np.asarray(c), np.asarray(a), atol=FEAT_ATOL)
            assert not np.array_equal(np.asarray(c), np.asarray(a))  # really computed in bf16
    assert r16.pose.dtype == jnp.float32 and l16.dtype == jnp.float32
    p16, p32 = np.asarray(r16.poses), np.asarray(r32.poses)
    assert p16.shape == (2, 3, 3)
    np.testing.assert_allclose(p16[:, 0], p32[:, 0], atol=FIRST_POSE_ATOL)
    np.testing.assert_allclose(p16, p32, atol=POSE_ATOL)
    np.testing.assert_allclose(float(l16), float(l32), rtol=LOSS_RTOL)


@pytest.mark.slow  # ~40 s (compiles a bf16 and a float32 training step)
def test_bf16_training_step_moves_every_parameter_and_stays_float32():
    """One bf16 step moves every parameter that float32's gradient reaches on this batch (a
    parameter whose float32 gradient is exactly 0 here, e.g. a confidence head of a level whose
    projections all fall out of view on random intrinsics, cannot move in either); every
    convolution but the confidence heads is reached; params and Adam state stay float32."""
    cfg = TrainConfig(batch_size=2, learning_rate=1e-3)
    batch = {k: jnp.asarray(v) for k, v in _batch(1).items()}
    state = tr.init_train_state(BF16, cfg)
    before = jax.tree.map(np.asarray, state.params)

    def loss32(params):
        res = CrossViewLocalizer(F32).apply(
            {"params": params}, batch["sat"], batch["grd"], batch["K"]
        )
        return tr.pose_loss(res.poses, batch["pose"], F32.lm, form="reference")

    g32 = jax.tree.map(np.asarray, jax.jit(jax.grad(loss32))(state.params))
    step = tr.make_train_step(BF16, cfg)
    state, m = step(state, batch)
    assert int(m["nonfinite"]) == 0 and np.isfinite(float(m["loss"]))
    after = jax.tree.map(np.asarray, state.params)
    unreached = []
    for (path, a), b, g in zip(
        jax.tree_util.tree_flatten_with_path(after)[0],
        jax.tree.leaves(before),
        jax.tree.leaves(g32),
        strict=True,
    ):
        assert a.dtype == np.float32, path
        if np.any(g != 0):
            assert np.any(a != b), f"parameter {jax.tree_util.keystr(path)} did not move"
        else:
            unreached.append(jax.tree_util.keystr(path))
    # every convolution but the confidence heads is reached
    assert all("conf" in name for name in unreached), unreached
    for leaf in jax.tree.leaves(state.opt_state):
        if jnp.issubdtype(jnp.asarray(leaf).dtype, jnp.floating):
            assert jnp.asarray(leaf).dtype == jnp.float32
