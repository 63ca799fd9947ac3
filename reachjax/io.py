"""Plumbing with one home each: atomic file writes, the JSON encoder, input states, versions.

NaN policy: JSON has no NaN or infinity, so ``to_json`` writes both as ``null`` and
every JSON file of the project is strict (``allow_nan=False``). Keys keep their order.
"""

from __future__ import annotations

import fcntl
import json
import math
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
    """Plain-JSON copy of ``obj``: numpy to Python, tuples to lists, NaN and inf to None."""
    if isinstance(obj, dict):
        return {str(k): to_json(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_json(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return to_json(obj.tolist())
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


def read_json_object(path, *, what: str = "JSON file") -> dict:
    """The JSON object in ``path``, strictly: ``NaN`` / ``Infinity`` tokens, a top level that is
    not an object, nesting too deep to parse and text that is not UTF-8 are ValueErrors
    naming the file."""
    path = Path(path)

    def refuse(token):
        raise _JsonToken(token)

    try:
        data = json.loads(path.read_bytes().decode("utf-8"), parse_constant=refuse)
    except _JsonToken as err:
        raise ValueError(f"{what} {path} holds the token {err}, which is not JSON (reachjax writes null "
                         "for a non-finite number)") from None
    except UnicodeDecodeError as err:
        raise ValueError(f"{what} {path} is not UTF-8 text ({err.reason} at byte {err.start})") from None
    except json.JSONDecodeError as err:
        raise ValueError(f"{what} {path} is not valid JSON ({err})") from None
    except RecursionError:
        raise ValueError(f"{what} {path} nests too deeply to be read") from None
    if not isinstance(data, dict):
        raise ValueError(f"{what} {path} must hold a JSON object at the top level, not a {type(data).__name__}")
    return data


class _JsonToken(ValueError):
    """``NaN``, ``Infinity`` or ``-Infinity`` in a file read as strict JSON."""


def read_jsonl(path) -> list[dict]:
    """Records of a JSON-lines file; a torn last line (killed writer) is dropped."""
    path = Path(path)
    if not path.is_file():
        return []
    records = []
    for line in path.read_text().splitlines():
        try:
            records.append(json.loads(line))
        except json.JSONDecodeError:
            break
    return records


def package_versions() -> dict:
    """Python and package versions, recorded with every run and result."""
    import sys
    from importlib import metadata

    out: dict[str, str | None] = {"python": sys.version.split()[0]}
    for name in ("reachjax", "jax", "jaxlib", "flax", "optax", "diffrax", "numpy", "scipy", "orbax-checkpoint"):
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = None
    return out


def fingerprint(*parts) -> str:
    """A SHA-256 hex digest of JSON-able ``parts`` and array pytrees (numpy / JAX leaves by
    dtype, shape and bytes, with the tree structure): equal content, equal fingerprint."""
    import hashlib

    import jax

    digest = hashlib.sha256()
    for part in parts:
        leaves, treedef = jax.tree.flatten(part)
        if leaves and all(hasattr(leaf, "dtype") for leaf in leaves):
            digest.update(str(treedef).encode())
            for leaf in leaves:
                arr = np.ascontiguousarray(np.asarray(leaf))
                digest.update(f"{arr.dtype.str}{arr.shape}".encode())
                digest.update(arr.tobytes())
        else:
            digest.update(json.dumps(to_json(part), sort_keys=True).encode())
    return digest.hexdigest()


class UnfingerprintableError(ValueError):
    """A function's closure or globals hold a value whose content cannot be hashed."""


def code_fingerprint(fn, name: str = "fn") -> str:
    """SHA-256 of what a Python function computes with: its bytecode, constants, the names it
    reads, its default arguments, closure values and the globals it reads (recursively for
    functions, ``functools.partial``, jitted functions, frozen dataclasses and callable
    objects). A change to any of them changes the digest; an address-bearing object whose
    content is unknown raises ``UnfingerprintableError`` naming ``name`` (pass an explicit
    ``cache_key`` then)."""
    import hashlib

    digest = hashlib.sha256()
    _feed_object(digest, fn, name, set(), 0)
    return digest.hexdigest()


def _feed_code(digest, code, name, seen, depth):
    import types

    digest.update(code.co_code)
    digest.update(repr(code.co_names).encode())
    digest.update(repr(code.co_varnames).encode())
    for const in code.co_consts:
        if isinstance(const, types.CodeType):
            _feed_code(digest, const, name, seen, depth + 1)
        elif isinstance(const, frozenset):  # set literals: their repr order varies with the hash seed
            digest.update(repr(sorted(map(repr, const))).encode())
        else:
            digest.update(repr(const).encode())


def _feed_function(digest, fn, name, seen, depth):
    import builtins
    import types

    _feed_code(digest, fn.__code__, name, seen, depth)
    for default in (fn.__defaults__ or ()) + tuple((fn.__kwdefaults__ or {}).items()):
        _feed_object(digest, default, name, seen, depth + 1)
    for cell in fn.__closure__ or ():
        try:
            contents = cell.cell_contents
        except ValueError:  # an empty cell
            contents = None
        _feed_object(digest, contents, name, seen, depth + 1)
    names = set(fn.__code__.co_names)
    for const in fn.__code__.co_consts:  # names read by nested functions and comprehensions
        if isinstance(const, types.CodeType):
            names.update(const.co_names)
    for global_name in sorted(names):
        if global_name in fn.__globals__:
            value = fn.__globals__[global_name]
            digest.update(global_name.encode())
            _feed_object(digest, value, name, seen, depth + 1)
        elif not hasattr(builtins, global_name):
            digest.update(f"attr:{global_name}".encode())


def _feed_object(digest, obj, name, seen, depth):
    import dataclasses
    import functools
    import types

    if depth > 24:
        raise UnfingerprintableError(f"{name} nests too deeply to fingerprint; pass cache_key=")
    if obj is None or isinstance(obj, (bool, int, float, complex, str, bytes)):
        digest.update(f"{type(obj).__name__}:{obj!r}".encode())
        return
    if isinstance(obj, types.ModuleType):
        digest.update(f"module:{obj.__name__}:{getattr(obj, '__version__', '')}".encode())
        return
    if isinstance(obj, (np.ndarray, np.generic)) or (type(obj).__module__.startswith(("jax", "jaxlib"))
            and hasattr(obj, "dtype") and hasattr(obj, "shape")):
        arr = np.ascontiguousarray(np.asarray(obj))
        digest.update(f"array:{arr.dtype.str}{arr.shape}".encode())
        digest.update(arr.tobytes())
        return
    key = id(obj)
    if key in seen:  # recursion (a function that reads itself)
        digest.update(b"seen")
        return
    seen.add(key)
    if isinstance(obj, (tuple, list, frozenset, set)):
        items = sorted(obj, key=repr) if isinstance(obj, (set, frozenset)) else obj
        digest.update(f"{type(obj).__name__}:{len(items)}".encode())
        for item in items:
            _feed_object(digest, item, name, seen, depth + 1)
    elif isinstance(obj, dict):
        for k in sorted(obj, key=repr):
            digest.update(repr(k).encode())
            _feed_object(digest, obj[k], name, seen, depth + 1)
    elif isinstance(obj, functools.partial):
        _feed_object(digest, (obj.func, obj.args, obj.keywords), name, seen, depth + 1)
    elif isinstance(obj, types.MethodType):
        _feed_object(digest, (obj.__func__, obj.__self__), name, seen, depth + 1)
    elif isinstance(obj, types.FunctionType):
        digest.update(f"function:{obj.__module__}.{obj.__qualname__}".encode())
        _feed_function(digest, obj, name, seen, depth)
    elif isinstance(obj, types.BuiltinFunctionType) or isinstance(obj, type):
        digest.update(f"named:{getattr(obj, '__module__', '')}.{getattr(obj, '__qualname__', repr(obj))}".encode())
    elif hasattr(obj, "__wrapped__"):  # jax.jit, functools.wraps
        _feed_object(digest, obj.__wrapped__, name, seen, depth + 1)
    elif dataclasses.is_dataclass(obj):
        cls = type(obj)
        digest.update(f"dataclass:{cls.__module__}.{cls.__qualname__}".encode())
        for field in dataclasses.fields(obj):
            digest.update(field.name.encode())
            _feed_object(digest, getattr(obj, field.name), name, seen, depth + 1)
        for method in ("__call__", "value", "policy"):
            if callable(getattr(cls, method, None)) and isinstance(getattr(cls, method), types.FunctionType):
                _feed_function(digest, getattr(cls, method), name, seen, depth + 1)
    elif callable(obj) and isinstance(getattr(type(obj), "__call__", None), types.FunctionType):  # noqa: B004 (fetches the method)
        cls = type(obj)
        digest.update(f"callable:{cls.__module__}.{cls.__qualname__}".encode())
        _feed_function(digest, cls.__call__, name, seen, depth + 1)
        _feed_object(digest, vars(obj), name, seen, depth + 1)
    else:
        text = repr(obj)
        if " at 0x" in text or " object at " in text:
            raise UnfingerprintableError(
                f"{name} reads a {type(obj).__name__} whose content cannot be fingerprinted; give the value "
                "function an explicit cache_key= naming its code, or do not pass cache_dir")
        digest.update(f"{type(obj).__qualname__}:{text}".encode())


def validate_states(states, state_dim: int, name: str = "states") -> np.ndarray:
    """Return ``states`` as a float32 ``(n, state_dim)`` array or raise a clear ValueError."""
    arr = np.asarray(states)
    if arr.ndim != 2 or arr.shape[1] != state_dim:
        raise ValueError(
            f"{name} must have shape (n, {state_dim}) for this system; got shape {arr.shape}")
    if np.iscomplexobj(arr) or not np.issubdtype(arr.dtype, np.number) or arr.dtype == bool:
        raise ValueError(f"{name} must be real numbers; got dtype {arr.dtype}")
    bad = ~np.isfinite(arr).all(axis=1)
    if bad.any():
        rows = np.flatnonzero(bad)[:5].tolist()
        raise ValueError(f"{name} holds NaN or inf in {int(bad.sum())} rows (first: {rows})")
    big = (np.abs(arr) > np.finfo(np.float32).max).any(axis=1)
    if big.any():
        rows = np.flatnonzero(big)[:5].tolist()
        raise ValueError(f"{name} overflows float32 (|x| > 3.4e38) in {int(big.sum())} rows (first: {rows})")
    return arr.astype(np.float32, copy=False)


#: Limits on an untrusted ``.npz`` (``load_npz``), checked on the zip directory, the file's
#: size and every array's ``.npy`` header before anything is decompressed. Raise them with
#: ``load_npz(..., max_bytes=, max_ratio=)``.
MAX_NPZ_BYTES = 2 << 30           # all arrays of one file together, decompressed
MAX_NPZ_RATIO = 100               # decompressed bytes per byte of file ...
NPZ_RATIO_FREE_BYTES = 16 << 20   # ... once the arrays exceed this


class _NpzRefused(ValueError):
    """A well-formed ``.npz`` beyond a limit."""


def load_npz(path, required=(), *, what: str = "npz file", max_bytes: int = MAX_NPZ_BYTES,
             max_ratio: float = MAX_NPZ_RATIO) -> dict:
    """The arrays of an ``.npz`` file (no pickles), or a clear ValueError: missing, not an npz
    (a ``.npy``, an empty or a garbage file), lacking one of ``required``, or inflating beyond
    ``max_bytes`` (or ``max_ratio`` times the file's size, past ``NPZ_RATIO_FREE_BYTES``),
    refused before decompressing."""
    import struct
    import zipfile
    import zlib

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{what} {path} does not exist")
    try:
        with open(path, "rb") as fh:
            if fh.read(6) == b"\x93NUMPY":
                raise ValueError("it holds a single array (.npy), not named arrays")
            fh.seek(0)
            with zipfile.ZipFile(fh) as archive:
                members = _npz_members(archive, os.fstat(fh.fileno()).st_size, max_bytes, max_ratio)
                arrays = {}
                for name, info in members:
                    with archive.open(info) as f:
                        arrays[name] = np.lib.format.read_array(f, allow_pickle=False)
    except _NpzRefused as err:
        raise ValueError(f"{what} {path} {err}") from None
    except (OSError, ValueError, EOFError, KeyError, NotImplementedError, RuntimeError, struct.error,
            zipfile.BadZipFile, zlib.error) as err:
        reason = "pickled objects are refused" if "allow_pickle" in str(err) else str(err) or type(err).__name__
        raise ValueError(f"{what} {path} is not a readable .npz file ({reason})") from None
    missing = [name for name in required if name not in arrays]
    if missing:
        raise ValueError(f"{what} {path} has no {missing} array(s) (found {sorted(arrays)})")
    return arrays


def _npz_members(archive, file_bytes: int, max_bytes: int, max_ratio: float) -> list:
    """``(name, ZipInfo)`` of each array, after checking the limits from the zip directory (whose
    sizes bound what ``zipfile`` inflates) and each ``.npy`` header (which sizes numpy's buffer)."""
    members, total = [], 0
    for info in archive.infolist():
        if not info.filename.endswith(".npy"):
            raise ValueError(f"member {info.filename!r} is not a .npy array")
        total += info.file_size
    if total > max_bytes:
        raise _NpzRefused(f"holds arrays of {total:,} bytes, beyond the limit of {max_bytes:,} bytes; "
                          "refused before decompressing")
    if total > NPZ_RATIO_FREE_BYTES and total > max_ratio * file_bytes:
        raise _NpzRefused(f"would inflate to {total:,} bytes from {file_bytes:,} ({total / file_bytes:,.0f}-fold; "
                          f"limit {max_ratio:g}-fold beyond {NPZ_RATIO_FREE_BYTES:,} bytes); refused before "
                          "decompressing")
    for info in archive.infolist():
        name = info.filename[:-4]
        with archive.open(info) as f:
            version = np.lib.format.read_magic(f)
            read_header = np.lib.format.read_array_header_1_0 if version == (1, 0) else \
                np.lib.format.read_array_header_2_0  # 3.0 differs from 2.0 only in the text's encoding
            shape, _, dtype = read_header(f)
            offset = f.tell()
        if dtype.hasobject:
            raise ValueError(f"array {name!r} holds Python objects: pickled objects are refused")
        nbytes = math.prod(shape) * dtype.itemsize
        if offset + nbytes > info.file_size:
            raise ValueError(f"array {name!r} declares shape {shape} ({nbytes:,} bytes) but its member holds "
                             f"{info.file_size - offset:,}")
        members.append((name, info))
    return members


def load_states(path, state_dim: int) -> np.ndarray:
    """``(n, state_dim)`` float32 states from the ``states`` entry of an npz file."""
    states = load_npz(path, ("states",), what="--states file")["states"]
    return validate_states(states, state_dim, name=f"'states' in {path}")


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
