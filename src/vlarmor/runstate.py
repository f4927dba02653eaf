"""Resumable training state in one safetensors file, written atomically: named tensors (model
weights, patches), optimiser states, a random generator's state and JSON metadata."""

from __future__ import annotations

import json
import os
from pathlib import Path

import torch
from safetensors import safe_open
from safetensors.torch import load_file, save_file


def save_state(path: Path, tensors: dict[str, torch.Tensor],
               optimisers: dict[str, torch.optim.Optimizer], gen: torch.Generator,
               meta: dict) -> None:
    out = {f"t.{k}": v.detach().contiguous().clone() for k, v in tensors.items()}
    groups = {}
    for name, opt in optimisers.items():
        state = opt.state_dict()
        groups[name] = state["param_groups"]
        for i, s in state["state"].items():
            for k, v in s.items():
                out[f"opt.{name}.{i}.{k}"] = v.detach().clone().reshape(v.shape)
    out["rng"] = gen.get_state()
    text = {"meta": json.dumps(meta), "param_groups": json.dumps(groups)}
    tmp = Path(path).with_suffix(".tmp")
    save_file(out, str(tmp), metadata=text)
    os.replace(tmp, path)


def _header(path: Path) -> dict[str, str]:
    with safe_open(str(path), "pt") as f:
        return f.metadata()


def state_meta(path: Path) -> dict:
    """The JSON metadata of a saved state, without reading its tensors."""
    return json.loads(_header(path)["meta"])


def load_state(path: Path, optimisers: dict[str, torch.optim.Optimizer],
               gen: torch.Generator) -> tuple[dict[str, torch.Tensor], dict]:
    """Restore the optimisers and the generator in place; return (tensors, metadata)."""
    saved = load_file(str(path))
    text = _header(path)
    groups = json.loads(text["param_groups"])
    for name, opt in optimisers.items():
        state: dict = {"state": {}, "param_groups": groups[name]}
        prefix = f"opt.{name}."
        for key, v in saved.items():
            if key.startswith(prefix):
                i, k = key[len(prefix):].split(".", 1)
                state["state"].setdefault(int(i), {})[k] = v
        opt.load_state_dict(state)
    gen.set_state(saved["rng"])
    tensors = {k[2:]: v for k, v in saved.items() if k.startswith("t.")}
    return tensors, json.loads(text["meta"])
