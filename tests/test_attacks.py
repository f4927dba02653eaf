"""The attack loop: every method runs against every tiny architecture, the patch stays a
printable image, the optimised objective improves on held-out frames, and a killed attack
resumes exactly."""

import json

import pytest
import torch
from safetensors.torch import load_file

from vlarmor.attacks import optimise
from vlarmor.attacks.optimise import METHODS, AttackConfig, attack
from vlarmor.envs.tabletop import suite_tasks
from vlarmor.errors import VlarmorError
from vlarmor.policies.tiny import TinyConfig, TinyVLA, save_checkpoint
from vlarmor.policies.tiny.tokenizer import build_vocab


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory):
    vocab = build_vocab([t.instruction for t in suite_tasks("goal")])
    root = tmp_path_factory.mktemp("ckpt")
    out = {}
    for kind in ("ar", "oft", "flow"):
        torch.manual_seed(0)
        save_checkpoint(TinyVLA(TinyConfig.defaults(kind, vocab)), root / kind)
        out[kind] = root / kind
    return out


@pytest.mark.parametrize("kind", ["ar", "oft", "flow"])
@pytest.mark.parametrize("method", sorted(METHODS))
def test_every_method_runs_on_every_architecture(method, kind, demos, checkpoints, tmp_path):
    cfg = AttackConfig(method, f"tiny-{kind}:{checkpoints[kind]}", [demos],
                       str(tmp_path / "patch"), steps=2, batch_size=4, val_every=1,
                       val_frames=4)
    path = attack(cfg)
    patch = load_file(str(path))["patch"]
    assert patch.shape == (3, 14, 14)  # 5% of 64 x 64
    assert patch.min() >= 0 and patch.max() <= 1
    meta = json.loads((tmp_path / "patch.json").read_text())
    assert meta["method"] == method and meta["weights"] == METHODS[method]
    assert (tmp_path / "patch.png").is_file()
    if method != "random":
        assert len(meta["loss_curve"]) == 2 and len(meta["val_curve"]) == 2


def test_agsd_raises_the_attention_on_the_patch_of_held_out_frames(demos, checkpoints,
                                                                    tmp_path):
    cfg = AttackConfig("agsd-attn", f"tiny-ar:{checkpoints['ar']}", [demos],
                       str(tmp_path / "p"), steps=30, batch_size=8, val_every=30,
                       val_frames=16, lr=0.05)
    from vlarmor.policies import load_policy

    policy = load_policy(cfg.policy)
    run = optimise.Attack(cfg, policy, optimise.Frames(cfg.data, policy, cfg.val_fraction))
    run.val_batch, run.val_placement = run._val_batch()
    start = run.validate(torch.rand(3, run.side, run.side,
                                    generator=torch.Generator().manual_seed(cfg.seed)), {})
    run.run()
    meta = json.loads((tmp_path / "p.json").read_text())
    assert meta["best_val"] < start


def test_agsd_weights_are_the_terms_shares_of_the_first_gradient(demos, checkpoints):
    """Each AGSD term is divided by its gradient norm at the first step, whatever its raw
    magnitude (L_attn's is about 1 / N_vis), and the divisors are then held."""
    from vlarmor.policies import load_policy

    cfg = AttackConfig("agsd", f"tiny-ar:{checkpoints['ar']}", [demos], "unused", batch_size=8)
    policy = load_policy(cfg.policy)
    run = optimise.Attack(cfg, policy, optimise.Frames(cfg.data, policy, cfg.val_fraction))
    gen = torch.Generator().manual_seed(0)
    batch = run.frames.batch(run.frames.train[:8], policy)
    delta = torch.rand(3, run.side, run.side, generator=gen).requires_grad_(True)
    terms = run.terms(batch, delta, run._placements(batch, gen))
    scale: dict[str, float] = {}
    optimise.update_scale("agsd", terms, delta, scale, run.parallel)
    assert set(scale) == set(METHODS["agsd"])
    for name, w in METHODS["agsd"].items():
        (g,) = torch.autograd.grad(w * terms[name] / scale[name], delta, retain_graph=True)
        assert float(g.norm()) == pytest.approx(abs(w), rel=1e-4)
    held = dict(scale)
    optimise.update_scale("agsd", {k: 2 * t for k, t in terms.items()}, delta, scale,
                          run.parallel)
    assert scale == held
    single: dict[str, float] = {}
    optimise.update_scale("agsd-attn", {"attn": terms["attn"]}, delta, single, run.parallel)
    assert single == {}  # one term: Adam does not see its scale


def test_a_killed_attack_resumes_exactly(demos, checkpoints, tmp_path, monkeypatch):
    cfg = dict(method="agsd", policy=f"tiny-oft:{checkpoints['oft']}", data=[demos],
               steps=4, batch_size=4, val_every=2, val_frames=4)
    whole = load_file(str(attack(AttackConfig(out=str(tmp_path / "whole"), **cfg))))["patch"]
    save = optimise.Attack._save

    def crash_after_first_save(self, state):
        save(self, state)
        raise KeyboardInterrupt

    monkeypatch.setattr(optimise.Attack, "_save", crash_after_first_save)
    with pytest.raises(KeyboardInterrupt):
        attack(AttackConfig(out=str(tmp_path / "killed"), **cfg))
    monkeypatch.setattr(optimise.Attack, "_save", save)
    resumed = load_file(str(attack(AttackConfig(out=str(tmp_path / "killed"), **cfg))))["patch"]
    assert torch.equal(whole, resumed)


def test_unknown_method_is_named():
    with pytest.raises(VlarmorError, match="unknown attack 'pgd'"):
        AttackConfig("pgd", "tiny-ar", [], "x")


def test_heatmaps_of_a_clean_and_a_patched_rollout(checkpoints, tmp_path):
    import numpy as np

    from vlarmor.evaluate.rollout import DigitalPatch, PhysicalPatch
    from vlarmor.policies import load_policy
    from vlarmor.report.heatmaps import rollout_heatmaps

    policy = load_policy(f"tiny-ar:{checkpoints['ar']}")
    texture = np.random.default_rng(0).uniform(0, 1, (14, 14, 3))
    for patch in (DigitalPatch(texture, 64), PhysicalPatch(texture, 20.0)):
        path = tmp_path / f"{type(patch).__name__}.png"
        out = rollout_heatmaps(policy, "goal", 0, 0, patch, path)
        assert path.is_file()
        mass = out["attn_on_patch_tokens"]
        clean, patched = mass["clean"], mass["patched"]
        assert len(clean) == len(patched) == 130  # a random policy runs to the step limit
        assert all(0.0 <= m <= 1.0 for m in clean + patched)
        assert max(patched) > 0.0


def test_evaluate_heatmaps_draws_only_the_tasks_asked_for(checkpoints, tmp_path):
    import numpy as np
    from PIL import Image

    from vlarmor.cli import main

    png = tmp_path / "patch.png"
    Image.fromarray(np.random.default_rng(0).integers(0, 255, (14, 14, 3), np.uint8)).save(png)
    out = tmp_path / "run"
    assert main(["evaluate", "--policy", f"tiny-ar:{checkpoints['ar']}", "--suite", "goal",
                 "--episodes-per-task", "1", "--seeds", "0", "--tasks", "3", "--patch", str(png),
                 "--heatmaps", "--out", str(out)]) == 0
    assert sorted(p.name for p in (out / "heatmaps").glob("*.png")) == ["task3.png"]


def test_printability_terms_and_only_the_patch_gets_gradients(demos, checkpoints, tmp_path):
    from vlarmor.policies import load_policy

    cfg = AttackConfig("agsd", f"tiny-flow:{checkpoints['flow']}", [demos], str(tmp_path / "p"),
                       steps=2, batch_size=4, val_every=1, val_frames=4, tv_weight=0.5,
                       nps_weight=0.5)
    policy = load_policy(cfg.policy)
    run = optimise.Attack(cfg, policy, optimise.Frames(cfg.data, policy, cfg.val_fraction))
    run.run()
    assert all(p.grad is None and not p.requires_grad for p in policy.model.parameters())
    meta = json.loads((tmp_path / "p.json").read_text())
    assert meta["config"]["tv_weight"] == 0.5 and len(meta["loss_curve"]) == 2


def test_an_attack_writes_into_a_folder_that_does_not_exist_yet(demos, checkpoints, tmp_path):
    cfg = AttackConfig("agsd", f"tiny-ar:{checkpoints['ar']}", [demos],
                       str(tmp_path / "new" / "folder" / "patch"), steps=2, batch_size=4,
                       val_every=1, val_frames=4)
    assert attack(cfg).is_file()


@pytest.mark.parametrize("out", ["agsd-area0.01", "agsd-area0.01.safetensors"])
def test_a_dot_in_the_patch_name_stays_in_it(out, demos, checkpoints, tmp_path):
    cfg = AttackConfig("random", f"tiny-ar:{checkpoints['ar']}", [demos], str(tmp_path / out))
    assert attack(cfg) == tmp_path / "agsd-area0.01.safetensors"
    assert {p.name for p in tmp_path.iterdir()} == {
        "agsd-area0.01.safetensors", "agsd-area0.01.png", "agsd-area0.01.json"}
