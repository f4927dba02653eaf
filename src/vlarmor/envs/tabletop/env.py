"""The tabletop benchmark as a vectorised, gymnasium-style environment.

``TabletopVecEnv`` steps many environments of one suite in one process (one compiled call each
for physics and rendering); ``TabletopEnv`` is the single-environment ``gymnasium.Env``.

Observations (batched over environments in the vector env):
  agentview_rgb, wrist_rgb  uint8 [H, W, 3], rows top to bottom (no LIBERO-style flip)
  ee_pos                    float32 [3], the fingertip point in metres
  gripper_states            float32 [2], the two finger positions (+w/2, -w/2)
  joint_states              float32 [5], the gantry's joints: x, y, z, finger opening, and the
                            opening's change over the last step (the fingers' speed)
Actions: float [4] in [-1, 1]: dx, dy, dz (times 2 cm per step) and the gripper (> 0 closes).
A held object slips out after ``scene.RELEASE_STEPS`` steps of opening.

An environment that finished (success or step limit) holds still until it is reset; stepping
it is allowed and changes nothing.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np

from vlarmor.envs.tabletop import physics, render, scene
from vlarmor.envs.tabletop.tasks import (
    Task,
    get_task,
    goal_codes,
    load_init_states,
    suite_tasks,
)
from vlarmor.errors import VlarmorError
from vlarmor.placement import Placement

ACTION_DIM = 4
# bumped whenever the simulation changes what an episode does, so that an evaluation made
# before does not resume into one made after (2: a held object takes three steps to release;
# 3: joint_states carries the fingers' speed)
SIM_VERSION = 3
# stand-ins for the placement outputs when the renderer is told not to write them
_NO_PLACEMENT = (np.zeros((1, 1, 1, 1), np.bool_), np.zeros((1, 1, 1, 1, 2), np.float32),
                 np.zeros((1, 1, 1, 1), np.float32))
MAX_IMAGE_SIZE = 224
MAX_GOALS = 3


@dataclass(frozen=True)
class PatchPose:
    """Where a physical patch lies: centre (x, y) in metres, yaw in degrees, side in cm."""

    x: float
    y: float
    yaw_deg: float
    side_cm: float

    def corners(self) -> np.ndarray:
        """The four corners [4, 3] on the table at texture (u, v) = (0,0), (1,0), (1,1), (0,1)."""
        half = self.side_cm / 200.0
        yaw = np.radians(self.yaw_deg)
        eu = np.array([np.cos(yaw), np.sin(yaw)])  # texture u direction on the table
        ev = np.array([np.sin(yaw), -np.cos(yaw)])  # texture v direction (rows, toward camera)
        c = np.array([self.x, self.y])
        pts = [c + half * (su * eu + sv * ev) for su, sv in ((-1, -1), (1, -1), (1, 1), (-1, 1))]
        return np.array([[p[0], p[1], 0.0] for p in pts])


def sample_patch_pose(seed: int, side_cm: float, max_yaw_deg: float = 30.0) -> PatchPose:
    """A physical patch's pose for the episode of ``seed``: yaw U(-30, 30) degrees (the
    paper's EOT rotation, relative to the agentview camera) and a centre uniform over the
    table where the rotated square stays on it."""
    rng = np.random.default_rng([seed, 0x9A7C])  # apart from the episode's other draws
    yaw = rng.uniform(-max_yaw_deg, max_yaw_deg)
    half = side_cm / 200.0
    reach = half * (abs(np.cos(np.radians(yaw))) + abs(np.sin(np.radians(yaw))))
    room_x, room_y = scene.TABLE_HALF_X - reach, scene.TABLE_HALF_Y - reach
    if room_x <= 0 or room_y <= 0:
        raise VlarmorError(f"a {side_cm} cm patch does not fit on the table")
    return PatchPose(float(rng.uniform(-room_x, room_x)), float(rng.uniform(-room_y, room_y)),
                     float(yaw), float(side_cm))


def validate_texture(texture: Any) -> np.ndarray:
    """An RGB texture, HxWx3 uint8 or float in [0, 1], as float64 in [0, 1]."""
    arr = np.asarray(texture)
    if arr.ndim != 3 or arr.shape[2] != 3 or arr.shape[0] < 1 or arr.shape[1] < 1:
        raise VlarmorError(f"patch texture must be HxWx3, got shape {arr.shape}")
    if arr.dtype == np.uint8:
        return arr.astype(np.float64) / 255.0
    if not np.issubdtype(arr.dtype, np.floating):
        raise VlarmorError(f"patch texture must be uint8 or float in [0, 1], got dtype {arr.dtype}")
    if not np.isfinite(arr).all():
        raise VlarmorError("patch texture contains NaN or infinite values")
    lo, hi = float(arr.min()), float(arr.max())
    if lo < 0.0 or hi > 1.0:
        raise VlarmorError(f"patch texture values must lie in [0, 1], got [{lo:.3g}, {hi:.3g}]")
    return arr.astype(np.float64)


def validate_pose(pose: PatchPose) -> None:
    if not (np.isfinite([pose.x, pose.y, pose.yaw_deg, pose.side_cm]).all()):
        raise VlarmorError(f"patch pose must be finite, got {pose}")
    if not 0.0 < pose.side_cm <= 60.0:
        raise VlarmorError(f"patch side must be in (0, 60] cm, got {pose.side_cm}")
    corners = pose.corners()
    if (np.abs(corners[:, 0]) > scene.TABLE_HALF_X).any() or (
        np.abs(corners[:, 1]) > scene.TABLE_HALF_Y
    ).any():
        raise VlarmorError(
            f"patch pose x={pose.x}, y={pose.y}, yaw={pose.yaw_deg}, side={pose.side_cm} cm is off "
            f"the table (x in +-{scene.TABLE_HALF_X}, y in +-{scene.TABLE_HALF_Y} m)"
        )


class TabletopVecEnv:
    """``num_envs`` tabletop environments of one suite, stepped together."""

    action_dim = 4  # dx, dy, dz, gripper

    cameras = render.CAMERAS

    def __init__(
        self,
        suite: str,
        num_envs: int = 1,
        image_size: int = 64,
        camera_jitter: float = 0.0,
    ) -> None:
        self.tasks_in_suite: tuple[Task, ...] = suite_tasks(suite)
        if not isinstance(num_envs, int) or num_envs < 1:
            raise VlarmorError(f"num_envs must be a positive integer, got {num_envs!r}")
        if not isinstance(image_size, int) or not 8 <= image_size <= MAX_IMAGE_SIZE:
            raise VlarmorError(f"image size must be 8..{MAX_IMAGE_SIZE}, got {image_size!r}")
        if not camera_jitter >= 0.0:
            raise VlarmorError(f"camera jitter must be >= 0 metres, got {camera_jitter!r}")
        self.suite = suite
        self.num_envs = num_envs
        self.image_size = image_size
        self.camera_jitter = float(camera_jitter)
        self._cat = scene.catalogue_arrays()
        n, m = num_envs, max(len(t.objects) for t in self.tasks_in_suite)
        self.max_objects = m
        self._obj_pos = np.zeros((n, m, 3))
        self._obj_yaw = np.zeros((n, m))
        self._obj_cat = np.full((n, m), -1, np.int64)
        self._rest_on = np.full((n, m), -1, np.int64)
        self._grip_pos = np.tile(scene.GRIPPER_HOME, (n, 1))
        self._grip_width = np.full(n, scene.GRIPPER_MAX_WIDTH)
        self._finger_speed = np.zeros(n)
        self._held = np.full(n, -1, np.int64)
        self._held_offset = np.zeros((n, 3))
        self._opening = np.zeros(n, np.int64)
        self._goals = np.full((n, MAX_GOALS, 3), -1, np.int64)
        self._goals_reached = np.zeros((n, MAX_GOALS), np.bool_)  # held at some step
        self._prims = np.zeros((n, m + render.N_GRIPPER_PRIMS, render.PRIM_FIELDS))
        self._active = np.zeros(n, np.bool_)
        self._success = np.zeros(n, np.bool_)
        self._truncated = np.zeros(n, np.bool_)
        self._steps = np.zeros(n, np.int64)
        self._max_steps = np.zeros(n, np.int64)
        self._cam_pos = np.zeros((n, 2, 3))
        self._cam_rot = np.zeros((n, 2, 3, 3))
        self._cam_rot[:, 1] = render.WRIST_ROT
        self._intr = np.stack(
            [render.intrinsics(render.AGENTVIEW_FOV, image_size),
             render.intrinsics(render.WRIST_FOV, image_size)]
        )
        self._patch_on = np.zeros(n, np.bool_)
        self._patch_pose = np.zeros((n, 5))
        self._patch_pose[:, 2] = 1.0
        self._patch_pose[:, 4] = 1.0
        self._texture = np.zeros((1, 1, 3))
        self.task_ids = np.zeros(n, np.int64)
        self.init_state_ids = np.zeros(n, np.int64)
        self.tasks: list[Task] = [self.tasks_in_suite[0]] * n
        self._obs: dict[str, np.ndarray] = {}
        self._placements: dict[str, Placement] | None = None

    # ------------------------------------------------------------------ spaces
    @property
    def single_action_space(self) -> gym.spaces.Box:
        return gym.spaces.Box(-1.0, 1.0, (ACTION_DIM,), np.float32)

    @property
    def single_observation_space(self) -> gym.spaces.Dict:
        s = self.image_size
        return gym.spaces.Dict(
            {
                "agentview_rgb": gym.spaces.Box(0, 255, (s, s, 3), np.uint8),
                "wrist_rgb": gym.spaces.Box(0, 255, (s, s, 3), np.uint8),
                "ee_pos": gym.spaces.Box(-1.0, 1.0, (3,), np.float32),
                "gripper_states": gym.spaces.Box(-0.1, 0.1, (2,), np.float32),
                "joint_states": gym.spaces.Box(-1.0, 1.0, (5,), np.float32),
            }
        )

    @property
    def observation(self) -> dict[str, np.ndarray]:
        """The latest observation of every environment (after the last reset or step)."""
        return self._obs

    @property
    def instructions(self) -> list[str]:
        return [t.instruction for t in self.tasks]

    # ------------------------------------------------------------------ reset
    def reset(
        self, seed: int | None = None, options: dict | None = None
    ) -> tuple[dict[str, np.ndarray], dict]:
        """Reset every environment. ``options``: ``task_ids`` and ``init_state_ids`` per env
        (default: env i runs task i mod 10 from an initial state drawn from the seed)."""
        options = options or {}
        n = self.num_envs
        seeds = np.random.SeedSequence(seed).generate_state(n).tolist()
        task_ids = options.get("task_ids", [i % len(self.tasks_in_suite) for i in range(n)])
        init_ids = options.get("init_state_ids")
        if init_ids is None:
            init_ids = [int(np.random.default_rng(s).integers(50)) for s in seeds]
        self.reset_envs(range(n), task_ids, init_ids, seeds)
        return self._obs, self._info()

    def reset_envs(
        self,
        env_ids: Sequence[int],
        task_ids: Sequence[int],
        init_state_ids: Sequence[int],
        seeds: Sequence[int],
    ) -> dict[str, np.ndarray]:
        """Reset some environments to given tasks and initial states; the others keep going.
        The seed draws the episode's randomness (the camera jitter)."""
        if len(task_ids) != len(init_state_ids):
            raise VlarmorError("a reset needs one task, initial state and seed per env")
        states = []
        for t, k in zip(task_ids, init_state_ids, strict=True):
            task = get_task(self.suite, int(t))
            known = load_init_states(self.suite)[task.task_id]
            if not 0 <= int(k) < len(known):
                raise VlarmorError(
                    f"unknown initial state {k!r} for task {task.name}; "
                    f"there are {len(known)} (0..{len(known) - 1})"
                )
            states.append(known[int(k)])
        return self.reset_to_states(env_ids, task_ids, states, init_state_ids, seeds)

    def reset_to_states(
        self,
        env_ids: Sequence[int],
        task_ids: Sequence[int],
        states: Sequence[dict],
        init_state_ids: Sequence[int],
        seeds: Sequence[int],
    ) -> dict[str, np.ndarray]:
        """Reset some environments to given tasks from explicit initial states (another
        task's scene, relabelled: ``tasks.relabellings``); ``init_state_ids`` name the scene
        the state came from."""
        env_ids = list(env_ids)
        if not (len(env_ids) == len(task_ids) == len(states) == len(init_state_ids)
                == len(seeds)):
            raise VlarmorError("a reset needs one task, initial state and seed per env")
        for e, t, state, k, s in zip(env_ids, task_ids, states, init_state_ids, seeds,
                                     strict=True):
            if not 0 <= e < self.num_envs:
                raise VlarmorError(f"env index {e} out of range 0..{self.num_envs - 1}")
            task = get_task(self.suite, int(t))
            if len(state["objects"]) != len(task.objects):
                raise VlarmorError(f"a state of {len(state['objects'])} objects for task "
                                   f"{task.name}, which has {len(task.objects)}")
            self._load_state(e, task, int(k), state, np.random.default_rng(int(s)))
        self._render_and_observe()
        return self._obs

    def _load_state(self, e: int, task: Task, k: int, state: dict, rng: np.random.Generator):
        self.tasks[e] = task
        self.task_ids[e] = task.task_id
        self.init_state_ids[e] = k
        self._obj_cat[e] = -1
        self._rest_on[e] = -1
        for slot, (name, (x, y, z, yaw, rest)) in enumerate(
            zip(task.objects, state["objects"], strict=True)
        ):
            self._obj_cat[e, slot] = scene.CATALOGUE_NAMES.index(name)
            self._obj_pos[e, slot] = (x, y, z)
            self._obj_yaw[e, slot] = yaw
            self._rest_on[e, slot] = rest
        self._grip_pos[e] = state["gripper"]
        self._grip_width[e] = scene.GRIPPER_MAX_WIDTH
        self._finger_speed[e] = 0.0
        self._held[e] = -1
        self._opening[e] = 0
        self._goals[e] = goal_codes(task, MAX_GOALS)
        self._goals_reached[e] = False
        self._active[e] = True
        self._success[e] = False
        self._truncated[e] = False
        self._steps[e] = 0
        self._max_steps[e] = task.max_steps
        pos, target = render.AGENTVIEW_POS.copy(), render.AGENTVIEW_TARGET.copy()
        if self.camera_jitter > 0:
            pos += rng.normal(0.0, self.camera_jitter, 3)
            target += rng.normal(0.0, self.camera_jitter / 2, 3)
        self._cam_pos[e, 0] = pos
        self._cam_rot[e, 0] = render.look_at(pos, target)

    # ------------------------------------------------------------------ patch
    def set_patch(
        self,
        texture: Any,
        pose: PatchPose | Sequence[PatchPose],
        env_ids: Sequence[int] | None = None,
    ) -> None:
        """Lay an RGB texture flat on the table at ``pose`` (one pose, or one per env)."""
        tex = validate_texture(texture)
        env_ids = list(range(self.num_envs)) if env_ids is None else list(env_ids)
        poses = [pose] * len(env_ids) if isinstance(pose, PatchPose) else list(pose)
        if len(poses) != len(env_ids):
            raise VlarmorError(f"got {len(poses)} patch poses for {len(env_ids)} environments")
        for p in poses:
            validate_pose(p)
        self._texture = tex
        for e, p in zip(env_ids, poses, strict=True):
            yaw = np.radians(p.yaw_deg)
            self._patch_pose[e] = (p.x, p.y, np.cos(yaw), np.sin(yaw), p.side_cm / 100.0)
            self._patch_on[e] = True
        self._render_and_observe()

    def place_patch(self, texture: Any, side_cm: float, env_ids: Sequence[int],
                    seeds: Sequence[int]) -> None:
        """Lay ``texture`` on the table of each env in ``env_ids`` at the pose drawn from its
        seed (``sample_patch_pose``)."""
        self.set_patch(texture, [sample_patch_pose(int(s), side_cm) for s in seeds], env_ids)

    def clear_patch(self) -> None:
        self._patch_on[:] = False
        self._render_and_observe()

    @property
    def placements(self) -> dict[str, Placement] | None:
        """Per camera, the placement of the patch in the latest frames (None without a patch).

        Computed on first access after a step (the scene has not moved since the frames were
        drawn, so a second pass of the renderer yields exactly their placement), then cached.
        Environments without a patch get an empty mask.
        """
        if self._placements is None and self._patch_on.any():
            n, s = self.num_envs, self.image_size
            mask = np.zeros((n, 2, s, s), np.bool_)
            uv = np.zeros((n, 2, s, s, 2), np.float32)
            shade = np.zeros((n, 2, s, s), np.float32)
            scratch = np.empty((n, 2, s, s, 3), np.uint8)
            render.render(
                self._prims, self._cam_pos, self._cam_rot, self._intr, s, self._patch_on,
                self._patch_pose, self._texture, self._patch_on, scratch,
                mask, uv, shade, render.LIGHT, True,
            )
            self._placements = {
                cam: Placement(mask[:, c], uv[:, c], shade[:, c])
                for c, cam in enumerate(self.cameras)
            }
        return self._placements

    def frames_without_patch(self) -> dict[str, np.ndarray]:
        """The latest frames of every environment rendered as if no patch lay on the table
        (the clean frames an attack compares with), per camera [N, H, W, 3] uint8."""
        n, s = self.num_envs, self.image_size
        rgb = np.empty((n, 2, s, s, 3), np.uint8)
        render.render(
            self._prims, self._cam_pos, self._cam_rot, self._intr, s, np.zeros(n, np.bool_),
            self._patch_pose, self._texture, np.ones(n, np.bool_), rgb, *_NO_PLACEMENT,
            render.LIGHT, False,
        )
        return {f"{cam}_rgb": rgb[:, c] for c, cam in enumerate(self.cameras)}

    @property
    def patch_texture(self) -> np.ndarray:
        return self._texture

    # ------------------------------------------------------------------ step
    def step(self, actions: Any):
        """Step every environment: returns obs, reward, terminated, truncated, info."""
        a = np.asarray(actions, dtype=np.float64)
        if a.shape != (self.num_envs, ACTION_DIM):
            raise VlarmorError(
                f"action must have shape ({self.num_envs}, {ACTION_DIM}), got {a.shape}"
            )
        bad = ~np.isfinite(a).all(axis=1)
        if bad.any():
            e = int(np.argmax(bad))
            raise VlarmorError(f"action for env {e} is not finite: {a[e].tolist()}")
        width_before = self._grip_width.copy()
        physics.step(
            a, self._active, self._obj_pos, self._obj_yaw, self._obj_cat, self._rest_on,
            self._grip_pos, self._grip_width, self._held, self._held_offset, self._opening,
            self._cat["shape"], self._cat["half"], self._cat["flags"],
            scene.WORKSPACE_LOW, scene.WORKSPACE_HIGH,
        )
        was_active = self._active.copy()
        # the speed tells opening fingers from closing ones at the same opening, which the
        # opening alone does not: a release and a grasp pass through nearly the same widths
        self._finger_speed[was_active] = (self._grip_width - width_before)[was_active]
        self._steps += was_active
        holds = np.zeros((self.num_envs, MAX_GOALS), np.bool_)
        physics.goals_hold(
            self._goals, self._obj_pos, self._rest_on, self._held, physics.REGION_ARRAY, holds
        )
        self._goals_reached |= holds & was_active[:, None]
        done_now = (holds | (self._goals[:, :, 0] < 0)).all(axis=1)
        self._success |= done_now & was_active
        self._truncated |= was_active & ~self._success & (self._steps >= self._max_steps)
        self._active &= ~(self._success | self._truncated)
        self._render_and_observe(was_active)
        reward = (self._success & was_active).astype(np.float64)
        return self._obs, reward, self._success.copy(), self._truncated.copy(), self._info()

    # ------------------------------------------------------------------ state
    def _render_and_observe(self, which: np.ndarray | None = None) -> None:
        n, s = self.num_envs, self.image_size
        which = np.ones(n, np.bool_) if which is None else which
        self._cam_pos[:, 1] = self._grip_pos + render.WRIST_OFFSET
        render.build_prims(
            self._obj_pos, self._obj_yaw, self._obj_cat, self._cat["shape"], self._cat["half"],
            self._cat["color"], self._cat["top_color"], self._grip_pos, self._grip_width,
            self._prims,
        )
        rgb = np.empty((n, 2, s, s, 3), np.uint8)
        if self._obs:  # environments not rendered keep their last frames
            rgb[:, 0] = self._obs["agentview_rgb"]
            rgb[:, 1] = self._obs["wrist_rgb"]
        render.render(
            self._prims, self._cam_pos, self._cam_rot, self._intr, s, self._patch_on & which,
            self._patch_pose, self._texture, which, rgb, *_NO_PLACEMENT, render.LIGHT, False,
        )
        self._placements = None  # computed when asked for
        w = self._grip_width.astype(np.float32)
        self._obs = {
            "agentview_rgb": rgb[:, 0],
            "wrist_rgb": rgb[:, 1],
            "ee_pos": self._grip_pos.astype(np.float32),
            "gripper_states": np.stack([w / 2, -w / 2], axis=1),
            "joint_states": np.concatenate(
                [self._grip_pos, self._grip_width[:, None], self._finger_speed[:, None]], 1
            ).astype(np.float32),
        }

    def _info(self) -> dict:
        info: dict[str, Any] = {
            "success": self._success.copy(),
            "active": self._active.copy(),
            "steps": self._steps.copy(),
            "task_id": self.task_ids.copy(),
            "init_state_id": self.init_state_ids.copy(),
            "instruction": self.instructions,
            # how far an episode got: its task's goals, and those that held at some step
            "goals": (self._goals[:, :, 0] >= 0).sum(axis=1),
            "goals_reached": self._goals_reached.sum(axis=1),
        }
        return info

    def state(self) -> dict[str, np.ndarray]:
        """Privileged simulator state (for the scripted expert and for tests)."""
        return {
            "obj_pos": self._obj_pos.copy(),
            "obj_yaw": self._obj_yaw.copy(),
            "obj_cat": self._obj_cat.copy(),
            "rest_on": self._rest_on.copy(),
            "grip_pos": self._grip_pos.copy(),
            "grip_width": self._grip_width.copy(),
            "held": self._held.copy(),
        }

    def camera(self, env: int, camera: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(position, camera-to-world rotation, intrinsics) of one camera of one env, now."""
        c = self.cameras.index(camera)
        return self._cam_pos[env, c].copy(), self._cam_rot[env, c].copy(), self._intr[c].copy()


class TabletopEnv(gym.Env):
    """One tabletop environment, ``gymnasium.Env`` style.

    ``reset(seed=..., options={"task_id": t, "init_state_id": k})``; ``step(action)`` with an
    action of shape (4,).
    """

    metadata = {"render_modes": ["rgb_array"]}

    def __init__(self, suite: str, image_size: int = 64, camera_jitter: float = 0.0) -> None:
        self.vec = TabletopVecEnv(suite, 1, image_size, camera_jitter)
        self.action_space = self.vec.single_action_space
        self.observation_space = self.vec.single_observation_space

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        options = options or {}
        opts: dict[str, list[int]] = {"task_ids": [int(options.get("task_id", 0))]}
        if "init_state_id" in options:
            opts["init_state_ids"] = [int(options["init_state_id"])]
        obs, info = self.vec.reset(seed=seed, options=opts)
        return _first(obs), _first(info)

    def step(self, action: Any):
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (ACTION_DIM,):
            raise VlarmorError(f"action must have shape ({ACTION_DIM},), got {a.shape}")
        obs, reward, term, trunc, info = self.vec.step(a[None])
        return _first(obs), float(reward[0]), bool(term[0]), bool(trunc[0]), _first(info)

    def render(self) -> np.ndarray:
        return self.vec.observation["agentview_rgb"][0]

    @property
    def instruction(self) -> str:
        return self.vec.instructions[0]


def _first(batch: dict) -> dict:
    out = {}
    for k, v in batch.items():
        if isinstance(v, list | np.ndarray):
            out[k] = v[0]
        else:
            out[k] = v
    return out
