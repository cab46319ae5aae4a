"""Progress that works headless: a tqdm bar in a terminal, a line every ~30 s elsewhere.

    bar = progress.bar(total=100, desc="eval hybridflow", unit="ep", disable=quiet)
    bar.update(10)
    bar.close()

When stderr is a terminal, ``bar`` is a tqdm bar. When it is not (``make repro`` into a log,
CI, ``nohup``), tqdm's carriage-return redraws would pile up into one unreadable line, and a
disabled bar says nothing for hours; ``bar`` is then a ``HeadlessBar``, which prints to
stderr, at most every ``interval_s`` seconds (default ``INTERVAL_S = 30``,
``$PAPER_REPRO_PROGRESS_S`` overrides) and once when it closes, a line such as::

    [eval hybridflow] 40/100 ep (40%), 1.3 ep/s, elapsed 0:00:31, ETA 0:00:46

``rate = done / elapsed``; ``ETA = (total - done) / rate``.
"""

from __future__ import annotations

import datetime
import os
import sys
import time

from tqdm import tqdm

INTERVAL_S = 30.0


def _clock(seconds: float) -> str:
    return str(datetime.timedelta(seconds=round(max(seconds, 0.0))))


class HeadlessBar:
    """A tqdm-like counter that prints one line every ``interval_s`` seconds (see the module
    docstring); ``update``, ``set_postfix``, ``close`` and the context manager as in tqdm."""

    def __init__(self, total: int | None = None, desc: str = "", unit: str = "it",
                 initial: int = 0, interval_s: float | None = None, file=None):
        env = os.environ.get("PAPER_REPRO_PROGRESS_S")
        self.interval_s = float(env) if interval_s is None and env else (
            INTERVAL_S if interval_s is None else interval_s)
        self.total, self.desc, self.unit = total, desc, unit
        self.n = self.initial = initial
        self.file = file or sys.stderr
        self.postfix = ""
        self._start = self._last = time.monotonic()
        self._closed = False

    def line(self) -> str:
        """The progress line for the current count."""
        elapsed = time.monotonic() - self._start
        done = self.n - self.initial
        rate = done / elapsed if elapsed > 0 else 0.0
        text = f"[{self.desc}] {self.n}"
        if self.total:
            text += f"/{self.total} {self.unit} ({100 * self.n / self.total:.0f}%)"
        else:
            text += f" {self.unit}"
        text += f", {rate:.3g} {self.unit}/s, elapsed {_clock(elapsed)}"
        if self.total and rate > 0:
            text += f", ETA {_clock((self.total - self.n) / rate)}"
        return text + (f", {self.postfix}" if self.postfix else "")

    def update(self, n: int = 1) -> None:
        self.n += n
        now = time.monotonic()
        if now - self._last >= self.interval_s:
            self._last = now
            print(self.line(), file=self.file, flush=True)

    def set_postfix(self, refresh: bool = True, **values) -> None:
        self.postfix = ", ".join(f"{k}={v}" for k, v in values.items())

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            print(self.line(), file=self.file, flush=True)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class _Silent:
    """The bar of ``disable=True``: counts, prints nothing."""

    def __init__(self, total=None, initial: int = 0, **_):
        self.total, self.n = total, initial

    def update(self, n: int = 1) -> None:
        self.n += n

    def set_postfix(self, refresh: bool = True, **values) -> None:
        pass

    def close(self) -> None:
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        pass


def bar(total: int | None = None, desc: str = "", unit: str = "it", initial: int = 0,
        disable: bool = False):
    """A progress bar: tqdm on a terminal, ``HeadlessBar`` otherwise, silent when
    ``disable``."""
    if disable:
        return _Silent(total=total, initial=initial)
    if sys.stderr.isatty():
        return tqdm(total=total, desc=desc, unit=unit, initial=initial)
    return HeadlessBar(total=total, desc=desc, unit=unit, initial=initial)
