"""The Probe contract, for every tiny policy, and K_patch."""

import math

import numpy as np
import pytest
import torch

from vlarmor.envs.tabletop import SUITES, TabletopVecEnv, suite_tasks
from vlarmor.errors import VlarmorError
from vlarmor.policies.tiny import TinyConfig, TinyPolicy, TinyVLA
from vlarmor.policies.tiny.model import Attention
from vlarmor.policies.tiny.tokenizer import build_vocab
from vlarmor.probe import Probe, VisGrid, expected_actions, patch_tokens, protocol_mismatches

VOCAB = build_vocab([t.instruction for s in SUITES for t in suite_tasks(s)])
KINDS = ["ar", "oft", "flow"]


def make_policy(kind: str, chunk: int | None = None) -> TinyPolicy:
    torch.manual_seed(0)
    cfg = TinyConfig.defaults(kind, VOCAB)
    cfg.chunk = chunk or cfg.chunk
    return TinyPolicy(TinyVLA(cfg), f"tiny-{kind}")


def batch(policy: TinyPolicy, b: int = 3):
    env = TabletopVecEnv("goal", num_envs=b)
    obs, _ = env.reset(seed=0)
    images = policy.images_from_obs(obs)
    for img in images.values():
        img.requires_grad_(True)
    proprio = torch.from_numpy(obs["joint_states"])
    actions = torch.rand(b, policy.cfg.chunk, 4) * 2 - 1
    return obs, images, env.instructions, proprio, actions


def test_the_tiny_policy_takes_the_probes_arguments():
    assert protocol_mismatches(TinyPolicy) == []

    class WithoutNoise(TinyPolicy):
        def probe(self, images, instructions, proprio=None, actions=None): ...

    # the attack and defense loops pass noise= by name; isinstance(policy, Probe) would pass
    assert protocol_mismatches(WithoutNoise) == [
        "probe: takes (images, instructions, proprio, actions), "
        "the Probe (images, instructions, proprio, actions, noise)"]


@pytest.mark.parametrize(("kind", "chunk"), [(k, None) for k in KINDS] + [("ar", 3)])
def test_probe_shapes(kind, chunk):
    policy = make_policy(kind, chunk)
    assert isinstance(policy, Probe)
    _, images, text, proprio, actions = batch(policy)
    out = policy.probe(images, text, proprio, actions)
    cfg = policy.cfg
    n_vis = out.vis_grid.num_tokens
    assert n_vis == len(cfg.cameras) * cfg.grid**2
    layers, b = cfg.depth, 3
    assert out.act_attn.shape[:2] == (layers, b)
    queries = cfg.chunk * cfg.action_dim if kind == "ar" else cfg.chunk
    assert out.act_attn.shape[3:] == (queries, n_vis)
    assert out.txt_attn.shape == (layers, b, cfg.heads, cfg.max_words, n_vis)
    assert out.patch_features.shape == (b, n_vis, cfg.width)
    assert out.image_embedding.shape == out.text_embedding.shape == (b, cfg.embed_dim)
    if kind == "ar":
        assert out.action_logits.shape == (b, cfg.chunk, cfg.action_dim, cfg.bins)
    else:
        assert out.actions.shape == (b, cfg.chunk, cfg.action_dim)
    assert out.act_attn_logits.shape == out.act_attn.shape


@pytest.mark.parametrize("kind", KINDS)
def test_attention_rows_are_distributions(kind):
    policy = make_policy(kind)
    seen = []
    # the backbone's (and action expert's) attention; the ViT's is not probed and runs fused
    hooks = [m.register_forward_hook(lambda _m, _i, o: seen.append(o[1]))
             for name, m in policy.model.named_modules()
             if isinstance(m, Attention) and not name.startswith("visual.")]
    _, images, text, proprio, actions = batch(policy)
    out = policy.probe(images, text, proprio, actions)
    for h in hooks:
        h.remove()
    assert seen
    for probs in seen:
        assert (probs >= 0).all()
        torch.testing.assert_close(probs.sum(-1), torch.ones_like(probs.sum(-1)))
    # the probe's rows are the visual-key slice of those rows: non-negative, at most 1
    for attn in (out.act_attn, out.txt_attn):
        assert (attn >= 0).all() and (attn.sum(-1) <= 1 + 1e-5).all()
    assert out.act_attn.sum(-1).min() > 0


@pytest.mark.parametrize("kind", KINDS)
def test_training_pass_without_attention_computes_the_same_outputs(kind):
    policy = make_policy(kind)
    _, images, text, proprio, actions = batch(policy)
    ids, mask = policy.tokenizer.encode(text)
    p_n = policy.normalise_proprio(proprio)
    a_n = policy.normalise_actions(actions)
    extra = {"flow_time": torch.full((3,), 0.3), "flow_noise": torch.randn(a_n.shape)} \
        if kind == "flow" else {}
    with torch.no_grad():
        full = policy.model(images, ids, mask, p_n, a_n, **extra)
        fused = policy.model(images, ids, mask, p_n, a_n, attention=False, **extra)
    assert fused.act_attn.numel() == 0 and full.act_attn.numel() > 0
    for field in ("action_logits", "actions", "image_embedding", "text_embedding"):
        a, b = getattr(full, field), getattr(fused, field)
        if a is not None:
            torch.testing.assert_close(a, b, atol=1e-4, rtol=1e-4)


@pytest.mark.parametrize("kind", KINDS)
def test_gradients_reach_the_image_and_only_the_visual_encoder_trains(kind):
    policy = make_policy(kind)
    model = policy.model
    for p in model.parameters():
        p.requires_grad_(False)
    for p in policy.visual_encoder.parameters():
        p.requires_grad_(True)
    _, images, text, proprio, actions = batch(policy)
    out = policy.probe(images, text, proprio, actions)
    head = out.action_logits if kind == "ar" else out.actions
    loss = head.square().sum() + out.act_attn.sum() + out.image_embedding.sum()
    loss.backward()
    for cam in policy.cameras:
        assert images[cam].grad is not None and images[cam].grad.abs().sum() > 0
    visual = {id(p) for p in policy.visual_encoder.parameters()}
    for name, p in model.named_parameters():
        if id(p) in visual:
            assert p.grad is not None, name
        else:
            assert p.grad is None, name
    assert any(p.grad.abs().sum() > 0 for p in policy.visual_encoder.parameters())


@pytest.mark.parametrize(("kind", "chunk"), [(k, None) for k in KINDS] + [("ar", 3)])
def test_act_returns_one_action_per_environment(kind, chunk):
    policy = make_policy(kind, chunk)
    obs, _, text, _, _ = batch(policy, b=4)
    a = policy.act(obs, text)
    assert a.shape == (4, 4) and np.isfinite(a).all()
    if policy.cfg.chunk > 1:  # the rest of the chunk is queued, then reset
        assert len(policy._queues[0]) == policy.cfg.chunk - 1
        policy.reset([0])
        assert 0 not in policy._queues


def test_a_flow_policy_draws_each_episodes_noise_from_its_seed():
    """An episode acts the same whichever episodes share its batch and in whichever slot it
    runs; another seed gives other actions; an environment reset without a seed draws from
    the policy's own generator."""
    policy = make_policy("flow")
    obs, _, text, _, _ = batch(policy, b=3)
    steps = 3 * policy.cfg.chunk  # three predictions per episode

    def rollout(rows: list[int], slots: list[int], seeds: list[int] | None) -> np.ndarray:
        policy.reset(slots, seeds)
        sub = {k: v[rows] for k, v in obs.items()}
        return np.stack([policy.act(sub, [text[r] for r in rows], env_ids=slots)
                         for _ in range(steps)], 1)  # [envs, steps, A]

    together = rollout([0, 1, 2], [0, 1, 2], [10, 11, 12])
    alone = rollout([1], [7], [11])
    np.testing.assert_allclose(alone[0], together[1], atol=1e-5)
    assert not np.allclose(rollout([1], [7], [99])[0], together[1], atol=1e-3)
    # the same observation, other seeds: other actions (the noise matters to this policy)
    assert not np.allclose(together[0], rollout([0], [0], [11])[0], atol=1e-3)
    unseeded = rollout([1], [7], None)
    assert not np.allclose(unseeded[0], together[1], atol=1e-3)
    with pytest.raises(ValueError, match="2 seeds for 1 environments"):
        policy.reset([0], [1, 2])


@pytest.mark.parametrize("chunk", [1, 3])
def test_ar_decoding_matches_teacher_forcing(chunk):
    """Greedy tokens fed back, as teacher forcing on them computes; the action is read out of
    each token's distribution, the greedy bin's centre or the expected one."""
    policy = make_policy("ar", chunk)
    with torch.no_grad():
        for p in policy.model.parameters():
            p.add_(torch.randn_like(p) * 0.05)
    obs, images, text, proprio, _ = batch(policy)
    ids, mask = policy.tokenizer.encode(text)
    p_n = policy.normalise_proprio(proprio)
    images = {k: v.detach() for k, v in images.items()}
    policy.model.cfg.action_readout = "argmax"
    greedy = policy.model.decode_ar(images, ids, mask, p_n)
    assert greedy.shape == (3, chunk, 4)
    if chunk > 1:
        with pytest.raises(ValueError, match=f"chunks of {chunk}: teacher forcing needs"):
            policy.model(images, ids, mask, p_n, actions_n=greedy[:, :1])
    out = policy.model(images, ids, mask, p_n, actions_n=greedy)
    assert torch.equal(policy.model.centres(out.action_logits.argmax(-1)), greedy)
    policy.model.cfg.action_readout = "expected"
    expected = policy.model.decode_ar(images, ids, mask, p_n)
    assert torch.allclose(expected, expected_actions(out.action_logits), atol=1e-6)
    assert not torch.allclose(expected, greedy)


@pytest.mark.parametrize("chunk", [1, 3])
def test_ar_action_tokens_read_only_the_tokens_before_them(chunk):
    """OpenVLA's causal mask: changing the j-th action token fed in changes the logits of the
    tokens after it and of none before it (nor its own)."""
    policy = make_policy("ar", chunk)
    _, images, text, proprio, actions = batch(policy)
    ids, mask = policy.tokenizer.encode(text)
    p_n = policy.normalise_proprio(proprio)
    a_n = policy.normalise_actions(actions)
    n_tokens = chunk * 4
    with torch.no_grad():
        base = policy.model(images, ids, mask, p_n, a_n).action_logits.flatten(1, 2)
        for j in (0, n_tokens // 2, n_tokens - 1):
            moved = a_n.clone().flatten(1)
            moved[:, j] = -moved[:, j].sign() * 0.9  # to another bin, far from its own
            out = policy.model(images, ids, mask, p_n, moved.view_as(a_n)).action_logits
            out = out.flatten(1, 2)
            torch.testing.assert_close(out[:, : j + 1], base[:, : j + 1], atol=1e-5, rtol=0)
            if j + 1 < n_tokens:
                assert (out[:, j + 1:] - base[:, j + 1:]).abs().amax() > 1e-3


def test_an_unknown_action_readout_is_refused():
    with pytest.raises(ValueError, match="unknown action_readout 'mode'"):
        TinyConfig("ar", VOCAB, action_readout="mode")


@pytest.mark.parametrize("kind", ["ar", "oft"])
@pytest.mark.parametrize("prefix_lm", [True, False])
def test_visual_tokens_read_the_instruction_only_under_the_prefix_lm_mask(kind, prefix_lm):
    torch.manual_seed(0)
    cfg = TinyConfig.defaults(kind, VOCAB)
    assert cfg.prefix_lm  # new checkpoints; older configs load without the field
    cfg.prefix_lm = prefix_lm
    policy = TinyPolicy(TinyVLA(cfg), f"tiny-{kind}")
    obs, images, text, proprio, actions = batch(policy, b=1)
    seen = []
    policy.model.blocks[0].register_forward_hook(lambda m, i, o: seen.append(o[0].detach()))
    p_n = policy.normalise_proprio(proprio)
    for words in (VOCAB[4:7], VOCAB[7:10]):
        ids, mask = policy.tokenizer.encode([" ".join(words)])
        policy.model(images, ids, mask, p_n, actions_n=actions if kind == "ar" else None,
                     attention=False)
    first = 1 if kind == "ar" else 0  # after ar's BOS
    vis = slice(first, first + policy.model.n_vis)
    assert torch.equal(seen[0][:, vis], seen[1][:, vis]) != prefix_lm


def test_checkpoints_from_before_the_prefix_lm_keep_the_causal_mask():
    from vlarmor.policies import load_policy

    assert load_policy("tiny-ar", suite="object").cfg.prefix_lm is False


def test_unknown_words_are_handled():
    policy = make_policy("ar")
    obs, _, _, _, _ = batch(policy, b=1)
    assert policy.tokenizer.unknown("pick up the zebra") == ["zebra"]
    assert policy.act(obs, ["pick up the zebra and juggle it"]).shape == (1, 4)


def test_wrong_image_size_is_named():
    policy = make_policy("oft")
    env = TabletopVecEnv("goal", num_envs=1, image_size=32)
    obs, _ = env.reset(seed=0)
    with pytest.raises(VlarmorError, match=r"expects agentview images .*got \(1, 32, 32, 3\)"):
        policy.act(obs, env.instructions)
    with pytest.raises(VlarmorError, match=r"got \(1, 3, 32, 32\)"):
        policy.probe({"agentview": torch.zeros(1, 3, 32, 32), "wrist": torch.zeros(1, 3, 32, 32)},
                     ["x"])


GRID = VisGrid(8, 8, (64, 64), ("agentview", "wrist"))


def test_patch_tokens_at_corners_and_borders():
    m = torch.zeros(1, 64, 64)
    m[0, :8, :8] = 1  # exactly the top-left token
    k = patch_tokens({"agentview": m}, GRID)
    assert k.shape == (1, 128) and k[0].nonzero().flatten().tolist() == [0]
    m = torch.zeros(1, 64, 64)
    m[0, 60:, 60:] = 1  # a quarter of the bottom-right token
    assert patch_tokens({"agentview": m}, GRID, 0.5)[0].sum() == 0
    assert patch_tokens({"agentview": m}, GRID, 0.25)[0].nonzero().flatten().tolist() == [63]
    m = torch.zeros(1, 64, 64)
    m[0, :, 56:] = 1  # the right border column
    assert patch_tokens({"agentview": m}, GRID)[0].nonzero().flatten().tolist() == list(
        range(7, 64, 8))
    m = torch.zeros(1, 64, 64)
    m[0, 60:, :] = 1  # half of the bottom row
    assert patch_tokens({"wrist": m}, GRID, 0.5)[0].nonzero().flatten().tolist() == list(
        range(64 + 56, 128))


def test_patch_tokens_bad_input():
    with pytest.raises(VlarmorError, match="threshold"):
        patch_tokens({"agentview": torch.zeros(1, 64, 64)}, GRID, 0.0)
    with pytest.raises(VlarmorError, match=r"\(32, 32\)"):
        patch_tokens({"agentview": torch.zeros(1, 32, 32)}, GRID)


def test_oft_reaches_its_labels_with_gradient_left_and_executes_within_range():
    # a saturated output at the +-1 labels would starve a rare opposite label (the release
    # frame) of gradient: at an output of exactly 1 the slope must still be sizeable
    from vlarmor.policies.tiny.model import OFT_RANGE

    policy = make_policy("oft")
    obs, images, text, proprio, _ = batch(policy)
    last = policy.model.head[-1]
    with torch.no_grad():
        last.weight.zero_()
        last.bias.fill_(math.atanh(1 / OFT_RANGE))
    out = policy.probe(images, text, proprio)
    torch.testing.assert_close(out.actions, torch.ones_like(out.actions))
    (slope,) = torch.autograd.grad(out.actions[0, 0, 3], last.bias)
    assert slope[3] > 0.03
    with torch.no_grad():
        last.bias.fill_(5.0)
    actions = policy.predict(obs, text)  # beyond +1 in normalised units: executed at q99
    q99 = np.asarray(policy.cfg.action_q99, np.float32)
    np.testing.assert_allclose(actions, np.broadcast_to(q99, actions.shape), rtol=1e-6)


def test_expected_actions_are_the_probability_weighted_bin_centres():
    logits = torch.full((1, 2, 4), -1e9)
    logits[0, 0, 0] = 0.0  # all mass on bin 0, centre -0.75
    logits[0, 1, 1:3] = 0.0  # half on bin 1 (-0.25), half on bin 2 (0.25)
    assert torch.allclose(expected_actions(logits), torch.tensor([[-0.75, 0.0]]))
