"""Failure modes of an episode, from the task's own phase signals.

Every simulated RoboMimic stand-in (``lift``, ``can``, ``square``, ``transport``) has

- ``env.phase_signals() -> {name: float}``: diagnostics of the current control step (which
  gripper holds the object, its height, its error to the goal, ...);
- ``env.failure_mode(trace, success) -> str``: one of :data:`FAILURE_MODES` for a finished
  episode, from ``trace = {name: (T,) array}`` (the signals after each of its ``T`` steps)
  and its outcome.

``paper_repro.experiments.calibration`` records the traces of policy rollouts and tabulates the
modes (``results/calibration_failures.csv``). The modes are checked in a fixed order, the first that
applies wins, so each failed episode gets exactly one: the object left the reach of every
gripper; it was never grasped; it was grasped and lost on the way; it reached the goal but
missed it in position or in yaw, jammed there or tipped over; or the episode ran out of time
with the task still in progress.
"""

from __future__ import annotations

import numpy as np

FAILURE_MODES = (
    "success",
    "knocked_off_table",  # the object left the reach of every gripper
    "no_grasp",  # never held (and lifted) by the first gripper
    "no_handover",  # transport: robot0 held the bar to the end, robot1 never took it
    "dropped_in_transit",  # held, then lost away from the goal
    "misaligned_position",  # at the goal, resting off it in position (e.g. on a wall or rim)
    "misaligned_yaw",  # at the goal, off in yaw (square: the hole cannot pass the peg)
    "jammed",  # square: the nut stuck part-way down the peg
    "tipped_over",  # can: at the goal but not upright
    "timed_out",  # still held / in progress at the time limit
)
MODE_INDEX = {m: i for i, m in enumerate(FAILURE_MODES)}


def out_of_reach(env, xy) -> bool:
    """Whether the planar position ``xy`` (2,) m lies outside every gripper's x-y workspace."""
    return not any(np.all(xy >= g.spec.low[:2]) and np.all(xy <= g.spec.high[:2])
                   for g in env.grippers)


def held(env, gripper: int, geom_prefix: str) -> float:
    """1.0 when both pads of ``env.grippers[gripper]`` touch geoms named ``geom_prefix*``."""
    return float(env.grippers[gripper].touching(env.data, env.geom_ids(geom_prefix)) == 2)


def ever(trace: dict[str, np.ndarray], name: str) -> bool:
    """Whether signal ``name`` was ever nonzero in the episode."""
    return bool(np.any(np.asarray(trace[name]) > 0))


def last(trace: dict[str, np.ndarray], name: str) -> float:
    """Signal ``name`` after the episode's last step."""
    return float(np.asarray(trace[name])[-1])


def check_mode(mode: str) -> str:
    """``mode`` if it is one of :data:`FAILURE_MODES`, else ``ValueError``."""
    if mode not in MODE_INDEX:
        raise ValueError(f"unknown failure mode {mode!r}; known: {', '.join(FAILURE_MODES)}")
    return mode


def shared_mode(trace: dict[str, np.ndarray], success: bool, held: str = "held") -> str | None:
    """The modes every task checks first, in this order: ``success``; ``knocked_off_table``
    (out of every gripper's reach at some step); ``no_grasp`` (signal ``held`` never on while
    the object was 1 cm above its start). ``None`` when none applies."""
    if success:
        return "success"
    if ever(trace, "out_of_reach"):
        return "knocked_off_table"
    if not np.any((np.asarray(trace[held]) > 0) & (np.asarray(trace["height"]) > 0.01)):
        return "no_grasp"
    return None

