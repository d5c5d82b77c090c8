"""A real multi-process training run: 2 JAX processes on localhost (``jax.distributed`` with a
local coordinator, CPU collectives over gloo), one CPU device each, train a tiny config through
:func:`hiacc_jax.train.train` into one shared run directory (orbax checkpoints written by both),
then restore the checkpoint from both. The parameters equal those of a single-process run with
the same global batch and seed (1 process, 1 device), to float tolerance: the gradient is then
a sum over 2 devices instead of one (summation order), nothing else differs.

This is the code path of a cluster (one process per host, the coordinator on host 0); only the
transport (localhost) differs.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]

#: |a - b| <= ATOL + RTOL |b| for every parameter after the run (float32; the 2-process gradient
#: is the all-reduced sum of 2 per-device halves, the 1-process one a single reduction). Adam's
#: eps is 1 here: with the default 1e-8 its update m / sqrt(v) turns the summation-order noise
#: of near-zero gradients into +-lr steps (measured with eps 1e-8: losses equal to 1.2e-5, but
#: 9 % of the parameter entries off by up to 1.8e-3 = 1.8 lr after 2 steps).
RTOL, ATOL = 1e-4, 1e-6

_WORKER = textwrap.dedent(
    """
    import json, sys
    from pathlib import Path

    import jax
    import numpy as np

    world, run_dir, out, n_proc, proc_id, port = sys.argv[1:7]
    n_proc, proc_id = int(n_proc), int(proc_id)
    if n_proc > 1:
        jax.config.update("jax_cpu_collectives_implementation", "gloo")
        jax.distributed.initialize(
            coordinator_address=f"127.0.0.1:{port}", num_processes=n_proc, process_id=proc_id
        )
    assert jax.process_count() == n_proc and jax.process_index() == proc_id

    from hiacc_jax import checkpoints, parallel
    from hiacc_jax import train as tr
    from hiacc_jax.config import DataConfig, LMConfig, ModelConfig, TrainConfig

    model = ModelConfig.compact(16, lm=LMConfig(n_iters=1))
    data = DataConfig(root=world, sat_side_px=64, grd_hw=(32, 128), num_workers=0)
    cfg = TrainConfig(
        batch_size=2, epochs=2, learning_rate=1e-3, val_fraction=0.3, eval_batch_size=2,
        log_every_steps=1, checkpoint_every_steps=1, keep_checkpoints=3, seed=3, eps=1.0,
    )
    mesh = parallel.make_mesh()
    assert mesh.devices.size == n_proc, mesh
    res = tr.train(model, data, cfg, run_dir, mesh=mesh, progress=False)
    params = parallel.to_host(res.state.params)
    # restore the final checkpoint (written by every process) into the same sharded template
    latest, _ = checkpoints.managers(Path(run_dir), cfg.keep_checkpoints)
    restored, meta = checkpoints.restore_checkpoint(latest, res.state)
    back = parallel.to_host(restored.params)
    same = all(
        np.array_equal(np.asarray(a), np.asarray(b))
        for a, b in zip(jax.tree.leaves(params), jax.tree.leaves(back), strict=True)
    )
    flat = {
        jax.tree_util.keystr(k): np.asarray(v)
        for k, v in jax.tree_util.tree_flatten_with_path(params)[0]
    }
    np.savez(out, **flat)
    Path(out + ".json").write_text(json.dumps({
        "step": int(res.state.step), "restored_step": int(meta["step"]), "restored_equal": same,
        "steps_per_epoch": res.steps_per_epoch, "devices": mesh.devices.size,
        "losses": [h["loss"] for h in res.history if "loss" in h],
    }))
    print("OK", proc_id)
    """
)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _env() -> dict:
    env = {k: v for k, v in os.environ.items() if k.lower() not in ("http_proxy", "https_proxy")}
    env.update(
        JAX_PLATFORMS="cpu",
        XLA_FLAGS="--xla_force_host_platform_device_count=1",
        PYTHONPATH=str(REPO) + os.pathsep + env.get("PYTHONPATH", ""),
    )
    return env


def _start(world: Path, run_dir: Path, out: Path, n_proc: int) -> list:
    port = _free_port()
    return [
        subprocess.Popen(
            [
                sys.executable,
                "-c",
                _WORKER,
                str(world),
                str(run_dir),
                f"{out}-{i}.npz",
                str(n_proc),
                str(i),
                str(port),
            ],
            cwd=REPO,
            env=_env(),
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        for i in range(n_proc)
    ]


def _wait(procs: list, out: Path) -> list[dict]:
    logs = []
    try:
        for p in procs:
            logs.append(p.communicate(timeout=1800)[0])
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
    n_proc = len(procs)
    for i, (p, log) in enumerate(zip(procs, logs, strict=True)):
        assert p.returncode == 0, f"process {i} of {n_proc} failed:\n{log[-6000:]}"
    return [json.loads(Path(f"{out}-{i}.npz.json").read_text()) for i in range(n_proc)]


@pytest.mark.slow  # 3 processes compile the step and the forward (minutes on 2 loaded cores)
def test_two_processes_train_like_one(tmp_path):
    from hiacc_jax.data import synthetic as syn
    from hiacc_jax.data.synthetic.town import TownConfig

    world = tmp_path / "world"
    # 10 frames: 6 in the training list, of which the validation carve leaves 2 or more
    # (1 step of the global batch 2 per epoch, 2 epochs)
    syn.write_dataset(
        world,
        frames=10,
        seed=5,
        frames_per_drive=3,
        town=TownConfig(side_m=80.0, margin_m=52.0, road_spacing_m=(35.0, 50.0)),
    )
    # the 2-process run and the 1-process one side by side (3 processes)
    multi_procs = _start(world, tmp_path / "run2", tmp_path / "p2", 2)
    single_procs = _start(world, tmp_path / "run1", tmp_path / "p1", 1)
    try:
        multi = _wait(multi_procs, tmp_path / "p2")
        single = _wait(single_procs, tmp_path / "p1")
    finally:
        for p in multi_procs + single_procs:
            if p.poll() is None:
                p.kill()

    for info in multi:
        assert info["devices"] == 2 and info["step"] == info["restored_step"] >= 2
        assert info["restored_equal"], info
    assert single[0]["devices"] == 1 and single[0]["step"] == multi[0]["step"]
    np.testing.assert_allclose(multi[0]["losses"], single[0]["losses"], rtol=RTOL, atol=ATOL)
    p_single = np.load(f"{tmp_path / 'p1'}-0.npz")
    for i in range(2):
        p_multi = np.load(f"{tmp_path / 'p2'}-{i}.npz")
        assert sorted(p_multi.files) == sorted(p_single.files)
        for key in p_single.files:
            np.testing.assert_allclose(
                p_multi[key], p_single[key], rtol=RTOL, atol=ATOL, err_msg=key
            )
    # the two processes hold the same (replicated) parameters bit for bit
    a, b = (np.load(f"{tmp_path / 'p2'}-{i}.npz") for i in range(2))
    for key in a.files:
        np.testing.assert_array_equal(a[key], b[key])
    # one log and one config for the run, written once (process 0), not once per process
    run = tmp_path / "run2"
    lines = [json.loads(x) for x in (run / "train_log.jsonl").read_text().splitlines()]
    steps = [x["step"] for x in lines if "loss" in x]
    assert steps == sorted(set(steps)) and len(steps) == multi[0]["step"]
