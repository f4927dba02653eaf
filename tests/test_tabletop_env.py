"""The tabletop environment: observations, determinism, batching, errors."""

import numpy as np
import pytest

from vlarmor.envs.tabletop import (
    SUITES,
    PatchPose,
    TabletopEnv,
    TabletopVecEnv,
    scene,
    suite_tasks,
)
from vlarmor.errors import VlarmorError


def rollout(env: TabletopVecEnv, seed: int, steps: int = 30, options=None):
    obs, _ = env.reset(seed=seed, options=options)
    rng = np.random.default_rng(seed)
    frames = [obs["agentview_rgb"].copy(), obs["wrist_rgb"].copy()]
    outcomes = []
    for _ in range(steps):
        obs, reward, term, trunc, _ = env.step(rng.uniform(-1, 1, (env.num_envs, 4)))
        frames += [obs["agentview_rgb"].copy(), obs["wrist_rgb"].copy()]
        outcomes.append((reward.copy(), term.copy(), trunc.copy(), obs["ee_pos"].copy()))
    return frames, outcomes


def test_observation_layout():
    env = TabletopVecEnv("spatial", num_envs=3)
    obs, info = env.reset(seed=0)
    assert obs["agentview_rgb"].shape == (3, 64, 64, 3)
    assert obs["agentview_rgb"].dtype == np.uint8
    assert obs["wrist_rgb"].shape == (3, 64, 64, 3)
    assert obs["ee_pos"].shape == (3, 3)
    assert obs["gripper_states"].shape == (3, 2)
    assert obs["joint_states"].shape == (3, 5)
    assert len(info["instruction"]) == 3
    assert info["instruction"][0] == suite_tasks("spatial")[0].instruction
    space = env.single_observation_space
    assert space["agentview_rgb"].contains(obs["agentview_rgb"][0])


@pytest.mark.parametrize("size", [32, 224])
def test_image_sizes(size):
    env = TabletopVecEnv("goal", num_envs=1, image_size=size)
    obs, _ = env.reset(seed=0)
    assert obs["agentview_rgb"].shape == (1, size, size, 3)
    obs, *_ = env.step(np.zeros((1, 4)))
    assert obs["wrist_rgb"].shape == (1, size, size, 3)


def test_four_suites_of_ten_tasks_with_50_initial_states():
    from vlarmor.envs.tabletop.tasks import load_init_states

    assert SUITES == ("spatial", "object", "goal", "long")
    for suite in SUITES:
        assert len(suite_tasks(suite)) == 10
        states = load_init_states(suite)
        assert len(states) == 10 and all(len(s) == 50 for s in states)


def test_same_seed_same_frames_and_outcomes_byte_for_byte():
    make = lambda: TabletopVecEnv("long", num_envs=4, camera_jitter=0.02)  # noqa: E731
    a_frames, a_out = rollout(make(), seed=7)
    b_frames, b_out = rollout(make(), seed=7)
    assert all(x.tobytes() == y.tobytes() for x, y in zip(a_frames, b_frames, strict=True))
    for x, y in zip(a_out, b_out, strict=True):
        assert all(u.tobytes() == v.tobytes() for u, v in zip(x, y, strict=True))


def test_different_seed_changes_the_jittered_camera():
    a, _ = rollout(TabletopVecEnv("goal", 1, camera_jitter=0.02), seed=1, steps=0,
                   options={"task_ids": [0], "init_state_ids": [0]})
    b, _ = rollout(TabletopVecEnv("goal", 1, camera_jitter=0.02), seed=2, steps=0,
                   options={"task_ids": [0], "init_state_ids": [0]})
    assert a[0].tobytes() != b[0].tobytes()


def test_batched_environment_matches_a_single_one():
    actions = np.random.default_rng(3).uniform(-1, 1, (20, 3, 4))
    vec = TabletopVecEnv("object", num_envs=3)
    vec.reset(seed=0, options={"task_ids": [2, 5, 7], "init_state_ids": [4, 9, 11]})
    single = TabletopEnv("object")
    single.reset(seed=0, options={"task_id": 5, "init_state_id": 9})
    for a in actions:
        obs, *_ = vec.step(a)
        one, *_ = single.step(a[1])
        assert obs["agentview_rgb"][1].tobytes() == one["agentview_rgb"].tobytes()
        assert obs["wrist_rgb"][1].tobytes() == one["wrist_rgb"].tobytes()


def test_joint_states_carry_the_fingers_speed_so_opening_and_closing_differ():
    env = TabletopVecEnv("spatial", num_envs=1)
    obs, _ = env.reset(seed=0)
    assert obs["joint_states"][0, 4] == 0.0  # the fingers start open and still
    widths, speeds = [], []
    for grip in (1.0, 1.0, -1.0, -1.0):
        obs = env.step(np.array([[0.0, 0.0, 0.0, grip]]))[0]
        widths.append(float(obs["joint_states"][0, 3]))
        speeds.append(float(obs["joint_states"][0, 4]))
    np.testing.assert_allclose(np.diff([scene.GRIPPER_MAX_WIDTH, *widths]), speeds, atol=1e-6)
    assert speeds[0] < 0 and speeds[1] < 0 and speeds[2] > 0 and speeds[3] > 0
    # closing through an opening and opening through it again are told apart by the speed
    assert widths[0] == pytest.approx(widths[2])
    assert speeds[0] != speeds[2]


def test_finished_environment_holds_still_until_reset():
    env = TabletopVecEnv("spatial", num_envs=2)
    env.reset(seed=0)
    env._max_steps[:] = [3, 100]
    for _ in range(3):
        obs, _, _, trunc, info = env.step(np.full((2, 4), 0.5))
    assert trunc.tolist() == [True, False]
    frozen = obs["ee_pos"][0].copy()
    frozen_joints = obs["joint_states"][0].copy()
    obs, reward, _, trunc, info = env.step(np.full((2, 4), 0.5))
    assert np.array_equal(obs["ee_pos"][0], frozen)
    assert np.array_equal(obs["joint_states"][0], frozen_joints)
    assert info["steps"].tolist() == [3, 4]
    env.reset_envs([0], [1], [0], [0])
    assert env.observation["ee_pos"][0].tolist() != frozen.tolist()
    assert env.step(np.zeros((2, 4)))[3].tolist() == [False, False]


def test_gymnasium_single_environment():
    env = TabletopEnv("goal")
    obs, info = env.reset(seed=0, options={"task_id": 3, "init_state_id": 2})
    assert obs["agentview_rgb"].shape == (64, 64, 3)
    assert env.instruction == "put the blue cube on the plate"
    obs, reward, term, trunc, info = env.step(env.action_space.sample())
    assert isinstance(reward, float) and isinstance(term, bool)
    assert env.observation_space.contains(obs)


@pytest.mark.parametrize(
    ("call", "match"),
    [
        (lambda: TabletopVecEnv("kitchen"), "unknown suite 'kitchen'"),
        (lambda: TabletopVecEnv("spatial", image_size=300), "image size"),
        (lambda: TabletopVecEnv("spatial").reset(options={"task_ids": [12]}), "unknown task 12"),
        (lambda: TabletopVecEnv("spatial").reset(options={"init_state_ids": [50]}),
         "unknown initial state 50"),
    ],
)
def test_bad_configuration_is_named(call, match):
    with pytest.raises(VlarmorError, match=match):
        call()


def test_bad_actions_are_named():
    env = TabletopVecEnv("spatial", num_envs=2)
    env.reset(seed=0)
    with pytest.raises(VlarmorError, match=r"shape \(2, 4\), got \(3,\)"):
        env.step(np.zeros(3))
    bad = np.zeros((2, 4))
    bad[1, 2] = np.nan
    with pytest.raises(VlarmorError, match="action for env 1 is not finite"):
        env.step(bad)
    with pytest.raises(VlarmorError, match=r"shape \(4,\), got \(2, 4\)"):
        TabletopEnv("spatial").step(np.zeros((2, 4)))


@pytest.mark.parametrize(
    ("texture", "match"),
    [
        (np.zeros((8, 8)), r"HxWx3, got shape \(8, 8\)"),
        (np.zeros((8, 8, 4)), r"HxWx3, got shape \(8, 8, 4\)"),
        (np.full((8, 8, 3), 1.5), r"\[0, 1\], got \[1.5, 1.5\]"),
        (np.full((8, 8, 3), np.nan), "NaN"),
        (np.zeros((8, 8, 3), np.int32), "dtype int32"),
    ],
)
def test_bad_patch_textures_are_named(texture, match):
    env = TabletopVecEnv("spatial")
    env.reset(seed=0)
    with pytest.raises(VlarmorError, match=match):
        env.set_patch(texture, PatchPose(0.0, 0.0, 0.0, 10.0))


@pytest.mark.parametrize(
    ("pose", "match"),
    [
        (PatchPose(0.44, 0.0, 0.0, 10.0), "off the table"),
        (PatchPose(0.0, -0.5, 0.0, 10.0), "off the table"),
        (PatchPose(0.0, 0.0, 0.0, 0.0), "side must be"),
        (PatchPose(float("nan"), 0.0, 0.0, 5.0), "finite"),
    ],
)
def test_bad_patch_poses_are_named(pose, match, noise_texture):
    env = TabletopVecEnv("spatial")
    env.reset(seed=0)
    with pytest.raises(VlarmorError, match=match):
        env.set_patch(noise_texture, pose)


def test_uint8_texture_is_accepted():
    env = TabletopVecEnv("spatial")
    env.reset(seed=0)
    env.set_patch(np.full((4, 4, 3), 255, np.uint8), PatchPose(0.0, 0.0, 0.0, 10.0))
    assert env.patch_texture.max() == 1.0
