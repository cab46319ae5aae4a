"""The fast paths compute what the reference computes (issue 8).

``net.jvp`` (the networks' tangent-carrying forward, used by ``losses.meanflow_dudt``) against
``torch.func.jvp`` in float64 for both networks, with and without cond; the MeanFlow target
and the loss gradients with either JVP; the Mish tangent rule at extreme inputs.
"""

import pytest
import torch
import torch.nn.functional as F

from paper_repro import losses, nets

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
