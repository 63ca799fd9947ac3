"""Shared test helpers: locating ../shared (fail loudly when absent)."""

from __future__ import annotations

import contextlib
import subprocess
import sys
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
