"""Files: atomic writes, CSV tables with provenance, the output root, ``NAME=VALUE`` values.

Every file the package writes goes through ``atomic_write`` (a fsynced temporary file in the
same directory, then ``os.replace``), so a crash or a kill never leaves a half-written file
under the final name.

``out_root()`` is ``$PAPER_REPRO_OUT`` (the tests point it at a temporary directory) or the
repository root; ``save_table`` writes ``<out_root>/results/<name>.csv``.
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import os
from pathlib import Path


def atomic_write(path: str | os.PathLike, data: bytes) -> Path:
    """Write ``data`` to ``path`` via a fsynced temporary file and ``os.replace``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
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


def out_root() -> Path:
    """Where ``figures/`` and ``results/`` go: ``$PAPER_REPRO_OUT`` or the repository root."""
    return Path(os.environ.get("PAPER_REPRO_OUT", Path(__file__).resolve().parents[1]))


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
