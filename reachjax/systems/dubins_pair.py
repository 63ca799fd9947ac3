"""Two Dubins cars of equal speed that both steer to avoid each other, in relative coordinates.

Cars ``i`` and ``j`` move as ``p' = v (cos th, sin th)``, ``th' = w`` with ``|w| <= w_max``.
In the frame of car ``i`` (origin at ``p_i``, x axis along its heading) car ``j`` sits at
``r = Rot(-th_i) (p_j - p_i)`` with relative heading ``psi = th_j - th_i``. Differentiating,
``d/dt Rot(-th_i) = -w_i J Rot(-th_i)`` with ``J`` the quarter turn, ``Rot(-th_i) p_i' =
(v, 0)`` and ``Rot(-th_i) p_j' = v (cos psi, sin psi)``, so

    x' = -v + v cos psi + w_i y,    y' = v sin psi - w_i x,    psi' = w_j - w_i,

Air3D's dynamics with the pursuer's turn rate ``w_j`` now on the avoiding side: both turn
rates are controls and both maximise ``V`` (cooperative avoidance). Collision:
``norm(r) = norm(p_i - p_j) <= R``, so ``l = norm(x, y) - R``. If this pair's BRT holds
``(x, y, psi)``, no pair of turn-rate signals avoids a collision within the horizon, so any
multi-car state holding that pair collides under every policy.
"""

from __future__ import annotations

import dataclasses
from typing import ClassVar

import jax.numpy as jnp
import numpy as np

from reachjax.systems.base import TARGET_BOUND_MARGIN, relative_heading_closing, smooth_norm, speed_target_bound
from reachjax.systems.control_affine import ControlAffineSystem


@dataclasses.dataclass(frozen=True)
class DubinsPair(ControlAffineSystem):
    """State ``(x, y, psi)`` of car ``j`` in the frame of car ``i``; controls ``(w_i, w_j)``.

    Control affine: ``f = (-v + v cos psi, v sin psi, 0)``, ``G = ((y, 0), (-x, 0), (-1, 1))``,
    control box ``[-w, w]^2`` (``omega_max``); both controls maximise.

    Attributes:
        velocity, omega_max, radius, t_max: as in ``MultiVehicle`` (same units).
        extent: the test box is ``[-extent, extent]^2 x [-pi, pi)``; it must hold every
            relative position from which a collision within ``t_max`` is unavoidable
            (``norm(r) <= radius + 2 velocity t_max`` suffices).
    """

    mode: str = "avoid"  # type: ignore[assignment]  # a Mode after __post_init__
    velocity: float = 0.6
    omega_max: float = 1.1
    radius: float = 0.25
    t_max: float = 1.0
    extent: float = 1.6

    name: ClassVar[str] = "dubins_pair"
    state_dim: ClassVar[int] = 3
    control_dim: ClassVar[int] = 2
    angle_dims: ClassVar[tuple[int, ...]] = (2,)
    state_names: ClassVar[tuple[str, ...]] = ("x", "y", "psi")
    modes: ClassVar[tuple[str, ...]] = ("avoid",)

    def __post_init__(self):
        super().__post_init__()
        reach = self.radius + 2 * self.velocity * self.t_max
        if not self.extent > reach:
            raise ValueError(f"extent must exceed radius + 2 velocity t_max = {reach:g} so the box holds the "
                             f"whole BRT; got extent={self.extent!r}")

    @classmethod
    def of(cls, system, extent: float | None = None) -> DubinsPair:
        """The pair problem of a ``MultiVehicle`` (same speed, turn rate, radius, horizon)."""
        reach = system.radius + 2 * system.velocity * system.t_max
        return cls(velocity=system.velocity, omega_max=system.omega_max, radius=system.radius, t_max=system.t_max,
                   extent=float(extent if extent is not None else round(reach + 0.15, 6)))

    @property
    def state_test_range(self):
        return ((-self.extent, self.extent), (-self.extent, self.extent), (-np.pi, np.pi))

    @property
    def control_bounds(self):
        return (-self.omega_max, -self.omega_max), (self.omega_max, self.omega_max)

    def drift(self, x):
        v = self.velocity
        return jnp.stack([-v + v * jnp.cos(x[2]), v * jnp.sin(x[2]), jnp.zeros_like(x[2])])

    def control_matrix(self, x):
        zero, one = jnp.zeros_like(x[0]), jnp.ones_like(x[0])
        return jnp.stack([jnp.stack([x[1], zero]), jnp.stack([-x[0], zero]), jnp.stack([-one, one])])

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
        per_axis = max(2, round(num ** 0.5))
        g = np.linspace(-self.omega_max, self.omega_max, per_axis)
        return np.stack(np.meshgrid(g, g, indexing="ij"), -1).reshape(-1, 2)

