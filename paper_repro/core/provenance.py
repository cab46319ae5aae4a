"""How a result was made: one flat dict every results CSV and figure records.

``collect(**extra)`` returns the git sha, and whether tracked files had uncommitted changes,
of the code this process runs (``results/``, ``figures/`` and ``README.md``, whose claims
and Table 1 blocks ``paper-repro claims --readme`` writes, are outputs, not code: see
``git_sha`` / ``git_dirty``): both are taken when this module is first imported (every
module that writes results imports it as it loads), so a job that runs for hours records
the code it started with even if the checkout moves on meanwhile; ``git_sha_at_write`` is
added when HEAD has moved since. Then the package, Python, torch and MuJoCo versions, the
torch thread count, the machine (CPU model, core count, platform; no host name), the UTC
date, plus whatever the caller adds (profile, seeds, episodes, wall time, ...).
"""

from __future__ import annotations

import datetime as _dt
import os
import platform
import subprocess
from pathlib import Path

import torch

from paper_repro import __version__

_ROOT = Path(__file__).resolve().parents[2]


def _git(*args: str) -> str:
    try:
        out = subprocess.run(["git", *args], cwd=_ROOT, capture_output=True, text=True,
                             timeout=10, check=True)
        return out.stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return ""


# what the code writes (README.md: its generated blocks): not code, for the two checks below
OUTPUTS = ("results", "figures", "README.md")
_CODE = (".", *(f":(exclude){d}" for d in OUTPUTS))  # git pathspec: the tree less OUTPUTS


def git_sha() -> str:
    """The last commit that changed the code (anything outside ``OUTPUTS``): HEAD, unless
    only results-only commits came after it (a long run commits its rows as it goes, and
    they still belong to the code that made them); ``"unknown"`` outside a git checkout."""
    return (_git("log", "-1", "--format=%H", "--", *_CODE) or _git("rev-parse", "HEAD")
            or "unknown")


def git_dirty() -> bool:
    """Whether tracked files outside ``OUTPUTS`` differ from the commit (untracked files
    are ignored; rows appended to ``results/`` do not make the code dirty)."""
    return bool(_git("status", "--porcelain", "--untracked-files=no", "--", *_CODE))


def commit_outputs(paths, message: str, root: Path = _ROOT) -> bool:
    """``git add`` and commit ``paths`` alone (each under ``OUTPUTS`` of the checkout
    ``root``, default this one: a results-only commit, so ``git_sha`` keeps naming the code);
    returns whether a commit was made (``False``: the files are as committed). ``ValueError``
    for a path outside ``OUTPUTS``, ``subprocess.CalledProcessError`` if git fails."""
    root, rel = Path(root).resolve(), []
    for path in paths:
        full = (root / path).resolve()
        r = full.relative_to(root) if full.is_relative_to(root) else Path("..")
        if not r.parts or r.parts[0] not in OUTPUTS:
            raise ValueError(f"{path}: only {', '.join(OUTPUTS)} of {root} are "
                             "committed by a run")
        rel.append(r.as_posix())
    if not rel:
        return False

    def git(*args: str) -> subprocess.CompletedProcess:
        return subprocess.run(["git", *args], cwd=root, capture_output=True, text=True,
                              timeout=60)

    git("add", "--", *rel).check_returncode()
    if git("diff", "--cached", "--quiet", "--", *rel).returncode == 0:
        return False  # the files are as committed
    git("commit", "-q", "-m", message, "--", *rel).check_returncode()
    return True


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


# columns that differ between two runs of the same code: collect()'s provenance and the timings
VOLATILE = frozenset({"git_sha", "git_dirty", "git_sha_at_write", "package_version", "python",
                      "torch", "mujoco", "torch_threads", "cpu", "cpu_capability", "cores",
                      "platform", "date_utc", "wall_time_s", "step_time_s", "policy_ms_per_call"})


def collect(**extra) -> dict:
    """Provenance dict; keyword arguments are added (and win over the defaults)."""
    try:
        import mujoco
        mujoco_version = mujoco.__version__
    except ImportError:
        mujoco_version = "absent"

    sha_now = git_sha()
    meta = {
        "git_sha": CODE_SHA,
        "git_dirty": CODE_DIRTY,
        "package_version": __version__,
        "python": platform.python_version(),
        "torch": torch.__version__,
        "mujoco": mujoco_version,
        "torch_threads": torch.get_num_threads(),
        "cpu": cpu_model(),
        # the vectorised kernels ATen dispatches to (e.g. AVX2, AVX512): conv trainings
        # differ in their last bits between two; ATEN_CPU_CAPABILITY=avx2 forces the AVX2 ones
        "cpu_capability": torch.backends.cpu.get_cpu_capability(),
        "cores": os.cpu_count(),
        "platform": platform.platform(),
        "date_utc": _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
    }
    if sha_now != CODE_SHA:
        meta["git_sha_at_write"] = sha_now
    meta.update(extra)
    return meta


# the checkout's state when this process imported the package (the code it runs)
CODE_SHA, CODE_DIRTY = git_sha(), git_dirty()
