"""Policies by name: ``tiny-ar`` loads the shipped checkpoint, ``tiny-ar:PATH`` another.

A checkpoint is a directory with ``model.safetensors``; a directory of per-suite checkpoints
(``spatial/``, ``object/``, ...) serves each suite its own, which is how the tiny family ships.
"""

from __future__ import annotations

from pathlib import Path

from vlarmor.errors import VlarmorError

CHECKPOINTS = Path(__file__).resolve().parent.parent / "checkpoints"
FAMILIES = ("tiny-ar", "tiny-oft", "tiny-flow")


def checkpoint_dir(spec: str, suite: str | None = None) -> Path:
    """The checkpoint directory ``spec`` (``NAME`` or ``NAME:PATH``) names for ``suite``: the
    directory itself when it holds one checkpoint for every suite, else its ``suite/``."""
    name, _, path = spec.partition(":")
    if name not in FAMILIES:
        raise VlarmorError(f"unknown policy {name!r}; known policies: {', '.join(FAMILIES)}")
    root = Path(path) if path else CHECKPOINTS / name
    if (root / "model.safetensors").is_file():
        return root
    per_suite = sorted(p.parent.name for p in root.glob("*/model.safetensors"))
    if per_suite:
        if suite is None:
            raise VlarmorError(f"{spec} holds one checkpoint per suite ({', '.join(per_suite)}); "
                               "name the suite")
        if suite not in per_suite:
            raise VlarmorError(f"{spec} has no checkpoint for suite {suite!r} (it has "
                               f"{', '.join(per_suite)})")
        return root / suite
    if not path:
        raise VlarmorError(f"no shipped checkpoint for {name} at {root}")
    return root  # load_checkpoint names what is missing


def load_policy(spec: str, suite: str | None = None):
    """``NAME`` (the shipped checkpoint) or ``NAME:PATH`` -> a Probe; ``suite`` picks among
    per-suite checkpoints."""
    from vlarmor.policies.tiny import TinyPolicy, load_checkpoint

    name = spec.partition(":")[0]
    model, _ = load_checkpoint(checkpoint_dir(spec, suite), kind=name.removeprefix("tiny-"))
    return TinyPolicy(model, spec)
