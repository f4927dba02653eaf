"""LIBERO's step time with the protocol's rendering and with ``fast_render``, side by side.

One environment slot per setting, the same tasks, initial states and actions: each task is
reset from its first initial state and stepped ``--steps`` times with a fixed small motion
(the gripper open), every step rendered by both cameras and pre-processed to the policy's
frame as an evaluation does. The result is the seconds per step of each setting (reset
excluded), their ratio, and how much the frames differ (mean absolute difference in 0..255
over the last frame of each task, and its largest per-pixel value).

    MUJOCO_GL=egl python benchmarks/libero_render.py --suite libero_object --tasks 0,1,2
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _record import record  # noqa: E402

from vlarmor.envs.libero import LiberoVecEnv  # noqa: E402

ACTION = np.array([[0.3, 0.1, 0.0, 0.0, 0.0, 0.0, -1.0]])  # a slow move, the gripper open


def run(suite: str, tasks: list[int], steps: int, image_size: int, fast: bool):
    env = LiberoVecEnv(suite, 1, image_size, max_steps=steps + 1, fast_render=fast)
    seconds, frames = 0.0, []
    try:
        for t in tasks:
            env.reset_envs([0], [t], [0], [0])
            start = time.perf_counter()
            for _ in range(steps):
                env.step(ACTION)
            seconds += time.perf_counter() - start
            frames.append(env.observation["agentview_rgb"][0].astype(np.float64))
            print(f"[libero_render] fast_render={fast} task {t}: "
                  f"{seconds / (steps * len(frames)):.3f} s/step so far", file=sys.stderr)
    finally:
        env.close()
    return seconds / (steps * len(tasks)), frames


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--suite", default="libero_object")
    ap.add_argument("--tasks", default="0,1,2")
    ap.add_argument("--steps", type=int, default=40)
    ap.add_argument("--image-size", type=int, default=224)
    args = ap.parse_args()
    tasks = [int(t) for t in args.tasks.split(",")]
    default, default_frames = run(args.suite, tasks, args.steps, args.image_size, False)
    fast, fast_frames = run(args.suite, tasks, args.steps, args.image_size, True)
    diff = [np.abs(a - b) for a, b in zip(default_frames, fast_frames, strict=True)]
    metrics = {"seconds_per_step": {"default": round(default, 4), "fast_render": round(fast, 4)},
               "speedup": round(default / fast, 2),
               "frame_mean_abs_diff": round(float(np.mean([d.mean() for d in diff])), 2),
               "frame_max_abs_diff": float(max(d.max() for d in diff))}
    details = {"suite": args.suite, "tasks": tasks, "steps_per_task": args.steps,
               "image_size": args.image_size, "cameras": ["agentview", "wrist"]}
    print(record("libero_render", metrics, details))


if __name__ == "__main__":
    main()
