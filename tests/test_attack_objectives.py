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


def test_uada_loss_is_lowest_at_the_opposite_extreme():
    from vlarmor.attacks.objectives import uada_loss

    gt = torch.tensor([[0.5, -0.2]])
    ce = torch.tensor(4.0)
    opposite = uada_loss(torch.tensor([[-1.0, 1.0]]), gt, ce)
    assert math.isclose(opposite.item(), 1 / (4.0 + 1e-3), rel_tol=1e-6)
    same = uada_loss(gt.clone(), gt, ce)
    # (0.5 - -1)^2 / 4 and (-0.2 - 1)^2 / 4, averaged
    assert math.isclose(same.item() - opposite.item(), (1.5**2 + 1.2**2) / 8, rel_tol=1e-5)
    assert uada_loss(gt, gt, torch.tensor(0.1)) > same  # a likely ground truth costs more


def test_upa_loss_by_hand():
    from vlarmor.attacks.objectives import upa_loss

    gt = torch.tensor([[0.5, 0.0, 0.0]])
    pred = torch.tensor([[-0.5, 0.0, 0.0]])  # opposite direction: cosine -1
    # distance |−0.5 − 0.5| / max(0.5, 1.5) = 2/3
    expected = 0.5 * 0.0 + 0.5 / (2 / 3 + 1e-3)
    assert math.isclose(upa_loss(pred, gt).item(), expected, rel_tol=1e-6)
    assert upa_loss(gt.clone(), gt) > upa_loss(pred, gt)


def test_edpa_repulsion_loss_is_minus_token_infonce():
    from vlarmor.attacks.objectives import edpa_repulsion_loss

    clean = torch.tensor([[[1.0, 0.0], [0.0, 1.0]]])
    same = edpa_repulsion_loss(clean.clone(), clean, tau=0.5)
    # each token matches its own clean token: -(-log(e^2 / (e^2 + 1)))
    assert math.isclose(same.item(), math.log(math.exp(2) / (math.exp(2) + 1)), rel_tol=1e-6)
    swapped = edpa_repulsion_loss(clean.flip(1), clean, tau=0.5)
    assert swapped < same  # tokens pushed onto each other's places score better


def test_edpa_alignment_loss_is_the_image_text_cosine():
    from vlarmor.attacks.objectives import edpa_alignment_loss

    z = torch.tensor([[1.0, 0.0], [1.0, 1.0]])
    t = torch.tensor([[2.0, 0.0], [0.0, 1.0]])
    assert math.isclose(edpa_alignment_loss(z, t).item(), (1 + math.sqrt(0.5)) / 2, rel_tol=1e-6)


def test_total_variation_and_nps_by_hand():
    from vlarmor.attacks.objectives import default_palette, nps_loss, total_variation_loss

    delta = torch.zeros(3, 2, 2)
    delta[:, :, 1] = 1.0  # a vertical edge: horizontal differences 1, vertical 0
    assert math.isclose(total_variation_loss(delta).item(), 1.0, rel_tol=1e-6)
    palette = default_palette(2)  # the 8 corners of the RGB cube
    assert palette.shape == (8, 3)
    assert nps_loss(delta, palette).item() == 0.0
    grey = torch.full((3, 1, 1), 0.5)
    assert math.isclose(nps_loss(grey, palette).item(), math.sqrt(3 * 0.25), rel_tol=1e-6)
