"""Dubins car with fixed speed and bounded turn rate, avoiding or reaching a disc."""

from __future__ import annotations

import dataclasses
from typing import ClassVar

import jax.numpy as jnp
import numpy as np

from reachjax.systems.base import System, angle_var, register_static_pytree, smooth_norm, speed_target_bound


@register_static_pytree
@dataclasses.dataclass(frozen=True)
class Dubins3D(System):
    """State ``(x, y, th)``; ``x' = v cos th, y' = v sin th, th' = u``, ``|u| <= w``.

    Target ``l = norm(x, y) - R``. Avoid: keep out of the disc; reach: enter it.
    """

    mode: str = "avoid"
    velocity: float = 0.6
    omega_max: float = 1.1
    radius: float = 0.25
    angle_alpha_factor: float = 1.2
    t_max: float = 1.0

    name: ClassVar[str] = "dubins3d"
    state_dim: ClassVar[int] = 3
    control_dim: ClassVar[int] = 1
    angle_dims: ClassVar[tuple[int, ...]] = (2,)
    state_names: ClassVar[tuple[str, ...]] = ("x", "y", "theta")
    modes: ClassVar[tuple[str, ...]] = ("avoid", "reach")

    @property
    def state_test_range(self):
        return ((-1.0, 1.0), (-1.0, 1.0), (-np.pi, np.pi))

    @property
    def state_mean(self):
        return (0.0, 0.0, 0.0)

    @property
    def state_var(self):
        return (1.0, 1.0, angle_var(self.angle_alpha_factor))

    def dynamics(self, x, u, d):
        v = self.velocity
        return jnp.stack([v * jnp.cos(x[2]), v * jnp.sin(x[2]), u[0]])

    def target(self, x):
        return smooth_norm(x[:2]) - self.radius

    def target_lower_bound(self, x, steps_left, dt):
        """The position moves ``v dt`` per step and ``l`` is 1-Lipschitz in it."""
        return speed_target_bound(self.target(x), x[:2], self.velocity, steps_left, dt)

    def hamiltonian(self, x, p):
        drift = self.velocity * (jnp.cos(x[2]) * p[0] + jnp.sin(x[2]) * p[1])
        return drift + self.mode.sign * self.omega_max * jnp.abs(p[2])

    def optimal_control(self, x, p):
        return (self.mode.sign * self.omega_max * jnp.sign(p[2]))[None]

    def control_samples(self, num, seed=0):
        return np.linspace(-self.omega_max, self.omega_max, num)[:, None]
