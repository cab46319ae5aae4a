"""Samplers against the analytic oracle, diffusers' DDIM, and hand-computed values."""

import math

import pytest
import torch

from paper_repro.core import samplers, toy

G = toy.four_modes()


@pytest.fixture(scope="module")
def z1():
    return torch.randn(256, 2, generator=torch.Generator().manual_seed(0), dtype=torch.float64)


@pytest.fixture(scope="module")
def exact(z1):
    return G.flow(z1, 1.0, 0.0, n_steps=400)


@pytest.mark.parametrize("steps", [1, 4])
def test_meanflow_with_oracle_reproduces_flow_map(z1, exact, steps):
    net = toy.OracleNet(G, n_steps=400 // steps)
    out = samplers.meanflow(net, z1, None, steps=steps)
    torch.testing.assert_close(out, exact, atol=1e-5, rtol=0)
    assert len(net.calls) == steps
    # r = t_{k+1}, t = t_k on the uniform grid
    for k, (r, t, _) in enumerate(net.calls):
        assert torch.allclose(t, torch.full_like(t, 1 - k / steps))
        assert torch.allclose(r, torch.full_like(r, 1 - (k + 1) / steps))


def test_euler_with_oracle_velocity_converges_at_first_order(z1, exact):
    net = toy.OracleNet(G)
    errs = [(samplers.euler(net, z1, None, steps=k) - exact).norm(dim=1).mean().item()
            for k in (8, 16, 32, 64)]
    ratios = [a / b for a, b in zip(errs[:-1], errs[1:], strict=True)]
    assert all(1.6 < q < 2.6 for q in ratios), (errs, ratios)
    assert all(r == t for r, t, _ in [(c[0].tolist(), c[1].tolist(), 0) for c in net.calls])


def test_hybridflow_two_calls_and_hand_computed_value(z1):
    a = 0.15
    net = toy.OracleNet(G)
    out = samplers.hybridflow(net, z1, None, alpha=a)
    assert len(net.calls) == 2
    (r0, t0, z_first), (r1, t1, z_second) = net.calls
    assert torch.all(r0 == 0) and torch.all(t0 == 1)
    assert torch.allclose(r1, torch.full_like(r1, a)) and torch.allclose(t1, torch.full_like(t1, a))
    assert torch.equal(z_first, z1)
    # by hand: the three equations with the exact u*
    x_c = z1 - G.average_velocity(z1, 0.0, 1.0)
    z_a = a * z1 + (1 - a) * x_c  # the same z1
    torch.testing.assert_close(z_second, z_a)
    torch.testing.assert_close(out, z_a - a * G.velocity(z_a, a))


def test_printed_local_refine_is_the_erratum(z1, exact):
    # The paper's printed refine omits the step length alpha: much larger error.
    net = toy.OracleNet(G)
    errs = {m: (samplers.hybridflow(net, z1, None, 0.15, refine=m) - exact).norm(dim=1).mean()
            for m in samplers.REFINE_MODES}
    assert errs["printed"] > 10 * errs["reflow"]
    # with the exact u*, refine="meanflow" is the exact flow from z_a at t = a to t = 0
    out, stages = samplers.hybridflow(net, z1, None, 0.15, return_intermediates=True)
    z_a = stages["z_refine"]
    torch.testing.assert_close(samplers.hybridflow(net, z1, None, 0.15, refine="meanflow"),
                               G.flow(z_a, 0.15, 0.0), atol=1e-6, rtol=0)
    assert list(stages) == ["x_coarse", "z_refine", "x_final"]
    assert torch.equal(stages["x_final"], out)


def test_shortcut_update_and_dyadic_steps(z1, exact):
    net = toy.OracleNet(G, n_steps=100)
    torch.testing.assert_close(samplers.shortcut(net, z1, None, steps=4), exact, atol=1e-5,
                               rtol=0)
    with pytest.raises(ValueError, match=r"^shortcut steps must be a power of two <= 128 "
                       r"\(the dyadic grid it is trained on\), got 3$"):
        samplers.shortcut(net, z1, None, steps=3)
    with pytest.raises(ValueError, match="power of two <= 128"):
        samplers.shortcut(net, z1, None, steps=256)


class EpsNet(torch.nn.Module):
    """A fixed nonlinear epsilon predictor that depends on z and t."""

    def forward(self, z, r, t, cond=None):
        return torch.tanh(1.3 * z + 2.0 * t.view(-1, 1, 1)) * 0.9 + 0.1 * z.roll(1, dims=-1)


@pytest.mark.parametrize("steps", [1, 2, 4, 8, 16, 32])
def test_ddim_matches_diffusers(steps):
    diffusers = pytest.importorskip("diffusers")
    sched = diffusers.DDIMScheduler(
        num_train_timesteps=100, beta_start=0.0001, beta_end=0.02,
        beta_schedule="squaredcos_cap_v2", clip_sample=True, set_alpha_to_one=True,
        steps_offset=0, prediction_type="epsilon")
    sched.set_timesteps(steps)
    net = EpsNet()
    z1 = torch.randn(8, 16, 3, generator=torch.Generator().manual_seed(1))
    z = z1.clone()
    for k in sched.timesteps:
        tk = torch.full((8,), int(k) / 100.0)
        z = sched.step(net(z, tk, tk), k, z).prev_sample
    ours = samplers.ddim(net, z1, None, steps=steps)
    torch.testing.assert_close(ours, z, atol=1e-5, rtol=1e-5)


def test_ddpm_schedule_matches_diffusers():
    diffusers = pytest.importorskip("diffusers")
    sched = diffusers.DDPMScheduler(num_train_timesteps=100, beta_schedule="squaredcos_cap_v2")
    torch.testing.assert_close(samplers.ddpm_alphas_cumprod().float(), sched.alphas_cumprod,
                               atol=1e-6, rtol=1e-5)


def test_registry_nfe():
    assert samplers.nfe("hybridflow") == 2
    assert samplers.nfe("ddim", 16) == 16
    assert samplers.nfe("meanflow", 4) == 4
    assert samplers.nfe("meanflow_printed", 3) == 3
    assert set(samplers.SAMPLERS) == {"meanflow", "hybridflow", "euler", "ddim", "shortcut",
                                      "meanflow_printed", "ddim_trailing"}
    assert samplers.nfe("ddim_trailing", 2) == 2
    assert [n for n, s in samplers.SAMPLERS.items() if s.ablation] == ["meanflow_printed"]
    assert (samplers.DEFAULT_ALPHA, samplers.DEFAULT_REFINE) == (0.15, "reflow")
    assert samplers.spec("ddim") is samplers.SAMPLERS["ddim"]
    with pytest.raises(ValueError, match="unknown sampler 'dpm'"):
        samplers.spec("dpm")


def test_step_rules_of_the_specs():
    shortcut, ddim, euler = (samplers.SAMPLERS[n] for n in ("shortcut", "ddim", "euler"))
    assert [k for k in range(0, 300) if shortcut.allows(k)] == [1, 2, 4, 8, 16, 32, 64, 128]
    assert [k for k in range(0, 300) if ddim.allows(k)] == list(range(1, 101))
    assert euler.allows(1000) and not euler.allows(0)
    for spec in (shortcut, ddim, euler):
        assert not spec.allows(True) and not spec.allows(2.0) and not spec.allows("4")
    assert shortcut.check_steps(64) == 64 and ddim.check_steps(100) == 100
    with pytest.raises(ValueError, match=r"^ddim steps must be an integer in \[1, 100\], "
                                         r"got 101$"):
        ddim.check_steps(101)
    with pytest.raises(ValueError, match=r"^euler steps must be an integer >= 1, got 0$"):
        euler.check_steps(0)
    with pytest.raises(ValueError, match=r"^meanflow steps must be an integer >= 1, got 0$"):
        samplers.SAMPLERS["meanflow"].check_steps(0)
    with pytest.raises(ValueError, match="ddim steps must be an integer in"):
        samplers.nfe("ddim", 101)
    assert samplers.check_alpha(0.5) == 0.5 and isinstance(samplers.check_alpha(0.5), float)
    for bad in (0, 1, 0.0, 1.0, -0.1, True, "0.5", float("nan")):
        with pytest.raises(ValueError, match="alpha must be a number in the open interval"):
            samplers.check_alpha(bad)
    assert [samplers.check_refine(r) for r in samplers.REFINE_MODES] == list(
        samplers.REFINE_MODES)
    with pytest.raises(ValueError, match="refine must be one of"):
        samplers.check_refine("nope")


def _net(z, r, t, cond=None):
    return z


@pytest.mark.parametrize("call, match", [
    (lambda z, c: samplers.hybridflow(_net, z, c, alpha=0.0), "alpha"),
    (lambda z, c: samplers.hybridflow(_net, z, c, alpha=1.0), "alpha"),
    (lambda z, c: samplers.hybridflow(_net, z, c, alpha=float("nan")), "alpha"),
    (lambda z, c: samplers.hybridflow(_net, z, c, refine="nope"), "refine"),
    (lambda z, c: samplers.meanflow(_net, z, c, steps=0), "steps"),
    (lambda z, c: samplers.euler(_net, z, c, steps=2.5), "steps"),
    (lambda z, c: samplers.ddim(_net, z, c, steps=-1), "steps"),
    (lambda z, c: samplers.ddim(_net, z, c, steps=101), r"ddim steps must be an integer in"),
    (lambda z, c: samplers.meanflow_printed(_net, z, c, steps=0), "meanflow_printed steps"),
    (lambda z, c: samplers.sample("shortcut", _net, z, c, steps=3), "power of two"),
    (lambda z, c: samplers.meanflow(_net, z * math.nan, c), "z1"),
    (lambda z, c: samplers.meanflow(_net, z, c * math.inf), "cond"),
    (lambda z, c: samplers.meanflow(_net, z, c[:3]), "cond"),
    (lambda z, c: samplers.meanflow(_net, z[0], c), "z1"),
    (lambda z, c: samplers.sample("dpm++", _net, z, c), "unknown sampler"),
    (lambda z, c: samplers.meanflow(lambda *a: a[0][:, :1], z, c), "net returned shape"),
])
def test_bad_input_raises_clear_error(call, match):
    z = torch.randn(4, 16, 2)
    c = torch.randn(4, 5)
    with pytest.raises((ValueError, TypeError), match=match):
        call(z, c)


def test_non_finite_network_output_is_an_error():
    with pytest.raises(FloatingPointError, match="NaN"):
        samplers.euler(lambda z, r, t, c: z * math.nan, torch.randn(2, 4, 2), None, steps=2)


@pytest.mark.parametrize("name, steps, labels", [
    ("hybridflow", None, ["x_coarse", "z_refine", "x_final"]),
    ("meanflow", 4, ["t=0.75", "t=0.5", "t=0.25", "t=0"]),
    ("meanflow_printed", 2, ["t=0.5", "t=0"]),
    ("euler", 3, ["t=0.6667", "t=0.3333", "t=0"]),
    ("ddim", 4, ["k=75->50", "k=50->25", "k=25->0", "k=0->-1"]),
    ("shortcut", 2, ["t=0.5", "t=0"])])
def test_return_intermediates_gives_every_intermediate_state(name, steps, labels):
    z1 = torch.randn(3, 16, 2)
    net = EpsNet()
    out, states = samplers.sample(name, net, z1, None, steps=steps, return_intermediates=True)
    assert list(states) == labels
    assert all(z.shape == z1.shape for z in states.values())
    torch.testing.assert_close(states[labels[-1]], out)
    assert torch.equal(samplers.sample(name, net, z1, None, steps=steps), out)  # same sample
    fn = samplers.SAMPLERS[name].fn  # the sampler functions return them too
    kwargs = {} if steps is None else {"steps": steps}
    direct, direct_states = fn(net, z1, None, return_intermediates=True, **kwargs)
    assert torch.equal(direct, out) and list(direct_states) == labels
    if name in ("meanflow", "euler", "shortcut"):  # every state is one step from the last
        grid = [1 - k / steps for k in range(steps + 1)]
        z = z1
        for k, state in enumerate(states.values()):
            r = grid[k] if name == "euler" else grid[k + 1]
            b = z.shape[0]
            z = z - (grid[k] - grid[k + 1]) * net(z, torch.full((b,), r),
                                                  torch.full((b,), grid[k]))
            torch.testing.assert_close(state, z)


class LinearNet(torch.nn.Module):
    """An analytic ``u(z, r, t) = a(r, t) z + b(r, t)`` with time-dependent coefficients that
    records its calls (so the multi-step recursion can be written out by hand)."""

    def __init__(self):
        super().__init__()
        self.calls = []

    @staticmethod
    def coef(r, t):
        return 0.3 + 0.5 * t - 0.2 * r, 0.1 * t + 0.4 * r * r

    def forward(self, z, r, t, cond=None):
        self.calls.append((r.clone(), t.clone()))
        a, b = self.coef(r.view(-1, 1, 1), t.view(-1, 1, 1))
        return a * z + b


def test_meanflow_printed_is_meanflow_at_one_step():
    z1 = torch.randn(5, 4, 3, generator=torch.Generator().manual_seed(2))
    for net in (LinearNet(), EpsNet()):
        torch.testing.assert_close(samplers.meanflow_printed(net, z1, None, steps=1),
                                   samplers.meanflow(net, z1, None, steps=1), rtol=0, atol=0)


@pytest.mark.parametrize("steps", [2, 3, 5])
def test_meanflow_printed_is_the_printed_recursion_by_hand(steps):
    # the paper's printed multi-step update z_{k+1} = z_k - u(z_k, t_{k+1}, t_k): no step
    # length, on the uniform grid t_k = 1 - k / K
    z1 = torch.randn(5, 4, 3, generator=torch.Generator().manual_seed(3), dtype=torch.float64)
    net = LinearNet()
    out, states = samplers.meanflow_printed(net, z1, None, steps=steps,
                                            return_intermediates=True)
    z, zs = z1.clone(), []
    for k in range(steps):
        t_k, t_next = 1 - k / steps, 1 - (k + 1) / steps
        a, b = LinearNet.coef(t_next, t_k)
        z = z - (a * z + b)  # no (t_k - t_{k+1}) factor
        zs.append(z)
    torch.testing.assert_close(out, z, rtol=1e-12, atol=1e-12)
    assert len(states) == steps
    for state, expected in zip(states.values(), zs, strict=True):
        torch.testing.assert_close(state, expected, rtol=1e-12, atol=1e-12)
    # the network is called at (r, t) = (t_{k+1}, t_k), as by meanflow
    assert len(net.calls) == steps
    for k, (r, t) in enumerate(net.calls):
        assert torch.allclose(t, torch.full_like(t, 1 - k / steps))
        assert torch.allclose(r, torch.full_like(r, 1 - (k + 1) / steps))
    # and it differs from the correct update (which scales each u by 1 / K)
    assert not torch.allclose(out, samplers.meanflow(LinearNet(), z1, None, steps=steps))
    assert torch.equal(samplers.sample("meanflow_printed", LinearNet(), z1, steps=steps), out)


# ------------------------------------------------ issue 17: the policy's unchecked fast path
@pytest.mark.parametrize("name", ["hybridflow", "ddim", "meanflow", "euler", "shortcut",
                                  "meanflow_printed"])
def test_public_sample_still_checks_z1_and_cond(name):
    z, c = torch.randn(4, 16, 2), torch.randn(4, 5)
    for bad_z, bad_c, match in ((z * math.nan, c, "z1 contains NaN"),
                                (z, c * math.inf, "cond contains NaN"),
                                (z, c[:3], "cond must be"), (z[0, 0], c, "z1 must be"),
                                (z.long(), c, "z1 must be a floating-point")):
        with pytest.raises((ValueError, TypeError), match=match):
            samplers.sample(name, _net, bad_z, bad_c, steps=2)


@pytest.mark.parametrize("name, steps", [("hybridflow", None), ("ddim", 3), ("meanflow", 2),
                                         ("euler", 3), ("shortcut", 2),
                                         ("meanflow_printed", 2)])
def test_private_sample_is_sample_without_the_input_checks(name, steps):
    z1, cond = torch.randn(3, 16, 2), torch.randn(3, 5)
    net = EpsNet()
    with torch.inference_mode():
        for ri in (False, True):
            got = samplers._sample(name, net, z1, cond, steps, 0.2, "reflow", ri)
            ref = samplers.sample(name, net, z1, cond, steps, 0.2, "reflow", ri)
            if ri:
                assert list(got[1]) == list(ref[1])
                assert all(torch.equal(got[1][k], ref[1][k]) for k in ref[1])
                got, ref = got[0], ref[0]
            assert torch.equal(got, ref)
        with pytest.raises(FloatingPointError, match="the network produced NaN or inf"):
            samplers._sample(name, lambda z, r, t, c: z * math.nan, z1, cond, steps, 0.2,
                             "reflow", False)
        with pytest.raises(ValueError, match="net returned shape"):
            samplers._sample(name, lambda z, r, t, c: z[:, :1], z1, cond, steps, 0.2,
                             "reflow", False)


def test_private_sample_still_checks_steps_alpha_and_refine():
    z1 = torch.randn(2, 4, 2)
    with torch.inference_mode():
        with pytest.raises(ValueError, match="alpha"):
            samplers._sample("hybridflow", _net, z1, None, None, 1.0, "reflow", False)
        with pytest.raises(ValueError, match="refine"):
            samplers._sample("hybridflow", _net, z1, None, None, 0.2, "nope", False)
        with pytest.raises(ValueError, match="ddim steps must be an integer in"):
            samplers._sample("ddim", _net, z1, None, 101, 0.2, "reflow", False)
        with pytest.raises(ValueError, match="power of two"):
            samplers._sample("shortcut", _net, z1, None, 3, 0.2, "reflow", False)
        with pytest.raises(ValueError, match="unknown sampler"):
            samplers._sample("dpm", _net, z1, None, 3, 0.2, "reflow", False)


def test_sample_and_private_sample_dispatch_through_the_registry_alone(monkeypatch):
    """A sampler added to ``SAMPLERS`` runs with no code naming it: its core (``_sample``) or
    its function (``sample``, and ``_sample`` when it has no core), given the arguments its
    spec takes; the registry's own cores are the ones ``_sample`` runs."""
    calls = []

    def fn(name):
        return lambda net, z1, cond, **kw: calls.append((name, kw)) or z1 + 1

    monkeypatch.setitem(samplers.SAMPLERS, "jump", samplers.SamplerSpec(
        fn("jump"), lambda k: 2, 2, takes_steps=False, core=fn("jump core")))
    monkeypatch.setitem(samplers.SAMPLERS, "walk", samplers.SamplerSpec(fn("walk"), lambda k: k, 3))
    z1 = torch.zeros(2, 4, 2)
    assert torch.equal(samplers._sample("jump", _net, z1, None, None, 0.3, "meanflow", True),
                       z1 + 1)
    samplers.sample("jump", _net, z1, None, 7, 0.3, "meanflow")
    samplers._sample("walk", _net, z1, None, None, 0.3, "meanflow", False)
    samplers.sample("walk", _net, z1, None, 5)
    assert calls == [
        ("jump core", {"alpha": 0.3, "refine": "meanflow", "return_intermediates": True}),
        ("jump", {"alpha": 0.3, "refine": "meanflow", "return_intermediates": False}),
        ("walk", {"steps": 3, "return_intermediates": False}),
        ("walk", {"steps": 5, "return_intermediates": False})]
    cores = {name: s.core for name, s in samplers.SAMPLERS.items()}
    assert cores["hybridflow"] is samplers._hybridflow and cores["ddim"] is samplers._ddim
    assert all(cores[name] is not None for name in ("meanflow", "meanflow_printed", "euler",
                                                    "shortcut"))


def test_all_finite_is_exact():
    assert samplers.all_finite(torch.randn(5, 3)) and samplers.all_finite(torch.zeros(0))
    big = torch.full((4,), 3e38)  # finite values whose sum overflows
    assert torch.isinf(big.sum()) and samplers.all_finite(big)
    assert samplers.all_finite(torch.tensor([3e38, -3e38, 3e38, 3e38]))
    for bad in (math.nan, math.inf, -math.inf):
        for dtype in (torch.float16, torch.float32, torch.float64):
            x = torch.zeros(3, 4, dtype=dtype)
            x[2, 1] = bad
            assert not samplers.all_finite(x)
    x = torch.tensor([math.inf, -math.inf])  # sums to NaN
    assert not samplers.all_finite(x)
    assert samplers.all_finite(torch.arange(5)) and samplers.all_finite(torch.ones(2, dtype=bool))


def test_time_tensors_follow_batch_dtype_and_value():
    # the (B,) time tensors are cached per batch size, value, dtype and device
    net = LinearNet()
    for b, dtype in ((3, torch.float32), (5, torch.float32), (3, torch.float64),
                     (3, torch.float32)):
        samplers.hybridflow(net, torch.randn(b, 4, 2, dtype=dtype), None, alpha=0.25)
        (r0, t0), (r1, t1) = net.calls[-2:]
        assert r0.shape == t0.shape == (b,) and r0.dtype == t1.dtype == dtype
        assert r0.tolist() == [0.0] * b and t0.tolist() == [1.0] * b
        assert r1.tolist() == t1.tolist() == [0.25] * b
    assert math.copysign(1.0, samplers._time(torch.zeros(2, 1), -0.0)[0].item()) == -1.0
    assert math.copysign(1.0, samplers._time(torch.zeros(2, 1), 0.0)[0].item()) == 1.0
