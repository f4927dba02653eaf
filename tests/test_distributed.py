"""Evaluation on Ray: simulator workers and a policy actor give the episodes a local run gives,
also when one of them is killed mid-run."""

import sqlite3

import numpy as np
import pytest

from vlarmor.evaluate import EvalConfig, evaluate
from vlarmor.evaluate.rollout import texture_digest
from vlarmor.policies import load_policy

ray = pytest.importorskip("ray")


@pytest.fixture(scope="module")
def ray_session():
    yield
    ray.shutdown()


def ledger(run_dir):
    with sqlite3.connect(run_dir / "ledger.sqlite") as db:
        return sorted(db.execute("SELECT * FROM episodes"))


@pytest.fixture(scope="module")
def local_run(tmp_path_factory):
    """A local run of 10 tabletop episodes with a physical patch: the shipped tiny-ar succeeds
    on some and not others, at varied step counts, so the ledger is a fingerprint of every
    action taken, and the patch goes through the workers' ``place_patch``."""
    texture = np.random.default_rng(0).uniform(0, 1, (16, 16, 3))
    cfg = EvalConfig("tiny-ar", "object", episodes_per_task=1, seeds=[0], num_envs=4,
                     condition="random-physical", patch_sha256=texture_digest(texture),
                     placement="physical", side_cm=20.0)
    run_dir = tmp_path_factory.mktemp("local")
    result = evaluate(cfg, load_policy("tiny-ar", "object"), run_dir, quiet=True,
                      patch=texture)
    rows = ledger(run_dir)
    assert len(rows) == 10 and len({r[5] for r in rows}) > 2  # not all alike
    return cfg, texture, result, rows


def test_ray_workers_give_the_episodes_of_a_local_run(ray_session, local_run, tmp_path):
    from vlarmor.evaluate.distributed import RemotePolicy, connect

    cfg, texture, local, local_rows = local_run
    remote_cfg = EvalConfig(**{**cfg.__dict__, "workers": 3})  # slots split 2 + 1 + 1
    policy = RemotePolicy(connect(None, 3), "tiny-ar", "object")
    remote = evaluate(remote_cfg, policy, tmp_path / "ray", quiet=True, patch=texture)
    policy.close()
    rows = ledger(tmp_path / "ray")
    assert rows == local_rows
    assert remote["fr_mean"] == local["fr_mean"]
    # the number of workers is not part of the run's identity: a local run resumes it
    again = evaluate(cfg, load_policy("tiny-ar", "object"), tmp_path / "ray", quiet=True,
                     patch=texture)
    assert again["episodes"] == 10 and ledger(tmp_path / "ray") == rows


def ledger_on_two_workers(cfg, texture, run_dir):
    from vlarmor.evaluate import distributed

    policy = distributed.RemotePolicy(distributed.connect(None, 2), "tiny-ar", "object")
    evaluate(EvalConfig(**{**cfg.__dict__, "workers": 2}), policy, run_dir, quiet=True,
             patch=texture)
    policy.close()
    return ledger(run_dir)


def test_a_worker_killed_mid_run_loses_no_episode(ray_session, local_run, tmp_path,
                                                  monkeypatch, capsys):
    from vlarmor.evaluate import distributed

    cfg, texture, _, local_rows = local_run
    step, calls = distributed.RayVecEnv.step, []

    def step_killing_worker_1(self, actions):
        calls.append(1)
        if len(calls) in (20, 45):  # mid-episode, twice (its replacement too)
            ray.kill(self.workers[1])
        return step(self, actions)

    monkeypatch.setattr(distributed.RayVecEnv, "step", step_killing_worker_1)
    rows = ledger_on_two_workers(cfg, texture, tmp_path / "ray")
    assert capsys.readouterr().err.count("simulator worker 1 died") == 2
    assert rows == local_rows  # none lost, none twice, none changed


def test_a_policy_actor_killed_mid_run_loses_no_episode(ray_session, local_run, tmp_path,
                                                        monkeypatch, capsys):
    from vlarmor.evaluate import distributed

    cfg, texture, _, local_rows = local_run
    act, calls = distributed.RemotePolicy.act, []

    def act_killing_the_server(self, obs, instructions, env_ids):
        calls.append(1)
        if len(calls) == 30:  # mid-episode
            ray.kill(self.server)
        return act(self, obs, instructions, env_ids)

    monkeypatch.setattr(distributed.RemotePolicy, "act", act_killing_the_server)
    rows = ledger_on_two_workers(cfg, texture, tmp_path / "ray")
    assert capsys.readouterr().err.count("the policy actor died") == 1
    assert rows == local_rows


def test_a_ray_address_without_workers_is_refused(capsys):
    from vlarmor.cli import main

    assert main(["evaluate", "--policy", "tiny-ar", "--suite", "object",
                 "--ray-address", "auto"]) != 0
    assert "--ray-address is for --workers" in capsys.readouterr().err


def test_a_cluster_too_small_for_the_workers_is_refused(monkeypatch):
    from vlarmor.errors import VlarmorError
    from vlarmor.evaluate import distributed

    class TwoCpuCluster:
        def is_initialized(self):
            return True

        def cluster_resources(self):
            return {"CPU": 2.0}

    monkeypatch.setattr(distributed, "require_ray", TwoCpuCluster)
    assert distributed.connect("ray://head:10001", 1) is not None
    with pytest.raises(VlarmorError, match="2 CPUs; 2 simulator workers"):
        distributed.connect("ray://head:10001", 2)
