"""Closed-loop evaluation: FR bookkeeping, the ledger, and resuming after SIGKILL."""

import json
import os
import signal
import sqlite3
import subprocess
import sys
import time

import pytest
import torch

from vlarmor.envs.tabletop import SUITES, suite_tasks
from vlarmor.errors import VlarmorError
from vlarmor.evaluate import EvalConfig, evaluate, failure_rates
from vlarmor.evaluate.ledger import Ledger
from vlarmor.evaluate.rollout import selected_tasks
from vlarmor.policies import load_policy
from vlarmor.policies.tiny import TinyConfig, TinyVLA, save_checkpoint
from vlarmor.policies.tiny.tokenizer import build_vocab


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    torch.manual_seed(0)
    vocab = build_vocab([t.instruction for s in SUITES for t in suite_tasks(s)])
    path = tmp_path_factory.mktemp("ckpt") / "oft"
    save_checkpoint(TinyVLA(TinyConfig.defaults("oft", vocab)), path)
    return path


def test_failure_rates():
    # (seed, task, episode, init, success, steps)
    rows = [(0, 0, 0, 0, 1, 5), (0, 1, 0, 0, 0, 9), (1, 0, 0, 0, 0, 9), (1, 1, 0, 0, 0, 9)]
    fr = failure_rates(rows, [0, 1])
    assert fr["fr_per_seed"] == {"0": 0.5, "1": 1.0}
    assert fr["fr_mean"] == 0.75
    assert fr["fr_std"] == pytest.approx(0.35355, abs=1e-4)
    assert fr["tasks"] == {"0": 0.5, "1": 1.0}
    assert fr["episodes"] == 4
    assert "goal_progress" not in fr  # rows without goal counts (LIBERO, older ledgers)
    # with the task's goals and those reached: two of two, one of two, none of two (x2)
    rows = [(*r, 2, k) for r, k in zip(rows, (2, 1, 0, 0), strict=True)]
    fr = failure_rates(rows, [0, 1])
    assert fr["goal_progress"] == 0.375
    assert fr["goal_progress_tasks"] == {"0": 0.5, "1": 0.25}


def test_a_ledger_from_before_the_goal_columns_gains_them_and_keeps_its_rows(tmp_path):
    path = tmp_path / "ledger.sqlite"
    with sqlite3.connect(path) as db:
        db.execute("CREATE TABLE episodes (seed INTEGER NOT NULL, task_id INTEGER NOT NULL, "
                   "episode INTEGER NOT NULL, init_state_id INTEGER NOT NULL, "
                   "success INTEGER NOT NULL, steps INTEGER NOT NULL, "
                   "PRIMARY KEY (seed, task_id, episode))")
        db.execute("INSERT INTO episodes VALUES (0, 0, 0, 0, 1, 7)")
    ledger = Ledger(path)
    ledger.record([(0, 0, 0, 0, False, 9, 1, 0), (0, 0, 1, 1, True, 5, 2, 2)])
    assert ledger.rows() == [(0, 0, 0, 0, 1, 7, None, None), (0, 0, 1, 1, 1, 5, 2, 2)]
    ledger.close()


def test_an_evaluation_runs_the_tasks_asked_for_and_names_an_unknown_one():
    cfg = EvalConfig("tiny-oft", "goal", task_ids=[7, 2])
    assert [t.task_id for t in selected_tasks(cfg)] == [2, 7]  # the suite's order
    assert len(selected_tasks(EvalConfig("tiny-oft", "goal"))) == 10
    with pytest.raises(VlarmorError, match="goal has no task 12"):
        selected_tasks(EvalConfig("tiny-oft", "goal", task_ids=[3, 12]))


def test_evaluation_writes_a_run_directory(checkpoint, tmp_path):
    spec = f"tiny-oft:{checkpoint}"
    cfg = EvalConfig(spec, "goal", episodes_per_task=1, seeds=[0], num_envs=10)
    r = evaluate(cfg, load_policy(spec), tmp_path / "run", quiet=True)
    assert r["episodes"] == 10 and 0.0 <= r["fr_mean"] <= 1.0
    # goal's tasks have one goal each: reaching it is succeeding
    assert r["goal_progress"] == pytest.approx(1 - r["fr_mean"])
    saved = json.loads((tmp_path / "run" / "config.json").read_text())
    assert saved["config"]["suite"] == "goal" and "commit" in saved["run"]
    assert (tmp_path / "run" / "results.json").is_file()
    other = EvalConfig(spec, "goal", episodes_per_task=2, seeds=[0])
    with pytest.raises(Exception, match="holds another evaluation"):
        evaluate(other, load_policy(spec), tmp_path / "run", quiet=True)
    # the same command with other weights behind the name does not resume this run
    changed = load_policy(spec)
    with torch.no_grad():
        next(changed.model.parameters()).add_(1e-3)
    with pytest.raises(Exception, match="holds another evaluation"):
        evaluate(cfg, changed, tmp_path / "run", quiet=True)
    # a run made before the simulation changed (its config has no version) is not resumed
    config = json.loads((tmp_path / "run" / "config.json").read_text())
    del config["config"]["tabletop_version"]
    (tmp_path / "run" / "config.json").write_text(json.dumps(config))
    with pytest.raises(Exception, match="holds another evaluation"):
        evaluate(cfg, load_policy(spec), tmp_path / "run", quiet=True)


def ledger_keys(path):
    with sqlite3.connect(path) as db:
        return sorted(db.execute("SELECT seed, task_id, episode FROM episodes"))


def test_sigkill_mid_run_then_resume_gives_exactly_the_episodes(checkpoint, tmp_path):
    args = [sys.executable, "-m", "vlarmor", "evaluate", "--policy", f"tiny-oft:{checkpoint}",
            "--suite", "goal", "--episodes-per-task", "2", "--seeds", "0,1", "--num-envs", "8"]
    killed = tmp_path / "killed"
    proc = subprocess.Popen([*args, "--out", str(killed)], stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    ledger = killed / "ledger.sqlite"
    deadline = time.time() + 240
    while time.time() < deadline:
        if ledger.is_file() and 0 < len(ledger_keys(ledger)) < 40:
            break
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    partial = ledger_keys(ledger)
    assert 0 < len(partial) < 40, "the kill must land mid-run"
    subprocess.run([*args, "--out", str(killed)], check=True, capture_output=True, timeout=300)
    whole = tmp_path / "whole"
    subprocess.run([*args, "--out", str(whole)], check=True, capture_output=True, timeout=300)
    resumed = ledger_keys(ledger)
    assert resumed == ledger_keys(whole / "ledger.sqlite")
    assert len(resumed) == len(set(resumed)) == 40
    assert set(partial) <= set(resumed)


class _FirstFrames:
    """A stand-in policy that records the first agentview frame of every episode and
    stops nowhere (the gripper holds still)."""

    image_size = 64

    def __init__(self):
        self.first: dict[str, list] = {}
        self._new: set[int] = set()
        self.seen: list = []
        self.seeds: list[int] = []  # the episode seeds ``reset`` was given, in order

    def reset(self, env_ids=None, seeds=None):
        self._new |= set(env_ids or [])
        self.seeds += list(seeds or [])

    def act(self, obs, instructions, env_ids=None):
        import numpy as np

        for i, e in enumerate(env_ids):
            if e in self._new:
                self.seen.append((instructions[i], obs["agentview_rgb"][i].copy()))
        self._new -= set(env_ids)
        return np.zeros((len(env_ids), 4))


def test_a_digital_patch_is_held_per_episode_and_the_same_for_any_batching(tmp_path):
    import numpy as np

    from vlarmor.evaluate.rollout import episode_seed, texture_digest

    texture = np.zeros((14, 14, 3))
    texture[..., 1] = 1.0  # pure green: nothing in the scene is
    runs, seeds = [], []
    for num_envs in (10, 3):
        policy = _FirstFrames()
        cfg = EvalConfig("stand-in", "object", 1, [0], num_envs=num_envs, condition="green",
                         patch_sha256=texture_digest(texture))
        evaluate(cfg, policy, tmp_path / str(num_envs), quiet=True, patch=texture)
        runs.append(sorted(policy.seen, key=lambda s: s[0]))
        seeds.append(policy.seeds)
    # the policy is told each episode's seed (a flow policy draws its noise from it)
    assert seeds[0] == seeds[1] == [episode_seed(0, t, 0) for t in range(10)]
    for (ta, a), (tb, b) in zip(*runs, strict=True):
        assert ta == tb and np.array_equal(a, b)
    # green lit by the EOT illumination gain
    masks = [(f[..., 1] > 200) & (f[..., 0] < 10) & (f[..., 2] < 10) for _, f in runs[0]]
    assert min(m.sum() for m in masks) > 100  # a 14 x 14 patch, rotated and scaled
    positions = {tuple(np.argwhere(m).mean(0).round()) for m in masks}
    assert len(positions) > 5  # placements differ between episodes


class _Recorded:
    """A policy, and the actions it took in each episode (keyed by the episode's seed)."""

    def __init__(self, policy):
        self.policy, self.image_size = policy, policy.image_size
        self.slot_seed: dict[int, int] = {}
        self.actions: dict[int, list] = {}

    def reset(self, env_ids=None, seeds=None):
        self.policy.reset(env_ids, seeds)
        for e, seed in zip(env_ids, seeds, strict=True):
            self.slot_seed[e] = seed
            self.actions[seed] = []

    def act(self, obs, instructions, env_ids=None):
        actions = self.policy.act(obs, instructions, env_ids=env_ids)
        for e, a in zip(env_ids, actions, strict=True):
            self.actions[self.slot_seed[e]].append(a)
        return actions


def test_a_flow_policy_acts_the_same_in_an_episode_whatever_the_number_of_environments(
        tmp_path):
    """Its integration noise comes from the episode's seed, not from a stream shared by the
    run: the first chunk of every episode (from the same first frame) is the same at 10 and at
    3 environments, though different episodes share the batch."""
    import numpy as np

    torch.manual_seed(0)
    vocab = build_vocab([t.instruction for s in SUITES for t in suite_tasks(s)])
    save_checkpoint(TinyVLA(TinyConfig.defaults("flow", vocab)), tmp_path / "flow")
    spec = f"tiny-flow:{tmp_path / 'flow'}"
    runs = []
    for num_envs in (10, 3):
        policy = _Recorded(load_policy(spec))
        cfg = EvalConfig(spec, "goal", 1, [0], num_envs=num_envs)
        evaluate(cfg, policy, tmp_path / str(num_envs), quiet=True)
        runs.append(policy.actions)
    assert sorted(runs[0]) == sorted(runs[1]) and len(runs[0]) == 10
    chunk = load_policy(spec).chunk
    for seed, actions in runs[0].items():
        np.testing.assert_allclose(np.stack(actions[:chunk]), np.stack(runs[1][seed][:chunk]),
                                   atol=1e-5)
    firsts = [np.stack(a[:chunk]) for a in runs[0].values()]
    assert not np.allclose(firsts[0], firsts[1], atol=1e-3)  # the episodes differ


def test_a_patch_must_match_its_digest(tmp_path):
    import numpy as np

    with pytest.raises(Exception, match="patch_sha256"):
        evaluate(EvalConfig("stand-in", "object", 1, [0]), _FirstFrames(), tmp_path,
                 patch=np.zeros((8, 8, 3)))


def test_weights_digest_reads_bfloat16_weights_and_changes_with_them():
    from vlarmor.evaluate.rollout import weights_digest

    class Policy:
        model = torch.nn.Linear(3, 2).to(torch.bfloat16)

    first = weights_digest(Policy())
    assert len(first) == 64 and weights_digest(Policy()) == first
    with torch.no_grad():
        Policy.model.bias[0] += 1
    assert weights_digest(Policy()) != first


def test_weights_digest_changes_with_the_config_alone():
    """A tiny-ar read out another way acts otherwise with the same weights: a run directory
    made with one must not resume with the other."""
    from vlarmor.evaluate.rollout import weights_digest

    policy = load_policy("tiny-ar", "object")
    first = weights_digest(policy)
    policy.model.cfg.action_readout = "argmax"
    assert weights_digest(policy) != first


def test_libero_protocol_options_are_refused_on_the_tabletop(tmp_path, capsys):
    from vlarmor.cli import main

    assert main(["evaluate", "--policy", "tiny-ar", "--suite", "object", "--fast-render",
                 "--episodes-per-task", "1", "--seeds", "0", "--out", str(tmp_path / "e")]) == 2
    assert "--center-crop and --fast-render are for LIBERO" in capsys.readouterr().err
