"""Tests of paper_repro.core.data: robomimic-layout reading, DP-style windows, normalisation."""

import json

import h5py
import numpy as np
import pytest
import safetensors.torch
import torch

from paper_repro.core.data import Normalizer, SequenceDataset, read_episodes

LENGTHS = {"demo_0": 5, "demo_1": 6, "demo_2": 7, "demo_10": 8}


def write_robomimic(path, lengths=LENGTHS, image=False):
    """A small file in robomimic's layout; demo ``i`` has values ``100 * i + step``."""
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        data.attrs["total"] = sum(lengths.values())
        data.attrs["env_args"] = json.dumps({"env_name": "synthetic"})
        for name, length in lengths.items():  # written out of numeric order on purpose
            i = int(name.split("_")[1])
            steps = np.arange(length, dtype=np.float64) + 100 * i
            g = data.create_group(name)
            g.attrs["num_samples"] = length
            g.create_dataset("actions", data=np.stack([steps, -steps], axis=1))
            g.create_dataset("rewards", data=np.zeros(length))
            g.create_dataset("dones", data=np.eye(length)[-1].astype(np.int64))
            g.create_dataset("states", data=np.zeros((length, 4)))
            g.create_dataset("obs/robot0_eef_pos", data=np.stack([steps] * 3, axis=1))
            g.create_dataset("obs/object", data=np.zeros((length, 2)))
            if image:
                pixels = np.full((length, 8, 8, 3), i, dtype=np.uint8)
                g.create_dataset("obs/agentview_image", data=pixels)
        f.create_dataset("mask/train", data=np.array([b"demo_0", b"demo_2", b"demo_10"]))
        f.create_dataset("mask/valid", data=np.array([b"demo_1"]))
    return path


@pytest.fixture
def demo_file(tmp_path):
    return write_robomimic(tmp_path / "low_dim.hdf5")


def test_read_all_sorted_numerically(demo_file):
    eps = read_episodes(demo_file)
    assert [e["name"] for e in eps] == ["demo_0", "demo_1", "demo_2", "demo_10"]
    ep = eps[3]
    assert ep["actions"].dtype == np.float32 and ep["actions"].shape == (8, 2)
    assert sorted(ep["obs"]) == ["object", "robot0_eef_pos"]
    assert ep["obs"]["robot0_eef_pos"].dtype == np.float32
    np.testing.assert_array_equal(ep["actions"][:, 0], np.arange(8) + 1000)
    assert ep["rewards"].shape == ep["dones"].shape == (8,) and ep["states"].shape == (8, 4)


def test_read_split_and_keys(demo_file):
    train = read_episodes(demo_file, obs_keys=["robot0_eef_pos"], split="train")
    assert [e["name"] for e in train] == ["demo_0", "demo_2", "demo_10"]
    assert list(train[0]["obs"]) == ["robot0_eef_pos"]
    assert [e["name"] for e in read_episodes(demo_file, split="valid")] == ["demo_1"]


def test_read_images_keep_uint8(tmp_path):
    eps = read_episodes(write_robomimic(tmp_path / "image.hdf5", image=True))
    assert eps[0]["obs"]["agentview_image"].dtype == np.uint8
    assert eps[0]["obs"]["agentview_image"].shape == (5, 8, 8, 3)


def test_read_errors(demo_file, tmp_path):
    with pytest.raises(FileNotFoundError, match="not found"):
        read_episodes(tmp_path / "missing.hdf5")
    (tmp_path / "text.hdf5").write_text("not hdf5")
    with pytest.raises(ValueError, match="not an HDF5 file"):
        read_episodes(tmp_path / "text.hdf5")
    with h5py.File(tmp_path / "empty.hdf5", "w") as f:
        f.create_group("other")
    with pytest.raises(ValueError, match="no 'data' group"):
        read_episodes(tmp_path / "empty.hdf5")
    with pytest.raises(KeyError, match=r"robot0_joint_pos.*available.*object.*robot0_eef_pos"):
        read_episodes(demo_file, obs_keys=["robot0_joint_pos"])
    with pytest.raises(KeyError, match=r"unknown split 'test'.*\['train', 'valid'\]"):
        read_episodes(demo_file, split="test")


def ramp_episode(length, offset=0.0):
    steps = np.arange(length, dtype=np.float32) + offset
    return {"name": "x", "obs": {"o": steps[:, None].copy()}, "actions": steps[:, None].copy()}


def test_windows_pad_like_diffusion_policy():
    # n_obs_steps=2, horizon=4, n_action_steps=2 -> pad_before=1, pad_after=1;
    # starts -1..2 on a 5-step episode, edges repeat the first / last frame.
    ds = SequenceDataset([ramp_episode(5)], ["o"], n_obs_steps=2, horizon=4, n_action_steps=2)
    actions = [ds[i]["action"][:, 0].tolist() for i in range(len(ds))]
    obs = [ds[i]["obs"]["o"][:, 0].tolist() for i in range(len(ds))]
    assert actions == [[0, 0, 1, 2], [0, 1, 2, 3], [1, 2, 3, 4], [2, 3, 4, 4]]
    assert obs == [[0, 0], [0, 1], [1, 2], [2, 3]]


def test_windows_stay_inside_their_episode():
    eps = [ramp_episode(3), ramp_episode(4, offset=10)]
    ds = SequenceDataset(eps, ["o"], n_obs_steps=2, horizon=4, n_action_steps=3)
    # pad_after = 2: episode 0 starts -1..1, episode 1 starts -1..2
    actions = [ds[i]["action"][:, 0].tolist() for i in range(len(ds))]
    assert actions == [
        [0, 0, 1, 2], [0, 1, 2, 2], [1, 2, 2, 2],
        [10, 10, 11, 12], [10, 11, 12, 13], [11, 12, 13, 13], [12, 13, 13, 13],
    ]  # fmt: skip


def test_window_defaults_and_item_types(demo_file):
    eps = read_episodes(demo_file, split="train")
    ds = SequenceDataset([ramp_episode(20)], ["o"])  # To=2, H=16, Ta=8: starts -1..11
    assert len(ds) == 13
    item = SequenceDataset(eps, ["robot0_eef_pos"], horizon=4, n_action_steps=2)[0]
    assert item["obs"]["robot0_eef_pos"].shape == (2, 3)
    assert item["action"].shape == (4, 2) and item["action"].dtype == torch.float32
    with pytest.raises(ValueError, match="long enough"):
        SequenceDataset([ramp_episode(3)], ["o"], horizon=16, pad_after=0)


def test_normalizer_range_round_trip_and_constant_dims():
    rng = np.random.default_rng(0)
    actions = rng.uniform(-3, 5, size=(50, 3)).astype(np.float32)
    actions[:, 1] = 7.0  # constant dimension
    ep = {"obs": {"o": rng.normal(size=(50, 2)).astype(np.float32)}, "actions": actions}
    norm = Normalizer.fit([ep], ["o"])
    y = norm.normalize("action", actions)
    assert torch.allclose(y[:, [0, 2]].min(0).values, torch.tensor(-1.0))
    assert torch.allclose(y[:, [0, 2]].max(0).values, torch.tensor(1.0))
    assert torch.equal(y[:, 1], torch.zeros(50))  # constant dims map to 0, no division by 0
    assert torch.allclose(norm.unnormalize("action", y), torch.from_numpy(actions), atol=1e-5)
    x = norm.unnormalize("o", norm.normalize("o", ep["obs"]["o"]))
    assert torch.allclose(x, torch.from_numpy(ep["obs"]["o"]), atol=1e-5)
    with pytest.raises(KeyError, match="no field 'nope'"):
        norm.normalize("nope", actions)


def test_normalizer_images_and_state_dict(tmp_path):
    eps = read_episodes(write_robomimic(tmp_path / "image.hdf5", image=True), split="train")
    keys = ["agentview_image", "robot0_eef_pos"]
    norm = Normalizer.fit(eps, keys)
    img = torch.tensor([[0, 51, 255]], dtype=torch.uint8)
    assert torch.allclose(norm.normalize("agentview_image", img), torch.tensor([[0.0, 0.2, 1.0]]))
    path = tmp_path / "norm.safetensors"
    safetensors.torch.save_file(norm.state_dict(), path)
    again = Normalizer.from_state_dict(safetensors.torch.load_file(path))
    assert again.keys == norm.keys
    x = eps[0]["obs"]["robot0_eef_pos"]
    assert torch.equal(again.normalize("robot0_eef_pos", x), norm.normalize("robot0_eef_pos", x))
    with pytest.raises(ValueError, match="unexpected normalizer tensor"):
        Normalizer.from_state_dict({"bogus": torch.zeros(1)})


def test_normalize_never_writes_the_callers_memory(tmp_path):
    """The affine map runs in place only on its own float32 copy (uint8 images, numpy
    float64): float32 input, tensor or numpy, comes back mapped and stays as it was."""
    eps = read_episodes(write_robomimic(tmp_path / "image.hdf5", image=True), split="train")
    norm = Normalizer.fit(eps, ["agentview_image", "robot0_eef_pos"])
    f = norm.fields["robot0_eef_pos"]
    for x in (torch.rand(4, 3), torch.rand(4, 3).numpy(), torch.rand(4, 3).double(),
              torch.rand(4, 3).double().numpy()):
        before = torch.as_tensor(x).clone()
        y = norm.normalize("robot0_eef_pos", x)
        assert torch.equal(torch.as_tensor(x), before)
        assert torch.equal(y, before.float() * f.scale + f.offset)
    img = torch.randint(0, 256, (2, 5, 5, 3), dtype=torch.uint8)
    y = norm.normalize("agentview_image", img)
    assert y.dtype == torch.float32
    assert torch.equal(y, img.float() * norm.fields["agentview_image"].scale)
