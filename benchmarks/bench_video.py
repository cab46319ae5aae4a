"""Rollout videos: the cost of filming one episode and the size of the file, GIF against MP4.

One scripted-expert episode per task (episode seed 0), filmed by ``runs.video.EpisodeVideo``
(agentview + wrist cameras, bar overlaid) at each (camera px, every k-th step) setting; for
each: the steps, frames, the render + overlay time, the GIF encode time and size (Pillow, one
64-colour palette) and, when ``imageio-ffmpeg`` is installed, the MP4 encode time and size
(H.264, CRF 28). Physics time is excluded. The writer of ``paper-repro eval --videos`` and of
the README gallery was chosen on these numbers (``paper_repro.runs.video``).

    .venv/bin/python benchmarks/bench_video.py [--tasks lift transport] [--json out.json]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from _timing import write_json

from paper_repro.robot import envs
from paper_repro.runs import video

SETTINGS = ((128, 1), (128, 2), (96, 3))  # (camera px, every k-th control step)


def film(task: str, size: int, every: int, out: Path) -> dict:
    """Film one expert episode; time the rendering (physics excluded) and both encoders."""
    env = envs.make(task)
    rec = video.EpisodeVideo(env, out / f"{task}.gif", size, every)
    ts = env.reset(seed=0)
    expert = envs.scripted_expert(env, seed=[0, 1])
    render = time.perf_counter()
    rec.capture(0, False)
    physics, step = 0.0, 0
    while not ts.last():
        t0 = time.perf_counter()
        ts = env.step(expert(ts))
        physics += time.perf_counter() - t0
        step += 1
        rec.capture(step, ts.reward == 1.0, ts.last())
    render = time.perf_counter() - render - physics
    t0 = time.perf_counter()
    gif = video.gif_bytes(rec.frames, rec.fps)
    row = {"task": task, "camera_px": size, "every": every, "steps": step,
           "frames": len(rec.frames), "frame_shape": list(rec.frames[0].shape),
           "render_s": round(render, 3), "gif_s": round(time.perf_counter() - t0, 3),
           "gif_kb": round(len(gif) / 1e3, 1)}
    try:
        t0 = time.perf_counter()
        path = video.write_video(out / f"{task}.mp4", rec.frames, rec.fps)
        row |= {"mp4_s": round(time.perf_counter() - t0, 3),
                "mp4_kb": round(path.stat().st_size / 1e3, 1)}
    except ImportError:
        pass
    env.close()
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tasks", nargs="+", default=list(envs.TASKS))
    ap.add_argument("--json", help="write the rows with provenance")
    args = ap.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for task in args.tasks:
            for size, every in SETTINGS:
                rows.append(film(task, size, every, Path(tmp)))
                print(rows[-1], flush=True)
    if args.json:
        write_json(args.json, {"rows": rows})


if __name__ == "__main__":
    main()
