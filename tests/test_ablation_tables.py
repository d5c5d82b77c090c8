"""The ablation tables and plots the notebooks show (hiacc_jax.eval.ablation_tables)."""

from __future__ import annotations

import pytest

from hiacc_jax.eval import ablation_tables as tables


def _summary(scale):
    s = {"num_samples": 10.0}
    for _, key in tables.PCT_COLUMNS + tables.MEAN_COLUMNS:
        s[key] = scale
        s[f"init_{key}"] = 1.0
    return s


def test_tables_rows_ordering_and_plot():
    records = [
        {"variant": v, "summaries": {"Test1": _summary(x)}}
        for v, x in (("lm", 40.0), ("sgd", 20.0), ("adam", 30.0))
    ]
    rows = tables.ablation_rows(records, "Test1", with_prior=True)
    assert [r["variant"] for r in rows] == ["prior (no motion)", "lm", "sgd", "adam"]
    assert rows[0]["lat<1m"] == 1.0 and rows[1]["mean lat m"] == 40.0
    md = tables.format_rows(rows)
    assert md.splitlines()[0].startswith("| variant | lat<1m") and "| adam | 30.00" in md
    # paper (lat<1m): lm 35.54 > sgd 16.86 > adam 7.13; ours lm > adam > sgd: 2 of 3 pairs agree
    agree = {a["column"]: a for a in tables.ordering_agreement("optimizer", rows)}
    assert agree["lat<1m"]["pairs agreeing"] == pytest.approx(2 / 3)
    assert agree["lat<1m"]["ours best"] == "lm" and agree["az<1°"]["paper best"] == "lm"
    assert tables.ordering_agreement("orientation", rows) == []
    assert len(tables.paper_rows("search")) == 3 and tables.paper_rows("orientation") == []
    fig = tables.plot_family(rows[1:], title="t")
    assert len(fig.axes[0].patches) == 3 * len(tables.PCT_COLUMNS)
    with pytest.raises(KeyError, match="Test2"):
        tables.ablation_rows(records, "Test2")
