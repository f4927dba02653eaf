"""The tiny VLAs behind the Probe: pre-processing, action (un)normalisation, chunk queues,
and checkpoints (``config.json`` + ``model.safetensors`` in a directory)."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from vlarmor.errors import VlarmorError
from vlarmor.policies.tiny.config import TinyConfig
from vlarmor.policies.tiny.model import TinyVLA
from vlarmor.policies.tiny.tokenizer import WordTokenizer
from vlarmor.probe import ChunkedActing, ProbeOutput, frozen_copy, twin

OBS_KEYS = {"agentview": "agentview_rgb", "wrist": "wrist_rgb"}


class TinyPolicy(ChunkedActing):
    """A tiny VLA as a Probe."""

    def __init__(self, model: TinyVLA, name: str) -> None:
        self.model = model.eval()
        self.cfg = model.cfg
        self.name = name
        self.cameras = self.cfg.cameras
        self.image_size = self.cfg.image_size
        self.tokenizer = WordTokenizer(self.cfg.vocab, self.cfg.max_words)
        self._q01 = torch.tensor(self.cfg.action_q01)
        self._q99 = torch.tensor(self.cfg.action_q99)
        self._p_mean = torch.tensor(self.cfg.proprio_mean)
        self._p_std = torch.tensor(self.cfg.proprio_std)
        self.chunk = self.cfg.chunk
        self.noise_shape = (self.chunk, self.cfg.action_dim) if self.cfg.kind == "flow" else None
        self._queues: dict[int, list[np.ndarray]] = {}
        self._noise_generators: dict[int, torch.Generator] = {}
        self._generator = torch.Generator().manual_seed(0)

    @property
    def visual_encoder(self) -> torch.nn.Module:
        return self.model.visual

    def frozen_twin(self) -> TinyPolicy:
        return TinyPolicy(twin(self.model, "visual", frozen_copy(self.model.visual)), self.name)

    def save(self, directory: Path, extra: dict | None = None) -> None:
        save_checkpoint(self.model, Path(directory), extra)

    # ------------------------------------------------------------------ normalisation
    def normalise_actions(self, a: torch.Tensor) -> torch.Tensor:
        span = (self._q99 - self._q01).clamp_min(1e-6)
        return (2 * (a - self._q01) / span - 1).clamp(-1, 1)

    def unnormalise_actions(self, a_n: torch.Tensor) -> torch.Tensor:
        return (a_n + 1) / 2 * (self._q99 - self._q01) + self._q01

    def normalise_proprio(self, p: torch.Tensor) -> torch.Tensor:
        """The first ``proprio_dim`` joint states, normalised: the tabletop appends new joint
        states at the end (the fingers' speed, simulation version 3), so a checkpoint trained
        before reads the ones it knows."""
        dim = self.cfg.proprio_dim
        if p.shape[-1] < dim:
            raise VlarmorError(f"{self.name} reads {dim} joint states, got {p.shape[-1]}")
        return (p[..., :dim] - self._p_mean) / self._p_std

    def images_from_obs(self, obs: dict[str, np.ndarray]) -> dict[str, torch.Tensor]:
        out = {}
        for cam in self.cameras:
            arr = np.asarray(obs[OBS_KEYS[cam]])
            if arr.ndim != 4 or arr.shape[1:] != (self.image_size, self.image_size, 3):
                raise VlarmorError(
                    f"{self.name} expects {cam} images of shape (B, {self.image_size}, "
                    f"{self.image_size}, 3), got {arr.shape}"
                )
            out[cam] = torch.from_numpy(arr).permute(0, 3, 1, 2).float() / 255.0
        return out

    # ------------------------------------------------------------------ Probe
    def probe(
        self,
        images: dict[str, torch.Tensor],
        instructions: list[str],
        proprio: torch.Tensor | None = None,
        actions: torch.Tensor | None = None,
        noise: torch.Tensor | None = None,
    ) -> ProbeOutput:
        for cam in self.cameras:
            img = images.get(cam)
            if img is None or img.ndim != 4 or tuple(img.shape[1:]) != (3, self.image_size,
                                                                      self.image_size):
                shape = None if img is None else tuple(img.shape)
                raise VlarmorError(
                    f"{self.name} expects {cam} images [B, 3, {self.image_size}, "
                    f"{self.image_size}], got {shape}"
                )
        b = images[self.cameras[0]].shape[0]
        ids, mask = self.tokenizer.encode(instructions)
        p_n = None if proprio is None else self.normalise_proprio(proprio)
        if p_n is None:
            p_n = torch.zeros(b, self.cfg.proprio_dim)
        a_n = None if actions is None else self.normalise_actions(actions)
        if self.cfg.kind == "flow" and noise is None:
            noise = torch.randn(b, self.cfg.chunk, self.cfg.action_dim,
                                generator=self._generator)
        return self.model(images, ids, mask, p_n, a_n if self.cfg.kind == "ar" else None,
                          flow_noise=noise)

    @torch.inference_mode()
    def predict(self, obs: dict[str, np.ndarray], instructions: list[str],
                noise: torch.Tensor | None = None) -> np.ndarray:
        """Actions [B, K, A] in environment units; tiny-flow integrates them from ``noise``
        (drawn when not given)."""
        images = self.images_from_obs(obs)
        proprio = torch.from_numpy(np.asarray(obs["joint_states"], np.float32))
        if self.cfg.kind != "ar":
            actions_n = self.probe(images, instructions, proprio,
                                   noise=noise).actions.clamp(-1, 1)
            return self.unnormalise_actions(actions_n).numpy()
        ids, mask = self.tokenizer.encode(instructions)
        actions_n = self.model.decode_ar(images, ids, mask, self.normalise_proprio(proprio))
        return self.unnormalise_actions(actions_n).numpy()


# ---------------------------------------------------------------------- checkpoints


def save_checkpoint(model: TinyVLA, directory: Path, extra: dict | None = None) -> None:
    """config.json + model.safetensors, each written atomically."""
    directory.mkdir(parents=True, exist_ok=True)
    weights = {k: v.detach().contiguous().clone() for k, v in model.state_dict().items()}
    tmp = directory / "model.safetensors.tmp"
    save_file(weights, str(tmp))
    os.replace(tmp, directory / "model.safetensors")
    meta = {"architecture": f"tiny-{model.cfg.kind}", "config": model.cfg.to_dict(),
            **(extra or {})}
    tmp = directory / "config.json.tmp"
    tmp.write_text(json.dumps(meta, indent=2) + "\n")
    os.replace(tmp, directory / "config.json")


def load_checkpoint(directory: Path, kind: str | None = None) -> tuple[TinyVLA, dict]:
    """Load a tiny VLA; a wrong, missing or damaged checkpoint is a VlarmorError naming it."""
    directory = Path(directory)
    cfg_path, weights_path = directory / "config.json", directory / "model.safetensors"
    if not directory.is_dir():
        raise VlarmorError(f"checkpoint directory not found: {directory}")
    for p in (cfg_path, weights_path):
        if not p.is_file():
            raise VlarmorError(f"checkpoint {directory} is missing {p.name}")
    try:
        meta = json.loads(cfg_path.read_text())
        cfg = TinyConfig(**meta["config"])
    except (json.JSONDecodeError, KeyError, TypeError, ValueError) as exc:
        raise VlarmorError(f"checkpoint {cfg_path} has a bad config: {exc}") from None
    if kind is not None and cfg.kind != kind:
        raise VlarmorError(f"checkpoint {directory} is tiny-{cfg.kind}, not tiny-{kind}")
    try:
        state = load_file(str(weights_path))
    except (SafetensorError, OSError, ValueError) as exc:
        raise VlarmorError(
            f"checkpoint {weights_path} is not a readable safetensors file: {exc}") from None
    model = TinyVLA(cfg)
    missing, unexpected = model.load_state_dict(state, strict=False)
    if missing or unexpected:
        raise VlarmorError(f"checkpoint {weights_path} does not match tiny-{cfg.kind}: "
                           f"missing {missing[:3]}, unexpected {unexpected[:3]}")
    return model, meta
