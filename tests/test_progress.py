"""Headless progress: a line every interval with done/total, rate and ETA when stderr is not
a terminal; tqdm on a terminal; nothing when disabled."""

import io as _io
import re
import sys

from paper_repro.core import progress


def test_headless_bar_prints_done_total_rate_and_eta():
    out = _io.StringIO()
    bar = progress.HeadlessBar(total=10, desc="eval hybridflow", unit="ep", interval_s=0.0,
                               file=out)
    bar.update(4)
    bar.set_postfix(attempts=5)
    bar.close()
    bar.close()  # once
    lines = out.getvalue().splitlines()
    assert len(lines) == 2
    assert re.fullmatch(r"\[eval hybridflow\] 4/10 ep \(40%\), [0-9.e+]+ ep/s, "
                        r"elapsed 0:00:00, ETA 0:00:00", lines[0]), lines[0]
    assert lines[1].endswith(", attempts=5")


def test_headless_bar_waits_for_the_interval(monkeypatch):
    out = _io.StringIO()
    monkeypatch.setenv("PAPER_REPRO_PROGRESS_S", "3600")
    bar = progress.HeadlessBar(total=None, desc="x", initial=2, file=out)
    for _ in range(100):
        bar.update()
    assert out.getvalue() == "" and bar.interval_s == 3600
    bar.close()
    assert out.getvalue().startswith("[x] 102 it, ") and "ETA" not in out.getvalue()


def test_bar_picks_tqdm_on_a_terminal_and_lines_elsewhere(monkeypatch):
    monkeypatch.setattr(sys.stderr, "isatty", lambda: False, raising=False)
    assert isinstance(progress.bar(total=3), progress.HeadlessBar)
    silent = progress.bar(total=3, disable=True)
    silent.update(2)
    assert silent.n == 2
    monkeypatch.setattr(sys.stderr, "isatty", lambda: True, raising=False)
    from tqdm import tqdm

    tty = progress.bar(total=3, desc="t")
    assert isinstance(tty, tqdm)
    tty.close()
