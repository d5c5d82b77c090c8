"""Tables and plots of an ablation family (what the notebooks show), and the paper's numbers.

A *record* is what :func:`experiments.ablations.run_variant` returns: ``{"variant": ...,
"summaries": {"Test1": summary, ...}, ...}`` with ``summary`` from
:func:`hiacc_jax.eval.metrics.evaluate` (percentages ``lateral_within_1m_pct`` ..., means
``mean_lateral_m`` ...).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

#: (column label, summary key) of the paper's ablation tables, then the mean errors.
PCT_COLUMNS = (
    ("lat<1m", "lateral_within_1m_pct"),
    ("lat<3m", "lateral_within_3m_pct"),
    ("lat<5m", "lateral_within_5m_pct"),
    ("lon<1m", "longitudinal_within_1m_pct"),
    ("lon<3m", "longitudinal_within_3m_pct"),
    ("lon<5m", "longitudinal_within_5m_pct"),
    ("az<1°", "angle_within_1deg_pct"),
    ("az<3°", "angle_within_3deg_pct"),
    ("az<5°", "angle_within_5deg_pct"),
)
MEAN_COLUMNS = (
    ("mean lat m", "mean_lateral_m"),
    ("mean lon m", "mean_longitudinal_m"),
    ("mean az °", "mean_angle_deg"),
)

MEDIAN_COLUMNS = (
    ("med lat m", "median_lateral_m"),
    ("med lon m", "median_longitudinal_m"),
    ("med az °", "median_angle_deg"),
)

_OURS = (35.54, 70.77, 80.36, 5.22, 15.88, 26.13, 19.64, 51.76, 71.72)
#: The paper's KITTI Test1 percentages (the :data:`PCT_COLUMNS` order) per family and variant:
#: Table 3 (projections; "g2sp_learned" is its "G2SP NN" row), Table 4
#: (optimizers), supplementary tables "search_region" and "abla" (C2F Global, w/o Long).
#: The known-orientation result is only a figure (Fig. 5), so it has no row here.
PAPER_KITTI_TEST1: dict[str, dict[str, tuple[float, ...]]] = {
    "optimizer": {
        "lm": _OURS,
        "sgd": (16.86, 39.60, 51.15, 4.72, 15.29, 25.39, 10.05, 30.37, 49.80),
        "adam": (7.13, 21.15, 32.97, 4.96, 15.13, 25.63, 10.36, 30.32, 50.49),
        "net": (27.14, 58.28, 71.91, 4.53, 15.19, 25.36, 45.56, 93.19, 99.76),
    },
    "projection": {
        "s2gp_homography": _OURS,
        "s2gp_polar": (18.98, 45.93, 55.79, 5.14, 14.95, 24.99, 13.31, 39.25, 61.20),
        "g2sp_homography": (27.72, 59.98, 71.91, 5.75, 16.80, 26.13, 18.13, 48.77, 69.26),
        "g2sp_learned": (20.30, 53.25, 72.12, 4.93, 15.08, 25.31, 21.65, 54.44, 71.88),
    },
    # Supplementary Table "IR_grid": DSM (the retrieval method that also estimates the heading)
    # with 4×4 to 7×7 candidate grids, against the LM.
    "retrieval": {
        "lm": _OURS,
        "retrieval_4x4": (12.00, 35.29, 53.67, 4.33, 12.48, 21.43, 3.52, 13.33, 23.67),
        "retrieval_5x5": (11.69, 33.34, 50.25, 4.51, 13.68, 21.55, 3.66, 13.65, 24.49),
        "retrieval_6x6": (12.72, 34.35, 50.15, 4.53, 12.70, 21.89, 3.45, 13.65, 24.44),
        "retrieval_7x7": (12.80, 35.38, 50.41, 4.93, 13.60, 22.55, 3.60, 13.91, 25.10),
    },
    "search": {
        "40m": _OURS,
        "20m": (44.66, 73.92, 81.18, 12.06, 35.62, 54.73, 25.31, 57.41, 74.48),
        "10m": (64.86, 92.23, 96.98, 29.08, 69.49, 88.66, 36.92, 73.95, 86.88),
    },
    "schedule": {
        "iteration_first": _OURS,
        "level_first": (23.32, 50.60, 61.25, 5.27, 15.88, 26.05, 11.87, 33.66, 54.86),
    },
    "loss": {
        "full": _OURS,
        "no_longitudinal": (25.63, 56.72, 69.55, 5.99, 16.06, 26.85, 13.84, 39.01, 59.98),
    },
}


def ablation_rows(
    records: Sequence[Mapping], split: str = "Test1", with_prior: bool = False
) -> list[dict]:
    """One row per record: ``{"variant", <label>: value, ..., "samples"}`` for ``split``;
    ``with_prior`` first adds the zero-motion prior's row (the ``init_`` values of the first
    record, the errors before any optimisation)."""
    rows = []
    if with_prior and records:
        s = records[0]["summaries"][split]
        row = {"variant": "prior (no motion)"}
        for label, key in PCT_COLUMNS + MEAN_COLUMNS:
            row[label] = float(s[f"init_{key}"])
        row["samples"] = int(s.get("num_samples", 0) or 0)
        rows.append(row)
    for rec in records:
        if split not in rec["summaries"]:
            raise KeyError(
                f"variant {rec['variant']!r} has no split {split!r} (has "
                f"{sorted(rec['summaries'])})"
            )
        s = rec["summaries"][split]
        row = {"variant": rec["variant"]}
        for label, key in PCT_COLUMNS + MEAN_COLUMNS:
            row[label] = float(s[key])
        row["samples"] = int(s.get("num_samples", s.get("n", 0)) or 0)
        rows.append(row)
    return rows


def _mean_spread(values: Sequence[float], decimals: int) -> str:
    """``"m ± s"``: the mean and the sample standard deviation (n − 1) over seeds; one value:
    ``"m"`` alone (no spread to give)."""
    n = len(values)
    m = sum(values) / n
    if n == 1:
        return f"{m:.{decimals}f}"
    sd = math.sqrt(sum((v - m) ** 2 for v in values) / (n - 1))
    return f"{m:.{decimals}f} ± {sd:.{decimals}f}"


#: Row label of the evaluation with dense search + refinement of a record that has both.
DENSE_SUFFIX = " + dense search"


def seed_rows(
    records: Sequence[Mapping], split: str = "Test1", with_prior: bool = True, decimals: int = 1
) -> list[dict]:
    """Rows of mean ± spread over training seeds (:func:`_mean_spread`: mean ± sample standard
    deviation) of the percentage and median columns for ``split``.

    A record is a :func:`experiments.ablations.run_variant` record with a ``seed``; its
    ``summaries`` give the row ``variant`` and, when present, its ``summaries_dense`` (the same
    training evaluated with dense search + refinement) the row ``variant + dense search``. Rows
    keep the order in which their labels first appear; ``with_prior`` first adds the zero-motion
    prior's row (the ``init_`` values of the first variant's records). Every row must have the
    same seeds (a ValueError names the row and both seed sets). Columns: ``variant``,
    :data:`PCT_COLUMNS`, :data:`MEDIAN_COLUMNS`, ``seeds`` (their number), ``samples``.
    """
    if not records:
        raise ValueError("no records to tabulate")
    groups: dict[str, list[tuple[int, Mapping]]] = {}
    for rec in records:
        for key, suffix in (("summaries", ""), ("summaries_dense", DENSE_SUFFIX)):
            if key not in rec:
                continue
            if split not in rec[key]:
                raise KeyError(
                    f"variant {rec['variant']!r} (seed {rec.get('seed')}) has no split {split!r} "
                    f"in {key} (has {sorted(rec[key])})"
                )
            label = f"{rec['variant']}{suffix}"
            groups.setdefault(label, []).append((int(rec["seed"]), rec[key][split]))
    cols = PCT_COLUMNS + MEDIAN_COLUMNS
    if with_prior:
        first = next(iter(groups.values()))
        prior = [(seed, {k: s[f"init_{k}"] for _, k in cols} | {"num_samples":
                 s.get("num_samples", 0)}) for seed, s in first]
        groups = {"prior (no motion)": prior, **groups}
    seeds0 = sorted(seed for seed, _ in next(iter(groups.values())))
    rows = []
    for label, items in groups.items():
        seeds = sorted(seed for seed, _ in items)
        if seeds != seeds0:
            raise ValueError(f"row {label!r} has seeds {seeds}, the first row {seeds0}")
        row = {"variant": label}
        for col, key in cols:
            row[col] = _mean_spread([float(s[key]) for _, s in items], decimals)
        row["seeds"] = len(items)
        row["samples"] = int(items[0][1].get("num_samples", 0) or 0)
        rows.append(row)
    return rows


def format_rows(rows: Sequence[Mapping], style: str = "markdown", decimals: int = 2) -> str:
    """Rows of :func:`ablation_rows` (or :func:`paper_rows`) as a markdown or text table."""
    if style not in ("markdown", "text"):
        raise ValueError(f"style must be 'markdown' or 'text', got {style!r}")
    if not rows:
        raise ValueError("no rows to tabulate")
    cols = [k for k in rows[0] if k != "samples" or any(r.get("samples") for r in rows)]
    cells = [
        [f"{r[c]:.{decimals}f}" if isinstance(r[c], float) else str(r[c]) for c in cols]
        for r in rows
    ]
    if style == "markdown":
        out = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
        out += ["| " + " | ".join(c) + " |" for c in cells]
        return "\n".join(out)
    widths = [max(len(c), *(len(x[i]) for x in cells)) for i, c in enumerate(cols)]
    out = ["  ".join(c.rjust(w) for c, w in zip(cols, widths, strict=True))]
    out += ["  ".join(x.rjust(w) for x, w in zip(c, widths, strict=True)) for c in cells]
    return "\n".join(out)


def paper_rows(family: str) -> list[dict]:
    """The paper's KITTI Test1 rows of ``family`` (empty when the paper gives no table)."""
    rows = []
    for variant, vals in PAPER_KITTI_TEST1.get(family, {}).items():
        row = {"variant": f"paper: {variant}"}
        row.update({label: float(v) for (label, _), v in zip(PCT_COLUMNS, vals, strict=True)})
        rows.append(row)
    return rows


def ordering_agreement(family: str, rows: Sequence[Mapping]) -> list[dict]:
    """Per percentage column: our best variant, the paper's, and whether the pairwise orderings
    of the variants agree (the fraction of variant pairs ordered alike; ties count half).

    Only variants present in both are compared; a family without paper numbers gives ``[]``.
    """
    paper = PAPER_KITTI_TEST1.get(family, {})
    ours = {r["variant"]: r for r in rows if r["variant"] in paper}
    names = list(ours)
    if len(names) < 2:
        return []
    out = []
    for i, (label, _) in enumerate(PCT_COLUMNS):
        agree, total = 0.0, 0
        for a in range(len(names)):
            for b in range(a + 1, len(names)):
                x = ours[names[a]][label] - ours[names[b]][label]
                y = paper[names[a]][i] - paper[names[b]][i]
                total += 1
                agree += 0.5 if x == 0 or y == 0 else float((x > 0) == (y > 0))
        out.append(
            {
                "column": label,
                "ours best": max(names, key=lambda n: ours[n][label]),
                "paper best": max(names, key=lambda n: paper[n][i]),
                "pairs agreeing": agree / total,
            }
        )
    return out


def plot_family(rows: Sequence[Mapping], title: str = "", ax=None):
    """Grouped bars of the 9 percentage columns per variant; returns the matplotlib figure."""
    if ax is None:
        from matplotlib.figure import Figure  # no pyplot: no global state, any backend

        fig = Figure(figsize=(9, 3.2))
        ax = fig.add_subplot()
    else:
        fig = ax.figure
    labels = [label for label, _ in PCT_COLUMNS]
    n = len(rows)
    width = 0.8 / max(n, 1)
    for k, row in enumerate(rows):
        xs = [i + (k - (n - 1) / 2) * width for i in range(len(labels))]
        ax.bar(xs, [row[label] for label in labels], width, label=row["variant"])
    ax.set_xticks(range(len(labels)), labels)
    ax.set_ylabel("% of samples")
    ax.set_ylim(0, 100)
    ax.legend(fontsize=8, ncol=min(n, 4))
    if title:
        ax.set_title(title)
    fig.tight_layout()
    return fig


__all__ = [
    "DENSE_SUFFIX",
    "MEAN_COLUMNS",
    "MEDIAN_COLUMNS",
    "PAPER_KITTI_TEST1",
    "PCT_COLUMNS",
    "ablation_rows",
    "format_rows",
    "ordering_agreement",
    "paper_rows",
    "plot_family",
    "seed_rows",
]
