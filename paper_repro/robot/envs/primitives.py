"""Motion primitives of the scripted experts: generators of gripper actions.

A task's :meth:`~paper_repro.robot.envs.base.ManipulationEnv.make_expert` chains these with
``yield from``. Each yields one gripper's action ``(x, y, z, yaw, grip)`` (5,) per control step
(``CONTROL_HZ``); :func:`parallel` joins one plan per gripper into the full action. A
:data:`Pose` is the ``(x, y, z, yaw)`` (4,) of a grasp point (m, rad). Primitives that take an
``rng`` draw their random durations / offsets from it, in the order their docstrings give.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from typing import TYPE_CHECKING

import numpy as np

from paper_repro.robot.envs.base import CONTROL_HZ
from paper_repro.robot.envs.geometry import quat_to_yaw
from paper_repro.robot.envs.scene import YAW_LIMIT

if TYPE_CHECKING:
    from paper_repro.robot.envs.base import ManipulationEnv

Pose = np.ndarray  # (4,) x, y, z, yaw


def min_jerk(s: float) -> float:
    """Minimum-jerk time scaling, 0 -> 0 and 1 -> 1 with zero end velocity/acceleration."""
    return s * s * s * (10 - 15 * s + 6 * s * s)


def move(start: Pose, goal: Pose, grip: float, duration: float) -> Iterator[np.ndarray]:
    """Yield ``(x, y, z, yaw, grip)`` actions from ``start`` to ``goal`` in ``duration`` s."""
    n = max(1, round(duration * CONTROL_HZ))
    start, goal = np.asarray(start, float), np.asarray(goal, float)
    for k in range(1, n + 1):
        yield np.array([*(start + min_jerk(k / n) * (goal - start)), grip])


def grip_to(pose: Pose, g0: float, g1: float, duration: float) -> Iterator[np.ndarray]:
    """Yield actions that hold ``pose`` while the grip command ramps ``g0 -> g1``."""
    n = max(1, round(duration * CONTROL_HZ))
    for k in range(1, n + 1):
        yield np.array([*pose, g0 + (g1 - g0) * k / n])


def hold(pose: Pose, grip: float, duration: float) -> Iterator[np.ndarray]:
    """Yield the same action for ``duration`` s."""
    for _ in range(max(1, round(duration * CONTROL_HZ))):
        yield np.array([*pose, grip])


def parallel(*plans: Iterator[np.ndarray]) -> Iterator[np.ndarray]:
    """Run one plan per gripper side by side; a finished plan repeats its last action."""
    plans = list(plans)
    last = [next(p) for p in plans]
    done = [False] * len(plans)
    while True:
        yield np.concatenate(last)
        for i, p in enumerate(plans):
            if not done[i]:
                a = next(p, None)
                if a is None:
                    done[i] = True
                else:
                    last[i] = a
        if all(done):
            return


def wait_until_reached(env: ManipulationEnv, gripper: int, pose: Pose, grip: float,
                       tol: float = 0.004, timeout: float = 1.0) -> Iterator[np.ndarray]:
    """Hold ``pose`` until the eef is within ``tol`` m (and 0.05 rad) of it, or ``timeout`` s."""
    g = env.grippers[gripper]
    for _ in range(round(timeout * CONTROL_HZ)):
        cur = g.pose(env.data)
        if np.linalg.norm(cur[:3] - pose[:3]) < tol and abs(cur[3] - pose[3]) < 0.05:
            return
        yield np.array([*pose, grip])


def approach_and_close(env: ManipulationEnv, gripper: int, start: Pose, pre: Pose,
                       grasp: Pose, speed: float, rng: np.random.Generator,
                       tol: float = 0.004, close_time: tuple[float, float] = (0.25, 0.45),
                       settle: float = 0.2, dwell: float = 0.0) -> Iterator[np.ndarray]:
    """Open gripper ``start -> pre`` at ``speed``, down to ``grasp`` at 0.6x, wait until
    reached (``tol``), hold open ``dwell`` s, close over U(``close_time``) s (drawn from
    ``rng``) and hold ``settle`` s."""
    yield from move(start, pre, 0.0, travel_time(start, pre, speed))
    yield from move(pre, grasp, 0.0, travel_time(pre, grasp, speed * 0.6))
    yield from wait_until_reached(env, gripper, grasp, 0.0, tol=tol)
    if dwell > 0:  # a still, open gripper at the grasp pose before it closes
        yield from hold(grasp, 0.0, dwell)
    yield from grip_to(grasp, 0.0, 1.0, rng.uniform(*close_time))
    yield from hold(grasp, 1.0, settle)


def grasp_box(env: ManipulationEnv, box: np.ndarray, z: float, z_noise: tuple[float, float],
              pre_height: tuple[float, float], rng: np.random.Generator,
              dwell: float = 0.0) -> Iterator[np.ndarray]:
    """Gripper 0 grasps a box of square cross-section from above (:func:`approach_and_close`).

    It closes across either of the box's two face axes (the mode: wrist yaws 90 deg apart;
    of each, the yaw nearest 0), over the box centre (+- 3 mm) at height ``z`` + U(``z_noise``),
    approaching from +- 1 cm beside and U(``pre_height``) m above, at 0.15-0.35 m/s, holding
    still and open ``dwell`` s before it closes. ``box`` is the free-joint pose (7,). Draws
    from ``rng``, in order: the face axis, the speed, the grasp and approach offsets, then the
    closing time. ``yield from`` returns ``(grasp, speed)``.
    """
    yaw0 = quat_to_yaw(box[3:])
    face = rng.integers(2)  # mode: close across face axis 0 or 1 (90 deg apart)
    yaw = min(grasp_yaws(yaw0 + face * math.pi / 2), key=abs)
    speed = rng.uniform(0.15, 0.35)
    start = env.grippers[0].pose(env.data)
    grasp = np.array([*(box[:2] + rng.uniform(-0.003, 0.003, 2)),
                      z + rng.uniform(*z_noise), yaw])
    pre = grasp + [*rng.uniform(-0.01, 0.01, 2), rng.uniform(*pre_height), 0.0]
    yield from approach_and_close(env, 0, start, pre, grasp, speed, rng, dwell=dwell)
    return grasp, speed


def lower_and_release(env: ManipulationEnv, above: Pose, place: Pose, speed: float,
                      rng: np.random.Generator) -> Iterator[np.ndarray]:
    """Closed gripper 0 ``above -> place`` at 0.5x ``speed``, wait until reached, then
    :func:`release_and_retreat` by 8-14 cm."""
    yield from move(above, place, 1.0, travel_time(above, place, speed * 0.5))
    yield from wait_until_reached(env, 0, place, 1.0, tol=0.006, timeout=0.6)
    yield from release_and_retreat(place, speed, rng)


def release_and_retreat(place: Pose, speed: float, rng: np.random.Generator,
                        rise: tuple[float, float] = (0.08, 0.14)) -> Iterator[np.ndarray]:
    """Open the closed gripper at ``place`` over 0.2-0.35 s, retreat U(``rise``) m straight up
    at ``speed`` and hold there 2 s (drawn from ``rng`` in that order)."""
    yield from grip_to(place, 1.0, 0.0, rng.uniform(0.2, 0.35))
    retreat = place + [0.0, 0.0, rng.uniform(*rise), 0.0]
    yield from move(place, retreat, 0.0, travel_time(place, retreat, speed))
    yield from hold(retreat, 0.0, 2.0)


def travel_time(a: Pose, b: Pose, speed: float, min_time: float = 0.4) -> float:
    """Seconds to move between poses at ``speed`` m/s (yaw counts 0.1 m per rad)."""
    d = np.linalg.norm(np.subtract(a[:3], b[:3])) + 0.1 * abs(a[3] - b[3])
    return max(min_time, d / speed)


def grasp_yaws(axis_yaw: float) -> list[float]:
    """Wrist yaws within the joint range whose fingers close along the direction ``axis_yaw``.

    A parallel jaw closes along its local y, so the yaws are ``axis_yaw - pi/2 + k pi``.
    """
    out = []
    for k in range(-2, 3):
        y = axis_yaw - math.pi / 2 + k * math.pi
        if -YAW_LIMIT + 0.3 < y < YAW_LIMIT - 0.3:
            out.append(y)
    return out
