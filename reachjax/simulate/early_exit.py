"""Early-exit rollouts for certification: stop integrating once the outcome is decided.

Certificates (docs/method.md §5) only need the violation flag of each rollout. The
cost functional fixes the flag long before the horizon for many trajectories:

- avoid (unsafe iff ``J = min_k l_k <= 0``): once the running minimum is ``<= 0``
  the trajectory is unsafe whatever follows;
- reach (unsafe iff ``J >= 0``): once the running minimum is ``< 0`` it is safe;
- reach-avoid (``J = min_k max(l_k, G_k)``, ``G_k = max_{j<=k} -g_j``
  nondecreasing, unsafe iff ``J >= 0``): a term ``< 0`` makes it safe; once
  ``G_k >= 0`` every later term is ``>= 0``, so if the running minimum is still
  ``>= 0`` it is unsafe.

Optionally (``prune_unreachable=True``) a speed bound decides more: when the target
cannot be entered in the time left under ANY admissible control
(``System.target_lower_bound > 0``, with a float32 rounding margin), an avoid trajectory
not yet unsafe is safe and a reach / reach-avoid one not yet safe is unsafe.

Compaction and refill: a fixed pool of ``num_slots`` trajectory slots (state,
step index ``k``, running cost, running worst ``-g``) is advanced
``block_steps`` Euler steps at a time by one compiled function of fixed shape
(each slot queries the network at its own time-to-go ``T - k dt``). Between
blocks the host retires decided or finished slots and refills them from the
queue of pending initial states, so compute goes only to undecided trajectories.

Every step is the same computation as ``reachjax.simulate.rollouts.rollout_one`` (the same
diffrax Euler step, wrap and cost update on a batch of the same shape), so with
``num_slots == settings.chunk_size`` the flags, and the costs of trajectories
that ran to the horizon, equal those of ``rollout`` (bitwise on CPU, checked in
the tests).
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from reachjax.simulate.disturbance import DisturbanceModel, raise_if_left_bounds
from reachjax.simulate.rollouts import (
    Rollouts,
    RolloutSettings,
    euler_step,
    rollout_model,
    running_cost_init,
    running_cost_update,
    time_to_go_schedule,
    warn_nonfinite,
    wrap_states,
)
from reachjax.systems.base import System
from reachjax.types import Array, ArrayLike
from reachjax.util.chunking import clip_chunk
from reachjax.util.safe_load import validate_states
from reachjax.value.base import Value, as_value, chunked_values

__all__ = ["advance_slots", "early_exit_rollout", "outcome_decided", "target_lower_bound"]


def outcome_decided(system: System, cost: Array, worst: Array, target_bound: Array | None = None) -> Array:
    """Whether the violation flag is already fixed by the running ``(cost, worst)``.

    ``worst`` is the running ``max_j -g(x_j)`` (reach-avoid only; ignored otherwise).
    ``target_bound``, if given, is a lower bound on ``l`` at every later state (see
    ``System.target_lower_bound``); where it is ``> 0`` the target can no longer be
    entered, which decides avoid problems (safe, if not already unsafe) and reach
    and reach-avoid problems (unsafe, if not already safe).
    """
    decided = system.mode.decided(cost, worst) | jnp.isnan(cost)  # non-finite: unsafe for good
    if target_bound is not None:
        decided = decided | (target_bound > 0)
    return decided


def target_lower_bound(system: System, x: Array, steps_left: Array, dt: float) -> Array | None:
    """``system.target_lower_bound(x, steps_left, dt)``: a lower bound on ``l`` over the
    next ``steps_left`` Euler states for any admissible control, or ``None``."""
    return system.target_lower_bound(x, steps_left, dt)


def advance_slots(value: Value, x: Array, k: Array, cost: Array, worst: Array, fresh: Array, prune: bool,
                  times: Array, dt: ArrayLike, *, block_steps: int, x0: Array | None = None,
                  disturbance: DisturbanceModel | None = None) -> tuple:
    """Advance every undecided, unfinished slot ``block_steps`` steps (one batch, any size).

    ``fresh`` marks slots just refilled: their running cost starts from their state.
    ``prune`` (bool scalar, traced: one compilation serves both) enables the speed bound.
    Slots with ``k >= K`` (finished or empty) or a decided outcome stay frozen.
    ``disturbance`` (with ``x0``, each slot's initial state, which it is bound to) replaces
    the learned ``d*``. Returns ``(x, k, cost, worst, done)``.
    """
    system = value.system
    num_steps = times.shape[0]
    c0, w0 = jax.vmap(functools.partial(running_cost_init, system))(x)
    cost = jnp.where(fresh, c0, cost)
    worst = jnp.where(fresh, w0, worst)
    if disturbance is None:
        step = jax.vmap(euler_step, in_axes=(None, 0, 0, 0, None))
    else:
        def bound_step(value, x, k, t_go, dt, x0):
            return euler_step(disturbance.bind(value, x0, times[0], dt), x, k, t_go, dt)

        bound_steps = jax.vmap(bound_step, in_axes=(None, 0, 0, 0, None, 0))

        def step(value, x, k, t_go, dt):
            return bound_steps(value, x, k, t_go, dt, x0)
    update = jax.vmap(functools.partial(running_cost_update, system))

    def decided(x, k, cost, worst):
        bound = None
        if system.has_target_bound:
            bound = jax.vmap(system.target_lower_bound, in_axes=(0, 0, None))(x, num_steps - k, dt)
            bound = jnp.where(prune, bound, -jnp.inf)
        return outcome_decided(system, cost, worst, bound)

    def body(carry, _):
        x, k, cost, worst = carry
        running = (k < num_steps) & ~decided(x, k, cost, worst)
        t_go = times[jnp.minimum(k, num_steps - 1)]
        x_next = step(value, x, k.astype(x.dtype), t_go, dt)
        c_next, w_next = update(cost, worst, x_next)
        x = jnp.where(running[:, None], x_next, x)
        cost = jnp.where(running, c_next, cost)
        worst = jnp.where(running, w_next, worst)
        return (x, k + running.astype(k.dtype), cost, worst), None

    (x, k, cost, worst), _ = jax.lax.scan(body, (x, k, cost, worst), None, length=block_steps)
    done = (k >= num_steps) | decided(x, k, cost, worst)
    return x, k, cost, worst, done


_advance = jax.jit(advance_slots, static_argnames=("block_steps",))


@dataclasses.dataclass
class _SlotPool:
    """Host-side slot arrays; ``owner`` is the queue index a slot holds (-1: empty)."""

    owner: np.ndarray
    x: np.ndarray
    x0: np.ndarray
    k: np.ndarray
    cost: np.ndarray
    worst: np.ndarray
    done: np.ndarray
    fresh: np.ndarray

    @classmethod
    def empty(cls, slots: int, state_dim: int, num_steps: int) -> _SlotPool:
        # empty slots count as finished (frozen)
        return cls(np.full((slots,), -1, np.int64), np.zeros((slots, state_dim), np.float32),
                   np.zeros((slots, state_dim), np.float32),
                   np.full((slots,), num_steps, np.int32), np.zeros((slots,), np.float32),
                   np.zeros((slots,), np.float32), np.ones((slots,), bool), np.zeros((slots,), bool))

    @property
    def size(self) -> int:
        return self.owner.size

    def keep(self, rows):
        for field in dataclasses.fields(self):
            setattr(self, field.name, getattr(self, field.name)[rows])


class _Outcomes:
    """Per-trajectory results, filled as slots retire."""

    def __init__(self, n: int):
        self.unsafe = np.zeros((n,), bool)
        self.complete = np.zeros((n,), bool)
        self.bounds = np.full((n,), np.nan, np.float32)
        self.steps = np.zeros((n,), np.int32)
        self.retired = 0

    def retire(self, pool: _SlotPool, system, num_steps: int) -> int:
        """Record and free the finished or decided slots; returns how many."""
        finished = pool.done & (pool.owner >= 0)
        count = int(finished.sum())
        if count:
            idx = pool.owner[finished]
            self.unsafe[idx] = np.asarray(system.violation(pool.cost[finished]))
            self.complete[idx] = pool.k[finished] >= num_steps
            self.bounds[idx] = pool.cost[finished]
            self.steps[idx] = pool.k[finished]
            pool.owner[finished] = -1
            self.retired += count
        return count


def _refill(pool: _SlotPool, states: np.ndarray, next_index: int, start: np.ndarray | None = None) -> int:
    """Fill free slots from the queue (each at its ``start`` step, default 0); returns the new
    queue position."""
    free = np.flatnonzero(pool.owner < 0)
    take = min(free.size, states.shape[0] - next_index)
    pool.fresh = np.zeros((pool.size,), bool)
    if take:
        slot_ids = free[:take]
        pool.owner[slot_ids] = np.arange(next_index, next_index + take)
        pool.x[slot_ids] = states[next_index:next_index + take]
        pool.x0[slot_ids] = states[next_index:next_index + take]
        pool.k[slot_ids] = 0 if start is None else start[next_index:next_index + take]
        pool.fresh[slot_ids] = True
    return next_index + take


def _shrink(pool: _SlotPool, min_slots: int, granule: int) -> None:
    """Halve the pool while at most half of it is live (only once the queue is empty)."""
    live, half = pool.owner >= 0, pool.size // 2
    while pool.size % 2 == 0 and half >= min_slots and half % granule == 0 and live.sum() <= half:
        pool.keep(np.concatenate([np.flatnonzero(live), np.flatnonzero(~live)])[:half])
        live, half = pool.owner >= 0, half // 2


def _run_pool(advance, pool: _SlotPool, outcomes: _Outcomes, states, system, num_steps, block_steps, min_slots,
              slot_granule, progress, start=None) -> int:
    """Retire, refill and advance the pool until every state is retired; returns the slot-steps run."""
    n, next_index, slot_steps = len(states), 0, 0
    bar = None
    if progress:
        from tqdm.auto import tqdm
        bar = tqdm(total=n, desc=f"early-exit rollouts ({system.name})", unit="traj")
    while outcomes.retired < n:
        count = outcomes.retire(pool, system, num_steps)
        if bar is not None and count:
            bar.update(count)
        next_index = _refill(pool, states, next_index, start)
        if outcomes.retired >= n:
            break
        if next_index == n:
            _shrink(pool, min_slots, slot_granule)
        k_before = pool.k.copy()
        pool.x, pool.k, pool.cost, pool.worst, pool.done = (np.array(a) for a in advance(pool))
        # a slot that stopped inside the block was decided there: the check after the block may
        # round the prune bound differently at its threshold, and a slot reported undecided while
        # the block keeps it frozen would never retire
        pool.done |= pool.k < k_before + block_steps
        slot_steps += pool.size * block_steps
    if bar is not None:
        bar.close()
    return slot_steps


def _pool_advance(advance, value, model, prune, times, dt, block_steps) -> Callable:
    """``run(pool)``: one ``advance`` call on the pool's arrays; a disturbance model other than
    the learned one gets each slot's initial state as ``x0``."""
    def run(pool):
        extra = {} if model is None else {"x0": pool.x0, "disturbance": model}
        return advance(value, pool.x, pool.k, pool.cost, pool.worst, pool.fresh, prune, times, dt,
                       block_steps=block_steps, **extra)

    return run


def _slot_counts(settings, num_slots, min_slots, slot_granule, block_steps, num_states):
    if num_slots is None and slot_granule == 1:  # few states: no huge pool
        num_slots = clip_chunk(settings.chunk_size, num_states)
        if isinstance(min_slots, int) and 0 < min_slots <= settings.chunk_size:  # else refused below
            min_slots = min(min_slots, num_slots)
    if not (isinstance(block_steps, int) and block_steps > 0):
        raise ValueError(f"block_steps must be a positive integer; got {block_steps!r}")
    slots = settings.chunk_size if num_slots is None else num_slots
    if not (isinstance(slots, int) and slots > 0):
        raise ValueError(f"num_slots must be a positive integer; got {num_slots!r}")
    min_slots = slots if min_slots is None else min_slots
    if not (isinstance(min_slots, int) and 0 < min_slots <= slots):
        raise ValueError(f"min_slots must be an integer in [1, num_slots={slots}]; got {min_slots!r}")
    if slots % slot_granule or min_slots % slot_granule:
        raise ValueError(f"num_slots ({slots}) and min_slots ({min_slots}) must be multiples of "
                         f"{slot_granule} (one block of slots per device)")
    return slots, min_slots


def early_exit_rollout(value: Value, states: ArrayLike, settings: RolloutSettings = RolloutSettings(),
                       *, prune_unreachable: bool = False, block_steps: int = 8,
                       num_slots: int | None = None, min_slots: int | None = None,
                       values: bool = True, progress: bool = False, advance: Callable | None = None,
                       slot_granule: int = 1, steps_to_go: ArrayLike | None = None,
                       disturbance: Any = None) -> Rollouts:
    """Violation flags of many rollouts, retiring each trajectory as soon as its flag is decided.

    Args:
        value: the value function (an ``rj.Value``) whose policy drives the system.
        states: ``(n, state_dim)`` initial states; angles are wrapped first.
        settings: step and horizon as for ``rollout``; ``chunk_size`` is the default slot count.

    Other arguments:
        prune_unreachable: also retire a trajectory once it provably cannot enter the target in
            the time left, for any admissible control (``System.target_lower_bound``, with a
            float32 rounding margin): avoid trajectories are then safe, reach and reach-avoid ones
            unsafe (a ValueError for systems without a known bound). A policy that would turn the
            state non-finite later is not seen on a pruned trajectory (unpruned, it is a violation).
        block_steps: Euler steps between retire/refill rounds (one compiled scan): small values
            waste less compute on decided slots, large ones sync less.
        num_slots: trajectories integrated together (the batch); default
            ``settings.chunk_size``. Equal to ``chunk_size`` the numbers match ``rollout``.
        min_slots: once the queue is empty, halve the pool whenever at most half of it
            is live, down to ``min_slots`` (default ``num_slots``: never; clipped to the
            pool when the pool is clipped to few states). Saves the tail where a few slow
            trajectories hold a full batch; each pool size is one more compilation, and a
            different batch shape may round matmuls differently on some backends (on XLA
            CPU rows are bitwise independent of the batch size, checked in the tests).
        values: also return ``V(T, x0)`` (one network pass per state).
        progress: tqdm bar over retired trajectories.
        advance: replacement for the compiled block function (used by
            ``reachjax.simulate.parallel`` to shard the slots over devices); called as
            ``advance(value, x, k, cost, worst, fresh, prune, times, dt, block_steps=...)``
            with numpy arrays of ``num_slots`` rows (fewer after shrinking).
        slot_granule: pool sizes stay multiples of this (the device count when sharded).
        steps_to_go: ``(n,)`` ints ``j`` in ``[0, K]``: row i runs only the last ``j[i]`` steps (``values=False``).
        disturbance: who plays ``d``, as for ``rollout`` (``advance`` then gets ``x0=``, ``disturbance=``).

    Returns:
        ``Rollouts`` of numpy arrays, ``n`` rows each, with every early-exit field set:
        ``unsafe`` (bool, identical to ``rollout``'s);
        ``complete`` (bool): integrated to the horizon (outcome not decided earlier);
        ``costs``: the cost ``J`` where ``complete``, NaN otherwise;
        ``cost_bounds``: the running cost at retirement, an upper bound on ``J``
        (equal to ``J`` where ``complete``);
        ``steps`` (int32): Euler steps integrated;
        ``nonfinite`` (bool): a state turned NaN or inf (cost NaN, counted unsafe);
        ``values``: ``V(T, x0)`` (``None`` unless ``values``); ``slot_steps`` (int): slot-steps
        computed, idle slots included; ``full_steps`` (int): ``n * K``, what ``rollout`` computes.
    """
    value = as_value(value)
    system = value.system
    states = validate_states(states, system.state_dim)
    slots, min_slots = _slot_counts(settings, num_slots, min_slots, slot_granule, block_steps, len(states))
    if prune_unreachable and not system.has_target_bound:
        raise ValueError(f"prune_unreachable: no speed bound on l is known for {system.name}")
    advance = _advance if advance is None else advance
    horizon = settings.resolve_horizon(system.t_max)
    num_steps = settings.num_steps(horizon)
    start = _start_steps(steps_to_go, len(states), num_steps, values)
    times = jnp.asarray(time_to_go_schedule(horizon, settings.dt, num_steps))
    dt = np.float32(settings.dt)
    n = states.shape[0]
    states = np.asarray(wrap_states(system, states)) if n else states
    pool = _SlotPool.empty(slots, system.state_dim, num_steps)
    outcomes = _Outcomes(n)
    model = rollout_model(value, disturbance)
    run = _pool_advance(advance, value, model, np.bool_(prune_unreachable), times, dt, block_steps)
    with jax.default_matmul_precision("highest"):
        slot_steps = _run_pool(run, pool, outcomes, states, system, num_steps, block_steps, min_slots, slot_granule,
                               progress, start)
    nonfinite = np.isnan(outcomes.bounds)
    if model is not None:
        raise_if_left_bounds(model, value, states, nonfinite, horizon, settings.dt)
    warn_nonfinite(nonfinite)
    return _early_exit_result(outcomes, nonfinite, start, num_steps, slot_steps,
                              chunked_values(value, horizon, states, slots) if values else None)


def _early_exit_result(outcomes: _Outcomes, nonfinite: np.ndarray, start: np.ndarray | None, num_steps: int,
                       slot_steps: int, values: np.ndarray | None) -> Rollouts:
    """The ``Rollouts`` of an early-exit run (steps counted from each row's own start)."""
    n = len(nonfinite)
    return Rollouts(
        values=values, costs=np.where(outcomes.complete, outcomes.bounds, np.float32(np.nan)).astype(np.float32),
        unsafe=outcomes.unsafe, nonfinite=nonfinite, complete=outcomes.complete, cost_bounds=outcomes.bounds,
        steps=outcomes.steps - (0 if start is None else start), slot_steps=slot_steps,
        full_steps=int(np.sum(num_steps - (np.zeros(n, np.int64) if start is None else start))))


def _start_steps(steps_to_go, n: int, num_steps: int, values: bool) -> np.ndarray | None:
    """``(n,)`` int32 first step of each row (``K - steps_to_go``), or None (every row from 0)."""
    if steps_to_go is None:
        return None
    if values:
        raise ValueError("steps_to_go: per-row horizons need values=False (V at the common horizon is not "
                         "each row's value)")
    steps = np.asarray(steps_to_go)
    if steps.shape != (n,) or not np.issubdtype(steps.dtype, np.integer):
        raise ValueError(f"steps_to_go must be an integer array of shape ({n},); got {steps.dtype} {steps.shape}")
    if n and (steps.min() < 0 or steps.max() > num_steps):
        raise ValueError(f"steps_to_go must lie in [0, K={num_steps}] (K Euler steps of the horizon); got "
                         f"{int(steps.min())}..{int(steps.max())}")
    return (num_steps - steps).astype(np.int32)
