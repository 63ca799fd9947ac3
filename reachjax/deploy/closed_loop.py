"""Closed-loop simulation of a filter around a nominal controller: in the library and from the
exported artifact, with collision (violation) and intervention rates.

Both use the rollouts' model (docs/method.md §4): ``K = horizon / dt`` forward-Euler steps of
``x + dt f(x, u, d)`` from time-to-go ``horizon`` down to 0, angles wrapped after each step,
the cost ``J = min_k l(x_k)`` (reach-avoid: with the avoid term), a violation as the mode says.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from reachjax.certificates.scenario import clopper_pearson_interval
from reachjax.deploy.filter import FilteredPolicy, SafetyFilter
from reachjax.simulate.rollouts import (
    RolloutSettings,
    running_cost_init,
    running_cost_update,
    time_to_go_schedule,
)
from reachjax.simulate.sampling import SetSampler
from reachjax.systems.base import System
from reachjax.util.chunking import chunked_map, clip_chunk
from reachjax.util.safe_load import validate_states

__all__ = ["ClosedLoop", "Rate", "certified_states", "simulate_exported", "simulate_filter"]


@dataclasses.dataclass(frozen=True)
class Rate:
    """``k`` of ``n`` with the exact two-sided Clopper-Pearson interval at ``confidence``."""

    k: int
    n: int
    rate: float
    low: float
    high: float
    confidence: float

    @classmethod
    def of(cls, flags: np.ndarray, confidence: float = 0.95) -> Rate:
        k, n = int(np.sum(flags)), int(np.size(flags))
        low, high = clopper_pearson_interval(k, n, confidence)
        return cls(k, n, k / n if n else 0.0, float(low), float(high), float(confidence))


@dataclasses.dataclass(frozen=True)
class ClosedLoop:
    """Outcomes of closed-loop trajectories.

    Attributes:
        unsafe: ``(n,)`` bool, the violation flags (a collision, for multivehicle).
        costs: ``(n,)`` the cost ``J`` of each trajectory.
        active_fraction: ``(n,)`` fraction of the ``K`` steps at which the filter changed the input.
        trajectories: ``(m, K + 1, state_dim)`` of the first ``m`` states when asked for, else None.
    """

    unsafe: np.ndarray
    costs: np.ndarray
    active_fraction: np.ndarray
    trajectories: np.ndarray | None = None

    def collision_rate(self, confidence: float = 0.95) -> Rate:
        return Rate.of(self.unsafe, confidence)

    def intervention_rate(self) -> dict:
        """Mean fraction of steps with the filter active, and the fraction of trajectories with any."""
        return {"steps": float(np.mean(self.active_fraction)) if self.active_fraction.size else 0.0,
                "trajectories": float(np.mean(self.active_fraction > 0)) if self.active_fraction.size else 0.0}


def certified_states(safety_filter: SafetyFilter, num: int, key: jax.Array, *, horizon: float | None = None,
                     max_draws: int | None = None) -> np.ndarray:
    """``(num, state_dim)`` i.i.d. uniform states of the certified set ``S_level`` at time-to-go
    ``horizon`` (default ``t_max``), drawn with ``key`` (use a stream of its own)."""
    system = safety_filter.system
    t = float(system.t_max if horizon is None else horizon)
    states, _ = SetSampler(safety_filter.value, key, t).inside(safety_filter.level, num,
                                                               max_draws or max(100 * num, 100_000))
    return states


def _step(system: System, x, u, d, dt):
    return system.wrap(x + dt * system.dynamics(x, u, d))


def _trajectory(policy: FilteredPolicy, x0, times, dt):
    system, f = policy.system, policy.safety_filter
    cost0, worst0 = running_cost_init(system, x0)

    def step(carry, t_go):
        x, cost, worst, active_steps = carry
        u_nom = policy.nominal(t_go, x)
        u, active, d = f.apply(t_go, x, u_nom)
        if not policy.enabled:
            lo, hi = f.control_box(x.dtype)
            u, active = jnp.clip(jnp.asarray(u_nom, x.dtype).reshape(lo.shape), lo, hi), jnp.array(False)
        x_next = _step(system, x, u, d, dt)
        cost, worst = running_cost_update(system, cost, worst, x_next)
        return (x_next, cost, worst, active_steps + active.astype(jnp.int32)), x_next

    (_, cost, _, active), path = jax.lax.scan(step, (x0, cost0, worst0, jnp.int32(0)), times)
    return cost, active, jnp.concatenate([x0[None], path])


@jax.jit
def _chunk(policy, states, times, dt):
    cost, active, _ = jax.vmap(_trajectory, (None, 0, None, None))(policy, states, times, dt)
    return cost, active


@jax.jit
def _chunk_paths(policy, states, times, dt):
    return jax.vmap(_trajectory, (None, 0, None, None))(policy, states, times, dt)


def _schedule(system: System, settings: RolloutSettings):
    horizon = settings.resolve_horizon(system.t_max)
    k = settings.num_steps(horizon)
    return jnp.asarray(time_to_go_schedule(horizon, settings.dt, k)), np.float32(settings.dt), k


def simulate_filter(policy: FilteredPolicy, states, settings: RolloutSettings = RolloutSettings(), *,
                    keep: int = 0) -> ClosedLoop:
    """The loop of ``policy`` (``filter_policy(f, nominal)``; ``enabled=False``: the nominal alone)
    from ``(n, state_dim)`` states; ``keep`` first trajectories are returned whole."""
    if not isinstance(policy, FilteredPolicy):
        raise TypeError(f"policy must come from rj.deploy.filter_policy; got {type(policy).__name__}")
    system = policy.system
    x = np.asarray(jax.vmap(system.wrap)(jnp.asarray(validate_states(states, system.state_dim))))
    times, dt, k = _schedule(system, settings)
    with jax.default_matmul_precision("highest"):
        costs, active = chunked_map(lambda b: _chunk(policy, jnp.asarray(b), times, dt), x,
                                    clip_chunk(settings.chunk_size, len(x)))
        paths = None
        if keep:
            paths = np.asarray(_chunk_paths(policy, jnp.asarray(x[:keep]), times, dt)[2])
    return ClosedLoop(np.asarray(system.violation(costs)), costs, active / k, paths)


def simulate_exported(filter_fn: Callable, system: System, nominal: Callable, states,
                      settings: RolloutSettings = RolloutSettings(), *, keep: int = 0) -> ClosedLoop:
    """The same loop with the filter an exported artifact runs: ``filter_fn(t (b,), x (b, d),
    u_nominal (b, m)) -> (u, active)`` (``LoadedFilter.filter``), the plant simulated here by
    ``system`` (which must have no disturbance input: the artifact holds no disturbance model)."""
    if system.disturbance_dim:
        raise ValueError(f"{type(system).__name__} has a disturbance input; simulate_exported simulates the plant "
                         "without one (use simulate_filter, which applies the worst case d*)")
    times, dt, k = _schedule(system, settings)
    x = jax.vmap(system.wrap)(jnp.asarray(validate_states(states, system.state_dim)))
    nominal_b = jax.jit(jax.vmap(nominal))
    step = jax.jit(jax.vmap(lambda y, u: _step(system, y, u, jnp.zeros((0,), y.dtype), dt)))
    init = jax.jit(jax.vmap(lambda y: running_cost_init(system, y)))
    update = jax.jit(jax.vmap(lambda c, w, y: running_cost_update(system, c, w, y)))
    cost, worst = init(x)
    active_steps = np.zeros(len(x), np.int64)
    paths = [np.asarray(x[:keep])] if keep else []
    for t_go in np.asarray(times):
        t = jnp.full((x.shape[0],), t_go)
        u, active = filter_fn(np.asarray(t), np.asarray(x), np.asarray(nominal_b(t, x)))
        x = step(x, jnp.asarray(u))
        cost, worst = update(cost, worst, x)
        active_steps += np.asarray(active, bool)
        if keep:
            paths.append(np.asarray(x[:keep]))
    costs = np.asarray(cost)
    return ClosedLoop(np.asarray(system.violation(costs)), costs, active_steps / k,
                      np.stack(paths, axis=1) if keep else None)
