"""The attack objectives against hand-computed values."""

import math

import torch

from vlarmor.attacks import attn_guidance_loss, feature_dispersion_loss, misalignment_loss


def test_attn_guidance_loss_by_hand():
    # 4 layers, 1 sample, 1 head, 2 queries, 3 visual tokens; only the last 3 layers count
    a = torch.zeros(4, 1, 1, 2, 3)
    a[0] = 1.0  # ignored (not among the last three)
    a[1:, 0, 0, 0] = torch.tensor([0.5, 0.2, 0.3])
    a[1:, 0, 0, 1] = torch.tensor([0.1, 0.1, 0.8])
    k = torch.tensor([[False, True, True]])
    # (1 / (|Q| |K|)) * sum = (0.2 + 0.3 + 0.1 + 0.8) / (2 * 2) = 0.35
    assert math.isclose(attn_guidance_loss(a, k).item(), -0.35, rel_tol=1e-6)
    assert attn_guidance_loss(a, torch.zeros(1, 3, dtype=torch.bool)).item() == 0.0


def test_feature_dispersion_loss_by_hand():
    z_clean = torch.tensor([[1.0, 0.0], [0.0, 1.0]])
    z_adv = torch.tensor([[1.0, 0.0], [1.0, 0.0]])
    tau = 0.5
    # sample 0: sims (1, 0); sample 1: sims (1, 0), its positive is the second
    l0 = -math.log(math.exp(2) / (math.exp(2) + 1))
    l1 = -math.log(1 / (math.exp(2) + 1))
    got = feature_dispersion_loss(z_adv, z_clean, tau).item()
    assert math.isclose(got, (l0 + l1) / 2, rel_tol=1e-6)


def test_misalignment_loss_by_hand():
    text = torch.tensor([[1.0, 0.0], [0.0, 2.0]])
    clean = torch.tensor([[1.0, 0.0], [0.0, 1.0]])
    adv = torch.tensor([[0.0, 1.0], [1.0, 1.0]])
    # |0 - 1| and |cos45 - 1|
    expected = (1.0 + (1 - math.sqrt(0.5))) / 2
    assert math.isclose(misalignment_loss(adv, clean, text).item(), expected, rel_tol=1e-6)
