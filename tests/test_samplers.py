"""Samplers against the analytic oracle, diffusers' DDIM, and hand-computed values."""

import math

import pytest
import torch

from paper_repro import samplers, toy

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
    z_a = samplers.hybridflow_stages(net, z1, None, 0.15)["z_refine"]
    torch.testing.assert_close(samplers.hybridflow(net, z1, None, 0.15, refine="meanflow"),
                               G.flow(z_a, 0.15, 0.0), atol=1e-6, rtol=0)
    stages = samplers.hybridflow_stages(net, z1, None, 0.15)
    assert set(stages) == {"x_coarse", "z_refine", "x_final"}


def test_shortcut_update_and_dyadic_steps(z1, exact):
    net = toy.OracleNet(G, n_steps=100)
    torch.testing.assert_close(samplers.shortcut(net, z1, None, steps=4), exact, atol=1e-5,
                               rtol=0)
    with pytest.raises(ValueError, match="power of two"):
        samplers.shortcut(net, z1, None, steps=3)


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
    assert set(samplers.SAMPLERS) == {"meanflow", "hybridflow", "euler", "ddim", "shortcut"}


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


@pytest.mark.parametrize("name, steps, n", [("hybridflow", None, 3), ("meanflow", 4, 4),
                                             ("euler", 8, 8), ("ddim", 4, 4),
                                             ("shortcut", 2, 2)])
def test_trace_records_every_intermediate_state(name, steps, n):
    z1 = torch.randn(3, 16, 2)
    trace = []
    net = EpsNet()
    out = samplers.sample(name, net, z1, None, steps=steps, trace=trace)
    assert len(trace) == n
    torch.testing.assert_close(trace[-1][1], out)
    if name == "hybridflow":
        assert [label for label, _ in trace] == ["x_coarse", "z_refine", "x_final"]
