"""Frames for a physical attack: the patch lies on the table and the renderer says where.

The scripted expert runs every task with a patch laid flat on the table at a pose drawn per
episode (``sample_patch_pose``); every frame keeps the scene rendered without the patch and,
per camera, the placement the renderer returns (mask, texture coordinates, shading with the
scene's light and shadows, occlusion by the gripper and objects). Eq. 1 over those
placements reproduces the rendered patch, so the optimiser sees the patch exactly as the
cameras would, differentiably. The expert's trajectory does not depend on the texture.
In LIBERO the patch is the scene's textured plane (``envs.libero_patch``) and the expert is
``LiberoExpert``.
"""

from __future__ import annotations

import sys

import numpy as np
import torch

from vlarmor.envs.tabletop import TabletopVecEnv, suite_tasks
from vlarmor.envs.tabletop.expert import ScriptedExpert
from vlarmor.envs.tabletop.tasks import INIT_STATES_PER_TASK
from vlarmor.errors import VlarmorError
from vlarmor.patch import TorchPlacement

OBS = {"agentview": "agentview_rgb", "wrist": "wrist_rgb"}
GREY = np.full((8, 8, 3), 0.5)  # the patch the frames are rendered with; it is composited


def _episode(instruction: str) -> dict:
    return {"instruction": instruction, "steps": [], "labels": [],
            **{k: [] for k in ("images", "mask", "uv", "shade", "proprio")}}


def _record(ep: dict, cameras: tuple[str, ...], clean: dict, placements: dict, proprio,
            e: int) -> None:
    ep["steps"].append(len(ep["labels"]))
    ep["images"].append(np.stack([clean[OBS[c]][e] for c in cameras]))
    ep["mask"].append(np.stack([placements[c].mask[e] for c in cameras]))
    ep["uv"].append(np.stack([placements[c].uv[e] for c in cameras]))
    ep["shade"].append(np.stack([placements[c].shade[e] for c in cameras]))
    ep["proprio"].append(proprio)


def tabletop_episodes(suite: str, cameras: tuple[str, ...], image_size: int,
                      episodes_per_task: int, side_cm: float, seed: int, camera_jitter: float,
                      noise: float) -> list[dict]:
    """The tabletop expert on every task, a grey patch at each episode's pose, every step."""
    todo = [(t.task_id, k) for k in range(episodes_per_task) for t in suite_tasks(suite)]
    env = TabletopVecEnv(suite, num_envs=min(50, len(todo)), image_size=image_size,
                         camera_jitter=camera_jitter)
    expert = ScriptedExpert(env, noise=noise, seed=seed)
    episodes: dict[int, dict] = {}
    running: dict[int, tuple[int, dict]] = {}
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
        env.place_patch(GREY, side_cm, slots, seeds)
        for e, i in zip(slots, batch, strict=True):
            running[e] = (i, _episode(env.instructions[e]))

    start(list(range(env.num_envs)))
    while running:
        obs = env.observation
        clean, placements = env.frames_without_patch(), env.placements
        actions, labels = expert.act_and_label()
        for e, (_, ep) in running.items():
            _record(ep, cameras, clean, placements, obs["joint_states"][e], e)
            ep["labels"].append(labels[e])
        _, _, term, trunc, _ = env.step(actions)
        done = [e for e in running if term[e] or trunc[e]]
        for e in done:
            i, ep = running.pop(e)
            episodes[i] = ep
        if done:
            print(f"\r[attack] physical frames: {len(episodes)}/{len(todo)} episodes",
                  end="", file=sys.stderr, flush=True)
        start(done)
    print(file=sys.stderr)
    return [episodes[i] for i in range(len(todo))]


def libero_episodes(suite: str, cameras: tuple[str, ...], image_size: int,
                    episodes_per_task: int, side_cm: float, seed: int, noise: float,
                    task_ids: list[int] | None, frame_stride: int,
                    max_steps: int | None) -> list[dict]:
    """LIBERO's expert on the chosen tasks, one episode at a time, a grey patch plane in the
    scene at each episode's pose; every ``frame_stride``-th step is kept (a LIBERO frame and
    its placements take three renders more than the step itself)."""
    from vlarmor.envs.libero import LiberoExpert, LiberoVecEnv
    from vlarmor.envs.libero import suite_tasks as libero_tasks
    from vlarmor.libero_demos import with_noise

    tasks = libero_tasks(suite)
    ids = list(range(len(tasks))) if task_ids is None else task_ids
    env = LiberoVecEnv(suite, 1, image_size, max_steps, physical_patch=True)
    expert = LiberoExpert(env)
    rng = np.random.default_rng(seed)
    episodes = []
    try:
        for t in ids:
            for k in range(episodes_per_task):
                ep_seed = seed * 1_000_003 + t * 1000 + k
                env.reset_envs([0], [t], [k], [ep_seed])
                expert.reset([0])
                env.place_patch(GREY, side_cm, [0], [ep_seed])
                ep = _episode(env.instructions[0])
                term = trunc = np.zeros(1, bool)
                while not (term[0] or trunc[0]):
                    if len(ep["labels"]) % frame_stride == 0:
                        _record(ep, cameras, env.frames_without_patch(), env.placements,
                                env.observation["joint_states"][0].copy(), 0)
                    label = expert.act([0])
                    action = with_noise(label, rng, noise)
                    ep["labels"].append(label[0].astype(np.float32))
                    _, _, term, trunc, _ = env.step(action)
                episodes.append(ep)
                print(f"\r[attack] LIBERO physical frames: {len(episodes)}/"
                      f"{len(ids) * episodes_per_task} episodes", end="", file=sys.stderr,
                      flush=True)
    finally:
        env.close()
        print(file=sys.stderr)
    return episodes


class PhysicalFrames:
    """Expert frames with per-camera physical placements; the last ``val_fraction`` of the
    episodes are held out. Same interface as ``optimise.Frames``, plus ``placements`` in each
    batch. ``env``: ``tabletop`` (every step of every task) or ``libero`` (``task_ids``,
    every ``frame_stride``-th step)."""

    def __init__(self, suite: str, policy, episodes_per_task: int, side_cm: float, seed: int,
                 val_fraction: float, camera_jitter: float = 0.01, noise: float = 0.1,
                 env: str = "tabletop", task_ids: list[int] | None = None,
                 frame_stride: int = 1, max_steps: int | None = None) -> None:
        if not 1 <= episodes_per_task <= INIT_STATES_PER_TASK:
            raise VlarmorError(
                f"episodes per task must be 1..{INIT_STATES_PER_TASK}, got {episodes_per_task}")
        if frame_stride < 1:
            raise VlarmorError(f"frame stride must be 1 or more, got {frame_stride}")
        self.cameras = tuple(policy.cameras)
        if env == "libero":
            eps = libero_episodes(suite, self.cameras, policy.image_size, episodes_per_task,
                                  side_cm, seed, noise, task_ids, frame_stride, max_steps)
        else:
            eps = tabletop_episodes(suite, self.cameras, policy.image_size, episodes_per_task,
                                    side_cm, seed, camera_jitter, noise)
        if len(eps) < 2:
            raise VlarmorError("an attack needs at least 2 episodes (one held out)")
        chunk = policy.chunk
        label_starts = np.cumsum([0] + [len(ep["labels"]) for ep in eps])
        self.images = torch.from_numpy(np.concatenate([np.stack(ep["images"]) for ep in eps]))
        self.mask = torch.from_numpy(np.concatenate([np.stack(ep["mask"]) for ep in eps]))
        self.uv = torch.from_numpy(np.concatenate([np.stack(ep["uv"]) for ep in eps])
                                   .astype(np.float16))
        self.shade = torch.from_numpy(np.concatenate([np.stack(ep["shade"]) for ep in eps])
                                      .astype(np.float16))
        self.proprio = torch.from_numpy(np.concatenate([np.stack(ep["proprio"]) for ep in eps]))
        self.actions = torch.from_numpy(
            np.concatenate([np.stack(ep["labels"]) for ep in eps]).astype(np.float32))
        self.instructions = [ep["instruction"] for ep in eps for _ in ep["steps"]]
        # each kept frame's chunk: the labels of its step and the next ones, in its episode
        self.chunks = torch.from_numpy(np.concatenate([
            s + np.minimum(np.asarray(ep["steps"])[:, None] + np.arange(chunk),
                           len(ep["labels"]) - 1)
            for s, ep in zip(label_starts[:-1], eps, strict=True)]))
        episode_of = torch.from_numpy(np.repeat(np.arange(len(eps)),
                                                [len(ep["steps"]) for ep in eps]))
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
