"""Filmstrips: one rollout rendered as a row of frames at the task's named phases.

The stand-ins for the paper's real-robot snapshot figures (Fig. 6: initial, grasp, transport,
place; Fig. 7: initial, left grasp, right grasp, fold)::

    env = envs.make("fabric_fold")
    strip = filmstrip.filmstrip(env, seed=3, path="figures/fabric_fold_filmstrip.png")

A task with phases has ``PHASES`` (names in order) and ``phase()`` (the phase its current state
shows, computed from the simulator state, so it works for any policy). The frame of a phase is
the first control step at which ``phase()`` reports it, after every earlier phase has been
seen; a phase the rollout never reaches gets a blank (grey) frame.
"""

from __future__ import annotations

import os
from collections.abc import Callable

import dm_env
import matplotlib
import mujoco
import numpy as np
from matplotlib import pyplot as plt

from paper_repro.robot import envs
from paper_repro.robot.envs.base import CONTROL_HZ

FRAME_SIZE = 240  # px, square filmstrip frames (the policy cameras are 84 px)
MISSING_GREY = 128  # value of the frames of phases that were never reached


def capture(env, policy: Callable[[dm_env.TimeStep], np.ndarray] | None = None, seed: int = 0,
            size: int = FRAME_SIZE, camera: str = "agentview") -> dict:
    """Roll out one episode and grab a ``size`` x ``size`` frame at each phase.

    Args:
        env: a task environment with ``PHASES`` and ``phase()`` (``pick_place_color``,
            ``fabric_fold``).
        policy: ``policy(timestep) -> action``; None runs the scripted expert (expert seed
            ``[seed, 1]``, as in the demonstrations).
        seed: episode seed.
        size: frame side, px (at most the model's offscreen buffer, 480).
        camera: camera name.

    Returns:
        ``{"phases": names, "frames": (P, size, size, 3) uint8, "steps": control step of each
        frame or None, "success": bool}``.

    Raises:
        TypeError: ``env`` has no phases; ValueError: bad ``size`` or ``camera``.
    """
    phases = getattr(env, "PHASES", None)
    if phases is None or not callable(getattr(env, "phase", None)):
        raise TypeError(f"task {env.name!r} has no phases; filmstrips need PHASES and phase() "
                        "(pick_place_color, fabric_fold)")
    if isinstance(size, bool) or not isinstance(size, int) or not 16 <= size <= 480:
        raise ValueError(f"size must be an integer in [16, 480] px, got {size!r}")
    if camera not in env.cameras:
        raise ValueError(f"camera must be one of {env.cameras}, got {camera!r}")
    ts = env.reset(seed=seed)
    policy = policy or envs.scripted_expert(env, seed=[seed, 1])
    frames = np.full((len(phases), size, size, 3), MISSING_GREY, np.uint8)
    steps: list[int | None] = [None] * len(phases)
    renderer = mujoco.Renderer(env.model, size, size)
    try:
        step, reached = 0, -1
        while True:
            p = phases.index(env.phase())
            if p > reached:
                renderer.update_scene(env.data, camera=camera)
                frames[p] = renderer.render()
                steps[p] = step
                reached = p
            if ts.last() or reached == len(phases) - 1:
                break
            ts = env.step(policy(ts))
            step += 1
    finally:
        renderer.close()
    return {"phases": tuple(phases), "frames": frames, "steps": steps,
            "success": env.is_success()}


def filmstrip(env, policy: Callable[[dm_env.TimeStep], np.ndarray] | None = None,
              seed: int = 0, size: int = FRAME_SIZE, camera: str = "agentview",
              path: str | os.PathLike | None = None) -> np.ndarray:
    """The phase frames of one rollout side by side: ``(size, P * size, 3)`` uint8.

    Arguments as in :func:`capture`. With ``path``, also writes a PNG (matplotlib, each frame
    titled with its phase and time in s; no date or software metadata, so the same rollout
    gives the same bytes).
    """
    shot = capture(env, policy, seed=seed, size=size, camera=camera)
    strip = np.concatenate(list(shot["frames"]), axis=1)
    if path is not None:
        save_png(shot, path)
    return strip


def save_png(shot: dict, path: str | os.PathLike) -> None:
    """Write a :func:`capture` result as a titled row of frames to ``path`` (PNG)."""
    matplotlib.use("Agg")

    n = len(shot["phases"])
    fig, axes = plt.subplots(1, n, figsize=(2.2 * n, 2.5), squeeze=False)
    for ax, name, frame, step in zip(axes[0], shot["phases"], shot["frames"], shot["steps"],
                                     strict=True):
        ax.imshow(frame)
        when = "not reached" if step is None else f"t = {step / CONTROL_HZ:.2f} s"
        ax.set_title(f"{name.replace('_', ' ')}\n{when}", fontsize=9)
        ax.set_axis_off()
    fig.tight_layout()
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    fig.savefig(path, dpi=100, metadata={"Software": None})
    plt.close(fig)
