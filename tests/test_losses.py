"""Objectives: exact JVP, the MeanFlow target against the oracle, training, DDP gradients."""

import math
import os
import socket

import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp

from paper_repro.core import losses, nets, samplers, toy


def small_mlp(cond_dim=0, dtype=torch.float64):
    torch.manual_seed(0)
    return nets.ResidualMLP((4, 2), cond_dim=cond_dim, width=32, depth=2).to(dtype)


def test_jvp_dudt_equals_central_finite_difference():
    net = small_mlp(cond_dim=3)
    b = 6
    z, v = torch.randn(b, 4, 2, dtype=torch.float64), torch.randn(b, 4, 2, dtype=torch.float64)
    t = torch.rand(b, dtype=torch.float64) * 0.8 + 0.1
    r = t * torch.rand(b, dtype=torch.float64)
    r[0] = t[0]  # a row with r = t is skipped (its du/dt is multiplied by 0)
    cond = torch.randn(b, 3, dtype=torch.float64)
    dudt = losses.meanflow_dudt(net, z, r, t, cond, v)
    h = 1e-7  # small: the time embedding has frequencies up to TIME_SCALE
    with torch.no_grad():
        fd = (net(z + h * v, r, t + h, cond) - net(z - h * v, r, t - h, cond)) / (2 * h)
    torch.testing.assert_close(dudt[1:], fd[1:], atol=1e-7, rtol=1e-6)
    assert torch.all(dudt[0] == 0)


def test_meanflow_target_has_the_true_average_velocity_as_conditional_mean():
    # E[v - (t - r) du*/dt | z_t = z] = u*(z, r, t) (MeanFlow identity), with x drawn from the
    # posterior p(x | z_t = z) by self-normalised importance weights. A wrong sign or a missing
    # (t - r) factor moves the mean far from u*.
    g = toy.four_modes()
    oracle = toy.OracleNet(g, n_steps=50)
    t, r = 0.7, 0.2
    x = g.sample(20_000, torch.Generator().manual_seed(4))
    for z0 in ([0.2, -0.1], [0.5, 0.4]):
        z0 = torch.tensor(z0, dtype=torch.float64)
        w = torch.softmax(-((z0 - (1 - t) * x) ** 2).sum(1) / (2 * t * t), dim=0)
        v = (z0 - (1 - t) * x) / t - x  # e - x with e = (z - (1 - t) x) / t
        n = x.shape[0]
        zz = z0.expand(n, 2).contiguous()
        tt, rr = torch.full((n,), t, dtype=torch.float64), torch.full((n,), r, dtype=torch.float64)
        target = losses.meanflow_target(oracle, zz, rr, tt, None, v)
        mean = (w[:, None] * target).sum(0)
        se = (w[:, None] ** 2 * (target - mean) ** 2).sum(0).sqrt()  # Monte Carlo error
        u_star = g.average_velocity(z0[None], r, t)[0]
        assert torch.all((mean - u_star).abs() < 4 * se), (mean, u_star, se)
        # the uncorrected target v, or a flipped sign, is many standard errors away
        flipped = (w[:, None] * (2 * v - target)).sum(0)
        assert ((w[:, None] * v).sum(0) - u_star).abs().max() > 0.03
        assert (flipped - u_star).abs().max() > 10 * se.max()


def test_meanflow_loss_value_by_hand():
    net = small_mlp()
    x = torch.randn(5, 4, 2, dtype=torch.float64)
    e = torch.randn_like(x)
    t = torch.tensor([0.9, 0.5, 0.3, 0.8, 0.6], dtype=torch.float64)
    r = torch.tensor([0.1, 0.5, 0.0, 0.4, 0.6], dtype=torch.float64)
    loss, m = losses.meanflow_loss(net, x, None, t=t, r=r, noise=e, adaptive_p=1.0,
                                   adaptive_c=1e-3)
    tb, rb = t.view(-1, 1, 1), r.view(-1, 1, 1)
    z, v = (1 - tb) * x + tb * e, e - x
    h = 1e-5
    with torch.no_grad():
        dudt = (net(z + h * v, r, t + h) - net(z - h * v, r, t - h)) / (2 * h)
        err = (net(z, r, t) - (v - (tb - rb) * dudt)).pow(2).flatten(1).mean(1)
    expected = (err / (err + 1e-3)).mean()
    torch.testing.assert_close(loss.detach(), expected, atol=1e-7, rtol=1e-6)
    assert m["frac_r_neq_t"] == pytest.approx(0.6)


def test_meanflow_time_sampling():
    r, t = losses.sample_meanflow_times(20000, ratio_r_neq_t=0.25,
                                        generator=torch.Generator().manual_seed(0))
    assert torch.all(r <= t) and torch.all((t > 0) & (t < 1))
    assert abs((r != t).float().mean().item() - 0.25) < 0.02


def _oracle_error(net, g, n=512):
    """``mean ||u_theta(z, r, t) - u*(z, r, t)||^2`` on fixed draws, half with ``r < t``."""
    gen = torch.Generator().manual_seed(9)
    t = torch.rand(n, generator=gen, dtype=torch.float64) * 0.9 + 0.1
    r = torch.where(torch.arange(n) % 2 == 0, t * torch.rand(n, generator=gen,
                                                             dtype=torch.float64), t)
    z = (1 - t[:, None]) * g.sample(n, gen) + t[:, None] * torch.randn(n, 2, generator=gen,
                                                                         dtype=torch.float64)
    u_star = g.average_velocity(z, r, t, n_steps=50)
    with torch.no_grad():
        u = net(z.float(), r.float(), t.float()).double()
    return (u - u_star).pow(2).sum(1).mean().item()


@pytest.mark.parametrize("name", sorted(losses.OBJECTIVES))
def test_each_objective_trains_on_2d_toy(name):
    # MeanFlow's own loss is a poor progress measure (its target moves with the network and
    # the adaptive weight keeps it near 1), so it is judged by the error against u*.
    g = toy.four_modes()
    torch.manual_seed(0)
    net = nets.ResidualMLP((2,), width=64, depth=2)
    opt = torch.optim.Adam(net.parameters(), lr=2e-3)
    gen = torch.Generator().manual_seed(0)
    loss_fn = losses.OBJECTIVES[name].loss

    def progress():
        if name == "meanflow":
            return _oracle_error(net, g)
        torch.manual_seed(123)
        xs = g.sample(2048, torch.Generator().manual_seed(9)).float()
        return loss_fn(net, xs, None)[1]["mse"]

    before = progress()
    for _ in range(250):
        x = g.sample(256, gen).float()
        loss, metrics = loss_fn(net, x, None)
        opt.zero_grad()
        loss.backward()
        opt.step()
        assert all(isinstance(v, float) for v in metrics.values())
    after = progress()
    assert after < 0.6 * before, (before, after)


def test_shortcut_self_consistency_target_by_hand():
    """Every row a bootstrap row (``bootstrap_frac = 1``), the loss rebuilt row by row from
    the same draws (noise, level ``j``, grid cell): ``d = 2^-j``, ``t = d (cell + 1)``,
    ``h = d / 2``, two half steps ``u1 = u(z, t - h, t)``, ``z' = z - h u1``,
    ``u2 = u(z', t - d, t - h)`` (at the smallest ``d = 1 / max_steps`` the instantaneous
    ``u(z, t, t)`` and ``u(z', t - h, t - h)``), target ``(u1 + u2) / 2`` for the big step
    ``u(z, t - d, t)``."""
    net = small_mlp()
    x = torch.randn(6, 4, 2, dtype=torch.float64)
    loss, m = losses.shortcut_loss(net, x, None, bootstrap_frac=1.0, max_steps=4,
                                   generator=torch.Generator().manual_seed(3))
    g = torch.Generator().manual_seed(3)  # the loss's draws, in its order
    e = torch.randn(x.shape, generator=g)
    levels = torch.randint(0, 3, (6,), generator=g).tolist()
    cells = torch.rand(6, generator=g).tolist()
    assert {0, 2} <= set(levels)  # the biggest step and the smallest, instantaneous one

    def u(z, r, t):
        return net(z[None], torch.tensor([r], dtype=x.dtype), torch.tensor([t], dtype=x.dtype),
                   None)[0]

    errors = []
    with torch.no_grad():
        for i, (j, cell) in enumerate(zip(levels, cells, strict=True)):
            d = 2.0 ** -j
            t = d * (math.floor(cell * 2 ** j) + 1)
            h = d / 2
            z = (1 - t) * x[i] + t * e[i]
            first = u(z, t if j == 2 else t - h, t)
            second = u(z - h * first, t - h if j == 2 else t - d, t - h)
            errors.append(((u(z, t - d, t) - (first + second) / 2) ** 2).mean().item())
    assert loss.item() == pytest.approx(sum(errors) / 6, rel=1e-12)
    assert m["self_consistency"] == pytest.approx(loss.item(), rel=1e-12)
    assert math.isnan(m["mse"])  # no flow-matching row


# ------------------------------------------------------------------------------- registry
def test_objective_specs_hold_every_table_of_an_objective():
    # the tables that used to be spread over samplers / policy / train / repro
    valid = {"meanflow": ("meanflow", "hybridflow", "euler", "meanflow_printed"),
             "flow_matching": ("euler",), "ddpm": ("ddim", "ddim_trailing"),
             "shortcut": ("shortcut", "euler")}
    default = {"meanflow": "hybridflow", "flow_matching": "euler", "ddpm": "ddim",
               "shortcut": "shortcut"}
    val = {"meanflow": (("meanflow", 1), ("meanflow", 2), ("meanflow", 4), ("hybridflow", 2)),
           "flow_matching": (("euler", 1), ("euler", 4), ("euler", 16)),
           "ddpm": (("ddim", 4), ("ddim", 16)), "shortcut": (("shortcut", 1), ("shortcut", 4))}
    multi = {"meanflow": "meanflow", "flow_matching": "euler", "ddpm": "ddim",
             "shortcut": "shortcut"}
    fns = {"meanflow": losses.meanflow_loss, "flow_matching": losses.flow_matching_loss,
           "ddpm": losses.ddpm_loss, "shortcut": losses.shortcut_loss}
    assert list(losses.OBJECTIVES) == ["meanflow", "flow_matching", "ddpm", "shortcut"]
    for name, spec in losses.OBJECTIVES.items():
        assert isinstance(spec, losses.ObjectiveSpec) and losses.objective(name) is spec
        assert spec.loss is fns[name] and spec.samplers == valid[name]
        assert spec.default_sampler == default[name] and spec.val_samplers == val[name]
        assert spec.multi_step_sampler == multi[name]
        assert spec.own_generator == (name == "shortcut")
        assert all(s in samplers.SAMPLERS for s in spec.samplers)
    with pytest.raises(AttributeError):  # frozen
        losses.OBJECTIVES["ddpm"].default_sampler = "euler"
    with pytest.raises(ValueError, match="unknown objective 'gan'"):
        losses.objective("gan")


def test_check_sampler():
    assert losses.check_sampler("meanflow", "meanflow_printed") == "meanflow_printed"
    assert losses.check_sampler("shortcut", "euler") == "euler"
    with pytest.raises(ValueError, match=r"sampler 'hybridflow' does not fit objective "
                                         r"'ddpm'; valid: \['ddim', 'ddim_trailing'\]"):
        losses.check_sampler("ddpm", "hybridflow")
    with pytest.raises(ValueError, match="unknown objective"):
        losses.check_sampler("gan", "euler")


def test_objective_spec_rejects_inconsistent_samplers():
    spec = losses.OBJECTIVES["flow_matching"]
    with pytest.raises(ValueError, match=r"unknown sampler\(s\) \['rk4'\]"):
        losses.ObjectiveSpec(spec.loss, spec.draws, "euler", ("euler", "rk4"),
                             (("euler", 4),), "euler")
    with pytest.raises(ValueError, match=r"\['ddim'\] are used but not listed"):
        losses.ObjectiveSpec(spec.loss, spec.draws, "ddim", ("euler",), (("euler", 4),),
                             "euler")


def test_draws_are_the_losses_random_inputs_from_one_generator():
    # the draws of a global batch: noise first, then the objective's times, all from one
    # generator (what train.loss_draws drew before the registry)
    n, shape = 6, (4, 2)

    def gen():
        return torch.Generator().manual_seed(11)

    g = gen()
    noise = torch.randn((n, *shape), generator=g)
    r, t = losses.sample_meanflow_times(n, generator=g)
    expected = {"meanflow": {"r": r, "t": t, "noise": noise}}
    g = gen()
    noise = torch.randn((n, *shape), generator=g)
    expected["flow_matching"] = {"t": torch.rand(n, generator=g), "noise": noise}
    g = gen()
    noise = torch.randn((n, *shape), generator=g)
    expected["ddpm"] = {"k": torch.randint(0, 100, (n,), generator=g), "noise": noise}
    expected["shortcut"] = {"noise": torch.randn((n, *shape), generator=gen())}
    for name, spec in losses.OBJECTIVES.items():
        got = spec.draws(n, shape, gen())
        assert got.keys() == expected[name].keys(), name
        assert all(torch.equal(got[k], v) for k, v in expected[name].items()), name
        # the draws fit the loss: it takes them as keyword arguments
        net = small_mlp(dtype=torch.float32)
        loss, _ = spec.loss(net, torch.randn(n, *shape), None, **got,
                            **({"generator": gen()} if spec.own_generator else {}))
        assert torch.isfinite(loss)
    # the fixed draws fix the loss: the same draws give the same value
    net, x = small_mlp(dtype=torch.float32), torch.randn(n, *shape)
    spec = losses.OBJECTIVES["ddpm"]
    a = spec.loss(net, x, None, **spec.draws(n, shape, gen()))[0]
    b = spec.loss(net, x, None, **spec.draws(n, shape, gen()))[0]
    assert torch.equal(a, b)


# ------------------------------------------------------------------------------------ DDP
def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _ddp_worker(rank, world, port, x, t, r, e, out_dir):
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    dist.init_process_group("gloo", rank=rank, world_size=world)
    try:
        net = torch.nn.parallel.DistributedDataParallel(small_mlp(dtype=torch.float32))
        n = x.shape[0] // world
        sl = slice(rank * n, (rank + 1) * n)
        loss, _ = losses.meanflow_loss(net, x[sl], None, t=t[sl], r=r[sl], noise=e[sl])
        loss.backward()
        if rank == 0:
            grads = {k: p.grad for k, p in net.module.named_parameters()}
            torch.save(grads, os.path.join(out_dir, "grads.pt"))
    finally:
        dist.destroy_process_group()


@pytest.mark.slow
def test_meanflow_ddp_gradients_match_single_process(tmp_path):
    gen = torch.Generator().manual_seed(0)
    x = torch.randn(8, 4, 2, generator=gen)
    e = torch.randn(8, 4, 2, generator=gen)
    t = torch.rand(8, generator=gen) * 0.9 + 0.05
    r = torch.where(torch.arange(8) % 2 == 0, t * 0.3, t)
    mp.spawn(_ddp_worker, args=(2, _free_port(), x, t, r, e, str(tmp_path)), nprocs=2)
    ddp_grads = torch.load(tmp_path / "grads.pt")
    net = small_mlp(dtype=torch.float32)
    loss, _ = losses.meanflow_loss(net, x, None, t=t, r=r, noise=e)
    loss.backward()
    for k, p in net.named_parameters():
        torch.testing.assert_close(ddp_grads[k], p.grad, atol=1e-6, rtol=1e-5)
