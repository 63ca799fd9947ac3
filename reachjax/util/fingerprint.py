"""Content fingerprints: of arrays and JSON-able parts, of code (functions, closures, partials,
bound methods and the objects they reach), and of the installed package versions."""

from __future__ import annotations

import json

import numpy as np

from reachjax.util.files import to_json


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
