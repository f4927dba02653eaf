"""glibc's allocator settings applied at ``import vlarmor`` (vlarmor.allocator)."""

from __future__ import annotations

import ctypes
import os
import platform
import resource
import subprocess
import sys

import pytest

import vlarmor  # noqa: F401  (applies the settings)
from vlarmor import allocator

glibc = sys.platform.startswith("linux") and platform.libc_ver()[0] == "glibc"


@pytest.mark.skipif(not glibc, reason="the settings are glibc's")
def test_settings_take_effect_at_import() -> None:
    assert allocator.SETTINGS == {"mmap_threshold": allocator.MMAP_THRESHOLD,
                                  "trim_threshold": allocator.TRIM_THRESHOLD}
    assert allocator.keep_freed_memory() is allocator.SETTINGS  # applied once


@pytest.mark.skipif(not glibc, reason="the settings are glibc's")
def test_freed_blocks_of_a_few_mb_are_reused_without_page_faults() -> None:
    libc = ctypes.CDLL(None)
    libc.malloc.restype, libc.malloc.argtypes = ctypes.c_void_p, (ctypes.c_size_t,)
    libc.free.argtypes = (ctypes.c_void_p,)
    size, blocks, rounds = 4 << 20, 3, 10

    def round_trip() -> None:  # a step's temporaries: allocated, written, all freed
        held = [libc.malloc(size) for _ in range(blocks)]
        for block in held:
            ctypes.memset(block, 1, size)
        for block in held:
            libc.free(block)

    round_trip()
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for _ in range(rounds):
        round_trip()
    # with glibc's defaults the heap's free top (12 MB) passes the trim threshold and goes
    # back to the kernel each round: its 3,000 pages fault again in the next
    pages = blocks * size // 4096
    assert resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before < rounds * pages / 10


def test_the_environment_can_leave_glibc_defaults() -> None:
    code = "from vlarmor import allocator; print(allocator.SETTINGS)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         env={**os.environ, "VLARMOR_KEEP_FREED_MEMORY": "0"})
    assert out.stdout.strip() == "{}"
