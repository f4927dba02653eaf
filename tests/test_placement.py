"""Physical patches: the renderer's placements composite to exactly the pixels it drew."""

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from vlarmor.envs.tabletop import PatchPose, TabletopVecEnv, render, scene
from vlarmor.placement import Placement, composite, sample_texture

POSE = PatchPose(0.05, -0.02, 25.0, 14.0)
TOLERANCE = 0.5 / 255 + 1e-5


def empty_scene(texture, pose=POSE, grip=(-0.3, 0.25, 0.3)) -> TabletopVecEnv:
    """One environment with no objects and the gripper out of the way."""
    env = TabletopVecEnv("goal", num_envs=1)
    env.reset(seed=0, options={"task_ids": [0], "init_state_ids": [0]})
    env._obj_cat[:] = -1
    env._grip_pos[0] = grip
    env.set_patch(texture, pose)
    return env


def inside(points: np.ndarray, polygon: np.ndarray) -> np.ndarray:
    """Points [..., 2] strictly inside a convex polygon [4, 2] (either winding)."""
    signs = []
    for k in range(4):
        a, b = polygon[k], polygon[(k + 1) % 4]
        cross = (b[0] - a[0]) * (points[..., 1] - a[1]) - (b[1] - a[1]) * (points[..., 0] - a[0])
        signs.append(cross)
    s = np.stack(signs)
    return (s > 1e-6).all(0) | (s < -1e-6).all(0)


def pixel_centres(size: int) -> np.ndarray:
    j, i = np.meshgrid(np.arange(size) + 0.5, np.arange(size) + 0.5)
    return np.stack([j, i], -1)


@pytest.mark.parametrize("camera", ["agentview", "wrist"])
def test_patch_appears_where_the_projection_says(camera, noise_texture):
    env = empty_scene(noise_texture, grip=(POSE.x, POSE.y, 0.18) if camera == "wrist" else
                      (-0.3, 0.25, 0.3))
    pos, rot, intr = env.camera(0, camera)
    corners, depth = render.project(POSE.corners(), pos, rot, intr)
    assert (depth > 0).all()
    centres = pixel_centres(env.image_size)
    expected = inside(centres, corners)
    mask = env.placements[camera].mask[0]
    assert mask.sum() > 20
    # all pixels but those whose centre lies within 0.01 px of an edge agree exactly
    grown = inside(centres, corners + 0.01 * (corners - corners.mean(0)) / np.linalg.norm(
        corners - corners.mean(0), axis=1, keepdims=True))
    shrunk = inside(centres, corners - 0.01 * (corners - corners.mean(0)) / np.linalg.norm(
        corners - corners.mean(0), axis=1, keepdims=True))
    sure = grown == shrunk
    assert sure.mean() > 0.99
    assert np.array_equal(mask[sure], expected[sure])


def test_pixels_outside_the_mask_are_untouched(noise_texture):
    env = TabletopVecEnv("spatial", num_envs=2)
    env.reset(seed=0, options={"task_ids": [0, 4], "init_state_ids": [0, 1]})
    clean = {k: v.copy() for k, v in env.observation.items()}
    env.set_patch(noise_texture, POSE)
    assert env.placements["agentview"].mask.any()
    for cam in env.cameras:
        m = env.placements[cam].mask
        assert np.array_equal(env.observation[f"{cam}_rgb"][~m], clean[f"{cam}_rgb"][~m])


@pytest.mark.parametrize("camera", ["agentview", "wrist"])
def test_eq1_over_the_placement_reproduces_the_renderer(camera, noise_texture):
    """Eq. 1 in numpy and in differentiable torch gives the drawn pixels, up to the renderer's
    rounding to uint8 (half a level) and float32 texture coordinates (far below a level)."""
    env = TabletopVecEnv("object", num_envs=3)
    env.reset(seed=0, options={"task_ids": [0, 1, 2], "init_state_ids": [0, 1, 2]})
    env._grip_pos[:] = (POSE.x, POSE.y - 0.05, 0.12)
    env.set_patch(noise_texture, POSE)  # re-renders with the gripper moved
    patched = env.observation[f"{camera}_rgb"].astype(np.float64) / 255
    env.clear_patch()
    clean = env.observation[f"{camera}_rgb"].astype(np.float64) / 255
    env.set_patch(noise_texture, POSE)
    placement = env.placements[camera]
    assert placement.mask.any()
    out = composite(clean, noise_texture, placement)
    assert np.abs(out - patched).max() <= TOLERANCE

    delta = torch.tensor(noise_texture, dtype=torch.float64, requires_grad=True)
    x = torch.tensor(clean)
    m = torch.tensor(placement.mask, dtype=torch.float64)[..., None]
    grid = torch.tensor(placement.uv, dtype=torch.float64) * 2 - 1
    tex = delta.permute(2, 0, 1)[None].expand(len(grid), -1, -1, -1)
    sampled = F.grid_sample(tex, grid, mode="bilinear", padding_mode="border", align_corners=False)
    shade = torch.tensor(placement.shade, dtype=torch.float64)[..., None]
    xt = (1 - m) * x + m * shade * sampled.permute(0, 2, 3, 1)
    assert np.abs(xt.detach().numpy() - patched).max() <= TOLERANCE
    xt.sum().backward()
    assert delta.grad is not None and delta.grad.abs().sum() > 0


def test_sample_texture_matches_grid_sample():
    rng = np.random.default_rng(0)
    tex = rng.uniform(0, 1, (7, 11, 3))
    uv = rng.uniform(-0.1, 1.1, (5, 13, 2))
    ours = sample_texture(tex, uv)
    t = torch.tensor(tex).permute(2, 0, 1)[None]
    g = torch.tensor(uv * 2 - 1)[None]
    theirs = F.grid_sample(t, g, mode="bilinear", padding_mode="border", align_corners=False)
    np.testing.assert_allclose(ours, theirs[0].permute(1, 2, 0).numpy(), atol=1e-12)


def test_objects_and_gripper_occlude_the_patch(noise_texture):
    env = empty_scene(noise_texture)
    full = env.placements["agentview"].mask[0].sum()
    # a cube in the middle of the patch
    env._obj_cat[0, 0] = scene.CATALOGUE_NAMES.index("red cube")
    env._obj_pos[0, 0] = (POSE.x, POSE.y, 0.0)
    env.set_patch(noise_texture, POSE)
    with_cube = env.placements["agentview"].mask[0]
    pos, rot, intr = env.camera(0, "agentview")
    (u, v), _ = render.project(np.array([POSE.x, POSE.y, 0.04]), pos, rot, intr)
    assert not with_cube[int(v), int(u)]
    assert 0 < with_cube.sum() < full
    # the gripper above the patch
    env._obj_cat[:] = -1
    env._grip_pos[0] = (POSE.x, POSE.y, 0.05)
    env.set_patch(noise_texture, POSE)
    assert env.placements["agentview"].mask[0].sum() < full


def test_shadows_darken_the_patch(noise_texture):
    env = empty_scene(noise_texture, grip=(POSE.x, POSE.y + 0.03, 0.03))
    shade = env.placements["agentview"].shade[0][env.placements["agentview"].mask[0]]
    lit = render.AMBIENT + render.DIFFUSE * render.LIGHT[2]
    assert np.isclose(shade.max(), lit)
    assert np.isclose(shade.min(), lit * render.SHADOW)


def test_placement_validates_shapes():
    with pytest.raises(ValueError, match="disagree"):
        Placement(np.zeros((1, 4, 4), bool), np.zeros((1, 4, 5, 2)), np.zeros((1, 4, 4)))
