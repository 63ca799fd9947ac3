"""Shared test helpers: the vendored reference rollouts in ``tests/data`` (fail loudly when absent)."""

from __future__ import annotations

import contextlib
import subprocess
import sys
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


@contextlib.contextmanager
def _lock_held_by_another_process(folder):
    """``directory_lock(folder)`` held by a child process (yields it) until the block ends."""
    worker = Path(__file__).with_name("io_worker.py")
    holder = subprocess.Popen([sys.executable, str(worker), "hold", str(folder)], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "locked"
        yield holder
    finally:
        holder.kill()
        holder.wait()
        holder.stdout.close()


@pytest.fixture
def lock_held_by_another_process():
    """``with lock_held_by_another_process(folder) as holder:`` (a ``Popen``) holds the lock."""
    return _lock_held_by_another_process
