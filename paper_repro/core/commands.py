"""The command line's shared text: the subcommand table and the help helpers.

``paper_repro.cli`` builds the parser from ``COMMANDS``; each subcommand's module registers
its own parser with ``FORMATTER``, ``describe``, ``examples`` and ``summary``. Standard library
only, so ``paper-repro --help`` stays under a second.
"""

from __future__ import annotations

import argparse
import textwrap

# subcommand -> (module of paper_repro that registers it, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "demos": ("robot.demos", "generate scripted demonstrations (robomimic HDF5)"),
    "train": ("runs.train", "train a policy (resumable; torchrun for DDP)"),
    "eval": ("runs.evaluate", "closed-loop evaluation of a trained policy (CSV, optional videos)"),
    "bench": ("runs.bench", "per-call latency of every sampler (p50/p95)"),
    "repro": ("experiments.pipeline", "run the reproduction stage by stage (cached)"),
    "claims": ("experiments.report", "build the claims table from results/"),
    "release": ("experiments.release",
                "start, check or finish the release run (results/RELEASE.json)"),
    "study": ("experiments.study",
              "the training study: budget curves and equal tuning trials (issue 39)"),
    "config": ("cli", "list the config fields that --set accepts (type, default, doc)"),
    "gallery": ("runs.video", "film one scripted-expert episode per task (GIF + JSON provenance)"),
    "viz-rollout": ("viz.rerun", "record one policy rollout to a .rrd file"),
    "viz-dataset": ("viz.rerun", "record one demonstration to a .rrd file"),
}


def _formatter(prog):
    return argparse.RawDescriptionHelpFormatter(prog, max_help_position=30)


FORMATTER = _formatter  # every subcommand's formatter_class: epilogs keep their lines


def summary(doc: str | None) -> str:
    """The first paragraph of a docstring as one line: a subcommand's description."""
    first = (doc or "").strip().split("\n\n", 1)[0]
    return " ".join(first.split())


def describe(*parts: str) -> str:
    """A subcommand's description: ``parts`` joined and wrapped at 88 columns."""
    return textwrap.fill(" ".join(parts), 88)


def examples(*lines: str) -> str:
    """An epilog of usage examples, one command per line."""
    return "examples:\n" + "\n".join(f"  {line}" for line in lines)
