"""Clean failure rate of the shipped tiny policies: 10 tasks x 50 initial states x 3 seeds per
suite, with the training and evaluation time.

    python benchmarks/clean_fr.py [--policies tiny-ar,tiny-oft,tiny-flow] [--suites all]
        [--update]

Evaluations run in ``runs/benchmarks/clean_fr/`` and resume from their ledgers.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import time
from pathlib import Path

from _record import RESULTS, record

from vlarmor.envs.tabletop import SUITES
from vlarmor.errors import VlarmorError
from vlarmor.evaluate import EvalConfig, evaluate
from vlarmor.evaluate.rollout import weights_digest
from vlarmor.policies import checkpoint_dir, load_policy
from vlarmor.runinfo import git_output, sgemm_gflops

REPO = Path(__file__).resolve().parents[1]


FIELDS = ("fr", "fr_std", "train_minutes", "eval_minutes_per_suite")


def unchanged_since(commit: str, directory: Path) -> bool:
    """Whether the checkpoint in ``directory`` is as it was at ``commit``."""
    path = os.path.relpath(directory, REPO)
    return git_output("diff", "--quiet", commit, "--", path) is not None and not git_output(
        "status", "--porcelain", "--", path)


def kept_rows(policies: list[str], suites: list[str]) -> dict[tuple[str, str], dict]:
    """The rows of the existing result file that this run does not re-measure, where their
    checkpoint is unchanged since the commit that measured them."""
    path = RESULTS / "clean_fr.json"
    if not path.is_file():
        return {}
    old = json.loads(path.read_text())
    measured = old["details"].get("measured", {})
    rows = {}
    for name, by_suite in old["metrics"]["fr"].items():
        for suite in by_suite:
            if suite == "average" or (name in policies and suite in suites):
                continue
            source = measured.get(name, {}).get(suite) or {
                "commit": old["commit"], "date": old["date"],
                "sgemm_gflops": old["machine"].get("sgemm_gflops")}
            if not unchanged_since(source["commit"], checkpoint_dir(name, suite)):
                print(f"{name} {suite}: dropped, its checkpoint changed since "
                      f"{source['commit'][:7]}")
                continue
            row = {f: old["metrics"][f][name][suite] for f in FIELDS}
            row["tasks"] = old["details"]["per_task_fr"][name][suite]
            # rows measured before the file kept per-seed FR have none
            row["seeds"] = old["details"].get("per_seed_fr", {}).get(name, {}).get(suite)
            row["train_sgemm_gflops"] = old["details"].get("train_sgemm_gflops", {}).get(
                name, {}).get(suite)
            rows[name, suite] = {**row, "source": source}
    return rows


def has_checkpoint(name: str, suite: str) -> bool:
    try:
        checkpoint_dir(name, suite)
    except VlarmorError:
        return False
    return True


def kept_missing(policies: list[str], suites: list[str]) -> dict[str, dict[str, str]]:
    """The existing result file's policies and suites without a checkpoint that this run
    does not look at again and that still have none (so that --update keeps saying which
    rows cannot exist)."""
    path = RESULTS / "clean_fr.json"
    if not path.is_file():
        return {}
    old = json.loads(path.read_text())["details"].get("without_checkpoints", {})
    return {name: kept for name, by_suite in old.items()
            if (kept := {s: why for s, why in by_suite.items()
                         if not (name in policies and s in suites)
                         and not has_checkpoint(name, s)})}


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--policies", default="tiny-ar,tiny-oft,tiny-flow")
    parser.add_argument("--suites", default=",".join(SUITES))
    parser.add_argument("--episodes-per-task", type=int, default=50)
    parser.add_argument("--seeds", default="0,1,2")
    parser.add_argument("--update", action="store_true",
                        help="keep the existing file's other rows whose checkpoints are "
                             "unchanged, each with the commit and date that measured it")
    args = parser.parse_args()
    seeds = [int(s) for s in args.seeds.split(",")]
    policies, suites = args.policies.split(","), args.suites.split(",")
    rows = kept_rows(policies, suites) if args.update else {}
    missing = kept_missing(policies, suites) if args.update else {}
    now = {"commit": git_output("rev-parse", "HEAD"),
           "date": dt.datetime.now(dt.UTC).strftime("%Y-%m-%dT%H:%M:%SZ")}
    for name in policies:
        for suite in suites:
            try:
                policy = load_policy(name, suite)
            except VlarmorError as exc:  # not trained yet: said in the result, not guessed
                missing.setdefault(name, {})[suite] = str(exc)
                print(f"{name} {suite}: no checkpoint ({exc})")
                continue
            meta = json.loads((checkpoint_dir(name, suite) / "config.json").read_text())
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
            rows[name, suite] = {
                "fr": r["fr_mean"], "fr_std": r["fr_std"],
                # a fine-tuned checkpoint's includes the training of the one it started from
                "train_minutes": meta["training"].get("minutes_total",
                                                      meta["training"]["minutes_this_run"]),
                "eval_minutes_per_suite": round(minutes, 3), "tasks": r["tasks"],
                "seeds": r["fr_per_seed"],
                # the machine's speed when it trained, where its record has it
                "train_sgemm_gflops": meta["training"].get("sgemm_gflops"),
                "source": {**now, "sgemm_gflops": sgemm_gflops()},
            }
            print(f"{name} {suite}: FR {100 * r['fr_mean']:.1f} +- {100 * r['fr_std']:.1f} "
                  f"({r['episodes']} episodes, {minutes:.2f} min per 500)")
    metrics: dict[str, dict] = {f: {} for f in FIELDS}
    details: dict[str, dict] = {"per_task_fr": {}, "per_seed_fr": {}, "train_sgemm_gflops": {},
                                "measured": {}}
    for (name, suite), row in sorted(rows.items()):
        for f in FIELDS:
            metrics[f].setdefault(name, {})[suite] = row[f]
        details["per_task_fr"].setdefault(name, {})[suite] = row["tasks"]
        details["per_seed_fr"].setdefault(name, {})[suite] = row["seeds"]
        details["train_sgemm_gflops"].setdefault(name, {})[suite] = row["train_sgemm_gflops"]
        details["measured"].setdefault(name, {})[suite] = row["source"]
    for by_suite in metrics["fr"].values():
        by_suite["average"] = sum(by_suite.values()) / len(by_suite)
    record(
        "clean_fr",
        metrics,
        {
            **details,
            "without_checkpoints": missing,
            "episodes_per_task": args.episodes_per_task,
            "seeds": seeds,
            "camera_jitter": EvalConfig("x", "spatial").camera_jitter,
            "note": "eval minutes are per 500 episodes (one seed), from the evaluation's "
                    "uninterrupted first run on the machine that measured it (NaN if it was "
                    "interrupted); `measured` names the commit, date and the machine's "
                    "float32 matmul rate of each row (--update keeps rows of earlier runs); "
                    "per_seed_fr is null for a row measured before the file kept it; "
                    "an average is over the suites that policy has checkpoints for",
        },
    )


if __name__ == "__main__":
    main()
