"""The run directory and its orbax checkpoints.

A run directory holds ``config.json`` (the resolved config, written first and atomically),
``checkpoints/<step>`` (the last ``keep`` training states) and ``best/<step>`` (the state with the
lowest validation loss), each an orbax composite of ``state`` (the train state pytree) and
``meta`` (JSON: step, epoch, position, steps_per_epoch, validated, val_loss), and
``train_log.jsonl``. A run holding a different config is never overwritten; an existing one is
continued only on request. This module knows nothing of the optimizer: a resume restores into the
caller's state template, and :func:`load_run_params` restores the parameters alone.

A checkpoint that cannot be read (a truncated TensorStore file, an emptied metadata JSON) is
skipped with a warning naming it: the newest *intact* one is used (:func:`restore_checkpoint`,
:func:`load_run_params`); a resume moves the broken ones to ``<run>/broken/`` so that the step can
be saved again. No intact checkpoint at all is an error naming the run.

Several processes (``jax.distributed``, one run directory on a shared file system): the orbax
saves and restores are collective (every process calls them, orbax coordinates the writes);
``config.json`` and ``train_log.jsonl`` are written by process 0 alone, and
:func:`prepare_run_dir` has every process judge the directory as it was before any of them wrote
to it (barriers around the write), so all of them take the same decision.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import warnings
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import jax

from hiacc_jax.config import DataConfig, ModelConfig, TrainConfig, from_dict, to_dict
from hiacc_jax.io import atomic_write_text
from hiacc_jax.models.localizer import init_model

CONFIG_FILE = "config.json"
LOG_FILE = "train_log.jsonl"
#: Config keys that may change when a run is resumed (they do not change what a step computes).
RUNTIME_KEYS = frozenset(
    {
        "epochs",
        "max_steps",
        "max_train_seconds",
        "checkpoint_every_steps",
        "keep_checkpoints",
        "num_workers",
        "log_every_steps",
        "eval_batch_size",
    }
)


# ----------------------------------------------------------------------------------------------
# Checkpoints


def managers(run_dir: Path, keep: int):
    """``(latest, best)`` orbax managers of ``<run_dir>/checkpoints`` (the last ``keep``) and
    ``<run_dir>/best`` (one)."""
    import orbax.checkpoint as ocp

    def manager(sub, k):
        # Synchronous saves: the next (donating) step must not overwrite buffers being written.
        opts = ocp.CheckpointManagerOptions(
            max_to_keep=k, create=True, enable_async_checkpointing=False
        )
        return ocp.CheckpointManager(
            (run_dir / sub).absolute(), options=opts, item_names=("state", "meta")
        )

    return manager("checkpoints", keep), manager("best", 1)


def save_checkpoint(mngr, state: Any, meta: dict) -> None:
    """Save ``state`` and ``meta`` at ``state.step`` (a step already saved is kept as it is)."""
    import orbax.checkpoint as ocp

    step = int(state.step)
    if step in mngr.all_steps():
        return
    mngr.save(
        step,
        args=ocp.args.Composite(state=ocp.args.StandardSave(state), meta=ocp.args.JsonSave(meta)),
        force=True,
    )
    mngr.wait_until_finished()


class BrokenCheckpointWarning(UserWarning):
    """A checkpoint could not be read and was skipped (the message names it)."""


class CheckpointFallbackWarning(UserWarning):
    """The ``best`` checkpoint was asked for and the run has none intact: its latest one was
    read instead (the message names the run and the step)."""


def _newest_intact(mngr, read: Callable[[int], Any], what: str, quarantine: bool = False):
    """``(step, read(step))`` of the newest checkpoint of ``mngr`` that ``read`` can load, or
    None when it holds none; unreadable ones are skipped with a :class:`BrokenCheckpointWarning`
    (and moved to ``<run>/broken/`` when ``quarantine``). None intact: a ValueError naming
    ``what``."""
    steps = sorted(mngr.all_steps(), reverse=True)
    broken = []
    for step in steps:
        path = Path(mngr.directory) / str(step)
        try:
            got = read(step)
        except Exception as exc:  # orbax/TensorStore/JSON errors of every kind
            broken.append(path)
            msg = f"checkpoint {path} cannot be read ({type(exc).__name__}: {exc})"
            if quarantine:
                dest = path.parent.parent / "broken" / f"{path.parent.name}-{step}"
                dest.parent.mkdir(parents=True, exist_ok=True)
                shutil.move(str(path), str(dest))
                mngr.reload()
                msg += f"; moved to {dest}"
            warnings.warn(msg + "; using the next older one", BrokenCheckpointWarning, stacklevel=3)
            continue
        return step, got
    if broken:
        raise ValueError(
            f"{what}: no intact checkpoint under {mngr.directory} "
            f"(unreadable: {', '.join(str(p) for p in broken)})"
        )
    return None


def restore_checkpoint(mngr, template: Any, step: int | None = None, *, quarantine: bool = False):
    """(state, meta) of ``step`` (default: the newest intact one, see the module docstring)
    restored into ``template``'s structure and shardings, or None when the manager holds no
    checkpoint. ``quarantine`` moves unreadable ones to ``<run>/broken/`` (a resume does)."""
    import orbax.checkpoint as ocp

    abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, template)

    def read(s):
        got = mngr.restore(
            s,
            args=ocp.args.Composite(
                state=ocp.args.StandardRestore(abstract), meta=ocp.args.JsonRestore()
            ),
        )
        return got["state"], dict(got["meta"])

    if step is not None:
        return read(step)
    got = _newest_intact(mngr, read, str(Path(mngr.directory).parent), quarantine)
    return None if got is None else got[1]


def load_run_params(run_dir: str | os.PathLike, which: str = "best") -> tuple[Any, dict]:
    """Parameters of a run's ``"best"`` or ``"latest"`` checkpoint and the run's config dict
    (:func:`load_run_checkpoint` without the step it read)."""
    got = load_run_checkpoint(run_dir, which)
    return got.params, got.record


@dataclasses.dataclass(frozen=True)
class RunCheckpoint:
    """What :func:`load_run_checkpoint` read: the parameters, the run's config dict, and which
    checkpoint they came from (``source`` ``"best"`` or ``"latest"``, ``step``) — after any
    fall-back, so a title built from it names the checkpoint really evaluated — and the one
    asked for (``asked``)."""

    params: Any
    record: dict
    source: str
    step: int
    asked: str

    @property
    def fell_back(self) -> bool:
        """Whether ``"best"`` was asked for and the run had no intact best checkpoint."""
        return self.asked == "best" and self.source == "latest"

    def describe(self) -> str:
        """What was read, for a title or a report: ``"best checkpoint, step 500"``, or ``"no
        best/: its latest checkpoint, step 480"`` when it :attr:`fell_back`."""
        if self.fell_back:
            return f"no best/: its latest checkpoint, step {self.step}"
        return f"{self.source} checkpoint, step {self.step}"


def load_run_checkpoint(run_dir: str | os.PathLike, which: str = "best") -> RunCheckpoint:
    """The parameters of a run's ``"best"`` or ``"latest"`` checkpoint, with the step read.

    Only the ``params`` of the saved state are read (into the structure, dtypes and placement of
    a freshly initialised model of the run's config); the optimizer state is not needed. A broken
    newest checkpoint is skipped for the next older one (with a warning); ``"best"`` with no
    intact best checkpoint reads the latest one."""
    import orbax.checkpoint as ocp

    run = Path(run_dir)
    record = read_run_config(run)
    if record is None:
        raise FileNotFoundError(f"{run / CONFIG_FILE} does not exist: not a training run directory")
    model_config = from_dict(ModelConfig, record["model"])
    train_cfg = from_dict(TrainConfig, record["train"])
    if which not in ("best", "latest"):
        raise ValueError(f"which must be 'best' or 'latest', got {which!r}")
    order = ("best", "latest") if which == "best" else ("latest",)
    latest, best = managers(run, train_cfg.keep_checkpoints)
    params = init_model(model_config, jax.random.PRNGKey(train_cfg.seed))["params"]
    abstract = {"params": jax.tree.map(ocp.utils.to_shape_dtype_struct, params)}
    restore = ocp.args.PyTreeRestore(
        abstract,
        restore_args=ocp.checkpoint_utils.construct_restore_args(abstract),
        partial_restore=True,
    )

    def read(mngr):
        # (the meta too: a checkpoint whose metadata is broken counts as broken)
        return lambda s: mngr.restore(
            s, args=ocp.args.Composite(state=restore, meta=ocp.args.JsonRestore())
        )

    for name in order:
        mngr = {"best": best, "latest": latest}[name]
        got = _newest_intact(mngr, read(mngr), f"run {run} ({which!r})")
        if got is not None:
            return RunCheckpoint(got[1]["state"]["params"], record, name, int(got[0]), which)
    raise FileNotFoundError(f"{run}: no checkpoint under checkpoints/ or best/")


# ----------------------------------------------------------------------------------------------
# Run directory


def _primary() -> bool:
    return jax.process_index() == 0


def _barrier(name: str) -> None:
    """Every process waits here until all have arrived (nothing with one process)."""
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices(name)


def read_run_config(run_dir: Path) -> dict | None:
    path = Path(run_dir) / CONFIG_FILE
    if not path.is_file():
        return None
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path} is not valid JSON: {exc}") from exc


def _identity(record: Mapping) -> dict:
    out = {}
    for section, values in record.items():
        if section in ("model", "data", "train") and isinstance(values, Mapping):
            out[section] = {k: v for k, v in values.items() if k not in RUNTIME_KEYS}
    return out


def _section_defaults() -> dict:
    """The default values of the identity sections (``model``, ``data``, ``train``)."""
    return {"model": to_dict(ModelConfig()), "data": to_dict(DataConfig()),
            "train": to_dict(TrainConfig())}  # fmt: skip


def _fill_later_fields(old: Mapping, new: Mapping, defaults: Mapping) -> dict:
    """``old`` (a run's recorded identity) with each field it lacks and ``new`` holds at that
    field's default value filled in from ``new``: a field added to the code after the run was
    written does not stop its resume, as long as it keeps the behaviour the run had (its
    default). A field set to another value, or one without a known default, stays absent and
    differs."""
    out = dict(old)
    for k, v in new.items():
        d = defaults.get(k, "<no default>") if isinstance(defaults, Mapping) else "<no default>"
        if k not in old:
            if not isinstance(v, Mapping) and v == d:
                out[k] = v
        elif isinstance(old[k], Mapping) and isinstance(v, Mapping):
            out[k] = _fill_later_fields(old[k], v, d if isinstance(d, Mapping) else {})
    return out


def _diff(a: Mapping, b: Mapping, prefix: str = "") -> list[str]:
    keys = sorted(set(a) | set(b))
    out = []
    for k in keys:
        va, vb = a.get(k, "<absent>"), b.get(k, "<absent>")
        if isinstance(va, Mapping) and isinstance(vb, Mapping):
            out += _diff(va, vb, f"{prefix}{k}.")
        elif va != vb:
            out.append(f"{prefix}{k}: {va!r} (run) vs {vb!r} (now)")
    return out


def prepare_run_dir(run_dir: str | os.PathLike, record: dict, *, resume: bool) -> bool:
    """Create or check the run directory; returns True when an existing run is continued.

    A new directory gets ``config.json`` (atomically). An existing run is continued only with
    ``resume=True`` and only if its config equals ``record`` up to :data:`RUNTIME_KEYS`;
    otherwise a ValueError names the differing keys. Nothing already written is ever replaced.
    The resume counter is bumped by :func:`mark_resumed` once the resume has really started (its
    checkpoint restored).
    """
    run = Path(run_dir)
    _barrier(f"prepare_run_dir:{run}:before")  # (a previous run's writes are all seen)
    old = read_run_config(run)
    if old is None:
        if run.exists() and any(run.iterdir()):
            raise ValueError(
                f"run directory {run} exists, is not empty and has no {CONFIG_FILE}; "
                "choose another --run-dir"
            )
        _barrier(f"prepare_run_dir:{run}:judged")  # every process has judged an empty one
        if _primary():
            run.mkdir(parents=True, exist_ok=True)
            atomic_write_text(run / CONFIG_FILE, json.dumps(record, indent=2) + "\n")
        _barrier(f"prepare_run_dir:{run}:written")
        return False
    now = _identity(record)
    diff = _diff(_fill_later_fields(_identity(old), now, _section_defaults()), now)
    if diff:
        raise ValueError(
            f"run directory {run} holds a run with a different config "
            f"({'; '.join(diff)}); choose another --run-dir"
        )
    if not resume:
        raise ValueError(
            f"run directory {run} already holds a run; pass --resume (resume=True) "
            "to continue it or choose another --run-dir"
        )
    return True


def mark_resumed(run_dir: str | os.PathLike, record: dict) -> None:
    """Write ``record`` (the runtime keys as now given) to ``config.json`` with the resume
    counter of the run's old one plus one."""
    run = Path(run_dir)
    old = read_run_config(run) or {}
    _barrier(f"mark_resumed:{run}:read")
    if not _primary():
        return
    merged = dict(record)
    merged["resumed"] = int(old.get("resumed", 0)) + 1
    atomic_write_text(run / CONFIG_FILE, json.dumps(merged, indent=2) + "\n")


def remove_failed_start(run_dir: str | os.PathLike, created: bool) -> None:
    """Undo a first start that failed before its first checkpoint: remove ``config.json``,
    ``splits/``, the log and the (empty) checkpoint folders, and the run directory itself when
    the start ``created`` it and it is now empty. Anything else found there is left alone.
    (Process 0 alone, with several processes.)"""
    if not _primary():
        return
    run = Path(run_dir)
    for name in (CONFIG_FILE, LOG_FILE):
        if (run / name).is_file():
            (run / name).unlink()
    shutil.rmtree(run / "splits", ignore_errors=True)
    for sub in ("checkpoints", "best"):
        d = run / sub
        if d.is_dir() and not any(d.iterdir()):
            d.rmdir()
    if created and run.is_dir() and not any(run.iterdir()):
        run.rmdir()


def truncate_log(path: Path, last_step: int, drop_validation: bool = False) -> None:
    """Keep only the lines of ``train_log.jsonl`` up to ``last_step`` (a resume from the
    checkpoint of that step redoes the steps after it; their old lines would repeat), without the
    validation line of ``last_step`` itself when ``drop_validation`` (it is redone). A torn last
    line (a kill mid-write) is dropped too. (Process 0 alone, with several processes.)"""
    if not _primary() or not path.is_file():
        return
    keep = []
    for line in path.read_text(encoding="utf-8").splitlines():
        try:
            entry = json.loads(line)
        except json.JSONDecodeError:
            continue
        if not isinstance(entry, dict) or int(entry.get("step", 0)) > last_step:
            continue
        if drop_validation and "val" in entry and int(entry["step"]) == last_step:
            continue
        keep.append(line)
    atomic_write_text(path, "".join(x + "\n" for x in keep))


def append_log(path: Path, entry: dict) -> None:
    """One JSON line appended to the run's log (``train_log.jsonl``; by process 0 alone, with
    several processes: every process computes the same entry)."""
    if not _primary():
        return
    with open(path, "a", encoding="utf-8") as f:
        f.write(json.dumps(entry) + "\n")
        f.flush()


__all__ = [
    "CONFIG_FILE",
    "LOG_FILE",
    "RUNTIME_KEYS",
    "BrokenCheckpointWarning",
    "CheckpointFallbackWarning",
    "RunCheckpoint",
    "append_log",
    "load_run_checkpoint",
    "load_run_params",
    "managers",
    "mark_resumed",
    "prepare_run_dir",
    "read_run_config",
    "remove_failed_start",
    "restore_checkpoint",
    "save_checkpoint",
    "truncate_log",
]
