"""Air3D: relative dynamics of an evader (control) and a pursuer (disturbance)."""

from __future__ import annotations

import dataclasses
from typing import ClassVar

import jax.numpy as jnp
import numpy as np

from reachjax.systems.base import System, angle_var, register_static_pytree, smooth_norm, speed_target_bound


@register_static_pytree
@dataclasses.dataclass(frozen=True)
class Air3D(System):
    """State ``(x, y, psi)`` of the pursuer relative to the evader.

    ``x' = -v + v cos psi + u y, y' = v sin psi - u x, psi' = d - u``,
    ``|u|, |d| <= w``. Avoid ``l = norm(x, y) - R``: the evader maximises, the
    pursuer minimises.
    """

    mode: str = "avoid"
    velocity: float = 0.75
    omega_max: float = 3.0
    radius: float = 0.25
    angle_alpha_factor: float = 1.2
    t_max: float = 1.1

    name: ClassVar[str] = "air3d"
    state_dim: ClassVar[int] = 3
    control_dim: ClassVar[int] = 1
    disturbance_dim: ClassVar[int] = 1
    angle_dims: ClassVar[tuple[int, ...]] = (2,)
    state_names: ClassVar[tuple[str, ...]] = ("x", "y", "psi")
    modes: ClassVar[tuple[str, ...]] = ("avoid",)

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
        return jnp.stack([
            -v + v * jnp.cos(x[2]) + u[0] * x[1],
            v * jnp.sin(x[2]) - u[0] * x[0],
            d[0] - u[0],
        ])

    def target(self, x):
        return smooth_norm(x[:2]) - self.radius

    def target_lower_bound(self, x, steps_left, dt):
        """The ``u``-rotation part of the Euler step never shrinks ``norm(x, y)``; the rest
        has norm ``<= 2 v``."""
        return speed_target_bound(self.target(x), x[:2], 2 * self.velocity, steps_left, dt)

    def _control_switch(self, x, p):
        return p[0] * x[1] - p[1] * x[0] - p[2]

    def hamiltonian(self, x, p):
        v, w = self.velocity, self.omega_max
        return (w * jnp.abs(self._control_switch(x, p)) - w * jnp.abs(p[2])
                + v * (jnp.cos(x[2]) - 1.0) * p[0] + v * jnp.sin(x[2]) * p[1])

    def optimal_control(self, x, p):
        return (self.omega_max * jnp.sign(self._control_switch(x, p)))[None]

    def optimal_disturbance(self, x, p):
        return (-self.omega_max * jnp.sign(p[2]))[None]

    def control_samples(self, num, seed=0):
        return np.linspace(-self.omega_max, self.omega_max, num)[:, None]

    def disturbance_samples(self, num, seed=0):
        return np.linspace(-self.omega_max, self.omega_max, num)[:, None]
