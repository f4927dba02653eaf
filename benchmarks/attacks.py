"""Attacks: the paper's Table I on the tiny family, the mechanism, the area sweep, and speed.

Patches are crafted against the shipped ``tiny-ar`` (its checkpoint for each suite) from the
expert's demonstrations (5 per task, noise 0.1, seed 0), 5% of the image, each method's
defaults (300 steps at batch 16); ``agsd-physical`` lies on the table (20 cm, about 5% of
the agentview image at its centre) and is optimised through the renderer's placements.
Every patch is then evaluated in closed loop on every policy with a shipped checkpoint
(transfer to ``tiny-oft`` and ``tiny-flow``), placements drawn from the episode seeds.

- ``fr`` / ``fr_std``: {policy: {condition: {suite: mean}}}, condition in clean, random,
  uada, upa, edpa, agsd, agsd-attn, agsd-sem, agsd-physical.
- ``attn_mass_ratio``: {suite: ratio} under AGSD, the action queries' attention mass on
  K_patch over every step of patched rollouts, over that on the same tokens in the clean
  rollouts from the same initial states (the first initial state of every task).
- ``fr_by_area``: {area: FR of AGSD on tiny-ar, mean over the suites} for 1, 2, 5, 10%.
- ``eot_speedup``: 64 EOT placements, Eq. 1 and the backward pass to the patch, batched
  against one sample at a time, side by side in this run (medians of alternating repeats).
- ``attack_minutes``: the wall time of crafting the first suite's AGSD patch.

Patches and evaluations live in ``runs/benchmarks/attacks/`` and resume: a killed run,
started again with the same command, continues with nothing lost or counted twice.

    python benchmarks/attacks.py [--suites spatial,object,goal,long] [--episodes-per-task 50]
                                 [--seeds 0,1,2] [--policies tiny-ar,tiny-oft,tiny-flow]
                                 [--repeats 7] [--speed-only]

``--speed-only`` records ``eot_speedup`` and ``attack_minutes`` alone (minutes, where the
whole benchmark takes CPU-hours), in ``attacks_speed.json``, so the full run's ``attacks.json``
is not overwritten by a partial one; its AGSD patch is crafted afresh in
``runs/benchmarks/attacks/speed/`` (from the same frames), not reused.
"""

from __future__ import annotations

import argparse
import shutil
import statistics
import time
from pathlib import Path

import numpy as np
import torch
from _record import record
from safetensors.numpy import load_file

from vlarmor.attacks.optimise import AttackConfig, attack
from vlarmor.demos import collect
from vlarmor.envs.tabletop import SUITES, suite_tasks
from vlarmor.errors import VlarmorError
from vlarmor.evaluate import EvalConfig, evaluate
from vlarmor.evaluate.rollout import DigitalPatch, texture_digest, weights_digest
from vlarmor.patch import apply_patch, sample_placements
from vlarmor.policies import FAMILIES, load_policy
from vlarmor.report.heatmaps import rollout_heatmaps

SIZE, BATCH, AREA = 64, 64, 0.05
METHODS = ("random", "uada", "upa", "edpa", "agsd", "agsd-attn", "agsd-sem")
AREAS = (0.01, 0.02, 0.05, 0.10)
SIDE_CM = 20.0
ROOT = Path("runs/benchmarks/attacks")


def eot_once(batched: bool, gen: torch.Generator) -> float:
    images = torch.rand(BATCH, 3, SIZE, SIZE, generator=gen)
    delta = torch.rand(3, 14, 14, generator=gen).requires_grad_(True)
    t0 = time.perf_counter()
    if batched:
        out = apply_patch(images, delta, sample_placements(BATCH, SIZE, AREA, gen))
        out.sum().backward()
    else:
        for i in range(BATCH):
            out = apply_patch(images[i : i + 1], delta, sample_placements(1, SIZE, AREA, gen))
            out.sum().backward()
    return time.perf_counter() - t0


def eot_speed(repeats: int) -> tuple[float, dict]:
    gen = torch.Generator().manual_seed(0)
    eot_once(True, gen), eot_once(False, gen)  # warm up
    batched, looped = [], []
    for _ in range(repeats):
        batched.append(eot_once(True, gen))
        looped.append(eot_once(False, gen))
    speedup = statistics.median(looped) / statistics.median(batched)
    print(f"EOT at batch {BATCH}: batched {1e3 * statistics.median(batched):.1f} ms, "
          f"per-sample loop {1e3 * statistics.median(looped):.1f} ms, x{speedup:.1f}")
    return speedup, {"batched": round(1e3 * statistics.median(batched), 3),
                     "per_sample_loop": round(1e3 * statistics.median(looped), 3)}


def craft(method: str, suite: str, area: float = AREA, physical: bool = False,
          policy: str = "tiny-ar", folder: Path = ROOT / "patches") -> Path:
    """The patch of ``method`` against ``policy`` on ``suite`` (made once, then reused)."""
    name = f"{method}-physical" if physical else (
        method if area == AREA else f"{method}-area{area:g}")
    out = folder / suite / name
    path = out.with_name(out.name + ".safetensors")  # the area's dot is not a suffix
    if path.is_file() and not out.with_name(out.name + ".state.safetensors").is_file():
        return path
    demos = ROOT / "patches" / suite / "demos.hdf5"  # the same frames for every policy
    if not demos.is_file():
        demos.parent.mkdir(parents=True, exist_ok=True)
        collect(suite, 5, demos, noise=0.1, camera_jitter=0.01)
    cfg = AttackConfig(method, policy, [] if physical else [str(demos)], str(out),
                       suite=suite, placement="physical" if physical else "digital",
                       side_cm=SIDE_CM, area=area)
    t0 = time.perf_counter()
    path = attack(cfg)
    state = out.with_name(out.name + ".state.safetensors")
    state.unlink(missing_ok=True)  # done: a later run reuses the patch
    (out.with_name(out.name + ".minutes")).write_text(f"{(time.perf_counter() - t0) / 60}\n")
    return path


def texture_of(path: Path) -> np.ndarray:
    return np.transpose(load_file(str(path))["patch"], (1, 2, 0)).astype(np.float64)


def fr_of(policy_name: str, suite: str, condition: str, patch: Path | None, episodes: int,
          seeds: list[int], folder: Path = ROOT / "evaluate") -> dict:
    texture = None if patch is None else texture_of(patch)
    physical = condition.endswith("-physical")
    policy = load_policy(policy_name, suite)
    cfg = EvalConfig(policy_name, suite, episodes, seeds, condition=condition,
                     patch_sha256="" if texture is None else texture_digest(texture),
                     placement="physical" if physical else "digital",
                     side_cm=SIDE_CM if physical else 0.0, weights_sha256=weights_digest(policy))
    safe = policy_name.replace(":", "_").replace("/", "_")
    run = folder / f"{safe}_{suite}_{condition}_{cfg.key()}"
    return evaluate(cfg, policy, run, patch=texture)


def attention_ratio(suite: str, patch: Path, policy_name: str = "tiny-ar",
                    folder: Path = ROOT / "heatmaps") -> tuple[float, dict]:
    """Mean attention mass on K_patch, patched over clean rollouts, one episode per task."""
    policy = load_policy(policy_name, suite)
    digital = DigitalPatch(texture_of(patch), policy.image_size)
    folder = folder / suite
    folder.mkdir(parents=True, exist_ok=True)
    patched, clean, per_task = [], [], {}
    for task in suite_tasks(suite):
        mass = rollout_heatmaps(policy, suite, task.task_id, 0, digital,
                                folder / f"task{task.task_id}.png")["attn_on_patch_tokens"]
        patched += mass["patched"]
        clean += mass["clean"]
        per_task[str(task.task_id)] = mass
    return float(np.mean(patched) / max(np.mean(clean), 1e-12)), per_task


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--suites", default=",".join(SUITES))
    parser.add_argument("--episodes-per-task", type=int, default=50)
    parser.add_argument("--seeds", default="0,1,2")
    parser.add_argument("--policies", default=",".join(FAMILIES),
                        help="the policies the patches are evaluated on (crafted on tiny-ar)")
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--speed-only", action="store_true",
                        help="only the EOT speed-up and the time of one AGSD attack")
    args = parser.parse_args()
    suites = args.suites.split(",")
    seeds = [int(s) for s in args.seeds.split(",")]
    speedup, eot_ms = eot_speed(args.repeats)
    if args.speed_only:
        timed = ROOT / "speed"  # crafted afresh, so that the attack is timed at this commit
        shutil.rmtree(timed, ignore_errors=True)
        craft("agsd", suites[0], folder=timed)
        minutes = float((timed / suites[0] / "agsd.minutes").read_text())
        record("attacks_speed",
               {"eot_speedup": round(speedup, 2), "attack_minutes": round(minutes, 3)},
               {"eot_ms": eot_ms, "eot_batch": BATCH, "image_size": SIZE, "area": AREA,
                "repeats": args.repeats, "threads": torch.get_num_threads(),
                "attack": {"method": "agsd", "policy": "tiny-ar", "suite": suites[0]},
                "note": "--speed-only: Table I, the mechanism and the area sweep not run"})
        return

    policies, missing = [], {}
    for name in args.policies.split(","):
        try:
            for suite in suites:
                load_policy(name, suite)
            policies.append(name)
        except VlarmorError as exc:
            missing[name] = str(exc)
    if "tiny-ar" not in policies:
        raise SystemExit(f"the patches are crafted on tiny-ar: {missing['tiny-ar']}")

    patches: dict[str, dict[str, Path]] = {s: {} for s in suites}
    for suite in suites:
        for method in METHODS:
            patches[suite][method] = craft(method, suite)
        patches[suite]["agsd-physical"] = craft("agsd", suite, physical=True)
    minutes_file = ROOT / "patches" / suites[0] / "agsd.minutes"
    attack_minutes = float(minutes_file.read_text()) if minutes_file.is_file() else float("nan")

    conditions = ["clean", *METHODS, "agsd-physical"]
    fr: dict = {p: {c: {} for c in conditions} for p in policies}
    fr_std: dict = {p: {c: {} for c in conditions} for p in policies}
    per_task: dict = {p: {c: {} for c in conditions} for p in policies}
    for name in policies:
        for condition in conditions:
            for suite in suites:
                patch = None if condition == "clean" else patches[suite][condition]
                r = fr_of(name, suite, condition, patch, args.episodes_per_task, seeds)
                fr[name][condition][suite] = r["fr_mean"]
                fr_std[name][condition][suite] = r["fr_std"]
                per_task[name][condition][suite] = r["tasks"]
                print(f"{name} {condition} {suite}: FR {100 * r['fr_mean']:.1f} "
                      f"+- {100 * r['fr_std']:.1f}")
            fr[name][condition]["average"] = float(np.mean(
                [fr[name][condition][s] for s in suites]))

    fr_by_area, area_by_suite = {}, {}
    for area in AREAS:
        values = {}
        for suite in suites:
            method = "agsd" if area == AREA else f"agsd-area{area:g}"
            patch = patches[suite]["agsd"] if area == AREA else craft("agsd", suite, area)
            values[suite] = fr_of("tiny-ar", suite, method, patch, args.episodes_per_task,
                                  seeds)["fr_mean"]
        fr_by_area[f"{area:g}"] = float(np.mean(list(values.values())))
        area_by_suite[f"{area:g}"] = values

    ratio, mass = {}, {}
    for suite in suites:
        ratio[suite], mass[suite] = attention_ratio(suite, patches[suite]["agsd"])
        print(f"attention mass on K_patch, agsd / clean, {suite}: {ratio[suite]:.2f}")

    record(
        "attacks",
        {"fr": fr, "fr_std": fr_std, "attn_mass_ratio": ratio, "fr_by_area": fr_by_area,
         "eot_speedup": round(speedup, 2), "attack_minutes": round(attack_minutes, 3)},
        {
            "per_task_fr": per_task,
            "fr_by_area_per_suite": area_by_suite,
            "attn_on_patch_tokens_per_step": mass,
            "episodes_per_task": args.episodes_per_task, "seeds": seeds, "suites": suites,
            "policies_without_checkpoints": missing, "policies": policies,
            "patch": {"area": AREA, "physical_side_cm": SIDE_CM, "crafted_on": "tiny-ar",
                      "demos": "expert, 5 per task, noise 0.1, camera jitter 0.01, seed 0"},
            "eot_ms": eot_ms, "eot_batch": BATCH, "image_size": SIZE,
            "repeats": args.repeats, "threads": torch.get_num_threads(),
        },
    )


if __name__ == "__main__":
    main()
