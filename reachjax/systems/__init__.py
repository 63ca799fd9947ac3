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


__all__ = ["SYSTEMS", "System", "make_system", "smooth_norm", "wrap_angle",
           "Air3D", "Dubins3D", "MultiVehicle", "RocketLanding", "RocketLandingNoGo"]
