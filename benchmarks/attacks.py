"""Attack speed: batched EOT against a per-sample loop, and the wall time of one attack.

- ``eot_speedup``: drawing 64 EOT placements, compositing the patch into 64 frames (Eq. 1)
  and back-propagating to the patch, batched (``sample_placements(64)``, one ``apply_patch``)
  against the same work one sample at a time, timed side by side in this run (medians of
  alternating repeats).
- ``attack_minutes``: one ``vlarmor attack`` (AGSD, its default 300 steps at batch 16, 5%)
  against the shipped ``tiny-ar`` on the goal suite, on every core of this machine, from
  expert demonstrations made beforehand (not timed).

The failure-rate metrics of shared/BENCHMARKS.md wait for policies that succeed clean.

    python benchmarks/attacks.py [--repeats 7] [--steps 300]
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import torch
from _record import record

from vlarmor.attacks.optimise import AttackConfig, attack
from vlarmor.demos import collect
from vlarmor.patch import apply_patch, sample_placements

SIZE, BATCH, AREA = 64, 64, 0.05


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


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--steps", type=int, default=300)
    args = parser.parse_args()
    gen = torch.Generator().manual_seed(0)
    eot_once(True, gen), eot_once(False, gen)  # warm up
    batched, looped = [], []
    for _ in range(args.repeats):
        batched.append(eot_once(True, gen))
        looped.append(eot_once(False, gen))
    speedup = statistics.median(looped) / statistics.median(batched)
    print(f"EOT at batch {BATCH}: batched {1e3 * statistics.median(batched):.1f} ms, "
          f"per-sample loop {1e3 * statistics.median(looped):.1f} ms, x{speedup:.1f}")

    with tempfile.TemporaryDirectory() as tmp:
        demos = Path(tmp) / "goal.hdf5"
        collect("goal", 5, demos, noise=0.1, camera_jitter=0.01)
        cfg = AttackConfig("agsd", "tiny-ar", [str(demos)], str(Path(tmp) / "agsd"),
                           steps=args.steps)
        t0 = time.perf_counter()
        attack(cfg)
        minutes = (time.perf_counter() - t0) / 60
    print(f"one AGSD attack, {args.steps} steps at batch {cfg.batch_size}: {minutes:.2f} min")
    record(
        "attacks",
        {"eot_speedup": round(speedup, 2), "attack_minutes": round(minutes, 3)},
        {
            "eot_ms": {"batched": round(1e3 * statistics.median(batched), 3),
                       "per_sample_loop": round(1e3 * statistics.median(looped), 3)},
            "eot_batch": BATCH, "image_size": SIZE, "area": AREA, "repeats": args.repeats,
            "attack": {"method": "agsd", "policy": "tiny-ar", "suite": "goal",
                       "steps": args.steps, "batch_size": cfg.batch_size,
                       "threads": torch.get_num_threads()},
            "note": "failure-rate metrics (fr, attn_mass_ratio, fr_by_area) are not measured "
                    "yet: the shipped policies fail clean",
        },
    )


if __name__ == "__main__":
    main()
