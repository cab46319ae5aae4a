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


def _bcast(s: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    """``(B,) -> (B, 1, ..., 1)`` broadcastable against ``like``."""
    return s.view(-1, *([1] * (like.ndim - 1)))


def _unwrap(net):
    """The module inside a DDP wrapper (``torch.func`` transforms cannot see through DDP)."""
    return net.module if isinstance(net, DistributedDataParallel) else net


def _per_sample_mse(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return (a - b).pow(2).flatten(1).mean(dim=1)


def sample_logit_normal(n: int, mean: float, std: float, generator=None,
                        device=None) -> torch.Tensor:
    """``sigmoid(N(mean, std^2))``, shape ``(n,)``."""
    return torch.sigmoid(mean + std * torch.randn(n, generator=generator, device=device))


def sample_times(n: int, sampler: str, mean: float = 0.0, std: float = 1.0, generator=None,
                 device=None) -> torch.Tensor:
    """``(n,)`` times in ``(0, 1)``: ``"uniform"`` ``U(0, 1)`` or ``"logit_normal"``
    ``sigmoid(N(mean, std^2))``."""
    if sampler == "uniform":
        return torch.rand(n, generator=generator, device=device)
    return sample_logit_normal(n, mean, std, generator, device)


# --------------------------------------------------------------------------- recipes
TIME_SAMPLERS = ("logit_normal", "uniform")
MEANFLOW_TIME_SAMPLERS = (*TIME_SAMPLERS, "long_jump")
MEANFLOW_TARGETS = ("meanflow", "imf")
LONG_JUMP_T = (0.8, 1.0)  # the long-jump pairs: r = 0, t ~ U(0.8, 1) (HybridFlow's Global Jump)


def _check_number(name: str, value, low: float, high: float, low_open=False) -> None:
    if isinstance(value, bool) or not isinstance(value, int | float) or value != value:
        raise TypeError(f"loss.{name} must be a number, got {value!r}")
    if value < low or value > high or (low_open and value == low):
        raise ValueError(f"loss.{name} must be in {'(' if low_open else '['}{low}, {high}], "
                         f"got {value}")


def _check_choice(name: str, value, choices) -> None:
    if value not in choices:
        raise ValueError(f"unknown loss.{name} {value!r}; known: {', '.join(choices)}")


@dataclass(frozen=True)
class MeanFlowOptions:
    """The MeanFlow recipe (defaults: the reference MeanFlow's ImageNet setting, release 1's).

    Attributes:
        ratio_r_neq_t: share of the batch with ``r != t`` (the rest is flow matching).
        time_sampler: ``"logit_normal"`` (two draws of ``sigmoid(N(time_mean, time_std^2))``
            sorted so ``r <= t``), ``"uniform"`` (two ``U(0, 1)`` draws, sorted), or
            ``"long_jump"``: the logit-normal pairs, then a random ``long_jump_share`` of the
            batch replaced by ``r = 0, t ~ U(0.8, 1)`` (two logit-normal draws put only ~0.02%
            of pairs at ``t - r > 0.8``, the interval the Global Jump uses).
        time_mean, time_std: the logit-normal's parameters.
        long_jump_share: share of long-jump pairs (``time_sampler="long_jump"`` only, > 0).
        adaptive_p: adaptive weight power ``p`` (0: the plain MSE; MP1: 0.5).
        adaptive_c: adaptive weight constant ``c``.
        guidance_w: ``w`` of the guidance-mixed velocity ``v^ = w v + (1 - w) sg(u(z, t, t))``
            that replaces ``v`` as the JVP tangent and in the target (MP1: 2; 1: off).
        target: ``"meanflow"`` (regress ``u`` on ``sg(v^ - (t - r) du/dt)``) or ``"imf"``
            (Improved Mean Flows: regress ``V = u + (t - r) sg(du/dt)`` on ``v^``, the JVP
            tangent being the network's own ``sg(u(z, t, t))``).
    """

    ratio_r_neq_t: float = 0.25
    time_sampler: str = "logit_normal"
    time_mean: float = -0.4
    time_std: float = 1.0
    long_jump_share: float = 0.0
    adaptive_p: float = 1.0
    adaptive_c: float = 1e-3
    guidance_w: float = 1.0
    target: str = "meanflow"

    def __post_init__(self):
        _check_number("ratio_r_neq_t", self.ratio_r_neq_t, 0.0, 1.0)
        _check_choice("time_sampler", self.time_sampler, MEANFLOW_TIME_SAMPLERS)
        _check_number("time_mean", self.time_mean, -10.0, 10.0)
        _check_number("time_std", self.time_std, 0.0, 10.0, low_open=True)
        _check_number("long_jump_share", self.long_jump_share, 0.0, 1.0)
        if (self.time_sampler == "long_jump") != (self.long_jump_share > 0):
            raise ValueError("loss.long_jump_share > 0 goes with time_sampler='long_jump' "
                             f"(got {self.long_jump_share} with {self.time_sampler!r})")
        _check_number("adaptive_p", self.adaptive_p, 0.0, 4.0)
        _check_number("adaptive_c", self.adaptive_c, 0.0, 1.0, low_open=True)
        _check_number("guidance_w", self.guidance_w, 0.0, 10.0)
        _check_choice("target", self.target, MEANFLOW_TARGETS)


@dataclass(frozen=True)
class FlowMatchingOptions:
    """The flow-matching recipe: ``t ~ time_sampler`` (``"uniform"``, release 1's, or
    ``"logit_normal"`` with ``time_mean``, ``time_std``: SD3's, 0 and 1)."""

    time_sampler: str = "uniform"
    time_mean: float = 0.0
    time_std: float = 1.0

    def __post_init__(self):
        _check_choice("time_sampler", self.time_sampler, TIME_SAMPLERS)
        _check_number("time_mean", self.time_mean, -10.0, 10.0)
        _check_number("time_std", self.time_std, 0.0, 10.0, low_open=True)


@dataclass(frozen=True)
class ShortcutOptions(FlowMatchingOptions):
    """The shortcut recipe: ``bootstrap_frac`` of the batch on self-consistency targets, the
    rest flow matching with ``t ~ time_sampler`` (as ``FlowMatchingOptions``)."""

    bootstrap_frac: float = 0.25

    def __post_init__(self):
        super().__post_init__()
        _check_number("bootstrap_frac", self.bootstrap_frac, 0.0, 1.0)


def _options(cls, options, fields: dict):
    """``options`` (an instance of ``cls`` or ``None``: the defaults) with ``fields`` set."""
    if options is None:
        options = cls()
    if not isinstance(options, cls):
        raise TypeError(f"options must be a {cls.__name__}, got {options!r}")
    return dataclasses.replace(options, **fields) if fields else options


def sample_meanflow_times(n: int, options: MeanFlowOptions | None = None, generator=None,
                          device=None, **fields):
    """``(r, t)`` each ``(n,)`` from ``options.time_sampler`` (``MeanFlowOptions``), ``r <= t``;
    on a random ``1 - ratio_r_neq_t`` of the batch ``r = t`` (the flow-matching part), and
    with ``"long_jump"`` a random ``long_jump_share`` of it at ``r = 0, t ~ U(0.8, 1)``."""
    o = _options(MeanFlowOptions, options, fields)
    base = "uniform" if o.time_sampler == "uniform" else "logit_normal"
    a = sample_times(n, base, o.time_mean, o.time_std, generator, device)
    b = sample_times(n, base, o.time_mean, o.time_std, generator, device)
    t, r = torch.maximum(a, b), torch.minimum(a, b)
    keep = torch.rand(n, generator=generator, device=device) < o.ratio_r_neq_t
    r = torch.where(keep, r, t)
    if o.time_sampler == "long_jump":
        jump = torch.rand(n, generator=generator, device=device) < o.long_jump_share
        lo, hi = LONG_JUMP_T
        t_jump = lo + (hi - lo) * torch.rand(n, generator=generator, device=device)
        r, t = torch.where(jump, torch.zeros_like(r), r), torch.where(jump, t_jump, t)
    return r, t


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
    o = _options(MeanFlowOptions, options, fields)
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
    o = _options(FlowMatchingOptions, options, fields)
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
    o = _options(ShortcutOptions, options, fields)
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
