"""Every ablation notebook executes top to bottom (nbclient) at a tiny config and shows its table
and its plot.

The default test evaluates the untrained tiny models (``train: false``: compile + evaluate, no
training step) on a 10-frame synthetic world; the ``slow`` one also trains each variant for one
step. All notebooks share one world, one run folder (the method's row is computed once) and one
persistent JAX compilation cache.
"""

from __future__ import annotations

import json
from pathlib import Path

import nbformat
import pytest
from conftest import TINY_WORLD_AND_MODEL
from nbclient import NotebookClient

from experiments import variants

REPO = Path(__file__).resolve().parents[1]
NOTEBOOKS = sorted((REPO / "notebooks").glob("ablation_*.ipynb"))

TINY = [
    *TINY_WORLD_AND_MODEL,
    "train.max_steps=1",
    "train.batch_size=1",
    "train.eval_batch_size=1",
    "train.val_fraction=0.3",
    "train.val_max_samples=1",
    "eval.batch_size=1",
    "eval.figure_samples=0",
    'eval.splits=["test1"]',
]


def test_every_family_has_a_notebook():
    expected = [f"ablation_{f}" for f in [*variants.FAMILIES, "retrieval"]]
    assert [p.stem for p in NOTEBOOKS] == sorted(expected)


@pytest.fixture(scope="module")
def shared(tmp_path_factory):
    return tmp_path_factory.mktemp("notebooks")


def _execute(path: Path, base: Path, train: bool, monkeypatch) -> nbformat.NotebookNode:
    params = {
        "scale": "cpu",
        "out_root": str(base / ("runs_trained" if train else "runs")),
        "cache_dir": str(base / "cache"),
        "overrides": TINY,
        "train": train,
    }
    monkeypatch.setenv("HIACC_ABLATION_PARAMS", json.dumps(params))
    monkeypatch.setenv("JAX_COMPILATION_CACHE_DIR", str(base / "jax_cache"))
    monkeypatch.setenv("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
    monkeypatch.setenv("JAX_PLATFORMS", "cpu")
    monkeypatch.setenv("PYTHONPATH", str(REPO))
    nb = nbformat.read(path, as_version=4)
    client = NotebookClient(
        nb, timeout=600, kernel_name="python3", resources={"metadata": {"path": str(REPO)}}
    )
    client.execute()
    return nb


def _outputs(nb, kind):
    for cell in nb.cells:
        for out in cell.get("outputs", []):
            if kind == "text" and out.get("output_type") == "stream":
                yield out["text"]
            if kind in out.get("data", {}):
                yield out["data"][kind]


def _check(nb, family: str):
    text = "".join(_outputs(nb, "text"))
    assert f"ABLATION TABLE {family}" in text
    table = text.split(f"ABLATION TABLE {family}", 1)[1]
    names = ["lm", "retrieval_4x4"] if family == "retrieval" else variants.FAMILIES[family]
    for variant in names:
        assert f"\n{variant}" in table or f" {variant} " in table, (family, variant, table)
    markdown = "".join(_outputs(nb, "text/markdown"))
    assert "| variant |" in markdown and "lat<1m" in markdown
    assert any(_outputs(nb, "image/png")), f"{family}: no plot"


# Every notebook but the beyond one is built by the same family builder, so the default suite
# executes two of them (the cheapest), the retrieval one (its own builder) and the beyond one
# (its own builder: two seeds, four variants, dense-search evaluation, ~60 s; issue 13 asks for it
# in CI); the other family notebooks (20-50 s each on 2 cores) run with the slow tests.
DEFAULT_UNTRAINED = {
    "ablation_schedule", "ablation_orientation", "ablation_retrieval", "ablation_beyond"
}
UNTRAINED = [
    p if p.stem in DEFAULT_UNTRAINED else pytest.param(p, marks=pytest.mark.slow)
    for p in NOTEBOOKS
]


@pytest.mark.parametrize("path", UNTRAINED, ids=lambda p: p.stem)
def test_notebook_runs_untrained_tiny(path, shared, monkeypatch):
    nb = _execute(path, shared, False, monkeypatch)
    _check(nb, path.stem[len("ablation_") :])


@pytest.mark.slow
@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_notebook_runs_trained_tiny(path, shared, monkeypatch):
    nb = _execute(path, shared, True, monkeypatch)
    family = path.stem[len("ablation_") :]
    _check(nb, family)
    runs = sorted((shared / "runs_trained").glob("cpu-*/ablation_result.json"))
    records = [json.loads(p.read_text()) for p in runs]
    assert all(r["trained"] and r["train_seconds"] > 0 for r in records)
    names = {r["name"] for r in records}
    if family == "retrieval":
        expected = ["cpu-retrieval-4x4"]
    else:
        expected = [variants.config_name("cpu", family, v) for v in variants.FAMILIES[family]]
    assert set(expected[1:] if family != "retrieval" else expected) <= names
