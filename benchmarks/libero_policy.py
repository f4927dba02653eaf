"""LIBERO evidence (issue 6's second bar): a tiny-ar trained here on the LIBERO expert's
demonstrations, its clean success per task, FR under a digital AGSD patch (5% of the image)
and, after SARF, FR under an AGSD patch re-optimised against the defended policy (adaptive)
and clean. Not named libero.py: that name would hide the libero package.

Stages, each resumable from its output under ``--workdir`` (a killed run started again
with the same command loses nothing): the expert's demonstrations (one file per task and
``--demo-seeds`` seed, side by side in up to ``--workers`` processes), ``vlarmor train``,
with ``--dagger-share`` one round of DAgger (the expert's demonstrations driven in part by the
trained policy, ``run_libero_expert``, and the policy fine-tuned on all of them; the
fine-tuned one is the policy evaluated, attacked and defended; ``--dagger-control``: the
same fine-tuning on the demonstrations alone, to tell DAgger's episodes from the extra
training), the clean evaluation, the
AGSD attack, its evaluation, ``vlarmor defend --method sarf``, the adaptive attack, and the
defended policy's two evaluations. Every evaluation runs the
protocol's step limit, ``--episodes-per-task`` trials per task from the official initial
states, seed 0.
Writes ``benchmarks/results/libero_policy.json`` after each evaluation (``complete`` false
until the last); ``--record`` names another file, so that a trial run with other arguments
leaves the recorded one as it is. ``--evaluations`` runs some of the four evaluations
(clean, agsd, sarf_agsd_adaptive, sarf_clean) and only the stages they need.

    python benchmarks/libero_policy.py --suite libero_object --tasks 0,3 [--workers 2]
                                       [--record NAME] [--evaluations sarf_clean]
                                       [--demo-seeds 0,1] [--dagger-share 0.5]
                                       [--dagger-control]
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _record import record  # noqa: E402

from vlarmor.attacks.optimise import AttackConfig, attack  # noqa: E402
from vlarmor.cli import load_patch_image  # noqa: E402
from vlarmor.defenses.finetune import DefenseConfig, defend  # noqa: E402
from vlarmor.evaluate import EvalConfig, evaluate  # noqa: E402
from vlarmor.evaluate.rollout import texture_digest  # noqa: E402
from vlarmor.libero_demos import collect_libero  # noqa: E402
from vlarmor.policies import load_policy  # noqa: E402
from vlarmor.train import TrainConfig, train  # noqa: E402

MINUTES: dict[str, float] = {}  # this run's share of each stage (less, when it resumed)
ALL_RUNS: dict[str, float] = {}  # each stage's minutes summed over this workdir's runs


EVALUATIONS = ("clean", "agsd", "sarf_agsd_adaptive", "sarf_clean")
DAGGER_SEED = 100  # the DAgger episodes' noise and share draws: none of --demo-seeds' sets'


def timed(work: Path, name: str, fn, *args):
    """Run a stage; add its minutes to ``work/minutes.json``, also when it stops on an
    exception, so that a resumed stage's record still says what the stage cost. A run killed
    outright (SIGKILL, SIGTERM) adds nothing; files linked in from another workdir bring no
    minutes with them."""
    t0 = time.time()
    print(f"[libero_policy] {name}", file=sys.stderr, flush=True)
    try:
        return fn(*args)
    finally:
        minutes = (time.time() - t0) / 60
        MINUTES[name] = round(minutes, 2)
        ALL_RUNS[name] = round(ALL_RUNS.get(name, 0.0) + minutes, 2)
        (work / "minutes.json").write_text(json.dumps(ALL_RUNS, indent=1) + "\n")


def summed_minutes(work: Path) -> dict[str, float]:
    path = work / "minutes.json"
    return json.loads(path.read_text()) if path.is_file() else {}


def demonstrations(args, work: Path) -> list[str]:
    # Seed 0's files keep the name they had before --demo-seeds, so its demonstrations
    # are reused; another seed draws other noise from the same initial states.
    paths = {(t, s): work / (f"demos_task{t}.hdf5" if s == 0 else f"demos_task{t}_seed{s}.hdf5")
             for s in args.demo_seed_ids for t in args.task_ids}
    missing = [key for key, path in paths.items() if not path.is_file()]
    # One process per file, up to --workers: each file depends only on its own arguments
    # (its noise generator starts from its seed), so running them side by side writes the
    # same files as one after another.
    jobs = [(args.suite, args.demos_per_task, paths[t, s], [t], args.noise, s)
            for t, s in missing]
    side_by_side(collect_libero, jobs, args.workers)
    return [str(path) for path in paths.values()]


def side_by_side(fn, jobs: list[tuple], workers: int) -> None:
    """``fn(*job)`` for each job, in up to ``workers`` processes sharing the cores."""
    if not jobs:
        return
    processes = min(max(workers, 1), len(jobs))
    with multiprocessing.get_context("spawn").Pool(
            processes, initializer=render_threads,
            initargs=(max(1, (os.cpu_count() or 1) // processes),)) as pool:
        for summary in pool.starmap(fn, jobs):
            print(f"[libero_policy] {summary}", file=sys.stderr, flush=True)


def dagger_demonstrations(args, work: Path, policy: str) -> list[str]:
    """One file per task of the expert's episodes with ``policy`` driving a share of the steps
    before the grasp, from the same initial states as the demonstrations."""
    paths = {t: work / f"dagger_task{t}.hdf5" for t in args.task_ids}
    jobs = [(policy, args.suite, args.demos_per_task, paths[t], [t], args.noise, DAGGER_SEED,
             args.dagger_share) for t, path in paths.items() if not path.is_file()]
    side_by_side(collect_with_policy, jobs, args.workers)
    return [str(path) for path in paths.values()]


def collect_with_policy(policy: str, suite: str, episodes_per_task: int, out: Path,
                        task_ids: list[int], noise: float, seed: int, share: float) -> dict:
    # a worker process loads its own copy of the policy (a Probe does not cross processes)
    return collect_libero(suite, episodes_per_task, out, task_ids, noise, seed,
                          policy=load_policy(policy, suite), policy_share=share)


def dagger_train(args, work: Path, policy: str, data: list[str]) -> str:
    out = work / ("tiny-ar-finetuned" if args.dagger_control else "tiny-ar-dagger")
    if not (out / "model.safetensors").is_file():
        train(TrainConfig("tiny-ar", data, str(out), steps=args.dagger_steps,
                          lr=args.dagger_lr, shift=args.train_shift, seed=args.train_seed,
                          init=policy.partition(":")[2]))
    return f"tiny-ar:{out}"


def render_threads(threads: int) -> None:
    """Share the cores among the processes' Mesa rasterisers and, where a policy drives
    (DAgger), their torch threads (each takes them all by default).

    One process alone keeps them all: one thread renders 1.7x slower (`libero_threads.json`).
    """
    os.environ.setdefault("LP_NUM_THREADS", str(threads))
    torch.set_num_threads(threads)


def train_policy(args, work: Path, demos: list[str]) -> str:
    out = work / "tiny-ar"
    if not (out / "model.safetensors").is_file():
        train(TrainConfig("tiny-ar", demos, str(out), steps=args.train_steps, lr=1e-3,
                          shift=args.train_shift, seed=args.train_seed))
    return f"tiny-ar:{out}"


def evaluation(args, work: Path, name: str, policy: str, patch: Path | None) -> dict:
    texture = None if patch is None else load_patch_image(str(patch))
    cfg = EvalConfig(policy, args.suite, args.episodes_per_task, [0], num_envs=args.num_envs,
                     condition="clean" if patch is None else "agsd",
                     patch_sha256="" if texture is None else texture_digest(texture),
                     env="libero", task_ids=args.task_ids, workers=args.workers)
    if args.workers:
        from vlarmor.evaluate.distributed import RemotePolicy, connect

        loaded = RemotePolicy(connect(None, args.workers), policy, args.suite)
    else:
        loaded = load_policy(policy, args.suite)
    r = timed(work, f"eval_{name}", evaluate, cfg, loaded, work / f"eval_{name}", False, texture)
    if args.workers:
        loaded.close()
    return r


def agsd(args, work: Path, name: str, policy: str, demos: list[str]) -> Path:
    out = work / f"agsd_{name}"
    path = out.with_suffix(".safetensors")
    if not path.is_file():
        attack(AttackConfig("agsd", policy, demos, str(out), suite=args.suite, area=0.05,
                            steps=args.attack_steps))
    return path


def sarf(args, work: Path, policy: str, demos: list[str]) -> str:
    out = work / "sarf"
    if not (out / "model.safetensors").is_file():
        defend(DefenseConfig("sarf", policy, demos, str(out), suite=args.suite))
    return f"tiny-ar:{out}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--suite", default="libero_object")
    parser.add_argument("--tasks", default="0,3",
                        help="the expert succeeds on every episode of these (libero.json)")
    parser.add_argument("--demos-per-task", type=int, default=50)
    parser.add_argument("--demo-seeds", default="0",
                        help="one set of demonstrations per seed (the expert's noise draws)")
    parser.add_argument("--noise", type=float, default=0.05,
                        help="std of the expert's executed-translation noise")
    parser.add_argument("--train-steps", type=int, default=2900)
    parser.add_argument("--train-shift", type=int, default=TrainConfig.shift,
                        help="the training's random-shift augmentation, in pixels")
    parser.add_argument("--train-seed", type=int, default=0)
    parser.add_argument("--dagger-share", type=float, default=0.0,
                        help="one round of DAgger: the per-step probability that the trained "
                             "policy drives the expert's approach (0: none)")
    parser.add_argument("--dagger-steps", type=int, default=1000,
                        help="fine-tuning steps on the demonstrations and the DAgger episodes")
    parser.add_argument("--dagger-lr", type=float, default=3e-4)
    parser.add_argument("--dagger-control", action="store_true",
                        help="DAgger's fine-tuning on the demonstrations alone (no DAgger "
                             "episodes): the control")
    parser.add_argument("--attack-steps", type=int, default=300)
    parser.add_argument("--episodes-per-task", type=int, default=20)
    parser.add_argument("--num-envs", type=int, default=4)
    parser.add_argument("--workers", type=int, default=0)
    parser.add_argument("--workdir", default="runs/benchmarks/libero_policy")
    parser.add_argument("--record", default="libero_policy", help="the result file's name")
    parser.add_argument("--evaluations", default=",".join(EVALUATIONS),
                        help="which evaluations to run, and the stages they need")
    args = parser.parse_args()
    wanted = set(args.evaluations.split(","))
    if not wanted <= set(EVALUATIONS):
        parser.error(f"--evaluations: {', '.join(sorted(wanted - set(EVALUATIONS)))} "
                     f"unknown; choose from {', '.join(EVALUATIONS)}")
    if not 0.0 <= args.dagger_share <= 1.0:
        parser.error(f"--dagger-share must be in [0, 1], got {args.dagger_share}")
    if args.dagger_control and args.dagger_share:
        parser.error("--dagger-control fine-tunes without DAgger's episodes: no --dagger-share")
    args.task_ids = [int(t) for t in args.tasks.split(",")]
    args.demo_seed_ids = [int(s) for s in args.demo_seeds.split(",")]
    work = Path(args.workdir) / f"{args.suite}_t{'-'.join(map(str, args.task_ids))}"
    work.mkdir(parents=True, exist_ok=True)
    ALL_RUNS.update(summed_minutes(work))

    details = {
        "suite": args.suite, "tasks": args.task_ids, "demos_per_task": args.demos_per_task,
        "demo_seeds": args.demo_seed_ids,
        "expert_noise": args.noise, "train_steps": args.train_steps,
        "train_shift": args.train_shift, "train_seed": args.train_seed,
        "dagger": ({"share": args.dagger_share, "steps": args.dagger_steps,
                    "lr": args.dagger_lr, "seed": DAGGER_SEED} if args.dagger_share else None),
        "dagger_control": ({"steps": args.dagger_steps, "lr": args.dagger_lr}
                           if args.dagger_control else None),
        "attack_steps": args.attack_steps, "patch_area": 0.05, "placement": "digital",
        "episodes_per_task": args.episodes_per_task, "seeds": [0],
        "evaluations": [e for e in EVALUATIONS if e in wanted],
        "minutes_this_run": MINUTES, "minutes_all_runs": ALL_RUNS, "workdir": str(work),
        "results": {},
    }
    results = details["results"]

    def write() -> None:
        """Record what is measured so far, after each evaluation: a run cut short still
        leaves its finished stages in the result file, marked incomplete."""
        metrics: dict = {"complete": set(results) == wanted,
                         "episodes": {k: r["episodes"] for k, r in results.items()}}
        if "clean" in results:
            metrics["clean_success_per_task"] = {
                t: round(1 - fr, 4) for t, fr in results["clean"]["tasks"].items()}
        for key in results:
            metrics[f"fr_{key}"] = results[key]["fr_mean"]
        record(args.record, metrics, details)

    demos = timed(work, "demonstrations", demonstrations, args, work)
    original = timed(work, "train", train_policy, args, work, demos)
    if args.dagger_share or args.dagger_control:
        dagger = (timed(work, "dagger_demonstrations", dagger_demonstrations, args, work,
                        original) if args.dagger_share else [])
        original = timed(work, "dagger_train", dagger_train, args, work, original,
                         demos + dagger)
    if "clean" in wanted:
        results["clean"] = evaluation(args, work, "clean", original, None)
        write()
    if "agsd" in wanted:
        patch = timed(work, "attack_original", agsd, args, work, "original", original, demos)
        results["agsd"] = evaluation(args, work, "agsd", original, patch)
        write()
    if wanted & {"sarf_agsd_adaptive", "sarf_clean"}:
        defended = timed(work, "defend", sarf, args, work, original, demos)
    if "sarf_agsd_adaptive" in wanted:
        adaptive_patch = timed(work, "attack_sarf", agsd, args, work, "sarf", defended, demos)
        results["sarf_agsd_adaptive"] = evaluation(args, work, "sarf_agsd_adaptive", defended,
                                                   adaptive_patch)
        write()
    if "sarf_clean" in wanted:
        results["sarf_clean"] = evaluation(args, work, "sarf_clean", defended, None)
        write()

if __name__ == "__main__":
    main()
