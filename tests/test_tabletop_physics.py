"""Kinematic grasping, carrying, dropping, and the goal predicates."""

import numpy as np

from vlarmor.envs.tabletop import TabletopVecEnv, physics, scene
from vlarmor.envs.tabletop.tasks import goal_codes, suite_tasks


def scene_with(objects: dict[str, tuple[float, float]], grip=(0.0, -0.15, 0.2)) -> TabletopVecEnv:
    env = TabletopVecEnv("goal", num_envs=1)
    env.reset(seed=0, options={"task_ids": [0], "init_state_ids": [0]})
    env._obj_cat[:] = -1
    env._rest_on[:] = -1
    for slot, (name, (x, y)) in enumerate(objects.items()):
        env._obj_cat[0, slot] = scene.CATALOGUE_NAMES.index(name)
        env._obj_pos[0, slot] = (x, y, 0.0)
        env._obj_yaw[0, slot] = 0.0
    env._grip_pos[0] = grip
    return env


def drive(env: TabletopVecEnv, target, grip: float, steps: int = 40) -> None:
    for _ in range(steps):
        delta = (np.asarray(target) - env._grip_pos[0]) / scene.MAX_DELTA
        env.step(np.array([[*np.clip(delta, -1, 1), grip]]))


def pick_and_place(env, slot: int, to_xy, release_z: float) -> None:
    x, y, z = env._obj_pos[0, slot]
    drive(env, (x, y, z + 0.1), -1)
    drive(env, (x, y, z + 0.01), -1)
    drive(env, (x, y, z + 0.01), 1, steps=6)
    assert env._held[0] == slot
    drive(env, (x, y, 0.2), 1)
    drive(env, (*to_xy, 0.2), 1)
    drive(env, (*to_xy, release_z), 1)
    drive(env, (*to_xy, release_z), -1, steps=3)


def test_release_takes_three_steps_of_opening_and_closing_again_keeps_the_hold():
    env = scene_with({"red cube": (0.0, 0.0)})
    x, y, z = env._obj_pos[0, 0]
    drive(env, (x, y, z + 0.1), -1, steps=10)  # within the goal suite's step limit
    drive(env, (x, y, z + 0.01), -1, steps=10)
    drive(env, (x, y, z + 0.01), 1, steps=6)
    drive(env, (x, y, 0.1), 1, steps=10)
    width = scene.CATALOGUE["red cube"].grasp_width
    assert env._held[0] == 0 and np.isclose(env._grip_width[0], width)
    drive(env, (x, y, 0.1), -1, steps=2)  # the fingers open, the cube is still held
    assert env._held[0] == 0 and np.isclose(env._grip_width[0], width + 2 * scene.GRIPPER_RATE)
    drive(env, (x, y, 0.1), 1, steps=3)  # closing again tightens back onto the cube
    assert env._held[0] == 0 and np.isclose(env._grip_width[0], width)
    drive(env, (x, y, 0.1), -1, steps=2)
    assert env._held[0] == 0
    drive(env, (x, y, 0.1), -1, steps=1)  # third step of opening: it slips out and drops
    assert env._held[0] == -1 and env._obj_pos[0, 0, 2] == 0.0


def test_a_bowl_nearly_as_wide_as_the_open_fingers_also_takes_three_steps_to_release():
    env = scene_with({"black bowl": (0.0, 0.0)})
    x, y, z = env._obj_pos[0, 0]
    drive(env, (x, y, z + 0.1), -1, steps=10)
    drive(env, (x, y, z + 0.01), -1, steps=10)
    drive(env, (x, y, z + 0.01), 1, steps=2)
    assert env._held[0] == 0
    drive(env, (x, y, 0.1), 1, steps=10)
    for _ in range(scene.RELEASE_STEPS - 1):
        drive(env, (x, y, 0.1), -1, steps=1)
        assert env._held[0] == 0 and env._grip_width[0] == scene.GRIPPER_MAX_WIDTH
    drive(env, (x, y, 0.1), -1, steps=1)
    assert env._held[0] == -1


def test_grasp_carry_and_drop_onto_a_plate():
    env = scene_with({"red cube": (-0.1, 0.0), "plate": (0.15, 0.05)})
    env._max_steps[:] = 10_000
    pick_and_place(env, 0, (0.15, 0.05), 0.05)
    assert env._held[0] == -1
    assert env._rest_on[0, 0] == 1
    assert np.isclose(env._obj_pos[0, 0, 2], scene.CATALOGUE["plate"].height)


def test_drop_into_a_container_and_carry_its_contents():
    env = scene_with({"red cube": (-0.1, 0.0), "black bowl": (0.0, 0.1), "plate": (0.2, -0.1)})
    env._max_steps[:] = 10_000
    pick_and_place(env, 0, (0.0, 0.1), 0.06)
    assert env._rest_on[0, 0] == 1
    assert np.isclose(env._obj_pos[0, 0, 2], scene.CONTAINER_FLOOR)
    pick_and_place(env, 1, (0.2, -0.1), 0.04)  # the bowl, with the cube inside, onto the plate
    assert env._rest_on[0, 1] == 2 and env._rest_on[0, 0] == 1
    np.testing.assert_allclose(env._obj_pos[0, 0, :2], (0.2, -0.1), atol=0.01)


def test_closing_on_nothing_grasps_nothing_and_plates_are_not_graspable():
    env = scene_with({"plate": (0.0, 0.0)})
    drive(env, (0.0, 0.0, 0.005), -1)
    drive(env, (0.0, 0.0, 0.005), 1, steps=6)
    assert env._held[0] == -1
    assert env._grip_width[0] == 0.0


def test_gripper_stays_in_the_workspace():
    env = scene_with({"red cube": (0.0, 0.0)})
    env._max_steps[:] = 10_000
    for _ in range(60):
        env.step(np.array([[1.0, -1.0, -1.0, 0.0]]))
    np.testing.assert_allclose(env._grip_pos[0], (scene.WORKSPACE_HIGH[0], scene.WORKSPACE_LOW[1],
                                                   scene.WORKSPACE_LOW[2]))


def test_predicates():
    pos = np.zeros((1, 3, 3))
    pos[0, 0, :2] = (-0.2, 0.0)  # a
    pos[0, 1, :2] = (0.0, 0.05)  # b
    pos[0, 2, :2] = (0.2, 0.0)  # c
    rest = np.array([[-1, 0, 1]])  # b rests on a, c on b
    held = np.array([-1])
    out = np.zeros(1, bool)
    left = physics.REGION_NAMES.index("left")
    cases = {
        (physics.ON, 1, 0): True,
        (physics.ON, 2, 0): False,
        (physics.IN, 2, 0): True,  # in, through what it rests on
        (physics.AT_REGION, 0, left): True,
        (physics.AT_REGION, 2, left): False,
        (physics.LEFT_OF, 0, 2): True,
        (physics.LEFT_OF, 2, 0): False,
        (physics.RIGHT_OF, 2, 1): True,
    }
    for goal, expected in cases.items():
        goals = np.full((1, 3, 3), -1)
        goals[0, 0] = goal
        physics.satisfied(goals, pos, rest, held, physics.REGION_ARRAY, out)
        assert out[0] == expected, goal
    goals = np.full((1, 3, 3), -1)
    goals[0, 0] = (physics.ON, 1, 0)
    physics.satisfied(goals, pos, rest, np.array([1]), physics.REGION_ARRAY, out)
    assert not out[0]  # a held object is not "on" anything
    # every case at once, one goal each: goals_hold agrees, satisfied is their conjunction
    goals = np.array([list(cases)])
    holds = np.zeros((1, len(cases)), bool)
    physics.goals_hold(goals, pos, rest, held, physics.REGION_ARRAY, holds)
    assert holds[0].tolist() == list(cases.values())
    physics.satisfied(goals, pos, rest, held, physics.REGION_ARRAY, out)
    assert not out[0]
    goals = np.array([[g for g, ok in cases.items() if ok] + [(-1, -1, -1)]])
    physics.satisfied(goals, pos, rest, held, physics.REGION_ARRAY, out)
    holds = np.zeros(goals.shape[:2], bool)
    physics.goals_hold(goals, pos, rest, held, physics.REGION_ARRAY, holds)
    assert out[0] and holds[0].tolist() == [True] * (goals.shape[1] - 1) + [False]  # unused


def test_goal_codes_cover_every_task():
    for suite in ("spatial", "object", "goal", "long"):
        for task in suite_tasks(suite):
            codes = goal_codes(task, 3)
            assert (codes[: len(task.goals), 0] >= 0).all()
            assert (codes[len(task.goals):, 0] == -1).all()
