"""Tests of paper_repro.config and paper_repro.train: schedules, data order, checkpoints,
caching, exact resume after SIGKILL, DDP equivalence, bad input."""

import dataclasses
import json
import os
import signal
import socket
import subprocess
import sys
import time

import h5py
import numpy as np
import pytest
import safetensors.torch
import torch
from torch.utils.data import default_collate

from paper_repro import cli, demos, losses
from paper_repro import config as cfgs
from paper_repro import train as T
from paper_repro.config import NetConfig, TrainConfig
from paper_repro.data import SequenceDataset
from paper_repro.policy import Policy

TINY_NET = NetConfig(kind="mlp", width=32, depth=1, time_dim=8)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    path = tmp_path_factory.mktemp("data") / "lift.hdf5"
    demos.collect("lift", episodes=3, out=path)
    return str(path)


def tiny(dataset, **kw) -> TrainConfig:
    base = dict(dataset=dataset, net=TINY_NET, batch_size=16, steps=20, log_every=5,
                val_every=10, val_windows=16, ckpt_every=10)
    return TrainConfig(**(base | kw))


def read_csv(path):
    import csv

    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def weights(run_dir):
    return safetensors.torch.load_file(str(run_dir / "policy" / "model.safetensors"))


# --------------------------------------------------------------------------- config


def test_presets_validate_and_round_trip():
    for preset in (*cfgs.TRAIN.values(), *cfgs.EVAL.values(), *cfgs.BENCH.values()):
        data = cfgs.to_dict(preset)
        assert cfgs.from_dict(type(preset), json.loads(json.dumps(data))) == preset
    dp = TrainConfig()  # Diffusion Policy's optimiser and EMA defaults
    assert (dp.lr, dp.betas, dp.weight_decay) == (1e-4, (0.95, 0.999), 1e-6)
    assert (dp.ema_power, dp.ema_max_decay, dp.warmup_steps) == (0.75, 0.9999, 500)


@pytest.mark.parametrize("field, value, match", [
    ("steps", 0, "steps must be >= 1"),
    ("lr", -1.0, "lr must be in"),
    ("objective", "gan", "unknown objective"),
    ("task", "juggle", "unknown task"),
    ("betas", (0.9, 1.0), r"betas\[1\]"),
    ("val_every", 7, "multiple of log_every"),
    ("n_action_steps", 16, "n_action_steps must be"),
    ("steps", 2.5, "steps must be an integer"),
    ("seed", True, "seed must be an integer"),
    ("lr", float("nan"), "lr must be in"),
])
def test_train_config_rejects_bad_values(field, value, match):
    with pytest.raises((ValueError, TypeError), match=match):
        dataclasses.replace(cfgs.TRAIN["smoke"], **{field: value})


def test_net_config_validates():
    with pytest.raises(ValueError, match="unknown net.kind"):
        NetConfig(kind="transformer")
    with pytest.raises(ValueError, match="divisible by 4"):
        TrainConfig(net=NetConfig(kind="unet1d"), horizon=10, n_action_steps=4)
    net = NetConfig(kind="unet1d", down_dims=(8, 16), n_groups=4).build(5, 16, 7)
    assert net(torch.zeros(2, 16, 5), torch.zeros(2), torch.ones(2), torch.zeros(2, 7)).shape \
        == (2, 16, 5)


def test_override_parses_nested_fields_and_rejects_unknown():
    cfg = cfgs.override(cfgs.TRAIN["smoke"], ["steps=7", "net.width=16", "objective=ddpm",
                                              "obs_keys=[\"object\"]"])
    assert (cfg.steps, cfg.net.width, cfg.objective, cfg.obs_keys) == (7, 16, "ddpm",
                                                                       ("object",))
    with pytest.raises(ValueError, match="unknown field 'stepz'"):
        cfgs.override(cfg, ["stepz=3"])
    with pytest.raises(ValueError, match="field=value"):
        cfgs.override(cfg, ["steps"])


# --------------------------------------------------------------------------- schedules


def test_learning_rate_is_diffusers_cosine_with_scaled_warmup():
    # values of diffusers' get_cosine_schedule_with_warmup(opt, 20, 200) (checked once
    # against diffusers 0.43; importing it here would cost seconds)
    cfg = dataclasses.replace(cfgs.TRAIN["smoke"], steps=200, warmup_steps=30)
    assert cfg.warmup == 20  # scaled for a short run: steps // 10
    ratios = [T.learning_rate(cfg, s) / cfg.lr for s in (0, 10, 20, 110, 199)]
    assert ratios == pytest.approx([0.0, 0.5, 1.0, 0.5, 7.6152e-5], rel=1e-4)


def test_ema_decay_is_diffusion_policys():
    # EMAModel.get_decay(step) of Diffusion Policy / diffusers (use_ema_warmup, inv_gamma 1,
    # power 0.75): 0 for the first two updates, then 1 - step ** -0.75, capped at 0.9999
    cfg = cfgs.TRAIN["full"]
    decays = [T.ema_decay(cfg, s) for s in (0, 1, 2, 10, 1000, 10**7)]
    assert decays == pytest.approx([0.0, 0.0, 0.4053964, 0.8221721, 0.9943766, 0.9999])


# --------------------------------------------------------------------------- data


def test_batch_stream_is_a_seeded_sequence_of_epoch_permutations():
    n, b = 10, 4
    stream = torch.cat([T.global_batch_indices(n, b, 3, s) for s in range(5)])  # 2 epochs
    assert sorted(stream[:n].tolist()) == list(range(n))
    assert sorted(stream[n:2 * n].tolist()) == list(range(n))
    assert not torch.equal(stream[:n], stream[n:2 * n])
    assert torch.equal(T.global_batch_indices(n, b, 3, 2), stream[8:12])
    assert not torch.equal(T.global_batch_indices(n, b, 4, 0), stream[:4])


def test_gather_windows_equals_default_collate(dataset):
    train_eps, _, keys = T.load_splits(tiny(dataset))
    ds = SequenceDataset(train_eps, keys, 2, 16, 8)
    idx = np.array([0, 3, len(ds) - 1, 7, 0])
    a, b = T.gather_windows(ds, idx), default_collate([ds[int(i)] for i in idx])
    assert torch.equal(a["action"], b["action"])
    assert all(torch.equal(a["obs"][k], b["obs"][k]) for k in keys)


# --------------------------------------------------------------------------- training


@pytest.mark.parametrize("objective", list(losses.OBJECTIVES))
def test_train_writes_metrics_policy_and_run_json(dataset, tmp_path, objective):
    cfg = tiny(dataset, objective=objective, lr=3e-3)
    run = T.train(cfg, tmp_path)
    rows = read_csv(tmp_path / T.METRICS_FILE)
    val = [f"val_{s}_{k}" for s, k in T.VAL_SAMPLERS[objective]]
    assert [int(r["step"]) for r in rows] == [0, 5, 10, 15, 20]
    assert all(r[c] for c in val for r in rows if int(r["step"]) in (0, 10, 20))
    assert float(rows[-1]["train_mse"]) < float(rows[1]["train_mse"])  # it learns
    assert not (tmp_path / T.CKPT_DIR).exists()
    saved = json.loads((tmp_path / T.RUN_FILE).read_text())
    assert saved == json.loads(json.dumps(run))
    assert saved["config"] == cfgs.to_dict(cfg) and saved["provenance"]["git_sha"]
    policy = Policy.load(tmp_path / T.POLICY_DIR)
    assert policy.objective == objective and policy.obs_shapes["object"] == (10,)


def test_image_observations_train_the_encoder_too(tmp_path):
    rng = np.random.default_rng(0)
    with h5py.File(tmp_path / "img.hdf5", "w") as f:
        for i in range(2):
            g = f.create_group(f"data/demo_{i}")
            g["actions"] = rng.uniform(-1, 1, (24, 5)).astype(np.float32)
            g["obs/object"] = rng.normal(size=(24, 10)).astype(np.float32)
            g["obs/agentview_image"] = rng.integers(0, 255, (24, 16, 16, 3), dtype=np.uint8)
        f["mask/train"], f["mask/valid"] = np.array([b"demo_0"]), np.array([b"demo_1"])
    cfg = TrainConfig(dataset=str(tmp_path / "img.hdf5"), objective="ddpm", net=TINY_NET,
                      batch_size=8, steps=2, lr=1e-2, log_every=1, val_every=2, val_windows=4)
    T.train(cfg, tmp_path / "run")
    policy = Policy.load(tmp_path / "run" / T.POLICY_DIR)
    init = T.build_policy(cfg, *T.load_splits(cfg)[::2])
    assert policy.obs_shapes["agentview_image"] == (16, 16, 3)
    enc, enc0 = policy.encoder.state_dict(), init.encoder.state_dict()
    assert enc and any(not torch.equal(enc[k], enc0[k]) for k in enc)


def test_finished_run_is_cached_and_a_different_config_refused(dataset, tmp_path):
    cfg = tiny(dataset, objective="flow_matching", steps=5, log_every=5, val_every=5)
    T.train(cfg, tmp_path)
    stamp = os.stat(tmp_path / T.RUN_FILE).st_mtime_ns
    t0 = time.perf_counter()
    T.train(cfg, tmp_path)
    assert time.perf_counter() - t0 < 1.0
    assert os.stat(tmp_path / T.RUN_FILE).st_mtime_ns == stamp
    with pytest.raises(ValueError, match="different config"):
        T.train(dataclasses.replace(cfg, seed=1), tmp_path)


def test_checkpoint_holds_no_pickle_and_restores_optimizer_state(dataset, tmp_path):
    cfg = tiny(dataset, objective="meanflow", steps=3)
    train_eps, _, keys = T.load_splits(cfg)
    policy = T.build_policy(cfg, train_eps, keys)
    opt = torch.optim.AdamW(policy.parameters(), lr=1e-3, betas=cfg.betas)
    batch = T.gather_windows(SequenceDataset(train_eps, keys, 2, 16, 8), np.arange(8))
    for _ in range(2):
        opt.zero_grad()
        policy.compute_loss(batch)[0].backward()
        opt.step()
    T.save_checkpoint(tmp_path, 2, policy, policy, opt, {"config": {}})
    assert sorted(p.name for p in tmp_path.iterdir()) == ["000000002.json",
                                                           "000000002.safetensors"]
    record, tensors = T.load_checkpoint(tmp_path)
    fresh = T.build_policy(dataclasses.replace(cfg, seed=5), train_eps, keys)
    opt2 = torch.optim.AdamW(fresh.parameters(), lr=1e-3)
    T.restore_checkpoint(record, tensors, fresh, fresh, opt2)
    assert all(torch.equal(a, b) for a, b in zip(policy.state_dict().values(),
                                                 fresh.state_dict().values(), strict=True))
    s1, s2 = opt.state_dict(), opt2.state_dict()
    assert s1["param_groups"][0]["betas"] == tuple(s2["param_groups"][0]["betas"])
    for pid, st in s1["state"].items():
        assert all(torch.equal(v, s2["state"][pid][k]) for k, v in st.items())
    (tmp_path / "000000002.safetensors").write_bytes(b"garbage")
    assert T.load_checkpoint(tmp_path) is None  # a corrupted checkpoint is never loaded


def test_sigkill_and_resume_gives_the_same_weights_as_an_uninterrupted_run(dataset,
                                                                           tmp_path):
    sets = ["objective=\"flow_matching\"", "steps=100", "ckpt_every=10", "net.width=32",
            "net.depth=1"]
    cfg = cfgs.override(cfgs.TRAIN["smoke"], [f"dataset={json.dumps(dataset)}", *sets])
    out = tmp_path / "killed"
    proc = subprocess.Popen(
        [sys.executable, "-m", "paper_repro.train", "--preset", "smoke", "--dataset", dataset,
         "--out", str(out), "--threads", "1", "--quiet", *[a for x in sets for a in ("--set", x)]],
        env=os.environ | {"MUJOCO_GL": "egl"})
    deadline = time.monotonic() + 120
    while not list((out / T.CKPT_DIR).glob("*.json")) and proc.poll() is None:
        assert time.monotonic() < deadline
        time.sleep(0.005)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert not (out / T.RUN_FILE).exists(), "the run finished before it could be killed"
    T.train(cfg, out, quiet=True)  # resumes from the checkpoint the killed process wrote
    ref = T.train(cfg, tmp_path / "ref", quiet=True)
    a, b = weights(tmp_path / "ref"), weights(out)
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    assert json.loads((out / T.RUN_FILE).read_text())["config"] == ref["config"]
    assert [r["step"] for r in read_csv(out / T.METRICS_FILE)] == [
        r["step"] for r in read_csv(tmp_path / "ref" / T.METRICS_FILE)]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_two_process_ddp_matches_one_process_on_the_same_global_batch(dataset, tmp_path):
    sets = ["meanflow", "steps=4", "batch_size=16", "lr=0.01", "net.width=32", "net.depth=1",
            "log_every=2", "val_every=2"]
    cfg = cfgs.override(cfgs.TRAIN["smoke"], [f"dataset={json.dumps(dataset)}",
                                              f"objective={json.dumps(sets[0])}", *sets[1:]])
    T.train(cfg, tmp_path / "single", quiet=True)
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nnodes=1", "--nproc_per_node=2",
           "--master_addr=127.0.0.1", f"--master_port={_free_port()}",
           "-m", "paper_repro.train", "--preset", "smoke", "--dataset", dataset,
           "--objective", "meanflow", "--out", str(tmp_path / "ddp"), "--quiet",
           *[a for s in sets[1:] for a in ("--set", s)]]
    done = subprocess.run(cmd, capture_output=True, text=True,
                          env=os.environ | {"OMP_NUM_THREADS": "1", "MUJOCO_GL": "egl"})
    assert done.returncode == 0, done.stderr[-3000:]
    run = json.loads((tmp_path / "ddp" / T.RUN_FILE).read_text())
    assert run["world_size"] == 2
    single, ddp = weights(tmp_path / "single"), weights(tmp_path / "ddp")
    init = T.build_policy(cfg, *T.load_splits(cfg)[::2]).state_dict()
    moved = max((single[k] - init[k]).abs().max().item() for k in single)
    assert moved > 1e-3  # the comparison below is not vacuous
    for k in single:
        torch.testing.assert_close(ddp[k], single[k], rtol=0, atol=1e-5)


# --------------------------------------------------------------------------- bad input


def _write_h5(path, actions, obs):
    with h5py.File(path, "w") as f:
        for i in range(2):
            g = f.create_group(f"data/demo_{i}")
            g["actions"] = actions
            for k, v in obs.items():
                g[f"obs/{k}"] = v
        f["mask/train"] = np.array([b"demo_0"])
        f["mask/valid"] = np.array([b"demo_1"])


def test_bad_datasets_are_refused_before_anything_is_written(dataset, tmp_path):
    good = np.zeros((30, 5), np.float32)
    nan = good.copy()
    nan[3, 1] = np.nan
    _write_h5(tmp_path / "nan.hdf5", nan, {"object": np.zeros((30, 10), np.float32)})
    (tmp_path / "garbage.hdf5").write_bytes(b"not hdf5 at all")
    _write_h5(tmp_path / "trunc.hdf5", good, {"object": np.zeros((30, 10), np.float32)})
    blob = (tmp_path / "trunc.hdf5").read_bytes()
    (tmp_path / "trunc.hdf5").write_bytes(blob[: len(blob) // 2])
    cases = [("missing.hdf5", FileNotFoundError, "not found"),
             ("garbage.hdf5", ValueError, "not an HDF5 file"),
             ("trunc.hdf5", ValueError, "cannot read dataset"),
             ("nan.hdf5", ValueError, "demo_0/actions contains NaN")]
    for name, err, match in cases:
        out = tmp_path / f"out_{name}"
        with pytest.raises(err, match=match):
            T.train(TrainConfig(dataset=str(tmp_path / name), net=TINY_NET, steps=2), out)
        assert not out.exists()
    with pytest.raises(ValueError, match="holds 'lift' demos but the config's task is 'can'"):
        T.train(TrainConfig(dataset=dataset, task="can", net=TINY_NET, steps=2),
                tmp_path / "out_task")
    assert not (tmp_path / "out_task").exists()
    with pytest.raises(KeyError, match="no obs key"):
        T.train(TrainConfig(dataset=str(tmp_path / "nan.hdf5"), obs_keys=("eef",), steps=2),
                tmp_path / "out_key")


def test_cli_reports_bad_input_in_one_line_with_status_2(dataset, tmp_path, capsys):
    out = tmp_path / "run"
    cases = [(["--dataset", str(tmp_path / "nope.hdf5")], "dataset not found"),
             (["--dataset", dataset, "--objective", "gan"], "unknown objective 'gan'"),
             (["--dataset", dataset, "--set", "lr=-1"], "lr must be in"),
             (["--dataset", dataset, "--set", "net.kind=rnn"], "unknown net.kind")]
    for args, message in cases:
        assert cli.main(["train", "--preset", "smoke", "--out", str(out), *args]) == 2
        err = capsys.readouterr().err.strip()
        assert message in err and len(err.splitlines()) == 1
        assert not out.exists()
