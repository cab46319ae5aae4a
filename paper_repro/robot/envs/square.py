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

Knobs added for calibration (issue 13; defaults keep the task as it was): ``chamfer`` (a 45
deg frustum on the peg's top edges, a convex mesh), ``handle_half_height`` (a handle taller
than the nut stands on the nut's bottom), ``grasp_dwell`` (the expert holds still and open at
the grasp before closing), ``binary_grip`` and ``grip_steps`` (robosuite's gripper semantics:
the command's side of 0.5 drives the fingers, their target travelling open <-> closed in
``grip_steps`` control steps, so a wavering command neither half-closes nor drops).

Calibration (Diffusion Policy DDIM-16 only, ``full`` budget, 100 calibration-seed episodes;
``results/calibration.csv``, ``results/calibration_failures.csv``). The policy fails before
the precision part: at the defaults 0/100, 64 never grasped the handle (it closes ~1.2 cm
above the expert's grasp height on a handle 1.9 cm tall, and early), 24 dropped the nut on the
way, 7 knocked it out of reach, 5 timed out; none reached the peg. A 4 mm clearance and a
0.4 s dwell: 0/100 (64 no grasp); a 4 cm handle: 1/100 (46 no grasp, 33 dropped); with a
binary grip: 0/100 (29 no grasp, 48 dropped); rate-limited over 8 steps: 2/100 [1, 7] (37 no
grasp, 36 dropped, 14 timed out, 5 at the peg misaligned or jammed). At the ``full`` budget
of 10,000 steps (raised for every method, issue 13 item 5; val loss 0.0314 -> 0.0246) 6/100
[3, 12] (19 no grasp, 33 dropped, 18 knocked off, 15 timed out, 8 misaligned yaw). Rolled
out step by step, 14 of 30 episodes lose the nut with the fingers closed, 7 of them right
after a wrist-yaw command jump of 2-3 rad (the policy mixes the four 90-degree grasp modes;
the wrist spun at up to 37 rad/s); the expert's own grasp survives position jerks of +-6 cm
and yaw jumps of +-0.5 rad every 4 steps, never +-1.5 rad. Arm velocity limits
(``max_speed`` 1.7 m/s, ``max_yaw_rate`` 2.5 rad/s, a Franka arm's) 5/100: fewer drops (27)
and knock-offs (8), more time-outs (32). Fewer placement modes (``place_modes``: the expert
turns the nut to the 1 or 2 fitting orientations nearest its grasp instead of any of 4; the
handle grasp keeps its two yaws): 8/100 [4, 15] with one, 6/100 with two; drops stay at 36,
knock-offs 24 / 20, so mixing the placement modes is not what loses the nut. The task stays
outside the 40-90% target: the ``full`` profile keeps the setting without limits and with
four modes, and the claims table treats square as uncalibrated (a documented exception).
Making it reachable would take a different grasp (the nut carried by its body, not a thin
handle), i.e. a different task. The experts stay at 100% on unseen seeds
(``tests/test_envs.py``).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from paper_repro.robot.envs import base, diagnostics, geometry, primitives, scene

CLEARANCE = 0.001  # m, per side between the nut hole and the peg
CHAMFER = 0.0  # m, 45 deg chamfer of the peg's top edges (0: a sharp square top)
PEG_HALF = 0.015  # m, half side of the square peg
PEG_HEIGHT = 0.07  # m
PEG_POS = (0.1, 0.0)  # m, peg axis on the table
NUT_WALL = 0.012  # m, wall thickness around the hole
NUT_HALF_HEIGHT = 0.012  # m
HANDLE_LENGTH = 0.07  # m, beyond the nut's outer wall
HANDLE_HALF_WIDTH = 0.01  # m
HANDLE_HALF_HEIGHT = 0.0096  # m (0.8 of the nut's half height)
NUT_X_RANGE = (-0.18, -0.06)  # m, nut start x
NUT_Y_RANGE = (-0.12, 0.12)  # m, nut start y
DOWN_HEIGHT = 0.03  # m, nut centre below this (and centred) = down around the peg
TIME_LIMIT = 15.0  # s (300 control steps)
GRASP_DWELL = 0.0  # s, the expert holds still and open at the grasp pose before closing
PLACE_MODES = 4  # nut orientations on the peg the expert picks among (the nearest in wrist yaw)


@dataclasses.dataclass(frozen=True)
class SquareKnobs(scene.GripperKnobs):
    clearance: float = CLEARANCE
    chamfer: float = CHAMFER
    handle_half_height: float = HANDLE_HALF_HEIGHT
    peg_half: float = PEG_HALF
    peg_height: float = PEG_HEIGHT
    nut_x_range: tuple[float, float] = NUT_X_RANGE
    nut_y_range: tuple[float, float] = NUT_Y_RANGE
    down_height: float = DOWN_HEIGHT
    grasp_dwell: float = GRASP_DWELL
    time_limit: float = TIME_LIMIT
    place_modes: int = PLACE_MODES

    def __post_init__(self):
        if isinstance(self.place_modes, bool) or self.place_modes not in (1, 2, 3, 4):
            raise ValueError(f"place_modes must be 1, 2, 3 or 4, got {self.place_modes!r}")


@base.register("square")
class Square(base.ManipulationEnv):
    """Square nut onto square peg with one floating gripper; action (5,)."""

    Knobs = SquareKnobs
    SCENE = {"agentview_pos": (-0.4, 0.0, 0.4), "agentview_target": (0.0, 0.0, 0.04)}

    def _build(self, root):
        k = self.knobs
        self._build_peg(root)
        hole = k.peg_half + k.clearance
        out = hole + NUT_WALL
        h = NUT_HALF_HEIGHT
        w = NUT_WALL / 2
        geoms = [dict(type="box", pos=p, size=s) for p, s in (
            ((hole + w, 0, 0), (w, out, h)), ((-hole - w, 0, 0), (w, out, h)),
            ((0, hole + w, 0), (hole, w, h)), ((0, -hole - w, 0), (hole, w, h)))]
        hh = k.handle_half_height  # a handle taller than the nut stands on the nut's bottom
        geoms.append(dict(type="box", pos=(out + HANDLE_LENGTH / 2, 0, max(0.0, hh - h)),
                          size=(HANDLE_LENGTH / 2, HANDLE_HALF_WIDTH, hh)))
        for g in geoms:
            g.update(rgba=(0.75, 0.45, 0.1, 1), density=500)
        scene.add_free_body(root, "nut", geoms)
        spec = scene.GripperSpec("robot0", home=(-0.05, 0.0, 0.22), low=(-0.3, -0.3, 0.015),
                                 high=(0.3, 0.3, 0.35), **k.gripper_args())
        return [scene.add_gripper(root, spec)]

    def _build_peg(self, root) -> None:
        """The peg: a box whose top ``chamfer`` m is cut to a 45 deg frustum (a convex mesh:
        a nut within ``chamfer + clearance`` of the axis lands on the slope and slides on)."""
        k = self.knobs
        if not 0 <= k.chamfer < k.peg_half:
            raise ValueError(f"chamfer must be in [0, peg_half={k.peg_half}), got {k.chamfer}")
        body = k.peg_height - k.chamfer
        grey = (0.5, 0.5, 0.55, 1)
        root.worldbody.add("geom", name="peg", type="box", pos=(*PEG_POS, body / 2),
                           size=(k.peg_half, k.peg_half, body / 2), rgba=grey)
        if k.chamfer > 0:
            corners = ((1, 1), (1, -1), (-1, -1), (-1, 1))
            top = k.peg_half - k.chamfer
            vertex = [(sx * k.peg_half, sy * k.peg_half, 0.0) for sx, sy in corners]
            vertex += [(sx * top, sy * top, k.chamfer) for sx, sy in corners]
            root.asset.add("mesh", name="peg_tip", vertex=np.ravel(vertex).tolist())
            root.worldbody.add("geom", name="peg_tip", type="mesh", mesh="peg_tip",
                               pos=(*PEG_POS, body), rgba=grey)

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

    def yaw_fit(self) -> float:
        """Largest nut yaw error (rad, mod 90 deg) at which a centred hole still passes the
        peg: ``p (cos a + sin a) <= p + c`` for peg half side ``p`` and clearance ``c``."""
        p, c = self.knobs.peg_half, self.knobs.clearance
        return math.asin(min(1.0, (1 + c / p) / math.sqrt(2))) - math.pi / 4

    def phase_signals(self) -> dict[str, float]:
        """``held`` (both pads on the nut), ``height`` (nut centre above its resting height,
        m), ``peg_dist`` (nut centre to the peg axis, m), ``yaw_err`` (|yaw| to the nearest of
        the four fitting orientations, rad), ``out_of_reach``: ``envs.diagnostics``."""
        p = self.nut_planar()
        return {"held": diagnostics.held(self, 0, "nut"),
                "height": self.nut_pose()[2] - NUT_HALF_HEIGHT,
                "peg_dist": float(np.linalg.norm(p[:2] - PEG_POS)),
                "yaw_err": abs(geometry.wrap_angle(4 * p[2]) / 4),
                "out_of_reach": float(diagnostics.out_of_reach(self, p[:2]))}

    def failure_mode(self, trace, success: bool) -> str:
        """Success; knocked off; no grasp (never held 1 cm up); at the peg (the peg under the
        nut's footprint): jammed (nut centre below the peg top but not down), misaligned yaw
        (on the peg top, yaw error over ``yaw_fit``) or misaligned position (on the peg top,
        in yaw); elsewhere: timed out (held at the end) or dropped in transit."""
        k = self.knobs
        mode = diagnostics.shared_mode(trace, success)
        if mode is not None:
            return mode
        if diagnostics.last(trace, "peg_dist") < k.peg_half + k.clearance + NUT_WALL:
            if diagnostics.last(trace, "height") + NUT_HALF_HEIGHT < k.peg_height - 0.002:
                return "jammed"
            return ("misaligned_yaw" if diagnostics.last(trace, "yaw_err") > self.yaw_fit()
                    else "misaligned_position")
        return "timed_out" if diagnostics.last(trace, "held") else "dropped_in_transit"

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
        yield from primitives.approach_and_close(self, 0, start, pre, grasp, speed, rng, tol=0.003,
                                                 dwell=k.grasp_dwell)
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
        if k.place_modes < len(options):  # the orientations needing the least wrist turn
            options.sort(key=lambda o: abs(o[1][2] - cur[2]))
            options = options[:k.place_modes]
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
