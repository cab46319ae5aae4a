"""Pick-and-place of a coloured block seen through a wide-angle camera (real-robot stand-in).

Stand-in for the paper's coloured-object pick-and-place on a UMI-style arm (Table 1, Fig. 6):
trained on black and orange objects, tested on an unseen pink one. A block with a square
cross-section and a round plate lie at random spots on the table, at least ``MIN_SEPARATION``
apart. Success: the block rests upright on the plate, its centre within ``PLACE_TOL`` of the
plate centre, nearly still, released (no pad touches it) and the gripper withdrawn (grasp point
``CLEARANCE`` above the block top; knob ``clearance``, ``None`` drops this test). The block is
held by contact and friction only.

Colour: ``color`` is one of :data:`COLORS` (``black``, ``orange``: training; ``pink``:
out-of-distribution) or ``"train"`` (default), which draws black or orange per episode. The
colour draw is made in every mode, so episode seed ``s`` has the same physical scene (block,
plate, gripper start) and lighting for every ``color``: the pink test runs on the very initial
states the in-distribution test runs on. Per episode (seeded) the scene's appearance also
varies: the key light's intensity and position, the ambient light, and the table's texture
(plain, checker or speckle) and tint (desaturated, so no table looks like an object colour).
These live in the model, not in the physics state, so :meth:`PickPlaceColor.episode_info`
records them (the demo writer stores it per demo); they are a pure function of the seed and
``color``.

Observations: ``obs="image"`` is the stand-in's policy input: ``robot0_eye_in_hand_image``,
the wrist camera widened to ``FISHEYE_FOVY`` (the fisheye stand-in: UMI's camera rides on the
gripper), ``agentview_image`` (a fixed third-person view), both 84x84 RGB, and proprioception
(``robot0_eef_pos``, ``robot0_eef_quat``, ``robot0_gripper_qpos``). It has no object or plate
pose, so a policy must find the block by looking. ``obs="low_dim"`` is a privileged state
variant for debugging and state-based baselines: ``"object"`` (12,) = block position (3),
quaternion (x, y, z, w) (4), eef minus block position (3), plate centre (x, y) (2).

The expert closes across either of the block's two face axes (wrist yaws 90 deg apart: two
modes) at a random speed and carry height. Phases (:meth:`PickPlaceColor.phase`): ``initial``,
``grasp``, ``transport``, ``place``; failure modes (``phase_signals`` / ``failure_mode``) as
the simulated tasks'.

Calibration (issue 14; Diffusion Policy DDIM-16 only, 100 calibration-seed episodes,
``results/calibration.csv``; image rows on the frozen keypoint encoder's features): 3/100 at
the defaults and 5,000 steps, 4/100 at 10,000 steps (60 never grasped the block), 5/100 with
the simulated tasks' gripper recipe (``binary_grip``, ``grip_steps=8``, ``grasp_dwell=0.4``,
30 s), 2/100 [1, 7] with the recipe and a (0.07, 0.12) m workspace 12 cm apart (the ``full``
profile's knobs: 62 never grasped the block, 22 timed out, 10 misplaced on the plate). On the
privileged low-dim state (diagnosis, ``results/calibration_privileged.csv``: 300 demos,
10,000 steps) the same policy reaches 30/100 at the defaults, 32 with the recipe, 34 with a
4 cm cube as well (``block_half_height=0.02``; its failures had mostly ended with the tall
block on its side), 42 with 600 demos, and **61/100 [51, 70]** with the recipe and the
narrower workspace. The task is in range; the encoder is what fails: its linear probe
(``results/encoder_probe.csv``) puts the block at 2.6 / 3.1 cm in that workspace (the plate
1.6 / 2.1 cm) on a 4 cm block, and neither a Gaussian-heatmap nor an MLP decoder nor a
foreground-weighted loss localised it better in 600-step pretraining tests.
Through the end-to-end CNN on both cameras (the ``full`` profile's Table 1 design, batch 64):
23/100 [16, 32] at 10,000 steps, 32/100 [24, 42] at 20,000 (25 never grasped the block, 20
timed out holding it, 20 left it on the plate but not placed); with a (0.05, 0.09) m workspace
and a 4 cm cube as well, 35/100 [26, 45] (3 never grasped, 40 timed out holding the block, 17
left it on the plate but not placed, 5 dropped). Those failures had mostly placed and released
the block, then hovered over it or grasped it again instead of withdrawing: the same policy
evaluated without the withdrawal test (``clearance=None``, diagnosis) reached 74/100. Trained
and evaluated with ``clearance=None`` as well (the ``full`` profile's knobs, its own demos):
**74/100 [65, 82]**, in the target (6 never grasped, 14 timed out holding, 5 dropped, 1 left on
the plate not placed).
"""

from __future__ import annotations

import colorsys
import dataclasses
import math

import mujoco
import numpy as np

from paper_repro.robot.envs import base, diagnostics, geometry, primitives, scene

COLORS = {  # RGB in [0, 1]; pink differs from orange by ~0.8 in blue, from black by > 1
    "black": (0.06, 0.06, 0.06),
    "orange": (1.0, 0.45, 0.0),
    "pink": (1.0, 0.4, 0.8),
}
TRAIN_COLORS = ("black", "orange")
COLOR = "train"  # "train" (black or orange per episode) or a key of COLORS
BLOCK_HALF = (0.02, 0.02, 0.03)  # m, half extents of the block (square cross-section)
# (``block_half_height`` sets the third: 0.02 makes it a 4 cm cube)
PLATE_RADIUS = 0.06  # m, outer radius (a white disc in a dark rim, visible on any table)
PLATE_RIM = 0.008  # m, width of the dark rim
PLATE_HALF_HEIGHT = 0.004  # m, half height of the white disc (the rim is lower)
XY_RANGE = (0.1, 0.16)  # m, block and plate centres uniform in [-x, x] x [-y, y]
MIN_SEPARATION = 0.15  # m, between the block and plate centres
PLACE_TOL = 0.03  # m, block centre to plate centre (xy) for success
LIFT_CLEARANCE = 0.03  # m, a held block this far above its resting height is in transport
REST_SPEED = 0.05  # m/s
CLEARANCE = 0.04  # m, the grasp point must be this far above the block top after placing
# (``clearance=None``: no withdrawal test; released suffices, as in ``can``'s bin test)
FISHEYE_FOVY = 100.0  # deg, vertical field of view of the wrist camera
WRIST_POS = (-0.04, 0.0, 0.015)  # m, wrist camera position in the gripper frame (behind the pads)
WRIST_TARGET = (0.08, 0.0, -0.1)  # m, its look-at point in the gripper frame
LIGHT_DIFFUSE = (0.25, 0.75)  # key light intensity range (grey)
LIGHT_OFFSET = 0.6  # m, key light x, y uniform in [-offset, offset] (z in [1.0, 1.8])
AMBIENT = (0.2, 0.45)  # headlight ambient intensity range
TABLE_TEXTURES = ("plain", "checker", "speckle")
TABLE_SATURATION = 0.3  # max HSV saturation of the table tint
TABLE_VALUE = (0.35, 0.75)  # HSV value range of the table tint
PRETRAIN_XY = (0.2, 0.25)  # m, block and plate range of the encoder-pretraining scenes
TIME_LIMIT = 15.0  # s (300 control steps; the expert needs 5.7 s on average, 10.3 s at most)
GRASP_DWELL = 0.0  # s, the expert holds still and open at the grasp pose before closing

PHASES = ("initial", "grasp", "transport", "place")


@dataclasses.dataclass(frozen=True)
class PickPlaceColorKnobs(scene.GripperKnobs):
    color: str = COLOR
    xy_range: tuple[float, float] = XY_RANGE
    min_separation: float = MIN_SEPARATION
    place_tol: float = PLACE_TOL
    time_limit: float = TIME_LIMIT
    grasp_dwell: float = GRASP_DWELL
    block_half_height: float = BLOCK_HALF[2]
    clearance: float | None = CLEARANCE

    def __post_init__(self):
        if self.clearance is not None and not self.clearance >= 0:
            raise ValueError(f"clearance must be >= 0 m or None, got {self.clearance}")
        if not 0.01 <= self.block_half_height <= 0.06:
            raise ValueError(f"block_half_height must be in [0.01, 0.06] m, got "
                             f"{self.block_half_height}")
        if not self.grasp_dwell >= 0:
            raise ValueError(f"grasp_dwell must be >= 0 s, got {self.grasp_dwell}")
        valid = ("train", *COLORS)
        if self.color not in valid:
            raise ValueError(f"color must be one of {valid}, got {self.color!r}")


@base.register("pick_place_color")
class PickPlaceColor(base.ManipulationEnv):
    """Coloured block onto a plate with one floating gripper; action (5,)."""

    Knobs = PickPlaceColorKnobs
    PHASES = PHASES
    SCENE = {"agentview_pos": (-0.3, -0.3, 0.5), "agentview_target": (0.02, 0.02, 0.0),
             "agentview_fovy": 50.0, "table_half": (1.0, 1.0)}  # no horizon in agentview

    def _build(self, root):
        (hx, hy, _), hz = BLOCK_HALF, self.knobs.block_half_height
        scene.add_free_body(root, "block", [dict(
            type="box", size=(hx, hy, hz), density=500, rgba=(*COLORS["black"], 1),
            condim=4, friction=(1.0, 0.01, 0.0005))])
        plate = root.worldbody.add("body", name="plate", mocap=True, pos=(0, 0, 0))
        h = PLATE_HALF_HEIGHT
        plate.add("geom", name="plate_rim", type="cylinder", pos=(0, 0, 0.75 * h),
                  size=(PLATE_RADIUS, 0.75 * h), rgba=(0.15, 0.15, 0.18, 1))
        plate.add("geom", name="plate", type="cylinder", pos=(0, 0, h),
                  size=(PLATE_RADIUS - PLATE_RIM, h), rgba=(0.92, 0.92, 0.92, 1))
        root.asset.add("texture", name="tex_checker", type="2d", builtin="checker",
                       rgb1=(1, 1, 1), rgb2=(0.7, 0.7, 0.7), width=64, height=64)
        root.asset.add("texture", name="tex_speckle", type="2d", builtin="flat", mark="random",
                       random=0.25, rgb1=(1, 1, 1), markrgb=(0.55, 0.55, 0.55), width=128,
                       height=128)
        root.asset.add("material", name="table_plain")
        for t in ("checker", "speckle"):
            root.asset.add("material", name=f"table_{t}", texture=f"tex_{t}",
                           texrepeat=(8, 8), texuniform=True)
        table = root.find("geom", "table")
        table.material = "table_plain"
        table.rgba = None  # the material's colour applies (set per episode)
        spec = scene.GripperSpec("robot0", home=(-0.24, 0.0, 0.18), low=(-0.3, -0.25, 0.015),
                                 high=(0.25, 0.25, 0.35), **self.knobs.gripper_args())
        scene.add_gripper(root, spec)
        wrist = root.find("camera", "robot0_eye_in_hand")  # below the palm, tilted forward
        wrist.pos = WRIST_POS
        wrist.xyaxes = scene.look_at(WRIST_POS, WRIST_TARGET)
        wrist.fovy = FISHEYE_FOVY
        return [spec]

    def _bind(self):
        m = self.model
        self._block_geom = m.geom("block_0").id
        self._table_geom = m.geom("table").id
        self._light = m.light("top").id
        self._plate = m.body("plate").mocapid[0]
        self._materials = {t: m.material(f"table_{t}").id for t in TABLE_TEXTURES}
        self._info: dict = {}

    # -- episode ------------------------------------------------------------------------
    def _init_episode(self, rng):
        k = self.knobs
        self._randomize_appearance(rng)
        rx, ry = k.xy_range
        while True:  # rejection sampling: block and plate apart
            block, plate = rng.uniform((-rx, -ry), (rx, ry), (2, 2))
            if np.linalg.norm(block - plate) >= k.min_separation:
                break
        geometry.set_free_pose(self.model, self.data, "block", (*block, k.block_half_height),
                               rng.uniform(-math.pi / 4, math.pi / 4))
        self.data.mocap_pos[self._plate] = (*plate, 0.0)

    def _randomize_appearance(self, rng) -> None:
        """Object colour, lighting and table look for this episode (model fields)."""
        m = self.model
        k = self.knobs
        drawn = TRAIN_COLORS[rng.integers(len(TRAIN_COLORS))]  # drawn in every mode
        color = drawn if k.color == "train" else k.color
        m.geom_rgba[self._block_geom, :3] = COLORS[color]
        self._info = {"color": color, "object_rgb": list(COLORS[color])}
        self._info |= self._randomize_light_and_table(rng)

    def _randomize_light_and_table(self, rng) -> dict:
        """Key light, ambient light and table look (model fields); returns their record."""
        m = self.model
        diffuse = rng.uniform(*LIGHT_DIFFUSE)
        pos = np.array([*rng.uniform(-LIGHT_OFFSET, LIGHT_OFFSET, 2), rng.uniform(1.0, 1.8)])
        m.light_diffuse[self._light] = diffuse
        m.light_pos[self._light] = pos
        m.light_dir[self._light] = -pos / np.linalg.norm(pos)  # aimed at the table centre
        ambient = rng.uniform(*AMBIENT)
        m.vis.headlight.ambient[:] = ambient
        texture = TABLE_TEXTURES[rng.integers(len(TABLE_TEXTURES))]
        tint = colorsys.hsv_to_rgb(rng.uniform(), rng.uniform(0, TABLE_SATURATION),
                                   rng.uniform(*TABLE_VALUE))
        mat = self._materials[texture]
        m.geom_matid[self._table_geom] = mat
        m.mat_rgba[mat] = (*tint, 1.0)
        return {"light_diffuse": round(float(diffuse), 6),
                "light_pos": [round(float(x), 6) for x in pos],
                "ambient": round(float(ambient), 6), "table_texture": texture,
                "table_rgb": [round(float(x), 6) for x in tint]}

    def pretraining_appearance(self, rng, hue_exclude: tuple[float, float] | None = None):
        """Redraw the look only (model fields) for encoder pretraining: the block's colour
        uniform in HSV (hue over the whole colour wheel, saturation in [0, 1], value in
        [0.05, 1]; hues inside ``hue_exclude = (lo, hi)`` with saturation > 0.2 are redrawn)
        and the episodes' lighting and table draws. Returns the block's RGB (3,)."""
        while True:
            h, sat, val = rng.uniform(), rng.uniform(), rng.uniform(0.05, 1.0)
            if hue_exclude is None or sat <= 0.2 or not hue_exclude[0] <= h <= hue_exclude[1]:
                break
        rgb = np.array(colorsys.hsv_to_rgb(h, sat, val))
        self.model.geom_rgba[self._block_geom, :3] = rgb
        self._randomize_light_and_table(rng)
        return rgb

    def pretraining_scene(self, rng, hue_exclude: tuple[float, float] | None = None) -> dict:
        """A random scene for encoder pretraining (``paper_repro.robot.pretrain``), not an episode.

        Appearance (``pretraining_appearance``) broader than any episode's. Poses: block
        (any yaw) and plate anywhere in ``PRETRAIN_XY``; the gripper anywhere in its
        workspace (half the scenes), hovering near the block (30%) or holding it (20%, the
        block between the closed pads), at any yaw and finger opening. Physics is not
        stepped. Returns ``{"block_xyz": (3,), "plate_xy": (2,), "object_rgb": (3,)}``
        (diagnosis only).
        """
        m, d, g = self.model, self.data, self.grippers[0]
        mujoco.mj_resetData(m, d)
        rgb = self.pretraining_appearance(rng, hue_exclude)
        px, py = PRETRAIN_XY
        hz = self.knobs.block_half_height
        block = np.array([*rng.uniform((-px, -py), (px, py)), hz])
        yaw = rng.uniform(-math.pi, math.pi)
        self.data.mocap_pos[self._plate] = (*rng.uniform((-px, -py), (px, py)), 0.0)
        mode = rng.choice(3, p=(0.5, 0.3, 0.2))
        if mode == 0:
            eef = rng.uniform(g.low[:3], g.high[:3])
        else:
            eef = block + [*rng.uniform(-0.05, 0.05, 2), rng.uniform(0.03, 0.15)]
        grip, wrist = rng.uniform(0.0, scene.FINGER_OPEN), rng.uniform(-math.pi, math.pi)
        if mode == 2:  # held: block centre at the grasp point, pads closed on its faces
            eef[2] = rng.uniform(hz, 0.2)
        eef = np.clip(eef, g.low[:3], g.high[:3])
        if mode == 2:
            block, yaw, grip = eef, wrist, BLOCK_HALF[1]
        d.qpos[g.qpos] = [*(eef - g.home), wrist, grip, grip]
        geometry.set_free_pose(m, d, "block", block, yaw)
        mujoco.mj_forward(m, d)
        return {"block_xyz": self.block_pose()[:3], "plate_xy": self.plate_xy(),
                "object_rgb": rgb}

    def episode_info(self) -> dict:
        """The current episode's appearance (JSON-able): colour name and RGB, key light
        intensity and position (m), ambient intensity, table texture and RGB tint."""
        return dict(self._info)

    # -- state ----------------------------------------------------------------------------
    def block_pose(self) -> np.ndarray:
        return geometry.free_pose(self.model, self.data, "block")

    def plate_xy(self) -> np.ndarray:
        return self.data.mocap_pos[self._plate, :2].copy()

    def _object_obs(self):
        p = self.block_pose()
        obs = geometry.pose_obs(p[:3], p[3:], self.grippers[0].eef_pos(self.data))
        return np.concatenate([obs, self.plate_xy()])

    def _observe(self):
        obs = super()._observe()
        if self.obs_mode == "image":  # the policy has to see block and plate
            del obs["object"]
        return obs

    def _held(self) -> bool:
        return self.grippers[0].touching(self.data, self.geom_ids("block")) == 2

    def is_success(self) -> bool:
        p = self.block_pose()
        on_plate = np.linalg.norm(p[:2] - self.plate_xy()) < self.knobs.place_tol
        hz = self.knobs.block_half_height
        resting = abs(p[2] - 2 * PLATE_HALF_HEIGHT - hz) < 0.005  # upright on it
        clearance = self.knobs.clearance
        clear = clearance is None or self.grippers[0].eef_pos(self.data)[2] > p[2] + hz + clearance
        return bool(on_plate and resting and clear and self.body_speed("block") < REST_SPEED
                    and self.grippers[0].touching(self.data, self.geom_ids("block")) == 0)

    def phase(self) -> str:
        """The task phase shown by the current state, one of :data:`PHASES`."""
        if self.is_success():
            return "place"
        if not self._held():
            return "initial"
        lifted = self.block_pose()[2] > self.knobs.block_half_height + LIFT_CLEARANCE
        return "transport" if lifted else "grasp"

    def phase_signals(self) -> dict[str, float]:
        """``held`` (both pads on the block), ``height`` (block centre above its resting
        height, m), ``plate_dist`` (block centre to plate centre, xy, m), ``out_of_reach``:
        ``envs.diagnostics``."""
        p = self.block_pose()
        return {"held": float(self._held()), "height": p[2] - self.knobs.block_half_height,
                "plate_dist": float(np.linalg.norm(p[:2] - self.plate_xy())),
                "out_of_reach": float(diagnostics.out_of_reach(self, p[:2]))}

    def failure_mode(self, trace, success: bool) -> str:
        """Success; knocked off; no grasp (never held 1 cm up); timed out (held at the end);
        on the plate (the block's centre over the white disc) but not placed:
        misaligned position; elsewhere: dropped in transit."""
        mode = diagnostics.shared_mode(trace, success)
        if mode is not None:
            return mode
        if diagnostics.last(trace, "held"):
            return "timed_out"
        if diagnostics.last(trace, "plate_dist") < PLATE_RADIUS - PLATE_RIM:
            return "misaligned_position"
        return "dropped_in_transit"

    # -- expert ---------------------------------------------------------------------------
    def make_expert(self, rng):
        g = self.grippers[0]
        p = self.block_pose()
        z = max(p[2], scene.FINGER_HALF[2] + 0.004)  # pads clear of the table (as lift)
        grasp, speed = yield from primitives.grasp_box(self, p, z, z_noise=(-0.004, 0.006),
                                                       pre_height=(0.06, 0.12), rng=rng,
                                                       dwell=self.knobs.grasp_dwell)
        # carry over the plate at a random height and set the block down near its centre
        cur = np.array([*g.eef_pos(self.data)[:2], g.yaw(self.data)])
        p = self.block_pose()
        block_goal = np.array([*(self.plate_xy() + rng.uniform(-0.008, 0.008, 2)),
                               geometry.quat_to_yaw(p[3:]) + rng.uniform(-0.3, 0.3)])
        goal = geometry.gripper_goal(cur, np.array([*p[:2], geometry.quat_to_yaw(p[3:])]),
                                     block_goal)
        dz = g.eef_pos(self.data)[2] - p[2]  # grasp point above the block centre
        z_carry = rng.uniform(0.1, 0.18)
        up = np.array([*grasp[:2], z_carry, grasp[3]])
        above = np.array([*goal[:2], z_carry, goal[2]])
        place = np.array([*goal[:2], 2 * PLATE_HALF_HEIGHT + self.knobs.block_half_height + dz
                          + rng.uniform(0.002, 0.006), goal[2]])
        for a, b in ((grasp, up), (up, above)):
            yield from primitives.move(a, b, 1.0, primitives.travel_time(a, b, speed))
        yield from primitives.lower_and_release(self, above, place, speed, rng)
