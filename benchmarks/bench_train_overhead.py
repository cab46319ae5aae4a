"""Cost of a whole ``full`` training step against the bare network step (issue 17 target:
within 1.3x).

Both variants, interleaved in every repetition, on the same policy and the same windows:

- ``bare``: ``losses.OBJECTIVES[obj].loss`` on an already normalised batch and condition,
  backward, AdamW step: what any training loop must pay;
- ``train.py step``: what ``train.train`` does per step: the global batch indices, the
  vectorised window gather, the loss draws from the step's generator, normalisation and the
  encoder inside ``Policy.compute_loss``, the loss, backward, gradient clipping, AdamW at the
  scheduled learning rate and the EMA update (``train._step_draws`` and
  ``train._optimizer_step``: the loop's own functions, not a copy).

The ratio ``train.py step / bare`` is the fixed per-step cost the loop adds (data, logging
is excluded since it runs every ``log_every`` steps). Low-dim lift demos, the ``full``
preset's residual MLP, batch 256, one thread.

    .venv/bin/python benchmarks/bench_train_overhead.py [--objectives meanflow ddpm] [--reps 40]
"""

from __future__ import annotations

import argparse
import copy
import tempfile

import torch
from _timing import interleave, print_table, summarize, write_json

from paper_repro.core import config, data, losses, rng
from paper_repro.robot import demos
from paper_repro.runs import train


def train_step(cfg: config.TrainConfig):
    """A fresh policy of ``cfg``, its AdamW and its windows, and ``step()``: one step of what
    ``train.train`` does (batch indices, window gather, loss draws, ``_optimizer_step``).
    Returns ``(step, policy, optimizer, dataset)``."""
    train_eps, _, keys = data.load_splits(cfg)
    policy = train.build_policy(cfg, train_eps, keys).train()
    ema = copy.deepcopy(policy).requires_grad_(False)
    opt = torch.optim.AdamW(policy.parameters(), lr=cfg.lr, betas=cfg.betas,
                            weight_decay=cfg.weight_decay)
    ds = data.SequenceDataset(train_eps, keys, cfg.n_obs_steps, cfg.chunk_horizon,
                              cfg.n_action_steps)
    spec = losses.OBJECTIVES[cfg.objective]
    shape, shard = (cfg.chunk_horizon, policy.action_dim), slice(0, cfg.batch_size)
    done = [0]

    def step():
        s = done[0] = done[0] + 1
        idx = train.global_batch_indices(len(ds), cfg.batch_size, cfg.seed, s)
        batch = data.gather_windows(ds, idx.numpy())
        draws = train._step_draws(cfg, spec, s, shape, shard, 0)
        train._optimizer_step(cfg, s, policy, ema, opt, batch, draws, policy.net,
                              policy.encoder)

    return step, policy, opt, ds


def variants(objective: str, dataset: str) -> dict:
    cfg = config.override(config.TRAIN["full"], [f'dataset="{dataset}"',
                                                 f'objective="{objective}"'])
    full, policy, opt, ds = train_step(cfg)
    spec = losses.OBJECTIVES[objective]
    shape = (cfg.chunk_horizon, policy.action_dim)
    batch = data.gather_windows(ds, train.global_batch_indices(len(ds), cfg.batch_size, 0, 0))
    x = policy.normalizer.normalize("action", batch["action"])
    with torch.no_grad():
        cond = policy.encoder(policy.normalizer.normalize_obs(batch["obs"]))
    fixed = spec.draws(cfg.batch_size, shape, rng.generator(0, rng.LOSS, 0))

    def bare():
        loss, _ = spec.loss(policy.net, x, cond, **fixed)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    return {"bare": bare, "train.py step": full}


def main(argv=None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--objectives", nargs="+", default=list(losses.OBJECTIVES),
                    choices=list(losses.OBJECTIVES))
    ap.add_argument("--reps", type=int, default=40)
    ap.add_argument("--json", help="also write the results (with provenance) to this file")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    results = []
    with tempfile.TemporaryDirectory() as tmp:
        demos.collect("lift", 20, f"{tmp}/lift.hdf5")
        for objective in args.objectives:
            summary = summarize(interleave(variants(objective, f"{tmp}/lift.hdf5"), args.reps,
                                           warmup=3), "bare")
            print_table(f"{objective}: train.py step vs bare step, batch 256, 1 thread",
                        summary, "bare")
            results.append({"objective": objective, "reps": args.reps, "summary": summary})
    write_json(args.json, results, benchmark="bench_train_overhead")
    return results


if __name__ == "__main__":
    main()
