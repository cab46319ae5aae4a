"""Tests of paper_repro.core.policy: losses, sampling, receding horizon, checkpoints."""

import hashlib
import json
import pickle

import numpy as np
import pytest
import torch
from torch import nn

from paper_repro.core import losses, nets, samplers
from paper_repro.core.config import SamplingConfig
from paper_repro.core.data import Normalizer, SequenceDataset
from paper_repro.core.encoders import default_encoder
from paper_repro.core.policy import Policy

H, TO, TA, DA = 8, 2, 4, 2
SMALL_CNN = dict(channels=(8, 8), strides=(2, 2), groups=4, num_keypoints=4, feature_dim=8)


def small_net(action_dim, horizon, cond_dim):
    return nets.ResidualMLP([horizon, action_dim], cond_dim, width=64, depth=2, time_dim=16)


def episodes(n=4, length=24, image=False):
    """Actions are a smooth function of a 2-d state; optional 12x12 camera."""
    rng = np.random.default_rng(0)
    out = []
    for i in range(n):
        s = np.linspace(0, 1, length, dtype=np.float32)
        state = np.stack([s, np.full(length, i / n, np.float32)], axis=1)
        actions = np.stack([np.sin(3 * s) * 2 + 5, np.cos(3 * s) + i / n], axis=1)
        obs = {"robot0_eef_pos": state}
        if image:
            obs["agentview_image"] = rng.integers(0, 255, (length, 12, 12, 3), dtype=np.uint8)
        out.append({"name": f"demo_{i}", "obs": obs, "actions": actions.astype(np.float32)})
    return out


def make_policy(objective="meanflow", image=False, **kwargs):
    torch.manual_seed(0)
    keys = ["robot0_eef_pos"] + (["agentview_image"] if image else [])
    return Policy.from_dataset(
        episodes(image=image), keys, objective, chunk_horizon=H, n_obs_steps=TO,
        n_action_steps=TA,
        encoder_kwargs=SMALL_CNN if image else None, make_net=small_net, **kwargs,
    )  # fmt: skip


def obs_batch(b=3, image=False):
    ds = SequenceDataset(episodes(image=image), ["robot0_eef_pos"] + (["agentview_image"] * image),
                         n_obs_steps=TO, horizon=H, n_action_steps=TA)  # fmt: skip
    return {k: torch.stack([ds[5 * i]["obs"][k] for i in range(b)]) for k in ds.obs_keys}


class EchoNet(nn.Module):
    """``u(z, r, t, cond) = z``."""

    def forward(self, z, r, t, cond):
        return z


class CountingNet(nn.Module):
    """Wraps a network and counts its forward calls."""

    def __init__(self, net):
        super().__init__()
        self.inner, self.calls, self.config = net, 0, net.config

    def forward(self, z, r, t, cond):
        self.calls += 1
        return self.inner(z, r, t, cond)


# ---------------------------------------------------------------------------- training


def reflow_error(policy, batch):
    """Instantaneous-velocity (r = t) error at fixed times and noise."""
    obs, _ = policy._check_obs(batch["obs"], TO)
    with torch.no_grad():
        cond = policy.encoder(policy.normalizer.normalize_obs(obs))
        x = policy.normalizer.normalize("action", batch["action"])
        gen = torch.Generator().manual_seed(0)
        return losses.flow_matching_loss(policy.net, x, cond, generator=gen)[0].item()


@pytest.mark.parametrize("objective", ["meanflow", "flow_matching", "ddpm", "shortcut"])
def test_compute_loss_decreases(objective):
    policy = make_policy(objective)
    ds = SequenceDataset(episodes(), ["robot0_eef_pos"], n_obs_steps=TO, horizon=H,
                         n_action_steps=TA)  # fmt: skip
    loader = torch.utils.data.DataLoader(ds, 32, shuffle=True, generator=torch.Generator())
    batch = next(iter(loader))
    opt = torch.optim.Adam(policy.parameters(), lr=3e-3)
    before = reflow_error(policy, batch)
    history = []
    for _ in range(30):
        loss, metrics = policy.compute_loss(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
        history.append(metrics["loss"])
    first, last = np.mean(history[:6]), np.mean(history[-6:])
    assert last < first
    if objective == "meanflow":
        # the adaptive weight keeps the loss near 1 while err >> c (it is ~ 1 - c / err);
        # the r = t part of the objective is plain flow matching and must improve clearly
        assert reflow_error(policy, batch) < 0.8 * before
    else:
        assert last < 0.7 * first


def test_compute_loss_with_images():
    policy = make_policy("flow_matching", image=True)
    action = torch.zeros(3, H, DA)
    loss, metrics = policy.compute_loss({"obs": obs_batch(3, image=True), "action": action})
    loss.backward()
    assert torch.isfinite(loss) and "loss" in metrics
    assert policy.encoder.cameras["agentview_image"][0].weight.grad is not None


# ---------------------------------------------------------------------------- sampling


def test_predict_shapes_determinism_and_units():
    policy = make_policy("ddpm")
    obs = obs_batch(3)
    a = policy.predict_action_chunk(obs, generator=torch.Generator().manual_seed(1))
    b = policy.predict_action_chunk(obs, generator=torch.Generator().manual_seed(1))
    c = policy.predict_action_chunk(obs, generator=torch.Generator().manual_seed(2))
    assert a.shape == (3, H, DA) and torch.equal(a, b) and not torch.equal(a, c)
    # DDIM clips the normalised sample to [-1, 1]: raw actions stay in the data's range
    lo, hi = policy.normalizer.fields["action"].min, policy.normalizer.fields["action"].max
    assert (a >= lo - 1e-4).all() and (a <= hi + 1e-4).all() and (a[..., 0] > 2.5).all()


def test_predict_unnormalises_exactly():
    # u(z1, 0, 1) = z1 makes the one-step MeanFlow sample x = 0, the middle of the range
    policy = make_policy("meanflow", sampling=SamplingConfig("meanflow", 1))
    policy.net = EchoNet()
    out = policy.predict_action_chunk(obs_batch(2))
    field = policy.normalizer.fields["action"]
    assert torch.allclose(out, ((field.min + field.max) / 2).expand(2, H, DA), atol=1e-5)


def test_hybridflow_calls_the_network_twice_and_steps_follow_the_sampler():
    policy = make_policy("meanflow")
    policy.net = CountingNet(policy.net)
    policy.predict_action_chunk(obs_batch(2))
    assert policy.sampling.sampler == "hybridflow"
    assert policy.net.calls == samplers.nfe("hybridflow") == policy.sampling.nfe == 2
    policy = make_policy("meanflow", sampling=SamplingConfig("meanflow", 4))
    policy.net = CountingNet(policy.net)
    policy.predict_action_chunk(obs_batch(2))
    assert policy.net.calls == 4
    policy.predict_action_chunk(obs_batch(2), SamplingConfig("euler"))  # euler's own default
    assert policy.net.calls == 4 + samplers.default_steps("euler")
    assert policy.sampling == SamplingConfig("meanflow", 4)  # a call's sampling is not kept


def test_default_samplers_and_invalid_pairing():
    assert make_policy("flow_matching").sampling == SamplingConfig("euler", 16)
    assert make_policy("shortcut").sampling == SamplingConfig("shortcut", 4)
    assert make_policy("meanflow").sampling == SamplingConfig("hybridflow", 2, 0.15, "reflow")
    assert make_policy("ddpm", sampling=SamplingConfig(steps=8)).sampling == SamplingConfig(
        "ddim", 8)  # the objective's default sampler at the given steps
    for name, spec in losses.OBJECTIVES.items():
        assert make_policy(name).sampling.sampler == spec.default_sampler
    with pytest.raises(ValueError, match=r"'hybridflow' does not fit objective 'ddpm'.*'ddim'"):
        make_policy("ddpm", sampling=SamplingConfig("hybridflow"))
    with pytest.raises(ValueError, match="alpha"):
        make_policy("meanflow", sampling=SamplingConfig(alpha=1.5))
    with pytest.raises(ValueError, match="refine"):
        make_policy("meanflow", sampling=SamplingConfig(refine="bogus"))
    with pytest.raises(TypeError, match="sampling must be a config.SamplingConfig"):
        make_policy("meanflow", sampling={"sampler": "meanflow"})
    policy = make_policy("flow_matching")
    with pytest.raises(ValueError, match=r"valid: \['euler'\]"):
        policy.predict_action_chunk(obs_batch(1), SamplingConfig("meanflow"))
    with pytest.raises(ValueError, match="ddim steps must be an integer in"):
        make_policy("ddpm").predict_action_chunk(obs_batch(1), SamplingConfig("ddim", 101))


def test_predict_returns_intermediates_in_raw_units():
    policy = make_policy("meanflow")
    obs = obs_batch(2)
    out, states = policy.predict_action_chunk(obs, generator=torch.Generator().manual_seed(0),
                                              return_intermediates=True)
    assert list(states) == ["x_coarse", "z_refine", "x_final"]
    assert torch.equal(states["x_final"], out)  # x_final is the returned chunk, unnormalised
    plain = policy.predict_action_chunk(obs, generator=torch.Generator().manual_seed(0))
    assert torch.equal(plain, out)
    # the states are the sampler's, unnormalised: recompute them from the same noise
    with torch.no_grad():
        cond = policy.encoder(policy.normalizer.normalize_obs(obs))
        z1 = torch.randn((2, H, DA), generator=torch.Generator().manual_seed(0))
        _, ref = samplers.hybridflow(policy.net, z1, cond, return_intermediates=True)
    for label, z in ref.items():
        torch.testing.assert_close(states[label], policy.normalizer.unnormalize("action", z))
    _, states = policy.predict_action_chunk(obs, SamplingConfig("euler", 3),
                                            return_intermediates=True)
    assert list(states) == ["t=0.6667", "t=0.3333", "t=0"]
    assert all(z.shape == (2, H, DA) for z in states.values())


def test_select_action_returns_the_chunks_intermediates():
    policy = make_policy("meanflow")
    got = []
    for step in range(TA + 1):
        obs = {"robot0_eef_pos": np.full((2, 2), step, np.float32)}
        action, states = policy.select_action(obs, return_intermediates=True)
        assert action.shape == (2, DA)
        got.append(states)
    # a chunk (with its states) is predicted at steps 0 and TA, none in between
    assert [s is None for s in got] == [False] + [True] * (TA - 1) + [False]
    assert list(got[0]) == ["x_coarse", "z_refine", "x_final"]
    np.testing.assert_allclose(action, got[TA]["x_final"][:, TO - 1].numpy(), rtol=1e-6)
    policy.reset()
    _, states = policy.select_action({"robot0_eef_pos": np.zeros(2, np.float32)},
                                     sampling=SamplingConfig("euler", 2),
                                     return_intermediates=True)
    assert list(states) == ["t=0.5", "t=0"]


def test_bad_observations():
    policy = make_policy("flow_matching")
    obs = obs_batch(2)
    with pytest.raises(ValueError, match="lacks keys"):
        policy.predict_action_chunk({})
    with pytest.raises(ValueError, match=r"must be \(B, 2, 2\)"):
        policy.predict_action_chunk({"robot0_eef_pos": obs["robot0_eef_pos"][:, :1]})
    bad = obs["robot0_eef_pos"].clone()
    bad[0, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        policy.predict_action_chunk({"robot0_eef_pos": bad})


def multikey_policy(objective="meanflow", **kwargs):
    """Three low-dim keys (the fused normalisation and its one finiteness check)."""
    rng = np.random.default_rng(0)
    dims = {"robot0_eef_pos": 3, "robot0_eef_quat": 4, "object": 5}
    eps = [{"name": f"demo_{i}", "obs": {k: rng.normal(size=(24, d)).astype(np.float32)
                                         for k, d in dims.items()},
            "actions": rng.normal(size=(24, DA)).astype(np.float32)} for i in range(3)]
    torch.manual_seed(0)
    policy = Policy.from_dataset(eps, list(dims), objective, chunk_horizon=H, n_obs_steps=TO,
                                 n_action_steps=TA, make_net=small_net, **kwargs)
    obs = {k: torch.zeros(2, TO, d) for k, d in dims.items()}
    return policy, obs


@pytest.mark.parametrize("key", ["robot0_eef_pos", "robot0_eef_quat", "object"])
@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")])
def test_non_finite_observation_names_its_key(key, bad):
    # predict_action_chunk checks finiteness once on the normalised concatenation of the
    # low-dim keys (issue 17); the error still names the key
    policy, obs = multikey_policy()
    obs[key][1, 0, -1] = bad
    with pytest.raises(ValueError, match=rf"^obs\['{key}'\] contains NaN or inf$"):
        policy.predict_action_chunk(obs)
    with pytest.raises(ValueError, match=rf"^obs\['{key}'\] contains NaN or inf$"):
        policy.compute_loss({"obs": obs, "action": torch.zeros(2, H, DA)})
    # the first bad key is named when several are bad
    obs["object"][0, 1, 0] = bad
    first = min(key, "object", key=list(policy.obs_shapes).index)
    with pytest.raises(ValueError, match=rf"obs\['{first}'\]"):
        policy.predict_action_chunk(obs)


def test_observation_that_overflows_float32_once_normalised():
    policy, obs = multikey_policy()
    obs = {k: v.double() for k, v in obs.items()}
    obs["robot0_eef_quat"][0, 1, 2] = 1e300  # finite in float64, inf in float32
    with pytest.raises(ValueError, match=r"obs\['robot0_eef_quat'\] is finite but overflows"):
        policy.predict_action_chunk(obs)
    with pytest.raises(ValueError, match=r"obs\['robot0_eef_quat'\] is finite but overflows"):
        policy.compute_loss({"obs": obs, "action": torch.zeros(2, H, DA)})


def test_finite_observations_whose_sum_overflows_are_accepted():
    # the one-reduction check is a sum: when only the sum overflows, the keys are finite
    policy, obs = multikey_policy()
    obs = {k: torch.full_like(v, 3e38) for k, v in obs.items()}
    checked, _ = policy._check_obs(obs, TO, finite=False)
    with torch.inference_mode():
        cond = policy._encode(checked)
        ref = policy.encoder(policy.normalizer.normalize_obs(checked))
    assert torch.isinf(cond.sum()) and torch.isfinite(cond).all() and torch.equal(cond, ref)


def test_non_finite_float_image_names_its_key():
    policy = make_policy("meanflow", image=True)
    obs = obs_batch(2, image=True)
    obs["agentview_image"] = obs["agentview_image"].float()
    policy.predict_action_chunk(obs)  # float images are fine
    obs["agentview_image"][1, 1, 3, 4, 0] = float("nan")
    with pytest.raises(ValueError, match=r"^obs\['agentview_image'\] contains NaN or inf$"):
        policy.predict_action_chunk(obs)
    obs["agentview_image"][1, 1, 3, 4, 0] = 0.0
    obs["robot0_eef_pos"][0, 0, 1] = float("inf")
    with pytest.raises(ValueError, match=r"^obs\['robot0_eef_pos'\] contains NaN or inf$"):
        policy.predict_action_chunk(obs)


def test_select_action_checks_every_observation():
    # every call checks its observation, also the calls that predict no chunk
    policy, _ = multikey_policy()
    good = {k: np.zeros(shape, np.float32) for k, shape in policy.obs_shapes.items()}
    for _ in range(TA + 1):
        for key in policy.obs_shapes:
            bad = {k: v.copy() for k, v in good.items()}
            bad[key][-1] = float("nan")
            with pytest.raises(ValueError, match=rf"^obs\['{key}'\] contains NaN or inf$"):
                policy.select_action(bad)
        with pytest.raises(ValueError, match=r"obs\['object'\] must be \(B, 5\)"):
            policy.select_action({**good, "object": np.zeros(4, np.float32)})
        with pytest.raises(ValueError, match="lacks keys"):
            policy.select_action({k: v for k, v in good.items() if k != "object"})
        assert policy.select_action(good).shape == (DA,)  # the bad calls changed nothing


class NaNNet(nn.Module):
    def __init__(self, config):
        super().__init__()
        self.config = config

    def forward(self, z, r, t, cond):
        return z * float("nan")


@pytest.mark.parametrize("objective, sampling", [
    ("meanflow", None), ("meanflow", SamplingConfig("meanflow", 2)), ("ddpm", None),
    ("flow_matching", None), ("shortcut", None),
    ("meanflow", SamplingConfig("meanflow_printed", 2))])
def test_network_nan_still_raises_through_the_policy(objective, sampling):
    policy, obs = multikey_policy(objective)
    policy.net = NaNNet(policy.net.config)
    with pytest.raises(FloatingPointError, match="the network produced NaN or inf"):
        policy.predict_action_chunk(obs, sampling)


# ---------------------------------------------------------------------------- receding horizon


def test_select_action_queue_and_history(monkeypatch):
    policy = make_policy("flow_matching")
    seen = []

    def fake_predict(obs, sampling=None, generator=None, return_intermediates=False):
        seen.append(obs["robot0_eef_pos"].clone())
        base = 100 * len(seen)
        return (base + torch.arange(H, dtype=torch.float32))[None, :, None].expand(1, H, DA)

    monkeypatch.setattr(policy, "predict_action_chunk", fake_predict)
    actions = [policy.select_action({"robot0_eef_pos": np.array([t, 0.0])})[0] for t in range(9)]
    # one chunk per TA steps; executed actions are chunk[TO-1 : TO-1+TA]
    assert len(seen) == 3
    assert actions == [101, 102, 103, 104, 201, 202, 203, 204, 301]
    assert seen[0][0, :, 0].tolist() == [0, 0]  # first observation repeated
    assert seen[1][0, :, 0].tolist() == [3, 4]  # the last TO observations
    policy.reset()
    policy.select_action({"robot0_eef_pos": np.array([7.0, 0.0])})
    assert len(seen) == 4 and seen[3][0, :, 0].tolist() == [7, 7]


def test_select_action_batched_calls_network_once_per_chunk():
    policy = make_policy("meanflow")
    policy.net = CountingNet(policy.net)
    n_env = 3
    for step in range(2 * TA):
        obs = {"robot0_eef_pos": np.full((n_env, 2), step, np.float32), "extra": 0}
        action = policy.select_action(obs)
        assert action.shape == (n_env, DA) and action.dtype == np.float32
    assert policy.net.calls == 2 * 2  # two chunks, hybridflow = 2 NFE each
    with pytest.raises(ValueError, match="reset"):
        policy.select_action({"robot0_eef_pos": np.zeros((2, 2), np.float32)})
    policy.reset()
    assert policy.select_action({"robot0_eef_pos": np.zeros(2, np.float32)}).shape == (DA,)


# ---------------------------------------------------------------------------- checkpoints


@pytest.mark.parametrize("image", [False, True])
def test_save_load_round_trip(tmp_path, image):
    policy = make_policy("meanflow", image=image, sampling=SamplingConfig(alpha=0.2))
    obs = obs_batch(2, image=image)
    policy.save(tmp_path / "ckpt")
    assert sorted(p.name for p in (tmp_path / "ckpt").iterdir()) == [
        "config.json",
        "model.safetensors",
    ]
    loaded = Policy.load(tmp_path / "ckpt")
    assert loaded.sampling.alpha == 0.2 and loaded.sampling.sampler == "hybridflow"
    assert loaded.sampling == policy.sampling and loaded.chunk_horizon == H
    saved = json.loads((tmp_path / "ckpt" / "config.json").read_text())
    assert saved["chunk_horizon"] == H and "horizon" not in saved
    assert saved["sampling"] == {"sampler": "hybridflow", "steps": 2, "alpha": 0.2,
                                 "refine": "reflow"}
    assert isinstance(loaded.normalizer, Normalizer)
    for p in (policy, loaded):
        p.eval()
    a = policy.predict_action_chunk(obs, generator=torch.Generator().manual_seed(0))
    b = loaded.predict_action_chunk(obs, generator=torch.Generator().manual_seed(0))
    assert torch.equal(a, b)
    policy.save(tmp_path / "ckpt")  # overwriting an existing checkpoint works


def test_load_never_unpickles(tmp_path, monkeypatch):
    make_policy("ddpm").save(tmp_path)

    def forbidden(*args, **kwargs):
        raise AssertionError("unpickling is forbidden")

    for name in ("load", "loads", "Unpickler"):
        monkeypatch.setattr(pickle, name, forbidden)
    monkeypatch.setattr(torch, "load", forbidden)
    assert Policy.load(tmp_path).objective == "ddpm"


def test_corrupted_and_mismatched_checkpoints(tmp_path):
    make_policy("flow_matching").save(tmp_path)
    weights, config = tmp_path / "model.safetensors", tmp_path / "config.json"
    good_weights, good_config = weights.read_bytes(), config.read_text()

    weights.write_bytes(good_weights[:-10])
    with pytest.raises(ValueError, match="sha256"):
        Policy.load(tmp_path)

    weights.write_bytes(b"\x00" * 64)  # unreadable, checksum updated to match
    cfg = json.loads(good_config)
    cfg["weights_sha256"] = "0" * 64
    config.write_text(json.dumps(cfg))
    with pytest.raises(ValueError, match="edited after it was saved"):  # model_sha256
        Policy.load(tmp_path)
    cfg.pop("model_sha256")  # the deeper checks, as on a file saved before model_sha256
    cfg["weights_sha256"] = hashlib.sha256(b"\x00" * 64).hexdigest()
    config.write_text(json.dumps(cfg))
    with pytest.raises(ValueError, match="not a readable safetensors file"):
        Policy.load(tmp_path)

    weights.write_bytes(good_weights)
    cfg = json.loads(good_config)
    cfg.pop("model_sha256")
    cfg["net"]["width"] = 32  # config no longer describes the stored tensors
    config.write_text(json.dumps(cfg))
    with pytest.raises(ValueError, match="shape mismatch"):
        Policy.load(tmp_path)

    config.write_text("{not json")
    with pytest.raises(ValueError, match="not valid JSON"):
        Policy.load(tmp_path)
    config.write_text(json.dumps({"format": "something else"}))
    with pytest.raises(ValueError, match="not a paper_repro.policy"):
        Policy.load(tmp_path)
    weights.unlink()
    with pytest.raises(FileNotFoundError, match="model.safetensors"):
        Policy.load(tmp_path)


def test_old_style_config_json_still_loads(tmp_path):
    # a checkpoint written before the renames: "horizon" and "sampler" (a dict of the old
    # sampler, steps, alpha, refine keyword arguments) instead of "chunk_horizon", "sampling"
    policy = make_policy("meanflow", sampling=SamplingConfig("meanflow", 2))
    policy.save(tmp_path)
    config = json.loads((tmp_path / "config.json").read_text())
    old = {("horizon" if k == "chunk_horizon" else "sampler" if k == "sampling" else k): v
           for k, v in config.items()}
    old["sampler"] = {"sampler": "meanflow", "steps": 2, "alpha": 0.15, "refine": "reflow"}
    old.pop("model_sha256")  # written before it, too
    assert "chunk_horizon" not in old and "sampling" not in old
    (tmp_path / "config.json").write_text(json.dumps(old, indent=2))
    loaded = Policy.load(tmp_path)
    assert loaded.chunk_horizon == H and loaded.sampling == SamplingConfig("meanflow", 2)
    obs = obs_batch(2)
    a = policy.predict_action_chunk(obs, generator=torch.Generator().manual_seed(0))
    b = loaded.predict_action_chunk(obs, generator=torch.Generator().manual_seed(0))
    assert torch.equal(a, b)


def test_default_network_is_used():
    eps = episodes()
    policy = Policy.from_dataset(eps, ["robot0_eef_pos"], "flow_matching")
    assert policy.net.config == nets.default_network(DA, 16, TO * 2).config
    assert default_encoder({"robot0_eef_pos": (2,)}).config == policy.encoder.config


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda(tmp_path):
    policy = make_policy("meanflow", image=True).cuda()
    obs = obs_batch(2, image=True)
    loss, _ = policy.compute_loss({"obs": obs, "action": torch.zeros(2, H, DA)})
    out = policy.predict_action_chunk(obs, generator=torch.Generator("cuda").manual_seed(0))
    assert out.is_cuda and torch.isfinite(loss)
    policy.save(tmp_path)
    assert Policy.load(tmp_path, device="cuda").device.type == "cuda"
