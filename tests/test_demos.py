"""Demonstration files: robomimic layout, determinism, atomic writes, CLI errors."""

import json
import time

import h5py
import numpy as np
import pytest

from paper_repro import cli
from paper_repro.robot import demos, envs


@pytest.fixture(scope="module")
def demo_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("demos") / "lift.hdf5"
    info = demos.collect("lift", 2, path, seed=5)
    return path, info


def test_layout(demo_file):
    path, info = demo_file
    assert info["episodes"] == 2 and info["attempts"] >= 2
    with h5py.File(path, "r") as f:
        data = f["data"]
        names = sorted(n for n in data if n.startswith("demo_"))
        assert names == ["demo_0", "demo_1"]
        assert sum(data[n].attrs["num_samples"] for n in names) == data.attrs["total"]
        env_args = json.loads(data.attrs["env_args"])
        assert env_args["env_name"] == "lift" and env_args["control_hz"] == 20
        assert env_args["seed"] == 5 and env_args["env_kwargs"]["obs"] == "low_dim"
        for n in names:
            g = data[n]
            t = g.attrs["num_samples"]
            assert g["actions"].shape == (t, 5) and g["actions"].dtype == np.float32
            assert g["rewards"].shape == (t,) and g["dones"][-1] == 1
            assert g["dones"][()].sum() == 1 and g["rewards"][-1] == 1.0
            assert g["states"].shape[0] == t and g["states"].dtype == np.float64
            for key in ("robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos", "object"):
                assert g["obs"][key].shape[0] == t
        train = [x.decode() for x in f["mask/train"][()]]
        valid = [x.decode() for x in f["mask/valid"][()]]
        assert sorted(train + valid) == names and not set(train) & set(valid)
    assert not list(path.parent.glob(f".{path.name}.tmp*"))


def test_states_replay_observations(demo_file):
    path, _ = demo_file
    env = envs.make("lift")
    with h5py.File(path, "r") as f:
        g = f["data/demo_0"]
        env.reset()
        env.set_state(g["states"][10])
        obs = env.step(g["actions"][10]).observation
        np.testing.assert_allclose(obs["object"], g["obs/object"][11], atol=1e-6)


def test_round_trip_with_reader(demo_file):
    data = pytest.importorskip("paper_repro.core.data")
    path, _ = demo_file
    episodes = data.read_episodes(path)
    assert len(episodes) == 2
    train = data.read_episodes(path, split="train")
    assert len(train) == 1
    with h5py.File(path, "r") as f:
        np.testing.assert_array_equal(episodes[1]["actions"], f["data/demo_1/actions"][()])


@pytest.mark.parametrize("obs", ["low_dim", "image"])
def test_deterministic_bytes(obs, tmp_path):
    # over a second apart: HDF5 can stamp objects with the wall-clock second (the image
    # files' virtual next_obs datasets did), which would make the bytes, and the sha256 a
    # run records of its data, depend on when the file was written
    a, b = tmp_path / "a.hdf5", tmp_path / "b.hdf5"
    demos.collect("lift", 1, a, seed=1, obs=obs)
    time.sleep(1.1)
    demos.collect("lift", 1, b, seed=1, obs=obs)
    assert a.read_bytes() == b.read_bytes()


def test_image_demos_compressed(tmp_path):
    path = tmp_path / "img.hdf5"
    demos.collect("lift", 1, path, obs="image")
    with h5py.File(path, "r") as f:
        img = f["data/demo_0/obs/agentview_image"]
        assert img.dtype == np.uint8 and img.shape[1:] == (84, 84, 3)
        assert img.compression == "gzip"
        assert img.chunks == (min(demos.IMAGE_CHUNK_FRAMES, len(img)), 84, 84, 3)


@pytest.mark.parametrize("argv", [
    ["demos", "--task", "lift", "--episodes", "0", "--out", "x.hdf5"],
    ["demos", "--task", "lift", "--episodes", "1", "--out", "x.hdf5", "--seed", "-3"],
    ["demos", "--task", "all", "--episodes", "1", "--out", "x.hdf5"],
])
def test_cli_bad_input_exits_2(argv, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    assert cli.main(argv) == 2
    assert "error" in capsys.readouterr().err
    assert not list(tmp_path.iterdir())


@pytest.mark.parametrize("argv", [
    ["demos", "--task", "nope", "--episodes", "1", "--out", "x.hdf5"],
    ["demos", "--task", "lift", "--episodes", "1", "--out", "x.hdf5", "--obs", "depth"],
])
def test_cli_bad_choice_is_a_usage_error(argv, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit) as exit_:
        cli.main(argv)
    assert exit_.value.code == 2 and "invalid choice" in capsys.readouterr().err
    assert not list(tmp_path.iterdir())


def test_cli_writes_file(tmp_path):
    out = tmp_path / "sub" / "lift.hdf5"
    assert cli.main(["demos", "--task", "lift", "--episodes", "1", "--out", str(out)]) == 0
    assert out.exists()


def test_collect_rejects_eval_seed_range(tmp_path):
    with pytest.raises(ValueError, match="evaluation"):
        demos.collect("lift", 1, tmp_path / "x.hdf5", seed=envs.EVAL_SEED_OFFSET)


def test_cli_all_tasks_writes_one_file_each(tmp_path):
    assert cli.main(["demos", "--task", "all", "--episodes", "1", "--out", str(tmp_path)]) == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(f"{t}.hdf5" for t in envs.TASKS)


def test_crash_leaves_no_partial_file(tmp_path, monkeypatch):
    out = tmp_path / "lift.hdf5"
    out.write_bytes(b"previous")
    calls = []

    def flaky(env, expert, ep_seed):
        calls.append(ep_seed)
        if len(calls) > 1:
            raise KeyboardInterrupt
        return real(env, expert, ep_seed)

    real = demos._rollout
    monkeypatch.setattr(demos, "_rollout", flaky)
    with pytest.raises(KeyboardInterrupt):
        demos.collect("lift", 3, out)
    assert out.read_bytes() == b"previous"  # the old file is untouched
    assert sorted(p.name for p in tmp_path.iterdir()) == ["lift.hdf5"]
