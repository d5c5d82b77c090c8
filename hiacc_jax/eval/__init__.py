"""Evaluation: the paper's metrics, prediction over a dataset, reports, figures and test splits.

* :mod:`~hiacc_jax.eval.metrics`: spec §11 metrics, tables and result files (pure numpy);
* :mod:`~hiacc_jax.eval.prediction`: model inputs, the jitted forward, per-sample predictions;
* :mod:`~hiacc_jax.eval.reports`: every split of one evaluation and its files;
* :mod:`~hiacc_jax.eval.figures`: the localization figure (the paper's Fig. 5);
* :mod:`~hiacc_jax.eval.kitti`, :mod:`~hiacc_jax.eval.ford`: the benchmarks' test splits;
* :mod:`~hiacc_jax.eval.ablation_tables`: the ablation tables, plots and the paper's numbers.
"""
