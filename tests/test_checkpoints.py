"""Checkpoints: the registry, round trips, and clear errors for bad ones."""

import subprocess
import sys

import pytest
import torch

from vlarmor.errors import VlarmorError
from vlarmor.policies import load_policy
from vlarmor.policies.tiny import TinyConfig, TinyVLA, load_checkpoint, save_checkpoint

VOCAB = ["<pad>", "<unk>", "<bos>", "<act>", "put", "the", "cube"]


@pytest.fixture
def ckpt(tmp_path):
    torch.manual_seed(0)
    model = TinyVLA(TinyConfig.defaults("oft", VOCAB))
    save_checkpoint(model, tmp_path / "oft")
    return model, tmp_path / "oft"


def test_round_trip_is_bit_exact(ckpt):
    model, path = ckpt
    loaded, meta = load_checkpoint(path)
    assert meta["architecture"] == "tiny-oft"
    for (k, a), (k2, b) in zip(model.state_dict().items(), loaded.state_dict().items(),
                               strict=True):
        assert k == k2 and torch.equal(a, b)
    policy = load_policy(f"tiny-oft:{path}")
    assert policy.name == f"tiny-oft:{path}"


def test_bad_checkpoints_are_named(ckpt, tmp_path):
    _, path = ckpt
    with pytest.raises(VlarmorError, match="unknown policy 'tiny-xl'"):
        load_policy("tiny-xl")
    with pytest.raises(VlarmorError, match="not found"):
        load_policy(f"tiny-oft:{tmp_path / 'nowhere'}")
    with pytest.raises(VlarmorError, match="is tiny-oft, not tiny-ar"):
        load_policy(f"tiny-ar:{path}")
    weights = path / "model.safetensors"
    data = weights.read_bytes()
    weights.write_bytes(data[: len(data) // 2])
    with pytest.raises(VlarmorError, match="not a readable safetensors file"):
        load_policy(f"tiny-oft:{path}")
    weights.write_bytes(b"\x80\x04\x95 this is a pickle, not safetensors")
    with pytest.raises(VlarmorError, match="not a readable safetensors file"):
        load_policy(f"tiny-oft:{path}")
    weights.unlink()
    with pytest.raises(VlarmorError, match="missing model.safetensors"):
        load_policy(f"tiny-oft:{path}")


def test_cli_names_a_bad_checkpoint_in_one_line(ckpt, tmp_path):
    _, path = ckpt
    (path / "model.safetensors").write_bytes(b"garbage")
    for spec, named in ((f"tiny-oft:{path}", "model.safetensors"), ("tiny-huge", "tiny-huge")):
        r = subprocess.run([sys.executable, "-m", "vlarmor", "evaluate", "--policy", spec,
                            "--suite", "goal"], capture_output=True, text=True, timeout=120)
        assert r.returncode == 2
        assert len(r.stderr.strip().splitlines()) == 1 and named in r.stderr


def _shipped():
    """(family, suite or None) for every checkpoint the package ships."""
    from vlarmor.policies import CHECKPOINTS, FAMILIES

    found = []
    for name in FAMILIES:
        if (CHECKPOINTS / name / "model.safetensors").is_file():
            found.append((name, None))
        found += [(name, p.parent.name) for p in sorted((CHECKPOINTS / name).glob(
            "*/model.safetensors"))]
    return found


def test_every_shipped_checkpoint_loads_and_acts():
    from vlarmor.envs.tabletop import SUITES

    for suite in SUITES:  # every suite has a tiny-ar: its own, or the multi-task one
        assert load_policy("tiny-ar", suite).cfg.kind == "ar"
    for name, suite in _shipped():
        policy = load_policy(name, suite)
        size = policy.cfg.image_size
        obs = {"agentview_rgb": torch.zeros(2, size, size, 3, dtype=torch.uint8).numpy(),
               "wrist_rgb": torch.zeros(2, size, size, 3, dtype=torch.uint8).numpy(),
               "joint_states": torch.zeros(2, 5).numpy()}
        assert policy.act(obs, ["put the cube in the basket"] * 2).shape == (2, 4)


def test_a_checkpoint_reads_the_joint_states_it_was_trained_on_and_names_too_few():
    policy = load_policy("tiny-ar", "object")
    dim = policy.cfg.proprio_dim
    state = torch.rand(3, dim)
    longer = torch.cat([state, torch.rand(3, 2)], 1)  # joint states appended later
    torch.testing.assert_close(policy.normalise_proprio(longer), policy.normalise_proprio(state))
    with pytest.raises(VlarmorError, match=f"reads {dim} joint states, got {dim - 1}"):
        policy.normalise_proprio(state[:, :-1])


def test_a_family_without_a_shipped_checkpoint_says_so():
    from vlarmor.policies import FAMILIES

    shipped = {n for n, _ in _shipped()}
    for name in set(FAMILIES) - shipped:
        with pytest.raises(VlarmorError, match=f"no shipped checkpoint for {name}"):
            load_policy(name, "goal")


def test_per_suite_checkpoints_serve_their_suite(tmp_path):
    torch.manual_seed(0)
    for suite in ("goal", "long"):
        save_checkpoint(TinyVLA(TinyConfig.defaults("ar", VOCAB + [suite])), tmp_path / suite)
    for suite in ("goal", "long"):
        assert suite in load_policy(f"tiny-ar:{tmp_path}", suite).cfg.vocab
    with pytest.raises(VlarmorError, match="one checkpoint per suite .goal, long.; name the"):
        load_policy(f"tiny-ar:{tmp_path}")
    with pytest.raises(VlarmorError, match="no checkpoint for suite 'spatial'"):
        load_policy(f"tiny-ar:{tmp_path}", "spatial")
    # a multi-task checkpoint beside them serves the other suites
    save_checkpoint(TinyVLA(TinyConfig.defaults("ar", VOCAB + ["all"])), tmp_path)
    assert "all" in load_policy(f"tiny-ar:{tmp_path}", "spatial").cfg.vocab
    assert "goal" in load_policy(f"tiny-ar:{tmp_path}", "goal").cfg.vocab
