"""Content fingerprints: of arrays and JSON-able parts, of code (functions, closures, partials,
bound methods and the objects they reach), and of the installed package versions."""

from __future__ import annotations

import functools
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
    """A SHA-256 hex digest of JSON-able ``parts`` and pytrees holding arrays (numpy / JAX leaves
    by dtype, shape and bytes, other leaves as JSON, with the tree structure): equal content,
    equal fingerprint; a float32 and a float64 array of the same values differ."""
    import hashlib

    import jax

    digest = hashlib.sha256()
    for part in parts:
        leaves, treedef = jax.tree.flatten(part)
        if any(hasattr(leaf, "dtype") for leaf in leaves):  # arrays by dtype and bytes, even beside scalars
            digest.update(str(treedef).encode())
            for leaf in leaves:
                if hasattr(leaf, "dtype"):
                    arr = np.ascontiguousarray(np.asarray(leaf))
                    digest.update(f"{arr.dtype.str}{arr.shape}".encode())
                    digest.update(arr.tobytes())
                else:
                    digest.update(json.dumps(to_json(leaf), sort_keys=True).encode())
        else:
            digest.update(json.dumps(to_json(part), sort_keys=True).encode())
    return digest.hexdigest()


class UnfingerprintableError(ValueError):
    """A function's closure or globals hold a value whose content cannot be hashed."""


def code_fingerprint(fn, name: str = "fn") -> str:
    """SHA-256 of what a Python function computes with: its bytecode, constants, the names it
    reads, its default arguments, closure values and the globals it reads (recursively for
    functions, ``functools.partial``, bound methods, jitted functions, frozen dataclasses and
    callable objects). Modules it reads are keyed by distribution name and version when they
    come from an installed distribution or the standard library, and by the content of their
    source files, the values of their data globals (and the same of the user modules those
    reach) otherwise, so that an edit to a user's own helper module, or a setting changed
    in it at run time, changes the digest. A change to any of them changes the digest; the
    digest does not depend on what else the process imported. An address-bearing object
    whose content is unknown raises ``UnfingerprintableError`` naming ``name`` (pass an
    explicit ``cache_key`` then)."""
    import hashlib

    digest = hashlib.sha256()
    _feed_object(digest, fn, name, {}, 0)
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
    digest.update(f"defaults:{len(fn.__defaults__ or ())}".encode())
    for default in fn.__defaults__ or ():
        _feed_object(digest, default, name, seen, depth + 1)
    kwdefaults = fn.__kwdefaults__ or {}
    for key in sorted(kwdefaults):
        digest.update(f"kwdefault:{key}".encode())
        _feed_object(digest, kwdefaults[key], name, seen, depth + 1)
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
    library = _library_module(fn.__globals__.get("__name__"))
    for global_name in sorted(names):
        if global_name in fn.__globals__:
            value = fn.__globals__[global_name]
            digest.update(global_name.encode())
            if library and isinstance(value, (set, list, dict, bytearray)):
                # an installed library's mutable registry: process state, not code
                digest.update(f"library-state:{library}".encode())
                continue
            _feed_object(digest, value, name, seen, depth + 1)
        elif not hasattr(builtins, global_name):
            digest.update(f"attr:{global_name}".encode())


def _seen_before(obj, seen) -> bool:
    """Whether ``obj`` was fed already; ``seen`` maps ids to the objects themselves, which
    keeps them alive (and their ids unique) until the digest is done."""
    if id(obj) in seen:
        return True
    seen[id(obj)] = obj
    return False


def _feed_object(digest, obj, name, seen, depth):
    import functools
    import types

    if depth > 24:
        raise UnfingerprintableError(f"{name} nests too deeply to fingerprint; pass cache_key=")
    if obj is None or isinstance(obj, (bool, int, float, complex, str, bytes)):
        digest.update(f"{type(obj).__name__}:{obj!r}".encode())
        return
    if isinstance(obj, types.ModuleType):
        _feed_module(digest, obj, seen)
        return
    if isinstance(obj, (np.ndarray, np.generic)) or (type(obj).__module__.startswith(("jax", "jaxlib"))
            and hasattr(obj, "dtype") and hasattr(obj, "shape")):
        arr = np.ascontiguousarray(np.asarray(obj))
        digest.update(f"array:{arr.dtype.str}{arr.shape}".encode())
        digest.update(arr.tobytes())
        return
    if _seen_before(obj, seen):  # recursion (a function that reads itself), or shared parts
        digest.update(b"seen")
        return
    if isinstance(obj, (tuple, list, frozenset, set)):
        items = sorted(obj, key=repr) if isinstance(obj, (set, frozenset)) else obj
        digest.update(f"{type(obj).__name__}:{len(items)}".encode())
        for item in items:
            _feed_object(digest, item, name, seen, depth + 1)
    elif isinstance(obj, dict):
        digest.update(f"dict:{len(obj)}".encode())
        for k in sorted(obj, key=repr):
            digest.update(repr(k).encode())
            _feed_object(digest, obj[k], name, seen, depth + 1)
    elif isinstance(obj, functools.partial):
        digest.update(b"partial")
        for part in (obj.func, obj.args, obj.keywords):
            _feed_object(digest, part, name, seen, depth + 1)
    elif isinstance(obj, types.MethodType):
        digest.update(b"method")
        _feed_object(digest, obj.__func__, name, seen, depth + 1)
        _feed_object(digest, obj.__self__, name, seen, depth + 1)
    elif isinstance(obj, types.FunctionType):
        digest.update(f"function:{obj.__module__}.{obj.__qualname__}".encode())
        _feed_function(digest, obj, name, seen, depth)
    elif isinstance(obj, types.BuiltinFunctionType) or isinstance(obj, type):
        digest.update(f"named:{getattr(obj, '__module__', '')}.{getattr(obj, '__qualname__', repr(obj))}".encode())
        _feed_defining_module(digest, obj, seen)
    else:
        _feed_instance(digest, obj, name, seen, depth)


def _feed_instance(digest, obj, name, seen, depth):
    import dataclasses
    import types

    if hasattr(obj, "__wrapped__"):  # jax.jit, functools.wraps
        _feed_object(digest, obj.__wrapped__, name, seen, depth + 1)
    elif dataclasses.is_dataclass(obj):
        cls = type(obj)
        digest.update(f"dataclass:{cls.__module__}.{cls.__qualname__}".encode())
        _feed_defining_module(digest, cls, seen)
        for field in dataclasses.fields(obj):
            digest.update(field.name.encode())
            _feed_object(digest, getattr(obj, field.name), name, seen, depth + 1)
        for method in ("__call__", "value", "policy"):
            if callable(getattr(cls, method, None)) and isinstance(getattr(cls, method), types.FunctionType):
                _feed_function(digest, getattr(cls, method), name, seen, depth + 1)
    elif callable(obj) and isinstance(getattr(type(obj), "__call__", None), types.FunctionType):  # noqa: B004 (fetches the method)
        cls = type(obj)
        digest.update(f"callable:{cls.__module__}.{cls.__qualname__}".encode())
        _feed_defining_module(digest, cls, seen)
        _feed_function(digest, cls.__call__, name, seen, depth + 1)
        _feed_object(digest, vars(obj), name, seen, depth + 1)
    else:
        text = repr(obj)
        if " at 0x" in text or " object at " in text:
            raise UnfingerprintableError(
                f"{name} reads a {type(obj).__name__} whose content cannot be fingerprinted; give the value "
                "function an explicit cache_key= naming its code, or do not pass cache_dir")
        digest.update(f"{type(obj).__qualname__}:{text}".encode())


# Modules: installed and standard-library ones by name and version, a user's own by content.


@functools.lru_cache(maxsize=1024)
def _distribution_version(top: str) -> str | None:
    """``"dist==version"`` of the installed distribution that provides the top-level module
    ``top`` under that name (its ``top_level.txt`` or file list names it), else ``None``."""
    from importlib import metadata

    try:
        dist = metadata.distribution(top)
    except (metadata.PackageNotFoundError, ValueError):
        return None
    provided = top in (dist.read_text("top_level.txt") or "").split() or any(
        str(f).split("/")[0].removesuffix(".py") == top for f in dist.files or ())
    return f"{dist.metadata['Name']}=={dist.version}" if provided else None


@functools.lru_cache(maxsize=1)
def _library_dirs() -> tuple[str, ...]:
    """The standard library's and the site-packages directories of this interpreter."""
    import os
    import site
    import sysconfig

    paths = sysconfig.get_paths()
    dirs = {paths[k] for k in ("stdlib", "platstdlib", "purelib", "platlib") if k in paths}
    dirs.update(site.getsitepackages() if hasattr(site, "getsitepackages") else ())
    return tuple(os.path.realpath(d) + os.sep for d in dirs)


def module_key(module) -> str | None:
    """``"name:distribution==version"`` for a module of an installed distribution, the
    standard library or the interpreter; ``None`` for a user's own module (one hashed by
    the content of its source file)."""
    file = getattr(module, "__file__", None)
    return _module_key(module.__name__, file if isinstance(file, str) else None,
                       str(getattr(module, "__version__", "")))


@functools.lru_cache(maxsize=4096)
def _module_key(name: str, file: str | None, version: str) -> str | None:
    import os
    import sys

    top = name.partition(".")[0]
    if top in sys.builtin_module_names or top in sys.stdlib_module_names or not file:
        return f"{name}:python=={sys.version.split()[0]}"
    installed = _distribution_version(top)
    if installed is not None:  # site-packages or an editable install
        return f"{name}:{installed}"
    if os.path.realpath(file).startswith(_library_dirs()):
        return f"{name}:{version}"
    return None


def _library_module(module_name) -> str | None:
    """``module_key`` of the module named ``module_name`` when it is an installed or standard
    one (its mutable globals are process state, such as registries); else ``None``."""
    import sys

    module = sys.modules.get(module_name) if isinstance(module_name, str) else None
    return None if module is None else module_key(module)


def _feed_defining_module(digest, obj, seen) -> None:
    """For a class or builtin defined in a user's own module: that module's content."""
    import sys

    module = sys.modules.get(getattr(obj, "__module__", None) or "")
    if module is not None and module_key(module) is None:
        _feed_module(digest, module, seen)


def _feed_module(digest, module, seen) -> None:
    """A module by ``module_key``; a user's module by its source bytes and, recursively,
    those of the user modules its globals come from."""
    import sys

    key = module_key(module)
    if key is not None:
        digest.update(f"module:{key}".encode())
        return
    stack = [module]
    while stack:
        mod = stack.pop()
        if _seen_before(mod, seen):
            digest.update(f"seen-module:{mod.__name__}".encode())
            continue
        digest.update(f"user-module:{mod.__name__}:{_source_digest(mod)}".encode())
        reached = []
        for attr in sorted(vars(mod)):
            value = vars(mod)[attr]
            if not attr.startswith("__") and _is_data(value):  # module state, which code may change at run time
                digest.update(f"global:{attr}".encode())
                try:
                    _feed_object(digest, value, f"{mod.__name__}.{attr}", seen, 1)
                except UnfingerprintableError:
                    digest.update(b"opaque")
                continue
            owner = getattr(value, "__module__", None)
            other = value if isinstance(value, type(sys)) else sys.modules.get(owner if isinstance(owner, str) else "")
            if other is not None and other is not mod and module_key(other) is None:
                reached.append(other)
        stack.extend(reversed(reached))


def _is_data(value) -> bool:
    """Numbers, strings, arrays and containers: a module's data, as opposed to its code."""
    return isinstance(value, (type(None), bool, int, float, complex, str, bytes, tuple, list, dict, set, frozenset,
                              np.ndarray, np.generic)) or (type(value).__module__.startswith(("jax", "jaxlib"))
                                                           and hasattr(value, "dtype") and hasattr(value, "shape"))


def _source_digest(module) -> str:
    """SHA-256 of a module's source file (its ``__file__``), or of nothing for one without."""
    import hashlib

    file = getattr(module, "__file__", None)
    if not file:
        return "no-file"
    try:
        with open(file, "rb") as handle:
            return hashlib.sha256(handle.read()).hexdigest()
    except OSError as err:
        raise UnfingerprintableError(f"module {module.__name__} is read by the code but its source "
                                     f"{file} cannot be read ({err}); pass cache_key=") from None
