"""A system as a user writes it, outside reachjax: importable as ``tests.user_system:Drift2D``.

A point in the plane that steers its velocity in a box against a constant wind and avoids
(or reaches) a disc at the origin. Used by the command-line tests of user systems.
"""

from __future__ import annotations

import dataclasses
from typing import ClassVar

import jax.numpy as jnp

from reachjax.systems import ControlAffineSystem, smooth_norm
from reachjax.systems.base import register_static_pytree


@dataclasses.dataclass(frozen=True)
class Drift2D(ControlAffineSystem):
    """State ``(x, y)``; ``x' = wind + speed u1``, ``y' = speed u2``, ``u`` in ``[-1, 1]^2``."""

    mode: str = "avoid"
    speed: float = 0.5
    wind: float = 0.2
    radius: float = 0.3
    t_max: float = 0.5

    name: ClassVar[str] = "drift2d"
    state_dim: ClassVar[int] = 2
    control_dim: ClassVar[int] = 2
    state_names: ClassVar[tuple[str, ...]] = ("x", "y")
    modes: ClassVar[tuple[str, ...]] = ("avoid", "reach")
    control_bounds: ClassVar[tuple] = ((-1.0, -1.0), (1.0, 1.0))

    @property
    def state_test_range(self):
        return ((-1.0, 1.0), (-1.0, 1.0))

    @property
    def state_mean(self):
        return (0.0, 0.0)

    @property
    def state_var(self):
        return (1.0, 1.0)

    def drift(self, x):
        return jnp.stack([jnp.asarray(self.wind, x.dtype), jnp.zeros((), x.dtype)])

    def control_matrix(self, x):
        return self.speed * jnp.eye(2, dtype=x.dtype)

    def target(self, x):
        return smooth_norm(x) - self.radius


@dataclasses.dataclass(frozen=True)
class WrongHamiltonian(Drift2D):
    """``Drift2D`` whose Hamiltonian forgets the control term: ``check_system`` refuses it."""

    def hamiltonian(self, x, p):
        return p @ self.drift(x)


class NotASystem:
    """A class that is not a ``reachjax.systems.System``."""


for _cls in (Drift2D, WrongHamiltonian):
    try:  # subclassing may register the pytree already
        register_static_pytree(_cls)
    except ValueError:
        pass
