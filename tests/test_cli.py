"""The command line: data, render, demo, and one-line errors with exit status 2."""

import subprocess
import sys

import h5py
import numpy as np
import pytest

from vlarmor.cli import main


@pytest.mark.parametrize(
    ("args", "named"),
    [
        (["render", "--suite", "kitchen"], "kitchen"),
        (["render", "--suite", "goal", "--tasks", "3,12"], "unknown task 12"),
        (["data", "--suite", "spatial", "--episodes-per-task", "0", "--out", "x.hdf5"], "got 0"),
        (["data", "--suite", "spatial", "--relabel", "-1", "--out", "x.hdf5"], "got -1"),
        (["render", "--patch-pose", "0.9,0,0,10"], "off the table"),
        (["render", "--patch-pose", "a,b"], "a,b"),
        (["render", "--patch", "missing.png"], "missing.png"),
        (["frobnicate"], "frobnicate"),
    ],
)
def test_bad_input_is_one_line_with_status_2(args, named, tmp_path):
    result = subprocess.run([sys.executable, "-m", "vlarmor", *args], capture_output=True,
                            text=True, cwd=tmp_path, timeout=300)
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1, result.stderr
    assert named in lines[0]
    assert "Traceback" not in result.stderr


def test_data_writes_robomimic_layout(tmp_path):
    out = tmp_path / "spatial.hdf5"
    assert main(["data", "--suite", "spatial", "--episodes-per-task", "1", "--out", str(out),
                 "--noise", "0.05"]) == 0
    with h5py.File(out) as f:
        data = f["data"]
        assert data.attrs["num_demos"] == 10
        assert "language_instruction" in data.attrs["problem_info"]
        demo = data["demo_3"]
        n = demo.attrs["num_samples"]
        assert demo.attrs["language_instruction"].startswith("pick up the black bowl")
        assert demo["actions"].shape == (n, 4)
        assert demo["obs/agentview_rgb"].shape == (n, 64, 64, 3)
        assert demo["obs/eye_in_hand_rgb"].dtype == np.uint8
        for key in ("ee_pos", "gripper_states", "joint_states"):
            assert demo[f"obs/{key}"].shape[0] == n
        assert demo["dones"][-1] == 1 and demo["dones"][:-1].sum() == 0
        assert demo["rewards"][-1] == 1.0
        assert np.abs(demo["actions"][:]).max() <= 1.0


def test_render_writes_a_grid_of_every_task(tmp_path):
    out = tmp_path / "grid.png"
    assert main(["render", "--suite", "goal,long", "--size", "32", "--out", str(out)]) == 0
    from PIL import Image

    img = Image.open(out)
    assert img.width > 4 * 32 and img.height > 20 * 32


def test_demo_runs(tmp_path, capsys):
    assert main(["demo", "--out", str(tmp_path), "--policy-episodes", "1"]) == 0
    for name in ("tasks.png", "expert_episodes.png", "summary.md", "summary.json",
                 "attack/agsd.safetensors", "attack/agsd.png", "attack/random.safetensors",
                 "attack/heatmaps/task0.png", "attack/agsd_sarf.safetensors"):
        assert (tmp_path / name).is_file()
    printed = capsys.readouterr().out
    assert "expert success" in printed
    assert "| tiny-ar | object | agsd |" in printed and "| tiny-ar | object | random |" in printed
    assert "the shipped checkpoint" in printed  # SARF, made by `vlarmor defend`
    for condition in ("clean", "agsd-transfer", "agsd"):
        assert f"| tiny-ar + SARF | object | {condition} |" in printed
