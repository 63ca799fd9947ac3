"""Files written so that nothing is lost: atomic writes, the strict JSON encoder, output
checks, the outputs manifest and directory locks.

NaN policy: JSON has no NaN or infinity, so ``to_json`` writes both as ``null`` and
every JSON file of the project is strict (``allow_nan=False``). Keys keep their order.
"""

from __future__ import annotations

import fcntl
import json
import os
import socket
import tempfile
import time
from pathlib import Path

import numpy as np


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _atomic_write(path, write) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        os.fchmod(fd, 0o666 & ~_umask())  # mkstemp makes 0600; give results the usual mode
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException as err:
        if os.path.exists(tmp):
            os.unlink(tmp)
        if isinstance(err, OSError) and err.errno is not None and err.filename is None:  # name the file
            raise OSError(err.errno, err.strerror, str(path)) from err
        raise
    return path


def atomic_write_bytes(path, data: bytes) -> Path:
    """Write ``data`` to ``path`` via a temporary file in the same folder and ``os.replace``."""
    return _atomic_write(path, lambda f: f.write(data))


def atomic_save_npz(path, **arrays) -> Path:
    """Write ``arrays`` to ``path`` (npz) via a temporary file and ``os.replace``."""
    return _atomic_write(path, lambda f: np.savez(f, **arrays))


def atomic_write_json(path, data) -> Path:
    """Write ``data`` as indented, strict JSON to ``path`` atomically (NaN/inf -> null)."""
    text = json.dumps(to_json(data), indent=2, allow_nan=False) + "\n"
    return atomic_write_bytes(path, text.encode())


def to_json(obj):
    """Plain-JSON copy of ``obj``: numpy and JAX arrays to Python, tuples to lists, NaN and inf to None."""
    if isinstance(obj, dict):
        return {str(k): to_json(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_json(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return to_json(obj.tolist())
    if hasattr(obj, "__array__") and hasattr(obj, "dtype") and hasattr(obj, "shape"):  # a JAX array
        return to_json(np.asarray(obj).tolist())
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not np.isfinite(obj):
        return None
    if obj is None or isinstance(obj, (bool, int, float, str)):
        return obj
    raise TypeError(f"cannot serialise {type(obj).__name__} to JSON")


#: The file in an output directory that lists what reachjax wrote there.
MANIFEST = ".reachjax-outputs.json"


def record_outputs(directory, paths) -> Path:
    """Add ``paths`` (files reachjax wrote in ``directory``) to the directory's manifest."""
    directory = Path(directory)
    manifest = directory / MANIFEST
    names = set(_manifest_names(manifest))
    names.update(str(Path(p).resolve().relative_to(directory.resolve())) for p in paths)
    return atomic_write_json(manifest, {"written_by": "reachjax", "files": sorted(names)})


def _manifest_names(manifest: Path) -> list[str]:
    if not manifest.is_file():
        return []
    try:
        data = json.loads(manifest.read_text())
        return [str(n) for n in data["files"] if isinstance(n, str)]
    except (json.JSONDecodeError, KeyError, TypeError, UnicodeDecodeError):
        return []


def remove_recorded_outputs(directory, known=()) -> list[Path]:
    """Delete exactly the files the manifest of ``directory`` lists, and the ``known`` names
    (reachjax's own file names, for directories written before manifests), then the manifest;
    never any other file. Names that would leave the directory are ignored. Returns the paths
    removed."""
    directory = Path(directory)
    root = directory.resolve()
    removed = []
    for name in {*_manifest_names(directory / MANIFEST), *known}:
        path = (directory / name)
        if not path.resolve().is_relative_to(root) or path.is_symlink() or not path.is_file():
            continue
        path.unlink()
        removed.append(path)
    (directory / MANIFEST).unlink(missing_ok=True)
    return removed


class DirectoryLocked(ValueError):
    """Another live process holds the lock of a run directory."""


class directory_lock:
    """``with directory_lock(path):`` refuses a second concurrent run into one directory.

    Holds an exclusive ``fcntl.flock`` on ``path/.lock``, which records the holder's PID, host
    and start time for the refusal message. The kernel releases the lock when its holder exits
    or is killed, so a lock file left by a killed run is simply taken over. The file is removed
    on exit. (``flock`` excludes processes of one host; on a network file system, runs on two
    hosts may not exclude each other.)
    """

    def __init__(self, path):
        self.path = Path(path) / ".lock"
        self._fd = None

    def __enter__(self):
        folder = self.path.parent
        if folder.exists() and not folder.is_dir():
            raise ValueError(f"{folder} exists and is not a directory")
        folder.mkdir(parents=True, exist_ok=True)
        while True:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                holder = _lock_record(fd)
                os.close(fd)
                raise DirectoryLocked(f"{folder} is in use by another run ({holder}); wait for it or choose "
                                      "another output directory") from None
            except BaseException:
                os.close(fd)
                raise
            if _same_file(fd, self.path):
                break
            os.close(fd)  # its holder removed that file after we opened it: lock the new one
        record = {"pid": os.getpid(), "host": socket.gethostname(),
                  "since": time.strftime("%Y-%m-%d %H:%M:%S %z")}
        os.ftruncate(fd, 0)
        os.pwrite(fd, json.dumps(record).encode(), 0)
        self._fd = fd
        return self

    def __exit__(self, *exc):
        fd, self._fd = self._fd, None
        if fd is None:
            return
        try:
            if _same_file(fd, self.path):
                self.path.unlink()  # still locked: a waiter on this file retries on a new one
        finally:
            os.close(fd)  # releases the lock


def _same_file(fd: int, path: Path) -> bool:
    try:
        st = os.stat(path)
    except FileNotFoundError:
        return False
    own = os.fstat(fd)
    return (st.st_dev, st.st_ino) == (own.st_dev, own.st_ino)


def _lock_record(fd: int) -> str:
    """``held by pid P on host H since T`` from a lock file's record."""
    try:
        record = json.loads(os.pread(fd, 4096, 0))
        return f"held by pid {int(record['pid'])} on host {record['host']} since {record['since']}"
    except (OSError, ValueError, KeyError, TypeError):
        return "held by a process that has not recorded itself yet"


def check_output_file(path, *, inputs=(), name: str = "--out") -> Path:
    """Refuse an output file that would destroy something, BEFORE any computation.

    Refused: an existing path that is not a regular file (a directory, a device), a
    symbolic link, a path that is one of ``inputs``, and a folder that cannot be written.
    Missing parent folders are created.
    """
    path = Path(path)
    if path.is_symlink():
        raise ValueError(f"{name} {path} is a symbolic link; give the real path")
    if path.exists() and not path.is_file():
        raise ValueError(f"{name} {path} exists and is not a regular file")
    for given in inputs:
        if given is not None and Path(given).exists() and path.exists() and os.path.samefile(path, given):
            raise ValueError(f"{name} {path} is also an input ({given}); choose another output path")
    _check_writable(path.parent, name)
    return path


def check_output_dir(path, *, resume: bool = False, force: bool = False, name: str = "--out") -> Path:
    """Refuse an output directory that is not one, is not writable, or already holds results
    (unless ``resume`` or ``force``), BEFORE any computation."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise ValueError(f"{name} {path} exists and is not a directory")
    if path.is_dir() and any(p.name != ".lock" for p in path.iterdir()) and not (resume or force):
        raise ValueError(f"{name} {path} already holds results; pass --resume to continue that run "
                         "or --force to replace it")
    _check_writable(path, name)
    return path


def _check_writable(folder: Path, name: str) -> None:
    try:
        folder.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=folder, prefix=".write-test.")
        os.close(fd)
        os.unlink(tmp)
    except OSError as err:
        raise ValueError(f"{name}: cannot write into {folder} ({err.strerror or err})") from None
