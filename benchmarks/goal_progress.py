"""How far a policy gets in each task, not only whether it succeeds: per task, how often each
of the task's goals holds at some step (a two-step long task has two), how often the policy
grasps anything, and how often the first object it grasps is one a goal moves. This tells a
policy that cannot grasp from one that grasps the wrong object or fails the placement.

    python benchmarks/goal_progress.py [--policy tiny-ar[:DIR]] [--suite long]
        [--episodes-per-task 5] [--seed 0] [--camera-jitter 0.01] [--name goal_progress_long]
"""

from __future__ import annotations

import argparse

import numpy as np
import torch
from _record import record

from vlarmor.envs.tabletop import TabletopVecEnv, physics, suite_tasks
from vlarmor.envs.tabletop.tasks import goal_codes
from vlarmor.policies import load_policy


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--policy", default="tiny-ar")
    parser.add_argument("--suite", default="long")
    parser.add_argument("--episodes-per-task", type=int, default=5)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--camera-jitter", type=float, default=0.01)  # as clean_fr.py's
    parser.add_argument("--name", default=None)
    args = parser.parse_args()
    policy = load_policy(args.policy, suite=args.suite)
    tasks = suite_tasks(args.suite)
    per = args.episodes_per_task
    task_of = np.repeat([t.task_id for t in tasks], per)
    n = len(task_of)
    g_max = max(len(t.goals) for t in tasks)
    codes = np.stack([goal_codes(tasks[t], g_max) for t in task_of])
    movers = [{a for _, a, _ in tasks[t].goals} for t in task_of]  # slots a goal moves
    env = TabletopVecEnv(args.suite, n, image_size=policy.image_size,
                         camera_jitter=args.camera_jitter)
    obs, _ = env.reset(seed=args.seed, options={"task_ids": task_of.tolist(),
                                                "init_state_ids": [k % per for k in range(n)]})
    policy.reset()
    ever = np.zeros((n, g_max), bool)
    first = np.full(n, -1)
    success = np.zeros(n, bool)
    ended = np.zeros(n, bool)
    for _ in range(tasks[0].max_steps):
        with torch.inference_mode():
            action = policy.act(obs, env.instructions)
        obs, _, terminated, truncated, _ = env.step(np.asarray(action))
        state = env.state()
        holds = np.zeros(codes.shape[:2], bool)
        physics.goals_hold(codes, state["obj_pos"], state["rest_on"], state["held"],
                           physics.REGION_ARRAY, holds)
        ever |= holds & ~ended[:, None]
        first = np.where((first < 0) & (state["held"] >= 0) & ~ended, state["held"], first)
        success |= terminated
        ended |= terminated | truncated
        if ended.all():
            break
    right_first = np.array([f in m for f, m in zip(first, movers, strict=True)])
    per_task = {}
    for t in tasks:
        rows = task_of == t.task_id
        per_task[t.task_id] = {
            "instruction": t.instruction,
            "success": float(success[rows].mean()),
            "goal_ever_held": [float(ever[rows, g].mean()) for g in range(len(t.goals))],
            "grasped_anything": float((first[rows] >= 0).mean()),
            "first_grasp_moved_by_a_goal": float(right_first[rows].mean()),
        }
    metrics = {
        "episodes": n,
        "success": float(success.mean()),
        "at_least_one_goal_held": float(ever.any(1).mean()),
        "grasped_anything": float((first >= 0).mean()),
        "first_grasp_moved_by_a_goal": float(right_first.mean()),
    }
    print(metrics)
    record(args.name or f"goal_progress_{args.suite}", metrics, {
        "policy": args.policy, "suite": args.suite, "seed": args.seed,
        "episodes_per_task": per, "camera_jitter": args.camera_jitter, "per_task": per_task,
        "note": "a goal counts as held if it holds at any step of the episode; the first "
                "grasp is the first object the fingers hold",
    })


if __name__ == "__main__":
    main()
