"""MJCF scene building: the table scene, cameras, free bodies, bins and the floating gripper.

A task's :meth:`~paper_repro.robot.envs.base.ManipulationEnv._build` starts from :func:`make_scene`
(physics options, a lit table plane, the ``agentview`` camera) and adds objects with
:func:`add_free_body` / :func:`add_bin` and grippers with :func:`add_gripper` (a
:class:`GripperSpec` each). This module also holds the physical constants of the scene and of
the gripper (pad sizes, friction, servo gains, wrist range).

Conventions: SI units (m, rad, s, kg, N). The table top is the plane ``z = 0``; ``+x`` points
away from the agentview camera. A gripper is a floating parallel jaw (fingers close along its
local y, z up) driven by position servos on slide x/y/z, hinge yaw and two finger slides, with
gravity compensation; objects are held by contact and friction only.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
from dm_control import mjcf

PHYSICS_DT = 0.002  # s, 500 Hz physics
OFFSCREEN_MSAA = 0  # multisampling off: 4x MSAA costs ~2.5x per frame on Mesa's CPU renderer

# Floating parallel-jaw gripper (gripper frame: fingers close along local y, z up).
FINGER_OPEN = 0.045  # m, half gap between the pads when fully open (grip = 0)
FINGER_CLOSED = -0.02  # m, servo target at grip = 1 (beyond contact -> steady squeeze)
FINGER_HALF = (0.012, 0.006, 0.025)  # m, pad half sizes (x: width, y: thickness, z: length)
PALM_HALF = (0.02, 0.065, 0.012)  # m
FINGER_FRICTION = (2.0, 0.02, 0.002)  # sliding, torsional, rolling
FINGER_CONDIM = 4  # sliding + torsional friction: resists objects pivoting in the grasp
ARM_KP, ARM_KV, ARM_FORCE = 2000.0, 120.0, 80.0  # N/m, N s/m, N (slide servos)
YAW_KP, YAW_KV, YAW_TORQUE = 10.0, 0.6, 4.0  # N m/rad, N m s/rad, N m
FINGER_KP, FINGER_KV, FINGER_FORCE = 300.0, 8.0, 20.0  # per finger
YAW_LIMIT = math.pi  # rad, |yaw| range of the wrist


def look_at(pos, target, up=(0.0, 0.0, 1.0)) -> list[float]:
    """``xyaxes`` of a MuJoCo camera at ``pos`` (3,) looking at ``target`` (3,)."""
    fwd = np.asarray(target, float) - np.asarray(pos, float)
    fwd /= np.linalg.norm(fwd)
    right = np.cross(fwd, up)
    right /= np.linalg.norm(right)
    cam_up = np.cross(right, fwd)
    return [*right.round(6).tolist(), *cam_up.round(6).tolist()]


def make_scene(name: str, table_half=(0.45, 0.6), agentview_pos=(-0.42, 0.0, 0.42),
               agentview_target=(0.0, 0.0, 0.03), agentview_fovy=45.0) -> mjcf.RootElement:
    """An MJCF root with physics options, a lit table plane (top at z = 0) and ``agentview``.

    Args:
        name: model name.
        table_half: (2,) half extents of the visible table top, m (collision is the whole plane).
        agentview_pos, agentview_target: (3,) camera position and look-at point, m.
        agentview_fovy: vertical field of view, deg.
    """
    root = mjcf.RootElement(model=name)
    root.compiler.angle = "radian"
    opt = root.option
    opt.timestep = PHYSICS_DT
    opt.integrator = "implicitfast"
    opt.cone = "elliptic"
    opt.impratio = 10
    root.visual.__getattr__("global").offwidth = 640
    root.visual.__getattr__("global").offheight = 480
    root.visual.quality.shadowsize = 0  # no shadow maps
    root.visual.quality.offsamples = OFFSCREEN_MSAA
    root.visual.headlight.ambient = (0.35, 0.35, 0.35)
    root.visual.headlight.diffuse = (0.5, 0.5, 0.5)
    root.worldbody.add("light", name="top", pos=(0, 0, 1.5), dir=(0, 0, -1),
                       diffuse=(0.5, 0.5, 0.5), castshadow=False)
    root.worldbody.add("geom", name="table", type="plane", size=(*table_half, 0.01),
                       rgba=(0.55, 0.45, 0.35, 1), friction=(1.0, 0.005, 0.0001))
    add_camera(root.worldbody, "agentview", pos=agentview_pos, target=agentview_target,
               fovy=agentview_fovy)
    return root


def add_camera(parent, name: str, pos, target=None, xyaxes=None, fovy: float = 50.0):
    """Add a fixed camera to ``parent`` (a body or the worldbody) looking at ``target``."""
    xyaxes = look_at(pos, target) if target is not None else xyaxes
    return parent.add("camera", name=name, pos=pos, xyaxes=xyaxes, fovy=fovy)


def add_free_body(root, name: str, geoms: list[dict], pos=(0, 0, 0.1)):
    """A free-floating body with the given geoms (each a dict of MJCF geom attributes)."""
    body = root.worldbody.add("body", name=name, pos=pos)
    body.add("freejoint", name=name)
    for i, g in enumerate(geoms):
        body.add("geom", name=g.pop("name", f"{name}_{i}"), **g)
    return body


def add_bin(root, name: str, center, inner_half, wall_height: float, wall=0.008,
            rgba=(0.3, 0.3, 0.35, 1)):
    """A static open box on the table: floor-less, four walls around ``inner_half`` (2,) m."""
    body = root.worldbody.add("body", name=name, pos=(center[0], center[1], 0.0))
    hx, hy = inner_half
    hz = wall_height / 2
    for i, (px, py, sx, sy) in enumerate((
            (hx + wall, 0, wall, hy + 2 * wall), (-hx - wall, 0, wall, hy + 2 * wall),
            (0, hy + wall, hx, wall), (0, -hy - wall, hx, wall))):
        body.add("geom", name=f"{name}_wall{i}", type="box", pos=(px, py, hz),
                 size=(sx, sy, hz), rgba=rgba)
    return body


@dataclasses.dataclass(frozen=True)
class GripperKnobs:
    """The gripper knobs of every task (its ``Knobs`` subclass this; the defaults are the
    gripper as first built): robosuite's binary grip and finger travel time, the grip force,
    and the arm's Cartesian velocity limits (``GripperSpec``'s fields of the same names)."""

    binary_grip: bool = False
    grip_steps: int = 0
    grip_force: float = FINGER_FORCE
    max_speed: float | None = None
    max_yaw_rate: float | None = None

    def gripper_args(self) -> dict:
        """These knobs as ``GripperSpec`` keyword arguments."""
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(GripperKnobs)}


@dataclasses.dataclass(frozen=True)
class GripperSpec:
    """Where a gripper lives and how far it may move (world frame, m / rad)."""

    name: str  # prefix of every element, e.g. "robot0"
    home: tuple[float, float, float]  # eef position with all joints at 0
    low: tuple[float, float, float]  # workspace lower bound of the eef position
    high: tuple[float, float, float]  # workspace upper bound
    home_yaw: float = 0.0  # initial wrist yaw, rad
    binary_grip: bool = False  # grip >= 0.5 closes, < 0.5 opens (robosuite's sign semantics)
    grip_steps: int = 0  # binary grip: control steps of a full open <-> closed travel (0: one)
    grip_force: float = FINGER_FORCE  # N per finger at most; the finger servo's kp and kv
    # scale with it, so a closed grip squeezes grip_force / FINGER_FORCE times as hard
    max_speed: float | None = None  # m/s, the eef target moves at most this fast (None: free)
    max_yaw_rate: float | None = None  # rad/s, likewise the wrist yaw target

    def __post_init__(self):
        if not self.grip_force > 0:
            raise ValueError(f"grip_force must be > 0 N, got {self.grip_force}")
        for name in ("max_speed", "max_yaw_rate"):
            value = getattr(self, name)
            if value is not None and not value > 0:
                raise ValueError(f"{name} must be > 0 or None, got {value}")


def add_gripper(root, spec: GripperSpec, rgba=(0.2, 0.25, 0.3, 1)) -> GripperSpec:
    """Add a floating parallel-jaw gripper with slide x/y/z, hinge yaw and two finger joints.

    The body frame origin is the grasp point (between the finger pads, at mid pad height), so
    joint positions are ``eef - home`` and yaw does not move the grasp point. Also adds the
    ``{name}_eye_in_hand`` camera and the six position actuators.
    """
    n = spec.name
    lo = np.subtract(spec.low, spec.home)
    hi = np.subtract(spec.high, spec.home)
    body = root.worldbody.add("body", name=n, pos=spec.home, gravcomp=1)
    for i, axis in enumerate(("1 0 0", "0 1 0", "0 0 1")):
        j = body.add("joint", name=f"{n}_slide{'xyz'[i]}", type="slide", axis=axis,
                     range=(lo[i], hi[i]), armature=0.5, damping=5.0)
        root.actuator.add("position", name=f"{n}_{'xyz'[i]}", joint=j, kp=ARM_KP, kv=ARM_KV,
                          ctrlrange=(lo[i], hi[i]), forcerange=(-ARM_FORCE, ARM_FORCE))
    j = body.add("joint", name=f"{n}_yaw", type="hinge", axis="0 0 1",
                 range=(-YAW_LIMIT, YAW_LIMIT), armature=0.005, damping=0.05)
    root.actuator.add("position", name=f"{n}_yaw", joint=j, kp=YAW_KP, kv=YAW_KV,
                      ctrlrange=(-YAW_LIMIT, YAW_LIMIT), forcerange=(-YAW_TORQUE, YAW_TORQUE))
    palm_z = FINGER_HALF[2] + PALM_HALF[2]
    body.add("geom", name=f"{n}_palm", type="box", size=PALM_HALF, pos=(0, 0, palm_z),
             mass=0.4, rgba=rgba)
    body.add("site", name=f"{n}_eef", size=(0.004,), rgba=(1, 0, 0, 0.5), group=4)
    add_camera(body, f"{n}_eye_in_hand", pos=(-PALM_HALF[0] - 0.015, 0, palm_z),
               target=(0.0, 0, -0.06), fovy=80)
    fingers = []
    for side, sign in (("left", 1), ("right", -1)):
        fb = body.add("body", name=f"{n}_{side}_finger", gravcomp=1)
        j = fb.add("joint", name=f"{n}_{side}_finger", type="slide", axis=(0, sign, 0),
                   range=(0.0, FINGER_OPEN), armature=0.01, damping=1.0)
        fb.add("geom", name=f"{n}_{side}_pad", type="box", size=FINGER_HALF,
               pos=(0, sign * FINGER_HALF[1], 0), mass=0.03, rgba=(0.7, 0.7, 0.75, 1),
               friction=FINGER_FRICTION, condim=FINGER_CONDIM, priority=1)
        gain = spec.grip_force / FINGER_FORCE
        root.actuator.add("position", name=f"{n}_{side}_finger", joint=j, kp=FINGER_KP * gain,
                          kv=FINGER_KV * gain, ctrlrange=(FINGER_CLOSED, FINGER_OPEN),
                          forcerange=(-spec.grip_force, spec.grip_force))
        fingers.append(fb)
    root.contact.add("exclude", body1=fingers[0], body2=fingers[1])
    return spec
