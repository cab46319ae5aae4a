"""Tests of paper_repro.evaluate: Wilson interval, batched deterministic rollouts, the
per-episode CSV and its cache, bad input."""

import csv
import json

import h5py
import numpy as np
import pytest
import torch

from paper_repro import cli, demos, envs
from paper_repro import evaluate as E
from paper_repro import train as T
from paper_repro.config import EvalConfig, NetConfig, TrainConfig

TINY_NET = NetConfig(kind="mlp", width=32, depth=1, time_dim=8)


def _train(dataset, out, objective="meanflow", **kw):
    cfg = TrainConfig(**(dict(dataset=str(dataset), objective=objective, net=TINY_NET,
                              batch_size=16, steps=4, log_every=2, val_every=2,
                              val_windows=8) | kw))
    T.train(cfg, out, quiet=True)
    return out


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("eval")
    demos.collect("lift", episodes=3, out=root / "lift.hdf5")
    return _train(root / "lift.hdf5", root / "run")


# --------------------------------------------------------------------------- Wilson


@pytest.mark.parametrize("k, n, low, high", [
    (0, 10, 0.0, 3.8416 / 13.8416),  # k = 0: upper bound z^2 / (n + z^2)
    (10, 10, 10 / 13.8416, 1.0),
    (5, 10, 0.236593, 0.763407),  # scipy.stats.binomtest(k, n).proportion_ci(
    # method='wilson') at z = 1.95996 (z = 1.96 moves them by < 1e-5)
    (50, 100, 0.403832, 0.596168),
    (81, 263, 0.255289, 0.366210),
])
def test_wilson_interval_known_values(k, n, low, high):
    assert E.wilson_interval(k, n) == pytest.approx((low, high), abs=2e-5)


def test_wilson_interval_matches_scipy_and_rejects_bad_counts():
    stats = pytest.importorskip("scipy.stats")
    for k, n in [(0, 1), (3, 7), (97, 100), (1, 1000)]:
        ci = stats.binomtest(k, n).proportion_ci(0.95, method="wilson")
        assert E.wilson_interval(k, n, z=1.959963984540054) == pytest.approx(
            (ci.low, ci.high), abs=1e-9)
    for k, n in [(-1, 5), (6, 5), (0, 0), (True, 3)]:
        with pytest.raises(ValueError):
            E.wilson_interval(k, n)


# --------------------------------------------------------------------------- rollouts


def test_batched_rollouts_are_deterministic_given_the_noise_seed(run_dir):
    policy = E.Policy.load(run_dir / "policy")
    batch = [envs.make("lift", time_limit=1.5) for _ in range(3)]
    seeds = [envs.EVAL_SEED_OFFSET + i for i in range(3)]

    def final_states(noise_seed):
        out = E.rollout_batch(policy, batch, seeds, torch.Generator().manual_seed(noise_seed))
        assert [r["episode_length"] for r in out] == [30, 30, 30]
        return np.stack([env.get_state() for env in batch])

    a, b, c = final_states(0), final_states(0), final_states(1)
    assert np.array_equal(a, b)
    assert not np.allclose(a, c)
    assert len({tuple(s.round(6)) for s in a}) == 3  # different initial states


def test_eval_writes_one_row_per_episode_and_caches(run_dir, tmp_path):
    cfg = EvalConfig(episodes=3, batch_size=2, sampler="meanflow", steps=2)
    out = tmp_path / "eval.csv"
    summary = E.evaluate(run_dir / "policy", cfg, out)
    rows = list(csv.DictReader(open(out)))
    assert len(rows) == 3 and not summary["cached"]
    assert [r["episode_seed"] for r in rows] == [str(envs.EVAL_SEED_OFFSET + i)
                                                 for i in range(3)]
    assert {r["sampler"] for r in rows} == {"meanflow"} and rows[0]["nfe"] == "2"
    assert rows[0]["git_sha"] and rows[0]["torch_threads"] and float(rows[0]["wall_time_s"]) > 0
    assert summary["env_steps"] == sum(int(r["episode_length"]) for r in rows)
    assert summary["ci_low"] <= summary["success_rate"] <= summary["ci_high"]
    again = E.evaluate(run_dir / "policy", cfg, out)
    assert again["cached"] and again["success_rate"] == summary["success_rate"]
    assert list(tmp_path.iterdir()) == [out]  # no temporary file left


def test_cli_eval_takes_the_task_from_the_run(run_dir, tmp_path, capsys):
    out = tmp_path / "hf.csv"
    argv = ["eval", "--policy", str(run_dir), "--preset", "smoke", "--episodes", "2",
            "--out", str(out), "--quiet"]
    assert cli.main(argv) == 0
    printed = capsys.readouterr().out
    assert "success " in printed and "(Wilson 95%)" in printed
    rows = list(csv.DictReader(open(out)))
    assert {r["task"] for r in rows} == {"lift"} and rows[0]["sampler"] == "hybridflow"


def test_knobs_reach_the_environments_and_cameras_follow_the_policy(tmp_path):
    demos.collect("lift", episodes=2, out=tmp_path / "img.hdf5", obs="image")
    run = _train(tmp_path / "img.hdf5", tmp_path / "run", objective="ddpm", batch_size=8,
                 steps=1, obs_keys=("agentview_image", "object"))
    cfg = EvalConfig(episodes=2, batch_size=2, knobs={"time_limit": 0.5}, seed=3)
    summary = E.evaluate(run / "policy", cfg, tmp_path / "e.csv")
    rows = list(csv.DictReader(open(tmp_path / "e.csv")))
    assert summary["env_steps"] == 20 and {r["episode_length"] for r in rows} == {"10"}
    assert rows[0]["knobs"] == '{"time_limit": 0.5}'
    with pytest.raises(ValueError, match=r"unknown knob\(s\) \['speed'\]"):
        EvalConfig(knobs={"speed": 2})


# --------------------------------------------------------------------------- bad input


def _synthetic(path, obs):
    """Two demos whose observations are ``obs`` (key -> (30, D)) and lift-like actions."""
    with h5py.File(path, "w") as f:
        for i in range(2):
            g = f.create_group(f"data/demo_{i}")
            g["actions"] = np.random.default_rng(i).uniform(-1, 1, (30, 5)).astype(np.float32)
            for k, v in obs.items():
                g[f"obs/{k}"] = v
        f["mask/train"] = np.array([b"demo_0"])
        f["mask/valid"] = np.array([b"demo_1"])
    return path


def test_bad_input_is_refused_and_leaves_no_file(run_dir, tmp_path, capsys):
    wrong_shape = _train(_synthetic(tmp_path / "a.hdf5", {"object": np.zeros((30, 3))}),
                         tmp_path / "shape")
    missing_key = _train(_synthetic(tmp_path / "b.hdf5", {"foo": np.zeros((30, 2))}),
                         tmp_path / "key")
    out = tmp_path / "x.csv"
    cases = [
        ([str(run_dir), "--sampler", "ddim"], "does not fit objective 'meanflow'"),
        ([str(run_dir), "--sampler", "meanflow", "--steps", "0"], "steps must be >= 1"),
        ([str(run_dir), "--sampler", "warp"], "unknown sampler 'warp'"),
        ([str(run_dir), "--task", "juggle"], "unknown task 'juggle'"),
        ([str(run_dir), "--alpha", "1.5"], "alpha must be in"),
        ([str(run_dir), "--knob", "gravity=2"], "unknown knob(s) ['gravity']"),
        ([str(run_dir), "--knob", "time_limit"], "--knob expects NAME=VALUE"),
        ([str(tmp_path / "nowhere")], "policy not found"),
        ([str(run_dir / "policy")], "give --task"),
        ([str(wrong_shape)], "obs['object'] must be (B, 3), got (2, 10)"),
        ([str(missing_key)], "lacks ['foo']"),
    ]
    for args, message in cases:
        argv = ["eval", "--preset", "smoke", "--episodes", "2", "--batch-size", "2",
                "--out", str(out), "--quiet", "--policy", *args]
        assert cli.main(argv) == 2, args
        err = capsys.readouterr().err.strip()
        assert message in err and len(err.splitlines()) == 1, (args, err)
        assert not out.exists()
    assert json.loads((run_dir / "run.json").read_text())["task"] == "lift"
