"""Shared test fixtures: where the public scenes are, and a skip when they are absent."""

from __future__ import annotations

from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED_SCENES = REPO.parent / "shared" / "scenes"


def shared_scene(*parts: str) -> Path:
    """Path of a public scene file; skips the test (with the reason) when it is absent."""
    path = SHARED_SCENES.joinpath(*parts)
    if not path.exists():
        pytest.skip(f"public scene {path} not found: the public scenes live in ../shared/scenes "
                    "next to the clone (Bitterli's rendering resources); CI has them")
    return path
