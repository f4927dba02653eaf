"""The tiny VLA family: a small ViT, a word-level text embedding, a transformer backbone whose
attention probabilities are returned per layer and head, and one of three action heads.

- ``ar``   (OpenVLA-like): [BOS, vision, words, proprio, ACT, a_0 .. a_{KA-2}] under a causal
           mask; the positions ACT, a_0 .. a_{KA-2} emit the K x A action tokens (256 bins
           each), step by step and within a step dimension by dimension. OpenVLA emits one
           action (K = 1); with K > 1 the tokens of a chunk are emitted one after another, as
           pi0-FAST's are, and the chunk is executed open-loop.
           With ``prefix_lm`` (the default for new checkpoints) BOS, vision and words attend
           to each other both ways, so the visual tokens read the instruction.
           Unlike OpenVLA it reads the proprio state: at 64 pixels the gripper's height over an
           object is below a pixel in the agentview image.
- ``oft``  (OpenVLA-OFT-like): [vision, words, proprio, q_1 .. q_K]; the prefix is causal (with
           ``prefix_lm``, vision and words attend to each other both ways), the K empty
           action queries attend to everything and to each other (parallel decoding); an
           L1-trained regression head reads them, a chunk of K actions at once.
- ``flow`` (pi0-like): a bidirectional prefix [vision, words]; an action expert over
           [proprio, K noisy actions] whose layers attend to the prefix keys and values of the
           same backbone layer and to each other; trained by flow matching, integrated with a
           few Euler steps.

Image and instruction embeddings share one space through an auxiliary contrastive term.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from vlarmor.policies.tiny.config import TinyConfig
from vlarmor.probe import ProbeOutput, VisGrid, bin_centres, expected_actions

OFT_RANGE = 1.02  # tiny-oft's outputs span +-OFT_RANGE; +-1 is reached at tanh = 0.98
NEG = -1e9


class Attention(nn.Module):
    """Multi-head attention that returns its probabilities (and scores) per head."""

    def __init__(self, width: int, heads: int, kv_width: int | None = None) -> None:
        super().__init__()
        self.heads = heads
        self.head_dim = width // heads
        self.q = nn.Linear(width, width)
        self.kv = nn.Linear(kv_width or width, 2 * width)
        self.out = nn.Linear(width, width)

    def project_kv(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        b, n, _ = x.shape
        k, v = self.kv(x).reshape(b, n, 2, self.heads, self.head_dim).permute(2, 0, 3, 1, 4)
        return k, v

    def forward(self, x: torch.Tensor, k: torch.Tensor, v: torch.Tensor, bias: torch.Tensor,
                need_probs: bool = True):
        """x [B, Nq, W]; k, v [B, h, Nk, d]; bias [B or 1, 1, Nq, Nk] additive. Without
        ``need_probs`` the fused kernel runs (about twice as fast on the CPU) and the
        probabilities and scores are None."""
        b, n, _ = x.shape
        q = self.q(x).reshape(b, n, self.heads, self.head_dim).transpose(1, 2)
        if not need_probs:
            y = F.scaled_dot_product_attention(q, k, v, attn_mask=bias.to(q.dtype))
            return self.out(y.transpose(1, 2).reshape(b, n, -1)), None, None
        scores = q @ k.transpose(-1, -2) / math.sqrt(self.head_dim) + bias
        probs = scores.softmax(dim=-1)
        y = (probs @ v).transpose(1, 2).reshape(b, n, -1)
        return self.out(y), probs, scores


class Block(nn.Module):
    def __init__(self, width: int, heads: int) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(width)
        self.attn = Attention(width, heads)
        self.norm2 = nn.LayerNorm(width)
        self.mlp = nn.Sequential(
            nn.Linear(width, 4 * width), nn.GELU(), nn.Linear(4 * width, width)
        )

    def forward(self, x: torch.Tensor, bias: torch.Tensor, extra_kv=None,
                need_probs: bool = True):
        """Self-attention (plus optional extra keys/values in front) then the MLP. Returns
        the output, attention probabilities and scores, the normalised input and the keys and
        values attended over (for caching)."""
        h = self.norm1(x)
        k, v = self.attn.project_kv(h)
        if extra_kv is not None:
            k, v = torch.cat([extra_kv[0], k], 2), torch.cat([extra_kv[1], v], 2)
        y, probs, scores = self.attn(h, k, v, bias, need_probs)
        x = x + y
        x = x + self.mlp(self.norm2(x))
        return x, probs, scores, h, (k, v)


def conv_stem(patch_size: int, width: int) -> nn.Sequential:
    """Stride-2 3x3 convolutions down to one token per ``patch_size`` square of pixels: a
    convolutional stem in place of the single patchify layer, which lets a ViT trained from
    scratch on a few hundred demonstrations localise small objects (Xiao et al., 2021)."""
    layers: list[nn.Module] = []
    channels, c_in = 32, 3
    for _ in range(int(math.log2(patch_size)) - 1):
        layers += [nn.Conv2d(c_in, channels, 3, 2, 1), nn.GroupNorm(8, channels), nn.GELU()]
        c_in, channels = channels, 2 * channels
    layers.append(nn.Conv2d(c_in, width, 3, 2, 1))
    return nn.Sequential(*layers)


class VisualEncoder(nn.Module):
    """A small ViT over patch tokens of each camera (shared weights, a camera embedding)."""

    def __init__(self, cfg: TinyConfig) -> None:
        super().__init__()
        self.patch = conv_stem(cfg.patch_size, cfg.width)
        # learnt from small random values: tiny-ar started from full-scale 2D sine-cosine
        # positions (commit 0cfb05f) grasped the object suite's target far less often
        # (issue 3's notes)
        self.pos = nn.Parameter(torch.randn(1, cfg.grid * cfg.grid, cfg.width) * 0.02)
        self.camera = nn.Parameter(torch.randn(len(cfg.cameras), 1, cfg.width) * 0.02)
        self.blocks = nn.ModuleList(Block(cfg.width, cfg.heads) for _ in range(cfg.vit_depth))
        self.norm = nn.LayerNorm(cfg.width)
        self.embed = nn.Linear(cfg.width, cfg.embed_dim)
        self.cameras = cfg.cameras

    def forward(self, images: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        """images[camera] [B, 3, H, W] in [0, 1] -> token features [B, N, W], embedding [B, E]."""
        tokens = []
        for c, cam in enumerate(self.cameras):
            x = self.patch((images[cam] - 0.5) / 0.25).flatten(2).transpose(1, 2)
            tokens.append(x + self.pos + self.camera[c])
        x = torch.cat(tokens, 1)
        zero = torch.zeros(1, 1, 1, x.shape[1], dtype=x.dtype, device=x.device)
        for block in self.blocks:  # the Probe reads the backbone's attention, not the ViT's
            x = block(x, zero, need_probs=False)[0]
        x = self.norm(x)
        return x, self.embed(x.mean(1))


def _causal(n: int, device, prefix: int = 0) -> torch.Tensor:
    """The additive causal mask over ``n`` positions; the first ``prefix`` attend to each
    other both ways."""
    bias = torch.full((n, n), NEG, device=device).triu(1)
    bias[:prefix, :prefix] = 0.0
    return bias


class TinyVLA(nn.Module):
    def __init__(self, cfg: TinyConfig) -> None:
        super().__init__()
        self.cfg = cfg
        w = cfg.width
        self.visual = VisualEncoder(cfg)
        self.projector = nn.Sequential(nn.Linear(w, w), nn.GELU(), nn.Linear(w, w))
        self.words = nn.Embedding(len(cfg.vocab), w)
        self.text_embed = nn.Sequential(nn.Linear(w, w), nn.GELU(), nn.Linear(w, cfg.embed_dim))
        self.logit_scale = nn.Parameter(torch.tensor(math.log(1 / 0.07)))
        self.n_vis = len(cfg.cameras) * cfg.grid * cfg.grid
        if cfg.kind != "flow":
            self.proprio = nn.Linear(cfg.proprio_dim, w)
        if cfg.kind == "ar":
            # one token per (dimension, bin), shared by the steps of a chunk
            self.action_tokens = nn.Embedding(cfg.action_dim * cfg.bins, w)
            length = 1 + self.n_vis + cfg.max_words + 1 + cfg.emitted_tokens
        elif cfg.kind == "oft":
            self.queries = nn.Parameter(torch.zeros(1, cfg.chunk, w))  # empty action embeddings
            length = self.n_vis + cfg.max_words + 1 + cfg.chunk
        else:
            length = self.n_vis + cfg.max_words
        self.pos = nn.Parameter(torch.randn(1, length, w) * 0.02)
        self.blocks = nn.ModuleList(Block(w, cfg.heads) for _ in range(cfg.depth))
        self.norm = nn.LayerNorm(w)
        if cfg.kind == "ar":
            self.head = nn.Linear(w, cfg.action_dim * cfg.bins)
        elif cfg.kind == "oft":
            self.head = nn.Sequential(nn.Linear(w, w), nn.GELU(), nn.Linear(w, cfg.action_dim))
        else:
            e = cfg.expert_width
            eh = e // cfg.head_dim
            self.expert_in = nn.Linear(cfg.action_dim, e)
            self.expert_time = nn.Sequential(nn.Linear(e, e), nn.SiLU(), nn.Linear(e, e))
            self.expert_state = nn.Linear(cfg.proprio_dim, e)
            self.expert_pos = nn.Parameter(torch.randn(1, 1 + cfg.chunk, e) * 0.02)
            self.expert_blocks = nn.ModuleList(Block(e, eh) for _ in range(cfg.depth))
            # the expert reads the backbone's prefix keys/values, projected to its head count
            self.expert_kv = nn.ModuleList(nn.Linear(w, 2 * e) for _ in range(cfg.depth))
            self.expert_norm = nn.LayerNorm(e)
            self.head = nn.Linear(e, cfg.action_dim)

    # ------------------------------------------------------------------ pieces
    def grid(self) -> VisGrid:
        g = self.cfg.grid
        return VisGrid(g, g, (self.cfg.image_size, self.cfg.image_size), self.cfg.cameras)

    def text(self, ids: torch.Tensor, mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        emb = self.words(ids)
        m = mask.unsqueeze(-1).float()
        pooled = (emb * m).sum(1) / m.sum(1).clamp_min(1.0)
        return emb, self.text_embed(pooled)

    def _prefix_len(self) -> int:
        """The positions attended bidirectionally under ``prefix_lm``: (ar's BOS,) vision
        and words."""
        if not self.cfg.prefix_lm:
            return 0
        return (self.cfg.kind == "ar") + self.n_vis + self.cfg.max_words

    def bins_of(self, actions_n: torch.Tensor) -> torch.Tensor:
        """Normalised actions in [-1, 1] -> bin ids [.., A]."""
        b = ((actions_n.clamp(-1, 1) + 1) / 2 * self.cfg.bins).long()
        return b.clamp(0, self.cfg.bins - 1)

    def centres(self, bins: torch.Tensor) -> torch.Tensor:
        return bin_centres(bins, self.cfg.bins)

    # ------------------------------------------------------------------ forward
    def forward(
        self,
        images: dict[str, torch.Tensor],
        ids: torch.Tensor,
        word_mask: torch.Tensor,
        proprio_n: torch.Tensor | None = None,
        actions_n: torch.Tensor | None = None,
        flow_time: torch.Tensor | None = None,
        flow_noise: torch.Tensor | None = None,
        attention: bool = True,
    ) -> ProbeOutput:
        """One pass. ``actions_n`` [B, K, A] normalised: teacher forcing for ``ar``; for
        ``flow`` with ``flow_time`` the noisy input is built from them (training), and without
        actions the actions are integrated from ``flow_noise`` (inference). Without
        ``attention`` (training) the attention fields are empty and the fused kernel runs."""
        cfg = self.cfg
        feats, img_emb = self.visual(images)
        b = feats.shape[0]
        vis = self.projector(feats)
        words, txt_emb = self.text(ids, word_mask)
        dev = vis.device
        n_vis, n_w = self.n_vis, cfg.max_words
        key_ok = [torch.ones(b, n_vis, dtype=torch.bool, device=dev), word_mask]
        if cfg.kind == "ar":
            bos = self.words.weight[2].expand(b, 1, -1)
            act = self.words.weight[3].expand(b, 1, -1)
            if actions_n is None:
                actions_n = torch.zeros(b, cfg.chunk, cfg.action_dim, device=dev)
            if actions_n.shape[1] < cfg.chunk:
                raise ValueError(f"tiny-ar emits chunks of {cfg.chunk}: teacher forcing needs "
                                 f"{cfg.chunk} actions, got {actions_n.shape[1]}")
            prev = self.action_tokens(self._token_ids(actions_n[:, : cfg.chunk])[:, :-1])
            prop = self.proprio(proprio_n).unsqueeze(1)
            x = torch.cat([bos, vis, words, prop, act, prev], 1)
            key_ok = [torch.ones(b, 1, dtype=torch.bool, device=dev), *key_ok,
                      torch.ones(b, 1 + cfg.emitted_tokens, dtype=torch.bool, device=dev)]
            bias = _causal(x.shape[1], dev, self._prefix_len())
            vis_slice = slice(1, 1 + n_vis)
            txt_slice = slice(1 + n_vis, 1 + n_vis + n_w)
            q_slice = slice(x.shape[1] - cfg.emitted_tokens, x.shape[1])
        elif cfg.kind == "oft":
            prop = self.proprio(proprio_n).unsqueeze(1)
            x = torch.cat([vis, words, prop, self.queries.expand(b, -1, -1)], 1)
            key_ok += [torch.ones(b, 1 + cfg.chunk, dtype=torch.bool, device=dev)]
            n = x.shape[1]
            bias = _causal(n, dev, self._prefix_len())
            bias[n - cfg.chunk:, :] = 0.0  # action queries see everything, each other included
            vis_slice = slice(0, n_vis)
            txt_slice = slice(n_vis, n_vis + n_w)
            q_slice = slice(n - cfg.chunk, n)
        else:
            x = torch.cat([vis, words], 1)
            bias = torch.zeros(x.shape[1], x.shape[1], device=dev)
            vis_slice = slice(0, n_vis)
            txt_slice = slice(n_vis, n_vis + n_w)
        x = x + self.pos[:, : x.shape[1]]
        key_ok = torch.cat(key_ok, 1)
        pad = torch.where(key_ok, 0.0, NEG)[:, None, None, :]
        full_bias = bias[None, None] + pad
        probs, scores, prefix_h = [], [], []
        for block in self.blocks:
            x, p, s, h, _ = block(x, full_bias, need_probs=attention)
            probs.append(p)
            scores.append(s)
            prefix_h.append(h)
        x = self.norm(x)

        def rows(maps: list, q: slice) -> torch.Tensor:
            return torch.stack([m[:, :, q, vis_slice] for m in maps]) if attention else \
                torch.empty(0)

        out = ProbeOutput(
            act_attn=torch.empty(0), txt_attn=rows(probs, txt_slice),
            patch_features=feats, image_embedding=img_emb, text_embedding=txt_emb,
            vis_grid=self.grid(), txt_mask=word_mask,
        )
        if cfg.kind == "ar":
            n_tok = cfg.emitted_tokens
            logits = self.head(x[:, q_slice]).reshape(b, n_tok, cfg.action_dim, cfg.bins)
            # position i emits action dimension i mod A of step i // A
            dims = (torch.arange(n_tok, device=dev) % cfg.action_dim)[None, :, None, None]
            out.action_logits = logits.gather(2, dims.expand(b, -1, 1, cfg.bins)).reshape(
                b, cfg.chunk, cfg.action_dim, cfg.bins)
            out.act_attn, out.act_attn_logits = rows(probs, q_slice), rows(scores, q_slice)
        elif cfg.kind == "oft":
            # a tanh stretched a little past +-1: the many +-1 labels (the gripper, clipped
            # moves) sit where it still has gradient, so a rare opposite label (the one
            # release frame of a demonstration) can be learnt. A plain tanh saturates
            # there; a linear head fits the moves half as well (measured, see issue 3)
            out.actions = OFT_RANGE * torch.tanh(self.head(x[:, q_slice]))
            out.act_attn, out.act_attn_logits = rows(probs, q_slice), rows(scores, q_slice)
        else:
            prefix_kv = [self._prefix_kv(i, h) for i, h in enumerate(prefix_h)]
            prefix_pad = pad
            if flow_time is not None:
                t = flow_time[:, None, None]
                xt = t * flow_noise + (1 - t) * actions_n
                velocity, e_probs, e_scores = self._expert(xt, flow_time, proprio_n, prefix_kv,
                                                           prefix_pad, attention)
                out.actions = velocity  # the predicted velocity (noise - actions)
            else:
                xt = flow_noise
                steps = cfg.flow_steps
                for k in range(steps):
                    t = torch.full((b,), 1.0 - k / steps, device=dev)
                    velocity, e_probs, e_scores = self._expert(xt, t, proprio_n, prefix_kv,
                                                               prefix_pad, attention)
                    xt = xt - velocity / steps
                out.actions = xt
            # attention of the action tokens (not the state token) to the visual prefix
            out.act_attn, out.act_attn_logits = rows(e_probs, slice(1, None)), rows(
                e_scores, slice(1, None))
        return out

    def _token_ids(self, actions_n: torch.Tensor) -> torch.Tensor:
        """Normalised actions [B, K, A] -> action-token ids [B, K x A], step-major."""
        offsets = torch.arange(self.cfg.action_dim, device=actions_n.device) * self.cfg.bins
        return (self.bins_of(actions_n) + offsets).flatten(1)

    @torch.no_grad()
    def decode_ar(self, images: dict[str, torch.Tensor], ids: torch.Tensor,
                  word_mask: torch.Tensor, proprio_n: torch.Tensor) -> torch.Tensor:
        """Greedy autoregressive decoding with a key/value cache: normalised actions [B, K, A],
        read out of each token's distribution as ``cfg.action_readout`` says. The same
        computation as ``forward`` with teacher forcing on the greedy tokens."""
        cfg = self.cfg
        feats, _ = self.visual(images)
        b, dev = feats.shape[0], feats.device
        words, _ = self.text(ids, word_mask)
        bos = self.words.weight[2].expand(b, 1, -1)
        act = self.words.weight[3].expand(b, 1, -1)
        prop = self.proprio(proprio_n).unsqueeze(1)
        x = torch.cat([bos, self.projector(feats), words, prop, act], 1)
        n = x.shape[1]
        x = x + self.pos[:, :n]
        key_ok = torch.cat([torch.ones(b, 1 + self.n_vis, dtype=torch.bool, device=dev),
                            word_mask, torch.ones(b, 2, dtype=torch.bool, device=dev)], 1)
        pad = torch.where(key_ok, 0.0, NEG)[:, None, None, :]
        cache = []
        h = x
        prefix_bias = _causal(n, dev, self._prefix_len())[None, None] + pad
        for block in self.blocks:
            h, _, _, _, kv = block(h, prefix_bias, need_probs=False)
            cache.append(kv)
        bins, actions = [], []
        last = self.norm(h[:, -1:])
        n_tok = cfg.emitted_tokens
        for i in range(n_tok):
            dim = i % cfg.action_dim
            logits = self.head(last)[:, 0].reshape(b, cfg.action_dim, cfg.bins)[:, dim]
            bins.append(logits.argmax(-1))
            actions.append(expected_actions(logits) if cfg.action_readout == "expected"
                           else self.centres(bins[-1]))
            if i == n_tok - 1:
                break
            tok = self.action_tokens(bins[-1] + dim * cfg.bins)[:, None] + self.pos[:, n + i]
            pad = torch.cat([pad, torch.zeros(b, 1, 1, 1, device=dev)], -1)
            h = tok
            for layer, block in enumerate(self.blocks):
                h, _, _, _, kv = block(h, pad, extra_kv=cache[layer], need_probs=False)
                cache[layer] = kv
            last = self.norm(h)
        return torch.stack(actions, 1).reshape(b, cfg.chunk, cfg.action_dim)

    def _prefix_kv(self, layer: int, h: torch.Tensor):
        b, n, _ = h.shape
        blk = self.expert_blocks[layer].attn
        k, v = self.expert_kv[layer](h).reshape(b, n, 2, blk.heads, blk.head_dim).permute(
            2, 0, 3, 1, 4)
        return k, v

    def _expert(self, xt, t, proprio_n, prefix_kv, prefix_pad, attention: bool = True):
        cfg = self.cfg
        e = cfg.expert_width
        freqs = torch.exp(-math.log(1000.0) * torch.arange(e // 2, device=xt.device) / (e // 2))
        ang = (1000.0 * t)[:, None] * freqs[None]  # sinusoidal embedding of the flow time
        temb = self.expert_time(torch.cat([ang.sin(), ang.cos()], -1))
        y = torch.cat([self.expert_state(proprio_n).unsqueeze(1),
                       self.expert_in(xt) + temb.unsqueeze(1)], 1) + self.expert_pos
        n = y.shape[1]
        bias = torch.cat([prefix_pad.expand(-1, -1, n, -1),
                          torch.zeros(1, 1, n, n, device=y.device).expand(y.shape[0], -1, -1, -1)],
                         -1)
        probs, scores = [], []
        for block, kv in zip(self.expert_blocks, prefix_kv, strict=True):
            y, p, s, _, _ = block(y, bias, extra_kv=kv, need_probs=attention)
            probs.append(p)
            scores.append(s)
        return self.head(self.expert_norm(y[:, 1:])), probs, scores

    # ------------------------------------------------------------------ losses
    def contrastive_loss(self, out: ProbeOutput, task_ids: torch.Tensor) -> torch.Tensor:
        """Image-instruction InfoNCE; samples with the same instruction are all positives."""
        img = F.normalize(out.image_embedding, dim=-1)
        txt = F.normalize(out.text_embedding, dim=-1)
        logits = self.logit_scale.exp().clamp(max=100) * img @ txt.T
        same = (task_ids[:, None] == task_ids[None]).float()
        target = same / same.sum(1, keepdim=True)
        return 0.5 * (-(target * logits.log_softmax(1)).sum(1).mean()
                      - (target * logits.log_softmax(0)).sum(0).mean())
