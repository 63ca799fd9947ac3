"""Planar rocket landing on a pad (6D reach problem)."""

from __future__ import annotations

import dataclasses
from typing import ClassVar

import jax.numpy as jnp
import numpy as np

from reachjax.systems.base import TARGET_BOUND_MARGIN, System, smooth_norm

GRAVITY = 9.81


@dataclasses.dataclass(frozen=True)
class RocketLanding(System):
    """State ``(px, py, th, vx, vy, om)``, thrust ``u = (u1, u2)`` with ``norm(u) <= u_max``.

    ``vx' = u1 cos th - u2 sin th``, ``vy' = u1 sin th + u2 cos th - g``,
    ``om' = 0.3 u1``. Target: ``lam = max(|px| - 20, py - 20)``, scaled by 1/150
    above zero and 1/10 below. The control minimises (reach).
    """

    mode: str = "reach"  # type: ignore[assignment]  # a Mode after __post_init__
    thrust_max: float = 250.0
    pad_half_width: float = 20.0
    pad_height: float = 20.0
    t_max: float = 1.0

    name: ClassVar[str] = "rocket_landing"
    state_dim: ClassVar[int] = 6
    control_dim: ClassVar[int] = 2
    angle_dims: ClassVar[tuple[int, ...]] = (2,)
    state_names: ClassVar[tuple[str, ...]] = ("px", "py", "theta", "vx", "vy", "omega")
    modes: ClassVar[tuple[str, ...]] = ("reach",)
    state_test_range: ClassVar[tuple] = ((-150.0, 150.0), (10.0, 150.0), (-np.pi, np.pi),
                                         (-200.0, 200.0), (-200.0, 200.0), (-10.0, 10.0))

    def dynamics(self, x, u, d):
        c, s = jnp.cos(x[2]), jnp.sin(x[2])
        return jnp.stack([
            x[3], x[4], x[5],
            u[0] * c - u[1] * s,
            u[0] * s + u[1] * c - GRAVITY,
            0.3 * u[0],
        ])

    def target(self, x):
        lam = jnp.maximum(jnp.abs(x[0]) - self.pad_half_width, x[1] - self.pad_height)
        return jnp.where(lam >= 0, lam / 150.0, lam / 10.0)

    def target_lower_bound(self, x, steps_left, dt):
        """``|a_x| <= u_max`` and ``|a_y| <= u_max + g``, so after ``s`` steps
        ``|dp_x| <= dt (s |v_x| + u_max dt s (s - 1) / 2)`` (likewise ``y``); ``lam`` of the
        shrunk distances, minus a float32 margin, mapped through ``l``'s scaling."""
        s = steps_left.astype(x.dtype)
        acc_x, acc_y = self.thrust_max, self.thrust_max + GRAVITY
        drift = dt * s * (1 + TARGET_BOUND_MARGIN)
        quad = dt * dt * s * jnp.maximum(s - 1, 0) / 2 * (1 + TARGET_BOUND_MARGIN)
        dx = drift * jnp.abs(x[3]) + quad * acc_x
        dy = drift * jnp.abs(x[4]) + quad * acc_y
        margin = TARGET_BOUND_MARGIN * (1.0 + jnp.abs(x[0]) + jnp.abs(x[1]) + dx + dy)
        lam = jnp.maximum(jnp.abs(x[0]) - dx - self.pad_half_width, x[1] - dy - self.pad_height) - margin
        return jnp.where(lam >= 0, lam / 150.0, lam / 10.0)

    def _thrust_direction(self, x, p):
        c, s = jnp.cos(x[2]), jnp.sin(x[2])
        a = p[3] * c + p[4] * s + 0.3 * p[5]
        b = -p[3] * s + p[4] * c
        return jnp.stack([a, b])

    def hamiltonian(self, x, p):
        drift = p[0] * x[3] + p[1] * x[4] + p[2] * x[5] - GRAVITY * p[4]
        return drift - self.thrust_max * smooth_norm(self._thrust_direction(x, p))

    def optimal_control(self, x, p):
        ab = self._thrust_direction(x, p)
        n = smooth_norm(ab)
        steer = (n > 0) | jnp.isnan(n)  # a NaN gradient gives a NaN thrust, never a silent zero
        return jnp.where(steer, -self.thrust_max * ab / jnp.where(steer, n, 1.0), 0.0)

    def control_samples(self, num, seed=0):
        rng = np.random.default_rng(seed)
        ang = np.linspace(-np.pi, np.pi, num // 2, endpoint=False)
        rim = self.thrust_max * np.stack([np.cos(ang), np.sin(ang)], -1)
        r = self.thrust_max * np.sqrt(rng.uniform(size=num - num // 2))
        phi = rng.uniform(-np.pi, np.pi, size=num - num // 2)
        return np.concatenate([rim, np.stack([r * np.cos(phi), r * np.sin(phi)], -1)])
