"""Air3D: relative dynamics of an evader (control) and a pursuer (disturbance)."""

from __future__ import annotations

import dataclasses
from typing import ClassVar

import jax.numpy as jnp
import numpy as np

from reachjax.systems.base import TARGET_BOUND_MARGIN, relative_heading_closing, smooth_norm, speed_target_bound
from reachjax.systems.control_affine import ControlAffineSystem


@dataclasses.dataclass(frozen=True)
class Air3D(ControlAffineSystem):
    """State ``(x, y, psi)`` of the pursuer relative to the evader.

    ``x' = -v + v cos psi + u y, y' = v sin psi - u x, psi' = d - u``,
    ``|u|, |d| <= w``: ``f = (-v + v cos psi, v sin psi, 0)``, ``G = (y, -x, -1)^T``,
    ``H = (0, 0, 1)^T``. Avoid ``l = norm(x, y) - R``: the evader maximises, the pursuer
    minimises.
    """

    mode: str = "avoid"  # type: ignore[assignment]  # a Mode after __post_init__
    velocity: float = 0.75
    omega_max: float = 3.0
    radius: float = 0.25
    t_max: float = 1.1

    name: ClassVar[str] = "air3d"
    state_dim: ClassVar[int] = 3
    control_dim: ClassVar[int] = 1
    disturbance_dim: ClassVar[int] = 1
    angle_dims: ClassVar[tuple[int, ...]] = (2,)
    state_names: ClassVar[tuple[str, ...]] = ("x", "y", "psi")
    modes: ClassVar[tuple[str, ...]] = ("avoid",)
    state_test_range: ClassVar[tuple] = ((-1.0, 1.0), (-1.0, 1.0), (-np.pi, np.pi))

    @property
    def control_bounds(self):
        return (-self.omega_max,), (self.omega_max,)

    @property
    def disturbance_bounds(self):
        return (-self.omega_max,), (self.omega_max,)

    def drift(self, x):
        v = self.velocity
        return jnp.stack([-v + v * jnp.cos(x[2]), v * jnp.sin(x[2]), jnp.zeros_like(x[2])])

    def control_matrix(self, x):
        return jnp.stack([x[1], -x[0], -jnp.ones_like(x[0])])[:, None]

    def disturbance_matrix(self, x):
        return jnp.array([[0.0], [0.0], [1.0]], x.dtype)

    def target(self, x):
        return smooth_norm(x[:2]) - self.radius

    def target_lower_bound(self, x, steps_left, dt):
        """The ``u``-rotation part of the Euler step never shrinks ``norm(x, y)``; the rest has
        norm ``2 v |sin(psi / 2)|`` with ``psi`` turning at most ``2 w``
        (``relative_heading_closing``); minus a float32 margin."""
        if not self.omega_max > 0:
            return speed_target_bound(self.target(x), x[:2], 2 * self.velocity, steps_left, dt)
        closing = relative_heading_closing(x[2], steps_left, dt, self.velocity, self.omega_max)
        return self.target(x) - closing - TARGET_BOUND_MARGIN * (1.0 + jnp.max(jnp.abs(x[:2])))

    def control_samples(self, num, seed=0):
        return np.linspace(-self.omega_max, self.omega_max, num)[:, None]

    def disturbance_samples(self, num, seed=0):
        return np.linspace(-self.omega_max, self.omega_max, num)[:, None]
