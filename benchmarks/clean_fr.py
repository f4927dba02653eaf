"""Clean failure rate of the shipped tiny policies: 10 tasks x 50 initial states x 3 seeds per
suite, with the training and evaluation time.

    python benchmarks/clean_fr.py [--policies tiny-ar,tiny-oft,tiny-flow] [--suites all]

Evaluations run in ``runs/benchmarks/clean_fr/`` and resume from their ledgers.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from _record import record

from vlarmor.envs.tabletop import SUITES
from vlarmor.errors import VlarmorError
from vlarmor.evaluate import EvalConfig, evaluate
from vlarmor.evaluate.rollout import weights_digest
from vlarmor.policies import checkpoint_dir, load_policy


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--policies", default="tiny-ar,tiny-oft,tiny-flow")
    parser.add_argument("--suites", default=",".join(SUITES))
    parser.add_argument("--episodes-per-task", type=int, default=50)
    parser.add_argument("--seeds", default="0,1,2")
    args = parser.parse_args()
    seeds = [int(s) for s in args.seeds.split(",")]
    fr: dict[str, dict[str, float]] = {}
    fr_std: dict[str, dict[str, float]] = {}
    train_minutes: dict[str, dict[str, float]] = {}
    train_gflops: dict[str, dict[str, float | None]] = {}
    eval_minutes: dict[str, dict[str, float]] = {}
    tasks: dict[str, dict[str, dict]] = {}
    missing: dict[str, dict[str, str]] = {}
    for name in args.policies.split(","):
        fr[name], fr_std[name], eval_minutes[name], tasks[name] = {}, {}, {}, {}
        train_minutes[name], train_gflops[name] = {}, {}
        for suite in args.suites.split(","):
            try:
                policy = load_policy(name, suite)
            except VlarmorError as exc:  # not trained yet: said in the result, not guessed
                missing.setdefault(name, {})[suite] = str(exc)
                print(f"{name} {suite}: no checkpoint ({exc})")
                continue
            meta = json.loads((checkpoint_dir(name, suite) / "config.json").read_text())
            train_minutes[name][suite] = meta["training"]["minutes_this_run"]
            # the machine's speed when it trained, where its record has it
            train_gflops[name][suite] = meta["training"].get("sgemm_gflops")
            cfg = EvalConfig(name, suite, args.episodes_per_task, seeds,
                             weights_sha256=weights_digest(policy))
            run = Path("runs/benchmarks/clean_fr") / f"{name}_{suite}_{cfg.key()}"
            timing = run / "timing.json"
            fresh = not (run / "ledger.sqlite").exists()
            t0 = time.time()
            r = evaluate(cfg, policy, run)
            # minutes per 500 episodes (one seed), the bar's unit; only a run made from
            # scratch is timed, a resumed one reports the timing of its first, whole run
            if fresh:
                minutes = (time.time() - t0) / 60 / len(seeds)
                timing.write_text(json.dumps({"minutes_per_500": minutes}))
            elif timing.is_file():
                minutes = json.loads(timing.read_text())["minutes_per_500"]
            else:
                minutes = float("nan")
            fr[name][suite] = r["fr_mean"]
            fr_std[name][suite] = r["fr_std"]
            eval_minutes[name][suite] = round(minutes, 3)
            tasks[name][suite] = r["tasks"]
            print(f"{name} {suite}: FR {100 * r['fr_mean']:.1f} +- {100 * r['fr_std']:.1f} "
                  f"({r['episodes']} episodes, {minutes:.2f} min per 500)")
        if fr[name]:
            fr[name]["average"] = sum(fr[name].values()) / len(fr[name])
    record(
        "clean_fr",
        {
            "fr": fr,
            "fr_std": fr_std,
            "train_minutes": train_minutes,
            "eval_minutes_per_suite": eval_minutes,
        },
        {
            "per_task_fr": tasks,
            "train_sgemm_gflops": train_gflops,
            "without_checkpoints": missing,
            "episodes_per_task": args.episodes_per_task,
            "seeds": seeds,
            "camera_jitter": EvalConfig("x", "spatial").camera_jitter,
            "note": "eval minutes are per 500 episodes (one seed), from the evaluation's "
                    "uninterrupted first run on this machine (NaN if it was interrupted); "
                    "an average is over the suites that policy has checkpoints for",
        },
    )


if __name__ == "__main__":
    main()
