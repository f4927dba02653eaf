"""Behaviour cloning of a tiny VLA from robomimic/LIBERO HDF5 demonstrations, on the CPU.

Checkpoints are safetensors written atomically; ``train_state.safetensors`` in the output
directory holds the model, the optimiser, the step and the sampler's random state, so a run
started again with the same command continues where it stopped.
"""

from __future__ import annotations

import hashlib
import json
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np
import torch
import torch.nn.functional as F

from vlarmor.errors import VlarmorError
from vlarmor.policies.tiny import (
    TinyConfig,
    TinyPolicy,
    TinyVLA,
    load_checkpoint,
    save_checkpoint,
)
from vlarmor.policies.tiny.tokenizer import build_vocab
from vlarmor.runinfo import run_record, sgemm_gflops
from vlarmor.runstate import load_state, save_state, state_meta

OBS_KEY = {"agentview": "agentview_rgb", "wrist": "eye_in_hand_rgb"}


@dataclass
class TrainConfig:
    policy: str
    data: list[str]
    out: str
    steps: int = 6000
    batch_size: int = 64
    lr: float = 3e-4
    weight_decay: float = 0.01
    warmup: int = 200
    contrastive_weight: float = 0.1
    bin_sigma: float = 2.0  # tiny-ar: width (in bins) of the Gaussian-smoothed bin targets
    shift: int = 4
    checkpoint_every: int = 250
    seed: int = 0
    # a checkpoint to start from: fine-tuning (e.g. on DAgger data), or, of another tiny kind,
    # the shared parts only, as OpenVLA-OFT starts from OpenVLA (``rebuilt``)
    init: str | None = None
    # actions per prediction, executed open-loop: by default the start's, or for a new model
    # (or another kind) the kind's (ar 1, as OpenVLA; oft and flow 4)
    chunk: int | None = None
    # a share of every batch drawn from the first ``early_frames`` frames of each demonstration:
    # there the scene alone does not tell which object to go for, the instruction does
    early_frames: int = 5
    early_share: float = 0.0


def is_libero(obs: h5py.Group) -> bool:
    """LIBERO's layout (its datasets, ``vlarmor data --env libero``) keeps the end-effector
    state; the tabletop's keeps its own ``joint_states``."""
    return "ee_states" in obs


def frames_of(obs: h5py.Group, key: str, image_size: int) -> np.ndarray:
    """A demo's frames: LIBERO's as the evaluation gives them to the policy (as rendered,
    through OpenVLA's pre-processing to ``image_size``); the tabletop's as stored."""
    frames = obs[key][:]
    if is_libero(obs):
        from vlarmor.envs.libero import process_frame

        return np.stack([process_frame(f, image_size) for f in frames])
    return frames


def proprio_of(obs: h5py.Group) -> np.ndarray:
    """The proprio state the evaluation gives the policy as ``joint_states``: in LIBERO, OFT's
    8-dim end-effector state (LIBERO's own ``joint_states`` are the arm's joint angles)."""
    if is_libero(obs):
        return np.concatenate([obs["ee_states"][:], obs["gripper_states"][:]], 1).astype(
            np.float32)
    return obs["joint_states"][:].astype(np.float32)


class Demos:
    """Every frame of every demo in memory, with the instruction and action chunk per frame."""

    def __init__(self, paths: list[str], cameras: tuple[str, ...], chunk: int,
                 image_size: int) -> None:
        images: dict[str, list[np.ndarray]] = {c: [] for c in cameras}
        actions, proprio, instructions, chunk_idx, demo_of, frame = [], [], [], [], [], []
        start = 0
        for path in paths:
            if not Path(path).is_file():
                raise VlarmorError(f"demonstration file not found: {path}")
            try:
                f = h5py.File(path, "r")
            except OSError as exc:
                raise VlarmorError(f"cannot read demonstrations {path}: {exc}") from None
            with f:
                if "data" not in f or not len(f["data"]):
                    raise VlarmorError(f"{path} holds no demonstrations (no data/demo_*)")
                info = json.loads(f["data"].attrs.get("problem_info", "{}"))
                for name in sorted(f["data"], key=lambda k: int(k.split("_")[-1])):
                    g = f["data"][name]
                    text = g.attrs.get("language_instruction") or info.get("language_instruction")
                    if not text:
                        raise VlarmorError(f"{path}:{name} has no language instruction")
                    n = g["actions"].shape[0]
                    label = "expert_actions" if "expert_actions" in g else "actions"
                    for cam in cameras:
                        images[cam].append(frames_of(g["obs"], OBS_KEY[cam], image_size))
                    actions.append(g[label][:].astype(np.float32))
                    proprio.append(proprio_of(g["obs"]))
                    instructions += [str(text)] * n
                    demo_of.append(np.full(n, len(demo_of)))
                    t = np.arange(n)
                    frame.append(t)
                    chunk_idx.append(start + np.minimum(t[:, None] + np.arange(chunk), n - 1))
                    start += n
        self.images = {c: torch.from_numpy(np.concatenate(v)) for c, v in images.items()}
        self.actions = torch.from_numpy(np.concatenate(actions))
        self.proprio = torch.from_numpy(np.concatenate(proprio))
        self.chunks = torch.from_numpy(np.concatenate(chunk_idx))
        self.demo_of = torch.from_numpy(np.concatenate(demo_of))  # which demonstration
        self.frame_in_demo = torch.from_numpy(np.concatenate(frame))
        self.instructions = instructions
        unique = sorted(set(instructions))
        self.task_of = torch.tensor([unique.index(t) for t in instructions])
        self.unique_instructions = unique

    def __len__(self) -> int:
        return len(self.instructions)


def augment(images: torch.Tensor, shift: int, gen: torch.Generator) -> torch.Tensor:
    """Random shifts (pad and crop) and brightness/contrast jitter, [B, 3, H, W] in [0, 1]."""
    b, _, h, w = images.shape
    if shift:
        padded = F.pad(images, (shift,) * 4, mode="replicate")
        dx = torch.randint(0, 2 * shift + 1, (b,), generator=gen)
        dy = torch.randint(0, 2 * shift + 1, (b,), generator=gen)
        rows = (dy[:, None] + torch.arange(h)[None])[:, None, :, None]
        images = padded.gather(2, rows.expand(b, 3, h, w + 2 * shift))
        cols = (dx[:, None] + torch.arange(w)[None])[:, None, None, :].expand(b, 3, h, w)
        images = images.gather(3, cols)
    gain = 1 + 0.2 * (torch.rand(b, 1, 1, 1, generator=gen) - 0.5)
    bias = 0.1 * (torch.rand(b, 1, 1, 1, generator=gen) - 0.5)
    mean = images.mean(dim=(1, 2, 3), keepdim=True)
    return ((images - mean) * gain + mean + bias).clamp(0, 1)


def flow_times(n: int, gen: torch.Generator) -> torch.Tensor:
    """pi0's flow-matching times: Beta(1.5, 1) on (0.001, 1], skewed towards the noise end
    (t = 1), where the prediction depends most on the observation. Drawn by inverting the
    Beta(1.5, 1) CDF, u^1.5."""
    return torch.rand(n, generator=gen) ** (1 / 1.5) * 0.999 + 0.001


def loss_of(policy: TinyPolicy, batch: dict, gen: torch.Generator, cfg: TrainConfig):
    model = policy.model
    kind = model.cfg.kind
    ids, mask = policy.tokenizer.encode(batch["instructions"])
    a_n = policy.normalise_actions(batch["actions"])
    p_n = policy.normalise_proprio(batch["proprio"])
    if kind == "ar":
        out = model(batch["images"], ids, mask, p_n, actions_n=a_n, attention=False)
        target = model.bins_of(a_n).reshape(-1)
        logits = out.action_logits.reshape(-1, model.cfg.bins)
        if cfg.bin_sigma > 0:
            # neighbouring bins share the target mass, so the ordering of bins is learnt early
            bins = torch.arange(model.cfg.bins)
            soft = (-((bins[None] - target[:, None]) ** 2) / (2 * cfg.bin_sigma**2)).softmax(-1)
            bc = F.cross_entropy(logits, soft)
        else:
            bc = F.cross_entropy(logits, target)
    elif kind == "oft":
        out = model(batch["images"], ids, mask, p_n, attention=False)
        bc = (out.actions - a_n).abs().mean()
    else:
        t = flow_times(a_n.shape[0], gen)
        noise = torch.randn(a_n.shape, generator=gen)
        out = model(batch["images"], ids, mask, p_n, a_n, flow_time=t, flow_noise=noise,
                    attention=False)
        bc = F.mse_loss(out.actions, noise - a_n)
    con = model.contrastive_loss(out, batch["task"])
    return bc + cfg.contrastive_weight * con, {"bc": bc.item(), "contrastive": con.item()}


def _save_state(path: Path, model: TinyVLA, opt: torch.optim.Optimizer, step: int,
                gen: torch.Generator, minutes: float, init_sha256: str) -> None:
    save_state(path, model.state_dict(), {"opt": opt}, gen,
               {"step": step, "minutes": minutes, "init_sha256": init_sha256})


def _load_state(path: Path, model: TinyVLA, opt: torch.optim.Optimizer,
                gen: torch.Generator) -> tuple[int, float]:
    """(step, minutes of training that reached it)"""
    tensors, meta = load_state(path, {"opt": opt}, gen)
    model.load_state_dict(tensors)
    return int(meta["step"]), float(meta.get("minutes", 0.0))


def _check_same_init(state_path: Path, init_sha256: str, init: str | None) -> None:
    """A run resumes from the start it began with: its model was built from that checkpoint
    (configuration, vocabulary, statistics), and its record names that one."""
    if not state_path.is_file():
        return
    # states written before the digest was kept have none to compare
    began = state_meta(state_path).get("init_sha256")
    if began is not None and began != init_sha256:
        def named(digest: str) -> str:
            return f"a model.safetensors of sha256 {digest[:12]}..." if digest else "none"

        raise VlarmorError(f"{state_path.parent} began from --init {named(began)}, now given "
                           f"{init or 'no --init'}, {named(init_sha256)}: resume with the "
                           "start it began with, or train into another --out")


def rebuilt(start: TinyVLA, kind: str, chunk: int | None = None) -> tuple[TinyVLA, list[str]]:
    """A new ``kind`` model emitting ``chunk`` actions per prediction (by default the kind's
    own, or for the same kind the start's), with ``start``'s architecture, vocabulary, proprio
    statistics and mask, and every parameter of ``start`` that it has under the same name and
    shape (the visual encoder, projector, word embeddings, backbone blocks, proprio
    projection; for the same kind the action tokens and head too).

    Backbone positions: of another kind, those of the shared [vision, words, proprio] span
    are carried over to where that span sits in the new layout, and the action head, queries
    or expert start fresh, as do the action statistics (the caller sets them from its data).
    A tiny-ar given a longer chunk keeps every position it had, and each new position that
    emits a token starts as the one that emits the same dimension of the first action, so
    that it first predicts the next actions as the current one. Returns the model and the
    names of the parameters carried over."""
    same = kind == start.cfg.kind
    if chunk is None:
        chunk = start.cfg.chunk if same else TinyConfig.defaults(kind, start.cfg.vocab).chunk
    cfg = TinyConfig(**{**start.cfg.to_dict(), "kind": kind, "chunk": chunk})
    model = TinyVLA(cfg)
    src, dst = start.state_dict(), model.state_dict()
    carried = [n for n, t in dst.items() if n != "pos" and n in src and src[n].shape == t.shape]
    with torch.no_grad():
        for n in carried:
            dst[n].copy_(src[n])
        if same:
            n = min(start.pos.shape[1], model.pos.shape[1])
            model.pos[:, :n] = start.pos[:, :n]
            if kind == "ar":  # position first_emit + i emits dimension i mod A
                first_emit = 1 + model.n_vis + cfg.max_words + 1
                for p in range(n, model.pos.shape[1]):
                    model.pos[:, p] = start.pos[:, first_emit + (p - first_emit) % cfg.action_dim]
            return model, carried + ["pos"]
        span = start.n_vis + cfg.max_words + (kind != "flow" and start.cfg.kind != "flow")
        first = {"ar": 1, "oft": 0, "flow": 0}
        model.pos[:, first[kind]: first[kind] + span] = start.pos[
            :, first[start.cfg.kind]: first[start.cfg.kind] + span]
    return model, carried + ["pos (the shared span)"]


def train(cfg: TrainConfig) -> Path:
    kind = cfg.policy.removeprefix("tiny-")
    if cfg.policy not in ("tiny-ar", "tiny-oft", "tiny-flow"):
        raise VlarmorError(f"unknown policy {cfg.policy!r}; vlarmor trains tiny-ar, tiny-oft, "
                           "tiny-flow")
    if not 0.0 <= cfg.early_share <= 1.0 or cfg.early_frames < 1:
        raise VlarmorError(f"--early-share must lie in [0, 1] and --early-frames be at least 1 "
                           f"(got {cfg.early_share:g}, {cfg.early_frames})")
    if cfg.shift < 0:
        raise VlarmorError(f"--shift must be at least 0 pixels (got {cfg.shift})")
    out = Path(cfg.out)
    torch.manual_seed(cfg.seed)
    start, start_meta = load_checkpoint(Path(cfg.init)) if cfg.init else (None, {})
    # the digest names the start even once the directory it was read from holds another
    init_sha256 = (hashlib.sha256((Path(cfg.init) / "model.safetensors").read_bytes())
                   .hexdigest() if cfg.init else "")
    _check_same_init(out / "train_state.safetensors", init_sha256, cfg.init)
    if cfg.chunk is not None and cfg.chunk < 1:
        raise VlarmorError(f"--chunk must be at least 1 (got {cfg.chunk})")
    other_kind = start is not None and start.cfg.kind != kind
    if other_kind or (start is not None and cfg.chunk not in (None, start.cfg.chunk)):
        source = f"tiny-{start.cfg.kind} (chunk {start.cfg.chunk})"
        start, carried = rebuilt(start, kind, cfg.chunk)
        print(f"[train] tiny-{kind} (chunk {start.cfg.chunk}) from {source} {cfg.init}: "
              f"{len(carried)} parameters carried over"
              f"{', the rest fresh' if other_kind else ''}", file=sys.stderr)
    probe_cfg = start.cfg if start else TinyConfig.defaults(kind, ["<pad>", "<unk>", "<bos>",
                                                                   "<act>"])
    print(f"[train] loading {', '.join(cfg.data)}", file=sys.stderr)
    chunk = probe_cfg.chunk if start else cfg.chunk or probe_cfg.chunk
    demos = Demos(cfg.data, probe_cfg.cameras, chunk, probe_cfg.image_size)
    for cam, frames in demos.images.items():
        if tuple(frames.shape[1:3]) != (probe_cfg.image_size,) * 2:
            raise VlarmorError(f"the {cam} frames are {frames.shape[1]}x{frames.shape[2]}; "
                               f"{cfg.policy} sees {probe_cfg.image_size}x"
                               f"{probe_cfg.image_size} (vlarmor data --image-size)")
    early = torch.nonzero(demos.frame_in_demo < cfg.early_frames).flatten()
    n_early = round(cfg.early_share * cfg.batch_size)
    acts = demos.actions.numpy()
    if start:
        # the checkpoint keeps its vocabulary and statistics: its outputs mean what they meant
        new = set(build_vocab(demos.unique_instructions)) - set(start.cfg.vocab)
        if new or start.cfg.action_dim != acts.shape[1] or (
                demos.proprio.shape[1] < start.cfg.proprio_dim):
            raise VlarmorError(f"{cfg.init} does not fit {', '.join(cfg.data)}: "
                               f"{'words ' + ', '.join(sorted(new)) if new else 'the shapes'}")
        model = start
    else:
        model_cfg = TinyConfig.defaults(kind, build_vocab(demos.unique_instructions))
        model_cfg.chunk = chunk
        model_cfg.action_dim = acts.shape[1]
        model_cfg.proprio_dim = demos.proprio.shape[1]
        model_cfg.proprio_mean = demos.proprio.mean(0).tolist()
        model_cfg.proprio_std = demos.proprio.std(0).clamp_min(1e-3).tolist()
        model = TinyVLA(model_cfg)
    if not start or other_kind:  # a new action head: its statistics come from this data
        model.cfg.action_q01 = np.quantile(acts, 0.01, axis=0).tolist()
        model.cfg.action_q99 = np.quantile(acts, 0.99, axis=0).tolist()
    policy = TinyPolicy(model, cfg.policy)
    model.train()
    decay = [p for n, p in model.named_parameters() if p.ndim >= 2]
    no_decay = [p for n, p in model.named_parameters() if p.ndim < 2]
    opt = torch.optim.AdamW([{"params": decay, "weight_decay": cfg.weight_decay},
                             {"params": no_decay, "weight_decay": 0.0}], lr=cfg.lr)
    gen = torch.Generator().manual_seed(cfg.seed)
    out.mkdir(parents=True, exist_ok=True)
    state_path = out / "train_state.safetensors"
    # a resumed run's minutes count the training its checkpoint holds (not the steps lost
    # after it, which are trained, and timed, again)
    step, minutes_before = 0, 0.0
    if state_path.is_file():
        step, minutes_before = _load_state(state_path, model, opt, gen)
        print(f"[train] resuming from step {step}", file=sys.stderr)
    run_info = {"train_config": vars(cfg), "frames": len(demos),
                "instructions": len(demos.unique_instructions),
                "run": run_record(), "sgemm_gflops": sgemm_gflops()}
    (out / "train_config.json").write_text(json.dumps(run_info, indent=2) + "\n")
    t0, first = time.time(), step
    while step < cfg.steps:
        lr = cfg.lr * min(1.0, (step + 1) / cfg.warmup) * (
            0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * step / cfg.steps)))
        for group in opt.param_groups:
            group["lr"] = lr
        idx = torch.randint(0, len(demos), (cfg.batch_size,), generator=gen)
        if n_early:
            idx[:n_early] = early[torch.randint(0, len(early), (n_early,), generator=gen)]
        batch = {
            "images": {c: augment(demos.images[c][idx].permute(0, 3, 1, 2).float() / 255,
                                  cfg.shift, gen) for c in model.cfg.cameras},
            "actions": demos.actions[demos.chunks[idx]],
            "proprio": demos.proprio[idx],
            "instructions": [demos.instructions[i] for i in idx.tolist()],
            "task": demos.task_of[idx],
        }
        loss, parts = loss_of(policy, batch, gen, cfg)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        step += 1
        if step % 50 == 0 or step == cfg.steps:
            rate = (step - first) / (time.time() - t0)
            eta = (cfg.steps - step) / max(rate, 1e-9)
            print(f"[train] {cfg.policy} step {step}/{cfg.steps} loss {loss.item():.4f} "
                  f"(bc {parts['bc']:.4f}, contrastive {parts['contrastive']:.3f}) "
                  f"{rate:.2f} steps/s ETA {eta / 60:.1f} min", file=sys.stderr, flush=True)
        if step % cfg.checkpoint_every == 0 or step == cfg.steps:
            _save_state(state_path, model, opt, step, gen,
                        minutes_before + (time.time() - t0) / 60, init_sha256)
    model.eval()
    minutes = minutes_before + (time.time() - t0) / 60
    # a fine-tuned checkpoint's training time includes its starting checkpoint's (of either
    # kind: the start's training is part of what this one cost)
    before = start_meta.get("training", {})
    total = minutes + before.get("minutes_total", before.get("minutes_this_run", 0.0))
    save_checkpoint(model, out, {"training": {**run_info, "minutes_this_run": round(minutes, 2),
                                              "minutes_total": round(total, 2),
                                              "steps": cfg.steps},
                                 **({"init": {"path": cfg.init, "model_sha256": init_sha256,
                                              "training": before}} if cfg.init else {})})
    return out
