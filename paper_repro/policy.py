"""A visuomotor policy: normalizer + observation encoder + generative action network.

Shapes: ``B`` batch (or environments), ``To = n_obs_steps``, ``H = horizon``, ``Da``
action dim. Observations are dicts ``{key: (B, To, *shape)}`` in raw units (images uint8
``(H_img, W_img, 3)``); actions come back in raw units.

- ``compute_loss(batch)``: normalise, ``cond = encoder(obs)``, then
  ``losses.OBJECTIVES[objective](net, x, cond)`` on the normalised chunk ``x: (B, H, Da)``.
- ``predict_action_chunk(obs)``: ``z1 ~ N(0, I)`` (from ``generator`` if given), then
  ``samplers.sample`` (the network is called exactly ``samplers.nfe`` times, twice for
  ``hybridflow``) and unnormalise.
- ``select_action(obs)``: receding horizon as Diffusion Policy. The policy keeps the last
  ``To`` observations (the first one repeated after ``reset()``), predicts a chunk when its
  action queue is empty and executes actions ``[To - 1, To - 1 + n_action_steps)`` of it:
  index ``To - 1`` is the current step because training windows start their actions at the
  first observed step (``data.SequenceDataset``).
- ``save(dir)`` / ``Policy.load(dir)``: ``model.safetensors`` (every tensor, normalizer
  included) + ``config.json`` (everything needed to rebuild the modules, plus the sha256 of
  the weights file). No pickle anywhere.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path

import numpy as np
import safetensors.torch
import torch
from safetensors import SafetensorError
from torch import nn

from paper_repro import __version__, losses, nets, samplers
from paper_repro.data import Normalizer
from paper_repro.encoders import default_encoder, make_encoder

DEFAULT_SAMPLER = {
    "meanflow": "hybridflow",
    "flow_matching": "euler",
    "ddpm": "ddim",
    "shortcut": "shortcut",
}
CHECKPOINT_FORMAT = "paper_repro.policy/1"
WEIGHTS_FILE = "model.safetensors"
CONFIG_FILE = "config.json"


def check_sampler(objective: str, sampler: str) -> str:
    """Return ``sampler`` if it fits a network trained with ``objective``, else raise."""
    valid = samplers.VALID_SAMPLERS[objective]
    if sampler not in valid:
        raise ValueError(
            f"sampler {sampler!r} does not fit objective {objective!r}; valid: {list(valid)}"
        )
    return sampler


class Policy(nn.Module):
    """Normalizer + encoder + network + objective name.

    Args:
        normalizer: fitted ``data.Normalizer`` with an ``"action"`` field and every obs key.
        encoder: ``encoders.LowDimEncoder`` / ``ImageEncoder`` (has ``obs_shapes``,
            ``n_obs_steps``, ``cond_dim``, ``config``).
        net: ``net(z, r, t, cond)`` with a JSON-able ``.config`` for ``nets.make_network``.
        objective: a key of ``losses.OBJECTIVES``.
        action_dim: ``Da``.
        horizon: ``H``, actions per predicted chunk.
        n_obs_steps: ``To``; must equal the encoder's.
        n_action_steps: actions executed per chunk by ``select_action``.
        sampler, steps, alpha, refine: sampling defaults (``sampler=None`` picks
            ``DEFAULT_SAMPLER[objective]``; ``steps=None`` the sampler's default).
    """

    def __init__(
        self,
        normalizer: Normalizer,
        encoder: nn.Module,
        net: nn.Module,
        objective: str,
        action_dim: int,
        horizon: int = 16,
        n_obs_steps: int = 2,
        n_action_steps: int = 8,
        sampler: str | None = None,
        steps: int | None = None,
        alpha: float = 0.15,
        refine: str = "reflow",
    ):
        super().__init__()
        if objective not in losses.OBJECTIVES:
            raise ValueError(f"unknown objective {objective!r}; known: {sorted(losses.OBJECTIVES)}")
        if encoder.n_obs_steps != n_obs_steps:
            raise ValueError(
                f"encoder expects {encoder.n_obs_steps} obs steps, policy n_obs_steps={n_obs_steps}"
            )
        if not 1 <= n_action_steps <= horizon - n_obs_steps + 1:
            raise ValueError(
                f"need 1 <= n_action_steps <= horizon - n_obs_steps + 1 = "
                f"{horizon - n_obs_steps + 1}, got {n_action_steps}"
            )
        missing = [k for k in ("action", *encoder.obs_shapes) if k not in normalizer.keys]
        if missing:
            raise ValueError(f"normalizer lacks fields {missing}; it has {normalizer.keys}")
        if normalizer.fields["action"].scale.shape != (action_dim,):
            raise ValueError(f"normalizer 'action' field does not have action_dim={action_dim}")
        self.normalizer, self.encoder, self.net = normalizer, encoder, net
        self.objective = objective
        self.action_dim, self.horizon = int(action_dim), int(horizon)
        self.n_obs_steps, self.n_action_steps = int(n_obs_steps), int(n_action_steps)
        self.obs_shapes: dict[str, tuple[int, ...]] = dict(encoder.obs_shapes)
        self.sampler = check_sampler(objective, sampler or DEFAULT_SAMPLER[objective])
        if steps is not None and (
            isinstance(steps, bool) or not isinstance(steps, int) or steps < 1
        ):
            raise ValueError(f"steps must be None or an integer >= 1, got {steps!r}")
        if not 0 < alpha < 1:
            raise ValueError(f"alpha must be in the open interval (0, 1), got {alpha!r}")
        if refine not in samplers.REFINE_MODES:
            raise ValueError(f"refine must be one of {samplers.REFINE_MODES}, got {refine!r}")
        self.steps, self.alpha, self.refine = steps, alpha, refine
        self.reset()

    # ------------------------------------------------------------------ construction

    @classmethod
    def from_dataset(
        cls,
        episodes: Sequence[dict],
        obs_keys: Sequence[str],
        objective: str,
        *,
        horizon: int = 16,
        n_obs_steps: int = 2,
        n_action_steps: int = 8,
        encoder_kwargs: Mapping | None = None,
        make_net: Callable[[int, int, int], nn.Module] = nets.default_network,
        **sampler_defaults,
    ) -> Policy:
        """Fit the normalizer on ``episodes`` (the training split) and build the modules.

        ``encoder_kwargs`` go to the encoder config (see ``encoders.default_encoder``);
        ``make_net(action_dim, horizon, cond_dim)`` builds the network;
        ``sampler_defaults`` are ``sampler``, ``steps``, ``alpha``, ``refine``.
        """
        obs_shapes = {k: tuple(episodes[0]["obs"][k].shape[1:]) for k in obs_keys}
        encoder = default_encoder(obs_shapes, n_obs_steps, **(encoder_kwargs or {}))
        action_dim = int(episodes[0]["actions"].shape[1])
        return cls(
            Normalizer.fit(episodes, obs_keys),
            encoder,
            make_net(action_dim, horizon, encoder.cond_dim),
            objective,
            action_dim,
            horizon,
            n_obs_steps,
            n_action_steps,
            **sampler_defaults,
        )

    @property
    def device(self) -> torch.device:
        return self.normalizer.fields["action"].scale.device

    @property
    def config(self) -> dict:
        """Everything ``load`` needs besides the tensors (JSON-able)."""
        return {
            "format": CHECKPOINT_FORMAT,
            "package_version": __version__,
            "objective": self.objective,
            "action_dim": self.action_dim,
            "horizon": self.horizon,
            "n_obs_steps": self.n_obs_steps,
            "n_action_steps": self.n_action_steps,
            "obs_keys": list(self.obs_shapes),
            "encoder": self.encoder.config,
            "net": self.net.config,
            "sampler": {
                "sampler": self.sampler,
                "steps": self.steps,
                "alpha": self.alpha,
                "refine": self.refine,
            },
        }

    # ------------------------------------------------------------------ validation

    def _check_obs(self, obs: Mapping, steps: int | None) -> tuple[dict[str, torch.Tensor], int]:
        """Check and move ``{key: (B, [steps,] *shape)}`` to the device; returns (obs, B)."""
        if not isinstance(obs, Mapping):
            raise TypeError(f"obs must be a dict of arrays, got {type(obs).__name__}")
        missing = [k for k in self.obs_shapes if k not in obs]
        if missing:
            raise ValueError(f"obs lacks keys {missing}; the policy needs {list(self.obs_shapes)}")
        out, batch = {}, None
        for key, shape in self.obs_shapes.items():
            value = _as_tensor(obs[key])
            lead = (-1,) if steps is None else (-1, steps)
            dims = ["B", *map(str, lead[1:]), *map(str, shape)]
            if value.ndim != len(lead) + len(shape) or any(
                want not in (-1, got)
                for want, got in zip((*lead, *shape), value.shape, strict=True)
            ):
                raise ValueError(
                    f"obs[{key!r}] must be ({', '.join(dims)}), got {tuple(value.shape)}"
                )
            if batch is not None and value.shape[0] != batch:
                raise ValueError(
                    f"obs[{key!r}] has batch {value.shape[0]}, other keys have {batch}"
                )
            batch = value.shape[0]
            if value.is_floating_point() and not torch.isfinite(value).all():
                raise ValueError(f"obs[{key!r}] contains NaN or inf")
            out[key] = value.to(self.device)
        if not batch:
            raise ValueError("obs has batch size 0")
        return out, batch

    # ------------------------------------------------------------------ training

    def compute_loss(
        self, batch: Mapping, net: nn.Module | None = None, encoder: nn.Module | None = None,
        **loss_kwargs,
    ) -> tuple[torch.Tensor, dict[str, float]]:
        """Args:
            batch: ``{"obs": {key: (B, To, ...)}, "action": (B, H, Da)}`` raw units.
            net, encoder: modules to call instead of ``self.net`` / ``self.encoder``, e.g.
                their ``DistributedDataParallel`` wrappers (the objective gets the wrapped
                network: MeanFlow's JVP runs on ``.module``, the primal through the wrapper).
            **loss_kwargs: passed to the objective (fixed draws ``t``, ``r``, ``k``,
                ``noise``, or a ``generator``).

        Returns: ``(scalar loss, metrics)`` of ``losses.OBJECTIVES[objective]``.
        """
        obs, b = self._check_obs(batch["obs"], self.n_obs_steps)
        action = torch.as_tensor(batch["action"]).to(self.device)
        if tuple(action.shape) != (b, self.horizon, self.action_dim):
            raise ValueError(
                f"batch['action'] must be (B={b}, {self.horizon}, {self.action_dim}), "
                f"got {tuple(action.shape)}"
            )
        if not torch.isfinite(action).all():
            raise ValueError("batch['action'] contains NaN or inf")
        cond = (self.encoder if encoder is None else encoder)(self.normalizer.normalize_obs(obs))
        x = self.normalizer.normalize("action", action)
        net = self.net if net is None else net
        return losses.OBJECTIVES[self.objective](net, x, cond, **loss_kwargs)

    # ------------------------------------------------------------------ inference

    def predict_action_chunk(
        self,
        obs: Mapping,
        sampler: str | None = None,
        steps: int | None = None,
        alpha: float | None = None,
        refine: str | None = None,
        generator: torch.Generator | None = None,
        trace: list | None = None,
    ) -> torch.Tensor:
        """Sample an action chunk.

        Args:
            obs: ``{key: (B, To, *shape)}`` raw observations (arrays or tensors).
            sampler, steps, alpha, refine: override the policy's sampling defaults
                (the default ``steps`` belongs to the default sampler: another sampler
                without ``steps`` runs at its own default).
            generator: source of the noise ``z1 ~ N(0, I)`` (on its own device) for
                reproducible samples; ``None`` uses the global RNG.
            trace: optional list that receives the sampler's intermediate states as
                ``(label, (B, H, Da) raw-unit tensor)`` (``samplers.sample``'s ``trace``:
                HybridFlow's ``x_coarse``, ``z_refine``, ``x_final``; every step otherwise).

        Returns:
            ``(B, H, Da)`` actions in raw units, on the policy's device. Runs in eval mode
            (centre crop) under ``torch.inference_mode`` and restores the previous mode.
        """
        name = check_sampler(self.objective, sampler or self.sampler)
        obs, b = self._check_obs(obs, self.n_obs_steps)
        shape = (b, self.horizon, self.action_dim)
        noise_device = self.device if generator is None else generator.device
        was_training = self.training
        if was_training:  # a mode switch walks every submodule: skip it when already eval
            self.eval()
        try:
            with torch.inference_mode():
                cond = self.encoder(self.normalizer.normalize_obs(obs))
                z1 = torch.randn(shape, generator=generator, device=noise_device).to(self.device)
                states = None if trace is None else []
                x = samplers.sample(
                    name,
                    self.net,
                    z1,
                    cond,
                    steps=steps if steps is not None or name != self.sampler else self.steps,
                    alpha=self.alpha if alpha is None else alpha,
                    refine=self.refine if refine is None else refine,
                    trace=states,
                )
                if trace is not None:
                    trace.extend((k, self.normalizer.unnormalize("action", z)) for k, z in states)
                return self.normalizer.unnormalize("action", x)
        finally:
            if was_training:
                self.train()

    def reset(self) -> None:
        """Forget the observation history and the action queue (call at episode start)."""
        self._history: dict[str, torch.Tensor] | None = None
        self._queue: torch.Tensor | None = None

    def select_action(self, obs: Mapping, generator: torch.Generator | None = None) -> np.ndarray:
        """One environment step of receding-horizon control.

        Args:
            obs: the current observation, ``{key: shape}`` for one environment or
                ``{key: (N, *shape)}`` for N environments stepped together (history per
                environment; the network runs once per ``n_action_steps`` calls on all N).
            generator: noise source for the chunks predicted by this call.

        Returns:
            float32 ``(Da,)`` or ``(N, Da)`` action in raw units.
        """
        if not isinstance(obs, Mapping):
            raise TypeError(f"obs must be a dict of arrays, got {type(obs).__name__}")
        first = next(iter(self.obs_shapes))
        batched = first in obs and np.ndim(obs[first]) == len(self.obs_shapes[first]) + 1
        if not batched:
            obs = {k: _as_tensor(v)[None] for k, v in obs.items() if k in self.obs_shapes}
        current, n = self._check_obs(obs, None)
        n_history = None if self._history is None else self._history[first].shape[0]
        if n_history is None:
            self._history = {
                k: v[:, None].expand(-1, self.n_obs_steps, *v.shape[1:]).clone()
                for k, v in current.items()
            }
        elif n_history != n:
            raise ValueError(
                f"obs has {n} environments but the history has {n_history}; call reset() first"
            )
        else:
            self._history = {
                k: torch.cat([h[:, 1:], current[k][:, None]], dim=1)
                for k, h in self._history.items()
            }
        if self._queue is None or self._queue.shape[1] == 0:
            chunk = self.predict_action_chunk(self._history, generator=generator)
            start = self.n_obs_steps - 1
            self._queue = chunk[:, start : start + self.n_action_steps]
        action, self._queue = self._queue[:, 0], self._queue[:, 1:]
        action = action.cpu().numpy().astype(np.float32)
        return action if batched else action[0]

    # ------------------------------------------------------------------ checkpoints

    def save(self, directory: str | os.PathLike) -> Path:
        """Write ``model.safetensors`` then ``config.json`` into ``directory``.

        Each file is written to a temporary name in the same directory and moved into place
        with ``os.replace`` (atomic per file); ``config.json`` is written last and records the
        sha256 of the weights, so an interrupted save is detected by ``load``.
        """
        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        tensors = {k: v.detach().to("cpu", copy=True) for k, v in self.state_dict().items()}
        blob = safetensors.torch.save(tensors, metadata={"format": CHECKPOINT_FORMAT})
        config = self.config | {"weights_sha256": hashlib.sha256(blob).hexdigest()}
        atomic_write(directory / WEIGHTS_FILE, blob)
        atomic_write(directory / CONFIG_FILE, (json.dumps(config, indent=2) + "\n").encode())
        return directory

    @classmethod
    def load(cls, directory: str | os.PathLike, device: str | torch.device = "cpu") -> Policy:
        """Rebuild a policy saved by ``save``; never unpickles.

        Raises:
            FileNotFoundError: the directory or one of its two files is missing.
            ValueError: invalid or foreign config, weights that do not match the config
                (checksum, tensor names or shapes), or an unreadable weights file.
        """
        directory = Path(directory)
        config_path, weights_path = directory / CONFIG_FILE, directory / WEIGHTS_FILE
        for path in (config_path, weights_path):
            if not path.is_file():
                raise FileNotFoundError(f"checkpoint file not found: {path}")
        try:
            config = json.loads(config_path.read_text())
        except (UnicodeDecodeError, json.JSONDecodeError) as err:
            raise ValueError(f"{config_path} is not valid JSON: {err}") from None
        if not isinstance(config, dict) or config.get("format") != CHECKPOINT_FORMAT:
            raise ValueError(f"{config_path} is not a {CHECKPOINT_FORMAT} checkpoint config")
        required = (
            "objective",
            "action_dim",
            "horizon",
            "n_obs_steps",
            "n_action_steps",
            "encoder",
            "net",
            "sampler",
            "weights_sha256",
        )
        missing = [k for k in required if k not in config]
        if missing:
            raise ValueError(f"{config_path} lacks fields {missing}")
        blob = weights_path.read_bytes()
        if hashlib.sha256(blob).hexdigest() != config["weights_sha256"]:
            raise ValueError(
                f"{weights_path} does not match {config_path} (sha256 differs): corrupted, "
                "or the two files come from different saves"
            )
        try:
            tensors = safetensors.torch.load(blob)
        except SafetensorError as err:
            raise ValueError(f"{weights_path} is not a readable safetensors file: {err}") from None
        prefix = "normalizer."
        normalizer = Normalizer.from_state_dict(
            {k[len(prefix) :]: v for k, v in tensors.items() if k.startswith(prefix)}
        )
        try:
            encoder = make_encoder(config["encoder"])
            net = nets.make_network(config["net"])
        except (TypeError, KeyError) as err:
            raise ValueError(f"{config_path}: cannot rebuild the modules: {err}") from None
        try:
            policy = cls(
                normalizer,
                encoder,
                net,
                config["objective"],
                config["action_dim"],
                config["horizon"],
                config["n_obs_steps"],
                config["n_action_steps"],
                **config["sampler"],
            )
        except TypeError as err:
            raise ValueError(f"{config_path}: bad policy fields: {err}") from None
        _check_tensors(policy.state_dict(), tensors, weights_path)
        policy.load_state_dict(tensors)
        return policy.to(device)


def _as_tensor(x) -> torch.Tensor:
    return x if torch.is_tensor(x) else torch.as_tensor(np.asarray(x))


def _check_tensors(expected: Mapping, found: Mapping, path: Path) -> None:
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


def atomic_write(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` via a fsynced temporary file and ``os.replace``."""
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
