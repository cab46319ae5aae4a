"""Tests of paper_repro.core.io: atomic writes, CSV tables, the output root, NAME=VALUE values."""

import csv
import hashlib
import json
import os

import pandas as pd
import pytest

from paper_repro.core import checkpoint, io


def test_atomic_write_replaces_the_file_and_leaves_no_temporary(tmp_path):
    path = tmp_path / "sub" / "a.bin"
    assert io.atomic_write(path, b"one") == path  # parent directories are created
    assert path.read_bytes() == b"one"
    io.atomic_write(path, b"two")
    assert path.read_bytes() == b"two"
    assert sorted(p.name for p in path.parent.iterdir()) == ["a.bin"]


def test_atomic_write_keeps_the_old_file_when_the_write_fails(tmp_path, monkeypatch):
    path = tmp_path / "a.txt"
    io.atomic_write(path, b"old")

    def fail(*args):
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", fail)
    with pytest.raises(OSError, match="disk full"):
        io.atomic_write(path, b"new")
    assert path.read_bytes() == b"old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.txt"]  # temporary removed


def test_sha256_file(tmp_path):
    data = os.urandom(3 << 20)  # several 1 MiB blocks
    (tmp_path / "x").write_bytes(data)
    assert io.sha256_file(tmp_path / "x") == hashlib.sha256(data).hexdigest()


def test_write_csv(tmp_path):
    rows = [{"a": 1, "b": "x"}, {"a": 2, "b": "y,z"}]
    io.write_csv(tmp_path / "t.csv", rows)
    with open(tmp_path / "t.csv", newline="") as f:
        assert list(csv.DictReader(f)) == [{"a": "1", "b": "x"}, {"a": "2", "b": "y,z"}]
    assert (tmp_path / "t.csv").read_text().splitlines()[0] == "a,b"


def test_out_root_and_save_table(tmp_path, monkeypatch):
    monkeypatch.setenv("PAPER_REPRO_OUT", str(tmp_path))
    assert io.out_root() == tmp_path
    df = pd.DataFrame({"a": [1, 2], "git_sha": ["mine", "mine"]})
    path = io.save_table(df, "tab", {"git_sha": "abc", "seeds": [0, 1], "profile": "smoke"})
    assert path == tmp_path / "results" / "tab.csv"
    back = pd.read_csv(path)
    assert list(back.columns) == ["a", "git_sha", "seeds", "profile"]
    assert list(back["git_sha"]) == ["mine", "mine"]  # a column the table has wins
    assert list(back["seeds"]) == ["[0, 1]"] * 2 and list(back["profile"]) == ["smoke"] * 2
    assert "seeds" not in df  # the caller's frame is not changed
    monkeypatch.delenv("PAPER_REPRO_OUT")
    assert (io.out_root() / "paper_repro" / "core" / "io.py").is_file()  # the repo root


@pytest.mark.parametrize("raw, value", [("3", 3), ("0.5", 0.5), ("[64, 64]", [64, 64]),
                                        ("null", None), ('"pink"', "pink"), ("pink", "pink"),
                                        ("true", True), ("", ""), ("{bad", "{bad")])
def test_parse_value_is_json_else_the_string(raw, value):
    assert io.parse_value(raw) == value


def test_parse_assignment():
    assert io.parse_assignment("net.width=32") == ("net.width", 32)
    assert io.parse_assignment("a=b=c") == ("a", "b=c")  # split at the first '='
    assert io.parse_assignment("a=") == ("a", "")
    for bad in ("a", "=3", ""):
        with pytest.raises(ValueError, match=r"expected TASK.KNOB=VALUE, got"):
            io.parse_assignment(bad, "TASK.KNOB=VALUE")
    with pytest.raises(ValueError, match="expected NAME=VALUE"):
        io.parse_assignment("x")


def test_checkpoint_json_bytes_round_trip():
    obj = {"a": [1, 2], "b": {"c": None}}
    blob = checkpoint.json_bytes(obj)
    assert blob.endswith(b"\n") and json.loads(blob) == obj
