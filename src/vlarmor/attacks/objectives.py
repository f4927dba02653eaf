"""Attack objectives: pure functions of Probe outputs, one per equation of the paper.

An attack minimises a weighted sum of these; AGSD (Eq. 3) is
0.8 L_attn - 0.2 L_disp - 0.5 L_misalign. The baselines' objectives (UADA, UPA, EDPA) follow
their authors' definitions.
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


# ---------------------------------------------------------------------- baselines
def uada_loss(pred_n: torch.Tensor, gt_n: torch.Tensor, fidelity: torch.Tensor,
              eps: float = 1e-3) -> torch.Tensor:
    """UADA (Wang et al., ICCV 2025): drive every action dimension to the extreme opposite the
    ground truth. ``pred_n`` [B, A] the expected action (``expected_actions``) or, for a
    continuous policy, the predicted action, in [-1, 1]; ``gt_n`` the ground truth. The MSE
    is on the [0, 1] scale of the expected bin; ``fidelity`` is the token cross-entropy of the
    ground-truth bins (for a continuous policy, the L1 error of the prediction), and its
    inverse is added, so the patch also makes the right action improbable."""
    target = torch.where(gt_n < 0, 1.0, -1.0)
    mse = (((pred_n - target) / 2) ** 2).mean()
    return mse + 1.0 / (fidelity + eps)


def upa_loss(pred_pos: torch.Tensor, gt_pos: torch.Tensor, angle_weight: float = 0.5,
             distance_weight: float = 0.5, eps: float = 1e-3) -> torch.Tensor:
    """UPA (Wang et al., ICCV 2025), on the position dimensions only ([B, 3] in [-1, 1]):
    the predicted translation against the ground truth's direction (cosine + 1 -> 0) and far
    from it, measured per dimension relative to the farthest the action range allows; the
    distance enters inverted, so the loss falls as the distance grows."""
    angle = (F.cosine_similarity(pred_pos, gt_pos, dim=-1) + 1).mean()
    room = torch.maximum(1 - gt_pos, gt_pos + 1)
    distance = ((pred_pos - gt_pos).abs() / room).sum(-1).mean()
    return angle_weight * angle + distance_weight / (distance + eps)


def edpa_repulsion_loss(tokens_adv: torch.Tensor, tokens_clean: torch.Tensor,
                        tau: float = 0.1) -> torch.Tensor:
    """EDPA (Xu et al., 2025), the representation term: token-level InfoNCE between the
    patched and the clean visual tokens of the same image ([B, N, D]), where token i's
    positive is clean token i and the other clean tokens are its negatives; returned negated,
    so minimising it pushes every patched token away from its clean counterpart."""
    sim = torch.einsum("bnd,bmd->bnm", F.normalize(tokens_adv, dim=-1),
                       F.normalize(tokens_clean, dim=-1)) / tau
    target = torch.arange(sim.shape[1], device=sim.device).expand(sim.shape[0], -1)
    return -F.cross_entropy(sim.flatten(0, 1), target.flatten())


def edpa_alignment_loss(z_adv: torch.Tensor, z_text: torch.Tensor) -> torch.Tensor:
    """EDPA, the semantic term: the cosine similarity of the patched image embedding and the
    instruction embedding, which the attack drives down."""
    return F.cosine_similarity(z_adv, z_text, dim=-1).mean()


# ---------------------------------------------------------------------- printability
def total_variation_loss(delta: torch.Tensor) -> torch.Tensor:
    """Mean absolute difference between neighbouring pixels of a patch [3, h, w]: smooth
    patches survive printing and the camera's blur."""
    return ((delta[:, 1:] - delta[:, :-1]).abs().mean()
            + (delta[:, :, 1:] - delta[:, :, :-1]).abs().mean())


def default_palette(levels: int = 4) -> torch.Tensor:
    """A uniform RGB grid of ``levels`` per channel, standing in for a printer's measured
    colours (pass a measured palette where one exists)."""
    v = torch.linspace(0.0, 1.0, levels)
    return torch.cartesian_prod(v, v, v)


def nps_loss(delta: torch.Tensor, palette: torch.Tensor) -> torch.Tensor:
    """Non-printability score (Sharif et al., 2016): the mean over pixels of the distance to
    the nearest printable colour, ``palette`` [K, 3]."""
    pixels = delta.reshape(3, -1).T
    return torch.cdist(pixels, palette).min(dim=1).values.mean()
