"""Rocket landing with a no-go wall (6D reach-avoid problem)."""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp

from reachjax.systems.base import smooth_norm
from reachjax.systems.rocket_landing import RocketLanding


def box_signed_distance(p, lo, hi):
    """Signed distance of point ``p`` (2,) to the box ``[lo, hi]``: positive outside."""
    center = (jnp.asarray(lo) + jnp.asarray(hi)) / 2
    half = (jnp.asarray(hi) - jnp.asarray(lo)) / 2
    q = jnp.abs(p - center) - half
    return smooth_norm(jnp.maximum(q, 0.0)) + jnp.minimum(jnp.max(q), 0.0)


@dataclasses.dataclass(frozen=True)
class RocketLandingNoGo(RocketLanding):
    """Reach the pad (``l`` of ``RocketLanding``) while avoiding the ground and a wall.

    ``g(x) = min(py, sd_wall(px, py))`` with the wall box
    ``px in [-30, -20], py in [0, 100]``.
    """

    mode: str = "reach_avoid"
    wall_x: tuple[float, float] = (-30.0, -20.0)
    wall_y: tuple[float, float] = (0.0, 100.0)

    name = "rocket_landing_nogo"
    modes = ("reach_avoid",)

    def avoid_set(self, x):
        lo = (self.wall_x[0], self.wall_y[0])
        hi = (self.wall_x[1], self.wall_y[1])
        return jnp.minimum(x[1], box_signed_distance(x[:2], lo, hi))
