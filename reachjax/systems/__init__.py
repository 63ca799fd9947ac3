"""Reachability systems, one per module, and a by-name registry."""

from reachjax.modes import Mode
from reachjax.systems.air3d import Air3D
from reachjax.systems.base import System, smooth_norm, wrap_angle
from reachjax.systems.control_affine import ControlAffineSystem, SystemCheckError, check_system
from reachjax.systems.dubins3d import Dubins3D
from reachjax.systems.dubins_pair import DubinsPair
from reachjax.systems.multivehicle import MultiVehicle
from reachjax.systems.rocket_landing import RocketLanding
from reachjax.systems.rocket_landing_nogo import RocketLandingNoGo

SYSTEMS: dict[str, type[System]] = {
    cls.name: cls for cls in (Dubins3D, Air3D, DubinsPair, MultiVehicle, RocketLanding, RocketLandingNoGo)
}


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


def make_system(name: str, mode: str | None = None, **params) -> System:
    """Build a system by registry name with the paper's defaults, overridden by ``params``."""
    if name not in SYSTEMS:
        raise ValueError(f"unknown system {name!r}; expected one of {sorted(SYSTEMS)}")
    cls = SYSTEMS[name]
    if mode is not None:
        params["mode"] = Mode.parse(mode)
    return cls(**params)


def system_to_dict(system: System) -> dict:
    """JSON-ready description: ``{"name": ..., **fields}``; inverse of ``system_from_dict``."""
    import dataclasses

    fields = {f.name: getattr(system, f.name) for f in dataclasses.fields(system)}
    return {"name": system.name, **{k: list(v) if isinstance(v, tuple) else str(v) if isinstance(v, Mode) else v
                                    for k, v in fields.items()}}


#: Revision of the rollout and dynamics code: part of every cached artefact's key.
DYNAMICS_REVISION = 2


def system_identity(system: System) -> dict:
    """Everything that decides a system's behaviour, for cache keys: its class (module and
    qualified name), every dataclass field and every class-level data attribute (ClassVars
    such as input bounds, the test box, normalisation), the rollout/dynamics revision and the
    package version."""
    import dataclasses
    import importlib.metadata

    cls = type(system)
    fields = {f.name for f in dataclasses.fields(system)}
    class_data = {}
    for klass in reversed(cls.__mro__):
        if klass is object:
            continue
        for name, attr in vars(klass).items():
            if name.startswith("_") or name in fields:
                continue
            if isinstance(attr, (bool, int, float, str, tuple, type(None))):
                class_data[name] = attr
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
    from reachjax.io import code_fingerprint

    code = code_fingerprint(tuple(methods[k] for k in sorted(methods)), f"{cls.__qualname__} methods")
    return {"class": f"{cls.__module__}.{cls.__qualname__}", **system_to_dict(system), "code": code,
            "class_data": {k: list(v) if isinstance(v, tuple) else v for k, v in sorted(class_data.items())},
            "dynamics_revision": DYNAMICS_REVISION, "reachjax": version}


def system_from_dict(data: dict) -> System:
    """Rebuild a system from ``system_to_dict`` output."""
    if not isinstance(data, dict):
        raise ValueError(f"a system description is a dict with a 'name'; got {type(data).__name__}")
    data = dict(data)
    name = data.pop("name", None)
    if name is None:
        raise ValueError("system description needs a 'name' key")
    try:
        return make_system(name, **{k: tuple(v) if isinstance(v, list) else v for k, v in data.items()})
    except TypeError as err:  # unknown or missing fields
        raise ValueError(f"system description of {name!r} does not fit the system: {err}") from None


__all__ = [
    "ControlAffineSystem", "DubinsPair", "Mode", "MultiVehicle", "RocketLanding", "RocketLandingNoGo", "SYSTEMS",
    "System",
    "SystemCheckError", "check_system", "make_system", "register_system", "smooth_norm", "system_from_dict",
    "system_identity", "system_to_dict", "wrap_angle",
]
