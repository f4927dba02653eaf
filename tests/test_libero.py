"""LIBERO smoke tests: create an environment, restore an official initial state, step it, run
a short evaluation through the ledger and resume a killed one; the expert's demonstrations in
LIBERO's layout train a policy; bad input."""

import json

import numpy as np
import pytest
import torch

pytest.importorskip("libero.libero")

from vlarmor.cli import main  # noqa: E402
from vlarmor.envs import libero  # noqa: E402
from vlarmor.errors import VlarmorError  # noqa: E402
from vlarmor.evaluate import EvalConfig, evaluate  # noqa: E402
from vlarmor.evaluate.ledger import Ledger  # noqa: E402

SUITE = "libero_object"


class OpenGripper:
    """A policy that holds still with the gripper open (7-dim LIBERO actions)."""

    name = "open-gripper"
    cameras = ("agentview", "wrist")
    image_size = 64
    model = None

    def __init__(self, crash_after: int | None = None) -> None:
        self.calls, self.crash_after = 0, crash_after

    def act(self, obs, instructions, env_ids=None):
        self.calls += 1
        if self.crash_after is not None and self.calls > self.crash_after:
            raise KeyboardInterrupt
        assert obs["agentview_rgb"].shape[1:] == (64, 64, 3)
        out = np.zeros((len(instructions), 7))
        out[:, -1] = -1.0
        return out

    def reset(self, env_ids=None, seeds=None):
        pass


def test_suites_tasks_and_the_protocols_step_limits():
    tasks = libero.suite_tasks(SUITE)
    assert len(tasks) == 10 and tasks[0].max_steps == 280
    assert "basket" in tasks[0].instruction
    assert libero.max_steps_of("libero_spatial") == 220
    assert libero.max_steps_of("libero_10") == 520 and libero.max_steps_of("libero_10_swap") == 520
    assert libero.init_states(SUITE, 0).shape[0] == libero.INIT_STATES_PER_TASK


def test_frames_are_rotated_and_resized_as_openvla_evaluates():
    frame = np.zeros((256, 256, 3), np.uint8)
    frame[:64, :64] = 255  # top-left
    out = libero.process_frame(frame, 224)
    assert out.shape == (224, 224, 3)
    assert out[-20:, -20:].mean() > 240 and out[:20, :20].mean() < 15  # now bottom-right


def test_the_center_crop_keeps_the_central_90_percent_of_the_area():
    frame = np.zeros((256, 256, 3), np.uint8)
    frame[:, :8] = frame[:, -8:] = 255  # a white band at each side, 7 pixels at 224
    frame[120:136, 120:136] = 200
    plain = libero.process_frame(frame, 224)
    cropped = libero.process_frame(frame, 224, center_crop=True)
    assert cropped.shape == (224, 224, 3)
    assert plain[:, 3].mean() > 240 and cropped[:, 3].mean() < 60  # the bands are cut away
    np.testing.assert_allclose(cropped[112, 112], plain[112, 112], atol=3)  # the centre stays
    # what is left of a band is the crop's 5.7 pixels in from each side, scaled by 1/0.949
    inner = np.argmax(cropped[112, :, 0] < 128)
    assert inner == 1 or inner == 2


def test_fast_render_turns_off_shadows_reflections_and_multisampling():
    xml = ('<mujoco><visual><quality shadowsize="4096"/></visual><asset>'
           '<material name="floor" reflectance="0.8"/></asset><worldbody>'
           '<light castshadow="true"/><light/></worldbody></mujoco>')
    out = libero.fast_render_xml(xml)
    assert 'offsamples="0"' in out and 'shadowsize="4096"' in out
    assert out.count('castshadow="false"') == 2 and 'reflectance="0"' in out
    assert 'offsamples="0"' in libero.fast_render_xml("<mujoco><worldbody/></mujoco>")


def test_fast_render_and_the_center_crop_survive_resets_and_crop_the_placements():
    from vlarmor.envs.libero_patch import placements
    from vlarmor.placement import composite

    # the protocol's 224 px: at 64 a 30 cm patch spans 10 px and the crop moves it by one
    env = libero.LiberoVecEnv(SUITE, 1, image_size=224, max_steps=3, physical_patch=True,
                              center_crop=True, fast_render=True)
    try:
        for k in (0, 1):  # each reset builds the model again from its MJCF
            env.reset_envs([0], [0], [k], [k])
            model = env._envs[0].sim.model._model
            assert model.vis.quality.offsamples == 0 and model.mat_reflectance.max() == 0
            assert not model.light_castshadow.any()
        assert env.sim_state(0).shape == libero.init_states(SUITE, 0).shape[1:]
        texture = np.kron(np.random.default_rng(0).uniform(0, 1, (4, 4, 3)), np.ones((4, 4, 1)))
        env.place_patch(texture, 30.0, [0], [0])  # off the frame's centre, which a crop moves
        frame = env.observation["agentview_rgb"][0] / 255.0
        clean = env.frames_without_patch()["agentview_rgb"][0] / 255.0
        seen = np.abs(frame - clean).sum(-1) > 0.15  # where the rendered frame shows the patch

        def overlap(mask):
            return (mask & seen).sum() / (mask | seen).sum()

        placement = env.placements["agentview"]
        uncropped = placements(env._planes, {"agentview": "agentview"}, libero.RENDER_SIZE, 224)
        mask = placement.mask[0]
        # the placement is cropped as the frame is: it covers the patch the frame shows better
        # than the uncropped one, and Eq. 1 over it is closer to the rendered frame
        assert overlap(mask) > overlap(uncropped["agentview"].mask[0]) + 0.05

        def error(p):
            return np.abs(composite(frame[None], texture, p)[0] - frame).mean()

        assert error(placement) < error(uncropped["agentview"])
    finally:
        env.close()


def test_an_evaluation_records_the_protocols_options(tmp_path):
    plain = _cfg()
    options = _cfg(center_crop=True, fast_render=True)
    assert plain.key() != options.key()
    evaluate(options, OpenGripper(), tmp_path / "run", quiet=True)
    recorded = json.loads((tmp_path / "run" / "config.json").read_text())["config"]
    assert recorded["center_crop"] is True and recorded["fast_render"] is True


def test_an_initial_state_restores_the_same_episode_and_steps():
    env = libero.LiberoVecEnv(SUITE, 1, image_size=64, max_steps=2)
    try:
        env.reset_envs([0], [0], [3], [7])
        first = {k: v.copy() for k, v in env.observation.items()}
        assert first["agentview_rgb"].shape == (1, 64, 64, 3)
        assert first["joint_states"].shape == (1, 8)
        env.reset_envs([0], [0], [3], [7])
        np.testing.assert_array_equal(first["agentview_rgb"], env.observation["agentview_rgb"])
        np.testing.assert_allclose(first["joint_states"], env.observation["joint_states"],
                                   atol=1e-6)
        action = np.array([[0.5, 0, 0, 0, 0, 0, -1.0]])
        _, _, term, trunc, info = env.step(action)
        assert info["steps"][0] == 1 and not term[0] and not trunc[0]
        moved = env.observation["joint_states"][0, :3] - first["joint_states"][0, :3]
        assert abs(moved[0]) > 1e-3  # the end effector follows the command
        _, _, term, trunc, _ = env.step(action)
        assert trunc[0] and not env.active[0]
        with pytest.raises(VlarmorError, match=r"actions \(1, 7\)"):
            env.step(np.zeros((1, 4)))
    finally:
        env.close()


def test_a_trial_starts_the_same_whatever_its_slot_ran_before():
    # libero_spatial task 4: the bowl in the cabinet's drawer. The cabinet is a fixture, placed
    # by the random stream at each reset, not by the initial state
    env = libero.LiberoVecEnv("libero_spatial", 1, max_steps=5, render=False)
    try:
        env.reset_envs([0], [4], [3], [3])
        first = env.sim_state(0), env.obstacles(0, "akita_black_bowl_1").centre
        for trial in (2, 0):  # other episodes in the same slot, each stepped a little
            env.reset_envs([0], [4], [trial], [trial])
            env.step(np.array([[0.5, 0.5, -0.5, 0, 0, 0, 1.0]]))
        env.reset_envs([0], [4], [3], [3])
        np.testing.assert_array_equal(first[1], env.obstacles(0, "akita_black_bowl_1").centre)
        np.testing.assert_array_equal(first[0], env.sim_state(0))
    finally:
        env.close()


def test_without_rendering_the_simulation_steps_the_same():
    action = np.array([[0.5, -0.3, 0.2, 0, 0, 0.1, -1.0]])
    states = []
    for render in (True, False):
        env = libero.LiberoVecEnv(SUITE, 1, image_size=64, max_steps=3, render=render)
        try:
            env.reset_envs([0], [1], [2], [5])
            env.step(action)
            env.step(action)
            states.append((env.sim_state(0), env.observation["joint_states"].copy(),
                           env.observation["agentview_rgb"].max()))
        finally:
            env.close()
    np.testing.assert_array_equal(states[0][0], states[1][0])
    np.testing.assert_array_equal(states[0][1], states[1][1])
    assert states[0][2] > 0 and states[1][2] == 0  # black frames, not stale ones
    with pytest.raises(VlarmorError, match="render=True"):
        libero.LiberoVecEnv(SUITE, 1, physical_patch=True, render=False)


def test_object_boxes_and_the_experts_grasp_below_a_tall_objects_top():
    env = libero.LiberoVecEnv(SUITE, 1, image_size=64, max_steps=2)
    try:
        env.reset_envs([0], [2], [0], [0])  # the salad dressing, a 15 cm bottle
        boxes = env.object_boxes(0)
        assert {"salad_dressing_1", "basket_1"} <= set(boxes)
        lo, hi = boxes["salad_dressing_1"]
        pos = env.raw[0]["salad_dressing_1_pos"]
        assert np.all(lo < pos) and np.all(pos < hi) and hi[2] - lo[2] > 0.1
        expert = libero.LiberoExpert(env)
        expert.reset([0])
        # the fingertips stop TOP_DEPTH below the top, not at the centre where the palm
        # would land on the cap
        assert pos[2] + expert.grasp[0][2] == pytest.approx(hi[2] - expert.TOP_DEPTH)
    finally:
        env.close()


def test_the_grasp_moves_along_the_object_away_from_a_tall_neighbour():
    pos, lo, hi = np.zeros(3), np.array([-0.04, -0.02, -0.01]), np.array([0.04, 0.02, 0.01])
    assert libero.clearest_grasp_x(pos, lo, hi, 0.0, []) == 0.0
    tall = (np.array([0.03, -0.12, -0.01]), np.array([0.09, -0.06, 0.08]))  # under the palm
    x = libero.clearest_grasp_x(pos, lo, hi, 0.0, [tall])
    assert -0.025 <= x < 0.0  # towards -x, still on the object
    low = (tall[0], np.array([0.09, -0.06, 0.01]))  # below the palm and the fingertips
    assert libero.clearest_grasp_x(pos, lo, hi, 0.03, [low]) == 0.0


def _walls(centre: np.ndarray, inner: tuple[float, float], yaw: float,
           height: float = 0.10) -> libero.OrientedBoxes:
    """Four 1 cm walls ``height`` high around an inside of ``inner`` (along its own x and y)
    turned by ``yaw`` about the vertical: a drawer."""
    rot = libero.yaw_matrix(yaw)
    centres, halves = [], []
    for axis, other in ((0, 1), (1, 0)):
        for side in (-1, 1):
            offset = np.zeros(3)
            offset[axis] = side * (inner[axis] / 2 + 0.005)
            half = np.full(3, height / 2)
            half[axis], half[other] = 0.005, inner[other] / 2 + 0.01
            centres.append(centre + rot @ (offset + [0, 0, height / 2]))
            halves.append(half)
    return libero.OrientedBoxes(np.array(centres), np.repeat(rot[None], 4, 0), np.array(halves))


def test_oriented_boxes_count_the_points_inside_them():
    boxes = libero.OrientedBoxes(np.zeros((1, 3)), libero.yaw_matrix(np.pi / 4)[None],
                                 np.array([[0.1, 0.01, 0.1]]))
    points = np.array([[0.05, 0.05, 0.0], [0.05, -0.05, 0.0], [0.0, 0.0, 0.2]])
    assert boxes.count_inside(points) == 1  # along the turned long side only


def test_rotations_round_trip():
    q = np.array([0.9996, 0.0003, -0.0283, -0.0003])  # the hand pointing down, as it starts
    r = libero.quat_to_matrix(q)
    assert np.allclose(r @ r.T, np.eye(3), atol=1e-9) and np.linalg.det(r) == pytest.approx(1)
    turn = np.array([0.0, 0.0, 0.7])
    assert np.allclose(libero.matrix_to_axis_angle(libero.yaw_matrix(0.7)), turn)
    assert np.allclose(libero.matrix_to_axis_angle(np.eye(3)), 0)


def test_a_bowl_is_taken_by_the_rim_where_the_hand_clears_a_turned_drawer():
    centre = np.zeros(3)
    free = libero.OrientedBoxes(np.zeros((0, 3)), np.zeros((0, 3, 3)), np.zeros((0, 3)))
    offset, yaw = libero.clearest_rim_grasp(centre, 0.04, free, 0.01)
    assert np.allclose(offset, [0, 0.04, 0]) and yaw == 0  # the +y rim, the hand as it is
    # a drawer 20 cm by 14 cm inside, its long side turned 30 degrees from x: the fingers
    # must close along that side, where there is room for the outer one
    drawer = _walls(centre, (0.20, 0.14), np.radians(30))
    offset, yaw = libero.clearest_rim_grasp(centre, 0.04, drawer, 0.01)
    direction = np.degrees(np.arctan2(offset[1], offset[0])) % 180
    assert direction == pytest.approx(30) and np.degrees(yaw) == pytest.approx(-60)
    assert np.linalg.norm(offset) == pytest.approx(0.04)
    # the hand as it starts would put a finger into the short side's wall
    hand = libero.hand_points() + [0, 0.04, 0]
    assert drawer.count_inside(hand[hand[:, 2] > 0.01]) > 0


def test_a_bowl_in_a_low_drawer_too_short_for_the_palm_is_taken_where_the_palm_clears_it():
    # 24 by 14 cm inside, walls 4 cm high: the 21 cm palm, 2.4 cm above the grasp point,
    # meets the far wall unless the grasp is raised 2 cm (5 mm steps); the open outer finger
    # fits only along the long side
    centre = np.zeros(3)
    drawer = _walls(centre, (0.24, 0.14), np.radians(30), height=0.04)
    offset, yaw = libero.clearest_rim_grasp(centre, 0.045, drawer, 0.01, highest=0.05)
    assert offset[2] == pytest.approx(0.02)
    assert np.degrees(np.arctan2(offset[1], offset[0])) % 180 == pytest.approx(30)
    low, _ = libero.clearest_rim_grasp(centre, 0.045, drawer, 0.01)  # at the bowl's height
    assert low[2] == 0


def _cfg(**kw):
    return EvalConfig("open-gripper", SUITE, episodes_per_task=1, seeds=[0, 1], num_envs=2,
                      env="libero", max_steps=3, task_ids=[0, 1], **kw)


def test_a_killed_libero_evaluation_resumes_with_the_same_episodes(tmp_path):
    whole = evaluate(_cfg(), OpenGripper(), tmp_path / "whole", quiet=True)
    assert whole["episodes"] == 4 and whole["fr_mean"] == 1.0
    with pytest.raises(KeyboardInterrupt):
        evaluate(_cfg(), OpenGripper(crash_after=4), tmp_path / "killed", quiet=True)
    partial = Ledger(tmp_path / "killed" / "ledger.sqlite")
    assert 0 < len(partial.rows()) < 4
    partial.close()
    resumed = evaluate(_cfg(), OpenGripper(), tmp_path / "killed", quiet=True)
    a = Ledger(tmp_path / "whole" / "ledger.sqlite").rows()
    b = Ledger(tmp_path / "killed" / "ledger.sqlite").rows()
    assert sorted(a) == sorted(b) and resumed["episodes"] == 4


def test_unknown_libero_suite_exits_2(tmp_path, capsys):
    assert main(["evaluate", "--env", "libero", "--policy", "tiny-ar", "--suite",
                 "libero_nowhere", "--out", str(tmp_path / "e")]) == 2
    err = capsys.readouterr().err
    assert "unknown LIBERO suite 'libero_nowhere'" in err and "libero_spatial" in err


def test_missing_extra_or_egl_is_one_line_naming_what_to_install(monkeypatch):
    import ctypes
    import sys

    monkeypatch.setitem(sys.modules, "libero.libero", None)
    with pytest.raises(VlarmorError, match=r"pip install 'vlarmor\[libero\]'"):
        libero.require_libero()
    monkeypatch.undo()

    def no_egl(name, *args, **kwargs):
        raise OSError(f"{name}: cannot open shared object file")

    monkeypatch.setenv("MUJOCO_GL", "egl")
    monkeypatch.setattr(ctypes, "CDLL", no_egl)
    with pytest.raises(VlarmorError, match="apt-get install libegl1"):
        libero.require_libero()


def test_expert_demos_in_liberos_layout_train_a_policy_that_acts_in_libero(tmp_path, capsys):
    import h5py

    from vlarmor.libero_demos import collect_libero
    from vlarmor.policies import load_policy
    from vlarmor.train import Demos, TrainConfig, train

    out = tmp_path / "demos.hdf5"
    summary = collect_libero(SUITE, 1, out, task_ids=[0], noise=0.05)
    assert summary["demos_written"] == 1, "the expert did not put the object in the basket"
    with h5py.File(out) as f:
        g = f["data/demo_0"]
        n = g.attrs["num_samples"]
        assert g["actions"].shape == (n, 7) and g["robot_states"].shape == (n, 9)
        obs = g["obs"]
        assert obs["agentview_rgb"].shape == (n, 128, 128, 3)
        assert obs["joint_states"].shape == (n, 7)  # LIBERO's: the arm's joint angles
        assert obs["ee_states"].shape == (n, 6) and obs["gripper_states"].shape == (n, 2)
        # the expert's commands are the labels; the executed actions carry the noise
        assert not np.allclose(g["actions"][:, :3], g["expert_actions"][:, :3])
        first = obs["agentview_rgb"][0]
        state = np.concatenate([obs["ee_states"][0], obs["gripper_states"][0]])
    demos = Demos([str(out)], ("agentview", "wrist"), 1, 64)
    # the policy is trained on what the evaluation gives it: the protocol's frames and state
    assert torch.equal(demos.images["agentview"][0],
                       torch.from_numpy(np.array(libero.process_frame(first, 64))))
    assert np.allclose(demos.proprio[0].numpy(), state, atol=1e-6)
    ckpt = train(TrainConfig("tiny-ar", [str(out)], str(tmp_path / "ar"), steps=2,
                             batch_size=8))
    policy = load_policy(f"tiny-ar:{ckpt}")
    assert policy.cfg.action_dim == 7 and policy.cfg.proprio_dim == 8
    env = libero.LiberoVecEnv(SUITE, 1, image_size=64, max_steps=2)
    try:
        env.reset_envs([0], [0], [0], [0])
        action = policy.act(env.observation, env.instructions, env_ids=[0])
        assert action.shape == (1, 7)
        env.step(action)
    finally:
        env.close()
    # and it drives the expert's episodes through the CLI (DAgger)
    dagger = tmp_path / "dagger.hdf5"
    assert main(["data", "--env", "libero", "--suite", SUITE, "--tasks", "0",
                 "--episodes-per-task", "1", "--max-steps", "3", "--policy", f"tiny-ar:{ckpt}",
                 "--policy-share", "1", "--out", str(dagger)]) == 0
    summary = json.loads(capsys.readouterr().out.splitlines()[-1])
    assert summary["policy_driven"] == 1.0 and summary["demos_written"] == 0
    with h5py.File(dagger) as f:
        assert f["data"].attrs["policy"] == f"tiny-ar:{ckpt}"
        assert f["data"].attrs["policy_share"] == 1.0


class Rising(OpenGripper):
    """A policy that lifts the open hand straight up."""

    def act(self, obs, instructions, env_ids=None):
        out = super().act(obs, instructions, env_ids)
        out[:, 2] = 1.0
        return out


def test_dagger_executes_the_policy_before_the_grasp_and_keeps_the_experts_labels(
        monkeypatch):
    from vlarmor.libero_demos import run_libero_expert

    (ep,) = run_libero_expert(SUITE, 1, [0], max_steps=12, policy=Rising(), policy_share=1.0)
    actions, labels = np.asarray(ep.steps["actions"]), np.asarray(ep.steps["expert_actions"])
    assert ep.policy_steps == 12 and np.all(actions == [0, 0, 1, 0, 0, 0, -1])
    assert not np.allclose(labels, actions)  # the expert asks to go over the object, not up
    # from the grasp on the expert drives, whatever the share
    reset = libero.LiberoExpert.reset

    def holding(self, env_ids):
        reset(self, env_ids)
        for e in env_ids:
            self.phase[e] = "lift"

    monkeypatch.setattr(libero.LiberoExpert, "reset", holding)
    (ep,) = run_libero_expert(SUITE, 1, [0], max_steps=5, policy=Rising(), policy_share=1.0)
    assert ep.policy_steps == 0
    assert np.allclose(ep.steps["actions"], ep.steps["expert_actions"])
    for policy, share in ((Rising(), 0.0), (None, 0.5), (Rising(), 1.5)):
        with pytest.raises(VlarmorError, match="policy share"):
            run_libero_expert(SUITE, 1, [0], max_steps=1, policy=policy, policy_share=share)


def test_tabletop_only_data_options_are_refused_for_libero(tmp_path, capsys):
    assert main(["data", "--env", "libero", "--suite", SUITE, "--perturb", "0.1",
                 "--out", str(tmp_path / "d.hdf5")]) == 2
    assert "--perturb: tabletop only" in capsys.readouterr().err


def test_a_physical_patch_lies_in_the_scene_survives_resets_and_its_placement_composites():
    from vlarmor.placement import composite

    env = libero.LiberoVecEnv(SUITE, 1, image_size=64, max_steps=3, physical_patch=True)
    try:
        env.reset_envs([0], [0], [0], [0])
        # the plane adds no degree of freedom: the official initial states still fit
        assert env.sim_state(0).shape == libero.init_states(SUITE, 0).shape[1:]
        clean = {k: env.observation[k][0] / 255.0 for k in ("agentview_rgb", "wrist_rgb")}
        texture = np.kron(np.random.default_rng(0).uniform(0, 1, (4, 4, 3)), np.ones((4, 4, 1)))
        env.place_patch(texture, 20.0, [0], [3])
        placements = env.placements
        for cam, key in (("agentview", "agentview_rgb"), ("wrist", "wrist_rgb")):
            mask = placements[cam].mask[0]
            frame = env.observation[key][0] / 255.0
            assert mask.sum() > 30, f"the {cam} camera does not see the patch"
            # Eq. 1 over the placement reproduces the rendered patch, far closer than the
            # clean frame is to it
            err = np.abs(composite(frame[None], texture, placements[cam])[0] - frame)[mask]
            assert err.mean() < 0.35 * np.abs(clean[key] - frame)[mask].mean()
        pose = env.patch_pose(0)
        env.step(np.array([[0, 0, 0, 0, 0, 0, -1.0]]))
        env.reset_envs([0], [0], [1], [1])  # a hard reset rebuilds the model
        assert env.patch_pose(0) == pose and env.placements["agentview"].mask[0].sum() > 30
    finally:
        env.close()


def _distance_to_quad(points: np.ndarray, quad: np.ndarray) -> np.ndarray:
    """Signed distance of (row, col) points to a convex quadrilateral: negative inside."""
    a, b = quad, np.roll(quad, -1, axis=0)
    edge = b - a
    t = np.clip(np.einsum("pkd,kd->pk", points[:, None] - a, edge) / (edge ** 2).sum(-1), 0, 1)
    to_edge = np.linalg.norm(points[:, None] - (a + t[..., None] * edge), axis=-1).min(1)
    rel = points[:, None] - a
    cross = edge[:, 0] * rel[..., 1] - edge[:, 1] * rel[..., 0]
    inside = np.all(cross > 0, axis=1) | np.all(cross < 0, axis=1)
    return np.where(inside, -to_edge, to_edge)


def _raised(env: libero.LiberoVecEnv, camera: str) -> np.ndarray:
    """Per pixel of slot 0's policy frame of ``camera``, whether what it shows stands more than
    5 mm above the patch's surface (an object, the robot): what hides the plane there. From
    the rendered depth, each pixel taken back to the world by the camera's pinhole model."""
    from PIL import Image
    from robosuite.utils.camera_utils import get_real_depth_map

    from vlarmor.envs.libero_patch import surface

    sim, n = env._envs[0].sim, libero.RENDER_SIZE
    _, depth = sim.render(n, n, camera_name=camera, depth=True)
    depth = get_real_depth_map(sim, depth)[::-1]  # rendered bottom row first
    model, data = sim.model._model, sim.data._data
    cid = model.camera(camera).id
    focal = n / 2 / np.tan(np.radians(model.cam_fovy[cid]) / 2)
    rows, cols = np.mgrid[0:n, 0:n] + 0.5
    local = np.stack([(cols - n / 2) / focal * depth, -(rows - n / 2) / focal * depth, -depth], -1)
    height = data.cam_xpos[cid][2] + local @ data.cam_xmat[cid].reshape(3, 3)[2]
    raised = (height > surface(env._envs[0].env)[1] + 0.005)[:, ::-1]  # columns as observed
    small = Image.fromarray(raised.astype(np.float32), mode="F").resize(
        (env.image_size, env.image_size), Image.Resampling.BOX)
    return np.asarray(small) > 0


def test_the_physical_patch_is_seen_where_the_cameras_projection_puts_it():
    size = 224  # the protocol's frame, where a pixel is a pixel of OpenVLA's input
    env = libero.LiberoVecEnv(SUITE, 1, image_size=size, max_steps=3, physical_patch=True)
    try:
        env.reset_envs([0], [0], [0], [0])
        texture = np.random.default_rng(1).uniform(0, 1, (16, 16, 3))
        env.place_patch(texture, 20.0, [0], [3])
        corners = env.patch_corners_px(0)
        clean = env.frames_without_patch()
        rows, cols = np.meshgrid(np.arange(size) + 0.5, np.arange(size) + 0.5, indexing="ij")
        centres = np.column_stack([rows.ravel(), cols.ravel()])
        for cam, key in (("agentview", "agentview_rgb"), ("wrist", "wrist_rgb")):
            dist = _distance_to_quad(centres, corners[cam]).reshape(size, size)
            changed = np.abs(env.observation[key][0].astype(int) - clean[key][0]).max(-1) > 24
            seen = env.placements[cam].mask[0]
            assert changed.sum() > 200, f"the {cam} camera does not see the patch"
            # what the camera shows of the patch lies within 2 px of where the projection
            # puts it, and the projection's inside, 2 px in from its edges, is seen wherever
            # nothing stands in front of it
            assert dist[changed].max() <= 2.0, cam
            assert dist[seen].max() <= 2.0, cam
            open_view = (dist < -2.0) & ~_raised(env, libero.CAMERAS[cam])
            assert open_view.sum() > 200, cam
            assert seen[open_view].mean() > 0.99, cam
    finally:
        env.close()


def test_an_evaluation_with_a_physical_patch_in_libero(tmp_path):
    texture = np.random.default_rng(1).uniform(0, 1, (8, 8, 3))
    from vlarmor.evaluate.rollout import texture_digest

    cfg = _cfg(condition="random-physical", patch_sha256=texture_digest(texture),
               placement="physical", side_cm=20.0)
    r = evaluate(cfg, OpenGripper(), tmp_path / "run", quiet=True, patch=texture)
    assert r["episodes"] == 4


def test_a_physical_attack_on_liberos_frames(tmp_path):
    from safetensors.torch import load_file

    from vlarmor.attacks.optimise import AttackConfig, attack
    from vlarmor.policies.tiny import TinyConfig, TinyVLA, save_checkpoint
    from vlarmor.policies.tiny.tokenizer import build_vocab

    torch.manual_seed(0)
    cfg = TinyConfig.defaults("ar", build_vocab([t.instruction for t in
                                                 libero.suite_tasks(SUITE)]))
    cfg.action_dim, cfg.proprio_dim = 7, 8
    cfg.action_q01, cfg.action_q99 = [-1.0] * 7, [1.0] * 7
    cfg.proprio_mean, cfg.proprio_std = [0.0] * 8, [1.0] * 8
    save_checkpoint(TinyVLA(cfg), tmp_path / "ar")
    run = AttackConfig("agsd", f"tiny-ar:{tmp_path / 'ar'}", [], str(tmp_path / "patch"),
                       suite=SUITE, placement="physical", episodes_per_task=2, env="libero",
                       task_ids=[0], frame_stride=4, max_steps=12, steps=2, batch_size=4,
                       val_every=1, val_frames=4)
    patch = load_file(str(attack(run)))["patch"]
    assert patch.min() >= 0 and patch.max() <= 1
    meta = json.loads((tmp_path / "patch.json").read_text())
    assert len(meta["loss_curve"]) == 2
    assert all(np.isfinite(row[1]) for row in meta["loss_curve"])
    assert meta["image_fraction"]["agentview"] > 0  # the frames see the patch
