"""Rollout videos: the agentview camera with the wrist camera(s) beside it, step and success
overlaid, written as GIF (Pillow) or MP4 (imageio-ffmpeg, optional).

    paper-repro eval --policy runs/lift/meanflow/0 --out lift_hf.csv --videos 4
        # -> lift_hf_videos/episode_000.gif ... episode_003.gif + videos.json
    paper-repro gallery --out figures/gallery     # one scripted-expert GIF per task

    from paper_repro.runs import video
    video.record_policy(policy, cfgs.EvalConfig(task="lift", episodes=2), "videos/")
    video.record_episode(policy, "lift", seed=0, path="lift0.gif")  # as viz-rollout runs it
    video.record_expert("lift", "lift.gif", seed=0)

A frame is one ``(BAR + size, n_cameras * size, 3)`` uint8 image: a bar with the control step
``t``, the time ``t / CONTROL_HZ``, "success" once the task reports it (reward 1; the bar
turns green) and the task, above ``agentview`` and then each ``<robot>_eye_in_hand`` camera
at ``size`` px. Frame 0 is the state after reset; frame ``t`` the state after control step
``t``. ``every = k`` keeps
every k-th step (and always the last) and plays at ``CONTROL_HZ / k`` frames per second, so
a video runs in real time.

Writers, by the file's suffix: ``.gif`` uses Pillow (already a matplotlib dependency), one
shared 64-colour palette, no dither, byte-stable; ``.mp4`` uses imageio-ffmpeg (H.264, CRF
28; a 68 MB wheel with its own ffmpeg binary, optional at run time). Measured by
``benchmarks/bench_video.py`` on one scripted episode per task (43-154 steps) at the
defaults (128 px per camera, every 2nd step: 23-78 frames of 144 x 256 or 144 x 384 px) on
this 2-core CPU: rendering with the overlay 0.11-0.53 s an episode; GIF 0.05-0.11 s and
119-636 kB; MP4 0.12-0.25 s and 11-36 kB. GIF is the default: it needs nothing more and plays
inline in a README, a notebook and a browser; MP4 is 10-20x smaller for many episodes. The
gallery uses 96 px and every 3rd step (62-295 kB a task).

The policy path is built on ``rollout.rollout_batch``'s ``on_step`` hook, so a video shows
exactly an evaluated episode.
"""

from __future__ import annotations

import argparse
import io as _io
import json
import os
from pathlib import Path

import mujoco
import numpy as np
import torch
from PIL import Image, ImageDraw

from paper_repro.core import provenance, rng
from paper_repro.core.data import is_image_key
from paper_repro.core.io import atomic_write
from paper_repro.robot import envs
from paper_repro.robot.envs import CONTROL_HZ
from paper_repro.runs.rollout import rollout_batch

BAR = 16  # px, the text bar above the cameras
FORMATS = ("gif", "mp4")
GIF_COLORS = 64  # palette size of a GIF (shared by all its frames)
DEFAULT_SIZE = 128  # px per camera
DEFAULT_EVERY = 2  # keep every 2nd control step: 10 frames per second at 20 Hz


def _check(name: str, value, low: int, high: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or not low <= value <= high:
        raise ValueError(f"{name} must be an integer in [{low}, {high}], got {value!r}")


def _format(path: Path) -> str:
    fmt = path.suffix.lower().lstrip(".")
    if fmt not in FORMATS:
        raise ValueError(f"video path must end in .gif or .mp4, got {path}")
    return fmt


# ----------------------------------------------------------------------------- frames


def overlay(image: np.ndarray, text: str, success: bool) -> np.ndarray:
    """``image`` (H, W, 3) uint8 with a ``BAR`` px bar above it carrying ``text`` (green
    when ``success``): ``(BAR + H, W, 3)`` uint8."""
    bar = Image.new("RGB", (image.shape[1], BAR), (30, 120, 50) if success else (25, 25, 25))
    ImageDraw.Draw(bar).text((4, 2), text, fill=(255, 255, 255))
    return np.concatenate([np.asarray(bar), image], axis=0)


class EpisodeVideo:
    """Frames of one episode of one environment, rendered with its own MuJoCo renderer.

    Args:
        env: a task environment (``envs.make``).
        path: the ``.gif`` or ``.mp4`` file to write on ``close``.
        size: camera frame side in px (16-480).
        every: keep every ``every``-th control step (>= 1).
    """

    def __init__(self, env, path: str | os.PathLike, size: int = DEFAULT_SIZE,
                 every: int = DEFAULT_EVERY):
        _check("size", size, 16, 480)
        _check("every", every, 1, 1000)
        self.env, self.path, self.size, self.every = env, Path(path), size, every
        self.fmt = _format(self.path)
        self.frames: list[np.ndarray] = []
        self.success, self.steps, self.done = False, 0, False
        self._renderer = mujoco.Renderer(env.model, size, size)

    def capture(self, step: int, success: bool, last: bool = False) -> None:
        """Record the environment's current state as control step ``step``."""
        if self.done:
            return
        self.success, self.steps = self.success or bool(success), step
        self.done = bool(last)
        if step % self.every and not last:
            return
        views = []
        for cam in self.env.cameras:
            self._renderer.update_scene(self.env.data, camera=cam)
            views.append(self._renderer.render())

        text = (f"step {step}  t={step / CONTROL_HZ:.2f}s" + ("  success" if self.success else "")
                + f"  {self.env.name}")  # the task name last: narrow frames cut it first
        self.frames.append(overlay(np.concatenate(views, axis=1), text, self.success))

    def close(self) -> dict:
        """Write the video (atomically); returns ``{"path", "frames", "steps", "success",
        "bytes", "fps"}``."""
        self._renderer.close()
        fps = self.fps
        write_video(self.path, self.frames, fps)
        return {"path": str(self.path), "frames": len(self.frames), "steps": self.steps,
                "success": self.success, "bytes": self.path.stat().st_size, "fps": fps}

    @property
    def fps(self) -> float:
        return CONTROL_HZ / self.every


# ----------------------------------------------------------------------------- writers


def write_video(path: str | os.PathLike, frames: list[np.ndarray], fps: float) -> Path:
    """Write ``frames`` (each ``(H, W, 3)`` uint8, all one shape) as a GIF or MP4 (by the
    suffix of ``path``), atomically."""
    path = Path(path)
    fmt = _format(path)
    if not frames:
        raise ValueError(f"no frames to write to {path}")
    if len({f.shape for f in frames}) != 1 or frames[0].dtype != np.uint8:
        raise ValueError("frames must be uint8 arrays of one shape (H, W, 3)")
    if fmt == "gif":
        return atomic_write(path, gif_bytes(frames, fps))
    return _write_mp4(path, frames, fps)


def gif_bytes(frames: list[np.ndarray], fps: float) -> bytes:
    """An endlessly looping GIF of ``frames`` with one palette (``GIF_COLORS`` colours,
    median cut on a few sampled frames and the last, no dither): byte-stable for the same frames."""
    sample = [*frames[:: max(1, len(frames) // 8)][:8], frames[-1]]  # last: the success bar
    palette = Image.fromarray(np.concatenate(sample, axis=0)).quantize(
        GIF_COLORS, method=Image.Quantize.MEDIANCUT, dither=Image.Dither.NONE)
    images = [Image.fromarray(f).quantize(palette=palette, dither=Image.Dither.NONE)
              for f in frames]
    buf = _io.BytesIO()
    images[0].save(buf, format="GIF", save_all=True, append_images=images[1:], loop=0,
                   duration=round(1000 / fps), optimize=False)
    return buf.getvalue()


def _write_mp4(path: Path, frames: list[np.ndarray], fps: float) -> Path:
    try:
        import imageio_ffmpeg
    except ImportError as err:
        raise ImportError("MP4 videos need imageio-ffmpeg (pip install imageio-ffmpeg); "
                          "or write .gif (Pillow, installed)") from err
    h, w = frames[0].shape[:2]
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp-{os.getpid()}.mp4")
    try:
        writer = imageio_ffmpeg.write_frames(str(tmp), (w, h), fps=fps, codec="libx264",
                                             pix_fmt_out="yuv420p", macro_block_size=16,
                                             output_params=["-crf", "28"], quality=None)
        writer.send(None)
        for f in frames:
            writer.send(np.ascontiguousarray(f))
        writer.close()
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


# ----------------------------------------------------------------------------- rollouts


class BatchVideos:
    """``on_step`` hook of ``rollout.rollout_batch`` that films some episodes of a batch.

    Args:
        environments: the batch's environments (as passed to ``rollout_batch``).
        seeds: their episode seeds (each filmed env is reset with its seed once here, to
            render frame 0; ``rollout_batch`` resets it again to the same state).
        paths: ``{index in the batch: video path}`` of the episodes to film.
    """

    def __init__(self, environments: list, seeds: list[int], paths: dict[int, Path],
                 size: int = DEFAULT_SIZE, every: int = DEFAULT_EVERY):
        self.videos = {j: EpisodeVideo(environments[j], p, size, every) for j, p in paths.items()}
        for j, v in self.videos.items():
            environments[j].reset(seed=seeds[j])
            v.capture(0, False)

    def on_step(self, t, before, actions, after, chunk) -> None:
        for j, v in self.videos.items():
            v.capture(t + 1, after[j].reward == 1.0, after[j].last())

    def close(self) -> dict[int, dict]:
        """Write every video; ``{index in the batch: EpisodeVideo.close() info}``."""
        return {j: v.close() for j, v in self.videos.items()}


def video_path(out_dir: str | os.PathLike, episode: int, fmt: str = "gif") -> Path:
    """``<out_dir>/episode_<iii>.<fmt>``."""
    if fmt not in FORMATS:
        raise ValueError(f"video format must be one of {FORMATS}, got {fmt!r}")
    return Path(out_dir) / f"episode_{episode:03d}.{fmt}"


def record_policy(policy, cfg, out_dir: str | os.PathLike, videos: int | None = None,
                  fmt: str = "gif", size: int = DEFAULT_SIZE, every: int = DEFAULT_EVERY) -> list:
    """Film the first ``videos`` (default all) episodes of the evaluation ``cfg``
    (``config.EvalConfig``) of ``policy``: the same batches, seeds and noise as
    ``evaluate.evaluate``, so the videos show the evaluated episodes. Writes
    ``<out_dir>/episode_<i>.<fmt>`` and ``<out_dir>/videos.json``; returns the per-video info."""
    videos = cfg.episodes if videos is None else videos
    _check("videos", videos, 1, cfg.episodes)
    sampling = policy.resolve(cfg.sampling)
    obs = "image" if any(map(is_image_key, policy.obs_shapes)) else "low_dim"
    environments = [envs.make(cfg.task, obs=obs, **cfg.knobs)
                    for _ in range(min(cfg.batch_size, videos))]
    info = []
    try:
        for first in range(0, videos, cfg.batch_size):
            ids = list(range(first, min(first + cfg.batch_size, cfg.episodes)))
            seeds = [envs.SEED_BLOCKS[cfg.seed_block] + i for i in ids]
            filmed = {j: video_path(out_dir, i, fmt) for j, i in enumerate(ids) if i < videos}
            batch = _batch_envs(environments, len(ids), cfg, obs)
            rec = BatchVideos(batch, seeds, filmed, size, every)
            rollout_batch(policy, batch, seeds, rng.generator(cfg.seed, first), sampling,
                          on_step=rec.on_step)
            info += [r | {"episode": ids[j], "episode_seed": seeds[j]}
                     for j, r in rec.close().items()]
    finally:
        for env in environments:
            env.close()
    write_index(out_dir, info, task=cfg.task, knobs=json.dumps(cfg.knobs, sort_keys=True),
                objective=policy.objective, sampler=sampling.sampler, steps=sampling.steps,
                alpha=sampling.alpha, refine=sampling.refine, seed=cfg.seed,
                batch_size=cfg.batch_size, seed_block=cfg.seed_block)
    return info


def _batch_envs(environments: list, n: int, cfg, obs: str) -> list:
    """``n`` environments: the filmed ones first (``environments``), then fresh ones for the
    rest of the batch (they must be stepped too: the batch's noise depends on its size)."""
    while len(environments) < n:
        environments.append(envs.make(cfg.task, obs=obs, **cfg.knobs))
    return environments[:n]


def write_index(out_dir: str | os.PathLike, info: list[dict], **extra) -> Path:
    """``<out_dir>/videos.json``: one entry per video plus the provenance."""
    meta = provenance.collect(**extra)
    body = {"videos": info, "provenance": meta}
    return atomic_write(Path(out_dir) / "videos.json",
                        (json.dumps(body, indent=1, sort_keys=True, default=str) + "\n").encode())


def record_episode(policy, task: str, seed: int, path: str | os.PathLike, sampling=None,
                   size: int = DEFAULT_SIZE, every: int = DEFAULT_EVERY, **knobs) -> dict:
    """Film evaluation episode ``seed`` of ``policy`` alone, as ``viz.rerun.record_rollout``
    runs it (episode seed ``envs.EVAL_SEED_OFFSET + seed``, noise
    ``torch.Generator().manual_seed(seed)``, one environment, ``sampling`` or the policy's):
    the episode a rerun recording of the same seed shows. Writes ``path`` and its provenance
    ``<path>.json``; returns ``EpisodeVideo.close()``'s info plus ``task`` and ``seed``."""
    obs = "image" if any(map(is_image_key, policy.obs_shapes)) else "low_dim"
    env = envs.make(task, obs=obs, **knobs)
    try:
        episode_seed = envs.EVAL_SEED_OFFSET + seed
        rec = BatchVideos([env], [episode_seed], {0: Path(path)}, size, every)
        result = rollout_batch(policy, [env], [episode_seed],
                               torch.Generator().manual_seed(seed), sampling,
                               on_step=rec.on_step)[0]
        info = rec.close()[0] | {"task": task, "seed": seed, "episode_seed": episode_seed}
    finally:
        env.close()
    sampled = policy.resolve(sampling)
    meta = provenance.collect(objective=policy.objective, sampler=sampled.sampler,
                              steps=sampled.steps, alpha=sampled.alpha, refine=sampled.refine,
                              knobs=knobs, episode_length=result["episode_length"]) | info
    atomic_write(Path(path).with_suffix(".json"),
                 (json.dumps(meta, indent=1, sort_keys=True, default=str) + "\n").encode())
    return info


def record_expert(task: str, path: str | os.PathLike, seed: int = 0, size: int = DEFAULT_SIZE,
                  every: int = DEFAULT_EVERY, **knobs) -> dict:
    """Film one scripted-expert episode of ``task`` (episode seed ``seed``, expert seed
    ``[seed, 1]`` as in the demonstrations) to ``path``; returns ``EpisodeVideo.close()``'s
    info plus ``task`` and ``seed``."""
    env = envs.make(task, **knobs)
    try:
        video = EpisodeVideo(env, path, size, every)
        ts = env.reset(seed=seed)
        expert = envs.scripted_expert(env, seed=[seed, 1])
        video.capture(0, False)
        step = 0
        while not ts.last():
            ts = env.step(expert(ts))
            step += 1
            video.capture(step, ts.reward == 1.0, ts.last())
        return video.close() | {"task": task, "seed": seed}
    finally:
        env.close()


def gallery(out_dir: str | os.PathLike, tasks=None, seed: int = 0, size: int = 96,
            every: int = 3) -> list[dict]:
    """One scripted-expert GIF per task (``<out_dir>/<task>.gif`` + ``<task>.json``
    provenance sidecar): the README's gallery. Defaults keep each file under ~500 KB."""
    out = []
    for task in tasks or envs.TASKS:
        path = Path(out_dir) / f"{task}.gif"
        info = record_expert(task, path, seed=seed, size=size, every=every)
        meta = provenance.collect(kind="scripted expert", episode_seed=seed,
                                  expert_seed=[seed, 1], camera_px=size, every=every,
                                  made_by=f"paper-repro gallery --out {out_dir} --seed {seed} "
                                          f"--size {size} --every {every}") | info
        atomic_write(path.with_suffix(".json"),
                     (json.dumps(meta, indent=1, sort_keys=True, default=str) + "\n").encode())
        out.append(info)
    return out


# ----------------------------------------------------------------------------- command line


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Register ``paper-repro gallery``."""
    p = subparsers.add_parser(
        "gallery", help="film one scripted-expert episode per task (GIF + JSON provenance)",
        description="Film one scripted-expert episode of each task as a GIF (agentview with "
                    "the wrist camera beside it, step and success overlaid) with a JSON "
                    "provenance sidecar: the README's gallery.",
        epilog="example:\n  paper-repro gallery --out figures/gallery\n"
               "  paper-repro gallery --out /tmp/g --tasks lift can --size 128 --every 2",
        formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", required=True, help="output directory (one <task>.gif each)")
    p.add_argument("--tasks", nargs="+", metavar="TASK",
                   help="tasks to film (default: every task of paper_repro.robot.envs.TASKS)")
    p.add_argument("--seed", type=int, default=0, help="episode seed (default 0)")
    p.add_argument("--size", type=int, default=96, help="camera frame side, px (default 96)")
    p.add_argument("--every", type=int, default=3,
                   help="keep every k-th control step (default 3: ~6.7 frames/s)")
    p.set_defaults(func=main, out_kind="dir")
    return p


def main(args: argparse.Namespace) -> int:
    """Run ``paper-repro gallery``."""
    for info in gallery(args.out, args.tasks, args.seed, args.size, args.every):
        print(f"{info['task']}: {info['frames']} frames, {info['bytes'] / 1e3:.0f} kB, "
              f"{'success' if info['success'] else 'failure'} -> {info['path']}")
    return 0
