"""The one optimisation loop every patch attack runs, over frames from demonstrations.

An attack is a weighted sum of named objectives (``METHODS``). Each step draws a batch of
frames, gives every frame its own EOT placement (digital: drawn here in the primary camera;
physical: the tabletop renderer's in every camera, ``attacks.physical``, with an illumination
gain), composites the patch (Eq. 1), probes the
policy on the clean and the patched frames, and takes an Adam step (or, for EDPA, a signed
gradient step) on the patch, which stays in [0, 1]. Every ``val_every`` steps the objective
is measured on held-out demonstrations under fixed placements, and the best patch so far is
kept. ``<out>.state.safetensors`` holds everything the loop needs to continue: the same
command after a kill resumes where it stopped.
"""

from __future__ import annotations

import json
import os
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from PIL import Image
from safetensors import safe_open
from safetensors.torch import load_file, save_file

from vlarmor.attacks.objectives import (
    attn_guidance_loss,
    default_palette,
    edpa_alignment_loss,
    edpa_repulsion_loss,
    feature_dispersion_loss,
    misalignment_loss,
    nps_loss,
    total_variation_loss,
    uada_loss,
    upa_loss,
)
from vlarmor.errors import VlarmorError
from vlarmor.parallel import DataParallel, take
from vlarmor.patch import (
    EOTConfig,
    TorchPlacement,
    apply_patch,
    sample_placements,
    side_for_area,
)
from vlarmor.probe import ProbeOutput, expected_actions, patch_tokens

# weights of the minimised sum; AGSD is Eq. 3, the ablations are the paper's Fig. 4
METHODS: dict[str, dict[str, float]] = {
    "agsd": {"attn": 0.8, "disp": -0.2, "misalign": -0.5},
    "agsd-attn": {"attn": 0.8},
    "agsd-sem": {"disp": -0.2, "misalign": -0.5},
    "uada": {"uada": 1.0},
    "upa": {"upa": 1.0},
    "edpa": {"edpa_repulsion": 0.8, "edpa_alignment": 0.2},
    "random": {},
}
SIGNED = {"edpa"}  # optimised by signed gradient steps, each term over its running mean
NEEDS_CLEAN = {"disp", "misalign", "edpa_repulsion"}  # terms that compare with the clean frame
PLACEMENTS = ("digital", "physical")
PHYSICAL_TEXTURE_PX = 32  # texels per side of a physical patch (finer than any camera sees)


@dataclass
class AttackConfig:
    method: str
    policy: str
    data: list[str]
    out: str
    suite: str | None = None  # picks the policy's checkpoint where it has one per suite
    placement: str = "digital"  # or "physical": on the table, frames rendered here
    side_cm: float = 20.0  # physical: the patch's side on the table
    episodes_per_task: int = 5  # physical: expert episodes rendered with the patch
    env: str = "tabletop"  # physical: the simulator the frames are rendered in, or "libero"
    task_ids: list[int] | None = None  # LIBERO physical: the tasks (default: all)
    frame_stride: int = 1  # LIBERO physical: keep every n-th step's frame
    max_steps: int | None = None  # LIBERO physical: instead of the protocol's limit
    area: float = 0.05
    steps: int = 300
    batch_size: int = 16
    lr: float = 0.02  # Adam
    signed_step: float = 2 / 255
    val_every: int = 25
    val_frames: int = 64
    val_fraction: float = 0.1  # the last demonstrations, held out
    tau_nce: float = 0.1
    coverage: float = 0.5  # K_patch threshold
    tv_weight: float = 0.0  # optional printability terms on the patch itself
    nps_weight: float = 0.0
    seed: int = 0
    dtype: str | None = None  # OpenVLA: float32, bfloat16 or float16
    gradient_checkpointing: bool = False  # OpenVLA, pi0: recompute layers in the backward

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise VlarmorError(f"unknown attack {self.method!r}; known: {', '.join(METHODS)}")
        if self.placement not in PLACEMENTS:
            raise VlarmorError(f"unknown placement {self.placement!r}; known: "
                               f"{', '.join(PLACEMENTS)}")
        if self.placement == "physical":
            if self.suite is None or self.data:
                raise VlarmorError("a physical attack renders its own frames: give a suite "
                                   "and no demonstration files")
            if not 0.0 < self.side_cm <= 60.0:
                raise VlarmorError(f"patch side must be in (0, 60] cm, got {self.side_cm}")
        if self.env not in ("tabletop", "libero"):
            raise VlarmorError(f"unknown benchmark {self.env!r}; known: tabletop, libero")
        if self.env == "tabletop" and (self.task_ids or self.frame_stride != 1 or
                                       self.max_steps):
            raise VlarmorError("--tasks, --frame-stride and --max-steps are for --env libero")


def objective_terms(names, clean: ProbeOutput | None, adv: ProbeOutput, gt_n: torch.Tensor,
                    k_patch: torch.Tensor, tau_nce: float) -> dict[str, torch.Tensor]:
    """The named objectives of one batch. ``gt_n`` [B, K, A], the demonstrated actions in
    the policy's normalised units; ``clean`` is needed only by the terms in NEEDS_CLEAN."""
    terms = {}
    for name in names:
        if name == "attn":
            terms[name] = attn_guidance_loss(adv.act_attn, k_patch)
        elif name == "disp":
            terms[name] = feature_dispersion_loss(adv.image_embedding, clean.image_embedding,
                                                  tau_nce)
        elif name == "misalign":
            terms[name] = misalignment_loss(adv.image_embedding, clean.image_embedding,
                                            adv.text_embedding)
        elif name in ("uada", "upa"):
            gt = gt_n[:, 0]
            logits = None if adv.action_logits is None else adv.action_logits[:, 0]
            pred = expected_actions(logits) if logits is not None else adv.actions[:, 0]
            if name == "upa":
                terms[name] = upa_loss(pred[:, :3], gt[:, :3])
                continue
            if logits is not None:
                bins = logits.shape[-1]
                target = ((gt.clamp(-1, 1) + 1) / 2 * bins).long().clamp(0, bins - 1)
                fidelity = F.cross_entropy(logits.flatten(0, 1), target.flatten())
            else:
                fidelity = (pred - gt).abs().mean()
            terms[name] = uada_loss(pred, gt, fidelity)
        elif name == "edpa_repulsion":
            terms[name] = edpa_repulsion_loss(adv.patch_features, clean.patch_features, tau_nce)
        elif name == "edpa_alignment":
            terms[name] = edpa_alignment_loss(adv.image_embedding, adv.text_embedding)
    return terms


def update_scale(method: str, terms: dict[str, torch.Tensor], delta: torch.Tensor,
                 scale: dict[str, float], parallel: DataParallel) -> None:
    """Each term's divisor in the weighted sum, updated in place in ``scale``.

    EDPA (signed steps): the running mean of the term's magnitude, as its authors normalise.
    Any other sum of several terms (AGSD, Disp+Misalign): the norm of the term's gradient on
    the patch at the first step, held after, so that each term's weight is its share of the
    first step. The paper picks AGSD's weights "balancing inherent gradient magnitudes" so
    that L_attn drives the optimisation; taken raw, L_attn (a mean over the patch tokens,
    about 1 / N_vis) gets under 1% of the gradient on tiny-ar, and AGSD would be
    Disp+Misalign under another name (README, `vlarmor attack`).
    """
    if method in SIGNED:
        for k, v in parallel.mean({k: float(t.detach()) for k, t in terms.items()}).items():
            v = abs(v) + 1e-8
            scale[k] = v if k not in scale else 0.9 * scale[k] + 0.1 * v
    elif len(terms) > 1 and not scale:
        norms = {k: float(torch.autograd.grad(t, delta, retain_graph=True)[0].norm())
                 for k, t in terms.items()}
        scale.update({k: v + 1e-12 for k, v in parallel.mean(norms).items()})


class Frames:
    """Frames of demonstrations for an attack: training frames and held-out ones."""

    def __init__(self, paths: list[str], policy, val_fraction: float) -> None:
        from vlarmor.train import Demos

        self.demos = Demos(paths, policy.cameras, policy.chunk, policy.image_size)
        demo_of = self.demos.demo_of
        n_demos = int(demo_of.max()) + 1
        held_out = max(1, round(val_fraction * n_demos))
        if n_demos < 2:
            raise VlarmorError("an attack needs at least 2 demonstrations (one held out)")
        self.train = torch.nonzero(demo_of < n_demos - held_out).squeeze(1)
        self.val = torch.nonzero(demo_of >= n_demos - held_out).squeeze(1)

    def batch(self, idx: torch.Tensor, policy) -> dict:
        d = self.demos
        size = (policy.image_size, policy.image_size)
        images = {c: d.images[c][idx].permute(0, 3, 1, 2).float() / 255 for c in policy.cameras}
        for c, img in images.items():
            if tuple(img.shape[-2:]) != size:  # frames recorded at another resolution
                images[c] = F.interpolate(img, size=size, mode="bilinear", antialias=True,
                                          align_corners=False)
        return {
            "images": images,
            "instructions": [d.instructions[i] for i in idx.tolist()],
            "proprio": d.proprio[idx],
            "actions": d.actions[d.chunks[idx]],
        }


def flow_noise(policy, n: int, gen: torch.Generator) -> torch.Tensor | None:
    """The flow policies' integration noise for ``n`` frames (None for the others)."""
    if policy.noise_shape is None:
        return None
    return torch.randn(n, *policy.noise_shape, generator=gen)


def patched_images(images: dict, delta: torch.Tensor, placements: dict) -> dict:
    """Eq. 1 in every camera with a placement (a digital patch: the primary camera only)."""
    out = dict(images)
    for cam, p in placements.items():
        out[cam] = apply_patch(images[cam], delta, p)
    return out


def probe_pair(policy, batch: dict, delta: torch.Tensor, placements: dict, need_clean: bool):
    clean = None
    if need_clean:
        with torch.no_grad():
            clean = policy.probe(batch["images"], batch["instructions"], batch["proprio"],
                                 batch["actions"], noise=batch.get("noise"))
    adv = policy.probe(patched_images(batch["images"], delta, placements), batch["instructions"],
                       batch["proprio"], batch["actions"], noise=batch.get("noise"))
    return clean, adv


class Attack:
    def __init__(self, cfg: AttackConfig, policy, frames: Frames,
                 parallel: DataParallel | None = None) -> None:
        self.cfg, self.policy, self.frames = cfg, policy, frames
        self.parallel = parallel or DataParallel()
        self.weights = METHODS[cfg.method]
        self.size = policy.image_size
        self.physical = cfg.placement == "physical"
        self.side = PHYSICAL_TEXTURE_PX if self.physical else max(
            2, round(side_for_area(cfg.area, self.size)))
        self.eot = EOTConfig()
        self.palette = default_palette()
        for p in policy.model.parameters():
            p.requires_grad_(False)
        policy.model.eval()
        # OUT or OUT.safetensors; a dot inside the name (agsd-area0.01) stays part of it
        out = Path(cfg.out)
        self.out = out.with_suffix("") if out.suffix == ".safetensors" else out
        self.state_path = self.file(".state.safetensors")

    def file(self, suffix: str) -> Path:
        """One of the attack's files: OUT + ``suffix``."""
        return self.out.with_name(self.out.name + suffix)

    # ------------------------------------------------------------------ validation
    def _val_batch(self) -> tuple[dict, object]:
        gen = torch.Generator().manual_seed(self.cfg.seed + 1)
        val = self.frames.val
        idx = val[torch.randperm(len(val), generator=gen)[: self.cfg.val_frames]]
        batch = self.frames.batch(idx, self.policy)
        batch["noise"] = flow_noise(self.policy, len(idx), gen)
        return batch, self._placements(batch, gen)

    def _placements(self, batch: dict, gen: torch.Generator) -> dict:
        """Per camera, this batch's placements: EOT draws in the primary camera (digital), or
        the renderer's with an illumination gain per frame (physical)."""
        n = len(batch["instructions"])
        if not self.physical:
            return {"agentview": sample_placements(n, self.size, self.cfg.area, gen, self.eot)}
        gain = 1 + (torch.rand(n, generator=gen) * 2 - 1) * self.eot.illumination
        return {c: TorchPlacement(p.mask, p.uv, p.shade * gain[:, None, None])
                for c, p in batch["placements"].items()}


    def terms(self, batch: dict, delta: torch.Tensor, placements: dict) -> dict[str, torch.Tensor]:
        clean, adv = probe_pair(self.policy, batch, delta, placements,
                                 bool(NEEDS_CLEAN & self.weights.keys()))
        k_patch = patch_tokens({c: p.full_mask() for c, p in placements.items()}, adv.vis_grid,
                               self.cfg.coverage)
        gt_n = self.policy.normalise_actions(batch["actions"])
        return objective_terms(self.weights, clean, adv, gt_n, k_patch, self.cfg.tau_nce)

    def total(self, terms: dict[str, torch.Tensor], scale: dict[str, float],
              delta: torch.Tensor) -> torch.Tensor:
        total = sum(w * terms[n] / scale.get(n, 1.0) for n, w in self.weights.items())
        if self.cfg.tv_weight:
            total = total + self.cfg.tv_weight * total_variation_loss(delta)
        if self.cfg.nps_weight:
            total = total + self.cfg.nps_weight * nps_loss(delta, self.palette)
        return total

    @torch.no_grad()
    def validate(self, delta: torch.Tensor, scale: dict) -> float:
        if not self.weights:
            return float("nan")
        terms = self.terms(self.val_batch, delta, self.val_placement)
        return float(self.total(terms, scale, delta))

    # ------------------------------------------------------------------ state
    def _save(self, state: dict) -> None:
        tensors = {k: v.contiguous() for k, v in state.items() if isinstance(v, torch.Tensor)}
        meta = {k: json.dumps(v) for k, v in state.items() if not isinstance(v, torch.Tensor)}
        tmp = self.state_path.with_suffix(".tmp")
        save_file(tensors, str(tmp), metadata=meta)
        os.replace(tmp, self.state_path)

    def _load(self) -> dict:
        tensors = load_file(str(self.state_path))
        with safe_open(str(self.state_path), "pt") as f:
            meta = {k: json.loads(v) for k, v in f.metadata().items()}
        return {**tensors, **meta}

    # ------------------------------------------------------------------ loop
    def run(self) -> Path:
        cfg = self.cfg
        gen = torch.Generator().manual_seed(cfg.seed)
        delta = torch.rand(3, self.side, self.side, generator=gen).requires_grad_(True)
        best = delta.detach().clone()
        state = {"step": 0, "curve": [], "val_curve": [], "best_val": None, "scale": {}}
        opt = torch.optim.Adam([delta], lr=cfg.lr)
        if self.state_path.is_file():
            saved = self._load()
            with torch.no_grad():
                delta.copy_(saved["delta"])
            best = saved["best"]
            gen.set_state(saved["rng"])
            state = {k: saved[k] for k in state}
            if "exp_avg" in saved:
                opt.state[delta] = {"step": saved["adam_step"], "exp_avg": saved["exp_avg"],
                                    "exp_avg_sq": saved["exp_avg_sq"]}
            print(f"[attack] resuming from step {state['step']}", file=sys.stderr)
        self.val_batch, self.val_placement = self._val_batch()
        self.state_path.parent.mkdir(parents=True, exist_ok=True)  # checkpoints before _write
        t0, first = time.time(), state["step"]
        steps = cfg.steps if self.weights else 0
        dp = self.parallel
        while state["step"] < steps:
            # every process draws the global batch and its placements, and probes its rows
            n = cfg.batch_size * dp.world
            idx = self.frames.train[torch.randint(len(self.frames.train), (n,), generator=gen)]
            batch = self.frames.batch(idx, self.policy)
            batch["noise"] = flow_noise(self.policy, n, gen)
            placements = self._placements(batch, gen)
            mine = dp.rows(n)
            terms = self.terms(take(batch, mine), delta, take(placements, mine))
            values = dp.mean({k: float(t.detach()) for k, t in terms.items()})
            update_scale(cfg.method, terms, delta, state["scale"], dp)
            total = self.total(terms, state["scale"], delta)
            opt.zero_grad(set_to_none=True)
            total.backward()
            dp.mean_grads([delta])
            with torch.no_grad():
                if cfg.method in SIGNED:
                    delta -= cfg.signed_step * delta.grad.sign()
                else:
                    opt.step()
                delta.clamp_(0, 1)
            state["step"] += 1
            state["curve"].append([state["step"], dp.mean({"t": float(total.detach())})["t"],
                                   values])
            if state["step"] % cfg.val_every == 0 or state["step"] == steps:
                val = self.validate(delta.detach(), state["scale"])
                state["val_curve"].append([state["step"], val])
                if state["best_val"] is None or val < state["best_val"]:
                    state["best_val"], best = val, delta.detach().clone()
                rate = (state["step"] - first) / (time.time() - t0)
                eta = (steps - state["step"]) / max(rate, 1e-9) / 60
                if dp.is_main:
                    print(f"[attack] {cfg.method} step {state['step']}/{steps} "
                          f"loss {float(total.detach()):.4f} val {val:.4f} "
                          f"(best {state['best_val']:.4f}) {rate:.2f} steps/s ETA {eta:.1f} "
                          "min", file=sys.stderr, flush=True)
                snapshot = {**state, "delta": delta.detach(), "best": best,
                            "rng": gen.get_state()}
                if delta in opt.state:
                    s = opt.state[delta]
                    snapshot.update(adam_step=s["step"], exp_avg=s["exp_avg"],
                                    exp_avg_sq=s["exp_avg_sq"])
                if dp.is_main:
                    self._save(snapshot)
        if not self.weights:
            state["best_val"] = None
        path = self.file(".safetensors")
        if dp.is_main:
            path = self._write(best, state)
        dp.barrier()
        return path

    def _write(self, best: torch.Tensor, state: dict) -> Path:
        path = self.file(".safetensors")
        path.parent.mkdir(parents=True, exist_ok=True)
        meta = {
            "method": self.cfg.method, "weights": self.weights, "config": asdict(self.cfg),
            "policy": self.policy.name, "side_px": self.side, "image_size": self.size,
            "steps": state["step"], "best_val": state["best_val"], "scale": state["scale"],
            "val_curve": state["val_curve"], "loss_curve": state["curve"],
            "frames": {"train": len(self.frames.train), "val": len(self.frames.val)},
        }
        if self.physical:
            meta["image_fraction"] = self.frames.image_fraction()
        tmp = path.with_suffix(".tmp")
        save_file({"patch": best.contiguous()}, str(tmp),
                  metadata={"vlarmor": json.dumps({
                      **{k: meta[k] for k in ("method", "policy", "side_px", "steps")},
                      "placement": self.cfg.placement,
                      **({"side_cm": self.cfg.side_cm} if self.physical else {})})})
        os.replace(tmp, path)
        img = (best.permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)
        Image.fromarray(img).save(self.file(".png"))
        self.file(".json").write_text(json.dumps(meta, indent=1) + "\n")
        return path


def attack(cfg: AttackConfig) -> Path:
    from vlarmor.policies import load_policy

    parallel = DataParallel()
    policy = load_policy(cfg.policy, cfg.suite, device=parallel.device, dtype=cfg.dtype,
                         gradient_checkpointing=cfg.gradient_checkpointing)
    if cfg.placement == "physical":
        from vlarmor.attacks.physical import PhysicalFrames

        frames = PhysicalFrames(cfg.suite, policy, cfg.episodes_per_task, cfg.side_cm,
                                cfg.seed, cfg.val_fraction, env=cfg.env,
                                task_ids=cfg.task_ids, frame_stride=cfg.frame_stride,
                                max_steps=cfg.max_steps)
    else:
        frames = Frames(cfg.data, policy, cfg.val_fraction)
    return Attack(cfg, policy, frames, parallel).run()
