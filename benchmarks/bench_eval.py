"""Closed-loop evaluation throughput: HybridFlow in the loop against bare physics (issue 8).

The ``full`` evaluation preset's setting: 100 ``lift`` episodes (seeds from
``envs.EVAL_SEED_OFFSET``), 50 environments stepped together. Three ways to run the same
episodes, batch by batch, compared in env-steps per second:

- ``batched policy``: ``rollout.rollout_batch`` with HybridFlow, one policy call per chunk
  for all 50 environments (what ``paper-repro eval`` does); the actions are recorded;
- ``bare physics``: the same environments reset to the same seeds and stepped with the
  recorded actions (the same trajectories, contacts and lengths without the policy);
- ``one by one``: ``rollout_batch`` on one environment at a time, for the first
  ``--single`` episodes of each batch (run before or after the replay, alternately).

``--rounds`` passes over all episodes (default 2) average out the load of a shared machine.

Target: policy cost <= physics cost, i.e. ``batched policy`` at >= 0.5x the bare env-steps/s.
By default the policy is an untrained MeanFlow policy of the ``full`` training preset's
architecture (the residual MLP; ``--net unet`` for ``nets.default_network``) built from two
scripted demonstrations (its cost does not depend on the weights; its episodes mostly run to
the time limit). ``--policy DIR`` evaluates a trained policy instead.

    .venv/bin/python benchmarks/bench_eval.py
    .venv/bin/python benchmarks/bench_eval.py --net unet --single 5 --json out.json
"""

from __future__ import annotations

import argparse
import tempfile
import time

import numpy as np
import torch
from _timing import write_json

from paper_repro.core import config, data, nets
from paper_repro.core.checkpoint import find_policy_dir
from paper_repro.core.config import SamplingConfig
from paper_repro.core.policy import Policy
from paper_repro.robot import demos, envs
from paper_repro.runs.rollout import rollout_batch

TASK = "lift"


def untrained_policy(net: str) -> Policy:
    cfg = config.TRAIN["full"]
    with tempfile.TemporaryDirectory() as tmp:
        demos.collect(TASK, 2, f"{tmp}/demos.hdf5")
        episodes = data.read_episodes(f"{tmp}/demos.hdf5")
    keys = sorted(episodes[0]["obs"])
    make_net = cfg.net.build if net == "mlp" else nets.default_network
    torch.manual_seed(0)
    return Policy.from_dataset(episodes, keys, "meanflow", chunk_horizon=cfg.chunk_horizon,
                               n_obs_steps=cfg.n_obs_steps, n_action_steps=cfg.n_action_steps,
                               make_net=make_net, sampling=SamplingConfig("hybridflow"))


class Recorder:
    """An environment that keeps the actions of its current episode in ``actions``."""

    def __init__(self, env):
        self.env, self.actions = env, []

    def reset(self, seed=None):
        self.actions = []
        return self.env.reset(seed=seed)

    def step(self, action):
        self.actions.append(np.array(action, copy=True))
        return self.env.step(action)

    def __getattr__(self, name):
        return getattr(self.env, name)


def time_chunks(policy: Policy) -> list[float]:
    """Make ``policy.predict_action_chunk`` append its wall time (s) to the returned list."""
    seconds, predict = [], policy.predict_action_chunk

    def timed_predict(*args, **kwargs):
        t0 = time.perf_counter()
        out = predict(*args, **kwargs)
        seconds.append(time.perf_counter() - t0)
        return out

    policy.predict_action_chunk = timed_predict
    return seconds


def replay(recorders, seeds) -> tuple[int, int]:
    """Reset each recorder's environment to its seed and step it with the recorded actions.
    Returns ``(env steps, successes)``."""
    steps = successes = 0
    for rec, seed in zip(recorders, seeds, strict=True):
        rec.env.reset(seed=seed)
        for action in rec.actions:
            rec.env.step(action)
        steps += len(rec.actions)
        successes += int(rec.env.is_success())
    return steps, successes


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--batch-size", type=int, default=50)
    ap.add_argument("--single", type=int, default=10,
                    help="episodes per batch also run one by one (default 10)")
    ap.add_argument("--rounds", type=int, default=2, help="passes over all episodes")
    ap.add_argument("--net", choices=["mlp", "unet"], default="mlp")
    ap.add_argument("--policy", help="a trained policy (run or policy directory) instead")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", help="also write the results (with provenance) to this file")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    policy = (Policy.load(find_policy_dir(args.policy)) if args.policy
              else untrained_policy(args.net))
    policy.sampling = policy.resolve(SamplingConfig("hybridflow"))
    environments = [Recorder(envs.make(TASK)) for _ in range(args.batch_size)]
    gen = torch.Generator().manual_seed(0)
    totals = {name: {"env_steps": 0, "seconds": 0.0, "successes": 0}
              for name in ("batched policy", "bare physics", "one by one")}
    chunk_seconds = time_chunks(policy)
    batched_chunks = []

    def timed(name, run):
        t0 = time.perf_counter()
        steps, successes = run()
        totals[name]["seconds"] += time.perf_counter() - t0
        totals[name]["env_steps"] += steps
        totals[name]["successes"] += successes

    firsts = list(range(0, args.episodes, args.batch_size)) * args.rounds
    for b, first in enumerate(firsts):
        seeds = [envs.EVAL_SEED_OFFSET + i
                 for i in range(first, min(first + args.batch_size, args.episodes))]
        recorders = environments[:len(seeds)]

        def batched(seeds=seeds, recorders=recorders):
            n = len(chunk_seconds)
            rows = rollout_batch(policy, recorders, seeds, gen)
            batched_chunks.extend(chunk_seconds[n:])
            return sum(r["episode_length"] for r in rows), sum(r["success"] for r in rows)

        def single(seeds=seeds):
            rows = [rollout_batch(policy, [environments[-1].env], [s], gen)[0]
                    for s in seeds[:args.single]]
            return sum(r["episode_length"] for r in rows), sum(r["success"] for r in rows)

        timed("batched policy", batched)
        later = [("bare physics", lambda seeds=seeds, recs=recorders: replay(recs, seeds)),
                 ("one by one", single)]
        for name, run in later[b % 2:] + later[:b % 2]:
            timed(name, run)
    for rec in environments:
        rec.env.close()
    for t in totals.values():
        t["env_steps_per_s"] = t["env_steps"] / t["seconds"]
    rate = {k: v["env_steps_per_s"] for k, v in totals.items()}
    params = sum(p.numel() for p in policy.net.parameters())
    result = {"task": TASK, "episodes": args.episodes, "batch_size": args.batch_size,
              "rounds": args.rounds, "single_per_batch": args.single, "threads": args.threads,
              "net": policy.net.config["kind"], "params": params,
              "policy": args.policy or "untrained", "totals": totals,
              "batched_over_bare": rate["batched policy"] / rate["bare physics"],
              "batched_over_one_by_one": rate["batched policy"] / rate["one by one"],
              "chunk_ms_batched": 1e3 * float(np.median(batched_chunks)),
              "policy_share_batched": sum(batched_chunks) / totals["batched policy"]["seconds"]}
    print(f"\n{TASK}: {args.episodes} episodes x {args.rounds} rounds, batch {args.batch_size}, "
          "HybridFlow, "
          f"{result['net']} ({result['params']} params), {args.threads} thread(s)")
    for name, t in totals.items():
        print(f"  {name:<16} {t['env_steps']:>7} env-steps in {t['seconds']:7.1f} s = "
              f"{t['env_steps_per_s']:8.0f} env-steps/s ({t['successes']} successes)")
    print(f"  batched policy / bare physics = {result['batched_over_bare']:.2f}x "
          f"(target >= 0.5); batched / one by one = {result['batched_over_one_by_one']:.1f}x; "
          f"chunk prediction at batch {args.batch_size}: {result['chunk_ms_batched']:.1f} ms "
          f"(median), {100 * result['policy_share_batched']:.1f}% of the batched wall time")
    write_json(args.json, result, benchmark="bench_eval")
    return result


if __name__ == "__main__":
    main()
