"""The machine a run happened on, for reports (cores, CPU, OS, versions, GPU)."""

from __future__ import annotations

import os
import platform
import subprocess
from pathlib import Path
from typing import Any

import torch

from imr.paths import REPO_ROOT


def machine_info() -> dict[str, Any]:
    """nproc, CPU model, OS, Python / torch versions, torch threads, GPU (if any)."""
    cpu = platform.processor() or "unknown"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    usable = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    gpu = torch.cuda.get_device_name(0) if torch.cuda.is_available() else "none"
    return {"nproc": usable, "cpu_count": os.cpu_count(), "cpu": cpu, "os": platform.platform(),
            "python": platform.python_version(), "torch": torch.__version__,
            "torch_threads": torch.get_num_threads(), "gpu": gpu}


def code_version() -> dict:
    """``{"commit": the repository's HEAD or None, "dirty": uncommitted changes to tracked files,
    or None}`` (None where git or the repository is not there, e.g. an installed package)."""
    def git(*args: str) -> str | None:
        try:
            return subprocess.run(["git", "-C", str(REPO_ROOT), *args], capture_output=True, text=True,
                                  check=True, timeout=30).stdout.strip()
        except (OSError, subprocess.SubprocessError):
            return None

    status = git("status", "--porcelain", "--untracked-files=no")
    return {"commit": git("rev-parse", "HEAD"), "dirty": None if status is None else bool(status)}
