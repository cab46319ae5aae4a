"""The task base class :class:`ManipulationEnv`, the task registry and the control rate.

Every task is a :class:`ManipulationEnv` (a ``dm_env.Environment``) in its own module
(``envs/<task>.py``). A task subclass

1. composes its scene in :meth:`ManipulationEnv._build` on top of
   :func:`~paper_repro.robot.envs.scene.make_scene`, adding grippers with
   :func:`~paper_repro.robot.envs.scene.add_gripper` and objects with
   :func:`~paper_repro.robot.envs.scene.add_free_body` /
   :func:`~paper_repro.robot.envs.scene.add_bin`;
2. samples an initial state in :meth:`ManipulationEnv._init_episode` (poses via
   :mod:`paper_repro.robot.envs.geometry`);
3. reports its ``"object"`` observation, :meth:`~ManipulationEnv.is_success` and a scripted
   expert (:meth:`~ManipulationEnv.make_expert`, usually a generator of actions built from
   the motion primitives of :mod:`paper_repro.robot.envs.primitives`: ``move`` / ``hold`` /
   ``wait_until_reached`` ...);
4. registers itself with ``@register("name")`` and is listed in ``envs._TASK_MODULES``.

Control is 20 Hz over a 500 Hz physics step (a task may set a coarser ``option.timestep`` in
``_build``, e.g. the cloth task). One gripper's action is the absolute end-effector target
``(x, y, z, yaw, grip)``: ``x, y, z`` of the grasp point between the finger pads (m, world
frame), ``yaw`` about ``+z`` (rad), ``grip`` in ``[0, 1]`` (0 open, 1 closed); a two-gripper
task's action is robot0's then robot1's. Units, frames and the gripper model: see
:mod:`paper_repro.robot.envs.scene` and :mod:`paper_repro.robot.envs.gripper`.

Episodes end with a LAST timestep on success (termination, discount 0) or at the time limit
(truncation, discount 1). Reward is 1.0 on success steps, else 0.0. Quaternions in
observations are ``(x, y, z, w)`` as in robosuite / robomimic.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from collections.abc import Callable, Iterator
from typing import Any, ClassVar

import dm_env
import mujoco
import numpy as np
from dm_control import mjcf
from dm_env import specs

from paper_repro.robot.envs.gripper import Gripper
from paper_repro.robot.envs.scene import PHYSICS_DT, GripperSpec, make_scene

CONTROL_HZ = 20  # policy / expert rate
N_SUBSTEPS = round(1.0 / (CONTROL_HZ * PHYSICS_DT))  # 25 physics steps per control step
IMAGE_SIZE = 84  # px, square camera observations
STATE_SPEC = mujoco.mjtState.mjSTATE_INTEGRATION  # everything mj_step reads: exact replay
ROBOMIMIC_GYM_TYPE = 2  # robomimic.envs.env_base.EnvType.GYM_TYPE (env_args["type"])


REGISTRY: dict[str, type[ManipulationEnv]] = {}

# The range of every numeric knob, checked with its type before a task is built
# (``check_knobs``): a float knob is finite and >= 0 (sizes, tolerances, durations, ranges of
# a uniform draw) unless listed here; a tuple knob is finite element-wise, and >= 0 unless it
# is an interval ``(low, high)`` of positions, which only needs ``low <= high``.
KNOB_MIN = {"time_limit": 1.0 / CONTROL_HZ}  # s: at least one control step
POSITIVE_KNOBS = ("grip_force", "max_speed", "max_yaw_rate")
INTERVAL_KNOBS = ("nut_x_range", "nut_y_range", "bar_x_range", "bar_y_range")


def _knob_error(task: str, name: str, what: str, value: Any) -> ValueError:
    return ValueError(f"knob {name!r} of task {task!r} must be {what}, got {value!r} "
                      f"({type(value).__name__})")


def _is_number(value: Any) -> bool:
    return (isinstance(value, int | float | np.integer | np.floating)
            and not isinstance(value, bool | np.bool_))


def _check_knob(task: str, name: str, kind: Any, value: Any) -> None:
    """``value`` of knob ``name`` against its annotation ``kind`` (``bool``, ``int``, ``str``,
    ``float``, ``float | None``, ``tuple[float, ...]``) and its range (``KNOB_MIN``,
    ``POSITIVE_KNOBS``, ``INTERVAL_KNOBS``; ``ValueError`` naming the knob)."""
    if kind is bool or kind is str:
        if not isinstance(value, kind):
            raise _knob_error(task, name, f"a {kind.__name__}", value)
        return
    if isinstance(kind, types.UnionType) and value is None:  # float | None: None allowed
        return
    if typing.get_origin(kind) is tuple:
        size = len(typing.get_args(kind))
        if not isinstance(value, tuple | list) or len(value) != size or not all(
                _is_number(v) and math.isfinite(v) for v in value):
            raise _knob_error(task, name, f"{size} finite numbers", value)
        ok = value[0] <= value[1] if name in INTERVAL_KNOBS else min(value) >= 0
        if not ok:
            raise _knob_error(task, name, "an interval (low, high) with low <= high"
                              if name in INTERVAL_KNOBS else "numbers >= 0", value)
        return
    integer = kind is int
    if not _is_number(value) or (integer and not isinstance(value, int | np.integer)):
        raise _knob_error(task, name, "an integer" if integer else "a number", value)
    low = KNOB_MIN.get(name, 0.0)
    if not math.isfinite(value) or value < low or (name in POSITIVE_KNOBS and value <= 0):
        bound = f"> {low:g}" if name in POSITIVE_KNOBS else f">= {low:g}"
        raise _knob_error(task, name, f"finite and {bound}", value)


def check_knobs(task: str, knobs_class: type, knobs: dict[str, Any]):
    """The ``knobs_class`` instance (a task's ``Knobs``) of the overrides ``knobs``, each
    checked for its name, type and range first: a ``ValueError`` naming the knob (``--knob
    time_limit=-5``, ``time_limit="x"``), never an episode of one step or a ``TypeError``
    from deep inside the task."""
    names = [f.name for f in dataclasses.fields(knobs_class)]
    unknown = sorted(set(knobs) - set(names))
    if unknown:
        raise ValueError(f"unknown knob(s) {unknown} for task {task!r}; known knobs: {names}")
    hints = typing.get_type_hints(knobs_class)
    for name, value in knobs.items():
        _check_knob(task, name, hints[name], value)
    return knobs_class(**knobs)


def register(name: str) -> Callable[[type[ManipulationEnv]], type[ManipulationEnv]]:
    """Class decorator: ``@register("lift")`` makes the task available to ``envs.make``."""

    def deco(cls: type[ManipulationEnv]) -> type[ManipulationEnv]:
        if name in REGISTRY:
            raise ValueError(f"task {name!r} is registered twice")
        cls.name = name
        REGISTRY[name] = cls
        return cls

    return deco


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
        self.knobs = check_knobs(self.name, self.Knobs, knobs)
        self.obs_mode = obs
        # False: the next observations carry black camera frames instead of renders (rollouts
        # render only the frames the policy reads: ``rollout.rollout_batch``)
        self.render_images = True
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
        self.episode_steps = round(self.knobs.time_limit * CONTROL_HZ)
        # a task may set a coarser root.option.timestep in _build (it must divide 1 / CONTROL_HZ)
        self.n_substeps = round(1.0 / (CONTROL_HZ * self.model.opt.timestep))
        if not math.isclose(self.n_substeps * self.model.opt.timestep, 1.0 / CONTROL_HZ):
            raise ValueError(f"physics timestep {self.model.opt.timestep} s does not divide the "
                             f"control period {1.0 / CONTROL_HZ} s")
        self._renderer: mujoco.Renderer | None = None
        self._geom_ids: dict[str, tuple[int, ...]] = {}
        self._t = 0
        self._needs_reset = True
        for g in self.grippers:  # rate limits read the last servo targets from the state
            g.bind(self.data)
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
            self.data.ctrl[g.act] = g.ctrl(a[5 * i: 5 * i + 5], 1.0 / CONTROL_HZ)
        mujoco.mj_step(self.model, self.data, nstep=self.n_substeps)
        self._t += 1
        success = self.is_success()
        reward = 1.0 if success else 0.0
        obs = self._observe()
        if success and self.TERMINATE_ON_SUCCESS:
            self._needs_reset = True
            return dm_env.termination(reward, obs)
        if self._t >= self.episode_steps:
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
        self._needs_reset = self._t >= self.episode_steps

    def _observe(self) -> dict[str, np.ndarray]:
        obs = {}
        for i, g in enumerate(self.grippers):
            obs.update(g.obs(self.data, i))
        obs["object"] = self._object_obs()
        obs = {k: np.asarray(v, dtype=np.float32) for k, v in obs.items()}
        if self.obs_mode == "image":
            for cam in self.cameras:
                obs[f"{cam}_image"] = (self.render(cam) if self.render_images else
                                       np.zeros((IMAGE_SIZE, IMAGE_SIZE, 3), np.uint8))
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
        """JSON-able description (robomimic ``env_args``) that rebuilds this env: ``type`` is
        robomimic's ``EnvType.GYM_TYPE`` (built from ``env_name`` and ``env_kwargs`` through a
        gym API: ``paper_repro.robot.envs.gym.make``), ``package`` says whose env it is (files
        written before carry ``type = "paper_repro"`` instead)."""
        return {"env_name": self.name, "type": ROBOMIMIC_GYM_TYPE, "package": "paper_repro",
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
