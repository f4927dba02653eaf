"""Data parallelism for the attack and defense loops, through Hugging Face Accelerate.

Launched by ``accelerate launch -m vlarmor attack|defend ...`` (or ``torchrun``, which is what
Accelerate starts; on CPUs, ``torchrun --nproc_per_node N -m vlarmor ...`` runs on gloo), every
process draws the same global batch of ``batch_size x processes`` frames and the same EOT
placements from the shared seed, probes its own contiguous rows, and averages the gradients
with the others before the step. N processes at batch B therefore take the step one process
takes at batch N x B; the only exception is an objective that compares the samples of a batch
with each other (the InfoNCE of L_disp and EDPA), which sees its process's rows only. Without a
launcher there is one process and nothing changes. The main process alone writes files.
"""

from __future__ import annotations

import os
from collections.abc import Iterable

import torch

from vlarmor.errors import VlarmorError
from vlarmor.patch import TorchPlacement


class DataParallel:
    def __init__(self) -> None:
        self.accelerator = None
        self.rank, self.world = 0, 1
        if int(os.environ.get("WORLD_SIZE", "1")) > 1:
            try:
                from accelerate import Accelerator
            except ImportError:
                raise VlarmorError("a data-parallel run needs accelerate: pip install "
                                   "'vlarmor[hf]'") from None
            # without cpu=True, Accelerate on a machine without a GPU runs one process alone
            self.accelerator = Accelerator(cpu=not torch.cuda.is_available())
            self.rank, self.world = self.accelerator.process_index, self.accelerator.num_processes

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def device(self) -> str | None:
        """Where this process's model goes (None: the policy's default)."""
        return None if self.accelerator is None else str(self.accelerator.device)

    def rows(self, n: int) -> slice:
        """This process's rows of a global batch of ``n``."""
        per = n // self.world
        return slice(self.rank * per, (self.rank + 1) * per)

    def mean_grads(self, params: Iterable[torch.Tensor]) -> None:
        """Average the gradients of ``params`` over the processes, in place."""
        if self.world == 1:
            return
        grads = [p.grad for p in params if p.grad is not None]
        if grads:
            flat = torch.cat([g.reshape(-1) for g in grads])
            torch.distributed.all_reduce(flat)
            flat /= self.world
            offset = 0
            for g in grads:
                g.copy_(flat[offset:offset + g.numel()].view_as(g))
                offset += g.numel()

    def mean(self, values: dict[str, float]) -> dict[str, float]:
        """Average scalar values over the processes (every process gets the same)."""
        if self.world == 1 or not values:
            return values
        keys = sorted(values)
        t = torch.tensor([float(values[k]) for k in keys], dtype=torch.float64)
        torch.distributed.all_reduce(t)
        return {k: float(v) / self.world for k, v in zip(keys, t.tolist(), strict=True)}

    def barrier(self) -> None:
        if self.world > 1:
            torch.distributed.barrier()


def take(value, rows: slice):
    """The rows of a batch: tensors and lists along their first axis, dicts recursively,
    placements by sample."""
    if isinstance(value, dict):
        return {k: take(v, rows) for k, v in value.items()}
    if isinstance(value, TorchPlacement):
        return value.rows(rows.start, rows.stop)
    if value is None:
        return None
    return value[rows]
