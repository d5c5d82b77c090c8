"""The console (issue 18): plain progress lines off a terminal, bars on one, and the session's
check that the suite leaves nothing in the checkout. The phase lines of a whole (tiny) run are
checked in tests/test_cli.py, on the run its module trains anyway."""

from __future__ import annotations

import io
import subprocess
import sys

import pytest
from conftest import checkout_entries

from hiacc_jax import progress


class _Tty(io.StringIO):
    def isatty(self):
        return True


def test_plain_progress_prints_every_10_percent_without_escape_codes(monkeypatch, capsys):
    bar = progress.progress_bar(900, "train", "step")
    assert isinstance(bar, progress.PlainProgress)  # captured: not a terminal
    for k in range(900):
        if k == 450:
            bar.set_postfix(loss="1.000")
        bar.update(1)
    bar.close()
    err = capsys.readouterr().err
    lines = err.splitlines()
    assert len(lines) == 10 and bar.lines == 10
    assert lines[0].startswith("train: 90/900 step (10 %)") and "ETA" in lines[0]
    assert lines[-1].startswith("train: 900/900 step (100 %)") and "ETA" not in lines[-1]
    assert "loss=1.000" in lines[5] and "loss" not in lines[3]
    assert "\x1b" not in err and "\r" not in err


def test_plain_progress_resumed_short_and_interrupted(capsys):
    bar = progress.PlainProgress(10, "frames", "frame", initial=4)
    bar.update(1)  # 50 %: the start's bucket (40 %) is passed
    bar.close()  # the last line is already there
    lines = capsys.readouterr().err.splitlines()
    assert len(lines) == 1 and lines[0].startswith("frames: 5/10 frame (50 %)")
    short = progress.PlainProgress(3, "val", "sample", every_pct=50)
    for _ in range(3):
        short.update(1)
    short.close()
    got = [ln.split(",")[0] for ln in capsys.readouterr().err.splitlines()]
    assert got == ["val: 2/3 sample (67 %)", "val: 3/3 sample (100 %)"]
    cut = progress.PlainProgress(100, "eval", "sample")
    cut.update(5)
    cut.close()  # stopped early: one last line says where
    assert capsys.readouterr().err.startswith("eval: 5/100 sample (5 %)")
    one = progress.PlainProgress(1, "train", "step", initial=1)  # opened after its only step
    one.close()
    assert capsys.readouterr().err.startswith("train: 1/1 step (100 %)")
    idle = progress.PlainProgress(100, "eval", "sample")
    idle.close()  # nothing done: nothing printed
    assert capsys.readouterr().err == ""
    with pytest.raises(ValueError, match="every_pct"):
        progress.PlainProgress(3, "x", "y", every_pct=0)


def test_a_terminal_gets_a_tqdm_bar_and_echo_goes_above_it(monkeypatch):
    from tqdm.auto import tqdm

    monkeypatch.setattr(sys, "stderr", _Tty())
    assert progress.interactive()
    bar = progress.progress_bar(5, "train", "step")
    try:
        assert isinstance(bar, tqdm)
    finally:
        bar.close()
    monkeypatch.setattr(sys, "stderr", io.StringIO())
    assert not progress.interactive()


def test_checkout_entries_sees_new_files_and_runs(tmp_path):
    if subprocess.run(["git", "--version"], capture_output=True).returncode != 0:
        pytest.skip("git is not installed")
    subprocess.run(["git", "init", "-q", str(tmp_path)], check=True)
    (tmp_path / ".gitignore").write_text("runs/\n__pycache__/\n")
    (tmp_path / "kept.txt").write_text("old")
    (tmp_path / "runs" / "mine").mkdir(parents=True)
    before = checkout_entries(tmp_path)
    assert {"kept.txt", "runs", "runs/mine", ".gitignore"} <= before
    (tmp_path / "__pycache__").mkdir()  # a tool cache does not count
    (tmp_path / "runs" / "sequence-x").mkdir()  # an empty run folder (ignored by git) does
    (tmp_path / "pkg").mkdir()
    (tmp_path / "pkg" / "out.json").write_text("{}")  # a file git does not ignore does
    assert checkout_entries(tmp_path) - before == {"runs/sequence-x", "pkg", "pkg/out.json"}
