"""Fabric fold: fold a cloth in half with two grippers (stand-in for the paper's eyepatch folding).

A square cloth (a MuJoCo flex: ``flexcomp`` grid of ``CLOTH_COUNT x CLOTH_COUNT`` point-mass
vertices with inextensible edges and self-collision) lies flat on the table at a random spot and
yaw. The cloth's own frame has rows ``i = 0 .. n-1`` along its fold direction (``+x`` of the
cloth, away from the agentview camera) and columns ``j = 0 .. n-1`` along ``+y`` (the camera's
left). ``robot0`` works on the left (``+y``), ``robot1`` on the right (``-y``).

The task follows the paper's sequence (Fig. 7): grasp the left end of the near edge (vertex
``(0, n-1)``) with ``robot0``; grasp its right end (``(0, 0)``) with ``robot1`` while ``robot0``
holds on; carry the near edge over onto the far edge, pull it taut and let go. Success (measured
on the cloth vertices ``P[i, j]``): the cloth is folded, i.e. the mean distance between mirrored
vertices ``P[i, j]`` and ``P[n-1-i, j]`` of the two halves is below ``FOLD_TOL``; it is flat,
i.e. every vertex is below ``FLAT_HEIGHT``; neither gripper holds it and it is at rest.

Gripping cloth: friction grasps of a thin flex between two rigid pads are unreliable (a pinch
holds a few millimetre-sized vertex spheres by contact alone; this was not attempted here), so a
grasp is a documented *contact-activated attachment*. Every
(gripper, vertex) pair has a ``connect`` equality constraint, inactive by default, that pulls
the vertex onto the gripper's fingertip point (centre of the pad tips, ``FINGER_HALF[2]`` below
the grasp point). Before each control step, a gripper whose fingers are closed (both finger
joints below ``GRIP_CLOSED_GAP``) and that holds nothing activates the constraint of the cloth
vertex nearest its fingertip point, if that vertex is within ``ATTACH_RADIUS``; a gripper whose
fingers open releases it. The switch is ``mjData.eq_active``, part of the physics state, so
``get_state`` / ``set_state`` replay grasps exactly. The grippers' pads do not collide with the
cloth (only the table does), so a held vertex never fights the fingers. Consequence to know:
a gripper that is already closed picks up a vertex it comes within ``ATTACH_RADIUS`` of.

Cost: the flex is kept small (5 x 5 vertices: self-collision of the folded layers dominates,
a 7 x 7 cloth costs ~19 ms per control step once folded) and the physics runs at
``PHYSICS_DT`` = 5 ms (10 steps per 50 ms control step, Newton solver). A control step takes
~1.5 ms CPU with the cloth flat, ~2 ms averaged over an expert episode, ~5.5 ms folded.

The expert grasps each corner at a random wrist yaw and point within 3 mm, folds along an arc of
one of two heights (low or high: two modes) at a random speed, and pulls the edge taut by a
random amount before releasing. Action (10,): ``(x, y, z, yaw, grip)`` of robot0 then robot1.
Observation ``"object"`` (24,), ``obs="low_dim"`` only: the positions (m, world frame) of the
cloth keypoints :data:`KEYPOINTS` (4 corners and 4 edge midpoints, going round from the
near-right corner). ``obs="image"`` has the cameras and both grippers' proprioception instead.
The scene's look is fixed (no colour or lighting randomisation, unlike ``pick_place_color``).
Phases (:meth:`FabricFold.phase`): ``initial``, ``left_grasp``, ``right_grasp``, ``fold``;
failure modes (``phase_signals`` / ``failure_mode``): no grasp, no handover (the two corners
never held at once), timed out (still holding), misaligned, dropped.

Calibration (issue 14; Diffusion Policy DDIM-16 only, on the frozen keypoint encoder's
features, which locate the cloth to 1-3 mm; 100 calibration-seed episodes): 2/100 at 5,000
steps; 20/100 [13, 29] at 10,000 (55 timed out still holding the cloth, 24 never held both
corners); with a 30 s limit the same 20/100 (57 timed out): the policy gets stuck, it is not
slow. A 25 mm attachment radius: 27/100 [19, 36] (no handover 22 -> 8, 64 timed out still
holding), still under the 40-90% target.
Rolled out step by step (20 calibration episodes of that policy), 10 of the 12 failures had
folded the cloth to within ``FOLD_TOL`` while still holding it (fold error 7-11 mm) and then
never let go: the grip command dipped to 0.36-0.62 for a step or two, too briefly for the
continuous finger servo to open past ``GRIP_CLOSED_GAP``, and the cloth slid back. The
gripper knobs of the other tasks (``scene.GripperKnobs``) apply here too; with robosuite's
binary grip (a command under 0.5 opens the fingers at once) and the 25 mm radius: 56/100
[46, 65], in the target (timed out still holding 64 -> 38, no handover 3, dropped 2). The
``full`` profile uses that setting; the expert stays at 300/300. Through the end-to-end CNN on
all three cameras (the ``full`` profile's Table 1 design, batch 64): 43/100 [34, 53] at
10,000 steps (50 timed out), **78/100 [69, 85]** at 20,000, in the target (the profile's
budget).
"""

from __future__ import annotations

import colorsys
import dataclasses
import math

import mujoco
import numpy as np

from paper_repro.robot.envs import base, diagnostics, primitives, scene

CLOTH_COUNT = 5  # vertices per side (25 vertices, 75 dofs)
CLOTH_SIZE = 0.18  # m, side length of the square cloth
CLOTH_RADIUS = 0.003  # m, collision radius (half thickness) of the flex
CLOTH_MASS = 0.03  # kg, total
CLOTH_POS_RANGE = 0.03  # m, cloth centre x and y uniform in [-range, range]
CLOTH_YAW_RANGE = 0.25  # rad, cloth yaw uniform in [-range, range]
ATTACH_RADIUS = 0.015  # m, fingertip-to-vertex distance within which a closing grip attaches
GRIP_CLOSED_GAP = 0.008  # m, finger joint opening below which a gripper counts as closed
FOLD_TOL = 0.02  # m, mean distance between mirrored vertices of the folded halves
FLAT_HEIGHT = 0.02  # m, every vertex below this counts as lying flat
REST_SPEED = 0.05  # m/s, max vertex speed at rest
FOLD_HEIGHTS = (0.08, 0.13)  # m, the expert's two arc heights over the fold line (modes)
PHYSICS_DT = 0.005  # s, 200 Hz physics (10 steps per control step; the rigid tasks use 2 ms)
SOLVER_ITERATIONS = 30  # constraint solver iterations (Newton converges in a few)
TIME_LIMIT = 16.0  # s (320 control steps)

PHASES = ("initial", "left_grasp", "right_grasp", "fold")
_M = CLOTH_COUNT // 2
KEYPOINTS = ((0, 0), (0, _M), (0, CLOTH_COUNT - 1), (_M, CLOTH_COUNT - 1),
             (CLOTH_COUNT - 1, CLOTH_COUNT - 1), (CLOTH_COUNT - 1, _M),
             (CLOTH_COUNT - 1, 0), (_M, 0))  # (row i, column j) of each keypoint


@dataclasses.dataclass(frozen=True)
class FabricFoldKnobs(scene.GripperKnobs):
    cloth_pos_range: float = CLOTH_POS_RANGE
    cloth_yaw_range: float = CLOTH_YAW_RANGE
    attach_radius: float = ATTACH_RADIUS
    fold_tol: float = FOLD_TOL
    flat_height: float = FLAT_HEIGHT
    time_limit: float = TIME_LIMIT


@base.register("fabric_fold")
class FabricFold(base.ManipulationEnv):
    """Two floating grippers fold a flex cloth in half; action (10,)."""

    Knobs = FabricFoldKnobs
    PHASES = PHASES
    SCENE = {"agentview_pos": (-0.36, 0.0, 0.55), "agentview_target": (0.03, 0.0, 0.0),
             "agentview_fovy": 50.0, "table_half": (1.0, 1.0)}  # no horizon in agentview

    def _bind(self):
        m = self.model
        n = CLOTH_COUNT
        bodies = np.array([m.body(f"cloth_{k}").id for k in range(n * n)])
        # (n, n) grid of vertex indices from the compiled rest positions (row i along x)
        rest = m.body_pos[bodies]
        spacing = CLOTH_SIZE / (n - 1)
        ij = np.rint((rest[:, :2] - rest[:, :2].min(0)) / spacing).astype(int)
        self.grid = np.empty((n, n), int)
        self.grid[ij[:, 0], ij[:, 1]] = np.arange(n * n)
        self._rest = rest
        self._qadr = m.body_jntadr[bodies]  # 3 world-axis slides per vertex: x, y, z
        self._dofadr = m.body_dofadr[bodies]
        self._tips = [m.site(f"{g.spec.name}_tip").id for g in self.grippers]
        # connect constraints: gripper anchor = fingertip point, vertex anchor = the vertex
        self._eq = np.array([[m.equality(f"{g.spec.name}_hold_{k}").id for k in range(n * n)]
                             for g in self.grippers])
        m.eq_data[self._eq.ravel(), 3:6] = 0.0

    def _build(self, root):
        root.option.timestep = PHYSICS_DT
        root.option.iterations = SOLVER_ITERATIONS
        root.find("geom", "table").conaffinity = 3  # bit 2: the cloth collides with the table
        n = CLOTH_COUNT
        s = CLOTH_SIZE / (n - 1)
        cloth = root.worldbody.add(
            "flexcomp", name="cloth", type="grid", dim=2, count=(n, n, 1), spacing=(s, s, s),
            pos=(0.0, 0.0, CLOTH_RADIUS), radius=CLOTH_RADIUS, mass=CLOTH_MASS,
            rgba=(0.15, 0.3, 0.7, 1))
        cloth.contact.contype = 2  # collides with the table and itself, not with the grippers
        cloth.contact.conaffinity = 2
        cloth.contact.selfcollide = "auto"
        cloth.contact.solref = (0.01, 1)
        cloth.edge.equality = "true"
        cloth.edge.damping = 0.01
        tip = (0.0, 0.0, -scene.FINGER_HALF[2])
        specs = [
            scene.GripperSpec("robot0", home=(-0.2, 0.16, 0.2), low=(-0.3, -0.06, 0.015),
                              high=(0.25, 0.35, 0.3), home_yaw=math.pi / 2,
                              **self.knobs.gripper_args()),
            scene.GripperSpec("robot1", home=(-0.2, -0.16, 0.2), low=(-0.3, -0.35, 0.015),
                              high=(0.25, 0.06, 0.3), home_yaw=math.pi / 2,
                              **self.knobs.gripper_args()),
        ]
        for spec, rgba in zip(specs, ((0.2, 0.25, 0.3, 1), (0.3, 0.22, 0.2, 1)), strict=True):
            scene.add_gripper(root, spec, rgba=rgba)
            root.find("body", spec.name).add("site", name=f"{spec.name}_tip", pos=tip,
                                             size=(0.003,), group=4)
            for k in range(n * n):
                root.equality.add("connect", name=f"{spec.name}_hold_{k}", body1=spec.name,
                                  body2=f"cloth_{k}", anchor=tip, active="false")
        return specs

    def _init_episode(self, rng):
        k = self.knobs
        c = rng.uniform(-k.cloth_pos_range, k.cloth_pos_range, 2)
        yaw = rng.uniform(-k.cloth_yaw_range, k.cloth_yaw_range)
        rot = np.array([[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]])
        xy = self._rest[:, :2] @ rot.T + c  # the rest grid is centred on the origin
        for v in range(len(self._rest)):
            self.data.qpos[self._qadr[v]: self._qadr[v] + 2] = xy[v] - self._rest[v, :2]
            self.data.qpos[self._qadr[v] + 2] = 0.0
            self.data.qvel[self._dofadr[v]: self._dofadr[v] + 3] = 0.0

    # -- encoder pretraining --------------------------------------------------------------
    def pretraining_appearance(self, rng, hue_exclude: tuple[float, float] | None = None):
        """Redraw the look only (model fields) for encoder pretraining: the cloth colour
        uniform in HSV (hue over the whole wheel; hues inside ``hue_exclude`` with saturation
        > 0.2 redrawn), a random table colour, key light and ambient light. Changes the
        model's look, so use an env dedicated to it (episodes keep one look). Returns the
        cloth's RGB (3,)."""
        m = self.model
        while True:
            h, sat, val = rng.uniform(), rng.uniform(), rng.uniform(0.05, 1.0)
            if hue_exclude is None or sat <= 0.2 or not hue_exclude[0] <= h <= hue_exclude[1]:
                break
        rgb = np.array(colorsys.hsv_to_rgb(h, sat, val))
        m.flex_rgba[0, :3] = rgb
        m.geom_rgba[m.geom("table").id, :3] = colorsys.hsv_to_rgb(
            rng.uniform(), rng.uniform(0, 0.4), rng.uniform(0.3, 0.8))
        light = m.light("top").id
        m.light_diffuse[light] = rng.uniform(0.25, 0.75)
        m.light_pos[light] = (*rng.uniform(-0.6, 0.6, 2), rng.uniform(1.0, 1.8))
        m.light_dir[light] = -m.light_pos[light] / np.linalg.norm(m.light_pos[light])
        m.vis.headlight.ambient[:] = rng.uniform(0.2, 0.45)
        return rgb

    def pretraining_scene(self, rng, hue_exclude: tuple[float, float] | None = None) -> dict:
        """A random scene for encoder pretraining (``paper_repro.robot.pretrain``), not an episode.

        Appearance: ``pretraining_appearance``. Cloth: centre within
        ``2 * CLOTH_POS_RANGE``, yaw within ``2 * CLOTH_YAW_RANGE``; its near half rotated
        about the centre line by an angle uniform in [0, pi] (flat to folded) in 70% of the
        scenes, one near corner lifted by up to 12 cm in 30% of the rest. Each gripper
        pinches a near corner (closed) or floats anywhere in its workspace, half the time
        each. Physics is not stepped. Returns ``{"cloth_xy": (2,), "keypoints": (8, 3),
        "object_rgb": (3,)}`` (diagnosis only).
        """
        m, d, n = self.model, self.data, CLOTH_COUNT
        mujoco.mj_resetData(m, d)
        rgb = self.pretraining_appearance(rng, hue_exclude)
        verts = self._pretraining_cloth(rng)
        for v in range(n * n):
            d.qpos[self._qadr[v]: self._qadr[v] + 3] = verts[v] - self._rest[v]
        tips = verts[self.grid[0, [n - 1, 0]]]  # near-edge corners, robot0's then robot1's
        for g, tip in zip(self.grippers, tips, strict=True):
            if rng.uniform() < 0.5:
                eef, grip = tip + [0.0, 0.0, scene.FINGER_HALF[2]], 0.002
            else:
                eef, grip = rng.uniform(g.low[:3], g.high[:3]), rng.uniform(0, scene.FINGER_OPEN)
            eef = np.clip(eef, g.low[:3], g.high[:3])
            d.qpos[g.qpos] = [*(eef - g.home), math.pi / 2 + rng.uniform(-0.5, 0.5), grip, grip]
        mujoco.mj_forward(m, d)
        p = self.vertices()
        return {"cloth_xy": p.reshape(-1, 3)[:, :2].mean(0),
                "keypoints": np.stack([p[i, j] for i, j in KEYPOINTS]), "object_rgb": rgb}

    def _pretraining_cloth(self, rng) -> np.ndarray:
        """World positions (n * n, 3) of a random flat, folding or corner-lifted cloth."""
        rest = self._rest[:, :2]  # centred grid, u = x along the fold direction, v = y
        u, v = rest[:, 0], rest[:, 1]
        z = np.full(len(u), CLOTH_RADIUS)
        u2 = u.copy()
        if rng.uniform() < 0.7:  # near half (u < 0) rotated about u = 0 by theta
            theta = rng.uniform(0.0, math.pi)
            near = u < 0
            u2[near] = u[near] * math.cos(theta)
            z[near] += -u[near] * math.sin(theta) + 2 * CLOTH_RADIUS * theta / math.pi
        elif rng.uniform() < 0.3:  # one near corner lifted
            corner = rest[self.grid[0, rng.choice([0, CLOTH_COUNT - 1])]]
            z += rng.uniform(0.0, 0.12) * np.clip(1 - np.linalg.norm(rest - corner, axis=1)
                                                  / 0.12, 0, None)
        yaw = rng.uniform(-2 * CLOTH_YAW_RANGE, 2 * CLOTH_YAW_RANGE)
        c, s_ = math.cos(yaw), math.sin(yaw)
        centre = rng.uniform(-2 * CLOTH_POS_RANGE, 2 * CLOTH_POS_RANGE, 2)
        xy = np.stack([c * u2 - s_ * v, s_ * u2 + c * v], axis=1) + centre
        return np.column_stack([xy, z])

    # -- cloth state --------------------------------------------------------------------
    def vertices(self) -> np.ndarray:
        """Cloth vertex positions ``P[i, j]`` (n, n, 3), m, world frame."""
        return self.data.flexvert_xpos[self.grid].copy()

    def vertex_speeds(self) -> np.ndarray:
        """Speed (m/s) of every vertex, (n * n,)."""
        idx = self._dofadr[:, None] + np.arange(3)
        return np.linalg.norm(self.data.qvel[idx], axis=1)

    def held_vertex(self, gripper: int) -> int | None:
        """Index (into the flat vertex list) of the vertex ``gripper`` holds, or None."""
        on = np.flatnonzero(self.data.eq_active[self._eq[gripper]])
        return int(on[0]) if len(on) else None

    def fold_error(self) -> float:
        """Mean distance (m) between mirrored vertices ``P[i, j]``, ``P[n-1-i, j]``."""
        p = self.vertices()
        n = CLOTH_COUNT
        half = n // 2
        return float(np.linalg.norm(p[:half] - p[n - 1: n - 1 - half: -1], axis=-1).mean())

    def is_success(self) -> bool:
        k = self.knobs
        if any(self.held_vertex(i) is not None for i in range(2)):
            return False
        if self.data.flexvert_xpos[:, 2].max() > k.flat_height:
            return False
        return self.fold_error() < k.fold_tol and self.vertex_speeds().max() < REST_SPEED

    def phase(self) -> str:
        """The task phase shown by the current state, one of :data:`PHASES`."""
        if self.is_success():
            return "fold"
        held = [self.held_vertex(i) is not None for i in range(2)]
        if held[0] and held[1]:
            return "right_grasp"
        return "left_grasp" if held[0] else "initial"

    def phase_signals(self) -> dict[str, float]:
        """``held0`` / ``held1`` (each gripper holds a vertex), ``fold_error`` (m, the success
        test's), ``top`` (highest vertex, m)."""
        return {"held0": float(self.held_vertex(0) is not None),
                "held1": float(self.held_vertex(1) is not None),
                "fold_error": float(self.fold_error()),
                "top": float(self.data.flexvert_xpos[:, 2].max())}

    def failure_mode(self, trace, success: bool) -> str:
        """Success; no grasp (robot0 never held its corner); no handover (the two grippers
        never held both corners at once: the fold needs both); timed out (a gripper still
        holds the cloth at the end); released folded to within twice ``fold_tol`` but not
        within it, or not flat: misaligned position; released earlier: dropped in transit."""
        if success:
            return "success"
        if not diagnostics.ever(trace, "held0"):
            return "no_grasp"
        both = (np.asarray(trace["held0"]) > 0) & (np.asarray(trace["held1"]) > 0)
        if not both.any():
            return "no_handover"
        if diagnostics.last(trace, "held0") or diagnostics.last(trace, "held1"):
            return "timed_out"
        if diagnostics.last(trace, "fold_error") < 2 * self.knobs.fold_tol:
            return "misaligned_position"
        return "dropped_in_transit"

    def _object_obs(self):
        p = self.vertices()
        return np.concatenate([p[i, j] for i, j in KEYPOINTS])

    def _observe(self):
        obs = super()._observe()
        if self.obs_mode == "image":  # the policy sees the cloth only through the cameras
            del obs["object"]
        return obs

    # -- grasp attachment -----------------------------------------------------------------
    def step(self, action):
        if not self._needs_reset:
            self._update_grasps()
        return super().step(action)

    def _update_grasps(self) -> None:
        """Attach / release cloth vertices from the grippers' finger state (see module doc)."""
        d = self.data
        verts = d.flexvert_xpos
        for i, g in enumerate(self.grippers):
            closed = bool(np.all(d.qpos[g.qpos[4:]] < GRIP_CLOSED_GAP))
            held = self.held_vertex(i)
            if not closed and held is not None:
                d.eq_active[self._eq[i, held]] = 0
            elif closed and held is None:
                dist = np.linalg.norm(verts - d.site_xpos[self._tips[i]], axis=1)
                v = int(np.argmin(dist))
                if dist[v] < self.knobs.attach_radius:
                    d.eq_active[self._eq[i, v]] = 1

    # -- expert ---------------------------------------------------------------------------
    def _cloth_frame(self) -> tuple[np.ndarray, float]:
        """Unit fold direction (2,) (cloth +x, from row 0 to row n-1) and the cloth yaw."""
        p = self.vertices()
        u = (p[-1, :, :2] - p[0, :, :2]).mean(0)
        u /= np.linalg.norm(u)
        return u, math.atan2(u[1], u[0])

    def make_expert(self, rng):
        g0, g1 = self.grippers
        n = CLOTH_COUNT
        speed = rng.uniform(0.15, 0.3)
        z_grasp = CLOTH_RADIUS + scene.FINGER_HALF[2]  # fingertip point on the vertex
        u, yaw_c = self._cloth_frame()

        def grasp(gripper: int, start, j: int, lift: float):
            """Descend on near-edge vertex (0, j), close, lift by ``lift``."""
            p = self.vertices()[0, j]
            yaw = yaw_c + math.pi / 2 + rng.uniform(-0.25, 0.25)
            at = np.array([*(p[:2] + rng.uniform(-0.003, 0.003, 2)),
                           z_grasp + rng.uniform(0.0, 0.003), yaw])
            pre = at + [0.0, 0.0, rng.uniform(0.06, 0.1), 0.0]
            yield from primitives.approach_and_close(self, gripper, start, pre, at, speed, rng,
                                                     close_time=(0.25, 0.4), settle=0.15)
            up = at + [0.0, 0.0, lift, 0.0]
            yield from primitives.move(at, up, 1.0, 0.5)

        s0, s1 = g0.pose(self.data), g1.pose(self.data)
        lift0, lift1 = rng.uniform(0.03, 0.06, 2)
        yield from primitives.parallel(grasp(0, s0, n - 1, lift0), primitives.hold(s1, 0.0, 0.5))
        # robot1 takes the right corner while robot0 holds the left one up
        yield from primitives.parallel(primitives.hold(self._last_target(0), 1.0, 0.0),
                                       grasp(1, s1, 0, lift1))
        yield from self._fold(rng, speed, u)

    def _last_target(self, gripper: int) -> np.ndarray:
        """The pose (4,) the gripper's servos currently aim at (its last commanded pose)."""
        g = self.grippers[gripper]
        q = self.data.ctrl[g.act[:4]]
        return np.array([*(q[:3] + g.home), q[3]])

    def _fold(self, rng, speed, u):
        """Carry both held corners over the fold line onto the far edge, pull taut, release."""
        n = CLOTH_COUNT
        p = self.vertices()
        h = FOLD_HEIGHTS[rng.integers(2)] + rng.uniform(-0.01, 0.01)
        taut = rng.uniform(0.004, 0.012)  # m, pull past the far edge to flatten the top layer
        z_place = 3 * CLOTH_RADIUS + scene.FINGER_HALF[2] + rng.uniform(0.0, 0.003)
        plans = []
        for i, j in ((0, n - 1), (1, 0)):
            start = self._last_target(i)
            goal_xy = p[n - 1, j, :2] + taut * u
            mid = np.array([*(start[:2] + 0.55 * (goal_xy - start[:2])), h, start[3]])
            above = np.array([*(goal_xy - 0.02 * u), z_place + 0.03, start[3]])
            place = np.array([*goal_xy, z_place, start[3]])
            plans.append((start, mid, above, place))
        t1 = max(primitives.travel_time(s, m, speed) for s, m, _, _ in plans)
        t2 = max(primitives.travel_time(m, a, speed) for _, m, a, _ in plans)
        t3 = 0.5
        release = rng.uniform(0.25, 0.4)

        def carry(start, mid, above, place):
            yield from primitives.move(start, mid, 1.0, t1)
            yield from primitives.move(mid, above, 1.0, t2)
            yield from primitives.move(above, place, 1.0, t3)
            yield from primitives.hold(place, 1.0, 0.2)
            yield from primitives.grip_to(place, 1.0, 0.0, release)
            retreat = place + [0.0, 0.0, 0.1, 0.0]
            yield from primitives.move(place, retreat, 0.0, 0.6)
            yield from primitives.hold(retreat, 0.0, 3.0)

        yield from primitives.parallel(*(carry(*plan) for plan in plans))
