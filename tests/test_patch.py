"""The patch: Eq. 1 over placements, batched EOT, and the link to physical placements."""

import math

import numpy as np
import pytest
import torch

from vlarmor.envs.tabletop import PatchPose, TabletopVecEnv
from vlarmor.errors import VlarmorError
from vlarmor.patch import (
    EOTConfig,
    TorchPlacement,
    apply_patch,
    sample_placements,
    side_for_area,
    validate_patch,
)
from vlarmor.placement import composite

RIGID = EOTConfig(rotation_deg=0.0, scale=(1.0, 1.0), translate=0.0, perspective=0.0,
                  illumination=0.0)


def draw(n=16, seed=0, eot=None, area=0.05, size=64):
    return sample_placements(n, size, area, torch.Generator().manual_seed(seed), eot)


def test_eot_draws_are_reproducible_from_a_seed():
    a, b, c = draw(seed=3), draw(seed=3), draw(seed=4)
    assert torch.equal(a.mask, b.mask) and torch.equal(a.uv, b.uv)
    assert torch.equal(a.shade, b.shade)
    assert not torch.equal(a.mask, c.mask)


def test_patch_area_and_inside_the_image():
    p = draw(n=64, eot=RIGID, area=0.05)
    area = p.full_mask().mean(dim=(1, 2))
    side = side_for_area(0.05, 64)
    assert torch.allclose(area, torch.full_like(area, round(side) ** 2 / 64**2), atol=0.012)
    p = draw(n=64, area=0.10)  # rotated, scaled, tilted: still whole and inside
    assert (p.full_mask().mean(dim=(1, 2)) > 0.10 * 0.9**2 * 0.7).all()


def test_eq1_leaves_pixels_outside_the_mask_untouched_and_grads_reach_only_the_patch():
    images = torch.rand(8, 3, 64, 64, requires_grad=True)
    delta = torch.rand(3, 16, 16, requires_grad=True)
    p = draw(n=8)
    out = apply_patch(images, delta, p)
    outside = p.full_mask()[:, None].expand_as(out) == 0
    assert torch.equal(out[outside], images[outside])
    images.grad = None
    out.sum().backward()
    assert delta.grad is not None and delta.grad.abs().sum() > 0
    # pixels of the image under the patch get no gradient, the rest pass straight through
    assert torch.all(images.grad[~outside] == 0) and torch.all(images.grad[outside] == 1)


def test_a_placement_that_covers_nothing_leaves_the_images_as_they_are():
    # a physical patch out of a camera's view, in some samples of a batch or in all of them
    images = torch.rand(3, 3, 64, 64)
    delta = torch.rand(3, 12, 12, requires_grad=True)
    p = draw(n=3)
    p.mask[1] = 0
    out = apply_patch(images, delta, p)
    assert torch.equal(out[1], images[1]) and not torch.equal(out[0], images[0])
    p.mask.zero_()
    out = apply_patch(images, delta, p)
    assert torch.equal(out, images)
    out.sum().backward()
    assert torch.equal(delta.grad, torch.zeros_like(delta))


def test_batched_eot_equals_a_per_sample_loop():
    images = torch.rand(5, 3, 64, 64)
    delta = torch.rand(3, 12, 12)
    p = draw(n=5)
    batched = apply_patch(images, delta, p)
    for k in range(5):
        one = TorchPlacement(p.mask[k : k + 1], p.uv[k : k + 1], p.shade[k : k + 1],
                             p.origin[k : k + 1], p.image_size)
        torch.testing.assert_close(apply_patch(images[k : k + 1], delta, one), batched[k : k + 1])


def whole_image(p: TorchPlacement) -> TorchPlacement:
    """The same placement spelt out over the whole image."""
    b, s = len(p.mask), p.image_size
    index = p.window_index()

    def spread(x: torch.Tensor) -> torch.Tensor:
        flat = x.reshape(b, index.shape[1], -1)
        full = torch.zeros(b, s * s, flat.shape[2])
        return full.scatter(1, index[..., None].expand_as(flat), flat).reshape(
            b, s, s, *x.shape[3:])

    return TorchPlacement(spread(p.mask), spread(p.uv), spread(p.shade))


@pytest.mark.parametrize("area", [0.01, 0.05, 0.5])
def test_windowed_eot_equals_compositing_over_the_whole_image(area):
    images = torch.rand(32, 3, 64, 64)
    delta = torch.rand(3, 10, 10, requires_grad=True)
    p = draw(n=32, area=area)
    windowed = apply_patch(images, delta, p)
    (g_window,) = torch.autograd.grad(windowed.square().sum(), delta)
    full = apply_patch(images, delta, whole_image(p))
    (g_full,) = torch.autograd.grad(full.square().sum(), delta)
    torch.testing.assert_close(windowed, full)
    torch.testing.assert_close(g_window, g_full)
    torch.testing.assert_close(p.full_mask(), whole_image(p).mask)


def test_the_window_holds_the_whole_patch():
    eot = EOTConfig(rotation_deg=45.0, scale=(1.1, 1.1), perspective=0.08)
    p = draw(n=256, eot=eot, area=0.05)
    size, win = p.image_size, p.mask.shape[1]
    assert win < size
    inner = ((p.origin > 0) & (p.origin < size - win)).all(1)  # windows clear of the border
    assert inner.sum() > 50
    m = p.mask[inner]
    edges = torch.cat([m[:, 0], m[:, -1], m[:, :, 0], m[:, :, -1]], 1)
    assert edges.sum() == 0 and (m.sum((1, 2)) > 0).all()


def test_rotation_turns_the_patch():
    eot = EOTConfig(rotation_deg=30.0, scale=(1.0, 1.0), translate=0.0, perspective=0.0,
                    illumination=0.0)
    p = draw(n=32, eot=eot, area=0.1)
    # a rotated square's bounding box is larger than the square itself
    rows = p.full_mask().amax(2).sum(1)
    side = side_for_area(0.1, 64)
    assert rows.max() > side * (math.cos(math.radians(20)) + math.sin(math.radians(20))) - 1


def test_torch_composite_of_a_physical_placement_matches_numpy(noise_texture):
    env = TabletopVecEnv("goal", num_envs=2)
    env.reset(seed=0)
    env.set_patch(noise_texture, PatchPose(0.0, 0.0, 10.0, 15.0))
    env.clear_patch()
    clean = env.observation["agentview_rgb"].astype(np.float64) / 255
    env.set_patch(noise_texture, PatchPose(0.0, 0.0, 10.0, 15.0))
    placement = env.placements["agentview"]
    ours = apply_patch(torch.tensor(clean, dtype=torch.float32).permute(0, 3, 1, 2),
                       torch.tensor(noise_texture, dtype=torch.float32).permute(2, 0, 1),
                       TorchPlacement.from_numpy(placement))
    theirs = composite(clean, noise_texture, placement)
    np.testing.assert_allclose(ours.permute(0, 2, 3, 1).numpy(), theirs, atol=1e-5)


@pytest.mark.parametrize(
    ("delta", "match"),
    [
        (torch.full((3, 4, 4), 1.2), r"\[0, 1\]"),
        (torch.full((3, 4, 4), float("nan")), "NaN"),
        (torch.zeros(4, 4, 3), r"\[3, h, w\]"),
    ],
)
def test_bad_patches_are_named(delta, match):
    with pytest.raises(VlarmorError, match=match):
        validate_patch(delta)


@pytest.mark.parametrize("area", [0.0, 0.51, -0.1])
def test_bad_areas_are_named(area):
    with pytest.raises(VlarmorError, match="area"):
        side_for_area(area, 64)
