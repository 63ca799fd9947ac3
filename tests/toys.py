"""The toy systems the tests share (``from tests.toys import Cart``), each declared once.

Beside them, ``tests/user_system.py`` is a system as a user writes it outside reachjax, named
by its import path ``tests.user_system:Drift2D`` on the command line.

- ``Cart``: ``x' = v, v' = u``, a control-affine double integrator that avoids a wall;
- ``PlainCart``: the same cart as a plain ``System`` (hand-written H and u*, no input samples);
- ``Drifting``: a point pushed by a class-attribute wind (the rollout-cache keys);
- ``Corridor``: ``x' = u + d`` on a line, with a closed-form value function;
- ``Line1D``: a 1-D problem with a known value in every mode (the HJB residuals);
- ``Offset``: a box off the origin with one angle (the network normalisation);
- ``Clock2D``: a clock that violates iff a rollout runs for >= 0.5 s (``CLOCK``: its all-safe
  value; the whole-tube horizons);
- ``Slide2D`` and ``BlindValue``: a disturbance that breaks every state and a value blind to it
  (the disturbance models).
"""

from __future__ import annotations

import dataclasses
from typing import ClassVar

import jax.numpy as jnp
import numpy as np

import reachjax as rj
from reachjax.systems import System
from reachjax.systems.base import register_static_pytree
from reachjax.value.base import ValueFunction
from tests.user_system import Drift2D


@dataclasses.dataclass(frozen=True)
class Cart(rj.ControlAffineSystem):
    """``x' = v, v' = u``, ``|u| <= u_max``: avoid ``x >= 0.5``."""

    mode: str = "avoid"
    u_max: float = 1.0
    t_max: float = 1.0
    name: ClassVar[str] = "cart"
    state_dim: ClassVar[int] = 2
    control_dim: ClassVar[int] = 1
    state_test_range: ClassVar[tuple] = ((-1.0, 1.0), (-1.0, 1.0))

    @property
    def control_bounds(self):
        return (-self.u_max,), (self.u_max,)

    def drift(self, x):
        return jnp.stack([x[1], jnp.zeros_like(x[1])])

    def control_matrix(self, x):
        return jnp.array([[0.0], [1.0]], x.dtype)

    def target(self, x):
        return 0.5 - x[0]


@dataclasses.dataclass(frozen=True)
class PlainCart(rj.System):
    """A plain ``System``: hand-written dynamics, H and u*, no input samples."""

    mode: str = "avoid"
    t_max: float = 1.0
    name: ClassVar[str] = "plain_cart"
    state_dim: ClassVar[int] = 2
    control_dim: ClassVar[int] = 1
    state_test_range: ClassVar[tuple] = ((-1.0, 1.0), (-1.0, 1.0))

    def dynamics(self, x, u, d):
        return jnp.stack([x[1], u[0]])

    def target(self, x):
        return 0.5 - x[0]

    def hamiltonian(self, x, p):
        return p[0] * x[1] + jnp.abs(p[1])

    def optimal_control(self, x, p):
        return jnp.sign(p[1])[None]


@dataclasses.dataclass(frozen=True)
class Drifting(rj.ControlAffineSystem):
    """A point pushed by a wind of speed ``wind`` (a class attribute) towards the target disc."""

    mode: str = "avoid"
    t_max: float = 1.0
    name: ClassVar[str] = "drifting"
    state_dim: ClassVar[int] = 2
    control_dim: ClassVar[int] = 2
    state_test_range: ClassVar[tuple] = ((-1.0, 1.0), (-1.0, 1.0))
    control_bounds: ClassVar[tuple] = ((-0.2, -0.2), (0.2, 0.2))
    wind: ClassVar[float] = 0.0

    def drift(self, x):
        return jnp.array([-self.wind, 0.0], x.dtype)

    def control_matrix(self, x):
        return jnp.eye(2, dtype=x.dtype)

    def target(self, x):
        return jnp.sqrt(jnp.sum(jnp.square(x - jnp.array([-0.6, 0.0], x.dtype))) + 1e-12) - 0.2


@dataclasses.dataclass(frozen=True)
class Corridor(rj.ControlAffineSystem):
    """``x' = u + d``, ``|u| <= 1``, ``|d| <= 2``: the disturbance wins at net speed 1.

    Avoid the target ``|x| <= R``. Closed form: ``V(t, x) = max(|x| - t, 0) - R``, so the safe
    set at ``T = 1`` is ``|x| >= 1 + R``: with ``R = 0.25`` on the box ``[-3, 3]`` it holds
    ``(3 - 1.25) / 3 = 0.58333`` of the box, and every rollout from it is safe.
    """

    mode: str = "avoid"
    radius: float = 0.25
    t_max: float = 1.0
    control_bounds: tuple = ((-1.0,), (1.0,))
    disturbance_bounds: tuple = ((-2.0,), (2.0,))
    name: ClassVar[str] = "corridor"
    state_dim: ClassVar[int] = 1
    control_dim: ClassVar[int] = 1
    disturbance_dim: ClassVar[int] = 1
    state_test_range: ClassVar[tuple] = ((-3.0, 3.0),)

    def drift(self, x):
        return jnp.zeros((1,), x.dtype)

    def control_matrix(self, x):
        return jnp.ones((1, 1), x.dtype)

    def disturbance_matrix(self, x):
        return jnp.ones((1, 1), x.dtype)

    def target(self, x):
        return jnp.abs(x[0]) - self.radius


@register_static_pytree
@dataclasses.dataclass(frozen=True)
class Line1D(System):
    """1D test problem with a known value: ``H(x, p) = -c |p|`` in every mode.

    Read as ``x' = u + d`` with ``|u| <= a`` and ``|d| <= a + c``: the disturbance (or, for
    reach, the control) moves the state towards the origin at net speed ``c``. With
    ``l = |x| - R`` and ``g = W - x`` (no-go set ``x >= W``), the tubes are
    ``V = max(|x| - c t, 0) - R`` (avoid, reach) and ``max(that, x - W)`` (reach-avoid).
    """

    mode: str = "reach"
    speed: float = 1.0
    radius: float = 0.25
    wall: float = 2.0
    t_max: float = 1.0

    name: ClassVar[str] = "line1d"
    state_dim: ClassVar[int] = 1
    control_dim: ClassVar[int] = 1
    modes: ClassVar[tuple[str, ...]] = ("avoid", "reach", "reach_avoid")

    @property
    def state_test_range(self):
        return ((-3.0, 3.0),)

    @property
    def state_mean(self):
        return (0.0,)

    @property
    def state_var(self):
        return (3.0,)

    def dynamics(self, x, u, d):
        return -self.speed * jnp.sign(x)

    def target(self, x):
        return jnp.abs(x[0]) - self.radius

    def avoid_set(self, x):
        return self.wall - x[0]

    def hamiltonian(self, x, p):
        return -self.speed * jnp.abs(p[0])

    def optimal_control(self, x, p):
        return -jnp.sign(p)


@dataclasses.dataclass(frozen=True)
class Offset(rj.ControlAffineSystem):
    """A user's system: a box off the origin and one angle."""

    mode: str = "avoid"
    t_max: float = 1.0
    name: ClassVar[str] = "offset"
    state_dim: ClassVar[int] = 3
    control_dim: ClassVar[int] = 1
    angle_dims: ClassVar[tuple] = (2,)
    state_test_range: ClassVar[tuple] = ((0.0, 4.0), (-1.0, 3.0), (-np.pi, np.pi))
    control_bounds: tuple = ((-1.0,), (1.0,))

    def drift(self, x):
        return jnp.zeros(3, x.dtype)

    def control_matrix(self, x):
        return jnp.ones((3, 1), x.dtype)

    def target(self, x):
        return x[0] - 1.0


@dataclasses.dataclass(frozen=True)
class Clock2D(Drift2D):
    """``c' = 1`` from ``c`` in ``[0, 0.01]``, avoid ``c >= 0.475``: a rollout violates iff it
    runs for time-to-go ``t >= 0.5`` (at ``dt = 0.05``), whatever its state."""

    t_max: float = 1.0
    name: ClassVar[str] = "clock2d"

    @property
    def state_test_range(self):
        return ((0.0, 0.01), (-1.0, 1.0))

    def drift(self, x):
        return jnp.stack([jnp.ones((), x.dtype), jnp.zeros((), x.dtype)])

    def control_matrix(self, x):
        return jnp.zeros((2, 2), x.dtype)

    def target(self, x):
        return 0.475 - x[0]


register_static_pytree(Clock2D)
CLOCK = ValueFunction(Clock2D(), lambda t, x: 1.0 + 0.0 * x[0], takes_params=False, name="all safe")


@dataclasses.dataclass(frozen=True)
class Slide2D(rj.ControlAffineSystem):
    """``p' = u``, ``q' = d``; fail once ``q >= edge``."""

    mode: str = "avoid"
    edge: float = 1.2
    t_max: float = 2.5

    name: ClassVar[str] = "slide2d"
    state_dim: ClassVar[int] = 2
    control_dim: ClassVar[int] = 1
    disturbance_dim: ClassVar[int] = 1
    state_names: ClassVar[tuple[str, ...]] = ("p", "q")
    modes: ClassVar[tuple[str, ...]] = ("avoid",)
    control_bounds: ClassVar[tuple] = ((-1.0,), (1.0,))
    disturbance_bounds: ClassVar[tuple] = ((-1.0,), (1.0,))
    state_test_range: ClassVar[tuple] = ((-1.0, 1.0), (-1.0, 1.0))
    state_mean: ClassVar[tuple] = (0.0, 0.0)
    state_var: ClassVar[tuple] = (1.0, 1.0)

    def drift(self, x):
        return jnp.zeros((2,), x.dtype)

    def control_matrix(self, x):
        return jnp.array([[1.0], [0.0]], x.dtype)

    def disturbance_matrix(self, x):
        return jnp.array([[0.0], [1.0]], x.dtype)

    def target(self, x):
        return self.edge - x[1]


@dataclasses.dataclass(frozen=True)
class BlindValue(rj.Value):
    """``V = 1 - 0.1 p^2``: positive on the box and blind to ``q``."""

    system: Slide2D = dataclasses.field(default_factory=Slide2D, metadata={"static": True})

    def value(self, t, x):
        return 1.0 - 0.1 * x[0] ** 2 + 0.0 * t

    def fingerprint(self) -> str:
        return "blind-value-slide2d"
