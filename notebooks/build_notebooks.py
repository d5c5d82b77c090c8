"""Writes the ablation notebooks (one per family): ``python notebooks/build_notebooks.py``.

The notebooks hold no logic: a parameters cell (overridable through the ``HIACC_ABLATION_PARAMS``
environment variable, a JSON object), one call of :func:`experiments.ablations.run_family`, the
table, the paper's rows and a plot from :mod:`hiacc_jax.eval.ablation_tables`.
"""

from __future__ import annotations

from pathlib import Path

import nbformat
from nbformat.v4 import new_code_cell, new_markdown_cell, new_notebook

HERE = Path(__file__).resolve().parent

#: family -> (title, two sentences on what it tests)
FAMILIES = {
    "schedule": (
        'Coarse-to-fine schedule: iteration-first vs level-first ("C2F Global")',
        "The method alternates the three feature levels inside every LM round (0,1,2,0,1,2,...); "
        '"C2F Global" runs all rounds on the coarsest level before moving to the finer ones '
        '(0,0,0,...,2). The paper (supplementary, Table "abla") finds iteration-first clearly '
        "better, because it refines around more candidate solutions.",
    ),
    "loss": (
        'Training loss without the longitudinal term ("Ours w/o Long")',
        "The training loss drops its longitudinal L1 term (weight 0) while keeping the lateral "
        "and heading terms. The paper finds this hurts lateral and heading accuracy: the "
        "longitudinal constraint still helps the networks learn discriminative features.",
    ),
    "orientation": (
        "Known orientation (no heading noise, 2-DoF) vs unknown (±10°, 3-DoF)",
        "With a compass-like heading the optimizer only estimates the two shifts (heading noise "
        "0 in training and test); otherwise it estimates all three degrees of freedom. The paper "
        "(Fig. 5) reports consistently better localization when the orientation is known.",
    ),
    "search": (
        "Search region: 40 m, 20 m and 10 m",
        "The initial position error is drawn uniformly within a square search region of side "
        "40 m (the paper's setting, ±20 m), 20 m or 10 m, in training and test. The paper "
        '(supplementary, Table "search_region") finds accuracy rising as the region shrinks.',
    ),
    "projection": (
        "Geometry projection: S2GP homography vs S2GP polar transform vs G2SP homography vs "
        'G2SP learned ("NN")',
        "The LM matches satellite features projected into the ground view through the ground-"
        "plane homography (the method), through a polar transform about the current camera "
        "position (panorama-style: column = ray azimuth, row = linear radius), or the other way "
        "round, ground features projected onto the satellite map (G2SP), either through the "
        'homography or learned ("NN": the ground U-Net reshapes its maps into a square overhead '
        "grid and must learn the mapping; the pose moves that grid in-plane over the satellite "
        "map). The paper (Table 3) finds S2GP with the homography best, and the learned G2SP "
        "best on heading but weak on translation.",
    ),
    "optimizer": (
        'Pose optimizer: LM vs SGD, ADAM and a learned update ("Net")',
        "The Levenberg-Marquardt step is replaced, inside the same coarse-to-fine schedule and "
        "end-to-end training, by an SGD step, an ADAM step (both lr 0.01 on the feature residual) "
        "or a small CNN that maps the residual to a pose update (spec §9). The paper (Table 4) "
        "finds LM best on translation, Net best on heading, SGD and ADAM worst.",
    ),
}

PARAMS_CELL = """\
# Parameters. Override them all at once with the HIACC_ABLATION_PARAMS environment variable
# (a JSON object), e.g. a GPU and KITTI:
#   HIACC_ABLATION_PARAMS='{"scale": "paper", "data_root": "/data/KITTI"}'
import json
import os

PARAMS = {
    "scale": "cpu",  # "cpu" (synthetic world, 500 steps per variant) or "paper" (full size)
    "data_root": None,  # KITTI-layout root; None = the synthetic world (generated once)
    "out_root": "runs/ablations",  # one run directory per resolved config, shared by families
    "cache_dir": None,  # where the synthetic world is cached (None = ~/.cache/hiacc_jax)
    "overrides": [],  # key=value overrides applied to every variant
    "train": True,  # False: evaluate the untrained initialisation only (a smoke run)
    "split": "Test1",
    "variants": None,  # None = every variant of the family
}
PARAMS.update(json.loads(os.environ.get("HIACC_ABLATION_PARAMS", "{}")))
PARAMS"""

RUN_CELL = """\
from experiments.ablations import run_family
from hiacc_jax.eval import ablation_tables as tables

records = run_family(
    FAMILY,
    PARAMS["out_root"],
    scale=PARAMS["scale"],
    variants=PARAMS["variants"],
    overrides=PARAMS["overrides"],
    data_root=PARAMS["data_root"],
    cache_dir=PARAMS["cache_dir"],
    train=PARAMS["train"],
)
for r in records:
    print(r["name"], "->", r["run_dir"], "(reused)" if r["reused"] else "")
    print("   ", " ".join(r["command"]))"""

TABLE_CELL = """\
from IPython.display import Markdown, display

rows = tables.ablation_rows(records, PARAMS["split"], with_prior=True)
note = "" if PARAMS["train"] else " (UNTRAINED models: a smoke run, not a result)"
data = "KITTI" if PARAMS["data_root"] else "the synthetic world"
display(Markdown(f"**{FAMILY}: {PARAMS['split']}, {data}, scale {PARAMS['scale']}{note}**"))
display(Markdown(tables.format_rows(rows)))
print("ABLATION TABLE", FAMILY)
print(tables.format_rows(rows, style="text"))"""

PAPER_CELL = """\
paper = tables.paper_rows(FAMILY)
if paper:
    display(Markdown("**The paper (KITTI Test1)**"))
    display(Markdown(tables.format_rows(paper)))
    display(Markdown(tables.format_rows(tables.ordering_agreement(FAMILY, rows))))
else:
    print("the paper reports this ablation only as a figure; no numbers to compare")"""

PLOT_CELL = """\
fig = tables.plot_family(rows, title=f"{FAMILY} ({PARAMS['split']})")
fig"""


BEYOND = (
    "Beyond the paper: a dense loss, the full image, dense search + refinement",
    "The paper's loss only shapes the cost along the path the LM takes, and its residual uses "
    "only the ground view's bottom half, whose flat-ground rows carry little longitudinal "
    "information. Variants: the paper's method (evaluated plain and with dense search + "
    "refinement), a dense cross-entropy over the dense search's cost volume added to the loss "
    "(the truth's cell must win against every pose of the region, as CCVPE and HC-Net train), "
    "the full image in the residual with the learned confidence, both, and the dense loss with "
    "the LM's iterates trained from near the truth (±5 m, ±5°: where the dense search leaves the "
    "refinement at inference, instead of the tile centre), and that with the cost normalised "
    "over the part of the view inside the map (the paper's cost favours poses that keep more of "
    "the view inside the map); every beyond variant "
    "is evaluated with dense search + refinement, all on the larger synthetic world (test1 and "
    "test2 210 frames, 11 drives each), every number the mean ± sample standard deviation over "
    "the training seeds. The same table: `python -m experiments.ablations --family beyond "
    "--seeds 0 1 --readme README.md`.",
)

BEYOND_RUN_CELL = """\
from experiments.ablations import record_splits, run_seeds, seed_tables
from hiacc_jax.eval import ablation_tables as tables

records = run_seeds(
    FAMILY,
    PARAMS["out_root"],
    PARAMS["seeds"],
    scale=PARAMS["scale"],
    variants=PARAMS["variants"],
    overrides=PARAMS["overrides"],
    data_root=PARAMS["data_root"],
    cache_dir=PARAMS["cache_dir"],
    train=PARAMS["train"],
)
for r in records:
    print(r["name"], "seed", r["seed"], "->", r["run_dir"], "(reused)" if r["reused"] else "")"""

BEYOND_TABLE_CELL = """\
from IPython.display import Markdown, display

note = "" if PARAMS["train"] else " (UNTRAINED models: a smoke run, not a result)"
data = "KITTI" if PARAMS["data_root"] else "the synthetic world"
display(Markdown(f"**{FAMILY}: {data}, scale {PARAMS['scale']}{note}**"))
display(Markdown(seed_tables(records)))
print("ABLATION TABLE", FAMILY)
for split in record_splits(records):
    print(split)
    print(tables.format_rows(tables.seed_rows(records, split), style="text"))"""

BEYOND_PLOT_CELL = """\
first = [r for r in records if r["seed"] == PARAMS["seeds"][0]]
fig = tables.plot_family(tables.ablation_rows(first, PARAMS["split"], with_prior=True),
                         title=f"{FAMILY} ({PARAMS['split']}, seed {PARAMS['seeds'][0]})")
fig"""


def _stable_ids(nb: nbformat.NotebookNode, name: str) -> nbformat.NotebookNode:
    """Cell ids from the notebook's name and the cell's index, so that rebuilding a notebook
    changes only what its cells say (nbformat's default ids are random)."""
    for i, cell in enumerate(nb.cells):
        cell["id"] = f"{name}-{i}"
    return nb


def _notebook(name: str, title: str, text: str, params_source: str, family: str,
              cells: list[str]) -> nbformat.NotebookNode:
    """An ablation notebook: title and text, the tagged parameters cell, the family line, then
    ``cells``; cell ids from ``name`` (:func:`_stable_ids`)."""
    nb = new_notebook()
    nb.metadata["kernelspec"] = {
        "name": "python3",
        "display_name": "Python 3",
        "language": "python",
    }
    params = new_code_cell(params_source)
    params.metadata["tags"] = ["parameters"]
    nb.cells = [
        new_markdown_cell(f"# Ablation: {title}\n\n{text}"),
        params,
        new_code_cell(f'FAMILY = "{family}"\n%matplotlib inline'),
        *(new_code_cell(c) for c in cells),
    ]
    return _stable_ids(nb, name)


def build_beyond() -> nbformat.NotebookNode:
    title, text = BEYOND
    params = PARAMS_CELL.replace(
        '    "variants": None,  # None = every variant of the family\n',
        '    "variants": None,  # None = every variant of the family\n'
        '    "seeds": [0, 1],  # training seeds: every number is the mean ± spread over them\n',
    ).replace("500 steps per variant", "500 steps per variant, seed")
    return _notebook("ablation-beyond", title, text, params, "beyond",
                     [BEYOND_RUN_CELL, BEYOND_TABLE_CELL, BEYOND_PLOT_CELL])


RETRIEVAL = (
    "Fine-grained retrieval baseline vs the LM (the paper's Table 1 setting)",
    "The search region is split into a grid of candidate positions (4×4 as in the paper; 5×5 to "
    "7×7 in its supplementary); each candidate's satellite patch and the ground view are pooled "
    "into global descriptors by the same U-Nets, trained with a soft-margin triplet loss, and the "
    "best candidate is the estimate (heading: the prior). The paper finds retrieval far less "
    "accurate than pose optimization, and no gain from denser grids.",
)

RETRIEVAL_RUN_CELL = """\
from experiments.ablations import run_retrieval, run_variant
from hiacc_jax.eval import ablation_tables as tables

common = dict(
    scale=PARAMS["scale"],
    overrides=PARAMS["overrides"],
    data_root=PARAMS["data_root"],
    cache_dir=PARAMS["cache_dir"],
    train=PARAMS["train"],
)
records = [run_variant(family="optimizer", variant="lm", out_root=PARAMS["out_root"], **common)]
records += [run_retrieval(PARAMS["out_root"], grid=g, **common) for g in PARAMS["grids"]]
for r in records:
    print(r["name"], "->", r["run_dir"], "(reused)" if r["reused"] else "")"""


def build_retrieval() -> nbformat.NotebookNode:
    title, text = RETRIEVAL
    params = PARAMS_CELL.replace(
        '    "variants": None,  # None = every variant of the family\n',
        '    "grids": [4],  # candidate grids, e.g. [4, 5, 6, 7]\n',
    )
    return _notebook("ablation-retrieval", title, text, params, "retrieval",
                     [RETRIEVAL_RUN_CELL, TABLE_CELL, PAPER_CELL, PLOT_CELL])


def build(family: str) -> nbformat.NotebookNode:
    title, text = FAMILIES[family]
    return _notebook(f"ablation-{family}", title, text, PARAMS_CELL, family,
                     [RUN_CELL, TABLE_CELL, PAPER_CELL, PLOT_CELL])


def main() -> None:
    for family in FAMILIES:
        path = HERE / f"ablation_{family}.ipynb"
        nbformat.write(build(family), path)
        print("wrote", path)
    path = HERE / "ablation_retrieval.ipynb"
    nbformat.write(build_retrieval(), path)
    print("wrote", path)
    path = HERE / "ablation_beyond.ipynb"
    nbformat.write(build_beyond(), path)
    print("wrote", path)


if __name__ == "__main__":
    main()
