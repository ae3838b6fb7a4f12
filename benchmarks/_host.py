"""What every benchmark header records about the machine and the code: the CPU model, the usable
cores, the load average and the jaxmcv revision. No imports beyond the standard library, so a
script can use it without the side effects of `_common` (which sets XLA_FLAGS before jax starts).
"""

from __future__ import annotations

import os
import platform
import subprocess
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def usable_cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover
        return os.cpu_count() or 1


def loadavg() -> str:
    return " / ".join(f"{x:.2f}" for x in os.getloadavg())


def revision() -> str:
    """Which jaxmcv was measured: the commit, and whether jaxmcv/ had uncommitted changes."""
    stamp = REPO / ".commit"  # written by a clean `git archive` export
    if stamp.exists():
        return f"commit {stamp.read_text().strip()} (clean export)"
    try:
        head = subprocess.run(["git", "-C", str(REPO), "rev-parse", "--short", "HEAD"], capture_output=True,
                              text=True, check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(REPO), "status", "--porcelain", "--", "jaxmcv"],
                               capture_output=True, text=True, check=True).stdout.strip()
        return f"commit {head}" + (" + uncommitted changes in jaxmcv/" if dirty else "")
    except Exception:  # noqa: BLE001 - not a git checkout
        return "unknown revision"
