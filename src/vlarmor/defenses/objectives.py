"""Defense objectives: pure functions of teacher and student Probe outputs, one per equation.

SARF (Eq. 7) is 0.5 L_feat + 1.0 L_pcad + 0.3 L_geo; the teacher sees the clean frame, the
student the patched one. AF (the EDPA defense) pulls the student's features on the clean and
on the patched frame to the frozen encoder's clean features.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

SARF_WEIGHTS = {"feat": 0.5, "pcad": 1.0, "geo": 0.3}


def feature_anchor_loss(z_student: torch.Tensor, z_teacher: torch.Tensor) -> torch.Tensor:
    """Eq. 8, L_feat = 1 - (1/N) sum_i cos(z_S^(i), z_T^(i)) over the N patch tokens
    ([B, N, D] each), averaged over the batch."""
    return 1 - F.cosine_similarity(z_student, z_teacher, dim=-1).mean()


def js_divergence(p: torch.Tensor, q: torch.Tensor, eps: float = 1e-12) -> torch.Tensor:
    """Jensen-Shannon divergence between distributions along the last axis (natural log)."""
    m = 0.5 * (p + q)
    kl = lambda a: (a * ((a + eps).log() - (m + eps).log())).sum(-1)  # noqa: E731
    return 0.5 * kl(p) + 0.5 * kl(q)


def pcad_loss(scores_teacher: torch.Tensor, scores_student: torch.Tensor,
              tau_attn: float = 1.0, layers: int = 3) -> torch.Tensor:
    """Eq. 9, L_pcad = 1 / (H |Q_act|) sum_h sum_q D_JS(P_T^(h)(.|q) || P_S^(h)(.|q)), with
    P(k|q) = Softmax_k(A[q, k] / tau_attn) over the visual tokens.

    ``scores_*`` [L, B, heads, Q_act, N_vis]: the action queries' pre-softmax attention
    scores to the visual tokens (``act_attn_logits``); the divergence is averaged over the
    last ``layers`` layers, as L_attn (Eq. 4) reads them, and over the batch."""
    p_t = (scores_teacher[-layers:] / tau_attn).softmax(-1)
    p_s = (scores_student[-layers:] / tau_attn).softmax(-1)
    return js_divergence(p_t, p_s).mean()


def language_mask(txt_attn_teacher: torch.Tensor, txt_mask: torch.Tensor | None,
                  layers: int = 3) -> torch.Tensor:
    """m_i = max over instruction tokens q of the teacher's text-to-vision attention A_{q,i}
    (mean over the last ``layers`` layers and the heads): [L, B, heads, Q_txt, N] -> [B, N].
    Padding positions of the instruction are left out of the max."""
    a = txt_attn_teacher[-layers:].mean(dim=(0, 2))  # [B, Q_txt, N]
    if txt_mask is not None:
        a = a.masked_fill(~txt_mask.bool()[:, :, None], 0.0)
    return a.max(dim=1).values


def gram(z: torch.Tensor) -> torch.Tensor:
    """Eq. 11, G_ij = cos(z^(i), z^(j)): [B, N, D] -> [B, N, N]."""
    zn = F.normalize(z, dim=-1)
    return zn @ zn.transpose(1, 2)


def geometric_loss(z_student: torch.Tensor, z_teacher: torch.Tensor, m: torch.Tensor,
                   eps: float = 1e-8) -> torch.Tensor:
    """Eq. 10, L_geo = sum_ij M_ij (G_S - G_T)_ij^2 / (sum_ij M_ij + eps), M_ij = (m_i m_j)^2
    with ``m`` [B, N] from ``language_mask``; per sample, averaged over the batch."""
    mm = (m[:, :, None] * m[:, None, :]) ** 2
    err = (gram(z_student) - gram(z_teacher)) ** 2
    return ((mm * err).sum(dim=(1, 2)) / (mm.sum(dim=(1, 2)) + eps)).mean()


def af_loss(z_student_clean: torch.Tensor, z_student_patched: torch.Tensor,
            z_frozen_clean: torch.Tensor) -> torch.Tensor:
    """AF (EDPA's adversarial fine-tuning): the encoder's features on the clean and on the
    patched frame both pulled to the frozen encoder's clean features (MSE)."""
    return (F.mse_loss(z_student_clean, z_frozen_clean)
            + F.mse_loss(z_student_patched, z_frozen_clean))
