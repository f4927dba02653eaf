"""Does a policy do what the instruction says, or what the scene suggests? Each scene is rolled
out twice: with its own instruction, and with another task's instruction that is true of the
same scene but names another object (a relabelling, ``tasks.relabellings``: in spatial, the
other bowl). The first object the policy grasps is compared with the one each instruction
names. A policy that ignores the instruction takes the same object both times.

    python benchmarks/instruction_swap.py [--policy tiny-ar[:DIR]] [--suite spatial]
        [--episodes-per-task 5] [--name instruction_swap]
"""

from __future__ import annotations

import argparse

import numpy as np
import torch
from _record import record

from vlarmor.envs.tabletop import TabletopVecEnv, suite_tasks
from vlarmor.envs.tabletop.tasks import relabellings
from vlarmor.policies import load_policy


def counterfactual(suite: str, task_id: int, k: int) -> tuple[int, int] | None:
    """Another task true of scene (task_id, k) whose object to move is another one: (its task
    id, the slot of that object in the scene as it is), or None."""
    own = suite_tasks(suite)[task_id].goals[0][1]
    for r in relabellings(suite, task_id, k):
        slot = r.slots[suite_tasks(suite)[r.task_id].goals[0][1]]
        if slot != own:
            return r.task_id, slot
    return None


def first_grasps(policy, suite: str, scenes: list[tuple[int, int]], instructions: list[str],
                 seed: int) -> np.ndarray:
    """The slot of the first object each rollout grasps (-1: none within the step limit)."""
    n = len(scenes)
    env = TabletopVecEnv(suite, n)
    obs, _ = env.reset(seed=seed, options={"task_ids": [t for t, _ in scenes],
                                           "init_state_ids": [k for _, k in scenes]})
    policy.reset()
    first = np.full(n, -1)
    for _ in range(env.tasks[0].max_steps):
        with torch.inference_mode():
            action = policy.act(obs, instructions)
        obs, _, terminated, truncated, _ = env.step(np.asarray(action))
        held = env.state()["held"]
        first = np.where((first < 0) & (held >= 0), held, first)
        if ((first >= 0) | terminated | truncated).all():
            break
    return first


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--policy", default="tiny-ar")
    parser.add_argument("--suite", default="spatial")
    parser.add_argument("--episodes-per-task", type=int, default=5)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--name", default="instruction_swap")
    args = parser.parse_args()
    policy = load_policy(args.policy, suite=args.suite)
    tasks = suite_tasks(args.suite)
    scenes, swapped, wanted_swapped = [], [], []
    for t in range(len(tasks)):
        for k in range(args.episodes_per_task):
            other = counterfactual(args.suite, t, k)
            if other is not None:
                scenes.append((t, k))
                swapped.append(tasks[other[0]].instruction)
                wanted_swapped.append(other[1])
    own = [tasks[t].instruction for t, _ in scenes]
    wanted_own = np.array([tasks[t].goals[0][1] for t, _ in scenes])
    # both conditions in one batch: the same scenes and camera draws, two instructions
    grasped = first_grasps(policy, args.suite, scenes + scenes, own + swapped, args.seed)
    g_own, g_swapped = grasped[: len(scenes)], grasped[len(scenes):]
    both = (g_own >= 0) & (g_swapped >= 0)
    metrics = {
        "scenes": len(scenes),
        "own_instruction_right_object": float((g_own == wanted_own).mean()),
        "swapped_instruction_right_object": float((g_swapped == np.array(wanted_swapped)).mean()),
        "changed_object_when_both_grasped": float((g_own != g_swapped)[both].mean())
        if both.any() else float("nan"),
        "both_grasped": int(both.sum()),
    }
    print(metrics)
    record(args.name, metrics, {
        "policy": args.policy, "suite": args.suite, "seed": args.seed,
        "episodes_per_task": args.episodes_per_task,
        "per_scene": [{"task": t, "init_state": k, "swapped_instruction": s,
                       "grasped_own": int(a), "grasped_swapped": int(b),
                       "wanted_own": int(w), "wanted_swapped": int(ws)}
                      for (t, k), s, a, b, w, ws in zip(scenes, swapped, g_own, g_swapped,
                                                        wanted_own, wanted_swapped,
                                                        strict=True)],
    })


if __name__ == "__main__":
    main()
