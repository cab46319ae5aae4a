"""The analytic oracles themselves, checked against closed forms and Monte Carlo."""

import math

import torch

from paper_repro.core import toy


def single_gaussian(mu=0.5, s=0.2):
    return toy.GaussianMixture(torch.tensor([[mu]]), torch.tensor([s]), torch.tensor([1.0]))


def test_flow_matches_closed_form_for_one_gaussian():
    # For x ~ N(mu, s^2) the flow is affine: z_r = a_r mu + sqrt(var_r / var_t) (z - a_t mu).
    mu, s, t, r = 0.5, 0.2, 0.9, 0.1
    m = single_gaussian(mu, s)
    z = torch.randn(64, 1, dtype=torch.float64)
    var = lambda u: (1 - u) ** 2 * s**2 + u**2  # noqa: E731
    exact = (1 - r) * mu + math.sqrt(var(r) / var(t)) * (z - (1 - t) * mu)
    torch.testing.assert_close(m.flow(z, t, r), exact, atol=1e-7, rtol=0)
    # the average velocity is the chord slope, and v* is its limit at r = t
    u = m.average_velocity(z, r, t)
    torch.testing.assert_close(u, (z - exact) / (t - r), atol=1e-6, rtol=0)
    u_near = m.average_velocity(z, t - 1e-5, t)
    torch.testing.assert_close(u_near, m.velocity(z, t), atol=1e-4, rtol=0)


def test_velocity_is_conditional_expectation_monte_carlo():
    # v*(z, t) = E[e - x | z_t = z] = E_x[(e - x) N(z; (1-t) x, t^2 I)] / E_x[N(...)] with
    # e = (z - (1 - t) x) / t: a self-normalised importance estimate from data samples.
    g = toy.four_modes()
    t = 0.6
    x = g.sample(400_000, torch.Generator().manual_seed(1))
    for z0 in ([0.15, -0.1], [0.3, 0.3], [1.0, 0.2]):
        z0 = torch.tensor(z0, dtype=torch.float64)
        w = torch.softmax(-((z0 - (1 - t) * x) ** 2).sum(1) / (2 * t * t), dim=0)
        mc = (w[:, None] * ((z0 - (1 - t) * x) / t - x)).sum(0)
        torch.testing.assert_close(g.velocity(z0[None], t)[0], mc, atol=5e-3, rtol=0)


def test_flow_transports_noise_to_data():
    g = toy.four_modes()
    gen = torch.Generator().manual_seed(2)
    x = g.flow(torch.randn(4000, 2, generator=gen, dtype=torch.float64), 1.0, 0.0, n_steps=200)
    ref = g.sample(4000, gen)
    # same mode occupancy and the same average log-density as real data
    assign = lambda y: (y[:, None] - g.means[None]).norm(dim=-1).argmin(1)  # noqa: E731
    occ, occ_ref = (torch.bincount(assign(y), minlength=4).double() / 4000 for y in (x, ref))
    torch.testing.assert_close(occ, g.weights, atol=0.03, rtol=0)
    torch.testing.assert_close(occ_ref, g.weights, atol=0.03, rtol=0)
    assert abs(g.log_prob(x).mean() - g.log_prob(ref).mean()) < 0.1


def test_jacobian_matches_finite_differences():
    g = toy.four_modes()
    z = torch.randn(8, 2, dtype=torch.float64) * 0.5
    jac = g.velocity_jacobian(z, 0.3)
    h = 1e-6
    for j in range(2):
        dz = torch.zeros(2, dtype=torch.float64)
        dz[j] = h
        fd = (g.velocity(z + dz, 0.3) - g.velocity(z - dz, 0.3)) / (2 * h)
        torch.testing.assert_close(jac[:, :, j], fd, atol=1e-6, rtol=1e-6)


def test_lipschitz_at_data_end_is_one_and_larger_in_between():
    # at t = 0, v* = -z exactly (e is independent of x), so the Jacobian is -I
    g = toy.four_modes()
    assert abs(g.lipschitz(0.0)["max"] - 1.0) < 1e-9
    assert g.lipschitz(0.05)["mean"] > 3.0


def test_kl_estimator_zero_for_matching_and_positive_for_shifted():
    g = toy.four_modes()
    gen = torch.Generator().manual_seed(3)
    same = toy.kl_to_marginal(g.sample_marginal(3000, 0.3, gen), g, 0.3)
    shifted = toy.kl_to_marginal(g.sample_marginal(3000, 0.3, gen) + 0.3, g, 0.3)
    assert abs(same) < 0.05
    assert shifted > 0.3
    # entropy of a standard normal in 2-D: log(2 pi e)
    h = toy.knn_entropy(torch.randn(4000, 2, generator=gen, dtype=torch.float64))
    assert abs(h - math.log(2 * math.pi * math.e)) < 0.05


def test_marginal_variance_matches_samples():
    g = toy.four_modes()
    z = g.sample_marginal(200_000, 0.3, torch.Generator().manual_seed(5))
    torch.testing.assert_close(z.var(0), g.marginal_variance(0.3), atol=3e-3, rtol=0)


def test_error_accumulation_bound_holds_and_k1_is_exact():
    g = toy.four_modes()
    net = toy.OracleNet(g, n_steps=50)
    biased = lambda z, r, t, c=None: net(z, r, t) + 0.05  # noqa: E731  a constant error
    z1 = torch.randn(64, 2, generator=torch.Generator().manual_seed(6), dtype=torch.float64)
    rows = toy.error_accumulation(biased, g, z1, steps=4, n_steps=50)
    assert len(rows) == 4
    # each step's displacement error is h * |0.05 (1, 1)|
    for r in rows:
        assert abs(r["e"] - 0.25 * 0.05 * 2**0.5) < 1e-4
    # the bound dominates the realised error (exactly, per sample, hence in the mean)
    assert all(r["bound"] >= r["delta"] - 1e-12 for r in rows)
    assert toy.paper_bound(rows) >= rows[-1]["delta"] - 1e-12
    one = toy.error_accumulation(biased, g, z1, steps=1, n_steps=50)[0]
    assert abs(one["delta"] - one["e"]) < 1e-6 and toy.paper_bound([one]) == one["e"]
