"""Transport: a two-gripper handover into a far bin (robomimic TwoArmTransport stand-in).

Two grippers face each other along y. ``robot0`` may only move in ``y <= HANDOVER_REACH``,
``robot1`` only in ``y >= -HANDOVER_REACH``. A bar starts on robot0's side, out of robot1's
reach; the target bin stands on robot1's side, out of robot0's reach (even holding the bar by
its far end). So robot0 must pick the bar and hand it over mid-table, and robot1 must take it
and place it. Success: the bar rests inside the target bin, touched by neither gripper.

The expert hands over at one of two heights (low or high: two modes) at a random spot, with
random grasp points and speeds. Action (10,): ``(x, y, z, yaw, grip)`` of robot0 then robot1.
Observation ``"object"`` (13,): bar position (3), quaternion (x, y, z, w) (4), robot0 eef
minus bar position (3), robot1 eef minus bar position (3).

Knobs added for calibration (issue 13; defaults keep the task as it was): ``bar_half``,
``grasp_dwell`` (both experts hold still and open at the grasp before closing),
``handover_overlap`` (both hold the bar before robot0 opens), ``binary_grip`` and
``grip_steps`` (robosuite's gripper semantics: the command's side of 0.5 drives the fingers,
the target travelling open <-> closed in ``grip_steps`` control steps).

Calibration (Diffusion Policy DDIM-16 only, ``full`` budget, 100 calibration-seed episodes).
At the defaults 0/100: 92 never grasped the bar. No defect of the DDPM/DDIM path: on held-out
demo states its chunks match the demos (normalised RMSE 0.07-0.12 on the position and yaw
channels, 0.28 / 0.22 on the two grip channels with 96-97% open/closed agreement; every
normalised demo action lies in [-1, 1], so DDIM's x0 clipping cuts nothing: without it
0/50 too; DDIM-100 0/50, ancestral DDPM-100 5/50; robot0 is channels 0-4, robot1 5-9, as
executed). In closed loop robot0's grip command rises to ~0.5 while the gripper is still
~5 cm above the bar (median close 6.9 cm above the bar's centre at step 13; the expert's
1.6 cm at step 29), and the linear finger servo half-closes the pads onto the bar's top.
Thresholding the same policy's grip at 0.5 at evaluation alone gives 12/50. Attempts: a 4 cm
bar and a 0.4 s dwell 0/100 (73 no grasp, 27 dropped); plus a binary grip 7/100 (27 no grasp,
56 dropped: a wavering command now opens fully); plus a 0.5 s handover overlap 3/100; a
binary grip rate-limited over 8 steps instead 19/100 (7 no grasp, 21 dropped, 42 timed out
still holding); the same policy (identical weights: the experts finish within 12 s, so the
demos do not change) with a 30 s limit 27/100 [19, 36] (6 no grasp, 30 dropped, 26 timed
out). The val loss was still falling at 5,000 steps (DDIM-16 0.0309), and failures spread
over phases, so the budget moved for every method (issue 13 item 5): at 10,000 steps 72/100
[62, 80], in range (val 0.0222; 17 dropped, 8 timed out, 1 no grasp). The ``full`` profile
keeps these knobs at that budget. Arm velocity limits (``max_speed`` 1.7 m/s,
``max_yaw_rate`` 2.5 rad/s, a Franka arm's Cartesian limits) were tried on can and square
only (no gain there) and are off here. Experts stay at 100% on unseen seeds
(``tests/test_envs.py``).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from paper_repro.robot.envs import base, diagnostics, geometry, primitives, scene

BAR_HALF = (0.09, 0.015, 0.015)  # m, bar half extents (long axis = bar's local x)
BAR_X_RANGE = (-0.08, 0.08)  # m, bar start x
BAR_Y_RANGE = (-0.34, -0.26)  # m, bar start y (robot0's side)
BAR_YAW_RANGE = 0.35  # rad, bar start yaw is pi/2 +- this (long axis roughly along y)
HANDOVER_REACH = 0.05  # m, how far each gripper may cross the table's centre line
BIN_POS = (0.0, 0.32)  # m, target bin centre (robot1's side)
BIN_HALF = (0.06, 0.125)  # m, inner half extents of the target bin
WALL_HEIGHT = 0.04  # m
HANDOVER_HEIGHTS = (0.12, 0.22)  # m, the expert's two handover heights (modes)
REST_SPEED = 0.05  # m/s
TIME_LIMIT = 20.0  # s (400 control steps)
GRASP_DWELL = 0.0  # s, the expert holds still and open at the grasp pose before closing
HANDOVER_OVERLAP = 0.0  # s, both grippers hold the bar before robot0 opens


@dataclasses.dataclass(frozen=True)
class TransportKnobs(scene.GripperKnobs):
    bar_half: tuple[float, float, float] = BAR_HALF
    bar_x_range: tuple[float, float] = BAR_X_RANGE
    bar_y_range: tuple[float, float] = BAR_Y_RANGE
    bar_yaw_range: float = BAR_YAW_RANGE
    handover_reach: float = HANDOVER_REACH
    bin_half: tuple[float, float] = BIN_HALF
    wall_height: float = WALL_HEIGHT
    grasp_dwell: float = GRASP_DWELL
    handover_overlap: float = HANDOVER_OVERLAP
    time_limit: float = TIME_LIMIT


@base.register("transport")
class Transport(base.ManipulationEnv):
    """Pick, hand over and place with two floating grippers; action (10,)."""

    Knobs = TransportKnobs
    SCENE = {"agentview_pos": (-0.55, 0.0, 0.7), "agentview_target": (0.02, 0.0, 0.0),
             "agentview_fovy": 65.0}

    def _build(self, root):
        k = self.knobs
        scene.add_bin(root, "target_bin", BIN_POS, k.bin_half, k.wall_height,
                      rgba=(0.2, 0.45, 0.25, 1))
        scene.add_free_body(root, "bar", [dict(type="box", size=k.bar_half, density=500,
                                               rgba=(0.2, 0.35, 0.8, 1))])
        r = k.handover_reach
        specs = [
            scene.GripperSpec("robot0", home=(-0.1, -0.3, 0.22), low=(-0.25, -0.45, 0.015),
                              high=(0.25, r, 0.35), home_yaw=math.pi / 2,
                              **k.gripper_args()),
            scene.GripperSpec("robot1", home=(-0.1, 0.3, 0.22), low=(-0.25, -r, 0.015),
                              high=(0.25, 0.45, 0.35), home_yaw=-math.pi / 2,
                              **k.gripper_args()),
        ]
        scene.add_gripper(root, specs[0], rgba=(0.2, 0.25, 0.3, 1))
        scene.add_gripper(root, specs[1], rgba=(0.3, 0.22, 0.2, 1))
        return specs

    def _init_episode(self, rng):
        k = self.knobs
        pos = (rng.uniform(*k.bar_x_range), rng.uniform(*k.bar_y_range), k.bar_half[2])
        yaw = math.pi / 2 + rng.uniform(-k.bar_yaw_range, k.bar_yaw_range)
        geometry.set_free_pose(self.model, self.data, "bar", pos, yaw)

    def bar_pose(self) -> np.ndarray:
        return geometry.free_pose(self.model, self.data, "bar")

    def bar_planar(self) -> np.ndarray:
        p = self.bar_pose()
        return np.array([p[0], p[1], geometry.quat_to_yaw(p[3:])])

    def _object_obs(self):
        p = self.bar_pose()
        w, x, y, z = p[3:]
        e0, e1 = (g.eef_pos(self.data) for g in self.grippers)
        return np.array([*p[:3], x, y, z, w, *(e0 - p[:3]), *(e1 - p[:3])])

    def is_success(self) -> bool:
        k = self.knobs
        p = self.bar_pose()
        inside = bool(np.all(np.abs(p[:2] - BIN_POS) < k.bin_half)) and p[2] < k.wall_height
        if not inside or self.body_speed("bar") > REST_SPEED:
            return False
        bar = self.geom_ids("bar")
        return all(g.touching(self.data, bar) == 0 for g in self.grippers)

    # -- diagnostics (envs.diagnostics) -----------------------------------------------------
    def phase_signals(self) -> dict[str, float]:
        """``held0`` / ``held1`` (both pads of robot0 / robot1 on the bar), ``height`` (bar
        centre above its resting height, m), ``bin_excess`` (how far the bar centre lies
        outside the bin's inner rectangle, m; <= 0 inside), ``yaw_err`` (bar axis to the bin's
        long axis, rad), ``out_of_reach``."""
        p = self.bar_planar()
        excess = np.abs(p[:2] - BIN_POS) - np.asarray(self.knobs.bin_half)
        return {"held0": diagnostics.held(self, 0, "bar"),
                "held1": diagnostics.held(self, 1, "bar"),
                "height": self.bar_pose()[2] - self.knobs.bar_half[2],
                "bin_excess": float(excess.max()),
                "yaw_err": abs(geometry.wrap_angle(2 * (p[2] - math.pi / 2)) / 2),
                "out_of_reach": float(diagnostics.out_of_reach(self, p[:2]))}

    def failure_mode(self, trace, success: bool) -> str:
        """Success; knocked off; no grasp (robot0 never held it 1 cm up); robot1 never held
        it: no handover (robot0 still holds it) or dropped; held at the end: timed out; at the
        bin (centre within a bar half-length of the opening): misaligned yaw (over 0.3 rad)
        or position (on a wall); elsewhere: dropped in transit."""
        mode = diagnostics.shared_mode(trace, success, "held0")
        if mode is not None:
            return mode
        if not diagnostics.ever(trace, "held1"):
            return "no_handover" if diagnostics.last(trace, "held0") else "dropped_in_transit"
        if diagnostics.last(trace, "held0") or diagnostics.last(trace, "held1"):
            return "timed_out"
        if diagnostics.last(trace, "bin_excess") < self.knobs.bar_half[0]:
            return ("misaligned_yaw" if diagnostics.last(trace, "yaw_err") > 0.3
                    else "misaligned_position")
        return "dropped_in_transit"

    # -- expert ---------------------------------------------------------------------------
    def _axis_to_plus_y(self, yaw: float) -> np.ndarray:
        """Unit vector along the bar's long axis, oriented towards +y."""
        u = np.array([math.cos(yaw), math.sin(yaw)])
        return u if u[1] >= 0 else -u

    def _half_grasp(self, g, side: float, z: float, rng) -> np.ndarray:
        """Grasp pose (4,) for gripper ``g`` across the bar's width, 3.5-6.5 cm from its centre
        along its long axis towards -y (``side`` -1) or +y (+1), at height ``z`` + 0-4 mm, with
        the fitting wrist yaw nearest ``g``'s current one."""
        bar = self.bar_planar()
        u = self._axis_to_plus_y(bar[2])
        s = rng.uniform(0.035, 0.065)
        yaw = min(primitives.grasp_yaws(bar[2] + math.pi / 2),
                  key=lambda y: abs(y - g.yaw(self.data)))
        return np.array([*(bar[:2] + side * s * u), z + rng.uniform(0, 0.004), yaw])

    def make_expert(self, rng):
        k = self.knobs
        g0, g1 = self.grippers
        speed = rng.uniform(0.18, 0.32)
        # robot0: grasp the bar's -y half across its width
        grasp0 = self._half_grasp(g0, -1.0, scene.FINGER_HALF[2] + 0.004, rng)
        pre0 = grasp0 + [0.0, 0.0, rng.uniform(0.06, 0.12), 0.0]
        start0, start1 = g0.pose(self.data), g1.pose(self.data)
        # handover spot (mode: low or high) and robot1's ready pose above its side of it
        z_h = HANDOVER_HEIGHTS[rng.integers(2)] + rng.uniform(-0.015, 0.015)
        hand = np.array([rng.uniform(-0.06, 0.06), rng.uniform(-0.01, 0.01),
                         math.pi / 2 + rng.uniform(-0.15, 0.15)])
        ready1 = np.array([hand[0], k.handover_reach + 0.06, z_h + 0.1, start1[3]])

        pick0 = primitives.approach_and_close(self, 0, start0, pre0, grasp0, speed, rng,
                                              dwell=k.grasp_dwell)
        idle1 = primitives.move(start1, ready1, 0.0, primitives.travel_time(start1, ready1, speed))
        yield from primitives.parallel(pick0, idle1)
        # robot0 brings the bar to the handover spot
        lift0 = grasp0 + [0.0, 0.0, 0.08, 0.0]
        yield from primitives.parallel(primitives.move(grasp0, lift0, 1.0, 0.6),
                                       primitives.hold(ready1, 0.0, 0.6))
        cur0 = np.array([*g0.eef_pos(self.data)[:2], g0.yaw(self.data)])
        goal0 = geometry.gripper_goal(cur0, self.bar_planar(), hand)
        dz0 = g0.eef_pos(self.data)[2] - self.bar_pose()[2]
        at0 = np.array([*goal0[:2], z_h + dz0, goal0[2]])
        t = primitives.travel_time(lift0, at0, speed)
        yield from primitives.parallel(primitives.move(lift0, at0, 1.0, t),
                                       primitives.hold(ready1, 0.0, t))
        yield from primitives.parallel(primitives.hold(at0, 1.0, 0.3),
                                       primitives.hold(ready1, 0.0, 0.3))
        # robot1 grasps the bar's +y half from above
        grasp1 = self._half_grasp(g1, 1.0, self.bar_pose()[2] + 0.012, rng)
        pre1 = grasp1 + [0.0, 0.0, 0.07, 0.0]

        take1 = primitives.approach_and_close(self, 1, ready1, pre1, grasp1, speed, rng,
                                              dwell=k.grasp_dwell)
        yield from primitives.parallel(primitives.hold(at0, 1.0, 0.0), take1)
        if k.handover_overlap > 0:  # both grippers hold the bar before robot0 lets go
            yield from primitives.parallel(primitives.hold(at0, 1.0, k.handover_overlap),
                                           primitives.hold(grasp1, 1.0, k.handover_overlap))
        release = rng.uniform(0.25, 0.4)
        yield from primitives.parallel(primitives.grip_to(at0, 1.0, 0.0, release),
                                       primitives.hold(grasp1, 1.0, release))
        # robot0 backs off; robot1 carries the bar over the bin and sets it down
        away0 = np.array([at0[0], -0.2, at0[2] + 0.06, at0[3]])
        cur1 = np.array([*g1.eef_pos(self.data)[:2], g1.yaw(self.data)])
        bar_goal = np.array([*(np.add(BIN_POS, rng.uniform(-0.012, 0.012, 2))),
                             math.pi / 2 + rng.uniform(-0.08, 0.08)])
        goal1 = geometry.gripper_goal(cur1, self.bar_planar(), bar_goal)
        dz1 = g1.eef_pos(self.data)[2] - self.bar_pose()[2]
        up1 = grasp1 + [0.0, 0.0, 0.05, 0.0]
        above1 = np.array([*goal1[:2], k.wall_height + k.bar_half[2] + dz1 + 0.05, goal1[2]])
        place1 = np.array([*goal1[:2], k.bar_half[2] + dz1 + 0.008, goal1[2]])

        def carry1():
            yield from primitives.move(grasp1, up1, 1.0, 0.5)
            yield from primitives.move(up1, above1, 1.0, primitives.travel_time(up1, above1, speed))
            yield from primitives.move(above1, place1, 1.0,
                                       primitives.travel_time(above1, place1, speed * 0.5))
            yield from primitives.wait_until_reached(self, 1, place1, 1.0, tol=0.006, timeout=0.6)
            yield from primitives.grip_to(place1, 1.0, 0.3, rng.uniform(0.2, 0.35))
            retreat = place1 + [0.0, 0.0, rng.uniform(0.08, 0.12), 0.0]
            yield from primitives.move(place1, retreat, 0.3, 0.6)
            yield from primitives.hold(retreat, 0.3, 2.0)

        yield from primitives.parallel(primitives.move(at0, away0, 0.0, 0.8), carry1())
