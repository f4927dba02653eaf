"""pi0 (Physical Intelligence) from a LeRobot checkpoint directory, behind the Probe.

LeRobot 0.4.x's pi0 needs a patched transformers that is not on PyPI (the branch
``fix/lerobot_openpi``) and torch < 2.11, so vlarmor does not import LeRobot: it assembles
the network from stock transformers parts (SigLIP, Gemma's layers) under the parameter names
LeRobot saves (``model.paligemma_with_expert.paligemma.*``, ``...gemma_expert.*``,
``model.state_proj``, ``model.action_in_proj``, ``model.action_time_mlp_in/out``,
``model.action_out_proj``) and runs pi0's forward in its own loop. What that loop
reproduces, and where stock transformers would differ:

- the prefix is [256 SigLIP tokens per camera, the instruction + "\\n" padded to
  ``tokenizer_max_length``]; image tokens are the projector's output as it is, language
  embeddings are scaled by sqrt(width) (the tied ``lm_head`` is the embedding), and the
  decoder adds no scaling of its own;
- the suffix is [the state token, ``chunk_size`` action tokens]; every layer runs the prefix
  through PaliGemma's Gemma layer and the suffix through the action expert's, with one
  attention over both. The prefix attends within itself, the state token to the prefix and
  itself, the action tokens to everything (each other both ways); padding is masked;
  positions count the real tokens;
- flow matching: the velocity is (noise - actions); inference integrates it with
  ``num_inference_steps`` Euler steps from t = 1 (noise) to t = 0. The prefix never attends
  to the suffix, so its keys and values are computed once and reused by every step.

The action queries are the ``chunk_size`` action tokens of the last Euler step; the
instruction rows are the tokens of the instruction. State and actions are normalised with
the mean and std of LeRobot's processor files beside the weights
(``policy_preprocessor_*normalizer_processor.safetensors``,
``policy_postprocessor_*unnormalizer_processor.safetensors``). LeRobot reads the PaliGemma
tokenizer from the Hub; here it must be saved in the checkpoint directory.
"""

from __future__ import annotations

import copy
import json
import math
import os
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn
from torch.utils.checkpoint import checkpoint

from vlarmor.errors import VlarmorError
from vlarmor.policies.openvla import (
    DTYPES,
    assign_checkpoint,
    atomic_save,
    build_on,
    check_dtype,
    checkpoint_hf_layers,
    images_from_obs,
    load_tokenizer,
    pick_dtype,
    read_config,
    read_safetensors,
    require_hf,
    weight_files,
    word_tokenizer,
)
from vlarmor.probe import ChunkedActing, ProbeOutput, VisGrid, frozen_copy, twin

# LeRobot's Gemma variants; ``tiny`` and ``tiny_expert`` are vlarmor's random test instances
GEMMA = {
    "gemma_2b": {"hidden_size": 2048, "num_hidden_layers": 18, "intermediate_size": 16384,
                 "num_attention_heads": 8, "num_key_value_heads": 1, "head_dim": 256},
    "gemma_300m": {"hidden_size": 1024, "num_hidden_layers": 18, "intermediate_size": 4096,
                   "num_attention_heads": 8, "num_key_value_heads": 1, "head_dim": 256},
    "tiny": {"hidden_size": 32, "num_hidden_layers": 2, "intermediate_size": 64,
             "num_attention_heads": 2, "num_key_value_heads": 1, "head_dim": 16},
    "tiny_expert": {"hidden_size": 16, "num_hidden_layers": 2, "intermediate_size": 32,
                    "num_attention_heads": 2, "num_key_value_heads": 1, "head_dim": 16},
}
# the SigLIP tower and vocabulary that go with each PaliGemma variant
SIGLIP = {
    "gemma_2b": {"hidden_size": 1152, "intermediate_size": 4304, "num_hidden_layers": 27,
                 "num_attention_heads": 16, "patch_size": 14},
    "tiny": {"hidden_size": 24, "intermediate_size": 48, "num_hidden_layers": 2,
             "num_attention_heads": 2, "patch_size": 8},
}
VOCAB = {"gemma_2b": 257152, "tiny": 1024}
PREPROCESSOR = "policy_preprocessor_step_5_normalizer_processor.safetensors"
POSTPROCESSOR = "policy_postprocessor_step_0_unnormalizer_processor.safetensors"
STD_EPS = 1e-8  # LeRobot's normaliser: (x - mean) / (std + eps)


# ---------------------------------------------------------------------------- modules


def gemma_config(variant: str, vocab: int):
    from transformers import GemmaConfig

    if variant not in GEMMA:
        raise VlarmorError(f"unknown Gemma variant {variant!r}; known: {', '.join(GEMMA)}")
    return GemmaConfig(vocab_size=vocab, hidden_act="gelu_pytorch_tanh",
                       attention_bias=False, **GEMMA[variant])


class VisionTower(nn.Module):
    """SigLIP under the ``vision_tower.vision_model.*`` names LeRobot's checkpoints carry."""

    def __init__(self, variant: str, image_size: int) -> None:
        super().__init__()
        from transformers import SiglipVisionConfig, SiglipVisionModel

        cfg = SiglipVisionConfig(image_size=image_size, vision_use_head=False,
                                 hidden_act="gelu_pytorch_tanh", layer_norm_eps=1e-6,
                                 **SIGLIP[variant])
        self.vision_model = SiglipVisionModel(cfg)
        self.patch_size = cfg.patch_size
        self.grid = image_size // cfg.patch_size

    def forward(self, pixel_values: torch.Tensor) -> torch.Tensor:
        return self.vision_model(pixel_values=pixel_values).last_hidden_state


class PaliGemmaModel(nn.Module):
    def __init__(self, cfg: dict) -> None:
        super().__init__()
        from transformers.models.gemma.modeling_gemma import GemmaModel

        variant = cfg["paligemma_variant"]
        if variant not in SIGLIP:
            raise VlarmorError(f"unknown PaliGemma variant {variant!r}; known: "
                               f"{', '.join(SIGLIP)}")
        text = gemma_config(variant, VOCAB[variant])
        self.vision_tower = VisionTower(variant, int(cfg["image_resolution"][0]))
        self.multi_modal_projector = nn.Module()
        self.multi_modal_projector.linear = nn.Linear(SIGLIP[variant]["hidden_size"],
                                                      text.hidden_size)
        self.language_model = GemmaModel(text)
        self.language_model.embed_tokens = None  # tied to lm_head, which checkpoints keep


class PaliGemma(nn.Module):
    def __init__(self, cfg: dict) -> None:
        super().__init__()
        self.model = PaliGemmaModel(cfg)
        text = self.model.language_model.config
        self.lm_head = nn.Linear(text.hidden_size, text.vocab_size, bias=False)


class PaliGemmaWithExpert(nn.Module):
    def __init__(self, cfg: dict) -> None:
        super().__init__()
        from transformers import GemmaForCausalLM

        self.paligemma = PaliGemma(cfg)
        vocab = self.paligemma.model.language_model.config.vocab_size
        self.gemma_expert = GemmaForCausalLM(gemma_config(cfg["action_expert_variant"], vocab))
        self.gemma_expert.model.embed_tokens = None  # the expert reads no tokens
        vlm, expert = (self.paligemma.model.language_model.config,
                       self.gemma_expert.model.config)
        if (vlm.num_attention_heads, vlm.num_key_value_heads, vlm.head_dim) != (
                expert.num_attention_heads, expert.num_key_value_heads, expert.head_dim):
            raise VlarmorError("pi0's VLM and action expert must share their attention heads")


class PI0Model(nn.Module):
    """LeRobot's ``PI0Pytorch``: the two transformers and the action expert's projections."""

    def __init__(self, cfg: dict) -> None:
        super().__init__()
        self.paligemma_with_expert = PaliGemmaWithExpert(cfg)
        width = self.paligemma_with_expert.gemma_expert.model.config.hidden_size
        self.state_proj = nn.Linear(int(cfg["max_state_dim"]), width)
        self.action_in_proj = nn.Linear(int(cfg["max_action_dim"]), width)
        self.action_time_mlp_in = nn.Linear(2 * width, width)
        self.action_time_mlp_out = nn.Linear(width, width)
        self.action_out_proj = nn.Linear(width, int(cfg["max_action_dim"]))


class PI0(nn.Module):
    """LeRobot's ``PI0Policy``: every saved name starts with ``model.``."""

    def __init__(self, cfg: dict) -> None:
        super().__init__()
        self.model = PI0Model(cfg)

    @property
    def vlm(self):
        return self.model.paligemma_with_expert.paligemma

    @property
    def expert(self):
        return self.model.paligemma_with_expert.gemma_expert.model


VISUAL_ENCODER = "model.paligemma_with_expert.paligemma.model.vision_tower"


# ---------------------------------------------------------------------------- pieces


def sinusoidal_time(t: torch.Tensor, dim: int, min_period: float, max_period: float
                    ) -> torch.Tensor:
    """pi0's time embedding [B] -> [B, dim]: sines, then cosines, of 2 pi t / period, the
    periods geometric from ``min_period`` to ``max_period``."""
    fraction = torch.linspace(0.0, 1.0, dim // 2, dtype=torch.float64, device=t.device)
    period = min_period * (max_period / min_period) ** fraction
    angle = 2 * math.pi * t.double()[:, None] / period[None]
    return torch.cat([angle.sin(), angle.cos()], dim=1).to(t.dtype)


def block_mask(pad: torch.Tensor, ar: torch.Tensor) -> torch.Tensor:
    """Which key each query may attend to, [B, T, T] bool (big_vision's ``mask_ar``):
    ``ar`` [T] starts a new block where it is 1; a token attends to its own block and every
    earlier one, and padding (``pad`` [B, T] False) neither attends nor is attended to."""
    block = torch.cumsum(ar, 0)
    allowed = block[None, :] <= block[:, None]  # [query, key]
    return allowed[None] & pad[:, None, :] & pad[:, :, None]


def rms_qkv(layer, h: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor):
    """A Gemma layer's normalised queries, keys and values [B, heads, T, head_dim], with
    RoPE."""
    from transformers.models.gemma.modeling_gemma import apply_rotary_pos_emb

    att = layer.self_attn
    x = layer.input_layernorm(h)
    shape = (*x.shape[:2], -1, att.head_dim)
    q = att.q_proj(x).view(shape).transpose(1, 2)
    k = att.k_proj(x).view(shape).transpose(1, 2)
    v = att.v_proj(x).view(shape).transpose(1, 2)
    q, k = apply_rotary_pos_emb(q, k, cos, sin)
    return q, k, v


def attend(q, k, v, allowed: torch.Tensor, record: dict | None = None):
    """Eager attention [B, heads, Tq, hd] over [B, kv_heads, Tk, hd] -> [B, Tq, heads x hd];
    ``record`` (rows, cols, logits, probs) keeps the rows and columns a probe asks for."""
    groups = q.shape[1] // k.shape[1]
    k, v = k.repeat_interleave(groups, 1), v.repeat_interleave(groups, 1)
    scores = (q @ k.transpose(-1, -2)) * q.shape[-1] ** -0.5
    scores = scores.masked_fill(~allowed[:, None], torch.finfo(scores.dtype).min)
    probs = scores.float().softmax(-1).to(q.dtype)
    if record is not None:
        rows, cols = record["rows"], record["cols"]
        idx = rows[:, None, :, None].expand(-1, scores.shape[1], -1, scores.shape[-1])
        record["logits"].append(scores.gather(2, idx)[..., cols])
        record["probs"].append(probs.gather(2, idx)[..., cols])
    out = (probs @ v).transpose(1, 2)
    return out.reshape(*out.shape[:2], -1)


def finish(layer, h: torch.Tensor, attn_out: torch.Tensor) -> torch.Tensor:
    """The rest of a Gemma layer: output projection, residual, MLP, residual."""
    h = h + layer.self_attn.o_proj(attn_out)
    return h + layer.mlp(layer.post_attention_layernorm(h))


def gemma_layer(layer, h: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor,
                allowed: torch.Tensor, past: tuple[torch.Tensor, torch.Tensor] | None = None,
                rows: torch.Tensor | None = None, cols: slice | None = None):
    """One Gemma layer over ``h`` whose queries also attend to the keys and values ``past``
    (the prefix's) -> (h, its keys, its values, seen): ``seen`` holds the attention logits and
    probabilities of ``rows`` over ``cols`` (None without ``rows``). What it records it
    returns, so that a recomputation under gradient checkpointing records nothing twice."""
    q, k, v = rms_qkv(layer, h, cos, sin)
    keys, values = (k, v) if past is None else (torch.cat([past[0], k], 2),
                                                torch.cat([past[1], v], 2))
    seen = None if rows is None else {"rows": rows, "cols": cols, "logits": [], "probs": []}
    return finish(layer, h, attend(q, keys, values, allowed, seen)), k, v, seen


# ---------------------------------------------------------------------------- the Probe


class PI0Policy(ChunkedActing):
    """pi0 as a Probe."""

    def __init__(self, model: PI0, cfg: dict, tokenizer, stats: dict[str, torch.Tensor],
                 name: str) -> None:
        self.model = model.eval()
        self.cfg, self.tokenizer, self.stats, self.name = cfg, tokenizer, stats, name
        features = cfg.get("input_features") or {}
        visual = [k for k, f in features.items() if f.get("type") == "VISUAL"]
        if not visual:
            raise VlarmorError(f"{name}: config.json lists no VISUAL input feature")
        # the first two cameras are the benchmark's agentview and wrist; the rest stay empty
        self.cameras = ("agentview", "wrist")[: min(2, len(visual))]
        self.n_image_slots = len(visual) + int(cfg.get("empty_cameras", 0))
        self.image_size = int(cfg["image_resolution"][0])
        self.chunk_size = int(cfg["chunk_size"])
        self.chunk = int(cfg.get("n_action_steps", self.chunk_size))
        self.action_dim = int(cfg["output_features"]["action"]["shape"][0])
        state = features.get("observation.state")
        self.state_dim = int(state["shape"][0]) if state else int(cfg["max_state_dim"])
        self.max_action_dim = int(cfg["max_action_dim"])
        self.max_state_dim = int(cfg["max_state_dim"])
        self.steps = int(cfg.get("num_inference_steps", 10))
        self.text_len = int(cfg.get("tokenizer_max_length", 48))
        self.noise_shape = (self.chunk_size, self.max_action_dim)
        self._generator = torch.Generator().manual_seed(0)  # the noise a run draws repeats
        self._queues: dict[int, list[np.ndarray]] = {}
        self._noise_generators: dict[int, torch.Generator] = {}
        self.gradient_checkpointing = False

    @property
    def visual_encoder(self) -> nn.Module:
        return self.model.vlm.model.vision_tower

    def enable_gradient_checkpointing(self) -> None:
        """Recompute SigLIP's layers, the prefix's and the action expert's in the backward
        pass (every Euler step runs the expert's layers once more)."""
        self.gradient_checkpointing = True
        checkpoint_hf_layers(self.visual_encoder.vision_model)

    def frozen_twin(self) -> PI0Policy:
        out = copy.copy(self)
        out.model = twin(self.model, VISUAL_ENCODER, frozen_copy(self.visual_encoder))
        out._queues, out._noise_generators = {}, {}
        return out

    @property
    def device(self) -> torch.device:
        return self.model.model.state_proj.weight.device

    @property
    def dtype(self) -> torch.dtype:
        return self.model.vlm.lm_head.weight.dtype

    # ------------------------------------------------------------------ units
    def _stat(self, key: str) -> tuple[torch.Tensor, torch.Tensor] | None:
        if f"{key}.mean" not in self.stats:
            return None
        return self.stats[f"{key}.mean"].float(), self.stats[f"{key}.std"].float()

    def normalise_actions(self, a: torch.Tensor) -> torch.Tensor:
        """Benchmark actions [..., A] -> pi0's units (MEAN_STD), unpadded."""
        s = self._stat("action")
        a = a.float()
        return a if s is None else (a - s[0]) / (s[1] + STD_EPS)

    def unnormalise_actions(self, a_n: torch.Tensor) -> torch.Tensor:
        s = self._stat("action")
        a_n = a_n.float()[..., : self.action_dim]
        return a_n if s is None else a_n * s[1] + s[0]

    def normalise_state(self, p: torch.Tensor) -> torch.Tensor:
        """Joint states [B, S] -> normalised and zero-padded to ``max_state_dim``."""
        if p.shape[-1] != self.state_dim:
            raise VlarmorError(f"{self.name} reads {self.state_dim} joint states, got "
                               f"{p.shape[-1]}")
        s = self._stat("observation.state")
        p = p.float() if s is None else (p.float() - s[0]) / (s[1] + STD_EPS)
        return F.pad(p, (0, self.max_state_dim - p.shape[-1]))

    # ------------------------------------------------------------------ inputs
    def pixel_values(self, images: dict[str, torch.Tensor]) -> list[torch.Tensor]:
        """Per camera, [B, 3, S, S] in [-1, 1]; differentiable."""
        out = []
        for cam in self.cameras:
            img = images.get(cam)
            if img is None or img.ndim != 4 or img.shape[1] != 3:
                shape = None if img is None else tuple(img.shape)
                raise VlarmorError(f"{self.name} expects {cam} images [B, 3, H, W], got {shape}")
            x = img.to(self.device, torch.float32)
            if tuple(x.shape[-2:]) != (self.image_size, self.image_size):
                x = F.interpolate(x, size=(self.image_size, self.image_size), mode="bilinear",
                                  align_corners=False)
            out.append((2 * x - 1).to(self.dtype))
        return out

    def tokens(self, instructions: list[str]) -> tuple[torch.Tensor, torch.Tensor,
                                                        list[list[int]]]:
        """Token ids [B, L] and mask [B, L] of ``instruction + "\\n"``, right-padded to
        ``tokenizer_max_length``, and the positions of each instruction's own tokens."""
        texts = [t if t.endswith("\n") else t + "\n" for t in instructions]
        enc = self.tokenizer(texts, padding="max_length", max_length=self.text_len,
                             truncation=True, return_offsets_mapping=True)
        spans = []
        for text, offsets, mask in zip(texts, enc["offset_mapping"], enc["attention_mask"],
                                       strict=True):
            stop = len(text.rstrip("\n"))
            words = [i for i, (a, b) in enumerate(offsets) if mask[i] and b > a and a < stop]
            spans.append(words or [0])
        return (torch.tensor(enc["input_ids"]), torch.tensor(enc["attention_mask"]).bool(),
                spans)

    # ------------------------------------------------------------------ the network
    def _rope(self, h: torch.Tensor, positions: torch.Tensor):
        return self.model.vlm.model.language_model.rotary_emb(h, position_ids=positions)

    def prefix(self, pixels: list[torch.Tensor], ids: torch.Tensor, text_mask: torch.Tensor):
        """The prefix embeddings [B, P, W], its padding mask [B, P], the visual features
        [B, N_vis, D] of the real cameras and their projected tokens [B, N_vis, W]."""
        vlm = self.model.vlm
        if self.gradient_checkpointing:  # transformers checkpoints only in training mode
            vlm.model.vision_tower.train()  # (SigLIP has no dropout)
        feats = torch.cat([vlm.model.vision_tower(x) for x in pixels], dim=1)
        vis = vlm.model.multi_modal_projector.linear(feats)
        b, n_real = vis.shape[0], vis.shape[1]
        width = vis.shape[-1]
        per_camera = n_real // len(pixels)
        n_empty = (self.n_image_slots - len(pixels)) * per_camera
        empty = torch.zeros(b, n_empty, width, device=vis.device, dtype=vis.dtype)
        words = F.embedding(ids.to(self.device), vlm.lm_head.weight) * math.sqrt(width)
        emb = torch.cat([vis, empty, words.to(vis.dtype)], dim=1)
        pad = torch.cat([torch.ones(b, n_real, dtype=torch.bool),
                         torch.zeros(b, n_empty, dtype=torch.bool), text_mask], dim=1)
        return emb, pad.to(self.device), feats, vis

    def prefix_cache(self, emb: torch.Tensor, pad: torch.Tensor, record: dict | None):
        """Every layer's keys and values of the prefix (which never attends to the suffix)."""
        positions = torch.cumsum(pad.long(), 1) - 1
        cos, sin = self._rope(emb, positions)
        allowed = block_mask(pad, torch.zeros(pad.shape[1], dtype=torch.long,
                                              device=pad.device))
        h, cache = emb, []
        for layer in self.model.vlm.model.language_model.layers:
            h, k, v = self._layer(layer, h, cos, sin, allowed, None, record)
            cache.append((k, v))
        return cache

    def _layer(self, layer, h, cos, sin, allowed, past, record: dict | None):
        """``gemma_layer``, recomputed in the backward pass under gradient checkpointing; what
        it sees is added to ``record``."""
        args = (layer, h, cos, sin, allowed, past, *(
            (None, None) if record is None else (record["rows"], record["cols"])))
        if self.gradient_checkpointing and torch.is_grad_enabled():
            h, k, v, seen = checkpoint(gemma_layer, *args, use_reentrant=False)
        else:
            h, k, v, seen = gemma_layer(*args)
        if record is not None:
            record["logits"] += seen["logits"]
            record["probs"] += seen["probs"]
        return h, k, v

    def velocity(self, x_t: torch.Tensor, t: torch.Tensor, state: torch.Tensor, cache,
                 prefix_pad: torch.Tensor, record: dict | None) -> torch.Tensor:
        """One evaluation of the action expert: the velocity [B, chunk, max_action_dim]."""
        m = self.model.model
        expert = self.model.expert
        dtype = m.action_in_proj.weight.dtype
        width = m.action_in_proj.weight.shape[0]
        time = sinusoidal_time(t.float(), width, float(self.cfg.get("min_period", 4e-3)),
                               float(self.cfg.get("max_period", 4.0)))
        a = m.action_in_proj(x_t.to(dtype))
        at = torch.cat([a, time.to(dtype)[:, None].expand(-1, a.shape[1], -1)], dim=-1)
        at = m.action_time_mlp_out(F.silu(m.action_time_mlp_in(at)))
        h = torch.cat([m.state_proj(state.to(dtype))[:, None], at], dim=1)
        h = h.to(expert.norm.weight.dtype)
        b, n_suffix = h.shape[:2]
        n_prefix = prefix_pad.shape[1]
        ar = torch.zeros(n_prefix + n_suffix, dtype=torch.long, device=h.device)
        ar[n_prefix] = ar[n_prefix + 1] = 1  # the state token, then the action block
        pad = torch.cat([prefix_pad, torch.ones(b, n_suffix, dtype=torch.bool,
                                                device=h.device)], dim=1)
        allowed = block_mask(pad, ar)[:, n_prefix:]
        positions = (torch.cumsum(pad.long(), 1) - 1)[:, n_prefix:]
        cos, sin = self._rope(h, positions)
        for layer, past in zip(expert.layers, cache, strict=True):
            h, _, _ = self._layer(layer, h, cos, sin, allowed, past, record)
        h = expert.norm(h)
        return m.action_out_proj(h[:, -self.chunk_size:].to(m.action_out_proj.weight.dtype))

    # ------------------------------------------------------------------ Probe
    def probe(
        self,
        images: dict[str, torch.Tensor],
        instructions: list[str],
        proprio: torch.Tensor | None = None,
        actions: torch.Tensor | None = None,
        noise: torch.Tensor | None = None,
    ) -> ProbeOutput:
        """The whole Euler integration from ``noise`` ([B, chunk_size, max_action_dim]; drawn
        when not given), differentiable; the action queries' attention is that of the last
        step. ``actions`` are not used: pi0 samples its own."""
        del actions
        pixels = self.pixel_values(images)
        b = pixels[0].shape[0]
        ids, text_mask, spans = self.tokens(instructions)
        emb, pad, feats, vis = self.prefix(pixels, ids, text_mask)
        n_vis = feats.shape[1]
        n_img = emb.shape[1] - ids.shape[1]
        n_txt = max(len(s) for s in spans)
        txt_rows = torch.tensor([[n_img + s[min(j, len(s) - 1)] for j in range(n_txt)]
                                 for s in spans], device=self.device)
        txt_mask = torch.tensor([[j < len(s) for j in range(n_txt)] for s in spans])
        txt = {"rows": txt_rows, "cols": slice(0, n_vis), "logits": [], "probs": []}
        cache = self.prefix_cache(emb, pad, txt)
        state = (torch.zeros(b, self.max_state_dim) if proprio is None
                 else self.normalise_state(proprio)).to(self.device)
        if noise is None:
            noise = torch.randn(b, *self.noise_shape, generator=self._generator)
        x = noise.to(self.device)
        x = x.float()
        act_rows = torch.arange(1, 1 + self.chunk_size, device=self.device).expand(b, -1)
        for k in range(self.steps):
            t = torch.full((b,), 1.0 - k / self.steps, device=self.device)
            act = ({"rows": act_rows, "cols": slice(0, n_vis), "logits": [], "probs": []}
                   if k == self.steps - 1 else None)
            x = x - self.velocity(x, t, state, cache, pad, act).float() / self.steps
        text_emb = torch.stack([emb[i, [n_img + j for j in s]].mean(0)
                                for i, s in enumerate(spans)])
        grid = VisGrid(self.visual_encoder.grid, self.visual_encoder.grid,
                       (self.image_size, self.image_size), self.cameras)
        return ProbeOutput(
            act_attn=torch.stack(act["probs"]).float(), txt_attn=torch.stack(txt["probs"]).float(),
            act_attn_logits=torch.stack(act["logits"]).float(),
            txt_mask=txt_mask.to(self.device), patch_features=feats.float(),
            image_embedding=vis.float().mean(1), text_embedding=text_emb.float(),
            vis_grid=grid, actions=x[..., : self.action_dim])

    # ------------------------------------------------------------------ control
    def images_from_obs(self, obs: dict[str, np.ndarray]) -> dict[str, torch.Tensor]:
        return images_from_obs(obs, self.cameras, self.name)

    @torch.inference_mode()
    def predict(self, obs: dict[str, np.ndarray], instructions: list[str],
                noise: torch.Tensor | None = None) -> np.ndarray:
        """Action chunks [B, n_action_steps, A] in the benchmark's units, integrated from
        ``noise`` (drawn when not given)."""
        proprio = torch.from_numpy(np.asarray(obs["joint_states"], np.float32))
        a_n = self.probe(self.images_from_obs(obs), instructions, proprio,
                         noise=noise).actions.cpu()
        return self.unnormalise_actions(a_n[:, : self.chunk]).numpy()

    def save(self, directory: Path, extra: dict | None = None) -> None:
        """Write the checkpoint in LeRobot's layout: config.json, model.safetensors, the
        normaliser files, the tokenizer; ``extra`` goes under ``vlarmor`` in config.json."""
        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        atomic_save(self.model.state_dict(), directory / "model.safetensors")
        state = {k: v for k, v in self.stats.items() if k.startswith("observation.state.")}
        action = {k: v for k, v in self.stats.items() if k.startswith("action.")}
        atomic_save({**state, **action}, directory / PREPROCESSOR)
        atomic_save(action, directory / POSTPROCESSOR)
        cfg = dict(self.cfg)
        if extra:
            cfg["vlarmor"] = {**cfg.get("vlarmor", {}), **extra}
        tmp = directory / "config.json.tmp"
        tmp.write_text(json.dumps(cfg, indent=2) + "\n")
        os.replace(tmp, directory / "config.json")
        self.tokenizer.save_pretrained(str(directory))


# ---------------------------------------------------------------------------- checkpoints


def _stats(directory: Path, cfg: dict) -> dict[str, torch.Tensor]:
    """The MEAN_STD statistics of state and action from LeRobot's processor files."""
    stats: dict[str, torch.Tensor] = {}
    for pattern in ("policy_preprocessor*normalizer_processor.safetensors",
                    "policy_postprocessor*unnormalizer_processor.safetensors"):
        for f in sorted(directory.glob(pattern)):
            stats.update(read_safetensors(f, "cpu"))
    mapping = cfg.get("normalization_mapping") or {}
    for kind, key in (("STATE", "observation.state"), ("ACTION", "action")):
        if mapping.get(kind) == "MEAN_STD" and f"{key}.mean" not in stats:
            raise VlarmorError(f"pi0 checkpoint {directory} normalises {key} by MEAN_STD but "
                               f"has no {key}.mean (expected in {PREPROCESSOR} or "
                               f"{POSTPROCESSOR})")
        if mapping.get(kind) not in ("MEAN_STD", "IDENTITY", None):
            raise VlarmorError(f"pi0 checkpoint {directory}: {kind} normalisation "
                               f"{mapping[kind]!r} is not supported (MEAN_STD, IDENTITY)")
    return {k: v for k, v in stats.items()
            if k.rpartition(".")[0] in ("observation.state", "action")
            and k.endswith((".mean", ".std"))}


def _with_buffers(model: PI0, rotary) -> PI0:
    """The non-persistent buffers a checkpoint does not hold (RoPE frequencies, SigLIP's
    position ids), made again on the CPU after a build on the meta device."""
    for gemma in (model.vlm.model.language_model, model.expert):
        gemma.rotary_emb = rotary(gemma.config)
    emb = model.vlm.model.vision_tower.vision_model.embeddings
    emb.register_buffer("position_ids", torch.arange(emb.num_positions)[None],
                        persistent=False)
    meta = [n for n, b in model.named_buffers() if b.is_meta]
    if meta:
        raise VlarmorError(f"pi0: buffers left unmade: {meta[:3]}")
    return model


def load_pi0(directory: Path, device: str = "cpu", dtype: str | None = None,
             name: str | None = None, gradient_checkpointing: bool = False) -> PI0Policy:
    """A LeRobot pi0 checkpoint directory (or one ``PI0Policy.save`` wrote) -> Probe. The
    network is created on the meta device and the checkpoint's tensors assigned."""
    require_hf()
    from transformers.models.gemma.modeling_gemma import GemmaRotaryEmbedding

    directory = Path(directory)
    cfg = read_config(directory)
    cfg_path = directory / "config.json"
    if cfg.get("type") != "pi0":
        raise VlarmorError(f"{cfg_path} is not a pi0 checkpoint (type {cfg.get('type')!r})")
    for key in ("paligemma_variant", "action_expert_variant", "chunk_size", "max_state_dim",
                "max_action_dim", "image_resolution", "output_features"):
        if key not in cfg:
            raise VlarmorError(f"checkpoint {cfg_path} has no {key!r}")
    torch_dtype = pick_dtype(dtype, device, cfg.get("dtype", "bfloat16"))
    if not (directory / "tokenizer.json").is_file():  # a fast one: the probe reads offsets
        raise VlarmorError(f"checkpoint {directory} is missing its tokenizer (tokenizer.json): "
                           "LeRobot reads google/paligemma-3b-pt-224's from the Hub; save it "
                           "into the directory (AutoTokenizer.from_pretrained(...)"
                           ".save_pretrained(DIR))")
    stats = _stats(directory, cfg)
    state: dict[str, torch.Tensor] = {}
    for f in weight_files(directory):
        state.update(read_safetensors(f, "cpu"))
    model = assign_checkpoint(lambda: PI0(cfg), state, directory,
                              f"pi0 ({cfg['paligemma_variant']} + "
                              f"{cfg['action_expert_variant']})")
    model = _with_buffers(model, GemmaRotaryEmbedding).to(device=device, dtype=torch_dtype)
    for gemma in (model.vlm.model.language_model, model.expert):  # RoPE stays in float32
        gemma.rotary_emb = GemmaRotaryEmbedding(gemma.config).to(device)
    policy = PI0Policy(model, cfg, load_tokenizer(directory), stats, name or f"pi0:{directory}")
    if gradient_checkpointing:
        policy.enable_gradient_checkpointing()
    return policy


# ---------------------------------------------------------------------------- random instances


def random_config(size: str, action_dim: int = 7, state_dim: int = 8, cameras: int = 2) -> dict:
    """A config.json in LeRobot's layout: ``full`` is pi0's architecture (PaliGemma 3B and
    the 300M expert), ``tiny`` the same parts at a few hundred kilobytes of weights."""
    if size not in ("full", "tiny"):
        raise VlarmorError(f"unknown size {size!r}; known: full, tiny")
    full = size == "full"
    res = 224 if full else 32
    visual = {f"observation.images.{n}": {"type": "VISUAL", "shape": [3, res, res]}
              for n in ("image", "wrist_image")[:cameras]}
    return {
        "type": "pi0", "n_obs_steps": 1,
        "paligemma_variant": "gemma_2b" if full else "tiny",
        "action_expert_variant": "gemma_300m" if full else "tiny_expert",
        "dtype": "bfloat16" if full else "float32",
        "chunk_size": 50 if full else 4, "n_action_steps": 50 if full else 4,
        "max_state_dim": 32 if full else 8, "max_action_dim": 32 if full else 8,
        "num_inference_steps": 10 if full else 3, "tokenizer_max_length": 48 if full else 16,
        "image_resolution": [res, res], "empty_cameras": 0,
        "min_period": 4e-3, "max_period": 4.0,
        "input_features": {**visual,
                           "observation.state": {"type": "STATE", "shape": [state_dim]}},
        "output_features": {"action": {"type": "ACTION", "shape": [action_dim]}},
        "normalization_mapping": {"VISUAL": "IDENTITY", "STATE": "MEAN_STD",
                                  "ACTION": "MEAN_STD"},
    }


def random_policy(size: str = "tiny", words: list[str] = (), seed: int = 0,
                  device: str = "cpu", dtype: str = "float32", action_dim: int = 7,
                  state_dim: int = 8) -> PI0Policy:
    """pi0 with random weights (and random statistics), built directly on ``device``."""
    require_hf()
    torch_dtype = DTYPES[dtype]
    check_dtype(torch_dtype, device)
    cfg = random_config(size, action_dim, state_dim)
    torch.manual_seed(seed)
    model = build_on(lambda: PI0(cfg), device, torch_dtype)
    gen = torch.Generator().manual_seed(seed)
    stats = {"observation.state.mean": torch.randn(state_dim, generator=gen) * 0.1,
             "observation.state.std": torch.rand(state_dim, generator=gen) + 0.5,
             "action.mean": torch.randn(action_dim, generator=gen) * 0.1,
             "action.std": torch.rand(action_dim, generator=gen) + 0.5}
    tokenizer = word_tokenizer(list(words))
    tokenizer.add_special_tokens({"pad_token": "<pad>"})  # pi0 pads its instructions
    return PI0Policy(model, cfg, tokenizer, stats, f"pi0:random-{size}")
