"""Demonstrations of the scripted LIBERO expert (``LiberoExpert``), written in LIBERO's own HDF5
layout, the layout of LIBERO's published datasets:

    data                      attrs: env_name, problem_info (JSON), env_args (JSON),
                              bddl_file_name, total, num_demos, suite, seed, expert_noise,
                              vlarmor_version; with DAgger, policy and policy_share
    data/demo_<k>             attrs: num_samples, task_id, init_state_id, language_instruction,
                              policy_steps (how many of its steps a policy drove: DAgger)
      actions      [T, 7]     as executed (the expert's command plus the noise), in [-1, 1]
      expert_actions [T, 7]   the expert's commands (the labels; not in LIBERO's datasets)
      rewards, dones [T]      1 on the last step
      states       [T, S]     the MuJoCo state (``sim.get_state().flatten()``)
      robot_states [T, 9]     gripper qpos (2), end-effector position (3), quaternion (4)
      obs/agentview_rgb, obs/eye_in_hand_rgb [T, 128, 128, 3] uint8, as rendered (upside
                              down, like LIBERO's; rendered at 256 and resized with Lanczos)
      obs/ee_pos [T, 3], obs/ee_ori [T, 3] (axis-angle), obs/ee_states [T, 6] (both),
      obs/gripper_states [T, 2], obs/joint_states [T, 7] (the arm's joint angles)

A file holds one suite's tasks (LIBERO keeps one task per file), so each demo carries its own
instruction. The trainer reads these files, and LIBERO's published ones, as the evaluation
sees the simulator: frames through OpenVLA's pre-processing (``process_frame``) and the 8-dim
state ``ee_states ++ gripper_states``.
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import h5py
import numpy as np
import torch
from PIL import Image

import vlarmor
from vlarmor.envs import libero
from vlarmor.errors import VlarmorError
from vlarmor.probe import Probe

STORED_SIZE = 128  # LIBERO's datasets keep 128 x 128 frames
# Where a policy may drive in DAgger: before the fingers close, the expert's command depends
# on the state alone as its own episode would meet it (approach from wherever the hand is,
# descend once above the grasp point); from the grasp on it depends on what the phase machine
# remembers (the closing timer, that it holds the object), and a policy that opened the hand
# there would be labelled as if it still held the object.
POLICY_PHASES = ("approach", "descend")


@dataclass
class LiberoEpisode:
    task_id: int
    init_state_id: int
    steps: dict[str, list[np.ndarray]] = field(default_factory=dict)
    success: bool = False
    policy_steps: int = 0


def _shrink(frame: np.ndarray) -> np.ndarray:
    return np.asarray(Image.fromarray(frame).resize((STORED_SIZE, STORED_SIZE),
                                                    Image.Resampling.LANCZOS))


def _record(ep: LiberoEpisode, raw: dict, sim_state: np.ndarray) -> None:
    axis_angle = libero.quat_to_axis_angle(raw["robot0_eef_quat"])
    values = {
        "agentview_rgb": _shrink(raw["agentview_image"]),
        "eye_in_hand_rgb": _shrink(raw["robot0_eye_in_hand_image"]),
        "ee_pos": raw["robot0_eef_pos"], "ee_ori": axis_angle,
        "ee_states": np.concatenate([raw["robot0_eef_pos"], axis_angle]),
        "gripper_states": raw["robot0_gripper_qpos"], "joint_states": raw["robot0_joint_pos"],
        "robot_states": np.concatenate([raw["robot0_gripper_qpos"], raw["robot0_eef_pos"],
                                        raw["robot0_eef_quat"]]),
        "states": sim_state,
    }
    for key, value in values.items():
        ep.steps.setdefault(key, []).append(np.asarray(value))


def with_noise(actions: np.ndarray, rng: np.random.Generator, noise: float) -> np.ndarray:
    """One slot's expert command [1, 7] with Gaussian noise of std ``noise`` on the
    translation, clipped to the action range (what is executed; the label stays clean)."""
    out = actions.copy()
    out[:, :3] = np.clip(out[:, :3] + rng.normal(0, noise, 3), -1, 1)
    return out


def run_libero_expert(suite: str, episodes_per_task: int, task_ids: list[int] | None = None,
                      noise: float = 0.0, seed: int = 0, max_steps: int | None = None,
                      policy: Probe | None = None, policy_share: float = 0.0
                      ) -> list[LiberoEpisode]:
    """The expert on the first ``episodes_per_task`` initial states of each task, one
    episode at a time; the executed actions carry Gaussian noise of std ``noise`` on the
    translation (the labels stay the expert's). With a ``policy``, each step before the grasp
    (``POLICY_PHASES``) executes the policy's action instead, with probability
    ``policy_share``, and the label stays the expert's command from the state reached
    (DAgger, Ross et al., 2011): the demonstrations show the way back from where the policy's
    own approach drifts to."""
    tasks = libero.suite_tasks(suite)
    ids = list(range(len(tasks))) if task_ids is None else task_ids
    for t in ids:
        if not 0 <= t < len(tasks):
            raise VlarmorError(f"{suite} has no task {t} (tasks 0..{len(tasks) - 1})")
    if not 1 <= episodes_per_task <= libero.INIT_STATES_PER_TASK:
        raise VlarmorError(f"episodes per task must be 1..{libero.INIT_STATES_PER_TASK}, "
                           f"got {episodes_per_task}")
    if not 0.0 <= policy_share <= 1.0 or (policy is None) != (policy_share == 0.0):
        raise VlarmorError(f"a policy share must be in (0, 1] with a policy and 0 without, "
                           f"got {policy_share}")
    # the policy sees the frames as its evaluation gives them; the stored ones are the raw
    env = libero.LiberoVecEnv(suite, 1, image_size=64 if policy is None else policy.image_size,
                              max_steps=max_steps)
    expert = libero.LiberoExpert(env)
    rng = np.random.default_rng(seed)
    share_rng = np.random.default_rng([seed, 20261225])
    episodes, t0 = [], time.time()
    total = len(ids) * episodes_per_task
    try:
        for t in ids:
            for k in range(episodes_per_task):
                episode_seed = seed * 1_000_003 + t * 1000 + k
                env.reset_envs([0], [t], [k], [episode_seed])
                expert.reset([0])
                if policy is not None:
                    policy.reset([0], [episode_seed])
                ep = LiberoEpisode(t, k)
                term = trunc = np.zeros(1, bool)
                while not (term[0] or trunc[0]):
                    _record(ep, env.raw[0], env.sim_state(0))
                    may_drive = expert.phase[0] in POLICY_PHASES
                    label = expert.act([0])
                    action = with_noise(label, rng, noise)
                    if policy is not None:
                        # asked at every step, so that its chunks and history run as in an
                        # evaluation whichever of the two drives
                        with torch.inference_mode():
                            driven = np.asarray(policy.act(env.observation, env.instructions,
                                                           env_ids=[0]), np.float64)
                        if share_rng.random() < policy_share and may_drive:
                            action = driven
                            ep.policy_steps += 1
                    ep.steps.setdefault("expert_actions", []).append(label[0])
                    ep.steps.setdefault("actions", []).append(action[0])
                    _, _, term, trunc, _ = env.step(action)
                ep.success = bool(term[0])
                episodes.append(ep)
                elapsed = time.time() - t0
                print(f"\r[data] {suite}: {len(episodes)}/{total} episodes "
                      f"({sum(e.success for e in episodes)} successful), "
                      f"ETA {elapsed / len(episodes) * (total - len(episodes)):4.0f}s",
                      end="", file=sys.stderr, flush=True)
    finally:
        env.close()
        print(file=sys.stderr)
    return episodes


def write_libero_hdf5(path: Path, suite: str, episodes: list[LiberoEpisode], meta: dict) -> int:
    """Write the successful episodes (atomically); returns how many were written."""
    tasks = libero.suite_tasks(suite)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    written = total = 0
    with h5py.File(tmp, "w") as f:
        data = f.create_group("data")
        for ep in episodes:
            if not ep.success:
                continue
            g = data.create_group(f"demo_{written}")
            n = len(ep.steps["actions"])
            g.attrs.update({"num_samples": n, "task_id": ep.task_id,
                            "init_state_id": ep.init_state_id, "policy_steps": ep.policy_steps,
                            "language_instruction": tasks[ep.task_id].instruction})
            last = np.zeros(n)
            last[-1] = 1
            g.create_dataset("rewards", data=last)
            g.create_dataset("dones", data=last.astype(np.uint8))
            obs = g.create_group("obs")
            for key, values in ep.steps.items():
                arr = np.asarray(values)
                if key in ("actions", "expert_actions", "states", "robot_states"):
                    g.create_dataset(key, data=arr.astype(np.float64))
                elif arr.dtype == np.uint8:
                    obs.create_dataset(key, data=arr, compression="gzip", compression_opts=1,
                                       chunks=(1, *arr.shape[1:]))
                else:
                    obs.create_dataset(key, data=arr.astype(np.float64))
            total += n
            written += 1
        data.attrs.update({
            "env_name": "libero", "suite": suite, "total": total, "num_demos": written,
            "vlarmor_version": vlarmor.__version__,
            "bddl_file_name": (tasks[episodes[0].task_id].bddl
                               if len({e.task_id for e in episodes}) == 1 else ""),
            "problem_info": json.dumps({"problem_name": suite, "domain_name": "libero",
                                        "language_instruction": ""}),
            "env_args": json.dumps({"env_name": "libero", "suite": suite,
                                    "camera_heights": libero.RENDER_SIZE,
                                    "camera_widths": libero.RENDER_SIZE, **meta}),
            **meta,
        })
    tmp.replace(path)
    return written


def collect_libero(suite: str, episodes_per_task: int, out: Path,
                   task_ids: list[int] | None = None, noise: float = 0.0, seed: int = 0,
                   max_steps: int | None = None, policy: Probe | None = None,
                   policy_share: float = 0.0) -> dict:
    """Roll out the LIBERO expert (driven in part by ``policy``, DAgger) and write its
    successful episodes; returns a summary."""
    t0 = time.time()
    episodes = run_libero_expert(suite, episodes_per_task, task_ids, noise, seed, max_steps,
                                 policy, policy_share)
    meta = {"expert_noise": noise, "seed": seed}
    if policy is not None:
        meta |= {"policy": policy.name, "policy_share": policy_share}
    written = write_libero_hdf5(Path(out), suite, episodes, meta)
    summary = {"suite": suite, "episodes": len(episodes), "demos_written": written,
               "expert_success": written / len(episodes), "out": str(out),
               "seconds": round(time.time() - t0, 1)}
    if policy is not None:
        steps = sum(len(e.steps["actions"]) for e in episodes)
        summary["policy_driven"] = round(sum(e.policy_steps for e in episodes) / steps, 4)
    return summary
