"""Dubins car with fixed speed and bounded turn rate, avoiding or reaching a disc."""

from __future__ import annotations

import dataclasses
from typing import ClassVar

import jax.numpy as jnp
import numpy as np

from reachjax.systems.base import (
    TARGET_BOUND_MARGIN,
    segment_distance,
    smooth_norm,
    speed_target_bound,
    turn_limited_reach,
)
from reachjax.systems.control_affine import ControlAffineSystem


@dataclasses.dataclass(frozen=True)
class Dubins3D(ControlAffineSystem):
    """State ``(x, y, th)``; ``x' = v cos th, y' = v sin th, th' = u``, ``|u| <= w``.

    Control affine: ``f = (v cos th, v sin th, 0)``, ``G = (0, 0, 1)^T``, control box
    ``[-w, w]`` (``omega_max``). Target ``l = norm(x, y) - R``. Avoid: keep out of the disc
    (``u* = w sign(p_th)``); reach: enter it (``u* = -w sign(p_th)``).
    """

    mode: str = "avoid"  # type: ignore[assignment]  # a Mode after __post_init__
    velocity: float = 0.6
    omega_max: float = 1.1
    radius: float = 0.25
    t_max: float = 1.0

    name: ClassVar[str] = "dubins3d"
    state_dim: ClassVar[int] = 3
    control_dim: ClassVar[int] = 1
    angle_dims: ClassVar[tuple[int, ...]] = (2,)
    state_names: ClassVar[tuple[str, ...]] = ("x", "y", "theta")
    modes: ClassVar[tuple[str, ...]] = ("avoid", "reach")
    state_test_range: ClassVar[tuple] = ((-1.0, 1.0), (-1.0, 1.0), (-np.pi, np.pi))

    @property
    def control_bounds(self):
        return (-self.omega_max,), (self.omega_max,)

    def drift(self, x):
        v = self.velocity
        return jnp.stack([v * jnp.cos(x[2]), v * jnp.sin(x[2]), jnp.zeros_like(x[2])])

    def control_matrix(self, x):
        return jnp.array([[0.0], [0.0], [1.0]], x.dtype)

    def target(self, x):
        return smooth_norm(x[:2]) - self.radius

    def target_lower_bound(self, x, steps_left, dt):
        """The larger of ``norm(p) - L`` (the position moves ``v dt`` per step) and, as the car
        cannot reverse (``turn_limited_reach``), the distance from the origin to the segment
        ``p + mu h``, ``0 <= mu <= reach``, minus ``rho``; minus ``R`` and a float32 margin."""
        speed = speed_target_bound(self.target(x), x[:2], self.velocity, steps_left, dt)
        if not self.omega_max > 0:
            return speed
        heading = jnp.stack([jnp.cos(x[2]), jnp.sin(x[2])])
        reach, radius, _ = turn_limited_reach(steps_left, dt, self.velocity, self.omega_max, x.dtype)
        turned = segment_distance(x[:2], heading, reach) - radius - self.radius
        return jnp.maximum(speed, turned - TARGET_BOUND_MARGIN * (1.0 + jnp.max(jnp.abs(x[:2]))))

    def control_samples(self, num, seed=0):
        return np.linspace(-self.omega_max, self.omega_max, num)[:, None]
