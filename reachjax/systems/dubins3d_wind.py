"""Dubins car in a bounded wind: fixed airspeed, bounded turn rate, a box-bounded drift."""

from __future__ import annotations

import dataclasses
import math
from typing import ClassVar

import jax.numpy as jnp
import numpy as np

from reachjax.systems.base import smooth_norm, speed_target_bound
from reachjax.systems.control_affine import ControlAffineSystem


@dataclasses.dataclass(frozen=True)
class Dubins3DWind(ControlAffineSystem):
    """State ``(x, y, th)``; ``x' = v cos th + d_x, y' = v sin th + d_y, th' = u``.

    ``|u| <= w`` (``omega_max``, rad/s); the wind ``d = (d_x, d_y)`` is the disturbance,
    each component in ``[-wind, wind]`` (m/s). Control affine: ``f = (v cos th, v sin th, 0)``,
    ``G = (0, 0, 1)^T``, ``H = [[1, 0], [0, 1], [0, 0]]``. Avoid ``l = norm(x, y) - R``: the
    car maximises, the wind minimises (``d* = -wind sign(p_x, p_y)``, blowing the car into
    the disc). ``wind = 0`` is ``dubins3d``'s avoid problem.
    """

    mode: str = "avoid"  # type: ignore[assignment]  # a Mode after __post_init__
    velocity: float = 0.6
    omega_max: float = 1.1
    wind: float = 0.15
    radius: float = 0.25
    t_max: float = 1.0

    name: ClassVar[str] = "dubins3d_wind"
    state_dim: ClassVar[int] = 3
    control_dim: ClassVar[int] = 1
    disturbance_dim: ClassVar[int] = 2
    angle_dims: ClassVar[tuple[int, ...]] = (2,)
    state_names: ClassVar[tuple[str, ...]] = ("x", "y", "theta")
    modes: ClassVar[tuple[str, ...]] = ("avoid",)
    state_test_range: ClassVar[tuple] = ((-1.0, 1.0), (-1.0, 1.0), (-np.pi, np.pi))

    def __post_init__(self):
        if not (isinstance(self.wind, (int, float)) and math.isfinite(self.wind) and self.wind >= 0):
            raise ValueError(f"wind must be a finite speed >= 0 (m/s); got wind={self.wind!r}")
        super().__post_init__()

    @property
    def control_bounds(self):
        return (-self.omega_max,), (self.omega_max,)

    @property
    def disturbance_bounds(self):
        return (-self.wind, -self.wind), (self.wind, self.wind)

    def drift(self, x):
        v = self.velocity
        return jnp.stack([v * jnp.cos(x[2]), v * jnp.sin(x[2]), jnp.zeros_like(x[2])])

    def control_matrix(self, x):
        return jnp.array([[0.0], [0.0], [1.0]], x.dtype)

    def disturbance_matrix(self, x):
        return jnp.array([[1.0, 0.0], [0.0, 1.0], [0.0, 0.0]], x.dtype)

    def target(self, x):
        return smooth_norm(x[:2]) - self.radius

    def target_lower_bound(self, x, steps_left, dt):
        """The position moves at most ``(v + sqrt(2) wind) dt`` per step (airspeed plus the
        box's diagonal) and ``l`` is 1-Lipschitz in it."""
        return speed_target_bound(self.target(x), x[:2], self.velocity + math.sqrt(2.0) * self.wind,
                                  steps_left, dt)

    def control_samples(self, num, seed=0):
        return np.linspace(-self.omega_max, self.omega_max, num)[:, None]
