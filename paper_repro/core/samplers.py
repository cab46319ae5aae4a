"""Samplers: from noise ``z1 ~ N(0, I)`` at ``t = 1`` to an action chunk at ``t = 0``.

Every sampler takes ``(net, z1, cond, ...)`` with ``net(z, r, t, cond) -> same shape as z``,
``z1: (B, ...)`` (action chunks are ``(B, H, Da)``), ``cond: (B, Dc)`` or ``None``, and
returns a tensor shaped like ``z1``. All run under ``torch.inference_mode()``.

- ``meanflow(steps=K)``: uniform grid ``t_k = 1 - k / K``,
  ``z <- z - (t_k - t_{k+1}) u(z, t_{k+1}, t_k)``  (``K = 1`` is ``x = z1 - u(z1, 0, 1)``).
- ``hybridflow(alpha)``: Global Jump ``x_c = z1 - u(z1, 0, 1)``; ReNoise
  ``z_a = alpha z1 + (1 - alpha) x_c`` with the *same* ``z1``; Local Refine from ``t = alpha``
  to ``0``: ``x = z_a - alpha u(z_a, alpha, alpha)``. Exactly two network calls.
  The paper prints the refine as ``x = z_a - u(z_a, alpha, alpha)`` (missing the step length
  ``alpha``): kept only as the ablation ``refine="printed"``. ``refine="meanflow"`` uses the
  average velocity over the whole remaining interval, ``x = z_a - alpha u(z_a, 0, alpha)``.
- ``meanflow_printed(steps=K)``: the paper's printed multi-step update
  ``z <- z - u(z, t_{k+1}, t_k)``, which omits the step length (an ablation only).
- ``euler(steps=K)``: flow matching / ReFlow, ``z <- z - (t_k - t_{k+1}) v(z, t_k, t_k)``.
- ``shortcut(steps=K)``: Frans et al.'s shortcut model with step size ``d = 1 / K = t - r``:
  the same update as ``meanflow``; ``K`` must be a power of two up to ``SHORTCUT_MAX_STEPS``.
- ``ddim(steps=K)``: deterministic DDIM (eta = 0) for an epsilon-prediction network trained
  with ``DDPM_TRAIN_STEPS = 100`` steps of the ``squaredcos_cap_v2`` schedule, as Diffusion
  Policy; numerically the same as diffusers' ``DDIMScheduler(num_train_timesteps=100,
  beta_schedule="squaredcos_cap_v2", clip_sample=True, set_alpha_to_one=True,
  steps_offset=0, prediction_type="epsilon")`` with its default ``timestep_spacing="leading"``
  (Diffusion Policy's: DDIM-2 starts at ``k = 50``, ``abar = 0.48``, not from pure noise).
  The network is called at ``r = t = k / 100``.
- ``ddim_trailing(steps=K)``: the same with diffusers' ``timestep_spacing="trailing"``
  (Lin et al. 2024: the first step at ``k = 99``, pure noise).

With ``return_intermediates=True`` every sampler returns ``(x, states)``: ``states`` an
ordered dict ``label -> z`` of the intermediate states (HybridFlow's ``x_coarse``,
``z_refine``, ``x_final``; the state after every step for the others), as flow_matching's
``ODESolver.sample(return_intermediates=...)``.

``SAMPLERS`` maps names to ``SamplerSpec``s (function, NFE, default steps, the step rule);
``sample(name, ...)`` is the validated entry point. Each public sampler checks ``z1`` and
``cond`` (types, shapes, finiteness), then runs its private core (``_hybridflow``, ...,
``SamplerSpec.core``); ``_sample`` runs the cores directly for ``Policy``, which draws
``z1`` itself and computes ``cond`` from observations it has validated (the step rule,
``alpha`` and ``refine`` are still checked there, and a non-finite output still raises
``FloatingPointError``). Which samplers fit which training objective is the objective's business:
``losses.OBJECTIVES[name].samplers``.

To add a sampler: write the function here (imitate ``euler``: the public function checks
its inputs, its private core does the work; without a core ``_sample`` runs the public
function), add its ``SamplerSpec`` (function, core, ...) to ``SAMPLERS``, and list it in the
``samplers`` of the objectives whose networks it fits. ``sample`` and ``_sample`` dispatch
through the registry alone, with no sampler named in their code.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from dataclasses import dataclass

import torch

DDPM_TRAIN_STEPS = 100
SHORTCUT_MAX_STEPS = 128
REFINE_MODES = ("reflow", "meanflow", "printed")
DEFAULT_ALPHA, DEFAULT_REFINE = 0.15, "reflow"  # HybridFlow's ReNoise ratio and refine mode


def ddpm_alphas_cumprod(num_train_steps: int = DDPM_TRAIN_STEPS) -> torch.Tensor:
    """``alpha_bar_k`` of the ``squaredcos_cap_v2`` schedule (Nichol & Dhariwal), float64 ``(N,)``.

    ``beta_k = min(1 - abar(k+1) / abar(k), 0.999)`` with
    ``abar(s) = cos^2((s / N + 0.008) / 1.008 * pi / 2)``, as diffusers' ``betas_for_alpha_bar``.
    """
    s = torch.arange(num_train_steps + 1, dtype=torch.float64) / num_train_steps
    abar = torch.cos((s + 0.008) / 1.008 * math.pi / 2) ** 2
    betas = torch.clamp(1 - abar[1:] / abar[:-1], max=0.999)
    return torch.cumprod(1 - betas, dim=0)


@functools.lru_cache(maxsize=1)
def _abar() -> tuple[float, ...]:
    """``ddpm_alphas_cumprod()`` as Python floats, computed once (DDIM's per-chunk cost)."""
    return tuple(ddpm_alphas_cumprod().tolist())


# ---------------------------------------------------------------------------- validation
def _check_inputs(z1, cond):
    if not isinstance(z1, torch.Tensor) or not z1.is_floating_point():
        raise TypeError(f"z1 must be a floating-point torch.Tensor, got {type(z1).__name__}"
                        + (f" of dtype {z1.dtype}" if isinstance(z1, torch.Tensor) else ""))
    if z1.ndim < 2 or z1.shape[0] == 0:
        raise ValueError(f"z1 must be (B, H, Da) (or (B, D)) with B > 0, got {tuple(z1.shape)}")
    if not all_finite(z1):
        raise ValueError("z1 contains NaN or inf")
    if cond is not None:
        if not isinstance(cond, torch.Tensor):
            raise TypeError(f"cond must be a torch.Tensor or None, got {type(cond).__name__}")
        if cond.ndim < 2 or cond.shape[0] != z1.shape[0]:
            raise ValueError(f"cond must be (B, Dc) with B = {z1.shape[0]} (z1's batch), "
                             f"got {tuple(cond.shape)}")
        if not all_finite(cond):
            raise ValueError("cond contains NaN or inf")


def all_finite(x: torch.Tensor) -> bool:
    """Whether every element of ``x`` is finite; exact, and one reduction when it is: a NaN
    or inf makes the sum non-finite, and only then (or when the sum of finite values
    overflows) the elementwise ``torch.isfinite`` decides. Half-precision tensors (cached
    feature maps) are summed in float32, so a large finite sum does not overflow."""
    half = x.dtype in (torch.float16, torch.bfloat16)
    if x.is_floating_point() and math.isfinite(
            (x.sum(dtype=torch.float32) if half else x.sum()).item()):
        return True
    return bool(torch.isfinite(x).all())


def check_alpha(alpha) -> float:
    """``alpha`` as a float if it lies in the open interval (0, 1), else ``ValueError``."""
    if isinstance(alpha, bool) or not isinstance(alpha, int | float) or not 0 < alpha < 1:
        raise ValueError(f"alpha must be a number in the open interval (0, 1), got {alpha!r}")
    return float(alpha)


def check_refine(refine) -> str:
    if refine not in REFINE_MODES:
        raise ValueError(f"refine must be one of {REFINE_MODES}, got {refine!r}")
    return refine


_TIMES: dict[tuple, torch.Tensor] = {}  # (B, value, sign, dtype, device) -> (B,) of value
_TIMES_MAX = 4096


def _time(z: torch.Tensor, value: float) -> torch.Tensor:
    """``z.new_full((B,), value)``, made once per batch size, value, dtype and device: the
    samplers call the network at the same few times chunk after chunk (the networks read
    ``r`` and ``t``, never write them)."""
    key = (z.shape[0], value, math.copysign(1.0, value), z.dtype, z.device)  # 0.0 != -0.0
    t = _TIMES.get(key)
    if t is None:
        if len(_TIMES) >= _TIMES_MAX:
            _TIMES.clear()
        t = _TIMES[key] = z.new_full((z.shape[0],), value)
    return t


def _call(net, z, r: float, t: float, cond):
    """One network evaluation at scalar times ``r, t`` broadcast to the batch."""
    out = net(z, _time(z, r), _time(z, t), cond)
    if out.shape != z.shape:
        raise ValueError(f"net returned shape {tuple(out.shape)}, expected {tuple(z.shape)}")
    return out


def _finite(x: torch.Tensor, name: str) -> torch.Tensor:
    if not all_finite(x):
        raise FloatingPointError(f"{name}: the network produced NaN or inf")
    return x


def _out(x: torch.Tensor, states: dict, return_intermediates: bool):
    return (x, states) if return_intermediates else x


# ------------------------------------------------------------------------------ samplers
def _uniform_steps(net, z1, cond, steps: int, instantaneous: bool, printed: bool = False):
    """``z <- z - (t_k - t_{k+1}) u(z, r_k, t_k)`` on ``t_k = 1 - k / K``; returns
    ``(z, states)``.

    ``r_k = t_{k+1}`` (average velocity over the step) or ``r_k = t_k`` (instantaneous).
    ``printed``: the paper's multi-step MeanFlow equation, ``z <- z - u(z, t_{k+1}, t_k)``,
    without the step length (an ablation; the two agree at ``K = 1``).
    """
    grid = [1.0 - k / steps for k in range(steps)] + [0.0]
    z, states = z1, {}
    for t_hi, t_lo in zip(grid[:-1], grid[1:], strict=True):
        u = _call(net, z, t_hi if instantaneous else t_lo, t_hi, cond)
        z = z - u if printed else z - (t_hi - t_lo) * u
        states[f"t={t_lo:.4g}"] = z
    return z, states


@torch.inference_mode()
def meanflow(net, z1, cond=None, steps: int = 1, return_intermediates: bool = False):
    """Multi-step MeanFlow: ``K`` average-velocity jumps on a uniform grid. ``(B, ...)``."""
    _check_inputs(z1, cond)
    return _meanflow(net, z1, cond, steps, return_intermediates)


def _meanflow(net, z1, cond, steps, return_intermediates):
    z, states = _uniform_steps(net, z1, cond, SAMPLERS["meanflow"].check_steps(steps), False)
    return _out(_finite(z, "meanflow"), states, return_intermediates)


@torch.inference_mode()
def meanflow_printed(net, z1, cond=None, steps: int = 1, return_intermediates: bool = False):
    """Multi-step MeanFlow as the paper prints it, ``z <- z - u(z, t_{k+1}, t_k)`` (the step
    length ``t_k - t_{k+1}`` omitted): an ablation, never the default."""
    _check_inputs(z1, cond)
    return _meanflow_printed(net, z1, cond, steps, return_intermediates)


def _meanflow_printed(net, z1, cond, steps, return_intermediates):
    steps = SAMPLERS["meanflow_printed"].check_steps(steps)
    z, states = _uniform_steps(net, z1, cond, steps, False, printed=True)
    return _out(_finite(z, "meanflow_printed"), states, return_intermediates)


@torch.inference_mode()
def euler(net, z1, cond=None, steps: int = 16, return_intermediates: bool = False):
    """Euler integration of ``dz/dt = v(z, t)`` from 1 to 0 with ``v = u(z, t, t)``."""
    _check_inputs(z1, cond)
    return _euler(net, z1, cond, steps, return_intermediates)


def _euler(net, z1, cond, steps, return_intermediates):
    z, states = _uniform_steps(net, z1, cond, SAMPLERS["euler"].check_steps(steps), True)
    return _out(_finite(z, "euler"), states, return_intermediates)


@torch.inference_mode()
def shortcut(net, z1, cond=None, steps: int = 4, return_intermediates: bool = False):
    """Shortcut model sampling with step size ``d = 1 / steps`` (a power of two)."""
    _check_inputs(z1, cond)
    return _shortcut(net, z1, cond, steps, return_intermediates)


def _shortcut(net, z1, cond, steps, return_intermediates):
    z, states = _uniform_steps(net, z1, cond, SAMPLERS["shortcut"].check_steps(steps), False)
    return _out(_finite(z, "shortcut"), states, return_intermediates)


@torch.inference_mode()
def hybridflow(net, z1, cond=None, alpha: float = DEFAULT_ALPHA, refine: str = DEFAULT_REFINE,
               return_intermediates: bool = False):
    """HybridFlow, 2 NFE: Global Jump, ReNoise, Local Refine (see the module docstring).

    Intermediates: ``x_coarse``, ``z_refine``, ``x_final``, each shaped like ``z1``."""
    _check_inputs(z1, cond)
    return _hybridflow(net, z1, cond, alpha, refine, return_intermediates)


def _hybridflow(net, z1, cond, alpha, refine, return_intermediates):
    a, refine = check_alpha(alpha), check_refine(refine)
    x_coarse = z1 - _call(net, z1, 0.0, 1.0, cond)  # Global Jump (MeanFlow mode)
    z_refine = a * z1 + (1 - a) * x_coarse  # ReNoise, the same z1
    if refine == "reflow":  # Local Refine: one step of length a at r = t = a
        x_final = z_refine - a * _call(net, z_refine, a, a, cond)
    elif refine == "meanflow":  # average velocity over [0, a]
        x_final = z_refine - a * _call(net, z_refine, 0.0, a, cond)
    else:  # "printed": the paper's equation as printed (ablation only)
        x_final = z_refine - _call(net, z_refine, a, a, cond)
    x_final = _finite(x_final, "hybridflow")
    states = {"x_coarse": x_coarse, "z_refine": z_refine, "x_final": x_final}
    return _out(x_final, states, return_intermediates)


DDIM_SPACINGS = ("leading", "trailing")


def ddim_timesteps(steps: int, spacing: str = "leading") -> list[tuple[int, int]]:
    """``[(k, k_prev), ...]`` of a ``steps``-step DDIM on ``DDPM_TRAIN_STEPS = N`` training
    steps, as diffusers' ``DDIMScheduler``: ``"leading"`` ``k_i = i (N // K)``,
    ``i = K-1 .. 0``; ``"trailing"`` ``k_i = round(N - i N / K) - 1``, ``i = 0 .. K-1``;
    both with ``k_prev = k - N // K`` (negative: the clean sample, ``abar_prev = 1``)."""
    n = DDPM_TRAIN_STEPS
    if spacing == "leading":
        ks = [i * (n // steps) for i in reversed(range(steps))]
    elif spacing == "trailing":
        ks = [int(round(n - i * n / steps)) - 1 for i in range(steps)]
    else:
        raise ValueError(f"unknown DDIM spacing {spacing!r}; known: {', '.join(DDIM_SPACINGS)}")
    return [(k, k - n // steps) for k in ks]


@torch.inference_mode()
def ddim(net, z1, cond=None, steps: int = 16, clip_sample: bool = True,
         return_intermediates: bool = False):
    """Deterministic DDIM with diffusers' "leading" timestep spacing.

    Timesteps ``k_i = i * (100 // K)`` for ``i = K-1 .. 0`` (``ddim_timesteps``); with
    ``abar`` the cumulative alphas and ``abar_prev = 1`` past the last step:
    ``x0 = (z - sqrt(1 - abar_k) eps) / sqrt(abar_k)`` (clipped to [-1, 1]),
    ``z <- sqrt(abar_prev) x0 + sqrt(1 - abar_prev) eps``.
    """
    _check_inputs(z1, cond)
    return _ddim(net, z1, cond, steps, clip_sample, return_intermediates)


@torch.inference_mode()
def ddim_trailing(net, z1, cond=None, steps: int = 16, clip_sample: bool = True,
                  return_intermediates: bool = False):
    """``ddim`` with diffusers' "trailing" spacing, ``k_i = round(100 - i 100 / K) - 1``."""
    _check_inputs(z1, cond)
    return _ddim(net, z1, cond, steps, clip_sample, return_intermediates, "trailing")


def _ddim_trailing(net, z1, cond, steps, clip_sample=True, return_intermediates=False):
    return _ddim(net, z1, cond, steps, clip_sample, return_intermediates, "trailing")


def _ddim(net, z1, cond, steps, clip_sample=True, return_intermediates=False,
          spacing="leading"):
    name = "ddim" if spacing == "leading" else "ddim_trailing"
    steps = SAMPLERS[name].check_steps(steps)
    abar = _abar()
    z, states = z1, {}
    for k, k_prev in ddim_timesteps(steps, spacing):
        a_t = abar[k]
        a_prev = abar[k_prev] if k_prev >= 0 else 1.0
        eps = _call(net, z, k / DDPM_TRAIN_STEPS, k / DDPM_TRAIN_STEPS, cond)
        x0 = (z - math.sqrt(1 - a_t) * eps) / math.sqrt(a_t)
        if clip_sample:
            x0 = x0.clamp(-1.0, 1.0)
        z = math.sqrt(a_prev) * x0 + math.sqrt(1 - a_prev) * eps
        states[f"k={k}->{max(k_prev, -1)}"] = z  # -1: the clean sample
    return _out(_finite(z, name), states, return_intermediates)


# ------------------------------------------------------------------------------ registry
@dataclass(frozen=True)
class SamplerSpec:
    """A sampler and its step rule.

    Attributes:
        fn: ``fn(net, z1, cond, ..., return_intermediates=False)``.
        nfe: network evaluations as a function of the step count.
        default_steps: the step count used when none is given.
        takes_steps: whether ``steps`` is an argument (``hybridflow`` is always 2 NFE).
        max_steps: the largest allowed step count (``None``: no limit).
        power_of_two: whether the step count must be a power of two (shortcut's dyadic grid).
        ablation: a variant kept to test a claim (the paper's printed equations), left out
            of the latency benchmark.
        variant_of: the sampler this one costs the same as, call for call (another timestep
            spacing); also left out of the latency benchmark.
        core: ``fn`` without the checks of ``z1`` and ``cond``, taking the same keywords
            (``_sample`` runs it; ``None``: ``_sample`` runs ``fn``).
    """

    fn: Callable
    nfe: Callable[[int], int]
    default_steps: int
    takes_steps: bool = True
    max_steps: int | None = None
    power_of_two: bool = False
    ablation: bool = False
    variant_of: str | None = None
    core: Callable | None = None

    def run(self, fn: Callable, net, z1, cond, steps: int | None, alpha: float, refine: str,
            return_intermediates: bool):
        """``fn`` (``self.fn`` or ``self.core``) with the arguments this sampler takes:
        ``steps`` (``None``: the default) or, without steps, ``alpha`` and ``refine``."""
        if not self.takes_steps:
            return fn(net, z1, cond, alpha=alpha, refine=refine,
                      return_intermediates=return_intermediates)
        return fn(net, z1, cond, steps=self.default_steps if steps is None else steps,
                  return_intermediates=return_intermediates)

    def allows(self, steps) -> bool:
        """Whether ``steps`` is a valid step count of this sampler."""
        return (not isinstance(steps, bool) and isinstance(steps, int) and steps >= 1
                and (self.max_steps is None or steps <= self.max_steps)
                and not (self.power_of_two and steps & (steps - 1)))

    def check_steps(self, steps) -> int:
        """``steps`` if ``allows(steps)``, else a ``ValueError`` that says the rule."""
        if not self.allows(steps):
            rule = "an integer >= 1"
            if self.power_of_two:
                rule = "a power of two" + (f" <= {self.max_steps} (the dyadic grid it is "
                                           "trained on)" if self.max_steps else "")
            elif self.max_steps is not None:
                rule = f"an integer in [1, {self.max_steps}]"
            raise ValueError(f"{self.fn.__name__} steps must be {rule}, got {steps!r}")
        return steps


SAMPLERS: dict[str, SamplerSpec] = {
    "meanflow": SamplerSpec(meanflow, lambda k: k, 1, core=_meanflow),
    "meanflow_printed": SamplerSpec(meanflow_printed, lambda k: k, 1, ablation=True,
                                    core=_meanflow_printed),
    "hybridflow": SamplerSpec(hybridflow, lambda k: 2, 2, takes_steps=False, core=_hybridflow),
    "euler": SamplerSpec(euler, lambda k: k, 16, core=_euler),
    "ddim": SamplerSpec(ddim, lambda k: k, 16, max_steps=DDPM_TRAIN_STEPS, core=_ddim),
    "ddim_trailing": SamplerSpec(ddim_trailing, lambda k: k, 16, max_steps=DDPM_TRAIN_STEPS,
                                 variant_of="ddim", core=_ddim_trailing),
    "shortcut": SamplerSpec(shortcut, lambda k: k, 4, max_steps=SHORTCUT_MAX_STEPS,
                            power_of_two=True, core=_shortcut),
}


def spec(name: str) -> SamplerSpec:
    """The ``SamplerSpec`` of ``name``; ``ValueError`` naming the known samplers otherwise."""
    if name not in SAMPLERS:
        raise ValueError(f"unknown sampler {name!r}; known: {sorted(SAMPLERS)}")
    return SAMPLERS[name]


def nfe(name: str, steps: int | None = None) -> int:
    """Network evaluations of sampler ``name`` at ``steps`` (its default when ``None``)."""
    s = spec(name)
    return s.nfe(s.default_steps if steps is None else s.check_steps(steps))


def default_steps(name: str) -> int:
    return spec(name).default_steps


def sample(name: str, net, z1, cond=None, steps: int | None = None,
           alpha: float = DEFAULT_ALPHA, refine: str = DEFAULT_REFINE,
           return_intermediates: bool = False):
    """Run sampler ``name``; ``steps`` is ignored by ``hybridflow``, ``alpha``/``refine`` by
    all others. Returns a tensor shaped like ``z1``, or ``(x, states)`` with
    ``return_intermediates`` (see the module docstring)."""
    s = spec(name)
    return s.run(s.fn, net, z1, cond, steps, alpha, refine, return_intermediates)


def _sample(name: str, net, z1, cond, steps: int | None, alpha: float, refine: str,
            return_intermediates: bool):
    """``sample`` for ``Policy``, under its ``torch.inference_mode``: ``z1`` is its own
    ``torch.randn`` draw and ``cond`` its encoder's output on observations it validated, so
    they are not re-checked; the step rule, ``alpha`` and ``refine`` still are, and the
    output's finiteness too."""
    s = spec(name)
    return s.run(s.core or s.fn, net, z1, cond, steps, alpha, refine, return_intermediates)
