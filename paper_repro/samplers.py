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
- ``euler(steps=K)``: flow matching / ReFlow, ``z <- z - (t_k - t_{k+1}) v(z, t_k, t_k)``.
- ``shortcut(steps=K)``: Frans et al.'s shortcut model with step size ``d = 1 / K = t - r``:
  the same update as ``meanflow``; ``K`` must be a power of two up to ``SHORTCUT_MAX_STEPS``.
- ``ddim(steps=K)``: deterministic DDIM (eta = 0) for an epsilon-prediction network trained
  with ``DDPM_TRAIN_STEPS = 100`` steps of the ``squaredcos_cap_v2`` schedule, as Diffusion
  Policy; numerically the same as diffusers' ``DDIMScheduler(num_train_timesteps=100,
  beta_schedule="squaredcos_cap_v2", clip_sample=True, set_alpha_to_one=True,
  steps_offset=0, prediction_type="epsilon")``. The network is called at ``r = t = k / 100``.

``SAMPLERS`` maps names to specs (function, NFE, default steps); ``sample(name, ...)`` is the
validated entry point; ``VALID_SAMPLERS`` says which samplers fit which training objective.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import torch

DDPM_TRAIN_STEPS = 100
SHORTCUT_MAX_STEPS = 128
REFINE_MODES = ("reflow", "meanflow", "printed")


def ddpm_alphas_cumprod(num_train_steps: int = DDPM_TRAIN_STEPS) -> torch.Tensor:
    """``alpha_bar_k`` of the ``squaredcos_cap_v2`` schedule (Nichol & Dhariwal), float64 ``(N,)``.

    ``beta_k = min(1 - abar(k+1) / abar(k), 0.999)`` with
    ``abar(s) = cos^2((s / N + 0.008) / 1.008 * pi / 2)``, as diffusers' ``betas_for_alpha_bar``.
    """
    s = torch.arange(num_train_steps + 1, dtype=torch.float64) / num_train_steps
    abar = torch.cos((s + 0.008) / 1.008 * math.pi / 2) ** 2
    betas = torch.clamp(1 - abar[1:] / abar[:-1], max=0.999)
    return torch.cumprod(1 - betas, dim=0)


# ---------------------------------------------------------------------------- validation
def _check_inputs(z1, cond):
    if not isinstance(z1, torch.Tensor) or not z1.is_floating_point():
        raise TypeError(f"z1 must be a floating-point torch.Tensor, got {type(z1).__name__}"
                        + (f" of dtype {z1.dtype}" if isinstance(z1, torch.Tensor) else ""))
    if z1.ndim < 2 or z1.shape[0] == 0:
        raise ValueError(f"z1 must be (B, H, Da) (or (B, D)) with B > 0, got {tuple(z1.shape)}")
    if not torch.isfinite(z1).all():
        raise ValueError("z1 contains NaN or inf")
    if cond is not None:
        if not isinstance(cond, torch.Tensor):
            raise TypeError(f"cond must be a torch.Tensor or None, got {type(cond).__name__}")
        if cond.ndim < 2 or cond.shape[0] != z1.shape[0]:
            raise ValueError(f"cond must be (B, Dc) with B = {z1.shape[0]} (z1's batch), "
                             f"got {tuple(cond.shape)}")
        if not torch.isfinite(cond).all():
            raise ValueError("cond contains NaN or inf")


def _check_steps(steps) -> int:
    if isinstance(steps, bool) or not isinstance(steps, int) or steps < 1:
        raise ValueError(f"steps must be an integer >= 1, got {steps!r}")
    return steps


def _check_alpha(alpha) -> float:
    if isinstance(alpha, bool) or not isinstance(alpha, int | float) or not 0 < alpha < 1:
        raise ValueError(f"alpha must be a number in the open interval (0, 1), got {alpha!r}")
    return float(alpha)


def _call(net, z, r: float, t: float, cond):
    """One network evaluation at scalar times ``r, t`` broadcast to the batch."""
    b = z.shape[0]
    out = net(z, z.new_full((b,), r), z.new_full((b,), t), cond)
    if out.shape != z.shape:
        raise ValueError(f"net returned shape {tuple(out.shape)}, expected {tuple(z.shape)}")
    return out


def _record(trace, label: str, z: torch.Tensor):
    """Append ``(label, z)`` to ``trace`` when the caller asked for intermediate states."""
    if trace is not None:
        trace.append((label, z))


def _finite(x: torch.Tensor, name: str) -> torch.Tensor:
    if not torch.isfinite(x).all():
        raise FloatingPointError(f"{name}: the network produced NaN or inf")
    return x


# ------------------------------------------------------------------------------ samplers
def _uniform_steps(net, z1, cond, steps: int, instantaneous: bool, trace=None):
    """``z <- z - (t_k - t_{k+1}) u(z, r_k, t_k)`` on ``t_k = 1 - k / K``.

    ``r_k = t_{k+1}`` (average velocity over the step) or ``r_k = t_k`` (instantaneous).
    """
    grid = [1.0 - k / steps for k in range(steps)] + [0.0]
    z = z1
    for t_hi, t_lo in zip(grid[:-1], grid[1:], strict=True):
        z = z - (t_hi - t_lo) * _call(net, z, t_hi if instantaneous else t_lo, t_hi, cond)
        _record(trace, f"t={t_lo:.4g}", z)
    return z


@torch.inference_mode()
def meanflow(net, z1, cond=None, steps: int = 1, trace=None):
    """Multi-step MeanFlow: ``K`` average-velocity jumps on a uniform grid. ``(B, ...)``.

    ``trace``: optional list that receives ``(label, z)`` after every step (all samplers).
    """
    _check_inputs(z1, cond)
    z = _uniform_steps(net, z1, cond, _check_steps(steps), False, trace)
    return _finite(z, "meanflow")


@torch.inference_mode()
def euler(net, z1, cond=None, steps: int = 16, trace=None):
    """Euler integration of ``dz/dt = v(z, t)`` from 1 to 0 with ``v = u(z, t, t)``."""
    _check_inputs(z1, cond)
    return _finite(_uniform_steps(net, z1, cond, _check_steps(steps), True, trace), "euler")


@torch.inference_mode()
def shortcut(net, z1, cond=None, steps: int = 4, trace=None):
    """Shortcut model sampling with step size ``d = 1 / steps`` (a power of two)."""
    _check_inputs(z1, cond)
    steps = _check_steps(steps)
    if steps > SHORTCUT_MAX_STEPS or steps & (steps - 1):
        raise ValueError(f"shortcut steps must be a power of two <= {SHORTCUT_MAX_STEPS} "
                         f"(the dyadic grid it is trained on), got {steps}")
    return _finite(_uniform_steps(net, z1, cond, steps, False, trace), "shortcut")


def hybridflow_stages(net, z1, cond=None, alpha: float = 0.15, refine: str = "reflow"):
    """HybridFlow's three stages; returns ``dict(x_coarse, z_refine, x_final)``, each like z1."""
    _check_inputs(z1, cond)
    a = _check_alpha(alpha)
    if refine not in REFINE_MODES:
        raise ValueError(f"refine must be one of {REFINE_MODES}, got {refine!r}")
    with torch.inference_mode():
        x_coarse = z1 - _call(net, z1, 0.0, 1.0, cond)  # Global Jump (MeanFlow mode)
        z_refine = a * z1 + (1 - a) * x_coarse  # ReNoise, the same z1
        if refine == "reflow":  # Local Refine: one step of length a at r = t = a
            x_final = z_refine - a * _call(net, z_refine, a, a, cond)
        elif refine == "meanflow":  # average velocity over [0, a]
            x_final = z_refine - a * _call(net, z_refine, 0.0, a, cond)
        else:  # "printed": the paper's equation as printed (ablation only)
            x_final = z_refine - _call(net, z_refine, a, a, cond)
    return dict(x_coarse=x_coarse, z_refine=z_refine, x_final=_finite(x_final, "hybridflow"))


def hybridflow(net, z1, cond=None, alpha: float = 0.15, refine: str = "reflow", trace=None):
    """HybridFlow, 2 NFE: Global Jump, ReNoise, Local Refine (see the module docstring)."""
    stages = hybridflow_stages(net, z1, cond, alpha, refine)
    for label, z in stages.items():
        _record(trace, label, z)
    return stages["x_final"]


@torch.inference_mode()
def ddim(net, z1, cond=None, steps: int = 16, clip_sample: bool = True, trace=None):
    """Deterministic DDIM with diffusers' "leading" timestep spacing.

    Timesteps ``k_i = i * (100 // K)`` for ``i = K-1 .. 0``; with ``abar`` the cumulative
    alphas and ``abar_prev = 1`` past the last step:
    ``x0 = (z - sqrt(1 - abar_k) eps) / sqrt(abar_k)`` (clipped to [-1, 1]),
    ``z <- sqrt(abar_prev) x0 + sqrt(1 - abar_prev) eps``.
    """
    _check_inputs(z1, cond)
    steps = _check_steps(steps)
    if steps > DDPM_TRAIN_STEPS:
        raise ValueError(f"ddim steps must be <= {DDPM_TRAIN_STEPS}, got {steps}")
    abar = ddpm_alphas_cumprod().tolist()
    ratio = DDPM_TRAIN_STEPS // steps
    z = z1
    for i in reversed(range(steps)):
        k = i * ratio
        a_t = abar[k]
        a_prev = abar[k - ratio] if k - ratio >= 0 else 1.0
        eps = _call(net, z, k / DDPM_TRAIN_STEPS, k / DDPM_TRAIN_STEPS, cond)
        x0 = (z - math.sqrt(1 - a_t) * eps) / math.sqrt(a_t)
        if clip_sample:
            x0 = x0.clamp(-1.0, 1.0)
        z = math.sqrt(a_prev) * x0 + math.sqrt(1 - a_prev) * eps
        _record(trace, f"k={k}->{max(k - ratio, -1)}", z)  # -1: the clean sample
    return _finite(z, "ddim")


# ------------------------------------------------------------------------------ registry
@dataclass(frozen=True)
class SamplerSpec:
    """A sampler, its number of function evaluations and its default step count."""

    fn: Callable
    nfe: Callable[[int], int]
    default_steps: int
    takes_steps: bool = True


SAMPLERS: dict[str, SamplerSpec] = {
    "meanflow": SamplerSpec(meanflow, lambda k: k, 1),
    "hybridflow": SamplerSpec(hybridflow, lambda k: 2, 2, takes_steps=False),
    "euler": SamplerSpec(euler, lambda k: k, 16),
    "ddim": SamplerSpec(ddim, lambda k: k, 16),
    "shortcut": SamplerSpec(shortcut, lambda k: k, 4),
}

# Which samplers fit a network trained with each objective (losses.OBJECTIVES).
VALID_SAMPLERS: dict[str, tuple[str, ...]] = {
    "meanflow": ("meanflow", "hybridflow", "euler"),
    "flow_matching": ("euler",),
    "ddpm": ("ddim",),
    "shortcut": ("shortcut", "euler"),
}


def _spec(name: str) -> SamplerSpec:
    if name not in SAMPLERS:
        raise ValueError(f"unknown sampler {name!r}; known: {sorted(SAMPLERS)}")
    return SAMPLERS[name]


def nfe(name: str, steps: int | None = None) -> int:
    """Network evaluations of sampler ``name`` at ``steps`` (its default when ``None``)."""
    spec = _spec(name)
    return spec.nfe(spec.default_steps if steps is None else _check_steps(steps))


def default_steps(name: str) -> int:
    return _spec(name).default_steps


def sample(name: str, net, z1, cond=None, steps: int | None = None, alpha: float = 0.15,
           refine: str = "reflow", trace: list | None = None):
    """Run sampler ``name``; ``steps`` is ignored by ``hybridflow``, ``alpha``/``refine`` by
    all others. Returns a tensor shaped like ``z1``. A ``trace`` list receives the
    intermediate states ``(label, z)``: HybridFlow's ``x_coarse``, ``z_refine``, ``x_final``;
    the state after every step for the others."""
    spec = _spec(name)
    if name == "hybridflow":
        return spec.fn(net, z1, cond, alpha=alpha, refine=refine, trace=trace)
    steps = spec.default_steps if steps is None else steps
    return spec.fn(net, z1, cond, steps=steps, trace=trace)
