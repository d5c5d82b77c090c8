"""The dump's training forward and backward in JAX (shared by tests/test_localizer.py).

Run as a script (``python tests/reference_training.py``) it prints, as JSON, the loss and the
norm of every parameter gradient the dump holds, so a test can repeat the comparison in a fresh
process under different ``XLA_FLAGS`` (XLA reads them once, at backend start-up).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from conftest import load_full_dump, parity_dir  # noqa: E402

from hiacc_jax.config import ModelConfig  # noqa: E402
from hiacc_jax.losses import pose_loss  # noqa: E402
from hiacc_jax.models import weights as W  # noqa: E402
from hiacc_jax.models.localizer import (  # noqa: E402
    CrossViewLocalizer,
    params_from_reference_checkpoint,
)


def run_reference_training(d: dict) -> tuple[float, object, dict[str, np.ndarray]]:
    """``(loss, LMResult, {reference parameter name: gradient})`` of the dump's training forward."""
    cfg = ModelConfig.reference(sat_extent_m=float(d["meta/meter_per_pixel_512"]) * 512)
    variables = params_from_reference_checkpoint(parity_dir() / "peer_weights.npz", cfg)
    model = CrossViewLocalizer(cfg)
    sat = jnp.asarray(d["inputs/sat"].transpose(0, 2, 3, 1))
    grd = jnp.asarray(d["inputs/grd"].transpose(0, 2, 3, 1))
    K = jnp.asarray(d["inputs/K_image"])[None]
    gt = jnp.asarray(d["train/gt_pose"])
    draws = jnp.asarray(d["train/reset_draws"]).transpose(1, 0, 2)

    def loss_fn(params):
        result = model.apply({"params": params}, sat, grd, K, reset_draws=draws)
        return pose_loss(result.poses, gt, cfg.lm), result

    (loss, result), grads = jax.jit(jax.value_and_grad(loss_fn, has_aux=True))(variables["params"])
    flat = {}
    for branch, modules in grads["features"].items():
        for module, leaves in modules.items():
            for leaf, g in leaves.items():
                flat[W._flax_to_reference_key(branch, module, leaf)] = np.asarray(g)
    return float(loss), result, flat


def main() -> None:
    d = load_full_dump()
    loss, _, grads = run_reference_training(d)
    norms = {k: float(np.linalg.norm(g)) for k, g in grads.items()}
    print(json.dumps({"loss": loss, "grad_norms": norms}))


if __name__ == "__main__":
    main()
