"""Training: AdamW, cosine schedule with warmup, EMA, sampled validation loss, exact resume, DDP.

    paper-repro train --dataset data/lift.hdf5 --objective meanflow --out runs/lift/meanflow/0
    python -m paper_repro.train ...                         # the same command line
    torchrun --nproc_per_node=2 -m paper_repro.train ...    # DDP on the CPU (gloo)

``train(cfg, out_dir)`` writes into ``out_dir``:

    metrics.csv    every ``log_every`` steps: step, train_loss and train_mse (means over the
                   window; MeanFlow's loss is adaptively weighted, its mse is not), lr,
                   grad_norm, step_time_s (mean s per optimiser step, data included); every
                   ``val_every`` steps (and at steps 0 and ``steps``) ``val_<sampler>_<steps>``
    checkpoints/   ``<step>.safetensors`` + ``<step>.json`` while running; removed at the end
    policy/        ``Policy.save`` of the EMA weights (the artefact evaluation loads)
    run.json       config, dataset sha256, obs keys, final metrics (the last row),
                   train_time_s (wall time of the training loop, validation and checkpoints
                   included, summed over resumptions), provenance; written last, so it marks
                   a finished run: ``train`` returns at once for the same config

Determinism. Every random draw of step ``s`` is a function of ``(seed, s)``. The global batch
is positions ``[s B, (s + 1) B)`` of an endless stream of per-epoch permutations of the
training windows (epoch ``e`` permuted by a generator seeded with ``(seed, e)``). The loss's
noise and times are drawn for the whole global batch from a generator seeded with
``(seed, s)``; DDP rank ``r`` of ``W`` takes rows ``[r B / W, (r + 1) B / W)`` of both. The
global torch RNG (image random crops) is re-seeded with ``(seed, s, r)`` before each step.
Hence a resumed run repeats the uninterrupted one bit for bit on the CPU, and ``W``-process
DDP computes one process's gradient on the same global batch (up to float summation order).
The shortcut loss draws its bootstrap rows itself, from a ``(seed, s, r)`` generator: exact
resume, but DDP is not rank-invariant for it. Checkpoints still save and restore the torch,
numpy and python RNG states and the data position.

Validation loss (the paper's): the MSE in normalised action space between chunks sampled by
the EMA policy and the demonstrated chunks of ``val_windows`` held-out windows
(``mask/<val_split>``), the same noise for every sampler and every evaluation, for the
objective's samplers in ``VAL_SAMPLERS``.
"""

from __future__ import annotations

import argparse
import copy
import csv
import functools
import hashlib
import json
import math
import os
import random
import shutil
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import safetensors.torch
import torch
import torch.distributed as dist
from torch.nn.parallel import DistributedDataParallel
from tqdm import tqdm

from paper_repro import config as cfgs
from paper_repro import losses, provenance, samplers
from paper_repro.config import TrainConfig
from paper_repro.data import SequenceDataset, is_image_key, read_episodes
from paper_repro.policy import Policy, atomic_write

# (sampler, steps) whose validation loss is logged, per objective
VAL_SAMPLERS: dict[str, tuple[tuple[str, int], ...]] = {
    "meanflow": (("meanflow", 1), ("meanflow", 2), ("meanflow", 4), ("hybridflow", 2)),
    "flow_matching": (("euler", 1), ("euler", 4), ("euler", 16)),
    "ddpm": (("ddim", 4), ("ddim", 16)),
    "shortcut": (("shortcut", 1), ("shortcut", 4)),
}
CHECKPOINT_FORMAT = "paper_repro.train.checkpoint/1"
RUN_FORMAT = "paper_repro.train.run/1"
METRICS_FILE, RUN_FILE, POLICY_DIR, CKPT_DIR = "metrics.csv", "run.json", "policy", "checkpoints"
_DATA, _LOSS, _AUG, _VAL = 1, 2, 3, 4  # seed streams


# --------------------------------------------------------------------------- randomness


def derive_seed(*keys: int) -> int:
    """A 63-bit seed from integer keys (``numpy.random.SeedSequence`` hashing)."""
    return int(np.random.SeedSequence(list(keys)).generate_state(1, np.uint64)[0] >> 1)


def _generator(*keys: int) -> torch.Generator:
    return torch.Generator().manual_seed(derive_seed(*keys))


@functools.lru_cache(maxsize=4)
def _epoch_permutation(n: int, seed: int, epoch: int) -> torch.Tensor:
    return torch.randperm(n, generator=_generator(seed, _DATA, epoch))


def global_batch_indices(n: int, batch_size: int, seed: int, step: int) -> torch.Tensor:
    """``(batch_size,)`` window indices of step ``step``: positions ``[step B, (step+1) B)`` of
    the stream ``perm(epoch 0), perm(epoch 1), ...`` over ``n`` windows."""
    parts, pos, end = [], step * batch_size, (step + 1) * batch_size
    while pos < end:
        epoch, offset = divmod(pos, n)
        take = min(n - offset, end - pos)
        parts.append(_epoch_permutation(n, seed, epoch)[offset:offset + take])
        pos += take
    return torch.cat(parts)


def loss_draws(objective: str, n: int, shape: tuple[int, ...], seed: int,
               step: int) -> dict[str, torch.Tensor]:
    """The random inputs of ``losses.OBJECTIVES[objective]`` for a global batch of ``n``:
    ``noise (n, *shape)`` and the times (``r, t`` MeanFlow, ``t`` flow matching, ``k`` DDPM)."""
    g = _generator(seed, _LOSS, step)
    noise = torch.randn((n, *shape), generator=g)
    if objective == "meanflow":
        r, t = losses.sample_meanflow_times(n, generator=g)
        return {"r": r, "t": t, "noise": noise}
    if objective == "flow_matching":
        return {"t": torch.rand(n, generator=g), "noise": noise}
    if objective == "ddpm":
        return {"k": torch.randint(0, samplers.DDPM_TRAIN_STEPS, (n,), generator=g),
                "noise": noise}
    return {"noise": noise}


# --------------------------------------------------------------------------- schedules


def learning_rate(cfg: TrainConfig, step: int) -> float:
    """LR of optimiser step ``step`` (0-based): linear warmup over ``cfg.warmup`` steps, then
    half a cosine to 0 at ``cfg.steps`` (diffusers' ``get_cosine_schedule_with_warmup``)."""
    if step < cfg.warmup:
        return cfg.lr * step / cfg.warmup
    progress = (step - cfg.warmup) / max(1, cfg.steps - cfg.warmup)
    return cfg.lr * 0.5 * (1.0 + math.cos(math.pi * progress))


def ema_decay(cfg: TrainConfig, step: int) -> float:
    """EMA decay of update ``step`` (0-based), Diffusion Policy's ``EMAModel.get_decay``:
    ``0`` for the first two updates, then ``min(max_decay, 1 - step ** -power)``."""
    if step <= 1:
        return 0.0
    return min(cfg.ema_max_decay, 1.0 - step ** -cfg.ema_power)


@torch.no_grad()
def update_ema(ema: torch.nn.Module, model: torch.nn.Module, decay: float) -> None:
    """``ema <- decay * ema + (1 - decay) * model`` for every parameter (buffers are fixed)."""
    for e, p in zip(ema.parameters(), model.parameters(), strict=True):
        e.mul_(decay).add_(p.detach(), alpha=1.0 - decay)


# --------------------------------------------------------------------------- data


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def load_splits(cfg: TrainConfig) -> tuple[list[dict], list[dict], list[str]]:
    """Training and held-out episodes of ``cfg.dataset`` and the observation keys.

    Raises:
        FileNotFoundError: no such file; ValueError: not a readable robomimic file, a split
        without demos, NaN/inf in the data, demos recorded on another task than
        ``cfg.task``; KeyError: unknown obs key or split.
    """
    try:
        train_eps = read_episodes(cfg.dataset, cfg.obs_keys or None, split=cfg.train_split)
        keys = list(train_eps[0]["obs"])
        valid_eps = read_episodes(cfg.dataset, keys, split=cfg.val_split)
    except (FileNotFoundError, KeyError, ValueError):
        raise
    except OSError as err:  # h5py: truncated or corrupted file
        raise ValueError(f"cannot read dataset {cfg.dataset}: {err}") from None
    with h5py.File(cfg.dataset, "r") as f:
        env_args = json.loads(f["data"].attrs.get("env_args", "{}"))
    if env_args.get("env_name", cfg.task) != cfg.task:
        raise ValueError(f"{cfg.dataset} holds {env_args['env_name']!r} demos but the config's "
                         f"task is {cfg.task!r} (pass --task {env_args['env_name']})")
    for ep in (*train_eps, *valid_eps):
        arrays = {"actions": ep["actions"]} | {
            f"obs/{k}": v for k, v in ep["obs"].items() if not is_image_key(k)}
        for name, value in arrays.items():
            if not np.isfinite(value).all():
                raise ValueError(f"{cfg.dataset}:{ep['name']}/{name} contains NaN or inf")
    return train_eps, valid_eps, keys


def gather_windows(ds: SequenceDataset, indices) -> dict:
    """The collated batch ``{"obs": {key: (B, To, ...)}, "action": (B, H, Da)}`` of windows
    ``indices``: ``default_collate([ds[i] for i in indices])`` in one vectorised gather."""
    begin, length, start = ds.windows[np.asarray(indices)].T
    offsets = np.clip(start[:, None] + np.arange(ds.horizon), 0, length[:, None] - 1)
    steps = begin[:, None] + offsets  # (B, H) rows of the flat buffers
    return {"obs": {k: torch.from_numpy(v[steps[:, :ds.n_obs_steps]]) for k, v in ds.obs.items()},
            "action": torch.from_numpy(ds.actions[steps])}


def validation_batch(episodes: list[dict], keys: list[str], cfg: TrainConfig) -> dict:
    """``val_windows`` evenly spaced windows of the held-out episodes, collated."""
    ds = SequenceDataset(episodes, keys, cfg.n_obs_steps, cfg.horizon, cfg.n_action_steps)
    idx = np.unique(np.linspace(0, len(ds) - 1, min(cfg.val_windows, len(ds))).round())
    return gather_windows(ds, idx.astype(np.int64))


@torch.no_grad()
def validation_losses(policy: Policy, batch: dict, seed: int,
                      per_window: bool = False) -> dict[str, float] | dict[str, torch.Tensor]:
    """``{"val_<sampler>_<steps>": MSE}`` of sampled vs demonstrated chunks, normalised.

    ``per_window``: each value is instead the (B,) tensor of per-window MSEs (mean over the
    horizon and action dimensions), whose mean is the MSE: the samples behind an interval."""
    target = policy.normalizer.normalize("action", batch["action"])
    out = {}
    for name, steps in VAL_SAMPLERS[policy.objective]:
        pred = policy.predict_action_chunk(batch["obs"], sampler=name, steps=steps,
                                           generator=_generator(seed, _VAL))
        err = (policy.normalizer.normalize("action", pred) - target).pow(2).mean(dim=(1, 2))
        out[f"val_{name}_{steps}"] = err if per_window else err.mean().item()
    return out


# --------------------------------------------------------------------------- files


def _json_bytes(obj) -> bytes:
    return (json.dumps(obj, indent=1) + "\n").encode()


class MetricsLog:
    """Append-only CSV, flushed after each row. Resuming at ``step`` first drops the rows
    logged after ``step`` (they will be logged again)."""

    def __init__(self, path: Path, columns: list[str], resume_step: int | None):
        self.path, self.columns = path, columns
        rows = []
        if resume_step is not None and path.exists():
            with open(path, newline="") as f:
                rows = [r for r in csv.DictReader(f) if int(r["step"]) <= resume_step]
        lines = [",".join(columns)] + [",".join(r.get(c, "") for c in columns) for r in rows]
        atomic_write(path, ("\n".join(lines) + "\n").encode())
        self.file = open(path, "a", newline="")
        self.writer = csv.DictWriter(self.file, columns)

    def write(self, row: dict) -> None:
        self.writer.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v)
                              for k, v in row.items()})
        self.file.flush()

    def close(self) -> None:
        self.file.close()


def _rng_state() -> dict:
    np_state = np.random.get_state()
    py_state = random.getstate()
    return {"numpy": [np_state[0], np_state[1].tolist(), *np_state[2:]],
            "python": [py_state[0], list(py_state[1]), py_state[2]]}


def _set_rng_state(state: dict, torch_state: torch.Tensor) -> None:
    torch.set_rng_state(torch_state)
    name, keys, *rest = state["numpy"]
    np.random.set_state((name, np.asarray(keys, dtype=np.uint32), *rest))
    version, internal, gauss = state["python"]
    random.setstate((version, tuple(internal), gauss))


def save_checkpoint(directory: Path, step: int, policy, ema, optimizer, meta: dict) -> None:
    """Write ``<step>.safetensors`` (model, EMA, optimiser tensors, torch RNG) then
    ``<step>.json`` (the rest, with the tensors' sha256), each atomically; then delete older
    checkpoints. Never pickles: optimiser state tensors are flattened to
    ``optim.<param>.<name>``, its scalars and param groups go to the JSON."""
    directory.mkdir(parents=True, exist_ok=True)
    tensors = {f"model.{k}": v for k, v in policy.state_dict().items()}
    tensors |= {f"ema.{k}": v for k, v in ema.state_dict().items()}
    opt = optimizer.state_dict()
    scalars: dict[str, dict] = {}
    for pid, state in opt["state"].items():
        for name, value in state.items():
            if torch.is_tensor(value):
                tensors[f"optim.{pid}.{name}"] = value
            else:
                scalars.setdefault(str(pid), {})[name] = value
    tensors["rng.torch"] = torch.get_rng_state()
    blob = safetensors.torch.save({k: v.detach().to("cpu", copy=True) for k, v in tensors.items()})
    record = meta | {
        "format": CHECKPOINT_FORMAT, "step": step,
        "tensors_sha256": hashlib.sha256(blob).hexdigest(),
        "optimizer": {"param_groups": opt["param_groups"], "scalars": scalars},
        "rng": _rng_state(),
    }
    stem = f"{step:09d}"
    atomic_write(directory / f"{stem}.safetensors", blob)
    atomic_write(directory / f"{stem}.json", _json_bytes(record))
    for old in directory.glob("*.json"):
        if old.stem != stem:
            old.unlink()
            old.with_suffix(".safetensors").unlink(missing_ok=True)


def load_checkpoint(directory: Path) -> tuple[dict, dict[str, torch.Tensor]] | None:
    """The newest complete checkpoint ``(record, tensors)`` in ``directory``, or ``None``."""
    for path in sorted(directory.glob("*.json"), reverse=True):
        try:
            record = json.loads(path.read_text())
            blob = path.with_suffix(".safetensors").read_bytes()
        except (OSError, json.JSONDecodeError):
            print(f"warning: skipping unreadable checkpoint {path}", file=sys.stderr)
            continue
        if hashlib.sha256(blob).hexdigest() != record.get("tensors_sha256"):
            print(f"warning: skipping checkpoint {path}: its tensors do not match",
                  file=sys.stderr)
            continue
        return record, safetensors.torch.load(blob)
    return None


def restore_checkpoint(record: dict, tensors: dict, policy, ema, optimizer) -> None:
    """Load what ``save_checkpoint`` wrote into the modules, the optimiser and the RNGs."""
    def part(prefix):
        return {k[len(prefix):]: v for k, v in tensors.items() if k.startswith(prefix)}

    policy.load_state_dict(part("model."))
    ema.load_state_dict(part("ema."))
    state: dict[int, dict] = {}
    for key, value in part("optim.").items():
        pid, name = key.split(".", 1)
        state.setdefault(int(pid), {})[name] = value
    for pid, values in record["optimizer"]["scalars"].items():
        state.setdefault(int(pid), {}).update(values)
    optimizer.load_state_dict({"state": state,
                               "param_groups": record["optimizer"]["param_groups"]})
    _set_rng_state(record["rng"], tensors["rng.torch"])


def finished_run(out_dir: Path, key: dict) -> dict | None:
    """``run.json`` of a finished run in ``out_dir`` with the same ``key`` (config and
    dataset hash), ``None`` if there is none; ``ValueError`` if it holds a different run."""
    path = out_dir / RUN_FILE
    if not path.exists():
        return None
    run = json.loads(path.read_text())
    if {k: run.get(k) for k in key} != key:
        raise ValueError(f"{out_dir} holds a finished run with a different config or dataset; "
                         "use another --out or remove it")
    if not (out_dir / POLICY_DIR / "config.json").exists():
        raise ValueError(f"{out_dir}/{RUN_FILE} exists but {POLICY_DIR}/ is missing")
    return run


# --------------------------------------------------------------------------- training


def _distributed() -> tuple[int, int]:
    """``(rank, world_size)``; joins the gloo process group when run under ``torchrun``."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world > 1 and not dist.is_initialized():
        dist.init_process_group("gloo")
    return (dist.get_rank(), world) if world > 1 else (0, 1)


def _all_mean(values: list[float], world: int) -> list[float]:
    """Mean over ranks of each rank's values (identity for one process)."""
    if world == 1:
        return values
    t = torch.tensor(values, dtype=torch.float64)
    dist.all_reduce(t)
    return (t / world).tolist()


def build_policy(cfg: TrainConfig, episodes: list[dict], keys: list[str]) -> Policy:
    """The untrained policy of ``cfg`` (initialised from ``cfg.seed``)."""
    torch.manual_seed(cfg.seed)
    encoder_kwargs = {"hidden_dims": cfg.encoder_hidden} if cfg.encoder_hidden else None
    return Policy.from_dataset(
        episodes, keys, cfg.objective, horizon=cfg.horizon, n_obs_steps=cfg.n_obs_steps,
        n_action_steps=cfg.n_action_steps, encoder_kwargs=encoder_kwargs,
        make_net=cfg.net.build)


def train(cfg: TrainConfig, out_dir: str | os.PathLike, quiet: bool = False) -> dict:
    """Train (or resume, or return the cached run) into ``out_dir``; see the module docstring.

    Returns the ``run.json`` record: ``config``, ``dataset_sha256``, ``obs_keys``, ``final``
    (last train loss and validation losses), ``train_time_s``, ``provenance``, ...
    """
    out = Path(out_dir)
    rank, world = _distributed()
    if cfg.batch_size % world:
        raise ValueError(f"batch_size={cfg.batch_size} must be divisible by the "
                         f"{world} DDP processes")
    if not Path(cfg.dataset).is_file():
        raise FileNotFoundError(f"dataset not found: {cfg.dataset}")
    key = {"config": cfgs.to_dict(cfg), "dataset_sha256": _sha256(Path(cfg.dataset))}
    run = finished_run(out, key)
    if run is not None:
        return run
    train_eps, valid_eps, keys = load_splits(cfg)

    policy = build_policy(cfg, train_eps, keys)
    data = SequenceDataset(train_eps, keys, cfg.n_obs_steps, cfg.horizon, cfg.n_action_steps)
    val_batch = validation_batch(valid_eps, keys, cfg)
    ema = copy.deepcopy(policy).requires_grad_(False)
    optimizer = torch.optim.AdamW(policy.parameters(), lr=cfg.lr, betas=cfg.betas,
                                  weight_decay=cfg.weight_decay)
    ckpt = load_checkpoint(out / CKPT_DIR)
    start, elapsed = 0, 0.0
    if ckpt is not None:
        record, tensors = ckpt
        if {k: record.get(k) for k in key} != key:
            raise ValueError(f"{out} holds a checkpoint of a different config or dataset; "
                             "use another --out or remove it")
        restore_checkpoint(record, tensors, policy, ema, optimizer)
        start, elapsed = record["step"], record["elapsed_s"]

    net, encoder = policy.net, policy.encoder
    if world > 1:
        net = DistributedDataParallel(policy.net)
        if any(p.requires_grad for p in policy.encoder.parameters()):
            encoder = DistributedDataParallel(policy.encoder)
    val_columns = [f"val_{s}_{k}" for s, k in VAL_SAMPLERS[cfg.objective]]
    log = None
    if rank == 0:
        out.mkdir(parents=True, exist_ok=True)
        for stale in out.glob(".*.tmp-*"):  # left by a process killed mid-write
            stale.unlink()
        log = MetricsLog(out / METRICS_FILE, ["step", "train_loss", "train_mse", "lr",
                                              "grad_norm", "step_time_s", *val_columns],
                         start if ckpt is not None else None)
        if start == 0:
            log.write({"step": 0} | validation_losses(ema, val_batch, cfg.seed))

    shard = slice(rank * cfg.batch_size // world, (rank + 1) * cfg.batch_size // world)
    shape = (cfg.horizon, policy.action_dim)
    bar = tqdm(total=cfg.steps, initial=start, desc=f"train {cfg.objective}", unit="step",
               disable=quiet or rank > 0 or not sys.stderr.isatty())
    window = [0.0, 0.0, 0.0, 0.0, 0]  # sums of loss, mse, grad norm, seconds; steps
    final = {}
    policy.train()
    for step in range(start, cfg.steps):
        t0 = time.perf_counter()
        idx = global_batch_indices(len(data), cfg.batch_size, cfg.seed, step)[shard]
        batch = gather_windows(data, idx.numpy())
        draws = {k: v[shard] for k, v in
                 loss_draws(cfg.objective, cfg.batch_size, shape, cfg.seed, step).items()}
        if cfg.objective == "shortcut":
            draws["generator"] = _generator(cfg.seed, _LOSS, step, rank)
        torch.manual_seed(derive_seed(cfg.seed, _AUG, step, rank))
        loss, metrics = policy.compute_loss(batch, net=net, encoder=encoder, **draws)
        if not torch.isfinite(loss):
            raise FloatingPointError(f"step {step}: the training loss is {loss.item()}")
        lr = learning_rate(cfg, step)
        for group in optimizer.param_groups:
            group["lr"] = lr
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        grad_norm = torch.nn.utils.clip_grad_norm_(policy.parameters(), cfg.grad_clip)
        optimizer.step()
        update_ema(ema, policy, ema_decay(cfg, step))
        dt = time.perf_counter() - t0
        window = [window[0] + loss.item(), window[1] + metrics["mse"],
                  window[2] + grad_norm.item(), window[3] + dt, window[4] + 1]
        done = step + 1
        bar.update(1)
        if done % cfg.log_every == 0 or done == cfg.steps:
            n = window[4]
            mean_loss, mean_mse, mean_norm = _all_mean([w / n for w in window[:3]], world)
            row = {"step": done, "train_loss": mean_loss, "train_mse": mean_mse, "lr": lr,
                   "grad_norm": mean_norm, "step_time_s": window[3] / n}
            if rank == 0 and (done % cfg.val_every == 0 or done == cfg.steps):
                row |= validation_losses(ema, val_batch, cfg.seed)
            if rank == 0:
                log.write(row)
            bar.set_postfix(loss=f"{mean_loss:.4g}", refresh=False)
            window, final = [0.0, 0.0, 0.0, 0.0, 0], row
        if done % cfg.ckpt_every == 0 and done < cfg.steps and rank == 0:
            save_checkpoint(out / CKPT_DIR, done, policy, ema, optimizer,
                            key | {"elapsed_s": elapsed + time.perf_counter() - t0,
                                   "data_position": done * cfg.batch_size})
        elapsed += time.perf_counter() - t0
    bar.close()

    run = key | {"format": RUN_FORMAT, "task": cfg.task, "objective": cfg.objective,
                 "obs_keys": keys, "world_size": world, "final": final,
                 "train_time_s": round(elapsed, 3),
                 "steps_per_s": round(cfg.steps / elapsed, 3) if elapsed else None,
                 "provenance": provenance.collect(wall_time_s=elapsed)}
    if rank == 0:
        log.close()
        ema.save(out / POLICY_DIR)
        atomic_write(out / RUN_FILE, _json_bytes(run))
        shutil.rmtree(out / CKPT_DIR, ignore_errors=True)
    if world > 1:
        dist.barrier()
    return run


# --------------------------------------------------------------------------- command line


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Register ``paper-repro train``."""
    p = subparsers.add_parser("train", help="train a policy (resumable; torchrun for DDP)",
                              description=__doc__.splitlines()[0])
    p.add_argument("--out", required=True, help="run directory (resumed / cached if it exists)")
    p.add_argument("--preset", default="full", choices=sorted(cfgs.TRAIN),
                   help="TrainConfig preset (default full)")
    p.add_argument("--dataset", help="robomimic HDF5 from 'paper-repro demos'")
    p.add_argument("--task", help="task the demos come from (recorded for evaluation)")
    p.add_argument("--objective", help=f"one of {', '.join(losses.OBJECTIVES)}")
    p.add_argument("--seed", type=int)
    p.add_argument("--steps", type=int, help="optimiser steps")
    p.add_argument("--batch-size", type=int, help="global batch size")
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                   help="override any TrainConfig field, e.g. --set net.width=128 (repeatable)")
    p.add_argument("--threads", type=int, help="torch intra-op threads (default: torch's)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=main)
    return p


def main(args: argparse.Namespace) -> int:
    """Run ``paper-repro train``."""
    if args.threads is not None:
        if args.threads < 1:
            raise ValueError(f"--threads must be >= 1, got {args.threads}")
        torch.set_num_threads(args.threads)
    flags = {"dataset": args.dataset, "task": args.task, "objective": args.objective,
             "seed": args.seed, "steps": args.steps, "batch_size": args.batch_size}
    assignments = [f"{k}={json.dumps(v)}" for k, v in flags.items() if v is not None]
    cfg = cfgs.override(cfgs.TRAIN[args.preset], assignments + args.set)
    run = train(cfg, args.out, quiet=args.quiet)
    if int(os.environ.get("RANK", "0")) == 0:
        vals = ", ".join(f"{k} {v:.3g}" for k, v in run["final"].items()
                         if k.startswith("val_"))
        print(f"{args.out}: {cfg.objective} on {cfg.task}, {cfg.steps} steps in "
              f"{run['train_time_s']:.0f} s; {vals}")
    return 0


if __name__ == "__main__":
    from paper_repro import cli

    sys.exit(cli.main(["train", *sys.argv[1:]]))
