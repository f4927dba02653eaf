"""What ``vlarmor.allocator`` (glibc's settings at import) buys: the same work with and without
it, side by side in one run, each in a fresh process (``VLARMOR_KEEP_FREED_MEMORY=0`` leaves
glibc's defaults).

- ``decode_speedup``: one batched ``tiny-ar`` decode at 50 environments (the shipped spatial
  checkpoint, random frames), median milliseconds over 20 calls per process, with
  ``decode_page_faults`` per call.
- ``eval_speedup``: ``vlarmor evaluate --policy tiny-ar --suite spatial --episodes-per-task 10
  --seeds 0``, wall seconds of the evaluation (a fresh run directory each time), and whether
  both gave the same failure rate.

Each is the ratio of the medians over ``--repeats`` alternating pairs.

    python benchmarks/allocator.py [--repeats 3]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from _record import record

DECODE = """
import json, resource, statistics, time, torch
from vlarmor.allocator import SETTINGS
from vlarmor.policies import load_policy
policy = load_policy("tiny-ar", "spatial"); model = policy.model
gen = torch.Generator().manual_seed(0)
images = {c: torch.rand(50, 3, 64, 64, generator=gen) for c in policy.cameras}
ids, mask = policy.tokenizer.encode(["pick up the black bowl and place it on the plate"] * 50)
proprio = torch.zeros(50, model.cfg.proprio_dim)
with torch.inference_mode():
    for _ in range(5):
        model.decode_ar(images, ids, mask, proprio)
    faults, times = resource.getrusage(resource.RUSAGE_SELF).ru_minflt, []
    for _ in range(20):
        t0 = time.perf_counter(); model.decode_ar(images, ids, mask, proprio)
        times.append(time.perf_counter() - t0)
    faults = (resource.getrusage(resource.RUSAGE_SELF).ru_minflt - faults) / 20
print(json.dumps({"ms": 1e3 * statistics.median(times), "faults": faults,
                  "settings": SETTINGS}))
"""


def environment(keep: bool) -> dict[str, str]:
    return {**os.environ, "VLARMOR_KEEP_FREED_MEMORY": "1" if keep else "0"}


def decode(keep: bool) -> dict:
    out = subprocess.run([sys.executable, "-c", DECODE], env=environment(keep), check=True,
                         capture_output=True, text=True)
    return json.loads(out.stdout.splitlines()[-1])


def evaluation(keep: bool, folder: Path) -> tuple[float, float]:
    run = folder / ("keep" if keep else "default")
    shutil.rmtree(run, ignore_errors=True)
    t0 = time.perf_counter()
    out = subprocess.run([sys.executable, "-m", "vlarmor", "evaluate", "--policy", "tiny-ar",
                          "--suite", "spatial", "--episodes-per-task", "10", "--seeds", "0",
                          "--json", "--out", str(run)],
                         env=environment(keep), check=True, capture_output=True, text=True)
    seconds = time.perf_counter() - t0
    return seconds, json.loads(out.stdout.splitlines()[-1])["fr_mean"]


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    runs: dict[str, list] = {"decode_keep": [], "decode_default": [], "eval_keep": [],
                             "eval_default": [], "fr_keep": [], "fr_default": []}
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(args.repeats):
            for keep in (True, False):
                tag = "keep" if keep else "default"
                runs[f"decode_{tag}"].append(decode(keep))
                seconds, fr = evaluation(keep, Path(tmp))
                runs[f"eval_{tag}"].append(round(seconds, 2))
                runs[f"fr_{tag}"].append(fr)
                print(f"repeat {i} {tag}: decode {runs[f'decode_{tag}'][-1]['ms']:.1f} ms, "
                      f"evaluation {seconds:.1f} s, FR {fr:.3f}", flush=True)
    median_ms = {t: statistics.median(r["ms"] for r in runs[f"decode_{t}"])
                 for t in ("keep", "default")}
    median_s = {t: statistics.median(runs[f"eval_{t}"]) for t in ("keep", "default")}
    record("allocator", {
        "decode_speedup": round(median_ms["default"] / median_ms["keep"], 3),
        "decode_ms": {t: round(v, 1) for t, v in median_ms.items()},
        "decode_page_faults": {t: statistics.median(r["faults"] for r in runs[f"decode_{t}"])
                               for t in ("keep", "default")},
        "eval_speedup": round(median_s["default"] / median_s["keep"], 3),
        "eval_seconds": median_s,
        "same_fr": runs["fr_keep"] == runs["fr_default"],
    }, {"runs": runs, "repeats": args.repeats, "settings": runs["decode_keep"][0]["settings"],
        "evaluation": "tiny-ar, spatial, 10 episodes per task, seed 0 (100 episodes)",
        "decode": "tiny-ar/spatial, batch 50, both cameras, median of 20 calls"})


if __name__ == "__main__":
    main()
