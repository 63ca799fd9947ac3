"""Worker processes for tests/util/test_files.py and tests/util/test_safe_load.py, loading only
``reachjax/util/files.py`` and ``reachjax/util/safe_load.py`` (no JAX: starts fast, small memory
baseline).

``python tests/io_worker.py race FOLDER LOG ROUNDS``: touch ``LOG.ready``, wait for ``go``
beside ``LOG`` (a wall-clock START), then at ``START + r * PERIOD`` take
``directory_lock(FOLDER)`` as often as possible for ``WINDOW`` seconds; inside, create
``FOLDER/inside`` exclusively (an overlap fails that) and append ``round enter exit``
(monotonic ns) to ``LOG``, or ``round overlap``. Odd rounds begin on a stale lock file.
``hold FOLDER``: take the lock, print ``locked``, sleep until killed.
``load FILE.npz``: ``load_npz`` it; print the error (or ``loaded``) and the peak RSS in KiB
(``ru_maxrss``) of the loading process.
"""

from __future__ import annotations

import importlib.util
import os
import random
import resource
import sys
import time
import types
from pathlib import Path

PERIOD, WINDOW = 0.08, 0.05


def _load_alone(name: str):
    path = Path(__file__).resolve().parents[1] / "reachjax" / "util" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(f"reachjax_{name}_alone", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def load_io():
    """The lock (``files``) and the bounded ``.npz`` reader (``safe_load``), loaded on their own."""
    files, safe_load = _load_alone("files"), _load_alone("safe_load")
    return types.SimpleNamespace(directory_lock=files.directory_lock, DirectoryLocked=files.DirectoryLocked,
                                 load_npz=safe_load.load_npz)


def race(io, folder: Path, log: Path, rounds: int) -> None:
    rng = random.Random(os.getpid())
    Path(f"{log}.ready").touch()
    go = log.parent / "go"
    while not go.is_file() or not go.read_text().endswith("\n"):
        time.sleep(0.005)
    start = float(go.read_text())
    with open(log, "a") as out:
        for r in range(rounds):
            begin = start + r * PERIOD
            if r % 2 and log.name.endswith("-0.log"):  # worker 0 leaves a stale lock (a dead PID) first
                time.sleep(max(0.0, begin - 0.01 - time.time()))
                (folder / ".lock").write_text("999999999")
            time.sleep(max(0.0, begin - time.time()))
            while time.time() < begin + WINDOW:
                try:
                    with io.directory_lock(folder):
                        enter = time.monotonic_ns()
                        try:
                            fd = os.open(folder / "inside", os.O_CREAT | os.O_EXCL | os.O_WRONLY)
                        except FileExistsError:
                            out.write(f"{r} overlap\n")
                            continue
                        time.sleep(0.001)
                        os.close(fd)
                        os.unlink(folder / "inside")
                        out.write(f"{r} {enter} {time.monotonic_ns()}\n")
                except io.DirectoryLocked:
                    time.sleep(rng.random() * 0.001)


def main(argv) -> int:
    io = load_io()
    if argv[0] == "race":
        race(io, Path(argv[1]), Path(argv[2]), int(argv[3]))
    elif argv[0] == "hold":
        lock = io.directory_lock(argv[1])
        lock.__enter__()
        print("locked", flush=True)
        time.sleep(600)
    elif argv[0] == "load":  # measured in a child of this small process: Linux keeps the peak RSS
        import subprocess  # of the forked parent's memory (here pytest's, with JAX) across exec

        return subprocess.run([sys.executable, __file__, "load-here", argv[1]]).returncode
    elif argv[0] == "load-here":
        try:
            io.load_npz(argv[1])
            print("loaded")
        except ValueError as err:
            print(f"refused: {err}")
        print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
