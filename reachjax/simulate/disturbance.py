"""Disturbance models of a rollout: who plays ``d`` (docs/method.md §9).

A rollout steps ``x + dt f(x, u, d)`` with the control ``u`` of the learned policy. The
disturbance (systems with ``disturbance_dim > 0``) is one of:

- ``LearnedDisturbance()``: the learned value's own ``d*(x, grad V)`` (the default, unchanged rollouts);
- ``SampledDisturbance(seed, hold_steps)``: uniform in the system's ``disturbance_bounds``, a fresh draw
  every ``hold_steps`` Euler steps; the draws of a trajectory come from
  ``fold_in(stream_key(seed, Stream.DISTURBANCE), bits of x0...)`` branched by the segment
  index, so they depend only on the seed and the (wrapped, float32) initial state;
- ``PolicyDisturbance(fn)``: a user's JAX callable ``fn(t, x) -> (disturbance_dim,)``, ``t`` the
  time-to-go in seconds. It must stay in the box: ``check`` probes it on test-box states, and
  in a rollout a value outside the box by more than ``tolerance`` (relative to the box's
  half-width) turns the trajectory non-finite, after which the rollout replays those
  trajectories and raises a ValueError naming ``disturbance`` (never clipped, never silent);
- ``SignalDisturbance(segments)``: a piecewise-constant signal per trajectory (the adversarial
  search's, ``reachjax.search.adversary``), held over ``segments`` equal parts of the horizon.

A model is bound to one trajectory by ``bind(value, x0, t_top, dt)``: a ``DisturbedValue``
whose policy is ``(u of value, d of the model)``; rollouts vmap the binding over ``x0``.
Systems with ``disturbance_dim == 0`` reduce every model to ``LearnedDisturbance`` (``effective``).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any, ClassVar

import jax
import jax.numpy as jnp
import numpy as np

from reachjax.systems.base import System, register_static_pytree
from reachjax.types import Array, ArrayLike
from reachjax.util.streams import Stream, stream_key
from reachjax.value.base import Value

__all__ = ["DISTURBANCE_NAMES", "DisturbanceModel", "DisturbedValue", "LearnedDisturbance", "PolicyDisturbance",
           "SampledDisturbance", "SignalDisturbance", "as_disturbance", "disturbance_box", "effective"]

#: Names ``as_disturbance`` accepts (``"adversarial"`` is resolved by ``reachjax.search.adversary``).
DISTURBANCE_NAMES = ("learned", "sampled", "adversarial")
_STATIC = {"static": True}


class DisturbanceModel:
    """Base of the disturbance models (frozen dataclasses, static pytrees: hashable settings)."""

    name: ClassVar[str] = ""
    #: whether the model uses per-trajectory data (rollouts then bind it per initial state)
    per_trajectory: ClassVar[bool] = True

    @property
    def is_learned(self) -> bool:
        return False

    def describe(self) -> dict[str, Any]:
        """JSON record: ``model``, its settings and ``reproducible`` (from the results file alone)."""
        return {"model": self.name, "reproducible": True}

    def trajectory_data(self, x0: Array) -> Any:
        """Per-trajectory data of the initial state ``x0`` (None by default)."""
        return None

    def disturbance(self, bound: DisturbedValue, t: ArrayLike, x: Array) -> Array:
        """``(disturbance_dim,)`` disturbance at time-to-go ``t`` and state ``x``."""
        raise NotImplementedError

    def bind(self, value: Value, x0: Array, t_top: ArrayLike, dt: ArrayLike) -> Value:
        """``value`` with this disturbance for the trajectory from ``x0`` (``value`` itself for
        ``LearnedDisturbance``)."""
        return DisturbedValue(value, self, self.trajectory_data(x0), jnp.asarray(t_top, jnp.float32),
                              jnp.asarray(dt, jnp.float32))

    def check(self, system: System, horizon: float) -> None:
        """Raise a ValueError when the model cannot drive ``system`` (default: needs a box)."""
        disturbance_box(system)


@register_static_pytree
@dataclasses.dataclass(frozen=True)
class LearnedDisturbance(DisturbanceModel):
    """The learned value's own ``d*(x, grad V)``: rollouts as without a model."""

    name: ClassVar[str] = "learned"
    per_trajectory: ClassVar[bool] = False

    @property
    def is_learned(self) -> bool:
        return True

    def bind(self, value: Value, x0: Array, t_top: ArrayLike, dt: ArrayLike) -> Value:
        return value

    def check(self, system: System, horizon: float) -> None:
        return None


@register_static_pytree
@dataclasses.dataclass(frozen=True)
class SampledDisturbance(DisturbanceModel):
    """Uniform disturbances in the box, redrawn every ``hold_steps`` Euler steps.

    Attributes:
        seed: root of the ``Stream.DISTURBANCE`` stream (``verify`` uses its own seed for ``"sampled"``).
        hold_steps: Euler steps each draw is held for (1: a fresh draw every step).
    """

    seed: int = 0
    hold_steps: int = 1
    name: ClassVar[str] = "sampled"

    def __post_init__(self):
        if isinstance(self.seed, bool) or not (isinstance(self.seed, (int, np.integer)) and 0 <= self.seed < 2 ** 63):
            raise ValueError(f"disturbance seed must be an integer in [0, 2**63); got seed={self.seed!r}")
        if isinstance(self.hold_steps, bool) or not (isinstance(self.hold_steps, (int, np.integer))
                                                     and self.hold_steps >= 1):
            raise ValueError(f"hold_steps must be a positive integer; got hold_steps={self.hold_steps!r}")

    def describe(self) -> dict[str, Any]:
        return {"model": self.name, "seed": int(self.seed), "hold_steps": int(self.hold_steps),
                "distribution": "uniform in disturbance_bounds", "reproducible": True}

    def trajectory_data(self, x0: Array) -> Any:
        key = stream_key(int(self.seed), Stream.DISTURBANCE)
        bits = jax.lax.bitcast_convert_type(jax.lax.stop_gradient(x0).astype(jnp.float32), jnp.uint32)
        for i in range(bits.shape[0]):
            key = jax.random.fold_in(key, bits[i])
        return key

    def disturbance(self, bound: DisturbedValue, t: ArrayLike, x: Array) -> Array:
        lo, hi = disturbance_box(bound.system)
        segment = step_index(bound, t) // self.hold_steps
        draw = jax.random.uniform(jax.random.fold_in(bound.data, segment), (len(lo),), jnp.float32)
        return (jnp.asarray(lo, jnp.float32) + draw * jnp.asarray(hi - lo, jnp.float32)).astype(x.dtype)


@register_static_pytree
@dataclasses.dataclass(frozen=True)
class PolicyDisturbance(DisturbanceModel):
    """A user's disturbance policy ``fn(t, x) -> (disturbance_dim,)`` (``t``: time-to-go, s).

    Attributes:
        fn: the JAX callable (static: jit reuses code compiled for the same function object).
        tolerance: allowed excess over the box, relative to its half-width (float32 rounding).
    """

    fn: Callable = dataclasses.field(metadata=_STATIC)
    tolerance: float = 1e-5
    name: ClassVar[str] = "policy"
    per_trajectory: ClassVar[bool] = False

    def __post_init__(self):
        if not callable(self.fn):
            raise ValueError(f"disturbance must be 'learned', 'sampled', 'adversarial', a model or a callable "
                             f"d(t, x); got {self.fn!r}")

    @property
    def qualified_name(self) -> str:
        fn = self.fn
        return f"{getattr(fn, '__module__', '?')}.{getattr(fn, '__qualname__', type(fn).__name__)}"

    def describe(self) -> dict[str, Any]:
        return {"model": self.name, "callable": self.qualified_name, "tolerance": self.tolerance,
                "reproducible": False, "note": "a user's callable: recorded by name, not reproducible from this file"}

    def excess(self, system: System, t: ArrayLike, x: Array) -> tuple[Array, Array]:
        """``(d, excess)``: the callable's value and how far it leaves the box, in half-widths."""
        lo, hi = disturbance_box(system)
        d = jnp.asarray(self.fn(t, x))
        if d.shape != (system.disturbance_dim,):
            raise ValueError(f"disturbance {self.qualified_name}(t, x) must return shape "
                             f"({system.disturbance_dim},) (disturbance_dim,); got {d.shape}")
        half = jnp.asarray(np.maximum((hi - lo) / 2, 1e-30), jnp.float32)
        over = jnp.maximum(jnp.asarray(lo, jnp.float32) - d, d - jnp.asarray(hi, jnp.float32)) / half
        return d.astype(x.dtype), jnp.max(jnp.where(jnp.isnan(d), jnp.inf, over), initial=-jnp.inf)

    def disturbance(self, bound: DisturbedValue, t: ArrayLike, x: Array) -> Array:
        d, over = self.excess(bound.system, t, x)
        return jnp.where(over > self.tolerance, jnp.nan, d)  # outside the box: the trajectory turns NaN

    def check(self, system: System, horizon: float, probes: int = 256) -> None:
        """Probe ``fn`` on ``probes`` test-box states at time-to-go ``0``, ``horizon / 2`` and ``horizon``."""
        disturbance_box(system)
        states = system.sample_test_box(stream_key(0, Stream.DISTURBANCE, 1), probes)
        for t in (0.0, horizon / 2, horizon):
            _, traced = jax.vmap(lambda x, t=t: self.excess(system, jnp.float32(t), x))(states)
            over = np.asarray(traced)
            if np.any(over > self.tolerance):
                row = int(np.argmax(over))
                raise ValueError(f"disturbance {self.qualified_name} leaves the disturbance bounds "
                                 f"{_bounds_text(system)} of {system.name}: at time-to-go {t:g} and state "
                                 f"{np.asarray(states[row]).tolist()} it exceeds them by {float(over[row]):.3g} "
                                 "half-widths (it must return admissible disturbances; it is not clipped)")


@register_static_pytree
@dataclasses.dataclass(frozen=True)
class SignalDisturbance(DisturbanceModel):
    """A per-trajectory piecewise-constant signal: ``data`` is ``(segments, disturbance_dim)``,
    segment ``floor(k segments / K)`` at Euler step ``k`` of ``K`` (bound directly with
    ``DisturbedValue(value, SignalDisturbance(segments, steps), signal, t_top, dt)``)."""

    segments: int
    num_steps: int
    name: ClassVar[str] = "signal"

    def disturbance(self, bound: DisturbedValue, t: ArrayLike, x: Array) -> Array:
        segment = jnp.clip(step_index(bound, t) * self.segments // self.num_steps, 0, self.segments - 1)
        return bound.data[segment].astype(x.dtype)


@dataclasses.dataclass(frozen=True)
class DisturbedValue(Value):
    """``base`` with its disturbance replaced by ``model``'s (one trajectory; a pytree).

    Attributes:
        base: the value whose control drives the rollout.
        model: the disturbance model (static).
        data: the model's per-trajectory data (a key, a signal or None).
        t_top: float32 horizon (time-to-go at step 0); ``dt``: float32 Euler step.
    """

    base: Any
    model: DisturbanceModel = dataclasses.field(metadata=_STATIC)
    data: Any
    t_top: Any
    dt: Any

    @property
    def system(self) -> System:
        return self.base.system

    def value(self, t: ArrayLike, x: Array) -> Array:
        return self.base.value(t, x)

    def value_and_grad(self, t: ArrayLike, x: Array) -> tuple[Array, Array]:
        return self.base.value_and_grad(t, x)

    def policy(self, t: ArrayLike, x: Array) -> tuple[Array, Array]:
        u, _ = self.base.policy(t, x)
        return u, self.model.disturbance(self, t, x)

    def fingerprint(self) -> str:
        return self.base.fingerprint()


def step_index(bound: DisturbedValue, t: ArrayLike) -> Array:
    """Euler step ``k`` of time-to-go ``t = t_top - k dt`` (int32, rounded)."""
    return jnp.round((bound.t_top - t) / bound.dt).astype(jnp.int32)


def disturbance_box(system: System) -> tuple[np.ndarray, np.ndarray]:
    """``(lo, hi)`` float64 ``(disturbance_dim,)`` bounds of ``system``'s disturbance."""
    bounds = getattr(system, "disturbance_bounds", None)
    if bounds is None:
        raise ValueError(f"a disturbance model other than 'learned' needs the disturbance box of {system.name} "
                         "(a disturbance_bounds = ((lo, ...), (hi, ...)) attribute)")
    lo, hi = (np.asarray(b, np.float64).reshape(-1) for b in bounds)
    if lo.shape != (system.disturbance_dim,) or hi.shape != lo.shape or not np.all(hi >= lo):
        raise ValueError(f"{system.name}.disturbance_bounds must be ((lo,) * {system.disturbance_dim}, "
                         f"(hi,) * {system.disturbance_dim}) with lo <= hi; got {bounds!r}")
    return lo, hi


def _bounds_text(system: System) -> str:
    lo, hi = disturbance_box(system)
    return f"{lo.tolist()}..{hi.tolist()}"


def as_disturbance(disturbance: Any, seed: int = 0) -> DisturbanceModel:
    """One typed model from ``"learned"``, ``"sampled"`` (seeded by ``seed``), a model or a
    callable ``d(t, x)``; ``"adversarial"`` is resolved by ``reachjax.search.adversary``."""
    if disturbance is None or disturbance == "learned":
        return LearnedDisturbance()
    if isinstance(disturbance, str):
        if disturbance == "sampled":
            return SampledDisturbance(seed=seed)
        if disturbance == "adversarial":
            raise ValueError("disturbance='adversarial' is a search, not a rollout model: use "
                             "reachjax.search.adversary (verify and falsify accept it)")
        raise ValueError(f"disturbance must be one of {DISTURBANCE_NAMES}, a model or a callable d(t, x); "
                         f"got {disturbance!r}")
    if isinstance(disturbance, DisturbanceModel):
        return disturbance
    if callable(disturbance):
        return PolicyDisturbance(disturbance)
    raise ValueError(f"disturbance must be one of {DISTURBANCE_NAMES}, a model or a callable d(t, x); "
                     f"got {type(disturbance).__name__}")


def effective(model: DisturbanceModel, system: System) -> DisturbanceModel:
    """``model``, or ``LearnedDisturbance()`` for a system without a disturbance."""
    return LearnedDisturbance() if system.disturbance_dim == 0 else model


def raise_if_left_bounds(model: DisturbanceModel, value: Value, states: np.ndarray, nonfinite: np.ndarray,
                         horizon: float, dt: float) -> None:
    """After a rollout under a ``PolicyDisturbance``: replay the non-finite trajectories and raise a
    ValueError naming ``disturbance`` where the callable left the box on the way."""
    if not isinstance(model, PolicyDisturbance) or not np.any(nonfinite):
        return
    x0 = jnp.asarray(np.asarray(states)[np.asarray(nonfinite)][:1024])
    num_steps = round(horizon / dt)
    times = jnp.asarray((horizon - dt * np.arange(num_steps)).astype(np.float32))
    worst = np.asarray(_replay_excess(value, model, x0, times, np.float32(dt)))
    if np.any(worst > model.tolerance):
        row = int(np.argmax(worst))
        raise ValueError(f"disturbance {model.qualified_name} left the disturbance bounds "
                         f"{_bounds_text(value.system)} of {value.system.name} during the rollout from "
                         f"{np.asarray(x0[row]).tolist()} (by {float(worst[row]):.3g} half-widths); it must return "
                         "admissible disturbances (it is not clipped)")


@jax.jit
def _replay_excess(value, model, x0, times, dt):
    """``(n,)`` largest excess of the user's disturbance over the box along each trajectory."""
    system = value.system

    def one(x):
        def body(carry, t):
            x, worst = carry
            u, _ = value.policy(t, x)
            d, over = model.excess(system, t, x)
            x = system.wrap(x + dt * system.dynamics(x, u, d))
            return (x, jnp.maximum(worst, over)), None

        (_, worst), _ = jax.lax.scan(body, (x, -jnp.inf), times)
        return worst

    return jax.vmap(one)(x0)

