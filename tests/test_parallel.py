"""Data parallelism through Accelerate: two CPU processes on gloo take the same steps as one
process with twice the batch, and a data-parallel defense ends with one checkpoint."""

import json
import os
import socket
import subprocess
import sys

import pytest
import torch

pytest.importorskip("accelerate")

from vlarmor.parallel import DataParallel, take  # noqa: E402
from vlarmor.patch import sample_placements  # noqa: E402


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _run(args: list[str], processes: int) -> None:
    launcher = ([sys.executable, "-m", "torch.distributed.run", "--nproc_per_node",
                 str(processes), "--master_port", str(_free_port()), "-m", "vlarmor"]
                if processes > 1
                else [sys.executable, "-m", "vlarmor"])
    env = {**os.environ, "CUDA_VISIBLE_DEVICES": "", "OMP_NUM_THREADS": "1"}
    done = subprocess.run(launcher + args, env=env, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]


def test_two_processes_take_the_steps_of_one_with_twice_the_batch(demos, tmp_path):
    # agsd-attn and uada are means over frames; the InfoNCE terms compare frames with each
    # other and see only their process's rows
    common = ["attack", "--method", "agsd-attn", "--policy", "tiny-ar", "--suite", "goal",
              "--data", demos, "--steps", "3", "--seed", "3"]
    _run([*common, "--batch-size", "4", "--out", str(tmp_path / "one")], 1)
    _run([*common, "--batch-size", "2", "--out", str(tmp_path / "two")], 2)
    one = json.loads((tmp_path / "one.json").read_text())["loss_curve"]
    two = json.loads((tmp_path / "two.json").read_text())["loss_curve"]
    # the losses of the same global batches under the same patch updates (the patches
    # themselves are not compared texel by texel: Adam's first steps move every texel by the
    # step size whatever its gradient, so float noise in texels the loss hardly sees flips
    # their direction)
    assert len(one) == len(two) == 3
    for (_, a, terms_a), (_, b, terms_b) in zip(one, two, strict=True):
        assert abs(a - b) <= 1e-4 * max(1.0, abs(a))
        assert terms_a.keys() == terms_b.keys()

def test_a_data_parallel_defense_writes_one_checkpoint(demos, tmp_path):
    _run(["defend", "--method", "sarf", "--policy", "tiny-ar", "--suite", "goal", "--data",
          demos, "--steps", "2", "--batch-size", "2", "--out", str(tmp_path / "d")], 2)
    assert (tmp_path / "d" / "model.safetensors").is_file()
    assert (tmp_path / "d" / "defend_state.safetensors").is_file()


def test_each_process_takes_its_contiguous_rows_of_every_part_of_a_batch():
    dp = DataParallel()
    dp.rank, dp.world = 1, 2
    gen = torch.Generator().manual_seed(0)
    placements = sample_placements(4, 64, 0.05, gen)
    batch = {"images": {"agentview": torch.arange(4)[:, None]}, "instructions": list("abcd"),
             "noise": None, "placements": {"agentview": placements}}
    mine = take(batch, dp.rows(4))
    assert mine["images"]["agentview"].tolist() == [[2], [3]]
    assert mine["instructions"] == ["c", "d"] and mine["noise"] is None
    assert torch.equal(mine["placements"]["agentview"].mask, placements.mask[2:4])
    assert torch.equal(mine["placements"]["agentview"].origin, placements.origin[2:4])
