"""Can: move a can from a source bin into a small target bin (robomimic PickPlaceCan stand-in).

Two walled bins stand side by side along y. The can starts upright at a random spot in the
source bin (-y). Success: the can rests upright inside the target bin (+y), released (no pad
touches it) and nearly still, so the can has to be carried over and set down, not dropped
anywhere. The expert picks at a random wrist yaw and carries the can on one of four arcs
(left or right of the straight line, low or high): four modes.

Observation ``"object"`` (10,): can position (3), quaternion (x, y, z, w) (4), eef minus can
position (3).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from paper_repro.envs import base, geometry, primitives, scene

CAN_RADIUS = 0.025  # m
CAN_HALF_HEIGHT = 0.04  # m
SOURCE_BIN = (0.0, -0.15)  # m, centre of the source bin
TARGET_BIN = (0.0, 0.15)  # m, centre of the target bin
SOURCE_HALF = 0.1  # m, inner half side of the source bin
TARGET_HALF = 0.055  # m, inner half side of the target bin (can diameter 0.05)
WALL_HEIGHT = 0.05  # m, bin wall height
START_MARGIN = 0.06  # m, can centre keeps this far from the source bin walls
UPRIGHT_TOL = math.radians(20)  # rad, max tilt of a successfully placed can
REST_SPEED = 0.05  # m/s, max can speed that counts as resting
TIME_LIMIT = 12.0  # s (240 control steps)


@dataclasses.dataclass(frozen=True)
class CanKnobs:
    can_radius: float = CAN_RADIUS
    can_half_height: float = CAN_HALF_HEIGHT
    source_half: float = SOURCE_HALF
    target_half: float = TARGET_HALF
    wall_height: float = WALL_HEIGHT
    start_margin: float = START_MARGIN
    upright_tol: float = UPRIGHT_TOL
    time_limit: float = TIME_LIMIT


@base.register("can")
class Can(base.ManipulationEnv):
    """Bin-to-bin can transfer with one floating gripper; action (5,)."""

    Knobs = CanKnobs
    SCENE = {"agentview_pos": (-0.45, 0.0, 0.45)}

    def _build(self, root):
        k = self.knobs
        scene.add_bin(root, "source_bin", SOURCE_BIN, (k.source_half, k.source_half),
                      k.wall_height)
        scene.add_bin(root, "target_bin", TARGET_BIN, (k.target_half, k.target_half),
                      k.wall_height, rgba=(0.2, 0.45, 0.25, 1))
        scene.add_free_body(root, "can", [dict(
            type="cylinder", size=(k.can_radius, k.can_half_height), density=500,
            rgba=(0.75, 0.75, 0.2, 1), condim=4, friction=(1.0, 0.01, 0.0005))])
        spec = scene.GripperSpec("robot0", home=(-0.1, 0.0, 0.22), low=(-0.25, -0.3, 0.015),
                                 high=(0.25, 0.3, 0.35))
        return [scene.add_gripper(root, spec)]

    def _init_episode(self, rng):
        k = self.knobs
        r = k.source_half - k.start_margin
        xy = np.add(SOURCE_BIN, rng.uniform(-r, r, 2))
        geometry.set_free_pose(self.model, self.data, "can", (*xy, k.can_half_height),
                               rng.uniform(-math.pi, math.pi))

    def can_pose(self) -> np.ndarray:
        return geometry.free_pose(self.model, self.data, "can")

    def _object_obs(self):
        p = self.can_pose()
        return geometry.pose_obs(p[:3], p[3:], self.grippers[0].eef_pos(self.data))

    def is_success(self) -> bool:
        k = self.knobs
        p = self.can_pose()
        w, x, y, _ = p[3:]
        # angle of the can axis to +z; clipped: a drifting unnormalised quaternion can give < -1
        tilt = math.acos(min(1.0, max(-1.0, 1 - 2 * (x * x + y * y))))
        inside = bool(np.all(np.abs(p[:2] - TARGET_BIN) < k.target_half)) and \
            p[2] < k.wall_height
        return (inside and tilt < k.upright_tol and self.body_speed("can") < REST_SPEED
                and self.grippers[0].touching(self.data, self.geom_ids("can")) == 0)

    def make_expert(self, rng):
        k = self.knobs
        g = self.grippers[0]
        p = self.can_pose()
        yaw = rng.uniform(-math.pi / 2, math.pi / 2)
        speed = rng.uniform(0.18, 0.35)
        side = rng.choice([-1.0, 1.0])  # mode: arc passes at -x or +x
        height = rng.choice([0.16, 0.24]) + rng.uniform(-0.01, 0.01)  # mode: low or high arc
        start = g.pose(self.data)
        grasp = np.array([*(p[:2] + rng.uniform(-0.002, 0.002, 2)),
                          k.can_half_height + rng.uniform(0.0, 0.01), yaw])
        pre = grasp + [0.0, 0.0, rng.uniform(0.1, 0.14), 0.0]
        yield from primitives.approach_and_close(self, 0, start, pre, grasp, speed, rng)
        # carry: up, over the arc apex (beside the straight line), down over the target bin
        slack = k.target_half - k.can_radius - 0.012
        place_xy = np.add(TARGET_BIN, rng.uniform(-slack, slack, 2))
        place = np.array([*place_xy, k.can_half_height + rng.uniform(0.004, 0.01),
                          yaw + rng.uniform(-0.5, 0.5)])
        lift = np.array([*grasp[:2], height - 0.04, yaw])
        apex = np.array([(grasp[0] + place[0]) / 2 + side * rng.uniform(0.06, 0.1),
                         (grasp[1] + place[1]) / 2, height, (yaw + place[3]) / 2])
        above = np.array([*place[:2], k.wall_height + k.can_half_height + 0.05, place[3]])
        pts = [grasp, lift, apex, above]
        for a, b in zip(pts[:-1], pts[1:], strict=True):
            yield from primitives.move(a, b, 1.0, primitives.travel_time(a, b, speed))
        yield from primitives.lower_and_release(self, above, place, speed, rng)
