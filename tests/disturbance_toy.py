"""A toy problem whose learned value is wrong about the disturbance (tests of disturbance models).

State ``(p, q)``: ``p' = u`` (the control, in ``[-1, 1]``), ``q' = d`` (the disturbance, in
``[-1, 1]``); the failure set is ``q >= 1.2`` (avoid: ``l = 1.2 - q``), the test box ``[-1, 1]^2``
and the horizon 2.5 s. ``BlindValue`` ignores ``q``: its ``d*`` is the box's midpoint 0, so under
the learned disturbance every state stays safe, while ``d = +1`` reaches ``q >= 1.2`` from every
state of the box within 2.2 s.
"""

from __future__ import annotations

import dataclasses
from typing import ClassVar

import jax.numpy as jnp

import reachjax as rj
from reachjax.systems import ControlAffineSystem


@dataclasses.dataclass(frozen=True)
class Slide2D(ControlAffineSystem):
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
