"""Reachability systems, one per module, and a by-name registry."""

from reachjax.systems.air3d import Air3D
from reachjax.systems.base import System, smooth_norm, wrap_angle
from reachjax.systems.dubins3d import Dubins3D
from reachjax.systems.multivehicle import MultiVehicle
from reachjax.systems.rocket_landing import RocketLanding
from reachjax.systems.rocket_landing_nogo import RocketLandingNoGo

SYSTEMS: dict[str, type[System]] = {
    cls.name: cls for cls in (Dubins3D, Air3D, MultiVehicle, RocketLanding, RocketLandingNoGo)
}


def make_system(name: str, mode: str | None = None, **params) -> System:
    """Build a system by registry name with the paper's defaults, overridden by ``params``."""
    if name not in SYSTEMS:
        raise ValueError(f"unknown system {name!r}; expected one of {sorted(SYSTEMS)}")
    cls = SYSTEMS[name]
    if mode is not None:
        mode = mode.replace("-", "_")
        params["mode"] = mode
    return cls(**params)


def system_to_dict(system: System) -> dict:
    """JSON-ready description: ``{"name": ..., **fields}``; inverse of ``system_from_dict``."""
    import dataclasses

    fields = {f.name: getattr(system, f.name) for f in dataclasses.fields(system)}
    return {"name": system.name, **{k: list(v) if isinstance(v, tuple) else v
                                    for k, v in fields.items()}}


def system_from_dict(data: dict) -> System:
    """Rebuild a system from ``system_to_dict`` output."""
    data = dict(data)
    name = data.pop("name", None)
    if name is None:
        raise ValueError("system description needs a 'name' key")
    return make_system(name, **{k: tuple(v) if isinstance(v, list) else v for k, v in data.items()})


__all__ = ["SYSTEMS", "System", "make_system", "system_from_dict", "system_to_dict", "smooth_norm", "wrap_angle",
           "Air3D", "Dubins3D", "MultiVehicle", "RocketLanding", "RocketLandingNoGo"]
