"""The reproduction, stage by stage: calibration, demos, trainings, evaluations, tables.

    paper-repro repro --profile full --stage calibrate [--tasks lift square]
    paper-repro repro --profile full --stage all        # calibrate, demos, train, eval
    paper-repro repro --profile smoke --stage demos

Stages: ``calibrate`` (Diffusion Policy DDIM-16 only, on the simulated tasks: appends to
``results/calibration.csv``), ``demos``, ``train``, ``eval`` (then aggregates
``results/success_rates.csv`` and ``results/train_runs.csv``), ``all``. Results tables of a
profile other than ``full`` get the suffix ``_<profile>``. Each stage asks ``repro`` for its
artefacts, so a killed stage resumes where it stopped.
"""

from __future__ import annotations

import argparse
import fcntl
import json
import os
import sys
import time
from pathlib import Path

import pandas as pd
import torch
from tqdm import tqdm

from paper_repro import checkpoint, evaluate, provenance, repro
from paper_repro.io import out_root, save_table
from paper_repro.profiles import CALIBRATION, PROFILES, ReproProfile, get_profile, with_knobs

STAGES = ("calibrate", "demos", "train", "eval", "all")


def _table_name(profile: ReproProfile, base: str) -> str:
    return base if profile.name == "full" else f"{base}_{profile.name}"


def calibrate(profile: str | ReproProfile, tasks=None, progress: bool = True) -> pd.DataFrame:
    """Train and evaluate Diffusion Policy DDIM-16 (only) on each simulated task; after each
    task append its row to ``results/calibration.csv`` (every attempt is kept: one row per
    distinct task, knobs, policy and episode count). Returns the whole table."""
    profile = get_profile(profile)
    objective, sampler, steps = CALIBRATION
    tasks = tuple(tasks or profile.sim_tasks)
    for task in tasks:
        if task not in profile.sim_tasks:
            raise ValueError(f"calibration is for the simulated tasks {profile.sim_tasks}, "
                             f"got {task!r}")
    table = None
    for task in tqdm(tasks, desc="calibrate", disable=not progress):
        seed = profile.seeds[0]
        path = repro.ensure_eval(profile, task, objective, sampler, steps, seed=seed)
        run = checkpoint.migrate_key(json.loads(
            (repro.run_dir(profile, task, objective, seed) / checkpoint.RUN_FILE).read_text()))
        s = evaluate.summarize_csv(path)
        low, high = profile.calibration_range
        row = s | {"knobs": json.dumps(profile.knobs_of(task), sort_keys=True),
                   "in_range": bool(low <= s["ci_low"] and s["ci_high"] <= high),
                   "point_in_range": bool(low <= s["success_rate"] <= high),
                   "demos": profile.sim_demos, "train_preset": profile.train_preset,
                   "train_overrides": json.dumps(profile.train_overrides),
                   "train_steps": run["config"]["train_steps"],
                   "batch_size": run["config"]["batch_size"],
                   "train_time_s": run["train_time_s"],
                   "val_ddim_16": run["final"]["val_ddim_16"]}
        meta = provenance.collect(profile=profile.name, seeds=[seed],
                                  episodes=profile.eval_episodes,
                                  wall_time_s=round(run["train_time_s"]
                                                    + float(s["eval_wall_time_s"]), 1))
        table = _append_row(_table_name(profile, "calibration"), row | meta,
                            ["task", "knobs", "policy_sha256", "episodes"])
    return table


def _append_row(name: str, row: dict, key: list[str]) -> pd.DataFrame:
    """Append ``row`` to ``results/<name>.csv``, replacing an earlier row with the same
    ``key`` values; returns the table. Holds a lock on the directory, so concurrent
    calibration attempts never drop each other's rows."""
    new = pd.DataFrame([row])
    path = out_root() / "results" / f"{name}.csv"
    path.parent.mkdir(parents=True, exist_ok=True)
    lock = os.open(path.parent, os.O_RDONLY)  # flock on the directory: no lock file left
    try:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if path.is_file():
            prev = pd.read_csv(path, dtype={k: str for k in key})
            same = (prev[key] == new[key].astype(str).iloc[0]).all(axis=1)
            new = pd.concat([prev[~same], new.astype({k: str for k in key})],
                            ignore_index=True)
        save_table(new, name, {})
    finally:
        os.close(lock)
    return new


def aggregate(profile: str | ReproProfile) -> dict[str, Path]:
    """Write ``results/success_rates.csv`` (every cached evaluation of the profile's tasks at
    the profile's knobs, one row each, Wilson 95% intervals) and ``results/train_runs.csv``
    (every finished run of them: final validation losses, training time), both with
    provenance columns. Calibration attempts at other knobs live in other task directories
    and are left out (``results/calibration.csv`` has them)."""
    profile = get_profile(profile)
    root = repro.cache_root(profile)
    meta = provenance.collect(profile=profile.name, seeds=list(profile.seeds),
                              episodes=profile.eval_episodes)
    out = {}
    dirs = sorted({repro.task_dir(profile, t) for t in profile.tasks})
    evals = [evaluate.summarize_csv(p) for d in dirs for p in sorted((root / "evals" / d).glob(
        "*/*-seed*.csv")) if not p.name.startswith("val-")]
    if evals:
        out["success_rates"] = save_table(pd.DataFrame(evals),
                                          _table_name(profile, "success_rates"), meta)
    runs = []
    for path in (p for d in dirs for p in sorted((root / "runs" / d).glob("*/seed*/run.json"))):
        run = checkpoint.migrate_key(json.loads(path.read_text()))
        runs.append({"task": run["task"], "objective": run["objective"],
                     "seed": run["config"]["seed"], "steps": run["config"]["train_steps"],
                     "batch_size": run["config"]["batch_size"],
                     "train_time_s": run["train_time_s"],
                     "train_git_sha": run["provenance"]["git_sha"]}
                    | {k: v for k, v in run["final"].items() if k.startswith("val_")})
    if runs:
        out["train_runs"] = save_table(pd.DataFrame(runs),
                                       _table_name(profile, "train_runs"), meta)
    return out


def run_stage(profile: str | ReproProfile, stage: str, tasks=None,
              progress: bool = True) -> dict:
    """Run one stage (``STAGES``) of the profile, optionally on some ``tasks`` only.

    Returns ``{stage: wall seconds}`` for the stages run."""
    profile = get_profile(profile)
    if stage not in STAGES:
        raise ValueError(f"unknown stage {stage!r}; known: {', '.join(STAGES)}")
    for task in tasks or ():
        profile.check_task(task)
    if stage == "all":
        return {k: v for s in STAGES[:-1] for k, v in run_stage(profile, s, tasks,
                                                                 progress).items()}
    tasks = tuple(tasks or profile.tasks)
    t0 = time.perf_counter()
    if stage == "calibrate":
        calibrate(profile, [t for t in tasks if t in profile.sim_tasks], progress)
    elif stage == "demos":
        for task in tqdm(tasks, desc="demos", disable=not progress):
            repro.ensure_demos(profile, task)
    elif stage == "train":
        jobs = [(t, o, s) for t in tasks for o in profile.objectives_of(t) for s in profile.seeds]
        for task, objective, seed in tqdm(jobs, desc="train", disable=not progress):
            repro.ensure_run(profile, task, objective, seed)
    else:
        for point in tqdm(repro.eval_points(profile, tasks), desc="eval",
                          disable=not progress):
            repro.ensure_eval(profile, *point)
        aggregate(profile)
    return {stage: round(time.perf_counter() - t0, 1)}


# --------------------------------------------------------------------------- command line


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Register ``paper-repro repro``."""
    p = subparsers.add_parser("repro", help="run the reproduction stage by stage (cached)",
                              description=__doc__.splitlines()[0])
    p.add_argument("--profile", default="full", choices=list(PROFILES),
                   help="reproduction profile (default full)")
    p.add_argument("--stage", default="all", choices=STAGES, help="stage to run (default all)")
    p.add_argument("--tasks", nargs="*", help="only these tasks (default: the profile's)")
    p.add_argument("--knob", action="append", default=[], metavar="TASK.KNOB=VALUE",
                   help="override a task's difficulty knob (a calibration attempt; its cache "
                        "and results are kept apart by the knobs' hash), repeatable")
    p.add_argument("--threads", type=int, default=1, help="torch intra-op threads (default 1)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=main)
    return p


def main(args: argparse.Namespace) -> int:
    """Run ``paper-repro repro``."""
    if args.threads < 1:
        raise ValueError(f"--threads must be >= 1, got {args.threads}")
    torch.set_num_threads(args.threads)
    profile = with_knobs(get_profile(args.profile), args.knob)
    times = run_stage(profile, args.stage, args.tasks, progress=not args.quiet)
    print(f"repro {profile.name}: " + ", ".join(f"{k} {v:.0f} s" for k, v in times.items())
          + f"; cache {repro.cache_root(profile)}")
    return 0


if __name__ == "__main__":
    from paper_repro import cli

    sys.exit(cli.main(["repro", *sys.argv[1:]]))
