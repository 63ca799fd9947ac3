"""Read DeepReach (PyTorch) SIREN checkpoints without torch and without executing code.

A ``.pth`` file from ``torch.save`` is a zip: ``<prefix>/data.pkl`` (a pickle of the state
dict), ``<prefix>/data/<key>`` (raw little-endian storages) and ``<prefix>/version``. The
pickle is read by a restricted unpickler: it resolves only a fixed list of globals to
local stand-ins, so a checkpoint is treated as data, never as code.
"""

from __future__ import annotations

import io
import pickle
import re
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["CheckpointError", "load_deepreach_params", "load_state_dict", "siren_params_from_state_dict"]

#: Limits on an untrusted checkpoint, checked before any allocation (each refusal names its limit).
MAX_PICKLE_BYTES = 64 << 20            # data.pkl, decompressed
MAX_STORAGE_BYTES = 256 << 20          # one storage, decompressed
MAX_TOTAL_STORAGE_BYTES = 1 << 30      # all storages together
#: Tensors may hold at most this many elements more than the storages present (views that
#: overlap or repeat, as stride 0 does, cannot make a small file expand in memory).
TENSOR_ELEMENT_SLACK = 1 << 20


class CheckpointError(ValueError):
    """A checkpoint is malformed, unsupported, unsafe, or does not fit the network."""


class _Frozen:
    """Base of the stand-ins: pickle BUILD (``__setstate__``) on them is refused."""

    __slots__ = ()

    def __setstate__(self, state):
        raise CheckpointError(f"refuses to BUILD (set state on) {self!r}")


class _Storage(_Frozen):
    """Stand-in for ``torch.<X>Storage``: only carries the numpy dtype of the raw bytes."""

    __slots__ = ("dtype", "name")

    def __init__(self, name: str, dtype: str):
        self.name, self.dtype = name, np.dtype(dtype)

    def __repr__(self):
        return f"torch.{self.name}"


class _StorageData(_Frozen):
    """A storage read from the zip: ``array`` is its flat (numel,) contents."""

    __slots__ = ("array",)

    def __init__(self, array: np.ndarray):
        self.array = array

    def __repr__(self):
        return f"<storage of {self.array.size} {self.array.dtype}>"


class _Function(_Frozen):
    """Stand-in for an allowed torch function (immutable wrapper around a local one)."""

    __slots__ = ("fn",)

    def __init__(self, fn):
        self.fn = fn

    def __call__(self, *args):
        return self.fn(*args)

    def __repr__(self):
        return f"<stand-in {self.fn.__name__}>"


# bfloat16 has no numpy dtype: read as uint16 bits, widen to float32 afterwards.
_STORAGES = {n: _Storage(n, d) for n, d in {
    "FloatStorage": "f4", "DoubleStorage": "f8", "HalfStorage": "f2", "BFloat16Storage": "u2",
    "LongStorage": "i8", "IntStorage": "i4", "ShortStorage": "i2", "CharStorage": "i1",
    "ByteStorage": "u1", "BoolStorage": "?"}.items()}


class _OrderedDict(dict):
    """Stand-in for ``collections.OrderedDict``; the ``_metadata`` BUILD state is ignored."""

    __slots__ = ()

    def __setstate__(self, state):
        pass


def _as_int_tuple(x, what):
    if isinstance(x, int) and not isinstance(x, bool):
        x = (x,)
    if not isinstance(x, tuple) or not all(isinstance(v, int) and not isinstance(v, bool) and v >= 0 for v in x):
        raise CheckpointError(f"tensor {what} must be a tuple of non-negative ints, got {x!r}")
    return x


def _rebuild_tensor_v2(storage, storage_offset, size, stride, *_ignored):
    """(flat storage array (numel,), offset, size, stride) -> contiguous array of shape ``size``."""
    if not isinstance(storage, _StorageData):
        raise CheckpointError(f"tensor storage is not a storage record: {type(storage).__name__}")
    storage = storage.array
    (offset,) = _as_int_tuple(storage_offset, "storage_offset")
    size, stride = _as_int_tuple(size, "size"), _as_int_tuple(stride, "stride")
    if len(size) != len(stride):
        raise CheckpointError(f"tensor size {size} and stride {stride} differ in length")
    if 0 in size:
        out = np.zeros(size, dtype=storage.dtype)
    else:
        last = offset + sum((n - 1) * s for n, s in zip(size, stride, strict=True))
        if last >= storage.size:
            raise CheckpointError(f"tensor (offset {offset}, size {size}, stride {stride}) reads element "
                                  f"{last} past the end of a storage of {storage.size} elements")
        view = np.lib.stride_tricks.as_strided(storage[offset:], shape=size,
                                               strides=[s * storage.itemsize for s in stride], writeable=False)
        out = np.array(view, order="C", copy=True)
    return out


def _rebuild_parameter(data, requires_grad=False, backward_hooks=None, *_ignored):
    """``torch.nn.Parameter`` -> its data array."""
    if not isinstance(data, np.ndarray):
        raise CheckpointError(f"parameter data is not a tensor: {type(data).__name__}")
    return data


_GLOBALS = {("collections", "OrderedDict"): _OrderedDict,
            ("torch._utils", "_rebuild_parameter"): _Function(_rebuild_parameter),
            **{("torch", n): s for n, s in _STORAGES.items()}}


class _RestrictedUnpickler(pickle.Unpickler):
    """Unpickler that resolves only ``_GLOBALS`` and reads storages from the zip."""

    def __init__(self, data: bytes, archive: zipfile.ZipFile, prefix: str, byteorder: str):
        super().__init__(io.BytesIO(data))
        self._zip, self._prefix, self._byteorder = archive, prefix, byteorder
        self._cache: dict[Any, Any] = {}
        self._storage_bytes = 0
        self._elements_left = TENSOR_ELEMENT_SLACK + sum(
            i.file_size for i in archive.infolist() if i.filename.startswith(f"{prefix}data/"))
        self._rebuild = _Function(self._rebuild_tensor)

    def _rebuild_tensor(self, storage, storage_offset, size, stride, *rest):
        """``_rebuild_tensor_v2`` within the element budget of the storages present."""
        numel = int(np.prod(_as_int_tuple(size, "size"), dtype=object))
        if numel > self._elements_left:
            raise CheckpointError(
                f"tensors claim more elements than the checkpoint's storages hold (limit: storage bytes "
                f"+ {TENSOR_ELEMENT_SLACK:,} elements; a tensor of size {size} exceeds it)")
        self._elements_left -= numel
        return _rebuild_tensor_v2(storage, storage_offset, size, stride, *rest)

    def find_class(self, module, name):
        if (module, name) == ("torch._utils", "_rebuild_tensor_v2"):
            return self._rebuild
        try:
            return _GLOBALS[(module, name)]
        except (KeyError, TypeError):
            raise CheckpointError(f"refuses global {module}.{name} (only torch tensor globals are allowed)") from None

    def persistent_load(self, pid):
        if not (isinstance(pid, tuple) and len(pid) == 5 and isinstance(pid[0], str) and pid[0] == "storage"):
            raise CheckpointError(f"unsupported persistent id {pid!r} "
                                  "(expected ('storage', type, key, location, numel))")
        _, stype, key, _location, numel = pid
        if not isinstance(stype, _Storage) or not isinstance(key, str) or not re.fullmatch(r"[\w.-]+", key) \
                or not isinstance(numel, int) or isinstance(numel, bool) or numel < 0:
            raise CheckpointError(f"malformed storage record {pid!r}")
        if (key, stype.name) in self._cache:
            arr = self._cache[(key, stype.name)]
        else:
            name = f"{self._prefix}data/{key}"
            try:
                info = self._zip.getinfo(name)
            except KeyError:
                raise CheckpointError(f"storage record {name!r} is missing") from None
            nbytes = numel * stype.dtype.itemsize
            if nbytes > MAX_STORAGE_BYTES or self._storage_bytes + nbytes > MAX_TOTAL_STORAGE_BYTES:
                raise CheckpointError(f"storage {name!r} of {nbytes:,} bytes exceeds the limits "
                                      f"({MAX_STORAGE_BYTES:,} bytes per storage, {MAX_TOTAL_STORAGE_BYTES:,} "
                                      "in all)")
            self._storage_bytes += nbytes
            if info.file_size < nbytes:
                raise CheckpointError(f"storage {name!r} holds {info.file_size} bytes, {stype!r} of {numel} "
                                      f"elements needs {nbytes}")
            with self._zip.open(info) as f:
                raw = f.read(nbytes)
            if len(raw) < nbytes:
                raise CheckpointError(f"storage {name!r} is truncated")
            arr = np.frombuffer(raw, dtype=stype.dtype.newbyteorder(self._byteorder)).astype(stype.dtype)
            if stype.name == "BFloat16Storage":
                arr = (arr.astype(np.uint32) << 16).view(np.float32)
            self._cache[(key, stype.name)] = arr
        if arr.size < numel:
            raise CheckpointError(f"storage {key!r} has {arr.size} elements, record needs {numel}")
        return _StorageData(arr)


def load_state_dict(path) -> dict[str, np.ndarray]:
    """Read a PyTorch zip checkpoint into ``{name: numpy array}`` without torch, never executing code.

    Arrays keep the storage dtype (float32 for DeepReach; bfloat16 is widened to float32) and
    are C-contiguous copies honoring storage offset and strides. A ``{"model": state_dict, ...}``
    training checkpoint yields its ``"model"`` entry. Raises ``FileNotFoundError`` for a
    missing file and ``CheckpointError`` (naming the file) for anything wrong with it.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint not found: {path}")
    try:
        with zipfile.ZipFile(path) as archive:
            pkls = [n for n in archive.namelist() if re.fullmatch(r"([^/]+/)?data\.pkl", n)]
            if len(pkls) != 1:
                raise CheckpointError(f"expected one '<archive>/data.pkl' record, found {len(pkls)}")
            prefix = pkls[0][: -len("data.pkl")]
            byteorder = "<"
            if prefix + "byteorder" in archive.namelist():
                order = archive.read(prefix + "byteorder").decode("ascii", "replace").strip()
                if order not in ("little", "big"):
                    raise CheckpointError(f"unknown byteorder record {order!r}")
                byteorder = "<" if order == "little" else ">"
            info = archive.getinfo(pkls[0])
            if info.file_size > MAX_PICKLE_BYTES:
                raise CheckpointError(f"data.pkl of {info.file_size:,} bytes exceeds the limit of "
                                      f"{MAX_PICKLE_BYTES:,} bytes")
            with archive.open(info) as f:
                data = f.read(MAX_PICKLE_BYTES + 1)  # never more, whatever the header claims
            if len(data) > MAX_PICKLE_BYTES:
                raise CheckpointError(f"data.pkl exceeds the limit of {MAX_PICKLE_BYTES:,} bytes")
            obj = _RestrictedUnpickler(data, archive, prefix, byteorder).load()
    except CheckpointError as e:
        raise CheckpointError(f"{path}: {e}") from None
    except (zipfile.BadZipFile, zipfile.LargeZipFile, EOFError, OSError) as e:
        raise CheckpointError(f"{path}: not a PyTorch zip checkpoint (truncated or wrong format): {e}") from e
    except Exception as e:  # malformed pickle stream: UnpicklingError, TypeError, IndexError, ...
        raise CheckpointError(f"{path}: malformed data.pkl: {type(e).__name__}: {e}") from e
    if isinstance(obj, dict) and isinstance(obj.get("model"), dict):
        obj = obj["model"]
    if not isinstance(obj, dict) or not all(isinstance(k, str) and isinstance(v, np.ndarray) for k, v in obj.items()):
        raise CheckpointError(f"{path}: data.pkl is not a state dict of named tensors")
    return dict(obj)


def siren_params_from_state_dict(state_dict, *, in_features: int | None = None) -> dict:
    """DeepReach ``net.net.{i}.0.weight`` (out, in) / ``.bias`` (out,) -> flax tree.

    Returns ``{"params": {"dense_i": {"kernel": (in, out) float32, "bias": (out,) float32}}}``
    for i = 0..L-1. Accepts the ``net.net.`` prefix (also ``module.net.net.`` and ``net.``).
    Checks layers 0..L-1 are all present, chain, end in one output, are finite and (if given)
    take ``in_features`` inputs (1 time + state). Keys outside the network are ignored.
    """
    prefix = next((p for p in ("net.net.", "module.net.net.", "net.") if p + "0.0.weight" in state_dict), None)
    if prefix is None:
        raise CheckpointError("no SIREN layers found (expected key 'net.net.0.0.weight')")
    layers: dict[int, dict[str, np.ndarray]] = {}
    for key, value in state_dict.items():
        if not key.startswith(prefix) or (prefix == "net." and key.startswith("net.net.")):
            continue
        m = re.fullmatch(r"(\d+)\.0\.(weight|bias)", key[len(prefix):])
        if m is None:
            raise CheckpointError(f"unexpected network tensor {key!r} (not a SIREN linear layer)")
        layers.setdefault(int(m.group(1)), {})[m.group(2)] = np.asarray(value)
    n = len(layers)
    params, prev_out = {}, None
    for i in range(n):
        layer = layers.get(i, {})
        if "weight" not in layer or "bias" not in layer:
            raise CheckpointError(f"layer {i} is missing {prefix}{i}.0.weight or .bias (found layers {sorted(layers)})")
        w, b = layer["weight"], layer["bias"]
        if w.ndim != 2 or b.shape != (w.shape[0],):
            raise CheckpointError(f"layer {i}: weight {w.shape} and bias {b.shape} are not (out, in) and (out,)")
        if not (np.all(np.isfinite(w)) and np.all(np.isfinite(b))):
            raise CheckpointError(f"layer {i} holds non-finite values")
        if prev_out is not None and w.shape[1] != prev_out:
            raise CheckpointError(f"layer {i} expects {w.shape[1]} inputs but layer {i - 1} gives {prev_out} "
                                  f"(weight shape {w.shape})")
        prev_out = w.shape[0]
        params[f"dense_{i}"] = {"kernel": np.ascontiguousarray(w.T, dtype=np.float32),
                                "bias": np.ascontiguousarray(b, dtype=np.float32)}
    if prev_out != 1:
        raise CheckpointError(f"last layer {n - 1} gives {prev_out} outputs, a value network needs 1")
    fin = params["dense_0"]["kernel"].shape[0]
    if in_features is not None and fin != in_features:
        raise CheckpointError(f"checkpoint first layer expects {fin} inputs (1 time + {fin - 1} state), "
                              f"system needs {in_features} (1 time + {in_features - 1} state)")
    return {"params": params}


def load_deepreach_params(path, *, in_features: int | None = None) -> dict:
    """``load_state_dict`` + ``siren_params_from_state_dict``; errors name the file."""
    state_dict = load_state_dict(path)
    try:
        return siren_params_from_state_dict(state_dict, in_features=in_features)
    except CheckpointError as e:
        raise CheckpointError(f"{path}: {e}") from None


def load_deepreach_model(path, system, normalisation=None):
    """The ``NeuralValue`` of a DeepReach ``.pth`` interpreted with ``system`` and ``normalisation``
    (``None``: ``default_normalisation(system)``).

    The SIREN width and depth are read off the checkpoint; the first layer must take
    ``1 + state_dim + normalisation.extra_inputs`` inputs.
    """
    import jax.numpy as jnp

    from reachjax.value.base import ValueModel
    from reachjax.value.siren import siren_shape

    in_features = ValueModel(system, 1, 0, normalisation=normalisation).in_features
    params = load_deepreach_params(path, in_features=in_features)
    _, hidden, num_hidden = siren_shape(params)
    params = {"params": {name: {k: jnp.asarray(v) for k, v in layer.items()}
                         for name, layer in params["params"].items()}}
    return ValueModel(system, hidden, num_hidden, normalisation=normalisation).bind(params)
