"""Closed-loop rollouts under the learned policy: forward Euler (diffrax), costs, chunking.

docs/method.md §4: ``K = T / dt`` Euler steps from time-to-go ``T`` down to ``0``; at
step ``k`` the policy queries ``V`` at time-to-go ``T - k dt``; angles are wrapped
after every step. Costs: avoid and reach ``J = min_k l(x_k)``; reach-avoid
``J = min_k max(l(x_k), max_{j <= k} -g(x_j))``; all ``K + 1`` states count. A trajectory
that turns non-finite before its outcome is decided gets the cost NaN, which every mode
counts as a violation (``nonfinite`` in the results; a warning names how many).

The diffrax Euler step runs on a unit step-index clock (``t0 = k``, ``t1 = k + 1``)
with the vector field pre-multiplied by ``dt``, so each update is exactly
``x + dt * f`` in float32 as in the reference simulator.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping
from typing import Any

import diffrax
import jax
import jax.numpy as jnp
import numpy as np

from reachjax.simulate.disturbance import DisturbanceModel, as_disturbance, effective, raise_if_left_bounds
from reachjax.systems.base import System, register_static_pytree
from reachjax.types import Array, ArrayLike
from reachjax.util.chunking import chunked_map, clip_chunk
from reachjax.util.presets import check_preset
from reachjax.util.safe_load import validate_states
from reachjax.value.base import Value, as_value, closed_loop_dynamics


@register_static_pytree
@dataclasses.dataclass(frozen=True)
class RolloutSettings:
    """Integration settings; hashes by value.

    Attributes:
        dt: Euler step, seconds (> 0, must divide the horizon).
        horizon: seconds of time-to-go to integrate; ``None`` uses the system's ``t_max``.
        chunk_size: trajectories per compiled batch (bounds memory).
        extrapolate: allow a horizon beyond the system's ``t_max`` (the value function is
            only trained up to ``t_max``; results then record the extrapolation).
    """

    dt: float = 0.0025
    horizon: float | None = None
    chunk_size: int = 1024
    extrapolate: bool = False

    def __post_init__(self):
        if not (isinstance(self.dt, (int, float)) and math.isfinite(self.dt) and self.dt > 0):
            raise ValueError(f"dt must be a positive number of seconds; got dt={self.dt!r}")
        if self.horizon is not None and not (math.isfinite(self.horizon) and self.horizon > 0):
            raise ValueError(f"horizon must be a positive number of seconds; got {self.horizon!r}")
        if not (isinstance(self.chunk_size, int) and self.chunk_size > 0):
            raise ValueError(f"chunk_size must be a positive integer; got {self.chunk_size!r}")
        if self.horizon is not None:
            self.num_steps(self.horizon)

    @classmethod
    def smoke(cls, **overrides: Any) -> RolloutSettings:
        """The ``"smoke"`` study preset: a coarse step (0.02 s) in chunks of 128."""
        return cls(**{**dict(dt=0.02, chunk_size=128), **overrides})

    @classmethod
    def preset(cls, name: str, **overrides: Any) -> RolloutSettings:
        """The study preset ``name`` (``STUDY_PRESETS``): ``smoke``, else the defaults (the paper's step)."""
        return cls.smoke(**overrides) if check_preset(name) == "smoke" else cls(**overrides)

    @classmethod
    def from_record(cls, record: Mapping[str, Any]) -> RolloutSettings:
        """The rollout settings a ``Verification.settings`` record (or its JSON) was made with: its
        ``dt``, ``horizon`` (the resolved one) and ``chunk_size``; ``extrapolate`` is not recorded
        (False)."""
        if not isinstance(record, Mapping) or "dt" not in record:
            raise TypeError("record must be a SettingsRecord or a mapping with a 'dt' entry (Verification.settings); "
                            f"got {type(record).__name__}")
        return cls(dt=record["dt"], horizon=record.get("horizon"), chunk_size=record.get("chunk_size", cls.chunk_size))

    def resolve_horizon(self, t_max: float) -> float:
        """The horizon, ``t_max`` by default; beyond ``t_max`` only with ``extrapolate``."""
        if self.horizon is not None and self.horizon > t_max * (1 + 1e-9) and not self.extrapolate:
            raise ValueError(f"horizon {self.horizon} exceeds the system's t_max {t_max} (the value function "
                             "is trained up to t_max); pass extrapolate=True to roll out beyond it")
        return float(t_max if self.horizon is None else self.horizon)

    def num_steps(self, horizon: float) -> int:
        """``K = horizon / dt``; raises unless ``dt`` divides ``horizon``."""
        ratio = horizon / self.dt
        k = round(ratio)
        if k < 1 or abs(ratio - k) > 1e-9 * max(1.0, ratio):
            raise ValueError(
                f"dt={self.dt} does not divide the horizon {horizon} "
                f"(horizon / dt = {ratio:.6g} is not an integer)")
        return k


@dataclasses.dataclass(frozen=True)
class Rollouts:
    """Outcomes of ``n`` closed-loop rollouts (``rollout``, ``early_exit_rollout``, the engine).

    A pytree (every field a leaf; ``None`` fields are empty), so it can be returned from
    jitted code; the library fills it with numpy arrays on the host.

    Attributes:
        values: ``(n,)`` float32 ``V(T, x0)`` at the horizon, real units; ``None`` when an
            early-exit rollout was asked not to compute them (``values=False``).
        costs: ``(n,)`` float32 cost ``J`` of each trajectory (docs/method.md §4); NaN for a
            trajectory that turned non-finite, and, for early-exit rollouts, where the outcome
            was decided before the horizon (see ``complete``).
        unsafe: ``(n,)`` bool violation flags (``System.violation`` of the cost; identical
            between ``rollout`` and ``early_exit_rollout``).
        nonfinite: ``(n,)`` bool, a state turned NaN or inf (cost NaN, counted unsafe).
        complete: early exit only: ``(n,)`` bool, integrated to the horizon (outcome not
            decided earlier).
        cost_bounds: early exit only: ``(n,)`` float32 running cost at retirement, an upper
            bound on ``J`` (equal to ``J`` where ``complete``).
        steps: early exit only: ``(n,)`` int32 Euler steps integrated per trajectory.
        slot_steps: early exit only: slot-steps computed (Euler steps times pool slots, idle
            slots included).
        full_steps: early exit only: ``n * K``, the Euler steps ``rollout`` computes.
    """

    values: np.ndarray | None
    costs: np.ndarray
    unsafe: np.ndarray
    nonfinite: np.ndarray
    complete: np.ndarray | None = None
    cost_bounds: np.ndarray | None = None
    steps: np.ndarray | None = None
    slot_steps: int | None = None
    full_steps: int | None = None


jax.tree_util.register_dataclass(
    Rollouts, data_fields=[f.name for f in dataclasses.fields(Rollouts)], meta_fields=[])


def time_to_go_schedule(horizon: float, dt: float, num_steps: int) -> np.ndarray:
    """``(K,)`` float32 time-to-go ``T - k dt`` at the start of each step (float64 on host)."""
    return (horizon - dt * np.arange(num_steps, dtype=np.float64)).astype(np.float32)


def running_cost_init(system: System, x: Array) -> tuple[Array, Array]:
    """Initial ``(cost, worst_avoid)`` of the cost functional at the first state (cost NaN
    if the state is not finite). The target (and avoid) function must return a scalar."""
    l0 = scalar_output(system.target(x), f"{type(system).__name__}.target(x)")
    worst = (-scalar_output(system.avoid_set(x), f"{type(system).__name__}.avoid_set(x)")
             if system.mode.has_avoid_set else jnp.zeros_like(l0))
    cost = jnp.maximum(l0, worst) if system.mode.has_avoid_set else l0
    return jnp.where(jnp.all(jnp.isfinite(x)), cost, jnp.nan), worst


def scalar_output(out: Array, what: str) -> Array:
    """``out`` when it is a scalar (checked at trace time); else a ValueError naming ``what``."""
    if jnp.shape(out) != ():
        raise ValueError(f"{what} must return a scalar; got shape {jnp.shape(out)}")
    return out


def running_cost_update(system: System, cost: Array, worst: Array, x: Array) -> tuple[Array, Array]:
    """Cost functional after one more state ``x``: returns the new ``(cost, worst_avoid)``.

    A non-finite ``x`` makes the cost NaN (a violation in every mode, and NaN survives every
    later min and max), unless the outcome was already decided (``Mode.decided``): a
    trajectory that reached the target, or hit the obstacle, keeps that outcome.
    """
    if system.mode.has_avoid_set:
        new_worst = jnp.maximum(worst, -system.avoid_set(x))
        new_cost = jnp.minimum(cost, jnp.maximum(system.target(x), new_worst))
    else:
        new_worst, new_cost = worst, jnp.minimum(cost, system.target(x))
    finite = jnp.all(jnp.isfinite(x))
    stuck = jnp.where(system.mode.decided(cost, worst), cost, jnp.nan)
    return jnp.where(finite, new_cost, stuck), jnp.where(finite, new_worst, worst)


def warn_nonfinite(nonfinite: ArrayLike, what: str = "trajectories") -> None:
    """Warn when any of the ``nonfinite`` flags is set (those count as violations)."""
    count = int(np.sum(nonfinite))
    if count:
        import warnings

        warnings.warn(f"{count} of {np.size(nonfinite)} {what} became non-finite (NaN or inf); "
                      "they are counted as violations", RuntimeWarning, stacklevel=3)


def euler_step(value: Value, x: Array, step: Array | float, t_go: Array | float, dt: ArrayLike) -> Array:
    """One closed-loop step for one state: diffrax Euler on the step-index clock, then wrap.

    ``step`` is the step index ``k`` (the clock runs from ``k`` to ``k + 1`` with the vector
    field scaled by ``dt``, so the update is exactly ``x + dt f``); ``t_go`` the time-to-go.
    """
    term = diffrax.ODETerm(lambda _, y, t: dt * closed_loop_dynamics(value, t, y))
    x_next, _, _, _, _ = diffrax.Euler().step(term, step, step + 1.0, x, t_go, None, made_jump=False)
    return value.system.wrap(x_next)


def rollout_one(value: Value, x0: Array, times: Array, dt: ArrayLike,
                disturbance: DisturbanceModel | None = None) -> tuple[Array, Array]:
    """Roll one state out; returns ``(cost, final_state)``.

    Args:
        value: the value function whose policy drives the system.
        x0: ``(state_dim,)`` initial state (wrapped).
        times: ``(K,)`` time-to-go at each step (see ``time_to_go_schedule``).
        dt: Euler step, seconds.
        disturbance: who plays ``d`` (``reachjax.simulate.disturbance``); None: the learned ``d*``.
    """
    if disturbance is not None:
        value = disturbance.bind(value, x0, times[0], dt)
    step = closed_loop_step(value, dt)
    cost0, worst0 = running_cost_init(value.system, x0)
    steps = jnp.arange(times.shape[0], dtype=x0.dtype)
    (x_final, cost, _), _ = jax.lax.scan(lambda c, i: (step(c, i), None), (x0, cost0, worst0), (steps, times))
    return cost, x_final


def closed_loop_step(value: Value, dt: ArrayLike) -> Callable:
    """The rollout's scan body for one state: ``step((x, cost, worst), (k, t_go)) -> (x, cost,
    worst)``, one Euler step under the policy and the running cost functional after it."""
    system = value.system

    def step(carry, inputs):
        x, cost, worst = carry
        k, t_go = inputs
        x_next = euler_step(value, x, k, t_go, dt)
        cost, worst = running_cost_update(system, cost, worst, x_next)
        return x_next, cost, worst

    return step


@jax.jit
def wrap_states(system: System, states: Array) -> Array:
    """``(n, state_dim)`` states with angles wrapped (jitted once per system)."""
    return jax.vmap(system.wrap)(states)


@jax.jit
def _rollout_chunk(value, states, times, dt, horizon, disturbance=None):
    values = jax.vmap(value.value, in_axes=(None, 0))(horizon, states)
    costs, _ = jax.vmap(rollout_one, in_axes=(None, 0, None, None, None))(value, states, times, dt, disturbance)
    return values, costs


def rollout_model(value: Value, disturbance: Any) -> DisturbanceModel | None:
    """The disturbance model a rollout of ``value`` binds: None for the learned ``d*`` (and for
    systems without a disturbance), else the checked ``as_disturbance(disturbance)``."""
    if disturbance is None or value.system.disturbance_dim == 0:
        return None
    model = effective(as_disturbance(disturbance), value.system)
    if model.is_learned:
        return None
    if type(model).disturbance is DisturbanceModel.disturbance:
        raise ValueError(f"disturbance {model.name!r} is a search, not a rollout model: pass it to verify or "
                         "falsify (reachjax.search.adversary)")
    return model


def rollout(value: Value, states: ArrayLike, settings: RolloutSettings = RolloutSettings(), *,
            progress: bool = False, disturbance: Any = None) -> Rollouts:
    """Values at ``t = horizon`` and rollout costs of many states, in fixed-size chunks.

    Args:
        value: the value function (an ``rj.Value``) whose policy drives the system.
        states: ``(n, state_dim)`` initial states; angles are wrapped first.
        settings: step, horizon and chunk size.
        progress: show a tqdm progress bar over chunks.
        disturbance: who plays ``d`` (``reachjax.simulate.disturbance.as_disturbance``: ``"learned"``,
            ``"sampled"``, a model or a callable ``d(t, x)``); None or ``"learned"``: the value's ``d*``.

    Returns:
        ``Rollouts`` of numpy arrays ``values`` (n,), ``costs`` (n,), ``unsafe`` (n,) bool,
        ``nonfinite`` (n,) bool (a non-finite state along the way: cost NaN, unsafe); the
        early-exit fields are ``None``.
    """
    value = as_value(value)
    system = value.system
    states = validate_states(states, system.state_dim)
    horizon = settings.resolve_horizon(system.t_max)
    num_steps = settings.num_steps(horizon)
    times = jnp.asarray(time_to_go_schedule(horizon, settings.dt, num_steps))
    dt, t_top = np.float32(settings.dt), np.float32(horizon)

    model = rollout_model(value, disturbance)

    def block(x):
        return _rollout_chunk(value, wrap_states(system, jnp.asarray(x)), times, dt, t_top, model)

    with jax.default_matmul_precision("highest"):
        values, costs = chunked_map(block, states, clip_chunk(settings.chunk_size, len(states)), progress=progress,
                                    desc=f"rollouts ({system.name})")
    nonfinite = np.isnan(costs)
    if model is not None:
        raise_if_left_bounds(model, value, np.asarray(wrap_states(system, jnp.asarray(states))) if len(states)
                             else states, nonfinite, horizon, settings.dt)
    warn_nonfinite(nonfinite)
    return Rollouts(values=values, costs=costs, unsafe=np.asarray(system.violation(costs)), nonfinite=nonfinite)
