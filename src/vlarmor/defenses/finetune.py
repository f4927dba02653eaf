"""The one teacher-student loop both defenses run, over frames from demonstrations.

The teacher is the frozen clean policy on the clean frame; the student is the same policy, of
which only the visual encoder trains, on the patched frame. The two share every module but the
encoder (the teacher holds a frozen copy of the clean one): a 7B backbone is held once. Every
step alternates the two sides of the game: first each adversarial patch of a small pool in turn
takes one step of its attack against the current student (by default the method's own, SARF:
AGSD with Adam; AF: EDPA's signed steps, as EDPA's adversarial fine-tuning does; ``attacks``
gives the pool's patches several, in turn), then the encoder takes one step
on a batch whose first half carries that adversarial patch and whose second half a fresh
uniform-noise patch, each under its own EOT draw. SARF and AF with the same seed see the same
frames in the same order and the same number of them.

``<out>/defend_state.safetensors`` holds the encoder, both optimisers, the patch pool, the
step and the random state: the same command after a kill continues where it stopped. The
defended policy is written as a checkpoint that loads like any other (``tiny-ar:<out>``,
``openvla:<out>``).
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import torch

from vlarmor.attacks.optimise import (
    METHODS,
    NEEDS_CLEAN,
    SIGNED,
    Frames,
    flow_noise,
    objective_terms,
    patched_images,
    probe_pair,
    update_scale,
)
from vlarmor.defenses.objectives import (
    SARF_WEIGHTS,
    af_loss,
    feature_anchor_loss,
    geometric_loss,
    language_mask,
    pcad_loss,
)
from vlarmor.errors import VlarmorError
from vlarmor.parallel import DataParallel, take
from vlarmor.patch import EOTConfig, sample_placements, side_for_area
from vlarmor.probe import patch_tokens
from vlarmor.runinfo import run_record
from vlarmor.runstate import load_state, save_state

DEFENSES = {"sarf": "agsd", "af": "edpa"}  # each defense and the attack it trains against
POOL_ATTACKS = ("agsd", "uada", "upa", "edpa")  # what --attacks may name


@dataclass
class DefenseConfig:
    method: str
    policy: str
    data: list[str]
    out: str
    suite: str | None = None
    only: str | None = None  # SARF ablation: this term alone (pcad or geo)
    without: str | None = None  # SARF ablation: every term but this one (feat, pcad or geo)
    attacks: str | None = None  # comma-separated: the pool's patches take these in turn
    steps: int = 400
    batch_size: int = 16  # half with an adversarial patch, half with a random one
    lr: float = 1e-4
    area: float = 0.05
    pool: int = 4  # adversarial patches, each re-optimised against the student in turn
    attack_lr: float = 0.02  # Adam, for AGSD; EDPA takes signed steps of 2/255
    signed_step: float = 2 / 255
    tau_attn: float = 1.0
    tau_nce: float = 0.1
    coverage: float = 0.5
    checkpoint_every: int = 50
    val_fraction: float = 0.1
    seed: int = 0
    dtype: str | None = None  # OpenVLA: float32, bfloat16 or float16
    gradient_checkpointing: bool = False  # OpenVLA, pi0: recompute layers in the backward

    def __post_init__(self) -> None:
        if self.method not in DEFENSES:
            raise VlarmorError(f"unknown defense {self.method!r}; known: {', '.join(DEFENSES)}")
        if self.only and self.without:
            raise VlarmorError("give --only or --without, not both")
        if self.method == "af" and (self.only or self.without):
            raise VlarmorError("--only and --without are SARF ablations")
        if self.only not in (None, "pcad", "geo"):
            raise VlarmorError(f"--only takes pcad or geo, got {self.only!r}")
        if self.without not in (None, *SARF_WEIGHTS):
            raise VlarmorError(f"--without takes feat, pcad or geo, got {self.without!r}")
        if self.batch_size < 2 or self.steps < 1 or self.pool < 1:
            raise VlarmorError("a defense needs batch size >= 2, steps >= 1 and a pool >= 1")
        unknown = [a for a in self.pool_attacks if a not in POOL_ATTACKS]
        if unknown or not self.pool_attacks:
            raise VlarmorError(f"--attacks takes some of {', '.join(POOL_ATTACKS)}, "
                               f"got {self.attacks!r}")
        if len(self.pool_attacks) > self.pool:
            raise VlarmorError(f"{len(self.pool_attacks)} attacks need a pool of as many "
                               f"patches, got {self.pool}")

    @property
    def pool_attacks(self) -> tuple[str, ...]:
        """The attack of each pool patch, in turn."""
        if self.attacks is None:
            return (DEFENSES[self.method],)
        return tuple(a.strip() for a in self.attacks.split(",") if a.strip())

    @property
    def weights(self) -> dict[str, float]:
        if self.method == "af":
            return {"af": 1.0}
        if self.only:
            return {self.only: SARF_WEIGHTS[self.only]}
        return {k: w for k, w in SARF_WEIGHTS.items() if k != self.without}


def defense_terms(names, teacher, student_adv, student_clean=None, tau_attn: float = 1.0
                  ) -> dict[str, torch.Tensor]:
    """The named defense objectives of one batch: ``teacher`` on the clean frames,
    ``student_adv`` on the patched ones, ``student_clean`` (AF only) on the clean ones."""
    terms = {}
    for name in names:
        if name == "feat":
            terms[name] = feature_anchor_loss(student_adv.patch_features,
                                              teacher.patch_features)
        elif name == "pcad":
            terms[name] = pcad_loss(teacher.act_attn_logits, student_adv.act_attn_logits,
                                    tau_attn)
        elif name == "geo":
            m = language_mask(teacher.txt_attn, teacher.txt_mask)
            terms[name] = geometric_loss(student_adv.patch_features, teacher.patch_features, m)
        elif name == "af":
            terms[name] = af_loss(student_clean.patch_features, student_adv.patch_features,
                                  teacher.patch_features)
    return terms


class Defense:
    def __init__(self, cfg: DefenseConfig, teacher, student, frames: Frames,
                 parallel: DataParallel | None = None) -> None:
        self.cfg, self.teacher, self.student, self.frames = cfg, teacher, student, frames
        self.parallel = parallel or DataParallel()
        self.attacks = cfg.pool_attacks
        self.size = student.image_size
        self.side = max(2, round(side_for_area(cfg.area, self.size)))
        self.eot = EOTConfig()
        self.out = Path(cfg.out)
        self.state_path = self.out / "defend_state.safetensors"
        for p in teacher.model.parameters():
            p.requires_grad_(False)
        for p in student.model.parameters():
            p.requires_grad_(False)
        self.encoder = student.visual_encoder
        for p in self.encoder.parameters():
            p.requires_grad_(True)
        teacher.model.eval()
        student.model.eval()  # no dropout or batch statistics in the encoder to switch
        encoder_ids = {id(p) for p in self.encoder.parameters()}
        self.frozen = [p for p in student.model.parameters() if id(p) not in encoder_ids]
        # the game's state: what a checkpoint holds and a resumed run loads back
        self.gen = torch.Generator().manual_seed(cfg.seed)
        self.pool = [torch.rand(3, self.side, self.side, generator=self.gen).requires_grad_(True)
                     for _ in range(cfg.pool)]
        self.patch_opt = torch.optim.Adam(self.pool, lr=cfg.attack_lr)
        self.opt = torch.optim.AdamW(self.encoder.parameters(), lr=cfg.lr, weight_decay=0.0)
        self.state: dict = {"step": 0, "curve": [], "scale": {}}

    # ------------------------------------------------------------------ the two steps
    def attack_step(self, attack: str, delta: torch.Tensor, batch: dict, gen: torch.Generator,
                    patch_opt: torch.optim.Optimizer, scale: dict[str, float]) -> float:
        """One step of ``attack`` on ``delta`` against the current student, over this
        process's rows of the global ``batch``."""
        dp = self.parallel
        weights = METHODS[attack]
        n = len(batch["instructions"])
        placements = {"agentview": sample_placements(n, self.size, self.cfg.area, gen,
                                                     self.eot)}
        mine = dp.rows(n)
        batch, placements = take(batch, mine), take(placements, mine)
        clean, adv = probe_pair(self.student, batch, delta, placements,
                                 bool(NEEDS_CLEAN & weights.keys()))
        k_patch = patch_tokens({c: p.full_mask() for c, p in placements.items()},
                               adv.vis_grid, self.cfg.coverage)
        gt_n = self.student.normalise_actions(batch["actions"])
        terms = objective_terms(weights, clean, adv, gt_n, k_patch, self.cfg.tau_nce)
        update_scale(attack, terms, delta, scale, dp)
        total = sum(w * terms[k] / scale.get(k, 1.0) for k, w in weights.items())
        # the gradient of the patch alone: the encoder's gradients belong to the defense step
        (grad,) = torch.autograd.grad(total, delta)
        delta.grad = grad
        dp.mean_grads([delta])
        with torch.no_grad():
            if attack in SIGNED:
                delta -= self.cfg.signed_step * delta.grad.sign()
            else:
                patch_opt.step()
            delta.grad = None
            delta.clamp_(0, 1)
        return dp.mean({"t": float(total.detach())})["t"]

    def defense_step(self, delta: torch.Tensor, batch: dict, gen: torch.Generator
                     ) -> dict[str, torch.Tensor]:
        """The defense's objectives over this process's rows of the global ``batch``: its first
        half carries ``delta``, the second half a fresh random patch."""
        n = len(batch["instructions"])
        half = n // 2
        random_patch = torch.rand(3, self.side, self.side, generator=gen)
        placements = sample_placements(n, self.size, self.cfg.area, gen, self.eot)
        images = dict(batch["images"])
        cam = "agentview"
        adv_part = patched_images({cam: images[cam][:half]}, delta.detach(),
                            {cam: placements.rows(0, half)})[cam]
        rnd_part = patched_images({cam: images[cam][half:]}, random_patch,
                            {cam: placements.rows(half, n)})[cam]
        mine = self.parallel.rows(n)
        batch = take(batch, mine)
        images = take(images, mine)
        patched = {**images, cam: torch.cat([adv_part, rnd_part])[mine]}
        args = (batch["instructions"], batch["proprio"], batch["actions"])
        noise = batch.get("noise")
        with torch.no_grad():
            teacher = self.teacher.probe(images, *args, noise=noise)
        student_adv = self.student.probe(patched, *args, noise=noise)
        student_clean = (self.student.probe(images, *args, noise=noise)
                         if self.cfg.method == "af" else None)
        return defense_terms(self.cfg.weights, teacher, student_adv, student_clean,
                             self.cfg.tau_attn)

    # ------------------------------------------------------------------ loop
    def train_step(self) -> tuple[str, float, float, dict[str, float]]:
        """One round of the game on a fresh batch: the pool's next patch takes its attack's
        step, then the encoder its defense step. Returns the attack, its loss, the defense's
        loss and its terms (each the mean over processes)."""
        cfg, dp, gen, state = self.cfg, self.parallel, self.gen, self.state
        n = cfg.batch_size * dp.world  # the global batch; each process probes its rows
        idx = self.frames.train[torch.randint(len(self.frames.train), (n,), generator=gen)]
        batch = self.frames.batch(idx, self.student)
        batch["noise"] = flow_noise(self.student, n, gen)
        i = state["step"] % cfg.pool
        attack = self.attacks[i % len(self.attacks)]
        # each attack's divisors of its own terms (update_scale)
        scale = state["scale"].setdefault(attack, {})
        attack_loss = self.attack_step(attack, self.pool[i], batch, gen, self.patch_opt, scale)
        terms = self.defense_step(self.pool[i], batch, gen)
        total = sum(w * terms[k] for k, w in cfg.weights.items())
        self.opt.zero_grad(set_to_none=True)
        total.backward()
        if any(p.grad is not None for p in self.frozen):
            raise RuntimeError("a parameter outside the visual encoder received a gradient")
        dp.mean_grads(self.encoder.parameters())
        self.opt.step()
        state["step"] += 1
        values = dp.mean({k: float(v.detach()) for k, v in terms.items()})
        loss = dp.mean({"t": float(total.detach())})["t"]
        state["curve"].append([state["step"], loss, attack_loss, values])
        return attack, attack_loss, loss, values

    def run(self) -> Path:
        cfg, dp = self.cfg, self.parallel
        optimisers = {"encoder": self.opt, "patches": self.patch_opt}
        self.out.mkdir(parents=True, exist_ok=True)
        if self.state_path.is_file():
            tensors, self.state = load_state(self.state_path, optimisers, self.gen)
            self.encoder.load_state_dict({k[8:]: v for k, v in tensors.items()
                                          if k.startswith("encoder.")})
            with torch.no_grad():
                for i, d in enumerate(self.pool):
                    d.copy_(tensors[f"pool.{i}"])
            print(f"[defend] resuming from step {self.state['step']}", file=sys.stderr)
        state = self.state
        record = {"defense_config": asdict(cfg), "weights": cfg.weights,
                  "attacks": list(self.attacks),
                  "frames": {"train": len(self.frames.train), "val": len(self.frames.val)},
                  "run": run_record()}
        if dp.is_main:
            (self.out / "defend_config.json").write_text(json.dumps(record, indent=2) + "\n")
        t0, first = time.time(), state["step"]
        while state["step"] < cfg.steps:
            attack, attack_loss, loss, values = self.train_step()
            if dp.is_main and (state["step"] % cfg.checkpoint_every == 0
                               or state["step"] == cfg.steps):
                tensors = {f"encoder.{k}": v for k, v in self.encoder.state_dict().items()}
                tensors.update({f"pool.{i}": d for i, d in enumerate(self.pool)})
                save_state(self.state_path, tensors, optimisers, self.gen, state)
            if dp.is_main and (state["step"] % 10 == 0 or state["step"] == cfg.steps):
                rate = (state["step"] - first) / (time.time() - t0)
                eta = (cfg.steps - state["step"]) / max(rate, 1e-9) / 60
                parts = ", ".join(f"{k} {v:.4f}" for k, v in values.items())
                print(f"[defend] {cfg.method} step {state['step']}/{cfg.steps} loss "
                      f"{loss:.4f} ({parts}; {attack} {attack_loss:.4f}) "
                      f"{rate:.2f} steps/s ETA {eta:.1f} min", file=sys.stderr, flush=True)
        if dp.is_main:
            self._write(state, record, (time.time() - t0) / 60, state["step"] - first)
        dp.barrier()
        return self.out

    def _write(self, state: dict, record: dict, minutes: float, steps_this_run: int) -> Path:
        # a resumed run's minutes cover only the steps it took itself
        self.student.save(self.out, {"defense": {
            **record, "steps": state["step"], "minutes_this_run": round(minutes, 2),
            "steps_this_run": steps_this_run, "loss_curve": state["curve"]}})
        return self.out


def defend(cfg: DefenseConfig) -> Path:
    from vlarmor.policies import load_policy

    parallel = DataParallel()
    student = load_policy(cfg.policy, cfg.suite, device=parallel.device, dtype=cfg.dtype,
                         gradient_checkpointing=cfg.gradient_checkpointing)
    teacher = student.frozen_twin()  # before any resumed state reaches the student
    return Defense(cfg, teacher, student, Frames(cfg.data, student, cfg.val_fraction),
                   parallel).run()
