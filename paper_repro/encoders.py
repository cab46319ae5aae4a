"""Observation encoders: a window of normalised observations -> one conditioning vector.

Every encoder maps ``obs = {key: (B, n_obs_steps, ...)}`` (already normalised by
``data.Normalizer``: low-dim in ``[-1, 1]``, images float ``(H, W, 3)`` in ``[0, 1]``) to
``cond`` of shape ``(B, cond_dim)``, and exposes ``.config`` (a JSON-able dict) from which
``make_encoder`` rebuilds it.

- ``LowDimEncoder``: concatenation of the low-dim keys over the window, optionally an MLP.
- ``ImageEncoder``: per camera a small GroupNorm CNN + spatial-softmax keypoints + linear
  (robomimic's ``ResNet18Conv + SpatialSoftmax`` shrunk, trained from scratch), concatenated
  with the low-dim (proprioception) keys. Training draws a random crop per image (84 -> 76 by
  default); eval takes the centre crop.

Cost (dev machine, 2-core CPU shared with other jobs, 1 torch thread, min of 10 runs):
the default ``ImageEncoder`` for two 84x84 cameras + 9 proprioception dims at
``n_obs_steps=2`` has 134,208 parameters (67,104 per camera) and cond_dim 274; its eval
forward takes ~4 ms at batch 1 and ~175 ms at batch 64 (256 images), a training
forward + backward at batch 64 ~0.5 s. The plain ``LowDimEncoder`` has no parameters.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping

import torch
from torch import nn

from paper_repro.data import is_image_key


def _shapes(obs_shapes: Mapping) -> dict[str, tuple[int, ...]]:
    return {str(k): tuple(int(d) for d in v) for k, v in obs_shapes.items()}


@dataclasses.dataclass(frozen=True)
class LowDimEncoderConfig:
    """Config of ``LowDimEncoder``.

    Attributes:
        obs_shapes: ``{key: (D,)}`` per-step shape of each low-dim key, in concatenation order.
        n_obs_steps: observation steps in the window.
        hidden_dims: MLP widths after the concatenation; ``()`` for the plain concatenation.
    """

    obs_shapes: dict
    n_obs_steps: int = 2
    hidden_dims: tuple = ()

    def __post_init__(self):
        object.__setattr__(self, "obs_shapes", _shapes(self.obs_shapes))
        object.__setattr__(self, "hidden_dims", tuple(int(h) for h in self.hidden_dims))
        if not self.obs_shapes:
            raise ValueError("LowDimEncoderConfig.obs_shapes is empty")
        for key, shape in self.obs_shapes.items():
            if is_image_key(key) or len(shape) != 1 or shape[0] < 1:
                raise ValueError(f"low-dim key {key!r} must have shape (D,), got {shape}")
        if self.n_obs_steps < 1 or any(h < 1 for h in self.hidden_dims):
            raise ValueError("n_obs_steps and hidden_dims must be >= 1")


class LowDimEncoder(nn.Module):
    """``{key: (B, To, D_k)} -> (B, cond_dim)``, ``cond_dim = To * sum D_k`` or the MLP width."""

    def __init__(self, cfg: LowDimEncoderConfig):
        super().__init__()
        self.cfg = cfg
        self.obs_shapes = cfg.obs_shapes
        self.n_obs_steps = cfg.n_obs_steps
        width = cfg.n_obs_steps * sum(s[0] for s in cfg.obs_shapes.values())
        layers: list[nn.Module] = []
        for i, h in enumerate(cfg.hidden_dims):
            layers += [nn.Mish()] if i else []
            layers.append(nn.Linear(width, h))
            width = h
        self.mlp = nn.Sequential(*layers)
        self.cond_dim = width

    @property
    def config(self) -> dict:
        return {"kind": "lowdim", **dataclasses.asdict(self.cfg)}

    def forward(self, obs: Mapping[str, torch.Tensor]) -> torch.Tensor:
        """Args: obs: ``{key: (B, To, D_k)}`` normalised. Returns: ``(B, cond_dim)``."""
        x = torch.cat([obs[k] for k in self.obs_shapes], dim=-1)
        return self.mlp(x.flatten(1))


@dataclasses.dataclass(frozen=True)
class ImageEncoderConfig:
    """Config of ``ImageEncoder``.

    Attributes:
        obs_shapes: ``{key: shape}``; ``*_image`` keys are cameras ``(H, W, 3)``, the others
            low-dim ``(D,)`` keys concatenated with the camera features.
        n_obs_steps: observation steps in the window.
        crop_fraction: crop side = ``round(crop_fraction * side)`` (84 -> 76 at 0.9);
            1.0 disables cropping.
        channels: conv widths (3x3 kernels).
        strides: conv strides, one per width (76 -> 38 -> 19 -> 10 -> 10 by default).
        groups: GroupNorm groups (must divide every width).
        num_keypoints: spatial-softmax keypoints per camera.
        feature_dim: per-camera feature size after the keypoint projection.
    """

    obs_shapes: dict
    n_obs_steps: int = 2
    crop_fraction: float = 0.9
    channels: tuple = (16, 32, 64, 64)
    strides: tuple = (2, 2, 2, 1)
    groups: int = 8
    num_keypoints: int = 32
    feature_dim: int = 64

    def __post_init__(self):
        object.__setattr__(self, "obs_shapes", _shapes(self.obs_shapes))
        object.__setattr__(self, "channels", tuple(int(c) for c in self.channels))
        object.__setattr__(self, "strides", tuple(int(s) for s in self.strides))
        cams = [k for k in self.obs_shapes if is_image_key(k)]
        if not cams:
            raise ValueError("ImageEncoderConfig.obs_shapes has no '*_image' key")
        for key, shape in self.obs_shapes.items():
            ok = (len(shape) == 3 and shape[2] == 3) if is_image_key(key) else len(shape) == 1
            if not ok:
                want = "(H, W, 3)" if is_image_key(key) else "(D,)"
                raise ValueError(f"obs key {key!r} must have shape {want}, got {shape}")
        if not 0.0 < self.crop_fraction <= 1.0:
            raise ValueError(f"crop_fraction must be in (0, 1], got {self.crop_fraction}")
        if len(self.strides) != len(self.channels) or min(self.strides, default=0) < 1:
            raise ValueError(f"need one stride >= 1 per width, got {self.strides}")
        if not self.channels or any(c % self.groups for c in self.channels):
            raise ValueError(f"groups={self.groups} must divide every width in {self.channels}")
        if min(self.n_obs_steps, self.num_keypoints, self.feature_dim) < 1:
            raise ValueError("n_obs_steps, num_keypoints and feature_dim must be >= 1")


class SpatialSoftmax(nn.Module):
    """Keypoints as softmax-weighted mean pixel coordinates (Finn et al. 2016).

    ``(N, C, h, w) -> (N, 2 K)``: a 1x1 conv gives K heat maps; each is softmaxed over
    the ``h * w`` pixels and reduced to its expected ``(x, y)`` in ``[-1, 1]``.
    """

    def __init__(self, in_channels: int, num_keypoints: int):
        super().__init__()
        self.heatmaps = nn.Conv2d(in_channels, num_keypoints, kernel_size=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        logits = self.heatmaps(x)
        n, k, h, w = logits.shape
        attn = logits.flatten(2).softmax(dim=-1).view(n, k, h, w)
        xs = torch.linspace(-1.0, 1.0, w, device=x.device, dtype=x.dtype)
        ys = torch.linspace(-1.0, 1.0, h, device=x.device, dtype=x.dtype)
        ex = (attn.sum(dim=2) * xs).sum(dim=-1)
        ey = (attn.sum(dim=3) * ys).sum(dim=-1)
        return torch.stack([ex, ey], dim=-1).flatten(1)


def _camera_net(cfg: ImageEncoderConfig) -> nn.Sequential:
    layers: list[nn.Module] = []
    c_in = 3
    for c, stride in zip(cfg.channels, cfg.strides, strict=True):
        layers += [
            nn.Conv2d(c_in, c, kernel_size=3, stride=stride, padding=1),
            nn.GroupNorm(cfg.groups, c),
            nn.ReLU(),
        ]
        c_in = c
    layers += [
        SpatialSoftmax(c_in, cfg.num_keypoints),
        nn.Linear(2 * cfg.num_keypoints, cfg.feature_dim),
    ]
    return nn.Sequential(*layers)


def crop_images(x: torch.Tensor, size: tuple[int, int], random: bool) -> torch.Tensor:
    """Crop ``(N, H, W, C) -> (N, h, w, C)``: an independent random window per image, or the
    centre window (offsets ``(H - h) // 2``, ``(W - w) // 2``)."""
    n, height, width, _ = x.shape
    h, w = size
    if not random:
        top, left = (height - h) // 2, (width - w) // 2
        return x[:, top : top + h, left : left + w]
    tops = torch.randint(0, height - h + 1, (n,)).tolist()
    lefts = torch.randint(0, width - w + 1, (n,)).tolist()
    return torch.stack(
        [img[t : t + h, l : l + w] for img, t, l in zip(x, tops, lefts, strict=True)]
    )


class ImageEncoder(nn.Module):
    """Cameras + proprioception -> ``(B, cond_dim)``,
    ``cond_dim = To * (n_cameras * feature_dim + sum D_lowdim)``.

    Images arrive as float ``(B, To, H, W, 3)`` in ``[0, 1]``; they are cropped (random in
    ``train()`` mode, centre in ``eval()``), moved to ``(N, 3, h, w)`` and standardised to
    ``[-1, 1]`` before the CNN. Each camera has its own CNN.
    """

    def __init__(self, cfg: ImageEncoderConfig):
        super().__init__()
        self.cfg = cfg
        self.obs_shapes = cfg.obs_shapes
        self.n_obs_steps = cfg.n_obs_steps
        self.image_keys = [k for k in cfg.obs_shapes if is_image_key(k)]
        self.lowdim_keys = [k for k in cfg.obs_shapes if not is_image_key(k)]
        self.crop_sizes = {
            k: tuple(round(cfg.crop_fraction * s) for s in cfg.obs_shapes[k][:2])
            for k in self.image_keys
        }
        self.cameras = nn.ModuleDict({k: _camera_net(cfg) for k in self.image_keys})
        lowdim = sum(cfg.obs_shapes[k][0] for k in self.lowdim_keys)
        self.cond_dim = cfg.n_obs_steps * (len(self.image_keys) * cfg.feature_dim + lowdim)

    @property
    def config(self) -> dict:
        return {"kind": "image", **dataclasses.asdict(self.cfg)}

    def forward(self, obs: Mapping[str, torch.Tensor]) -> torch.Tensor:
        """Args: obs: ``{key: (B, To, ...)}`` normalised. Returns: ``(B, cond_dim)``."""
        batch, steps = obs[self.image_keys[0]].shape[:2]
        features = []
        for key in self.image_keys:
            images = obs[key].flatten(0, 1)
            images = crop_images(images, self.crop_sizes[key], random=self.training)
            images = images.permute(0, 3, 1, 2) * 2.0 - 1.0
            features.append(self.cameras[key](images).view(batch, steps, -1))
        features += [obs[k] for k in self.lowdim_keys]
        return torch.cat(features, dim=-1).flatten(1)


def make_encoder(config: Mapping) -> LowDimEncoder | ImageEncoder:
    """Rebuild an encoder from its ``.config``."""
    config = dict(config)
    kind = config.pop("kind", None)
    kinds = {
        "lowdim": (LowDimEncoder, LowDimEncoderConfig),
        "image": (ImageEncoder, ImageEncoderConfig),
    }
    if kind not in kinds:
        raise ValueError(f"unknown encoder kind {kind!r}; expected one of {sorted(kinds)}")
    encoder_cls, config_cls = kinds[kind]
    try:
        cfg = config_cls(**config)
    except TypeError as err:
        raise ValueError(f"bad {kind} encoder config: {err}") from None
    return encoder_cls(cfg)


def default_encoder(
    obs_shapes: Mapping, n_obs_steps: int = 2, **kwargs
) -> LowDimEncoder | ImageEncoder:
    """``ImageEncoder`` when any key is a camera, else ``LowDimEncoder`` (by default the plain
    concatenation); ``kwargs`` are further fields of the chosen config."""
    if any(is_image_key(k) for k in obs_shapes):
        return ImageEncoder(ImageEncoderConfig(obs_shapes, n_obs_steps, **kwargs))
    return LowDimEncoder(LowDimEncoderConfig(obs_shapes, n_obs_steps, **kwargs))
