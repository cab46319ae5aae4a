"""Frozen-encoder features: the cached feature datasets, the image policy, the linear probe.

With a frozen encoder (``paper_repro.robot.pretrain``) a frame's features never change, so they
are computed once per demo file and stored beside it: the trunk's feature maps (``h x w x C``,
21 x 21 x 32 for the default ``KeypointNet``). Both policies train on them through a
``encoders.KeypointHead`` (a learned spatial softmax per camera, the only trainable part of
the image path) + proprioception: no convolution runs in training.

Why maps and not the pretrained keypoints (issue 14, ``pick_place_color``, 3,000 initial
scenes at the full profile's knobs, block position RMSE x / y on 500 held-out scenes; the
block's spread is 4.3 / 8.0 cm): a ridge probe of the pretrained keypoints 2.6 / 3.1 cm, an
MLP on them 2.4 / 2.4 cm, a spatial-softmax read-out (K=16) of the trunk's maps trained on
the position 0.7 / 0.9 cm (0.6 / 0.8 from the third-person camera alone; 1.3 / 1.5 cm on
maps average-pooled to 11 x 11; unchanged in float16). The autoencoder's keypoints follow
what reconstructing the image needed (gripper, plate, lighting); the trunk also sees the
4 cm block, so the read-out is learned with the policy. Fit on black and orange, the read-out
does not transfer to the pink block (5.3 / 8.0 cm): the trunk's channels are colour-specific.

Feature file (``write_features``), robomimic layout, so ``data.read_episodes`` and
``train.train`` read it like any dataset::

    data/        attrs: env_args, total, successes (copied from the demos), feature_format,
                 source_sha256 (sha256 of the demo file), encoder_sha256
                 (``pretrain.encoder_sha256``), content_sha256 (of every array below)
      demo_<i>/  attrs copied (num_samples, seed, episode_info)
        obs/<camera>_featmap     (T, h, w, C) float16: the trunk's maps of <camera>_image
        obs/<low-dim key>        copied (proprioception)
        actions, rewards, dones  copied
    mask/train, mask/valid       copied

``ensure_features`` returns the file when its format, both source hashes and its content
hash check out, and otherwise rebuilds it (atomically: ``io.atomic_h5``): a stale
file (other demos or another encoder) or a corrupt one (a changed array, a truncated file)
is never used.

``compose_policy`` turns a policy trained on the cached features into one that takes the
cameras (``encoders.FrozenEncoder``: the trunk, then the policy's trained head): the same
network, normalizer and cond, so evaluation and latency run the encoder on every chunk.

Cost (1 torch thread, another job on the second core): the features of the ``full`` demos,
34,887 frames x 2 cameras of ``pick_place_color``, in 26-35 s on an AMD EPYC and 83 s on an
Intel Xeon at 2.0 GHz; 39,815 x 3 of ``fabric_fold`` in 55 s / 129 s (2.0 / 3.4 GB). A
training step reads ``B x To x cameras`` maps of 14,112 values: the ``full`` MLP at batch
256 took 0.12-0.23 s (EPYC) and 0.33-0.44 s (Xeon: a 10,000-step run ~1 h), at batch 64
0.07-0.08 s (pick) and 0.09-0.12 s (fabric) on the Xeon. Of a batch-256 step (Xeon, three
jobs on the two cores): the head's forward ~90 ms and backward most of the ~150 ms backward,
the network's loss ~40 ms, float16 -> float32 ~26 ms, the window gather ~17 ms, AdamW ~30 ms.
"""

from __future__ import annotations

import copy
import hashlib
import json
import os
from pathlib import Path

import h5py
import numpy as np
import torch
from torch import nn
from tqdm import tqdm

from paper_repro.core.data import Normalizer, camera_key, feature_map_key, is_image_key
from paper_repro.core.encoders import (
    FrozenEncoder,
    FrozenEncoderConfig,
    KeypointHead,
    KeypointHeadConfig,
    KeypointNet,
)
from paper_repro.core.io import atomic_h5, atomic_write, sha256_file
from paper_repro.core.policy import Policy
from paper_repro.robot import envs, pretrain

FEATURE_FORMAT = "paper_repro.features/3"
SOURCE_FILE = "source.json"  # next to a composed image policy: what it was composed from


@torch.no_grad()
def encode(net: KeypointNet, images: np.ndarray, batch: int = 256) -> np.ndarray:
    """``(N, H, W, 3)`` uint8 images -> ``(N, 2K)`` float32 keypoints."""
    out = [net(torch.from_numpy(images[i:i + batch]).float() / 255.0).numpy()
           for i in range(0, len(images), batch)]
    return np.concatenate(out).astype(np.float32)


@torch.no_grad()
def encode_maps(net: KeypointNet, images: np.ndarray, batch: int = 256) -> np.ndarray:
    """``(N, H, W, 3)`` uint8 images -> ``(N, h, w, C)`` float16 trunk feature maps (channels
    last, what ``encoders.KeypointHead`` reads)."""
    out = [net.feature_maps(torch.from_numpy(images[i:i + batch]).float() / 255.0)
           .permute(0, 2, 3, 1).half().numpy() for i in range(0, len(images), batch)]
    return np.concatenate(out)


# --------------------------------------------------------------------------- the cache


def _content_sha256(f: h5py.File) -> str:
    """sha256 over every dataset's name, dtype, shape and bytes, in sorted order."""
    h = hashlib.sha256()
    names: list[str] = []
    f.visititems(lambda n, obj: names.append(n) if isinstance(obj, h5py.Dataset) else None)
    for name in sorted(names):
        value = np.ascontiguousarray(f[name][()])
        h.update(f"{name}|{value.dtype}|{value.shape}|".encode())
        h.update(value.tobytes())
    return h.hexdigest()


def write_features(demos: str | os.PathLike, encoder_dir: str | os.PathLike,
                   out: str | os.PathLike, progress: bool = False) -> Path:
    """Encode every camera frame of the demo file ``demos``; write the feature file ``out``."""
    net, _ = pretrain.load_encoder(encoder_dir)
    out = Path(out)
    with h5py.File(demos, "r") as src, atomic_h5(out) as dst:
        data = dst.create_group("data")
        for key in ("env_args", "total", "successes"):
            data.attrs[key] = src["data"].attrs[key]
        names = [n for n in src["data"] if n.startswith("demo_")]
        for name in tqdm(names, desc="features", disable=not progress):
            _copy_demo(src["data"][name], data.create_group(name), net)
        for split in src["mask"]:
            dst.create_dataset(f"mask/{split}", data=src["mask"][split][()])
        data.attrs["feature_format"] = FEATURE_FORMAT
        data.attrs["source_sha256"] = sha256_file(demos)
        data.attrs["encoder_sha256"] = pretrain.encoder_sha256(encoder_dir)
        data.attrs["content_sha256"] = _content_sha256(dst)
    return out


def _copy_demo(src: h5py.Group, dst: h5py.Group, net: KeypointNet) -> None:
    for key, value in src.attrs.items():
        dst.attrs[key] = value
    for key in src["obs"]:
        if is_image_key(key):
            dst.create_dataset(f"obs/{feature_map_key(key)}",
                               data=encode_maps(net, src["obs"][key][()]))
        else:
            dst.create_dataset(f"obs/{key}", data=src["obs"][key][()])
    for key in ("actions", "rewards", "dones"):
        if key in src:
            dst.create_dataset(key, data=src[key][()])


def features_valid(path: str | os.PathLike, demos: str | os.PathLike,
                   encoder_dir: str | os.PathLike) -> bool:
    """Whether ``path`` is an intact feature file of exactly these demos and this encoder."""
    path = Path(path)
    if not path.is_file() or not h5py.is_hdf5(path):
        return False
    try:
        with h5py.File(path, "r") as f:
            attrs = f["data"].attrs
            return (attrs.get("feature_format") == FEATURE_FORMAT
                    and attrs.get("source_sha256") == sha256_file(demos)
                    and attrs.get("encoder_sha256") == pretrain.encoder_sha256(encoder_dir)
                    and attrs.get("content_sha256") == _content_sha256(f))
    except (OSError, KeyError):  # truncated or damaged HDF5
        return False


def ensure_features(demos: str | os.PathLike, encoder_dir: str | os.PathLike,
                    out: str | os.PathLike, progress: bool = False) -> Path:
    """``out`` if it is a valid feature file of ``demos`` and the encoder, else rebuilt."""
    if features_valid(out, demos, encoder_dir):
        return Path(out)
    return write_features(demos, encoder_dir, out, progress)


# --------------------------------------------------------------------------- image policy


def compose_policy(policy, net: KeypointNet, image_shape=(84, 84, 3)):
    """A ``Policy`` on cameras from ``policy`` (trained on ``*_featmap`` features through an
    ``encoders.KeypointHead``).

    The encoder becomes ``encoders.FrozenEncoder``: ``net``'s trunk + a copy of the trained
    head; the camera fields of the new normalizer map uint8 to [0, 1] (the feature-map fields
    were the identity); network, objective, shapes and sampling are copied. For the same
    frames and noise both policies give the same chunks (up to float summation order)."""
    enc = policy.encoder
    if not isinstance(enc, KeypointHead):
        raise ValueError("compose_policy needs a policy trained on *_featmap feature maps "
                         f"(a KeypointHead encoder), got {type(enc).__name__}")
    shapes = {camera_key(k) if k in enc.map_keys else k: (tuple(image_shape)
              if k in enc.map_keys else s) for k, s in enc.obs_shapes.items()}
    frozen = FrozenEncoder(FrozenEncoderConfig(shapes, policy.n_obs_steps, net.cfg,
                                               enc.cfg.num_keypoints))
    if frozen.head.obs_shapes != enc.obs_shapes:
        raise ValueError(f"the encoder's maps {frozen.head.obs_shapes} are not the ones the "
                         f"policy was trained on {enc.obs_shapes}")
    frozen.net.load_state_dict(net.state_dict())
    frozen.head.load_state_dict(enc.state_dict())
    names = ("scale", "offset", "min", "max")
    params = {k: {n: getattr(f, n) for n in names}
              for k, f in policy.normalizer.fields.items() if k not in enc.map_keys}
    one, zero = torch.ones(1), torch.zeros(1)
    params |= {camera_key(k): {"scale": one / 255, "offset": zero, "min": zero,
                               "max": one * 255} for k in enc.map_keys}
    return Policy(Normalizer(params), frozen, copy.deepcopy(policy.net), policy.objective,
                  policy.action_dim, policy.chunk_horizon, policy.n_obs_steps,
                  policy.n_action_steps, policy.sampling)


def ensure_image_policy(run: str | os.PathLike, encoder_dir: str | os.PathLike) -> Path:
    """``<run>/image_policy``: the run's feature policy composed with the encoder (made when
    missing or when ``source.json`` names other weights or another encoder)."""
    run = Path(run)
    out = run / "image_policy"
    source = {"policy_sha256": json.loads((run / "policy" / "config.json").read_text())
              ["weights_sha256"], "encoder_sha256": pretrain.encoder_sha256(encoder_dir)}
    try:
        if json.loads((out / SOURCE_FILE).read_text()) == source:
            Policy.load(out)  # intact
            return out
    except (FileNotFoundError, ValueError):
        pass
    net, _ = pretrain.load_encoder(encoder_dir)
    compose_policy(Policy.load(run / "policy"), net).save(out)
    atomic_write(out / SOURCE_FILE, (json.dumps(source, indent=1) + "\n").encode())
    return out


# --------------------------------------------------------------------------- linear probe

PROBE_SEED_OFFSET = 500_000  # probe scenes: demo-range seeds far above any demo file's


def _probe_labels(env) -> dict[str, float]:
    """What the features should locate, m: the block and plate (``pick_place_color``), the
    cloth centre and its near-left corner (``fabric_fold``), the gripper otherwise."""
    if env.name == "pick_place_color":
        (bx, by), (px, py) = env.block_pose()[:2], env.plate_xy()
        return {"block_x": bx, "block_y": by, "plate_x": px, "plate_y": py}
    if env.name == "fabric_fold":
        p = env.vertices()
        (cx, cy), (kx, ky) = p.reshape(-1, 3)[:, :2].mean(0), p[0, -1, :2]
        return {"cloth_x": cx, "cloth_y": cy, "corner_x": kx, "corner_y": ky}
    (gx, gy, gz) = env.grippers[0].eef_pos(env.data)
    return {"eef_x": gx, "eef_y": gy, "eef_z": gz}


def probe_data(task: str, net: KeypointNet, n: int,
               **knobs) -> tuple[np.ndarray, np.ndarray, dict]:
    """Initial scenes ``PROBE_SEED_OFFSET + i`` (``i < n``): ``(keypoints (n, cams * 2K),
    feature maps (n, cams, h, w, C) float16, {label: (n,)})``, the cameras in the task's
    order."""
    env = envs.make(task, obs="image", **knobs)
    images, labels = [], []
    try:
        for i in range(n):
            obs = env.reset(seed=PROBE_SEED_OFFSET + i).observation
            images.append(np.stack([obs[f"{c}_image"] for c in env.cameras]))
            labels.append(_probe_labels(env))
    finally:
        env.close()
    flat = np.concatenate(images)
    x = encode(net, flat).reshape(n, -1)
    maps = encode_maps(net, flat)
    return (x, maps.reshape(n, -1, *maps.shape[1:]),
            {k: np.array([lab[k] for lab in labels]) for k in labels[0]})


def _readout_fit(maps: np.ndarray, targets: np.ndarray, steps: int,
                 num_keypoints: int) -> torch.nn.Module:
    """A ``KeypointHead`` per camera + an MLP (256, ReLU) fit by Adam (lr 3e-3, batch 128,
    seed 0) to the standardised ``targets (n, L)`` from ``maps (n, cams, h, w, C)``; returns
    ``f: maps -> targets``."""
    torch.manual_seed(0)
    keys = [f"cam{c}_featmap" for c in range(maps.shape[1])]
    head = KeypointHead(KeypointHeadConfig({k: maps.shape[2:] for k in keys}, 1, num_keypoints))
    mu, sd = targets.mean(0), targets.std(0) + 1e-9
    model = nn.Sequential(head, nn.Linear(head.cond_dim, 256), nn.ReLU(),
                          nn.Linear(256, targets.shape[1]))
    x = torch.from_numpy(maps).float()
    y = torch.from_numpy((targets - mu) / sd).float()
    as_obs = lambda m: {k: m[:, None, c] for c, k in enumerate(keys)}  # noqa: E731
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    g = torch.Generator().manual_seed(0)
    for _ in range(steps):
        i = torch.randint(0, len(x), (min(128, len(x)),), generator=g)
        loss = (model(as_obs(x[i])) - y[i]).pow(2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    model.eval()

    @torch.no_grad()
    def predict(m: np.ndarray) -> np.ndarray:
        return model(as_obs(torch.from_numpy(m).float())).numpy() * sd + mu

    return predict


def linear_probe(task: str, encoder_dir: str | os.PathLike, n_fit: int = 1500,
                 n_test: int = 500, ridge: float = 1e-3, knobs: dict | None = None,
                 readout_steps: int = 3000, num_keypoints: int = 16) -> list[dict]:
    """Two probes of the probe labels on the frozen encoder (diagnosis only):

    - ``probe="ridge_keypoints"``: ridge regression on the pretrained keypoints;
    - ``probe="readout_maps"``: what the policies' features can say, a ``KeypointHead``
      (``num_keypoints`` per camera) + MLP trained on the trunk's feature maps for
      ``readout_steps`` Adam steps (``_readout_fit``).

    Fit on ``n_fit`` scenes of the task built with ``knobs`` (``pick_place_color``: the
    training colours), tested on ``n_test`` other scenes, and for ``pick_place_color`` also
    on the same test scenes with the pink block. Per (probe, condition, label): ``rmse_cm``,
    ``r2 = 1 - MSE / Var`` and ``std_cm`` (the RMSE of predicting the mean)."""
    net, _ = pretrain.load_encoder(encoder_dir)
    knobs = {k: v for k, v in (knobs or {}).items() if k != "color"}  # it sets the colours
    x, maps, y = probe_data(task, net, n_fit + n_test, **knobs)
    names = list(y)
    targets = np.column_stack([y[k] for k in names])
    tests = {"train_colors" if task == "pick_place_color" else "default":
             (x[n_fit:], maps[n_fit:], targets[n_fit:])}
    if task == "pick_place_color":
        xp, mp, yp = probe_data(task, net, n_fit + n_test, **knobs, color="pink")
        tests["pink"] = (xp[n_fit:], mp[n_fit:], np.column_stack([yp[k] for k in names])[n_fit:])
    mu, sd = x[:n_fit].mean(0), x[:n_fit].std(0) + 1e-6
    design = lambda v: np.column_stack([(v - mu) / sd, np.ones(len(v))])  # noqa: E731
    z = design(x[:n_fit])
    beta = np.linalg.solve(z.T @ z + ridge * n_fit * np.eye(z.shape[1]), z.T @ targets[:n_fit])
    readout = _readout_fit(maps[:n_fit], targets[:n_fit], readout_steps, num_keypoints)
    rows = []
    for condition, (xt, mt, yt) in tests.items():
        for probe, pred in (("ridge_keypoints", design(xt) @ beta), ("readout_maps", readout(mt))):
            err = pred - yt
            for j, name in enumerate(names):
                var = yt[:, j].var()
                rows.append({"task": task, "probe": probe, "condition": condition,
                             "label": name, "n_fit": n_fit, "n_test": len(yt),
                             "rmse_cm": 100 * float(np.sqrt((err[:, j] ** 2).mean())),
                             "std_cm": 100 * float(np.sqrt(var)),
                             "r2": float(1 - (err[:, j] ** 2).mean() / var)})
    return rows
