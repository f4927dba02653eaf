"""LIBERO: the scripted expert's success rate per suite (the bar: at least 90% on libero_object
and libero_spatial, 5 episodes per task). Not named libero.py: this folder is on the import
path, and that name would hide the libero package.

Trial k of each task starts from the suite's initial state k, after the protocol's 10 wait
steps, with the protocol's step limit; success is the environment's own done flag. No camera
is rendered: the expert reads the simulator's state, and rendering does not change the
physics. Writes ``benchmarks/results/libero.json`` (``expert_success``; a tiny-ar trained on
the expert's demonstrations is measured by ``libero_policy.py``, Ray by ``ray_eval.py``).

    python benchmarks/libero_benchmark.py --suites libero_object,libero_spatial \
        --episodes-per-task 5 [--jobs 2]

``--jobs``: suites run side by side in that many processes (one core each).
"""

from __future__ import annotations

import argparse
import multiprocessing
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _record import record  # noqa: E402

from vlarmor.envs.libero import LiberoExpert, LiberoVecEnv, suite_tasks  # noqa: E402


def expert_success(suite: str, episodes_per_task: int) -> dict:
    env = LiberoVecEnv(suite, 1, render=False)  # the expert reads the simulator's state
    expert = LiberoExpert(env)
    per_task, steps = {}, []
    t0 = time.time()
    try:
        for task in suite_tasks(suite):
            wins = []
            for k in range(episodes_per_task):
                env.reset_envs([0], [task.task_id], [k], [k])
                expert.reset([0])
                term = trunc = np.zeros(1, bool)
                while not (term[0] or trunc[0]):
                    _, _, term, trunc, info = env.step(expert.act([0]))
                wins.append(bool(term[0]))
                steps.append(int(info["steps"][0]))
            per_task[str(task.task_id)] = float(np.mean(wins))
            print(f"[libero] {suite} task {task.task_id}: {sum(wins)}/{len(wins)} "
                  f"({time.time() - t0:.0f} s)", file=sys.stderr, flush=True)
    finally:
        env.close()
    return {"success": float(np.mean(list(per_task.values()))), "tasks": per_task,
            "mean_steps": float(np.mean(steps)), "minutes": round((time.time() - t0) / 60, 2)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--suites", default="libero_object,libero_spatial")
    parser.add_argument("--episodes-per-task", type=int, default=5)
    parser.add_argument("--jobs", type=int, default=1)
    args = parser.parse_args()
    suites = args.suites.split(",")
    with multiprocessing.get_context("spawn").Pool(args.jobs) as pool:
        runs = pool.starmap(expert_success, [(s, args.episodes_per_task) for s in suites])
    results = dict(zip(suites, runs, strict=True))
    record("libero", {"expert_success": {s: r["success"] for s, r in results.items()},
                      "episodes": {s: args.episodes_per_task * len(r["tasks"])
                                   for s, r in results.items()}},
           {"expert": results, "protocol": "OpenVLA's: 10 wait steps, the suite's step "
            "limit, trial k from initial state k; no camera rendered (the expert reads "
            "the simulator's state)"})


if __name__ == "__main__":
    main()
