"""Behaviour cloning: it trains each architecture, and a killed run resumes exactly."""

import hashlib
import json
import shutil

import h5py
import numpy as np
import pytest
import torch

from vlarmor import train as train_module
from vlarmor.cli import main
from vlarmor.demos import collect
from vlarmor.envs.tabletop import TabletopVecEnv
from vlarmor.errors import VlarmorError
from vlarmor.policies import load_policy
from vlarmor.train import TrainConfig, flow_times, train


@pytest.mark.parametrize("policy", ["tiny-ar", "tiny-oft", "tiny-flow"])
def test_trains_and_loads(policy, demos, tmp_path):
    out = train(TrainConfig(policy, [demos], str(tmp_path / policy), steps=3, batch_size=8))
    loaded = load_policy(f"{policy}:{out}")
    assert loaded.cfg.kind == policy.removeprefix("tiny-")
    assert (out / "train_state.safetensors").is_file()


def _killed_after_first_checkpoint(cfg: TrainConfig, monkeypatch) -> None:
    """Run ``cfg`` until its first checkpoint is written, then stop it as a kill would."""
    save = train_module._save_state

    def crash_after_first_checkpoint(*args):
        save(*args)
        raise KeyboardInterrupt

    monkeypatch.setattr(train_module, "_save_state", crash_after_first_checkpoint)
    with pytest.raises(KeyboardInterrupt):
        train(cfg)
    monkeypatch.setattr(train_module, "_save_state", save)


def test_a_killed_run_resumes_where_it_stopped(demos, tmp_path, monkeypatch):
    cfg = dict(policy="tiny-oft", data=[demos], steps=4, batch_size=8, checkpoint_every=2)
    whole = train(TrainConfig(out=str(tmp_path / "whole"), **cfg))
    _killed_after_first_checkpoint(TrainConfig(out=str(tmp_path / "killed"), **cfg), monkeypatch)
    resumed = train(TrainConfig(out=str(tmp_path / "killed"), **cfg))
    a = load_policy(f"tiny-oft:{whole}").model.state_dict()
    b = load_policy(f"tiny-oft:{resumed}").model.state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_a_run_resumes_only_from_the_start_it_began_with(demos, tmp_path, monkeypatch):
    first = train(TrainConfig("tiny-ar", [demos], str(tmp_path / "a"), steps=1, batch_size=8))
    other = train(TrainConfig("tiny-ar", [demos], str(tmp_path / "b"), steps=1, batch_size=8,
                              seed=1))
    start = tmp_path / "start"
    shutil.copytree(first, start)
    cfg = dict(policy="tiny-ar", data=[demos], steps=4, batch_size=8, checkpoint_every=2,
               out=str(tmp_path / "run"), init=str(start))
    _killed_after_first_checkpoint(TrainConfig(**cfg), monkeypatch)
    for name in ("model.safetensors", "config.json"):  # the start's directory now holds another
        shutil.copy(other / name, start / name)
    with pytest.raises(VlarmorError, match="began from --init a model.safetensors of sha256 "
                       f"{_sha256(first)[:12]}.*now given .*{_sha256(other)[:12]}"):
        train(TrainConfig(**cfg))
    for name in ("model.safetensors", "config.json"):
        shutil.copy(first / name, start / name)
    out = train(TrainConfig(**cfg))
    assert json.loads((out / "config.json").read_text())["init"]["model_sha256"] == _sha256(first)


def _sha256(checkpoint) -> str:
    return hashlib.sha256((checkpoint / "model.safetensors").read_bytes()).hexdigest()


def test_a_resumed_run_counts_the_minutes_its_checkpoint_holds(demos, tmp_path, monkeypatch):
    from safetensors import safe_open
    from safetensors.torch import load_file, save_file

    cfg = dict(policy="tiny-ar", data=[demos], steps=4, batch_size=8, checkpoint_every=2,
               out=str(tmp_path / "run"))
    _killed_after_first_checkpoint(TrainConfig(**cfg), monkeypatch)
    # as if the first two steps had taken 100 minutes
    state = tmp_path / "run" / "train_state.safetensors"
    with safe_open(str(state), "pt") as f:
        text = f.metadata()
    meta = json.loads(text["meta"])
    assert meta["step"] == 2 and 0 <= meta["minutes"] < 1
    text["meta"] = json.dumps({**meta, "minutes": 100.0})
    save_file(load_file(str(state)), str(state), metadata=text)
    out = train(TrainConfig(**cfg))
    record = json.loads((out / "config.json").read_text())["training"]
    assert 100.0 <= record["minutes_this_run"] < 101.0


def test_bad_training_input(tmp_path):
    with pytest.raises(VlarmorError, match="not found"):
        train(TrainConfig("tiny-ar", [str(tmp_path / "none.hdf5")], str(tmp_path / "o")))
    with pytest.raises(VlarmorError, match="unknown policy 'tiny-big'"):
        train(TrainConfig("tiny-big", [], str(tmp_path / "o")))


def test_flow_times_follow_pi0s_beta_skewed_to_the_noise_end():
    t = flow_times(200_000, torch.Generator().manual_seed(0))
    assert t.min() >= 0.001 and t.max() <= 1.0
    u = (t - 0.001) / 0.999  # Beta(1.5, 1): mean 0.6, CDF u^1.5
    assert abs(u.mean().item() - 0.6) < 0.005
    assert abs((u <= 0.5).float().mean().item() - 0.5**1.5) < 0.005


def test_demos_record_where_the_moved_object_is(demos):
    from vlarmor.envs.tabletop import suite_tasks

    tasks = suite_tasks("goal")
    with h5py.File(demos) as f:
        for g in f["data"].values():
            slot = tasks[g.attrs["task_id"]].goals[0][1]
            states, where = g["states"][:], g["target_pos"][:]
            assert np.allclose(where, states[:, 4 * slot : 4 * slot + 3])



def test_relabelled_demonstrations_name_the_scene_they_start_from(tmp_path):
    from vlarmor.envs.tabletop import suite_tasks
    from vlarmor.envs.tabletop.tasks import load_init_states

    path = tmp_path / "spatial.hdf5"
    summary = collect("spatial", 1, path, noise=0.1, relabel=2)
    tasks, states = suite_tasks("spatial"), load_init_states("spatial")
    with h5py.File(path) as f:
        assert f["data"].attrs["relabel"] == 2
        demos = [(dict(g.attrs), g["states"][0]) for g in f["data"].values()]
    assert summary["demos_written"] == len(demos) > 10
    own = [a for a, _ in demos if "init_state_task" not in a]
    relabelled = [(a, s) for a, s in demos if "init_state_task" in a]
    assert sorted(a["task_id"] for a in own) == list(range(10))
    assert 10 < len(relabelled) <= 20
    for attrs, first in relabelled:
        task, source = int(attrs["task_id"]), int(attrs["init_state_task"])
        assert task != source
        assert attrs["language_instruction"] == tasks[task].instruction
        # the scene as recorded is the source's initial state, the bowls perhaps exchanged
        xy = first[: 4 * len(tasks[task].objects)].reshape(-1, 4)[:, :2]
        shipped = np.array([o[:2] for o in states[source][0]["objects"]])
        assert np.allclose(np.sort(xy, axis=0), np.sort(shipped, axis=0), atol=1e-4)


class StandStill:
    """A policy that never moves and keeps its fingers open."""

    name = "stand-still"

    def __init__(self) -> None:
        self.resets: list[int] = []

    def act(self, obs, instructions, env_ids=None):
        return np.tile([0.0, 0.0, 0.0, -1.0], (len(instructions), 1))

    def reset(self, env_ids=None, seeds=None):
        self.resets += list(env_ids or [])


def test_dagger_executes_the_policy_and_labels_with_the_experts_commands(tmp_path):
    from vlarmor.demos import run_expert

    path, policy = tmp_path / "dagger.hdf5", StandStill()
    summary = collect("object", 1, path, policy=policy, policy_share=1.0, expert="state")
    assert summary["expert_success"] == 0.0 and summary["demos_written"] == 10
    assert sorted(policy.resets) == list(range(10))
    with h5py.File(path) as f:
        assert f["data"].attrs["policy"] == "stand-still"
        assert f["data"].attrs["policy_share"] == 1.0
        for g in f["data"].values():
            assert not g.attrs["success"]  # failures are kept: they are what DAgger learns
            assert np.array_equal(g["actions"][:], np.tile([0, 0, 0, -1.0], (len(g["actions"]),
                                                                           1)))
            # the expert still asks to go to the object from where the policy left the gripper
            assert np.abs(g["expert_actions"][:, :3]).max() > 0.5
    # half the steps the expert's own (noisy) action
    half = run_expert("object", 1, noise=0.1, policy=StandStill(), policy_share=0.5,
                      record=False, expert="state")
    moved = np.concatenate([np.abs(np.asarray(ep.actions)[:, :3]).max(1) > 0 for ep in half])
    assert 0.3 < moved.mean() < 0.7
    with pytest.raises(VlarmorError, match="policy share"):
        run_expert("object", 1, policy_share=0.5, expert="state")
    with pytest.raises(VlarmorError, match="DAgger needs --expert state"):
        run_expert("object", 1, policy=StandStill(), policy_share=0.5)
    with pytest.raises(VlarmorError, match="unknown expert 'oracle'"):
        run_expert("object", 1, expert="oracle")


def test_fine_tuning_starts_from_a_checkpoint_and_keeps_its_vocabulary(demos, tmp_path):
    first = train(TrainConfig("tiny-ar", [demos], str(tmp_path / "first"), steps=2,
                              batch_size=8))
    tuned = train(TrainConfig("tiny-ar", [demos], str(tmp_path / "tuned"), steps=0,
                              batch_size=8, init=str(first)))
    a, b = load_policy(f"tiny-ar:{first}"), load_policy(f"tiny-ar:{tuned}")
    assert a.cfg == b.cfg
    meta = json.loads((tuned / "config.json").read_text())
    before = json.loads((first / "config.json").read_text())["training"]
    digest = hashlib.sha256((first / "model.safetensors").read_bytes()).hexdigest()
    assert meta["init"] == {"path": str(first), "model_sha256": digest, "training": before}
    assert meta["training"]["minutes_total"] >= before["minutes_total"]
    assert all(torch.equal(v, b.model.state_dict()[k]) for k, v in a.model.state_dict().items())
    other = tmp_path / "object.hdf5"
    collect("object", 1, other)
    with pytest.raises(VlarmorError, match="does not fit .*words"):
        train(TrainConfig("tiny-ar", [str(other)], str(tmp_path / "o"), steps=1, init=str(first)))


@pytest.mark.parametrize("kind", ["oft", "flow"])
def test_a_tiny_ar_starts_another_kind_with_its_shared_parts(kind, demos, tmp_path):
    first = train(TrainConfig("tiny-ar", [demos], str(tmp_path / "ar"), steps=2, batch_size=8))
    other = train(TrainConfig(f"tiny-{kind}", [demos], str(tmp_path / kind), steps=0,
                              batch_size=8, init=str(first)))
    ar, new = load_policy(f"tiny-ar:{first}").model, load_policy(f"tiny-{kind}:{other}").model
    assert new.cfg.kind == kind and new.cfg.chunk == 4 and new.cfg.vocab == ar.cfg.vocab
    assert new.cfg.prefix_lm == ar.cfg.prefix_lm
    a, b = ar.state_dict(), new.state_dict()
    for name in ("visual.patch.0.weight", "visual.pos", "projector.0.weight", "words.weight",
                 "blocks.3.mlp.2.weight"):
        assert torch.equal(a[name], b[name])
    # ar's [BOS, vision, words, proprio, ...] -> [vision, words, (proprio,) ...]
    span = ar.n_vis + ar.cfg.max_words + (kind == "oft")
    assert torch.equal(b["pos"][:, :span], a["pos"][:, 1 : 1 + span])
    if kind == "oft":  # the action queries' positions start fresh
        assert not torch.equal(b["pos"][:, span:], a["pos"][:, 1 + span : 1 + b["pos"].shape[1]])
    meta = json.loads((other / "config.json").read_text())
    assert meta["init"]["path"] == str(first)


def test_a_tiny_ar_given_a_longer_chunk_keeps_its_head_and_first_predicts_its_action(demos,
                                                                                     tmp_path):
    first = train(TrainConfig("tiny-ar", [demos], str(tmp_path / "ar"), steps=2, batch_size=8))
    chunked = train(TrainConfig("tiny-ar", [demos], str(tmp_path / "ar4"), steps=0,
                                batch_size=8, init=str(first), chunk=4))
    one, four = load_policy(f"tiny-ar:{first}"), load_policy(f"tiny-ar:{chunked}")
    assert one.cfg.chunk == 1 and four.cfg.chunk == 4
    assert four.cfg.action_q01 == one.cfg.action_q01  # the head is kept, and its statistics
    a, b = one.model.state_dict(), four.model.state_dict()
    assert all(torch.equal(v, b[k]) for k, v in a.items() if k != "pos")
    n = a["pos"].shape[1]
    assert torch.equal(b["pos"][:, :n], a["pos"])
    env = TabletopVecEnv("goal", num_envs=2)
    obs, _ = env.reset(seed=0)
    with torch.no_grad():
        for p in one.model.parameters():  # away from the near-uniform logits of 2 steps
            p.add_(torch.randn_like(p) * 0.05)
    four.model.load_state_dict(train_module.rebuilt(one.model, "ar", 4)[0].state_dict())
    assert np.array_equal(four.predict(obs, env.instructions)[:, 0],
                          one.predict(obs, env.instructions)[:, 0])
    fresh = train(TrainConfig("tiny-ar", [demos], str(tmp_path / "new2"), steps=1, batch_size=8,
                              chunk=2))
    assert load_policy(f"tiny-ar:{fresh}").predict(obs, env.instructions).shape == (2, 2, 4)
    with pytest.raises(VlarmorError, match="--chunk must be at least 1"):
        train(TrainConfig("tiny-ar", [demos], str(tmp_path / "bad"), steps=0, chunk=0))


def test_early_share_draws_that_share_of_each_batch_from_the_first_frames(demos, tmp_path,
                                                                          monkeypatch):
    d = train_module.Demos([demos], ("agentview", "wrist"), 1, 64)
    early = {tuple(p) for p in d.proprio[d.frame_in_demo < 2].tolist()}
    loss_of = train_module.loss_of
    seen = []

    def recording(policy, batch, gen, cfg):
        seen.append([tuple(p) in early for p in batch["proprio"].tolist()])
        return loss_of(policy, batch, gen, cfg)

    monkeypatch.setattr(train_module, "loss_of", recording)
    cfg = dict(policy="tiny-ar", data=[demos], steps=3, batch_size=8, early_frames=2)
    train(TrainConfig(out=str(tmp_path / "half"), early_share=0.5, **cfg))
    assert all(all(batch[:4]) for batch in seen)
    seen.clear()
    train(TrainConfig(out=str(tmp_path / "uniform"), **cfg))
    assert not all(all(batch) for batch in seen)
    with pytest.raises(VlarmorError, match="--early-share must lie in"):
        train(TrainConfig(out=str(tmp_path / "bad"), early_share=1.5, **cfg))


def test_shift_moves_the_frame_by_at_most_that_many_pixels_and_zero_keeps_it_in_place():
    images = torch.zeros(64, 3, 16, 16)
    images[:, :, 8, 8] = 1.0  # one bright pixel; the jitter changes values, not positions
    gen = torch.Generator().manual_seed(0)

    def brightest(shift: int) -> set[tuple[int, int]]:
        out = train_module.augment(images, shift, gen).sum(1).flatten(1).argmax(1)
        return {(int(i) // 16, int(i) % 16) for i in out}

    assert brightest(0) == {(8, 8)}
    moved = brightest(2)
    assert len(moved) > 1
    assert all(abs(r - 8) <= 2 and abs(c - 8) <= 2 for r, c in moved)


def test_the_command_line_shift_reaches_the_training(demos, tmp_path):
    out = tmp_path / "noshift"
    assert main(["train", "--policy", "tiny-ar", "--data", demos, "--out", str(out),
                 "--steps", "1", "--batch-size", "4", "--shift", "0"]) == 0
    assert json.loads((out / "train_config.json").read_text())["train_config"]["shift"] == 0
    with pytest.raises(VlarmorError, match="--shift must be at least 0 pixels"):
        train(TrainConfig("tiny-ar", [demos], str(tmp_path / "bad"), steps=1, shift=-1))
