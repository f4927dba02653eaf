"""Tabletop environment steps per second against the number of vectorised environments.

Both cameras at 64x64, on one core (the process is pinned to CPU 0), with and without a
physical patch in view. Environments that finish are reset at once, as in an evaluation, and
the reset is timed too. Each point is the median of several repeats; runs with and without
the patch alternate, and the overhead is the median of the paired ratios, so that drift in
the machine's speed does not land on one side.

    python benchmarks/tabletop_speed.py --envs 1,8,64
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import numpy as np
from _record import record

from vlarmor.envs.tabletop import PatchPose, TabletopVecEnv

PATCH = PatchPose(0.0, 0.0, 0.0, 20.0)  # about 5% of the agentview image


def steps_per_second(n: int, patch: bool, steps: int, seed: int) -> tuple[float, float]:
    env = TabletopVecEnv("spatial", num_envs=n)
    env.reset(seed=seed)
    if patch:
        env.set_patch(np.random.default_rng(0).uniform(0, 1, (32, 32, 3)), PATCH)
    rng = np.random.default_rng(seed)
    actions = rng.uniform(-1, 1, (steps, n, 4))
    episode = n
    env.step(actions[0])  # compiled already; this warms caches
    t0 = time.perf_counter()
    for a in actions:
        _, _, term, trunc, _ = env.step(a)
        done = np.flatnonzero(term | trunc)
        if len(done):
            ids = range(episode, episode + len(done))
            env.reset_envs(done, [i % 10 for i in ids], [i % 50 for i in ids], list(ids))
            episode += len(done)
    elapsed = time.perf_counter() - t0
    coverage = float(env.placements["agentview"].mask.mean()) if patch else 0.0
    return steps * n / elapsed, coverage


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--envs", default="1,2,4,8,16,32,64,128")
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {0})
    counts = [int(v) for v in args.envs.split(",")]
    steps_per_s: dict[str, float] = {}
    patched: dict[str, float] = {}
    overhead: dict[str, float] = {}
    coverage = 0.0
    steps_per_s_1env = steps_per_second(1, False, 20, 0)  # compile outside the timings
    for n in counts:
        pairs = [
            (steps_per_second(n, False, args.steps, r)[0], steps_per_second(n, True, args.steps, r))
            for r in range(args.repeats)
        ]
        steps_per_s[str(n)] = statistics.median(p for p, _ in pairs)
        patched[str(n)] = statistics.median(q[0] for _, q in pairs)
        coverage = float(np.mean([q[1] for _, q in pairs]))
        overhead[str(n)] = statistics.median(p / q[0] for p, q in pairs)
        print(f"{n:4d} envs: {steps_per_s[str(n)]:7.0f} steps/s, with patch {patched[str(n)]:7.0f}"
              f" (x{overhead[str(n)]:.3f} time)")
    best = max(steps_per_s, key=steps_per_s.get)
    steps_per_s_1env = steps_per_s.get("1", steps_per_s_1env[0])
    record(
        "tabletop_speed",
        {
            "steps_per_s_1env": round(steps_per_s_1env, 1),
            "steps_per_s_best": round(steps_per_s[best], 1),
            "best_num_envs": int(best),
            "patch_overhead": round(overhead[best], 4),
            "patch_overhead_worst": round(max(overhead.values()), 4),
        },
        {
            "steps_per_s": steps_per_s,
            "steps_per_s_with_patch": patched,
            "patch_overhead": overhead,
            "patch_agentview_coverage": round(coverage, 4),
            "patch_pose": vars(PATCH),
            "image_size": 64,
            "cameras": ["agentview", "wrist"],
            "cores_used": 1,
            "steps_per_repeat": args.steps,
            "repeats": args.repeats,
        },
    )


if __name__ == "__main__":
    main()
