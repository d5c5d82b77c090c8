"""The LM's alternatives, for the paper's ablations (Tables 3 and 4), selected by the model config.

* :mod:`~hiacc_jax.solvers.first_order`: SGD, ADAM and the learned "Net" update in place of the
  LM step (spec §9), ``ModelConfig.optimizer``.
* :mod:`~hiacc_jax.solvers.projections`: the other satellite/ground projections (S2GP polar,
  G2SP homography, G2SP learned) under the same LM, ``ModelConfig.projection``.

Pure JAX (no Flax): the networks call them from :mod:`hiacc_jax.models.localizer`. The named
ablation configurations are in :mod:`experiments.ablations`.
"""
