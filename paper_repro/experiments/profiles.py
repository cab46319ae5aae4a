"""Reproduction profiles: everything one reproduction depends on, as one frozen config.

``PROFILES["smoke"]`` proves every path in minutes (CI); ``PROFILES["full"]`` is the
reproduction. A profile fixes tasks, objectives, training seeds, demonstrations per task, the
training preset and its overrides, evaluation episodes, step counts, the alphas of the
ablation and the tasks' difficulty knobs; every objective gets the same backbone, data,
budget, evaluation episodes and episode seeds. ``with_knobs`` derives a calibration attempt.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Mapping
from types import MappingProxyType

from paper_repro.core import config as cfgs
from paper_repro.core import losses, samplers
from paper_repro.core.io import parse_assignment
from paper_repro.robot import envs
from paper_repro.robot.pretrain import PretrainConfig

SIM_TASKS = ("lift", "can", "square", "transport")
REAL_TASKS = ("pick_place_color", "fabric_fold")
OBJECTIVES = tuple(losses.OBJECTIVES)
CALIBRATION = ("ddpm", "ddim", 16)  # the only method calibration may train and evaluate


def _check_tuple(cfg, name: str, allowed=None, item_type=str) -> None:
    value = getattr(cfg, name)
    if isinstance(value, str) or not isinstance(value, tuple | list):
        raise TypeError(f"{name} must be a tuple, got {value!r}")
    value = tuple(value)
    for v in value:
        if isinstance(v, bool) or not isinstance(v, item_type):
            raise TypeError(f"{name} items must be {item_type}, got {v!r}")
        if allowed is not None and v not in allowed:
            raise ValueError(f"{name}: unknown {v!r}; known: {', '.join(allowed)}")
    if len(set(value)) != len(value):
        raise ValueError(f"{name} has duplicates: {value}")
    object.__setattr__(cfg, name, value)


def _positive(name: str, value) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(f"{name} must be a positive integer, got {value!r}")


@dataclasses.dataclass(frozen=True)
class ReproProfile:
    """Everything one reproduction depends on.

    Attributes:
        name: the profile's name (the cache directory and the ``profile`` provenance column).
        sim_tasks: simulated tasks (Figs. 1, 4, 5).
        real_tasks: real-robot stand-ins (Table 1, Figs. 6-7).
        objectives: training objectives on the simulated tasks.
        real_objectives: objectives on the real-robot stand-ins (the paper compares
            HybridFlow with Diffusion Policy there).
        seeds: training seeds (each also the noise seed of its evaluations).
        sim_demos: successful demonstrations per simulated task.
        real_demos: demonstrations per real-robot stand-in.
        real_obs: observation mode of the real-robot stand-ins (the simulated tasks are
            ``low_dim``: the training preset is sized for it).
        real_encoder: ``pretrain.PretrainConfig`` of the frozen self-supervised camera
            encoder of the real-robot stand-ins (``real_obs="image"`` only): pretrained once
            per task, its features cached per demo file (``features``), both policies trained
            on features + proprioception and rolled out through it; ``None``: the end-to-end
            ``encoders.ImageEncoder``.
        train_preset: key of ``config.TRAIN``.
        train_overrides: ``config.override`` assignments applied on top of the preset.
        real_train_overrides: further assignments for the real-robot stand-ins only (both
            methods alike: their image policies cost more a step than the low-dim ones).
        eval_episodes: episodes per evaluation point.
        eval_batch: environments stepped together.
        step_counts: inference steps of the multi-step samplers (Fig. 5).
        alphas: ReNoise ratios of the validation-loss ablation (Fig. 4).
        success_alphas: ReNoise ratios of the success-rate ablation.
        success_tasks: tasks of the success-rate ablation.
        knobs: ``{task: {knob: value}}`` difficulty knobs (others keep the module defaults).
        calibration_range: target Diffusion Policy DDIM-16 success range of calibration.
        budget_overrides: training overrides of a calibration attempt at another budget
            (``with_train_overrides``), applied after ``train_overrides`` and hashed into the
            cache names (``cache.task_dir``), so its runs never mix with the profile's.
        film_time_limit: episode time limit (s) of the real-robot films (``films``; smoke:
            short, for CI); ``None``: the task's.
    """

    name: str
    sim_tasks: tuple[str, ...]
    real_tasks: tuple[str, ...]
    objectives: tuple[str, ...]
    real_objectives: tuple[str, ...]
    seeds: tuple[int, ...]
    sim_demos: int
    real_demos: int
    real_obs: str
    train_preset: str
    train_overrides: tuple[str, ...]
    eval_episodes: int
    eval_batch: int
    step_counts: tuple[int, ...]
    alphas: tuple[float, ...]
    success_alphas: tuple[float, ...]
    success_tasks: tuple[str, ...]
    knobs: Mapping[str, Mapping[str, object]] = dataclasses.field(default_factory=dict)
    calibration_range: tuple[float, float] = (0.4, 0.9)
    real_encoder: PretrainConfig | None = None
    budget_overrides: tuple[str, ...] = ()
    real_train_overrides: tuple[str, ...] = ()
    film_time_limit: float | None = None

    def __post_init__(self):
        if not isinstance(self.name, str) or not self.name.isidentifier():
            raise ValueError(f"name must be an identifier, got {self.name!r}")
        _check_tuple(self, "sim_tasks", SIM_TASKS)
        _check_tuple(self, "real_tasks", REAL_TASKS)
        _check_tuple(self, "objectives", losses.OBJECTIVES)
        _check_tuple(self, "real_objectives", losses.OBJECTIVES)
        _check_tuple(self, "seeds", item_type=int)
        if not self.sim_tasks or not self.objectives or not self.seeds:
            raise ValueError("sim_tasks, objectives and seeds must not be empty")
        if min(self.seeds) < 0:
            raise ValueError(f"seeds must be >= 0, got {self.seeds}")
        for name in ("sim_demos", "real_demos", "eval_episodes", "eval_batch"):
            _positive(name, getattr(self, name))
        if min(self.sim_demos, self.real_demos) < 2:
            raise ValueError("sim_demos and real_demos must be >= 2 (a held-out split)")
        if self.real_obs not in ("low_dim", "image"):
            raise ValueError(f"real_obs must be 'low_dim' or 'image', got {self.real_obs!r}")
        if isinstance(self.real_encoder, Mapping):  # from to_dict (e.g. sent to a worker)
            object.__setattr__(self, "real_encoder", PretrainConfig(**self.real_encoder))
        if self.real_encoder is not None and (
                not isinstance(self.real_encoder, PretrainConfig) or self.real_obs != "image"):
            raise ValueError(f"real_encoder must be a pretrain.PretrainConfig with "
                             f"real_obs='image', got {self.real_encoder!r}, {self.real_obs!r}")
        if self.train_preset not in cfgs.TRAIN:
            raise ValueError(f"unknown train_preset {self.train_preset!r}; "
                             f"known: {sorted(cfgs.TRAIN)}")
        _check_tuple(self, "train_overrides")
        _check_tuple(self, "budget_overrides")
        _check_tuple(self, "real_train_overrides")
        real = cfgs.override(cfgs.TRAIN[self.train_preset],  # validates them
                             self.train_overrides + self.real_train_overrides
                             + self.budget_overrides)
        if self.real_encoder is not None and real.image_encoder:
            raise ValueError("real_encoder (policies on the frozen encoder's features) and an "
                             "image_encoder override (the end-to-end CNN) are two designs; "
                             "pick one")
        _check_tuple(self, "step_counts", item_type=int)
        if not self.step_counts or min(self.step_counts) < 1:
            raise ValueError(f"step_counts must be integers >= 1, got {self.step_counts}")
        for name in ("alphas", "success_alphas"):
            _check_tuple(self, name, item_type=float)
            if any(not 0 < a < 1 for a in getattr(self, name)):
                raise ValueError(f"{name} must lie in (0, 1), got {getattr(self, name)}")
        if samplers.DEFAULT_ALPHA not in self.alphas:
            raise ValueError(f"alphas must contain the default {samplers.DEFAULT_ALPHA}")
        _check_tuple(self, "success_tasks", self.sim_tasks)
        if not isinstance(self.knobs, Mapping):
            raise TypeError(f"knobs must be a mapping task -> knobs, got {self.knobs!r}")
        for task, kn in self.knobs.items():
            if task not in (*self.sim_tasks, *self.real_tasks):
                raise ValueError(f"knobs for {task!r}, which is not a task of the profile")
            envs.check_knobs(task, kn)
        object.__setattr__(self, "knobs", MappingProxyType(
            {t: MappingProxyType(dict(k)) for t, k in self.knobs.items() if k}))
        if self.film_time_limit is not None and (
                isinstance(self.film_time_limit, bool)
                or not isinstance(self.film_time_limit, int | float) or self.film_time_limit <= 0):
            raise ValueError(f"film_time_limit must be a positive number of seconds or None, "
                             f"got {self.film_time_limit!r}")
        low, high = self.calibration_range
        if not 0 <= low < high <= 1:
            raise ValueError(f"calibration_range must be 0 <= low < high <= 1, got "
                             f"{self.calibration_range}")

    @property
    def tasks(self) -> tuple[str, ...]:
        return self.sim_tasks + self.real_tasks

    def objectives_of(self, task: str) -> tuple[str, ...]:
        return self.real_objectives if task in self.real_tasks else self.objectives

    def train_overrides_of(self, task: str) -> tuple[str, ...]:
        """The ``config.override`` assignments of ``task``'s runs, in the order applied."""
        real = self.real_train_overrides if task in self.real_tasks else ()
        return self.train_overrides + real + self.budget_overrides

    @property
    def film_knobs(self) -> dict:
        """Task knobs of the films on top of the task's (``films``)."""
        return {} if self.film_time_limit is None else {"time_limit": self.film_time_limit}

    def demos_of(self, task: str) -> int:
        return self.real_demos if task in self.real_tasks else self.sim_demos

    def obs_of(self, task: str) -> str:
        return self.real_obs if task in self.real_tasks else "low_dim"

    def check_task(self, task: str) -> None:
        """``ValueError`` unless ``task`` is a task of this profile."""
        if task not in self.tasks:
            raise ValueError(f"unknown task {task!r} for profile {self.name!r}; "
                             f"known: {', '.join(self.tasks)}")

    def uses_encoder(self, task: str) -> bool:
        """Whether ``task``'s policies see the cameras through the frozen pretrained encoder."""
        return self.real_encoder is not None and task in self.real_tasks

    def knobs_of(self, task: str) -> dict:
        return dict(self.knobs.get(task, {}))

    def to_dict(self) -> dict:
        """JSON-able dict (recorded with every result of the profile)."""
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        d["knobs"] = {t: dict(k) for t, k in self.knobs.items()}
        d["real_encoder"] = None if self.real_encoder is None else self.real_encoder.to_dict()
        return json.loads(json.dumps(d))


# the Table 1 design of both profiles (issue 14): every camera through a small end-to-end CNN
_TABLE1_CNN = ('image_encoder={"channels": [8, 16, 32], "strides": [2, 2, 2], '
               '"num_keypoints": 16, "feature_dim": 32}',)
_ALPHAS = (0.02, 0.05, 0.08, 0.1, 0.12, 0.15, 0.18, 0.2, 0.22, 0.25, 0.3, 0.4, 0.5, 0.7)
PROFILES: dict[str, ReproProfile] = {
    "smoke": ReproProfile(
        name="smoke", sim_tasks=SIM_TASKS, real_tasks=REAL_TASKS, objectives=OBJECTIVES,
        real_objectives=("meanflow", "ddpm"), seeds=(0, 1), sim_demos=4, real_demos=3,
        real_obs="image", train_preset="smoke",
        train_overrides=("train_steps=100", "log_every=25", "val_every=50", "ckpt_every=50"),
        eval_episodes=2, eval_batch=2, step_counts=(1, 2, 16), alphas=(0.05, 0.15, 0.3, 0.7),
        success_alphas=(0.05, 0.15, 0.5), success_tasks=("lift", "square"),
        real_train_overrides=_TABLE1_CNN,  # the full profile's design (its preset: batch 64)
        film_time_limit=4.0),
    "full": ReproProfile(
        name="full", sim_tasks=SIM_TASKS, real_tasks=REAL_TASKS, objectives=OBJECTIVES,
        # three training seeds for every method and task (issue 18: the release run), the
        # same seeds for all; smoke's two prove the across-seed paths in CI
        real_objectives=("meanflow", "ddpm"), seeds=(0, 1, 2), sim_demos=200, real_demos=300,
        real_obs="image", train_preset="full",
        # the budget moved for every method and task (issue 13 item 5, chosen on Diffusion
        # Policy's calibration runs only): at 5,000 steps its DDIM-16 validation loss was still
        # falling on transport (0.0309 -> 0.0222 at 10,000), square and lift, and its failures
        # spread over phases; success on the calibration seeds went 27 -> 72% (transport),
        # 28 -> 38% (can), 2 -> 6% (square), 80 -> 82% (lift). 10,000 steps fit the release
        # run's ~6 h on this 2-core machine (48 simulated runs of ~7 min with 2 workers).
        train_overrides=("train_steps=10000",),
        eval_episodes=100, eval_batch=50, step_counts=(1, 2, 4, 8, 16, 32), alphas=_ALPHAS,
        success_alphas=(0.05, 0.1, 0.15, 0.2, 0.3, 0.5), success_tasks=("lift", "can"),
        # calibration (issue 13; results/calibration.csv and calibration_failures.csv,
        # Diffusion Policy DDIM-16 only, 100 episodes on the calibration seeds; each task's
        # docstring has the attempts and their failure modes), at 10,000 steps: lift 82% at
        # the defaults and transport 72% with the knobs below, in range; can 44% [35, 54]
        # (its interval not inside the range) and square 6% at their closest settings (a
        # dwell before closing, robosuite's rate-limited binary gripper, a 4 cm bar / 4 cm
        # handle, 4 mm clearance, 30 s limits, robosuite's can-in-bin success test): the
        # claims table treats those two as uncalibrated. The success-rate alpha ablation
        # runs where the baseline is above the floor: lift and can.
        knobs={"can": {"can_radius": 0.02, "time_limit": 30.0, "grasp_dwell": 0.4,
                       "binary_grip": True, "grip_steps": 8,
                       "upright_tol": 3.1416},  # any tilt: robosuite's in-the-bin test
               "square": {"clearance": 0.004, "handle_half_height": 0.02, "grasp_dwell": 0.4,
                          "binary_grip": True, "grip_steps": 8},
               "transport": {"bar_half": (0.09, 0.02, 0.02), "time_limit": 30.0,
                             "grasp_dwell": 0.4, "binary_grip": True, "grip_steps": 8},
               # calibrated (issue 14, Diffusion Policy DDIM-16 on the end-to-end CNN, 20,000
               # steps, calibration seeds): 78% [69, 85] (43% at 10,000 steps; on the earlier
               # frozen keypoints 56%, 20% at the defaults, 27% at 25 mm alone)
               "fabric_fold": {"attach_radius": 0.025, "binary_grip": True},
               # calibrated (issue 14, as fabric_fold): 74% [65, 82] with the simulated tasks'
               # gripper recipe, a (0.05, 0.09) m workspace, a 4 cm cube and the place judged
               # once the block rests released on the plate (clearance=None); 32% with the
               # withdrawal test and a (0.07, 0.12) m workspace, 35% with the workspace and
               # cube below, whose failures had mostly released the block and then hovered
               "pick_place_color": {"binary_grip": True, "grip_steps": 8, "grasp_dwell": 0.4,
                                    "time_limit": 30.0, "xy_range": (0.05, 0.09),
                                    "min_separation": 0.12, "block_half_height": 0.02,
                                    "clearance": None}},
        # real-robot stand-ins (issue 14): both policies see every camera through a small
        # end-to-end CNN (Diffusion Policy's random crop 84 -> 76, three stride-2 convs 8-16-32
        # wide, 16 spatial-softmax keypoints per camera) + proprioception, at batch 64 for
        # 20,000 steps (both methods alike): 0.15-0.25 s a step beside a second job on this
        # 2-core CPU (an AMD EPYC; ~0.1 s idle for two cameras). Calibration (calibration
        # seeds, DP DDIM-16 only, 100 episodes): at 10,000 steps pick_place_color 23%
        # [16, 32] (19% [13, 28] on the wrist camera alone), fabric_fold 43% [34, 53] (15%
        # [9, 23] on its two wrist cameras); at 20,000 steps fabric_fold 78% [69, 85], in the
        # range, and pick_place_color 32% [24, 42], not yet (25 never grasped, 20 timed out
        # holding the block, 20 on the plate but not placed). The frozen self-supervised encoder
        # (``real_encoder=PretrainConfig()`` without the CNN override, still built and
        # tested) did not calibrate: on its pretrained keypoints fabric_fold 20% at 10,000
        # steps, 27% with a 25 mm attachment radius, 56% [46, 65] with robosuite's binary
        # grip as well (the knobs above); pick_place_color 3-5% at every setting tried, 2%
        # at the knobs above, where the privileged low-dim state reaches 61%. On the trunk's
        # maps through a learnt head (5526cc8): at batch 64 pick_place_color 0%, fabric_fold
        # 12%; at batch 256 pick_place_color 4%; with a one-cell random shift of the maps
        # (feature_shift=1) pick_place_color 5%, fabric_fold 30%
        real_train_overrides=(*_TABLE1_CNN, "batch_size=64", "train_steps=20000")),
}


def get_profile(profile: str | ReproProfile) -> ReproProfile:
    """A profile by name (or the profile itself)."""
    if isinstance(profile, ReproProfile):
        return profile
    if profile not in PROFILES:
        raise ValueError(f"unknown profile {profile!r}; known: {', '.join(PROFILES)}")
    return PROFILES[profile]


def with_train_overrides(profile: ReproProfile, assignments) -> ReproProfile:
    """A copy of ``profile`` with ``config.override`` assignments (``"train_steps=10000"``)
    added to its ``budget_overrides``: a calibration attempt at another budget (issue 13: the
    budget moves for every method at once, chosen from Diffusion Policy's runs only)."""
    assignments = tuple(assignments)
    if not assignments:
        return profile
    return dataclasses.replace(profile, budget_overrides=profile.budget_overrides + assignments)


def with_knobs(profile: ReproProfile, assignments) -> ReproProfile:
    """A copy of ``profile`` with ``"task.knob=value"`` knob overrides (values parsed as JSON
    when they parse, e.g. ``square.clearance=0.004``, ``square.nut_x_range=[-0.15, -0.1]``)."""
    knobs = {t: dict(k) for t, k in profile.knobs.items()}
    for item in assignments:
        key, value = parse_assignment(item, "TASK.KNOB=VALUE")
        task, dot, name = key.partition(".")
        if not dot or not task or not name:
            raise ValueError(f"expected TASK.KNOB=VALUE, got {item!r}")
        knobs.setdefault(task, {})[name] = tuple(value) if isinstance(value, list) else value
    return dataclasses.replace(profile, knobs=knobs) if assignments else profile
