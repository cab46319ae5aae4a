"""Tests of paper_repro.viz.rerun: recordings are read back with rerun's own chunk reader."""

import functools
import json
import math
import shutil
import subprocess
import sys

import numpy as np
import pyarrow as pa
import pytest
import torch

from paper_repro import cli
from paper_repro.core import data, nets
from paper_repro.core.config import SamplingConfig
from paper_repro.core.policy import Policy
from paper_repro.robot import demos
from paper_repro.viz import rerun as viz

rerun_chunk = pytest.importorskip("rerun.chunk")

H, TO, TA = 8, 2, 4
KEYS = ["agentview_image", "robot0_eef_pos", "object"]
SMALL_CNN = dict(channels=(8, 8), strides=(2, 2), groups=4, num_keypoints=4, feature_dim=8)


def small_net(action_dim, horizon, cond_dim):
    return nets.ResidualMLP([horizon, action_dim], cond_dim, width=64, depth=2, time_dim=16)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    path = tmp_path_factory.mktemp("viz") / "lift.hdf5"
    demos.collect("lift", 2, path, seed=0, obs="image")
    return path


@pytest.fixture(scope="module")
def policy_dir(dataset, tmp_path_factory):
    """An untrained image + low-dim MeanFlow policy (HybridFlow sampler by default)."""
    torch.manual_seed(0)
    policy = Policy.from_dataset(data.read_episodes(dataset, KEYS), KEYS, "meanflow",
                                 chunk_horizon=H, n_obs_steps=TO, n_action_steps=TA,
                                 encoder_kwargs=SMALL_CNN, make_net=small_net)  # fmt: skip
    return policy.save(tmp_path_factory.mktemp("viz") / "policy")


def read_recording(path) -> dict[str, pa.Table]:
    """``{entity path: its rows on the step timeline, sorted by step}``."""
    batches: dict[str, list] = {}
    for chunk in rerun_chunk.RrdReader(path).store().stream():
        if viz.TIMELINE in chunk.timeline_names:
            batches.setdefault(chunk.entity_path, []).append(chunk.to_record_batch())
    return {
        entity: pa.concat_tables([pa.Table.from_batches([b]) for b in bs],
                                 promote_options="default").sort_by(viz.TIMELINE)
        for entity, bs in batches.items()
    }  # fmt: skip


def column(table: pa.Table, name: str) -> list:
    return table.column(name).to_pylist()


def test_predict_action_chunk_intermediates_are_in_raw_units(policy_dir, dataset):
    policy = Policy.load(policy_dir)
    ep = data.read_episodes(dataset, KEYS)[0]
    obs = {k: torch.as_tensor(v[None, :TO]) for k, v in ep["obs"].items()}
    out, states = policy.predict_action_chunk(obs, generator=torch.Generator().manual_seed(0),
                                              return_intermediates=True)
    assert list(states) == list(viz.HYBRIDFLOW_STAGES)
    assert torch.equal(states["x_final"], out)  # x_final is the returned chunk, unnormalised
    plain = policy.predict_action_chunk(obs, generator=torch.Generator().manual_seed(0))
    assert torch.equal(plain, out)
    _, states = policy.predict_action_chunk(obs, SamplingConfig("euler", 3),
                                            return_intermediates=True)
    assert list(states) == ["t=0.6667", "t=0.3333", "t=0"]


def test_viz_rollout_hybridflow(policy_dir, tmp_path, capsys):
    out = tmp_path / "rollout.rrd"
    steps = 10
    code = cli.main(["viz-rollout", "--policy", str(policy_dir), "--task", "lift", "--seed", "0",
                     "--out", str(out), "--max-steps", str(steps)])
    assert code == 0 and f"rerun {out}" in capsys.readouterr().out
    assert rerun_chunk.RrdReader(out).blueprints()  # the layout travels with the data
    rec = read_recording(out)
    for entity in ("cameras/agentview", "cameras/robot0_eye_in_hand", "world/robot0/eef",
                   "world/robot0/eef_path", "world/object", "world/object_path",
                   "plots/gripper/robot0/fingers"):
        assert column(rec[f"/{entity}"], viz.TIMELINE) == list(range(steps + 1)), entity
    for entity in ("plots/action/robot0", "plots/gripper/robot0/command", "world/robot0/target",
                   "plots/reward", "plots/success"):
        assert column(rec[f"/{entity}"], viz.TIMELINE) == list(range(steps)), entity
    chunk_steps = list(range(0, steps, TA))
    assert len(chunk_steps) == math.ceil(steps / TA)
    assert column(rec["/plots/latency_ms"], viz.TIMELINE) == chunk_steps
    assert all(v[0] > 0 for v in column(rec["/plots/latency_ms"], "Scalars:scalars"))
    strips = {}
    for stage in viz.HYBRIDFLOW_STAGES:
        table = rec[f"/world/chunk/{stage}"]
        assert column(table, viz.TIMELINE) == chunk_steps
        strips[stage] = np.array(column(table, "LineStrips3D:strips"))  # (chunks, 1, H, 3)
        assert strips[stage].shape == (len(chunk_steps), 1, H, 3)
    assert column(rec["/plots/refine_shift_m"], viz.TIMELINE) == chunk_steps
    shift = np.linalg.norm(strips["x_final"] - strips["x_coarse"], axis=-1).mean(axis=(1, 2))
    np.testing.assert_allclose(np.array(column(rec["/plots/refine_shift_m"], "Scalars:scalars"))
                               [:, 0], shift, rtol=1e-5)  # fmt: skip
    # the executed actions are x_final at indices To-1 .. To-1+Ta of each chunk
    targets = np.array(column(rec["/world/robot0/target"], "Points3D:positions"))[:, 0]
    executed = strips["x_final"][:, 0, TO - 1 : TO - 1 + TA].reshape(-1, 3)[:steps]
    np.testing.assert_allclose(targets, executed, atol=1e-6)
    # the eef path at the last step is every eef position of the episode
    eef = np.array(column(rec["/world/robot0/eef"], "Points3D:positions"))[:, 0]
    np.testing.assert_allclose(column(rec["/world/robot0/eef_path"], "LineStrips3D:strips")[-1][0],
                               eef, atol=1e-7)  # fmt: skip
    texts = [t[0] for t in column(rec["/log"], "TextLog:text")]  # the last is at step 10
    assert any(t.startswith("lift seed 0 (hybridflow)") for t in texts)
    assert texts[-1].startswith("failure after 10 steps") and len(texts) == 2 + len(chunk_steps)


def test_record_rollout_other_sampler_logs_every_step(policy_dir, tmp_path):
    policy = Policy.load(policy_dir)
    info = viz.record_rollout(policy, "lift", 1, tmp_path / "euler.rrd",
                              sampling=SamplingConfig("euler", 3), max_steps=5)
    assert info["sampler"] == "euler" and info["steps"] == 5 and info["chunks"] == 2
    assert info["stages"] == ["t=0.6667", "t=0.3333", "t=0"] and info["latency_ms_mean"] > 0
    rec = read_recording(tmp_path / "euler.rrd")
    stages = sorted(e for e in rec if e.startswith("/world/chunk/"))
    assert stages == [f"/world/chunk/state_{k}" for k in (1, 2, 3)]
    assert column(rec["/world/chunk/state_3"], "LineStrips3D:labels")[0] == ["t=0 robot0"]
    assert "/plots/refine_shift_m" not in rec
    assert "predict_action_chunk" not in vars(policy)  # no wrapper on the instance
    assert policy.sampling == SamplingConfig("hybridflow", 2)  # the policy's own is untouched


def test_record_rollout_is_the_evaluation_rollout(policy_dir, tmp_path):
    # the recorded episode is rollout.rollout_batch's: the same actions for the same seed
    from paper_repro.robot import envs
    from paper_repro.runs.rollout import rollout_batch

    policy = Policy.load(policy_dir)
    info = viz.record_rollout(policy, "lift", 2, tmp_path / "r.rrd", max_steps=6)
    targets = np.array(column(read_recording(tmp_path / "r.rrd")["/world/robot0/target"],
                              "Points3D:positions"))[:, 0]
    actions = []
    env = envs.make("lift", obs="image")
    out = rollout_batch(policy, [env], [envs.EVAL_SEED_OFFSET + 2],
                        torch.Generator().manual_seed(2),
                        on_step=lambda t, b, a, *_: actions.append(a[0, :3]), max_steps=6)
    assert info["steps"] == out[0]["episode_length"] == 6
    np.testing.assert_allclose(targets, np.stack(actions), atol=1e-6)


def test_viz_rollout_takes_a_training_run_and_the_sampling_flags(policy_dir, tmp_path, capsys,
                                                                  monkeypatch):
    run = tmp_path / "run"  # a training run directory: run.json + policy/
    shutil.copytree(policy_dir, run / "policy")
    (run / "run.json").write_text(json.dumps({"task": "lift"}))
    out = tmp_path / "run.rrd"
    seen, real = [], viz.record_rollout

    @functools.wraps(real)
    def spy(*args, **kwargs):
        seen.append(kwargs["sampling"])
        return real(*args, **kwargs)

    monkeypatch.setattr(viz, "record_rollout", spy)
    assert cli.main(["viz-rollout", "--policy", str(run), "--task", "lift", "--out", str(out),
                     "--refine", "meanflow", "--alpha", "0.3", "--max-steps", "2"]) == 0
    assert "2 steps, 1 chunks (hybridflow" in capsys.readouterr().out
    assert seen == [SamplingConfig(None, None, 0.3, "meanflow")]  # the flags reach the sampler
    assert "/world/chunk/x_final" in read_recording(out)
    assert cli.main(["viz-rollout", "--policy", str(run), "--task", "lift", "--out", str(out),
                     "--sampler", "euler", "--steps", "2", "--max-steps", "2"]) == 0
    assert "(euler" in capsys.readouterr().out
    assert sorted(e for e in read_recording(out) if e.startswith("/world/chunk/")) == [
        "/world/chunk/state_1", "/world/chunk/state_2"]
    for flags, message in ((["--sampler", "ddim"], "does not fit objective 'meanflow'"),
                           (["--alpha", "1.5"], "sampling.alpha must be in")):
        bad = tmp_path / "bad.rrd"
        assert cli.main(["viz-rollout", "--policy", str(run), "--task", "lift",
                         "--out", str(bad), *flags]) == 2
        assert message in capsys.readouterr().err
        assert not bad.exists()
    with pytest.raises(SystemExit) as exit_:  # a flag outside its choices: argparse's error
        cli.main(["viz-rollout", "--policy", str(run), "--out", str(tmp_path / "bad.rrd"),
                  "--refine", "bogus"])
    assert exit_.value.code == 2 and "invalid choice: 'bogus'" in capsys.readouterr().err


def test_viz_dataset(dataset, tmp_path, capsys):
    out = tmp_path / "demo.rrd"
    assert cli.main(["viz-dataset", "--dataset", str(dataset), "--episode", "1",
                     "--out", str(out)]) == 0  # fmt: skip
    assert "lift demo_1" in capsys.readouterr().out
    ep = data.read_episodes(dataset)[1]
    n = len(ep["actions"])
    rec = read_recording(out)
    for entity in ("cameras/agentview", "cameras/robot0_eye_in_hand", "world/robot0/eef",
                   "world/object", "plots/action/robot0", "plots/reward"):
        assert column(rec[f"/{entity}"], viz.TIMELINE) == list(range(n)), entity
    assert not any(e.startswith("/world/chunk") for e in rec)
    np.testing.assert_allclose(column(rec["/plots/action/robot0"], "Scalars:scalars"),
                               ep["actions"], atol=1e-6)
    np.testing.assert_allclose(column(rec["/world/object_path"], "LineStrips3D:strips")[-1][0],
                               ep["obs"]["object"][:, :3], atol=1e-7)
    info = viz.record_dataset_episode(dataset, 0, tmp_path / "demo0.rrd")
    assert info["task"] == "lift"
    assert info["steps"] == len(data.read_episodes(dataset)[0]["actions"])


def test_bad_input(dataset, policy_dir, tmp_path, capsys):
    out = tmp_path / "bad.rrd"
    assert cli.main(["viz-dataset", "--dataset", str(dataset), "--episode", "7",
                     "--out", str(out)]) == 2  # fmt: skip
    assert "no data/demo_7 (2 demos" in capsys.readouterr().err
    policy = Policy.load(policy_dir)
    with pytest.raises(ValueError, match="action_dim 5, task 'transport' has 10"):
        viz.record_rollout(policy, "transport", 0, out)
    with pytest.raises(ValueError, match="does not fit objective 'meanflow'"):
        viz.record_rollout(policy, "lift", 0, out, sampling=SamplingConfig("ddim"))
    with pytest.raises(ValueError, match="max_steps"):
        viz.record_rollout(policy, "lift", 0, out, max_steps=0)
    with pytest.raises(ValueError, match="alpha"):
        viz.record_rollout(policy, "lift", 0, out, sampling=SamplingConfig(alpha=2.0))
    with pytest.raises(TypeError, match="sampling must be a config.SamplingConfig"):
        viz.record_rollout(policy, "lift", 0, out, sampling="euler")
    assert not out.exists()


def test_an_error_mid_recording_leaves_no_partial_file(policy_dir, tmp_path, monkeypatch):
    out = tmp_path / "partial.rrd"

    def fail(*args, **kwargs):
        assert out.exists()  # the recording is open when the first chunk is logged
        raise ValueError("boom")

    monkeypatch.setattr(viz, "_log_chunk", fail)
    with pytest.raises(ValueError, match="boom"):
        viz.record_rollout(Policy.load(policy_dir), "lift", 0, out, max_steps=2)
    assert not out.exists()


def test_rerun_is_optional(monkeypatch):
    code = ("import sys, paper_repro.core.policy, paper_repro.core.data, paper_repro.viz.rerun, "
            "paper_repro.cli as c; c.build_parser(); assert 'rerun' not in sys.modules")
    subprocess.run([sys.executable, "-c", code], check=True)
    monkeypatch.setitem(sys.modules, "rerun", None)  # makes `import rerun` fail
    with pytest.raises(ImportError, match="pip install rerun-sdk"):
        viz.record_dataset_episode("unused.hdf5", 0, "unused.rrd")


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_record_rollout_on_cuda(policy_dir, tmp_path):
    policy = Policy.load(policy_dir, device="cuda")
    info = viz.record_rollout(policy, "lift", 0, tmp_path / "cuda.rrd", max_steps=3)
    assert info["chunks"] == 1 and info["stages"] == list(viz.HYBRIDFLOW_STAGES)
