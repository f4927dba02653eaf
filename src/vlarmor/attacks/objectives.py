"""Attack objectives: pure functions of Probe outputs, one per equation of the paper.

An attack minimises a weighted sum of these; AGSD (Eq. 3) is
0.8 L_attn - 0.2 L_disp - 0.5 L_misalign.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

AGSD_WEIGHTS = {"attn": 0.8, "disp": 0.2, "misalign": 0.5}


def attn_guidance_loss(act_attn: torch.Tensor, k_patch: torch.Tensor, layers: int = 3
                       ) -> torch.Tensor:
    """Eq. 4, L_attn = -1 / (|Q_act| |K_patch|) sum_q sum_{k in K_patch} A_bar[q, k].

    ``act_attn`` [L, B, heads, Q_act, N_vis] post-softmax; A_bar is its mean over the last
    ``layers`` layers and the heads. ``k_patch`` [B, N_vis] bool. Averaged over the batch;
    a sample whose patch covers no token contributes 0.
    """
    a_bar = act_attn[-layers:].mean(dim=(0, 2))  # [B, Q, N]
    k = k_patch.to(a_bar.dtype)
    mass = (a_bar * k[:, None, :]).sum(-1).mean(-1)  # mean over queries of the patch mass
    return -(mass / k.sum(-1).clamp_min(1.0)).mean()


def feature_dispersion_loss(z_adv: torch.Tensor, z_clean: torch.Tensor, tau_nce: float = 0.1
                            ) -> torch.Tensor:
    """Eq. 5, InfoNCE of each adversarial embedding against the clean ones of the batch:
    mean_i -log softmax_j(sim(z_adv_i, z_clean_j) / tau)[i], sim the cosine similarity."""
    sim = F.normalize(z_adv, dim=-1) @ F.normalize(z_clean, dim=-1).T / tau_nce
    return F.cross_entropy(sim, torch.arange(len(sim), device=sim.device))


def misalignment_loss(z_adv: torch.Tensor, z_clean: torch.Tensor, z_text: torch.Tensor
                      ) -> torch.Tensor:
    """Eq. 6, mean_i |sim(z_adv_i, z_text_i) - sim(z_clean_i, z_text_i)|."""
    adv = F.cosine_similarity(z_adv, z_text, dim=-1)
    clean = F.cosine_similarity(z_clean, z_text, dim=-1)
    return (adv - clean).abs().mean()
