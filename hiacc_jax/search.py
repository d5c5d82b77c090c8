"""Dense pose search over the whole search region: one cross-correlation per heading.

The cost searched is the LM's own level cost (:func:`hiacc_jax.lm.normal_equations`, renormalised):

    cost(ξ) = Σ_p w_p (m_p‖v_p‖²/N_s − 2⟨v_p, g_p⟩/√N_s + ‖g_p‖²),    N_s = Σ_p m_p‖v_p‖²,

with ``v_p`` the bilinear sample of the satellite features ``F`` (A, A, C) at ``uv_p(ξ)``, ``m_p``
the below-horizon mask of the used rows, ``g_p`` the re-normalised ground features, ``w_p`` the
residual weight (1, or the ground confidence). With ``w ≡ 1`` it is ``2 − 2·cos(v, g)``.

Translation is a shift. For a fixed heading ``h``,
:func:`hiacc_jax.geometry.sat_uv_from_ground_points` gives
``uv_p(h, lon, lat) = uv_p(h, 0, 0) + t`` with ``t = Pose.camera_px − origin`` (tile pixels of
the level): every sample point moves rigidly. Write ``a_p = ⌊uv_p(h, 0, 0)⌋`` (the anchor cell),
``b_pδ`` its four bilinear weights for the corner offsets ``δ ∈ {0, 1}²``. For an integer ``t``
the sampler of :mod:`hiacc_jax.warp` (``"clean"`` rule) returns

    v_p(t) = [a_p + t ∈ R] Σ_δ b_pδ F(a_p + δ + t),     R = [0, A−2]²

(a point is inside the map iff its whole cell is; exact except for a point lying exactly on the
last row or column, a measure-zero case). Hence, for every ``t`` at once,

    X(t)   = Σ_p ⟨v_p, w_p g_p⟩ = Σ_δ Σ_y ⟨F_δ(y + t), S_δ(y)⟩,
             F_δ(y) = F(y + δ)·[y ∈ R],  S_δ(y) = Σ_{p: a_p = y} b_pδ w_p g_p      (anchor splats)
    N_s(t) = Σ_{δ ≤ δ'} Σ_y B_δδ'(y + t) Q_δδ'(y),
             B_δδ'(y) = ⟨F(y + δ), F(y + δ')⟩·[y ∈ R],
             Q_δδ'(y) = (2 − [δ = δ']) Σ_{p: a_p = y} m_p b_pδ b_pδ'           (10 scalar maps)
    n(t)   = Σ_y [y + t ∈ R] Σ_{p: a_p = y} m_p                                 (valid pixels)

and ``Σ_p w_p m_p ‖v_p‖²`` the same way with ``w_p m_p`` in ``Q``. Each is a cross-correlation,
computed with real FFTs (``jnp.fft.rfft2``, zero-padded to avoid wrap-around); the satellite side
is transformed once per sample, the ground side once per heading. ``exact_border=False`` replaces
the four anchor splats by ONE ordinary bilinear splat ``S = Σ_δ S_δ(· − δ)`` correlated with the
zero-padded map (4× fewer C-channel FFTs): exact for every point whose cell is inside the map or
entirely outside it; a point in the one-pixel band just outside the map contributes its partial
interpolant ``Σ_{δ inside} b_pδ F`` where the LM gives 0 (the error is measured in the tests and
the benchmark).

Sub-pixel steps: ``SearchConfig.subpixel = k`` adds the offsets ``(i, j)/k`` to ``uv_p(h, 0, 0)``
before splatting, so the translation grid is ``n + f/k`` (``k²`` correlations per heading, each
exact). Headings: a grid ``(i − n//2)·heading_step_deg`` covering ``±rotation_range_deg``.

Every grid pose carries its metric ``Pose`` (``Pose.from_camera_px``, lon/lat in the camera's
heading frame); poses outside the search region (``|lon| ≤ shift_range_lon_m``, ``|lat| ≤
shift_range_lat_m``, ``|heading| ≤ rotation_range_deg`` of the LMConfig) or whose footprint has no
valid pixel (or projects only zero features) get cost ``+inf``, never NaN.

Everything is for ONE sample and ``vmap``-able / jittable; grid sizes are static (from
``SearchConfig.grid_extent_m`` when the tile extent is traced).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from hiacc_jax import constants, geometry, lm
from hiacc_jax.config import LMConfig
from hiacc_jax.pose import Pose

#: Corner offsets (δu, δv) of the bilinear cell, in the order of warp.Corners: 00, 10, 01, 11.
CORNERS = ((0, 0), (1, 0), (0, 1), (1, 1))
#: Unordered corner pairs (δ, δ') of the denominator.
CORNER_PAIRS = tuple((i, j) for i in range(4) for j in range(i, 4))


@dataclass(frozen=True)
class SearchConfig:
    """Static settings of the dense search (hashable; pass to jit as static).

    Attributes:
      level: feature level searched (an index into the feature lists; default 0, the coarsest:
        one cell ≈ 1.57 m on KITTI's 64² map).
      heading_step_deg: heading grid step, degrees.
      subpixel: translation step = ``1/subpixel`` cell of the level (``k²`` correlations/heading).
      chunk: (heading, sub-offset) slices per ``lax.map`` batch (memory bound); 0 = all at once.
        Default 1: measured fastest on the 2-core CPU (level 0, full resolution: 0.21 s and
        35 MiB temp at 1, 0.42 s / 301 MiB at 8, 0.54 s / 414 MiB all at once).
      exact_border: four anchor splats (the LM's cost exactly) or one bilinear splat (default;
        approximate only for points in the one-cell band outside the map, module docstring; 4×
        fewer C-channel FFTs: 0.65 s vs 4.5 s at level 0, full resolution, on the 2-core CPU).
        The refinement that follows uses the exact LM cost either way.
      top_k: candidates (:func:`top_k_minima`) refined by
        :func:`~hiacc_jax.refine.search_and_refine`.
      nms_radius_m, nms_radius_deg: non-maximum suppression box half-sizes in lon/lat metres and
        heading degrees (candidates closer than both are the same minimum).
      grid_extent_m: tile side (m) used to size the static translation grid when the actual
        extent is traced (a concrete ``sat_extent_m`` is used as given).
      spread_tol: degenerate if the finite costs span less than this.
      contrast_tol: degenerate if the satellite map's RMS deviation from its mean feature is below
        this fraction of its RMS norm (a blank or constant tile).
    """

    level: int = 0
    heading_step_deg: float = 1.0
    subpixel: int = 1
    chunk: int = 1
    exact_border: bool = False
    top_k: int = 3
    nms_radius_m: float = 5.0
    nms_radius_deg: float = 10.0
    grid_extent_m: float = constants.KITTI_SAT_EXTENT_M
    spread_tol: float = 1e-4
    contrast_tol: float = 1e-3

    def __post_init__(self):
        if self.heading_step_deg <= 0:
            raise ValueError(
                f"SearchConfig.heading_step_deg must be > 0, got {self.heading_step_deg}"
            )
        if self.subpixel < 1 or self.chunk < 0 or self.top_k < 1:
            raise ValueError(
                f"SearchConfig needs subpixel >= 1, chunk >= 0, top_k >= 1; got {self.subpixel}, "
                f"{self.chunk}, {self.top_k}"
            )
        if self.nms_radius_m < 0 or self.nms_radius_deg < 0:
            raise ValueError("SearchConfig NMS radii must be >= 0")


class DenseCost(NamedTuple):
    """The cost volume of one sample; axes ``(heading, v, u)`` = (heading, tile row, tile column)
    of the searched level (rows ≈ −lat, columns ≈ +lon at heading 0)."""

    cost: jax.Array  # (n_h, n_t, n_t) LM level cost; +inf where not valid
    valid: jax.Array  # (n_h, n_t, n_t) bool: in the region, some valid pixel, nonzero features
    grid: Pose  # fields (n_h, n_t, n_t): lon_m, lat_m, heading_deg of every cell
    n_valid: jax.Array  # (n_h, n_t, n_t) valid used ground pixels (float, rounded)
    heading_deg: jax.Array  # (n_h,) heading axis
    shift_px: jax.Array  # (n_t,) translation axis (cells of the level, both u and v)
    sat_contrast: jax.Array  # () RMS deviation / RMS norm of the satellite features


def heading_axis_deg(lm_cfg: LMConfig, search_cfg: SearchConfig) -> np.ndarray:
    """The heading grid (degrees, static): ``(i − n//2)·step`` covering ``±rotation_range_deg``;
    ``[0]`` when the heading is fixed."""
    if not lm_cfg.active_dofs[2]:
        return np.zeros(1, np.float32)
    half = int(math.floor(lm_cfg.rotation_range_deg / search_cfg.heading_step_deg + 1e-9))
    return (np.arange(-half, half + 1) * search_cfg.heading_step_deg).astype(np.float32)


def max_shift_px(lm_cfg: LMConfig, meters_per_pixel: float, headings_deg) -> int:
    """Largest |Δu| or |Δv| (cells, rounded up) of a pose in the region over the heading grid."""
    h = np.deg2rad(np.asarray(headings_deg, np.float64))
    c, s = np.abs(np.cos(h)), np.abs(np.sin(h))
    r = np.max(np.maximum(
        lm_cfg.shift_range_lon_m * c + lm_cfg.shift_range_lat_m * s,
        lm_cfg.shift_range_lon_m * s + lm_cfg.shift_range_lat_m * c,
    ))
    return int(math.ceil(r / meters_per_pixel - 1e-6))


def _fft_size(n: int) -> int:
    """The smallest m ≥ n whose prime factors are 2, 3, 5."""
    m = n
    while True:
        k = m
        for p in (2, 3, 5):
            while k % p == 0:
                k //= p
        if k == 1:
            return m
        m += 1


def _static_float(x):
    try:
        return float(x)
    except (TypeError, jax.errors.ConcretizationTypeError, jax.errors.TracerArrayConversionError):
        return None


def _sat_transforms(F, N: int, exact: bool):
    """FFTs of the satellite-side maps on the padded grid (index i ↔ map coordinate i − 1).

    Returns ``(F̂ (D, C, N, N//2+1), B̂ (12, N, N//2+1))``: ``D`` = 4 corner-shifted, R-masked maps
    (exact) or 1 zero-padded map; ``B`` = the 10 corner-pair products (R-masked, or over the
    zero-padded band), the indicator of ``R``, and the indicator of the anchors whose samples
    the correlation counts (``R`` exact; ``R`` and its one-cell band otherwise: the ground
    energy of ``LMConfig.overlap_norm`` is taken over the same points as the correlation).
    """
    A, _, C = F.shape
    Fz = jnp.pad(F, ((1, 1), (1, 1), (0, 0)))  # Fz[k] = F(k − 1), k ∈ [0, A + 1]

    def on_grid(block, start):
        out = jnp.zeros((N, N) + block.shape[2:], F.dtype)
        return jax.lax.dynamic_update_slice(out, block, (start, start) + (0,) * (block.ndim - 2))

    if exact:
        # F_δ(y) = F(y + δ)[y ∈ R], y = i − 1 ∈ [0, A − 2] -> i ∈ [1, A − 1].
        shifted = [F[dv:dv + A - 1, du:du + A - 1] for du, dv in CORNERS]
        maps = [on_grid(s, 1) for s in shifted]
        pairs = [on_grid(jnp.sum(shifted[i] * shifted[j], -1), 1) for i, j in CORNER_PAIRS]
    else:
        maps = [on_grid(F, 1)]
        # y ∈ [−1, A − 1] -> i ∈ [0, A]; F_zp(y + δ) = Fz[i + δ].
        zp = [Fz[dv:dv + A + 1, du:du + A + 1] for du, dv in CORNERS]
        pairs = [on_grid(jnp.sum(zp[i] * zp[j], -1), 0) for i, j in CORNER_PAIRS]
    inside_r = on_grid(jnp.ones((A - 1, A - 1), F.dtype), 1)
    counted = inside_r if exact else on_grid(jnp.ones((A + 1, A + 1), F.dtype), 0)
    Fm = jnp.stack(maps).transpose(0, 3, 1, 2)  # (D, C, N, N)
    Bm = jnp.stack(pairs + [inside_r, counted])  # (12, N, N)
    return jnp.fft.rfft2(Fm), jnp.fft.rfft2(Bm)


def _splat(uv, g_w, m, mw, T: int, N: int, exact: bool, use_weights: bool, g_sq=None):
    """Ground-side maps of one point set on the padded grid (index j ↔ anchor coordinate j − 1 − T).

    uv (P, 2) sample points at zero translation; g_w (P, C) ground features × weights; m (P,) used
    mask; mw (P,) mask × weight; g_sq (P,) the ground features' squared norms
    (``LMConfig.overlap_norm``; None: not needed). Returns ``(S (D, C, N, N), Q (K, N, N))``,
    ``K`` = 11 (+10 with weights, then +1 or +2 with ``g_sq``): the 10 corner-pair maps, the count
    map, the weighted pair maps, then the energy maps ``m·g_sq`` (and ``mw·g_sq``).
    """
    P, C = g_w.shape
    A_max = N  # anchors beyond the window can never be valid: they are dropped
    finite = jnp.all(jnp.isfinite(uv), -1) & (m > 0)
    uv = jnp.where(finite[:, None], uv, -1e6)
    uv = jnp.clip(uv, -4.0 * A_max, 4.0 * A_max)
    a = jnp.floor(uv)
    fr = uv - a
    j = a.astype(jnp.int32) + 1 + T  # (P, 2) window index of the anchor (u, v)
    fu, fv = fr[:, 0], fr[:, 1]
    b = jnp.stack([(1 - fu) * (1 - fv), fu * (1 - fv), (1 - fu) * fv, fu * fv], -1)  # (P, 4)

    def scatter(idx_u, idx_v, values):
        """Scatter-add values (P, K) at (idx_v, idx_u) into (K, N, N); out-of-window dropped."""
        ok = finite & (idx_u >= 0) & (idx_u < N) & (idx_v >= 0) & (idx_v < N)
        flat = jnp.where(ok, idx_v * N + idx_u, 0)
        vals = values * ok[:, None].astype(values.dtype)
        out = jax.ops.segment_sum(vals, flat, num_segments=N * N)  # (N², K)
        return out.T.reshape(values.shape[1], N, N)

    ju, jv = j[:, 0], j[:, 1]
    if exact:
        S = jnp.stack([scatter(ju, jv, b[:, k:k + 1] * g_w) for k in range(4)])
    else:
        S = sum(
            scatter(ju + du, jv + dv, b[:, k:k + 1] * g_w) for k, (du, dv) in enumerate(CORNERS)
        )[None]
    pair_w = [(1.0 if i == k else 2.0) * b[:, i] * b[:, k] for i, k in CORNER_PAIRS]
    scal = [pw * m for pw in pair_w] + [m]
    if use_weights:
        scal += [pw * mw for pw in pair_w]
    if g_sq is not None:
        scal += [m * g_sq] + ([mw * g_sq] if use_weights else [])
    Q = scatter(ju, jv, jnp.stack(scal, -1))
    return S, Q


def dense_cost(sat_feat, grd_feat, K_image, grd_image_hw, sat_extent_m, lm_cfg: LMConfig,
               search_cfg: SearchConfig, grd_conf=None) -> DenseCost:
    """The LM's level cost at every pose of the search grid (one sample).

    Args:
      sat_feat: (A, A, C) satellite features of the searched level, the tile rotated so the prior
        heading points along +u (channels last).
      grd_feat: (H, W, C) ground features of the same level.
      K_image: (3, 3) intrinsics of the ground image of size ``grd_image_hw`` (static (H, W)).
      sat_extent_m: tile side in metres (scalar; may be traced, see ``SearchConfig.grid_extent_m``).
      lm_cfg: the LMConfig (ranges, border, row crop, intrinsics, renormalisation, confidence).
      search_cfg: :class:`SearchConfig`.
      grd_conf: (H, W, 1) ground confidences when ``lm_cfg.use_confidence``.
    Returns:
      :class:`DenseCost`.
    """
    if not lm_cfg.renormalize:
        raise ValueError("dense_cost needs LMConfig.renormalize=True (the correlation form)")
    if lm_cfg.border != "clean":
        raise ValueError("dense_cost implements the 'clean' border rule only")
    inp = lm.prepare_level(sat_feat, grd_feat, K_image, grd_image_hw, sat_extent_m, lm_cfg,
                           grd_conf)
    F = inp.sat_feat
    A, _, C = F.shape
    dtype = jnp.promote_types(F.dtype, jnp.float32)
    F = F.astype(dtype)
    headings = heading_axis_deg(lm_cfg, search_cfg)
    ext = _static_float(sat_extent_m)
    mpp_grid = (ext if ext is not None else search_cfg.grid_extent_m) / A
    T = max_shift_px(lm_cfg, mpp_grid, headings)
    N = _fft_size(A + 2 * T + 2)
    k = search_cfg.subpixel
    exact = search_cfg.exact_border
    use_w = lm_cfg.use_confidence

    P = inp.xyz_cam.shape[0] * inp.xyz_cam.shape[1]
    xyz = inp.xyz_cam.reshape(P, 3).astype(dtype)
    m = inp.below_horizon.reshape(P).astype(dtype)
    w = inp.grd_weight.reshape(P).astype(dtype)
    g = inp.grd_feat.reshape(P, C).astype(dtype)
    g_w = g * w[:, None]
    g_sq = inp.grd_sq.reshape(P).astype(dtype)
    g_sq_w = jnp.sum(w * g_sq)
    overlap = lm_cfg.overlap_norm
    mpp = inp.meters_per_pixel.astype(dtype)

    F_hat, B_hat = _sat_transforms(F, N, exact)
    n_pair = len(CORNER_PAIRS)
    idx = (np.arange(-T, T + 1) - T) % N  # correlation lag of each integer shift

    def one_slice(x):
        heading_rad, off_u, off_v = x[0], x[1], x[2]
        pose_m = jnp.stack([jnp.zeros((), dtype), jnp.zeros((), dtype), heading_rad])
        uv = geometry.sat_uv_from_ground_points(xyz, pose_m, mpp, inp.origin_px,
                                                lm_cfg.camera_height_m)
        uv = uv + jnp.stack([off_u, off_v])
        S, Q = _splat(uv, g_w, m, m * w, T, N, exact, use_w, g_sq if overlap else None)
        S_hat, Q_hat = jnp.fft.rfft2(S), jnp.fft.rfft2(Q)
        num = jnp.einsum("dcxy,dcxy->xy", F_hat, jnp.conj(S_hat))
        den = jnp.sum(B_hat[:n_pair] * jnp.conj(Q_hat[:n_pair]), 0)
        cnt = B_hat[n_pair] * jnp.conj(Q_hat[n_pair])
        parts = [num, den, cnt]
        if use_w:
            parts.append(jnp.sum(B_hat[:n_pair] * jnp.conj(Q_hat[n_pair + 1:2 * n_pair + 1]), 0))
        if overlap:  # the ground energy inside the map: the indicator of R against m·‖g‖²
            e0 = 2 * n_pair + 1 if use_w else n_pair + 1
            parts += [B_hat[n_pair + 1] * jnp.conj(Q_hat[k]) for k in range(e0, Q_hat.shape[0])]
        out = jnp.fft.irfft2(jnp.stack(parts), s=(N, N))
        return out[:, idx][:, :, idx]  # (parts, n, n): [v shift, u shift]

    frac = np.arange(k, dtype=np.float32) / k
    hh, fv, fu = np.meshgrid(np.deg2rad(headings).astype(np.float32), frac, frac, indexing="ij")
    xs = jnp.asarray(np.stack([hh.ravel(), fu.ravel(), fv.ravel()], -1), dtype)
    n_slices = xs.shape[0]
    batch = n_slices if search_cfg.chunk == 0 else min(search_cfg.chunk, n_slices)
    out = jax.lax.map(one_slice, xs, batch_size=batch)  # (n_h·k·k, parts, n, n)
    n = 2 * T + 1
    n_h = len(headings)
    out = out.reshape(n_h, k, k, out.shape[1], n, n)  # (h, fv, fu, part, nv, nu)
    out = out.transpose(3, 0, 4, 1, 5, 2).reshape(out.shape[3], n_h, n * k, n * k)
    X, Ns, cnt = out[0], out[1], out[2]
    Nw = out[3] if use_w else Ns
    if overlap:  # the ground features' energy inside the map (and its weighted form) per pose
        G_in = out[4 if use_w else 3]
        Gw_in = out[5] if use_w else G_in

    shift = (np.arange(n * k) / k - T).astype(np.float32)
    sv, su = np.meshgrid(shift, shift, indexing="ij")
    uv_cells = jnp.asarray(np.stack([su, sv], -1), dtype) + inp.origin_px
    hd = jnp.asarray(headings, dtype)[:, None, None]
    grid = Pose.from_camera_px(uv_cells[None], hd, mpp, inp.origin_px)
    eps_deg = 1e-4
    in_region = (
        (jnp.abs(grid.lon_m) <= lm_cfg.shift_range_lon_m * (1 + 1e-6))
        & (jnp.abs(grid.lat_m) <= lm_cfg.shift_range_lat_m * (1 + 1e-6))
        & (jnp.abs(hd) <= lm_cfg.rotation_range_deg + eps_deg)
    )
    n_valid = jnp.round(cnt)
    feat_sq_mean = jnp.mean(jnp.sum(F * F, -1))
    signal = Ns > jnp.maximum(1e-5 * n_valid * feat_sq_mean, 1e-30)
    valid = in_region & (n_valid > 0.5) & signal
    Ns_safe = jnp.where(valid, Ns, 1.0)
    if overlap:
        # cost = Σ_in w‖v/√N_s − g/√G_in‖²: the ground re-normalised over the overlap
        valid = valid & (G_in > 1e-6 * jnp.maximum(jnp.sum(g_sq), 1e-30))
        G_safe = jnp.where(valid, G_in, 1.0)
        cost = Nw / Ns_safe - 2.0 * X / jnp.sqrt(Ns_safe * G_safe) + Gw_in / G_safe
    else:
        cost = Nw / Ns_safe - 2.0 * X / jnp.sqrt(Ns_safe) + g_sq_w
    valid = valid & jnp.isfinite(cost)
    cost = jnp.where(valid, cost, jnp.inf)

    mean_f = jnp.mean(F.reshape(-1, C), 0)
    dev = jnp.sqrt(jnp.mean(jnp.sum((F.reshape(-1, C) - mean_f) ** 2, -1)))
    contrast = dev / jnp.maximum(jnp.sqrt(feat_sq_mean), 1e-30)
    return DenseCost(cost, valid, grid, n_valid, jnp.asarray(headings, dtype),
                     jnp.asarray(shift, dtype), contrast)


# ----------------------------------------------------------------------------------------------
# Candidates


class Candidates(NamedTuple):
    """Distinct minima of a cost volume, best first (one sample)."""

    pose: Pose  # fields (k,): lon_m, lat_m, heading_deg
    cost: jax.Array  # (k,) +inf where fewer than k distinct minima exist
    valid: jax.Array  # (k,) bool
    index: jax.Array  # (k, 3) int32 cell (heading, v, u)


def local_minima(cost):
    """(n_h, n_v, n_u) bool: finite cells not above any of their 26 neighbours."""
    neigh = jax.lax.reduce_window(cost, jnp.inf, jax.lax.min, (3, 3, 3), (1, 1, 1), "SAME")
    return jnp.isfinite(cost) & (cost <= neigh)


def top_k_minima(
    cost, grid: Pose, k: int, nms_radius_m: float, nms_radius_deg: float
) -> Candidates:
    """The ``k`` lowest distinct local minima (greedy non-maximum suppression in pose space).

    A cell is a candidate if it is a local minimum of its 3×3×3 neighbourhood; each pick removes
    every candidate with ``|Δlon| ≤ r_m``, ``|Δlat| ≤ r_m`` and ``|Δheading| ≤ r_deg``. Missing
    candidates (fewer minima than ``k``) have cost +inf, ``valid`` False and the best pose.

    Args:
      cost: (n_h, n_v, n_u) cost volume (+inf = invalid); grid: its Pose, fields of that shape.
    """
    shape = cost.shape
    flat = jnp.where(local_minima(cost), cost, jnp.inf).reshape(-1)
    lon, lat, hd = (jnp.reshape(x, -1) for x in grid)
    picks, costs = [], []
    for _ in range(k):
        i = jnp.argmin(flat)
        c = flat[i]
        picks.append(i)
        costs.append(c)
        near = (
            (jnp.abs(lon - lon[i]) <= nms_radius_m)
            & (jnp.abs(lat - lat[i]) <= nms_radius_m)
            & (jnp.abs(hd - hd[i]) <= nms_radius_deg)
        )
        flat = jnp.where(near, jnp.inf, flat)
    idx = jnp.stack(picks)
    cst = jnp.stack(costs)
    ok = jnp.isfinite(cst)
    idx = jnp.where(ok, idx, idx[0])
    pose = Pose(lon[idx], lat[idx], hd[idx])
    cell = jnp.stack(jnp.unravel_index(idx, shape), -1).astype(jnp.int32)
    return Candidates(pose, cst, ok, cell)


def ambiguity(costs):
    """Ratio ``c₁ / c₂`` of the best two distinct minima's costs, in [0, 1] (costs ≥ 0; the LM's
    cost ``2 − 2·cos`` is). Near 1: two equally good poses (ambiguous); near 0: one clear
    minimum. 1 when there is no finite minimum or both are 0; 0 when only one minimum exists."""
    c1, c2 = costs[0], costs[1]
    r = jnp.where(c2 > 0, c1 / jnp.where(c2 > 0, c2, 1.0), 1.0)
    r = jnp.where(jnp.isfinite(c1), jnp.where(jnp.isfinite(c2), r, 0.0), 1.0)
    return jnp.clip(r, 0.0, 1.0)


def is_degenerate(dc: DenseCost, search_cfg: SearchConfig):
    """() bool: no finite cost, a pose-independent cost (finite costs span < ``spread_tol``), or a
    blank/constant satellite map (contrast < ``contrast_tol``)."""
    finite = jnp.isfinite(dc.cost)
    lo = jnp.min(jnp.where(finite, dc.cost, jnp.inf))
    hi = jnp.max(jnp.where(finite, dc.cost, -jnp.inf))
    return (
        ~jnp.any(finite)
        | (hi - lo < search_cfg.spread_tol)
        | (dc.sat_contrast < search_cfg.contrast_tol)
    )
