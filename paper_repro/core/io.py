"""Files: atomic writes, CSV tables with provenance, the output root, ``NAME=VALUE`` values.

Every file the package writes goes through ``atomic_write`` (a fsynced temporary file in the
same directory, then ``os.replace``), so a crash or a kill never leaves a half-written file
under the final name.

``out_root()`` is where ``figures/``, ``results/`` and ``runs/`` go: the root set by
``use_roots`` (the notebooks' parameters, ``paper-repro repro``), else ``$PAPER_REPRO_OUT``
(the tests point it at a temporary directory), else the repository root. Only the ``full``
profile writes into the repository (``default_out_root``): any other profile writes under the
git-ignored ``out/<profile>/``, so a quick run never overwrites the committed results.
``save_table`` writes ``<out_root>/results/<name>.csv``; ``cache_base()`` holds the cached
artefacts (``cache.cache_root``).
"""

from __future__ import annotations

import contextlib
import csv
import fcntl
import glob
import hashlib
import io
import json
import os
import stat
from pathlib import Path

import h5py


def check_regular(path: str | os.PathLike) -> Path:
    """``path`` if it is absent or a regular file (or a link to one); a ``ValueError`` naming
    it when it is something else (a directory, a FIFO, a device node, a socket), which an
    ``os.replace`` would silently swap for a file (as root, even ``/dev/sda``)."""
    path = Path(path)
    try:
        mode = path.stat().st_mode
    except FileNotFoundError:
        return path
    if not stat.S_ISREG(mode):
        raise ValueError(f"{path} exists and is not a regular file; refusing to replace it")
    return path


def tmp_name(path: str | os.PathLike) -> Path:
    """The temporary name this process writes ``path`` under: ``.<name>.tmp-<pid>`` beside
    it, so two processes never share one (``locked`` removes those of dead processes)."""
    path = Path(path)
    return path.with_name(f".{path.name}.tmp-{os.getpid()}")


def atomic_write(path: str | os.PathLike, data: bytes) -> Path:
    """Write ``data`` to ``path`` via a fsynced temporary file and ``os.replace``; refuses a
    ``path`` that is not a regular file (``check_regular``)."""
    path = check_regular(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = tmp_name(path)
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path


@contextlib.contextmanager
def atomic_h5(out: str | os.PathLike):
    """An HDF5 file opened for writing at this process's ``tmp_name(out)`` and renamed to
    ``out`` only if the ``with`` block succeeds (demos, feature caches), under ``out``'s lock
    (``locked``: a second writer exits with "locked by pid N"; dead writers' temporary files
    are removed): a crash never leaves a partial file, two processes never write one."""
    out = check_regular(out)
    tmp = tmp_name(out)
    with locked(out):
        try:
            with h5py.File(tmp, "w") as f:
                yield f
            os.replace(tmp, out)
        finally:
            tmp.unlink(missing_ok=True)


class LockedError(BlockingIOError):
    """Another live process holds the artefact's lock (``locked``)."""


_HELD: dict[Path, int] = {}  # lock file -> depth: this process's locks (re-entrant)


def lock_path(target: str | os.PathLike) -> Path:
    """The lock file of an artefact (a run directory, a demo or feature file):
    ``.<name>.lock`` beside it."""
    target = Path(target).resolve()
    return target.with_name(f".{target.name}.lock")


def _acquire(path: Path, wait: bool, target) -> int:
    """An open descriptor of ``path`` holding its ``flock``; retried when the file was
    removed (by its previous holder's release) between the open and the lock."""
    while True:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | (0 if wait else fcntl.LOCK_NB))
        except BlockingIOError:
            holder = os.pread(fd, 32, 0).decode(errors="replace").strip() or "unknown"
            os.close(fd)
            raise LockedError(f"{target} is locked by pid {holder} (another process writes "
                              "it); wait for it to finish or stop it") from None
        try:
            if os.stat(path).st_ino == os.fstat(fd).st_ino:
                return fd
        except FileNotFoundError:
            pass
        os.close(fd)


@contextlib.contextmanager
def locked(target: str | os.PathLike, wait: bool = False):
    """Hold the advisory ``fcntl`` lock of the artefact ``target`` (``lock_path``) for the
    ``with`` block. Another process holding it: ``wait`` for it, else a ``LockedError``
    "``<target>`` is locked by pid N" (the command line exits 2). The lock file holds its
    holder's pid and is removed on release; the kernel drops the lock when its holder dies,
    so a killed process never leaves the artefact locked. Re-entrant within one process. On
    taking the lock, the temporary files of dead writers of ``target`` (``tmp_name``: no live
    writer is left) are removed."""
    path = lock_path(target)
    if path in _HELD:
        _HELD[path] += 1
        try:
            yield path
        finally:
            _HELD[path] -= 1
        return
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = _acquire(path, wait, target)
    try:
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        for stale in path.parent.glob(f".{glob.escape(path.name[1:-5])}.tmp-*"):
            stale.unlink(missing_ok=True)
        _HELD[path] = 1
        try:
            yield path
        finally:
            del _HELD[path]
            path.unlink(missing_ok=True)  # while still locked: see _acquire
    finally:
        os.close(fd)  # releases the lock


def sha256_file(path: str | os.PathLike) -> str:
    """Hex sha256 of a file's bytes, read in 1 MiB blocks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def write_csv(path: str | os.PathLike, rows: list[dict]) -> Path:
    """``rows`` (dicts with the same keys) as CSV, written atomically."""
    buf = io.StringIO()
    writer = csv.DictWriter(buf, list(rows[0]), lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    return atomic_write(path, buf.getvalue().encode())


REPO_ROOT = Path(__file__).resolve().parents[2]
_ROOTS: dict[str, Path] = {}  # set by use_roots: "out", "cache"
ENV_VARS = ("PAPER_REPRO_OUT", "PAPER_REPRO_CACHE")


def out_root() -> Path:
    """Where ``figures/``, ``results/`` and ``runs/`` go: ``use_roots``' output root, else
    ``$PAPER_REPRO_OUT``, else the repository root."""
    if "out" in _ROOTS:
        return _ROOTS["out"]
    return Path(os.environ.get("PAPER_REPRO_OUT", REPO_ROOT))


def cache_base() -> Path:
    """Where cached artefacts go (``cache.cache_root`` adds the profile): ``use_roots``'
    cache root, else ``$PAPER_REPRO_CACHE``, else ``<out_root>/cache``."""
    if "cache" in _ROOTS:
        return _ROOTS["cache"]
    return Path(os.environ.get("PAPER_REPRO_CACHE") or out_root() / "cache")


def default_out_root(profile: str) -> Path:
    """The repository root for the ``full`` profile (its figures and results are committed),
    the git-ignored ``<repository>/out/<profile>/`` for any other."""
    if not isinstance(profile, str) or not profile or "/" in profile:
        raise ValueError(f"profile must be a profile name, got {profile!r}")
    return REPO_ROOT if profile == "full" else REPO_ROOT / "out" / profile


def use_roots(profile: str, out: str | os.PathLike | None = None,
              cache: str | os.PathLike | None = None) -> tuple[Path, Path]:
    """Point this process's outputs at ``out`` (default ``$PAPER_REPRO_OUT``, else
    ``default_out_root(profile)``) and its cache at ``cache`` (default
    ``$PAPER_REPRO_CACHE``, else ``<out>/cache``); returns ``(out_root, cache_base)``. The
    notebooks call it from their parameters, ``paper-repro repro`` and ``claims`` from
    ``--profile``."""
    root = Path(out) if out else Path(os.environ.get("PAPER_REPRO_OUT")
                                      or default_out_root(profile))
    base = Path(cache) if cache else Path(os.environ.get("PAPER_REPRO_CACHE")
                                          or root / "cache")
    _ROOTS.update(out=root.resolve(), cache=base.resolve())
    return _ROOTS["out"], _ROOTS["cache"]


@contextlib.contextmanager
def roots(profile: str, out: str | os.PathLike | None = None,
          cache: str | os.PathLike | None = None):
    """``use_roots`` for the ``with`` block only (the command line: nothing leaks into a
    test that calls ``cli.main`` in-process), also as ``$PAPER_REPRO_OUT`` and
    ``$PAPER_REPRO_CACHE`` so spawned workers inherit it; yields ``(out_root, cache_base)``."""
    saved, env = dict(_ROOTS), {k: os.environ.get(k) for k in ENV_VARS}
    try:
        roots_ = use_roots(profile, out, cache)
        os.environ.update(zip(ENV_VARS, map(str, roots_), strict=True))
        yield roots_
    finally:
        _ROOTS.clear()
        _ROOTS.update(saved)
        for k, v in env.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def read_json(path: str | os.PathLike):
    """The JSON in ``path``; a ``ValueError`` naming the file when it is not JSON (a
    ``FileNotFoundError`` naming it when it is missing)."""
    path = Path(path)
    try:
        return json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise ValueError(f"{path} is not valid JSON ({err}); remove or restore it") from None


def save_table(df, name: str, meta: dict) -> Path:
    """Write ``results/<name>.csv`` with the provenance ``meta`` as extra constant columns
    (a column the table already has wins)."""
    df = df.copy()
    for k, v in meta.items():
        if k not in df.columns:
            df[k] = str(v) if isinstance(v, list | dict) else v
    return atomic_write(out_root() / "results" / f"{name}.csv", df.to_csv(index=False).encode())


def parse_value(raw: str):
    """A command-line value: JSON where it parses (``3``, ``0.5``, ``[64, 64]``, ``null``,
    ``"pink"``), else the string itself (``pink``)."""
    try:
        return json.loads(raw)
    except json.JSONDecodeError:
        return raw


def parse_assignment(item: str, what: str = "NAME=VALUE") -> tuple[str, object]:
    """``"name=value"`` -> ``(name, parse_value(value))``; ``ValueError`` naming ``what``."""
    name, sep, raw = item.partition("=")
    if not sep or not name:
        raise ValueError(f"expected {what}, got {item!r}")
    return name, parse_value(raw)
