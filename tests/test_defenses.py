"""Defense objectives against hand-computed values, and the teacher-student loop: only the
visual encoder trains, the result loads as a policy, a killed run resumes exactly."""

import json
import math

import pytest
import torch
from safetensors.torch import load_file

from vlarmor.cli import main
from vlarmor.defenses import finetune as finetune_module
from vlarmor.defenses.finetune import DefenseConfig, defend
from vlarmor.defenses.objectives import (
    af_loss,
    feature_anchor_loss,
    geometric_loss,
    js_divergence,
    language_mask,
    pcad_loss,
)
from vlarmor.errors import VlarmorError
from vlarmor.policies import load_policy


def test_feature_anchor_loss_by_hand():
    z_s = torch.tensor([[[1.0, 0.0], [0.0, 2.0]]])
    z_t = torch.tensor([[[3.0, 0.0], [1.0, 0.0]]])
    assert feature_anchor_loss(z_s, z_t).item() == pytest.approx(0.5)  # cosines 1 and 0


def test_pcad_loss_by_hand():
    # P = softmax(0, 0) = (1/2, 1/2), Q = softmax(log 3, 0) = (3/4, 1/4)
    s_t = torch.zeros(1, 1, 1, 1, 2)
    s_s = torch.tensor([math.log(3.0), 0.0]).reshape(1, 1, 1, 1, 2)
    m = (0.625, 0.375)
    kl_p = 0.5 * math.log(0.5 / m[0]) + 0.5 * math.log(0.5 / m[1])
    kl_q = 0.75 * math.log(0.75 / m[0]) + 0.25 * math.log(0.25 / m[1])
    assert pcad_loss(s_t, s_s).item() == pytest.approx(0.5 * (kl_p + kl_q), rel=1e-5)
    assert pcad_loss(s_t, s_t).item() == pytest.approx(0.0, abs=1e-7)
    # symmetric, and tau sharpens: scores scaled by 2 at tau 2 are the same distributions
    assert pcad_loss(s_s, s_t).item() == pytest.approx(pcad_loss(s_t, s_s).item())
    assert pcad_loss(2 * s_t, 2 * s_s, tau_attn=2.0).item() == pytest.approx(
        pcad_loss(s_t, s_s).item())


def test_pcad_loss_reads_the_last_three_layers():
    s_t = torch.zeros(4, 1, 1, 1, 2)
    s_s = torch.zeros(4, 1, 1, 1, 2)
    s_s[0] = torch.tensor([5.0, -5.0])  # a difference in the first layer is not read
    assert pcad_loss(s_t, s_s).item() == pytest.approx(0.0, abs=1e-7)


def test_js_divergence_is_bounded_by_log2():
    p = torch.tensor([1.0, 0.0])
    q = torch.tensor([0.0, 1.0])
    assert js_divergence(p, q).item() == pytest.approx(math.log(2), rel=1e-5)


def test_geometric_loss_by_hand():
    z_s = torch.tensor([[[1.0, 0.0], [0.0, 1.0]]])  # Gram: identity
    z_t = torch.tensor([[[1.0, 0.0], [2.0, 0.0]]])  # Gram: all ones
    # both tokens relevant: M = 1 everywhere, the two off-diagonal errors of 1 over 4
    assert geometric_loss(z_s, z_t, torch.ones(1, 2)).item() == pytest.approx(0.5)
    # only token 0 relevant: M_00 alone, where both Grams are 1
    assert geometric_loss(z_s, z_t, torch.tensor([[1.0, 0.0]])).item() == pytest.approx(0.0)
    # m = (1, 1/2): M = [[1, 1/4], [1/4, 1/16]], errors on the off-diagonal only
    m = torch.tensor([[1.0, 0.5]])
    want = (2 / 4) / (1 + 2 / 4 + 1 / 16)
    assert geometric_loss(z_s, z_t, m).item() == pytest.approx(want, rel=1e-6)


def test_language_mask_takes_the_max_over_real_words():
    a = torch.zeros(3, 1, 2, 3, 4)  # [L, B, heads, Q_txt, N]
    a[:, :, :, 0] = torch.tensor([0.1, 0.2, 0.3, 0.4])
    a[:, :, :, 1] = torch.tensor([0.4, 0.3, 0.2, 0.1])
    a[:, :, :, 2] = 1.0  # padding
    mask = torch.tensor([[True, True, False]])
    m = language_mask(a, mask)
    assert torch.allclose(m, torch.tensor([[0.4, 0.3, 0.3, 0.4]]))


def test_af_loss_by_hand():
    frozen = torch.zeros(1, 2, 2)
    assert af_loss(torch.ones(1, 2, 2), 2 * torch.ones(1, 2, 2), frozen).item() == \
        pytest.approx(1.0 + 4.0)


def test_ablation_weights():
    def weights(**kw):
        return DefenseConfig("sarf", "tiny-ar", [], "x", **kw).weights

    assert weights() == {"feat": 0.5, "pcad": 1.0, "geo": 0.3}
    assert weights(only="pcad") == {"pcad": 1.0}
    assert weights(without="geo") == {"feat": 0.5, "pcad": 1.0}
    assert DefenseConfig("af", "tiny-ar", [], "x").weights == {"af": 1.0}
    for bad in (dict(only="feat"), dict(without="x"), dict(only="pcad", without="geo")):
        with pytest.raises(VlarmorError):
            DefenseConfig("sarf", "tiny-ar", [], "x", **bad)
    with pytest.raises(VlarmorError, match="unknown defense"):
        DefenseConfig("magic", "tiny-ar", [], "x")
    assert DefenseConfig("af", "tiny-ar", [], "x").pool_attacks == ("edpa",)
    with pytest.raises(VlarmorError, match="'agsd,magic'"):
        DefenseConfig("sarf", "tiny-ar", [], "x", attacks="agsd,magic")
    with pytest.raises(VlarmorError, match="a pool of as many"):
        DefenseConfig("sarf", "tiny-ar", [], "x", attacks="agsd,uada,upa", pool=2)


def _cfg(method, demos, out, **kw):
    return DefenseConfig(method, "tiny-ar", [demos], str(out), suite="goal", steps=2,
                         batch_size=4, pool=2, checkpoint_every=1, **kw)


@pytest.mark.parametrize("method", ["sarf", "af"])
def test_only_the_visual_encoder_changes(method, demos, tmp_path):
    before = load_policy("tiny-ar", "goal").model.state_dict()
    out = defend(_cfg(method, demos, tmp_path / method))
    after = load_policy(f"tiny-ar:{out}").model.state_dict()
    changed = {k for k in before if not torch.equal(before[k], after[k])}
    assert changed, "the visual encoder did not train"
    assert all(k.startswith("visual.") for k in changed), sorted(changed)[:5]


def test_a_killed_defense_resumes_where_it_stopped(demos, tmp_path, monkeypatch):
    whole = defend(_cfg("sarf", demos, tmp_path / "whole"))
    save = finetune_module.save_state

    def crash_after_first_checkpoint(*args, **kwargs):
        save(*args, **kwargs)
        raise KeyboardInterrupt

    monkeypatch.setattr(finetune_module, "save_state", crash_after_first_checkpoint)
    with pytest.raises(KeyboardInterrupt):
        defend(_cfg("sarf", demos, tmp_path / "killed"))
    monkeypatch.setattr(finetune_module, "save_state", save)
    resumed = defend(_cfg("sarf", demos, tmp_path / "killed"))
    a = load_policy(f"tiny-ar:{whole}").model.state_dict()
    b = load_policy(f"tiny-ar:{resumed}").model.state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)
    # the resumed run's time is that of the one step it took, not of both
    record = json.loads((resumed / "config.json").read_text())["defense"]
    assert (record["steps"], record["steps_this_run"]) == (2, 1)


def test_the_pool_patches_take_their_attacks_in_turn(demos, tmp_path):
    out = defend(_cfg("sarf", demos, tmp_path / "mixed", attacks="agsd,edpa"))
    assert json.loads((out / "config.json").read_text())["defense"]["attacks"] == [
        "agsd", "edpa"]
    pool = {k[2:]: v for k, v in load_file(out / "defend_state.safetensors").items()
            if k.startswith("t.pool.")}
    gen = torch.Generator().manual_seed(0)  # the pool's first draw (DefenseConfig.seed)
    start = [torch.rand(pool["pool.0"].shape, generator=gen) for _ in range(2)]
    # step 1 moved patch 1 by one EDPA signed step of 2/255; step 0 moved patch 0 by one
    # Adam step of AGSD, about the learning rate (0.02) where its gradient is not zero
    inside = (start[1] > 0.01) & (start[1] < 0.99)
    step = (pool["pool.1"] - start[1])[inside].abs()
    assert torch.allclose(step, torch.full_like(step, 2 / 255))
    assert (pool["pool.0"] - start[0]).abs().max() > 0.015


def test_defend_bad_input_exits_2(tmp_path, capsys):
    assert main(["defend", "--method", "magic", "--policy", "tiny-ar", "--suite", "goal",
                 "--out", str(tmp_path / "d")]) == 2
    assert "unknown defense 'magic'" in capsys.readouterr().err


@pytest.mark.parametrize("kind", ["oft", "flow"])
@pytest.mark.parametrize("method", ["sarf", "af"])
def test_both_defenses_run_on_the_other_architectures(kind, method, demos, tmp_path):
    cfg = DefenseConfig(method, f"tiny-{kind}", [demos], str(tmp_path / "d"), suite="object",
                        steps=1, batch_size=4, pool=1)
    out = defend(cfg)
    assert load_policy(f"tiny-{kind}:{out}").cfg.kind == kind
