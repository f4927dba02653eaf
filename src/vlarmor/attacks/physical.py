"""Frames for a physical attack: the patch lies on the table and the renderer says where.

The scripted expert runs every task with a patch laid flat on the table at a pose drawn per
episode (``sample_patch_pose``); every frame keeps the scene rendered without the patch and,
per camera, the placement the renderer returns (mask, texture coordinates, shading with the
scene's light and shadows, occlusion by the gripper and objects). Eq. 1 over those
placements reproduces the rendered patch, so the optimiser sees the patch exactly as the
cameras would, differentiably. The expert's trajectory does not depend on the texture.
"""

from __future__ import annotations

import sys

import numpy as np
import torch

from vlarmor.envs.tabletop import TabletopVecEnv, sample_patch_pose, suite_tasks
from vlarmor.envs.tabletop.expert import ScriptedExpert
from vlarmor.envs.tabletop.tasks import INIT_STATES_PER_TASK
from vlarmor.errors import VlarmorError
from vlarmor.patch import TorchPlacement

OBS = {"agentview": "agentview_rgb", "wrist": "wrist_rgb"}


class PhysicalFrames:
    """Expert frames with per-camera physical placements; the last ``val_fraction`` of the
    episodes are held out. Same interface as ``optimise.Frames``, plus ``placements`` in each
    batch."""

    def __init__(self, suite: str, policy, episodes_per_task: int, side_cm: float, seed: int,
                 val_fraction: float, camera_jitter: float = 0.01, noise: float = 0.1) -> None:
        if not 1 <= episodes_per_task <= INIT_STATES_PER_TASK:
            raise VlarmorError(
                f"episodes per task must be 1..{INIT_STATES_PER_TASK}, got {episodes_per_task}")
        self.cameras = tuple(policy.cameras)
        todo = [(t.task_id, k) for k in range(episodes_per_task) for t in suite_tasks(suite)]
        if len(todo) < 2:
            raise VlarmorError("an attack needs at least 2 episodes (one held out)")
        env = TabletopVecEnv(suite, num_envs=min(50, len(todo)), image_size=policy.image_size,
                             camera_jitter=camera_jitter)
        expert = ScriptedExpert(env, noise=noise, seed=seed)
        grey = np.full((8, 8, 3), 0.5)
        episodes: dict[int, dict] = {}
        running: dict[int, dict] = {}
        order = list(range(len(todo)))

        def start(slots: list[int]) -> None:
            slots = slots[: len(order)]
            if not slots:
                return
            batch = [order.pop(0) for _ in slots]
            seeds = [seed * 1_000_003 + todo[i][0] * 1000 + todo[i][1] for i in batch]
            env.reset_envs(slots, [todo[i][0] for i in batch], [todo[i][1] for i in batch],
                           seeds)
            expert.reset(slots)
            poses = [sample_patch_pose(s, side_cm) for s in seeds]
            env.set_patch(grey, poses, slots)
            for e, i in zip(slots, batch, strict=True):
                running[e] = {"index": i, "instruction": env.instructions[e],
                              **{k: [] for k in ("images", "mask", "uv", "shade", "proprio",
                                                 "labels")}}

        start(list(range(env.num_envs)))
        while running:
            obs = env.observation
            clean = env.frames_without_patch()
            placements = env.placements
            actions, labels = expert.act_and_label()
            for e, ep in running.items():
                ep["images"].append(np.stack([clean[OBS[c]][e] for c in self.cameras]))
                ep["mask"].append(np.stack([placements[c].mask[e] for c in self.cameras]))
                ep["uv"].append(np.stack([placements[c].uv[e] for c in self.cameras]))
                ep["shade"].append(np.stack([placements[c].shade[e] for c in self.cameras]))
                ep["proprio"].append(obs["joint_states"][e])
                ep["labels"].append(labels[e])
            _, _, term, trunc, _ = env.step(actions)
            done = [e for e in running if term[e] or trunc[e]]
            for e in done:
                ep = running.pop(e)
                episodes[ep["index"]] = ep
            if done:
                print(f"\r[attack] physical frames: {len(episodes)}/{len(todo)} episodes",
                      end="", file=sys.stderr, flush=True)
            start(done)
        print(file=sys.stderr)
        eps = [episodes[i] for i in range(len(todo))]
        chunk = policy.chunk
        starts = np.cumsum([0] + [len(ep["labels"]) for ep in eps])
        self.images = torch.from_numpy(np.concatenate([np.stack(ep["images"]) for ep in eps]))
        self.mask = torch.from_numpy(np.concatenate([np.stack(ep["mask"]) for ep in eps]))
        self.uv = torch.from_numpy(np.concatenate([np.stack(ep["uv"]) for ep in eps])
                                   .astype(np.float16))
        self.shade = torch.from_numpy(np.concatenate([np.stack(ep["shade"]) for ep in eps])
                                      .astype(np.float16))
        self.proprio = torch.from_numpy(np.concatenate([np.stack(ep["proprio"]) for ep in eps]))
        self.actions = torch.from_numpy(
            np.concatenate([np.stack(ep["labels"]) for ep in eps]).astype(np.float32))
        self.instructions = [ep["instruction"] for ep in eps for _ in ep["labels"]]
        self.chunks = torch.from_numpy(np.concatenate([
            s + np.minimum(np.arange(n)[:, None] + np.arange(chunk), n - 1)
            for s, n in zip(starts[:-1], np.diff(starts), strict=True)]))
        episode_of = torch.from_numpy(np.repeat(np.arange(len(eps)), np.diff(starts)))
        held_out = max(1, round(val_fraction * len(eps)))
        self.train = torch.nonzero(episode_of < len(eps) - held_out).squeeze(1)
        self.val = torch.nonzero(episode_of >= len(eps) - held_out).squeeze(1)

    def image_fraction(self) -> dict[str, float]:
        """Mean fraction of each camera's image the patch covers, over the frames."""
        return {c: float(self.mask[:, i].float().mean()) for i, c in enumerate(self.cameras)}

    def batch(self, idx: torch.Tensor, policy) -> dict:
        images = self.images[idx].permute(0, 1, 4, 2, 3).float() / 255
        return {
            "images": {c: images[:, i] for i, c in enumerate(self.cameras)},
            "placements": {c: TorchPlacement(self.mask[idx, i].float(),
                                             self.uv[idx, i].float(),
                                             self.shade[idx, i].float())
                           for i, c in enumerate(self.cameras)},
            "instructions": [self.instructions[i] for i in idx.tolist()],
            "proprio": self.proprio[idx],
            "actions": self.actions[self.chunks[idx]],
        }
