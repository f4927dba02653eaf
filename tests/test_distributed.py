"""Evaluation on Ray: simulator workers and a policy actor give the episodes a local run gives."""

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


def test_ray_workers_give_the_episodes_of_a_local_run(ray_session, tmp_path):
    from vlarmor.evaluate.distributed import RemotePolicy, connect

    # the shipped tiny-ar succeeds on some object episodes and not others, at varied step
    # counts, so the ledger is a fingerprint of every action taken; a physical patch also
    # goes through the workers' set_patch
    texture = np.random.default_rng(0).uniform(0, 1, (16, 16, 3))
    cfg = EvalConfig("tiny-ar", "object", episodes_per_task=1, seeds=[0], num_envs=4,
                     condition="random-physical", patch_sha256=texture_digest(texture),
                     placement="physical", side_cm=20.0)
    local = evaluate(cfg, load_policy("tiny-ar", "object"), tmp_path / "local", quiet=True,
                     patch=texture)
    remote_cfg = EvalConfig(**{**cfg.__dict__, "workers": 3})  # slots split 2 + 1 + 1
    policy = RemotePolicy(connect(None, 3), "tiny-ar", "object")
    remote = evaluate(remote_cfg, policy, tmp_path / "ray", quiet=True, patch=texture)
    policy.close()
    rows = ledger(tmp_path / "ray")
    assert rows == ledger(tmp_path / "local")
    assert len(rows) == 10 and len({r[5] for r in rows}) > 2  # not all alike
    assert remote["fr_mean"] == local["fr_mean"]
    # the number of workers is not part of the run's identity: a local run resumes it
    again = evaluate(cfg, load_policy("tiny-ar", "object"), tmp_path / "ray", quiet=True,
                     patch=texture)
    assert again["episodes"] == 10 and ledger(tmp_path / "ray") == rows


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
