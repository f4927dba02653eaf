"""Evaluation fanned out over Ray: the simulators in CPU worker actors, the policy batched on an
actor of its own (given a GPU where the cluster has one).

The driver keeps the evaluation loop of ``rollout.evaluate`` and its ledger unchanged; only the
environment and the policy it talks to are remote. ``RayVecEnv`` splits the environment slots
over the workers (slot i lives in worker i // slots_per_worker) and steps them all at once;
``RemotePolicy`` sends every step's observations of all workers to the policy actor in one
batch. An episode's outcome depends only on its seed, task and initial state, and the driver
hands slots out exactly as a local run does, so a run gives the episodes a local run gives
and resumes from the same ledger. A worker that dies mid-run is replaced, and the episodes it
held start again from their beginning (the same episodes, so none is lost or changed).
"""

from __future__ import annotations

import os
import sys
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
        # The actor holds one CPU; without a GPU, Mesa's software rasteriser (LIBERO's EGL
        # rendering) would start a thread per core of the machine in every worker.
        os.environ.setdefault("LP_NUM_THREADS", "1")
        self.env = make_env(num_envs)

    def reset_envs(self, env_ids, task_ids, init_state_ids, seeds):
        self.env.reset_envs(env_ids, task_ids, init_state_ids, seeds)
        return self.env.observation, list(self.env.instructions)

    def step(self, actions: np.ndarray):
        obs, _, term, trunc, info = self.env.step(actions)
        return obs, term, trunc, {k: info[k] for k in PROGRESS if k in info}

    def place_patch(self, texture, side_cm, env_ids, seeds):
        self.env.place_patch(texture, side_cm, env_ids, seeds)
        return self.env.observation

    def close(self) -> None:
        if hasattr(self.env, "close"):
            self.env.close()


# what a worker's step reports per slot besides the outcome (LIBERO has no goal counts)
PROGRESS = ("steps", "goals", "goals_reached")
MAX_REPLACEMENTS = 3  # per worker and run: a worker that keeps dying is a bug, not bad luck


class RayVecEnv:
    """The vectorised-environment interface of ``TabletopVecEnv`` and ``LiberoVecEnv``
    (``reset_envs``, ``observation``, ``instructions``, ``step``, ``place_patch``) over
    ``workers`` simulator actors.

    A worker that dies is replaced by a new actor, which repeats the resets and patch
    placements of the worker's slots since their episodes began; ``step``'s
    ``info["restarted"]`` marks those slots, whose episodes start again."""

    def __init__(self, ray, make_env: Callable[[int], object], num_envs: int, workers: int,
                 action_dim: int) -> None:
        if not 1 <= workers <= num_envs:
            raise VlarmorError(f"--workers must be 1..{num_envs} (the environments run side "
                               f"by side), got {workers}")
        self.ray, self.num_envs, self.action_dim = ray, num_envs, action_dim
        sizes = [num_envs // workers + (w < num_envs % workers) for w in range(workers)]
        self.starts = np.cumsum([0, *sizes])
        self._actor = ray.remote(num_cpus=1)(SimWorker)
        self._make_env = make_env
        self.workers = [self._actor.remote(make_env, n) for n in sizes]
        self.replacements = [0] * workers
        # per worker, what its slots' state follows from: {slot: (task, init state, seed)}
        # of their last reset, and {slot: (texture, side_cm, seed)} of a patch placed since
        self._resets: list[dict[int, tuple]] = [{} for _ in sizes]
        self._patches: list[dict[int, tuple]] = [{} for _ in sizes]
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

    def _results(self, calls: dict[int, object]) -> dict[int, object]:
        """{worker: its call's result}, or None for a worker that died (it is replaced)."""
        out = {}
        for w, ref in calls.items():
            try:
                out[w] = self.ray.get(ref)
            except self.ray.exceptions.RayActorError:
                self._replace(w)
                out[w] = None
        return out

    def _replace(self, w: int) -> None:
        """A new actor for worker ``w``, its slots brought back to the start of their
        episodes (an episode depends only on its seed, task and initial state)."""
        self.replacements[w] += 1
        if self.replacements[w] > MAX_REPLACEMENTS:
            raise VlarmorError(f"simulator worker {w} died {self.replacements[w]} times; the "
                               "same command resumes the run from its ledger")
        print(f"\n[evaluate] simulator worker {w} died; it is replaced and its episodes start "
              "again", file=sys.stderr, flush=True)
        self.ray.kill(self.workers[w])
        self.workers[w] = self._actor.remote(self._make_env,
                                             int(self.starts[w + 1] - self.starts[w]))
        resets, patches = self._resets[w], self._patches[w]
        try:
            if resets:
                slots = sorted(resets)
                self._obs[w], instructions = self.ray.get(self.workers[w].reset_envs.remote(
                    slots, *map(list, zip(*(resets[i] for i in slots), strict=True))))
                self.instructions[self.starts[w]:self.starts[w + 1]] = instructions
            for i, (texture, side_cm, seed) in sorted(patches.items()):
                self._obs[w] = self.ray.get(self.workers[w].place_patch.remote(
                    texture, side_cm, [i], [seed]))
        except self.ray.exceptions.RayActorError:
            self._replace(w)

    def reset_envs(self, env_ids, task_ids, init_state_ids, seeds) -> None:
        groups = self._select(env_ids, task_ids, init_state_ids, seeds)
        for w, rows in groups.items():
            for i, *reset in rows:
                self._resets[w][i] = tuple(reset)
                self._patches[w].pop(i, None)
        calls = {w: self.workers[w].reset_envs.remote(*map(list, zip(*rows, strict=True)))
                 for w, rows in groups.items()}
        for w, result in self._results(calls).items():
            if result is not None:  # else the replacement has made these resets
                self._obs[w] = result[0]
                self.instructions[self.starts[w]:self.starts[w + 1]] = result[1]
        self._gather()

    def step(self, actions: np.ndarray):
        actions = np.asarray(actions, np.float64)
        if actions.shape != (self.num_envs, self.action_dim):
            raise VlarmorError(f"actions must have shape ({self.num_envs}, {self.action_dim}), "
                               f"got {actions.shape}")
        calls = {w: worker.step.remote(actions[a:b]) for w, (worker, a, b) in
                 enumerate(zip(self.workers, self.starts[:-1], self.starts[1:], strict=True))}
        term, trunc = np.zeros(self.num_envs, bool), np.zeros(self.num_envs, bool)
        info = {"restarted": np.zeros(self.num_envs, bool)}
        for w, result in self._results(calls).items():
            a, b = self.starts[w], self.starts[w + 1]
            if result is None:
                info["restarted"][a:b] = True
                continue
            self._obs[w] = result[0]
            term[a:b], trunc[a:b] = result[1:3]
            for k, v in result[3].items():
                info.setdefault(k, np.zeros(self.num_envs, int))[a:b] = v
        self._gather()
        return self.observation, np.zeros(self.num_envs), term, trunc, info

    def place_patch(self, texture, side_cm: float, env_ids, seeds) -> None:
        groups = self._select(env_ids, seeds)
        for w, rows in groups.items():
            for i, seed in rows:
                self._patches[w][i] = (texture, side_cm, seed)
        calls = {w: self.workers[w].place_patch.remote(texture, side_cm, [i for i, _ in rows],
                                                       [s for _, s in rows])
                 for w, rows in groups.items()}
        for w, obs in self._results(calls).items():
            if obs is not None:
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

    def reset(self, env_ids: list[int], seeds: list[int] | None = None) -> None:
        self.policy.reset(env_ids, seeds)

    def act(self, obs: dict, instructions: list[str], env_ids: list[int]) -> np.ndarray:
        return self.policy.act(obs, instructions, env_ids=env_ids)


class PolicyRestarted(Exception):
    """The policy's actor died and was replaced: what it kept per episode (a chunk of actions
    not yet executed) is gone, so the episodes under way start again."""


class RemotePolicy:
    """The part of a policy the evaluation loop uses (``act``, ``reset``, ``image_size``),
    served by a ``PolicyServer`` actor; on a cluster with a GPU the actor takes one. An actor
    that dies is replaced, and the next ``act`` raises ``PolicyRestarted``."""

    def __init__(self, ray, spec: str, suite: str) -> None:
        self.ray, self.name, self.suite = ray, spec, suite
        self.replacements, self._lost = 0, False
        self.server = self._start()
        self.image_size = ray.get(self.server.image_size.remote())

    def _start(self):
        gpus = 1 if self.ray.cluster_resources().get("GPU", 0) >= 1 else 0
        return self.ray.remote(num_cpus=1, num_gpus=gpus)(PolicyServer).remote(self.name,
                                                                                self.suite)

    def _call(self, method: str, *args):
        try:
            return self.ray.get(getattr(self.server, method).remote(*args))
        except self.ray.exceptions.RayActorError:
            self.replacements += 1
            if self.replacements > MAX_REPLACEMENTS:
                raise VlarmorError(f"the policy actor died {self.replacements} times; the "
                                   "same command resumes the run from its ledger") from None
            print("\n[evaluate] the policy actor died; it is replaced and the episodes under "
                  "way start again", file=sys.stderr, flush=True)
            self.ray.kill(self.server)
            self.server, self._lost = self._start(), True
            return self._call(method, *args)

    def weights_digest(self) -> str:
        return self._call("weights_digest")

    def reset(self, env_ids: list[int], seeds: list[int] | None = None) -> None:
        self._call("reset", list(env_ids), None if seeds is None else list(seeds))

    def act(self, obs: dict, instructions: list[str], env_ids: list[int]) -> np.ndarray:
        actions = self._call("act", obs, instructions, list(env_ids))
        if self._lost:
            self._lost = False
            raise PolicyRestarted
        return actions

    def close(self) -> None:
        self.ray.kill(self.server)
