"""Refinement until converged, and dense search + multi-start refinement (inference only).

Refinement (:func:`refine_level`) minimises the LM's level cost
(:func:`hiacc_jax.lm.normal_equations`: ``cost(ξ) = Σ_p w_p‖e_p‖²``,
``e_p = v_p(ξ)/n_s − g_p``, normalised pose ``ξ``) with its
Gauss-Newton system ``H = JᵀWJ``, ``g = JᵀWe`` and Marquardt damping with accept/reject:

    δ = −(H + λ·diag(H))⁻¹ g;  cost(ξ + δ) ≤ cost(ξ): accept, λ ← λ·λ_down; else reject, λ ← λ·λ_up

so the cost of the accepted iterates never rises (with ``stay_in_region`` each step is first
projected onto the search region). It stops (converged) when a step is below
``tol_m`` in both shifts AND ``tol_deg`` in heading and was accepted (or changed the cost by less
than float noise), or at ``max_steps`` iterations, or when λ exceeds ``lambda_max`` (stalled). It
runs under ``lax.while_loop``: not reverse-differentiable, for inference only (training keeps the
fixed schedule of :mod:`hiacc_jax.lm`). :func:`refine` runs it coarse to fine over levels, each
level from the previous one's result.

:func:`residual_vector` is the same cost as an explicit residual (for general least-squares
solvers such as ``optimistix.least_squares``; ``Σ residual² = cost``).

:func:`search_and_refine` is the whole pipeline for one sample: the dense cost
(:func:`hiacc_jax.search.dense_cost`) → its top-k distinct minima → each refined on the candidate
levels (default level 1, ``candidate_max_steps``) → the lowest cost there wins → the winner is
refined on ``RefineConfig.levels`` (default the finest) until converged.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from hiacc_jax import geometry, lm, search, warp
from hiacc_jax.config import LMConfig
from hiacc_jax.pose import Pose, PoseScale


@dataclass(frozen=True)
class RefineConfig:
    """Static settings of the until-converged refinement.

    Attributes:
      levels: levels refined in order (coarse to fine); ``None`` = the finest of ``LMConfig.levels``
        only (measured to converge at least as well from the dense search's candidates, see the
        benchmark).
      candidate_levels: levels on which every dense-search candidate is refined and the
        candidates compared (:func:`search_and_refine`); only the winner is then refined on
        ``levels``. Default ``(1,)``: a quarter of the finest level's pixels (measured: the same
        winners, 40 % less time than refining every candidate on the finest level). ``None``, or
        levels ``lm_cfg`` does not have: every candidate is refined on ``levels``.
      candidate_max_steps: iterations per level for the candidates (all k run under one vmapped
        loop: the slowest one sets the time).
      max_steps: iterations (accepted + rejected) per level.
      tol_m, tol_deg: a step below both (every DoF) ends the level as converged.
      lambda_init, lambda_up, lambda_down, lambda_max: Marquardt damping schedule.
      stay_in_region: every step is projected onto the search region (``|ξ_i| ≤ 1``: the
        LMConfig's ±shift / ±rotation ranges; the truth lies there). Measured on the synthetic
        benchmark with paper-trained features, whose cost is nearly flat: unconstrained, the
        refinement drifted to headings far outside ±10° (mean heading error 15.7° / 20.0° on
        test1 / test2 against 5.8° / 7.8° projected).
    """

    levels: tuple[int, ...] | None = None
    candidate_levels: tuple[int, ...] | None = (1,)
    candidate_max_steps: int = 6
    max_steps: int = 20
    tol_m: float = 0.01
    tol_deg: float = 0.01
    lambda_init: float = 1e-3
    lambda_up: float = 10.0
    lambda_down: float = 0.1
    lambda_max: float = 1e6
    stay_in_region: bool = True

    def __post_init__(self):
        if self.max_steps < 1 or self.candidate_max_steps < 1:
            raise ValueError("RefineConfig.max_steps and candidate_max_steps must be >= 1")
        if self.tol_m <= 0 or self.tol_deg <= 0:
            raise ValueError("RefineConfig tolerances must be > 0")
        if not (self.lambda_down < 1.0 < self.lambda_up) or self.lambda_init <= 0:
            raise ValueError("RefineConfig needs lambda_init > 0 and lambda_down < 1 < lambda_up")

    def levels_for(self, lm_cfg: LMConfig) -> tuple[int, ...]:
        return (lm_cfg.levels[-1],) if self.levels is None else tuple(self.levels)

    def for_candidates(self, lm_cfg: LMConfig) -> RefineConfig | None:
        """The config refining the candidates when they are refined on other levels than the
        winner (else None: the candidates are refined like the winner)."""
        cand = self.candidate_levels
        if cand is None or not set(cand) <= set(lm_cfg.levels):
            return None
        if tuple(cand) == self.levels_for(lm_cfg):
            return None
        return dataclasses.replace(self, levels=tuple(cand), candidate_levels=None,
                                   max_steps=self.candidate_max_steps)


class RefineResult(NamedTuple):
    """One sample, one start (leading axes after vmap)."""

    pose_norm: jax.Array  # (3,) final normalised pose ξ
    cost: jax.Array  # () cost at the final pose, the last refined level
    n_steps: jax.Array  # () int32 iterations over all levels (accepted + rejected)
    n_accepted: jax.Array  # () int32
    converged: jax.Array  # () bool: the last level ended by tolerance
    cost_trace: jax.Array  # (L, max_steps) accepted cost after each iteration (+inf past the end)
    pose_trace: jax.Array  # (L, max_steps, 3) accepted ξ per iteration (final ξ past the end)


def step_small(delta_norm, scale: PoseScale, tol_m, tol_deg):
    """() bool: every DoF of a normalised step below the metric tolerances (floats or traced)."""
    d = Pose.from_normalized(delta_norm, scale)
    return (jnp.abs(d.lon_m) <= tol_m) & (jnp.abs(d.lat_m) <= tol_m) & (
        jnp.abs(d.heading_deg) <= tol_deg
    )


def _solve(H, g, lam, act):
    """δ = −(H + λ diag(H))⁻¹ g on the active DoFs; (δ (3,), ok ())."""
    dtype = H.dtype
    Hd = H + lam * jnp.diag(jnp.maximum(jnp.diag(H), 1e-12))
    Hd = Hd * act[:, None] * act[None, :] + jnp.diag(1.0 - act)
    ga = g * act
    finite = jnp.all(jnp.isfinite(Hd)) & jnp.all(jnp.isfinite(ga))
    Hs = jnp.where(finite, Hd, jnp.eye(3, dtype=dtype))
    delta = -jnp.linalg.solve(Hs, jnp.where(finite, ga, 0.0))
    ok = finite & jnp.all(jnp.isfinite(delta))
    return jnp.where(ok, delta, 0.0), ok


def _tolerances(rcfg: RefineConfig, tol):
    """(tol_m, tol_deg): ``tol`` = (lon m, lat m, heading deg) (may be traced) or the config's."""
    if tol is None:
        return rcfg.tol_m, rcfg.tol_deg
    tol = jnp.asarray(tol)
    return jnp.minimum(tol[0], tol[1]), tol[2]


def refine_level(pose_norm, inp: lm.LevelInputs, lm_cfg: LMConfig, rcfg: RefineConfig, tol=None):
    """Until-converged LM with accept/reject at one level (module docstring).

    Args:
      pose_norm: (3,) start, normalised ξ (``Pose.to_normalized(PoseScale.of(lm_cfg))``).
      inp: the level's :class:`hiacc_jax.lm.LevelInputs` (``lm.prepare_level``).
      tol: optional (3,) tolerances (lon m, lat m, heading deg; traced values allowed, so a new
        tolerance does not recompile) replacing ``rcfg.tol_m`` / ``rcfg.tol_deg``.
    Returns:
      ``(pose_norm (3,), cost (), n_steps, n_accepted, converged, cost_trace (max_steps,),
      pose_trace (max_steps, 3))``; the traces hold the accepted iterate after each iteration
      (cost +inf and the final ξ past the end).
    """
    tol_m, tol_deg = _tolerances(rcfg, tol)
    scale = PoseScale.of(lm_cfg)
    act = jnp.asarray(np.asarray(lm_cfg.active_dofs, np.float32), pose_norm.dtype)
    H0, g0, c0, nv0 = lm.normal_equations(pose_norm, inp, lm_cfg)
    c0 = jnp.where((nv0 > 0) & jnp.isfinite(c0), c0, jnp.inf)
    trace0 = jnp.full((rcfg.max_steps,), jnp.inf, c0.dtype)
    ptrace0 = jnp.zeros((rcfg.max_steps, 3), pose_norm.dtype)
    lam0 = jnp.asarray(rcfg.lambda_init, c0.dtype)
    # state: pose, H, g, cost, lam, i, n_acc, done, converged, cost trace, pose trace
    state = (pose_norm, H0, g0, c0, lam0, jnp.int32(0), jnp.int32(0), ~jnp.isfinite(c0),
             jnp.array(False), trace0, ptrace0)

    def cond(s):
        return (s[5] < rcfg.max_steps) & ~s[7]

    def body(s):
        pose, H, g, cost, lam, i, n_acc, _, _, trace, ptrace = s
        delta, ok = _solve(H, g, lam, act)
        if rcfg.stay_in_region:  # projected onto the region; the step is what remains
            delta = jnp.clip(pose + delta, -1.0, 1.0) - pose
        new = pose + delta
        H1, g1, c1, nv1 = lm.normal_equations(new, inp, lm_cfg)
        c1 = jnp.where((nv1 > 0) & jnp.isfinite(c1) & ok, c1, jnp.inf)
        accept = c1 <= cost
        small = step_small(delta, scale, tol_m, tol_deg)
        noise = jnp.abs(c1 - cost) <= 1e-6 * jnp.maximum(jnp.abs(cost), 1e-6)
        converged = small & (accept | noise)
        pose = jnp.where(accept, new, pose)
        H = jnp.where(accept, H1, H)
        g = jnp.where(accept, g1, g)
        cost = jnp.where(accept, c1, cost)
        lam = jnp.where(accept, lam * rcfg.lambda_down, lam * rcfg.lambda_up)
        lam = jnp.maximum(lam, 1e-12)
        trace = trace.at[i].set(cost)
        ptrace = ptrace.at[i].set(pose)
        done = converged | (lam > rcfg.lambda_max)
        return (pose, H, g, cost, lam, i + 1, n_acc + accept.astype(jnp.int32), done, converged,
                trace, ptrace)

    pose, _, _, cost, _, n, n_acc, _, conv, trace, ptrace = jax.lax.while_loop(cond, body, state)
    ptrace = jnp.where((jnp.arange(rcfg.max_steps) >= n)[:, None], pose, ptrace)
    return pose, cost, n, n_acc, conv, trace, ptrace


def refine(pose_norm, inputs: dict, lm_cfg: LMConfig, rcfg: RefineConfig, tol=None
           ) -> RefineResult:
    """:func:`refine_level` over ``rcfg.levels_for(lm_cfg)`` in order, each from the previous
    result.

    Args:
      pose_norm: (3,) normalised start.
      inputs: ``{level: LevelInputs}`` (at least the refined levels).
      tol: optional traced tolerances (:func:`refine_level`).
    """
    traces, ptraces = [], []
    n_tot, acc_tot = jnp.int32(0), jnp.int32(0)
    cost, conv = None, None
    for level in rcfg.levels_for(lm_cfg):
        pose_norm, cost, n, n_acc, conv, trace, ptrace = refine_level(
            pose_norm, inputs[level], lm_cfg, rcfg, tol
        )
        n_tot, acc_tot = n_tot + n, acc_tot + n_acc
        traces.append(trace)
        ptraces.append(ptrace)
    return RefineResult(pose_norm, cost, n_tot, acc_tot, conv, jnp.stack(traces),
                        jnp.stack(ptraces))


def residual_vector(pose_norm, inp: lm.LevelInputs, lm_cfg: LMConfig):
    """The LM's normalised residual ``√w_p (v_p/n_s − g_p)`` over the used pixels, (P·C,).

    ``Σ residual² = `` the cost of :func:`hiacc_jax.lm.normal_equations` (renormalised levels).
    Unlike the LM's Jacobian (``n_s`` held constant), differentiating this includes ``∂n_s/∂ξ``.
    """
    P = inp.xyz_cam.shape[0] * inp.xyz_cam.shape[1]
    C = inp.sat_feat.shape[-1]
    pose_m = Pose.from_normalized(pose_norm, PoseScale.of(lm_cfg)).as_geometry()
    uv = geometry.sat_uv_from_ground_points(
        inp.xyz_cam.reshape(P, 3), pose_m, inp.meters_per_pixel, inp.origin_px,
        lm_cfg.camera_height_m,
    )
    val, inside = warp.bilinear_sample(inp.sat_feat, uv, lm_cfg.border)
    val = val * inp.below_horizon.reshape(P, 1)
    if lm_cfg.renormalize:
        sq = jnp.sum(val * val)
        n_s = jnp.maximum(jnp.sqrt(jnp.where(sq > 0, sq, 1.0)) * (sq > 0), 1e-6)
        val = val / n_s
    g = inp.grd_feat.reshape(P, C)
    if lm_cfg.overlap_norm:
        g, _ = lm.overlap_ground(g, inside & (inp.below_horizon.reshape(P) > 0),
                                 inp.grd_sq.reshape(P))
    e = (val - g) * jnp.sqrt(inp.grd_weight.reshape(P, 1))
    return e.reshape(-1)


# ----------------------------------------------------------------------------------------------
# Dense search + multi-start refinement


class SearchResult(NamedTuple):
    """One sample (leading batch axis after vmap)."""

    pose: Pose  # fields (): lon_m, lat_m, heading_deg, the winner
    cost: jax.Array  # () its final cost at the last refined level
    candidates: Pose  # fields (k,): the dense search's distinct minima, best first
    candidate_dense_cost: jax.Array  # (k,) their dense costs (+inf: fewer minima than k)
    candidate_cost: jax.Array  # (k,) each candidate's cost after refinement (candidate levels)
    refined: Pose  # fields (k,): each candidate after refinement (candidate levels)
    ambiguity: jax.Array  # () c₁/c₂ of the dense minima (search.ambiguity)
    refined_ambiguity: jax.Array  # () c₁/c₂ after refinement: the winner vs the best refined
    #   candidate outside its NMS box (1: an equally good distinct pose; 0: none)
    converged: jax.Array  # () bool: the winner's refinement ended by tolerance
    degenerate: jax.Array  # () bool: search.is_degenerate
    left_region: jax.Array  # () bool: the winner lies outside the search region (or the map)
    n_steps: jax.Array  # () int32 the winner's refinement iterations (all its levels)
    pose_norm: jax.Array  # (3,) the winner's normalised ξ
    cost_trace: jax.Array  # (L, max_steps) the winner's accepted costs (final levels; +inf past)
    pose_trace: jax.Array  # (L, max_steps, 3) the winner's accepted ξ (final levels)


def prepare_inputs(sat_feats, grd_feats, K_image, grd_image_hw, sat_extent_m, lm_cfg: LMConfig,
                   levels, grd_confs=None) -> dict:
    """``{level: LevelInputs}`` for ``levels`` (``lm.prepare_level`` per level)."""
    sat_feats, grd_feats = lm.by_level(sat_feats), lm.by_level(grd_feats)
    confs = None if grd_confs is None else lm.by_level(grd_confs)
    return {
        level: lm.prepare_level(sat_feats[level], grd_feats[level], K_image, grd_image_hw,
                                sat_extent_m, lm_cfg, None if confs is None else confs[level])
        for level in levels
    }


def search_and_refine(sat_feats, grd_feats, K_image, grd_image_hw, sat_extent_m, lm_cfg: LMConfig,
                      search_cfg: search.SearchConfig, refine_cfg: RefineConfig,
                      grd_confs=None, *, tol=None, inputs=None) -> SearchResult:
    """Dense search → top-k distinct minima → each refined (candidate levels) → the lowest cost
    wins → the winner refined on the final levels (one sample; module docstring).

    Args:
      sat_feats, grd_feats: per-level features (sequence indexed by level or ``{level: array}``):
        satellite (A_l, A_l, C_l) rotated so the prior heading is +u, ground (H_l, W_l, C_l).
      K_image: (3, 3) intrinsics of the ground image of static size ``grd_image_hw``.
      sat_extent_m: tile side in metres (scalar, may be traced).
      grd_confs: per-level ground confidences (H_l, W_l, 1) when ``lm_cfg.use_confidence``.
      tol: optional traced tolerances (lon m, lat m, heading deg) for every refinement.
      inputs: optional ``{level: LevelInputs}`` already prepared (:func:`prepare_inputs`) for at
        least the refined levels (the caller's, reused; else prepared here).
    Returns:
      :class:`SearchResult` (metric poses relative to the tile centre, camera heading frame; the
      search covers the whole region around the tile centre, whatever the prior).
    """
    sat_feats, grd_feats = lm.by_level(sat_feats), lm.by_level(grd_feats)
    confs = None if grd_confs is None else lm.by_level(grd_confs)
    s_level = search_cfg.level
    dc = search.dense_cost(sat_feats[s_level], grd_feats[s_level], K_image, grd_image_hw,
                           sat_extent_m, lm_cfg, search_cfg,
                           None if confs is None else confs[s_level])
    cand = search.top_k_minima(dc.cost, dc.grid, search_cfg.top_k, search_cfg.nms_radius_m,
                               search_cfg.nms_radius_deg)
    scale = PoseScale.of(lm_cfg)
    cand_cfg = refine_cfg.for_candidates(lm_cfg)
    levels = set(refine_cfg.levels_for(lm_cfg))
    if cand_cfg is not None:
        levels |= set(cand_cfg.levels_for(lm_cfg))
    if inputs is None or not levels <= set(inputs):
        inputs = prepare_inputs(sat_feats, grd_feats, K_image, grd_image_hw, sat_extent_m, lm_cfg,
                                sorted(levels), confs)
    starts = cand.pose.to_normalized(scale)  # (k, 3)
    res = jax.vmap(lambda x: refine(x, inputs, lm_cfg, cand_cfg or refine_cfg, tol))(starts)
    final_cost = jnp.where(cand.valid & jnp.isfinite(res.cost), res.cost, jnp.inf)
    best = jnp.argmin(final_cost)
    refined = Pose.from_normalized(res.pose_norm, scale)
    if cand_cfg is None:
        win_norm, win_cost = res.pose_norm[best], final_cost[best]
        converged, n_steps = res.converged[best], res.n_steps[best]
        cost_trace, pose_trace = res.cost_trace[best], res.pose_trace[best]
    else:
        last = refine(res.pose_norm[best], inputs, lm_cfg, refine_cfg, tol)
        win_norm, win_cost = last.pose_norm, last.cost
        converged, n_steps = last.converged, last.n_steps + res.n_steps[best]
        cost_trace, pose_trace = last.cost_trace, last.pose_trace
    win = Pose.from_normalized(win_norm, scale)
    outside = (
        (jnp.abs(win.lon_m) > lm_cfg.shift_range_lon_m)
        | (jnp.abs(win.lat_m) > lm_cfg.shift_range_lat_m)
        | (jnp.abs(win.heading_deg) > lm_cfg.rotation_range_deg)
        | lm.outside_map(win_norm, sat_extent_m, lm_cfg)
    )
    r_m, r_deg = search_cfg.nms_radius_m, search_cfg.nms_radius_deg
    distinct = (
        (jnp.abs(refined.lon_m - win.lon_m) > r_m)
        | (jnp.abs(refined.lat_m - win.lat_m) > r_m)
        | (jnp.abs(refined.heading_deg - win.heading_deg) > r_deg)
    )
    # Candidates are compared at the candidate level: the ratio is taken there.
    second = jnp.min(jnp.where(distinct, final_cost, jnp.inf))
    return SearchResult(
        pose=win,
        cost=win_cost,
        candidates=cand.pose,
        candidate_dense_cost=cand.cost,
        candidate_cost=final_cost,
        refined=refined,
        ambiguity=search.ambiguity(cand.cost),
        refined_ambiguity=search.ambiguity(jnp.stack([final_cost[best], second])),
        converged=converged,
        degenerate=search.is_degenerate(dc, search_cfg),
        left_region=outside,
        n_steps=n_steps,
        pose_norm=win_norm,
        cost_trace=cost_trace,
        pose_trace=pose_trace,
    )
