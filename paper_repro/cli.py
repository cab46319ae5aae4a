"""The ``paper-repro`` command line.

Each subcommand lives in the module that owns the concept; the module exposes
``add_parser(subparsers)`` which registers the subcommand and sets ``func``.
Errors in user input (``ValueError``, ``TypeError``, ``FileNotFoundError``, ``KeyError``)
print one line and exit with status 2; a flag outside its ``choices`` is argparse's usage
error (usage plus one error line, status 2).
"""

from __future__ import annotations

import argparse
import importlib
import sys

# module -> subcommands it registers (imported lazily so `--help` stays fast)
_COMMAND_MODULES = ("demos", "train", "evaluate", "bench", "pipeline", "claims", "viz.rerun")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="paper-repro", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    for mod_name in _COMMAND_MODULES:
        try:
            mod = importlib.import_module(f"paper_repro.{mod_name}")
        except ModuleNotFoundError as err:  # a module of the package not written yet
            if err.name and err.name.startswith("paper_repro"):
                continue
            raise
        mod.add_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        result = args.func(args)
    except (ValueError, TypeError, FileNotFoundError, KeyError) as err:
        msg = err.args[0] if isinstance(err, KeyError) and err.args else err
        print(f"paper-repro {args.command}: error: {msg}", file=sys.stderr)
        return 2
    return int(result or 0)


if __name__ == "__main__":
    sys.exit(main())
