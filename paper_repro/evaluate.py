"""Closed-loop evaluation: batched rollouts of a trained policy, one CSV row per episode.

    paper-repro eval --policy runs/lift/meanflow/0 --sampler hybridflow --out results/x.csv
    paper-repro eval --policy runs/lift/ddpm/0/policy --task lift --sampler ddim --steps 16 ...

``evaluate(policy_dir, cfg, out_csv)`` steps ``cfg.batch_size`` environments together in one
process and calls ``Policy.select_action`` on the whole batch (the network runs once per
chunk for all of them). Episode ``i`` starts from seed ``envs.EVAL_SEED_OFFSET + i``, disjoint
from every demonstration seed; batch ``b`` draws its noise from a generator seeded by
``(cfg.seed, first episode of b)``, so the same config gives the same outcomes. A finished
episode's environment is not stepped again; it stays in the batch until the batch ends.

Environments render cameras when the policy has image keys. The CSV (written to a temporary
file and renamed) has one row per episode: task, knobs (JSON), objective, sampler, steps,
nfe, alpha, refine, seed, batch_size, policy_sha256, episode, episode_seed,
success, episode_length, policy_ms_per_call (mean wall time of the batched chunk predictions
while the episode ran), then the provenance columns. It doubles as the cache: an existing CSV
whose config columns match and which has ``cfg.episodes`` rows is returned without rolling
out. The summary is the success rate with its Wilson 95% interval.
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import math
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from paper_repro import config as cfgs
from paper_repro import provenance, samplers
from paper_repro.config import EvalConfig
from paper_repro.data import is_image_key
from paper_repro.policy import Policy, check_sampler
from paper_repro.train import derive_seed

CONFIG_COLUMNS = ("task", "knobs", "objective", "sampler", "steps", "nfe", "alpha", "refine",
                  "seed", "batch_size", "policy_sha256")
EPISODE_COLUMNS = ("episode", "episode_seed", "success", "episode_length",
                   "policy_ms_per_call")


def wilson_interval(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion ``k / n``.

    ``(c - h, c + h)`` with ``c = (p + z^2 / 2n) / (1 + z^2 / n)`` and
    ``h = z / (1 + z^2 / n) * sqrt(p (1 - p) / n + z^2 / 4n^2)``, ``p = k / n``.
    """
    if isinstance(k, bool) or isinstance(n, bool) or not 0 <= k <= n or n < 1:
        raise ValueError(f"need integers 0 <= k <= n and n >= 1, got k={k!r}, n={n!r}")
    p, z2 = k / n, z * z
    denom = 1 + z2 / n
    centre = (p + z2 / (2 * n)) / denom
    half = z / denom * math.sqrt(p * (1 - p) / n + z2 / (4 * n * n))
    return max(0.0, centre - half), min(1.0, centre + half)


def summarize(rows: list[dict]) -> dict:
    """Success rate, Wilson 95% interval and mean episode length of per-episode rows."""
    n = len(rows)
    k = sum(int(r["success"]) for r in rows)
    low, high = wilson_interval(k, n)
    return {"episodes": n, "successes": k, "success_rate": k / n, "ci_low": low,
            "ci_high": high,
            "mean_length": float(np.mean([int(r["episode_length"]) for r in rows]))}


def policy_dir(path: str | os.PathLike) -> Path:
    """The ``Policy.save`` directory of a training run directory, or ``path`` itself."""
    path = Path(path)
    if not path.is_dir():
        raise FileNotFoundError(f"policy not found: {path}")
    return path / "policy" if (path / "run.json").is_file() else path


def resolve_policy(path: str | os.PathLike, task: str | None) -> tuple[Path, str]:
    """``(policy directory, task)``: a training run directory gives its ``policy/`` and the
    task in its ``run.json`` (unless ``task`` is given); a policy directory needs ``task``."""
    directory = policy_dir(path)
    if task is None:
        if directory == Path(path):
            raise ValueError(f"{path} is not a training run directory (no run.json): "
                             "give --task")
        task = json.loads((Path(path) / "run.json").read_text())["task"]
    return directory, task


def _stack(observations: list[dict], keys) -> dict[str, np.ndarray]:
    return {k: np.stack([o[k] for o in observations]) for k in keys}


def rollout_batch(policy: Policy, environments: list, seeds: list[int],
                  generator: torch.Generator) -> list[dict]:
    """Run one episode in each environment (reset with ``seeds``) with the batched policy.

    Returns per episode ``{"success", "episode_length", "policy_ms_per_call"}``.
    """
    n = len(environments)
    steps = [env.reset(seed=s) for env, s in zip(environments, seeds, strict=True)]
    missing = [k for k in policy.obs_shapes if k not in steps[0].observation]
    if missing:
        raise KeyError(f"the environment's observation lacks {missing} that the policy needs; "
                       f"it has {sorted(steps[0].observation)}")
    policy.reset()
    obs = [ts.observation for ts in steps]
    done = np.zeros(n, bool)
    success = np.zeros(n, bool)
    length = np.zeros(n, int)
    call_ms = np.zeros(n)
    calls = np.zeros(n, int)
    t = 0
    while not done.all():
        t0 = time.perf_counter()
        actions = policy.select_action(_stack(obs, policy.obs_shapes), generator=generator)
        if t % policy.n_action_steps == 0:  # the call predicted a new chunk
            call_ms[~done] += (time.perf_counter() - t0) * 1e3
            calls[~done] += 1
        for j in np.flatnonzero(~done):
            ts = environments[j].step(actions[j])
            obs[j] = ts.observation
            length[j] += 1
            if ts.last():
                done[j] = True
                success[j] = environments[j].is_success()
        t += 1
    return [{"success": int(success[j]), "episode_length": int(length[j]),
             "policy_ms_per_call": round(call_ms[j] / calls[j], 3)} for j in range(n)]


def _read_cached(path: Path, expected: dict, episodes: int) -> list[dict] | None:
    if not path.is_file():
        return None
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    if len(rows) != episodes:
        return None
    if any(r.get(k) != str(v) for r in rows for k, v in expected.items()):
        return None
    return rows


def write_csv(path: Path, rows: list[dict]) -> None:
    """``rows`` (dicts with the same keys) as CSV, via a temporary file and ``os.replace``."""
    buf = io.StringIO()
    writer = csv.DictWriter(buf, list(rows[0]), lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        tmp.write_text(buf.getvalue())
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def evaluate(policy_dir: str | os.PathLike, cfg: EvalConfig, out_csv: str | os.PathLike,
             quiet: bool = False) -> dict:
    """Evaluate the policy in ``policy_dir`` (a ``Policy.save`` directory) under ``cfg``.

    Returns the summary (``summarize``) plus ``cached``, ``wall_s``, ``env_steps`` and
    ``env_steps_per_s``.

    Raises:
        FileNotFoundError: no policy there; ValueError: a sampler that does not fit the
        policy's objective, bad steps, or observations that do not fit the policy;
        KeyError: the task's observations lack a key the policy needs.
    """
    from paper_repro import envs

    policy = Policy.load(policy_dir)
    sampler = check_sampler(policy.objective, cfg.sampler or policy.sampler)
    steps = samplers.default_steps(sampler) if cfg.steps is None else cfg.steps
    policy.sampler, policy.steps, policy.alpha, policy.refine = (
        sampler, steps, cfg.alpha, cfg.refine)
    weights = json.loads((Path(policy_dir) / "config.json").read_text())["weights_sha256"]
    expected = {"task": cfg.task, "knobs": json.dumps(cfg.knobs, sort_keys=True),
                "objective": policy.objective, "sampler": sampler,
                "steps": steps, "nfe": samplers.nfe(sampler, steps), "alpha": cfg.alpha,
                "refine": cfg.refine, "seed": cfg.seed, "batch_size": cfg.batch_size,
                "policy_sha256": weights}
    out_csv = Path(out_csv)
    cached = _read_cached(out_csv, expected, cfg.episodes)
    if cached is not None:
        return summarize(cached) | {"cached": True}

    obs_mode = "image" if any(map(is_image_key, policy.obs_shapes)) else "low_dim"
    environments = [envs.make(cfg.task, obs=obs_mode, **cfg.knobs)
                    for _ in range(min(cfg.batch_size, cfg.episodes))]
    rows = []
    start = time.perf_counter()
    bar = tqdm(total=cfg.episodes, desc=f"eval {sampler}", unit="ep",
               disable=quiet or not sys.stderr.isatty())
    for first in range(0, cfg.episodes, cfg.batch_size):
        ids = list(range(first, min(first + cfg.batch_size, cfg.episodes)))
        seeds = [envs.EVAL_SEED_OFFSET + i for i in ids]
        results = rollout_batch(policy, environments[:len(ids)], seeds,
                                torch.Generator().manual_seed(derive_seed(cfg.seed, first)))
        rows += [expected | {"episode": i, "episode_seed": s} | r
                 for i, s, r in zip(ids, seeds, results, strict=True)]
        bar.update(len(ids))
    bar.close()
    wall = time.perf_counter() - start
    for env in environments:
        env.close()
    meta = provenance.collect(wall_time_s=wall)
    rows = [{k: r[k] for k in (*CONFIG_COLUMNS, *EPISODE_COLUMNS)} | meta for r in rows]
    write_csv(out_csv, rows)
    env_steps = sum(r["episode_length"] for r in rows)
    return summarize(rows) | {"cached": False, "wall_s": wall, "env_steps": env_steps,
                              "env_steps_per_s": env_steps / wall}


# --------------------------------------------------------------------------- command line


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Register ``paper-repro eval``."""
    p = subparsers.add_parser("eval", help="closed-loop evaluation of a trained policy",
                              description=__doc__.splitlines()[0])
    p.add_argument("--policy", required=True,
                   help="training run directory (uses its policy/ and task) or a policy dir")
    p.add_argument("--out", required=True, help="per-episode CSV (cached if it matches)")
    p.add_argument("--preset", default="full", choices=sorted(cfgs.EVAL),
                   help="EvalConfig preset (default full: 100 episodes)")
    p.add_argument("--task", help="task (default: the training run's)")
    p.add_argument("--episodes", type=int)
    p.add_argument("--batch-size", type=int, help="environments stepped together")
    p.add_argument("--sampler", help="sampler (default: the policy's)")
    p.add_argument("--steps", type=int, help="sampler steps (default: the sampler's)")
    p.add_argument("--alpha", type=float, help="HybridFlow ReNoise ratio")
    p.add_argument("--refine", help=f"HybridFlow refine mode: {', '.join(samplers.REFINE_MODES)}")
    p.add_argument("--seed", type=int, help="noise seed")
    p.add_argument("--knob", action="append", default=[], metavar="NAME=VALUE",
                   help="task difficulty knob, e.g. --knob time_limit=10 (repeatable)")
    p.add_argument("--threads", type=int, default=1, help="torch intra-op threads (default 1)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=main)
    return p


def _parse_knobs(items: list[str]) -> dict:
    """``["time_limit=10", "color=\"pink\""]`` -> ``{"time_limit": 10, "color": "pink"}``
    (values parsed as JSON where they parse, else kept as strings)."""
    knobs = {}
    for item in items:
        name, sep, raw = item.partition("=")
        if not sep or not name:
            raise ValueError(f"--knob expects NAME=VALUE, got {item!r}")
        try:
            knobs[name] = json.loads(raw)
        except json.JSONDecodeError:
            knobs[name] = raw
    return knobs


def main(args: argparse.Namespace) -> int:
    """Run ``paper-repro eval``."""
    if args.threads < 1:
        raise ValueError(f"--threads must be >= 1, got {args.threads}")
    torch.set_num_threads(args.threads)
    policy_dir, task = resolve_policy(args.policy, args.task)
    flags = {"task": task, "episodes": args.episodes, "batch_size": args.batch_size,
             "sampler": args.sampler, "steps": args.steps, "alpha": args.alpha,
             "refine": args.refine, "seed": args.seed, "knobs": _parse_knobs(args.knob)}
    cfg = cfgs.override(cfgs.EVAL[args.preset],
                        [f"{k}={json.dumps(v)}" for k, v in flags.items()
                         if v is not None and v != {}])
    s = evaluate(policy_dir, cfg, args.out, quiet=args.quiet)
    speed = "cached" if s["cached"] else (f"{s['wall_s']:.1f} s, "
                                          f"{s['env_steps_per_s']:.0f} env-steps/s")
    print(f"{args.out}: success {s['successes']}/{s['episodes']} = {s['success_rate']:.2f} "
          f"[{s['ci_low']:.2f}, {s['ci_high']:.2f}] (Wilson 95%); {speed}")
    return 0
