"""Machinery of the paper's ablations (Tables 1, 3-5 and the supplementary tables).

* :mod:`~hiacc_jax.ablations.optimizers`: SGD, ADAM and the learned "Net" update in place of the
  LM step (spec §9), selected by ``ModelConfig.optimizer``.
* :mod:`~hiacc_jax.ablations.tables`: the comparison tables and plots the notebooks show.

The named configurations are in :mod:`experiments.ablations`.
"""
