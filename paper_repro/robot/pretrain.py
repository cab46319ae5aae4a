"""Encoder pretraining: one frozen, self-supervised camera encoder per task.

The paper's policies see through DINOv3, a general-purpose encoder pretrained on images of
everything. No pretrained weights can be downloaded here, so the stand-in is an encoder of
our own, pretrained once per task on renders of the task's scene under broad random
appearance and then frozen. It is never shown a demonstration, an action or a task label.

Data (``render_scenes``): ``scenes`` random scenes of ``env.pretraining_scene(rng)`` (the
task module defines it: object hue over the whole colour wheel, lighting, table look, object
and gripper poses; tasks without one get ``_default_scene``: a reset at a random seed and the
grippers moved to random poses), each rendered from every camera of the task in two *views*:
the scene as drawn, and the same geometry after ``env.pretraining_appearance(rng)`` redrew
its look (another object colour, light and table): ``(S, 2, C, 84, 84, 3)`` uint8. The colour
wheel includes pink hues unless ``PretrainConfig.hue_exclude`` removes a band (DINOv3's data
has pink in it, too).

Model: a deep spatial autoencoder (Finn et al. 2016). ``encoders.KeypointNet`` (convs ->
spatial softmax, one network for all cameras) maps an image to ``K`` keypoints
``kp in [-1, 1]^(2K)``; a per-camera linear decoder ``D_c`` must reconstruct the image,
downsampled by ``pool x pool`` average pooling (84 -> 28 at ``pool=3``), from the keypoints
alone. Loss, per batch of ``B`` (scene, camera) pairs, views ``v = 1, 2``::

    L = 1/2 sum_v mean_b mean_pixels (D_{c_b}(kp_b^v) - avgpool(img_b^v))^2
        + invariance * mean_b mean_k (kp_b^1 - kp_b^2)^2,             img in [0, 1]

The decoder only sees positions, so the keypoints must say *where* the things that change
between scenes are (block, plate, gripper, cloth edges); the invariance term (the role colour
jitter plays in DINO's training) makes them say it whatever colour the object has: without
it the keypoints that find a black block miss a pink one (measured: a linear probe of the
block's position from the features, fit on black and orange, has R^2 ~0.8 on those colours
and ~0 on pink).
Adam at ``lr``, ``steps`` steps of batch ``batch_size`` drawn uniformly over (scene, camera).

Files (``save_encoder`` / ``load_encoder``): ``<dir>/model.safetensors`` (the
``KeypointNet``; the decoders are dropped) and ``<dir>/encoder.json`` (format, task, its knobs, the
``KeypointNetConfig``, the ``PretrainConfig``, the weights' sha256, train / held-out
reconstruction losses, wall times, provenance). ``encoder_sha256`` hashes the config and the
weights: it keys the feature cache (``paper_repro.robot.features``).

Cost (dev machine: 2-core CPU shared with another training, 1 torch thread), the ``full``
profile's config (12,500 scenes x 2 views, 4,000 steps of batch 64): ``pick_place_color``
664 s (rendering 143 s, training 516 s), ``fabric_fold`` 572 s (114 s, 445 s); without the
invariance term (one view) ``pick_place_color`` took 269 s on a quieter machine. On an
Intel Xeon at 2.0 GHz, the two tasks pretraining side by side: 1,295 s (333 s, 962 s) and
1,273 s (274 s, 1,000 s). Held-out
reconstruction MSE 0.0059 on both tasks against 0.028 / 0.037 for each camera's mean image.

Variants measured on ``pick_place_color`` (issue 14, exploration; block probe RMSE x / y on the
wide workspace, 3.15 / 3.89 cm for the default): a stride-4 stem, ``KeypointNetConfig(
channels=(16, 32), kernels=(4, 3), strides=(4, 1))``, 3.48 / 4.05 cm, pretraining 275 s
instead of 581 s, 0.91 instead of 1.50 ms for 4 images at batch 1; at 600 steps an MLP
decoder, a 42 px target (``pool=2``) and a foreground-weighted loss probed no better than the
linear decoder (4.5-4.6 / 6.2-6.5 vs 4.35 / 6.22 cm), and a Gaussian-heatmap decoder's
keypoints collapsed to a constant.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import time
from pathlib import Path

import mujoco
import numpy as np
import safetensors.torch
import torch
from torch import nn
from tqdm import tqdm

from paper_repro.core import provenance, rng
from paper_repro.core.encoders import KeypointNet, KeypointNetConfig
from paper_repro.core.io import atomic_write
from paper_repro.robot import envs

ENCODER_FORMAT = "paper_repro.encoder/1"
WEIGHTS_FILE, RECORD_FILE = "model.safetensors", "encoder.json"
PRETRAIN = 5  # rng stream of the pretraining draws (rng.DATA .. rng.VAL are 1-4)


@dataclasses.dataclass(frozen=True)
class PretrainConfig:
    """One encoder pretraining.

    Attributes:
        scenes: random training scenes (each rendered from every camera).
        val_scenes: held-out scenes for the reconstruction loss.
        steps: optimiser steps.
        batch_size: images per step.
        lr: Adam learning rate (cosine decay to 0).
        pool: the reconstruction target is the image average-pooled ``pool x pool``.
        seed: seeds the scenes, the initialisation and the batches.
        hue_exclude: ``(lo, hi)`` hue band (in [0, 1]) never shown as an object colour,
            or ``None`` for the whole colour wheel.
        invariance: weight of the keypoints' appearance invariance between the two views
            of a scene; ``0`` renders and trains on one view only.
        net: the ``encoders.KeypointNetConfig`` (a dict is converted).
    """

    scenes: int = 12000
    val_scenes: int = 500
    steps: int = 4000
    batch_size: int = 64
    lr: float = 1e-3
    pool: int = 3
    seed: int = 0
    hue_exclude: tuple[float, float] | None = None
    invariance: float = 1.0
    net: KeypointNetConfig = KeypointNetConfig()

    def __post_init__(self):
        for name in ("scenes", "val_scenes", "steps", "batch_size", "pool"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"pretrain {name} must be a positive integer, got {value!r}")
        if not (isinstance(self.lr, float | int) and 0 < self.lr < 1):
            raise ValueError(f"pretrain lr must be in (0, 1), got {self.lr!r}")
        if not (isinstance(self.invariance, float | int) and self.invariance >= 0):
            raise ValueError(f"pretrain invariance must be >= 0, got {self.invariance!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"pretrain seed must be an integer >= 0, got {self.seed!r}")
        if self.hue_exclude is not None:
            lo, hi = (float(h) for h in self.hue_exclude)
            if not 0 <= lo < hi <= 1:
                raise ValueError(f"hue_exclude must be (lo, hi) in [0, 1], got "
                                 f"{self.hue_exclude}")
            object.__setattr__(self, "hue_exclude", (lo, hi))
        if isinstance(self.net, dict):
            object.__setattr__(self, "net", KeypointNetConfig(**self.net))
        if not isinstance(self.net, KeypointNetConfig):
            raise TypeError(f"pretrain net must be a KeypointNetConfig, got {self.net!r}")

    @property
    def views(self) -> int:
        """Renders per scene: 2 with the invariance term, else 1."""
        return 2 if self.invariance > 0 else 1

    def to_dict(self) -> dict:
        return json.loads(json.dumps(dataclasses.asdict(self)))


# --------------------------------------------------------------------------- scenes


def _default_scene(env, generator: np.random.Generator) -> dict:
    """A task without ``pretraining_scene``: reset at a random seed, grippers anywhere."""
    env.reset(seed=int(generator.integers(2**31)))
    for g in env.grippers:
        env.data.qpos[g.qpos[:4]] = [*(generator.uniform(g.low[:3], g.high[:3]) - g.home),
                                     generator.uniform(-math.pi, math.pi)]
    mujoco.mj_forward(env.model, env.data)
    return {}


def render_scenes(task: str, scenes: int, seed: int, hue_exclude=None, views: int = 1,
                  progress: bool = False,
                  knobs: dict | None = None) -> tuple[np.ndarray, tuple[str, ...], dict]:
    """Render ``scenes`` random scenes of ``task`` (built with ``knobs``: its geometry) from
    every camera, in ``views`` looks (view ``v > 0``: ``env.pretraining_appearance`` redrawn,
    the geometry kept; a task without it repeats view 0).

    Returns ``(images (S, V, C, 84, 84, 3) uint8, camera names (C,), labels)``; ``labels``
    are the stacked diagnosis dicts of ``pretraining_scene`` (``{}`` for the default
    scenes). The scenes are a pure function of ``(task, scenes, seed, hue_exclude, views,
    knobs)``.
    """
    env = envs.make(task, obs="image", **(knobs or {}))
    generator = np.random.default_rng(rng.derive_seed(seed, PRETRAIN, 0))
    images = np.empty((scenes, views, len(env.cameras), 84, 84, 3), np.uint8)
    labels: dict[str, list] = {}
    try:
        for i in tqdm(range(scenes), desc=f"render {task}", disable=not progress):
            if hasattr(env, "pretraining_scene"):
                info = env.pretraining_scene(generator, hue_exclude)
            else:
                info = _default_scene(env, generator)
            for k, v in info.items():
                labels.setdefault(k, []).append(np.asarray(v))
            for v in range(views):
                if v and hasattr(env, "pretraining_appearance"):
                    env.pretraining_appearance(generator, hue_exclude)
                for c, cam in enumerate(env.cameras):
                    images[i, v, c] = env.render(cam)
    finally:
        env.close()
    return images, tuple(env.cameras), {k: np.stack(v) for k, v in labels.items()}


# --------------------------------------------------------------------------- training


class SpatialAutoencoder(nn.Module):
    """``KeypointNet`` + one linear decoder per camera: ``(N, H, W, 3), (N,) camera ids ->
    (N, 3, H / pool, W / pool)`` reconstructions of the pooled images."""

    def __init__(self, cfg: PretrainConfig, cameras: int, image_size: int = 84):
        super().__init__()
        self.side = image_size // cfg.pool
        self.encoder = KeypointNet(cfg.net)
        self.decoders = nn.ModuleList(nn.Linear(cfg.net.feature_dim, 3 * self.side ** 2)
                                      for _ in range(cameras))

    def decode(self, kp: torch.Tensor, cams: torch.Tensor) -> torch.Tensor:
        """``(N, 2K)`` keypoints, ``(N,)`` camera ids -> ``(N, 3, s, s)``."""
        out = torch.stack([dec(kp) for dec in self.decoders], dim=1)  # (N, C, 3 s s)
        return out[torch.arange(len(kp)), cams].view(-1, 3, self.side, self.side)

    def forward(self, images: torch.Tensor, cams: torch.Tensor) -> torch.Tensor:
        return self.decode(self.encoder(images), cams)


def _batch(images: np.ndarray, idx: np.ndarray, pool: int, view: int = 0):
    """Float images ``(N, H, W, 3)`` in [0, 1], camera ids ``(N,)``, pooled targets of
    (scene, camera) pairs ``idx`` (flat indices) in ``view``."""
    scene, cam = np.divmod(idx, images.shape[2])
    x = torch.from_numpy(images[scene, view, cam]).float() / 255.0
    target = nn.functional.avg_pool2d(x.permute(0, 3, 1, 2), pool)
    return x, torch.from_numpy(cam), target


@torch.no_grad()
def reconstruction_loss(model: SpatialAutoencoder, images: np.ndarray, pool: int,
                        batch: int = 256) -> float:
    """Mean reconstruction MSE of ``model`` over every (scene, camera) of ``images``."""
    n = images.shape[0] * images.shape[2]
    total = 0.0
    for start in range(0, n, batch):
        x, cams, target = _batch(images, np.arange(start, min(start + batch, n)), pool)
        total += (model(x, cams) - target).pow(2).mean(dim=(1, 2, 3)).sum().item()
    return total / n


def pretrain(task: str, cfg: PretrainConfig, out_dir: str | Path, progress: bool = False,
             knobs: dict | None = None) -> dict:
    """Render the scenes (the task built with ``knobs``), train the spatial autoencoder, save
    the encoder to ``out_dir``.

    Returns the ``encoder.json`` record."""
    t0 = time.perf_counter()
    knobs = dict(knobs or {})
    images, cameras, _ = render_scenes(task, cfg.scenes + cfg.val_scenes, cfg.seed,
                                       cfg.hue_exclude, cfg.views, progress, knobs)
    train_images, val_images = images[:cfg.scenes], images[cfg.scenes:]
    render_s = time.perf_counter() - t0
    torch.manual_seed(rng.derive_seed(cfg.seed, PRETRAIN, 1))
    model = SpatialAutoencoder(cfg, len(cameras))
    means = _pooled_means(train_images, cfg.pool)
    with torch.no_grad():  # start from the mean image of each camera (loss = its variance)
        for dec, mean in zip(model.decoders, means, strict=True):
            dec.weight.mul_(0.05)
            dec.bias.copy_(mean.flatten())
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    draw = np.random.default_rng(rng.derive_seed(cfg.seed, PRETRAIN, 2))
    n = train_images.shape[0] * train_images.shape[2]
    losses = []
    t1 = time.perf_counter()
    for step in range(cfg.steps):
        for group in opt.param_groups:
            group["lr"] = cfg.lr * 0.5 * (1 + math.cos(math.pi * step / cfg.steps))
        loss = _loss(model, train_images, draw.integers(0, n, cfg.batch_size), cfg)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        losses.append(loss.item())
    train_s = time.perf_counter() - t1
    model.eval()
    record = {"format": ENCODER_FORMAT, "task": task, "knobs": knobs, "cameras": list(cameras),
              "net": dataclasses.asdict(cfg.net), "pretrain": cfg.to_dict(),
              "train_loss_last100": float(np.mean(losses[-100:])),
              "val_loss": reconstruction_loss(model, val_images, cfg.pool),
              "val_invariance": _invariance(model.encoder, val_images),
              "val_loss_mean_image": _mean_image_loss(means, val_images, cfg.pool),
              "render_s": round(render_s, 1), "train_s": round(train_s, 1),
              "loss_curve": [round(float(np.mean(losses[i:i + 100])), 6)
                             for i in range(0, cfg.steps, 100)],
              "provenance": provenance.collect(wall_time_s=round(time.perf_counter() - t0, 1))}
    save_encoder(out_dir, model.encoder, record)
    return record


def _loss(model: SpatialAutoencoder, images: np.ndarray, idx: np.ndarray,
          cfg: PretrainConfig) -> torch.Tensor:
    """The module docstring's ``L`` on the (scene, camera) pairs ``idx``."""
    kps, recon = [], 0.0
    for view in range(cfg.views):
        x, cams, target = _batch(images, idx, cfg.pool, view)
        kps.append(model.encoder(x))
        recon = recon + (model.decode(kps[-1], cams) - target).pow(2).mean() / cfg.views
    if cfg.views == 1:
        return recon
    return recon + cfg.invariance * (kps[0] - kps[1]).pow(2).mean()


@torch.no_grad()
def _invariance(net: KeypointNet, images: np.ndarray, batch: int = 256) -> float | None:
    """Mean squared keypoint change between the two views of the same scenes."""
    if images.shape[1] < 2:
        return None
    n = images.shape[0] * images.shape[2]
    total = 0.0
    for start in range(0, n, batch):
        idx = np.arange(start, min(start + batch, n))
        kp = [net(_batch(images, idx, 1, v)[0]) for v in range(2)]
        total += (kp[0] - kp[1]).pow(2).mean(dim=1).sum().item()
    return total / n


def _pooled_means(train_images: np.ndarray, pool: int) -> list[torch.Tensor]:
    """Per camera, the mean pooled image ``(3, H / pool, W / pool)`` of up to 2,000 scenes."""
    return [nn.functional.avg_pool2d(torch.from_numpy(train_images[:2000, 0, c]).float()
                                     .permute(0, 3, 1, 2) / 255.0, pool).mean(0)
            for c in range(train_images.shape[2])]


def _mean_image_loss(means: list[torch.Tensor], val_images: np.ndarray, pool: int) -> float:
    """The held-out loss of predicting each camera's mean training image (the baseline)."""
    total = 0.0
    for c, mean in enumerate(means):
        target = nn.functional.avg_pool2d(torch.from_numpy(val_images[:, 0, c]).float()
                                          .permute(0, 3, 1, 2) / 255.0, pool)
        total += (target - mean).pow(2).mean().item()
    return total / len(means)


# --------------------------------------------------------------------------- files


def save_encoder(out_dir: str | Path, net: KeypointNet, record: dict) -> Path:
    """Write ``model.safetensors`` then ``encoder.json`` (with the weights' sha256)."""
    out = Path(out_dir)
    blob = safetensors.torch.save({k: v.detach().cpu().contiguous()
                                   for k, v in net.state_dict().items()},
                                  metadata={"format": ENCODER_FORMAT})
    atomic_write(out / WEIGHTS_FILE, blob)
    record = record | {"weights_sha256": hashlib.sha256(blob).hexdigest()}
    atomic_write(out / RECORD_FILE, (json.dumps(record, indent=1) + "\n").encode())
    return out


def load_encoder(path: str | Path) -> tuple[KeypointNet, dict]:
    """``(frozen KeypointNet in eval mode, encoder.json record)`` of an encoder directory.

    Raises: FileNotFoundError (a file is missing); ValueError (not an encoder record, or
    weights whose sha256 is not the recorded one)."""
    path = Path(path)
    for name in (RECORD_FILE, WEIGHTS_FILE):
        if not (path / name).is_file():
            raise FileNotFoundError(f"encoder file not found: {path / name}")
    try:
        record = json.loads((path / RECORD_FILE).read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise ValueError(f"{path / RECORD_FILE} is not valid JSON: {err}") from None
    if not isinstance(record, dict) or record.get("format") != ENCODER_FORMAT:
        raise ValueError(f"{path / RECORD_FILE} is not a {ENCODER_FORMAT} record")
    blob = (path / WEIGHTS_FILE).read_bytes()
    if hashlib.sha256(blob).hexdigest() != record.get("weights_sha256"):
        raise ValueError(f"{path / WEIGHTS_FILE} does not match {RECORD_FILE} (sha256)")
    net = KeypointNet(KeypointNetConfig(**record["net"]))
    net.load_state_dict(safetensors.torch.load(blob))
    return net.eval().requires_grad_(False), record


def encoder_sha256(path: str | Path) -> str:
    """The encoder's identity: sha256 of its network config and weights' sha256."""
    _, record = load_encoder(path)
    key = json.dumps({"net": record["net"], "weights": record["weights_sha256"]},
                     sort_keys=True)
    return hashlib.sha256(key.encode()).hexdigest()


def is_encoder(path: str | Path) -> bool:
    """Whether ``path`` holds a readable, intact encoder."""
    try:
        load_encoder(path)
    except (FileNotFoundError, ValueError):
        return False
    return True
