"""Pure bilinear sampling of channels-last feature maps, with validity masks (spec §6.2).

Coordinates are in pixels of the sampled map, integer = pixel centre (no [-1, 1] normalisation).
Two border rules:

* ``"reference"`` — the authors' ``jacobian.grid_sample``: the four corners are clamped to the map
  *before* the weights are formed, the value is exactly 0 outside ``[0, W−1] × [0, H−1]``, and
  (a quirk) exactly 0 on the last row and column, where clamping collapses the cell.
* ``"clean"`` — the same validity region, but the cell is chosen inside the map
  (``x0 ∈ [0, W−2]``), so the last row and column interpolate normally.

Floors are constants for differentiation (as in the reference); values and their spatial
derivatives are plain JAX, so reverse-mode differentiation through them (w.r.t. the map and the
coordinates) is exact.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

BORDER_RULES = ("reference", "clean")


class Corners(NamedTuple):
    """The four gathered corners and the bilinear cell coordinates of N sample points."""

    f00: jax.Array  # (N, C) at (y0, x0)
    f10: jax.Array  # (N, C) at (y0, x1)
    f01: jax.Array  # (N, C) at (y1, x0)
    f11: jax.Array  # (N, C) at (y1, x1)
    wx1: jax.Array  # (N,) x1 - ix  (weight of the x0 column)
    wx0: jax.Array  # (N,) ix - x0  (weight of the x1 column)
    wy1: jax.Array  # (N,) y1 - iy
    wy0: jax.Array  # (N,) iy - y0
    inside: jax.Array  # (N,) bool


def _cell_coords(Hm: int, Wm: int, uv, border: str):
    """Clamped corner indices and unmasked floor-based coordinates of N points (both rules)."""
    if border not in BORDER_RULES:
        raise ValueError(f"unknown border rule {border!r}; use one of {BORDER_RULES}")
    ix, iy = uv[:, 0], uv[:, 1]
    inside = (ix >= 0) & (ix <= Wm - 1) & (iy >= 0) & (iy <= Hm - 1)
    # A NaN coordinate is "outside"; keep it out of the index arithmetic.
    ix = jnp.where(inside, ix, 0.0)
    iy = jnp.where(inside, iy, 0.0)
    x0 = jax.lax.stop_gradient(jnp.floor(ix))
    y0 = jax.lax.stop_gradient(jnp.floor(iy))
    if border == "reference":
        x0c = jnp.clip(x0, 0, Wm - 1)
        x1c = jnp.clip(x0 + 1, 0, Wm - 1)
        y0c = jnp.clip(y0, 0, Hm - 1)
        y1c = jnp.clip(y0 + 1, 0, Hm - 1)
    else:
        x0c = jnp.clip(x0, 0, max(Wm - 2, 0))
        y0c = jnp.clip(y0, 0, max(Hm - 2, 0))
        x1c = jnp.minimum(x0c + 1, Wm - 1)
        y1c = jnp.minimum(y0c + 1, Hm - 1)
    return ix, iy, inside, x0c, x1c, y0c, y1c


def _corners(feat, uv, border: str) -> Corners:
    Hm, Wm = feat.shape[0], feat.shape[1]
    ix, iy, inside, x0c, x1c, y0c, y1c = _cell_coords(Hm, Wm, uv, border)
    xi0, xi1 = x0c.astype(jnp.int32), x1c.astype(jnp.int32)
    yi0, yi1 = y0c.astype(jnp.int32), y1c.astype(jnp.int32)
    b = inside.astype(feat.dtype)
    flat = feat.reshape(Hm * Wm, -1)
    f00 = flat[yi0 * Wm + xi0]
    f10 = flat[yi0 * Wm + xi1]
    f01 = flat[yi1 * Wm + xi0]
    f11 = flat[yi1 * Wm + xi1]
    return Corners(
        f00,
        f10,
        f01,
        f11,
        wx1=(x1c - ix) * b,
        wx0=(ix - x0c) * b,
        wy1=(y1c - iy),
        wy0=(iy - y0c),
        inside=inside,
    )


def _value(c: Corners):
    return (
        (c.wx1 * c.wy1)[:, None] * c.f00
        + (c.wx0 * c.wy1)[:, None] * c.f10
        + (c.wx1 * c.wy0)[:, None] * c.f01
        + (c.wx0 * c.wy0)[:, None] * c.f11
    )


def bilinear_sample(feat, uv, border: str = "clean"):
    """Sample a channels-last map at pixel coordinates.

    Args:
      feat: (Hm, Wm, C) map (features, confidences or an image).
      uv: (..., 2) sample positions ``(u, v)`` = (column, row) in map pixels.
      border: ``"reference"`` or ``"clean"`` (module docstring).
    Returns:
      values (..., C), zero where invalid; valid (...) bool: inside the map.
    """
    lead = uv.shape[:-1]
    c = _corners(feat, uv.reshape(-1, 2), border)
    return _value(c).reshape(*lead, feat.shape[-1]), c.inside.reshape(lead)


def bilinear_sample_with_gradient(feat, uv, border: str = "clean"):
    """Values and spatial derivatives of the bilinear interpolant from one gather of the corners.

    With the cell held fixed (spec §6.2):
    ``∂F/∂u = (y1−v)(f10−f00) + (v−y0)(f11−f01)``, ``∂F/∂v = (x1−u)(f01−f00) + (u−x0)(f11−f10)``,
    both zero outside the map.

    Returns:
      values (..., C), dF_du (..., C), dF_dv (..., C), valid (...).
    """
    lead = uv.shape[:-1]
    C = feat.shape[-1]
    c = _corners(feat, uv.reshape(-1, 2), border)
    b = c.inside.astype(feat.dtype)[:, None]
    if border == "reference":
        # Σ_corners (∂w/∂u)·f in the reference's order, for bit-identical derivatives.
        wy1, wy0 = c.wy1[:, None], c.wy0[:, None]
        wx1, wx0 = c.wx1[:, None], c.wx0[:, None]
        dfu = -wy1 * c.f00 + wy1 * c.f10 - wy0 * c.f01 + wy0 * c.f11
        dfv = -wx1 * c.f00 - wx0 * c.f10 + wx1 * c.f01 + wx0 * c.f11
    else:
        dfu = c.wy1[:, None] * (c.f10 - c.f00) + c.wy0[:, None] * (c.f11 - c.f01)
        dfv = c.wx1[:, None] * (c.f01 - c.f00) + c.wx0[:, None] * (c.f11 - c.f10)
    return (
        _value(c).reshape(*lead, C),
        (dfu * b).reshape(*lead, C),
        dfv.reshape(*lead, C),  # wx* already carry the inside mask
        c.inside.reshape(lead),
    )
