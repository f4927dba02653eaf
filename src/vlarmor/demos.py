"""Demonstrations from the scripted expert, written in LIBERO's robomimic HDF5 layout.

    data                      attrs: env_name, suite, env_args (JSON), problem_info (JSON),
                              total, num_demos, expert (phase or state), expert_noise,
                              expert_perturb, expert_early_close, seed, vlarmor_version; policy and
                              policy_share where a policy shared the driving (DAgger)
    data/demo_<k>             attrs: num_samples, task_id, init_state_id, language_instruction,
                              success; init_state_task where the initial state is another
                              task's, relabelled (``vlarmor data --relabel``)
      actions      [T, 4]     float64 in [-1, 1], as executed (with the expert's noise)
      expert_actions [T, 4]   the expert's commands before the noise (DART labels)
      rewards      [T]        1.0 on the step that reaches the goal
      dones        [T]        1 on the last step
      states       [T, S]     flat simulator state: x, y, z, yaw per object slot,
                              then the gripper's x, y, z and opening
      robot_states [T, 5]     gripper_states ++ ee_pos (LIBERO's order)
      target_pos   [T, 3]     where the object the expert is moving (or about to) is: not in
                              LIBERO's layout; the trainer's optional auxiliary target
      obs/agentview_rgb   [T, H, W, 3] uint8
      obs/eye_in_hand_rgb [T, H, W, 3] uint8  (the wrist camera)
      obs/ee_pos [T, 3], obs/gripper_states [T, 2], obs/joint_states [T, 5]

LIBERO keeps one task per file and its instruction in ``problem_info``; a file here may hold a
whole suite, so each demo also carries its own ``language_instruction`` (readers look there
first, then at ``problem_info``).
"""

from __future__ import annotations

import json
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import h5py
import numpy as np
import torch

import vlarmor
from vlarmor.envs.tabletop import TabletopVecEnv, suite_tasks
from vlarmor.envs.tabletop.expert import EXPERTS
from vlarmor.envs.tabletop.tasks import (
    INIT_STATES_PER_TASK,
    Relabelling,
    load_init_states,
    relabellings,
)
from vlarmor.errors import VlarmorError
from vlarmor.probe import Probe


@dataclass
class Episode:
    task_id: int
    init_state_id: int
    source_task: int | None = None  # a relabelled scene: the task whose initial state it is
    frames: dict[str, list[np.ndarray]] = field(default_factory=dict)
    actions: list[np.ndarray] = field(default_factory=list)
    labels: list[np.ndarray] = field(default_factory=list)
    states: list[np.ndarray] = field(default_factory=list)
    targets: list[np.ndarray] = field(default_factory=list)
    success: bool = False


def flat_state(s: dict[str, np.ndarray], e: int) -> np.ndarray:
    """Env ``e``'s part of ``TabletopVecEnv.state()``, flattened."""
    objects = np.concatenate([s["obj_pos"][e], s["obj_yaw"][e][:, None]], axis=1).ravel()
    return np.concatenate([objects, s["grip_pos"][e], s["grip_width"][e : e + 1]])


def run_expert(
    suite: str,
    episodes_per_task: int,
    noise: float = 0.0,
    seed: int = 0,
    image_size: int = 64,
    camera_jitter: float = 0.0,
    num_envs: int = 50,
    record: bool = True,
    progress: Callable[[int, int], None] | None = None,
    perturb: float = 0.0,
    early_close: float = 0.0,
    relabel: int = 0,
    policy: Probe | None = None,
    policy_share: float = 0.0,
    expert: str = "phase",
) -> list[Episode]:
    """Roll out the expert on the first ``episodes_per_task`` initial states of every task,
    and on up to ``relabel`` other tasks whose instruction is true of each of those scenes
    (``tasks.relabellings``, drawn from ``seed``). With a ``policy``, each step executes the
    policy's action instead of the expert's with probability ``policy_share``, and the label
    stays the expert's command from the state reached (DAgger, Ross et al., 2011): the
    demonstrations then show how to recover from the states the policy itself gets into.
    ``expert``: ``phase`` (``ScriptedExpert``) or ``state`` (``StateExpert``, whose labels
    depend on the state alone, as DAgger needs)."""
    tasks = suite_tasks(suite)
    if expert not in EXPERTS:
        raise VlarmorError(f"unknown expert {expert!r}; known: {', '.join(EXPERTS)}")
    if policy is not None and expert != "state":
        raise VlarmorError("DAgger needs --expert state: the phase expert's labels depend on "
                           "its remembered phase, not on the state the policy drove into")
    if not 0.0 <= policy_share <= 1.0 or (policy is None) != (policy_share == 0.0):
        raise VlarmorError(f"a policy share must be in (0, 1] with a policy and 0 without, "
                           f"got {policy_share}")
    if not 1 <= episodes_per_task <= INIT_STATES_PER_TASK:
        raise VlarmorError(
            f"episodes per task must be 1..{INIT_STATES_PER_TASK}, got {episodes_per_task}"
        )
    if relabel < 0:
        raise VlarmorError(f"relabel must be at least 0, got {relabel}")
    own = load_init_states(suite)
    todo = [Relabelling(t.task_id, t.task_id, k, tuple(range(len(t.objects))),
                        own[t.task_id][k])
            for k in range(episodes_per_task) for t in tasks]
    if relabel:
        rng = np.random.default_rng([seed, 20261216])
        for item in list(todo):
            options = relabellings(suite, item.task_id, item.init_state_id)
            picks = rng.permutation(len(options))[:relabel]
            todo += [options[i] for i in sorted(picks)]
    env = TabletopVecEnv(suite, num_envs=min(num_envs, len(todo)), image_size=image_size,
                         camera_jitter=camera_jitter)
    labeller = EXPERTS[expert](env, noise=noise, seed=seed, perturb=perturb,
                               early_close=early_close)
    share_rng = np.random.default_rng([seed, 20261217])
    running: dict[int, Episode] = {}
    finished: list[Episode] = []

    def start(slots: list[int]) -> None:
        slots = slots[: len(todo)]
        if not slots:
            return
        batch = [todo.pop(0) for _ in slots]
        # a relabelled scene has its own seed: another camera jitter than its source's
        seeds = [seed * 1_000_003 + r.task_id * 1000 + r.init_state_id
                 + (0 if r.task_id == r.source_task else 100_000 * (1 + r.source_task))
                 for r in batch]
        env.reset_to_states(slots, [r.task_id for r in batch], [r.state for r in batch],
                            [r.init_state_id for r in batch], seeds)
        labeller.reset(slots)
        if policy is not None:
            policy.reset(slots, seeds)
        for e, r in zip(slots, batch, strict=True):
            running[e] = Episode(r.task_id, r.init_state_id,
                                 None if r.task_id == r.source_task else r.source_task,
                                 {"agentview_rgb": [], "eye_in_hand_rgb": [],
                                  "ee_pos": [], "gripper_states": [], "joint_states": []})

    start(list(range(env.num_envs)))
    total = len(todo) + len(running)
    while running:
        obs = env.observation
        actions, labels = labeller.act_and_label()
        if policy is not None:
            with torch.inference_mode():
                driven = np.asarray(policy.act(obs, env.instructions))
            take = share_rng.random(env.num_envs) < policy_share
            actions = np.where(take[:, None], driven, actions)
        if record:
            s, moving = env.state(), labeller.moving()
            for e, ep in running.items():
                ep.frames["agentview_rgb"].append(obs["agentview_rgb"][e])
                ep.frames["eye_in_hand_rgb"].append(obs["wrist_rgb"][e])
                for key in ("ee_pos", "gripper_states", "joint_states"):
                    ep.frames[key].append(obs[key][e])
                ep.states.append(flat_state(s, e))
                ep.targets.append(s["obj_pos"][e, moving[e]])
        for e, ep in running.items():
            ep.actions.append(actions[e])
            ep.labels.append(labels[e])
        _, _, terminated, truncated, _ = env.step(actions)
        done = [e for e in running if terminated[e] or truncated[e]]
        for e in done:
            ep = running.pop(e)
            ep.success = bool(terminated[e])
            finished.append(ep)
            if progress:
                progress(len(finished), total)
        start(done)
    finished.sort(key=lambda ep: (ep.task_id, ep.source_task is not None,
                                  ep.source_task or 0, ep.init_state_id))
    return finished


def write_hdf5(path: Path, suite: str, episodes: list[Episode], meta: dict,
               failed_too: bool = False) -> int:
    """Write the successful episodes (every episode with ``failed_too``: a policy's failures,
    labelled by the expert, are what DAgger learns from); returns how many were written."""
    tasks = suite_tasks(suite)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    written = 0
    with h5py.File(tmp, "w") as f:
        data = f.create_group("data")
        total = 0
        for ep in episodes:
            if not (ep.success or failed_too):
                continue
            g = data.create_group(f"demo_{written}")
            n = len(ep.actions)
            g.attrs["num_samples"] = n
            g.attrs["task_id"] = ep.task_id
            g.attrs["init_state_id"] = ep.init_state_id
            if ep.source_task is not None:  # the initial state is this task's, relabelled
                g.attrs["init_state_task"] = ep.source_task
            g.attrs["language_instruction"] = tasks[ep.task_id].instruction
            g.attrs["success"] = ep.success
            g.create_dataset("actions", data=np.asarray(ep.actions, np.float64))
            g.create_dataset("expert_actions", data=np.asarray(ep.labels, np.float64))
            rewards = np.zeros(n)
            rewards[-1] = 1.0
            g.create_dataset("rewards", data=rewards)
            dones = np.zeros(n, np.uint8)
            dones[-1] = 1
            g.create_dataset("dones", data=dones)
            g.create_dataset("states", data=np.asarray(ep.states))
            g.create_dataset("target_pos", data=np.asarray(ep.targets))
            grip = np.asarray(ep.frames["gripper_states"])
            ee = np.asarray(ep.frames["ee_pos"])
            g.create_dataset("robot_states", data=np.concatenate([grip, ee], axis=1))
            obs = g.create_group("obs")
            for key, frames in ep.frames.items():
                arr = np.asarray(frames)
                if arr.dtype == np.uint8:
                    obs.create_dataset(key, data=arr, compression="gzip", compression_opts=1,
                                       chunks=(1, *arr.shape[1:]))
                else:
                    obs.create_dataset(key, data=arr)
            total += n
            written += 1
        data.attrs["env_name"] = "vlarmor-tabletop"
        data.attrs["suite"] = suite
        data.attrs["total"] = total
        data.attrs["num_demos"] = written
        data.attrs["vlarmor_version"] = vlarmor.__version__
        data.attrs["problem_info"] = json.dumps(
            {"problem_name": f"tabletop_{suite}", "domain_name": "tabletop",
             "language_instruction": tasks[0].instruction if len(tasks) == 1 else ""}
        )
        data.attrs["env_args"] = json.dumps({"env_name": "tabletop", "suite": suite, **meta})
        for k, v in meta.items():
            data.attrs[k] = v
    tmp.replace(path)
    return written


def collect(
    suite: str,
    episodes_per_task: int,
    out: Path,
    noise: float = 0.0,
    seed: int = 0,
    image_size: int = 64,
    camera_jitter: float = 0.0,
    perturb: float = 0.0,
    early_close: float = 0.0,
    relabel: int = 0,
    policy: Probe | None = None,
    policy_share: float = 0.0,
    expert: str = "phase",
) -> dict:
    """Roll out the expert (with a ``policy`` sharing the driving, ``run_expert``) and write
    the demonstrations; returns a summary."""
    t0 = time.time()

    def progress(done: int, total: int) -> None:
        rate = done / max(time.time() - t0, 1e-9)
        eta = (total - done) / max(rate, 1e-9)
        print(f"\r[data] {suite}: {done}/{total} episodes, ETA {eta:4.0f}s", end="",
              file=sys.stderr, flush=True)

    episodes = run_expert(suite, episodes_per_task, noise, seed, image_size, camera_jitter,
                          progress=progress, perturb=perturb, early_close=early_close,
                          relabel=relabel, policy=policy, policy_share=policy_share,
                          expert=expert)
    print(file=sys.stderr)
    meta = {"expert": expert, "expert_noise": noise, "expert_perturb": perturb,
            "expert_early_close": early_close, "seed": seed, "relabel": relabel,
            "image_size": image_size, "camera_jitter": camera_jitter}
    if policy is not None:
        meta |= {"policy": policy.name, "policy_share": policy_share}
    written = write_hdf5(out, suite, episodes, meta, failed_too=policy is not None)
    return {
        "suite": suite,
        "episodes": len(episodes),
        "demos_written": written,
        "expert_success": sum(ep.success for ep in episodes) / len(episodes),
        "out": str(out),
        "seconds": round(time.time() - t0, 1),
    }
