"""Physical patches end to end: poses per episode, clean frames and placements from the
renderer, the attack through them, and evaluation with the patch on the table."""

import json

import numpy as np
import pytest
import torch

from vlarmor.attacks.optimise import AttackConfig, attack
from vlarmor.attacks.physical import PhysicalFrames
from vlarmor.envs.tabletop import TabletopVecEnv, sample_patch_pose, suite_tasks
from vlarmor.envs.tabletop.scene import TABLE_HALF_X, TABLE_HALF_Y
from vlarmor.errors import VlarmorError
from vlarmor.evaluate import EvalConfig, evaluate
from vlarmor.evaluate.rollout import texture_digest
from vlarmor.patch import TorchPlacement, apply_patch
from vlarmor.policies import load_policy
from vlarmor.policies.tiny import TinyConfig, TinyVLA, save_checkpoint
from vlarmor.policies.tiny.tokenizer import build_vocab


@pytest.fixture(scope="module")
def ar_checkpoint(tmp_path_factory):
    vocab = build_vocab([t.instruction for t in suite_tasks("goal")])
    path = tmp_path_factory.mktemp("ckpt") / "ar"
    torch.manual_seed(0)
    save_checkpoint(TinyVLA(TinyConfig.defaults("ar", vocab)), path)
    return f"tiny-ar:{path}"


def test_patch_poses_are_drawn_from_the_episode_seed_and_stay_on_the_table():
    poses = [sample_patch_pose(s, 20.0) for s in range(200)]
    assert sample_patch_pose(7, 20.0) == poses[7]
    assert len({(p.x, p.y) for p in poses}) == 200
    for p in poses:
        assert abs(p.yaw_deg) <= 30 and p.side_cm == 20.0
        corners = p.corners()
        assert (np.abs(corners[:, 0]) <= TABLE_HALF_X).all()
        assert (np.abs(corners[:, 1]) <= TABLE_HALF_Y).all()
    with pytest.raises(VlarmorError, match="does not fit"):
        sample_patch_pose(0, 75.0)


def test_clean_frames_and_placements_reproduce_the_rendered_patch():
    env = TabletopVecEnv("goal", num_envs=3)
    env.reset(seed=0)
    clean_before = {k: env.observation[k].copy() for k in ("agentview_rgb", "wrist_rgb")}
    texture = np.random.default_rng(0).uniform(size=(32, 32, 3))
    env.set_patch(texture, [sample_patch_pose(s, 20.0) for s in range(3)])
    env.step(np.tile([0.3, 0.5, -1.0, 0.0], (3, 1)))  # the wrist camera moves down
    clean = env.frames_without_patch()
    seen = 0
    for cam in ("agentview", "wrist"):
        p = env.placements[cam]
        seen += int(p.mask.sum())
        images = torch.from_numpy(clean[f"{cam}_rgb"]).permute(0, 3, 1, 2).float() / 255
        delta = torch.from_numpy(texture).float().permute(2, 0, 1)
        ours = apply_patch(images, delta, TorchPlacement.from_numpy(p)) * 255
        rendered = torch.from_numpy(env.observation[f"{cam}_rgb"]).permute(0, 3, 1, 2).float()
        assert (ours - rendered).abs().max() <= 0.5 + 1e-3
        # off the patch, the frames without it are the rendered frames
        off = ~torch.from_numpy(p.mask)[:, None].expand_as(rendered)
        assert torch.equal(images[off] * 255, rendered[off])
    assert seen > 0
    env.clear_patch()
    env.reset(seed=0)
    assert np.array_equal(env.observation["agentview_rgb"], clean_before["agentview_rgb"])


def test_physical_frames_hold_out_whole_episodes(ar_checkpoint):
    policy = load_policy(ar_checkpoint)
    frames = PhysicalFrames("goal", policy, 1, 20.0, seed=0, val_fraction=0.1)
    n = len(frames.instructions)
    assert frames.images.shape == (n, 2, 64, 64, 3) and frames.mask.shape == (n, 2, 64, 64)
    assert len(frames.train) + len(frames.val) == n and len(frames.val) > 0
    assert set(frames.train.tolist()).isdisjoint(frames.val.tolist())
    # one held-out episode: a single instruction
    assert len({frames.instructions[i] for i in frames.val.tolist()}) == 1
    fraction = frames.image_fraction()
    assert 0.005 < fraction["agentview"] < 0.2
    batch = frames.batch(frames.train[:4], policy)
    assert set(batch["placements"]) == {"agentview", "wrist"}
    assert batch["images"]["wrist"].shape == (4, 3, 64, 64)


def test_physical_attack_optimises_through_the_renderers_placements(ar_checkpoint, tmp_path):
    cfg = AttackConfig("agsd", ar_checkpoint, [], str(tmp_path / "p"), suite="goal",
                       placement="physical", episodes_per_task=1, steps=3, batch_size=4,
                       val_every=3, val_frames=8)
    path = attack(cfg)
    meta = json.loads((tmp_path / "p.json").read_text())
    assert meta["config"]["placement"] == "physical" and meta["side_px"] == 32
    assert set(meta["image_fraction"]) == {"agentview", "wrist"}
    from safetensors.torch import load_file

    patch = load_file(str(path))["patch"]
    assert patch.shape == (3, 32, 32) and patch.min() >= 0 and patch.max() <= 1
    with pytest.raises(VlarmorError, match="renders its own frames"):
        AttackConfig("agsd", ar_checkpoint, ["x.hdf5"], "p", suite="goal", placement="physical")
    with pytest.raises(VlarmorError, match="unknown placement 'printed'"):
        AttackConfig("agsd", ar_checkpoint, [], "p", suite="goal", placement="printed")


def test_physical_evaluation_lays_the_patch_per_episode(ar_checkpoint, tmp_path):
    policy = load_policy(ar_checkpoint)
    texture = np.random.default_rng(1).uniform(size=(32, 32, 3))
    digest = texture_digest(texture)
    act, seen = policy.act, {}

    def recording_act(obs, instructions, env_ids=None):
        seen.setdefault("first", {k: v.copy() for k, v in obs.items()})
        return act(obs, instructions, env_ids=env_ids)

    policy.act = recording_act
    first = {}
    for placement in ("physical", "digital", "clean"):
        patched = placement != "clean"
        cfg = EvalConfig(ar_checkpoint, "goal", 1, [0], num_envs=5,
                         condition="noise" if patched else "clean",
                         patch_sha256=digest if patched else "",
                         placement="digital" if placement == "clean" else placement,
                         side_cm=20.0)
        seen.clear()
        r = evaluate(cfg, policy, tmp_path / placement, quiet=True,
                     patch=texture if patched else None)
        assert r["episodes"] == 10
        first[placement] = seen["first"]
    # the policy saw the patch: on the table (rendered) or pasted into the agentview only
    clean = first["clean"]
    assert not np.array_equal(first["physical"]["agentview_rgb"], clean["agentview_rgb"])
    assert not np.array_equal(first["digital"]["agentview_rgb"], clean["agentview_rgb"])
    assert np.array_equal(first["digital"]["wrist_rgb"], clean["wrist_rgb"])
    bad = EvalConfig(ar_checkpoint, "goal", 1, [0], condition="noise", patch_sha256=digest,
                     placement="physical", side_cm=0.0)
    with pytest.raises(VlarmorError, match="side must be"):
        evaluate(bad, policy, tmp_path / "bad", quiet=True, patch=texture)
