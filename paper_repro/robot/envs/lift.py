"""Lift: pick a cube up off the table (robomimic Lift stand-in).

A cube lies at a random position and yaw. Success: the cube is held between both pads with
its centre more than ``LIFT_HEIGHT`` above the table. The expert grasps across either of the
cube's two face axes (wrist yaws 90 deg apart: two modes) at a random speed.

Observation ``"object"`` (10,): cube position (3), cube quaternion (x, y, z, w) (4),
eef position minus cube position (3).

Calibration (issue 13; Diffusion Policy DDIM-16 only, the ``full`` budget, 100 episodes on
the calibration seeds): 80/100 [71, 87] at the defaults, inside the 40-90% target, so nothing
changed. Its failures (``phase_signals`` / ``failure_mode``): 14 timed out holding the cube
below the lift height, 5 never grasped it, 1 dropped it. At the ``full`` budget of 10,000
steps (raised for every method and task, issue 13 item 5: transport's and square's val
losses were still falling at 5,000) 82/100 [73, 88], still in range (16 timed out, 1 no
grasp, 1 dropped).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from paper_repro.robot.envs import base, diagnostics, geometry, primitives, scene

CUBE_HALF = 0.02  # m, half side of the cube
CUBE_RANGE = 0.08  # m, cube x and y uniform in [-CUBE_RANGE, CUBE_RANGE]
LIFT_HEIGHT = 0.10  # m, cube centre height above the table that counts as lifted
TIME_LIMIT = 8.0  # s (160 control steps)


@dataclasses.dataclass(frozen=True)
class LiftKnobs(scene.GripperKnobs):
    cube_half: float = CUBE_HALF
    cube_range: float = CUBE_RANGE
    lift_height: float = LIFT_HEIGHT
    time_limit: float = TIME_LIMIT


@base.register("lift")
class Lift(base.ManipulationEnv):
    """Cube lifting with one floating gripper; action (5,) = (x, y, z, yaw, grip)."""

    Knobs = LiftKnobs
    SCENE = {"agentview_pos": (-0.32, 0.0, 0.34)}

    def _build(self, root):
        k = self.knobs
        h = k.cube_half
        scene.add_free_body(root, "cube", [dict(type="box", size=(h, h, h),
                                                rgba=(0.8, 0.15, 0.1, 1), density=800)])
        spec = scene.GripperSpec("robot0", home=(-0.1, 0.0, 0.2), low=(-0.25, -0.25, 0.015),
                                 high=(0.25, 0.25, 0.35), **self.knobs.gripper_args())
        return [scene.add_gripper(root, spec)]

    def _init_episode(self, rng):
        k = self.knobs
        xy = rng.uniform(-k.cube_range, k.cube_range, 2)
        yaw = rng.uniform(-math.pi / 4, math.pi / 4)
        geometry.set_free_pose(self.model, self.data, "cube", (*xy, k.cube_half), yaw)

    def cube_pose(self) -> np.ndarray:
        return geometry.free_pose(self.model, self.data, "cube")

    def _object_obs(self):
        p = self.cube_pose()
        return geometry.pose_obs(p[:3], p[3:], self.grippers[0].eef_pos(self.data))

    def is_success(self) -> bool:
        lifted = self.cube_pose()[2] > self.knobs.lift_height
        return bool(lifted and self.grippers[0].touching(self.data, self.geom_ids("cube")) == 2)

    def phase_signals(self) -> dict[str, float]:
        """``held`` (both pads on the cube), ``height`` (cube centre above its resting height,
        m), ``out_of_reach`` (cube outside the gripper's workspace): ``envs.diagnostics``."""
        p = self.cube_pose()
        return {"held": diagnostics.held(self, 0, "cube"), "height": p[2] - self.knobs.cube_half,
                "out_of_reach": float(diagnostics.out_of_reach(self, p[:2]))}

    def failure_mode(self, trace, success: bool) -> str:
        """Success; knocked off (out of reach); no grasp (never held 1 cm up); dropped (held
        1 cm up, not held at the end); timed out (held at the end, below the lift height)."""
        mode = diagnostics.shared_mode(trace, success)
        if mode is not None:
            return mode
        return "timed_out" if diagnostics.last(trace, "held") else "dropped_in_transit"

    def make_expert(self, rng):
        p = self.cube_pose()
        z = max(p[2], scene.FINGER_HALF[2] + 0.004)  # pads clear of the table
        grasp, speed = yield from primitives.grasp_box(self, p, z, z_noise=(0, 0.006),
                                                       pre_height=(0.05, 0.12), rng=rng)
        up = np.array([*(grasp[:2] + rng.uniform(-0.05, 0.05, 2)),
                       rng.uniform(0.18, 0.25), grasp[3] + rng.uniform(-0.3, 0.3)])
        yield from primitives.move(grasp, up, 1.0, primitives.travel_time(grasp, up, speed))
        yield from primitives.hold(up, 1.0, 1.0)
