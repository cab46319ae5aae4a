"""Run directories and checkpoints: the files a training run leaves, kept apart from the loop.

A saved policy (``Policy.save``) is ``model.safetensors`` (every tensor, the normaliser
included) and ``config.json`` (what rebuilds the modules, with the sha256 of the weights).

A run directory holds::

    metrics.csv    ``MetricsLog``: one row every ``log_every`` steps (append-only, flushed)
    checkpoints/   ``<step>.safetensors`` + ``<step>.json`` while running; removed at the end
    policy/        ``Policy.save`` of the EMA weights (the artefact evaluation loads)
    run.json       the finished run's record, written last: it marks the run as done

Checkpoints never pickle: model, EMA, optimiser state tensors and the torch RNG go to
safetensors (optimiser tensors flattened to ``optim.<param>.<name>``); the optimiser's scalars
and param groups, the numpy / python RNG states and the caller's metadata go to the JSON,
with the sha256 of the tensors file so a torn pair is detected and skipped.

Config fields renamed since a run was written (``LEGACY_TRAIN_FIELDS``) are migrated when a
record is read, so runs cached under the old names are still found.
"""

from __future__ import annotations

import csv
import hashlib
import json
import os
import random
import sys
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import safetensors.torch
import torch
from safetensors import SafetensorError

from paper_repro.core.io import atomic_write, read_json

CHECKPOINT_FORMAT = "paper_repro.train.checkpoint/1"
POLICY_FORMAT = "paper_repro.policy/1"  # Policy.save: WEIGHTS_FILE + CONFIG_FILE
WEIGHTS_FILE, CONFIG_FILE = "model.safetensors", "config.json"
RUN_FORMAT = "paper_repro.train.run/1"
METRICS_FILE, RUN_FILE, POLICY_DIR, CKPT_DIR = "metrics.csv", "run.json", "policy", "checkpoints"
LEGACY_TRAIN_FIELDS = {"steps": "train_steps", "horizon": "chunk_horizon"}  # old -> new


def json_bytes(obj) -> bytes:
    return (json.dumps(obj, indent=1) + "\n").encode()


def migrate_train_config(config: dict) -> dict:
    """A ``TrainConfig`` dict with legacy field names (``LEGACY_TRAIN_FIELDS``) renamed."""
    return {LEGACY_TRAIN_FIELDS.get(k, k): v for k, v in config.items()}


def migrate_key(record: dict) -> dict:
    """``record`` with its ``config`` migrated (run.json and checkpoint records)."""
    if isinstance(record.get("config"), dict):
        return record | {"config": migrate_train_config(record["config"])}
    return record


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
    atomic_write(directory / f"{stem}.json", json_bytes(record))
    for old in directory.glob("*.json"):
        if old.stem != stem:
            old.unlink()
            old.with_suffix(".safetensors").unlink(missing_ok=True)


def load_checkpoint(directory: Path) -> tuple[dict, dict[str, torch.Tensor]] | None:
    """The newest complete checkpoint ``(record, tensors)`` in ``directory``, or ``None``."""
    for path in sorted(directory.glob("*.json"), reverse=True):
        try:
            record = migrate_key(json.loads(path.read_text()))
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
    run = migrate_key(read_json(path))  # a corrupt file: ValueError naming it
    if {k: run.get(k) for k in key} != key:
        raise ValueError(f"{out_dir} holds a finished run with a different config or dataset; "
                         "use another --out or remove it")
    if not (out_dir / POLICY_DIR / "config.json").exists():
        raise ValueError(f"{out_dir}/{RUN_FILE} exists but {POLICY_DIR}/ is missing")
    return run


# --------------------------------------------------------------------------- saved policies


def find_policy_dir(path: str | os.PathLike) -> Path:
    """The ``Policy.save`` directory of a training run directory, or ``path`` itself."""
    path = Path(path)
    if not path.is_dir():
        raise FileNotFoundError(f"policy not found: {path}")
    return path / "policy" if (path / "run.json").is_file() else path


def write_policy_files(directory, state_dict: dict, config: dict) -> Path:
    """``WEIGHTS_FILE`` (``state_dict`` as safetensors) then ``CONFIG_FILE`` (``config`` plus
    the weights' sha256) in ``directory``, each atomically; returns the directory."""
    directory = Path(directory)
    tensors = {k: v.detach().to("cpu", copy=True) for k, v in state_dict.items()}
    blob = safetensors.torch.save(tensors, metadata={"format": POLICY_FORMAT})
    config = config | {"weights_sha256": hashlib.sha256(blob).hexdigest()}
    atomic_write(directory / WEIGHTS_FILE, blob)
    atomic_write(directory / CONFIG_FILE, (json.dumps(config, indent=2) + "\n").encode())
    return directory


def read_policy_files(directory) -> tuple[dict, dict[str, torch.Tensor], Path]:
    """``(config, tensors, config path)`` of a saved policy, checked: both files present,
    the config a ``POLICY_FORMAT`` one with every field, the weights' sha256 the recorded
    one, the weights a readable safetensors file (``FileNotFoundError`` / ``ValueError``)."""
    directory = Path(directory)
    config_path, weights_path = directory / CONFIG_FILE, directory / WEIGHTS_FILE
    for path in (config_path, weights_path):
        if not path.is_file():
            raise FileNotFoundError(f"checkpoint file not found: {path}")
    config = _read_policy_config(config_path)
    blob = weights_path.read_bytes()
    if hashlib.sha256(blob).hexdigest() != config["weights_sha256"]:
        raise ValueError(f"{weights_path} does not match {config_path} (sha256 differs): "
                         "corrupted, or the two files come from different saves")
    try:
        tensors = safetensors.torch.load(blob)
    except SafetensorError as err:
        raise ValueError(f"{weights_path} is not a readable safetensors file: {err}") from None
    return config, tensors, config_path


def _read_policy_config(path: Path) -> dict:
    """A checked ``config.json``; files written before the renames (``horizon``,
    ``sampler``) are read in today's names."""
    try:
        config = json.loads(path.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise ValueError(f"{path} is not valid JSON: {err}") from None
    if not isinstance(config, dict) or config.get("format") != POLICY_FORMAT:
        raise ValueError(f"{path} is not a {POLICY_FORMAT} checkpoint config")
    renames = {"horizon": "chunk_horizon", "sampler": "sampling"}
    config = {renames.get(k, k): v for k, v in config.items()}
    required = ("objective", "action_dim", "chunk_horizon", "n_obs_steps", "n_action_steps",
                "encoder", "net", "sampling", "weights_sha256")
    missing = [k for k in required if k not in config]
    if missing:
        raise ValueError(f"{path} lacks fields {missing}")
    return config


def check_tensors(expected: Mapping, found: Mapping, path: Path) -> None:
    missing = sorted(set(expected) - set(found))
    unexpected = sorted(set(found) - set(expected))
    wrong = [
        f"{k}: {tuple(found[k].shape)} vs {tuple(v.shape)}"
        for k, v in expected.items()
        if k in found and found[k].shape != v.shape
    ]
    problems = [
        f"missing {missing[:5]}" if missing else "",
        f"unexpected {unexpected[:5]}" if unexpected else "",
        f"shape mismatch (file vs config) {wrong[:5]}" if wrong else "",
    ]
    problems = [p for p in problems if p]
    if problems:
        raise ValueError(f"{path} does not fit its config: " + "; ".join(problems))
