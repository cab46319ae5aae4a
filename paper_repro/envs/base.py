"""Shared pieces of the manipulation stand-ins: table scene, floating grippers, base env.

Every task is a :class:`ManipulationEnv` (a ``dm_env.Environment``). A task subclass

1. composes its scene in :meth:`ManipulationEnv._build` on top of :func:`make_scene`, adding
   grippers with :func:`add_gripper` and objects with :func:`add_free_body` / :func:`add_bin`;
2. samples an initial state in :meth:`ManipulationEnv._init_episode`;
3. reports its ``"object"`` observation, :meth:`~ManipulationEnv.is_success` and a scripted
   expert (:meth:`~ManipulationEnv.make_expert`, usually a generator of actions built from
   :func:`move` / :func:`hold` / :func:`wait_until_reached`);
4. registers itself with ``@register("name")`` and is listed in ``envs._TASK_MODULES``.

Conventions: SI units (m, rad, s, kg, N). The table top is the plane ``z = 0``; ``+x`` points
away from the agentview camera. Control is 20 Hz over a 500 Hz physics step (a task may set
a coarser ``option.timestep`` in ``_build``, e.g. the cloth task). One gripper's
action is the absolute end-effector target ``(x, y, z, yaw, grip)``: ``x, y, z`` of the grasp
point between the finger pads (m, world frame), ``yaw`` about ``+z`` (rad), ``grip`` in
``[0, 1]`` (0 open, 1 closed). Grippers are driven by position servos on slide/hinge joints
with gravity compensation; objects are held by contact and friction only.

Episodes end with a LAST timestep on success (termination, discount 0) or at the time limit
(truncation, discount 1). Reward is 1.0 on success steps, else 0.0. Quaternions in
observations are ``(x, y, z, w)`` as in robosuite / robomimic.
"""

from __future__ import annotations

import dataclasses
import math
import os
from collections.abc import Callable, Iterator
from typing import Any, ClassVar

os.environ.setdefault("MUJOCO_GL", "egl")  # headless by default; must precede dm_control

import dm_env  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402
from dm_control import mjcf  # noqa: E402
from dm_env import specs  # noqa: E402

PHYSICS_DT = 0.002  # s, 500 Hz physics
CONTROL_HZ = 20  # policy / expert rate
N_SUBSTEPS = round(1.0 / (CONTROL_HZ * PHYSICS_DT))  # 25 physics steps per control step
IMAGE_SIZE = 84  # px, square camera observations
OFFSCREEN_MSAA = 0  # multisampling off: 4x MSAA costs ~2.5x per frame on Mesa's CPU renderer
STATE_SPEC = mujoco.mjtState.mjSTATE_INTEGRATION  # everything mj_step reads: exact replay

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
GRIPPER_INIT_NOISE = 0.01  # m, uniform noise on the start position of each gripper
YAW_LIMIT = math.pi  # rad, |yaw| range of the wrist


# ----------------------------------------------------------------------------- registry

REGISTRY: dict[str, type[ManipulationEnv]] = {}


def register(name: str) -> Callable[[type[ManipulationEnv]], type[ManipulationEnv]]:
    """Class decorator: ``@register("lift")`` makes the task available to ``envs.make``."""

    def deco(cls: type[ManipulationEnv]) -> type[ManipulationEnv]:
        if name in REGISTRY:
            raise ValueError(f"task {name!r} is registered twice")
        cls.name = name
        REGISTRY[name] = cls
        return cls

    return deco


# ----------------------------------------------------------------------------- scene building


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
class GripperSpec:
    """Where a gripper lives and how far it may move (world frame, m / rad)."""

    name: str  # prefix of every element, e.g. "robot0"
    home: tuple[float, float, float]  # eef position with all joints at 0
    low: tuple[float, float, float]  # workspace lower bound of the eef position
    high: tuple[float, float, float]  # workspace upper bound
    home_yaw: float = 0.0  # initial wrist yaw, rad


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
        root.actuator.add("position", name=f"{n}_{side}_finger", joint=j, kp=FINGER_KP,
                          kv=FINGER_KV, ctrlrange=(FINGER_CLOSED, FINGER_OPEN),
                          forcerange=(-FINGER_FORCE, FINGER_FORCE))
        fingers.append(fb)
    root.contact.add("exclude", body1=fingers[0], body2=fingers[1])
    return spec


# ----------------------------------------------------------------------------- runtime helpers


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

    def ctrl(self, action: np.ndarray) -> np.ndarray:
        """Servo targets (6,) for an action ``(x, y, z, yaw, grip)`` (5,)."""
        q_finger = FINGER_OPEN - action[4] * (FINGER_OPEN - FINGER_CLOSED)
        return np.array([*(action[:3] - self.home), action[3], q_finger, q_finger])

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


def quat_to_yaw(quat) -> float:
    """Yaw (rad) of a MuJoCo ``(w, x, y, z)`` quaternion about world +z."""
    w, x, y, z = quat
    return math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def yaw_to_quat(yaw: float) -> np.ndarray:
    """MuJoCo ``(w, x, y, z)`` quaternion of a rotation by ``yaw`` about +z."""
    return np.array([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)])


def wrap_angle(a: float) -> float:
    """Angle wrapped to ``[-pi, pi)``."""
    return (a + math.pi) % (2 * math.pi) - math.pi


def pose_obs(pos, quat_wxyz, eef) -> np.ndarray:
    """(10,) object position, quaternion (x, y, z, w) and ``eef - position``."""
    w, x, y, z = quat_wxyz
    return np.array([*pos, x, y, z, w, *(np.asarray(eef) - pos)])


def planar_compose(a, b) -> np.ndarray:
    """Planar pose composition ``a * b`` of ``(x, y, yaw)`` triples (m, m, rad)."""
    c, s = math.cos(a[2]), math.sin(a[2])
    return np.array([a[0] + c * b[0] - s * b[1], a[1] + s * b[0] + c * b[1], a[2] + b[2]])


def planar_inverse(a) -> np.ndarray:
    """Inverse of a planar pose ``(x, y, yaw)``."""
    c, s = math.cos(a[2]), math.sin(a[2])
    return np.array([-c * a[0] - s * a[1], s * a[0] - c * a[1], -a[2]])


def gripper_goal(grip_pose, obj_pose, obj_goal) -> np.ndarray:
    """Gripper ``(x, y, yaw)`` that puts a rigidly held object at ``obj_goal`` (x, y, yaw).

    ``grip_pose`` and ``obj_pose`` are the current planar poses; the returned yaw is the
    equivalent (mod 2 pi) closest to the current gripper yaw.
    """
    held = planar_compose(planar_inverse(grip_pose), obj_pose)
    goal = planar_compose(obj_goal, planar_inverse(held))
    goal[2] = wrap_angle(goal[2] - grip_pose[2]) + grip_pose[2]
    return goal


def set_free_pose(model, data, joint: str, pos, yaw: float = 0.0) -> None:
    """Place the free joint ``joint`` at ``pos`` (3,) with ``yaw`` about +z, at rest."""
    j = model.joint(joint)
    data.qpos[j.qposadr[0]: j.qposadr[0] + 7] = [*pos, *yaw_to_quat(yaw)]
    data.qvel[j.dofadr[0]: j.dofadr[0] + 6] = 0.0


def free_pose(model, data, joint: str) -> np.ndarray:
    """``(x, y, z, qw, qx, qy, qz)`` (7,) of the free joint ``joint``."""
    adr = model.joint(joint).qposadr[0]
    return data.qpos[adr: adr + 7].copy()


# ----------------------------------------------------------------------------- expert helpers

Pose = np.ndarray  # (4,) x, y, z, yaw


def min_jerk(s: float) -> float:
    """Minimum-jerk time scaling, 0 -> 0 and 1 -> 1 with zero end velocity/acceleration."""
    return s * s * s * (10 - 15 * s + 6 * s * s)


def move(start: Pose, goal: Pose, grip: float, duration: float) -> Iterator[np.ndarray]:
    """Yield ``(x, y, z, yaw, grip)`` actions from ``start`` to ``goal`` in ``duration`` s."""
    n = max(1, round(duration * CONTROL_HZ))
    start, goal = np.asarray(start, float), np.asarray(goal, float)
    for k in range(1, n + 1):
        yield np.array([*(start + min_jerk(k / n) * (goal - start)), grip])


def grip_to(pose: Pose, g0: float, g1: float, duration: float) -> Iterator[np.ndarray]:
    """Yield actions that hold ``pose`` while the grip command ramps ``g0 -> g1``."""
    n = max(1, round(duration * CONTROL_HZ))
    for k in range(1, n + 1):
        yield np.array([*pose, g0 + (g1 - g0) * k / n])


def hold(pose: Pose, grip: float, duration: float) -> Iterator[np.ndarray]:
    """Yield the same action for ``duration`` s."""
    for _ in range(max(1, round(duration * CONTROL_HZ))):
        yield np.array([*pose, grip])


def parallel(*plans: Iterator[np.ndarray]) -> Iterator[np.ndarray]:
    """Run one plan per gripper side by side; a finished plan repeats its last action."""
    plans = list(plans)
    last = [next(p) for p in plans]
    done = [False] * len(plans)
    while True:
        yield np.concatenate(last)
        for i, p in enumerate(plans):
            if not done[i]:
                a = next(p, None)
                if a is None:
                    done[i] = True
                else:
                    last[i] = a
        if all(done):
            return


def wait_until_reached(env: ManipulationEnv, gripper: int, pose: Pose, grip: float,
                       tol: float = 0.004, timeout: float = 1.0) -> Iterator[np.ndarray]:
    """Hold ``pose`` until the eef is within ``tol`` m (and 0.05 rad) of it, or ``timeout`` s."""
    g = env.grippers[gripper]
    for _ in range(round(timeout * CONTROL_HZ)):
        cur = g.pose(env.data)
        if np.linalg.norm(cur[:3] - pose[:3]) < tol and abs(cur[3] - pose[3]) < 0.05:
            return
        yield np.array([*pose, grip])


def approach_and_close(env: ManipulationEnv, gripper: int, start: Pose, pre: Pose,
                       grasp: Pose, speed: float, rng: np.random.Generator,
                       tol: float = 0.004) -> Iterator[np.ndarray]:
    """Open gripper ``start -> pre`` at ``speed``, down to ``grasp`` at 0.6x, wait until
    reached (``tol``), close over 0.25-0.45 s (drawn from ``rng``) and hold 0.2 s."""
    yield from move(start, pre, 0.0, travel_time(start, pre, speed))
    yield from move(pre, grasp, 0.0, travel_time(pre, grasp, speed * 0.6))
    yield from wait_until_reached(env, gripper, grasp, 0.0, tol=tol)
    yield from grip_to(grasp, 0.0, 1.0, rng.uniform(0.25, 0.45))
    yield from hold(grasp, 1.0, 0.2)


def lower_and_release(env: ManipulationEnv, above: Pose, place: Pose, speed: float,
                      rng: np.random.Generator) -> Iterator[np.ndarray]:
    """Closed gripper 0 ``above -> place`` at 0.5x ``speed``, wait until reached, open over
    0.2-0.35 s, retreat 8-14 cm straight up and hold there 2 s (durations from ``rng``)."""
    yield from move(above, place, 1.0, travel_time(above, place, speed * 0.5))
    yield from wait_until_reached(env, 0, place, 1.0, tol=0.006, timeout=0.6)
    yield from grip_to(place, 1.0, 0.0, rng.uniform(0.2, 0.35))
    retreat = place + [0.0, 0.0, rng.uniform(0.08, 0.14), 0.0]
    yield from move(place, retreat, 0.0, travel_time(place, retreat, speed))
    yield from hold(retreat, 0.0, 2.0)


def travel_time(a: Pose, b: Pose, speed: float, min_time: float = 0.4) -> float:
    """Seconds to move between poses at ``speed`` m/s (yaw counts 0.1 m per rad)."""
    d = np.linalg.norm(np.subtract(a[:3], b[:3])) + 0.1 * abs(a[3] - b[3])
    return max(min_time, d / speed)


def grasp_yaws(axis_yaw: float) -> list[float]:
    """Wrist yaws within the joint range whose fingers close along the direction ``axis_yaw``.

    A parallel jaw closes along its local y, so the yaws are ``axis_yaw - pi/2 + k pi``.
    """
    out = []
    for k in range(-2, 3):
        y = axis_yaw - math.pi / 2 + k * math.pi
        if -YAW_LIMIT + 0.3 < y < YAW_LIMIT - 0.3:
            out.append(y)
    return out


# ----------------------------------------------------------------------------- environment


class ManipulationEnv(dm_env.Environment):
    """Base class of all tasks: physics, action validation, observations, time limit, state.

    Subclasses set ``Knobs`` (a frozen dataclass of difficulty knobs with the module's
    UPPER_CASE constants as defaults; it must have ``time_limit`` in s) and implement
    ``_build``, ``_init_episode``, ``_object_obs``, ``is_success`` and ``make_expert``.

    Args:
        seed: seed of the episode RNG; ``reset(seed=s)`` re-seeds, so an episode is a pure
            function of its seed.
        obs: ``"low_dim"`` or ``"image"`` (low-dim keys plus ``<camera>_image`` uint8 HxWx3).
        **knobs: overrides of the task's ``Knobs`` fields.
    """

    name: ClassVar[str] = "base"
    Knobs: ClassVar[type]
    OBS_MODES: ClassVar[tuple[str, ...]] = ("low_dim", "image")
    TERMINATE_ON_SUCCESS: ClassVar[bool] = True
    SCENE: ClassVar[dict[str, Any]] = {}  # keyword arguments of make_scene (camera, table)

    def __init__(self, seed: int | None = None, obs: str = "low_dim", **knobs: Any):
        if obs not in self.OBS_MODES:
            raise ValueError(f"obs must be one of {self.OBS_MODES}, got {obs!r}")
        names = [f.name for f in dataclasses.fields(self.Knobs)]
        unknown = sorted(set(knobs) - set(names))
        if unknown:
            raise ValueError(f"unknown knob(s) {unknown} for task {self.name!r}; "
                             f"known knobs: {names}")
        self.knobs = self.Knobs(**knobs)
        self.obs_mode = obs
        self.seed = seed
        self._rng = np.random.default_rng(seed)
        root = make_scene(self.name, **self.SCENE)
        specs_ = self._build(root)
        self.model = mujoco.MjModel.from_xml_string(root.to_xml_string(), root.get_assets())
        self.data = mujoco.MjData(self.model)
        self.grippers = [Gripper(self.model, s) for s in specs_]
        self.cameras = ("agentview", *(f"{s.name}_eye_in_hand" for s in specs_))
        self._low = np.concatenate([g.low for g in self.grippers]).astype(np.float32)
        self._high = np.concatenate([g.high for g in self.grippers]).astype(np.float32)
        self.horizon = round(self.knobs.time_limit * CONTROL_HZ)
        # a task may set a coarser root.option.timestep in _build (it must divide 1 / CONTROL_HZ)
        self.n_substeps = round(1.0 / (CONTROL_HZ * self.model.opt.timestep))
        if not math.isclose(self.n_substeps * self.model.opt.timestep, 1.0 / CONTROL_HZ):
            raise ValueError(f"physics timestep {self.model.opt.timestep} s does not divide the "
                             f"control period {1.0 / CONTROL_HZ} s")
        self._renderer: mujoco.Renderer | None = None
        self._geom_ids: dict[str, tuple[int, ...]] = {}
        self._t = 0
        self._needs_reset = True
        self._bind()
        mujoco.mj_forward(self.model, self.data)
        self._obs_spec = {k: specs.Array(v.shape, v.dtype, name=k)
                          for k, v in self._observe().items()}

    # -- to implement -------------------------------------------------------------------
    def _build(self, root: mjcf.RootElement) -> list[GripperSpec]:
        """Add the task's grippers and objects to ``root``; return the gripper specs."""
        raise NotImplementedError

    def _bind(self) -> None:
        """Optional: look up the model ids the task needs (once, after compiling, before the
        first observation)."""

    def _init_episode(self, rng: np.random.Generator) -> None:
        """Write a random initial object configuration into ``self.data`` (qpos/qvel)."""
        raise NotImplementedError

    def _object_obs(self) -> np.ndarray:
        """The robomimic ``"object"`` vector (object poses and eef-relative positions)."""
        raise NotImplementedError

    def is_success(self) -> bool:
        raise NotImplementedError

    def make_expert(self, rng: np.random.Generator) -> Iterator[np.ndarray]:
        """A generator of actions that solves the current episode (privileged state)."""
        raise NotImplementedError

    # -- dm_env API -----------------------------------------------------------------------
    def reset(self, seed: int | None = None) -> dm_env.TimeStep:
        """Start an episode; ``seed`` (optional) re-seeds the episode RNG first."""
        if seed is not None:
            self.seed = seed
            self._rng = np.random.default_rng(seed)
        mujoco.mj_resetData(self.model, self.data)
        for g in self.grippers:
            g.reset(self.data, self._rng)
        self._init_episode(self._rng)
        mujoco.mj_forward(self.model, self.data)
        self._t = 0
        self._needs_reset = False
        return dm_env.restart(self._observe())

    def step(self, action) -> dm_env.TimeStep:
        """Apply ``action`` (A,) for one control period (``n_substeps`` physics steps)."""
        if self._needs_reset:
            return self.reset()
        a = self.validate_action(action)
        for i, g in enumerate(self.grippers):
            self.data.ctrl[g.act] = g.ctrl(a[5 * i: 5 * i + 5])
        mujoco.mj_step(self.model, self.data, nstep=self.n_substeps)
        self._t += 1
        success = self.is_success()
        reward = 1.0 if success else 0.0
        obs = self._observe()
        if success and self.TERMINATE_ON_SUCCESS:
            self._needs_reset = True
            return dm_env.termination(reward, obs)
        if self._t >= self.horizon:
            self._needs_reset = True
            return dm_env.truncation(reward, obs)
        return dm_env.transition(reward, obs)

    def action_spec(self) -> specs.BoundedArray:
        return specs.BoundedArray(self._low.shape, np.float32, self._low, self._high,
                                  name="action")

    def observation_spec(self) -> dict[str, specs.Array]:
        return dict(self._obs_spec)

    def validate_action(self, action) -> np.ndarray:
        """Check shape, dtype and finiteness; clip to the action spec. Returns float64 (A,)."""
        shape = self._low.shape
        a = np.asarray(action)
        if not np.issubdtype(a.dtype, np.floating):
            raise ValueError(f"action must be a float array of shape {shape}, got dtype "
                             f"{a.dtype}")
        if a.shape != shape:
            raise ValueError(f"action must have shape {shape} (x, y, z, yaw, grip per "
                             f"gripper), got {a.shape}")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"action must be finite, got {a.tolist()}")
        return np.clip(a.astype(np.float64), self._low, self._high)

    # -- state, observations, rendering ---------------------------------------------------
    def get_state(self) -> np.ndarray:
        """Flat float64 physics state (time, qpos, qvel, ctrl, warmstart, ...)."""
        out = np.empty(mujoco.mj_stateSize(self.model, STATE_SPEC))
        mujoco.mj_getState(self.model, self.data, out, STATE_SPEC)
        return out

    def set_state(self, state) -> None:
        """Restore a state from :meth:`get_state`; the episode continues from there."""
        state = np.asarray(state, dtype=np.float64)
        size = mujoco.mj_stateSize(self.model, STATE_SPEC)
        if state.shape != (size,):
            raise ValueError(f"state must have shape ({size},), got {state.shape}")
        mujoco.mj_setState(self.model, self.data, state, STATE_SPEC)
        mujoco.mj_forward(self.model, self.data)
        self._t = round(self.data.time * CONTROL_HZ)
        self._needs_reset = self._t >= self.horizon

    def _observe(self) -> dict[str, np.ndarray]:
        obs = {}
        for i, g in enumerate(self.grippers):
            obs.update(g.obs(self.data, i))
        obs["object"] = self._object_obs()
        obs = {k: np.asarray(v, dtype=np.float32) for k, v in obs.items()}
        if self.obs_mode == "image":
            for cam in self.cameras:
                obs[f"{cam}_image"] = self.render(cam)
        return obs

    def render(self, camera: str = "agentview") -> np.ndarray:
        """RGB frame (IMAGE_SIZE, IMAGE_SIZE, 3) uint8 from ``camera``; one renderer per env."""
        if self._renderer is None:
            try:
                self._renderer = mujoco.Renderer(self.model, IMAGE_SIZE, IMAGE_SIZE)
            except mujoco.FatalError as err:
                raise RuntimeError(
                    f"offscreen rendering failed ({err}); set MUJOCO_GL=egl (or osmesa) "
                    "before mujoco is first imported") from err
        self._renderer.update_scene(self.data, camera=camera)
        return self._renderer.render()

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    def episode_info(self) -> dict[str, Any]:
        """JSON-able facts about the current episode outside the physics state (e.g. colours,
        lighting), stored per demo by the demo writer; empty for most tasks."""
        return {}

    def env_args(self) -> dict[str, Any]:
        """JSON-able description (robomimic ``env_args``) that rebuilds this env."""
        return {"env_name": self.name, "type": "paper_repro",
                "env_kwargs": {"obs": self.obs_mode, **dataclasses.asdict(self.knobs)},
                "control_hz": CONTROL_HZ, "physics_dt": float(self.model.opt.timestep),
                "seed": self.seed}

    # -- helpers for tasks ----------------------------------------------------------------
    def geom_ids(self, prefix: str) -> tuple[int, ...]:
        """Ids of all geoms whose name starts with ``prefix`` (cached)."""
        if prefix not in self._geom_ids:
            self._geom_ids[prefix] = tuple(i for i in range(self.model.ngeom)
                                           if (self.model.geom(i).name or "").startswith(prefix))
        return self._geom_ids[prefix]

    def body_speed(self, body: str) -> float:
        """Linear speed (m/s) of ``body``'s free joint."""
        adr = self.model.joint(body).dofadr[0]
        return float(np.linalg.norm(self.data.qvel[adr: adr + 3]))
