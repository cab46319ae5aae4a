"""Fault injection (issue 43): one test per fault the issue lists, each failing on the code
before its fix. The faults are grouped as the issue numbers them: 1 edited evidence, 2 locks
and temporary names, 3 checkpoint metadata, 4 damage, 5 evaluation knobs, 6 unchecked values.
"""

import os
import stat

import pytest

from paper_repro import io, stats

# ----------------------------------------------------------------------------- 4. damage


def test_4a_atomic_write_refuses_a_non_regular_target(tmp_path):
    fifo = tmp_path / "out.csv"
    os.mkfifo(fifo)  # a device node as root; a FIFO needs no privilege and is as non-regular
    with pytest.raises(ValueError, match="not a regular file"):
        io.atomic_write(fifo, b"x")
    assert stat.S_ISFIFO(fifo.stat().st_mode)  # still the FIFO, not replaced by a file
    assert not list(tmp_path.glob(".*tmp*"))


def test_4b_wilson_and_newcombe_bounds_reach_0_and_1_exactly():
    assert stats.wilson_interval(100, 100)[1] == 1.0
    assert stats.wilson_interval(0, 100)[0] == 0.0
    for k, n in [(100, 100), (0, 100), (1, 1), (7, 7), (0, 3), (299, 300)]:
        low, high = stats.wilson_interval(k, n)
        assert 0.0 <= low <= k / n <= high <= 1.0
    for counts in [(100, 100, 0, 100), (0, 100, 100, 100), (5, 5, 5, 5), (3, 3, 0, 7)]:
        d, low, high = stats.newcombe(*counts)
        assert -1.0 <= low <= d <= high <= 1.0
    assert stats.newcombe(100, 100, 0, 100)[2] == 1.0
    assert stats.newcombe(0, 100, 100, 100)[1] == -1.0
