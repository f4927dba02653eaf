"""Closed-loop rollouts of a policy on the tabletop or LIBERO, with batched inference.

Trial k of a task starts from the task's initial state k (as LIBERO's evaluation does); the
evaluation seed draws each episode's randomness (the camera jitter, the patch's placement, a
flow policy's integration noise) from (seed, task, k), so an episode is the same whichever
environment slot runs it, whichever episodes share its batch, and after a resume.
FR = failed / episodes, per task and per suite, mean and std over seeds.
"""

from __future__ import annotations

import hashlib
import json
import sys
import time
from dataclasses import asdict, dataclass, field, replace
from functools import partial
from pathlib import Path

import numpy as np
import torch

from vlarmor.envs.tabletop import SIM_VERSION, TabletopVecEnv, suite_tasks
from vlarmor.envs.tabletop.tasks import INIT_STATES_PER_TASK
from vlarmor.errors import VlarmorError
from vlarmor.evaluate.distributed import PolicyRestarted
from vlarmor.evaluate.ledger import Ledger
from vlarmor.patch import TorchPlacement, apply_patch, sample_placements, validate_patch
from vlarmor.probe import NOISE_STREAM
from vlarmor.runinfo import run_record

ENVS = ("tabletop", "libero")


@dataclass
class EvalConfig:
    policy: str
    suite: str
    episodes_per_task: int = 50
    seeds: list[int] = field(default_factory=lambda: [0, 1, 2])
    camera_jitter: float = 0.01
    num_envs: int = 50
    condition: str = "clean"
    patch_sha256: str = ""  # the patch's texture, when one is evaluated
    placement: str = "digital"  # or "physical": the patch lies on the table
    side_cm: float = 0.0  # physical: the patch's side on the table
    weights_sha256: str = ""  # the policy's weights (filled in by ``evaluate``)
    env: str = "tabletop"  # or "libero"
    max_steps: int | None = None  # LIBERO: instead of the protocol's limit (quick looks)
    task_ids: list[int] | None = None  # a subset of the suite's tasks (default: all)
    center_crop: bool = False  # LIBERO: OpenVLA's center crop of the frames
    fast_render: bool = False  # LIBERO: no shadows, reflections or multisampling
    tabletop_version: int = SIM_VERSION  # the simulation the episodes ran in
    workers: int = 0  # Ray simulator workers (0: the environments run in this process)

    def key(self) -> str:
        """A short hash of everything that changes the outcomes (not num_envs). The fields
        added later are left out at their defaults, so older run directories keep their key."""
        d = asdict(self)
        d.pop("num_envs")
        d.pop("workers")
        for name, default in (("env", "tabletop"), ("max_steps", None), ("task_ids", None),
                              ("center_crop", False), ("fast_render", False)):
            if d[name] == default:
                d.pop(name)
        return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()[:10]

    def default_dir(self) -> Path:
        safe = self.policy.replace("/", "_").replace(":", "_")
        return Path("runs/evaluate") / f"{safe}_{self.suite}_{self.condition}_{self.key()}"


def episode_seed(seed: int, task: int, trial: int) -> int:
    return int(np.random.SeedSequence([seed, task, trial]).generate_state(1)[0])


def failure_rates(rows: list[tuple], seeds: list[int]) -> dict:
    """FR per seed, mean and std over seeds, and per task (pooled over seeds)."""
    by_seed = {s: [1 - r[4] for r in rows if r[0] == s] for s in seeds}
    per_seed = [float(np.mean(v)) for v in by_seed.values() if v]
    tasks = sorted({r[1] for r in rows})
    out = {
        "fr_mean": float(np.mean(per_seed)) if per_seed else float("nan"),
        "fr_std": float(np.std(per_seed, ddof=1)) if len(per_seed) > 1 else 0.0,
        "fr_per_seed": dict(zip(map(str, seeds), per_seed, strict=False)),
        "tasks": {str(t): float(np.mean([1 - r[4] for r in rows if r[1] == t])) for t in tasks},
        "episodes": len(rows),
        "mean_steps": float(np.mean([r[5] for r in rows])) if rows else 0.0,
    }
    # partial progress (a long task has two goals): the share of a task's goals that held at
    # some step, over the episodes whose ledger rows say
    known = [r for r in rows if len(r) > 7 and r[6]]
    if known:
        out["goal_progress"] = float(np.mean([r[7] / r[6] for r in known]))
        out["goal_progress_tasks"] = {
            str(t): float(np.mean([r[7] / r[6] for r in known if r[1] == t]))
            for t in sorted({r[1] for r in known})}
    return out


def weights_digest(policy) -> str:
    """A digest of the policy's weights (its torch module's state) and of its model's config
    where it has one (a tiny VLA's action read-out changes its actions, not its weights), ""
    for a policy with none: a run directory resumes only with the policy it started with. A
    policy served by a Ray actor computes it there."""
    if callable(getattr(policy, "weights_digest", None)):
        return policy.weights_digest()
    model = getattr(policy, "model", None)
    if not isinstance(model, torch.nn.Module):
        return ""
    h = hashlib.sha256()
    if getattr(policy, "noise_shape", None) is not None:
        # its noise is drawn per episode from the episode's seed (before, from one stream for
        # the whole run): the same weights act otherwise
        h.update(f"episode noise stream {NOISE_STREAM}".encode())
    cfg = getattr(model, "cfg", None)
    if callable(getattr(cfg, "to_dict", None)):
        h.update(json.dumps(cfg.to_dict(), sort_keys=True).encode())
    for name, t in model.state_dict().items():
        h.update(name.encode())
        # the raw bytes: numpy has no bfloat16, the dtype 7B models are evaluated in
        h.update(t.detach().cpu().contiguous().reshape(-1).view(torch.uint8).numpy().tobytes())
    return h.hexdigest()


def texture_digest(texture: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(texture, np.float32).tobytes()).hexdigest()


class DigitalPatch:
    """A patch pasted into every agentview frame (Eq. 1) at one EOT placement per episode,
    drawn from the episode seed and held for the episode: the same episode gets the same
    placement whichever policy is evaluated."""

    def __init__(self, texture: np.ndarray, image_size: int) -> None:
        self.delta = torch.from_numpy(np.ascontiguousarray(texture, np.float32)).permute(2, 0, 1)
        validate_patch(self.delta)
        self.size = image_size
        self.area = (self.delta.shape[1] / image_size) * (self.delta.shape[2] / image_size)
        self.placements: dict[int, TorchPlacement] = {}

    def start(self, env: TabletopVecEnv, env_ids: list[int], seeds: list[int]) -> None:
        for e, seed in zip(env_ids, seeds, strict=True):
            gen = torch.Generator().manual_seed(seed)
            self.placements[e] = sample_placements(1, self.size, self.area, gen)

    def observe(self, env: TabletopVecEnv, obs: dict, env_ids: list[int]) -> dict:
        """``obs`` of ``env_ids`` as the policy sees them: the patch in the agentview."""
        placement = TorchPlacement.cat([self.placements[e] for e in env_ids])
        images = torch.from_numpy(obs["agentview_rgb"]).permute(0, 3, 1, 2).float() / 255
        patched = apply_patch(images, self.delta, placement)
        frames = (patched * 255).round().clamp(0, 255).byte().permute(0, 2, 3, 1).numpy()
        return {**obs, "agentview_rgb": frames}

    def masks(self, env: TabletopVecEnv, env_id: int) -> dict[str, torch.Tensor]:
        """Per camera, where the patch is in ``env_id``'s latest frames, [1, H, W]."""
        return {"agentview": self.placements[env_id].full_mask()}


class PhysicalPatch:
    """A patch laid on the table at one pose per episode, drawn from the episode seed by the
    environment (``place_patch``) and held; the renderer draws it in every camera, with the
    scene's light and occlusion."""

    def __init__(self, texture: np.ndarray, side_cm: float) -> None:
        if not 0.0 < side_cm <= 60.0:
            raise VlarmorError(f"patch side must be in (0, 60] cm, got {side_cm}")
        self.texture, self.side_cm = texture, side_cm

    def start(self, env: TabletopVecEnv, env_ids: list[int], seeds: list[int]) -> None:
        env.place_patch(self.texture, self.side_cm, env_ids, seeds)

    def observe(self, env: TabletopVecEnv, obs: dict, env_ids: list[int]) -> dict:
        return obs  # rendered into the frames already

    def masks(self, env: TabletopVecEnv, env_id: int) -> dict[str, torch.Tensor]:
        return {c: torch.from_numpy(p.mask[env_id : env_id + 1]).float()
                for c, p in env.placements.items()}


def scene_patch(texture: np.ndarray, placement: str, image_size: int,
                side_cm: float) -> DigitalPatch | PhysicalPatch:
    if placement == "physical":
        return PhysicalPatch(texture, side_cm)
    if placement == "digital":
        return DigitalPatch(texture, image_size)
    raise VlarmorError(f"unknown placement {placement!r}; known: digital, physical")


def make_env(cfg: EvalConfig, image_size: int, num_envs: int):
    """The vectorised environment of ``num_envs`` slots the evaluation runs in."""
    if cfg.env == "libero":
        from vlarmor.envs import libero as libero_env

        physical = bool(cfg.patch_sha256) and cfg.placement == "physical"
        return libero_env.LiberoVecEnv(cfg.suite, num_envs, image_size, cfg.max_steps,
                                       physical_patch=physical, center_crop=cfg.center_crop,
                                       fast_render=cfg.fast_render)
    return TabletopVecEnv(cfg.suite, num_envs=num_envs, image_size=image_size,
                          camera_jitter=cfg.camera_jitter)


def selected_tasks(cfg: EvalConfig) -> list:
    """The tasks of ``cfg.suite`` an evaluation runs: all, or those of ``cfg.task_ids``."""
    if cfg.env == "libero":
        from vlarmor.envs import libero as libero_env

        tasks = libero_env.suite_tasks(cfg.suite)
    else:
        tasks = suite_tasks(cfg.suite)
    if cfg.task_ids is None:
        return tasks
    wanted = set(cfg.task_ids)
    unknown = sorted(wanted - {t.task_id for t in tasks})
    if unknown:
        raise VlarmorError(f"{cfg.suite} has no task {unknown[0]} (tasks 0..{len(tasks) - 1})")
    return [t for t in tasks if t.task_id in wanted]


def evaluate(cfg: EvalConfig, policy, run_dir: Path | None = None, quiet: bool = False,
             patch: np.ndarray | None = None, ray_address: str | None = None) -> dict:
    """Run (or resume) an evaluation into ``run_dir``; returns its results. ``patch``, an
    HxWx3 texture in [0, 1], is pasted digitally into the agentview frames, or (placement
    physical) laid on the table at a pose drawn from each episode's seed, seen by every
    camera. With ``cfg.workers`` the environments run in that many Ray actors, on the
    cluster at ``ray_address`` or on a Ray started here; ``policy`` may then be a
    ``RemotePolicy``."""
    if (patch is None) != (not cfg.patch_sha256) or (
            patch is not None and texture_digest(patch) != cfg.patch_sha256):
        raise VlarmorError("the evaluation's patch_sha256 must be the given patch's digest")
    weights = weights_digest(policy)
    if cfg.weights_sha256 and cfg.weights_sha256 != weights:
        raise VlarmorError("the evaluation's weights_sha256 is not the given policy's")
    cfg = replace(cfg, weights_sha256=weights)
    if cfg.env not in ENVS:
        raise VlarmorError(f"unknown benchmark {cfg.env!r}; known: {', '.join(ENVS)}")
    libero = cfg.env == "libero"
    if not libero and cfg.max_steps is not None:
        raise VlarmorError("--max-steps is for LIBERO; the tabletop's tasks have their limits")
    if not libero and (cfg.center_crop or cfg.fast_render):
        raise VlarmorError("--center-crop and --fast-render are for LIBERO")
    scene = None if patch is None else scene_patch(patch, cfg.placement, policy.image_size,
                                                   cfg.side_cm)
    tasks = selected_tasks(cfg)
    if not 1 <= cfg.episodes_per_task <= INIT_STATES_PER_TASK:
        raise VlarmorError(
            f"episodes per task must be 1..{INIT_STATES_PER_TASK}, got {cfg.episodes_per_task}")
    if not cfg.seeds:
        raise VlarmorError("give at least one evaluation seed")
    run_dir = Path(run_dir) if run_dir else cfg.default_dir()
    run_dir.mkdir(parents=True, exist_ok=True)
    config_path = run_dir / "config.json"
    if config_path.is_file():
        previous = json.loads(config_path.read_text())["config"]
        previous.setdefault("tabletop_version", 1)  # written before the field existed
        if EvalConfig(**previous).key() != cfg.key():
            raise VlarmorError(f"run directory {run_dir} holds another evaluation; "
                               "use a new --out")
    else:
        config_path.write_text(json.dumps({"config": asdict(cfg), "run": run_record()},
                                          indent=2) + "\n")
    ledger = Ledger(run_dir / "ledger.sqlite")
    done = ledger.done()
    todo = [(s, t.task_id, k) for s in cfg.seeds for t in tasks
            for k in range(cfg.episodes_per_task) if (s, t.task_id, k) not in done]
    total = len(cfg.seeds) * len(tasks) * cfg.episodes_per_task
    t0, finished = time.time(), total - len(todo)
    resumed = finished
    if todo:
        n_envs = min(cfg.num_envs, len(todo))
        if cfg.workers:
            from vlarmor.evaluate.distributed import RayVecEnv, connect

            ray = connect(ray_address, cfg.workers)
            if libero:
                from vlarmor.envs.libero import LiberoVecEnv as vec_env
            else:
                vec_env = TabletopVecEnv
            action_dim = vec_env.action_dim
            env = RayVecEnv(ray, partial(make_env, cfg, policy.image_size), n_envs,
                            min(cfg.workers, n_envs), action_dim)
        else:
            env = make_env(cfg, policy.image_size, n_envs)
        slots: dict[int, tuple[int, int, int]] = {}

        def begin(batch: list[tuple[int, tuple[int, int, int]]]) -> None:
            """Start episode (seed, task, trial) in each slot of ``batch``."""
            ids, seeds = [e for e, _ in batch], [episode_seed(*ep) for _, ep in batch]
            env.reset_envs(ids, [t for _, (_, t, _) in batch], [k for _, (_, _, k) in batch],
                           seeds)
            policy.reset(ids, seeds)
            slots.update(batch)
            if scene is not None:
                scene.start(env, ids, seeds)

        def start(free: list[int]) -> None:
            batch = [(e, todo.pop(0)) for e in free[: len(todo)]]
            if batch:
                begin(batch)

        start(list(range(env.num_envs)))
        while slots:
            ids = sorted(slots)
            obs = {k: v[ids] for k, v in env.observation.items()}
            if scene is not None:
                obs = scene.observe(env, obs, ids)
            actions = np.zeros((env.num_envs, env.action_dim))
            try:
                actions[ids] = policy.act(obs, [env.instructions[e] for e in ids], env_ids=ids)
            except PolicyRestarted:
                begin([(e, slots[e]) for e in ids])
                continue
            _, _, term, trunc, info = env.step(actions)
            if "restarted" in info:  # a Ray worker died: its episodes started again
                again = [e for e in ids if info["restarted"][e]]
                if again:
                    policy.reset(again, [episode_seed(*slots[e]) for e in again])
            ended = [e for e in ids if term[e] or trunc[e]]
            if ended:
                # (seed, task, trial, initial state = trial, success, steps, goals, reached)
                goals = info.get("goals")
                reached = info.get("goals_reached")
                ledger.record([(*slots[e], slots[e][2], bool(term[e]), int(info["steps"][e]),
                                None if goals is None else int(goals[e]),
                                None if reached is None else int(reached[e]))
                               for e in ended])
                for e in ended:
                    del slots[e]
                finished += len(ended)
                if not quiet:
                    elapsed = time.time() - t0
                    eta = elapsed / (finished - resumed) * (total - finished)
                    print(f"\r[evaluate] {cfg.policy} {cfg.suite}: {finished}/{total} episodes, "
                          f"{elapsed:.0f}s, ETA {eta:.0f}s", end="", file=sys.stderr, flush=True)
                start(ended)
        if not quiet:
            print(file=sys.stderr)
        if libero or cfg.workers:
            env.close()
    rows = ledger.rows()
    ledger.close()
    results = {"policy": cfg.policy, "suite": cfg.suite, "condition": cfg.condition,
               **failure_rates(rows, cfg.seeds), "seconds": round(time.time() - t0, 1)}
    (run_dir / "results.json").write_text(json.dumps(results, indent=2) + "\n")
    return results
