"""Shared fixtures: the reference parity dumps; the session's check that the suite leaves no
files in the checkout.

The full dump is read from ``$HIACC_PARITY_DIR`` (default ``<repo>/../shared/parity``); a small
subset kept in ``tests/data/parity/core_subset.npz`` lets geometry and LM parity run on a fresh
clone. Parity tests derive every size and constant from the dump itself.

Every session compares the checkout before and after (:func:`checkout_entries`): a new entry in
the repository root, in ``runs/`` or ``outputs/`` (ignored by git, where runs land), or a new file
anywhere that git does not ignore fails the session, naming it. Entries that were there before the
session (a developer's own runs) never count.

The default suite compiles with LLVM's optimisation level 0 (:data:`SUITE_XLA_FLAG`, set in
``XLA_FLAGS`` by :func:`pytest_configure`): its time is mostly XLA compiling tiny programs.
"""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

import numpy as np
import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]
SUBSET_PATH = REPO_ROOT / "tests" / "data" / "parity" / "core_subset.npz"

#: `key=value` overrides of a tiny synthetic world and model shared by the CLI and notebook tests
#: (one cached world for both).
TINY_WORLD_AND_MODEL = [
    "synthetic.frames=10",
    "synthetic.seed=5",
    "synthetic.frames_per_drive=3",
    "synthetic.town_side_m=80",
    "synthetic.town_margin_m=52",
    "synthetic.road_spacing_m=[35,50]",
    "synthetic.workers=1",
    "data.sat_side_px=64",
    "data.grd_hw=[32,128]",
    "data.num_workers=0",
    "model.lm.n_iters=1",
    "train.epochs=1",
]


def parity_dir() -> Path:
    default = REPO_ROOT / ".." / "shared" / "parity"
    return Path(os.environ.get("HIACC_PARITY_DIR", default)).resolve()


def load_full_dump():
    path = parity_dir() / "peer_dump.npz"
    if not path.is_file():
        pytest.skip(
            f"reference parity dump not found at {path} "
            "(set HIACC_PARITY_DIR to the folder holding peer_dump.npz)"
        )
    return dict(np.load(path))


@pytest.fixture(scope="session")
def full_dump():
    return load_full_dump()


@pytest.fixture(scope="session")
def subset_dump():
    return dict(np.load(SUBSET_PATH))


@pytest.fixture(scope="session", params=["subset", "full"])
def core_dump(request):
    """Either dump; tests using it must only read keys both contain (or check for them)."""
    if request.param == "subset":
        return dict(np.load(SUBSET_PATH))
    return load_full_dump()


@pytest.fixture(scope="module")
def tiny_batch():
    """A batch of 2 random 32² satellite tiles and 16×64 ground images with intrinsics (the
    solver, baseline and ablation tests run the model on it)."""
    import jax.numpy as jnp  # not at import: the data tests run without JAX
    from lm_scenes import textured_plane_scene

    _, _, K, _ = textured_plane_scene(64, (32, 128), (-3.0, 1.5, 2.0), seed=2)
    rng = np.random.default_rng(0)
    sat = jnp.asarray(rng.uniform(0, 1, (2, 32, 32, 3)).astype(np.float32))
    grd = jnp.asarray(rng.uniform(0, 1, (2, 16, 64, 3)).astype(np.float32))
    K = jnp.asarray(np.asarray(K) * np.array([[0.5], [0.5], [1.0]], np.float32))
    return sat, grd, jnp.stack([K, K])


# ----------------------------------------------------------------------------------------------
# The suite leaves no files in the checkout

#: Tool caches that may appear in the repository root (ignored by git, not results).
CACHE_NAMES = frozenset({"__pycache__", ".pytest_cache", ".ruff_cache", ".hypothesis"})
#: Ignored folders of the repository root where runs and outputs land by default.
RUN_FOLDERS = ("runs", "outputs")


def checkout_entries(root: Path = REPO_ROOT) -> set[str]:
    """What a test could leave behind in the checkout ``root``: its top-level entries, the
    entries of ``runs/`` and ``outputs/``, and every file git does not ignore that it does not
    track (``git ls-files --others --exclude-standard``; skipped when ``root`` is no git
    checkout). Tool caches are left out."""
    root = Path(root)
    out = {p.name for p in root.iterdir() if p.name not in CACHE_NAMES}
    out = {n for n in out if not n.endswith(".egg-info")}
    for sub in RUN_FOLDERS:
        if (root / sub).is_dir():
            out |= {f"{sub}/{p.name}" for p in (root / sub).iterdir()}
    try:
        res = subprocess.run(
            ["git", "ls-files", "--others", "--exclude-standard"],
            cwd=root,
            capture_output=True,
            text=True,
            check=False,
        )
    except OSError:  # no git: the folders above are still checked
        return out
    if res.returncode == 0:
        out |= {line for line in res.stdout.splitlines() if line}
    return out


#: The XLA option the default suite compiles with: LLVM's optimisation level 0 for XLA:CPU's
#: generated kernels (XLA's default is 2). The suite's programs are tiny, so compiling them is
#: most of its time: measured on the 2-core development machine of 2026-12-23, the default suite
#: took 8 min 57 s with it against 12 min 47 s without (781 passed both times), while a compiled
#: CPU-scale training step ran 2.2x slower (0.93-1.05 s against 0.43 s, batch 4). The level
#: changes the generated code's float rounding, not XLA's semantics: the suite's tolerances and
#: bit-identity checks (two runs under the same flags) hold at either level.
SUITE_XLA_FLAG = "--xla_backend_optimization_level=0"


def selects_only_fast_tests(markexpr: str) -> bool:
    """True for the default suite's marker expression (``not slow``, ``addopts``): a run that
    selects the slow tests, whose time is mostly running full-size programs, keeps XLA's level."""
    return " ".join(markexpr.split()) == "not slow"


def suite_xla_flags(flags: str, markexpr: str) -> str:
    """``XLA_FLAGS`` for a test session: ``flags`` with :data:`SUITE_XLA_FLAG` added when the
    session runs only the fast tests, unless ``flags`` names an optimisation level itself
    (``XLA_FLAGS=--xla_backend_optimization_level=2 python -m pytest``: XLA's default codegen)."""
    if not selects_only_fast_tests(markexpr) or "--xla_backend_optimization_level" in flags:
        return flags
    return f"{flags} {SUITE_XLA_FLAG}".strip()


def pytest_configure(config):
    # Before collection imports the test modules, hence before any XLA backend starts (XLA reads
    # XLA_FLAGS once, then); the subprocesses that tests start inherit it.
    config.hiacc_xla_flags_before = os.environ.get("XLA_FLAGS", "")
    flags = suite_xla_flags(config.hiacc_xla_flags_before, config.getoption("markexpr") or "")
    if flags:
        os.environ["XLA_FLAGS"] = flags


def pytest_sessionstart(session):
    if hasattr(session.config, "workerinput"):
        return  # a pytest-xdist worker: the controller checks the whole session
    session.config._checkout_before = checkout_entries()


def pytest_sessionfinish(session, exitstatus):
    before = getattr(session.config, "_checkout_before", None)
    if before is None:
        return
    new = sorted(checkout_entries() - before)
    if not new:
        return
    reporter = session.config.pluginmanager.get_plugin("terminalreporter")
    message = (
        f"the test session left {len(new)} new entries in the checkout {REPO_ROOT}: "
        + ", ".join(new[:20])
        + (" ..." if len(new) > 20 else "")
        + " (tests must write under tmp_path)"
    )
    if reporter is not None:
        reporter.write_line(f"ERROR: {message}", red=True)
    else:
        print(f"ERROR: {message}")
    if session.exitstatus == 0:
        session.exitstatus = pytest.ExitCode.TESTS_FAILED
