"""The objectives' recipes: frozen, validated options dataclasses and their time samplers.

``TrainConfig.loss`` holds the fields of ``losses.OBJECTIVES[objective].options``; a loss takes
an instance as ``options`` (or its fields as keywords). Defaults are the first release's
recipes and draw exactly its random numbers.

- ``MeanFlowOptions``: the share of pairs with ``r != t``, the ``(r, t)`` sampler
  (``sample_meanflow_times``: logit-normal, uniform, or a long-jump mixture at ``r = 0,
  t ~ U(0.8, 1)``), the adaptive power, MP1's guidance weight, the Improved Mean Flows target;
- ``FlowMatchingOptions``: the time sampler (``sample_times``: uniform or logit-normal);
- ``ShortcutOptions``: the same, and the share of self-consistency rows.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import torch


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


def resolve_options(cls, options, fields: dict):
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
    o = resolve_options(MeanFlowOptions, options, fields)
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
