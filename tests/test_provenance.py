"""Provenance records the code the process runs, not wherever the checkout moved since."""

from paper_repro import provenance


def test_collect_has_the_basics_and_the_extras():
    meta = provenance.collect(profile="smoke", seeds=[0])
    assert (meta["git_sha"], meta["git_dirty"]) == (provenance.CODE_SHA, provenance.CODE_DIRTY)
    assert meta["profile"] == "smoke" and meta["seeds"] == [0] and meta["cores"] >= 1
    assert "git_sha_at_write" not in meta  # HEAD has not moved during the test


def test_a_moved_head_keeps_the_import_time_sha(monkeypatch):
    monkeypatch.setattr(provenance, "git_sha", lambda: "f" * 40)
    meta = provenance.collect()
    assert meta["git_sha"] == provenance.CODE_SHA != "f" * 40
    assert meta["git_sha_at_write"] == "f" * 40
