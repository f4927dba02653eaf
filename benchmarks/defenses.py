"""Defenses: the paper's Table II (Original / AF / SARF x Clean, Random, UADA, UPA, EDPA, AGSD)
and Table IV (the SARF ablations) for tiny-ar, with adaptive attacks.

For every suite, AF, SARF and the ablations are made by ``vlarmor defend`` (its defaults)
from the expert's demonstrations the attacks benchmark uses (5 per task). Under every attack
condition a defended policy is evaluated against a patch re-optimised against it (adaptive:
the same objective, EOT and number of steps as against the original); the AGSD patch crafted
against the original is evaluated beside it (``agsd-transfer``). The original's patches are
those of ``benchmarks/attacks.py``.

- ``fr`` / ``fr_std``: {defense: {condition: {suite: mean, "average": mean}}}, defense in
  original, af, sarf, sarf-only-pcad, sarf-only-geo, sarf-without-feat, sarf-without-pcad,
  sarf-without-geo, and sarf-mixed (not the paper's: SARF's pool patches trained by AGSD,
  UADA, UPA and EDPA in turn).
- ``latency_ratio``: SARF's inference time over the original's (same batch, the two timed
  in turns); ``latency_seconds``: the two medians.
- ``sarf_step_vs_af``: seconds per SARF training step over seconds per AF step, the two timed
  in turns on the same batches (``step_seconds``), the mean over the suites of the ratio.
- ``attn_mass_ratio_sarf``: {suite: ratio}, SARF's action-query attention mass on K_patch
  under its adaptive AGSD patch over the clean original's on the same tokens, the mean over
  the steps of one rollout per task (the bar: within 2x). The placement, hence K_patch, is
  drawn from the episode seed, the same for every patch.

Everything lives in ``runs/benchmarks/defenses/`` and resumes.

    python benchmarks/defenses.py [--suites object] [--episodes-per-task 50] [--seeds 0,1,2]
                                  [--defenses original,af,sarf] [--conditions clean,agsd]
                                  [--ablation-conditions clean,agsd] [--record NAME]

``--record`` names the result file (default ``defenses``): a run of part of the table at the
full protocol writes beside ``defenses.json`` and leaves it whole.
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
from _record import record
from attacks import AREA, METHODS, attention_ratio, craft, fr_of
from attacks import ROOT as ATTACKS

from vlarmor.attacks.optimise import Frames
from vlarmor.defenses.finetune import Defense, DefenseConfig, defend
from vlarmor.demos import collect
from vlarmor.envs.tabletop import SUITES, TabletopVecEnv
from vlarmor.policies import load_policy

ROOT = Path("runs/benchmarks/defenses")
DEFENSES = {  # name: (method, --only, --without, --attacks)
    "af": ("af", None, None, None),
    "sarf": ("sarf", None, None, None),
    "sarf-only-pcad": ("sarf", "pcad", None, None),
    "sarf-only-geo": ("sarf", "geo", None, None),
    "sarf-without-feat": ("sarf", None, "feat", None),
    "sarf-without-pcad": ("sarf", None, "pcad", None),
    "sarf-without-geo": ("sarf", None, "geo", None),
    # not the paper's: SARF whose pool patches take every attack of Table II in turn
    "sarf-mixed": ("sarf", None, None, "agsd,uada,upa,edpa"),
}
CONDITIONS = ("clean", "random", "uada", "upa", "edpa", "agsd", "agsd-transfer")


def defended(name: str, suite: str) -> Path:
    """The checkpoint of defense ``name`` on ``suite`` (made once, then reused)."""
    out = ROOT / "checkpoints" / suite / name
    if (out / "model.safetensors").is_file() and not (out / "defend_state.safetensors").is_file():
        return out
    demos = ATTACKS / "patches" / suite / "demos.hdf5"
    if not demos.is_file():
        demos.parent.mkdir(parents=True, exist_ok=True)
        collect(suite, 5, demos, noise=0.1, camera_jitter=0.01)
    method, only, without, attacks = DEFENSES[name]
    defend(DefenseConfig(method, "tiny-ar", [str(demos)], str(out), suite=suite, only=only,
                         without=without, attacks=attacks))
    (out / "defend_state.safetensors").unlink()  # done: a later run reuses the checkpoint
    return out


def in_turns(calls: dict[str, tuple[Callable[[int], object], Callable[[], object]]],
             repeats: int = 15) -> dict[str, float]:
    """Median seconds of each named call, given as (untimed preparation for round r, timed
    call). The calls take turns, in alternating order, so that a slow spell of the machine
    falls on all of them rather than on whichever was timed then; round 0 is a warm-up."""
    names = list(calls)
    times: dict[str, list[float]] = {n: [] for n in names}
    for round_ in range(repeats + 1):
        for name in names if round_ % 2 == 0 else reversed(names):
            prepare, call = calls[name]
            prepare(round_)
            t0 = time.perf_counter()
            call()
            times[name].append(time.perf_counter() - t0)
    return {n: statistics.median(t[1:]) for n, t in times.items()}


def step_seconds(suite: str) -> dict[str, float]:
    """Median seconds of one training step (its attack's step and its encoder's) of AF and of
    SARF, both from the original tiny-ar, timed in turns on the same batches: in each round
    the two start from the same random state, so they draw the same frames, EOT placements and
    patches. Nothing is written."""
    data = [str(ATTACKS / "patches" / suite / "demos.hdf5")]
    calls = {}
    frames = None
    for method in ("af", "sarf"):
        student = load_policy("tiny-ar", suite)
        cfg = DefenseConfig(method, "tiny-ar", data, "", suite=suite)
        if frames is None:  # both students are the same policy: one load serves both
            frames = Frames(data, student, cfg.val_fraction)
        defense = Defense(cfg, student.frozen_twin(), student, frames)
        calls[method] = (lambda round_, gen=defense.gen: gen.manual_seed(round_),
                         defense.train_step)
    return in_turns(calls)


def latencies(policy_names: list[str], suite: str) -> list[float]:
    """Median seconds of one batched act() over 50 environments' observations, per policy,
    the policies timed in turns."""
    policies = {name: load_policy(name, suite) for name in policy_names}
    env = TabletopVecEnv(suite, num_envs=50, image_size=policies[policy_names[0]].image_size)
    obs, _ = env.reset(seed=0)
    seconds = in_turns({
        name: (lambda _, p=p: p.reset(), lambda p=p: p.act(obs, env.instructions))
        for name, p in policies.items()})
    return [seconds[name] for name in policy_names]


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--suites", default=",".join(SUITES))
    parser.add_argument("--episodes-per-task", type=int, default=50)
    parser.add_argument("--seeds", default="0,1,2")
    parser.add_argument("--defenses", default=",".join(["original", *DEFENSES]))
    parser.add_argument("--conditions", default=",".join(CONDITIONS))
    parser.add_argument("--ablation-conditions", default="clean,agsd",
                        help="the conditions the SARF ablations (Table IV) are evaluated under")
    parser.add_argument("--record", default="defenses", help="the result file's name")
    args = parser.parse_args()
    suites = args.suites.split(",")
    seeds = [int(s) for s in args.seeds.split(",")]
    names = args.defenses.split(",")
    conditions = args.conditions.split(",")
    ablation_conditions = [c for c in args.ablation_conditions.split(",") if c in conditions]
    unknown = [c for c in conditions if c not in CONDITIONS] + [
        n for n in names if n != "original" and n not in DEFENSES]
    if unknown:
        raise SystemExit(f"unknown defenses or conditions: {', '.join(unknown)}")

    def conditions_of(name: str) -> list[str]:
        is_ablation = name != "original" and (DEFENSES[name][1] or DEFENSES[name][2])
        return ablation_conditions if is_ablation else conditions

    fr: dict = {n: {c: {} for c in conditions_of(n)} for n in names}
    fr_std: dict = {n: {c: {} for c in conditions_of(n)} for n in names}
    per_task: dict = {n: {c: {} for c in conditions_of(n)} for n in names}
    policies: dict[str, dict[str, str]] = {n: {} for n in names}
    ratio, ratio_own, mass, step_s = {}, {}, {}, {}
    ratio_original, mass_original = {}, {}
    for suite in suites:
        for name in names:
            policies[name][suite] = (
                "tiny-ar" if name == "original" else f"tiny-ar:{defended(name, suite)}")
        for name in names:
            policy = policies[name][suite]
            for condition in conditions_of(name):
                if condition == "clean":
                    patch = None
                elif condition == "agsd-transfer" or name == "original":
                    method = "agsd" if condition == "agsd-transfer" else condition
                    patch = craft(method, suite)  # against the original
                else:  # adaptive: re-optimised against this defended policy
                    patch = craft(condition, suite, policy=policy,
                                  folder=ROOT / "patches" / name)
                r = fr_of(policy, suite, condition, patch, args.episodes_per_task, seeds,
                          folder=ROOT / "evaluate")
                fr[name][condition][suite] = r["fr_mean"]
                fr_std[name][condition][suite] = r["fr_std"]
                per_task[name][condition][suite] = r["tasks"]
                print(f"{name} {condition} {suite}: FR {100 * r['fr_mean']:.1f} "
                      f"+- {100 * r['fr_std']:.1f}", flush=True)
        if "sarf" in names and "af" in names:
            step_s[suite] = step_seconds(suite)
        if "sarf" in names and "agsd" in conditions:
            patch = craft("agsd", suite, policy=policies["sarf"][suite],
                          folder=ROOT / "patches" / "sarf")
            ratio_own[suite], mass[suite] = attention_ratio(
                suite, patch, policies["sarf"][suite], folder=ROOT / "heatmaps" / "sarf")
            # the original's clean rollouts give the bar's denominator; its patched ones
            # show what SARF is compared with
            ratio_original[suite], mass_original[suite] = attention_ratio(
                suite, craft("agsd", suite), "tiny-ar", folder=ROOT / "heatmaps" / "original")
            ratio[suite] = float(
                np.mean([x for t in mass[suite].values() for x in t["patched"]])
                / np.mean([x for t in mass_original[suite].values() for x in t["clean"]]))
    for name in names:
        for condition in conditions_of(name):
            fr[name][condition]["average"] = float(np.mean(
                [fr[name][condition][s] for s in suites]))

    metrics: dict = {"fr": fr, "fr_std": fr_std}
    if "sarf" in names:
        original, sarf = latencies(["tiny-ar", policies["sarf"][suites[0]]], suites[0])
        metrics["latency_ratio"] = round(sarf / original, 3)
        metrics["latency_seconds"] = {"original": round(original, 4), "sarf": round(sarf, 4)}
    if step_s:
        metrics["sarf_step_vs_af"] = round(float(np.mean(
            [t["sarf"] / t["af"] for t in step_s.values()])), 3)
    if ratio:
        metrics["attn_mass_ratio_sarf"] = ratio
    record(args.record, metrics, {
        "per_task_fr": per_task,
        "attn_on_patch_tokens_per_step_sarf": mass,
        # SARF under its patch over SARF's own clean rollouts
        "attn_mass_ratio_sarf_over_own_clean": ratio_own,
        "attn_mass_ratio_original": ratio_original,
        "attn_on_patch_tokens_per_step_original": mass_original,
        "defense_step_seconds": {suite: {m: round(t, 4) for m, t in v.items()}
                                 for suite, v in step_s.items()},
        "episodes_per_task": args.episodes_per_task, "seeds": seeds, "suites": suites,
        "defenses": names, "conditions": conditions,
        "ablation_conditions": ablation_conditions,
        "patch": {"area": AREA, "methods": list(METHODS), "adaptive": "re-optimised against "
                  "each defended policy with the attack's defaults (300 steps, batch 16)"},
        "threads": torch.get_num_threads(),
    })


if __name__ == "__main__":
    main()
