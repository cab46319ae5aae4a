"""Rerun recordings of a policy rollout or of one demonstration, written headlessly to ``.rrd``.

    paper-repro viz-rollout --policy ckpt/ --task lift --seed 0 --out lift.rrd
    paper-repro viz-dataset --dataset data/lift.hdf5 --episode 0 --out demo0.rrd
    rerun lift.rrd                                   # open in the viewer

Every step of the episode is logged on the sequence timeline ``step``: step ``s`` holds the
observation seen before action ``s`` and that action (the last observation is at step
``T``). Entity paths (``i`` the gripper, from the ``robot<i>_eef_pos`` observation keys)::

    world                            view coordinates: right-handed, z up (static)
    world/robot<i>/eef               Points3D  end-effector position
    world/robot<i>/eef_path          LineStrips3D  end-effector positions up to this step
    world/robot<i>/target            Points3D  commanded target, action (x, y, z)
    world/object                     Points3D  object position, ``obs["object"][:3]``
    world/object_path                LineStrips3D  object positions up to this step
    world/chunk/<stage>              LineStrips3D  (rollout) one strip per gripper: the
                                     predicted chunk's eef (x, y, z) over the horizon after
                                     each sampler stage, logged at the step it was predicted
    cameras/<camera>                 Image  every ``<camera>_image`` observation
    plots/action/robot<i>            Scalars  action (x, y, z, yaw, grip); ``plots/action/all``
                                     when the actions are not 5 per gripper (no 3D targets)
    plots/gripper/robot<i>/command   Scalars  grip command (0 open, 1 closed)
    plots/gripper/robot<i>/fingers   Scalars  finger joint positions (m)
    plots/reward                     Scalars  reward after the step's action
    plots/success                    Scalars  (rollout) ``env.is_success()`` after it
    plots/latency_ms                 Scalars  (rollout) wall time of each chunk prediction
                                     (``predict_action_chunk``, tracing included)
    plots/refine_shift_m             Scalars  (rollout, HybridFlow) mean eef distance
                                     between ``x_coarse`` and ``x_final`` over the chunk
    log                              TextLog  episode and chunk events

``<stage>`` is ``x_coarse``, ``z_refine``, ``x_final`` for HybridFlow (Global Jump, ReNoise,
Local Refine) and ``state_1`` .. ``state_K`` (the state after each of the K steps, its label
such as ``t=0.5`` on the strip) for the other samplers. Chunk states are in raw action units
(``Policy.predict_action_chunk(return_intermediates=True)``), so the Global Jump and its
Local Refine can be compared against the executed path in the same 3D view.

The recording carries a blueprint (3D view, one image view per camera, time series of
actions, gripper and latency, the text log). ``rerun`` (``pip install rerun-sdk``) is
imported only when a recording is made, so the core package never needs it.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
from collections.abc import Iterator, Mapping
from pathlib import Path

import h5py
import numpy as np
import torch

from paper_repro.core import commands, samplers
from paper_repro.core.config import TASK_NAMES, SamplingConfig
from paper_repro.core.data import _read_demo
from paper_repro.core.policy import Policy
from paper_repro.robot import envs
from paper_repro.runs.evaluate import resolve_policy
from paper_repro.runs.rollout import rollout_batch

APPLICATION_ID = "paper_repro"
TIMELINE = "step"
ACTION_NAMES = ("x", "y", "z", "yaw", "grip")  # one gripper's action
HYBRIDFLOW_STAGES = ("x_coarse", "z_refine", "x_final")
STAGE_COLORS = {"x_coarse": (230, 80, 60), "z_refine": (240, 190, 40), "x_final": (40, 190, 90)}
EEF_COLOR, TARGET_COLOR, OBJECT_COLOR = (60, 120, 230), (150, 150, 150), (200, 40, 160)


def _import_rerun():
    """``(rerun, rerun.blueprint)``, or an ImportError that says what to install."""
    try:
        import rerun as rr
        import rerun.blueprint as rrb
    except ImportError as err:
        raise ImportError(
            "paper_repro.viz.rerun needs the rerun-sdk package: pip install rerun-sdk"
        ) from err
    return rr, rrb


def _check_int(name: str, value, low: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < low:
        raise ValueError(f"{name} must be an integer >= {low}, got {value!r}")


# ----------------------------------------------------------------------------- layout


def _grippers(obs: Mapping) -> list[str]:
    """``["robot0", ...]``: the grippers that have an ``robot<i>_eef_pos`` observation."""
    out = []
    while f"robot{len(out)}_eef_pos" in obs:
        out.append(f"robot{len(out)}")
    return out


def _cameras(obs: Mapping) -> list[str]:
    return [k[: -len("_image")] for k in obs if k.endswith("_image")]


def _blueprint(rrb, cameras, plots: list[str]):
    """3D scene over the camera images on the left; time series and the text log on the right."""
    left = [rrb.Spatial3DView(origin="world", name="scene")]
    if cameras:
        left.append(rrb.Horizontal(*[rrb.Spatial2DView(origin=f"cameras/{c}", name=c)
                                     for c in cameras]))
    right = [rrb.TimeSeriesView(origin=f"plots/{p}", name=p) for p in plots]
    right.append(rrb.TextLogView(origin="log", name="log"))
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(*left, row_shares=[3, 1][: len(left)]),
            rrb.Vertical(*right),
            column_shares=[3, 2],
        ),
        rrb.TimePanel(timeline=TIMELINE),
        collapse_panels=True,
    )


@contextlib.contextmanager
def _recording(out, name: str, blueprint) -> Iterator:
    """A RecordingStream saving to ``out``; the file is complete on exit, removed on error."""
    rr, _ = _import_rerun()
    out = Path(out)
    if out.is_dir():
        raise ValueError(f"out must be a file path, got the directory {out}")
    out.parent.mkdir(parents=True, exist_ok=True)
    rec = rr.RecordingStream(APPLICATION_ID)
    rec.save(out, default_blueprint=blueprint)
    rec.send_recording_name(name)
    try:
        rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        rec.set_time(TIMELINE, sequence=0)
        yield rec
    except BaseException:
        rec.disconnect()
        out.unlink(missing_ok=True)
        raise
    rec.flush()
    rec.disconnect()


class _StepLogger:
    """Logs observations and actions of one episode, shared by rollouts and demonstrations."""

    def __init__(self, rec, rr, first_obs: Mapping, action_dim: int):
        self.rec, self.rr = rec, rr
        self.grippers = _grippers(first_obs)
        self.per_gripper = bool(self.grippers) and action_dim == 5 * len(self.grippers)
        self.paths = {g: [] for g in self.grippers}
        self.object_path: list[np.ndarray] = []
        if self.per_gripper:
            for g in self.grippers:
                rec.log(f"plots/action/{g}", rr.SeriesLines(names=list(ACTION_NAMES)),
                        static=True)
        else:
            names = [f"a{j}" for j in range(action_dim)]
            rec.log("plots/action/all", rr.SeriesLines(names=names), static=True)

    def observation(self, step: int, obs: Mapping) -> None:
        rr, rec = self.rr, self.rec
        rec.set_time(TIMELINE, sequence=step)
        for cam in _cameras(obs):
            rec.log(f"cameras/{cam}", rr.Image(np.asarray(obs[f"{cam}_image"])))
        for g, path in self.paths.items():
            path.append(np.asarray(obs[f"{g}_eef_pos"], np.float32)[:3])
            rec.log(f"world/{g}/eef", rr.Points3D(path[-1:], colors=EEF_COLOR, radii=0.008))
            rec.log(f"world/{g}/eef_path", rr.LineStrips3D([np.stack(path)], colors=EEF_COLOR))
            if f"{g}_gripper_qpos" in obs:
                rec.log(f"plots/gripper/{g}/fingers",
                        rr.Scalars(np.asarray(obs[f"{g}_gripper_qpos"], np.float64)))
        if "object" in obs:
            self.object_path.append(np.asarray(obs["object"], np.float32)[:3])
            rec.log("world/object", rr.Points3D(self.object_path[-1:], colors=OBJECT_COLOR,
                                                radii=0.012))
            rec.log("world/object_path", rr.LineStrips3D([np.stack(self.object_path)],
                                                         colors=OBJECT_COLOR))

    def action(self, step: int, action: np.ndarray, reward: float | None) -> None:
        rr, rec = self.rr, self.rec
        rec.set_time(TIMELINE, sequence=step)
        action = np.asarray(action, np.float64)
        if self.per_gripper:
            for i, g in enumerate(self.grippers):
                a = action[5 * i: 5 * i + 5]
                rec.log(f"plots/action/{g}", rr.Scalars(a))
                rec.log(f"plots/gripper/{g}/command", rr.Scalars(a[4]))
                rec.log(f"world/{g}/target", rr.Points3D([a[:3]], colors=TARGET_COLOR,
                                                          radii=0.005))
        else:
            rec.log("plots/action/all", rr.Scalars(action))
        if reward is not None:
            rec.log("plots/reward", rr.Scalars(float(reward)))


# ----------------------------------------------------------------------------- rollout


def record_rollout(policy, task: str, seed: int, out: str | os.PathLike, *,
                   sampling=None, max_steps: int | None = None) -> dict:
    """Run one episode of ``policy`` on ``task`` and save a rerun recording to ``out``.

    The environment renders every camera (``obs="image"``) whatever the policy observes. The
    episode is ``rollout.rollout_batch`` on one environment; every chunk prediction is timed
    and its intermediate sampler states go to ``world/chunk/<stage>`` (see the module
    docstring).

    Args:
        policy: a ``paper_repro.core.policy.Policy`` whose ``action_dim`` and observation keys fit
            ``task``.
        task: one of ``envs.TASKS``.
        seed: evaluation episode index: the episode seed is ``envs.EVAL_SEED_OFFSET + seed``,
            the noise generator is seeded with ``seed``.
        out: the ``.rrd`` file to write (parent directories are created).
        sampling: a ``config.SamplingConfig`` (``None``: the policy's).
        max_steps: stop after this many steps (default: the task's time limit).

    Returns:
        ``{"path", "task", "seed", "steps", "success", "sampler", "chunks",
        "latency_ms_mean", "stages"}`` (``stages``: the traced state labels of a chunk).

    Raises:
        ValueError: bad arguments, or a policy that does not fit the task.
    """
    rr, rrb = _import_rerun()
    _check_int("seed", seed, 0)
    if max_steps is not None:
        _check_int("max_steps", max_steps, 1)
    sampling = policy.resolve(sampling)
    sampler = sampling.sampler
    env = envs.make(task, obs="image")
    with contextlib.closing(env):
        env_dim = env.action_spec().shape[0]
        if policy.action_dim != env_dim:
            raise ValueError(f"the policy has action_dim {policy.action_dim}, task {task!r} "
                             f"has {env_dim}")
        first = env.reset(seed=envs.EVAL_SEED_OFFSET + seed).observation
        missing = [k for k in policy.obs_shapes if k not in first]
        if missing:
            raise ValueError(f"task {task!r} does not observe the policy's keys {missing}")
        plots = ["action", "gripper", "success", "latency_ms"]
        plots += ["refine_shift_m"] if sampler == "hybridflow" else []
        name = f"{task} seed {seed} ({sampler})"
        with _recording(out, name, _blueprint(rrb, _cameras(first), plots)) as rec:
            rec.log("log", rr.TextLog(f"{name}: episode seed {envs.EVAL_SEED_OFFSET + seed}, "
                                      f"n_action_steps {policy.n_action_steps}"))
            log = _StepLogger(rec, rr, first, env_dim)
            grippers = log.grippers if log.per_gripper else []
            chunks: list[tuple[float, dict]] = []
            latest = [first]

            def on_step(t, before, actions, after, chunk):
                log.observation(t, before[0])
                latest[0] = after[0].observation
                if chunk is not None:
                    chunks.append(chunk)
                    _log_chunk(rec, rr, grippers, sampler, *chunk)
                log.action(t, actions[0], after[0].reward)
                rec.log("plots/success", rr.Scalars(float(env.is_success())))

            generator = torch.Generator(device=policy.device).manual_seed(seed)
            result, = rollout_batch(policy, [env], [envs.EVAL_SEED_OFFSET + seed], generator,
                                    sampling, on_step, max_steps)
            step, success = result["episode_length"], bool(result["success"])
            log.observation(step, latest[0])
            rec.log("log", rr.TextLog(f"{'success' if success else 'failure'} after {step} steps",
                                      level=rr.TextLogLevel.INFO if success
                                      else rr.TextLogLevel.WARN))
    latencies = [1e3 * t for t, _ in chunks]
    return {"path": str(out), "task": task, "seed": seed, "steps": step, "success": success,
            "sampler": sampler, "chunks": len(chunks),
            "latency_ms_mean": float(np.mean(latencies)) if latencies else None,
            "stages": list(chunks[0][1]) if chunks else []}


def _log_chunk(rec, rr, grippers: list[str], sampler: str, latency: float, states: dict) -> None:
    """Log one prediction (at the current step): latency, and each intermediate state as
    strips (``states``: label -> ``(N, H, Da)`` raw-unit chunk state)."""
    rec.log("plots/latency_ms", rr.Scalars(1e3 * latency))
    rec.log("log", rr.TextLog(f"chunk predicted in {1e3 * latency:.1f} ms ({sampler})"))
    if not grippers:  # actions are not (x, y, z, yaw, grip) per gripper: nothing to draw
        return
    xyz = {label: z[0].cpu().numpy().reshape(z.shape[1], len(grippers), 5)[..., :3]
           for label, z in states.items()}  # label -> (H, grippers, 3)
    for k, (label, states) in enumerate(xyz.items(), start=1):
        stage = label if sampler == "hybridflow" else f"state_{k}"
        color = STAGE_COLORS.get(stage, _ramp(k / len(xyz)))
        rec.log(f"world/chunk/{stage}", rr.LineStrips3D(
            [states[:, i] for i in range(len(grippers))], colors=color, radii=0.002,
            labels=[f"{label} {g}" for g in grippers]))
    if sampler == "hybridflow":
        shift = np.linalg.norm(xyz["x_final"] - xyz["x_coarse"], axis=-1).mean()
        rec.log("plots/refine_shift_m", rr.Scalars(float(shift)))


def _ramp(s: float) -> tuple[int, int, int]:
    """Red (first state) to green (last) for samplers with K states."""
    start, end = np.array(STAGE_COLORS["x_coarse"]), np.array(STAGE_COLORS["x_final"])
    return tuple(int(c) for c in np.round(start + s * (end - start)))


# ----------------------------------------------------------------------------- dataset


def record_dataset_episode(path: str | os.PathLike, episode: int,
                           out: str | os.PathLike) -> dict:
    """Save demonstration ``data/demo_<episode>`` of a robomimic-layout HDF5 file to ``out``.

    Logs every camera image, the actions as scalars over time, the rewards, the finger
    positions and the end-effector and object trajectories in 3D (module docstring layout).

    Returns:
        ``{"path", "dataset", "episode", "steps", "task"}`` (``task`` from the file's
        ``env_args``, ``None`` if absent).

    Raises:
        FileNotFoundError: no such file; ValueError: not HDF5, or no such demo.
    """
    rr, rrb = _import_rerun()
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"demonstration file not found: {path}")
    if not h5py.is_hdf5(path):
        raise ValueError(f"not an HDF5 file: {path}")
    _check_int("episode", episode, 0)
    name = f"demo_{episode}"
    with h5py.File(path, "r") as f:
        data = f.get("data")
        if not isinstance(data, h5py.Group) or name not in data:
            n = sum(k.startswith("demo_") for k in data) if isinstance(data, h5py.Group) else 0
            raise ValueError(f"{path} has no data/{name} ({n} demos in the file)")
        demo = _read_demo(data[name], name, sorted(data[name]["obs"]), path)
        task = json.loads(data.attrs["env_args"]).get("env_name") if "env_args" in data.attrs \
            else None
    obs, actions = demo["obs"], demo["actions"]
    rewards = demo.get("rewards")
    first = {k: v[0] for k, v in obs.items()}
    title = f"{task or Path(path).stem} {name}"
    with _recording(out, title, _blueprint(rrb, _cameras(first), ["action", "gripper",
                                                                  "reward"])) as rec:
        log = _StepLogger(rec, rr, first, actions.shape[1])
        rec.log("log", rr.TextLog(f"{title}: {len(actions)} steps from {path}"))
        for s in range(len(actions)):
            log.observation(s, {k: v[s] for k, v in obs.items()})
            log.action(s, actions[s], None if rewards is None else rewards[s])
    return {"path": str(out), "dataset": path, "episode": episode, "steps": len(actions),
            "task": task}


# ----------------------------------------------------------------------------- CLI


def add_parser(subparsers) -> None:
    """Register ``paper-repro viz-rollout`` and ``paper-repro viz-dataset``."""
    p = subparsers.add_parser(
        "viz-rollout", help=commands.COMMANDS["viz-rollout"][1], formatter_class=commands.FORMATTER,
        description=commands.describe(
            record_rollout.__doc__.splitlines()[0], "The recording shows every camera, the "
            "end-effector and object paths in 3D, actions, gripper, success and latency, and "
            "each predicted chunk's sampler stages (HybridFlow: x_coarse, z_refine, x_final)."),
        epilog=commands.examples(
            "paper-repro viz-rollout --policy runs/lift/meanflow/0 --out lift.rrd",
            "paper-repro viz-rollout --policy runs/lift/ddpm/0/policy --task lift "
            "--sampler ddim --steps 16 \\\n    --seed 3 --out lift_dp.rrd",
            "rerun lift.rrd                  # open it in the viewer"))
    p.add_argument("--policy", required=True,
                   help="training run directory (uses its policy/ and task) or a policy "
                        "directory (then give --task)")
    p.add_argument("--task", choices=TASK_NAMES, metavar="TASK",
                   help="task (default: the training run's): %(choices)s")
    p.add_argument("--seed", type=int, default=0, help="evaluation episode index (default 0)")
    p.add_argument("--out", required=True, help="output .rrd file")
    p.add_argument("--sampler", choices=sorted(samplers.SAMPLERS),
                   help="override the policy's sampler")
    p.add_argument("--steps", type=int, help="override the sampler's steps")
    p.add_argument("--alpha", type=float, help="override HybridFlow's ReNoise ratio t_refine")
    p.add_argument("--refine", choices=samplers.REFINE_MODES,
                   help="override HybridFlow's Local Refine mode")
    p.add_argument("--max-steps", type=int, help="stop after this many steps")
    p.add_argument("--device", default="cpu", help="torch device of the policy (default cpu)")
    p.set_defaults(func=_main_rollout, out_kind="file")
    p = subparsers.add_parser(
        "viz-dataset", help=commands.COMMANDS["viz-dataset"][1], formatter_class=commands.FORMATTER,
        description=commands.describe(record_dataset_episode.__doc__.splitlines()[0]),
        epilog=commands.examples(
            "paper-repro viz-dataset --dataset data/lift.hdf5 --episode 0 --out demo0.rrd",
            "rerun demo0.rrd"))
    p.add_argument("--dataset", required=True, help="robomimic-layout .hdf5 file")
    p.add_argument("--episode", type=int, default=0, help="demo index: data/demo_<I> (default 0)")
    p.add_argument("--out", required=True, help="output .rrd file")
    p.set_defaults(func=_main_dataset, out_kind="file")


def _main_rollout(args: argparse.Namespace) -> int:
    policy_dir, task = resolve_policy(args.policy, args.task)  # run or policy directory
    policy = Policy.load(policy_dir, device=args.device)
    own = policy.sampling  # flags override the policy's saved sampling, field by field
    sampling = SamplingConfig(args.sampler, args.steps,
                              own.alpha if args.alpha is None else args.alpha,
                              args.refine or own.refine)
    info = record_rollout(policy, task, args.seed, args.out, sampling=sampling,
                          max_steps=args.max_steps)
    latency = info["latency_ms_mean"]
    print(f"{info['task']} seed {info['seed']}: {'success' if info['success'] else 'failure'} "
          f"in {info['steps']} steps, {info['chunks']} chunks ({info['sampler']}"
          + (f", {latency:.1f} ms each" if latency is not None else "")
          + f") -> {info['path']}\nopen with: rerun {info['path']}")
    return 0


def _main_dataset(args: argparse.Namespace) -> int:
    info = record_dataset_episode(args.dataset, args.episode, args.out)
    print(f"{info['task'] or info['dataset']} demo_{info['episode']}: {info['steps']} steps "
          f"-> {info['path']}\nopen with: rerun {info['path']}")
    return 0
