"""OpenVLA and OpenVLA-OFT on tiny random instances of their real architectures: the Probe
contract, the recorded attention against transformers' own eager attention, action decoding,
checkpoints under the published names, every attack and both defenses, and bad input."""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

pytest.importorskip("timm")
pytest.importorskip("transformers")

from vlarmor.attacks.optimise import METHODS, AttackConfig, attack  # noqa: E402
from vlarmor.cli import main  # noqa: E402
from vlarmor.defenses.finetune import DefenseConfig, defend  # noqa: E402
from vlarmor.envs.tabletop import suite_tasks  # noqa: E402
from vlarmor.errors import VlarmorError  # noqa: E402
from vlarmor.policies import load_policy  # noqa: E402
from vlarmor.policies.openvla import (  # noqa: E402
    KINDS,
    OpenVLAPolicy,
    check_dtype,
    load_openvla,
    random_policy,
)
from vlarmor.probe import protocol_mismatches  # noqa: E402

INSTRUCTIONS = ["put the bowl on the plate", "open the top drawer of the cabinet"]


def _words() -> list[str]:
    return sorted({w for t in suite_tasks("goal") for w in t.instruction.lower().split()})


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory):
    root = tmp_path_factory.mktemp("openvla")
    out = {}
    for kind in KINDS:
        policy = random_policy(kind, "tiny", _words(), seed=0, action_dim=4, proprio_dim=5)
        policy.save(root / kind)
        out[kind] = root / kind
    return out


def _inputs(policy, b=2, grad=False):
    gen = torch.Generator().manual_seed(1)
    images = {c: torch.rand(b, 3, 64, 64, generator=gen).requires_grad_(grad)
              for c in policy.cameras}
    proprio = torch.rand(b, 5, generator=gen) * 2 - 1
    actions = torch.cat([torch.rand(b, 1, 3, generator=gen) * 2 - 1,
                         torch.tensor([[[1.0]], [[-1.0]]])[:b]], dim=-1)
    return images, INSTRUCTIONS[:b], proprio, actions


def test_the_adapter_takes_the_probes_arguments():
    assert protocol_mismatches(OpenVLAPolicy) == []


@pytest.mark.parametrize("kind", KINDS)
def test_probe_shapes_and_attention_rows(kind, checkpoints):
    policy = load_openvla(checkpoints[kind], kind)
    images, texts, proprio, actions = _inputs(policy)
    out = policy.probe(images, texts, proprio, actions)
    n_vis = 64 * len(policy.cameras)
    q_act = 4 if kind == "openvla" else 8 * 4
    assert out.act_attn.shape == (2, 2, 4, q_act, n_vis)  # layers, B, heads, queries, tokens
    assert out.act_attn_logits.shape == out.act_attn.shape
    assert out.txt_attn.shape[:3] == (2, 2, 4) and out.txt_attn.shape[-1] == n_vis
    assert out.txt_mask.shape == out.txt_attn.shape[1:4:2]
    assert out.patch_features.shape == (2, n_vis, 32 + 48)  # DINOv2 + SigLIP, per token
    assert out.image_embedding.shape == out.text_embedding.shape == (2, 64)
    assert out.vis_grid.num_tokens == n_vis
    if kind == "openvla":
        assert out.action_logits.shape == (2, 1, 4, 256) and out.actions is None
    else:
        assert out.actions.shape == (2, 8, 4) and out.action_logits is None
    for attn in (out.act_attn, out.txt_attn):
        assert attn.min() >= 0 and attn.sum(-1).max() <= 1 + 1e-5
    # the visual columns of a softmax row: exp(logit) / sum, so logits and probabilities agree
    ratio = out.act_attn.log() - out.act_attn_logits
    assert torch.allclose(ratio, ratio[..., :1].expand_as(ratio), atol=1e-4)


@pytest.mark.parametrize("kind", KINDS)
def test_recorded_attention_is_transformers_eager_attention(kind, checkpoints):
    """The rows the probe records are those of transformers' own eager attention, under the
    family's mask (causal for OpenVLA, bidirectional for OFT)."""
    policy = load_openvla(checkpoints[kind], kind)
    images, texts, proprio, actions = _inputs(policy)
    seen = {}
    lm = policy.model.language_model.model

    def grab(_module, _args, kwargs):
        seen.update(kwargs)

    handle = lm.register_forward_pre_hook(grab, with_kwargs=True)
    out = policy.probe(images, texts, proprio, actions)
    handle.remove()
    lm.set_attn_implementation("eager")
    try:
        ref = lm(inputs_embeds=seen["inputs_embeds"], attention_mask=seen["attention_mask"],
                 position_ids=seen["position_ids"], output_attentions=True).attentions
    finally:
        lm.set_attn_implementation("vlarmor_probe")
    mask = seen["attention_mask"][:, 0]
    vis = slice(1, 1 + out.vis_grid.num_tokens)
    for sample in range(2):
        length = int((mask[sample, -1] == 0).sum())  # the last row sees every real position
        causal = bool((mask[sample, :length, :length].triu(1) < 0).any())
        assert causal == (kind == "openvla")
        q = out.act_attn.shape[3]
        # OpenVLA: the sequence ends with the forced tokens; OFT: placeholders, then the stop
        # token, and the read-out sits one position before each placeholder
        first_query = length - q if kind == "openvla" else length - 1 - q - 1
        rows = slice(first_query, first_query + out.act_attn.shape[3])
        for layer, attn in enumerate(ref):
            torch.testing.assert_close(out.act_attn[layer, sample], attn[sample, :, rows, vis],
                                       atol=1e-5, rtol=1e-4)


def test_openvla_teacher_forcing_emits_the_forced_tokens_logits(checkpoints):
    """The logits at the action queries are the language model's next-token logits there: a
    plain causal forward of one sample gives the same."""
    policy = load_openvla(checkpoints["openvla"], "openvla")
    images, texts, proprio, actions = _inputs(policy, b=1)
    out = policy.probe(images, texts, proprio, actions)
    ids, _ = policy.prompts(texts)
    tokens = policy.vocab_size - 1 - policy.bins_of(policy.normalise_actions(actions[:, 0]))
    emb = policy.model.language_model.get_input_embeddings()
    vis = policy.model.projector(policy.model.vision_backbone(policy.pixel_values(images)[0]))
    seq = torch.cat([emb(torch.tensor(ids[0][:1])), vis[0], emb(torch.tensor(ids[0][1:])),
                     emb(tokens[0, :-1])])[None]
    logits = policy.model.language_model(inputs_embeds=seq).logits[0, -4:]
    torch.testing.assert_close(out.action_logits[0, 0], logits[:, policy.action_token_ids],
                               atol=1e-4, rtol=1e-4)


def test_decoding_a_hand_set_logit_vector(checkpoints):
    policy = load_openvla(checkpoints["openvla"], "openvla")
    logits = torch.full((1, 4, 32064), -10.0)
    # token 31999 is the lowest bin, 31744 the highest (clipped onto the last of 255 centres)
    for dim, token in enumerate([31999, 31744, 31999 - 127, 31744]):
        logits[0, dim, token] = 10.0
    a_n = policy.decode_tokens(logits.argmax(-1))
    centres = (np.linspace(-1, 1, 256)[:-1] + np.linspace(-1, 1, 256)[1:]) / 2
    np.testing.assert_allclose(a_n[0].numpy(), [centres[0], centres[254], centres[127],
                                                centres[254]], atol=1e-6)
    env = policy.unnormalise_actions(a_n)[0]
    # q01 -1 / q99 1 on the moves; the gripper (unmasked, OpenVLA's 1 = open) -> +1 = close?
    np.testing.assert_allclose(env[:3].numpy(), [centres[0], centres[254], centres[127]],
                               atol=1e-6)
    assert env[3] == -1.0  # 0.996 -> 2a - 1 > 0 -> open in OpenVLA's convention -> -1 here
    # a forced action maps back to itself within one bin
    forced = torch.tensor([[0.3, -0.7, 0.05, 1.0]])
    back = policy.unnormalise_actions(policy.decode_tokens(
        policy.vocab_size - 1 - policy.bins_of(policy.normalise_actions(forced))))
    assert (back - forced).abs().max() <= 2 / 255 + 1e-6


@pytest.mark.parametrize("kind", KINDS)
def test_gradients_reach_the_image_and_only_the_visual_encoder(kind, checkpoints):
    policy = load_openvla(checkpoints[kind], kind)
    for p in policy.model.parameters():
        p.requires_grad_(False)
    for p in policy.visual_encoder.parameters():
        p.requires_grad_(True)
    images, texts, proprio, actions = _inputs(policy, grad=True)
    out = policy.probe(images, texts, proprio, actions)
    head = out.action_logits if out.action_logits is not None else out.actions
    (out.act_attn.sum() + head.sum() + out.patch_features.sum()).backward()
    assert all(img.grad is not None and img.grad.abs().sum() > 0 for img in images.values())
    encoder = {id(p) for p in policy.visual_encoder.parameters()}
    with_grad = [n for n, p in policy.model.named_parameters() if p.grad is not None]
    assert with_grad and all(n.startswith("vision_backbone.") for n in with_grad)
    assert all(id(p) in encoder for p in policy.model.parameters() if p.grad is not None)


@pytest.mark.parametrize("kind", KINDS)
def test_checkpoint_round_trip_is_bit_exact_under_the_published_names(kind, checkpoints,
                                                                       tmp_path):
    policy = load_openvla(checkpoints[kind], kind)
    policy.save(tmp_path / "again")
    again = load_openvla(tmp_path / "again", kind)
    a, b = policy.model.state_dict(), again.model.state_dict()
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    names = set(a)
    assert "vision_backbone.featurizer.blocks.0.ls1.scale_factor" in names
    assert "vision_backbone.fused_featurizer.attn_pool.latent" in names
    assert {"projector.fc1.weight", "projector.fc3.weight", "language_model.lm_head.weight",
            "language_model.model.layers.0.self_attn.q_proj.weight"} <= names
    if kind == "openvla-oft":
        assert {"action_head.model.fc1.weight", "proprio_projector.fc2.weight"} <= names
    images, texts, proprio, actions = _inputs(policy)
    x, y = policy.probe(images, texts, proprio, actions), again.probe(images, texts, proprio,
                                                                       actions)
    assert torch.equal(x.act_attn, y.act_attn)


@pytest.mark.parametrize("kind", KINDS)
def test_closed_loop_actions_and_chunks(kind, checkpoints):
    policy = load_openvla(checkpoints[kind], kind)
    rng = np.random.default_rng(0)
    obs = {"agentview_rgb": rng.integers(0, 255, (2, 64, 64, 3), dtype=np.uint8),
           "wrist_rgb": rng.integers(0, 255, (2, 64, 64, 3), dtype=np.uint8),
           "joint_states": rng.uniform(-1, 1, (2, 5)).astype(np.float32)}
    chunk = policy.predict(obs, INSTRUCTIONS)
    assert chunk.shape == ((2, 1, 4) if kind == "openvla" else (2, 8, 4))
    assert set(np.unique(chunk[..., -1])) <= {-1.0, 1.0}
    first = policy.act(obs, INSTRUCTIONS)
    np.testing.assert_allclose(first, chunk[:, 0], atol=1e-5)


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("method", sorted(METHODS))
def test_every_attack_runs_one_step(kind, method, checkpoints, demos, tmp_path):
    cfg = AttackConfig(method, f"{kind}:{checkpoints[kind]}", [demos], str(tmp_path / "patch"),
                       steps=1, batch_size=2, val_every=1, val_frames=2)
    path = attack(cfg)
    meta = json.loads((tmp_path / "patch.json").read_text())
    assert path.is_file() and meta["policy"] == cfg.policy
    assert len(meta["loss_curve"]) == (0 if method == "random" else 1)


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("method", ["sarf", "af"])
def test_both_defenses_run_one_step_and_train_only_the_encoder(kind, method, checkpoints, demos,
                                                               tmp_path):
    spec = f"{kind}:{checkpoints[kind]}"
    cfg = DefenseConfig(method, spec, [demos], str(tmp_path / "d"), steps=1, batch_size=2,
                        pool=1)
    out = defend(cfg)
    before = load_policy(spec).model.state_dict()
    after = load_policy(f"{kind}:{out}").model.state_dict()
    changed = {k for k in before if not torch.equal(before[k], after[k])}
    assert changed and all(k.startswith("vision_backbone.") for k in changed)


def test_a_missing_file_is_named(checkpoints, tmp_path):
    for name in ("model.safetensors", "config.json", "tokenizer.json"):
        broken = tmp_path / name
        shutil.copytree(checkpoints["openvla-oft"], broken)
        (broken / name).unlink()
        with pytest.raises(VlarmorError, match=name.split(".")[0]):
            load_openvla(broken, "openvla-oft")
    pickled = tmp_path / "pickled"
    shutil.copytree(checkpoints["openvla-oft"], pickled)
    (pickled / "action_head.safetensors").rename(pickled / "action_head--150000_checkpoint.pt")
    with pytest.raises(VlarmorError, match="is a pickle, which vlarmor does not load"):
        load_openvla(pickled, "openvla-oft")


def test_unknown_unnorm_key_lists_the_known_ones(checkpoints):
    with pytest.raises(VlarmorError, match="unknown unnorm_key 'bridge_orig'; known: random"):
        load_openvla(checkpoints["openvla"], "openvla", unnorm_key="bridge_orig")


def test_a_dtype_the_device_cannot_run():
    with pytest.raises(VlarmorError, match="cannot run"):
        check_dtype(torch.bfloat16, "cuda" if not torch.cuda.is_available() else "meta")


def test_cli_bad_checkpoint_exits_2(checkpoints, tmp_path, capsys):
    assert main(["evaluate", "--policy", f"openvla:{tmp_path / 'nothing'}", "--suite", "goal",
                 "--episodes-per-task", "1", "--out", str(tmp_path / "e")]) == 2
    assert "checkpoint directory not found" in capsys.readouterr().err
    assert main(["evaluate", "--policy", f"openvla:{checkpoints['openvla']}:nope", "--suite",
                 "goal", "--episodes-per-task", "1", "--out", str(tmp_path / "e")]) == 2
    assert "unknown unnorm_key 'nope'" in capsys.readouterr().err


def test_the_gpu_step_script_runs_at_tiny_size_on_the_cpu(tmp_path):
    script = Path(__file__).resolve().parent.parent / "benchmarks" / "gpu" / "openvla_step.py"
    subprocess.run([sys.executable, str(script), "--size", "tiny", "--batch", "2", "--repeats",
                    "1", "--out", str(tmp_path / "gpu")], check=True, capture_output=True,
                   env={**os.environ, "CUDA_VISIBLE_DEVICES": ""})
    result = json.loads((tmp_path / "gpu.json").read_text())
    assert result["metrics"]["batch"] == 2 and result["metrics"]["device"] == "cpu"
    assert result["metrics"]["agsd_step_s"] > 0 and result["metrics"]["sarf_step_s"] > 0


@pytest.mark.parametrize("kind", KINDS)
def test_gradient_checkpointing_gives_the_same_gradients(kind, checkpoints):
    grads, calls = [], []
    for checkpointing in (False, True):
        policy = load_openvla(checkpoints[kind], kind, gradient_checkpointing=checkpointing)
        count = [0]

        def counted(*_, count=count):
            count[0] += 1

        for layer in policy.model.language_model.model.layers:
            layer.self_attn.register_forward_hook(counted)
        images, texts, proprio, actions = _inputs(policy, grad=True)
        out = policy.probe(images, texts, proprio, actions)
        head = out.action_logits if out.action_logits is not None else out.actions
        (out.act_attn.sum() + head.square().sum()).backward()
        grads.append(images["agentview"].grad)
        calls.append(count[0])
    assert calls == [2, 4]  # two layers, recomputed once in the backward pass
    torch.testing.assert_close(grads[0], grads[1], atol=1e-6, rtol=1e-4)


def test_bfloat16_probe_runs_and_keeps_its_dtype(checkpoints):
    policy = load_openvla(checkpoints["openvla"], "openvla", dtype="bfloat16")
    assert policy.dtype == torch.bfloat16
    images, texts, proprio, actions = _inputs(policy)
    out = policy.probe(images, texts, proprio, actions)
    assert torch.isfinite(out.action_logits).all() and out.act_attn.dtype == torch.float32


def test_tiny_policies_refuse_openvla_options():
    with pytest.raises(VlarmorError, match="float32 without gradient checkpointing"):
        load_policy("tiny-ar", "goal", dtype="bfloat16")


def test_oft_names_a_joint_state_of_the_wrong_length(checkpoints):
    policy = load_openvla(checkpoints["openvla-oft"], "openvla-oft")
    with pytest.raises(VlarmorError, match="reads 5 joint states, got 4"):
        policy.normalise_proprio(torch.zeros(2, 4))
