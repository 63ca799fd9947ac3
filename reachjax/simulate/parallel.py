"""Rollouts and violation counts sharded over devices and processes (``jax.sharding``).

One mesh axis, ``"batch"``, over every device (``jax.devices()``: all processes'
devices once ``jax.distributed`` is initialised). Parameters are replicated;
states are split in per-device blocks of a FIXED size ``per_device_chunk`` (in a
single-process run, for a job smaller than one call, the smallest power of two holding
each device's share: a small job is not padded to a huge pool), so a call processes ``per_device_chunk * num_devices``
states and every device always runs the same program on a batch of the same shape. Sample ``i`` is drawn from
``jax.random.fold_in(key, i)`` and states are assigned to blocks by their global
index, so the samples, costs and counts do not depend on how many devices or
processes share the work (bitwise, checked in ``tests/simulate/test_parallel.py`` with
1, 2 and 4 simulated CPU devices and with 2 processes).

Multi-process runs (``initialize_distributed``, then ``verify(..., engine=Engine.on("all"))``
through ``reachjax.simulate.engine``, or ``sample_and_count``) are the same SPMD programs over a
global mesh: each process creates only the shards of its own devices (its share of sample
indices), counts are reduced with a ``psum`` over the mesh, and per-sample arrays are
gathered with ``multihost_utils.process_allgather``. Only process 0 writes results.
"""

from __future__ import annotations

import dataclasses
import functools
import os
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from reachjax.simulate.disturbance import raise_if_left_bounds
from reachjax.simulate.early_exit import advance_slots, early_exit_rollout
from reachjax.simulate.rollouts import (
    Rollouts,
    RolloutSettings,
    rollout_model,
    rollout_one,
    time_to_go_schedule,
    wrap_states,
)
from reachjax.util.chunking import chunked_map, clip_chunk
from reachjax.util.safe_load import validate_states
from reachjax.value.base import Value, as_value

__all__ = [
    "AXIS",
    "SampleCounts",
    "device_mesh",
    "initialize_distributed",
    "sample_and_count",
    "sharded_early_exit_rollout",
    "sharded_rollout",
    "sharded_values",
    "wait_for_coordinator",
]

#: Name of the single mesh axis.
AXIS = "batch"


def device_mesh(devices=None) -> Mesh:
    """1-D mesh with axis ``"batch"`` over ``devices`` (default: ``jax.devices()``, all processes)."""
    devices = jax.devices() if devices is None else list(devices)
    return Mesh(np.asarray(devices, dtype=object), (AXIS,))


def initialize_distributed(coordinator_address: str | None = None, num_processes: int | None = None,
                           process_id: int | None = None, *, timeout_s: float = 300.0,
                           announce: Callable[[str], None] | None = None, **kwargs) -> None:
    """``jax.distributed.initialize`` for CPU or accelerator clusters; call before any JAX work.

    Without arguments JAX detects SLURM (``srun``), Open MPI and other cluster
    environments; otherwise ``REACHJAX_COORDINATOR`` (``host:port``),
    ``REACHJAX_NUM_PROCESSES`` and ``REACHJAX_PROCESS_ID`` fill missing arguments.
    CPU processes exchange collectives over gloo (JAX's CPU default, set explicitly).

    A process other than 0 first waits up to ``timeout_s`` seconds for the coordinator
    (process 0) to listen at ``coordinator_address``, saying so through ``announce`` (e.g.
    ``print``), and raises ``TimeoutError`` naming the address when none does (JAX itself
    would abort the process after its own timeout).
    """
    env = os.environ
    coordinator_address = coordinator_address or env.get("REACHJAX_COORDINATOR")
    if num_processes is None and "REACHJAX_NUM_PROCESSES" in env:
        num_processes = int(env["REACHJAX_NUM_PROCESSES"])
    if process_id is None and "REACHJAX_PROCESS_ID" in env:
        process_id = int(env["REACHJAX_PROCESS_ID"])
    if not (isinstance(timeout_s, (int, float)) and timeout_s > 0):
        raise ValueError(f"timeout_s must be a positive number of seconds; got {timeout_s!r}")
    if coordinator_address is not None and process_id:
        wait_for_coordinator(coordinator_address, timeout_s, process_id, num_processes, announce)
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    kwargs.setdefault("initialization_timeout", max(1, int(timeout_s)))
    try:
        jax.distributed.initialize(coordinator_address=coordinator_address, num_processes=num_processes,
                                   process_id=process_id, **kwargs)
    except ValueError as err:
        if "coordinator_address" not in str(err):
            raise
        raise ValueError("a distributed run needs its coordinator: no cluster (SLURM, Open MPI) was detected and "
                         "REACHJAX_COORDINATOR (host:port of process 0) is not set; set REACHJAX_COORDINATOR, "
                         "REACHJAX_NUM_PROCESSES and REACHJAX_PROCESS_ID") from None


def wait_for_coordinator(address: str, timeout_s: float, process_id: int | None = None,
                         num_processes: int | None = None, announce: Callable[[str], None] | None = None) -> None:
    """Wait until something listens at ``address`` (``host:port``, the coordinator process 0
    serves), trying every half second; ``TimeoutError`` naming it after ``timeout_s`` seconds."""
    import socket
    import time

    host, sep, port = str(address).rpartition(":")
    if not (sep and host and port.isdigit()):
        raise ValueError(f"the coordinator address must be host:port; got {address!r}")
    who = f"process {process_id}" + (f" of {num_processes}" if num_processes else "")
    if announce is not None:
        announce(f"{who}: waiting up to {timeout_s:g} s for the coordinator (process 0) to listen at {address}")
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            with socket.create_connection((host.strip("[]"), int(port)), timeout=1.0):
                return
        except OSError:
            if time.monotonic() >= deadline:
                break
            time.sleep(0.5)
    raise TimeoutError(f"{who}: no coordinator listened at {address} within {timeout_s:g} s; start process 0 "
                       "(the coordinator) first, or check REACHJAX_COORDINATOR")


# ---- host <-> global arrays ------------------------------------------------------------

def _global(host, mesh, spec):
    """Global array of ``host`` (the same on every process); each process builds only its shards."""
    host = np.asarray(host)
    return jax.make_array_from_callback(host.shape, NamedSharding(mesh, spec), lambda idx: host[idx])


def _replicate(tree, mesh):
    return jax.tree.map(lambda a: _global(a, mesh, P()), tree)


def _to_host(arr) -> np.ndarray:
    """Numpy copy of a (possibly multi-process) global array, on every process."""
    if arr.is_fully_addressable:
        return np.asarray(arr)
    if arr.sharding.is_fully_replicated:
        return np.asarray(arr.addressable_data(0))
    from jax.experimental import multihost_utils

    return np.asarray(multihost_utils.process_allgather(arr, tiled=True))


def _check_chunk(per_device_chunk, settings):
    chunk = settings.chunk_size if per_device_chunk is None else per_device_chunk
    if not (isinstance(chunk, int) and chunk > 0):
        raise ValueError(f"per_device_chunk must be a positive integer; got {per_device_chunk!r}")
    return chunk


def _job_chunk(chunk: int, n: int, mesh: Mesh) -> int:
    """Per-device batch for ``n`` states: ``chunk``, or the smallest power of two holding each
    device's share if that is smaller (a small job is not padded to a huge pool; the flags do
    not depend on the batch size). A multi-process run keeps ``chunk``: its processes may hold
    different shares of a job, and every process must run the same shapes."""
    if jax.process_count() > 1:
        return chunk
    return clip_chunk(chunk, -(-int(n) // mesh.size))


def _schedule(system, settings):
    horizon = settings.resolve_horizon(system.t_max)
    num_steps = settings.num_steps(horizon)
    times = time_to_go_schedule(horizon, settings.dt, num_steps)
    return np.float32(horizon), times, np.float32(settings.dt)


# ---- per-device programs -----------------------------------------------------------------

def _device_values(value, states, horizon):
    return jax.vmap(value.value, in_axes=(None, 0))(horizon, states)


def _device_costs(value, states, times, dt, disturbance=None):
    costs, _ = jax.vmap(rollout_one, in_axes=(None, 0, None, None, None))(value, states, times, dt, disturbance)
    return costs


def _device_sample(system, key, indices):
    keys = jax.vmap(jax.random.fold_in, in_axes=(None, 0))(key, indices)
    return jax.vmap(lambda k: system.sample_test_box(k, 1)[0])(keys)


def _shard(mesh, fn, in_specs, out_specs):
    return jax.shard_map(fn, mesh=mesh, in_specs=in_specs, out_specs=out_specs)


@functools.partial(jax.jit, static_argnames=("mesh",))
def _sharded_values(value, states, horizon, *, mesh):
    return _shard(mesh, _device_values, (P(), P(AXIS), P()), P(AXIS))(value, states, horizon)


@functools.partial(jax.jit, static_argnames=("mesh", "disturbance"))
def _sharded_costs(value, states, times, dt, *, mesh, disturbance=None):
    device = functools.partial(_device_costs, disturbance=disturbance)
    return _shard(mesh, device, (P(), P(AXIS), P(), P()), P(AXIS))(value, states, times, dt)


@functools.partial(jax.jit, static_argnames=("mesh",))
def _sharded_sample(value, key, indices, horizon, *, mesh):
    """States drawn from ``fold_in(key, index)``, the same wrapped as ``rollout`` wraps its
    input (wrapping is not bitwise idempotent), and values ``V(T, x)`` of the wrapped states."""
    def device(value, key, indices, horizon):
        states = _device_sample(value.system, key, indices)
        wrapped = jax.vmap(value.system.wrap)(states)
        return states, wrapped, _device_values(value, wrapped, horizon)

    row = P(AXIS)
    return _shard(mesh, device, (P(), P(), row, P()), (row, row, row))(value, key, indices, horizon)





@functools.partial(jax.jit, static_argnames=("mesh",))
def _sharded_count(system, costs, valid, *, mesh):
    """Number of violations among the ``valid`` rows, summed over the mesh (``psum``)."""
    def device(costs, valid):
        local = jnp.sum(system.violation(costs) & valid, dtype=jnp.int32)
        return jax.lax.psum(local, AXIS)

    return _shard(mesh, device, (P(AXIS), P(AXIS)), P())(costs, valid)


@functools.partial(jax.jit, static_argnames=("mesh", "block_steps", "disturbance"))
def _sharded_advance(value, x, k, cost, worst, fresh, prune, times, dt, x0, *, mesh, block_steps, disturbance=None):
    def device(value, x, k, cost, worst, fresh, prune, times, dt, x0):
        return advance_slots(value, x, k, cost, worst, fresh, prune, times, dt, block_steps=block_steps,
                             x0=x0, disturbance=disturbance)

    row = P(AXIS)
    return _shard(mesh, device, (P(), row, row, row, row, row, P(), P(), P(), row), (row,) * 5)(
        value, x, k, cost, worst, fresh, prune, times, dt, x0)


# ---- public API ------------------------------------------------------------------------

def _blocks(n, size):
    return range(0, max(n, 0), size)


def sharded_rollout(value: Value, states, settings: RolloutSettings = RolloutSettings(),
                    *, per_device_chunk: int | None = None, mesh: Mesh | None = None,
                    progress: bool = False, disturbance: Any = None) -> Rollouts:
    """``rollout`` sharded over the devices of ``mesh``; the same ``Rollouts`` of numpy arrays.

    Args:
        value, states, settings: as for ``reachjax.simulate.rollouts.rollout``.

    Other arguments:
        per_device_chunk: states per device per call (default ``settings.chunk_size``);
            fixed, so results are bitwise independent of the device count.
        mesh: default ``device_mesh()`` (every device of every process). In a
            multi-process run every process passes the same ``states``.
        progress: tqdm bar over calls.
        disturbance: who plays ``d`` (as for ``rollout``).

    Returns:
        ``Rollouts`` of numpy arrays ``values`` (n,), ``costs`` (n,), ``unsafe`` (n,) bool,
        ``nonfinite`` (n,) bool.
    """
    value = as_value(value)
    system = value.system
    states = validate_states(states, system.state_dim)
    mesh = device_mesh() if mesh is None else mesh
    n = states.shape[0]
    chunk = _job_chunk(_check_chunk(per_device_chunk, settings), n, mesh)
    horizon, times, dt = _schedule(system, settings)
    size = chunk * mesh.size
    states = np.asarray(wrap_states(system, states)) if n else states
    rep_value, rep_times = _replicate(value, mesh), _global(times, mesh, P())
    model = rollout_model(value, disturbance)

    def block(x):
        x = _global(x, mesh, P(AXIS))
        v = _sharded_values(rep_value, x, horizon, mesh=mesh)
        c = _sharded_costs(rep_value, x, rep_times, dt, mesh=mesh, disturbance=model)
        return _to_host(v), _to_host(c)

    with jax.default_matmul_precision("highest"):
        values, costs = chunked_map(block, states, size, progress=progress,
                                    desc=f"sharded rollouts ({system.name})")
    if model is not None:
        raise_if_left_bounds(model, value, states, np.isnan(costs), float(horizon), settings.dt)
    return Rollouts(values=values, costs=costs, unsafe=np.asarray(system.violation(costs)),
                    nonfinite=np.isnan(costs))


def sharded_values(value: Value, t: float, states, *, per_device_chunk: int = 8192,
                   mesh: Mesh | None = None) -> np.ndarray:
    """``(n,)`` float32 values ``V(t, x)`` of ``(n, d)`` states on the devices of ``mesh``, in
    calls of ``per_device_chunk`` states per device (the last one padded)."""
    value = as_value(value)
    states = validate_states(states, value.system.state_dim)
    if not (isinstance(per_device_chunk, int) and per_device_chunk > 0):
        raise ValueError(f"per_device_chunk must be a positive integer; got {per_device_chunk!r}")
    mesh = device_mesh() if mesh is None else mesh
    rep_value, t32 = _replicate(value, mesh), np.float32(t)

    def block(x):
        return _to_host(_sharded_values(rep_value, _global(x, mesh, P(AXIS)), t32, mesh=mesh))

    with jax.default_matmul_precision("highest"):
        return chunked_map(block, states, per_device_chunk * mesh.size)


def sharded_early_exit_rollout(value: Value, states,
                               settings: RolloutSettings = RolloutSettings(), *,
                               per_device_slots: int | None = None, mesh: Mesh | None = None,
                               **kwargs) -> Rollouts:
    """``early_exit_rollout`` with the slot pool split over the devices of ``mesh``.

    ``per_device_slots`` (default ``settings.chunk_size``) slots per device; the other
    keyword arguments go to ``early_exit_rollout``. Every process runs the same
    host loop on the same (gathered) slot arrays.
    """
    mesh = device_mesh() if mesh is None else mesh
    slots = _job_chunk(_check_chunk(per_device_slots, settings), len(states), mesh) * mesh.size
    row = P(AXIS)
    replicated: dict[str, Any] = {}

    def advance(value, x, k, cost, worst, fresh, prune, times, dt, *, block_steps, x0=None, disturbance=None):
        if "value" not in replicated:
            replicated.update(value=_replicate(value, mesh), times=_global(np.asarray(times), mesh, P()))
        out = _sharded_advance(replicated["value"],
                               *(_global(a, mesh, row) for a in (x, k, cost, worst, fresh)),
                               _global(prune, mesh, P()), replicated["times"], _global(dt, mesh, P()),
                               _global(x if x0 is None else x0, mesh, row),
                               mesh=mesh, block_steps=block_steps, disturbance=disturbance)
        return tuple(_to_host(a) for a in out)

    kwargs.setdefault("values", False)
    if "min_slots" in kwargs and kwargs["min_slots"] is not None:
        kwargs["min_slots"] = min(kwargs["min_slots"] * mesh.size, slots)
    return early_exit_rollout(value, states, settings, num_slots=slots, advance=advance,
                              slot_granule=mesh.size, **kwargs)


@dataclasses.dataclass(frozen=True, eq=False)
class SampleCounts:
    """What ``sample_and_count`` returns: ``k`` violations among ``n`` rollouts of accepted samples,
    ``num_candidates`` test-box indices drawn, and (with ``return_arrays``; None otherwise) the
    per-sample numpy arrays in index order: ``indices`` ``(n,)`` uint32 global sample indices,
    ``states`` ``(n, d)``, ``values`` ``(n,)`` ``V(T, x)``, ``costs`` ``(n,)`` rollout costs (NaN
    where an early-exit rollout decided early), ``unsafe`` ``(n,)`` bool."""

    n: int
    k: int
    num_candidates: int
    indices: np.ndarray | None = None
    states: np.ndarray | None = None
    values: np.ndarray | None = None
    costs: np.ndarray | None = None
    unsafe: np.ndarray | None = None

    def as_dict(self) -> dict[str, Any]:
        """The counts and the arrays present, by name (``n``, ``k``, ``num_candidates``, ``indices``, ...)."""
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if getattr(self, f.name) is not None}


def sample_and_count(value: Value, key, n: int,
                     settings: RolloutSettings = RolloutSettings(), *,
                     per_device_chunk: int | None = None, mesh: Mesh | None = None,
                     delta: float | None = None, early_exit: bool = False,
                     prune_unreachable: bool = False, start_index: int = 0,
                     return_arrays: bool = True, max_candidates: int | None = None):
    """Draw ``n`` states, roll them out on every device of ``mesh`` and count violations.

    Sample ``i`` (global index, from ``start_index``) is the test-box draw of
    ``jax.random.fold_in(key, i)``; with ``delta`` the candidates are filtered to
    ``S_delta`` (``Mode.in_safe_set`` of ``V(T, x)``) and the first ``n`` accepted, in
    index order, are kept (rejection sampling). Nothing depends on the device count.

    Args:
        value: the value function (an ``rj.Value``).
        key: base PRNG key.
        n: number of rollouts (accepted samples).
        settings: rollout step and horizon.

    Other arguments:
        per_device_chunk: states per device per call (default ``settings.chunk_size``).
        mesh: default ``device_mesh()``.
        delta: level of ``S_delta``; ``None`` samples the whole test box.
        early_exit: count with ``sharded_early_exit_rollout`` (costs are then NaN
            where the outcome was decided early; ``k`` is unchanged).
        prune_unreachable: see ``early_exit_rollout`` (only with ``early_exit``).
        start_index: first sample index (to continue a stream of samples).
        return_arrays: also gather the per-sample arrays to every process.
        max_candidates: give up (ValueError) after this many candidates (default 1000 n + 10^5).

    Returns:
        a ``SampleCounts``: ``n``, ``k`` (violations), ``num_candidates`` (indices drawn), and, with
        ``return_arrays``, numpy ``indices``, ``states``, ``values``, ``costs``, ``unsafe``.
    """
    if not (isinstance(n, (int, np.integer)) and n >= 0):
        raise ValueError(f"n must be a non-negative integer; got {n!r}")
    if prune_unreachable and not early_exit:
        raise ValueError("prune_unreachable needs early_exit=True")
    value = as_value(value)
    system = value.system
    mesh = device_mesh() if mesh is None else mesh
    chunk = _check_chunk(per_device_chunk, settings)
    horizon, times, dt = _schedule(system, settings)
    size = chunk * mesh.size
    rep_value = _replicate(value, mesh)
    if jax.dtypes.issubdtype(jnp.asarray(key).dtype, jax.dtypes.prng_key):
        key = jax.random.key_data(key)  # typed key -> raw threefry key data
    rep_key = _replicate(key, mesh)
    plain = delta is None and not early_exit
    max_candidates = 1000 * n + 100_000 if max_candidates is None else max_candidates

    def draw(start):
        indices = np.arange(start, start + size, dtype=np.uint32)
        return indices, _sharded_sample(rep_value, rep_key, _global(indices, mesh, P(AXIS)),
                                        horizon, mesh=mesh)

    with jax.default_matmul_precision("highest"):
        if plain:
            return _count_uniform(rep_value, system, draw, n, size, start_index, times, dt, mesh, return_arrays)
        arrays, num_candidates = _candidates_in_set(system, draw, n, size, start_index, delta, max_candidates)
    if early_exit:
        out = sharded_early_exit_rollout(value, arrays["states"], settings,
                                         per_device_slots=chunk, mesh=mesh,
                                         prune_unreachable=prune_unreachable)
    else:
        out = sharded_rollout(value, arrays["states"], settings, per_device_chunk=chunk, mesh=mesh)
    if not return_arrays:
        return SampleCounts(int(n), int(out.unsafe.sum()), num_candidates)
    return SampleCounts(int(n), int(out.unsafe.sum()), num_candidates, costs=np.asarray(out.costs),
                        unsafe=np.asarray(out.unsafe), **arrays)


_NAMES = ("indices", "states", "values", "costs")


def _count_uniform(rep_value, system, draw, n, size, start_index, times, dt, mesh, return_arrays) -> SampleCounts:
    """``sample_and_count`` of the whole test box: every draw rolled out, violations summed on the mesh."""
    rep_times = _global(times, mesh, P())
    k, num_candidates, parts = 0, 0, []
    for start in _blocks(n, size):
        indices, (states, wrapped, values) = draw(start_index + start)
        m = min(size, n - start)
        costs = _sharded_costs(rep_value, wrapped, rep_times, dt, mesh=mesh)
        valid = _global(np.arange(size) < m, mesh, P(AXIS))
        k += int(_to_host(_sharded_count(system, costs, valid, mesh=mesh)))
        num_candidates += m
        if return_arrays:
            parts.append((indices[:m], _to_host(states)[:m], _to_host(values)[:m], _to_host(costs)[:m]))
    if not return_arrays:
        return SampleCounts(int(n), k, num_candidates)
    arrays = _concat(parts, _NAMES, system.state_dim)
    return SampleCounts(int(n), k, num_candidates, unsafe=np.asarray(system.violation(arrays["costs"])), **arrays)


def _candidates_in_set(system, draw, n, size, start_index, delta, max_candidates):
    """The first ``n`` draws inside ``S_delta`` (all draws with ``delta`` None), gathered to the host,
    in index order: ``(arrays, candidates examined)``."""
    num_candidates, accepted, parts, start = 0, 0, [], start_index
    while accepted < n:
        if num_candidates >= max_candidates:
            raise ValueError(f"only {accepted} of {n} samples fell in S_delta (delta={delta}) "
                             f"after {num_candidates} candidates")
        indices, (states, _, values) = draw(start)
        states, values = _to_host(states), _to_host(values)
        keep = np.ones((size,), bool) if delta is None else system.mode.in_safe_set(values, delta)
        keep &= np.cumsum(keep) <= n - accepted
        taken = int(keep.sum())
        # candidates examined: the whole block, or up to the n-th acceptance
        num_candidates += size if accepted + taken < n else int(np.flatnonzero(keep)[-1]) + 1
        parts.append((indices[keep], states[keep], values[keep]))
        accepted += taken
        start += size
    return _concat(parts, _NAMES[:3], system.state_dim), num_candidates


def _concat(parts, names, state_dim):
    empty = {"indices": np.zeros((0,), np.uint32), "states": np.zeros((0, state_dim), np.float32),
             "values": np.zeros((0,), np.float32), "costs": np.zeros((0,), np.float32)}
    if not parts:
        return {name: empty[name] for name in names}
    return {name: np.concatenate(column) for name, column in zip(names, zip(*parts, strict=True), strict=True)}

