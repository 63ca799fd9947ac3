"""Three Dubins cars cooperating to avoid pairwise collisions (9D)."""

from __future__ import annotations

import dataclasses
import itertools
from typing import ClassVar

import jax.numpy as jnp
import numpy as np

from reachjax.systems.base import System, angle_var, register_static_pytree, smooth_norm, speed_target_bound

_NUM_CARS = 3
PAIRS = tuple(itertools.combinations(range(_NUM_CARS), 2))


@register_static_pytree
@dataclasses.dataclass(frozen=True)
class MultiVehicle(System):
    """State ``(x1, y1, x2, y2, x3, y3, th1, th2, th3)``; each car is Dubins.

    Target ``l = min over pairs of norm(p_i - p_j) - R``; all controls maximise.
    """

    mode: str = "avoid"
    velocity: float = 0.6
    omega_max: float = 1.1
    radius: float = 0.25
    angle_alpha_factor: float = 1.2
    t_max: float = 1.0

    name: ClassVar[str] = "multivehicle"
    state_dim: ClassVar[int] = 9
    control_dim: ClassVar[int] = 3
    angle_dims: ClassVar[tuple[int, ...]] = (6, 7, 8)
    state_names: ClassVar[tuple[str, ...]] = (
        "x1", "y1", "x2", "y2", "x3", "y3", "theta1", "theta2", "theta3")
    modes: ClassVar[tuple[str, ...]] = ("avoid",)

    @property
    def state_test_range(self):
        return ((-1.0, 1.0),) * 6 + ((-np.pi, np.pi),) * 3

    @property
    def state_mean(self):
        return (0.0,) * 9

    @property
    def state_var(self):
        return (1.0,) * 6 + (angle_var(self.angle_alpha_factor),) * 3

    def dynamics(self, x, u, d):
        th = x[6:9]
        vel = self.velocity * jnp.stack([jnp.cos(th), jnp.sin(th)], axis=-1).reshape(-1)
        return jnp.concatenate([vel, u])

    def target(self, x):
        pos = x[:6].reshape(_NUM_CARS, 2)
        dists = jnp.stack([smooth_norm(pos[i] - pos[j]) for i, j in PAIRS])
        return jnp.min(dists) - self.radius

    def target_lower_bound(self, x, steps_left, dt):
        """Pairwise distances change by at most ``2 v dt`` per step."""
        return speed_target_bound(self.target(x), x[:6], 2 * self.velocity, steps_left, dt)

    def hamiltonian(self, x, p):
        th = x[6:9]
        drift = self.velocity * jnp.sum(jnp.cos(th) * p[0:6:2] + jnp.sin(th) * p[1:6:2])
        return drift + self.omega_max * jnp.sum(jnp.abs(p[6:9]))

    def optimal_control(self, x, p):
        return self.omega_max * jnp.sign(p[6:9])

    def control_samples(self, num, seed=0):
        per_axis = max(2, round(num ** (1 / 3)))
        g = np.linspace(-self.omega_max, self.omega_max, per_axis)
        return np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
