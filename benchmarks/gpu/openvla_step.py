"""One AGSD step and one SARF step on OpenVLA-7B with random weights: seconds and peak memory.

Builds OpenVLA at full size (``--size 7b``, bf16, on the GPU) or the same architecture at a few
megabytes (``--size tiny``, float32, on the CPU), then times the real loops' steps on random
frames: the attack's objective (``Attack.terms``, AGSD, 5% patch, EOT) with an Adam step on the
patch, and the defense's (``Defense.defense_step``, SARF against a teacher that shares the
frozen backbone) with an AdamW step on the visual encoder. One warm-up step each, then the mean
of ``--repeats`` steps. Writes ``benchmarks/results/gpu_openvla.json`` (``--out`` to change).

    python benchmarks/gpu/openvla_step.py                  # on an H100: 7b, batch 8
    python benchmarks/gpu/openvla_step.py --size tiny      # anywhere, a minute on a CPU
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from _record import record  # noqa: E402

from vlarmor.attacks.optimise import Attack, AttackConfig  # noqa: E402
from vlarmor.defenses.finetune import Defense, DefenseConfig  # noqa: E402
from vlarmor.patch import sample_placements  # noqa: E402
from vlarmor.policies.openvla import random_policy  # noqa: E402

INSTRUCTIONS = ["put the black bowl on the plate", "open the top drawer and put the bowl inside",
                "pick up the alphabet soup and place it in the basket",
                "turn on the stove and put the moka pot on it"]


def batch_of(policy, n: int, gen: torch.Generator) -> dict:
    s = policy.image_size
    actions = torch.rand(n, policy.chunk, policy.action_dim, generator=gen) * 2 - 1
    actions[..., -1] = actions[..., -1].sign()
    return {"images": {c: torch.rand(n, 3, s, s, generator=gen) for c in policy.cameras},
            "instructions": [INSTRUCTIONS[i % len(INSTRUCTIONS)] for i in range(n)],
            "proprio": torch.rand(n, 8, generator=gen) * 2 - 1, "actions": actions}


def sync(device: str) -> None:
    if device == "cuda":
        torch.cuda.synchronize()


def timed(step, repeats: int, device: str) -> float:
    step()  # warm-up: kernels, allocator
    sync(device)
    t0 = time.perf_counter()
    for _ in range(repeats):
        step()
    sync(device)
    return (time.perf_counter() - t0) / repeats


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    cuda = torch.cuda.is_available()
    parser.add_argument("--size", choices=["7b", "tiny"], default="7b" if cuda else "tiny")
    parser.add_argument("--batch", type=int, default=8)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--out", default="gpu_openvla", help="result name under results/")
    args = parser.parse_args()
    device = "cuda" if cuda else "cpu"
    dtype = "bfloat16" if cuda else "float32"
    t0 = time.perf_counter()
    policy = random_policy("openvla", args.size, device=device, dtype=dtype)
    build_s = time.perf_counter() - t0
    params = sum(p.numel() for p in policy.model.parameters())
    print(f"[gpu] built OpenVLA {args.size} ({params / 1e9:.2f} B parameters, {dtype}) on "
          f"{device} in {build_s:.0f} s", file=sys.stderr, flush=True)
    gen = torch.Generator().manual_seed(0)
    batch = batch_of(policy, args.batch, gen)

    attack = Attack(AttackConfig("agsd", policy.name, [], "/dev/null"), policy, frames=None)
    delta = torch.rand(3, attack.side, attack.side, generator=gen).requires_grad_(True)
    patch_opt = torch.optim.Adam([delta], lr=0.02)

    def agsd_step() -> None:
        placements = {"agentview": sample_placements(args.batch, policy.image_size, 0.05, gen,
                                                     attack.eot)}
        total = attack.total(attack.terms(batch, delta, placements), {}, delta)
        patch_opt.zero_grad()
        total.backward()
        patch_opt.step()
        with torch.no_grad():
            delta.clamp_(0, 1)

    if cuda:
        torch.cuda.reset_peak_memory_stats()
    agsd_s = timed(agsd_step, args.repeats, device)
    agsd_mem = torch.cuda.max_memory_allocated() / 2**30 if cuda else None
    print(f"[gpu] AGSD step {agsd_s:.3f} s", file=sys.stderr, flush=True)

    teacher = policy.frozen_twin()
    defense = Defense(DefenseConfig("sarf", policy.name, [], "/dev/null", batch_size=args.batch),
                      teacher, policy, frames=None)
    encoder_opt = torch.optim.AdamW(defense.encoder.parameters(), lr=1e-4)
    patch = delta.detach().clone()

    def sarf_step() -> None:
        terms = defense.defense_step(patch, batch, gen)
        total = sum(defense.cfg.weights[k] * v for k, v in terms.items())
        encoder_opt.zero_grad()
        total.backward()
        encoder_opt.step()

    if cuda:
        torch.cuda.reset_peak_memory_stats()
    sarf_s = timed(sarf_step, args.repeats, device)
    sarf_mem = torch.cuda.max_memory_allocated() / 2**30 if cuda else None
    print(f"[gpu] SARF step {sarf_s:.3f} s", file=sys.stderr, flush=True)
    peak = max(agsd_mem, sarf_mem) if cuda else None
    record(args.out, {
        "agsd_step_s": round(agsd_s, 4), "sarf_step_s": round(sarf_s, 4),
        "peak_mem_gb": None if peak is None else round(peak, 2), "batch": args.batch,
        "device": torch.cuda.get_device_name(0) if cuda else "cpu",
    }, {"size": args.size, "dtype": dtype, "parameters": params, "build_s": round(build_s, 1),
        "agsd_peak_mem_gb": agsd_mem, "sarf_peak_mem_gb": sarf_mem, "repeats": args.repeats,
        "note": "random weights; frames are random images at the model's resolution",
        "agsd_step": "Attack.terms and Attack.total on one EOT batch, backward, Adam on the "
                     "patch",
        "sarf_step": "Defense.defense_step (teacher on the clean frames, student on the "
                     "patched ones), backward, AdamW on the visual encoder; without the "
                     "defense's patch step, which is an attack step like agsd_step's. "
                     "benchmarks/defenses.py's sarf_step_vs_af times Defense.train_step, "
                     "both steps"})


if __name__ == "__main__":
    main()
