"""OpenVLA and OpenVLA-OFT behind the Probe, assembled from maintained parts.

No ``trust_remote_code``: the architecture is built here from timm (the fused DINOv2 + SigLIP
featurizers) and transformers (the Llama-2 decoder), under the published checkpoints' own
parameter names (``vision_backbone.featurizer.*``, ``vision_backbone.fused_featurizer.*``,
``projector.fc1..fc3``, ``language_model.model.*``, ``language_model.lm_head``), and the
checkpoint's safetensors are loaded into it as they are.

- ``openvla``: the sequence is [BOS, 256 visual tokens, prompt, action tokens]; the prompt is
  ``In: What action should the robot take to {instruction}?\\nOut:`` followed by token 29871;
  the positions that emit the 7 action tokens are the action queries. Action tokens are the
  last 256 ids of the 32,000-word vocabulary, decoded through 255 bin centres and
  un-normalised with the checkpoint's q01/q99 and mask for the chosen ``unnorm_key``.
- ``openvla-oft``: [BOS, 256 tokens per camera, proprio, prompt, chunk x action_dim zeroed
  action embeddings, stop]; attention is bidirectional over the whole sequence, as in OFT's
  modified Llama; the L1 regression head reads the hidden states one position before each
  placeholder (OFT's read-out), and those positions are the action queries.

The probe runs a teacher-forced forward with an attention function of our own that records,
per layer, the pre- and post-softmax rows of the action queries and the instruction tokens
over the visual columns. Closed-loop control follows OpenVLA's LIBERO evaluation: greedy
decoding, the gripper mapped from [0, 1] (1 open) to the benchmark's -1 open / +1 close.

OFT's published action head and proprio projector are PyTorch pickles; vlarmor never loads
pickles, so they are expected as ``action_head.safetensors`` and
``proprio_projector.safetensors`` (the error message tells how to convert them).
"""

from __future__ import annotations

import copy
import json
import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from safetensors import SafetensorError, safe_open
from safetensors.torch import save_file
from torch import nn

from vlarmor.errors import VlarmorError
from vlarmor.probe import ChunkedActing, ProbeOutput, VisGrid, frozen_copy, twin

KINDS = ("openvla", "openvla-oft")
PROMPT = "In: What action should the robot take to {}?\nOut:"
SPACE_TOKEN = 29871  # "▁": OpenVLA's predict_action appends it to every prompt
STOP_TOKEN = 2
ATTENTION = "vlarmor_probe"
OFT_FILES = ("action_head", "proprio_projector")
OBS_KEYS = {"agentview": "agentview_rgb", "wrist": "wrist_rgb"}


def require_hf() -> None:
    """timm and transformers are the extra ``[hf]``."""
    for module in ("timm", "transformers"):
        try:
            __import__(module)
        except ImportError:
            raise VlarmorError(f"OpenVLA needs {module}: pip install 'vlarmor[hf]'") from None


def images_from_obs(obs: dict[str, np.ndarray], cameras: tuple[str, ...], name: str
                    ) -> dict[str, torch.Tensor]:
    """The benchmark's uint8 frames (B, H, W, 3) of ``cameras`` -> [B, 3, H, W] in [0, 1]."""
    out = {}
    for cam in cameras:
        arr = np.asarray(obs[OBS_KEYS[cam]])
        if arr.ndim != 4 or arr.shape[-1] != 3:
            raise VlarmorError(f"{name} expects {cam} images (B, H, W, 3), got {arr.shape}")
        out[cam] = torch.from_numpy(arr).permute(0, 3, 1, 2).float() / 255.0
    return out


# ---------------------------------------------------------------------------- modules


class ScaleFactor(nn.Module):
    """timm's LayerScale under the name OpenVLA's checkpoints give its parameter."""

    def __init__(self, gamma: torch.Tensor) -> None:
        super().__init__()
        self.scale_factor = nn.Parameter(gamma.detach().clone())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.scale_factor


def featurizer(model_id: str, img_size: int, act_layer: str | None, overrides: dict) -> nn.Module:
    """One timm ViT as OpenVLA builds it: no classifier, LayerScale renamed."""
    import timm
    from timm.layers import LayerScale

    kwargs = {"act_layer": act_layer} if act_layer else {}
    model = timm.create_model(model_id, pretrained=False, num_classes=0, img_size=img_size,
                              **kwargs, **overrides)
    for name, module in list(model.named_modules()):
        if isinstance(module, LayerScale):
            parent, _, attr = name.rpartition(".")
            setattr(model.get_submodule(parent), attr, ScaleFactor(module.gamma))
    return model


class VisionBackbone(nn.Module):
    """DINOv2 (+ SigLIP when fused): the patch tokens of each one's second-to-last block,
    concatenated per token. Input: 3 channels per featurizer, stacked."""

    def __init__(self, cfg: dict) -> None:
        super().__init__()
        ids, sizes = cfg["timm_model_ids"], cfg["image_sizes"]
        acts = cfg.get("timm_override_act_layers") or [None] * len(ids)
        extra = cfg.get("timm_model_kwargs") or [{}] * len(ids)
        self.featurizer = featurizer(ids[0], sizes[0], acts[0], extra[0])
        self.fused_featurizer = (featurizer(ids[1], sizes[1], acts[1], extra[1])
                                 if cfg["use_fused_vision_backbone"] else None)
        self.embed_dim = self.featurizer.embed_dim + (
            self.fused_featurizer.embed_dim if self.fused_featurizer is not None else 0)

    def featurizers(self) -> list[nn.Module]:
        return [m for m in (self.featurizer, self.fused_featurizer) if m is not None]

    def forward(self, pixel_values: torch.Tensor) -> torch.Tensor:
        parts = torch.split(pixel_values, 3, dim=1)
        out = [m.get_intermediate_layers(x, n={len(m.blocks) - 2})[0]
               for m, x in zip(self.featurizers(), parts, strict=True)]
        return torch.cat(out, dim=2)


class Projector(nn.Module):
    """OpenVLA's projector: fc1 -> GELU -> fc2 -> GELU -> fc3 (fused), fc1 -> GELU -> fc2."""

    def __init__(self, fused: bool, vision_dim: int, llm_dim: int) -> None:
        super().__init__()
        self.fused = fused
        if fused:
            self.fc1 = nn.Linear(vision_dim, 4 * vision_dim)
            self.fc2 = nn.Linear(4 * vision_dim, llm_dim)
            self.fc3 = nn.Linear(llm_dim, llm_dim)
        else:
            self.fc1 = nn.Linear(vision_dim, llm_dim)
            self.fc2 = nn.Linear(llm_dim, llm_dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.fc2(F.gelu(self.fc1(x)))
        return self.fc3(F.gelu(x)) if self.fused else x


class MLPResNetBlock(nn.Module):
    def __init__(self, dim: int) -> None:
        super().__init__()
        self.ffn = nn.Sequential(nn.LayerNorm(dim), nn.Linear(dim, dim), nn.ReLU())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.ffn(x)


class MLPResNet(nn.Module):
    def __init__(self, num_blocks: int, input_dim: int, hidden_dim: int, output_dim: int) -> None:
        super().__init__()
        self.layer_norm1 = nn.LayerNorm(input_dim)
        self.fc1 = nn.Linear(input_dim, hidden_dim)
        self.mlp_resnet_blocks = nn.ModuleList(MLPResNetBlock(hidden_dim)
                                               for _ in range(num_blocks))
        self.layer_norm2 = nn.LayerNorm(hidden_dim)
        self.fc2 = nn.Linear(hidden_dim, output_dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = F.relu(self.fc1(self.layer_norm1(x)))
        for block in self.mlp_resnet_blocks:
            x = block(x)
        return self.fc2(self.layer_norm2(x))


class L1RegressionActionHead(nn.Module):
    """OFT's head: the hidden states of one chunk step's action_dim queries, concatenated ->
    that step's action."""

    def __init__(self, hidden_dim: int, action_dim: int) -> None:
        super().__init__()
        self.action_dim = action_dim
        self.model = MLPResNet(2, hidden_dim * action_dim, hidden_dim, action_dim)

    def forward(self, hidden: torch.Tensor) -> torch.Tensor:
        b = hidden.shape[0]
        return self.model(hidden.reshape(b, -1, self.action_dim * hidden.shape[-1]))


class ProprioProjector(nn.Module):
    def __init__(self, proprio_dim: int, llm_dim: int) -> None:
        super().__init__()
        self.fc1 = nn.Linear(proprio_dim, llm_dim)
        self.fc2 = nn.Linear(llm_dim, llm_dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(F.gelu(self.fc1(x)))


class OpenVLA(nn.Module):
    """The network; its state dict (without OFT's two heads) uses the published names."""

    def __init__(self, cfg: dict, oft: tuple[int, int] | None = None) -> None:
        """``oft``: (action_dim, proprio_dim) for OpenVLA-OFT's action head and projector."""
        super().__init__()
        from transformers import LlamaConfig, LlamaForCausalLM

        register_attention()
        text = LlamaConfig(**cfg["text_config"])
        self.vision_backbone = VisionBackbone(cfg)
        self.projector = Projector(cfg["use_fused_vision_backbone"],
                                   self.vision_backbone.embed_dim, text.hidden_size)
        self.language_model = LlamaForCausalLM(text)
        self.language_model.set_attn_implementation(ATTENTION)
        self.action_head = self.proprio_projector = None
        if oft is not None:
            self.action_head = L1RegressionActionHead(text.hidden_size, oft[0])
            self.proprio_projector = ProprioProjector(oft[1], text.hidden_size)

    def core_state_dict(self) -> dict[str, torch.Tensor]:
        return {k: v for k, v in self.state_dict().items()
                if not k.startswith(("action_head.", "proprio_projector."))}


# ---------------------------------------------------------------------------- attention


@dataclass
class AttentionRecord:
    """Per layer, the attention of the rows of interest over the visual columns."""

    rows: dict[str, torch.Tensor]  # name -> [B, Q] positions
    vis: slice
    probs: dict[str, dict[int, torch.Tensor]]
    logits: dict[str, dict[int, torch.Tensor]]


def _probe_attention(module, query, key, value, attention_mask, scaling=None, dropout=0.0,
                     **kwargs):
    """Eager attention that records the rows a probe asks for; the fused kernel otherwise. The
    record hangs on the module (not in a context) until the next probe, so that a layer
    recomputed under gradient checkpointing takes the same path."""
    from transformers.modeling_utils import ALL_ATTENTION_FUNCTIONS

    record = getattr(module, "vlarmor_record", None)
    if record is None:
        return ALL_ATTENTION_FUNCTIONS["sdpa"](module, query, key, value, attention_mask,
                                               scaling=scaling, dropout=dropout, **kwargs)
    groups = query.shape[1] // key.shape[1]
    key = key.repeat_interleave(groups, dim=1)
    value = value.repeat_interleave(groups, dim=1)
    scale = scaling if scaling is not None else query.shape[-1] ** -0.5
    scores = query @ key.transpose(-1, -2) * scale
    if attention_mask is not None:
        scores = scores + attention_mask
    elif getattr(module, "is_causal", False) and scores.shape[-2] > 1:
        # transformers leaves the mask out where the fused kernel can be told is_causal
        q, k = scores.shape[-2:]
        future = torch.ones(q, k, dtype=torch.bool, device=scores.device).triu(k - q + 1)
        scores = scores.masked_fill(future, torch.finfo(scores.dtype).min)
    probs = scores.float().softmax(-1).to(query.dtype)
    heads = scores.shape[1]
    for name, rows in record.rows.items():
        idx = rows[:, None, :, None].expand(-1, heads, -1, scores.shape[-1])
        record.logits[name][module.layer_idx] = scores.gather(2, idx)[..., record.vis]
        record.probs[name][module.layer_idx] = probs.gather(2, idx)[..., record.vis]
    return (probs @ value).transpose(1, 2).contiguous(), None


def checkpoint_hf_layers(model) -> None:
    """Turn on a transformers model's own gradient checkpointing, non-reentrant."""
    if hasattr(model, "activation_checkpointing_enable"):  # transformers >= 5.x's name
        model.activation_checkpointing_enable({"use_reentrant": False})
    else:
        model.gradient_checkpointing_enable({"use_reentrant": False})


def register_attention() -> None:
    from transformers import AttentionInterface

    AttentionInterface.register(ATTENTION, _probe_attention)


# ---------------------------------------------------------------------------- the Probe


def _bin_centres(n_bins: int) -> torch.Tensor:
    bins = torch.linspace(-1, 1, n_bins, dtype=torch.float64)
    return ((bins[:-1] + bins[1:]) / 2).float()


class OpenVLAPolicy(ChunkedActing):
    """OpenVLA or OpenVLA-OFT as a Probe."""

    def __init__(self, model: OpenVLA, cfg: dict, tokenizer, kind: str, name: str,
                 unnorm_key: str, chunk: int = 1, cameras: tuple[str, ...] = ("agentview",),
                 center_crop: bool = False, image_stats: list[tuple] | None = None) -> None:
        self.model = model.eval()
        self.cfg, self.tokenizer, self.kind, self.name = cfg, tokenizer, kind, name
        self.cameras, self.chunk, self.center_crop = tuple(cameras), chunk, center_crop
        self.image_size = int(cfg["image_sizes"][0])
        stats = cfg["norm_stats"][unnorm_key]
        self.unnorm_key = unnorm_key
        action = stats["action"]
        self.action_dim = len(action["q01"])
        self._q01 = torch.tensor(action["q01"], dtype=torch.float32)
        self._q99 = torch.tensor(action["q99"], dtype=torch.float32)
        self._mask = torch.tensor(action.get("mask", [True] * self.action_dim))
        proprio = stats.get("proprio")
        self._p = None if proprio is None else (
            torch.tensor(proprio["q01"], dtype=torch.float32),
            torch.tensor(proprio["q99"], dtype=torch.float32),
            torch.tensor(proprio.get("mask", [True] * len(proprio["q01"]))))
        self.vocab_size = cfg["text_config"]["vocab_size"] - cfg.get("pad_to_multiple_of", 0)
        self.n_bins = int(cfg.get("n_action_bins", 256))
        self.centres = _bin_centres(self.n_bins)
        # action logits are read in ascending value order: token vocab_size - 1 - j is bin j
        self.action_token_ids = self.vocab_size - 1 - torch.arange(self.n_bins)
        self.image_stats = image_stats or [
            (tuple(m.pretrained_cfg["mean"]), tuple(m.pretrained_cfg["std"]))
            for m in model.vision_backbone.featurizers()]
        bb = model.vision_backbone.featurizer
        self.grid = (bb.patch_embed.grid_size[0], bb.patch_embed.grid_size[1])
        self.pad_id = cfg.get("pad_token_id", 0) or 0
        self.gradient_checkpointing = False
        self._queues: dict[int, list[np.ndarray]] = {}
        self._noise_generators: dict[int, torch.Generator] = {}

    noise_shape = None  # no integration noise: neither family samples

    @property
    def visual_encoder(self) -> nn.Module:
        return self.model.vision_backbone

    def frozen_twin(self) -> OpenVLAPolicy:
        out = copy.copy(self)
        out.model = twin(self.model, "vision_backbone", frozen_copy(self.model.vision_backbone))
        out._queues, out._noise_generators = {}, {}
        return out

    @property
    def device(self) -> torch.device:
        return self.model.projector.fc1.weight.device

    @property
    def dtype(self) -> torch.dtype:
        return self.model.projector.fc1.weight.dtype

    # ------------------------------------------------------------------ units
    def _to_model_gripper(self, a: torch.Tensor) -> torch.Tensor:
        """Benchmark gripper (-1 open, +1 close) -> OpenVLA's (0 close, 1 open)."""
        a = a.clone()
        a[..., -1] = (1 - a[..., -1]) / 2
        return a

    def normalise_actions(self, a: torch.Tensor) -> torch.Tensor:
        """Benchmark actions -> the model's normalised units in [-1, 1]."""
        a = self._to_model_gripper(a.float())
        span = (self._q99 - self._q01).clamp_min(1e-8)
        norm = (2 * (a - self._q01) / span - 1).clamp(-1, 1)
        return torch.where(self._mask, norm, a)

    def unnormalise_actions(self, a_n: torch.Tensor) -> torch.Tensor:
        """The model's normalised actions -> benchmark actions (OpenVLA's LIBERO evaluation:
        gripper 2a - 1, binarised, inverted)."""
        a_n = a_n.float()
        a = torch.where(self._mask, 0.5 * (a_n + 1) * (self._q99 - self._q01 + 1e-8)
                        + self._q01, a_n)
        a[..., -1] = -torch.sign(2 * a[..., -1] - 1)
        return a

    def normalise_proprio(self, p: torch.Tensor) -> torch.Tensor:
        if self._p is None:
            raise VlarmorError(f"{self.name}: the checkpoint's statistics for "
                               f"{self.unnorm_key!r} have no proprio entry")
        q01, q99, mask = self._p
        if p.shape[-1] != q01.shape[0]:
            raise VlarmorError(f"{self.name} reads {q01.shape[0]} joint states, got "
                               f"{p.shape[-1]}")
        norm = (2 * (p.float() - q01) / (q99 - q01 + 1e-8) - 1).clamp(-1, 1)
        return torch.where(mask, norm, p.float())

    def bins_of(self, a_n: torch.Tensor) -> torch.Tensor:
        """Normalised actions -> bin indices j (token vocab_size - 1 - j), as np.digitize."""
        edges = torch.linspace(-1, 1, self.n_bins, dtype=torch.float64)
        d = torch.bucketize(a_n.clamp(-1, 1).double(), edges, right=True)  # 1 .. n_bins
        return (d - 1).clamp(0, self.n_bins - 1)

    def decode_tokens(self, tokens: torch.Tensor) -> torch.Tensor:
        """Generated token ids -> normalised actions, as OpenVLA's predict_action does."""
        idx = (self.vocab_size - tokens.cpu() - 1).clamp(0, self.centres.numel() - 1)
        return self.centres[idx]

    # ------------------------------------------------------------------ inputs
    def pixel_values(self, images: dict[str, torch.Tensor]) -> list[torch.Tensor]:
        """Per camera, [B, 3 x featurizers, S, S] normalised; differentiable."""
        out = []
        for cam in self.cameras:
            img = images.get(cam)
            if img is None or img.ndim != 4 or img.shape[1] != 3:
                shape = None if img is None else tuple(img.shape)
                raise VlarmorError(f"{self.name} expects {cam} images [B, 3, H, W], got {shape}")
            x = img.to(self.device, torch.float32)
            if self.center_crop:  # OpenVLA's LIBERO evaluation: 0.9 of the area, resized back
                h, w = x.shape[-2:]
                ch, cw = round(h * math.sqrt(0.9)), round(w * math.sqrt(0.9))
                top, left = (h - ch) // 2, (w - cw) // 2
                x = F.interpolate(x[..., top:top + ch, left:left + cw], size=(h, w),
                                  mode="bilinear", align_corners=False)
            if tuple(x.shape[-2:]) != (self.image_size, self.image_size):
                x = F.interpolate(x, size=(self.image_size, self.image_size), mode="bilinear",
                                  antialias=True, align_corners=False)
            parts = [(x - torch.tensor(m, device=x.device)[:, None, None])
                     / torch.tensor(s, device=x.device)[:, None, None]
                     for m, s in self.image_stats]
            out.append(torch.cat(parts, dim=1).to(self.dtype))
        return out

    def prompts(self, instructions: list[str]) -> tuple[list[list[int]], list[list[int]]]:
        """Token ids of each prompt (BOS first, 29871 last) and the positions of its
        instruction's tokens within it."""
        ids, spans = [], []
        for text in instructions:
            instruction = text.lower()
            prompt = PROMPT.format(instruction)
            enc = self.tokenizer(prompt, return_offsets_mapping=True)
            start = prompt.index(instruction)
            stop = start + len(instruction)
            tok = list(enc["input_ids"])
            words = [i for i, (a, b) in enumerate(enc["offset_mapping"])
                     if b > a and a < stop and b > start]
            if tok[-1] != SPACE_TOKEN:
                tok.append(SPACE_TOKEN)
            ids.append(tok)
            spans.append(words or [len(tok) - 1])
        return ids, spans

    def _embed(self, ids: list[int]) -> torch.Tensor:
        emb = self.model.language_model.get_input_embeddings()
        return emb(torch.tensor(ids, device=self.device, dtype=torch.long))

    # ------------------------------------------------------------------ Probe
    def probe(
        self,
        images: dict[str, torch.Tensor],
        instructions: list[str],
        proprio: torch.Tensor | None = None,
        actions: torch.Tensor | None = None,
        noise: torch.Tensor | None = None,
    ) -> ProbeOutput:
        """Teacher-forced forward. ``openvla`` forces the action tokens of ``actions`` (the
        benchmark's units, [B, T, A]; the first step is used) or, without them, of its own
        greedy decoding."""
        pixels = self.pixel_values(images)
        features = torch.cat([self.model.vision_backbone(p) for p in pixels], dim=1)
        vis = self.model.projector(features)
        n_vis = vis.shape[1]
        prompt_ids, spans = self.prompts(instructions)
        oft = self.kind == "openvla-oft"
        prefix = [vis]
        if oft:
            if proprio is None:
                raise VlarmorError(f"{self.name} reads the proprio state; pass proprio")
            p_n = self.normalise_proprio(proprio).to(self.device, self.dtype)
            prefix.append(self.model.proprio_projector(p_n)[:, None])
        else:
            if actions is None:
                tokens = self.generate(pixels, instructions)
            else:
                a_n = self.normalise_actions(actions[:, 0].cpu())
                tokens = self.vocab_size - 1 - self.bins_of(a_n)
            tokens = tokens.to(self.device)
        n_prefix = 1 + sum(p.shape[1] for p in prefix)
        seqs, act_rows, txt_rows = [], [], []
        for i, ids in enumerate(prompt_ids):
            emb = self._embed(ids)
            parts = [emb[:1], *(p[i] for p in prefix), emb[1:]]
            first = n_prefix + len(ids) - 1  # first position after the prompt
            if oft:
                n_q = self.chunk * self.action_dim
                parts += [torch.zeros(n_q, emb.shape[1], device=self.device, dtype=emb.dtype),
                          self._embed([STOP_TOKEN])]
            else:
                n_q = self.action_dim
                parts.append(self.model.language_model.get_input_embeddings()(tokens[i, :-1]))
            seqs.append(torch.cat(parts, dim=0))
            act_rows.append(torch.arange(first - 1, first - 1 + n_q))
            txt_rows.append(torch.tensor([n_prefix - 1 + j for j in spans[i]]))
        lengths = torch.tensor([s.shape[0] for s in seqs])
        t_max = int(lengths.max())
        pad = self._embed([self.pad_id])
        embeds = torch.stack([torch.cat([s, pad.expand(t_max - s.shape[0], -1)]) for s in seqs])
        mask = self.attention_mask(lengths, t_max, causal=not oft)
        n_txt = max(len(r) for r in txt_rows)
        txt_mask = torch.tensor([[j < len(r) for j in range(n_txt)] for r in txt_rows])
        txt_idx = torch.stack([F.pad(r, (0, n_txt - len(r))) for r in txt_rows])
        record = AttentionRecord(
            rows={"act": torch.stack(act_rows).to(self.device), "txt": txt_idx.to(self.device)},
            vis=slice(1, 1 + n_vis), probs={"act": {}, "txt": {}}, logits={"act": {}, "txt": {}})
        self._record(record)
        # transformers checkpoints layers only in training mode (Llama has no dropout)
        self.model.language_model.train(self.gradient_checkpointing)
        hidden = self.model.language_model.model(
            inputs_embeds=embeds, attention_mask=mask,
            position_ids=torch.arange(t_max, device=self.device)[None]).last_hidden_state
        rows = torch.stack(act_rows).to(self.device)
        h_act = hidden.gather(1, rows[..., None].expand(-1, -1, hidden.shape[-1]))
        out_actions = logits = None
        if oft:
            out_actions = self.model.action_head(h_act).float()
        else:
            logits = self.model.language_model.lm_head(h_act)[
                ..., self.action_token_ids.to(self.device)].float()
        text_emb = torch.stack([self._embed(ids)[spans[i]].mean(0)
                                for i, ids in enumerate(prompt_ids)])

        def layers(d: dict[int, torch.Tensor]) -> torch.Tensor:
            return torch.stack([d[k] for k in sorted(d)]).float()

        grid = VisGrid(self.grid[0], self.grid[1], (self.image_size, self.image_size),
                       self.cameras)
        return ProbeOutput(
            act_attn=layers(record.probs["act"]), txt_attn=layers(record.probs["txt"]),
            act_attn_logits=layers(record.logits["act"]), txt_mask=txt_mask.to(self.device),
            patch_features=features.float(), image_embedding=vis.float().mean(1),
            text_embedding=text_emb.float(), vis_grid=grid,
            action_logits=None if logits is None else logits[:, None],
            actions=out_actions)

    def attention_mask(self, lengths: torch.Tensor, t_max: int, causal: bool) -> torch.Tensor:
        """Additive [B, 1, T, T]: padding keys masked; causal for OpenVLA, bidirectional for
        OFT (its modified Llama attends in both directions over the whole sequence)."""
        keys = torch.arange(t_max)[None, :] < lengths[:, None]  # [B, T]
        allowed = keys[:, None, None, :].expand(-1, 1, t_max, -1)
        if causal:
            allowed = allowed & torch.ones(t_max, t_max, dtype=torch.bool).tril()
        neg = torch.finfo(self.dtype).min
        return torch.zeros(allowed.shape, dtype=self.dtype).masked_fill(~allowed, neg).to(
            self.device)

    def _record(self, record: AttentionRecord | None) -> None:
        for layer in self.model.language_model.model.layers:
            layer.self_attn.vlarmor_record = record

    def enable_gradient_checkpointing(self) -> None:
        """Recompute the decoder layers and the ViT blocks in the backward pass."""
        self.gradient_checkpointing = True
        checkpoint_hf_layers(self.model.language_model)
        for m in self.model.vision_backbone.featurizers():
            m.set_grad_checkpointing(True)

    @torch.no_grad()
    def generate(self, pixels: list[torch.Tensor], instructions: list[str]) -> torch.Tensor:
        """Greedy action tokens [B, action_dim], as OpenVLA's predict_action (left-padded)."""
        self._record(None)
        self.model.language_model.eval()
        vis = self.model.projector(torch.cat([self.model.vision_backbone(p) for p in pixels],
                                             dim=1))
        prompt_ids, _ = self.prompts(instructions)
        seqs = [torch.cat([self._embed(ids[:1]), vis[i], self._embed(ids[1:])])
                for i, ids in enumerate(prompt_ids)]
        t_max = max(s.shape[0] for s in seqs)
        pad = self._embed([self.pad_id])
        embeds = torch.stack([torch.cat([pad.expand(t_max - s.shape[0], -1), s]) for s in seqs])
        attn = torch.stack([torch.arange(t_max) >= t_max - s.shape[0] for s in seqs]).long()
        return self.model.language_model.generate(
            inputs_embeds=embeds, attention_mask=attn.to(self.device),
            max_new_tokens=self.action_dim, min_new_tokens=self.action_dim, do_sample=False,
            pad_token_id=self.pad_id)[:, -self.action_dim:]

    # ------------------------------------------------------------------ control
    def images_from_obs(self, obs: dict[str, np.ndarray]) -> dict[str, torch.Tensor]:
        return images_from_obs(obs, self.cameras, self.name)

    @torch.inference_mode()
    def predict(self, obs: dict[str, np.ndarray], instructions: list[str]) -> np.ndarray:
        """Actions [B, K, A] in the benchmark's units (K = 1 for OpenVLA, the chunk for OFT)."""
        images = self.images_from_obs(obs)
        if self.kind == "openvla-oft":
            proprio = torch.from_numpy(np.asarray(obs["joint_states"], np.float32))
            a_n = self.probe(images, instructions, proprio).actions.cpu()
            return self.unnormalise_actions(a_n).numpy()
        tokens = self.generate(self.pixel_values(images), instructions)
        return self.unnormalise_actions(self.decode_tokens(tokens))[:, None].numpy()

    def save(self, directory: Path, extra: dict | None = None) -> None:
        """Write the checkpoint as published: config.json, model.safetensors (and OFT's two
        heads), tokenizer files; ``extra`` goes under ``vlarmor`` in config.json."""
        cfg = dict(self.cfg)
        if extra:
            cfg["vlarmor"] = {**cfg.get("vlarmor", {}), **extra}
        save_checkpoint(self.model, cfg, directory)
        self.tokenizer.save_pretrained(str(directory))


# ---------------------------------------------------------------------------- checkpoints


def atomic_save(tensors: dict[str, torch.Tensor], path: Path) -> None:
    tmp = path.with_name(path.name + ".tmp")
    save_file({k: v.detach().contiguous() for k, v in tensors.items()}, str(tmp),
              metadata={"format": "pt"})
    os.replace(tmp, path)


def save_checkpoint(model: OpenVLA, cfg: dict, directory: Path) -> None:
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    atomic_save(model.core_state_dict(), directory / "model.safetensors")
    for name in OFT_FILES:
        module = getattr(model, name)
        if module is not None:
            atomic_save(module.state_dict(), directory / f"{name}.safetensors")
    tmp = directory / "config.json.tmp"
    tmp.write_text(json.dumps(cfg, indent=2) + "\n")
    os.replace(tmp, directory / "config.json")


def weight_files(directory: Path) -> list[Path]:
    index = directory / "model.safetensors.index.json"
    if index.is_file():
        try:
            shards = sorted(set(json.loads(index.read_text())["weight_map"].values()))
        except (json.JSONDecodeError, KeyError) as exc:
            raise VlarmorError(f"checkpoint index {index} is unreadable: {exc}") from None
        files = [directory / s for s in shards]
        for f in files:
            if not f.is_file():
                raise VlarmorError(f"checkpoint {directory} is missing {f.name} (listed in "
                                   f"{index.name})")
        return files
    if (directory / "model.safetensors").is_file():
        return [directory / "model.safetensors"]
    raise VlarmorError(f"checkpoint {directory} is missing model.safetensors (or "
                       "model.safetensors.index.json and its shards)")


def read_safetensors(path: Path, device: str) -> dict[str, torch.Tensor]:
    try:
        with safe_open(str(path), framework="pt", device=device) as f:
            return {k: f.get_tensor(k) for k in f.keys()}  # noqa: SIM118 (safe_open has no iter)
    except (SafetensorError, OSError, ValueError) as exc:
        raise VlarmorError(f"{path} is not a readable safetensors file: {exc}") from None


def _oft_file(directory: Path, name: str) -> Path:
    found = sorted(directory.glob(f"{name}*.safetensors"))
    if found:
        return found[0]
    pickles = sorted(directory.glob(f"{name}*.pt"))
    hint = ""
    if pickles:
        hint = (f"; {pickles[0].name} is a pickle, which vlarmor does not load: convert it "
                "where you trust it, e.g. python -c \"import torch, safetensors.torch as s; "
                f"s.save_file({{k.removeprefix('module.'): v for k, v in torch.load("
                f"'{pickles[0].name}', weights_only=True).items()}}, '{name}.safetensors')\"")
    raise VlarmorError(f"OpenVLA-OFT checkpoint {directory} is missing {name}.safetensors{hint}")


def check_dtype(dtype: torch.dtype, device: str) -> None:
    """A one-line error when ``device`` cannot run ``dtype`` (a matmul is tried)."""
    try:
        x = torch.ones(2, 2, dtype=dtype, device=device)
        (x @ x).sum().item()
    except (RuntimeError, TypeError, AssertionError) as exc:  # AssertionError: no CUDA build
        raise VlarmorError(f"{device} cannot run {dtype}: {str(exc).splitlines()[0]}") from None


DTYPES = {"float32": torch.float32, "bfloat16": torch.bfloat16, "float16": torch.float16}


def read_config(directory: Path) -> dict:
    """A checkpoint directory's config.json, with a one-line error for what is missing."""
    if not directory.is_dir():
        raise VlarmorError(f"checkpoint directory not found: {directory}")
    cfg_path = directory / "config.json"
    if not cfg_path.is_file():
        raise VlarmorError(f"checkpoint {directory} is missing config.json")
    try:
        return json.loads(cfg_path.read_text())
    except json.JSONDecodeError as exc:
        raise VlarmorError(f"checkpoint {cfg_path} is not JSON: {exc}") from None


def pick_dtype(dtype: str | None, device: str, checkpoint_dtype: str) -> torch.dtype:
    """``dtype``, else float32 on the CPU and the checkpoint's own elsewhere; checked to run."""
    torch_dtype = DTYPES.get(dtype or ("float32" if device == "cpu" else checkpoint_dtype))
    if torch_dtype is None:
        raise VlarmorError(f"unknown dtype {dtype!r}; known: {', '.join(DTYPES)}")
    check_dtype(torch_dtype, device)
    return torch_dtype


def assign_checkpoint(build, state: dict[str, torch.Tensor], directory: Path, what: str
                      ) -> nn.Module:
    """``build()`` on the meta device with the checkpoint's ``state`` assigned, strictly: a
    large model is held in memory once."""
    with torch.device("meta"):
        model = build()
    expected = set(model.state_dict())
    missing, unexpected = sorted(expected - set(state)), sorted(set(state) - expected)
    if missing or unexpected:
        raise VlarmorError(f"checkpoint {directory} does not match {what}: missing "
                           f"{missing[:3]}, unexpected {unexpected[:3]}")
    try:
        model.load_state_dict(state, strict=True, assign=True)
    except RuntimeError as exc:
        raise VlarmorError(f"checkpoint {directory} does not match {what}: "
                           f"{str(exc).splitlines()[-1].strip()}") from None
    return model


def load_tokenizer(directory: Path):
    from transformers import AutoTokenizer
    from transformers.utils import logging as hf_logging

    verbosity = hf_logging.get_verbosity()
    hf_logging.set_verbosity_error()  # it warns that config.json is not a tokenizer's model
    try:
        return AutoTokenizer.from_pretrained(str(directory))
    except (OSError, ValueError) as exc:
        raise VlarmorError(f"checkpoint {directory}: its tokenizer does not load: {exc}") from None
    finally:
        hf_logging.set_verbosity(verbosity)


def build_on(build, device: str, torch_dtype: torch.dtype) -> nn.Module:
    """``build()`` with random weights made directly on ``device`` in ``torch_dtype``."""
    previous = torch.get_default_dtype()
    torch.set_default_dtype(torch_dtype)
    try:
        with torch.device(device):
            return build()
    finally:
        torch.set_default_dtype(previous)


def pick_unnorm_key(norm_stats: dict, unnorm_key: str | None, suite: str | None) -> str:
    keys = sorted(norm_stats)
    if unnorm_key is None and suite is not None:
        for k in (suite, f"libero_{suite}", f"{suite}_no_noops", f"libero_{suite}_no_noops"):
            if k in norm_stats:
                return k
    if unnorm_key is None:
        if len(keys) == 1:
            return keys[0]
        raise VlarmorError(f"the checkpoint has statistics for several datasets; name one "
                           f"(POLICY:DIR:KEY), known: {', '.join(keys)}")
    if unnorm_key not in norm_stats:
        raise VlarmorError(f"unknown unnorm_key {unnorm_key!r}; known: {', '.join(keys)}")
    return unnorm_key


def load_openvla(directory: Path, kind: str = "openvla", unnorm_key: str | None = None,
                 suite: str | None = None, device: str = "cpu", dtype: str | None = None,
                 center_crop: bool = False, name: str | None = None,
                 gradient_checkpointing: bool = False) -> OpenVLAPolicy:
    """A published (or ``save_checkpoint``-written) OpenVLA / OpenVLA-OFT directory -> Probe.
    Parameters are created on the meta device and the checkpoint's tensors assigned, so a
    7B model is held in memory once."""
    require_hf()
    from transformers.models.llama.modeling_llama import LlamaRotaryEmbedding

    directory = Path(directory)
    if kind not in KINDS:
        raise VlarmorError(f"unknown OpenVLA family {kind!r}; known: {', '.join(KINDS)}")
    cfg = read_config(directory)
    cfg_path = directory / "config.json"
    stats_path = directory / "dataset_statistics.json"
    if "norm_stats" not in cfg and stats_path.is_file():
        cfg["norm_stats"] = json.loads(stats_path.read_text())
    for key in ("text_config", "timm_model_ids", "image_sizes", "use_fused_vision_backbone",
                "norm_stats"):
        if key not in cfg:
            raise VlarmorError(f"checkpoint {cfg_path} has no {key!r}")
    key = pick_unnorm_key(cfg["norm_stats"], unnorm_key, suite)
    torch_dtype = pick_dtype(dtype, device, cfg.get("torch_dtype", "bfloat16"))
    if not any((directory / f).is_file() for f in ("tokenizer.json", "tokenizer.model")):
        raise VlarmorError(f"checkpoint {directory} is missing its tokenizer (tokenizer.json)")
    state: dict[str, torch.Tensor] = {}
    for f in weight_files(directory):
        state.update(read_safetensors(f, "cpu"))
    oft_dims = None
    if kind == "openvla-oft":
        for part in OFT_FILES:
            state.update({f"{part}.{k.removeprefix('module.')}": v for k, v in
                          read_safetensors(_oft_file(directory, part), "cpu").items()})
        oft_dims = (len(cfg["norm_stats"][key]["action"]["q01"]),
                    state["proprio_projector.fc1.weight"].shape[1])
    model = assign_checkpoint(lambda: OpenVLA(cfg, oft_dims), state, directory, kind)
    # the rotary frequencies are a non-persistent buffer, not in the checkpoint: computed
    # again after the cast, in float32 as transformers keeps them
    lm = model.language_model.model
    lm.rotary_emb = LlamaRotaryEmbedding(model.language_model.config)
    model = model.to(device=device, dtype=torch_dtype)
    lm.rotary_emb = LlamaRotaryEmbedding(model.language_model.config).to(device)
    tokenizer = load_tokenizer(directory)
    cameras = ("agentview", "wrist")[: int(cfg.get("num_images_in_input", 2))] \
        if kind == "openvla-oft" else ("agentview",)
    chunk = int(cfg.get("num_actions_chunk", 8)) if kind == "openvla-oft" else 1
    pre = directory / "preprocessor_config.json"
    stats = None
    if pre.is_file():
        p = json.loads(pre.read_text())
        if "means" in p and "stds" in p:
            stats = [(tuple(m), tuple(s)) for m, s in zip(p["means"], p["stds"], strict=True)]
    policy = OpenVLAPolicy(model, cfg, tokenizer, kind, name or f"{kind}:{directory}", key,
                           chunk=chunk, cameras=cameras, center_crop=center_crop,
                           image_stats=stats)
    if gradient_checkpointing:
        policy.enable_gradient_checkpointing()
    return policy


# ---------------------------------------------------------------------------- random instances

PROMPT_WORDS = ("In", ":", "What", "action", "should", "the", "robot", "take", "to", "?", "Out")


def random_config(size: str, action_dim: int = 7, proprio_dim: int = 8,
                  unnorm_key: str = "random") -> dict:
    """A config.json in the published layout: ``7b`` is OpenVLA-7B's architecture, ``tiny``
    the same parts at a few hundred kilobytes of weights (64-pixel images, 8-pixel patches)."""
    if size not in ("7b", "tiny"):
        raise VlarmorError(f"unknown size {size!r}; known: 7b, tiny")
    text = {"model_type": "llama", "vocab_size": 32064, "pad_token_id": 32000,
            "bos_token_id": 1, "eos_token_id": 2, "max_position_embeddings": 2048}
    cfg = {"model_type": "openvla", "use_fused_vision_backbone": True,
           "timm_model_ids": ["vit_large_patch14_reg4_dinov2.lvd142m",
                              "vit_so400m_patch14_siglip_224"],
           "timm_override_act_layers": [None, None], "image_sizes": [224, 224],
           "llm_backbone_id": "llama2-7b-pure", "arch_specifier": "no-align+fused-gelu-mlp",
           "n_action_bins": 256, "pad_to_multiple_of": 64, "pad_token_id": 32000,
           "torch_dtype": "bfloat16"}
    if size == "7b":
        text.update(hidden_size=4096, intermediate_size=11008, num_hidden_layers=32,
                    num_attention_heads=32, num_key_value_heads=32)
    else:
        text.update(hidden_size=64, intermediate_size=128, num_hidden_layers=2,
                    num_attention_heads=4, num_key_value_heads=4)
        cfg["image_sizes"] = [64, 64]
        cfg["timm_model_kwargs"] = [
            {"embed_dim": 32, "depth": 3, "num_heads": 2, "patch_size": 8},
            {"embed_dim": 48, "depth": 3, "num_heads": 2, "patch_size": 8, "mlp_ratio": 2.0}]
    cfg["text_config"] = text
    low, high = [-1.0] * (action_dim - 1) + [0.0], [1.0] * action_dim
    cfg["norm_stats"] = {unnorm_key: {
        "action": {"q01": low, "q99": high, "mask": [True] * (action_dim - 1) + [False]},
        "proprio": {"q01": [-1.0] * proprio_dim, "q99": [1.0] * proprio_dim}}}
    return cfg


def word_tokenizer(words: list[str]):
    """A word-level fast tokenizer (BOS added, unknown words -> <unk>) for random instances;
    a real checkpoint brings its own Llama tokenizer."""
    from tokenizers import Tokenizer, models, pre_tokenizers, processors
    from transformers import PreTrainedTokenizerFast

    vocab = {"<unk>": 0, "<s>": 1, "</s>": 2}
    for w in [*PROMPT_WORDS, *words]:
        vocab.setdefault(w, len(vocab))
    tok = Tokenizer(models.WordLevel(vocab, unk_token="<unk>"))
    tok.pre_tokenizer = pre_tokenizers.Whitespace()
    tok.post_processor = processors.TemplateProcessing(single="<s> $A", special_tokens=[
        ("<s>", 1)])
    return PreTrainedTokenizerFast(tokenizer_object=tok, bos_token="<s>", eos_token="</s>",
                                   unk_token="<unk>")


def random_policy(kind: str, size: str = "tiny", words: list[str] = (), seed: int = 0,
                  device: str = "cpu", dtype: str = "float32", action_dim: int = 7,
                  proprio_dim: int = 8) -> OpenVLAPolicy:
    """OpenVLA or OpenVLA-OFT with random weights, built directly on ``device``."""
    require_hf()
    if kind not in KINDS:
        raise VlarmorError(f"unknown OpenVLA family {kind!r}; known: {', '.join(KINDS)}")
    torch_dtype = DTYPES[dtype]
    check_dtype(torch_dtype, device)
    cfg = random_config(size, action_dim, proprio_dim)
    if kind == "openvla-oft":
        cfg.update(num_images_in_input=2, num_actions_chunk=8)
    torch.manual_seed(seed)
    model = build_on(lambda: OpenVLA(cfg, (action_dim, proprio_dim) if kind == "openvla-oft"
                                     else None), device, torch_dtype)
    oft = kind == "openvla-oft"
    return OpenVLAPolicy(model, cfg, word_tokenizer(list(words)), kind, f"{kind}:random-{size}",
                         "random", chunk=8 if oft else 1,
                         cameras=("agentview", "wrist") if oft else ("agentview",))
