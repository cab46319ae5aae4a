"""Can: move a can from a source bin into a small target bin (robomimic PickPlaceCan stand-in).

Two walled bins stand side by side along y. The can starts upright at a random spot in the
source bin (-y). Success: the can rests upright inside the target bin (+y), released (no pad
touches it) and nearly still, so the can has to be carried over and set down, not dropped
anywhere. The expert picks at a random wrist yaw and carries the can on one of four arcs
(left or right of the straight line, low or high): four modes.

Observation ``"object"`` (10,): can position (3), quaternion (x, y, z, w) (4), eef minus can
position (3).

Knobs added for calibration (issue 13; defaults keep the task as it was): ``grasp_dwell``
(the expert holds still and open at the grasp before closing), ``binary_grip`` and
``grip_steps`` (robosuite's gripper semantics: the command's side of 0.5 drives the fingers,
the target travelling open <-> closed in ``grip_steps`` control steps). The success test's
height bound is now "on the bin floor" (``can_half_height + 1 cm``), the old "below the wall
top" for the default can, so a taller can could be tried.

Calibration (Diffusion Policy DDIM-16 only, ``full`` budget, 100 calibration-seed episodes).
At the previous session's knobs (2 cm radius, 20 s) 17/100: 31 never grasped the can (the
policy closes at step 32 where the expert closes at 56, 2.7 cm higher in the median and
10 cm higher in one in ten episodes), 17 dropped it on the way, 22 knocked it out of reach (a
dropped can rolls), 12 timed out holding it, 1 tipped over in the bin. A 0.4 s dwell: 24/100
(40 no grasp); a 10 cm tall can: 13/100 (tipping 9-10); the rate-limited binary grip (8
steps) with the dwell: 22/100 (20 no grasp, 21 timed out); the same policy (identical
weights) with a 30 s limit: 28/100 [20, 37] (19 no grasp, 20 dropped, 16 knocked off, 11
tipped over, 6 timed out). At the ``full`` budget of 10,000 steps (raised for every method,
issue 13 item 5) 38/100 (15 no grasp, 10 dropped, 23 knocked off: dropped and rolled out of
reach, 6 tipped over, 7 timed out); rolling out that policy step by step, drops follow both
single-step grip commands under 0.5 (6 of 50 episodes) and slips with the fingers closed (9).
Arm velocity limits (``max_speed`` 1.7 m/s, ``max_yaw_rate`` 2.5 rad/s: a Franka arm's
Cartesian limits) 32/100. robosuite's PickPlaceCan counts a can inside the target bin, the
gripper away, whatever its tilt; with that success test (``upright_tol`` 3.1416, the same
weights) 44/100 [35, 54]: the point lies in the 40-90% target, its interval does not, so the
claims table treats can as uncalibrated. The ``full`` profile keeps that last setting.
Experts stay at 100% on unseen seeds (``tests/test_envs.py``).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from paper_repro.robot.envs import base, diagnostics, geometry, primitives, scene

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
GRASP_DWELL = 0.0  # s, the expert holds still and open at the grasp pose before closing


@dataclasses.dataclass(frozen=True)
class CanKnobs(scene.GripperKnobs):
    can_radius: float = CAN_RADIUS
    can_half_height: float = CAN_HALF_HEIGHT
    source_half: float = SOURCE_HALF
    target_half: float = TARGET_HALF
    wall_height: float = WALL_HEIGHT
    start_margin: float = START_MARGIN
    upright_tol: float = UPRIGHT_TOL
    grasp_dwell: float = GRASP_DWELL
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
                                 high=(0.25, 0.3, 0.35), **k.gripper_args())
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
        tilt = self._tilt()
        # on the bin's floor (within 1 cm of its resting height; the default 4 cm can's test
        # used to be "below the 5 cm wall top", the same bound)
        inside = bool(np.all(np.abs(p[:2] - TARGET_BIN) < k.target_half)) and \
            p[2] < k.can_half_height + 0.01
        return (inside and tilt < k.upright_tol and self.body_speed("can") < REST_SPEED
                and self.grippers[0].touching(self.data, self.geom_ids("can")) == 0)

    def _tilt(self) -> float:
        """Angle (rad) of the can's axis to +z; clipped: a drifting quaternion can give < -1."""
        _, x, y, _ = self.can_pose()[3:]
        return math.acos(min(1.0, max(-1.0, 1 - 2 * (x * x + y * y))))

    def phase_signals(self) -> dict[str, float]:
        """``held`` (both pads on the can), ``height`` (can centre above its resting height,
        m), ``target_dist`` (largest |x|, |y| offset of the can from the target bin's centre,
        m), ``tilt`` (rad), ``out_of_reach``: ``envs.diagnostics``."""
        p = self.can_pose()
        return {"held": diagnostics.held(self, 0, "can"),
                "height": p[2] - self.knobs.can_half_height,
                "target_dist": float(np.max(np.abs(p[:2] - TARGET_BIN))), "tilt": self._tilt(),
                "out_of_reach": float(diagnostics.out_of_reach(self, p[:2]))}

    def failure_mode(self, trace, success: bool) -> str:
        """Success; knocked off; no grasp (never held 1 cm up); timed out (held at the end);
        at the target bin (the can overlaps its opening): tipped over (tilt over
        ``upright_tol``) or misaligned position (resting on a wall, or still moving);
        elsewhere: dropped in transit."""
        k = self.knobs
        mode = diagnostics.shared_mode(trace, success)
        if mode is not None:
            return mode
        if diagnostics.last(trace, "held"):
            return "timed_out"
        if diagnostics.last(trace, "target_dist") < k.target_half + k.can_radius:
            return ("tipped_over" if diagnostics.last(trace, "tilt") >= k.upright_tol
                    else "misaligned_position")
        return "dropped_in_transit"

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
        yield from primitives.approach_and_close(self, 0, start, pre, grasp, speed, rng,
                                                 dwell=k.grasp_dwell)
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
