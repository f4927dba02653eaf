"""pi0 on a tiny random instance of its real architecture (PaliGemma + the action expert,
under LeRobot's parameter names): the Probe contract, the recorded attention against
transformers' own Gemma, the block mask, the Euler integration, checkpoints, every attack
and both defenses, and bad input."""

import json
import shutil

import numpy as np
import pytest
import torch

pytest.importorskip("transformers")

from vlarmor.attacks.optimise import METHODS, AttackConfig, attack  # noqa: E402
from vlarmor.cli import main  # noqa: E402
from vlarmor.defenses.finetune import DefenseConfig, defend  # noqa: E402
from vlarmor.envs.tabletop import suite_tasks  # noqa: E402
from vlarmor.errors import VlarmorError  # noqa: E402
from vlarmor.policies import load_policy  # noqa: E402
from vlarmor.policies.lerobot import (  # noqa: E402
    PREPROCESSOR,
    VISUAL_ENCODER,
    PI0Policy,
    block_mask,
    load_pi0,
    random_policy,
)
from vlarmor.probe import protocol_mismatches  # noqa: E402

INSTRUCTIONS = ["put the bowl on the plate", "open the top drawer of the cabinet"]
ENCODER = VISUAL_ENCODER + "."


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    words = sorted({w for t in suite_tasks("goal") for w in t.instruction.lower().split()})
    path = tmp_path_factory.mktemp("pi0") / "pi0"
    random_policy("tiny", words, seed=0, action_dim=4, state_dim=5).save(path)
    return path


def _inputs(policy, b=2, grad=False):
    gen = torch.Generator().manual_seed(1)
    images = {c: torch.rand(b, 3, 32, 32, generator=gen).requires_grad_(grad)
              for c in policy.cameras}
    state = torch.rand(b, 5, generator=gen) * 2 - 1
    noise = torch.randn(b, *policy.noise_shape, generator=gen)
    return images, INSTRUCTIONS[:b], state, noise


def test_the_adapter_takes_the_probes_arguments():
    assert protocol_mismatches(PI0Policy) == []


def test_probe_shapes_and_attention_rows(checkpoint):
    policy = load_pi0(checkpoint)
    images, texts, state, noise = _inputs(policy)
    out = policy.probe(images, texts, state, noise=noise)
    n_vis = 16 * 2  # a 4 x 4 grid per camera, agentview then wrist
    assert out.act_attn.shape == (2, 2, 2, 4, n_vis)  # layers, B, heads, action tokens, vis
    assert out.act_attn_logits.shape == out.act_attn.shape
    assert out.txt_attn.shape[:3] == (2, 2, 2) and out.txt_attn.shape[-1] == n_vis
    assert out.txt_mask.shape == out.txt_attn.shape[1:4:2]
    assert out.txt_mask.sum(1).tolist() == [6, 7]  # the instructions' words
    assert out.patch_features.shape == (2, n_vis, 24)  # SigLIP's width
    assert out.image_embedding.shape == out.text_embedding.shape == (2, 32)  # the VLM's
    assert out.actions.shape == (2, 4, 4) and out.action_logits is None
    assert out.vis_grid.num_tokens == n_vis
    for attn in (out.act_attn, out.txt_attn):
        assert attn.min() >= 0 and attn.sum(-1).max() <= 1 + 1e-5
    ratio = out.act_attn.log() - out.act_attn_logits
    assert torch.allclose(ratio, ratio[..., :1].expand_as(ratio), atol=1e-4)


def test_block_mask_is_pi0s():
    """Prefix bidirectional, the state token sees the prefix and itself, the action tokens
    see everything; padding neither attends nor is attended to."""
    pad = torch.tensor([[True, True, False, True, True, True, True]])
    ar = torch.tensor([0, 0, 0, 0, 1, 1, 0])
    expected = torch.tensor([
        [1, 1, 0, 1, 0, 0, 0],
        [1, 1, 0, 1, 0, 0, 0],
        [0, 0, 0, 0, 0, 0, 0],
        [1, 1, 0, 1, 0, 0, 0],
        [1, 1, 0, 1, 1, 0, 0],
        [1, 1, 0, 1, 1, 1, 1],
        [1, 1, 0, 1, 1, 1, 1]], dtype=torch.bool)
    assert torch.equal(block_mask(pad, ar)[0], expected)


def test_the_prefix_layers_are_transformers_gemma(checkpoint):
    """The instruction rows the probe records are those of transformers' eager Gemma run on
    the same prefix embeddings under the bidirectional prefix mask: our layer loop is
    Gemma's, with no scaling of its own."""
    policy = load_pi0(checkpoint)
    images, texts, state, noise = _inputs(policy)
    out = policy.probe(images, texts, state, noise=noise)
    ids, text_mask, spans = policy.tokens(texts)
    emb, pad, _, _ = policy.prefix(policy.pixel_values(images), ids, text_mask)
    allowed = block_mask(pad, torch.zeros(pad.shape[1], dtype=torch.long))
    additive = torch.zeros(allowed.shape).masked_fill(~allowed, torch.finfo(torch.float32).min)
    lm = policy.model.vlm.model.language_model
    lm.set_attn_implementation("eager")
    with torch.no_grad():
        ref = lm(inputs_embeds=emb, attention_mask=additive[:, None],
                 position_ids=torch.cumsum(pad.long(), 1) - 1, output_attentions=True).attentions
    n_img = emb.shape[1] - ids.shape[1]
    for sample, span in enumerate(spans):
        rows = [n_img + j for j in span]
        for layer, attn in enumerate(ref):
            torch.testing.assert_close(out.txt_attn[layer, sample, :, : len(rows)],
                                       attn[sample][:, rows, :32], atol=1e-5, rtol=1e-4)


def test_the_prefix_never_sees_the_suffix(checkpoint):
    policy = load_pi0(checkpoint)
    images, texts, state, noise = _inputs(policy)
    a = policy.probe(images, texts, state, noise=noise)
    b = policy.probe(images, texts, -state, noise=torch.randn_like(noise))
    assert torch.equal(a.txt_attn, b.txt_attn)
    assert not torch.allclose(a.act_attn, b.act_attn)


def test_euler_integration_of_a_hand_set_velocity(checkpoint):
    """A constant velocity c, integrated from t = 1 to 0 in Euler steps, ends at noise - c;
    the actions are then un-normalised with the checkpoint's mean and std."""
    policy = load_pi0(checkpoint)
    head = policy.model.model.action_out_proj
    c = torch.linspace(-1, 1, head.bias.numel())
    with torch.no_grad():
        head.weight.zero_()
        head.bias.copy_(c)
    images, texts, state, noise = _inputs(policy)
    out = policy.probe(images, texts, state, noise=noise)
    torch.testing.assert_close(out.actions, (noise - c)[..., :4], atol=1e-6, rtol=1e-6)
    mean, std = policy.stats["action.mean"], policy.stats["action.std"]
    torch.testing.assert_close(policy.unnormalise_actions(out.actions),
                               (noise - c)[..., :4] * std + mean)
    torch.testing.assert_close(policy.normalise_actions(policy.unnormalise_actions(out.actions)),
                               out.actions, atol=1e-5, rtol=1e-5)


def test_gradients_reach_the_image_and_only_the_visual_encoder(checkpoint):
    policy = load_pi0(checkpoint)
    for p in policy.model.parameters():
        p.requires_grad_(False)
    for p in policy.visual_encoder.parameters():
        p.requires_grad_(True)
    images, texts, state, noise = _inputs(policy, grad=True)
    out = policy.probe(images, texts, state, noise=noise)
    (out.act_attn.sum() + out.actions.square().sum() + out.patch_features.sum()).backward()
    assert all(images[c].grad is not None and images[c].grad.abs().sum() > 0
               for c in policy.cameras)
    grads = {n for n, p in policy.model.named_parameters() if p.grad is not None}
    assert grads and all(n.startswith(ENCODER) for n in grads)


def _counting(calls: dict[str, int], key: str):
    def hook(*_) -> None:
        calls[key] += 1
    return hook


def test_gradient_checkpointing_gives_the_same_outputs_and_gradients(checkpoint):
    runs = []
    for checkpointing in (False, True):
        policy = load_policy(f"pi0:{checkpoint}", gradient_checkpointing=checkpointing)
        calls = {"siglip": 0, "gemma": 0}
        # a submodule's hooks: transformers recomputes a layer through its forward, not a call
        for layer in policy.visual_encoder.vision_model.encoder.layers:
            layer.layer_norm1.register_forward_hook(_counting(calls, "siglip"))
        for layer in (*policy.model.vlm.model.language_model.layers, *policy.model.expert.layers):
            layer.input_layernorm.register_forward_hook(_counting(calls, "gemma"))
        images, texts, state, noise = _inputs(policy, grad=True)
        out = policy.probe(images, texts, state, noise=noise)
        (out.act_attn.sum() + out.txt_attn.sum() + out.actions.square().sum()).backward()
        runs.append((out, [images[c].grad for c in policy.cameras], dict(calls)))
    (plain, plain_grads, plain_calls), (ckpt, ckpt_grads, ckpt_calls) = runs
    # 2 SigLIP layers per camera; 2 prefix layers and 2 expert layers per Euler step, each
    # run once more in the backward pass
    steps, cameras = policy.steps, len(policy.cameras)
    assert plain_calls == {"siglip": 2 * cameras, "gemma": 2 + 2 * steps}
    assert ckpt_calls == {k: 2 * v for k, v in plain_calls.items()}
    assert ckpt.act_attn.shape == plain.act_attn.shape  # nothing recorded twice
    torch.testing.assert_close(ckpt.act_attn, plain.act_attn)
    torch.testing.assert_close(ckpt.txt_attn, plain.txt_attn)
    torch.testing.assert_close(ckpt.actions, plain.actions)
    for a, b in zip(plain_grads, ckpt_grads, strict=True):
        assert a.abs().sum() > 0
        torch.testing.assert_close(a, b, atol=1e-6, rtol=1e-4)


def test_checkpoint_round_trip_is_bit_exact_under_lerobots_names(checkpoint, tmp_path):
    policy = load_pi0(checkpoint)
    names = set(policy.model.state_dict())
    for name in ("model.paligemma_with_expert.paligemma.lm_head.weight",
                 "model.paligemma_with_expert.paligemma.model.multi_modal_projector.linear.weight",
                 "model.paligemma_with_expert.paligemma.model.vision_tower.vision_model."
                 "embeddings.patch_embedding.weight",
                 "model.paligemma_with_expert.paligemma.model.language_model.layers.0.self_attn."
                 "q_proj.weight",
                 "model.paligemma_with_expert.gemma_expert.model.layers.1.mlp.down_proj.weight",
                 "model.paligemma_with_expert.gemma_expert.model.norm.weight",
                 "model.paligemma_with_expert.gemma_expert.lm_head.weight",
                 "model.state_proj.weight", "model.action_in_proj.weight",
                 "model.action_time_mlp_in.weight", "model.action_time_mlp_out.bias",
                 "model.action_out_proj.weight"):
        assert name in names
    assert not any("embed_tokens" in n for n in names)  # tied to lm_head, as LeRobot saves
    policy.save(tmp_path / "again")
    again = load_pi0(tmp_path / "again")
    a, b = policy.model.state_dict(), again.model.state_dict()
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    assert all(torch.equal(policy.stats[k], again.stats[k]) for k in policy.stats)
    images, texts, state, noise = _inputs(policy)
    assert torch.equal(policy.probe(images, texts, state, noise=noise).actions,
                       again.probe(images, texts, state, noise=noise).actions)


def test_closed_loop_actions_come_in_chunks(checkpoint):
    policy = load_policy(f"pi0:{checkpoint}")
    rng = np.random.default_rng(0)
    obs = {"agentview_rgb": rng.integers(0, 255, (3, 32, 32, 3), dtype=np.uint8),
           "wrist_rgb": rng.integers(0, 255, (3, 32, 32, 3), dtype=np.uint8),
           "joint_states": rng.normal(size=(3, 5)).astype(np.float32)}
    texts = [INSTRUCTIONS[0]] * 3
    first = policy.act(obs, texts)
    assert first.shape == (3, 4) and np.isfinite(first).all()
    assert all(len(q) == 3 for q in policy._queues.values())  # the rest of each chunk
    policy.reset([1])
    assert 1 not in policy._queues
    # an episode reset with its seed acts the same alone, in another slot, as in a batch
    policy.reset([0, 1, 2], [5, 6, 7])
    together = policy.act(obs, texts, env_ids=[0, 1, 2])
    policy.reset([9], [6])
    alone = policy.act({k: v[1:2] for k, v in obs.items()}, texts[1:2], env_ids=[9])
    np.testing.assert_allclose(alone[0], together[1], atol=1e-5)
    policy.reset([9], [99])  # another seed: other noise, another action
    other = policy.act({k: v[1:2] for k, v in obs.items()}, texts[1:2], env_ids=[9])
    assert not np.allclose(other[0], together[1], atol=1e-4)


@pytest.mark.parametrize("method", sorted(METHODS))
def test_every_attack_runs_one_step(method, checkpoint, demos, tmp_path):
    cfg = AttackConfig(method, f"pi0:{checkpoint}", [demos], str(tmp_path / "patch"),
                       steps=1, batch_size=2, val_every=1, val_frames=2)
    path = attack(cfg)
    meta = json.loads((tmp_path / "patch.json").read_text())
    assert path.is_file() and meta["policy"] == cfg.policy
    assert len(meta["loss_curve"]) == (0 if method == "random" else 1)


@pytest.mark.parametrize("method", ["sarf", "af"])
def test_both_defenses_run_one_step_and_train_only_the_encoder(method, checkpoint, demos,
                                                               tmp_path):
    spec = f"pi0:{checkpoint}"
    out = defend(DefenseConfig(method, spec, [demos], str(tmp_path / "d"), steps=1,
                               batch_size=2, pool=1))
    before = load_policy(spec).model.state_dict()
    after = load_policy(f"pi0:{out}").model.state_dict()
    changed = {k for k in before if not torch.equal(before[k], after[k])}
    assert changed and all(k.startswith(ENCODER) for k in changed)


def test_bad_checkpoints_are_named(checkpoint, tmp_path):
    for name, message in (("tokenizer.json", "missing its tokenizer"),
                          (PREPROCESSOR, "has no observation.state.mean"),
                          ("model.safetensors", "missing model.safetensors")):
        broken = tmp_path / name
        shutil.copytree(checkpoint, broken)
        (broken / name).unlink()
        with pytest.raises(VlarmorError, match=message):
            load_pi0(broken)
    other = tmp_path / "other"
    shutil.copytree(checkpoint, other)
    cfg = json.loads((other / "config.json").read_text())
    (other / "config.json").write_text(json.dumps({**cfg, "type": "smolvla"}))
    with pytest.raises(VlarmorError, match="not a pi0 checkpoint"):
        load_pi0(other)
    with pytest.raises(VlarmorError, match="reads 5 joint states, got 3"):
        load_pi0(checkpoint).normalise_state(torch.zeros(1, 3))


def test_cli_bad_pi0_checkpoint_exits_2(tmp_path, capsys):
    assert main(["evaluate", "--policy", f"pi0:{tmp_path / 'nothing'}", "--suite", "goal",
                 "--episodes-per-task", "1", "--out", str(tmp_path / "e")]) == 2
    assert "checkpoint directory not found" in capsys.readouterr().err
