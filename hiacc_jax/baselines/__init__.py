"""Baselines the method is compared with: :mod:`~hiacc_jax.baselines.retrieval`, the
fine-grained cross-view retrieval of the paper's Table 1 and supplementary table "IR_grid"."""
