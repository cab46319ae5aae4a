"""The reproduction, stage by stage: demos, trainings and evaluations, cached and resumable.

    paper-repro repro --profile full --stage calibrate [--tasks lift square]
    paper-repro repro --profile full --stage all        # calibrate, demos, train, eval
    paper-repro repro --profile smoke --stage demos

A :class:`ReproProfile` fixes everything a result depends on: tasks, objectives, training
seeds, demonstrations per task, the training preset, evaluation episodes, step counts, the
alphas of the ablation and the tasks' difficulty knobs. Every objective gets the same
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

Stages: ``calibrate`` (Diffusion Policy DDIM-16 only, on the simulated tasks: appends to
``results/calibration.csv``), ``demos``, ``train``, ``eval`` (then aggregates
``results/success_rates.csv`` and ``results/train_runs.csv``), ``all``. Results tables of a
profile other than ``full`` get the suffix ``_<profile>``.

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

import argparse
import dataclasses
import fcntl
import hashlib
import json
import os
import shutil
import sys
import time
from collections.abc import Mapping
from pathlib import Path
from types import MappingProxyType

import h5py
import pandas as pd
import torch
from tqdm import tqdm

from paper_repro import config as cfgs
from paper_repro import losses, provenance, samplers
from paper_repro.viz import plots

SIM_TASKS = ("lift", "can", "square", "transport")
REAL_TASKS = ("pick_place_color", "fabric_fold")
OBJECTIVES = ("meanflow", "flow_matching", "ddpm", "shortcut")
# the multi-step sampler of each objective (HybridFlow is evaluated on the MeanFlow runs too)
MULTI_STEP_SAMPLER = {"meanflow": "meanflow", "flow_matching": "euler", "ddpm": "ddim",
                      "shortcut": "shortcut"}
STAGES = ("calibrate", "demos", "train", "eval", "all")
CALIBRATION = ("ddpm", "ddim", 16)  # the only method calibration may train and evaluate
DEFAULT_ALPHA, DEFAULT_REFINE = 0.15, "reflow"


def _check_tuple(cfg, name: str, allowed=None, item_type=str) -> None:
    value = getattr(cfg, name)
    if isinstance(value, str) or not isinstance(value, tuple | list):
        raise TypeError(f"{name} must be a tuple, got {value!r}")
    value = tuple(value)
    for v in value:
        if isinstance(v, bool) or not isinstance(v, item_type):
            raise TypeError(f"{name} items must be {item_type}, got {v!r}")
        if allowed is not None and v not in allowed:
            raise ValueError(f"{name}: unknown {v!r}; known: {', '.join(allowed)}")
    if len(set(value)) != len(value):
        raise ValueError(f"{name} has duplicates: {value}")
    object.__setattr__(cfg, name, value)


def _positive(name: str, value) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(f"{name} must be a positive integer, got {value!r}")


@dataclasses.dataclass(frozen=True)
class ReproProfile:
    """Everything one reproduction depends on.

    Attributes:
        name: the profile's name (the cache directory and the ``profile`` provenance column).
        sim_tasks: simulated tasks (Figs. 1, 4, 5).
        real_tasks: real-robot stand-ins (Table 1, Figs. 6-7).
        objectives: training objectives on the simulated tasks.
        real_objectives: objectives on the real-robot stand-ins (the paper compares
            HybridFlow with Diffusion Policy there).
        seeds: training seeds (each also the noise seed of its evaluations).
        sim_demos: successful demonstrations per simulated task.
        real_demos: demonstrations per real-robot stand-in.
        real_obs: observation mode of the real-robot stand-ins (the simulated tasks are
            ``low_dim``: the training preset is sized for it).
        train_preset: key of ``config.TRAIN``.
        train_overrides: ``config.override`` assignments applied on top of the preset.
        eval_episodes: episodes per evaluation point.
        eval_batch: environments stepped together.
        step_counts: inference steps of the multi-step samplers (Fig. 5).
        alphas: ReNoise ratios of the validation-loss ablation (Fig. 4).
        success_alphas: ReNoise ratios of the success-rate ablation.
        success_tasks: tasks of the success-rate ablation.
        knobs: ``{task: {knob: value}}`` difficulty knobs (others keep the module defaults).
        calibration_range: target Diffusion Policy DDIM-16 success range of calibration.
    """

    name: str
    sim_tasks: tuple[str, ...]
    real_tasks: tuple[str, ...]
    objectives: tuple[str, ...]
    real_objectives: tuple[str, ...]
    seeds: tuple[int, ...]
    sim_demos: int
    real_demos: int
    real_obs: str
    train_preset: str
    train_overrides: tuple[str, ...]
    eval_episodes: int
    eval_batch: int
    step_counts: tuple[int, ...]
    alphas: tuple[float, ...]
    success_alphas: tuple[float, ...]
    success_tasks: tuple[str, ...]
    knobs: Mapping[str, Mapping[str, object]] = dataclasses.field(default_factory=dict)
    calibration_range: tuple[float, float] = (0.4, 0.9)

    def __post_init__(self):
        if not isinstance(self.name, str) or not self.name.isidentifier():
            raise ValueError(f"name must be an identifier, got {self.name!r}")
        _check_tuple(self, "sim_tasks", SIM_TASKS)
        _check_tuple(self, "real_tasks", REAL_TASKS)
        _check_tuple(self, "objectives", losses.OBJECTIVES)
        _check_tuple(self, "real_objectives", losses.OBJECTIVES)
        _check_tuple(self, "seeds", item_type=int)
        if not self.sim_tasks or not self.objectives or not self.seeds:
            raise ValueError("sim_tasks, objectives and seeds must not be empty")
        if min(self.seeds) < 0:
            raise ValueError(f"seeds must be >= 0, got {self.seeds}")
        for name in ("sim_demos", "real_demos", "eval_episodes", "eval_batch"):
            _positive(name, getattr(self, name))
        if min(self.sim_demos, self.real_demos) < 2:
            raise ValueError("sim_demos and real_demos must be >= 2 (a held-out split)")
        if self.real_obs not in ("low_dim", "image"):
            raise ValueError(f"real_obs must be 'low_dim' or 'image', got {self.real_obs!r}")
        if self.train_preset not in cfgs.TRAIN:
            raise ValueError(f"unknown train_preset {self.train_preset!r}; "
                             f"known: {sorted(cfgs.TRAIN)}")
        _check_tuple(self, "train_overrides")
        cfgs.override(cfgs.TRAIN[self.train_preset], self.train_overrides)  # validates them
        _check_tuple(self, "step_counts", item_type=int)
        if not self.step_counts or min(self.step_counts) < 1:
            raise ValueError(f"step_counts must be integers >= 1, got {self.step_counts}")
        for name in ("alphas", "success_alphas"):
            _check_tuple(self, name, item_type=float)
            if any(not 0 < a < 1 for a in getattr(self, name)):
                raise ValueError(f"{name} must lie in (0, 1), got {getattr(self, name)}")
        if DEFAULT_ALPHA not in self.alphas:
            raise ValueError(f"alphas must contain the default {DEFAULT_ALPHA}")
        _check_tuple(self, "success_tasks", self.sim_tasks)
        if not isinstance(self.knobs, Mapping):
            raise TypeError(f"knobs must be a mapping task -> knobs, got {self.knobs!r}")
        from paper_repro import envs

        for task, kn in self.knobs.items():
            if task not in (*self.sim_tasks, *self.real_tasks):
                raise ValueError(f"knobs for {task!r}, which is not a task of the profile")
            envs.make(task, **kn).close()  # unknown knob names raise here
        object.__setattr__(self, "knobs", MappingProxyType(
            {t: MappingProxyType(dict(k)) for t, k in self.knobs.items() if k}))
        low, high = self.calibration_range
        if not 0 <= low < high <= 1:
            raise ValueError(f"calibration_range must be 0 <= low < high <= 1, got "
                             f"{self.calibration_range}")

    @property
    def tasks(self) -> tuple[str, ...]:
        return self.sim_tasks + self.real_tasks

    def objectives_of(self, task: str) -> tuple[str, ...]:
        return self.real_objectives if task in self.real_tasks else self.objectives

    def demos_of(self, task: str) -> int:
        return self.real_demos if task in self.real_tasks else self.sim_demos

    def obs_of(self, task: str) -> str:
        return self.real_obs if task in self.real_tasks else "low_dim"

    def knobs_of(self, task: str) -> dict:
        return dict(self.knobs.get(task, {}))

    def to_dict(self) -> dict:
        """JSON-able dict (recorded with every result of the profile)."""
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        d["knobs"] = {t: dict(k) for t, k in self.knobs.items()}
        return json.loads(json.dumps(d))


_ALPHAS = (0.02, 0.05, 0.08, 0.1, 0.12, 0.15, 0.18, 0.2, 0.22, 0.25, 0.3, 0.4, 0.5, 0.7)
PROFILES: dict[str, ReproProfile] = {
    "smoke": ReproProfile(
        name="smoke", sim_tasks=SIM_TASKS, real_tasks=REAL_TASKS, objectives=OBJECTIVES,
        real_objectives=("meanflow", "ddpm"), seeds=(0,), sim_demos=4, real_demos=3,
        real_obs="image", train_preset="smoke",
        train_overrides=("steps=100", "log_every=25", "val_every=50", "ckpt_every=50"),
        eval_episodes=2, eval_batch=2, step_counts=(1, 2, 16), alphas=(0.05, 0.15, 0.3, 0.7),
        success_alphas=(0.05, 0.15, 0.5), success_tasks=("lift", "square")),
    "full": ReproProfile(
        name="full", sim_tasks=SIM_TASKS, real_tasks=REAL_TASKS, objectives=OBJECTIVES,
        real_objectives=("meanflow", "ddpm"), seeds=(0,), sim_demos=200, real_demos=300,
        real_obs="image", train_preset="full", train_overrides=(),
        eval_episodes=100, eval_batch=50, step_counts=(1, 2, 4, 8, 16, 32), alphas=_ALPHAS,
        success_alphas=(0.05, 0.1, 0.15, 0.2, 0.3, 0.5), success_tasks=("lift", "can"),
        # calibration (results/calibration.csv, Diffusion Policy DDIM-16 only, 100 episodes):
        # lift 80% at the defaults; can 17% (defaults), 20% (20 s), 26% (20 s, 2 cm radius),
        # 18% (also a narrower start): the best attempt is kept, still below 40%; square 0-1%
        # and transport 0% whatever the knobs tried (defaults kept). The success-rate alpha
        # ablation runs where the baseline is above the floor: lift and can.
        knobs={"can": {"can_radius": 0.02, "time_limit": 20.0}}),
}


def get_profile(profile: str | ReproProfile) -> ReproProfile:
    """A profile by name (or the profile itself)."""
    if isinstance(profile, ReproProfile):
        return profile
    if profile not in PROFILES:
        raise ValueError(f"unknown profile {profile!r}; known: {', '.join(PROFILES)}")
    return PROFILES[profile]


def with_knobs(profile: ReproProfile, assignments) -> ReproProfile:
    """A copy of ``profile`` with ``"task.knob=value"`` knob overrides (values parsed as JSON
    when they parse, e.g. ``square.clearance=0.004``, ``square.nut_x_range=[-0.15, -0.1]``)."""
    knobs = {t: dict(k) for t, k in profile.knobs.items()}
    for item in assignments:
        key, sep, raw = item.partition("=")
        task, dot, name = key.partition(".")
        if not sep or not dot or not task or not name:
            raise ValueError(f"expected TASK.KNOB=VALUE, got {item!r}")
        try:
            value = json.loads(raw)
        except json.JSONDecodeError:
            value = raw
        knobs.setdefault(task, {})[name] = tuple(value) if isinstance(value, list) else value
    return dataclasses.replace(profile, knobs=knobs) if assignments else profile


# --------------------------------------------------------------------------- cache


def cache_root(profile: str | ReproProfile) -> Path:
    """``$PAPER_REPRO_CACHE/<profile>`` or ``<out_root>/cache/<profile>``."""
    root = os.environ.get("PAPER_REPRO_CACHE") or plots.out_root() / "cache"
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


def _check_task(profile: ReproProfile, task: str) -> None:
    if task not in profile.tasks:
        raise ValueError(f"unknown task {task!r} for profile {profile.name!r}; "
                         f"known: {', '.join(profile.tasks)}")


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
    _check_task(profile, task)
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
    _check_task(profile, task)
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
              steps: int, alpha: float, refine: str, seed: int) -> Path:
    profile = get_profile(profile)
    name = f"{sampler}-{steps}-a{_alpha_tag(alpha)}-{refine}-seed{seed}.csv"
    return cache_root(profile) / "evals" / task_dir(profile, task) / objective / name


def ensure_eval(profile: str | ReproProfile, task: str, objective: str, sampler: str,
                steps: int, alpha: float = DEFAULT_ALPHA, refine: str = DEFAULT_REFINE,
                seed: int = 0, quiet: bool = True) -> Path:
    """The per-episode CSV of one evaluation point (the run is trained first if needed)."""
    from paper_repro import evaluate

    profile = get_profile(profile)
    run = ensure_run(profile, task, objective, seed)
    cfg = cfgs.EvalConfig(task=task, episodes=profile.eval_episodes,
                          batch_size=profile.eval_batch, sampler=sampler, steps=steps,
                          alpha=alpha, refine=refine, seed=seed, knobs=profile.knobs_of(task))
    path = eval_path(profile, task, objective, sampler, steps, alpha, refine, seed)
    _recompute(path)
    evaluate.evaluate(run / "policy", cfg, path, quiet=quiet)
    return path


def _held_out(run: Path):
    """The run's policy and train.py's held-out validation batch (the logged windows)."""
    from paper_repro import train
    from paper_repro.policy import Policy

    record = json.loads((run / train.RUN_FILE).read_text())
    cfg = cfgs.from_dict(cfgs.TrainConfig, record["config"])
    _, valid_eps, keys = train.load_splits(cfg)
    return Policy.load(run / train.POLICY_DIR), train.validation_batch(valid_eps, keys, cfg)


def _write_csv(path: Path, rows: list[dict], meta: dict) -> None:
    from paper_repro.policy import atomic_write

    path.parent.mkdir(parents=True, exist_ok=True)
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
                            refine: str = DEFAULT_REFINE) -> Path:
    """``val-alpha-<refine>-seed<k>.csv``: HybridFlow's validation loss of the trained
    MeanFlow run at every alpha of the profile (no retraining: alpha is an inference
    parameter). The held-out windows and the noise are train.py's, so the row
    ``alpha = 0.15, refine = reflow`` equals the run's logged final ``val_hybridflow_2``.

    Columns per alpha: ``val_loss`` (mean over the W windows), ``val_loss_se`` (its standard
    error), ``minus_best`` (the mean per-window difference to the alpha with the lowest loss:
    the same windows and noise, so paired) and ``minus_best_se``."""
    from paper_repro import train

    profile = get_profile(profile)
    if refine not in samplers.REFINE_MODES:
        raise ValueError(f"refine must be one of {samplers.REFINE_MODES}, got {refine!r}")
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
    target = policy.normalizer.normalize("action", batch["action"])
    per_window = []  # (A, W)
    for alpha in profile.alphas:
        pred = policy.predict_action_chunk(
            batch["obs"], sampler="hybridflow", alpha=alpha, refine=refine,
            generator=torch.Generator().manual_seed(train.derive_seed(seed, train._VAL)))
        err = policy.normalizer.normalize("action", pred) - target
        per_window.append(err.pow(2).mean(dim=(1, 2)).double())
    per_window = torch.stack(per_window)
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
    points = []
    for task in tasks or profile.tasks:
        _check_task(profile, task)
        for seed in profile.seeds:
            hybrid = (task, "meanflow", "hybridflow", 2, DEFAULT_ALPHA, DEFAULT_REFINE, seed)
            if task in profile.real_tasks:
                points += [(task, "ddpm", "ddim", 16, DEFAULT_ALPHA, DEFAULT_REFINE, seed)]
                points += [hybrid] if "meanflow" in profile.real_objectives else []
                continue
            for objective in profile.objectives:
                points += [(task, objective, MULTI_STEP_SAMPLER[objective], k, DEFAULT_ALPHA,
                            DEFAULT_REFINE, seed) for k in profile.step_counts]
            if "meanflow" not in profile.objectives:
                continue
            points.append(hybrid)
            if task in profile.success_tasks:
                points += [(task, "meanflow", "hybridflow", 2, a, DEFAULT_REFINE, seed)
                           for a in profile.success_alphas if a != DEFAULT_ALPHA]
                points += [(task, "meanflow", "hybridflow", 2, DEFAULT_ALPHA, r, seed)
                           for r in samplers.REFINE_MODES if r != DEFAULT_REFINE]
    return points


def _table_name(profile: ReproProfile, base: str) -> str:
    return base if profile.name == "full" else f"{base}_{profile.name}"


def summarize_eval(path: Path) -> dict:
    """One evaluation CSV as one row: its config, success with Wilson interval, wall time."""
    from paper_repro import evaluate

    df = pd.read_csv(path)
    first = df.iloc[0]
    return {k: first[k] for k in ("task", "knobs", "objective", "sampler", "steps", "nfe",
                                  "alpha", "refine", "seed", "policy_sha256")} | evaluate.summarize(
        df.to_dict("records")) | {"eval_wall_time_s": first["wall_time_s"],
                                  "eval_git_sha": first["git_sha"]}


def calibrate(profile: str | ReproProfile, tasks=None, progress: bool = True) -> pd.DataFrame:
    """Train and evaluate Diffusion Policy DDIM-16 (only) on each simulated task; after each
    task append its row to ``results/calibration.csv`` (every attempt is kept: one row per
    distinct task, knobs, policy and episode count). Returns the whole table."""
    from paper_repro import train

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
        path = ensure_eval(profile, task, objective, sampler, steps, seed=seed)
        run = json.loads((run_dir(profile, task, objective, seed) / train.RUN_FILE).read_text())
        s = summarize_eval(path)
        low, high = profile.calibration_range
        row = s | {"knobs": json.dumps(profile.knobs_of(task), sort_keys=True),
                   "in_range": bool(low <= s["ci_low"] and s["ci_high"] <= high),
                   "point_in_range": bool(low <= s["success_rate"] <= high),
                   "demos": profile.sim_demos, "train_preset": profile.train_preset,
                   "train_overrides": json.dumps(profile.train_overrides),
                   "train_steps": run["config"]["steps"],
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
    path = plots.out_root() / "results" / f"{name}.csv"
    path.parent.mkdir(parents=True, exist_ok=True)
    lock = os.open(path.parent, os.O_RDONLY)  # flock on the directory: no lock file left
    try:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if path.is_file():
            prev = pd.read_csv(path, dtype={k: str for k in key})
            same = (prev[key] == new[key].astype(str).iloc[0]).all(axis=1)
            new = pd.concat([prev[~same], new.astype({k: str for k in key})],
                            ignore_index=True)
        plots.save_table(new, name, {})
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
    root = cache_root(profile)
    meta = provenance.collect(profile=profile.name, seeds=list(profile.seeds),
                              episodes=profile.eval_episodes)
    out = {}
    dirs = sorted({task_dir(profile, t) for t in profile.tasks})
    evals = [summarize_eval(p) for d in dirs for p in sorted((root / "evals" / d).glob(
        "*/*-seed*.csv")) if not p.name.startswith("val-")]
    if evals:
        out["success_rates"] = plots.save_table(pd.DataFrame(evals),
                                                _table_name(profile, "success_rates"), meta)
    runs = []
    for path in (p for d in dirs for p in sorted((root / "runs" / d).glob("*/seed*/run.json"))):
        run = json.loads(path.read_text())
        runs.append({"task": run["task"], "objective": run["objective"],
                     "seed": run["config"]["seed"], "steps": run["config"]["steps"],
                     "batch_size": run["config"]["batch_size"],
                     "train_time_s": run["train_time_s"],
                     "train_git_sha": run["provenance"]["git_sha"]}
                    | {k: v for k, v in run["final"].items() if k.startswith("val_")})
    if runs:
        out["train_runs"] = plots.save_table(pd.DataFrame(runs),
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
        _check_task(profile, task)
    if stage == "all":
        return {k: v for s in STAGES[:-1] for k, v in run_stage(profile, s, tasks,
                                                                 progress).items()}
    tasks = tuple(tasks or profile.tasks)
    t0 = time.perf_counter()
    if stage == "calibrate":
        calibrate(profile, [t for t in tasks if t in profile.sim_tasks], progress)
    elif stage == "demos":
        for task in tqdm(tasks, desc="demos", disable=not progress):
            ensure_demos(profile, task)
    elif stage == "train":
        jobs = [(t, o, s) for t in tasks for o in profile.objectives_of(t) for s in profile.seeds]
        for task, objective, seed in tqdm(jobs, desc="train", disable=not progress):
            ensure_run(profile, task, objective, seed)
    else:
        for point in tqdm(eval_points(profile, tasks), desc="eval", disable=not progress):
            ensure_eval(profile, *point)
        aggregate(profile)
    return {stage: round(time.perf_counter() - t0, 1)}


# --------------------------------------------------------------------------- command line


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Register ``paper-repro repro``."""
    p = subparsers.add_parser("repro", help="run the reproduction stage by stage (cached)",
                              description=__doc__.splitlines()[0])
    p.add_argument("--profile", default="full", help=f"one of {', '.join(PROFILES)}")
    p.add_argument("--stage", default="all", help=f"one of {', '.join(STAGES)}")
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
          + f"; cache {cache_root(profile)}")
    return 0


if __name__ == "__main__":
    from paper_repro import cli

    sys.exit(cli.main(["repro", *sys.argv[1:]]))
