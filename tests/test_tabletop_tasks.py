"""Suites, their shipped initial states, and the scripted expert."""

import json

import numpy as np
import pytest

from vlarmor.envs.tabletop import SUITES, TabletopVecEnv, physics, scene, suite_tasks
from vlarmor.envs.tabletop.expert import CLOSE, EXPERTS, ScriptedExpert, StateExpert
from vlarmor.envs.tabletop.tasks import (
    INIT_STATE_DIR,
    generate_init_states,
    load_init_states,
    relabellings,
)
from vlarmor.errors import VlarmorError


def test_shipped_initial_states_are_the_generated_ones():
    shipped = json.loads((INIT_STATE_DIR / "goal.json").read_text())
    assert json.loads(json.dumps(generate_init_states("goal"))) == shipped


@pytest.mark.parametrize("suite", SUITES)
def test_initial_states_are_valid(suite):
    env = TabletopVecEnv(suite, num_envs=10)
    for k in (0, 17, 49):
        env.reset(seed=0, options={"task_ids": list(range(10)), "init_state_ids": [k] * 10})
        out = np.zeros(10, bool)
        physics.satisfied(env._goals, env._obj_pos, env._rest_on, env._held,
                          physics.REGION_ARRAY, out)
        assert not out.any(), "no task starts solved"
    for task, states in zip(suite_tasks(suite), load_init_states(suite), strict=True):
        for state in states:
            xy = np.array([o[:2] for o in state["objects"]])
            free = [i for i, o in enumerate(state["objects"]) if o[4] < 0]
            for a in free:
                for b in free:
                    if a < b:
                        ra = scene.CATALOGUE[task.objects[a]].radius
                        rb = scene.CATALOGUE[task.objects[b]].radius
                        assert np.linalg.norm(xy[a] - xy[b]) >= ra + rb, (task.name, a, b)


def test_spatial_suite_tells_the_bowls_apart_only_by_relation():
    tasks = suite_tasks("spatial")
    assert len({t.objects for t in tasks}) == 1
    assert len({t.instruction for t in tasks}) == 10
    assert tasks[0].objects[0] == tasks[0].objects[1] == "black bowl"


@pytest.mark.parametrize("kind", EXPERTS)
@pytest.mark.parametrize("suite", SUITES)
def test_expert_solves_every_task(suite, kind):
    env = TabletopVecEnv(suite, num_envs=20)
    env.reset(seed=0, options={"task_ids": [i % 10 for i in range(20)],
                               "init_state_ids": [3 + i // 10 * 20 for i in range(20)]})
    expert = EXPERTS[kind](env, noise=0.1, seed=0, perturb=0.05)
    while (info := env.step(expert.act())[4])["active"].any():
        pass
    assert env._success.all(), np.flatnonzero(~env._success)
    goals = [len(t.goals) for t in env.tasks]
    assert info["goals"].tolist() == goals and info["goals_reached"].tolist() == goals


def test_a_long_episode_reports_its_first_goal_before_it_succeeds():
    env = TabletopVecEnv("long", num_envs=10)
    env.reset(seed=0, options={"task_ids": list(range(10)), "init_state_ids": [0] * 10})
    expert = ScriptedExpert(env, noise=0.0, seed=0)
    partway = np.zeros(10, bool)  # one goal reached, the episode still running
    while (info := env.step(expert.act())[4])["active"].any():
        partway |= info["active"] & (info["goals_reached"] == 1)
    assert (info["goals"] == 2).all() and partway.all() and env._success.all()
    env.reset_envs([0], [0], [1], [0])
    assert env._info()["goals_reached"][0] == 0  # a reset forgets them


def test_perturbation_bursts_push_off_course_and_the_labels_correct_them():
    env = TabletopVecEnv("object", num_envs=20)
    env.reset(seed=1)
    expert = ScriptedExpert(env, noise=0.0, seed=0, perturb=0.1)
    steps = burst_steps = 0
    while True:
        actions, labels = expert.act_and_label()
        off = np.abs(actions[:, :3] - labels[:, :3]).max(1) > 1e-9
        burst_steps += int((off & env._active).sum())
        steps += int(env._active.sum())
        assert np.array_equal(actions[:, 3], labels[:, 3])  # the gripper follows the expert
        if not env.step(actions)[4]["active"].any():
            break
    assert 0.1 < burst_steps / steps < 0.5
    assert env._success.mean() >= 0.9


@pytest.mark.parametrize("suite", ["spatial", "long"])
def test_the_state_experts_command_depends_on_the_state_alone(suite):
    env = TabletopVecEnv(suite, num_envs=10)
    env.reset(seed=3)
    driver = StateExpert(env, noise=0.1, seed=0, perturb=0.05)
    while True:
        actions, labels = driver.act_and_label()
        # a fresh expert, with no history, labels every state as the one that drove there
        assert np.array_equal(StateExpert(env).act_and_label()[1][env._active],
                              labels[env._active])
        if not env.step(actions)[4]["active"].any():
            break
    assert env._success.mean() >= 0.9


def test_at_the_grasp_pose_reached_another_way_the_state_expert_closes():
    # where a policy, not the expert, brought the open fingers down around the object: the
    # phase machine, still approaching, asks to go back up; the state expert closes
    env = TabletopVecEnv("object", num_envs=1)
    env.reset(seed=0)
    phase, state = ScriptedExpert(env), StateExpert(env)
    s = env.state()
    task = env.tasks[0]
    a = task.goals[0][1]
    obj = s["obj_pos"][0, a]
    half = scene.catalogue_arrays()["half"][s["obj_cat"][0, a]]
    env._grip_pos[0] = obj + np.array([0.002, -0.002, min(0.35 * half[2], 0.015)])
    env._grip_width[0] = scene.GRIPPER_MAX_WIDTH
    label = state.act_and_label()[1][0]
    assert label[3] == 1.0 and np.all(label[:3] == 0) and state.phase[0] == CLOSE
    assert phase.act_and_label()[1][0][2] > 0.5  # up, towards its waypoint
    for _ in range(4):
        env.step(state.act())
    assert env.state()["held"][0] == a


def test_perturbation_rate_is_checked():
    env = TabletopVecEnv("object", num_envs=1)
    with pytest.raises(ValueError, match="perturbation rate"):
        ScriptedExpert(env, perturb=1.5)


def test_early_closes_shut_the_fingers_out_of_reach_and_the_labels_open_them():
    env = TabletopVecEnv("spatial", num_envs=20)
    env.reset(seed=2)
    expert = ScriptedExpert(env, noise=0.0, seed=0, early_close=0.05)
    steps = early = 0
    while True:
        s = env.state()
        reach = expert._within_reach(s)
        actions, labels = expert.act_and_label()
        closing = (actions[:, 3] > 0) & (labels[:, 3] < 0) & env._active
        assert not (closing & reach).any()  # never where the fingers could take an object
        assert np.all(actions[closing, :3] == 0)  # and holding still
        early += int(closing.sum())
        steps += int(env._active.sum())
        held_before = s["held"].copy()
        if not env.step(actions)[4]["active"].any():
            break
        assert not ((env.state()["held"] >= 0) & (held_before < 0) & closing).any()
    assert 0.01 < early / steps < 0.2
    assert env._success.mean() >= 0.9


def test_early_close_rate_is_checked():
    env = TabletopVecEnv("object", num_envs=1)
    with pytest.raises(ValueError, match="early-close rate"):
        ScriptedExpert(env, early_close=-0.1)


def test_a_spatial_scene_relabelled_exchanges_the_bowls_where_the_relation_says():
    left, right = suite_tasks("spatial")[:2]
    original = load_init_states("spatial")[0][0]
    (to_right,) = [r for r in relabellings("spatial", 0, 0) if r.task_id == 1]
    assert (to_right.source_task, to_right.init_state_id) == (0, 0)
    assert to_right.slots == (1, 0, 2, 3, 4, 5)
    moved = to_right.state["objects"]
    assert moved[0] == original["objects"][1] and moved[1] == original["objects"][0]
    assert moved[2:] == original["objects"][2:]
    xy = np.array([o[:2] for o in moved])
    assert right.constraint(xy) and not left.constraint(xy)


def test_relabellings_are_valid_initial_states_of_their_task():
    for k in (0, 9):
        for source in range(10):
            for r in relabellings("spatial", source, k):
                task = suite_tasks("spatial")[r.task_id]
                assert r.task_id != source and task.arrange is None
                xy = np.array([o[:2] for o in r.state["objects"]])
                assert task.constraint is None or task.constraint(xy)
                rest = [o[4] for o in r.state["objects"]]
                assert all(rest[i] == j for i, j in task.stacked)
    # the scene of "the bowl on the wooden box": the bowl still rests on the box, renumbered
    for r in relabellings("spatial", 7, 0):
        bowl = r.slots.index(0)
        assert r.state["objects"][bowl][4] == 5


def test_goal_scenes_serve_every_other_goal_and_object_scenes_none():
    assert sorted(r.task_id for r in relabellings("goal", 3, 0)) == [0, 1, 2, 4, 5, 6, 7, 8, 9]
    assert relabellings("object", 0, 0) == []  # each task has its own objects
    with pytest.raises(VlarmorError, match="unknown initial state 50"):
        relabellings("spatial", 0, 50)


def test_a_relabelled_scene_starts_unsolved_and_the_expert_solves_it():
    items = [r for t in range(10) for r in relabellings("spatial", t, 2)][:20]
    env = TabletopVecEnv("spatial", num_envs=len(items))
    env.reset_to_states(range(len(items)), [r.task_id for r in items],
                        [r.state for r in items], [r.init_state_id for r in items],
                        list(range(len(items))))
    out = np.zeros(len(items), bool)
    physics.satisfied(env._goals, env._obj_pos, env._rest_on, env._held,
                      physics.REGION_ARRAY, out)
    assert not out.any()
    assert [t.task_id for t in env.tasks] == [r.task_id for r in items]
    expert = ScriptedExpert(env, noise=0.1, seed=0)
    expert.reset(list(range(len(items))))
    while env.step(expert.act())[4]["active"].any():
        pass
    assert env._success.all(), np.flatnonzero(~env._success)
