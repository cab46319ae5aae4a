"""Execute the numbered notebooks in order, headlessly (``make repro``; the tests use it too).

    python notebooks/run.py --profile smoke|full [--only 01 02] [--out DIR]

Each notebook reads ``PAPER_REPRO_PROFILE`` in its parameters cell and writes figures to
``<out>/figures`` and tables to ``<out>/results`` (``<out>`` = ``PAPER_REPRO_OUT``, default the
repository root). The executed copies go to ``<out>/runs/notebooks/`` (git-ignored); the
notebooks in git stay without outputs.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent


def notebooks(only=()):
    found = sorted(HERE.glob("[0-9][0-9]_*.ipynb"))
    if only:
        found = [p for p in found if any(p.name.startswith(o) for o in only)]
        if not found:
            raise SystemExit(f"no notebook matches {list(only)}")
    return found


def run(path: Path, profile: str, out: Path, timeout: int) -> float:
    import nbclient
    import nbformat

    nb = nbformat.read(path, as_version=4)
    os.environ["PAPER_REPRO_PROFILE"] = profile
    os.environ["PAPER_REPRO_OUT"] = str(out)
    os.environ.setdefault("MUJOCO_GL", "egl")
    t0 = time.perf_counter()
    client = nbclient.NotebookClient(nb, timeout=timeout, kernel_name="python3",
                                     resources={"metadata": {"path": str(HERE)}})
    try:
        client.execute()
    finally:
        dest = out / "runs" / "notebooks"
        dest.mkdir(parents=True, exist_ok=True)
        tmp = dest / (path.name + ".tmp")
        nbformat.write(nb, tmp)
        os.replace(tmp, dest / path.name)
    return time.perf_counter() - t0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--profile", choices=("smoke", "full"), default="full")
    ap.add_argument("--only", nargs="*", default=(), help="notebook number prefixes, e.g. 01")
    ap.add_argument("--out", type=Path, default=Path(os.environ.get("PAPER_REPRO_OUT",
                                                                     HERE.parent)))
    ap.add_argument("--timeout", type=int, default=3 * 3600, help="seconds per cell")
    args = ap.parse_args(argv)
    for path in notebooks(args.only):
        print(f"[{args.profile}] {path.name} ...", flush=True)
        try:
            dt = run(path, args.profile, args.out.resolve(), args.timeout)
        except Exception as err:  # nbclient's CellExecutionError carries the traceback
            print(f"FAILED {path.name}: {err}", file=sys.stderr)
            return 1
        print(f"[{args.profile}] {path.name} done in {dt:.0f} s", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
