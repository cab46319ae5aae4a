"""Analytic oracles on a Gaussian mixture: the ground truth the tests and notebook 01 use.

Data ``x ~ sum_i w_i N(mu_i, s_i^2 I)`` in ``D`` dimensions, path ``z_t = (1 - t) x + t e``.
With ``a = 1 - t``, ``b = t`` and ``var_i(t) = a^2 s_i^2 + b^2``, the marginal is
``q_t = sum_i w_i N(a mu_i, var_i(t) I)`` and the marginal velocity ``v* = E[e - x | z_t]`` is

    v*(z, t) = sum_i gamma_i(z, t) [ (b - a s_i^2) / var_i(t) (z - a mu_i) - mu_i ],

with posterior weights ``gamma_i(z, t) proportional to w_i N(z; a mu_i, var_i(t) I)``.
The exact flow map ``Phi_{t -> r}`` integrates ``dz/dt = v*`` with RK4 in float64, and the
average velocity is ``u*(z, r, t) = (z - Phi_{t -> r}(z)) / (t - r)`` (``v*`` at ``r = t``).
Shapes: points ``(N, D)``, times scalar or ``(N,)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from . import losses, nets


@dataclass(frozen=True)
class GaussianMixture:
    """Isotropic Gaussian mixture. ``means: (M, D)``, ``stds: (M,)``, ``weights: (M,)``."""

    means: torch.Tensor
    stds: torch.Tensor
    weights: torch.Tensor

    def __post_init__(self):
        m = self.means
        if m.ndim != 2:
            raise ValueError(f"means must be (M, D), got {tuple(m.shape)}")
        if self.stds.shape != (m.shape[0],) or self.weights.shape != (m.shape[0],):
            raise ValueError("stds and weights must be (M,) with M = len(means)")
        if (self.stds <= 0).any() or (self.weights <= 0).any():
            raise ValueError("stds and weights must be positive")
        object.__setattr__(self, "means", m.double())
        object.__setattr__(self, "stds", self.stds.double())
        object.__setattr__(self, "weights", (self.weights / self.weights.sum()).double())

    @property
    def dim(self) -> int:
        return self.means.shape[1]

    # -------------------------------------------------------------------- sampling / density
    def sample(self, n: int, generator=None) -> torch.Tensor:
        """``x ~ p_data``, ``(n, D)`` float64."""
        i = torch.multinomial(self.weights, n, replacement=True, generator=generator)
        eps = torch.randn(n, self.dim, generator=generator, dtype=torch.float64)
        return self.means[i] + self.stds[i, None] * eps

    def sample_marginal(self, n: int, t: float, generator=None) -> torch.Tensor:
        """``z_t ~ q_t``, ``(n, D)``."""
        x = self.sample(n, generator)
        e = torch.randn(n, self.dim, generator=generator, dtype=torch.float64)
        return (1 - t) * x + t * e

    def _components(self, z, t):
        z = z.double()
        t = torch.as_tensor(t, dtype=torch.float64).expand(z.shape[0])[:, None]  # (N, 1)
        a, b = 1 - t, t
        var = a**2 * self.stds[None] ** 2 + b**2  # (N, M)
        diff = z[:, None, :] - a[:, :, None] * self.means[None]  # (N, M, D)
        logn = (-0.5 * diff.pow(2).sum(-1) / var
                - 0.5 * self.dim * torch.log(2 * math.pi * var))  # (N, M)
        logw = torch.log(self.weights)[None] + logn
        return a, b, var, diff, logw

    def log_prob(self, z: torch.Tensor, t: float = 0.0) -> torch.Tensor:
        """``log q_t(z)``, ``(N,)`` (``t = 0`` is the data density)."""
        return torch.logsumexp(self._components(z, t)[-1], dim=1)

    def marginal_variance(self, t: float) -> torch.Tensor:
        """Per-dimension variance of ``q_t``: ``(1 - t)^2 Var(x) + t^2``, ``(D,)``."""
        w = self.weights[:, None]
        mean = (w * self.means).sum(0)
        var_x = (w * (self.stds[:, None] ** 2 + self.means**2)).sum(0) - mean**2
        return (1 - t) ** 2 * var_x + t**2

    # ------------------------------------------------------------------------- velocities
    def velocity(self, z: torch.Tensor, t) -> torch.Tensor:
        """Marginal velocity ``v*(z, t)``, ``(N, D)`` float64."""
        a, b, var, diff, logw = self._components(z, t)
        gamma = torch.softmax(logw, dim=1)  # (N, M)
        s2 = self.stds[None] ** 2
        v_i = ((b - a * s2) / var)[:, :, None] * diff - self.means[None]  # (N, M, D)
        return (gamma[:, :, None] * v_i).sum(1)

    def velocity_jacobian(self, z: torch.Tensor, t: float) -> torch.Tensor:
        """``dv*/dz`` at each point, ``(N, D, D)`` (autograd of the closed form)."""
        z = z.double()
        f = lambda zz: self.velocity(zz[None], t)[0]  # noqa: E731
        return torch.vmap(torch.func.jacrev(f))(z)

    def flow(self, z: torch.Tensor, t, r, n_steps: int = 400) -> torch.Tensor:
        """Exact flow map ``Phi_{t -> r}(z)``: RK4 on ``dz/ds = v*(z, s)`` from ``s = t`` to
        ``r``. ``t``, ``r`` scalars or ``(N,)``. Returns ``(N, D)`` float64."""
        z = z.double()
        n = z.shape[0]
        t = torch.as_tensor(t, dtype=torch.float64).expand(n)
        r = torch.as_tensor(r, dtype=torch.float64).expand(n)
        h = (r - t) / n_steps  # (N,), negative when integrating towards data
        hz = h[:, None]
        s = t.clone()
        for _ in range(n_steps):
            k1 = self.velocity(z, s)
            k2 = self.velocity(z + 0.5 * hz * k1, s + 0.5 * h)
            k3 = self.velocity(z + 0.5 * hz * k2, s + 0.5 * h)
            k4 = self.velocity(z + hz * k3, s + h)
            z = z + hz / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
            s = s + h
        return z

    def average_velocity(self, z: torch.Tensor, r, t, n_steps: int = 400) -> torch.Tensor:
        """``u*(z, r, t) = (z - Phi_{t -> r}(z)) / (t - r)``; ``v*(z, t)`` where ``r = t``."""
        z = z.double()
        n = z.shape[0]
        t = torch.as_tensor(t, dtype=torch.float64).expand(n)
        r = torch.as_tensor(r, dtype=torch.float64).expand(n)
        same = (t - r).abs() < 1e-12
        u = self.velocity(z, t)
        if (~same).any():
            k = ~same
            zr = self.flow(z[k], t[k], r[k], n_steps)
            u[k] = (z[k] - zr) / (t[k] - r[k])[:, None]
        return u

    def lipschitz(self, t: float, n: int = 2048, generator=None) -> dict:
        """Spectral norm of ``dv*/dz`` over ``z ~ q_t``: ``{"mean", "max"}`` floats."""
        z = self.sample_marginal(n, t, generator)
        norms = torch.linalg.matrix_norm(self.velocity_jacobian(z, t), ord=2)
        return {"mean": norms.mean().item(), "max": norms.max().item()}


class OracleNet(torch.nn.Module):
    """``net(z, r, t, cond)`` that returns the exact ``u*`` (or ``v*`` when ``r = t``).

    Works on ``(B, D)`` or ``(B, 1, D)`` inputs and records every call's ``(r, t)`` in
    ``calls`` so tests can check how samplers use the network.
    """

    def __init__(self, mixture: GaussianMixture, n_steps: int = 400):
        super().__init__()
        self.mixture, self.n_steps, self.calls = mixture, n_steps, []

    def forward(self, z, r, t, cond=None):
        self.calls.append((r.detach().clone(), t.detach().clone(), z.detach().clone()))
        flat = z.reshape(z.shape[0], -1)
        u = self.mixture.average_velocity(flat, r, t, self.n_steps)
        return u.to(z.dtype).view_as(z)


def four_modes(dim: int = 2) -> GaussianMixture:
    """The default toy: 4 well-separated narrow modes (std 0.08) on the unit circle scaled to
    0.8, as a stand-in for multimodal, compact normalised action spaces."""
    ang = torch.arange(4, dtype=torch.float64) * (math.pi / 2) + math.pi / 4
    means = torch.zeros(4, dim, dtype=torch.float64)
    means[:, 0], means[:, 1] = 0.8 * ang.cos(), 0.8 * ang.sin()
    return GaussianMixture(means, torch.full((4,), 0.08), torch.tensor([0.3, 0.2, 0.3, 0.2]))


def knn_entropy(samples: torch.Tensor, k: int = 5) -> float:
    """Kozachenko-Leonenko k-NN estimate of the differential entropy ``H(p)`` in nats.

    ``H ~ psi(N) - psi(k) + log V_D + D / N sum_i log eps_i`` with ``eps_i`` the distance to
    the k-th neighbour and ``V_D`` the unit-ball volume. Consistent for continuous densities.
    """
    x = samples.double()
    n, d = x.shape
    dist = torch.cdist(x, x)
    dist.fill_diagonal_(float("inf"))
    eps = dist.kthvalue(k, dim=1).values
    log_vd = (d / 2) * math.log(math.pi) - math.lgamma(d / 2 + 1)
    return (torch.special.digamma(torch.tensor(float(n))) - torch.special.digamma(
        torch.tensor(float(k))) + log_vd + d * torch.log(eps).mean()).item()


def kl_to_marginal(samples: torch.Tensor, mixture: GaussianMixture, t: float,
                   k: int = 5) -> float:
    """``KL(p || q_t) = -H(p) - E_p[log q_t]`` with the k-NN entropy and the exact ``log q_t``.

    Only ``p`` (known by samples) is estimated; ``q_t`` is the closed-form marginal.
    """
    return -knn_entropy(samples, k) - mixture.log_prob(samples, t).mean().item()


# ------------------------------------------------------------------------ toy experiments
def train_toy(mixture: GaussianMixture, objective: str = "meanflow", steps: int = 3000,
              batch: int = 256, lr: float = 1e-3, width: int = 128, depth: int = 3,
              seed: int = 0, **loss_kwargs) -> torch.nn.Module:
    """Train a ``ResidualMLP`` on the mixture with one of ``losses.OBJECTIVES`` (Adam).

    Returns the network in eval mode; inputs ``(B, D)`` float32.
    """
    torch.manual_seed(seed)
    net = nets.ResidualMLP((mixture.dim,), width=width, depth=depth)
    opt = torch.optim.Adam(net.parameters(), lr=lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps)
    gen = torch.Generator().manual_seed(seed)
    loss_fn = losses.objective(objective).loss
    for _ in range(steps):
        loss, _ = loss_fn(net, mixture.sample(batch, gen).float(), None, **loss_kwargs)
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
    return net.eval()


def error_accumulation(net, mixture: GaussianMixture, z1: torch.Tensor, steps: int,
                       n_steps: int = 100) -> list[dict]:
    """Per-step error analysis of ``steps``-step MeanFlow against the exact flow.

    With the sampler ``z^{k+1} = z^k - h_k u_theta(z^k, t_{k+1}, t_k)``, the exact step map
    ``Phi_k = Phi_{t_k -> t_{k+1}}`` and the exact trajectory ``z*^{k+1} = Phi_k(z*^k)``:

    - ``e_k = Phi_k(z^k) - z^{k+1} = h_k (u* - u_theta)(z^k)``: the error of step ``k`` at
      the current, possibly off-track state (the paper's ``e_k``, which omits ``h_k``);
    - ``L_k = |Phi_k(z^k) - Phi_k(z*^k)| / |z^k - z*^k|``: the Lipschitz constant of the step
      map between the two points (the tightest one valid for them);
    - then ``|delta_{k+1}| <= L_k |delta_k| + |e_k|`` exactly, hence the bound
      ``|delta_K| <= sum_k prod_{j>k} L_j |e_k|`` (the paper writes ``(1 + L)^(K-1-k)``).

    Returns one dict per step ``k = 0..K-1`` with means over samples: ``t`` (= t_k), ``e``,
    ``delta`` (after the step), ``lip`` (``L_k``; NaN at ``k = 0``, where ``delta_0 = 0``) and
    ``bound``.
    """
    z1 = z1.double()
    grid = [1.0 - k / steps for k in range(steps)] + [0.0]
    z, z_star = z1, z1
    bound = torch.zeros(z1.shape[0], dtype=torch.float64)
    rows = []
    for k in range(steps):
        t_hi, t_lo = grid[k], grid[k + 1]
        b = z.shape[0]
        with torch.no_grad():
            u = net(z.float(), torch.full((b,), t_lo), torch.full((b,), t_hi)).double()
        z_next = z - (t_hi - t_lo) * u
        phi_z = mixture.flow(z, t_hi, t_lo, n_steps)
        z_star_next = mixture.flow(z_star, t_hi, t_lo, n_steps)
        e = (phi_z - z_next).norm(dim=1)
        gap = (z - z_star).norm(dim=1)
        on_track = gap <= 1e-12  # at k = 0 both start at z1: no Lipschitz ratio to take
        lip = (phi_z - z_star_next).norm(dim=1) / gap.clamp_min(1e-12)
        bound = torch.where(on_track, 0.0, lip * bound) + e
        z, z_star = z_next, z_star_next
        rows.append(dict(K=steps, k=k, t=t_hi, e=e.mean().item(),
                         delta=(z - z_star).norm(dim=1).mean().item(),
                         lip=lip[~on_track].mean().item() if (~on_track).any() else math.nan,
                         bound=bound.mean().item()))
    return rows


def paper_bound(rows: list[dict]) -> float:
    """The paper's ``sum_k (1 + L)^(K-1-k) |e_k|`` with one constant ``1 + L = max_k L_k``."""
    lips = [r["lip"] for r in rows if not math.isnan(r["lip"])]
    one_plus_l = max(lips, default=1.0)
    n = len(rows)
    return sum(one_plus_l ** (n - 1 - r["k"]) * r["e"] for r in rows)
