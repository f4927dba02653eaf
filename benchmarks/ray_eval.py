"""Evaluation throughput on Ray: 2 simulator workers against 1, and against a local run, on
LIBERO and the tabletop.

The same evaluation (same policy, episodes, environment slots) runs in this process, then on
Ray with 1 simulator worker and with ``--workers`` (each with the policy on an actor of its
own), each from an empty run directory; the result is each run's wall time and environment
steps per second, the speedup of ``--workers`` over 1 (issue 6's bar) and over the local run,
and whether the ledgers hold the same episodes. A Ray run's wall time includes its actors'
start (their environments and the policy's load) but not Ray's own start, which a cluster
pays once. A Ray worker renders with one thread (it holds one CPU); the local run renders
with Mesa's default, a thread per core.

On a shared machine the wall times of the same run vary by up to a third within an hour, so
the Ray runs repeat ``--repeats`` times, 1 worker and ``--workers`` alternately (the
order swapped each repeat), and the speedup is the median of the paired ratios; every pair's
times are recorded. The local run is made once.

LIBERO's episodes run a tiny-ar with random weights made here with LIBERO's 7-dim actions and
8-dim state (a throughput measurement: it never succeeds, every episode runs to
``--max-steps``); the tabletop's the shipped tiny-ar on the object suite.

    python benchmarks/ray_eval.py [--workers 2] [--max-steps 60] [--repeats 3]
"""

from __future__ import annotations

import argparse
import sqlite3
import statistics
import sys
import tempfile
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _record import record  # noqa: E402

from vlarmor.envs.tabletop import SUITES, suite_tasks  # noqa: E402
from vlarmor.evaluate import EvalConfig, evaluate  # noqa: E402
from vlarmor.evaluate.distributed import RemotePolicy, connect  # noqa: E402
from vlarmor.policies import load_policy  # noqa: E402
from vlarmor.policies.tiny import TinyConfig, TinyVLA, save_checkpoint  # noqa: E402
from vlarmor.policies.tiny.tokenizer import build_vocab  # noqa: E402


def libero_policy(directory: Path) -> str:
    from vlarmor.envs.libero import suite_tasks as libero_tasks

    torch.manual_seed(0)
    vocab = build_vocab([t.instruction for t in libero_tasks("libero_object")] +
                        [t.instruction for s in SUITES for t in suite_tasks(s)])
    cfg = TinyConfig.defaults("ar", vocab)
    cfg.action_dim, cfg.proprio_dim = 7, 8
    cfg.action_q01, cfg.action_q99 = [-1.0] * 7, [1.0] * 7
    cfg.proprio_mean, cfg.proprio_std = [0.0] * 8, [1.0] * 8
    save_checkpoint(TinyVLA(cfg), directory)
    return f"tiny-ar:{directory}"


def ledger(run_dir: Path) -> list[tuple]:
    with sqlite3.connect(run_dir / "ledger.sqlite") as db:
        return sorted(db.execute("SELECT * FROM episodes"))


def run_once(name: str, cfg: EvalConfig, ray, workers: int, run_dir: Path) -> tuple:
    """(wall seconds, ledger rows) of one evaluation: local (``workers`` 0) or on Ray."""
    t0 = time.time()
    if workers == 0:
        r = evaluate(cfg, load_policy(cfg.policy, cfg.suite), run_dir, quiet=True)
    else:
        policy = RemotePolicy(ray, cfg.policy, cfg.suite)
        r = evaluate(EvalConfig(**{**cfg.__dict__, "workers": workers}), policy, run_dir,
                     quiet=True)
        policy.close()
    seconds, rows = time.time() - t0, ledger(run_dir)
    print(f"[ray_eval] {name} {run_dir.name}: {r['episodes']} episodes, "
          f"{sum(row[5] for row in rows)} steps, {seconds:.1f} s", file=sys.stderr, flush=True)
    return seconds, rows


def compare(name: str, cfg: EvalConfig, workers: int, repeats: int, scratch: Path) -> dict:
    ray = connect(None, workers)
    local, rows = run_once(name, cfg, ray, 0, scratch / f"{name}_local")
    seconds: dict[int, list[float]] = {1: [], workers: []}
    same = True
    for r in range(repeats):
        for n in (1, workers) if r % 2 == 0 else (workers, 1):
            t, got = run_once(name, cfg, ray, n, scratch / f"{name}_ray{n}_{r}")
            seconds[n].append(t)
            same &= got == rows
    ratios = [a / b for a, b in zip(seconds[1], seconds[workers], strict=True)]
    many = statistics.median(seconds[workers])
    return {"episodes": len(rows), "env_steps": sum(row[5] for row in rows),
            "num_envs": cfg.num_envs, "workers": workers, "repeats": repeats,
            "seconds_local": round(local, 1),
            "seconds_ray_1": [round(t, 1) for t in seconds[1]],
            f"seconds_ray_{workers}": [round(t, 1) for t in seconds[workers]],
            "episodes_per_min_local": round(len(rows) / local * 60, 2),
            "episodes_per_min_ray_1": round(len(rows) / statistics.median(seconds[1]) * 60, 2),
            f"episodes_per_min_ray_{workers}": round(len(rows) / many * 60, 2),
            "paired_speedups": [round(x, 2) for x in ratios],
            "speedup": round(statistics.median(ratios), 2),
            "speedup_vs_local": round(local / many, 2),
            "same_episodes": same}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--max-steps", type=int, default=60, help="LIBERO steps per episode")
    parser.add_argument("--libero-episodes-per-task", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    t0 = time.time()
    ray = connect(None, args.workers)
    ray_start = time.time() - t0
    with tempfile.TemporaryDirectory() as tmp:
        scratch = Path(tmp)
        spec = libero_policy(scratch / "libero_tiny_ar")
        n = 2 * args.libero_episodes_per_task
        libero_cfg = EvalConfig(spec, "libero_object", args.libero_episodes_per_task, [0],
                                num_envs=n, env="libero", max_steps=args.max_steps,
                                task_ids=[0, 1])
        tabletop_cfg = EvalConfig("tiny-ar", "object", 2, [0], num_envs=20)
        results = {"libero": compare("libero", libero_cfg, args.workers, args.repeats, scratch),
                   "tabletop": compare("tabletop", tabletop_cfg, args.workers, args.repeats,
                                       scratch)}
    ray.shutdown()
    # shared/BENCHMARKS.md's name for issue 6's bar (it lists it under libero.json; the
    # expert's benchmark and this one are separate scripts, so it is recorded here)
    record("ray_eval", {f"ray_speedup_{args.workers}_workers": results["libero"]["speedup"]} |
           {f"{k}_speedup": v["speedup"] for k, v in results.items()} |
           {f"{k}_speedup_vs_local": v["speedup_vs_local"] for k, v in results.items()} |
           {f"{k}_same_episodes": v["same_episodes"] for k, v in results.items()},
           {**results, "ray_start_seconds": round(ray_start, 1),
            "libero": {**results["libero"], "suite": "libero_object", "tasks": [0, 1],
                       "max_steps": args.max_steps, "policy": "tiny-ar, random weights"},
            "tabletop": {**results["tabletop"], "suite": "object",
                         "policy": "tiny-ar (shipped)"}})


if __name__ == "__main__":
    main()
