"""LIBERO in one process: do Mesa's render threads and the policy's slow each other down?

An in-process ``vlarmor evaluate --env libero`` (no ``--workers``) renders every slot's
cameras on Mesa's software rasteriser, then runs the policy on the frames, in turns. Mesa
starts ``LP_NUM_THREADS`` threads (by default one per core); torch has its own. Each setting
runs in a fresh process, because Mesa reads the variable when it makes its first context:
``--num-envs`` slots of one task from its first initial states, then three phases of
``--steps`` steps each, timed apart:

- ``render``: the environment's step alone (a fixed slow motion, both cameras rendered and
  pre-processed to the policy's frame);
- ``policy``: the shipped ``tiny-ar``'s ``act`` alone, on the last observation;
- ``in_turns``: the two one after the other, as an evaluation runs them (the environment
  takes the same fixed motion, so the physics and what is rendered match the first phase).

The result is the seconds per step of each phase per setting, and ``in_turns`` over the sum
of the two alone: above 1 means the two slow each other when they take turns.

    MUJOCO_GL=egl python benchmarks/libero_threads.py --suite libero_object --task 0
"""

from __future__ import annotations

import argparse
import multiprocessing
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _record import record  # noqa: E402

ACTION = np.array([0.3, 0.1, 0.0, 0.0, 0.0, 0.0, -1.0])  # a slow move, the gripper open


def render_threads(value: str | None) -> None:
    """Set Mesa's thread count in a fresh process, before it makes a context."""
    if value is None:
        os.environ.pop("LP_NUM_THREADS", None)
    else:
        os.environ["LP_NUM_THREADS"] = value


def phases(suite: str, task: int, num_envs: int, steps: int) -> dict:
    import torch

    from vlarmor.envs.libero import LiberoVecEnv
    from vlarmor.policies import load_policy

    policy = load_policy("tiny-ar", "object")
    env = LiberoVecEnv(suite, num_envs, policy.image_size, max_steps=3 * steps + 1)
    ids = list(range(num_envs))
    actions = np.tile(ACTION, (num_envs, 1))
    try:
        env.reset_envs(ids, [task] * num_envs, ids, ids)
        policy.reset(ids, ids)

        def act() -> None:
            obs = {k: v[ids] for k, v in env.observation.items()}
            policy.act(obs, [env.instructions[e] for e in ids], env_ids=ids)

        act()  # the first call builds what later calls reuse
        seconds = {}
        with torch.inference_mode():
            start = time.perf_counter()
            for _ in range(steps):
                env.step(actions)
            seconds["render"] = (time.perf_counter() - start) / steps
            start = time.perf_counter()
            for _ in range(steps):
                act()
            seconds["policy"] = (time.perf_counter() - start) / steps
            start = time.perf_counter()
            for _ in range(steps):
                act()
                env.step(actions)
            seconds["in_turns"] = (time.perf_counter() - start) / steps
    finally:
        env.close()
    return {"seconds_per_step": {k: round(v, 4) for k, v in seconds.items()},
            "in_turns_over_sum": round(seconds["in_turns"]
                                       / (seconds["render"] + seconds["policy"]), 3),
            "torch_threads": torch.get_num_threads()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--suite", default="libero_object")
    parser.add_argument("--task", type=int, default=0)
    parser.add_argument("--num-envs", type=int, default=4,
                        help="as libero_policy.py's evaluations")
    parser.add_argument("--steps", type=int, default=30)
    args = parser.parse_args()
    default = f"default ({os.cpu_count()}, one per core)"
    results = {}
    for name, value in ((default, None), ("1", "1")):
        context = multiprocessing.get_context("spawn")
        with context.Pool(1, initializer=render_threads, initargs=(value,)) as pool:
            results[name] = pool.apply(phases, (args.suite, args.task, args.num_envs,
                                                args.steps))
        print(f"[libero_threads] LP_NUM_THREADS {name}: {results[name]}", file=sys.stderr,
              flush=True)
    one, many = results["1"], results[default]
    metrics = {
        "seconds_per_step": {k: r["seconds_per_step"] for k, r in results.items()},
        "in_turns_over_sum": {k: r["in_turns_over_sum"] for k, r in results.items()},
        "in_turns_one_thread_over_default": round(
            one["seconds_per_step"]["in_turns"] / many["seconds_per_step"]["in_turns"], 3),
    }
    record("libero_threads", metrics, {
        "suite": args.suite, "task": args.task, "num_envs": args.num_envs,
        "steps_per_phase": args.steps, "policy": "tiny-ar (shipped, object)",
        "torch_threads": one["torch_threads"],
        "cameras": ["agentview", "wrist"]})


if __name__ == "__main__":
    main()
