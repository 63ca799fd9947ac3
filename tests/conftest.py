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


#: An unmarked test must run within this many seconds; longer ones are marked ``slow``.
FAST_TIER_SECONDS = 10.0


def _over_the_fast_tier(report) -> bool:
    return (report.when == "call" and "slow" not in report.keywords
            and report.duration > FAST_TIER_SECONDS)


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    outcome = yield
    report = outcome.get_result()
    if item.config.getoption("--enforce-fast-tier") and report.passed and _over_the_fast_tier(report):
        report.outcome = "failed"
        report.longrepr = (f"{item.nodeid} took {report.duration:.1f} s, over the fast tier's "
                           f"{FAST_TIER_SECONDS:g} s: mark it @pytest.mark.slow or make it faster")


def pytest_addoption(parser):
    parser.addoption("--enforce-fast-tier", action="store_true",
                     help=f"fail an unmarked test that runs longer than {FAST_TIER_SECONDS:g} s")


def pytest_terminal_summary(terminalreporter):
    """The fast tier's duration report (from every worker's reports under xdist)."""
    reports = [r for key in ("passed", "failed") for r in terminalreporter.stats.get(key, [])]
    over = sorted({(r.nodeid, r.duration) for r in reports if _over_the_fast_tier(r)}, key=lambda x: -x[1])
    if over:
        terminalreporter.write_line(f"unmarked tests over {FAST_TIER_SECONDS:g} s (mark them slow): "
                                    + ", ".join(f"{n} ({d:.1f} s)" for n, d in over))
    else:
        terminalreporter.write_line(f"fast tier: no unmarked test over {FAST_TIER_SECONDS:g} s")
