"""Progress bars that suit where the output goes.

On a terminal (``sys.stderr.isatty()``) :func:`progress_bar` is a tqdm bar. Anywhere else (a log
file, a pipe, a captured test) it is a :class:`PlainProgress`: one plain line each time another
``every_pct`` percent is done, no escape codes, no per-step updates. :func:`echo` prints a line
without breaking a live bar (phase lines: "validation at step ...").
"""

from __future__ import annotations

import sys
import time
from typing import Any


def interactive() -> bool:
    """Whether progress goes to a terminal (where bars redraw in place)."""
    stream = sys.stderr
    return bool(getattr(stream, "isatty", lambda: False)())


def echo(message: str) -> None:
    """Print one line to stdout; on a terminal above any live tqdm bar."""
    if interactive():
        from tqdm.auto import tqdm

        tqdm.write(message)
        sys.stdout.flush()
    else:
        print(message, flush=True)


def _fmt_seconds(s: float) -> str:
    s = int(round(s))
    return f"{s // 60}:{s % 60:02d}" if s >= 60 else f"{s} s"


class PlainProgress:
    """The part of tqdm's interface used here (``update``, ``set_postfix``, ``close``, ``n``),
    written as plain lines to stderr: ``desc: n/total unit (p %), elapsed, ETA, postfix`` at
    every ``every_pct`` percent (and once at the end if the last line was not there)."""

    def __init__(self, total: int, desc: str, unit: str, every_pct: float = 10.0, initial: int = 0):
        if total < 0:
            raise ValueError(f"progress total must be >= 0, got {total}")
        if not 0 < every_pct <= 100:
            raise ValueError(f"every_pct must be in (0, 100], got {every_pct}")
        self.total, self.desc, self.unit, self.every_pct = int(total), desc, unit, every_pct
        self.n = self._start_n = int(initial)
        self._t0 = time.perf_counter()
        self._next = self._bucket(self.n) + 1
        self._postfix = ""
        self._printed_n = None
        self.lines = 0

    def _bucket(self, n: int) -> int:
        return int(100.0 * n / max(self.total, 1) // self.every_pct)

    def update(self, n: int = 1) -> None:
        self.n += int(n)
        if self._bucket(self.n) >= self._next:
            self._next = self._bucket(self.n) + 1
            self._line()

    def set_postfix(self, **values: Any) -> None:
        self._postfix = ", ".join(f"{k}={v}" for k, v in values.items())

    def _line(self) -> None:
        elapsed = time.perf_counter() - self._t0
        pct = 100.0 * self.n / max(self.total, 1)
        text = f"{self.desc}: {self.n}/{self.total} {self.unit} ({pct:.0f} %)"
        text += f", {_fmt_seconds(elapsed)}"
        done = self.n - self._start_n
        if 0 < done and self.n < self.total:
            text += f", ETA {_fmt_seconds(elapsed / done * (self.total - self.n))}"
        if self._postfix:
            text += f", {self._postfix}"
        print(text, file=sys.stderr, flush=True)
        self._printed_n = self.n
        self.lines += 1

    def close(self) -> None:
        if self._printed_n != self.n and self.n > 0:
            self._line()

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def progress_bar(total: int, desc: str, unit: str, *, every_pct: float = 10.0, initial: int = 0):
    """A tqdm bar on a terminal, else a :class:`PlainProgress` printing every ``every_pct`` %."""
    if interactive():
        from tqdm.auto import tqdm

        return tqdm(total=total, initial=initial, desc=desc, unit=unit, dynamic_ncols=True)
    return PlainProgress(total, desc, unit, every_pct=every_pct, initial=initial)


__all__ = ["PlainProgress", "echo", "interactive", "progress_bar"]
