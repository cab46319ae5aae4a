"""The fast paths compute what the reference computes (issue 8).

``net.jvp`` (the networks' tangent-carrying forward, used by ``losses.meanflow_dudt``) against
``torch.func.jvp`` in float64 for both networks, with and without cond; the MeanFlow target
and the loss gradients with either JVP; the Mish tangent rule at extreme inputs.

Issue 17: ``Policy.predict_action_chunk``'s inference path (the fused normalisation of the
low-dim keys, ``LowDimEncoder.encode_concat``, ``samplers._sample`` without re-checking its
own noise and cond, the cached time tensors and normalizer concatenations) against the
reference route through the public, validating functions, bit for bit.
"""

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from paper_repro.core import losses, nets, samplers
from paper_repro.core.config import SamplingConfig
from paper_repro.core.encoders import KeypointNet, KeypointNetConfig
from paper_repro.core.policy import Policy, runs_no_hooks
from paper_repro.robot import features

H, DA, COND = 8, 3, 5


def make(kind: str, cond_dim: int, dtype=torch.float64):
    torch.manual_seed(0)
    if kind == "unet":  # two levels, GroupNorm with 4 groups, a skip conv and an up-sampler
        net = nets.ConditionalUnet1D(DA, cond_dim, down_dims=(16, 32), time_dim=8, n_groups=4)
    elif kind == "unet_default":
        net = nets.default_network(DA, H, cond_dim)
    else:
        net = nets.ResidualMLP([H, DA], cond_dim, width=32, depth=2, time_dim=8)
    # non-trivial norm affine parameters (they start at 1 and 0)
    with torch.no_grad():
        for m in net.modules():
            if isinstance(m, torch.nn.GroupNorm | torch.nn.LayerNorm):
                m.weight.normal_(1.0, 0.3)
                m.bias.normal_(0.0, 0.3)
    return net.to(dtype)


def inputs(b: int, cond_dim: int, dtype=torch.float64):
    g = torch.Generator().manual_seed(1)
    z = torch.randn(b, H, DA, generator=g, dtype=dtype)
    t = torch.rand(b, generator=g, dtype=dtype)
    r = t * torch.rand(b, generator=g, dtype=dtype)
    cond = torch.randn(b, cond_dim, generator=g, dtype=dtype) if cond_dim else None
    return z, r, t, cond, g


def plain(net):
    """The same network as a bare function: no ``jvp``, so losses use ``torch.func.jvp``."""
    return lambda z, r, t, cond: net(z, r, t, cond)


@pytest.mark.parametrize("kind", ["unet", "unet_default", "mlp"])
@pytest.mark.parametrize("cond_dim", [0, COND])
def test_net_jvp_equals_torch_func_jvp(kind, cond_dim):
    net = make(kind, cond_dim)
    z, r, t, cond, g = inputs(4, cond_dim)
    dz = torch.randn(z.shape, generator=g, dtype=z.dtype)
    dr, dt = torch.randn(4, generator=g, dtype=z.dtype), torch.randn(4, generator=g, dtype=z.dtype)
    with torch.no_grad():
        u_ref, du_ref = torch.func.jvp(lambda a, b, c: net(a, b, c, cond), (z, r, t), (dz, dr, dt))
        u, du = net.jvp(z, r, t, cond, dz, dr, dt)
    assert du_ref.abs().max() > 1e-3  # a non-trivial derivative
    torch.testing.assert_close(u, u_ref, atol=1e-12, rtol=1e-10)
    torch.testing.assert_close(du, du_ref, atol=1e-11 * du_ref.abs().max().item(), rtol=1e-10)


@pytest.mark.parametrize("kind", ["unet", "mlp"])
def test_net_jvp_float32_close_to_torch_func_jvp(kind):
    net = make(kind, COND, torch.float32)
    z, r, t, cond, g = inputs(6, COND, torch.float32)
    v = torch.randn(z.shape, generator=g)
    zero, one = torch.zeros_like(r), torch.ones_like(t)
    with torch.no_grad():
        _, ref = torch.func.jvp(lambda a, b, c: net(a, b, c, cond), (z, r, t), (v, zero, one))
        _, du = net.jvp(z, r, t, cond, v, zero, one)
    torch.testing.assert_close(du, ref, atol=1e-5 * ref.abs().max().item(), rtol=1e-4)


@pytest.mark.parametrize("kind", ["unet", "mlp"])
@pytest.mark.parametrize("cond_dim", [0, COND])
def test_meanflow_dudt_and_loss_gradients_equal_the_reference(kind, cond_dim):
    net = make(kind, cond_dim)
    x, r, t, cond, g = inputs(8, cond_dim)
    r[::2] = t[::2]  # half the rows with r = t: skipped by both paths
    e = torch.randn(x.shape, generator=g, dtype=x.dtype)
    tb = t.view(-1, 1, 1)
    z, v = (1 - tb) * x + tb * e, e - x
    fast = losses.meanflow_dudt(net, z, r, t, cond, v)
    ref = losses.meanflow_dudt(plain(net), z, r, t, cond, v)
    torch.testing.assert_close(fast, ref, atol=1e-11 * ref.abs().max().item(), rtol=1e-10)
    assert torch.all(fast[::2] == 0) and torch.all(fast[1::2].abs().amax((1, 2)) > 0)

    grads = []
    for model in (net, plain(net)):
        net.zero_grad()
        loss, _ = losses.meanflow_loss(model, x, cond, r=r, t=t, noise=e)
        loss.backward()
        grads.append({k: p.grad.clone() for k, p in net.named_parameters()})
    for k, g_ref in grads[1].items():
        torch.testing.assert_close(grads[0][k], g_ref, atol=1e-10 * g_ref.abs().max().item(),
                                   rtol=1e-9, msg=k)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_mish_tangent_rule_at_extreme_inputs(dtype):
    x = torch.tensor([-1e4, -100.0, -30.0, -5.0, -1e-3, 0.0, 1e-3, 0.7, 5.0, 19.9, 20.1, 50.0,
                      1e4], dtype=dtype)
    dx = torch.linspace(-2, 2, len(x), dtype=dtype)
    ref_y, ref_dy = torch.func.jvp(F.mish, (x,), (dx,))
    y, dy = nets._mish_jvp(x, dx)
    eps = torch.finfo(dtype).eps
    torch.testing.assert_close(y, ref_y, atol=4 * eps, rtol=8 * eps)
    torch.testing.assert_close(dy, ref_dy, atol=8 * eps, rtol=16 * eps)


def test_unsupported_layer_has_no_silent_tangent():
    with pytest.raises(TypeError, match="no tangent rule"):
        nets._jvp(torch.nn.ReLU(), torch.ones(2), torch.ones(2))


# ---------------------------------------------------------------------------- policy (issue 17)
OBS_DIMS = {"robot0_eef_pos": 3, "robot0_eef_quat": 4, "object": 5}


def policy_episodes(n=3, length=20, keys=OBS_DIMS):
    rng = np.random.default_rng(0)
    return [{"name": f"demo_{i}", "obs": {k: rng.normal(size=(length, d)).astype(np.float32)
                                          for k, d in keys.items()},
             "actions": rng.normal(size=(length, DA)).astype(np.float32)} for i in range(n)]


def small_policy(objective, **kwargs):
    torch.manual_seed(0)
    make_net = lambda a, h, c: nets.ResidualMLP([h, a], c, width=32, depth=2, time_dim=8)  # noqa: E731
    return Policy.from_dataset(policy_episodes(), list(OBS_DIMS), objective, chunk_horizon=H,
                               n_action_steps=4, make_net=make_net, **kwargs).eval()


def reference_chunk(policy, obs, sampling, seed, return_intermediates=False):
    """The chunk through the public functions: normalize_obs, the encoder, samplers.sample
    (which checks z1 and cond), unnormalize."""
    checked, b = policy._check_obs(obs, policy.n_obs_steps)
    s = policy.resolve(sampling)
    with torch.inference_mode():
        cond = policy.encoder(policy.normalizer.normalize_obs(checked))
        z1 = torch.randn((b, H, DA), generator=torch.Generator().manual_seed(seed))
        out = samplers.sample(s.sampler, policy.net, z1, cond, s.steps, s.alpha, s.refine,
                              return_intermediates)
        un = lambda y: policy.normalizer.unnormalize("action", y)  # noqa: E731
        if not return_intermediates:
            return un(out)
        return un(out[0]), {k: un(v) for k, v in out[1].items()}


def raw_obs(b, seed=1, dtype=torch.float32, keys=OBS_DIMS):
    g = torch.Generator().manual_seed(seed)
    return {k: (3 * torch.randn(b, 2, d, generator=g)).to(dtype) for k, d in keys.items()}


CASES = [("meanflow", None), ("meanflow", SamplingConfig(alpha=0.3, refine="printed")),
         ("meanflow", SamplingConfig(refine="meanflow")),
         ("meanflow", SamplingConfig("meanflow", 3)),
         ("meanflow", SamplingConfig("meanflow_printed", 2)),
         ("meanflow", SamplingConfig("euler", 3)),
         ("ddpm", SamplingConfig("ddim", 16)), ("ddpm", SamplingConfig("ddim", 3)),
         ("flow_matching", None), ("shortcut", SamplingConfig("shortcut", 2))]


@pytest.mark.parametrize("objective, sampling", CASES)
@pytest.mark.parametrize("batch", [1, 3])
def test_policy_chunk_equals_the_public_route_bit_for_bit(objective, sampling, batch):
    policy = small_policy(objective)
    obs = raw_obs(batch)
    for _ in range(2):  # the second call runs on the cached time tensors and concatenations
        got = policy.predict_action_chunk(obs, sampling, torch.Generator().manual_seed(5))
        assert torch.equal(got, reference_chunk(policy, obs, sampling, 5))
    got, states = policy.predict_action_chunk(obs, sampling, torch.Generator().manual_seed(5),
                                              return_intermediates=True)
    ref, ref_states = reference_chunk(policy, obs, sampling, 5, return_intermediates=True)
    assert torch.equal(got, ref) and list(states) == list(ref_states)
    assert all(torch.equal(states[k], ref_states[k]) for k in ref_states)


@pytest.mark.parametrize("obs_dtype", [torch.float64, torch.float16, torch.int64])
def test_policy_fused_normalisation_casts_each_key_like_normalize(obs_dtype):
    policy = small_policy("meanflow")
    obs = raw_obs(2, dtype=obs_dtype)
    obs["object"] = obs["object"].float()  # mixed dtypes: each key is cast on its own
    got = policy.predict_action_chunk(obs, None, torch.Generator().manual_seed(0))
    assert torch.equal(got, reference_chunk(policy, obs, None, 0))


def test_policy_lowdim_mlp_encoder_and_hooks_take_the_reference_path():
    policy = small_policy("meanflow", encoder_kwargs={"hidden_dims": (16,)})
    obs = raw_obs(2)
    ref = reference_chunk(policy, obs, None, 0)
    assert torch.equal(policy.predict_action_chunk(obs, None, torch.Generator().manual_seed(0)),
                       ref)
    calls = []
    handle = policy.encoder.register_forward_hook(lambda m, i, o: calls.append(o.shape))
    try:  # a hook on the encoder: it is called (the encoder runs through forward)
        assert torch.equal(policy.predict_action_chunk(obs, None,
                                                       torch.Generator().manual_seed(0)), ref)
    finally:
        handle.remove()
    assert calls == [(2, policy.encoder.cond_dim)]


def test_runs_no_hooks_sees_every_forward_hook_registered_through_the_public_api():
    """``policy.runs_no_hooks``, the one reader of torch's hook dictionaries, against each
    public registration (module and global, hook and pre-hook); with a global hook the
    encoder runs through ``forward`` (the hook is called) and the chunk is the same."""
    policy = small_policy("meanflow")
    obs, module = raw_obs(2), torch.nn.modules.module
    ref = reference_chunk(policy, obs, None, 0)
    assert runs_no_hooks(policy.encoder)
    registrations = [policy.encoder.register_forward_hook, policy.encoder.register_forward_pre_hook,
                     module.register_module_forward_hook, module.register_module_forward_pre_hook]
    for register in registrations:
        calls = []
        handle = register(lambda m, *args, seen=calls: seen.append(type(m).__name__))
        try:
            assert not runs_no_hooks(policy.encoder)
            got = policy.predict_action_chunk(obs, None, torch.Generator().manual_seed(0))
        finally:
            handle.remove()
        assert runs_no_hooks(policy.encoder) and torch.equal(got, ref)
        assert "LowDimEncoder" in calls, register


def test_policy_follows_changes_of_its_normalizer():
    """The concatenated scale / offset are cached: in-place changes, load_state_dict, new
    buffers (assigned, or by ``.to``) and a new normalizer are all seen."""
    policy, other = small_policy("meanflow"), small_policy("ddpm")
    obs = raw_obs(2)

    def same():
        got = policy.predict_action_chunk(obs, None, torch.Generator().manual_seed(0))
        return torch.equal(got, reference_chunk(policy, obs, None, 0))

    assert same()
    with torch.no_grad():
        policy.normalizer.fields["robot0_eef_quat"].scale.mul_(0.5)  # in place
        policy.normalizer.fields["action"].offset.add_(0.25)
    assert same()
    state = {k: v + 0.1 for k, v in other.normalizer.state_dict().items()}
    policy.normalizer.load_state_dict(state)
    assert same()
    policy.normalizer.fields["object"].offset = torch.full((5,), 0.3)  # a new buffer
    assert same()
    policy.normalizer = other.normalizer  # another normalizer altogether
    assert same()
    before = policy.normalizer.affine(("robot0_eef_pos", "object"))[0]
    policy.normalizer.to(torch.float64).to(torch.float32)  # .to: new buffers, same values
    assert policy.normalizer.affine(("robot0_eef_pos", "object"))[0] is not before
    assert same()


def test_image_policies_equal_the_public_route():
    rng = np.random.default_rng(0)
    keys = {"agentview_featmap": (6, 6, 4), "robot0_eef_pos": (3,)}
    eps = [{"name": f"demo_{i}", "obs": {k: rng.uniform(0, 1, (20, *d)).astype(np.float32)
                                         for k, d in keys.items()},
            "actions": rng.normal(size=(20, DA)).astype(np.float32)} for i in range(3)]
    torch.manual_seed(0)
    feat = Policy.from_dataset(eps, list(keys), "meanflow", chunk_horizon=H, n_action_steps=4,
                               make_net=lambda a, h, c: nets.ResidualMLP([h, a], c, width=32,
                                                                         depth=1, time_dim=8))
    net = KeypointNet(KeypointNetConfig(channels=(4, 4), kernels=(3, 3), strides=(2, 1),
                                        num_keypoints=4))
    frozen = features.compose_policy(feat, net, image_shape=(12, 12, 3)).eval()
    g = torch.Generator().manual_seed(0)
    obs = {"agentview_image": torch.randint(0, 256, (2, 2, 12, 12, 3), dtype=torch.uint8,
                                            generator=g),
           "robot0_eef_pos": torch.randn(2, 2, 3, generator=g)}
    for sampling in (None, SamplingConfig("euler", 2)):
        got = frozen.predict_action_chunk(obs, sampling, torch.Generator().manual_seed(1))
        assert torch.equal(got, reference_chunk(frozen, obs, sampling, 1))
    float_images = dict(obs, agentview_image=obs["agentview_image"].float())
    got = frozen.predict_action_chunk(float_images, None, torch.Generator().manual_seed(1))
    assert torch.equal(got, reference_chunk(frozen, float_images, None, 1))


def test_select_action_sequence_is_the_chunks_of_the_history():
    """select_action keeps copies of the last To observations and predicts from their stack:
    the same actions as predict_action_chunk on the window, whatever the caller does with its
    buffers afterwards."""
    policy = small_policy("meanflow")
    buffers = {k: np.zeros((2, d), np.float32) for k, d in OBS_DIMS.items()}
    g, g_ref = torch.Generator().manual_seed(3), torch.Generator().manual_seed(3)
    seen, queue = [], []
    for step in range(2 * policy.n_action_steps + 1):
        for v in buffers.values():  # the environment writes into the same arrays
            v[...] = np.sin(step + np.arange(v.size)).reshape(v.shape)
        seen.append({k: torch.tensor(v) for k, v in buffers.items()})
        action = policy.select_action(buffers, g)
        if not queue:
            window = {k: torch.stack([seen[max(step - 1, 0)][k], seen[step][k]], dim=1)
                      for k in OBS_DIMS}
            chunk = policy.predict_action_chunk(window, None, g_ref)
            queue = list(chunk[:, 1 : 1 + policy.n_action_steps].unbind(1))
        expected = queue.pop(0).numpy()
        assert action.dtype == np.float32 and np.array_equal(action, expected)
        action[...] = 1e6  # the returned action is the caller's: the queue is not changed


# --------------------------------------------------------------------------- issue 44


def _image_before():
    """``benchmarks/_image_before.py``: the image path before issue 44 (what the benchmark
    times as ``before``), loaded by path."""
    import importlib.util
    from pathlib import Path

    path = Path(__file__).parents[1] / "benchmarks" / "_image_before.py"
    spec = importlib.util.spec_from_file_location("_image_before", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


TABLE1_CNN = dict(channels=(8, 16, 32), strides=(2, 2, 2), num_keypoints=16, feature_dim=32)


def _table1_encoder(dtype):
    from paper_repro.core.encoders import ImageEncoder, ImageEncoderConfig

    shapes = {"agentview_image": (84, 84, 3), "wrist_image": (84, 84, 3), "eef": (9,)}
    torch.manual_seed(0)
    enc = ImageEncoder(ImageEncoderConfig(shapes, 2, **TABLE1_CNN)).to(dtype)
    with torch.no_grad():  # non-trivial GroupNorm affine parameters (they start at 1 and 0)
        for m in enc.modules():
            if isinstance(m, torch.nn.GroupNorm):
                m.weight.normal_(1.0, 0.3)
                m.bias.normal_(0.0, 0.3)
    g = torch.Generator().manual_seed(3)
    obs = {k: (torch.randint(0, 256, (5, 2, *s), generator=g) / 255.0 if len(s) == 3
               else torch.randn(5, 2, *s, generator=g)).to(dtype) for k, s in shapes.items()}
    return enc, obs


@pytest.mark.parametrize("training", [True, False])
def test_image_prepare_gives_the_previous_crops_bit_for_bit(training):
    """Fixed seed: the fused crop draws the same windows from the global RNG and gives the
    same float32 CNN inputs as the per-image crop loop + NCHW copy it replaced, and leaves
    the RNG where the old path left it (the next step's draws are the same too)."""
    before = _image_before()
    enc, obs = _table1_encoder(torch.float32)
    enc.train(training)
    torch.manual_seed(7)
    got, after_now = enc.prepare(obs), torch.rand(3)
    torch.manual_seed(7)
    want, after_before = before.prepare(enc, obs), torch.rand(3)
    assert list(got) == list(want) == ["agentview_image", "wrist_image"]
    for key in got:
        assert got[key].shape == (10, 3, 76, 76) and got[key].is_contiguous()
        assert torch.equal(got[key], want[key])
    assert torch.equal(after_now, after_before)
    if training:  # and the windows are random: the two images of one frame differ
        assert not torch.equal(got["agentview_image"][0], enc.prepare(obs)["agentview_image"][0])


def test_image_encoder_forward_backward_float64_equals_the_previous_encoder():
    """float64: the encoder's cond and every parameter gradient of a cond-dependent loss
    agree with the pre-issue-44 encoder on the same weights, the same crops (same seed)."""
    before = _image_before()
    enc, obs = _table1_encoder(torch.float64)
    w = torch.randn(enc.cond_dim, dtype=torch.float64, generator=torch.Generator().manual_seed(5))
    results = []
    for patched in (False, True):
        enc.zero_grad(set_to_none=True)
        torch.manual_seed(11)
        with before.before_issue_44(patched):
            cond = enc.train()(obs)
        (cond.tanh() @ w).sum().backward()
        results.append((cond.detach(), {n: p.grad.clone() for n, p in enc.named_parameters()}))
    (cond_now, grads_now), (cond_before, grads_before) = results
    assert cond_now.shape == (5, enc.cond_dim)
    torch.testing.assert_close(cond_now, cond_before, rtol=1e-12, atol=1e-12)
    # per camera: 4 convs, 3 norms and 1 linear, each a weight and a bias
    assert grads_now.keys() == grads_before.keys() and len(grads_now) == 2 * 16
    for name in grads_now:
        assert grads_now[name].abs().sum() > 0, name
        torch.testing.assert_close(grads_now[name], grads_before[name], rtol=1e-10, atol=1e-12)
