"""Adversarial disturbance search: per initial state, a disturbance signal that breaks safety.

For one state ``x0`` the search looks for a piecewise-constant disturbance ``d(t)`` (``segments``
equal parts of the horizon, inside the system's ``disturbance_bounds``) that minimises the oriented
rollout cost ``sign * J`` (``Mode.sign``: a violating cost is ``<= 0``) with the control policy
held fixed (``u`` computed on ``stop_gradient(x)``, as the falsifier's held-control gradient):

- ``restarts`` starting signals: the box's midpoint and uniform draws from the box, keyed by
  ``Stream.ADVERSARY`` branched by the bits of ``x0`` (results do not depend on batching);
- ``iterations`` steps of signed gradient descent ``z <- clip(z - step sign(grad), -1, 1)`` in
  box-normalised units, keeping the lowest cost seen (NaN counts as a violation).

The best signal of a state is then re-simulated with the plain float32 rollout
(``rollout_one`` with the signal, no held control): the state is a violation only if that
confirms it. A search is a lower bound on the worst case, never a proof of safety.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from reachjax.simulate.disturbance import (
    DisturbanceModel,
    DisturbedValue,
    SignalDisturbance,
    as_disturbance,
    disturbance_box,
)
from reachjax.simulate.rollouts import RolloutSettings, rollout_one, time_to_go_schedule, wrap_states
from reachjax.types import ArrayLike
from reachjax.util.chunking import chunked_map, clip_chunk
from reachjax.util.safe_load import validate_states
from reachjax.util.streams import Stream, stream_key
from reachjax.value.base import HeldControl, Value, as_value

__all__ = ["Adversarial", "AdversarySearch", "AdversarySettings", "adversarial_rollout", "resolve_disturbance",
           "signal_rollout"]


@dataclasses.dataclass(frozen=True)
class AdversarySettings:
    """How hard to search; hashes by value.

    Attributes:
        segments: pieces of the horizon the signal is constant on (>= 1).
        restarts: starting signals per state (the midpoint first, then uniform draws).
        iterations: signed-gradient steps from each start.
        step: step size in box-normalised units (the box is ``[-1, 1]``).
        seed: root of the ``Stream.ADVERSARY`` draws.
        chunk_size: states searched per compiled batch.
    """

    segments: int = 4
    restarts: int = 4
    iterations: int = 16
    step: float = 0.25
    seed: int = 0
    chunk_size: int = 256

    def __post_init__(self):
        for name, least in (("segments", 1), ("restarts", 1), ("iterations", 0), ("seed", 0), ("chunk_size", 1)):
            value = getattr(self, name)
            if isinstance(value, bool) or not (isinstance(value, (int, np.integer)) and value >= least):
                raise ValueError(f"{name} must be an integer >= {least}; got {name}={value!r}")
        if self.seed >= 2 ** 63:
            raise ValueError(f"seed must be an integer in [0, 2**63); got seed={self.seed!r}")
        if not (isinstance(self.step, (int, float)) and math.isfinite(self.step) and self.step > 0):
            raise ValueError(f"step must be a positive number (box-normalised units); got step={self.step!r}")

    @property
    def rollouts_per_state(self) -> int:
        """Trajectories simulated per state: ``restarts * (iterations + 1)`` searched, one confirming."""
        return self.restarts * (self.iterations + 1) + 1


@dataclasses.dataclass(frozen=True)
class Adversarial(DisturbanceModel):
    """``verify``'s ``disturbance="adversarial"``: the learned rollout and the search's signal."""

    settings: AdversarySettings = AdversarySettings()
    name = "adversarial"

    def describe(self) -> dict[str, Any]:
        return {"model": self.name, **dataclasses.asdict(self.settings), "reproducible": True,
                "note": "violation if the learned-disturbance rollout or the searched signal violates"}


@dataclasses.dataclass(frozen=True, eq=False)
class AdversarySearch:
    """Outcome of ``adversarial_rollout`` on ``n`` states.

    Attributes:
        unsafe: ``(n,)`` bool, the found signal violates in the plain rollout.
        costs: ``(n,)`` float32 plain-rollout cost under the found signal.
        signals: ``(n, segments, disturbance_dim)`` the found signals (real units).
        rollouts: trajectories simulated; ``wall_s``: seconds.
    """

    unsafe: np.ndarray
    costs: np.ndarray
    signals: np.ndarray
    rollouts: int
    wall_s: float


def resolve_disturbance(disturbance: Any, seed: int = 0) -> DisturbanceModel:
    """``as_disturbance``, plus ``"adversarial"`` / an ``AdversarySettings`` / an ``Adversarial``
    (``"adversarial"`` searches with ``AdversarySettings(seed=seed)``)."""
    if isinstance(disturbance, str) and disturbance == "adversarial":
        return Adversarial(AdversarySettings(seed=seed))
    if isinstance(disturbance, AdversarySettings):
        return Adversarial(disturbance)
    return as_disturbance(disturbance, seed)


def _schedule(system, rollout_settings: RolloutSettings):
    horizon = rollout_settings.resolve_horizon(system.t_max)
    num_steps = rollout_settings.num_steps(horizon)
    return jnp.asarray(time_to_go_schedule(horizon, rollout_settings.dt, num_steps)), np.float32(rollout_settings.dt)


def _signal_value(policy, signal, times, dt):
    model = SignalDisturbance(signal.shape[0], times.shape[0])
    return DisturbedValue(policy, model, signal, times[0], jnp.asarray(dt, jnp.float32))


def _search_one(policy, x0, times, dt, *, settings: AdversarySettings):
    """``(best signal (S, m), best oriented cost)`` of one state."""
    system = policy.system
    lo, hi = (jnp.asarray(a, jnp.float32) for a in disturbance_box(system))
    mid, half = (lo + hi) / 2, (hi - lo) / 2
    shape = (settings.segments, system.disturbance_dim)

    def cost(z):
        c, _ = rollout_one(_signal_value(HeldControl(policy), mid + half * z, times, dt), x0, times, dt)
        c = system.mode.sign * c
        return jnp.where(jnp.isnan(c), -jnp.inf, c)

    key = stream_key(settings.seed, Stream.ADVERSARY)
    for bit in jax.lax.bitcast_convert_type(jax.lax.stop_gradient(x0).astype(jnp.float32), jnp.uint32):
        key = jax.random.fold_in(key, bit)
    z = jax.random.uniform(key, (settings.restarts, *shape), jnp.float32, -1.0, 1.0).at[0].set(0.0)
    step = jnp.float32(settings.step)

    def body(carry, _):
        z, best_c, best_z = carry
        c, g = jax.vmap(jax.value_and_grad(cost))(z)
        better = c < best_c
        best_c = jnp.where(better, c, best_c)
        best_z = jnp.where(better[:, None, None], z, best_z)
        z = jnp.clip(z - step * jnp.sign(jnp.where(jnp.isfinite(g), g, 0.0)), -1.0, 1.0)
        return (z, best_c, best_z), None

    init = (z, jnp.full((settings.restarts,), jnp.inf), z)
    (z, best_c, best_z), _ = jax.lax.scan(body, init, None, length=settings.iterations)
    last = jax.vmap(cost)(z)
    better = last < best_c
    best_c, best_z = jnp.where(better, last, best_c), jnp.where(better[:, None, None], z, best_z)
    pick = jnp.argmin(best_c)
    return mid + half * best_z[pick], best_c[pick]


@functools.partial(jax.jit, static_argnames=("settings",))
def _search_chunk(policy, states, times, dt, *, settings):
    signals, _ = jax.vmap(functools.partial(_search_one, settings=settings), in_axes=(None, 0, None, None))(
        policy, states, times, dt)
    costs = jax.vmap(_plain_cost, in_axes=(None, 0, 0, None, None))(policy, states, signals, times, dt)
    return signals, costs


def _plain_cost(policy, x0, signal, times, dt):
    cost, _ = rollout_one(_signal_value(policy, signal, times, dt), x0, times, dt)
    return cost


_plain_costs = jax.jit(jax.vmap(_plain_cost, in_axes=(None, 0, 0, None, None)))


def adversarial_rollout(policy: Value, states: ArrayLike, settings: AdversarySettings = AdversarySettings(),
                        rollout_settings: RolloutSettings = RolloutSettings()) -> AdversarySearch:
    """Search a disturbance signal per state that makes its rollout violate (module docstring).

    Args:
        policy: the value function (an ``rj.Value``) whose control drives the rollouts.
        states: ``(n, state_dim)`` initial states; angles are wrapped first.
        settings: segments, restarts, iterations, step, seed, chunk size.
        rollout_settings: Euler step and horizon (as the certificate's rollouts).

    Returns:
        an ``AdversarySearch``; ``unsafe`` from the plain re-simulation of each found signal.
    """
    started = time.perf_counter()
    policy = as_value(policy, "policy")
    system = policy.system
    if system.disturbance_dim == 0:
        raise ValueError(f"{system.name} has no disturbance (disturbance_dim == 0): nothing to search")
    disturbance_box(system)
    states = validate_states(states, system.state_dim)
    times, dt = _schedule(system, rollout_settings)
    wrapped = np.asarray(wrap_states(system, jnp.asarray(states))) if len(states) else states
    width = settings.segments * system.disturbance_dim

    def block(x):
        signals, costs = _search_chunk(policy, jnp.asarray(x), times, dt, settings=settings)
        return np.asarray(signals).reshape(len(x), width), np.asarray(costs)

    with jax.default_matmul_precision("highest"):
        flat, costs = chunked_map(block, wrapped, clip_chunk(settings.chunk_size, max(len(states), 1)))
    signals = flat.reshape(len(states), settings.segments, system.disturbance_dim)
    return AdversarySearch(unsafe=np.asarray(system.violation(costs), bool), costs=costs, signals=signals,
                           rollouts=len(states) * settings.rollouts_per_state, wall_s=time.perf_counter() - started)


def signal_rollout(policy: Value, states: ArrayLike, signals: ArrayLike,
                   rollout_settings: RolloutSettings = RolloutSettings()) -> np.ndarray:
    """``(n,)`` float32 plain-rollout costs of ``states`` under per-state piecewise-constant
    ``signals`` ``(n, segments, disturbance_dim)`` (real units; checked to lie in the box)."""
    policy = as_value(policy, "policy")
    system = policy.system
    states = validate_states(states, system.state_dim)
    signals = np.asarray(signals, np.float32)
    if signals.ndim != 3 or signals.shape[0] != len(states) or signals.shape[2] != system.disturbance_dim:
        raise ValueError(f"signals must have shape ({len(states)}, segments, {system.disturbance_dim}); "
                         f"got {signals.shape}")
    lo, hi = disturbance_box(system)
    if np.any(signals < lo - 1e-6 * (hi - lo)) or np.any(signals > hi + 1e-6 * (hi - lo)):
        raise ValueError(f"signals must lie in the disturbance bounds {lo.tolist()}..{hi.tolist()}")
    if not len(states):
        return np.zeros((0,), np.float32)
    times, dt = _schedule(system, rollout_settings)
    with jax.default_matmul_precision("highest"):
        return np.asarray(_plain_costs(policy, wrap_states(system, jnp.asarray(states)), jnp.asarray(signals),
                                       times, dt))

