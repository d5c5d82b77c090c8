"""The package's architecture as a table: every import (including those inside functions) runs from
a layer to the same layer or one below it, and no module imports itself back through others.

A new module must be placed in :data:`LAYERS` (the test fails until it is): that is the point.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]

#: Layers, low to high, by top-level name under ``hiacc_jax`` (a package name covers its modules).
LAYERS = (
    ("constants", "mercator", "progress"),
    ("config", "pose", "io"),
    ("geometry", "warp"),
    ("projection", "lm"),
    ("search", "refine", "solvers"),
    ("losses",),
    ("models",),
    ("parallel", "checkpoints"),
    ("eval",),
    ("inference",),
    ("train", "train_data"),
    ("sequence",),
    ("baselines",),
)
#: ``hiacc_jax.data`` holds numpy-only readers: it may import only these (and itself); any layer
#: above ``config`` may import it.
DATA_MAY_IMPORT = ("constants", "mercator", "progress", "data")


def _module_name(path: Path, root: Path = REPO) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _imports(path: Path, root: Path = REPO) -> set[str]:
    """Modules of the project imported anywhere in ``path`` (module level or inside functions)."""
    name = _module_name(path, root)
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            found.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                module = ".".join(base + ([node.module] if node.module else []))
            else:
                module = node.module or ""
            # `from pkg import sub` imports the submodule when there is one.
            for alias in node.names:
                sub = f"{module}.{alias.name}"
                found.add(sub if _exists(sub, root) else module)
    return {m for m in found if m.split(".")[0] in ("hiacc_jax", "experiments")}


def _exists(module: str, root: Path = REPO) -> bool:
    p = root.joinpath(*module.split("."))
    return p.with_suffix(".py").is_file() or (p / "__init__.py").is_file()


def _sources(top: str, root: Path = REPO) -> list[Path]:
    return sorted((root / top).rglob("*.py"))


def _top(module: str) -> str:
    """``hiacc_jax.eval.metrics`` -> ``eval``; the package root -> ``""``."""
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else ""


def _layer(module: str) -> int:
    top = _top(module)
    for index, names in enumerate(LAYERS):
        if top in names:
            return index
    raise KeyError(top)


def _edges(top: str, root: Path = REPO) -> dict[str, set[str]]:
    return {_module_name(p, root): _imports(p, root) for p in _sources(top, root)}


def test_every_module_has_a_layer():
    placed = {n for names in LAYERS for n in names} | {"", "data"}
    unplaced = sorted({_top(m) for m in _edges("hiacc_jax")} - placed)
    assert not unplaced, f"place these in tests/test_architecture.py LAYERS: {unplaced}"


def upward_imports(root: Path = REPO) -> list[str]:
    """Every import in ``root/hiacc_jax`` that breaks :data:`LAYERS`, described."""
    upward = []
    for module, targets in _edges("hiacc_jax", root).items():
        for target in sorted(targets):
            if target.startswith("experiments"):
                upward.append(f"{module} -> {target} (the library never imports experiments)")
                continue
            src, dst = _top(module), _top(target)
            if src == "":  # the package root's lazy exports name modules as strings, not imports
                continue
            if src == "data":
                if dst not in DATA_MAY_IMPORT:
                    upward.append(f"{module} -> {target} (data may import only {DATA_MAY_IMPORT})")
                continue
            if dst == "data":
                if _layer(module) < _layer("hiacc_jax.geometry"):
                    upward.append(f"{module} -> {target} (below the geometry, nothing reads data)")
                continue
            if dst == "":
                upward.append(f"{module} -> {target} (import the defining module, not the root)")
            elif _layer(target) > _layer(module):
                upward.append(
                    f"{module} (layer {_layer(module)}) -> {target} (layer {_layer(target)})"
                )
    return upward


def test_imports_run_downward():
    upward = upward_imports()
    assert not upward, "imports that run back up:\n" + "\n".join(upward)


def test_ablation_variants_are_pure_data():
    # experiments.configs builds its named configs from them: importing a runner would close
    # the old circle configs -> ablations -> configs.
    assert _edges("experiments")["experiments.variants"] == set()


def _cycles(edges: dict[str, set[str]]) -> list[list[str]]:
    found, state, stack = [], {}, []

    def visit(node):
        state[node] = "open"
        stack.append(node)
        for nxt in sorted(edges.get(node, ())):
            if nxt not in edges or nxt == node:
                continue
            if state.get(nxt) == "open":
                found.append(stack[stack.index(nxt) :] + [nxt])
            elif nxt not in state:
                visit(nxt)
        stack.pop()
        state[node] = "done"

    for node in sorted(edges):
        if node not in state:
            visit(node)
    return found


@pytest.mark.parametrize("top", ["hiacc_jax", "experiments"])
def test_no_import_cycles(top):
    edges = _edges(top)
    # A package's __init__ and its modules are one unit only when the init imports them.
    cycles = _cycles(edges)
    assert not cycles, "import cycles:\n" + "\n".join(" -> ".join(c) for c in cycles)


def test_the_checks_can_fail(tmp_path):
    """A hand-made package: an upward import inside a function, a relative one, a data module
    that reaches into the models, and a cycle are all found."""
    pkg = tmp_path / "hiacc_jax"
    (pkg / "data").mkdir(parents=True)
    (pkg / "models").mkdir()
    for init in (pkg, pkg / "data", pkg / "models"):
        (init / "__init__.py").write_text("")
    (pkg / "train.py").write_text("import numpy\n")
    (pkg / "lm.py").write_text("def f():\n    from hiacc_jax import train\n")
    (pkg / "geometry.py").write_text("from . import lm\n")
    (pkg / "data" / "kitti.py").write_text("from hiacc_jax.models import unet\n")
    (pkg / "models" / "unet.py").write_text("from hiacc_jax.models import net\n")
    (pkg / "models" / "net.py").write_text("from hiacc_jax.models import unet\n")
    found = "\n".join(upward_imports(tmp_path))
    assert "hiacc_jax.lm (layer 3) -> hiacc_jax.train (layer 10)" in found
    assert "hiacc_jax.geometry (layer 2) -> hiacc_jax.lm (layer 3)" in found
    assert "hiacc_jax.data.kitti -> hiacc_jax.models.unet (data may import only" in found
    cycles = _cycles(_edges("hiacc_jax", tmp_path))
    assert [set(c) for c in cycles] == [{"hiacc_jax.models.net", "hiacc_jax.models.unet"}]
