"""Bounded, strict reading of untrusted files: JSON objects and lines, ``.npz`` archives with
size and ratio limits, and input states checked for shape and finiteness."""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np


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
