"""Closed-loop evaluation: batched rollouts of a trained policy, one CSV row per episode.

    paper-repro eval --policy runs/lift/meanflow/0 --sampler hybridflow --out results/x.csv
    paper-repro eval --policy runs/lift/ddpm/0/policy --task lift --sampler ddim --steps 16 ...

``evaluate(policy_path, cfg, out_csv)`` steps ``cfg.batch_size`` environments together in one
process and calls ``Policy.select_action`` on the whole batch (the network runs once per
chunk for all of them). Episode ``i`` starts from seed ``envs.EVAL_SEED_OFFSET + i`` (the test
block; ``cfg.seed_block = "calibration"``: ``envs.CALIBRATION_SEED_OFFSET + i``), disjoint
from every demonstration seed; batch ``b`` draws its noise from a generator seeded by
``(cfg.seed, first episode of b)``, so the same config gives the same outcomes. A finished
episode's environment is not stepped again; it stays in the batch until the batch ends.
``rollout.rollout_batch`` is the one owner of rollouts (evaluation, the Table 1 notebook,
rerun recordings): it returns per episode the outcome and the task's ``episode_info()``.

Environments render cameras when the policy has image keys. The CSV (written to a temporary
file and renamed) has one row per episode: task, knobs (JSON), objective, sampler, steps,
nfe, alpha, refine, seed, batch_size, policy_sha256, ``seed_block`` (only off the test
block), episode, episode_seed, success, episode_length, policy_ms_per_call (mean wall time
of the batched chunk predictions while the episode ran), ``episode_info`` (JSON; only for
tasks that report any, e.g. the object colour of ``pick_place_color``), then the provenance
columns. It doubles as the
cache: an existing CSV whose config columns match and which has ``cfg.episodes`` rows is
returned without rolling out. The summary is the success rate with its Wilson 95% interval.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import torch

from paper_repro.core import commands, progress, provenance, rng, samplers
from paper_repro.core import config as cfgs
from paper_repro.core.checkpoint import find_policy_dir
from paper_repro.core.config import TASK_NAMES, EvalConfig
from paper_repro.core.data import dataset_env_args
from paper_repro.core.io import parse_assignment, sha256_file, write_csv
from paper_repro.core.policy import Policy
from paper_repro.core.stats import wilson_interval
from paper_repro.robot import demos, envs
from paper_repro.runs import video
from paper_repro.runs.rollout import obs_mode, rollout_batch

CONFIG_COLUMNS = ("task", "knobs", "objective", "sampler", "steps", "nfe", "alpha", "refine",
                  "seed", "batch_size", "policy_sha256")
EPISODE_COLUMNS = ("episode", "episode_seed", "success", "episode_length",
                   "policy_ms_per_call")


def summarize(rows: list[dict]) -> dict:
    """Success rate, Wilson 95% interval and mean episode length of per-episode rows."""
    n = len(rows)
    k = sum(int(r["success"]) for r in rows)
    low, high = wilson_interval(k, n)
    return {"episodes": n, "successes": k, "success_rate": k / n, "ci_low": low,
            "ci_high": high,
            "mean_length": float(np.mean([int(r["episode_length"]) for r in rows]))}


def summarize_csv(path: str | os.PathLike) -> dict:
    """One evaluation CSV as one row: its config, success with Wilson interval, wall time."""
    df = pd.read_csv(path)
    first = df.iloc[0]
    return {k: first[k] for k in ("task", "knobs", "objective", "sampler", "steps", "nfe",
                                  "alpha", "refine", "seed", "policy_sha256")} | summarize(
        df.to_dict("records")) | {"eval_wall_time_s": first["wall_time_s"],
                                  "eval_git_sha": first["git_sha"]}


def resolve_policy(path: str | os.PathLike, task: str | None) -> tuple[Path, str]:
    """``(policy directory, task)``: a training run directory gives its ``policy/`` and the
    task in its ``run.json`` (unless ``task`` is given); a policy directory needs ``task``."""
    directory = find_policy_dir(path)
    if task is None:
        if directory == Path(path):
            raise ValueError(f"{path} is not a training run directory (no run.json): "
                             "give --task")
        run_json = Path(path) / "run.json"
        try:
            task = json.loads(run_json.read_text())["task"]
        except (json.JSONDecodeError, KeyError, UnicodeDecodeError) as err:
            raise ValueError(f"{run_json} is not a readable run record: {err!r}") from None
    return directory, task


def trained_knobs(policy: str | os.PathLike, task: str) -> tuple[dict | None, str]:
    """``(knobs, source)``: the task knobs (those off the task's defaults:
    ``envs.non_default_knobs``) the policy at ``policy`` (a run directory, or its
    ``policy/``) was trained under, and where they were read: the run's ``run.json``
    ``env_args`` (runs since issue 43), else its dataset's ``env_args`` while the dataset is
    there with the sha256 the run recorded. ``None`` when neither is known, or the run was
    trained on another task or on another package's demos (robomimic's)."""
    path = Path(policy)
    run_dir = next((d for d in (path, path.parent) if (d / "run.json").is_file()), None)
    if run_dir is None:
        return None, f"{policy} has no run.json"
    run = json.loads((run_dir / "run.json").read_text())
    if run.get("task") != task:
        return None, f"{run_dir} was trained on {run.get('task')!r}, not {task!r}"
    env_args, source = run.get("env_args"), f"{run_dir / 'run.json'}"
    dataset = Path(run.get("config", {}).get("dataset", ""))
    if env_args is None and dataset.is_file() and sha256_file(dataset) == run.get(
            "dataset_sha256"):
        env_args, source = dataset_env_args(dataset), f"{dataset} (the run's demos)"
    if env_args is None:
        return None, f"neither {run_dir / 'run.json'} nor its dataset records them"
    knobs = demos.dataset_knobs(env_args, task)
    if knobs is None:
        return None, f"{source} records another package's or task's environment"
    return envs.non_default_knobs(task, knobs), source


def eval_knobs(policy: str | os.PathLike, task: str, given: dict) -> dict:
    """The knobs ``paper-repro eval`` evaluates under: those the policy was trained under
    (``trained_knobs``) with the ``--knob`` ones ``given`` on top, each checked
    (``envs.check_knobs``). Prints them, where they come from, and a warning for every
    ``--knob`` that changes the training's value or when the training's are unknown."""
    trained, source = trained_knobs(policy, task)
    knobs = (trained or {}) | given
    envs.check_knobs(task, knobs)
    if trained is None:
        print(f"warning: the knobs the policy was trained under are unknown ({source}); "
              "evaluating under the task's defaults and --knob", file=sys.stderr)
    else:
        changed = [f"{k} {trained.get(k, 'default')} -> {v}" for k, v in given.items()
                   if trained.get(k, "default") != v]
        if changed:
            print("warning: evaluating under other knobs than the training's: "
                  + ", ".join(changed), file=sys.stderr)
    parts = ([f"the training's (from {source})"] if trained is not None
             else ["the task's defaults"]) + ([f"--knob {json.dumps(given)}"] if given else [])
    print(f"knobs {json.dumps(knobs, sort_keys=True)}: " + " + ".join(parts))
    return knobs


def _check_run_record(policy_dir: Path, objective: str, saved: dict) -> None:
    """The policy of a training run directory is the one its ``run.json`` recorded: the
    same objective (release 1's policies have no ``model_sha256`` to check their config
    with) and, where both record it, the same ``model_sha256``; ``ValueError`` otherwise."""
    run_json = policy_dir.parent / "run.json"
    if policy_dir.name != "policy" or not run_json.is_file():
        return
    run = json.loads(run_json.read_text())
    if run.get("objective", objective) != objective:
        raise ValueError(f"{policy_dir}/config.json says objective {objective!r} but "
                         f"{run_json} trained {run['objective']!r}: the config was edited")
    if "model_sha256" in run and run["model_sha256"] != saved.get("model_sha256"):
        raise ValueError(f"{policy_dir} is not the policy {run_json} recorded "
                         "(model_sha256 differs)")


def expected_columns(cfg: EvalConfig, objective: str, sampling: cfgs.SamplingConfig,
                     weights: str) -> dict:
    """The config columns of every row of ``cfg``'s CSV: ``sampling`` resolved for the
    policy, ``weights`` its ``weights_sha256`` (``seed_block`` only off the test block)."""
    expected = {"task": cfg.task, "knobs": json.dumps(cfg.knobs, sort_keys=True),
                "objective": objective, "sampler": sampling.sampler, "steps": sampling.steps,
                "nfe": sampling.nfe, "alpha": sampling.alpha, "refine": sampling.refine,
                "seed": cfg.seed, "batch_size": cfg.batch_size, "policy_sha256": weights}
    if cfg.seed_block != "test":  # only off the test block, so cached test CSVs still match
        expected["seed_block"] = cfg.seed_block
    return expected


def rows_match(rows: list[dict], expected: dict, cfg: EvalConfig) -> bool:
    """Whether per-episode rows as read from a CSV (strings) are ``cfg``'s evaluation: every
    config column equal to ``expected``, ``cfg.episodes`` rows, on ``cfg``'s seed block (a CSV
    without the ``seed_block`` column may hold another block's episodes). The cache check."""
    first_seed = rng.SEED_BLOCKS[cfg.seed_block]
    return (len(rows) == cfg.episodes
            and all(r.get(k) == str(v) for r in rows for k, v in expected.items())
            and all(int(r["episode_seed"]) == first_seed + int(r["episode"]) for r in rows))


def _read_cached(path: Path, expected: dict, cfg: EvalConfig) -> list[dict] | None:
    if not path.is_file():
        return None
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    return rows if rows_match(rows, expected, cfg) else None


def video_dir(out_csv: str | os.PathLike) -> Path:
    """Where ``evaluate(videos=N)`` films go: ``<out_csv without .csv>_videos/``."""
    out_csv = Path(out_csv)
    return out_csv.with_name(f"{out_csv.stem}_videos")


def _batch_videos(environments: list, ids: list[int], seeds: list[int], videos: int,
                  out_csv: Path, fmt: str = "gif"):
    """A ``runs.video.BatchVideos`` hook filming the episodes ``ids`` below ``videos``, or
    None when the batch has none."""
    if not videos or ids[0] >= videos:
        return None

    paths = {j: video.video_path(video_dir(out_csv), i, fmt)
             for j, i in enumerate(ids) if i < videos}
    return video.BatchVideos(environments, seeds, paths)


def _roll_out(policy: Policy, cfg: EvalConfig, sampling, expected: dict, quiet: bool,
              film) -> tuple[list[dict], list[dict]]:
    """Every episode of ``cfg``, batch by batch: ``(rows, films)``; ``film(environments, ids,
    seeds)`` gives a batch's ``BatchVideos`` hook or None."""
    environments = [envs.make(cfg.task, obs=obs_mode(policy), **cfg.knobs)
                    for _ in range(min(cfg.batch_size, cfg.episodes))]
    rows, films = [], []
    bar = progress.bar(total=cfg.episodes, desc=f"eval {sampling.sampler}", unit="ep",
                       disable=quiet)
    for first in range(0, cfg.episodes, cfg.batch_size):
        ids = list(range(first, min(first + cfg.batch_size, cfg.episodes)))
        seeds = [envs.SEED_BLOCKS[cfg.seed_block] + i for i in ids]
        hook = film(environments[:len(ids)], ids, seeds)
        results = rollout_batch(policy, environments[:len(ids)], seeds,
                                rng.generator(cfg.seed, first), sampling,
                                on_step=hook.on_step if hook else None)
        rows += [expected | {"episode": i, "episode_seed": s} | r
                 for i, s, r in zip(ids, seeds, results, strict=True)]
        films += [v | {"episode": ids[j], "episode_seed": seeds[j]}
                  for j, v in (hook.close() if hook else {}).items()]
        bar.update(len(ids))
    bar.close()
    for env in environments:
        env.close()
    return rows, films


def evaluate(policy_path: str | os.PathLike, cfg: EvalConfig, out_csv: str | os.PathLike,
             quiet: bool = False, videos: int = 0, video_format: str = "gif") -> dict:
    """Evaluate the policy in ``policy_path`` (a ``Policy.save`` directory) under ``cfg``.

    Returns the summary (``summarize``) plus ``cached``, ``wall_s``, ``env_steps`` and
    ``env_steps_per_s``. ``videos = N`` also films the first N episodes as GIFs (or
    ``video_format="mp4"``; ``runs.video``: agentview and wrist camera, step and success
    overlaid) into ``video_dir(out_csv)``, with ``videos.json``; when the CSV is cached,
    only the batches of those episodes are rolled out again (same seeds and noise, so the
    same episodes).

    Raises:
        FileNotFoundError: no policy there; ValueError: a sampler that does not fit the
        policy's objective, bad steps, observations that do not fit the policy, knobs the
        task does not have, or an ``out_csv`` that is a directory; KeyError: the task's
        observations lack a key the policy needs.
    """
    out_csv = Path(out_csv)
    if out_csv.is_dir():
        raise ValueError(f"--out {out_csv} is a directory; give the CSV file to write")
    envs.check_knobs(cfg.task, cfg.knobs)
    policy = Policy.load(policy_path)
    saved = json.loads((Path(policy_path) / "config.json").read_text())
    _check_run_record(Path(policy_path), policy.objective, saved)
    sampling = policy.resolve(cfg.sampling)
    weights = saved["weights_sha256"]
    expected = expected_columns(cfg, policy.objective, sampling, weights)
    cached = _read_cached(out_csv, expected, cfg)
    if cached is not None:
        if videos:  # the same batches, seeds and noise again: the same episodes, filmed

            video.record_policy(policy, cfg, video_dir(out_csv), videos, video_format)
        return summarize(cached) | {"cached": True}

    start = time.perf_counter()
    rows, films = _roll_out(policy, cfg, sampling, expected, quiet,
                            lambda *batch: _batch_videos(*batch, videos, out_csv, video_format))
    wall = time.perf_counter() - start
    meta = provenance.collect(wall_time_s=wall)
    if films:
        video.write_index(video_dir(out_csv), films, **expected)
    columns = (*CONFIG_COLUMNS, *(("seed_block",) if "seed_block" in expected else ()),
               *EPISODE_COLUMNS)
    if any(r["episode_info"] for r in rows):  # only tasks that report episode facts
        rows = [r | {"episode_info": json.dumps(r["episode_info"], sort_keys=True)} for r in rows]
        columns += ("episode_info",)
    rows = [{k: r[k] for k in columns} | meta for r in rows]
    write_csv(out_csv, rows)
    env_steps = sum(r["episode_length"] for r in rows)
    return summarize(rows) | {"cached": False, "wall_s": wall, "env_steps": env_steps,
                              "env_steps_per_s": env_steps / wall}


# --------------------------------------------------------------------------- command line


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Register ``paper-repro eval``."""
    p = subparsers.add_parser(
        "eval", help=commands.COMMANDS["eval"][1], formatter_class=commands.FORMATTER,
        description=commands.describe(
            commands.summary(__doc__), "Episode i starts from seed envs.EVAL_SEED_OFFSET + i; the "
            "CSV doubles as the cache (a matching one is returned without rolling out). "
            "Prints the success rate with its Wilson 95% interval."),
        epilog=commands.examples(
            "paper-repro eval --policy runs/lift/meanflow/0 --out lift_hf.csv",
            "paper-repro eval --policy runs/lift/meanflow/0 --out lift_mf2.csv "
            "--sampler meanflow --steps 2",
            "paper-repro eval --policy runs/lift/ddpm/0/policy --task lift --sampler ddim "
            "--steps 16 \\\n    --out lift_dp.csv --videos 4     # + lift_dp_videos/*.gif",
            "paper-repro eval --policy runs/ppc/meanflow/0 --out pink.csv --knob color=pink"))
    p.add_argument("--policy", required=True,
                   help="training run directory (uses its policy/ and task) or a policy "
                        "directory (then give --task)")
    p.add_argument("--out", required=True, help="per-episode CSV (cached if it matches)")
    p.add_argument("--preset", default="full", choices=sorted(cfgs.EVAL),
                   help="EvalConfig preset (default full: 100 episodes)")
    p.add_argument("--task", choices=TASK_NAMES, metavar="TASK",
                   help="task (default: the training run's): %(choices)s")
    p.add_argument("--episodes", type=int, help="episodes (default: the preset's)")
    p.add_argument("--batch-size", type=int, help="environments stepped together")
    p.add_argument("--sampler", choices=sorted(samplers.SAMPLERS),
                   help="sampler (default: the policy's)")
    p.add_argument("--steps", type=int, help="sampler steps (default: the sampler's)")
    p.add_argument("--alpha", type=float,
                   help=f"HybridFlow ReNoise ratio (default {samplers.DEFAULT_ALPHA})")
    p.add_argument("--refine", choices=samplers.REFINE_MODES,
                   help=f"HybridFlow Local Refine mode (default {samplers.DEFAULT_REFINE})")
    p.add_argument("--seed", type=int, help="noise seed (default 0)")
    p.add_argument("--knob", action="append", default=[], metavar="NAME=VALUE",
                   help="task difficulty knob on top of those the policy was trained under "
                        "(its run.json or dataset env_args, the default), e.g. --knob "
                        "time_limit=10 (repeatable; printed and written into the CSV)")
    p.add_argument("--videos", type=int, default=0, metavar="N",
                   help="also film the first N episodes as GIFs (agentview + wrist camera, "
                        "step and success overlaid) into <out>_videos/ (default 0)")
    p.add_argument("--video-format", default="gif", choices=("gif", "mp4"),
                   help="gif (default: Pillow, plays anywhere) or mp4 (~15x smaller; needs "
                        "imageio-ffmpeg)")
    p.add_argument("--threads", type=int, default=1, help="torch intra-op threads (default 1)")
    p.add_argument("--quiet", action="store_true", help="no progress output")
    p.set_defaults(func=main, out_kind="file")
    return p


def parse_knobs(items: list[str]) -> dict:
    """``["time_limit=10", "color=pink"]`` -> ``{"time_limit": 10, "color": "pink"}``
    (``io.parse_value``: JSON where it parses, else the string)."""
    return dict(parse_assignment(item, "--knob NAME=VALUE") for item in items)


def main(args: argparse.Namespace) -> int:
    """Run ``paper-repro eval``."""
    if args.threads < 1:
        raise ValueError(f"--threads must be >= 1, got {args.threads}")
    torch.set_num_threads(args.threads)
    policy_dir, task = resolve_policy(args.policy, args.task)
    knobs = eval_knobs(args.policy, task, parse_knobs(args.knob))  # checked before any work
    flags = {"task": task, "episodes": args.episodes, "batch_size": args.batch_size,
             "sampling.sampler": args.sampler, "sampling.steps": args.steps,
             "sampling.alpha": args.alpha, "sampling.refine": args.refine, "seed": args.seed,
             "knobs": knobs}
    cfg = cfgs.override(cfgs.EVAL[args.preset],
                        [f"{k}={json.dumps(v)}" for k, v in flags.items()
                         if v is not None and v != {}])
    if args.videos < 0:
        raise ValueError(f"--videos must be >= 0, got {args.videos}")
    s = evaluate(policy_dir, cfg, args.out, quiet=args.quiet, videos=args.videos,
                 video_format=args.video_format)
    speed = "cached" if s["cached"] else (f"{s['wall_s']:.1f} s, "
                                          f"{s['env_steps_per_s']:.0f} env-steps/s")
    print(f"{args.out}: success {s['successes']}/{s['episodes']} = {s['success_rate']:.2f} "
          f"[{s['ci_low']:.2f}, {s['ci_high']:.2f}] (Wilson 95%); {speed}"
          + (f"; videos in {video_dir(args.out)}" if args.videos else ""))
    return 0
