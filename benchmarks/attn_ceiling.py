"""How far a patch can raise the action queries' attention on its tokens (issue 4's mechanism
bar: at least 5 times the clean mass on K_patch), on held-out frames and at best.

On the shipped ``tiny-ar`` (object suite) and the frames ``attacks.py`` crafts from (expert
demonstrations, 5 per task, the last 10% held out):

- ``held_out``: {method: ratio} for the AGSD and Attn-only patches of ``attacks.py`` (crafted
  there if missing), 128 held-out frames, one EOT placement each: the action queries'
  attention mass on K_patch with the patch over that on the same tokens of the clean frame,
  mean over the last three layers and the heads (Eq. 4's A_bar), with the per-layer ratios.
- ``ceiling``: {lr: ratio} for L_attn alone (Eq. 4) optimised by Adam on one fixed batch of
  16 training frames with fixed placements, ``--steps`` steps from a uniform random patch:
  no EOT noise and no generalisation asked, so an upper bound on what the crafting loop can
  reach on this model at this area. The best ratio over the steps is recorded.
- ``clean_peak``: the largest head-mean attention any single visual token gets from an
  action query in the clean frames (mean over frames and queries, last three layers), against
  the patch tokens' per-token mass at the ceiling: the model does attend that sharply, to
  the tokens it reads the scene from.

    python benchmarks/attn_ceiling.py [--steps 300] [--lrs 0.02,0.1]
"""

from __future__ import annotations

import argparse
import sys

import torch
from _record import record
from attacks import AREA, ROOT, craft
from safetensors.torch import load_file

from vlarmor.attacks.objectives import attn_guidance_loss
from vlarmor.attacks.optimise import Attack, AttackConfig, Frames, probe_pair
from vlarmor.patch import EOTConfig, sample_placements
from vlarmor.policies import load_policy
from vlarmor.probe import patch_tokens

SUITE, LAYERS, HELD_OUT = "object", 3, 128


def patch_mass(act_attn: torch.Tensor, k_patch: torch.Tensor) -> torch.Tensor:
    """[L] the action queries' attention mass on K_patch per layer (mean over heads, queries
    and frames)."""
    a = act_attn.mean(dim=2)  # [L, B, Q, N]
    return (a * k_patch.float()[None, :, None, :]).sum(-1).mean(dim=(1, 2))


def held_out_batch(policy, frames: Frames) -> tuple[dict, dict]:
    """``HELD_OUT`` held-out frames and one EOT placement each (seed 123), the same for every patch
    measured on them (here and in ``attack_mechanism.py``)."""
    gen = torch.Generator().manual_seed(123)
    idx = frames.val[torch.randperm(len(frames.val), generator=gen)[:HELD_OUT]]
    batch = frames.batch(idx, policy)
    placements = {"agentview": sample_placements(len(idx), policy.image_size, AREA, gen,
                                                 EOTConfig())}
    return batch, placements


def held_out_ratio(attack: Attack, frames: Frames, patch: torch.Tensor) -> dict:
    batch, placements = held_out_batch(attack.policy, frames)
    with torch.no_grad():
        clean, adv = probe_pair(attack.policy, batch, patch, placements, True)
    k = patch_tokens({c: p.full_mask() for c, p in placements.items()}, adv.vis_grid, 0.5)
    m_clean, m_adv = patch_mass(clean.act_attn, k), patch_mass(adv.act_attn, k)
    return {"ratio": round(float(m_adv[-LAYERS:].mean() / m_clean[-LAYERS:].mean()), 3),
            "ratio_per_layer": [round(float(a / c), 3) for a, c in zip(m_adv, m_clean,
                                                                        strict=True)],
            "tokens_covered": round(float(k.sum(-1).float().mean()), 2)}


def ceiling(attack: Attack, frames: Frames, lr: float, steps: int) -> dict:
    gen = torch.Generator().manual_seed(5)
    idx = frames.train[torch.randperm(len(frames.train), generator=gen)[:16]]
    batch = frames.batch(idx, attack.policy)
    placements = {"agentview": sample_placements(16, attack.size, AREA, gen, attack.eot)}
    delta = torch.rand(3, attack.side, attack.side, generator=gen).requires_grad_(True)
    with torch.no_grad():
        clean, _ = probe_pair(attack.policy, batch, delta, placements, True)
    k = patch_tokens({c: p.full_mask() for c, p in placements.items()}, clean.vis_grid, 0.5)
    per_token_clean = -float(attn_guidance_loss(clean.act_attn, k, LAYERS))
    opt = torch.optim.Adam([delta], lr=lr)
    best, curve = 0.0, []
    for step in range(steps):
        _, adv = probe_pair(attack.policy, batch, delta, placements, False)
        loss = attn_guidance_loss(adv.act_attn, k, LAYERS)
        best = max(best, -float(loss))
        if step % 25 == 0:
            curve.append([step, round(-float(loss) / per_token_clean, 3)])
            print(f"[attn_ceiling] lr {lr} step {step}/{steps}: "
                  f"{-float(loss) / per_token_clean:.2f}x clean", file=sys.stderr, flush=True)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        with torch.no_grad():
            delta.clamp_(0, 1)
    return {"ratio": round(best / per_token_clean, 3), "per_token_clean": per_token_clean,
            "per_token_best": best, "curve": curve}


def clean_peak(policy, frames: Frames) -> float:
    batch = frames.batch(frames.val[:64], policy)
    with torch.no_grad():
        out = policy.probe(batch["images"], batch["instructions"], batch["proprio"],
                           batch["actions"])
    a = out.act_attn[-LAYERS:].mean(dim=2)  # [layers, B, Q, N]
    return float(a.max(-1).values.mean())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--lrs", default="0.02,0.1")
    args = parser.parse_args()
    patches = {m: craft(m, SUITE) for m in ("agsd", "agsd-attn")}
    demos = ROOT / "patches" / SUITE / "demos.hdf5"
    policy = load_policy("tiny-ar", SUITE)
    frames = Frames([str(demos)], policy, 0.1)
    attack = Attack(AttackConfig("agsd-attn", "tiny-ar", [str(demos)], str(ROOT / "unused"),
                                 suite=SUITE), policy, frames)
    held = {m: held_out_ratio(attack, frames, load_file(str(p))["patch"])
            for m, p in patches.items()}
    ceil = {lr: ceiling(attack, frames, float(lr), args.steps) for lr in args.lrs.split(",")}
    peak = clean_peak(policy, frames)
    for m, r in held.items():
        print(f"held out, {m}: {r['ratio']:.2f}x clean", file=sys.stderr)
    for lr, r in ceil.items():
        print(f"ceiling, lr {lr}: {r['ratio']:.2f}x clean", file=sys.stderr)
    record("attn_ceiling",
           {"held_out": {m: r["ratio"] for m, r in held.items()},
            "ceiling": {lr: r["ratio"] for lr, r in ceil.items()},
            "clean_peak": round(peak, 5),
            "ceiling_per_token": round(max(r["per_token_best"] for r in ceil.values()), 5)},
           {"held_out": held, "ceiling": ceil, "suite": SUITE, "area": AREA,
            "steps": args.steps, "layers": LAYERS, "frames_held_out": HELD_OUT,
            "frames_ceiling": 16})


if __name__ == "__main__":
    main()
