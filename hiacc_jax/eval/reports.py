"""Evaluation reports: every split's predictions, metrics and the files of one evaluation.

:func:`evaluate_splits` predicts each split (:mod:`hiacc_jax.eval.prediction`), scores it
(:mod:`hiacc_jax.eval.metrics`) and writes into ``out_dir``: ``results.json`` (summaries + the
resolved config), ``results.csv`` (one row per split), ``per_sample_<split>.csv`` (errors and
poses per sample), ``predictions_<split>.npz`` (every iterate), ``table.txt`` (the paper-style
table and the mean/median table) and ``figure_<split>.png``
(:func:`hiacc_jax.eval.figures.plot_localization`). Every file is written atomically
(:mod:`hiacc_jax.io`): an interrupted evaluation never leaves a half-written result.
"""

from __future__ import annotations

import io
import os
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import jax
import numpy as np

from hiacc_jax.config import ModelConfig
from hiacc_jax.eval import figures, metrics
from hiacc_jax.eval.prediction import (
    ModelInputs,
    Predictions,
    evaluate_predictions,
    make_forward,
    predict,
    zero_motion_predictions,
)
from hiacc_jax.io import atomic_write_bytes, atomic_write_text


def write_predictions_npz(path: str | os.PathLike, pred: Predictions) -> None:
    buf = io.BytesIO()
    np.savez(
        buf,
        pred_pose=pred.pred_pose,
        gt_pose=pred.gt_pose,
        init_pose=pred.init_pose,
        poses=pred.poses,
        status=pred.status,
        cost=pred.cost,
        names=np.asarray(pred.names, dtype=str),
    )
    atomic_write_bytes(path, buf.getvalue())


def format_tables(summaries: Mapping[str, Mapping[str, float]], title: str = "") -> str:
    """The paper-style table (percentages) and the mean/median error table, as text."""
    head = f"{title}\n" if title else ""
    return (
        head + metrics.format_paper_table(summaries) + "\n" + metrics.format_error_table(summaries)
    )


def evaluate_splits(
    params: Any,
    model_config: ModelConfig,
    splits: Mapping[str, ModelInputs],
    out_dir: str | os.PathLike,
    *,
    batch_size: int = 1,
    mesh: jax.sharding.Mesh | None = None,
    seed: int = 0,
    num_workers: int = 2,
    progress: bool = True,
    figure_samples: int = 3,
    config_record: Mapping | None = None,
    title: str = "",
    forward: Callable | None = None,
    zero_motion: bool = False,
    overwrite: bool = False,
) -> dict[str, dict]:
    """Evaluate every split, write the result files into ``out_dir`` and return the summaries.

    Args:
      params: model parameters (replicated over ``mesh`` when given); ignored with ``zero_motion``.
      splits: split name ("Test1", a Ford log, ...) ->
        :class:`~hiacc_jax.eval.prediction.ModelInputs`.
      figure_samples: samples per split drawn in ``figure_<split>.png`` (0: no figure).
      config_record: the resolved configuration, stored in ``results.json``.
      zero_motion: evaluate the zero-motion prior (every prediction 0) instead of the model.
      overwrite: replace the results of an earlier evaluation in ``out_dir``; without it a
        folder that already holds ``results.json`` is refused before anything is computed.
    """
    out = Path(out_dir)
    if (out / "results.json").exists() and not overwrite:
        raise ValueError(
            f"{out} already holds results.json (an earlier evaluation); choose another output "
            "directory (or pass overwrite=True)"
        )
    out.mkdir(parents=True, exist_ok=True)
    if forward is None and not zero_motion:
        forward = make_forward(model_config, mesh)
    summaries: dict[str, dict] = {}
    for name, ds in splits.items():
        if zero_motion:
            pred = zero_motion_predictions(ds, model_config)
        else:
            pred = predict(
                forward,
                params,
                ds,
                model_config,
                batch_size=batch_size,
                mesh=mesh,
                seed=seed,
                num_workers=num_workers,
                progress=progress,
                desc=name,
            )
        summary, errors = evaluate_predictions(pred, model_config)
        summaries[name] = summary
        tag = name.lower().replace(" ", "_")
        metrics.write_per_sample_csv(
            out / f"per_sample_{tag}.csv", errors, pred.pred_pose, pred.gt_pose, names=pred.names
        )
        write_predictions_npz(out / f"predictions_{tag}.npz", pred)
        if figure_samples > 0 and not zero_motion:
            picks = np.linspace(0, len(pred) - 1, min(figure_samples, len(pred))).round()
            samples = []
            for i in sorted({int(x) for x in picks}):
                item = ds.item(i)
                samples.append(
                    figures.LocalizationSample(
                        sat=item["sat"],
                        grd=item["grd"],
                        K=item["K"],
                        gt_pose=pred.gt_pose[i],
                        init_pose=pred.init_pose[i],
                        poses=pred.poses[i],
                        name=pred.names[i],
                    )
                )
            png = figures.plot_localization(samples, model_config, title=f"{title} {name}".strip())
            atomic_write_bytes(out / f"figure_{tag}.png", png)
    metrics.write_results_json(
        out / "results.json", {"splits": summaries, "config": dict(config_record or {})}
    )
    metrics.write_results_csv(out / "results.csv", summaries)
    atomic_write_text(out / "table.txt", format_tables(summaries, title))
    return summaries


__all__ = ["evaluate_splits", "format_tables", "write_predictions_npz"]
