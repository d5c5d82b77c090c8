"""Bilinear sampler: values, masks, border rules, derivatives, NaN safety."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hiacc_jax import warp


def numpy_bilinear(img, u, v):
    """Independent textbook bilinear interpolation (valid for 0 <= u <= W-1, 0 <= v <= H-1)."""
    H, W = img.shape[:2]
    x0 = min(int(np.floor(u)), W - 2)
    y0 = min(int(np.floor(v)), H - 2)
    a, b = u - x0, v - y0
    return (
        (1 - a) * (1 - b) * img[y0, x0]
        + a * (1 - b) * img[y0, x0 + 1]
        + (1 - a) * b * img[y0 + 1, x0]
        + a * b * img[y0 + 1, x0 + 1]
    )


@pytest.fixture
def image():
    return np.random.default_rng(0).standard_normal((7, 9, 5)).astype(np.float32)


def test_interior_values_match_a_textbook_bilinear(image):
    rng = np.random.default_rng(1)
    uv = np.c_[rng.uniform(0, 8, 40), rng.uniform(0, 6, 40)].astype(np.float32)
    for border in ("clean", "reference"):
        vals, valid = warp.bilinear_sample(jnp.asarray(image), jnp.asarray(uv), border)
        expected = np.stack([numpy_bilinear(image, u, v) for u, v in uv])
        np.testing.assert_allclose(np.asarray(vals), expected, rtol=1e-5, atol=1e-5)
        assert np.asarray(valid).all()


def test_integer_positions_return_the_pixel(image):
    uv = jnp.asarray([[3.0, 2.0], [0.0, 0.0], [8.0, 6.0], [8.0, 3.0]])
    clean, _ = warp.bilinear_sample(jnp.asarray(image), uv, "clean")
    np.testing.assert_allclose(np.asarray(clean), image[[2, 0, 6, 3], [3, 0, 8, 8]], rtol=1e-6)
    ref, valid = warp.bilinear_sample(jnp.asarray(image), uv, "reference")
    # The reference quirk: exactly 0 on the last row/column although the point is inside.
    np.testing.assert_allclose(np.asarray(ref[:2]), image[[2, 0], [3, 0]], rtol=1e-6)
    assert np.all(np.asarray(ref[2:]) == 0) and np.asarray(valid).all()


def test_outside_and_nan_positions_are_zero_and_invalid(image):
    uv = jnp.asarray(
        [[-0.01, 2.0], [8.01, 2.0], [3.0, -1.0], [3.0, 6.5], [np.nan, 1.0], [1.0, np.inf]]
    )
    for border in ("clean", "reference"):
        vals, valid = warp.bilinear_sample(jnp.asarray(image), uv, border)
        assert not np.asarray(valid).any()
        assert np.all(np.asarray(vals) == 0)
        # No NaN gradient either, with respect to the map or the positions.
        g_img, g_uv = jax.grad(
            lambda f, p, border=border: jnp.sum(warp.bilinear_sample(f, p, border)[0]),
            argnums=(0, 1),
        )(jnp.asarray(image), uv)
        assert np.all(np.isfinite(np.asarray(g_img))) and np.all(np.isfinite(np.asarray(g_uv)))


def test_spatial_derivatives_match_autodiff_and_finite_differences(image):
    rng = np.random.default_rng(2)
    uv = jnp.asarray(np.c_[rng.uniform(0.1, 7.9, 20), rng.uniform(0.1, 5.9, 20)].astype(np.float32))
    for border in ("clean", "reference"):
        vals, dfu, dfv, valid = warp.bilinear_sample_with_gradient(jnp.asarray(image), uv, border)
        plain, _ = warp.bilinear_sample(jnp.asarray(image), uv, border)
        np.testing.assert_allclose(np.asarray(vals), np.asarray(plain), rtol=1e-6)
        jac = jax.jacfwd(
            lambda p, border=border: warp.bilinear_sample(jnp.asarray(image), p, border)[0]
        )(uv)  # (N,C,N,2)
        diag = np.stack([np.asarray(jac[i, :, i, :]) for i in range(uv.shape[0])])  # (N, C, 2)
        np.testing.assert_allclose(np.asarray(dfu), diag[..., 0], rtol=1e-4, atol=1e-5)
        np.testing.assert_allclose(np.asarray(dfv), diag[..., 1], rtol=1e-4, atol=1e-5)
        eps = 1e-3
        fd_u = (
            np.asarray(
                warp.bilinear_sample(jnp.asarray(image), uv + jnp.asarray([eps, 0.0]), border)[0]
            )
            - np.asarray(
                warp.bilinear_sample(jnp.asarray(image), uv - jnp.asarray([eps, 0.0]), border)[0]
            )
        ) / (2 * eps)
        np.testing.assert_allclose(np.asarray(dfu), fd_u, rtol=2e-2, atol=2e-2)


def test_gradient_with_respect_to_the_map_is_the_bilinear_weights():
    img = jnp.zeros((4, 4, 1))
    uv = jnp.asarray([[1.25, 2.5]])
    g = jax.grad(lambda f: warp.bilinear_sample(f, uv, "clean")[0].sum())(img)[..., 0]
    expected = np.zeros((4, 4))
    expected[2, 1], expected[2, 2], expected[3, 1], expected[3, 2] = (
        0.75 * 0.5,
        0.25 * 0.5,
        0.75 * 0.5,
        0.25 * 0.5,
    )
    np.testing.assert_allclose(np.asarray(g), expected, rtol=1e-6)


def test_any_channel_count_and_leading_shape():
    img = jnp.asarray(np.arange(4 * 5, dtype=np.float32).reshape(4, 5, 1))
    uv = jnp.full((2, 3, 2), 1.5)
    vals, valid = warp.bilinear_sample(img, uv)
    assert vals.shape == (2, 3, 1) and valid.shape == (2, 3)
    np.testing.assert_allclose(np.asarray(vals), 0.25 * (6 + 7 + 11 + 12))


def test_unknown_border_rule_is_rejected(image):
    with pytest.raises(ValueError, match="border"):
        warp.bilinear_sample(jnp.asarray(image), jnp.zeros((1, 2)), "wrap")
