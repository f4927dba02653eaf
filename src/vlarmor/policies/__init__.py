"""Policies by name: ``tiny-ar`` loads the shipped checkpoint, ``tiny-ar:PATH`` another;
``openvla:DIR[:KEY]`` and ``openvla-oft:DIR[:KEY]`` a Hugging Face checkpoint directory, ``KEY``
naming its dataset statistics (the ``unnorm_key``; by default the suite's, or the only one);
``pi0:DIR`` a LeRobot pi0 checkpoint directory.

A tiny checkpoint is a directory with ``model.safetensors``; per-suite checkpoints in its
``spatial/``, ``object/``, ... serve their suites, the directory's own checkpoint (multi-task)
every other suite.
"""

from __future__ import annotations

from pathlib import Path

from vlarmor.errors import VlarmorError

CHECKPOINTS = Path(__file__).resolve().parent.parent / "checkpoints"
FAMILIES = ("tiny-ar", "tiny-oft", "tiny-flow")
HF_FAMILIES = ("openvla", "openvla-oft", "pi0")


def checkpoint_dir(spec: str, suite: str | None = None) -> Path:
    """The checkpoint directory ``spec`` (``NAME`` or ``NAME:PATH``) names for ``suite``: its
    ``suite/`` where there is one, else the directory's own (multi-task) checkpoint."""
    name, _, path = spec.partition(":")
    if name not in FAMILIES:
        raise VlarmorError(f"unknown policy {name!r}; known policies: "
                           f"{', '.join(FAMILIES + HF_FAMILIES)}")
    root = Path(path) if path else CHECKPOINTS / name
    if suite is not None and (root / suite / "model.safetensors").is_file():
        return root / suite
    if (root / "model.safetensors").is_file():
        return root
    per_suite = sorted(p.parent.name for p in root.glob("*/model.safetensors"))
    if per_suite:
        if suite is None:
            raise VlarmorError(f"{spec} holds one checkpoint per suite ({', '.join(per_suite)}); "
                               "name the suite")
        raise VlarmorError(f"{spec} has no checkpoint for suite {suite!r} (it has "
                           f"{', '.join(per_suite)})")
    if not path:
        raise VlarmorError(f"no shipped checkpoint for {name} at {root}")
    return root  # load_checkpoint names what is missing


def load_policy(spec: str, suite: str | None = None, device: str | None = None,
                dtype: str | None = None, gradient_checkpointing: bool = False):
    """``NAME`` (the shipped checkpoint), ``NAME:PATH``, ``openvla[-oft]:DIR[:KEY]`` or
    ``pi0:DIR`` -> a Probe; ``suite`` picks among per-suite checkpoints (and OpenVLA's dataset
    statistics). ``device``, ``dtype`` and ``gradient_checkpointing`` are for OpenVLA and pi0
    (default: the GPU if there is one, the checkpoint's dtype there, float32 on the CPU, no
    checkpointing); tiny VLAs run in float32 on the CPU."""
    import torch

    from vlarmor.policies.tiny import TinyPolicy, load_checkpoint

    name, _, rest = spec.partition(":")
    if name == "pi0":
        from vlarmor.policies.lerobot import load_pi0

        if not rest:
            raise VlarmorError("pi0 needs a checkpoint directory: pi0:DIR")
        device = device or ("cuda" if torch.cuda.is_available() else "cpu")
        return load_pi0(Path(rest), device=device, dtype=dtype, name=spec,
                        gradient_checkpointing=gradient_checkpointing)
    if name in HF_FAMILIES:
        from vlarmor.policies.openvla import load_openvla

        if not rest:
            raise VlarmorError(f"{name} needs a checkpoint directory: {name}:DIR[:KEY]")
        path, key = rest, None
        head, _, tail = rest.rpartition(":")
        if head and not Path(rest).exists():
            path, key = head, tail
        device = device or ("cuda" if torch.cuda.is_available() else "cpu")
        return load_openvla(Path(path), name, unnorm_key=key, suite=suite, device=device,
                            dtype=dtype, name=spec,
                            gradient_checkpointing=gradient_checkpointing)
    if dtype not in (None, "float32") or gradient_checkpointing:
        raise VlarmorError(f"{name} runs in float32 without gradient checkpointing")
    model, _ = load_checkpoint(checkpoint_dir(spec, suite), kind=name.removeprefix("tiny-"))
    return TinyPolicy(model, spec)

