"""Tests of hiacc_jax.models.conv: the blocked weight gradient against XLA's, in both layouts."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hiacc_jax.config import UNetConfig
from hiacc_jax.models.conv import blocked_weight_grad, conv3x3, resolve_weight_grad
from hiacc_jax.models.unet import FeatureExtractor, init_feature_extractor


def _arrays(layout, n, h, w, ci, co, seed=0, dtype=jnp.float32):
    k = jax.random.split(jax.random.key(seed), 3)
    xs = (n, ci, h, w) if layout == "NCHW" else (n, h, w, ci)
    gs = (n, co, h, w) if layout == "NCHW" else (n, h, w, co)
    x = jax.random.normal(k[0], xs, dtype)
    kernel = (0.2 * jax.random.normal(k[1], (3, 3, ci, co))).astype(dtype)
    g = jax.random.normal(k[2], gs, dtype)
    return x, kernel, g


def _vjp(method, layout):
    def f(x, kernel, g):
        y, pull = jax.vjp(lambda a, b: conv3x3(a, b, layout, weight_grad=method), x, kernel)
        return (y, *pull(g))

    return jax.jit(f)


@pytest.mark.parametrize("layout", ["NCHW", "NHWC"])
@pytest.mark.parametrize(
    "n, h, w, ci, co",
    [(1, 8, 8, 3, 4), (2, 13, 7, 5, 6), (3, 1, 5, 2, 2), (1, 20, 9, 16, 1), (2, 16, 24, 8, 8)],
)
def test_blocked_matches_xla_values_input_and_weight_gradients(layout, n, h, w, ci, co):
    """Same output and input gradient bit for bit (both are XLA's); the weight gradient equal up
    to summation order, also for heights that are not a multiple of the block (13, 1, 20)."""
    x, kernel, g = _arrays(layout, n, h, w, ci, co, seed=h * w)
    y_a, dx_a, dw_a = _vjp("xla", layout)(x, kernel, g)
    y_b, dx_b, dw_b = _vjp("blocked", layout)(x, kernel, g)
    np.testing.assert_array_equal(np.asarray(y_a), np.asarray(y_b))
    np.testing.assert_array_equal(np.asarray(dx_a), np.asarray(dx_b))
    np.testing.assert_allclose(np.asarray(dw_b), np.asarray(dw_a), rtol=2e-5, atol=2e-5)


@pytest.mark.parametrize("layout", ["NCHW", "NHWC"])
def test_blocked_weight_gradient_is_the_explicit_sum(layout):
    """dW[dy, dx, i, o] = sum over n, y, x of xpad[n, y + dy, x + dx, i] * g[n, y, x, o], in
    float64 by numpy, with several block sizes (one row, a partial last block, one block)."""
    x, _, g = _arrays(layout, 2, 7, 5, 3, 2, seed=3)
    xn, gn = np.asarray(x, np.float64), np.asarray(g, np.float64)
    if layout == "NCHW":
        xn, gn = xn.transpose(0, 2, 3, 1), gn.transpose(0, 2, 3, 1)
    xp = np.pad(xn, ((0, 0), (1, 1), (1, 1), (0, 0)))
    want = np.zeros((3, 3, 3, 2))
    for dy in range(3):
        for dx in range(3):
            want[dy, dx] = np.einsum("nyxi,nyxo->io", xp[:, dy : dy + 7, dx : dx + 5], gn)
    for rows in (1, 3, 7, 64):
        got = blocked_weight_grad(x, g, layout, rows=rows)
        assert got.dtype == jnp.float32
        np.testing.assert_allclose(np.asarray(got), want, rtol=1e-5, atol=1e-5)


def test_bfloat16_weight_gradient_accumulates_in_float32():
    """In bfloat16 the blocked gradient (float32 accumulation, one rounding at the end) is at
    least as close to the float32 gradient as XLA's bfloat16 one."""
    x, kernel, g = _arrays("NCHW", 2, 32, 32, 16, 16, seed=5)
    _, _, dw32 = _vjp("xla", "NCHW")(x, kernel, g)
    lo = [a.astype(jnp.bfloat16) for a in (x, kernel, g)]
    _, _, dw_xla = _vjp("xla", "NCHW")(*lo)
    _, _, dw_blk = _vjp("blocked", "NCHW")(*lo)
    assert dw_blk.dtype == jnp.bfloat16
    err = lambda d: float(jnp.max(jnp.abs(d.astype(jnp.float32) - dw32)))  # noqa: E731
    assert err(dw_blk) <= err(dw_xla) * 1.01


def test_resolve_and_argument_errors():
    assert resolve_weight_grad("xla") == "xla"
    assert resolve_weight_grad("blocked") == "blocked"
    cpu = jax.default_backend() == "cpu"
    assert resolve_weight_grad("auto") == ("blocked" if cpu else "xla")
    assert resolve_weight_grad("auto", 64, 64) == ("blocked" if cpu else "xla")
    assert resolve_weight_grad("auto", 48, 16) == "xla"  # the CPU scale's widest layer
    assert resolve_weight_grad("auto", 256, 1) == "xla"  # a confidence head
    with pytest.raises(ValueError, match="weight_grad must be one of"):
        resolve_weight_grad("fast")
    x, kernel, g = _arrays("NHWC", 1, 4, 4, 2, 3)
    with pytest.raises(ValueError, match="layout must be NHWC or NCHW"):
        conv3x3(x, kernel, "HWCN")
    with pytest.raises(ValueError, match="3x3 kernel"):
        conv3x3(x, kernel[:2], "NHWC")
    with pytest.raises(ValueError, match="do not match"):
        blocked_weight_grad(x, g[:, :3], "NHWC")
    with pytest.raises(ValueError, match="conv_weight_grad must be one of"):
        UNetConfig(conv_weight_grad="fast")


@pytest.mark.parametrize("layout", ["NCHW", "NHWC"])
def test_unet_gradients_agree_between_weight_gradient_methods(layout):
    """Both U-Nets' parameter gradients of a feature loss: "blocked" == "xla" to float32
    tolerance, also under jax.checkpoint (remat)."""
    base = UNetConfig.compact(divisor=8, layout=layout)
    variables = init_feature_extractor(base, jax.random.key(0))
    sat = jax.random.uniform(jax.random.key(1), (2, 32, 32, 3))
    grd = jax.random.uniform(jax.random.key(2), (2, 16, 64, 3))
    grads = {}
    for method in ("xla", "blocked"):
        net = FeatureExtractor(dataclasses.replace(base, conv_weight_grad=method))

        def loss(p, net=net):
            s, g = net.apply(p, sat, grd)
            return sum(jnp.sum(f * jnp.cos(3.0 * f)) for f in s.feats + g.feats) + sum(
                jnp.sum(c) for c in s.confs + g.confs
            )

        grads[method] = jax.jit(jax.grad(jax.checkpoint(loss)))(variables)
    flat_a = jax.tree.leaves_with_path(grads["xla"])
    flat_b = jax.tree.leaves(grads["blocked"])
    for (path, a), b in zip(flat_a, flat_b, strict=True):
        scale = float(jnp.max(jnp.abs(a))) + 1e-12
        np.testing.assert_allclose(
            np.asarray(b) / scale, np.asarray(a) / scale, atol=1e-5, err_msg=str(path)
        )
