"""Square: put a square nut with a handle onto a square peg (robomimic NutAssemblySquare stand-in).

The precision task. The nut is four boxes around a square hole ``CLEARANCE`` wider than the
peg on every side, plus a handle; a 2-3 mm placement error lands a wall on the peg top, and a
yaw error over ~4 deg jams the hole on the peg's corners. Success: the nut is down around the
peg (centre within ``CLEARANCE + 3 mm`` of the peg axis, below ``DOWN_HEIGHT``).

The expert grasps the handle at a random point, picks one of the four nut orientations that
fit the peg (90 deg apart: up to four modes, limited by the wrist range), aligns the nut over
the peg closed-loop from the nut's measured pose, lowers it onto the peg and releases.

Observation ``"object"`` (10,): nut position (3), quaternion (x, y, z, w) (4), eef minus nut
position (3). The nut frame sits at the hole's centre, handle along the nut's +x.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from paper_repro.envs import base, geometry, primitives, scene

CLEARANCE = 0.001  # m, per side between the nut hole and the peg
PEG_HALF = 0.015  # m, half side of the square peg
PEG_HEIGHT = 0.07  # m
PEG_POS = (0.1, 0.0)  # m, peg axis on the table
NUT_WALL = 0.012  # m, wall thickness around the hole
NUT_HALF_HEIGHT = 0.012  # m
HANDLE_LENGTH = 0.07  # m, beyond the nut's outer wall
HANDLE_HALF_WIDTH = 0.01  # m
NUT_X_RANGE = (-0.18, -0.06)  # m, nut start x
NUT_Y_RANGE = (-0.12, 0.12)  # m, nut start y
DOWN_HEIGHT = 0.03  # m, nut centre below this (and centred) = down around the peg
TIME_LIMIT = 15.0  # s (300 control steps)


@dataclasses.dataclass(frozen=True)
class SquareKnobs:
    clearance: float = CLEARANCE
    peg_half: float = PEG_HALF
    peg_height: float = PEG_HEIGHT
    nut_x_range: tuple[float, float] = NUT_X_RANGE
    nut_y_range: tuple[float, float] = NUT_Y_RANGE
    down_height: float = DOWN_HEIGHT
    time_limit: float = TIME_LIMIT


@base.register("square")
class Square(base.ManipulationEnv):
    """Square nut onto square peg with one floating gripper; action (5,)."""

    Knobs = SquareKnobs
    SCENE = {"agentview_pos": (-0.4, 0.0, 0.4), "agentview_target": (0.0, 0.0, 0.04)}

    def _build(self, root):
        k = self.knobs
        root.worldbody.add("geom", name="peg", type="box", pos=(*PEG_POS, k.peg_height / 2),
                           size=(k.peg_half, k.peg_half, k.peg_height / 2),
                           rgba=(0.5, 0.5, 0.55, 1))
        hole = k.peg_half + k.clearance
        out = hole + NUT_WALL
        h = NUT_HALF_HEIGHT
        w = NUT_WALL / 2
        geoms = [dict(type="box", pos=p, size=s) for p, s in (
            ((hole + w, 0, 0), (w, out, h)), ((-hole - w, 0, 0), (w, out, h)),
            ((0, hole + w, 0), (hole, w, h)), ((0, -hole - w, 0), (hole, w, h)))]
        geoms.append(dict(type="box", pos=(out + HANDLE_LENGTH / 2, 0, 0),
                          size=(HANDLE_LENGTH / 2, HANDLE_HALF_WIDTH, h * 0.8)))
        for g in geoms:
            g.update(rgba=(0.75, 0.45, 0.1, 1), density=500)
        scene.add_free_body(root, "nut", geoms)
        spec = scene.GripperSpec("robot0", home=(-0.05, 0.0, 0.22), low=(-0.3, -0.3, 0.015),
                                 high=(0.3, 0.3, 0.35))
        return [scene.add_gripper(root, spec)]

    def _init_episode(self, rng):
        k = self.knobs
        pos = (rng.uniform(*k.nut_x_range), rng.uniform(*k.nut_y_range), NUT_HALF_HEIGHT)
        geometry.set_free_pose(self.model, self.data, "nut", pos, rng.uniform(-math.pi, math.pi))

    def nut_pose(self) -> np.ndarray:
        return geometry.free_pose(self.model, self.data, "nut")

    def nut_planar(self) -> np.ndarray:
        """Nut ``(x, y, yaw)``."""
        p = self.nut_pose()
        return np.array([p[0], p[1], geometry.quat_to_yaw(p[3:])])

    def _object_obs(self):
        p = self.nut_pose()
        return geometry.pose_obs(p[:3], p[3:], self.grippers[0].eef_pos(self.data))

    def is_success(self) -> bool:
        p = self.nut_pose()
        centred = np.linalg.norm(p[:2] - PEG_POS) < self.knobs.clearance + 0.003
        return bool(centred and p[2] < self.knobs.down_height)

    def make_expert(self, rng):
        k = self.knobs
        g = self.grippers[0]
        nut = self.nut_planar()
        speed = rng.uniform(0.15, 0.3)
        # grasp the handle across its width at a random distance from the hole centre
        d = k.peg_half + k.clearance + NUT_WALL + HANDLE_LENGTH * rng.uniform(0.45, 0.75)
        yaws = primitives.grasp_yaws(nut[2] + math.pi / 2)
        yaw = yaws[rng.integers(len(yaws))]
        gxy = geometry.planar_compose(nut, (d, 0.0, 0.0))[:2]
        start = g.pose(self.data)
        grasp = np.array([*gxy, scene.FINGER_HALF[2] + 0.003 + rng.uniform(0, 0.004), yaw])
        pre = grasp + [0.0, 0.0, rng.uniform(0.06, 0.12), 0.0]
        yield from primitives.approach_and_close(self, 0, start, pre, grasp, speed, rng, tol=0.003)
        lift = grasp + [0.0, 0.0, rng.uniform(0.1, 0.14), 0.0]
        yield from primitives.move(grasp, lift, 1.0, primitives.travel_time(grasp, lift, speed))
        # one of the nut orientations that fit the peg (mode), within the wrist's range
        cur = np.array([*lift[:2], g.yaw(self.data)])
        options = []
        for m in range(4):
            nut_goal = np.array([*PEG_POS, m * math.pi / 2])
            goal = geometry.gripper_goal(cur, self.nut_planar(), nut_goal)
            if abs(goal[2]) < scene.YAW_LIMIT - 0.2:
                options.append((nut_goal, goal))
        nut_goal, goal = options[rng.integers(len(options))]
        dz = g.eef_pos(self.data)[2] - self.nut_pose()[2]  # nut centre below the eef
        hover = np.array([*goal[:2], k.peg_height + NUT_HALF_HEIGHT + dz
                          + rng.uniform(0.015, 0.035), goal[2]])
        yield from primitives.move(lift, hover, 1.0, primitives.travel_time(lift, hover, speed))
        # closed-loop alignment from the measured nut pose, then down over the peg top
        hover = yield from self._align(hover, nut_goal, steps=30)
        engaged = hover.copy()
        engaged[2] = k.peg_height - 0.015 + NUT_HALF_HEIGHT + dz  # walls 1.5 cm over the peg
        yield from primitives.move(hover, engaged, 1.0, rng.uniform(0.6, 1.0))
        engaged = yield from self._align(engaged, nut_goal, steps=6)
        down = engaged.copy()  # slide the nut down the peg, release it just above the table
        down[2] = NUT_HALF_HEIGHT + dz + rng.uniform(0.006, 0.012)
        yield from primitives.move(engaged, down, 1.0,
                                   primitives.travel_time(engaged, down, speed * 0.4))
        yield from primitives.release_and_retreat(down, speed, rng, rise=(0.08, 0.12))

    def _align(self, target, nut_goal, steps: int):
        """Servo the gripper until the held nut's (x, y, yaw) matches ``nut_goal``."""
        target = np.array(target, float)
        for _ in range(steps):
            err = nut_goal - self.nut_planar()
            err[2] = geometry.wrap_angle(err[2])
            if np.linalg.norm(err[:2]) < 3e-4 and abs(err[2]) < 0.01:
                break
            g = self.grippers[0]
            cur = np.array([*g.eef_pos(self.data)[:2], g.yaw(self.data)])
            want = geometry.gripper_goal(cur, self.nut_planar(), nut_goal)
            target[[0, 1, 3]] += 0.7 * (want - target[[0, 1, 3]])
            yield np.array([*target, 1.0])
        return target
