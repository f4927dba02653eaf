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

LIBERO's episodes run a tiny-ar with random weights made here with LIBERO's 7-dim actions and
8-dim state (a throughput measurement: it never succeeds, every episode runs to
``--max-steps``); the tabletop's the shipped tiny-ar on the object suite.

    python benchmarks/ray_eval.py --workers 2
"""

from __future__ import annotations

import argparse
import sqlite3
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


def compare(name: str, cfg: EvalConfig, workers: int, scratch: Path) -> dict:
    ray = connect(None, workers)
    rows, seconds = {}, {}
    for mode, n in (("local", 0), ("ray_1", 1), (f"ray_{workers}", workers)):
        run_dir = scratch / f"{name}_{mode}"
        t0 = time.time()
        if n == 0:
            r = evaluate(cfg, load_policy(cfg.policy, cfg.suite), run_dir, quiet=True)
        else:
            policy = RemotePolicy(ray, cfg.policy, cfg.suite)
            r = evaluate(EvalConfig(**{**cfg.__dict__, "workers": n}), policy, run_dir,
                         quiet=True)
            policy.close()
        seconds[mode] = time.time() - t0
        rows[mode] = ledger(run_dir)
        steps = sum(row[5] for row in rows[mode])
        print(f"[ray_eval] {name} {mode}: {r['episodes']} episodes, {steps} steps, "
              f"{seconds[mode]:.1f} s", file=sys.stderr, flush=True)
    steps = sum(row[5] for row in rows["local"])
    many = f"ray_{workers}"
    return {"episodes": len(rows["local"]), "env_steps": steps, "num_envs": cfg.num_envs,
            "workers": workers,
            **{f"seconds_{m}": round(t, 1) for m, t in seconds.items()},
            **{f"episodes_per_min_{m}": round(len(rows[m]) / t * 60, 2)
               for m, t in seconds.items()},
            "speedup": round(seconds["ray_1"] / seconds[many], 2),
            "speedup_vs_local": round(seconds["local"] / seconds[many], 2),
            "same_episodes": all(r == rows["local"] for r in rows.values())}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--max-steps", type=int, default=60, help="LIBERO steps per episode")
    parser.add_argument("--libero-episodes-per-task", type=int, default=2)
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
        results = {"libero": compare("libero", libero_cfg, args.workers, scratch),
                   "tabletop": compare("tabletop", tabletop_cfg, args.workers, scratch)}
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
