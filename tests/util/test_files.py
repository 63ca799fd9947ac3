"""``reachjax.util.files``: atomic writers (whole files or nothing, usual permissions, strict JSON) and
directory locks."""

import itertools
import json
import os
import re
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from reachjax.util import files as io


def test_atomic_json_is_strict_and_readable_by_others(tmp_path):
    old = os.umask(0o022)
    try:
        path = io.atomic_write_json(tmp_path / "sub" / "r.json", {"a": np.float32(1.5), "b": float("nan"),
                                                                  "c": (1, np.int64(2))})
    finally:
        os.umask(old)
    assert json.loads(path.read_text()) == {"a": 1.5, "b": None, "c": [1, 2]}
    assert path.stat().st_mode & 0o777 == 0o644


def test_failed_write_leaves_old_file_and_no_temporary(tmp_path):
    path = io.atomic_write_bytes(tmp_path / "x.bin", b"old")

    def boom(f):
        f.write(b"partial")
        raise RuntimeError("killed")

    with pytest.raises(RuntimeError):
        io._atomic_write(path, boom)
    assert path.read_bytes() == b"old" and os.listdir(tmp_path) == ["x.bin"]


WORKER = Path(__file__).resolve().parents[1] / "io_worker.py"


def _race(folder: Path, logs: Path, rounds: int) -> list[tuple[int, int, int]]:
    procs = [subprocess.Popen([sys.executable, str(WORKER), "race", str(folder), str(logs / f"w-{i}.log"),
                               str(rounds)]) for i in range(6)]
    deadline = time.time() + 60
    while len(list(logs.glob("*.ready"))) < 6 and time.time() < deadline:
        time.sleep(0.01)
    (logs / "go").write_text(f"{time.time() + 0.05}\n")  # all six are waiting: start together
    assert [p.wait(timeout=60) for p in procs] == [0] * 6
    lines = [line.split() for log in sorted(logs.glob("w-*.log")) for line in log.read_text().splitlines()]
    assert not [line for line in lines if line[1] == "overlap"], "two processes held the lock at once"
    return sorted((int(e), int(x), int(r)) for r, e, x in lines)


def test_six_processes_racing_for_one_lock_hold_it_one_at_a_time(tmp_path):
    folder, logs = tmp_path / "run", tmp_path / "logs"
    folder.mkdir()
    logs.mkdir()
    rounds = 20
    holds = _race(folder, logs, rounds)
    for (_, exit_a, _), (enter_b, _, _) in itertools.pairwise(holds):
        assert enter_b >= exit_a, "two processes held the lock at once"
    per_round = {r for _, _, r in holds}
    assert per_round == set(range(rounds)), "every round (fresh and stale lock) is taken by someone"
    assert len(holds) > rounds  # contended: the lock changed hands within rounds
    assert not (folder / ".lock").exists()


def test_a_lock_left_by_a_killed_process_is_taken_over(tmp_path):
    folder = tmp_path / "run"
    holder = subprocess.Popen([sys.executable, str(WORKER), "hold", str(folder)], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "locked"
        with pytest.raises(io.DirectoryLocked, match=rf"held by pid {holder.pid} on host "
                                                     rf"{re.escape(socket.gethostname())} since 20\d\d-"):
            with io.directory_lock(folder):
                pass
    finally:
        holder.kill()  # SIGKILL: no exit handler runs, the lock file stays behind
        holder.wait()
    assert (folder / ".lock").exists()
    with io.directory_lock(folder):
        assert json.loads((folder / ".lock").read_text())["pid"] == os.getpid()
    assert not (folder / ".lock").exists()


def test_a_lock_on_a_file_is_a_clear_error(tmp_path):
    (tmp_path / "f").write_text("x")
    with pytest.raises(ValueError, match="exists and is not a directory"):
        with io.directory_lock(tmp_path / "f"):
            pass
