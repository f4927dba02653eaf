"""What makes a run reproducible: the commit, the package versions, the machine."""

from __future__ import annotations

import datetime as dt
import platform
import subprocess
import time
from pathlib import Path

import vlarmor
from vlarmor.allocator import SETTINGS as ALLOCATOR

ROOT = Path(__file__).resolve().parents[2]
# what a run or a benchmark executes: result files and documentation elsewhere do not count
CODE = ("src", "benchmarks", "pyproject.toml", ":!benchmarks/results")


def git_output(*args: str, root: Path = ROOT) -> str | None:
    """stdout of ``git ARGS`` in the repository, None where git fails or is missing."""
    try:
        out = subprocess.run(["git", *args], cwd=root, capture_output=True, text=True,
                             timeout=10)
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() if out.returncode == 0 else None


def git_commit() -> str | None:
    return git_output("rev-parse", "HEAD") or None


def code_dirty(root: Path = ROOT) -> bool:
    """Whether the code differs from the commit (uncommitted or untracked files in ``CODE``):
    then the commit alone does not reproduce what ran."""
    return bool(git_output("status", "--porcelain", "--", *CODE, root=root))


def sgemm_gflops(seconds: float = 0.5) -> float:
    """This machine's float32 matrix-multiply rate now, with torch's threads: a reference
    that says how fast the machine was when a time was measured (cloud cores vary by 2x)."""
    import torch

    a = torch.randn(512, 512)
    a @ a  # the first call loads the kernels
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        a @ a
        n += 1
    return round(2 * 512**3 * n / (time.perf_counter() - t0) / 1e9, 1)


def run_record() -> dict:
    versions = {"vlarmor": vlarmor.__version__, "python": platform.python_version()}
    for name in ("torch", "numpy", "numba", "gymnasium", "h5py"):
        try:
            versions[name] = __import__(name).__version__
        except ImportError:
            versions[name] = None
    return {
        "commit": git_commit(),
        "dirty": code_dirty(),
        "versions": versions,
        "machine": platform.platform(),
        "allocator": dict(ALLOCATOR),  # glibc's settings at import (vlarmor.allocator)
        "started": dt.datetime.now(dt.UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
    }
