"""The coarse-to-fine step schedule of spec §8 for any per-level step function (one sample).

:func:`hiacc_jax.lm.optimize_pose` runs the LM step in this schedule; the ablations' optimizers
and projections plug their own step into :func:`run_schedule`.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping

import jax
import jax.numpy as jnp

from hiacc_jax.config import LMConfig


def by_level(feats) -> dict:
    """Per-level arrays as ``{level: array}`` from a mapping or a sequence indexed by level."""
    return dict(feats) if isinstance(feats, Mapping) else dict(enumerate(feats))


def run_schedule(step: Callable, carry, pose_of: Callable, cfg: LMConfig):
    """Run ``step(carry, level) -> (carry, info)`` over ``cfg.step_levels`` under ``lax.scan``.

    ``"iteration_first"``: one scan over the ``n_iters`` rounds, the levels unrolled inside;
    ``"level_first"``: one scan of ``n_iters`` steps per level. Returns ``(final carry's pose,
    poses (S, 3), infos stacked over the S steps)``; ``pose_of(carry)`` extracts the pose.
    """
    S = cfg.n_steps
    if cfg.schedule == "iteration_first":

        def body(c, _):
            outs = []
            for level in cfg.levels:
                c, info = step(c, level)
                outs.append((pose_of(c), info))
            return c, jax.tree.map(lambda *xs: jnp.stack(xs), *outs)

        carry, (poses, infos) = jax.lax.scan(body, carry, None, length=cfg.n_iters)
        flat = lambda x: x.reshape(S, *x.shape[2:])  # noqa: E731
        return pose_of(carry), flat(poses), jax.tree.map(flat, infos)
    parts = []
    for level in cfg.levels:

        def body(c, _, level=level):
            c, info = step(c, level)
            return c, (pose_of(c), info)

        carry, out = jax.lax.scan(body, carry, None, length=cfg.n_iters)
        parts.append(out)
    poses, infos = jax.tree.map(lambda *xs: jnp.concatenate(xs), *parts)
    return pose_of(carry), poses, infos
