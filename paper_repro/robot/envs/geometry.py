"""Pose helpers: yaw and quaternions, planar ``(x, y, yaw)`` poses, free-body pose get/set.

Quaternions here are MuJoCo's ``(w, x, y, z)``; :func:`pose_obs` writes them ``(x, y, z, w)``
as robosuite / robomimic observations do. Angles in rad, positions in m (world frame).
"""

from __future__ import annotations

import math

import numpy as np


def quat_to_yaw(quat) -> float:
    """Yaw (rad) of a MuJoCo ``(w, x, y, z)`` quaternion about world +z."""
    w, x, y, z = quat
    return math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def yaw_to_quat(yaw: float) -> np.ndarray:
    """MuJoCo ``(w, x, y, z)`` quaternion of a rotation by ``yaw`` about +z."""
    return np.array([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)])


def wrap_angle(a: float) -> float:
    """Angle wrapped to ``[-pi, pi)``."""
    return (a + math.pi) % (2 * math.pi) - math.pi


def pose_obs(pos, quat_wxyz, eef) -> np.ndarray:
    """(10,) object position, quaternion (x, y, z, w) and ``eef - position``."""
    w, x, y, z = quat_wxyz
    return np.array([*pos, x, y, z, w, *(np.asarray(eef) - pos)])


def planar_compose(a, b) -> np.ndarray:
    """Planar pose composition ``a * b`` of ``(x, y, yaw)`` triples (m, m, rad)."""
    c, s = math.cos(a[2]), math.sin(a[2])
    return np.array([a[0] + c * b[0] - s * b[1], a[1] + s * b[0] + c * b[1], a[2] + b[2]])


def planar_inverse(a) -> np.ndarray:
    """Inverse of a planar pose ``(x, y, yaw)``."""
    c, s = math.cos(a[2]), math.sin(a[2])
    return np.array([-c * a[0] - s * a[1], s * a[0] - c * a[1], -a[2]])


def gripper_goal(grip_pose, obj_pose, obj_goal) -> np.ndarray:
    """Gripper ``(x, y, yaw)`` that puts a rigidly held object at ``obj_goal`` (x, y, yaw).

    ``grip_pose`` and ``obj_pose`` are the current planar poses; the returned yaw is the
    equivalent (mod 2 pi) closest to the current gripper yaw.
    """
    held = planar_compose(planar_inverse(grip_pose), obj_pose)
    goal = planar_compose(obj_goal, planar_inverse(held))
    goal[2] = wrap_angle(goal[2] - grip_pose[2]) + grip_pose[2]
    return goal


def set_free_pose(model, data, joint: str, pos, yaw: float = 0.0) -> None:
    """Place the free joint ``joint`` at ``pos`` (3,) with ``yaw`` about +z, at rest."""
    j = model.joint(joint)
    data.qpos[j.qposadr[0]: j.qposadr[0] + 7] = [*pos, *yaw_to_quat(yaw)]
    data.qvel[j.dofadr[0]: j.dofadr[0] + 6] = 0.0


def free_pose(model, data, joint: str) -> np.ndarray:
    """``(x, y, z, qw, qx, qy, qz)`` (7,) of the free joint ``joint``."""
    adr = model.joint(joint).qposadr[0]
    return data.qpos[adr: adr + 7].copy()
