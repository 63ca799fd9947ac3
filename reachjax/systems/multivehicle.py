"""Three Dubins cars cooperating to avoid pairwise collisions (9D)."""

from __future__ import annotations

import dataclasses
import itertools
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

_NUM_CARS = 3
PAIRS = tuple(itertools.combinations(range(_NUM_CARS), 2))


@dataclasses.dataclass(frozen=True)
class MultiVehicle(ControlAffineSystem):
    """State ``(x1, y1, x2, y2, x3, y3, th1, th2, th3)``; each car is Dubins.

    Control affine: ``f = (v cos th_i, v sin th_i for each car, 0, 0, 0)``, ``G = (0; I_3)``,
    control box ``[-w, w]^3`` (``omega_max``). Target ``l = min over pairs of norm(p_i - p_j) -
    R``; all controls maximise (``u* = w sign(p_th)``).
    """

    mode: str = "avoid"  # type: ignore[assignment]  # a Mode after __post_init__
    velocity: float = 0.6
    omega_max: float = 1.1
    radius: float = 0.25
    t_max: float = 1.0

    name: ClassVar[str] = "multivehicle"
    state_dim: ClassVar[int] = 9
    control_dim: ClassVar[int] = 3
    angle_dims: ClassVar[tuple[int, ...]] = (6, 7, 8)
    state_names: ClassVar[tuple[str, ...]] = (
        "x1", "y1", "x2", "y2", "x3", "y3", "theta1", "theta2", "theta3")
    modes: ClassVar[tuple[str, ...]] = ("avoid",)
    state_test_range: ClassVar[tuple] = ((-1.0, 1.0),) * 6 + ((-np.pi, np.pi),) * 3

    @property
    def control_bounds(self):
        return (-self.omega_max,) * _NUM_CARS, (self.omega_max,) * _NUM_CARS

    def drift(self, x):
        th = x[6:9]
        vel = self.velocity * jnp.stack([jnp.cos(th), jnp.sin(th)], axis=-1).reshape(-1)
        return jnp.concatenate([vel, jnp.zeros_like(th)])

    def control_matrix(self, x):
        return jnp.concatenate([jnp.zeros((6, _NUM_CARS), x.dtype), jnp.eye(_NUM_CARS, dtype=x.dtype)])

    def target(self, x):
        pos = x[:6].reshape(_NUM_CARS, 2)
        dists = jnp.stack([smooth_norm(pos[i] - pos[j]) for i, j in PAIRS])
        return jnp.min(dists) - self.radius

    def target_lower_bound(self, x, steps_left, dt):
        """Per pair the larger of two bounds on ``norm(p_i - p_j)`` over the next ``s`` steps:
        ``norm(p_i - p_j) - 2 L`` (each car moves ``L = v s dt`` at most) and, since no car can
        reverse within its turn-rate bound (``turn_limited_reach``: car ``i`` stays in a disc of
        radius ``rho`` around ``p_i + mu h_i`` for some ``0 <= mu <= reach``, the same ``mu`` for
        every car), the distance from the origin to the segment ``p_i - p_j + mu (h_i - h_j)``
        minus ``2 rho``. Minus ``R`` and a float32 margin."""
        if not self.omega_max > 0:
            return speed_target_bound(self.target(x), x[:6], 2 * self.velocity, steps_left, dt)
        pos = x[:6].reshape(_NUM_CARS, 2)
        heading = jnp.stack([jnp.cos(x[6:9]), jnp.sin(x[6:9])], axis=-1)
        reach, radius, travel = turn_limited_reach(steps_left, dt, self.velocity, self.omega_max, x.dtype)
        pair = []
        for i, j in PAIRS:
            gap = pos[i] - pos[j]
            turned = segment_distance(gap, heading[i] - heading[j], reach) - 2 * radius
            pair.append(jnp.maximum(jnp.sqrt(jnp.sum(jnp.square(gap))) - 2 * travel, turned))
        return jnp.min(jnp.stack(pair)) - self.radius - TARGET_BOUND_MARGIN * (1.0 + jnp.max(jnp.abs(x[:6])))

    def control_samples(self, num, seed=0):
        per_axis = max(2, round(num ** (1 / 3)))
        g = np.linspace(-self.omega_max, self.omega_max, per_axis)
        return np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
