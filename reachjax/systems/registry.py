"""The by-name registry of systems: names, import paths, entry points, records.

A system is named by its registry name (``"dubins3d"``), or by an import path
``"package.module:ClassName"`` (any ``System`` subclass). Installed packages register
systems by name through the entry-point group ``reachjax.systems`` (``name =
"package.module:ClassName"``), loaded when a name is first looked up. ``system_to_dict``
records a system that is not shipped with reachjax by its import path as well, so that
``system_from_dict`` rebuilds it in another process.

Data files (a run's ``config.json``, a checkpoint's settings, a ground-truth archive) never
make reachjax import code on their own: an import path recorded in a file is resolved only
inside ``allow_recorded_imports(trust=True)`` (``trust=True`` in the loaders, ``--trust-run``
on the command line), when the same path is allowed explicitly (``--system mod:Cls``), or
when its module is imported in this process already. Registry names and installed entry
points are resolved from files as always.
"""

import contextlib
import contextvars
import importlib
import inspect
import sys
from collections.abc import Iterable, Iterator
from typing import Any

from reachjax.modes import Mode
from reachjax.systems.air3d import Air3D
from reachjax.systems.base import System
from reachjax.systems.dubins3d import Dubins3D
from reachjax.systems.dubins3d_wind import Dubins3DWind
from reachjax.systems.dubins_pair import DubinsPair
from reachjax.systems.multivehicle import MultiVehicle
from reachjax.systems.rocket_landing import RocketLanding
from reachjax.systems.rocket_landing_nogo import RocketLandingNoGo

SYSTEMS: dict[str, type[System]] = {
    cls.name: cls for cls in (Dubins3D, Dubins3DWind, Air3D, DubinsPair, MultiVehicle, RocketLanding, RocketLandingNoGo)
}
#: The systems shipped with reachjax (registry names), in the order of ``sorted``.
SHIPPED_SYSTEMS: tuple[str, ...] = tuple(sorted(SYSTEMS))
#: ``importlib.metadata`` entry-point group through which installed packages register systems.
ENTRY_POINT_GROUP = "reachjax.systems"


def register_system(cls: type[System], *, replace: bool = False) -> type[System]:
    """Make a ``System`` subclass available by its ``name`` to ``make_system``, training,
    the studies and the command line; returns ``cls`` (usable as a decorator)."""
    if not (isinstance(cls, type) and issubclass(cls, System)):
        raise TypeError(f"register_system needs a System subclass; got {cls!r}")
    name = getattr(cls, "name", None)
    if not isinstance(name, str) or not name or name == System.name:
        raise ValueError(f"{cls.__name__} needs a class attribute name (a non-empty registry name)")
    if name in SYSTEMS and SYSTEMS[name] is not cls and not replace:
        raise ValueError(f"a system named {name!r} is already registered ({SYSTEMS[name].__name__}); "
                         "pass replace=True to replace it")
    SYSTEMS[name] = cls
    return cls


def import_path(cls: type) -> str:
    """``"module:QualName"`` of a class (what ``import_system_class`` reads)."""
    return f"{cls.__module__}:{cls.__qualname__}"


def is_shipped(cls: type) -> bool:
    """Whether ``cls`` is one of the systems shipped with reachjax."""
    return any(SYSTEMS.get(name) is cls for name in SHIPPED_SYSTEMS)


def _check_system_class(obj, spec: str) -> type[System]:
    if not (isinstance(obj, type) and issubclass(obj, System)):
        raise ValueError(f"{spec} is {obj!r}, not a reachjax.systems.System subclass")
    if inspect.isabstract(obj):
        missing = ", ".join(sorted(getattr(obj, "__abstractmethods__", ())))
        raise ValueError(f"{spec} is abstract: it does not define {missing}")
    return obj


def import_system_class(spec: str) -> type[System]:
    """The ``System`` subclass named ``"package.module:ClassName"`` (a dotted qualified name
    after the colon reaches nested classes). Raises ``ValueError`` for a missing module or
    attribute and for an object that is not a ``System`` subclass."""
    module_name, sep, qualname = str(spec).partition(":")
    parts = qualname.split(".")
    if not sep or not all(p.isidentifier() for p in module_name.split(".") + parts):
        raise ValueError(f"{spec!r} is not an import path; write package.module:ClassName")
    module = _import_user_module(spec, module_name)
    obj = module
    for i, part in enumerate(parts):
        if not hasattr(obj, part):
            owner = module_name if i == 0 else f"{module_name}:{'.'.join(parts[:i])}"
            raise ValueError(f"{spec}: {owner} has no attribute {part!r}")
        obj = getattr(obj, part)
    return _check_system_class(obj, spec)


def _import_user_module(spec: str, module_name: str):
    """Import a user's module; any failure is one ``ValueError`` line naming ``spec``."""
    try:
        return importlib.import_module(module_name)
    except ModuleNotFoundError as err:
        if err.name is None or not (module_name == err.name or module_name.startswith(err.name + ".")):
            raise ValueError(f"{spec}: importing {module_name} failed: it imports {err.name!r}, which is not "
                             "installed") from None
        raise ValueError(f"{spec}: no module named {err.name!r} (is it installed, or on PYTHONPATH / in the "
                         "current directory?)") from None
    except Exception as err:  # a user's module may raise anything at import
        raise ValueError(f"{spec}: importing {module_name} failed: {import_failure(err)}") from None


def import_failure(err: BaseException) -> str:
    """One line for an exception raised while importing a user's module (a ``SyntaxError``
    with its file and line)."""
    if isinstance(err, SyntaxError):
        return f"SyntaxError: {err.msg} ({err.filename}, line {err.lineno})"
    first = (str(err).strip().splitlines() or [""])[0]
    return f"{type(err).__name__}: {first}" if first else type(err).__name__


#: ``(trust, allowed import paths)`` for import paths that data files record.
_RECORDED_IMPORTS: contextvars.ContextVar[tuple[bool, frozenset[str]]] = contextvars.ContextVar(
    "reachjax_recorded_imports", default=(False, frozenset()))


class UntrustedImportError(ValueError):
    """A data file names a module to import, without the user's consent."""


@contextlib.contextmanager
def allow_recorded_imports(trust: bool = False, paths: Iterable[str] = ()) -> Iterator[None]:
    """Within the block, import paths that data files record are imported when ``trust``
    (all of them) or when listed in ``paths`` (``"module:Class"``); nested blocks add up."""
    if not isinstance(trust, bool):
        raise ValueError(f"trust must be True or False; got {trust!r}")
    old_trust, old_paths = _RECORDED_IMPORTS.get()
    token = _RECORDED_IMPORTS.set((old_trust or trust, old_paths | frozenset(str(p) for p in paths)))
    try:
        yield
    finally:
        _RECORDED_IMPORTS.reset(token)


def recorded_import(path: str) -> type[System]:
    """The class a data file names by import path: a class registered under that path, one
    whose module is imported already, or, with consent (``allow_recorded_imports``), an
    import; ``UntrustedImportError`` otherwise, saying how to consent."""
    for cls in list(SYSTEMS.values()):
        if import_path(cls) == path:
            return cls
    module_name = str(path).partition(":")[0]
    trust, allowed = _RECORDED_IMPORTS.get()
    if not (trust or path in allowed or module_name in sys.modules):
        raise UntrustedImportError(
            f"the file names the system {path!r} by import path, and reachjax imports code that a data file "
            f"names only with your consent: pass trust=True (Python) or --trust-run (command line) if you trust the "
            f"file, or give that system yourself (--system {path})")
    return import_system_class(path)


def recorded_spec_class(spec: str) -> type[System]:
    """The class a data file names as ``spec``: a registry name or entry point as
    ``system_class`` does, an import path through ``recorded_import``."""
    if isinstance(spec, str) and ":" in spec:
        return recorded_import(spec)
    return system_class(spec)


def installed_system_names() -> tuple[str, ...]:
    """Names registered by installed packages (entry-point group ``reachjax.systems``), unloaded."""
    from importlib.metadata import entry_points

    return tuple(sorted({ep.name for ep in entry_points(group=ENTRY_POINT_GROUP)}))


def _entry_point_system(name: str) -> type[System] | None:
    """Load, check and register the system an installed package registers as ``name``."""
    from importlib.metadata import entry_points

    for ep in entry_points(group=ENTRY_POINT_GROUP):
        if ep.name != name:
            continue
        where = f"system {name!r} (entry point {ep.value!r} of group {ENTRY_POINT_GROUP!r})"
        try:
            obj = ep.load()
        except Exception as err:  # an installed package's module may raise anything at import
            raise ValueError(f"{where} cannot be loaded: {import_failure(err)}") from None
        cls = _check_system_class(obj, where)
        SYSTEMS.setdefault(name, cls)
        return cls
    return None


def unknown_system_message(name: str) -> str:
    """One line: the unknown ``name``, the shipped names and the import-path spelling."""
    others = sorted((set(SYSTEMS) - set(SHIPPED_SYSTEMS)) | set(installed_system_names()))
    return (f"unknown system {name!r}; shipped systems: {', '.join(SHIPPED_SYSTEMS)}"
            + (f"; registered or installed: {', '.join(others)}" if others else "")
            + "; or give your own System subclass as package.module:ClassName")


def system_class(spec: str) -> type[System]:
    """The class named by ``spec``: a registry name (shipped, registered, or installed through
    the ``reachjax.systems`` entry points) or an import path ``"package.module:ClassName"``."""
    if not isinstance(spec, str):
        raise ValueError(f"a system is named by a string; got {spec!r}")
    if ":" in spec:
        return import_system_class(spec)
    if spec in SYSTEMS:
        return SYSTEMS[spec]
    cls = _entry_point_system(spec)
    if cls is None:
        raise ValueError(unknown_system_message(spec))
    return cls


def make_system(name: str, mode: str | None = None, **params) -> System:
    """Build a system by registry name or import path (``system_class``) with its defaults,
    overridden by ``params``."""
    cls = system_class(name)
    if mode is not None:
        params["mode"] = Mode.parse(mode)
    return cls(**params)


def system_to_dict(system: System) -> dict:
    """JSON-ready description: ``{"name": ..., **fields}``, and ``"import_path":
    "module:QualName"`` for a system not shipped with reachjax; inverse of ``system_from_dict``."""
    import dataclasses

    fields = {f.name: getattr(system, f.name) for f in dataclasses.fields(system)}
    where = {} if is_shipped(type(system)) else {"import_path": import_path(type(system))}
    return {"name": system.name, **where,
            **{k: list(v) if isinstance(v, tuple) else str(v) if isinstance(v, Mode) else v
               for k, v in fields.items()}}


def recorded_system_class(data: dict) -> type[System]:
    """The class a ``system_to_dict`` description (read from a file) names: its
    ``import_path`` through ``recorded_import`` (a class of that path registered in this
    process first), else its registry ``name``."""
    name, path = data.get("name"), data.get("import_path")
    if path is None:
        if name is None:
            raise ValueError("system description needs a 'name' key")
        return recorded_spec_class(name)
    registered = SYSTEMS.get(name) if isinstance(name, str) else None
    if registered is not None and import_path(registered) == path:
        return registered  # e.g. a class defined in __main__ and registered there
    if not isinstance(path, str):
        raise ValueError(f"system description's import_path is {path!r}; expected 'module:ClassName'")
    return recorded_import(path)


#: Revision of the rollout and dynamics code: part of every cached artefact's key.
DYNAMICS_REVISION = 2


def system_identity(system: System) -> dict:
    """Everything that decides a system's behaviour, for cache keys: its class (module and
    qualified name), every dataclass field and every class-level data attribute (ClassVars
    such as input bounds, the test box, normalisation; arrays, lists and dicts by the
    digest of their content), the code of its methods, the rollout/dynamics revision and
    the package version."""
    import dataclasses
    import importlib.metadata

    import numpy as np

    from reachjax.util.fingerprint import code_fingerprint

    cls = type(system)
    fields = {f.name for f in dataclasses.fields(system)}
    class_data: dict[str, Any] = {}
    for klass in reversed(cls.__mro__):
        if klass is object:
            continue
        for name, attr in vars(klass).items():
            if name.startswith("_") or name in fields:
                continue
            if isinstance(attr, (bool, int, float, str, tuple, type(None))):
                class_data[name] = attr
            elif isinstance(attr, (list, dict, set, frozenset, np.ndarray, np.generic)) or _is_jax_array(attr):
                class_data[name] = {"content": code_fingerprint(attr, f"{cls.__qualname__}.{name}")}
    try:
        version = importlib.metadata.version("reachjax")
    except importlib.metadata.PackageNotFoundError:
        version = "source"
    methods = {}
    for klass in reversed(cls.__mro__):
        for name, attr in vars(klass).items():
            fn = attr.fget if isinstance(attr, property) else attr
            if isinstance(fn, (staticmethod, classmethod)):
                fn = fn.__func__
            if callable(fn) and hasattr(fn, "__code__"):
                methods[name] = fn  # the subclass's own definition wins
    code = code_fingerprint(tuple(methods[k] for k in sorted(methods)), f"{cls.__qualname__} methods")
    return {"class": f"{cls.__module__}.{cls.__qualname__}", **system_to_dict(system), "code": code,
            "class_data": {k: list(v) if isinstance(v, tuple) else v for k, v in sorted(class_data.items())},
            "dynamics_revision": DYNAMICS_REVISION, "reachjax": version}


def _is_jax_array(obj) -> bool:
    return type(obj).__module__.startswith(("jax", "jaxlib")) and hasattr(obj, "dtype") and hasattr(obj, "shape")


def system_from_dict(data: dict) -> System:
    """Rebuild a system from ``system_to_dict`` output."""
    if not isinstance(data, dict):
        raise ValueError(f"a system description is a dict with a 'name'; got {type(data).__name__}")
    data = dict(data)
    cls = recorded_system_class(data)
    name = data.pop("name")
    data.pop("import_path", None)
    params: dict[str, Any] = {k: tuple(v) if isinstance(v, list) else v for k, v in data.items()}
    if "mode" in params:
        params["mode"] = Mode.parse(params["mode"])
    try:
        return cls(**params)
    except TypeError as err:  # unknown or missing fields
        raise ValueError(f"system description of {name!r} does not fit the system: {err}") from None
