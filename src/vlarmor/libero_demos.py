"""Demonstrations of the scripted LIBERO expert (``LiberoExpert``), written in LIBERO's own HDF5
layout, the layout of LIBERO's published datasets:

    data                      attrs: env_name, problem_info (JSON), env_args (JSON),
                              bddl_file_name, total, num_demos, suite, seed, expert_noise,
                              vlarmor_version
    data/demo_<k>             attrs: num_samples, task_id, init_state_id, language_instruction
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
from PIL import Image

import vlarmor
from vlarmor.envs import libero
from vlarmor.errors import VlarmorError

STORED_SIZE = 128  # LIBERO's datasets keep 128 x 128 frames


@dataclass
class LiberoEpisode:
    task_id: int
    init_state_id: int
    steps: dict[str, list[np.ndarray]] = field(default_factory=dict)
    success: bool = False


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
                      noise: float = 0.0, seed: int = 0, max_steps: int | None = None
                      ) -> list[LiberoEpisode]:
    """The expert on the first ``episodes_per_task`` initial states of each task, one
    episode at a time; the executed actions carry Gaussian noise of std ``noise`` on the
    translation (the labels stay the expert's)."""
    tasks = libero.suite_tasks(suite)
    ids = list(range(len(tasks))) if task_ids is None else task_ids
    for t in ids:
        if not 0 <= t < len(tasks):
            raise VlarmorError(f"{suite} has no task {t} (tasks 0..{len(tasks) - 1})")
    if not 1 <= episodes_per_task <= libero.INIT_STATES_PER_TASK:
        raise VlarmorError(f"episodes per task must be 1..{libero.INIT_STATES_PER_TASK}, "
                           f"got {episodes_per_task}")
    env = libero.LiberoVecEnv(suite, 1, image_size=64, max_steps=max_steps)
    expert = libero.LiberoExpert(env)
    rng = np.random.default_rng(seed)
    episodes, t0 = [], time.time()
    total = len(ids) * episodes_per_task
    try:
        for t in ids:
            for k in range(episodes_per_task):
                env.reset_envs([0], [t], [k], [seed * 1_000_003 + t * 1000 + k])
                expert.reset([0])
                ep = LiberoEpisode(t, k)
                term = trunc = np.zeros(1, bool)
                while not (term[0] or trunc[0]):
                    _record(ep, env.raw[0], env.sim_state(0))
                    label = expert.act([0])
                    action = with_noise(label, rng, noise)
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
                            "init_state_id": ep.init_state_id,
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
                   max_steps: int | None = None) -> dict:
    """Roll out the LIBERO expert and write its successful episodes; returns a summary."""
    t0 = time.time()
    episodes = run_libero_expert(suite, episodes_per_task, task_ids, noise, seed, max_steps)
    written = write_libero_hdf5(Path(out), suite, episodes,
                                {"expert_noise": noise, "seed": seed})
    return {"suite": suite, "episodes": len(episodes), "demos_written": written,
            "expert_success": written / len(episodes), "out": str(out),
            "seconds": round(time.time() - t0, 1)}
