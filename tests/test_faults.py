"""Fault injection (issue 43): one test per fault the issue lists, each failing on the code
before its fix. The faults are grouped as the issue numbers them: 1 edited evidence, 2 locks
and temporary names, 3 checkpoint metadata, 4 damage, 5 evaluation knobs, 6 unchecked values.
"""

import json
import os
import shutil
import stat

import h5py
import pytest

from paper_repro import cli, demos, envs, io, stats, train
from paper_repro.config import NetConfig, TrainConfig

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


# ----------------------------------------------------------------------------- 6. unchecked values


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    path = tmp_path_factory.mktemp("data") / "lift.hdf5"
    demos.collect("lift", episodes=3, out=path)
    return path


def tiny(dataset, **kw) -> TrainConfig:
    base = dict(dataset=str(dataset), net=NetConfig(kind="mlp", width=32, depth=1, time_dim=8),
                batch_size=16, train_steps=20, log_every=5, val_every=10, val_windows=16,
                ckpt_every=10)
    return TrainConfig(**(base | kw))


def _fake_run(tmp_path, task="lift"):
    run = tmp_path / "run"
    (run / "policy").mkdir(parents=True)
    (run / "run.json").write_text(json.dumps({"task": task}))
    return run


def test_6a_a_negative_time_limit_is_an_error_naming_the_knob(tmp_path, capsys):
    with pytest.raises(ValueError, match="'time_limit'.*>= 0.05"):
        envs.make("lift", time_limit=-5)
    code = cli.main(["eval", "--policy", str(_fake_run(tmp_path)), "--out",
                     str(tmp_path / "x.csv"), "--knob", "time_limit=-5"])
    assert code == 2 and "knob 'time_limit' of task 'lift'" in capsys.readouterr().err


def test_6b_a_demo_action_of_1e6_is_reported_with_its_demo_index(dataset, tmp_path, capsys):
    bad = tmp_path / "bad.hdf5"
    shutil.copy(dataset, bad)
    with h5py.File(bad, "r+") as f:
        f["data/demo_1/actions"][3, 2] = 1e6
    capsys.readouterr()
    train.train(tiny(bad, train_steps=2, log_every=1, val_every=2, ckpt_every=2),
                tmp_path / "run", quiet=True)
    err = capsys.readouterr().err
    assert "demo_1 (demo index 1)" in err and "action bounds" in err and "1e+06" in err
    assert "demo_0" not in err and "demo_2" not in err


@pytest.mark.parametrize("knob, value", [("time_limit", "x"), ("grip_steps", 2.5),
                                         ("binary_grip", "yes"), ("cube_half", float("nan"))])
def test_6c_a_wrong_knob_type_names_the_knob(knob, value):
    with pytest.raises(ValueError, match=f"knob '{knob}' of task 'lift'"):
        envs.make("lift", **{knob: value})
