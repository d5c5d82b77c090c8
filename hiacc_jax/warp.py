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

For the LM's normal equations, :func:`cell_basis` / :func:`sample_cells` offer a faster form of the
same interpolant: each bilinear cell is stored once, in the difference basis
``(f00, Δx = f10−f00, Δy = f01−f00, Δxy = f11−f10−f01+f00)``, beside the 10 channel inner products
of those four vectors (pose-independent, computed once per map). Every channel sum the LM needs
(``Σ_c a·b`` for ``a, b`` ∈ {value, ∂F/∂u, ∂F/∂v}) is then a 4×4 quadratic form in per-pixel
coefficients, and only the sums against the ground features touch the gathered channels. The
difference basis keeps those forms free of the cancellation that raw corners would suffer where
neighbouring cells are nearly equal.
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
        f00, f10, f01, f11,
        wx1=(x1c - ix) * b, wx0=(ix - x0c) * b, wy1=(y1c - iy), wy0=(iy - y0c),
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


# ----------------------------------------------------------------------------------------------
# Cells in the difference basis (the LM's fast path)

#: (i, j) of the 10 stored inner products of the difference-basis vectors, i <= j.
GRAM_PAIRS = tuple((i, j) for i in range(4) for j in range(i, 4))


class CellMap(NamedTuple):
    """Every bilinear cell of an (H, W, C) map in the difference basis (see module docstring).

    The cell at (y, x) has corners (y, x), (y, x+1), (y+1, x), (y+1, x+1) with the last row and
    column replicated, which is what the clamping of both border rules selects.
    """

    cells: jax.Array  # (H*W, 4, C): f00, Δx, Δy, Δxy
    gram: jax.Array  # (H*W, 10): Σ_c of products of those, in GRAM_PAIRS order


def cell_basis(feat) -> CellMap:
    """The :class:`CellMap` of an (H, W, C) map (pose-independent; compute once per map)."""
    Hm, Wm, C = feat.shape
    p = jnp.pad(feat, ((0, 1), (0, 1), (0, 0)), mode="edge")
    f00, f10, f01, f11 = p[:-1, :-1], p[:-1, 1:], p[1:, :-1], p[1:, 1:]
    basis = (f00, f10 - f00, f01 - f00, (f11 - f10) - (f01 - f00))
    gram = jnp.stack([jnp.sum(basis[i] * basis[j], axis=-1) for i, j in GRAM_PAIRS], axis=-1)
    cells = jnp.stack(basis, axis=2).reshape(Hm * Wm, 4, C)
    return CellMap(cells, gram.reshape(Hm * Wm, 10))


class SampledCells(NamedTuple):
    """Per-point coefficients of value and spatial derivatives in the cell's difference basis."""

    cells: jax.Array  # (N, 4, C) gathered cells
    gram: jax.Array  # (N, 10) their inner products
    q_value: jax.Array  # (N, 4): F = Σ_k q_value[k]·basis_k
    q_du: jax.Array  # (N, 4): ∂F/∂u
    q_dv: jax.Array  # (N, 4): ∂F/∂v
    inside: jax.Array  # (N,) bool


def _to_difference_basis(c00, c10, c01, c11):
    # Σ c_k f_k over the raw corners == Σ q_k basis_k with these q (exact algebra).
    return jnp.stack([c00 + c10 + c01 + c11, c10 + c11, c01 + c11, c11], axis=-1)


def sample_cells(cmap: CellMap, hw: tuple[int, int], uv, border: str = "clean") -> SampledCells:
    """Gather the cells under ``uv`` (N, 2) of a map of size ``hw`` with the weights of ``border``.

    ``Σ_k q_value[k]·cells[:, k]`` equals :func:`bilinear_sample`'s value and the ``q_du``/``q_dv``
    forms :func:`bilinear_sample_with_gradient`'s derivatives (up to float rounding), with the same
    border rule and validity.
    """
    Hm, Wm = hw
    ix, iy, inside, x0c, x1c, y0c, y1c = _cell_coords(Hm, Wm, uv, border)
    b = inside.astype(cmap.cells.dtype)
    wx1, wx0 = (x1c - ix) * b, (ix - x0c) * b
    wy1, wy0 = y1c - iy, iy - y0c
    index = y0c.astype(jnp.int32) * Wm + x0c.astype(jnp.int32)
    cells = cmap.cells[index]
    gram = cmap.gram[index]
    q_value = _to_difference_basis(wx1 * wy1, wx0 * wy1, wx1 * wy0, wx0 * wy0)
    q_du = _to_difference_basis(-wy1 * b, wy1 * b, -wy0 * b, wy0 * b)
    q_dv = _to_difference_basis(-wx1, -wx0, wx1, wx0)
    return SampledCells(cells, gram, q_value, q_du, q_dv, inside)


def quadratic_form(gram, qa, qb):
    """Σ_c a·b per point, for a = Σ qa_k basis_k and b = Σ qb_k basis_k: (N,) from (N, 10), (N, 4)."""
    total = 0.0
    for n, (i, j) in enumerate(GRAM_PAIRS):
        term = qa[:, i] * qb[:, j]
        if i != j:
            term = term + qa[:, j] * qb[:, i]
        total = total + gram[:, n] * term
    return total
