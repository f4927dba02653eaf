"""Writes a benchmark result file: the metrics plus the command, commit, machine and date."""

from __future__ import annotations

import datetime as dt
import json
import os
import platform
import sys
from pathlib import Path

# A benchmark measures the code beside it. Run from a git worktree with another checkout's
# venv, the editable install would import that checkout's src instead (and its Ray workers,
# started from this environment, likewise).
SRC = Path(__file__).resolve().parents[1] / "src"
sys.path.insert(0, str(SRC))
os.environ["PYTHONPATH"] = os.pathsep.join(
    [str(SRC), *filter(None, os.environ.get("PYTHONPATH", "").split(os.pathsep))])

import vlarmor  # noqa: E402
from vlarmor.allocator import SETTINGS as ALLOCATOR  # noqa: E402
from vlarmor.runinfo import code_dirty, git_output, sgemm_gflops  # noqa: E402

if not Path(vlarmor.__file__).resolve().is_relative_to(SRC):
    sys.exit(f"benchmarks: vlarmor was imported from {vlarmor.__file__} before {SRC} could "
             "be put first on the path; import _record before vlarmor")

RESULTS = Path(__file__).resolve().parent / "results"


def machine() -> dict:
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    info = {"cpu": cpu, "cores": os.cpu_count(), "gpu": None, "python": platform.python_version(),
            "allocator": dict(ALLOCATOR)}
    for name in ("torch", "numpy", "numba"):
        try:
            info[name] = __import__(name).__version__
        except ImportError:
            info[name] = None
    try:
        import torch

        if torch.cuda.is_available():
            info["gpu"] = torch.cuda.get_device_name(0)
    except ImportError:
        pass
    # measured when the result is written, after the benchmark's own work
    info["sgemm_gflops"] = sgemm_gflops()
    return info


def record(name: str, metrics: dict, details: dict | None = None) -> Path:
    """Write ``benchmarks/results/NAME.json`` and return its path."""
    result = {
        "name": name,
        "command": "python " + " ".join([os.path.relpath(sys.argv[0]), *sys.argv[1:]]),
        "commit": git_output("rev-parse", "HEAD"),
        "dirty": code_dirty(),
        "date": dt.datetime.now(dt.UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "machine": machine(),
        "metrics": metrics,
        "details": details or {},
    }
    RESULTS.mkdir(exist_ok=True)
    path = RESULTS / f"{name}.json"
    path.write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {path}")
    return path
