"""The Probe: the one interface every policy implements (shared/DESIGN.md).

Attacks, defenses and evaluation reach a policy only through this: ``act`` for closed-loop
control, ``visual_encoder`` (the only part SARF and AF may train) and ``probe``, a
differentiable forward pass that exposes the attention from the policy-critical action queries
to the visual tokens, the instruction-to-vision attention, the visual token features and the
pooled image and text embeddings.
"""

from __future__ import annotations

import copy
import inspect
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from vlarmor.errors import VlarmorError

NOISE_STREAM = 1  # an episode's integration noise: SeedSequence([episode seed, NOISE_STREAM])


@dataclass(frozen=True)
class VisGrid:
    """The visual token grid: ``rows`` x ``cols`` tokens per camera over ``image_size`` pixels,
    cameras in token order (camera-major: all tokens of the first camera, then the next)."""

    rows: int
    cols: int
    image_size: tuple[int, int]
    cameras: tuple[str, ...] = ("agentview",)

    @property
    def tokens_per_camera(self) -> int:
        return self.rows * self.cols

    @property
    def num_tokens(self) -> int:
        return self.tokens_per_camera * len(self.cameras)


@dataclass
class ProbeOutput:
    """What a differentiable forward pass of a policy exposes.

    act_attn        [L, B, heads, Q_act, N_vis]  post-softmax, action queries -> visual tokens
    txt_attn        [L, B, heads, Q_txt, N_vis]  post-softmax, instruction tokens -> visual
    patch_features  [B, N_vis, D]   the visual encoder's token features z^(i)
    image_embedding [B, D'], text_embedding [B, D']  pooled, in one shared space
    vis_grid        maps pixel masks to visual tokens
    action_logits   [B, T, A, bins] for token-emitting policies (T actions, one per step), else
                    None
    actions         [B, T, A] normalised continuous actions for regression/flow policies
    act_attn_logits pre-softmax scores, same layout as act_attn, where the model allows
    txt_mask        [B, Q_txt] which instruction positions are real words (not padding)
    """

    act_attn: torch.Tensor
    txt_attn: torch.Tensor
    patch_features: torch.Tensor
    image_embedding: torch.Tensor
    text_embedding: torch.Tensor
    vis_grid: VisGrid
    action_logits: torch.Tensor | None = None
    actions: torch.Tensor | None = None
    act_attn_logits: torch.Tensor | None = None
    txt_mask: torch.Tensor | None = None


def bin_centres(bins: torch.Tensor, n_bins: int) -> torch.Tensor:
    """The centre in [-1, 1] of each action bin index, of ``n_bins`` equal bins."""
    return -1 + (bins.float() + 0.5) * 2 / n_bins


def expected_actions(action_logits: torch.Tensor) -> torch.Tensor:
    """The expected bin of each action dimension, as an action in [-1, 1]: [..., bins] ->
    [...], the bin centres weighted by their probabilities. Differentiable, unlike the argmax
    a token-emitting policy decodes with."""
    n_bins = action_logits.shape[-1]
    centres = bin_centres(torch.arange(n_bins, device=action_logits.device), n_bins)
    return action_logits.softmax(-1) @ centres


@runtime_checkable
class Probe(Protocol):
    """A policy as vlarmor sees it."""

    name: str
    cameras: tuple[str, ...]
    image_size: int  # the square frames ``probe`` and ``act`` take, per camera
    chunk: int  # actions per prediction (executed open-loop)
    model: nn.Module  # the whole network (attacks freeze it)
    noise_shape: tuple[int, int] | None  # per-frame integration noise of flow policies

    @property
    def visual_encoder(self) -> nn.Module: ...

    def normalise_actions(self, actions: torch.Tensor) -> torch.Tensor:
        """Benchmark actions [..., A] -> the policy's normalised units in [-1, 1]."""
        ...

    def frozen_twin(self) -> Probe:
        """The same policy with a frozen copy of the current visual encoder and every other
        module shared: a defense's teacher, without a second copy of the backbone."""
        ...

    def save(self, directory, extra: dict | None = None) -> None:
        """Write a checkpoint that loads as this policy (``extra``: provenance)."""
        ...

    def act(self, obs: dict[str, np.ndarray], instructions: list[str],
            env_ids: list[int] | None = None) -> np.ndarray:
        """Batched closed-loop control: observations of B environments -> actions [B, A].
        ``env_ids`` says which environments the B rows are (0 .. B-1 without it): a policy
        keeps its per-episode state (queued chunks, noise generators) per environment."""
        ...

    def reset(self, env_ids: list[int] | None = None, seeds: list[int] | None = None) -> None:
        """Forget per-episode state (queued action chunks) of these environments, which now
        start the episodes whose ``seeds`` are given: a policy that samples draws each
        episode's noise from its seed."""
        ...

    def probe(
        self,
        images: dict[str, torch.Tensor],
        instructions: list[str],
        proprio: torch.Tensor | None = None,
        actions: torch.Tensor | None = None,
        noise: torch.Tensor | None = None,
    ) -> ProbeOutput:
        """Differentiable forward. ``images[camera]``: [B, 3, H, W] float in [0, 1];
        ``actions``: [B, T, A] environment actions for teacher forcing where needed;
        ``noise``: [B, *noise_shape] integration noise of a policy that samples (drawn when
        not given), so that a teacher and its student, or a clean and a patched frame, share
        it; a policy whose ``noise_shape`` is None ignores it."""
        ...


def _arguments(method) -> tuple[list[str], list[str]]:
    """A method's required arguments (``self`` left out) and its optional ones, by name."""
    params = list(inspect.signature(method).parameters.values())[1:]
    required = [p.name for p in params if p.default is inspect.Parameter.empty]
    return required, [p.name for p in params if p.default is not inspect.Parameter.empty]


def protocol_mismatches(policy_class: type) -> list[str]:
    """How ``policy_class``'s methods differ from the Probe's: a method missing, or one whose
    required arguments differ in number or whose optional ones differ by name. Callers pass
    the required arguments by position and the optional ones by name (``noise=``,
    ``env_ids=``), which ``isinstance(policy, Probe)`` does not check. Empty for an adapter
    that implements the Probe."""
    out = []
    for name, spec in vars(Probe).items():
        if name.startswith("_") or not inspect.isfunction(spec):
            continue
        impl = getattr(policy_class, name, None)
        if impl is None:
            out.append(f"{name}: missing")
            continue
        (want, want_opt), (have, have_opt) = _arguments(spec), _arguments(impl)
        if len(want) != len(have) or want_opt != have_opt:
            out.append(f"{name}: takes ({', '.join(have + have_opt)}), the Probe "
                       f"({', '.join(want + want_opt)})")
    return out


class ChunkedActing:
    """``act`` and ``reset`` for a policy whose ``predict(obs, instructions)`` returns action
    chunks [B, K, A]: each environment's chunk is executed open-loop from a queue, and a
    prediction is made only for the environments whose queue is empty. The class sets
    ``self._queues = {}`` and ``self._noise_generators = {}``.

    A policy that samples (``noise_shape``, flow matching's integration noise) is given
    ``predict(obs, instructions, noise=...)``, each environment's noise drawn from a
    generator seeded by its episode's seed at ``reset``: an episode then acts the same
    whichever episodes share its batch, however many environments run, and after a resume.
    An environment reset without a seed draws from the policy's ``_generator``."""

    _queues: dict[int, list[np.ndarray]]
    _noise_generators: dict[int, torch.Generator]
    _generator: torch.Generator
    noise_shape: tuple[int, int] | None

    def act(self, obs: dict[str, np.ndarray], instructions: list[str],
            env_ids: list[int] | None = None) -> np.ndarray:
        env_ids = list(range(len(instructions))) if env_ids is None else env_ids
        need = [i for i, e in enumerate(env_ids) if not self._queues.get(e)]
        if need:
            sub = {k: np.asarray(v)[need] for k, v in obs.items()}
            texts = [instructions[i] for i in need]
            if self.noise_shape is None:
                chunks = self.predict(sub, texts)
            else:
                chunks = self.predict(sub, texts, noise=torch.stack([
                    torch.randn(self.noise_shape, generator=self._noise_generators.get(
                        env_ids[i], self._generator)) for i in need]))
            for i, chunk in zip(need, chunks, strict=True):
                self._queues[env_ids[i]] = list(chunk)
        return np.stack([self._queues[e].pop(0) for e in env_ids])

    def reset(self, env_ids: list[int] | None = None, seeds: list[int] | None = None) -> None:
        """Forget the queued chunks of these environments (all without ``env_ids``); with
        ``seeds``, their episodes' noise generators start from them."""
        if env_ids is None:
            self._queues.clear()
            self._noise_generators.clear()
        if seeds is not None and len(seeds) != len(env_ids or []):
            raise ValueError(f"{len(seeds)} seeds for {len(env_ids or [])} environments")
        for i, e in enumerate(env_ids or []):
            self._queues.pop(e, None)
            self._noise_generators.pop(e, None)
            if seeds is not None and self.noise_shape is not None:
                self._noise_generators[e] = episode_noise_generator(seeds[i])


def episode_noise_generator(seed: int) -> torch.Generator:
    """The generator of an episode's integration noise: a stream of its own, not the one
    that draws the episode's patch placement from the same seed."""
    stream = np.random.SeedSequence([seed, NOISE_STREAM]).generate_state(1)[0]
    return torch.Generator().manual_seed(int(stream))


def twin(model: nn.Module, path: str, replacement: nn.Module) -> nn.Module:
    """A shallow copy of ``model`` whose submodule at ``path`` (``a.b.c``) is
    ``replacement``; every other submodule and parameter is the original's (shared, not
    copied). The modules along the path are shallow copies too, so ``model`` is unchanged."""
    head, _, rest = path.partition(".")
    out = copy.copy(model)
    out._modules = dict(model._modules)
    out._modules[head] = twin(model._modules[head], rest, replacement) if rest else replacement
    return out


def frozen_copy(module: nn.Module) -> nn.Module:
    out = copy.deepcopy(module)
    for p in out.parameters():
        p.requires_grad_(False)
    return out.eval()


def patch_tokens(
    masks: dict[str, torch.Tensor], grid: VisGrid, threshold: float = 0.5
) -> torch.Tensor:
    """K_patch: which visual tokens a pixel mask covers, [B, N_vis] bool.

    A token is covered when at least ``threshold`` of its pixel cell is under the mask
    (cells split the image evenly; a camera without a mask covers nothing).
    """
    if not 0.0 < threshold <= 1.0:
        raise VlarmorError(f"coverage threshold must be in (0, 1], got {threshold}")
    batch = next(iter(masks.values())).shape[0]
    out = []
    for cam in grid.cameras:
        m = masks.get(cam)
        if m is None:
            out.append(torch.zeros(batch, grid.tokens_per_camera, dtype=torch.bool))
            continue
        if tuple(m.shape[-2:]) != tuple(grid.image_size):
            raise VlarmorError(
                f"mask for {cam} is {tuple(m.shape[-2:])}, the policy sees {grid.image_size}"
            )
        cover = F.adaptive_avg_pool2d(m.float().reshape(batch, 1, *m.shape[-2:]),
                                      (grid.rows, grid.cols))
        out.append(cover.reshape(batch, -1) >= threshold - 1e-6)
    return torch.cat(out, dim=1)
