"""Keep freed memory in the process: glibc's allocator settings, applied at ``import vlarmor``.

By default glibc serves every block above 128 KB (a threshold that only rises as such blocks
are freed) by ``mmap`` and returns the heap's free top to the kernel as soon as it passes
128 KB. A tiny VLA's batched step allocates and frees blocks of a few MB (activations,
attention maps, patched frames) every time, so each step touches fresh pages: on the 2-core VM
of this project, about 30,000 page faults per batched ``tiny-ar`` decode at 50 environments
and a quarter of its time. Served from a heap that is not trimmed, the same blocks are reused,
with no fault. The cost: freed memory, up to ``TRIM_THRESHOLD`` at the heap's top, stays with
the process instead of going back to the kernel. ``VLARMOR_KEEP_FREED_MEMORY=0`` in the
environment leaves glibc's defaults (for a host process that tunes its own allocator, and to
measure the difference: ``benchmarks/allocator.py``).
"""

from __future__ import annotations

import ctypes
import os
import sys

# mallopt's parameters (malloc.h)
M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3
MMAP_THRESHOLD = 32 << 20  # glibc's largest on 64-bit: blocks below come from the heap
TRIM_THRESHOLD = 1 << 30  # free memory kept at the heap's top before it is returned

# what keep_freed_memory() set, for the run records: {} where nothing was set
SETTINGS: dict[str, int] = {}


def keep_freed_memory() -> dict[str, int]:
    """Serve blocks up to 32 MB from the heap and trim it only past 1 GB (glibc only; a
    no-op elsewhere, and where ``VLARMOR_KEEP_FREED_MEMORY=0``). Returns the settings that
    took effect."""
    if (SETTINGS or not sys.platform.startswith("linux")
            or os.environ.get("VLARMOR_KEEP_FREED_MEMORY") == "0"):
        return SETTINGS
    try:
        # the process's own symbols, libc's among them (find_library would run ldconfig)
        mallopt = ctypes.CDLL(None).mallopt
    except (OSError, AttributeError):  # no mallopt: not glibc
        return SETTINGS
    mallopt.argtypes, mallopt.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
    # both, or neither: a fixed mmap threshold alone or a high trim threshold alone each
    # made a tiny-ar decode slower here, not faster
    if mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD) == 1 and mallopt(M_TRIM_THRESHOLD,
                                                                  TRIM_THRESHOLD) == 1:
        SETTINGS.update(mmap_threshold=MMAP_THRESHOLD, trim_threshold=TRIM_THRESHOLD)
    return SETTINGS
