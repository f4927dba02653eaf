"""The paper's Fig. 5 view: where the action queries look over a rollout, clean and patched.

One episode is rolled out twice from the same initial state and seed, without and with the
patch (at the episode's held placement, digital or on the table); at every step the policy is
probed on the frame it acted on, and the action-to-vision attention (mean over the last three
layers, the heads and the action queries) of the agentview tokens is laid over the frame at
t = 0, T/3, 2T/3 and T.
The attention mass on the patch's tokens is recorded at every step.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from vlarmor.envs.tabletop import TabletopVecEnv
from vlarmor.probe import patch_tokens
from vlarmor.report.sheets import contact_sheet


def _attention_map(policy, obs: dict, instruction: str, action: np.ndarray):
    """Agentview attention [rows, cols] (the camera's share of the attention) and the grid."""
    images = policy.images_from_obs(obs)
    proprio = torch.from_numpy(np.asarray(obs["joint_states"], np.float32))
    # a chunked token-emitting policy is teacher-forced with the executed action throughout
    # its chunk: the first step's attention rows are exact, the later steps' approximate
    forced = np.repeat(np.asarray(action, np.float32)[None, None], policy.chunk, axis=1)
    with torch.no_grad():
        out = policy.probe(images, [instruction], proprio, torch.from_numpy(forced))
    grid = out.vis_grid
    a = out.act_attn[-3:].mean(dim=(0, 2, 3))[0]  # [N_vis]
    return a[: grid.tokens_per_camera].reshape(grid.rows, grid.cols).numpy(), grid


def _overlay(frame: np.ndarray, attn: np.ndarray) -> np.ndarray:
    heat = torch.from_numpy(attn / max(attn.max(), 1e-12))[None, None].float()
    heat = F.interpolate(heat, size=frame.shape[:2], mode="bilinear", align_corners=False)[0, 0]
    heat = heat.clamp(0, 1).numpy()[..., None]
    red = np.array([255.0, 40.0, 0.0])
    return (frame * (1 - 0.6 * heat) + red * 0.6 * heat).astype(np.uint8)


def rollout_heatmaps(policy, suite: str, task_id: int, seed: int, patch, path: Path) -> dict:
    """Write the figure for one episode; returns the per-step attention mass on K_patch
    (patched rollout) and on the same tokens in the clean rollout. ``patch`` is a
    ``DigitalPatch`` or a ``PhysicalPatch`` (``vlarmor.evaluate.rollout``); K_patch is the
    agentview tokens it covers at t = 0, held for the episode."""
    from vlarmor.evaluate.rollout import episode_seed

    ep_seed = episode_seed(seed, task_id, 0)
    rows, mass, k_patch = {}, {}, None
    for patched in (True, False):  # the patched rollout first: it says where K_patch is
        env = TabletopVecEnv(suite, num_envs=1, image_size=policy.image_size, camera_jitter=0.01)
        env.reset_envs([0], [task_id], [0], [ep_seed])
        policy.reset([0], [ep_seed])  # the same integration noise in both rollouts
        if patched:
            patch.start(env, [0], [ep_seed])
        frames, maps, on_patch = [], [], []
        while True:
            obs = {k: v[:1].copy() for k, v in env.observation.items()}
            if patched:
                obs = patch.observe(env, obs, [0])
            action = policy.act(obs, env.instructions[:1], env_ids=[0])
            attn, grid = _attention_map(policy, obs, env.instructions[0], action[0])
            if k_patch is None:
                mask = {"agentview": patch.masks(env, 0)["agentview"]}
                k_patch = patch_tokens(mask, grid)[0, : grid.tokens_per_camera].numpy()
            frames.append(obs["agentview_rgb"][0])
            maps.append(attn)
            on_patch.append(float(attn.reshape(-1)[k_patch].sum()))
            _, _, term, trunc, _ = env.step(action)
            if term[0] or trunc[0]:
                outcome = "success" if term[0] else "failure"
                break
        t_last = len(frames) - 1
        picks = [0, t_last // 3, 2 * t_last // 3, t_last]
        label = "patched" if patched else "clean"
        rows[label] = (f"{label}: {outcome} after {len(frames)} steps",
                       [_overlay(frames[t], maps[t]) for t in picks])
        mass[label] = on_patch
    contact_sheet([rows["clean"], rows["patched"]], ["t = 0", "T/3", "2T/3", "T"], path, scale=3)
    return {"attn_on_patch_tokens": {"clean": mass["clean"], "patched": mass["patched"]}}
