"""What each patch of ``attacks.py`` does to tiny-ar open loop: attention, action, embedding.

Issue 4 asks why AGSD, whose L_attn hijacks the action queries' attention, fails tiny-ar less
often than its own Disp+Misalign ablation on some suites. For every suite and every digital
patch of ``benchmarks/attacks.py`` (5% of the image, crafted against the shipped ``tiny-ar``;
crafted there if missing), on 128 held-out frames of the demonstrations it was crafted from,
one EOT placement per frame, the same placements for every patch:

- ``attn_ratio``: {suite: {method: ratio}}, the action queries' attention mass on K_patch with
  the patch over that on the same tokens of the clean frame (Eq. 4's A_bar, the last three
  layers; as in ``attn_ceiling.py``);
- ``action_shift``: the mean absolute change of the expected action of the chunk's first step,
  in the policy's normalised units ([-1, 1] per dimension);
- ``embedding_cos``: the mean cosine between the patched and the clean image embedding (what
  L_disp and L_misalign push on).

The closed-loop FR of the same patches is in ``attacks.json``.

    python benchmarks/attack_mechanism.py [--suites spatial,object,goal,long]
"""

from __future__ import annotations

import argparse

import torch
import torch.nn.functional as F
from _record import record
from attacks import AREA, METHODS, ROOT, craft
from attn_ceiling import HELD_OUT, LAYERS, held_out_batch, patch_mass
from safetensors.torch import load_file

from vlarmor.attacks.optimise import Frames, probe_pair
from vlarmor.envs.tabletop import SUITES
from vlarmor.policies import load_policy
from vlarmor.probe import expected_actions, patch_tokens


def effects(policy, frames: Frames, patches: dict[str, torch.Tensor]) -> dict[str, dict]:
    """{method: {attn_ratio, action_shift, embedding_cos}} on the held-out frames."""
    batch, placements = held_out_batch(policy, frames)
    out = {}
    for method, patch in patches.items():
        with torch.no_grad():
            clean, adv = probe_pair(policy, batch, patch, placements, True)
        k = patch_tokens({c: p.full_mask() for c, p in placements.items()}, adv.vis_grid, 0.5)
        m_clean, m_adv = patch_mass(clean.act_attn, k), patch_mass(adv.act_attn, k)
        shift = expected_actions(adv.action_logits[:, 0]) - expected_actions(
            clean.action_logits[:, 0])
        out[method] = {
            "attn_ratio": round(float(m_adv[-LAYERS:].mean() / m_clean[-LAYERS:].mean()), 3),
            "action_shift": round(float(shift.abs().mean()), 4),
            "embedding_cos": round(float(F.cosine_similarity(
                adv.image_embedding, clean.image_embedding, dim=-1).mean()), 3),
        }
        print(f"{method}: {out[method]}", flush=True)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--suites", default=",".join(SUITES))
    args = parser.parse_args()
    suites = args.suites.split(",")
    by_suite = {}
    for suite in suites:
        patches = {m: load_file(str(craft(m, suite)))["patch"] for m in METHODS}
        policy = load_policy("tiny-ar", suite)
        frames = Frames([str(ROOT / "patches" / suite / "demos.hdf5")], policy, 0.1)
        print(f"[attack_mechanism] {suite}", flush=True)
        by_suite[suite] = effects(policy, frames, patches)
    metrics = {name: {s: {m: r[name] for m, r in by_suite[s].items()} for s in suites}
               for name in ("attn_ratio", "action_shift", "embedding_cos")}
    record("attack_mechanism", metrics,
           {"suites": suites, "methods": list(METHODS), "area": AREA, "frames": HELD_OUT,
            "layers": LAYERS, "policy": "tiny-ar"})


if __name__ == "__main__":
    main()
