"""Provenance records the code the process runs, not wherever the checkout moved since."""

import os
import subprocess
import sys

from paper_repro.core import provenance


def test_collect_has_the_basics_and_the_extras():
    meta = provenance.collect(profile="smoke", seeds=[0])
    assert (meta["git_sha"], meta["git_dirty"]) == (provenance.CODE_SHA, provenance.CODE_DIRTY)
    assert meta["profile"] == "smoke" and meta["seeds"] == [0] and meta["cores"] >= 1
    assert "git_sha_at_write" not in meta  # HEAD has not moved during the test


def test_cpu_capability_is_the_kernels_aten_runs_not_the_cpus_flags():
    """Conv trainings differ in their last bits between AVX2 and AVX-512 kernels; the row
    must say which ran, also when ``ATEN_CPU_CAPABILITY`` forced a lower one."""
    code = "from paper_repro.core import provenance; print(provenance.collect()['cpu_capability'])"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, env=os.environ | {"ATEN_CPU_CAPABILITY": "default"})
    assert out.stdout.strip() == "DEFAULT"


def test_a_moved_head_keeps_the_import_time_sha(monkeypatch):
    monkeypatch.setattr(provenance, "git_sha", lambda: "f" * 40)
    meta = provenance.collect()
    assert meta["git_sha"] == provenance.CODE_SHA != "f" * 40
    assert meta["git_sha_at_write"] == "f" * 40


def test_results_are_outputs_not_code(tmp_path, monkeypatch):
    """Rows appended to results/ leave the code clean, and a results-only commit keeps the
    code's sha: a long run's rows name the commit of the code that made them."""
    import subprocess

    def git(*args):
        return subprocess.run(["git", *args], cwd=tmp_path, check=True, capture_output=True,
                              text=True).stdout.strip()

    git("init", "-q")
    git("config", "user.email", "t@t"), git("config", "user.name", "t")
    (tmp_path / "results").mkdir()
    (tmp_path / "code.py").write_text("x = 1\n")
    (tmp_path / "results" / "rows.csv").write_text("a\n")
    git("add", "."), git("commit", "-qm", "code")
    code = git("rev-parse", "HEAD")
    monkeypatch.setattr(provenance, "_ROOT", tmp_path)
    assert provenance.git_sha() == code and not provenance.git_dirty()
    (tmp_path / "results" / "rows.csv").write_text("a\n1\n")
    assert not provenance.git_dirty()
    git("commit", "-qam", "results only")
    assert git("rev-parse", "HEAD") != code and provenance.git_sha() == code
    (tmp_path / "code.py").write_text("x = 2\n")
    assert provenance.git_dirty()
    git("commit", "-qam", "code again")
    assert provenance.git_sha() == git("rev-parse", "HEAD")


def test_commit_outputs_commits_only_the_named_result_files(tmp_path):
    import subprocess

    import pytest

    def git(*args):
        return subprocess.run(["git", *args], cwd=tmp_path, check=True, capture_output=True,
                              text=True).stdout.strip()

    git("init", "-q")
    git("config", "user.email", "t@t"), git("config", "user.name", "t")
    (tmp_path / "code.py").write_text("x = 1\n")
    git("add", "."), git("commit", "-q", "-m", "code")
    (tmp_path / "results" / "raw").mkdir(parents=True)
    (tmp_path / "results" / "raw" / "a.csv").write_text("a\n1\n")
    (tmp_path / "results" / "b.csv").write_text("b\n2\n")
    (tmp_path / "code.py").write_text("x = 2\n")  # an edit of the code: never swept in
    assert provenance.commit_outputs([tmp_path / "results" / "raw" / "a.csv"], "run a",
                                     root=tmp_path)
    assert git("log", "-1", "--format=%s") == "run a"
    assert git("show", "--name-only", "--format=", "HEAD") == "results/raw/a.csv"
    assert not provenance.commit_outputs(["results/raw/a.csv"], "again", root=tmp_path)
    assert git("rev-list", "--count", "HEAD") == "2"
    for bad in ("code.py", tmp_path.parent / "elsewhere.csv", "results/../code.py"):
        with pytest.raises(ValueError, match="only results, figures, README.md of"):
            provenance.commit_outputs([bad], "no", root=tmp_path)
    assert git("diff", "--name-only") == "code.py"  # still uncommitted, as is results/b.csv
    assert git("ls-files", "--others") == "results/b.csv"
