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
import textwrap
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
from hiacc_jax.progress import echo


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


#: Width of the console's summary table (:func:`format_summary_table`).
CONSOLE_WIDTH = 100

INIT_LABEL = "init"

LEGEND = (
    "rows: per split one 'init' row, the zero-motion prior (predicting no motion: the error is "
    "the test offset itself, the same for every model), then one row per model evaluated "
    "(untrained = the seeded initialisation, trained = the checkpoint named in the title, best "
    "validation or latest, model = the given weights or run; 'dense' = dense search + "
    "refinement). n: frames in the split. "
    "Errors are medians (lat = lateral, lon = longitudinal, metres; head = heading, degrees); "
    "'lat<1m %' = percentage of frames with a lateral error below 1 m, and so on. "
    "'cam' (files only): the camera position's error in the fixed satellite frame, split along "
    "the true heading (the paper's numbers compare pose parameters, each in its own heading "
    "frame)."
)


def split_rows(
    summaries: Mapping[str, Mapping[str, float]],
) -> dict[str, list[tuple[str, Mapping[str, float]]]]:
    """``{split: [(label, summary), ...]}`` of rows named ``"<split> <label>"`` (or just
    ``"<split>"``: label ``model``); split names hold no spaces."""
    out: dict[str, list] = {}
    for key, s in summaries.items():
        split, _, label = str(key).partition(" ")
        out.setdefault(split, []).append((label or "model", s))
    return out


def _init_view(s: Mapping[str, float]) -> dict[str, float]:
    """The prior's entries of a summary under the model's names (``init_x`` -> ``x``)."""
    view = {k[len("init_") :]: v for k, v in s.items() if k.startswith("init_")}
    view["num_samples"] = s.get("num_samples", float("nan"))
    return view


def _rows_with_init(summaries):
    """``[(split, label, values)]``: per split one init row (the prior, stated once; a model
    whose prior differs, i.e. other frames or offsets, gets its own ``init (<label>)`` row)."""
    rows = []
    for split, items in split_rows(summaries).items():
        inits: list[tuple[str, dict]] = []
        for label, s in items:
            view = _init_view(s)
            if not any(_same(view, v) for _, v in inits):
                inits.append((INIT_LABEL if not inits else f"{INIT_LABEL} ({label})", view))
        rows += [(split, lab, v) for lab, v in inits]
        rows += [(split, label, s) for label, s in items]
    return rows


def _same(a: Mapping[str, float], b: Mapping[str, float]) -> bool:
    keys = set(a) & set(b)
    return bool(keys) and all(
        np.isclose(a[k], b[k], rtol=1e-9, atol=1e-9, equal_nan=True) for k in keys
    )


def _count(s: Mapping[str, float]) -> str:
    n = s.get("num_samples")
    return "?" if n is None or not np.isfinite(n) else str(int(n))


def _render(header: list[str], rows: list[list[str]], left: int = 2) -> str:
    widths = [max(len(r[i]) for r in [header, *rows]) for i in range(len(header))]

    def fmt(r):
        pairs = enumerate(zip(r, widths, strict=True))
        cells = [c.ljust(w) if i < left else c.rjust(w) for i, (c, w) in pairs]
        return "  ".join(cells).rstrip()

    return "\n".join([fmt(header), "  ".join("-" * w for w in widths), *map(fmt, rows)]) + "\n"


def _value(s: Mapping[str, float], key: str, row: str, decimals: int) -> str:
    if key not in s:
        raise KeyError(f"summary of {row!r} lacks {key!r}; was it made by summarize()?")
    return f"{s[key]:.{decimals}f}"


def format_summary_table(summaries: Mapping[str, Mapping[str, float]]) -> str:
    """The console's compact table (at most :data:`CONSOLE_WIDTH` columns): per row the median
    lateral/longitudinal (m) and heading (deg) errors and the share within 1 m/1° and 5 m/5°."""
    cols = [
        ("lat m", "median_lateral_m", 2),
        ("lon m", "median_longitudinal_m", 2),
        ("head °", "median_angle_deg", 2),
        ("lat<1m %", "lateral_within_1m_pct", 1),
        ("lon<1m %", "longitudinal_within_1m_pct", 1),
        ("head<1° %", "angle_within_1deg_pct", 1),
        ("lat<5m %", "lateral_within_5m_pct", 1),
        ("lon<5m %", "longitudinal_within_5m_pct", 1),
    ]
    rows = _rows_with_init(summaries)
    while True:  # long split names (Ford logs): the last share columns go first
        header = ["split", "model", "n"] + [c for c, _, _ in cols]
        body = [
            [split, label, _count(s)] + [_value(s, k, f"{split} {label}", d) for _, k, d in cols]
            for split, label, s in rows
        ]
        text = _render(header, body)
        if len(cols) <= 3 or max(map(len, text.splitlines())) <= CONSOLE_WIDTH:
            return "median errors and shares within a threshold\n" + text
        cols = cols[:-1]


def format_wide_tables(summaries: Mapping[str, Mapping[str, float]], decimals: int = 2) -> str:
    """The files' tables: the paper's Table 1/2 layout (percentages within 1/3/5 m and 1/3/5°)
    and the means and medians (m, deg) with the camera-position errors (``cam``) beside."""
    dist, ang = metrics.DISTANCE_THRESHOLDS_M, metrics.ANGLE_THRESHOLDS_DEG
    thr = metrics._fmt_thr  # noqa: SLF001 - the metric keys' own number format
    pct = [(f"lat<{thr(d)}m %", f"lateral_within_{thr(d)}m_pct") for d in dist]
    pct += [(f"lon<{thr(d)}m %", f"longitudinal_within_{thr(d)}m_pct") for d in dist]
    pct += [(f"head<{thr(t)}° %", f"angle_within_{thr(t)}deg_pct") for t in ang]
    err = []
    for name, key, unit in (
        ("lat", "lateral_m", "m"),
        ("lon", "longitudinal_m", "m"),
        ("dist", "distance_m", "m"),
        ("head", "angle_deg", "°"),
    ):
        err += [(f"{name} {st} {unit}", f"{st}_{key}") for st in ("mean", "median")]
    for name, key in (("lat", "lateral_m"), ("lon", "longitudinal_m"), ("dist", "distance_m")):
        err += [(f"cam {name} {st} m", f"camera_{st}_{key}") for st in ("mean", "median")]
    rows = _rows_with_init(summaries)
    out = []
    for caption, cols in (
        ("the paper's Table 1/2 layout: percentage of frames within each threshold", pct),
        ("mean and median errors (cam: camera position in the fixed frame)", err),
    ):
        header = ["split", "model", "n"] + [c for c, _ in cols]
        body = [
            [split, label, _count(s)]
            + [_value(s, k, f"{split} {label}", decimals) for _, k in cols]
            for split, label, s in rows
        ]
        out.append(caption + "\n" + _render(header, body))
    return "\n".join(out)


def format_legend(width: int = CONSOLE_WIDTH) -> str:
    return textwrap.fill(LEGEND, width) + "\n"


def format_title(title: str, width: int = CONSOLE_WIDTH) -> str:
    return textwrap.fill(title, width, subsequent_indent="  ", break_on_hyphens=False) + "\n"


def format_tables(
    summaries: Mapping[str, Mapping[str, float]], title: str = "", wide: bool = True
) -> str:
    """As text: the title, the compact summary table (fits :data:`CONSOLE_WIDTH` columns), with
    ``wide`` the paper-style and mean/median tables (the files' version), and the legend."""
    if not summaries:
        raise ValueError("no summaries to tabulate")
    parts = [format_title(title)] if title else []
    parts.append(format_summary_table(summaries))
    if wide:
        parts.append(format_wide_tables(summaries))
    parts.append(format_legend())
    return "\n".join(parts)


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
    row_label: str = "model",
) -> dict[str, dict]:
    """Evaluate every split, write the result files into ``out_dir`` and return the summaries.

    Args:
      params: model parameters (replicated over ``mesh`` when given); ignored with ``zero_motion``.
      splits: split name ("Test1", a Ford log, ...) ->
        :class:`~hiacc_jax.eval.prediction.ModelInputs`.
      figure_samples: samples per split drawn in ``figure_<split>.png``, chosen by error to show
        the spread (best, median, worst, ...: :func:`spread_picks`; 0: no figure); every split
        also gets ``errors_<split>.png``, the error CDFs of the prior and the model.
      row_label: the model's row label in ``table.txt`` (``untrained``, ``trained``, ...).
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
        echo(_split_line(title or row_label, name, summary, pred.seconds, zero_motion))
        tag = name.lower().replace(" ", "_")
        metrics.write_per_sample_csv(
            out / f"per_sample_{tag}.csv", errors, pred.pred_pose, pred.gt_pose, names=pred.names
        )
        write_predictions_npz(out / f"predictions_{tag}.npz", pred)
        figure_title = f"{name}: {title}" if title else name
        if not zero_motion:
            png = figures.plot_error_cdf(errors, title=figure_title)
            atomic_write_bytes(out / f"errors_{tag}.png", png)
        if figure_samples > 0 and not zero_motion:
            samples = []
            for i, rank in spread_picks(errors["distance_m"], figure_samples):
                item = ds.item(i)
                samples.append(
                    figures.LocalizationSample(
                        sat=item["sat"],
                        grd=item["grd"],
                        K=item["K"],
                        gt_pose=pred.gt_pose[i],
                        init_pose=pred.init_pose[i],
                        poses=pred.poses[i],
                        name=f"{rank}: {pred.names[i]}",
                    )
                )
            png = figures.plot_localization(samples, model_config, title=figure_title)
            atomic_write_bytes(out / f"figure_{tag}.png", png)
    metrics.write_results_json(
        out / "results.json", {"splits": summaries, "config": dict(config_record or {})}
    )
    metrics.write_results_csv(out / "results.csv", summaries)
    rows = {f"{k} {row_label}": v for k, v in summaries.items()}
    atomic_write_text(out / "table.txt", format_tables(rows, title))
    return summaries


def spread_picks(error: np.ndarray, k: int) -> list[tuple[int, str]]:
    """``k`` sample indices spread over the ranking by ``error`` (N,), best first: ``[(index,
    label)]`` with labels ``best``, ``median``, ``worst`` (k = 3), ``best``/``worst`` (k = 2),
    ``p<percentile>`` in between for larger k; fewer when N < k."""
    error = np.asarray(error, np.float64)
    if error.ndim != 1 or len(error) == 0:
        raise ValueError(f"spread_picks needs a non-empty (N,) error array, got {error.shape}")
    order = np.argsort(error, kind="stable")
    n, k = len(order), min(int(k), len(order))
    if k <= 0:
        return []
    ranks = [0] if k == 1 else np.linspace(0, n - 1, k).round().astype(int).tolist()
    out, seen = [], set()
    for j, r in enumerate(ranks):
        if r in seen:
            continue
        seen.add(r)
        if j == 0:
            label = "best"
        elif j == len(ranks) - 1:
            label = "worst"
        elif k == 3:
            label = "median"
        else:
            label = f"p{round(100 * r / max(n - 1, 1))}"
        out.append((int(order[r]), label))
    return out


def _split_line(model: str, split: str, s: Mapping, seconds: float, zero_motion: bool) -> str:
    who = "the zero-motion prior" if zero_motion else model.split(";")[0]
    return (
        f"evaluation of {who} on {split}: {int(s['num_samples'])} frames in {seconds:.0f} s; "
        f"median lateral {s['median_lateral_m']:.2f} m, longitudinal "
        f"{s['median_longitudinal_m']:.2f} m, heading {s['median_angle_deg']:.2f} deg (prior "
        f"{s['init_median_lateral_m']:.2f} m, {s['init_median_longitudinal_m']:.2f} m, "
        f"{s['init_median_angle_deg']:.2f} deg)"
    )


__all__ = [
    "CONSOLE_WIDTH",
    "LEGEND",
    "evaluate_splits",
    "format_summary_table",
    "format_tables",
    "format_wide_tables",
    "spread_picks",
    "split_rows",
    "write_predictions_npz",
]
