"""Networks with the one signature every objective and sampler uses: ``net(z, r, t, cond)``.

Shapes (``B`` batch, ``H`` horizon, ``Da`` action dimension, ``Dc`` condition dimension):

- ``z``: ``(B, H, Da)`` noisy action chunk (the residual MLP also takes any ``(B, ...)``);
- ``r``, ``t``: ``(B,)`` float times in ``[0, 1]`` (``t = 1`` noise, ``t = 0`` data);
- ``cond``: ``(B, Dc)`` observation embedding, or ``None`` when ``cond_dim == 0``;
- output: the average velocity ``u(z, r, t, cond)`` over ``[r, t]``, the same shape as ``z``.
  With ``r = t`` it is the instantaneous velocity (ReFlow mode); a DDPM network returns
  epsilon instead and is called with ``r = t = k / 100``.

Both networks embed ``t`` and the interval ``t - r`` separately with sinusoidal features of
``TIME_SCALE * t`` and condition every block by FiLM on ``[emb(t), emb(t - r), cond]``.
``TIME_SCALE = 100`` (the default ``time_scale``; MP1 feeds the raw ``t``, ``time_scale = 1``)
makes ``emb(k / 100)`` exactly Diffusion Policy's embedding of the
integer step ``k`` (a raw ``t`` in ``[0, 1]`` fed into an embedding built for integer steps
would be nearly constant). A larger scale resolves ``t`` more finely but inflates ``d_t u``
in the MeanFlow target: on the 2-D toy, ``TIME_SCALE = 1000`` let the target's MSE grow to
~1e3 within 2000 steps while 100 kept it ~1.

``ConditionalUnet1D`` follows Diffusion Policy's ``ConditionalUnet1D`` (Chi et al. 2023):
Conv1d residual blocks with GroupNorm and Mish, FiLM scale and bias, strided down-sampling and
transposed-convolution up-sampling over the horizon. Every network keeps a JSON-able
``config`` dict; ``make_network(net.config)`` rebuilds it.

Both networks also have ``net.jvp(z, r, t, cond, dz, dr, dt) -> (u, du)``: the forward pass
carrying a tangent layer by layer, ``du = J_z u dz + d_r u dr + d_t u dt`` (``cond`` has no
tangent), for MeanFlow's ``du/dt``. It is the exact derivative (``torch.func.jvp``'s, up to
rounding; ``tests/test_perf_equivalence.py`` checks it in float64) at a fraction of
``torch.func.jvp``'s cost on a CPU (``benchmarks/README.md``).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

TIME_SCALE = 100.0
_MISH_EXP_MAX = 20.0  # beyond x = 20, tanh(softplus(x)) = 1 - 8e-18 is 1 in float64


# ------------------------------------------------------------------ tangent rules (JVPs)
# Each rule maps a primal/tangent pair ``(x, dx)`` of equal shapes to ``(f(x), J_f(x) dx)``.
def _mish_jvp(x: torch.Tensor, dx: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``mish(x) = x q``, ``q = tanh(softplus(x)) = m / (m + 2)`` with ``m = n (n + 2)``,
    ``n = e^x``; ``mish'(x) = q + x (1 - q^2) sigmoid(x)`` with ``1 - q^2 = (1 + q) s``,
    ``s = 1 - q = 2 / (m + 2)`` (``q`` and ``s`` without cancellation) and
    ``sigmoid(x) = n / (n + 1)``. ``x`` is clamped to 20 inside ``q`` and the derivative's
    second term, which changes neither beyond float64 rounding (float32 and float64 only).
    One ``exp``: on this CPU ``F.mish`` and its derivative cost several times more."""
    xc = x.clamp(max=_MISH_EXP_MAX)
    n = xc.exp()
    m = n * (n + 2)
    inv = 1 / (m + 2)
    q, s = m * inv, 2 * inv
    return x * q, dx * (q + xc * s * (1 + q) * n / (n + 1))


def _group_norm_jvp(norm: nn.GroupNorm, x, dx):
    """GroupNorm on ``(B, C, *)``: per sample and group ``xh = (x - mean x) rstd``,
    ``rstd = (var x + eps)^(-1/2)``, ``y = w xh + b`` (per channel);
    ``dy = w rstd (dx - mean dx - xh mean(xh dx))``."""
    shape = (x.shape[0], norm.num_groups, -1)
    xg, dxg = x.reshape(shape), dx.reshape(shape)
    var, mean = torch.var_mean(xg, dim=-1, correction=0, keepdim=True)
    rstd = (var + norm.eps).rsqrt()
    xh = (xg - mean) * rstd
    dxh = rstd * (dxg - dxg.mean(-1, keepdim=True) - xh * (xh * dxg).mean(-1, keepdim=True))
    w = norm.weight.view(1, -1, *([1] * (x.ndim - 2)))
    return xh.view_as(x) * w + norm.bias.view_as(w), dxh.view_as(x) * w


def _layer_norm_jvp(norm: nn.LayerNorm, x, dx):
    """LayerNorm over the last dimension: the GroupNorm rule with one group per row."""
    var, mean = torch.var_mean(x, dim=-1, correction=0, keepdim=True)
    rstd = (var + norm.eps).rsqrt()
    xh = (x - mean) * rstd
    dxh = rstd * (dx - dx.mean(-1, keepdim=True) - xh * (xh * dx).mean(-1, keepdim=True))
    return xh * norm.weight + norm.bias, dxh * norm.weight


def _jvp(module: nn.Module, x: torch.Tensor, dx: torch.Tensor):
    """``(module(x), J dx)`` for the layers our networks are made of (and ``nn.Sequential``
    of them). The linear layers (Linear, Conv1d, ConvTranspose1d) map ``dx -> W dx``."""
    if isinstance(module, nn.Sequential):
        for m in module:
            x, dx = _jvp(m, x, dx)
        return x, dx
    if isinstance(module, nn.Identity):
        return x, dx
    if isinstance(module, nn.Linear):
        return module(x), F.linear(dx, module.weight)
    if isinstance(module, nn.Conv1d) and module.padding_mode == "zeros":
        return module(x), F.conv1d(dx, module.weight, None, module.stride, module.padding,
                                   module.dilation, module.groups)
    if isinstance(module, nn.ConvTranspose1d):
        return module(x), F.conv_transpose1d(dx, module.weight, None, module.stride,
                                             module.padding, module.output_padding,
                                             module.groups, module.dilation)
    if isinstance(module, nn.GroupNorm) and module.affine:
        return _group_norm_jvp(module, x, dx)
    if (isinstance(module, nn.LayerNorm) and module.bias is not None
            and len(module.normalized_shape) == 1):
        return _layer_norm_jvp(module, x, dx)
    if isinstance(module, nn.Mish):
        return _mish_jvp(x, dx)
    raise TypeError(f"no tangent rule for {module!r}")


class SinusoidalTimeEmbedding(nn.Module):
    """``t (B,) -> (B, dim)``: sin/cos features of ``scale * t``, then a 2-layer MLP."""

    def __init__(self, dim: int, scale: float = TIME_SCALE):
        super().__init__()
        if dim % 2:
            raise ValueError(f"time embedding dim must be even, got {dim}")
        if not scale > 0:
            raise ValueError(f"time embedding scale must be > 0, got {scale}")
        self.scale = float(scale)
        half = dim // 2
        freqs = torch.exp(-math.log(10000.0) * torch.arange(half) / max(half - 1, 1))
        self.register_buffer("freqs", freqs, persistent=False)
        self.mlp = nn.Sequential(nn.Linear(dim, 4 * dim), nn.Mish(), nn.Linear(4 * dim, dim))

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        arg = (self.scale * t)[:, None] * self.freqs[None, :]
        return self.mlp(torch.cat([arg.sin(), arg.cos()], dim=-1))

    def jvp(self, t: torch.Tensor, dt: torch.Tensor):
        """``(emb(t), J dt)``, each ``(B, dim)``: with ``a = scale t freqs``,
        ``d[sin a, cos a] = [cos a, -sin a] scale freqs dt``, then the MLP's rule."""
        arg = (self.scale * t)[:, None] * self.freqs[None, :]
        darg = (self.scale * dt)[:, None] * self.freqs[None, :]
        sin, cos = arg.sin(), arg.cos()
        return _jvp(self.mlp, torch.cat([sin, cos], dim=-1),
                    torch.cat([cos * darg, -sin * darg], dim=-1))


class Conv1dBlock(nn.Sequential):
    """Conv1d -> GroupNorm -> Mish on ``(B, C, H)``."""

    def __init__(self, c_in: int, c_out: int, kernel_size: int, n_groups: int):
        super().__init__(
            nn.Conv1d(c_in, c_out, kernel_size, padding=kernel_size // 2),
            nn.GroupNorm(n_groups, c_out),
            nn.Mish(),
        )


class ConditionalResidualBlock1D(nn.Module):
    """Two conv blocks; FiLM ``scale * h + bias`` from the embedding between them."""

    def __init__(self, c_in: int, c_out: int, emb_dim: int, kernel_size: int, n_groups: int):
        super().__init__()
        self.block1 = Conv1dBlock(c_in, c_out, kernel_size, n_groups)
        self.block2 = Conv1dBlock(c_out, c_out, kernel_size, n_groups)
        self.film = nn.Sequential(nn.Mish(), nn.Linear(emb_dim, 2 * c_out))
        self.skip = nn.Conv1d(c_in, c_out, 1) if c_in != c_out else nn.Identity()

    def forward(self, x: torch.Tensor, emb: torch.Tensor) -> torch.Tensor:
        scale, bias = self.film(emb)[:, :, None].chunk(2, dim=1)
        h = self.block1(x) * scale + bias
        return self.block2(h) + self.skip(x)

    def jvp(self, x, dx, emb, demb):
        """Tangent of ``forward`` (``x, dx: (B, C, H)``, ``emb, demb: (B, E)``), FiLM by the
        product rule ``d(a scale + bias) = da scale + a dscale + dbias``."""
        film, dfilm = _jvp(self.film, emb, demb)
        scale, bias = film[:, :, None].chunk(2, dim=1)
        dscale, dbias = dfilm[:, :, None].chunk(2, dim=1)
        a, da = _jvp(self.block1, x, dx)
        h, dh = _jvp(self.block2, a * scale + bias, da * scale + a * dscale + dbias)
        s, ds = _jvp(self.skip, x, dx)
        return h + s, dh + ds


class _TimeCondNet(nn.Module):
    """Shared part: embeddings of ``t`` and ``t - r`` concatenated with ``cond``.

    ``config`` records ``time_scale`` only when it is not ``TIME_SCALE``, so the saved
    configs of networks at the default are those of networks made before the option."""

    def __init__(self, cond_dim: int, time_dim: int, time_scale: float = TIME_SCALE):
        super().__init__()
        self.cond_dim = cond_dim
        self.emb_t = SinusoidalTimeEmbedding(time_dim, time_scale)
        self.emb_d = SinusoidalTimeEmbedding(time_dim, time_scale)
        self.emb_dim = 2 * time_dim + cond_dim
        self._scale = {} if time_scale == TIME_SCALE else {"time_scale": float(time_scale)}

    def embed(self, r: torch.Tensor, t: torch.Tensor, cond: torch.Tensor | None) -> torch.Tensor:
        parts = [self.emb_t(t), self.emb_d(t - r)]
        if self.cond_dim:
            if cond is None:
                raise ValueError(f"this network expects cond of shape (B, {self.cond_dim})")
            parts.append(cond)
        return torch.cat(parts, dim=-1)

    def embed_jvp(self, r, t, cond, dr, dt):
        """``(embed(r, t, cond), its tangent)``, each ``(B, emb_dim)``; ``cond`` has none."""
        e_t, de_t = self.emb_t.jvp(t, dt)
        e_d, de_d = self.emb_d.jvp(t - r, dt - dr)
        emb, demb = [e_t, e_d], [de_t, de_d]
        if self.cond_dim:
            if cond is None:
                raise ValueError(f"this network expects cond of shape (B, {self.cond_dim})")
            emb.append(cond)
            demb.append(torch.zeros_like(cond))
        return torch.cat(emb, dim=-1), torch.cat(demb, dim=-1)


class ConditionalUnet1D(_TimeCondNet):
    """Diffusion-Policy-style temporal U-Net, ``(B, H, Da) -> (B, H, Da)``.

    Args:
        action_dim: ``Da``.
        cond_dim: ``Dc`` (0 for unconditional).
        down_dims: channels per resolution level; the horizon is halved between levels, so
            ``H`` must be divisible by ``2 ** (len(down_dims) - 1)``.
        time_dim: width of each time embedding.
        kernel_size, n_groups: conv kernel and GroupNorm groups.
        time_scale: the embeddings see ``time_scale * t`` (``TIME_SCALE`` or MP1's 1).
    """

    def __init__(self, action_dim: int, cond_dim: int = 0, down_dims=(64, 128, 256),
                 time_dim: int = 64, kernel_size: int = 5, n_groups: int = 8,
                 time_scale: float = TIME_SCALE):
        super().__init__(cond_dim, time_dim, time_scale)
        down_dims = tuple(int(d) for d in down_dims)
        self.config = dict(kind="unet1d", action_dim=action_dim, cond_dim=cond_dim,
                           down_dims=list(down_dims), time_dim=time_dim,
                           kernel_size=kernel_size, n_groups=n_groups) | self._scale
        self.levels = len(down_dims)
        dims = (action_dim, *down_dims)
        block = lambda a, b: ConditionalResidualBlock1D(  # noqa: E731
            a, b, self.emb_dim, kernel_size, n_groups)
        self.down = nn.ModuleList()
        for i, (a, b) in enumerate(zip(dims[:-1], dims[1:], strict=True)):
            last = i == self.levels - 1
            self.down.append(nn.ModuleList([
                block(a, b), block(b, b),
                nn.Identity() if last else nn.Conv1d(b, b, 3, stride=2, padding=1)]))
        mid = down_dims[-1]
        self.mid = nn.ModuleList([block(mid, mid), block(mid, mid)])
        self.up = nn.ModuleList()
        for a, b in reversed(list(zip(down_dims[:-1], down_dims[1:], strict=True))):
            self.up.append(nn.ModuleList([
                block(2 * b, a), block(a, a), nn.ConvTranspose1d(a, a, 4, stride=2, padding=1)]))
        self.final = nn.Sequential(Conv1dBlock(down_dims[0], down_dims[0], kernel_size, n_groups),
                                   nn.Conv1d(down_dims[0], action_dim, 1))

    def _check(self, z):
        div = 2 ** (self.levels - 1)
        if z.ndim != 3 or z.shape[1] % div:
            raise ValueError(f"z must be (B, H, Da) with H divisible by {div}, "
                             f"got {tuple(z.shape)}")

    def forward(self, z, r, t, cond=None):
        self._check(z)
        emb = self.embed(r, t, cond)
        x = z.transpose(1, 2)  # (B, Da, H)
        skips = []
        for res1, res2, downsample in self.down:
            x = res2(res1(x, emb), emb)
            skips.append(x)
            x = downsample(x)
        for res in self.mid:
            x = res(x, emb)
        for res1, res2, upsample in self.up:
            x = torch.cat([x, skips.pop()], dim=1)  # as Diffusion Policy: the top skip is unused
            x = upsample(res2(res1(x, emb), emb))
        return self.final(x).transpose(1, 2)

    def jvp(self, z, r, t, cond, dz, dr, dt):
        """``(u, du)``, each ``(B, H, Da)``: ``forward`` and its tangent
        ``du = J_z u dz + d_r u dr + d_t u dt`` for ``dz: (B, H, Da)``, ``dr, dt: (B,)``."""
        self._check(z)
        emb, demb = self.embed_jvp(r, t, cond, dr, dt)
        x, dx = z.transpose(1, 2), dz.transpose(1, 2)
        skips = []
        for res1, res2, downsample in self.down:
            x, dx = res2.jvp(*res1.jvp(x, dx, emb, demb), emb, demb)
            skips.append((x, dx))
            x, dx = _jvp(downsample, x, dx)
        for res in self.mid:
            x, dx = res.jvp(x, dx, emb, demb)
        for res1, res2, upsample in self.up:
            s, ds = skips.pop()
            x, dx = res2.jvp(*res1.jvp(torch.cat([x, s], dim=1), torch.cat([dx, ds], dim=1),
                                       emb, demb), emb, demb)
            x, dx = _jvp(upsample, x, dx)
        u, du = _jvp(self.final, x, dx)
        return u.transpose(1, 2), du.transpose(1, 2)


class ResidualMLP(_TimeCondNet):
    """Residual MLP on the flattened input: ``(B, *shape) -> (B, *shape)``.

    Each block is ``h + W2 mish(W1 LN(h) * (1 + scale) + bias)`` with FiLM from the embedding.
    Used for the 2-D toy problems and as a cheap alternative backbone.
    """

    def __init__(self, shape, cond_dim: int = 0, width: int = 256, depth: int = 4,
                 time_dim: int = 64, time_scale: float = TIME_SCALE):
        super().__init__(cond_dim, time_dim, time_scale)
        shape = [int(s) for s in (shape if isinstance(shape, list | tuple) else [shape])]
        self.config = dict(kind="mlp", shape=shape, cond_dim=cond_dim, width=width, depth=depth,
                           time_dim=time_dim) | self._scale
        self.shape = tuple(shape)
        n = math.prod(shape)
        self.inp = nn.Linear(n, width)
        self.norms = nn.ModuleList([nn.LayerNorm(width) for _ in range(depth)])
        self.fc1 = nn.ModuleList([nn.Linear(width, width) for _ in range(depth)])
        self.fc2 = nn.ModuleList([nn.Linear(width, width) for _ in range(depth)])
        self.films = nn.ModuleList([nn.Linear(self.emb_dim, 2 * width) for _ in range(depth)])
        self.out = nn.Linear(width, n)

    def _check(self, z):
        if tuple(z.shape[1:]) != self.shape:
            raise ValueError(f"z must be (B, {self.shape}), got {tuple(z.shape)}")

    def forward(self, z, r, t, cond=None):
        self._check(z)
        emb = F.mish(self.embed(r, t, cond))
        h = self.inp(z.flatten(1))
        for norm, fc1, fc2, film in zip(self.norms, self.fc1, self.fc2, self.films, strict=True):
            scale, bias = film(emb).chunk(2, dim=-1)
            h = h + fc2(F.mish(fc1(norm(h)) * (1 + scale) + bias))
        return self.out(h).view_as(z)

    def jvp(self, z, r, t, cond, dz, dr, dt):
        """``(u, du)``, each ``(B, *shape)``: ``forward`` and its tangent
        ``du = J_z u dz + d_r u dr + d_t u dt`` (FiLM by the product rule)."""
        self._check(z)
        emb, demb = _mish_jvp(*self.embed_jvp(r, t, cond, dr, dt))
        h, dh = _jvp(self.inp, z.flatten(1), dz.flatten(1))
        for norm, fc1, fc2, film in zip(self.norms, self.fc1, self.fc2, self.films, strict=True):
            f, df = _jvp(film, emb, demb)
            (scale, bias), (dscale, dbias) = f.chunk(2, dim=-1), df.chunk(2, dim=-1)
            a, da = _jvp(fc1, *_jvp(norm, h, dh))
            g, dg = _mish_jvp(a * (1 + scale) + bias, da * (1 + scale) + a * dscale + dbias)
            o, do = _jvp(fc2, g, dg)
            h, dh = h + o, dh + do
        u, du = _jvp(self.out, h, dh)
        return u.view_as(z), du.view_as(z)


_KINDS = {"unet1d": ConditionalUnet1D, "mlp": ResidualMLP}


def make_network(config: dict) -> nn.Module:
    """Rebuild a network from its ``config`` dict (as saved in a checkpoint's JSON)."""
    config = dict(config)
    kind = config.pop("kind", None)
    if kind not in _KINDS:
        raise ValueError(f"unknown network kind {kind!r}; known: {sorted(_KINDS)}")
    return _KINDS[kind](**config)


def default_network(action_dim: int, horizon: int, cond_dim: int) -> nn.Module:
    """Diffusion Policy's temporal U-Net at a quarter of its width, for low-dim tasks.

    A 3-level ``ConditionalUnet1D`` with channels (64, 128, 256), 4.5M parameters at
    ``Da = 7``. On the 2-core CPU it costs 390-540 ms per training step at batch 64, so the
    ``full`` CPU profile trains ``ResidualMLP`` for every objective instead (``config.py``).
    """
    if horizon % 4:
        raise ValueError(f"horizon must be divisible by 4 for the default U-Net, got {horizon}")
    return ConditionalUnet1D(action_dim, cond_dim, down_dims=(64, 128, 256), time_dim=64)
