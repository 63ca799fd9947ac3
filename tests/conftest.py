"""Shared test helpers: the vendored reference rollouts in ``tests/data`` (fail loudly when absent)."""

from __future__ import annotations

from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]
DATA_DIR = Path(__file__).resolve().parent / "data"


def reference_path(name: str) -> Path:
    """``tests/data/reference/<name>_rollouts.npz``: the original simulator's rollouts of the shipped
    network ``name`` (``multivehicle`` for ``multivehicle_avoid``); fails the test (never skips) when missing."""
    path = DATA_DIR / "reference" / f"{name}_rollouts.npz"
    if not path.is_file():
        pytest.fail(f"vendored reference rollouts {path} are missing (see tests/data/reference/README.md)",
                    pytrace=False)
    return path
