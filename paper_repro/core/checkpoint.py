"""Run directories and checkpoints: the files a training run leaves, kept apart from the loop.

A saved policy (``Policy.save``) is ``model.safetensors`` (every tensor, the normaliser
included) and ``config.json`` (what rebuilds the modules, with the sha256 of the weights).

A run directory holds::

    metrics.csv    ``MetricsLog``: one row every ``log_every`` steps (append-only, flushed)
    checkpoints/   ``<step>.safetensors`` + ``<step>.json`` while running (the two newest);
                   removed at the end
    policy/        ``Policy.save`` of the EMA weights (the artefact evaluation loads)
    run.json       the finished run's record, written last: it marks the run as done

Checkpoints never pickle: model, EMA, optimiser state tensors and the torch RNG go to
safetensors (optimiser tensors flattened to ``optim.<param>.<name>``); the optimiser's scalars
and param groups, the numpy / python RNG states and the caller's metadata go to the JSON,
with the sha256 of the tensors file; the step and the data position are in both files (the
tensors' safetensors metadata is covered by that sha256), so a torn pair or an edited step is
detected and the previous checkpoint used (``load_checkpoint``).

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

CHECKPOINT_FORMAT = "paper_repro.train.checkpoint/2"  # /2: step and data position checked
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
    logged after ``step`` (they will be logged again) and a torn last line (a process killed
    mid-row), keeping the other lines' bytes as they are: the log then ends as the
    uninterrupted run's does, bit for bit. A damaged line before the last, or a header
    other than ``columns``, is a ``ValueError`` naming the file."""

    def __init__(self, path: Path, columns: list[str], resume_step: int | None):
        self.path, self.columns = path, columns
        header = ",".join(columns) + "\n"
        kept = [header]
        if resume_step is not None and path.exists():
            kept = self._kept_lines(path, header, resume_step)
        atomic_write(path, "".join(kept).encode())
        self.file = open(path, "a", newline="")
        self.writer = csv.DictWriter(self.file, columns)

    @staticmethod
    def _kept_lines(path: Path, header: str, resume_step: int) -> list[str]:
        """The header and the complete lines of rows up to ``resume_step``, as written."""
        with open(path, newline="") as f:  # the rows end in "\r\n" (csv's), the header in "\n"
            lines = f.read().splitlines(keepends=True)
        if not lines or lines[0] != header:
            raise ValueError(f"{path} does not start with the header {header.strip()!r}; "
                             "remove the run directory to start over")
        kept = lines[:1]
        for i, line in enumerate(lines[1:], start=2):
            fields = next(csv.reader([line]))
            if not line.endswith("\n") or len(fields) != header.count(",") + 1:
                if i == len(lines):  # torn by a kill mid-write: logged again below
                    print(f"warning: {path}: dropped its torn last line {line!r}",
                          file=sys.stderr)
                    break
                raise ValueError(f"{path}: line {i} is damaged ({line!r}); remove the run "
                                 "directory to start over")
            if int(fields[0]) <= resume_step:
                kept.append(line)
        return kept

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


CHECKPOINT_KEEP = 2  # the newest checkpoints kept: a damaged newest falls back to the other
CHECKPOINT_KEYS = ("format", "step", "data_position", "elapsed_s", "tensors_sha256",
                   "optimizer", "rng")


def save_checkpoint(directory: Path, step: int, policy, ema, optimizer, meta: dict) -> None:
    """Write ``<step>.safetensors`` (model, EMA, optimiser tensors, torch RNG; its metadata
    the step and the data position) then ``<step>.json`` (the rest: the step, the data
    position ``meta["data_position"]``, the tensors' sha256), each atomically; then delete
    all but the ``CHECKPOINT_KEEP`` newest. Never pickles: optimiser state tensors are
    flattened to ``optim.<param>.<name>``, its scalars and param groups go to the JSON."""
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
    position = meta.get("data_position")
    blob = safetensors.torch.save({k: v.detach().to("cpu", copy=True) for k, v in tensors.items()},
                                  metadata={"step": str(step), "data_position": str(position)})
    record = {"elapsed_s": None} | meta | {
        "format": CHECKPOINT_FORMAT, "step": step, "data_position": position,
        "tensors_sha256": hashlib.sha256(blob).hexdigest(),
        "optimizer": {"param_groups": opt["param_groups"], "scalars": scalars},
        "rng": _rng_state(),
    }
    stem = f"{step:09d}"
    atomic_write(directory / f"{stem}.safetensors", blob)
    atomic_write(directory / f"{stem}.json", json_bytes(record))
    for old in sorted(directory.glob("*.json"), reverse=True)[CHECKPOINT_KEEP:]:
        old.unlink()
        old.with_suffix(".safetensors").unlink(missing_ok=True)


def remove_stale_tmp(directory: Path) -> None:
    """Delete the temporary files (``io.tmp_name``) that killed processes left in
    ``directory`` and its ``checkpoints/`` (the caller holds the run's lock: no live writer)."""
    for folder in (directory, directory / CKPT_DIR):
        for stale in folder.glob(".*.tmp-*"):
            stale.unlink(missing_ok=True)


def _checkpoint_problem(path: Path, record, blob: bytes,
                        batch_size: int | None) -> str | None:
    """What is wrong with the checkpoint ``path`` (its JSON ``record``, its tensors ``blob``),
    ``None`` if nothing: every key there, the format, the step of the file name, the sha256 of
    the tensors, the step and data position their metadata records, and (``batch_size``
    given) ``data_position == step * batch_size``."""
    if not isinstance(record, dict):
        return "its JSON is not an object"
    missing = [k for k in CHECKPOINT_KEYS if k not in record]
    if missing:
        return f"it lacks the keys {missing}"
    if record["format"] != CHECKPOINT_FORMAT:
        return f"its format is {record['format']!r}, not {CHECKPOINT_FORMAT!r}"
    if record["step"] != int(path.stem):
        return f"its step {record['step']!r} is not the step {int(path.stem)} of its name"
    if hashlib.sha256(blob).hexdigest() != record["tensors_sha256"]:
        return "its tensors do not match their sha256"
    meta = _safetensors_metadata(blob)  # what save_checkpoint wrote: the sha256 matched
    if meta.get("step") != str(record["step"]) or (
            meta.get("data_position") != str(record["data_position"])):
        return (f"its step / data position {record['step']!r} / {record['data_position']!r} "
                f"are not those of its tensors ({meta.get('step')} / "
                f"{meta.get('data_position')})")
    if batch_size is not None and record["data_position"] != record["step"] * batch_size:
        return (f"its data position {record['data_position']!r} is not step x batch size = "
                f"{record['step'] * batch_size}")
    return None


def _safetensors_metadata(blob: bytes) -> dict:
    """The ``__metadata__`` of a safetensors blob (8-byte header length, JSON header)."""
    n = int.from_bytes(blob[:8], "little")
    try:
        return json.loads(blob[8:8 + n]).get("__metadata__") or {}
    except (json.JSONDecodeError, UnicodeDecodeError, AttributeError) as err:
        raise ValueError(f"bad header: {err}") from None


def load_checkpoint(directory: Path, batch_size: int | None = None
                    ) -> tuple[dict, dict[str, torch.Tensor]] | None:
    """The newest sound checkpoint ``(record, tensors)`` in ``directory``, or ``None``.

    A damaged or incomplete one (``_checkpoint_problem``: an edited step, a missing key, torn
    tensors) is skipped with a warning that names it and the one used instead (the previous:
    ``CHECKPOINT_KEEP``), or says that the run starts over when none is sound."""
    skipped = []
    for path in sorted(directory.glob("*.json"), reverse=True):
        try:
            record = json.loads(path.read_text())
            blob = path.with_suffix(".safetensors").read_bytes()
            problem = _checkpoint_problem(path, record, blob, batch_size)
        except (OSError, UnicodeDecodeError, json.JSONDecodeError, ValueError) as err:
            problem = f"it does not read ({err})"
        if problem is not None:
            print(f"warning: skipping checkpoint {path}: {problem}", file=sys.stderr)
            skipped.append(path)
            continue
        if skipped:
            print(f"warning: resuming from the previous checkpoint {path} instead",
                  file=sys.stderr)
        return migrate_key(record), safetensors.torch.load(blob)
    if skipped:
        print(f"warning: no sound checkpoint in {directory}: the run starts over from step 0",
              file=sys.stderr)
    return None


def restore_checkpoint(record: dict, tensors: dict, policy, ema, optimizer) -> None:
    """Load what ``save_checkpoint`` wrote into the modules, the optimiser and the RNGs
    (``ValueError`` naming the missing parts of an incomplete record or tensors file)."""
    missing = [k for k in ("optimizer", "rng") if k not in record]
    missing += [] if "rng.torch" in tensors else ["rng.torch"]
    if missing:
        raise ValueError(f"checkpoint of step {record.get('step')} is incomplete: it lacks "
                         f"{missing}")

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


def model_sha256(config: dict) -> str:
    """The hash of a saved policy's meaning: the sha256 of its ``config.json`` fields but
    ``model_sha256`` (canonical JSON), so of its weights (``weights_sha256``, the hash the
    evaluation CSVs' ``policy_sha256`` column names) and of everything that says how to read
    them (objective, network, encoder, chunking, sampler)."""
    fields = {k: v for k, v in config.items() if k != "model_sha256"}
    return hashlib.sha256(json.dumps(fields, sort_keys=True).encode()).hexdigest()


def find_policy_dir(path: str | os.PathLike) -> Path:
    """The ``Policy.save`` directory of a training run directory, or ``path`` itself."""
    path = Path(path)
    if not path.is_dir():
        raise FileNotFoundError(f"policy not found: {path}")
    return path / "policy" if (path / "run.json").is_file() else path


def write_policy_files(directory, state_dict: dict, config: dict) -> Path:
    """``WEIGHTS_FILE`` (``state_dict`` as safetensors) then ``CONFIG_FILE`` (``config`` plus
    the weights' sha256 and the ``model_sha256`` of both) in ``directory``, each atomically;
    returns the directory."""
    directory = Path(directory)
    tensors = {k: v.detach().to("cpu", copy=True) for k, v in state_dict.items()}
    blob = safetensors.torch.save(tensors, metadata={"format": POLICY_FORMAT})
    config = config | {"weights_sha256": hashlib.sha256(blob).hexdigest()}
    config["model_sha256"] = model_sha256(config)
    atomic_write(directory / WEIGHTS_FILE, blob)
    atomic_write(directory / CONFIG_FILE, (json.dumps(config, indent=2) + "\n").encode())
    return directory


def read_policy_files(directory) -> tuple[dict, dict[str, torch.Tensor], Path]:
    """``(config, tensors, config path)`` of a saved policy, checked: both files present,
    the config a ``POLICY_FORMAT`` one with every field and its ``model_sha256`` (files
    saved before it, release 1's, have none), the weights' sha256 the recorded one, the
    weights a readable safetensors file (``FileNotFoundError`` / ``ValueError``)."""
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
    if "model_sha256" in config and model_sha256(config) != config["model_sha256"]:
        raise ValueError(f"{path} was edited after it was saved: its fields do not match its "
                         "model_sha256 (the objective, network or sampler the weights were "
                         "trained with); restore it")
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
