"""The scripted expert's success on every suite: 10 tasks x 50 initial states each.

    python benchmarks/tabletop_expert.py [--noise 0.0] [--perturb 0.0] [--expert phase|state]

The state expert's result goes to tabletop_expert_state.json.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from _record import record

from vlarmor.demos import run_expert
from vlarmor.envs.tabletop import SUITES


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--noise", type=float, default=0.0)
    parser.add_argument("--perturb", type=float, default=0.0)
    parser.add_argument("--expert", default="phase", choices=("phase", "state"))
    parser.add_argument("--episodes-per-task", type=int, default=50)
    args = parser.parse_args()
    success, details = {}, {}
    for suite in SUITES:
        t0 = time.time()
        episodes = run_expert(suite, args.episodes_per_task, noise=args.noise,
                              perturb=args.perturb, record=False, expert=args.expert)
        success[suite] = float(np.mean([ep.success for ep in episodes]))
        per_task = {
            str(t): float(np.mean([ep.success for ep in episodes if ep.task_id == t]))
            for t in range(10)
        }
        failures = [(ep.task_id, ep.init_state_id) for ep in episodes if not ep.success]
        details[suite] = {
            "episodes": len(episodes),
            "per_task_success": per_task,
            "mean_steps": float(np.mean([len(ep.actions) for ep in episodes])),
            "max_steps": int(max(len(ep.actions) for ep in episodes)),
            "failures": failures,
            "seconds": round(time.time() - t0, 1),
        }
        print(f"{suite:8s} success {success[suite]:.3f} over {len(episodes)} episodes, "
              f"mean {details[suite]['mean_steps']:.1f} steps")
    name = "tabletop_expert" if args.expert == "phase" else f"tabletop_expert_{args.expert}"
    record(name, {"success": success},
           {"noise": args.noise, "perturb": args.perturb, "expert": args.expert,
            "suites": details})


if __name__ == "__main__":
    main()
