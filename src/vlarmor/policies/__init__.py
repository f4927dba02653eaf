"""Policies by name: ``tiny-ar`` loads the shipped checkpoint, ``tiny-ar:PATH`` another."""

from __future__ import annotations

from pathlib import Path

from vlarmor.errors import VlarmorError

CHECKPOINTS = Path(__file__).resolve().parent.parent / "checkpoints"
FAMILIES = ("tiny-ar", "tiny-oft", "tiny-flow")


def load_policy(spec: str):
    """``NAME`` (the shipped checkpoint) or ``NAME:PATH`` -> a Probe."""
    name, _, path = spec.partition(":")
    if name not in FAMILIES:
        raise VlarmorError(f"unknown policy {name!r}; known policies: {', '.join(FAMILIES)}")
    from vlarmor.policies.tiny import TinyPolicy, load_checkpoint

    directory = Path(path) if path else CHECKPOINTS / name
    if not path and not (directory / "model.safetensors").is_file():
        raise VlarmorError(f"no shipped checkpoint for {name} at {directory}")
    model, _ = load_checkpoint(directory, kind=name.removeprefix("tiny-"))
    return TinyPolicy(model, spec)
