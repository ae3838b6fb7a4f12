"""Shared test fixtures: where the public scenes are, and a skip when they are absent."""

from __future__ import annotations

import os
from pathlib import Path

# XLA:CPU's multi-threaded Eigen pool can wedge: a computation never completes and the process
# waits in BlockUntilReady forever, with every pool thread idle (seen here under load in
# tests/test_mcv.py, and reported upstream, e.g. jax-ml/jax#25861 and PyAutoFit#1528, where this
# flag is the workaround). It must be set before jax is imported; subprocesses inherit it.
# Measured cost: +7% on a 64-spp light-tree render, 0% on MCV (cornell-box:lights=1494, 48x48).
if "xla_cpu_multi_thread_eigen" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_cpu_multi_thread_eigen=false").strip()

import pytest  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
SHARED_SCENES = REPO.parent / "shared" / "scenes"


def shared_scene(*parts: str) -> Path:
    """Path of a public scene file; skips the test (with the reason) when it is absent."""
    path = SHARED_SCENES.joinpath(*parts)
    if not path.exists():
        pytest.skip(f"public scene {path} not found: the public scenes live in ../shared/scenes "
                    "next to the clone (Bitterli's rendering resources); CI has them")
    return path
