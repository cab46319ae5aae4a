"""Training objectives, each ``loss_fn(net, x, cond, **options) -> (scalar loss, metrics)``.

``x: (B, ...)`` clean actions (normalised), ``cond: (B, Dc)`` or ``None``. Path and time
convention: ``z_t = (1 - t) x + t e``, ``e ~ N(0, I)``, conditional velocity ``v = e - x``;
``t = 1`` is noise. Optional ``t``, ``r``, ``noise`` arguments fix the random draws (tests,
and comparing a DDP run with a single process on the same global batch).

- ``meanflow_loss`` (Geng et al. 2025): ``u_tgt = v - (t - r) du/dt`` with
  ``du/dt = J_z u . v + d_t u`` from an exact forward-mode JVP (the network's own
  ``net.jvp`` where it has one, else ``torch.func.jvp``; tangents ``(v, 0, 1)`` for
  ``(z, r, t)``), stop-gradient on the target, adaptive weight
  ``w = 1 / sg(||u - u_tgt||^2 + c)^p``. Its recipe is ``MeanFlowOptions``: the share of
  pairs with ``r != t``, the ``(r, t)`` sampler (logit-normal, uniform, or a long-jump
  mixture), ``p``, MP1's guidance-mixed velocity ``v^ = w v + (1 - w) sg(u(z, t, t))`` in
  place of ``v``, and the Improved Mean Flows target (``target="imf"``:
  ``||u(z, r, t) + (t - r) sg(du/dt) - v||^2`` with the JVP tangent ``sg(u(z, t, t))``).
- ``flow_matching_loss`` (ReFlow): ``||u(z_t, t, t) - v||^2``, ``t ~ U(0, 1)`` (or
  logit-normal, ``FlowMatchingOptions``).
- ``ddpm_loss`` (Diffusion Policy): epsilon prediction on the 100-step ``squaredcos_cap_v2``
  schedule, the network called at ``r = t = k / 100``.
- ``shortcut_loss`` (Frans et al. 2024): flow matching at ``d = t - r = 0`` plus, on a
  fraction of the batch, self-consistency ``u(z, t - 2h, t) = (u(z, t - h, t) + u(z', t - 2h,
  t - h)) / 2`` with ``z' = z - h u(z, t - h, t)``, on the dyadic grid of ``d = 2h``.

Each objective's recipe is a frozen options dataclass (``ObjectiveSpec.options``), validated
on construction; ``TrainConfig.loss`` holds its fields (``{}``: the defaults, which are the
recipes of the first release). A loss takes ``options=`` or its fields as keywords.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch.nn.parallel import DistributedDataParallel

from . import samplers
from .recipes import (
    FlowMatchingOptions,
    MeanFlowOptions,
    ShortcutOptions,
    resolve_options,
    sample_meanflow_times,
    sample_times,
)


def _bcast(s: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    """``(B,) -> (B, 1, ..., 1)`` broadcastable against ``like``."""
    return s.view(-1, *([1] * (like.ndim - 1)))


def _unwrap(net):
    """The module inside a DDP wrapper (``torch.func`` transforms cannot see through DDP)."""
    return net.module if isinstance(net, DistributedDataParallel) else net


def _per_sample_mse(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return (a - b).pow(2).flatten(1).mean(dim=1)


def meanflow_dudt(net, z, r, t, cond, v) -> torch.Tensor:
    """Total derivative ``du/dt = J_z u . v + d_t u`` along the path, exact forward-mode JVP.

    The JVP with tangents ``(v, 0, 1)`` for ``(z, r, t)``: the network's own tangent-carrying
    forward ``net.jvp(z, r, t, cond, dz, dr, dt) -> (u, du)`` where it has one (both
    ``nets`` networks; the same derivative at ~2x a forward pass instead of ``torch.func.jvp``'s
    4-6x on a CPU), else ``torch.func.jvp``. Computed without grad on the module inside any
    DDP wrapper. Rows with ``r == t`` are skipped (their ``du/dt`` is multiplied by
    ``t - r = 0`` in the target), which is exact for networks that treat batch rows
    independently (no BatchNorm). Returns ``(B, ...)``.
    """
    inner = _unwrap(net)
    dudt = torch.zeros_like(z)
    idx = (t != r).nonzero(as_tuple=True)[0]
    if idx.numel() == 0:
        return dudt
    c = None if cond is None else cond[idx].detach()
    primals = (z[idx], r[idx], t[idx])
    tangents = (v[idx], torch.zeros_like(primals[1]), torch.ones_like(primals[2]))
    with torch.no_grad():
        if hasattr(inner, "jvp"):
            _, jvp = inner.jvp(*primals, c, *tangents)
        else:
            _, jvp = torch.func.jvp(lambda z_, r_, t_: inner(z_, r_, t_, c), primals, tangents)
    dudt[idx] = jvp
    return dudt


def meanflow_target(net, z, r, t, cond, v) -> torch.Tensor:
    """Stop-gradient regression target ``v - (t - r) du/dt``, ``(B, ...)``.

    Its conditional mean given ``z_t`` is the true average velocity ``u*`` (the MeanFlow
    identity, since ``du/dt`` is linear in ``v`` and ``E[v | z_t] = v*``).
    """
    scale = _bcast(t - r, z)
    return (v - scale * meanflow_dudt(net, z, r, t, cond, v)).detach()


def instantaneous_velocity(net, z, t, cond) -> torch.Tensor:
    """``sg(u(z, t, t, cond))``, ``(B, ...)``: the network's own velocity (ReFlow mode)."""
    with torch.no_grad():
        return _unwrap(net)(z, t, t, None if cond is None else cond.detach()).detach()


def meanflow_loss(net, x, cond=None, options: MeanFlowOptions | None = None, *, t=None, r=None,
                  noise=None, generator=None, **fields):
    """MeanFlow objective (``MeanFlowOptions``). Returns ``(loss, {"loss", "mse",
    "frac_r_neq_t"})``.

    With ``v^ = w v + (1 - w) sg(u(z_t, t, t))`` (``v^ = v`` at ``w = 1``), per sample:
    ``target="meanflow"``: ``err = ||u(z_t, r, t) - sg(v^ - (t - r) du/dt)||^2`` with the JVP
    tangent ``v^``; ``target="imf"``: ``err = ||u(z_t, r, t) + (t - r) sg(du/dt) - v^||^2``
    with the tangent ``sg(u(z_t, t, t))``. Both mean over elements; then
    ``loss = mean(err / sg(err + c)^p)``, ``p = 0`` the plain MSE.
    """
    o = resolve_options(MeanFlowOptions, options, fields)
    b = x.shape[0]
    if (t is None) != (r is None):
        raise ValueError("give both t and r, or neither")
    if t is None:
        r, t = sample_meanflow_times(b, o, generator, x.device)
    e = torch.randn(x.shape, generator=generator, device=x.device) if noise is None else noise
    tb = _bcast(t, x)
    z = (1 - tb) * x + tb * e
    v = e - x
    needs_v_inst = o.guidance_w != 1 or o.target == "imf"
    v_inst = instantaneous_velocity(net, z, t, cond) if needs_v_inst else None
    if o.guidance_w != 1:
        v = o.guidance_w * v + (1 - o.guidance_w) * v_inst
    u = net(z, r, t, cond)  # the primal through the (possibly DDP) wrapper
    if o.target == "imf":
        dudt = meanflow_dudt(net, z, r, t, cond, v_inst)
        err = _per_sample_mse(u + _bcast(t - r, z) * dudt.detach(), v.detach())
    else:
        err = _per_sample_mse(u, meanflow_target(net, z, r, t, cond, v))
    w = 1.0 / (err.detach() + o.adaptive_c).pow(o.adaptive_p)
    loss = (w * err).mean()
    return loss, {"loss": loss.item(), "mse": err.mean().item(),
                  "frac_r_neq_t": (t != r).float().mean().item()}


def flow_matching_loss(net, x, cond=None, options: FlowMatchingOptions | None = None, *,
                       t=None, noise=None, generator=None, **fields):
    """ReFlow / flow matching: ``mean ||u(z_t, t, t) - (e - x)||^2``, ``t ~ U(0, 1)`` (or
    ``options.time_sampler``)."""
    o = resolve_options(FlowMatchingOptions, options, fields)
    b = x.shape[0]
    if t is None:
        t = sample_times(b, o.time_sampler, o.time_mean, o.time_std, generator, x.device)
    e = torch.randn(x.shape, generator=generator, device=x.device) if noise is None else noise
    tb = _bcast(t, x)
    z = (1 - tb) * x + tb * e
    loss = _per_sample_mse(net(z, t, t, cond), e - x).mean()
    return loss, {"loss": loss.item(), "mse": loss.item()}


def ddpm_loss(net, x, cond=None, *, k=None, noise=None, generator=None):
    """Epsilon prediction: ``z_k = sqrt(abar_k) x + sqrt(1 - abar_k) e``,
    ``mean ||net(z_k, k/100, k/100) - e||^2``, ``k ~ U{0, ..., 99}``. No recipe options (its
    sampler's timestep spacing is a sampler: ``ddim`` is diffusers' "leading",
    ``ddim_trailing`` its "trailing")."""
    b = x.shape[0]
    n = samplers.DDPM_TRAIN_STEPS
    if k is None:
        k = torch.randint(0, n, (b,), generator=generator, device=x.device)
    e = torch.randn(x.shape, generator=generator, device=x.device) if noise is None else noise
    abar = samplers.ddpm_alphas_cumprod(n).to(device=x.device, dtype=x.dtype)[k]
    ab = _bcast(abar, x)
    z = ab.sqrt() * x + (1 - ab).sqrt() * e
    tk = k.to(x.dtype) / n
    loss = _per_sample_mse(net(z, tk, tk, cond), e).mean()
    return loss, {"loss": loss.item(), "mse": loss.item()}


def shortcut_loss(net, x, cond=None, options: ShortcutOptions | None = None, *,
                  max_steps: int = samplers.SHORTCUT_MAX_STEPS, noise=None, generator=None,
                  **fields):
    """Shortcut model objective (Frans et al.), ``d = t - r``.

    The first ``round(bootstrap_frac * B)`` rows get ``d = 2^-j`` (``j`` uniform in
    ``0 .. log2(max_steps)``), ``t`` uniform on the grid ``{d, 2d, ..., 1}`` and the
    stop-gradient self-consistency target from two half steps of size ``h = d / 2``; at the
    smallest ``d = 1 / max_steps`` the half steps use the instantaneous velocity (``d = 0``).
    The other rows are flow matching at ``d = 0`` with ``t ~ U(0, 1)`` (or
    ``options.time_sampler``). ``bootstrap_frac`` is ``ShortcutOptions``'.
    """
    o = resolve_options(ShortcutOptions, options, fields)
    b = x.shape[0]
    nb = int(round(o.bootstrap_frac * b))
    e = torch.randn(x.shape, generator=generator, device=x.device) if noise is None else noise
    dev = x.device
    levels = int(math.log2(max_steps))
    # bootstrap part
    j = torch.randint(0, levels + 1, (nb,), generator=generator, device=dev)
    d = 2.0 ** (-j.to(x.dtype))
    n_cells = (1.0 / d).round()
    t_b = d * (torch.floor(torch.rand(nb, generator=generator, device=dev) * n_cells) + 1)
    # flow-matching part
    t_f = sample_times(b - nb, o.time_sampler, o.time_mean, o.time_std, generator, dev)
    t = torch.cat([t_b, t_f])
    r = torch.cat([t_b - d, t_f])
    tb = _bcast(t, x)
    z = (1 - tb) * x + tb * e
    target = e - x
    if nb:
        zb, cb = z[:nb], None if cond is None else cond[:nb].detach()
        h = d / 2
        # half steps of size h; at the smallest d they use the instantaneous velocity
        smallest = j == levels
        r1 = torch.where(smallest, t_b, t_b - h)
        with torch.no_grad():
            inner = _unwrap(net)
            u1 = inner(zb, r1, t_b, cb)
            z_mid = zb - _bcast(h, zb) * u1
            r2 = torch.where(smallest, t_b - h, t_b - d)
            u2 = inner(z_mid, r2, t_b - h, cb)
        target = torch.cat([(u1 + u2) / 2, target[nb:]])
    err = _per_sample_mse(net(z, r, t, cond), target.detach())
    loss = err.mean()
    metrics = {"loss": loss.item(), "mse": err[nb:].mean().item() if nb < b else float("nan"),
               "self_consistency": err[:nb].mean().item() if nb else float("nan")}
    return loss, metrics


# ------------------------------------------------------------------------------ registry
def _draws_meanflow(n: int, shape: tuple[int, ...], g: torch.Generator,
                    options: MeanFlowOptions | None = None) -> dict:
    noise = torch.randn((n, *shape), generator=g)
    r, t = sample_meanflow_times(n, options, generator=g)
    return {"r": r, "t": t, "noise": noise}


def _draws_flow_matching(n: int, shape: tuple[int, ...], g: torch.Generator,
                         options: FlowMatchingOptions | None = None) -> dict:
    o = options or FlowMatchingOptions()
    noise = torch.randn((n, *shape), generator=g)
    return {"t": sample_times(n, o.time_sampler, o.time_mean, o.time_std, g), "noise": noise}


def _draws_ddpm(n: int, shape: tuple[int, ...], g: torch.Generator, options=None) -> dict:
    noise = torch.randn((n, *shape), generator=g)
    return {"k": torch.randint(0, samplers.DDPM_TRAIN_STEPS, (n,), generator=g), "noise": noise}


def _draws_noise(n: int, shape: tuple[int, ...], g: torch.Generator, options=None) -> dict:
    return {"noise": torch.randn((n, *shape), generator=g)}


@dataclass(frozen=True)
class ObjectiveSpec:
    """A training objective and everything the rest of the package needs to know about it.

    Attributes:
        loss: ``loss(net, x, cond, options, **draws) -> (scalar loss, metrics)``.
        draws: ``draws(n, shape, generator, options) -> dict`` of the loss's random inputs
            for a global batch of ``n`` chunks shaped ``shape`` (``noise (n, *shape)`` and
            the times), so a training step's draws depend only on its generator and a DDP
            rank takes its rows of them.
        options: the frozen dataclass of the objective's recipe (``TrainConfig.loss`` holds
            its fields; the loss takes an instance as ``options``), ``None`` for none.
        default_sampler: the sampler a policy trained with it uses by default.
        samplers: the samplers that fit its network (``samplers.SAMPLERS`` names).
        val_samplers: the ``(sampler, steps)`` whose validation loss training logs
            (columns ``val_<sampler>_<steps>``).
        multi_step_sampler: its sampler in the success-vs-steps sweep (Fig. 5).
        own_generator: the loss also draws rows itself and takes a per-rank ``generator``
            (shortcut's bootstrap rows): resume is exact, DDP is not rank-invariant.
    """

    loss: Callable
    draws: Callable[[int, tuple[int, ...], torch.Generator], dict]
    default_sampler: str
    samplers: tuple[str, ...]
    val_samplers: tuple[tuple[str, int], ...]
    multi_step_sampler: str
    options: type | None = None
    own_generator: bool = False

    def __post_init__(self):
        named = {self.default_sampler, self.multi_step_sampler, *(s for s, _ in self.val_samplers)}
        unknown = sorted((set(self.samplers) | named) - set(samplers.SAMPLERS))
        if unknown:
            raise ValueError(f"unknown sampler(s) {unknown}; known: {sorted(samplers.SAMPLERS)}")
        if not named <= set(self.samplers):
            raise ValueError(f"samplers {sorted(named - set(self.samplers))} are used but not "
                             f"listed in samplers={self.samplers}")


# To add an objective: write its loss above (imitate ``flow_matching_loss``) and its draws,
# then add one entry here; training, policies, evaluation, the benchmark and the
# reproduction read everything from this table.
OBJECTIVES: dict[str, ObjectiveSpec] = {
    "meanflow": ObjectiveSpec(
        meanflow_loss, _draws_meanflow, "hybridflow",
        ("meanflow", "hybridflow", "euler", "meanflow_printed"),
        (("meanflow", 1), ("meanflow", 2), ("meanflow", 4), ("hybridflow", 2)), "meanflow",
        MeanFlowOptions),
    "flow_matching": ObjectiveSpec(
        flow_matching_loss, _draws_flow_matching, "euler", ("euler",),
        (("euler", 1), ("euler", 4), ("euler", 16)), "euler", FlowMatchingOptions),
    "ddpm": ObjectiveSpec(
        ddpm_loss, _draws_ddpm, "ddim", ("ddim", "ddim_trailing"), (("ddim", 4), ("ddim", 16)),
        "ddim"),
    "shortcut": ObjectiveSpec(
        shortcut_loss, _draws_noise, "shortcut", ("shortcut", "euler"),
        (("shortcut", 1), ("shortcut", 4)), "shortcut", ShortcutOptions, own_generator=True),
}


def objective(name: str) -> ObjectiveSpec:
    """The ``ObjectiveSpec`` of ``name``; ``ValueError`` naming the known ones otherwise."""
    if name not in OBJECTIVES:
        raise ValueError(f"unknown objective {name!r}; known: {sorted(OBJECTIVES)}")
    return OBJECTIVES[name]


def objective_options(name: str, fields=None):
    """The validated options of objective ``name`` from a dict of its fields (``None`` or
    ``{}``: the defaults; ``None`` for an objective without options); ``ValueError`` naming
    unknown fields."""
    cls = objective(name).options
    fields = dict(fields or {})
    known = [] if cls is None else [f.name for f in dataclasses.fields(cls)]
    unknown = sorted(set(fields) - set(known))
    if unknown:
        raise ValueError(f"unknown loss option(s) {unknown} for objective {name!r}; "
                         f"known: {known}")
    return None if cls is None else cls(**fields)


def check_sampler(objective_name: str, sampler: str) -> str:
    """``sampler`` if it fits a network trained with ``objective_name``, else ``ValueError``."""
    valid = objective(objective_name).samplers
    if sampler not in valid:
        raise ValueError(f"sampler {sampler!r} does not fit objective {objective_name!r}; "
                         f"valid: {list(valid)}")
    return sampler
