"""Compare the committed raw files of every run with those of another commit.

    python scripts/compare_raw.py REF [--tasks lift can]

For each run under ``results/raw/`` (its ``seed<k>.{metrics,val,evals}.csv.gz``), reads the
same file at git ``REF`` and reports whether every value is the same but the columns that
record when, where and how fast it ran (provenance and timings). A run that reproduces
``REF``'s bit for bit prints ``same``; else the columns that differ, or ``missing at REF``.
Used to show that a release at new code reproduces an earlier one's runs.
"""

from __future__ import annotations

import argparse
import gzip
import io
import subprocess
import sys
from pathlib import Path

import pandas as pd

from paper_repro.core.provenance import VOLATILE

ROOT = Path(__file__).resolve().parents[1]
KINDS = ("metrics", "val", "evals")


def _at(ref: str, path: Path) -> pd.DataFrame | None:
    """The gzipped CSV ``path`` as committed at ``ref`` (``None`` if it is not there)."""
    rel = path.relative_to(ROOT).as_posix()
    out = subprocess.run(["git", "-C", str(ROOT), "show", f"{ref}:{rel}"], capture_output=True)
    if out.returncode != 0:
        return None
    return pd.read_csv(io.BytesIO(gzip.decompress(out.stdout)), dtype=str)


def compare(ref: str, tasks: list[str] | None = None) -> list[tuple[str, str]]:
    """``(run, verdict)`` for every run of ``results/raw/`` (of ``tasks``, if given)."""
    rows = []
    for run_json in sorted((ROOT / "results" / "raw").glob("*/*/seed*.run.json")):
        task = run_json.parts[-3].split("-")[0]
        if tasks and task not in tasks:
            continue
        name = f"{run_json.parts[-3]}/{run_json.parts[-2]}/{run_json.name.split('.')[0]}"
        differ, missing = [], []
        for kind in KINDS:
            path = run_json.with_name(run_json.name.replace("run.json", f"{kind}.csv.gz"))
            if not path.is_file():
                continue
            old, new = _at(ref, path), pd.read_csv(path, dtype=str)
            if old is None:
                missing.append(kind)
                continue
            kept = [c for c in new.columns if c not in VOLATILE]
            if kept != [c for c in old.columns if c not in VOLATILE] or len(old) != len(new):
                differ.append(f"{kind}: columns or length")
                continue
            cols = [c for c in kept if not old[c].fillna("").equals(new[c].fillna(""))]
            differ += [f"{kind}.{c}" for c in cols]
        verdict = ("missing at REF: " + ", ".join(missing) if missing else
                   "differ: " + ", ".join(differ) if differ else "same")
        rows.append((name, verdict))
    return rows


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("ref", help="the git commit to compare with (e.g. an earlier release)")
    parser.add_argument("--tasks", nargs="*", help="only these tasks")
    args = parser.parse_args(argv)
    rows = compare(args.ref, args.tasks)
    for name, verdict in rows:
        print(f"{name:45s} {verdict}")
    same = sum(v == "same" for _, v in rows)
    print(f"{same} of {len(rows)} runs the same as at {args.ref}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
