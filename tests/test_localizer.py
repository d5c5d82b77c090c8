"""The end-to-end model: parity of the training forward with the reference dump, and basics."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import REPO_ROOT, load_full_dump, parity_dir
from reference_training import run_reference_training

from hiacc_jax.config import LMConfig, ModelConfig, UNetConfig
from hiacc_jax.losses import pose_loss
from hiacc_jax.models.localizer import CrossViewLocalizer, init_model

# The shallow satellite-encoder layers whose gradients XLA:CPU's default build computes off the
# dump by 1e-4..4.3e-3 relative (conv10 and everything before it). Cause, measured: one
# pre-activation of the dump's satellite conv10 (channel 128, pixel (9, 26)) is -3.9e-8 in torch
# float32 (-3.5e-8 in float64), i.e. zero to rounding. XLA:CPU's YNNPACK convolutions sum in
# another order and get a tiny positive value, so that one ReLU passes its gradient (2.36) where
# torch's blocks it; conv12, conv14, the decoder and the whole ground branch are unaffected.
# With YNNPACK's fusions off every gradient norm agrees to 2e-5:
# test_gradient_norms_match_without_ynnpack_convolutions checks that in a fresh process.
SAT_ENCODER_KNIFE_EDGE = tuple(
    f"SatFeatureNet.{name}" for name in ("conv0", "conv2", "conv5", "conv7", "conv10")
)
NO_YNN_FLAG = "--xla_cpu_experimental_ynn_fusion_type="


@pytest.fixture(scope="module")
def reference_training_run():
    d = load_full_dump()
    weights = parity_dir() / "peer_weights.npz"
    if not weights.is_file():
        pytest.skip(f"reference weights not found at {weights}")
    loss, result, flat = run_reference_training(d)
    return d, loss, result, flat


def test_training_forward_loss_and_trajectory(reference_training_run):
    d, loss, result, _ = reference_training_run
    np.testing.assert_allclose(loss, float(d["train/loss"]), rtol=1e-4)
    np.testing.assert_allclose(np.asarray(result.poses[0]), d["train/pose_out"][:, 0], atol=1e-5)


def test_full_parameter_gradients(reference_training_run):
    d, _, _, grads = reference_training_run
    keys = [k[len("train/grad/") :] for k in d if k.startswith("train/grad/")]
    assert keys, "the dump holds no full gradients"
    for key in keys:
        g = grads[key]
        if g.ndim == 4:  # HWIO -> OIHW
            g = g.transpose(3, 2, 0, 1)
        ref = d[f"train/grad/{key}"]
        err = np.max(np.abs(g - ref)) / np.max(np.abs(ref))
        assert err <= 1e-3, f"{key}: relative error {err:.3g}"


def test_gradient_norms(reference_training_run):
    """In this process (XLA's default CPU build): every layer to 1e-3 but the five shallow
    satellite layers behind the knife-edge ReLU above, and those to 1e-2."""
    d, _, _, grads = reference_training_run
    checked = 0
    for k in d:
        if not k.startswith("train/grad_norm/"):
            continue
        key = k[len("train/grad_norm/") :]
        ref = float(d[k])
        err = abs(np.linalg.norm(grads[key]) - ref) / ref
        bound = 1e-2 if key.startswith(SAT_ENCODER_KNIFE_EDGE) else 1e-3
        assert err <= bound, f"{key}: gradient norm relative error {err:.3g} > {bound}"
        checked += 1
    assert checked >= 30


@pytest.mark.slow  # a second full training forward and backward (~45 s on 2 cores)
def test_gradient_norms_match_without_ynnpack_convolutions(reference_training_run, tmp_path):
    """Every gradient norm the dump holds to 1e-3, in a fresh process with YNNPACK's fusions
    off (XLA reads its flags once per process)."""
    d = reference_training_run[0]
    env = dict(os.environ)
    env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") + " " + NO_YNN_FLAG).strip()
    env["HIACC_PARITY_DIR"] = str(parity_dir())
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(REPO_ROOT), env.get("PYTHONPATH", "")) if p)
    proc = subprocess.run(
        [sys.executable, str(Path(__file__).with_name("reference_training.py"))],
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
        cwd=tmp_path,
    )
    if proc.returncode != 0 and "xla_cpu_experimental_ynn_fusion_type" in proc.stderr:
        pytest.skip(f"this jaxlib does not know {NO_YNN_FLAG}: {proc.stderr[-300:]}")
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    np.testing.assert_allclose(out["loss"], float(d["train/loss"]), rtol=1e-4)
    checked = 0
    for k in d:
        if k.startswith("train/grad_norm/"):
            key = k[len("train/grad_norm/") :]
            ref = float(d[k])
            err = abs(out["grad_norms"][key] - ref) / ref
            assert err <= 1e-3, f"{key}: gradient norm relative error {err:.3g}"
            checked += 1
    assert checked >= 30


def _tiny_model(**lm_overrides):
    lm = LMConfig(n_iters=1, **lm_overrides)
    return ModelConfig(unet=UNetConfig.compact(16), lm=lm)


def _tiny_inputs():
    rng = np.random.default_rng(0)
    sat = jnp.asarray(rng.uniform(size=(2, 64, 64, 3)).astype(np.float32))
    grd = jnp.asarray(rng.uniform(size=(2, 32, 128, 3)).astype(np.float32))
    K1 = np.array([[72.9, 0, 62.0], [0, 60.3, 15.6], [0, 0, 1]], np.float32)
    K = jnp.asarray(np.broadcast_to(K1, (2, 3, 3)))
    gt = jnp.asarray([[0.1, -0.2, 0.3], [-0.1, 0.05, -0.2]], jnp.float32)
    return sat, grd, K, gt


def test_forward_shapes_and_trainable_damping_reaches_the_lm():
    """The model's ``damping`` parameter is the LM's: a huge heading damping freezes the heading
    (a forward-only check; the gradient through the whole model is the slow test below, the LM's
    damping gradient is tests/test_lm.py's)."""
    cfg = _tiny_model(damping="trainable")
    variables = init_model(cfg, jax.random.key(0))
    assert variables["params"]["damping"].shape == (3,)
    sat, grd, K, _ = _tiny_inputs()
    model = CrossViewLocalizer(cfg)

    def poses_and_pose(params):
        result = model.apply({"params": params}, sat, grd, K)
        return result.poses, result.pose

    forward = jax.jit(poses_and_pose)
    poses, pose = map(np.asarray, forward(variables["params"]))
    assert poses.shape == (2, cfg.lm.n_steps, 3) and np.all(np.isfinite(poses))
    # λ = 10^(−6 + 11·sigmoid(p)) per DoF (lat, lon, heading): a huge heading λ freezes heading
    params = dict(variables["params"])
    params["damping"] = variables["params"]["damping"] + jnp.asarray([0.0, 0.0, 10.0])
    frozen = np.asarray(forward(params)[0])
    assert np.abs(poses[:, 0, 2]).max() > 1e-4
    assert np.abs(frozen[:, :, 2]).max() < 0.01 * np.abs(poses[:, 0, 2]).max()
    assert np.abs(frozen[:, :, :2] - poses[:, :, :2]).max() > 1e-6
    assert pose.shape == (2, 3)
    np.testing.assert_array_equal(pose, poses[:, -1])


@pytest.mark.slow
def test_trainable_damping_gradient_through_the_whole_model():
    cfg = _tiny_model(damping="trainable")
    variables = init_model(cfg, jax.random.key(0))
    sat, grd, K, gt = _tiny_inputs()
    model = CrossViewLocalizer(cfg)

    def loss_fn(params):
        result = model.apply({"params": params}, sat, grd, K)
        return pose_loss(result.poses, gt, cfg.lm)

    loss, grads = jax.jit(jax.value_and_grad(loss_fn))(variables["params"])
    assert np.isfinite(float(loss))
    g = np.asarray(grads["damping"])
    assert np.all(np.isfinite(g)) and np.any(g != 0)
    assert all(np.all(np.isfinite(np.asarray(x))) for x in jax.tree.leaves(grads))


def test_model_config_rejects_levels_the_unet_does_not_compute():
    with pytest.raises(ValueError, match="does not compute"):
        ModelConfig(unet=UNetConfig.compact(16, levels=(0, 1)), lm=LMConfig(levels=(0, 1, 2)))
