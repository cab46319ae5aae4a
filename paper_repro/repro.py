"""The reproduction's artefacts: demos, trainings and evaluations of a profile, cached.

A ``profiles.ReproProfile`` fixes everything a result depends on; this module turns a
profile and a (task, objective, seed, sampling) into the artefact, building it if needed.
``pipeline`` runs them stage by stage (``paper-repro repro``). Every objective gets the same
backbone, data, training budget, evaluation episodes and episode seeds (``envs`` seeds them
from ``EVAL_SEED_OFFSET``); the evaluation noise seed is the training seed.

Cache (``<root>/<profile>/``, ``<root>`` = ``$PAPER_REPRO_CACHE`` or ``<out_root>/cache``)::

    demos/<task>.hdf5                                       ensure_demos
    runs/<task>/<objective>/seed<k>/                        ensure_run (train's out_dir)
    evals/<task>/<objective>/<sampler>-<steps>-a<alpha>-<refine>-seed<k>.csv   ensure_eval
    evals/<task>/meanflow/val-alpha-<refine>-seed<k>.csv    ensure_alpha_validation
    evals/<task>/<objective>/val-windows-seed<k>.csv        ensure_final_validation

``<task>`` is the task name, or ``<task>-<8 hex>`` (a hash of the knobs) when the profile sets
non-default knobs for it, so a knob change never reuses demos, runs or evaluations. Each
``ensure_*`` returns its path and does nothing when the artefact is there: ``train`` caches by
config and dataset hash and resumes from its last checkpoint after a kill, ``evaluate``
returns a CSV whose config columns and episode count match, a demo file is reused when its
recorded task, knobs, seed and demo count match. A killed stage therefore resumes where it
stopped (an evaluation or demo file interrupted half-way is redone whole).

``RECOMPUTE=1`` in the environment: every artefact an ``ensure_*`` call is asked for is
deleted and rebuilt the first time it is asked for in the process (demos re-collected, the
run retrained from step 0, the evaluation rolled out again, the alpha sweep re-sampled); later
calls in the same process reuse the rebuilt artefact. Without it, cached artefacts are read.

Cost of ``full`` on the dev machine (2 shared cores, one torch thread per process, three to
five processes at once): 200 low-dim demos 20-30 s per task; a 5,000-step run of batch 256
9-16 min (lift 542-667 s, square 625-667 s, transport 951 s for MeanFlow); the lift eval
stage (32 points of 100 episodes) 679 s, one square or transport point 1-3 min. The 16
simulated runs plus every eval point take ~2.5 h of the two cores. The image-based runs of
the real-robot stand-ins take ~7.4 s per step at batch 256 (measured on
``pick_place_color``), ~10 h per run under this preset: not feasible on this machine, so
``--stage all`` on the full profile's ``real_tasks`` needs a GPU or a smaller image budget.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import time
from pathlib import Path

import h5py
import pandas as pd
import torch

from paper_repro import checkpoint, data, losses, provenance, samplers
from paper_repro import config as cfgs
from paper_repro.config import SamplingConfig
from paper_repro.io import atomic_write, out_root
from paper_repro.profiles import ReproProfile, get_profile

# --------------------------------------------------------------------------- cache


def cache_root(profile: str | ReproProfile) -> Path:
    """``$PAPER_REPRO_CACHE/<profile>`` or ``<out_root>/cache/<profile>``."""
    root = os.environ.get("PAPER_REPRO_CACHE") or out_root() / "cache"
    return Path(root) / get_profile(profile).name


def task_dir(profile: ReproProfile, task: str) -> str:
    """The task's cache name: ``task``, or ``task-<hash of its knobs>`` for non-default knobs."""
    kn = profile.knobs_of(task)
    if not kn:
        return task
    return f"{task}-{hashlib.sha256(json.dumps(kn, sort_keys=True).encode()).hexdigest()[:8]}"


_REBUILT: set[Path] = set()


def _recompute(path: Path) -> None:
    """Under ``RECOMPUTE=1``, delete ``path`` the first time this process asks for it."""
    if os.environ.get("RECOMPUTE") != "1" or path in _REBUILT:
        return
    _REBUILT.add(path)
    if path.is_dir():
        shutil.rmtree(path)
    else:
        path.unlink(missing_ok=True)


def _demos_match(path: Path, task: str, episodes: int, obs: str, knobs: dict) -> bool:
    from paper_repro import envs

    if not path.is_file():
        return False
    with h5py.File(path, "r") as f:
        args = json.loads(f["data"].attrs["env_args"])
        n = int(f["data"].attrs["successes"])
    expected = envs.make(task, **knobs).env_args()
    expected["env_kwargs"]["obs"] = obs
    return (n == episodes and args.get("seed") == 0 and args["env_name"] == task
            and args["env_kwargs"] == json.loads(json.dumps(expected["env_kwargs"])))


def ensure_demos(profile: str | ReproProfile, task: str, progress: bool = False) -> Path:
    """``demos/<task>.hdf5``: the profile's number of scripted demos of ``task`` (seed 0)."""
    from paper_repro import demos

    profile = get_profile(profile)
    profile.check_task(task)
    path = cache_root(profile) / "demos" / f"{task_dir(profile, task)}.hdf5"
    _recompute(path)
    n, obs, kn = profile.demos_of(task), profile.obs_of(task), profile.knobs_of(task)
    if not _demos_match(path, task, n, obs, kn):
        demos.collect(task, n, path, seed=0, obs=obs, progress=progress, **kn)
    return path


def train_config(profile: str | ReproProfile, task: str, objective: str,
                 seed: int) -> cfgs.TrainConfig:
    """The training config of one run (the preset, the overrides, the run's fields)."""
    profile = get_profile(profile)
    profile.check_task(task)
    if objective not in profile.objectives_of(task):
        raise ValueError(f"objective {objective!r} is not trained on {task!r} in profile "
                         f"{profile.name!r}; known: {', '.join(profile.objectives_of(task))}")
    if seed not in profile.seeds:
        raise ValueError(f"seed {seed!r} is not a seed of profile {profile.name!r}: "
                         f"{profile.seeds}")
    dataset = cache_root(profile) / "demos" / f"{task_dir(profile, task)}.hdf5"
    fields = {"task": task, "dataset": str(dataset), "objective": objective, "seed": seed}
    return cfgs.override(cfgs.TRAIN[profile.train_preset],
                         [f"{k}={json.dumps(v)}" for k, v in fields.items()]
                         + list(profile.train_overrides))


def run_dir(profile: str | ReproProfile, task: str, objective: str, seed: int) -> Path:
    profile = get_profile(profile)
    return cache_root(profile) / "runs" / task_dir(profile, task) / objective / f"seed{seed}"


def ensure_run(profile: str | ReproProfile, task: str, objective: str, seed: int,
               quiet: bool = True) -> Path:
    """``runs/<task>/<objective>/seed<k>/``: a finished training run (demos made first)."""
    from paper_repro import train

    profile = get_profile(profile)
    cfg = train_config(profile, task, objective, seed)
    ensure_demos(profile, task)
    out = run_dir(profile, task, objective, seed)
    _recompute(out)
    train.train(cfg, out, quiet=quiet)
    return out


def _alpha_tag(alpha: float) -> str:
    return f"{alpha:g}"


def eval_path(profile: str | ReproProfile, task: str, objective: str, sampler: str,
              steps: int, alpha: float, refine: str, seed: int, condition: str | None = None,
              episodes: int | None = None) -> Path:
    """The cache path of one evaluation point; a named ``condition`` (extra knobs, e.g.
    Table 1's colours) and a non-default episode count go to ``<objective>/<condition>/``,
    apart from the profile's points (``pipeline.aggregate`` reads those only)."""
    profile = get_profile(profile)
    name = f"{sampler}-{steps}-a{_alpha_tag(alpha)}-{refine}-seed{seed}"
    folder = cache_root(profile) / "evals" / task_dir(profile, task) / objective
    if condition is None:
        return folder / f"{name}.csv"
    return folder / condition / f"{name}-n{episodes or profile.eval_episodes}.csv"


def ensure_eval(profile: str | ReproProfile, task: str, objective: str, sampler: str,
                steps: int, alpha: float = samplers.DEFAULT_ALPHA,
                refine: str = samplers.DEFAULT_REFINE, seed: int = 0, quiet: bool = True, *,
                condition: str | None = None, knobs: dict | None = None,
                episodes: int | None = None) -> Path:
    """The per-episode CSV of one evaluation point (the run is trained first if needed).

    ``condition``, ``knobs``, ``episodes``: a named test condition with extra task knobs on
    top of the profile's (e.g. ``condition="ood_pink", knobs={"color": "pink"}``) and its
    episode count (default the profile's); cached apart (``eval_path``)."""
    from paper_repro import evaluate

    profile = get_profile(profile)
    if (knobs or episodes) and condition is None:
        raise ValueError("knobs and episodes of an evaluation need a condition name")
    run = ensure_run(profile, task, objective, seed)
    cfg = cfgs.EvalConfig(task=task, episodes=episodes or profile.eval_episodes,
                          batch_size=profile.eval_batch,
                          sampling=SamplingConfig(sampler, steps, alpha, refine), seed=seed,
                          knobs=profile.knobs_of(task) | (knobs or {}))
    path = eval_path(profile, task, objective, sampler, steps, alpha, refine, seed, condition,
                     episodes)
    _recompute(path)
    evaluate.evaluate(run / "policy", cfg, path, quiet=quiet)
    return path


def _held_out(run: Path):
    """The run's policy and train.py's held-out validation batch (the logged windows)."""
    from paper_repro.policy import Policy

    record = checkpoint.migrate_key(json.loads((run / checkpoint.RUN_FILE).read_text()))
    cfg = cfgs.from_dict(cfgs.TrainConfig, record["config"])
    _, valid_eps, keys = data.load_splits(cfg)
    return Policy.load(run / checkpoint.POLICY_DIR), data.validation_batch(valid_eps, keys, cfg)


def _write_csv(path: Path, rows: list[dict], meta: dict) -> None:
    atomic_write(path, pd.DataFrame([r | meta for r in rows]).to_csv(index=False).encode())


def ensure_final_validation(profile: str | ReproProfile, task: str, objective: str,
                            seed: int) -> Path:
    """``val-windows-seed<k>.csv``: the finished run's per-window validation MSE (one row per
    held-out window and logged sampler column, e.g. ``val_ddim_16``), with train.py's windows
    and noise, so each column's mean is the run's logged final value. The samples behind the
    intervals of Fig. 1's claims (windows are the same for every objective of a task)."""
    from paper_repro import train

    profile = get_profile(profile)
    run = ensure_run(profile, task, objective, seed)
    path = (cache_root(profile) / "evals" / task_dir(profile, task) / objective
            / f"val-windows-seed{seed}.csv")
    _recompute(path)
    if path.is_file() and set(pd.read_csv(path)["policy_sha256"]) == {_weights_sha(run)}:
        return path
    t0 = time.perf_counter()
    policy, batch = _held_out(run)
    losses_ = train.validation_losses(policy, batch, seed, per_window=True)
    rows = [{"task": task, "objective": objective, "seed": seed, "column": col,
             "window": w, "val_loss": v, "policy_sha256": _weights_sha(run)}
            for col, per in losses_.items() for w, v in enumerate(per.tolist())]
    _write_csv(path, rows, provenance.collect(profile=profile.name,
                                              wall_time_s=time.perf_counter() - t0))
    return path


def ensure_alpha_validation(profile: str | ReproProfile, task: str, seed: int,
                            refine: str = samplers.DEFAULT_REFINE) -> Path:
    """``val-alpha-<refine>-seed<k>.csv``: HybridFlow's validation loss of the trained
    MeanFlow run at every alpha of the profile (no retraining: alpha is an inference
    parameter). The held-out windows and the noise are train.py's, so the row
    ``alpha = 0.15, refine = reflow`` equals the run's logged final ``val_hybridflow_2``.

    Columns per alpha: ``val_loss`` (mean over the W windows), ``val_loss_se`` (its standard
    error), ``minus_best`` (the mean per-window difference to the alpha with the lowest loss:
    the same windows and noise, so paired) and ``minus_best_se``."""
    from paper_repro import train

    profile = get_profile(profile)
    samplers.check_refine(refine)
    run = ensure_run(profile, task, "meanflow", seed)
    path = (cache_root(profile) / "evals" / task_dir(profile, task) / "meanflow"
            / f"val-alpha-{refine}-seed{seed}.csv")
    _recompute(path)
    if path.is_file():
        cached = pd.read_csv(path)
        if (sorted(cached["alpha"]) == sorted(profile.alphas) and "minus_best_se" in cached
                and set(cached["policy_sha256"]) == {_weights_sha(run)}):
            return path
    t0 = time.perf_counter()
    policy, batch = _held_out(run)
    per_window = torch.stack([  # (A, W)
        train.validation_errors(policy, batch, seed, SamplingConfig("hybridflow", 2, a, refine))
        .double() for a in profile.alphas])
    n = per_window.shape[1]
    diff = per_window - per_window[per_window.mean(dim=1).argmin()]
    rows = [{"task": task, "objective": "meanflow", "sampler": "hybridflow", "alpha": alpha,
             "refine": refine, "seed": seed, "val_windows": n,
             "val_loss": per_window[i].mean().item(),
             "val_loss_se": (per_window[i].std() / n ** 0.5).item(),
             "minus_best": diff[i].mean().item(),
             "minus_best_se": (diff[i].std() / n ** 0.5).item(),
             "policy_sha256": _weights_sha(run)} for i, alpha in enumerate(profile.alphas)]
    _write_csv(path, rows, provenance.collect(profile=profile.name,
                                              wall_time_s=time.perf_counter() - t0))
    return path


def _weights_sha(run: Path) -> str:
    return json.loads((run / "policy" / "config.json").read_text())["weights_sha256"]


# --------------------------------------------------------------------------- plans


def eval_points(profile: str | ReproProfile, tasks=None) -> list[tuple]:
    """Every ``(task, objective, sampler, steps, alpha, refine, seed)`` of the eval stage:
    each objective's multi-step sampler at every step count, HybridFlow (alpha 0.15) on the
    MeanFlow runs, DDIM-16 and HybridFlow on the real-robot stand-ins, and the success-rate
    alpha ablation (plus the ``meanflow``/``printed`` Local Refine variants at 0.15)."""
    profile = get_profile(profile)
    alpha, refine = samplers.DEFAULT_ALPHA, samplers.DEFAULT_REFINE
    points = []
    for task in tasks or profile.tasks:
        profile.check_task(task)
        for seed in profile.seeds:
            hybrid = (task, "meanflow", "hybridflow", 2, alpha, refine, seed)
            if task in profile.real_tasks:
                points += [(task, "ddpm", "ddim", 16, alpha, refine, seed)]
                points += [hybrid] if "meanflow" in profile.real_objectives else []
                continue
            for objective in profile.objectives:
                sampler = losses.OBJECTIVES[objective].multi_step_sampler
                points += [(task, objective, sampler, k, alpha, refine, seed)
                           for k in profile.step_counts]
            if "meanflow" not in profile.objectives:
                continue
            points.append(hybrid)
            if task in profile.success_tasks:
                points += [(task, "meanflow", "hybridflow", 2, a, refine, seed)
                           for a in profile.success_alphas if a != alpha]
                points += [(task, "meanflow", "hybridflow", 2, alpha, r, seed)
                           for r in samplers.REFINE_MODES if r != refine]
    return points
