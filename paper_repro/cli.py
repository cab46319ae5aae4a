"""The ``paper-repro`` command line.

Each subcommand lives in the module that owns the concept; the module exposes
``add_parser(subparsers)``, which registers the subcommand (description, usage examples in
its epilog, ``choices=`` where the set is known, help on every flag) and sets ``func`` and
``out_kind`` (what ``--out`` must be: ``"file"`` or ``"dir"``, or a function of the parsed
arguments). ``COMMANDS`` lists them with their one-line help, so ``paper-repro --help``
imports none of them (torch, MuJoCo, pandas stay unloaded: under a second); only the module
of the subcommand given is imported. ``config --list`` prints the fields ``--set`` accepts.

Errors in user input (``ValueError``, ``TypeError``, ``FileNotFoundError``, ``KeyError``,
``OSError`` with the file it concerns) print one line and exit with status 2; ``--out`` is
checked before any work; a flag outside its ``choices`` is argparse's usage error (usage
plus one error line, status 2).
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib
import os
import re
import sys
from pathlib import Path

from paper_repro import __version__
from paper_repro.core.commands import COMMANDS, FORMATTER, describe, examples

DESCRIPTION = """\
Reproduce "HybridFlow: A Two-Step Generative Policy for Robotic Manipulation" on simulated
stand-ins: scripted demonstrations (robomimic HDF5), training of the MeanFlow, flow-matching,
DDPM and shortcut objectives, closed-loop evaluation with every sampler (HybridFlow's 2-NFE
Global Jump + ReNoise + Local Refine, MeanFlow, Euler, DDIM, shortcut), latency benchmarks,
the staged reproduction and the claims table. 'paper-repro COMMAND --help' explains each."""

EPILOG = """\
a five-minute tour:
  paper-repro demos --task lift --episodes 50 --out data/lift.hdf5
  paper-repro train --dataset data/lift.hdf5 --task lift --objective meanflow \\
      --preset smoke --out runs/lift/meanflow/0
  paper-repro eval --policy runs/lift/meanflow/0 --preset smoke --out lift_hf.csv --videos 2
  paper-repro viz-rollout --policy runs/lift/meanflow/0 --out lift.rrd   # then: rerun lift.rrd

the reproduction:
  paper-repro repro --profile smoke --stage all     # minutes; writes under out/smoke/
  paper-repro claims                                # the claims table from results/
  paper-repro config --list train                   # every field --set accepts"""


def _version() -> str:
    return f"paper-repro {__version__}"


def build_parser(argv: list[str] | None = None) -> argparse.ArgumentParser:
    """The parser; the subcommand named in ``argv`` is registered by its module, the others
    by their one-line help only (``None``: every module registers its own, e.g. for tests)."""
    parser = argparse.ArgumentParser(prog="paper-repro", description=DESCRIPTION,
                                     epilog=EPILOG, formatter_class=FORMATTER)
    parser.add_argument("--version", action="version", version=_version(),
                        help="print the package version and exit")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND",
                                title="commands")
    wanted = set(COMMANDS) if argv is None else {next(
        (a for a in argv if not a.startswith("-")), None)}
    for module in dict.fromkeys(m for name, (m, _) in COMMANDS.items() if name in wanted):
        mod = sys.modules[__name__] if module == "cli" else importlib.import_module(
            f"paper_repro.{module}")
        mod.add_parser(sub)  # viz.rerun registers viz-rollout and viz-dataset
    for name, (_, summary) in COMMANDS.items():
        if name not in sub.choices:
            sub.add_parser(name, help=summary, add_help=False)
    return parser


# --------------------------------------------------------------------------- --out


def check_out(path: str | os.PathLike, kind: str, flag: str = "--out") -> None:
    """Fail before any work when ``path`` cannot be the output: a ``"file"`` that is a
    directory, a ``"dir"`` that is a file, a parent that is a file, or no write permission
    in the nearest existing directory (``ValueError`` naming the path)."""
    path = Path(path)
    if kind not in ("file", "dir"):
        raise ValueError(f"out kind must be 'file' or 'dir', got {kind!r}")
    if kind == "file" and path.is_dir():
        raise ValueError(f"{flag} {path} is a directory; give the file to write")
    if kind == "dir" and path.exists() and not path.is_dir():
        raise ValueError(f"{flag} {path} is a file; give a directory")
    parent = path if kind == "dir" else path.parent
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir():
        raise ValueError(f"{flag} {path}: {parent} is a file, not a directory")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise ValueError(f"{flag} {path}: no permission to write in {parent}")


def _check_outs(args: argparse.Namespace) -> None:
    kind = getattr(args, "out_kind", None)
    if kind is None or getattr(args, "out", None) is None:
        return
    check_out(args.out, kind(args) if callable(kind) else kind)


# --------------------------------------------------------------------------- config --list


def _field_docs(cls) -> dict[str, str]:
    """``{field: doc}`` from the ``Attributes:`` section of a dataclass's docstring."""
    text = (cls.__doc__ or "").split("Attributes:", 1)[-1]
    docs: dict[str, str] = {}
    names: list[str] = []
    for line in text.splitlines():
        m = re.match(r"^ {8}([a-z_][a-z0-9_, ]*):\s*(.*)$", line)
        if m:
            names = [n.strip() for n in m[1].split(",")]
            for n in names:
                docs[n] = m[2]
        elif line.startswith(" " * 12) and names:
            for n in names:
                docs[n] += " " + line.strip()
    return docs


def config_fields(cls, prefix: str = "") -> list[tuple[str, str, str, str]]:
    """Every field of the config class ``cls`` as ``(name, type, default, doc)``; nested
    configs are expanded (``net.width``), as ``--set`` addresses them."""
    docs, rows = _field_docs(cls), []
    for f in dataclasses.fields(cls):
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
        if dataclasses.is_dataclass(default):
            rows += config_fields(type(default), f"{prefix}{f.name}.")
            continue
        rows.append((prefix + f.name, str(f.type), repr(default), docs.get(f.name, "")))
    return rows


def _config_classes() -> dict:
    """``{name: (config class, its presets)}``."""
    from paper_repro.core import config

    return {"train": (config.TrainConfig, config.TRAIN), "eval": (config.EvalConfig, config.EVAL),
            "bench": (config.BenchConfig, config.BENCH)}


def _preset_changes(cls, presets: dict) -> dict[str, str]:
    """``{preset: "field=value, ..."}``: where each preset departs from the defaults."""
    from paper_repro.core import config

    base = {n: d for n, _, d, _ in config_fields(cls)}
    out = {}
    for name, cfg in presets.items():
        flat = _flatten(config.to_dict(cfg))
        out[name] = ", ".join(f"{k}={v}" for k, v in flat.items()
                              if repr(_as_default(v)) != base.get(k)) or "the defaults"
    return out


def _flatten(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        out.update(_flatten(v, f"{prefix}{k}.") if isinstance(v, dict) and v and k != "knobs"
                   else {prefix + k: v})
    return out


def _as_default(v):
    return tuple(v) if isinstance(v, list) else v


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Register ``paper-repro config``."""
    p = subparsers.add_parser(
        "config", help=COMMANDS["config"][1], formatter_class=FORMATTER,
        description=describe("Print every field of the training, evaluation and benchmark "
                             "configs: what 'train --set FIELD=VALUE' (and the flags of eval "
                             "and bench) can change, with its type, default and "
                             "documentation, and where each preset departs from them."),
        epilog=examples("paper-repro config --list            # every config",
                        "paper-repro config --list train      # TrainConfig (train --set)",
                        "paper-repro train ... --set net.width=128 --set chunk_horizon=8"))
    p.add_argument("--list", nargs="?", const="all", default="all", dest="which",
                   choices=("all", "train", "eval", "bench"),
                   help="which config to list (default: all)")
    p.set_defaults(func=_main_config)
    return p


def _main_config(args: argparse.Namespace) -> int:
    for name, (cls, presets) in _config_classes().items():
        if args.which not in ("all", name):
            continue
        print(f"{cls.__name__} ({name}); presets (--preset): " + "; ".join(
            f"{k}: {v}" for k, v in _preset_changes(cls, presets).items()))
        for field, type_, default, doc in config_fields(cls):
            print(f"  {field}: {type_} = {default}\n      {doc}")
        print()
    return 0


# --------------------------------------------------------------------------- main


PATH_FLAGS = ("dataset", "policy", "out")  # the file arguments an OSError may concern


def _message(err: Exception, args: argparse.Namespace) -> str:
    """One line for ``err`` that names the file: its ``filename``, or, for errors that carry
    none (h5py's "file signature not found"), the file arguments of the command."""
    if isinstance(err, KeyError) and err.args:
        return str(err.args[0])
    if not isinstance(err, OSError):
        return str(err)
    if err.filename:
        text = f"{err.strerror or err}: {err.filename}"
        return text if str(err.filename) in text else f"{err}: {err.filename}"
    named = [f"--{k} {v}" for k in PATH_FLAGS for v in _values(getattr(args, k, None))
             if v is not None and str(v) in str(err)]
    if named:
        return str(err)
    given = [f"--{k} {v}" for k in PATH_FLAGS for v in _values(getattr(args, k, None))
             if v is not None]
    return f"{err} ({', '.join(given)})" if given else str(err)


def _values(value) -> list:
    return list(value) if isinstance(value, list | tuple) else [value]


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    args = build_parser(argv).parse_args(argv)
    try:
        _check_outs(args)
        result = args.func(args)
    except BrokenPipeError:  # e.g. piped into head: stop quietly
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 1
    except (ValueError, TypeError, KeyError, OSError) as err:
        print(f"paper-repro {args.command}: error: {_message(err, args)}", file=sys.stderr)
        return 2
    return int(result or 0)


if __name__ == "__main__":
    sys.exit(main())
