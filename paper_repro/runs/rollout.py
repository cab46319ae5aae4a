"""Closed-loop rollouts: a batch of episodes, one per environment, with the batched policy.

``rollout_batch`` is the one rollout loop of the package: ``evaluate`` scores its episodes,
``video`` and ``viz.rerun`` film and record them through its ``on_step`` hook,
``experiments.calibration`` reads the failure modes from it.
"""

from __future__ import annotations

import time

import numpy as np
import torch

from paper_repro.core import config as cfgs
from paper_repro.core.data import is_image_key
from paper_repro.core.policy import Policy


def obs_mode(policy: Policy) -> str:
    """The environments' ``obs`` mode a policy needs: ``"image"`` if it sees a camera."""
    return "image" if any(map(is_image_key, policy.obs_shapes)) else "low_dim"


def _stack(observations: list[dict], keys) -> dict[str, np.ndarray]:
    return {k: np.stack([o[k] for o in observations]) for k in keys}


def policy_reads(step: int, n_obs_steps: int, n_action_steps: int) -> bool:
    """Whether the observation of control step ``step`` (0: the reset's) is in the window of
    a chunk call: calls come at ``t = k A`` and read steps ``t - To + 1 .. t``, so step
    ``s`` is read iff ``(s + To - 1) mod A < To`` (always when ``To >= A``)."""
    return (step + n_obs_steps - 1) % n_action_steps < n_obs_steps


def rollout_batch(policy: Policy, environments: list, seeds: list[int],
                  generator: torch.Generator, sampling: cfgs.SamplingConfig | None = None,
                  on_step=None, max_steps: int | None = None,
                  all_frames: bool | None = None) -> list[dict]:
    """Run one episode in each environment (reset with ``seeds``) with the batched policy.

    Args:
        sampling: the chunks' ``SamplingConfig`` (``None``: the policy's).
        on_step: called after every control step as ``on_step(t, before, actions, after,
            chunk)``: the step index, the observations it acted on, the ``(N, Da)`` actions,
            the environments' new ``dm_env.TimeStep``s, and ``(latency s, intermediate
            states)`` of the chunk predicted at this step (``None`` between chunks); the
            recordings of ``viz.rerun`` are built from it.
        max_steps: stop after this many control steps (default: when every episode ended).
        all_frames: render the cameras at every step (``None``: when ``on_step`` is given,
            which may film them); otherwise only the observations the policy reads
            (``policy_reads``) are rendered and the others carry black frames: the same
            episodes and actions, bit for bit, at a fraction of the rendering (``To = 2``,
            ``A = 8``: a quarter).

    Returns per episode ``{"success", "episode_length", "policy_ms_per_call",
    "episode_info"}`` (``episode_info``: the task's ``env.episode_info()`` dict).
    """
    n = len(environments)
    all_frames = on_step is not None if all_frames is None else all_frames
    for env in environments:
        env.render_images = True
    steps = [env.reset(seed=s) for env, s in zip(environments, seeds, strict=True)]
    missing = [k for k in policy.obs_shapes if k not in steps[0].observation]
    if missing:
        raise KeyError(f"the environment's observation lacks {missing} that the policy needs; "
                       f"it has {sorted(steps[0].observation)}")
    policy.reset()
    info = [env.episode_info() for env in environments]
    obs = [ts.observation for ts in steps]
    done = np.zeros(n, bool)
    success = np.zeros(n, bool)
    length = np.zeros(n, int)
    call_ms = np.zeros(n)
    calls = np.zeros(n, int)
    t = 0
    while not done.all() and (max_steps is None or t < max_steps):
        before, states = list(obs), None
        t0 = time.perf_counter()
        if on_step is None:
            actions = policy.select_action(_stack(obs, policy.obs_shapes), generator, sampling)
        else:
            actions, states = policy.select_action(_stack(obs, policy.obs_shapes), generator,
                                                   sampling, return_intermediates=True)
        dt = time.perf_counter() - t0
        if t % policy.n_action_steps == 0:  # the call predicted a new chunk
            call_ms[~done] += dt * 1e3
            calls[~done] += 1
        render = all_frames or policy_reads(t + 1, policy.n_obs_steps, policy.n_action_steps)
        for j in np.flatnonzero(~done):
            environments[j].render_images = render
            ts = steps[j] = environments[j].step(actions[j])
            obs[j] = ts.observation
            length[j] += 1
            if ts.last():
                done[j] = True
                success[j] = environments[j].is_success()
        if on_step is not None:
            on_step(t, before, actions, list(steps), None if states is None else (dt, states))
        t += 1
    for j in np.flatnonzero(~done):  # stopped by max_steps
        success[j] = environments[j].is_success()
    for env in environments:
        env.render_images = True
    return [{"success": int(success[j]), "episode_length": int(length[j]),
             "policy_ms_per_call": round(call_ms[j] / calls[j], 3), "episode_info": info[j]}
            for j in range(n)]
