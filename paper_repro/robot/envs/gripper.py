"""The runtime gripper model: one :class:`Gripper` per gripper of a compiled model.

A :class:`Gripper` binds the joint, actuator, site and pad ids of a gripper built by
:func:`paper_repro.robot.envs.scene.add_gripper` and maps an action ``(x, y, z, yaw, grip)`` (m, m,
m, rad, ``[0, 1]`` with 0 open and 1 closed) to its six servo targets. It also reads the
gripper's pose, finger positions, pad contacts and proprioceptive observations, and resets it.
"""

from __future__ import annotations

import mujoco
import numpy as np

from paper_repro.robot.envs.scene import FINGER_CLOSED, FINGER_OPEN, YAW_LIMIT, GripperSpec

GRIPPER_INIT_NOISE = 0.01  # m, uniform noise on the start position of each gripper


class Gripper:
    """Index bindings of one gripper in a compiled model; maps actions to servo targets."""

    def __init__(self, model: mujoco.MjModel, spec: GripperSpec):
        n = spec.name
        self.spec = spec
        self.body = model.body(n).id
        self.site = model.site(f"{n}_eef").id
        joints = [f"{n}_slidex", f"{n}_slidey", f"{n}_slidez", f"{n}_yaw",
                  f"{n}_left_finger", f"{n}_right_finger"]
        self.qpos = np.array([model.joint(j).qposadr[0] for j in joints])
        self.qvel = np.array([model.joint(j).dofadr[0] for j in joints])
        acts = [f"{n}_x", f"{n}_y", f"{n}_z", f"{n}_yaw", f"{n}_left_finger",
                f"{n}_right_finger"]
        self.act = np.array([model.actuator(a).id for a in acts])
        self.pad_geoms = (model.geom(f"{n}_left_pad").id, model.geom(f"{n}_right_pad").id)
        self.home = np.array(spec.home)
        self.low = np.array([*spec.low, -YAW_LIMIT, 0.0])
        self.high = np.array([*spec.high, YAW_LIMIT, 1.0])
        self._data = None

    def ctrl(self, action: np.ndarray, dt: float) -> np.ndarray:
        """Servo targets (6,) for an action ``(x, y, z, yaw, grip)`` (5,) held for ``dt`` s.

        The finger target moves linearly from open (grip 0) to closed (grip 1), or, with the
        spec's ``binary_grip``, jumps to closed at grip >= 0.5 (a command in between never
        half-closes the fingers, as robosuite's grippers act on the command's sign), travelling
        open <-> closed in ``grip_steps`` steps. With the spec's ``max_speed`` /
        ``max_yaw_rate`` the position / yaw targets move from the last ones by at most
        ``max_speed * dt`` (along the line to the commanded one) / ``max_yaw_rate * dt``, as a
        robot's Cartesian velocity limits do. The last targets are read from the physics state
        (``data.ctrl``), so replays through ``set_state`` stay exact."""
        spec, prev = self.spec, self._data.ctrl[self.act]
        grip = float(action[4] >= 0.5) if spec.binary_grip else action[4]
        q_finger = FINGER_OPEN - grip * (FINGER_OPEN - FINGER_CLOSED)
        if spec.binary_grip and spec.grip_steps > 1:
            rate = (FINGER_OPEN - FINGER_CLOSED) / spec.grip_steps
            q_finger = prev[4] + np.clip(q_finger - prev[4], -rate, rate)
        pos, yaw = action[:3] - self.home, action[3]
        if spec.max_speed is not None:
            step = pos - prev[:3]
            norm = np.linalg.norm(step)
            if norm > spec.max_speed * dt:
                pos = prev[:3] + step * (spec.max_speed * dt / norm)
        if spec.max_yaw_rate is not None:
            yaw = prev[3] + np.clip(yaw - prev[3], -spec.max_yaw_rate * dt,
                                    spec.max_yaw_rate * dt)
        return np.array([*pos, yaw, q_finger, q_finger])

    def bind(self, data) -> None:
        """Give the gripper the environment's ``MjData`` (the rate limits of ``ctrl`` read the
        last servo targets from ``data.ctrl``); ``ManipulationEnv`` calls it once."""
        self._data = data

    def eef_pos(self, data) -> np.ndarray:
        return data.site_xpos[self.site].copy()

    def yaw(self, data) -> float:
        return float(data.qpos[self.qpos[3]])

    def pose(self, data) -> np.ndarray:
        """Current ``(x, y, z, yaw)`` (4,) of the grasp point."""
        return np.array([*self.eef_pos(data), self.yaw(data)])

    def finger_qpos(self, data) -> np.ndarray:
        """(2,) finger positions, robosuite sign convention (left +, right -)."""
        q = data.qpos[self.qpos[4:]]
        return np.array([q[0], -q[1]])

    def touching(self, data, geom_ids) -> int:
        """How many pads (0, 1, 2) touch any geom in ``geom_ids``."""
        ids = set(geom_ids)
        touched = set()
        for c in data.contact[: data.ncon]:
            for pad, other in ((c.geom1, c.geom2), (c.geom2, c.geom1)):
                if pad in self.pad_geoms and other in ids:
                    touched.add(pad)
        return len(touched)

    def obs(self, data, i: int) -> dict[str, np.ndarray]:
        quat = data.xquat[self.body]  # w, x, y, z
        return {
            f"robot{i}_eef_pos": self.eef_pos(data),
            f"robot{i}_eef_quat": np.array([quat[1], quat[2], quat[3], quat[0]]),  # x, y, z, w
            f"robot{i}_gripper_qpos": self.finger_qpos(data),
        }

    def reset(self, data, rng: np.random.Generator) -> None:
        """Put the gripper at home (plus noise), open, at rest."""
        noise = rng.uniform(-GRIPPER_INIT_NOISE, GRIPPER_INIT_NOISE, 3)
        data.qpos[self.qpos] = [*noise, self.spec.home_yaw, FINGER_OPEN, FINGER_OPEN]
        data.qvel[self.qvel] = 0.0
        data.ctrl[self.act] = data.qpos[self.qpos]
