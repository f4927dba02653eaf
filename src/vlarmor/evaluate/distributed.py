"""Evaluation fanned out over Ray: the simulators in CPU worker actors, the policy batched on an
actor of its own (given a GPU where the cluster has one).

The driver keeps the evaluation loop of ``rollout.evaluate`` and its ledger unchanged; only the
environment and the policy it talks to are remote. ``RayVecEnv`` splits the environment slots
over the workers (slot i lives in worker i // slots_per_worker) and steps them all at once;
``RemotePolicy`` sends every step's observations of all workers to the policy actor in one
batch. An episode's outcome depends only on its seed, task and initial state, and the driver
hands slots out exactly as a local run does, so a run gives the episodes a local run gives
and resumes from the same ledger.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence

import numpy as np

from vlarmor.errors import VlarmorError


def require_ray():
    try:
        import ray
    except ImportError:
        raise VlarmorError("--workers needs Ray: pip install 'vlarmor[distributed]'") from None
    return ray


def connect(address: str | None, workers: int):
    """Join the cluster at ``address``, or start Ray on this machine. Each simulator worker
    and the policy actor take one CPU; a cluster with fewer CPUs than that would queue the
    actors forever, so it is refused. A local start counts at least as many CPUs as it needs
    (the actors then share the cores)."""
    ray = require_ray()
    if not ray.is_initialized():
        if address:
            ray.init(address=address, log_to_driver=False)
        else:
            ray.init(num_cpus=max(os.cpu_count() or 1, workers + 1), log_to_driver=False,
                     include_dashboard=False)
    cpus = ray.cluster_resources().get("CPU", 0)
    if cpus < workers + 1:
        raise VlarmorError(f"the Ray cluster has {cpus:g} CPUs; {workers} simulator workers "
                           "and the policy actor need one each")
    return ray


class SimWorker:
    """One Ray actor: a vectorised environment of some of the evaluation's slots."""

    def __init__(self, make_env: Callable[[int], object], num_envs: int) -> None:
        self.env = make_env(num_envs)

    def reset_envs(self, env_ids, task_ids, init_state_ids, seeds):
        self.env.reset_envs(env_ids, task_ids, init_state_ids, seeds)
        return self.env.observation, list(self.env.instructions)

    def step(self, actions: np.ndarray):
        obs, _, term, trunc, info = self.env.step(actions)
        return obs, term, trunc, info["steps"]

    def place_patch(self, texture, side_cm, env_ids, seeds):
        self.env.place_patch(texture, side_cm, env_ids, seeds)
        return self.env.observation

    def close(self) -> None:
        if hasattr(self.env, "close"):
            self.env.close()


class RayVecEnv:
    """The vectorised-environment interface of ``TabletopVecEnv`` and ``LiberoVecEnv``
    (``reset_envs``, ``observation``, ``instructions``, ``step``, ``place_patch``) over
    ``workers`` simulator actors."""

    def __init__(self, ray, make_env: Callable[[int], object], num_envs: int, workers: int,
                 action_dim: int) -> None:
        if not 1 <= workers <= num_envs:
            raise VlarmorError(f"--workers must be 1..{num_envs} (the environments run side "
                               f"by side), got {workers}")
        self.ray, self.num_envs, self.action_dim = ray, num_envs, action_dim
        sizes = [num_envs // workers + (w < num_envs % workers) for w in range(workers)]
        self.starts = np.cumsum([0, *sizes])
        actor = ray.remote(num_cpus=1)(SimWorker)
        self.workers = [actor.remote(make_env, n) for n in sizes]
        self.instructions = [""] * num_envs
        self._obs: list[dict] = [{} for _ in sizes]  # each worker's latest observation
        self.observation: dict[str, np.ndarray] = {}

    def _select(self, env_ids: Sequence[int], *columns: Sequence) -> dict[int, list[tuple]]:
        """{worker: [(the slot's index in that worker, *its column values)]}."""
        out: dict[int, list[tuple]] = {}
        for e, *rest in zip(env_ids, *columns, strict=True):
            w = int(np.searchsorted(self.starts, e, side="right") - 1)
            out.setdefault(w, []).append((int(e - self.starts[w]), *rest))
        return out

    def _gather(self) -> None:
        """All slots' observation from the workers', once per update (not per read)."""
        if all(self._obs):
            self.observation = {k: np.concatenate([o[k] for o in self._obs])
                                for k in self._obs[0]}

    def reset_envs(self, env_ids, task_ids, init_state_ids, seeds) -> None:
        groups = self._select(env_ids, task_ids, init_state_ids, seeds)
        calls = {w: self.workers[w].reset_envs.remote(*map(list, zip(*rows, strict=True)))
                 for w, rows in groups.items()}
        for w, (obs, instructions) in zip(calls, self.ray.get(list(calls.values())),
                                          strict=True):
            self._obs[w] = obs
            self.instructions[self.starts[w]:self.starts[w + 1]] = instructions
        self._gather()

    def step(self, actions: np.ndarray):
        actions = np.asarray(actions, np.float64)
        if actions.shape != (self.num_envs, self.action_dim):
            raise VlarmorError(f"actions must have shape ({self.num_envs}, {self.action_dim}), "
                               f"got {actions.shape}")
        parts = self.ray.get([w.step.remote(actions[a:b]) for w, a, b in
                              zip(self.workers, self.starts[:-1], self.starts[1:], strict=True)])
        self._obs = [p[0] for p in parts]
        self._gather()
        term, trunc, steps = (np.concatenate([p[i] for p in parts]) for i in (1, 2, 3))
        return self.observation, np.zeros(self.num_envs), term, trunc, {"steps": steps}

    def place_patch(self, texture, side_cm: float, env_ids, seeds) -> None:
        groups = self._select(env_ids, seeds)
        calls = {w: self.workers[w].place_patch.remote(texture, side_cm, [i for i, _ in rows],
                                                       [s for _, s in rows])
                 for w, rows in groups.items()}
        for w, obs in zip(calls, self.ray.get(list(calls.values())), strict=True):
            self._obs[w] = obs
        self._gather()

    def close(self) -> None:
        self.ray.get([w.close.remote() for w in self.workers])
        for w in self.workers:
            self.ray.kill(w)


class PolicyServer:
    """The Ray actor that holds the policy and acts for every simulator worker at once."""

    def __init__(self, spec: str, suite: str) -> None:
        from vlarmor.policies import load_policy

        self.policy = load_policy(spec, suite)

    def image_size(self) -> int:
        return self.policy.image_size

    def weights_digest(self) -> str:
        from vlarmor.evaluate.rollout import weights_digest

        return weights_digest(self.policy)

    def reset(self, env_ids: list[int]) -> None:
        self.policy.reset(env_ids)

    def act(self, obs: dict, instructions: list[str], env_ids: list[int]) -> np.ndarray:
        return self.policy.act(obs, instructions, env_ids=env_ids)


class RemotePolicy:
    """The part of a policy the evaluation loop uses (``act``, ``reset``, ``image_size``),
    served by a ``PolicyServer`` actor; on a cluster with a GPU the actor takes one."""

    def __init__(self, ray, spec: str, suite: str) -> None:
        self.ray, self.name = ray, spec
        gpus = 1 if ray.cluster_resources().get("GPU", 0) >= 1 else 0
        self.server = ray.remote(num_cpus=1, num_gpus=gpus)(PolicyServer).remote(spec, suite)
        self.image_size = ray.get(self.server.image_size.remote())

    def weights_digest(self) -> str:
        return self.ray.get(self.server.weights_digest.remote())

    def reset(self, env_ids: list[int]) -> None:
        self.ray.get(self.server.reset.remote(list(env_ids)))

    def act(self, obs: dict, instructions: list[str], env_ids: list[int]) -> np.ndarray:
        return self.ray.get(self.server.act.remote(obs, instructions, list(env_ids)))

    def close(self) -> None:
        self.ray.kill(self.server)
