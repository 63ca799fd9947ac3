"""Atomic writers: whole files or nothing, usual permissions, strict JSON."""

import itertools
import json
import os
import re
import socket
import subprocess
import sys
import time
import zipfile
from io import BytesIO
from pathlib import Path

import numpy as np
import pytest

from reachjax.util import files as io
from reachjax.util import safe_load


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


# ---------------------------------------------------------------------------- directory lock

WORKER = Path(__file__).with_name("io_worker.py")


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


# ---------------------------------------------------------------------------- untrusted .npz


def _deflate_bomb(path: Path, chunks: int = 96, chunk: int = 16 << 20) -> int:
    """A valid ``.npz`` whose one float32 array of ``chunks * chunk`` zero bytes (1.6 GB by
    default) is stored as about 1.6 MB of deflate data; returns the inflated size."""
    import struct
    import zlib

    nbytes = chunks * chunk
    header = BytesIO()
    np.lib.format.write_array_header_1_0(header, {"descr": "<f4", "fortran_order": False, "shape": (nbytes // 4,)})
    head = header.getvalue()
    zeros = bytes(chunk)
    first, block = zlib.compressobj(9, zlib.DEFLATED, -15), zlib.compressobj(9, zlib.DEFLATED, -15)
    data = first.compress(head) + first.flush(zlib.Z_FULL_FLUSH)
    repeat = block.compress(zeros) + block.flush(zlib.Z_FULL_FLUSH)  # self-contained: can be repeated
    data += repeat * chunks + zlib.compressobj(9, zlib.DEFLATED, -15).flush()
    crc = zlib.crc32(head)
    for _ in range(chunks):
        crc = zlib.crc32(zeros, crc)
    name, size = b"states.npy", len(head) + nbytes
    local = struct.pack("<4s5H3L2H", b"PK\x03\x04", 20, 0, 8, 0, 33, crc, len(data), size, len(name), 0)
    central = struct.pack("<4s6H3L5H2L", b"PK\x01\x02", 20, 20, 0, 8, 0, 33, crc, len(data), size, len(name),
                          0, 0, 0, 0, 0, 0)
    end = struct.pack("<4s4H2LH", b"PK\x05\x06", 0, 0, 1, 1, len(central) + len(name),
                      len(local) + len(name) + len(data), 0)
    path.write_bytes(local + name + data + central + name + end)
    return size


def test_an_npz_inflating_to_1_6_gb_is_refused_with_bounded_memory(tmp_path):
    bomb = tmp_path / "bomb.npz"
    size = _deflate_bomb(bomb)
    assert size > 1.6e9 and bomb.stat().st_size < 2e6
    out = subprocess.run([sys.executable, str(WORKER), "load", str(bomb)], capture_output=True, text=True,
                         timeout=60, check=True).stdout.splitlines()
    peak_mb = int(out[-1]) / 1024
    assert peak_mb < 300, f"loading peaked at {peak_mb:.0f} MB"
    assert out[0].startswith(f"refused: npz file {bomb} would inflate to {size:,} bytes"), out
    assert "limit 100-fold" in out[0]
    with pytest.raises(ValueError, match="refused before decompressing"):
        safe_load.load_npz(bomb, what="--states file")


def test_npz_size_limits_and_lying_headers(tmp_path):
    np.savez(tmp_path / "big.npz", states=np.ones((300_000, 3), np.float32))  # 3.6 MB, stored
    assert safe_load.load_npz(tmp_path / "big.npz")["states"].shape == (300_000, 3)
    with pytest.raises(ValueError, match=r"big.npz holds arrays of 3,600,\d+ bytes, beyond the limit of "
                                         r"1,000,000 bytes"):
        safe_load.load_npz(tmp_path / "big.npz", max_bytes=1_000_000)
    np.savez_compressed(tmp_path / "small.npz", flags=np.zeros(1_000_000, bool))  # 1000-fold, but only 1 MB
    assert safe_load.load_npz(tmp_path / "small.npz")["flags"].shape == (1_000_000,)
    lying = tmp_path / "lying.npz"  # a header claiming 4 GB in a member of a few bytes
    with zipfile.ZipFile(lying, "w") as zf:
        header = BytesIO()
        np.lib.format.write_array_header_1_0(header, {"descr": "<f4", "fortran_order": False,
                                                      "shape": (10 ** 9,)})
        zf.writestr("states.npy", header.getvalue() + b"\0" * 8)
    with pytest.raises(ValueError, match=r"lying.npz is not a readable .npz file \(array 'states' declares "
                                         r"shape \(1000000000,\) \(4,000,000,000 bytes\)"):
        safe_load.load_npz(lying)
    with zipfile.ZipFile(tmp_path / "other.npz", "w") as zf:
        zf.writestr("notes.txt", b"hello")
    with pytest.raises(ValueError, match=r"member 'notes.txt' is not a .npy array"):
        safe_load.load_npz(tmp_path / "other.npz")


def test_every_loader_of_npz_input_bounds_it(tmp_path):
    from reachjax.certificates.files import load_verification
    from reachjax.grid.solve import load_ground_truth
    from reachjax.search.pairwise import load_pairwise_brt
    from reachjax.training.refit import _load_labels

    bomb = tmp_path / "samples.npz"
    _deflate_bomb(bomb, chunks=2)  # 32 MiB of zeros in 33 KB
    schema1 = Path(__file__).parent / "data" / "schema1" / "results.json"
    (tmp_path / "results.json").write_text(schema1.read_text())  # a valid results file beside the bomb
    loaders = {"--states file": lambda p: safe_load.load_states(p, 3), "ground-truth file": load_ground_truth,
               "pairwise BRT file": load_pairwise_brt, "cost labels file": lambda p: _load_labels(p, {}),
               "samples file": lambda p: load_verification(p.parent)}
    for what, load in loaders.items():
        with pytest.raises(ValueError, match=f"{what} {re.escape(str(bomb))} would inflate to 33,554,560 bytes"):
            load(bomb)
