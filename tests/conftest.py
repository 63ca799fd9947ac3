"""Shared test helpers: locating ../shared (fail loudly when absent)."""

from __future__ import annotations

from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]
SHARED_DIR = REPO_ROOT.parent / "shared"


def shared_path(*parts: str) -> Path:
    """Path inside ``../shared``; fails the test (never skips) when it is missing."""
    path = SHARED_DIR.joinpath(*parts)
    if not path.exists():
        pytest.fail(
            f"required shared file {path} is missing: the tests need ../shared "
            "(SPEC, DeepReach checkpoints, reference rollouts) beside the repository root",
            pytrace=False)
    return path


@pytest.fixture(scope="session")
def shared():
    return shared_path
