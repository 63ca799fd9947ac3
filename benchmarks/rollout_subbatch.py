"""Rollout chunk variants that process a chunk's trajectories in sub-batches, against the default.

The question: do the ``(B, hidden)`` activations of each policy evaluation fall out of the
core caches at large ``B``, so that evaluating the policy on sub-batches of ``b`` states
would be faster? Compiled in one process beside ``reachjax.rollout._rollout_chunk`` (the
default) on the multivehicle 3x512 network and the first ``B`` reference states, timed
interleaved (default, variant, default, variant, ...); reported per variant as the
per-round ratio ``default / variant`` (> 1 is faster), median and min-max, with the largest
absolute cost difference from the default and how many costs differ at all.

Variants (``name:b``):

- ``outer:b``: ``lax.map`` over sub-batches of ``b`` trajectories, each rolled out over the
  whole horizon before the next starts;
- ``perstep:b``: one ``scan`` over time with the ``(B, state_dim)`` states as its carry;
  each step evaluates the policy and the Euler update sub-batch by sub-batch (``lax.map``),
  ``b = B`` being the batched carry alone;
- ``batched:b``: as ``perstep``, with the policy's input gradient from the batch-major
  pass ``networks._batched_pass`` (``u W^T`` products) instead of a ``vmap`` of the
  per-state pass, and the Euler update written out (``x + dt f``).

Usage: ``python -m benchmarks.rollout_subbatch [--batch 256] [--steps 100] [--rounds 10]
[--variants perstep:128,outer:128,batched:256]``.
"""

from __future__ import annotations

import argparse
import functools
import os
import statistics
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks.peer_torch import REFERENCE
from benchmarks.rollout_throughput import CHECKPOINT
from reachjax import networks
from reachjax.io import atomic_write_json
from reachjax.loading import load_value_model
from reachjax.rollout import (
    _rollout_chunk,
    euler_step,
    rollout_one,
    running_cost_init,
    running_cost_update,
    time_to_go_schedule,
    wrap_states,
)


def _split(b: int, *arrays):
    return tuple(a.reshape(a.shape[0] // b, b, *a.shape[1:]) for a in arrays)


def _values(model, params, horizon, states):
    return jax.vmap(model.value, in_axes=(None, None, 0))(params, horizon, states)


@functools.partial(jax.jit, static_argnums=(6,))
def outer(model, params, states, times, dt, horizon, sub):
    """``lax.map`` over sub-batches of whole rollouts."""
    one = jax.vmap(rollout_one, in_axes=(None, None, 0, None, None))
    (xs,) = _split(min(sub, len(states)), states)
    costs = jax.lax.map(lambda s: one(model, params, s, times, dt)[0], xs)
    return _values(model, params, horizon, states), costs.reshape(-1)


def _scan_steps(model, states, times, substep, sub):
    system = model.system
    n, b = len(states), min(sub, len(states))
    cost0, worst0 = jax.vmap(running_cost_init, in_axes=(None, 0))(system, states)

    def step(carry, inputs):
        if b == n:
            return substep(carry, *inputs), None
        out = jax.lax.map(lambda part: substep(part, *inputs), _split(b, *carry))
        return tuple(a.reshape(n, *a.shape[2:]) for a in out), None

    steps = jnp.arange(times.shape[0], dtype=states.dtype)
    (_, costs, _), _ = jax.lax.scan(step, (states, cost0, worst0), (steps, times))
    return costs


@functools.partial(jax.jit, static_argnums=(6,))
def perstep(model, params, states, times, dt, horizon, sub):
    """Time scan over the batched carry; policy and update sub-batch by sub-batch."""
    system = model.system

    def substep(carry, k, t_go):
        x, cost, worst = carry
        x = jax.vmap(euler_step, in_axes=(None, None, 0, None, None, None))(model, params, x, k, t_go, dt)
        cost, worst = jax.vmap(running_cost_update, in_axes=(None, 0, 0, 0))(system, cost, worst, x)
        return x, cost, worst

    return _values(model, params, horizon, states), _scan_steps(model, states, times, substep, sub)


@functools.partial(jax.jit, static_argnums=(6, 7))
def batched(model, params, states, times, dt, horizon, sub, matmul=None):
    """As ``perstep``, with the batch-major input-gradient pass and the Euler update written out;
    ``matmul`` as in ``networks._batched_pass`` (``jnp.dot`` when None)."""
    system = model.system

    def substep(carry, k, t_go):
        x, cost, worst = carry
        inputs = jax.vmap(model.network_input, in_axes=(None, 0))(t_go, x)
        _, g, _ = networks._batched_pass(params, inputs, matmul=matmul)
        p = (g[:, 1:1 + system.state_dim] / jnp.asarray(system.state_var, x.dtype)) * model.output_scale(t_go)
        p = p + jax.vmap(jax.grad(model.value_offset))(x)
        f = jax.vmap(system.dynamics)(x, jax.vmap(system.optimal_control)(x, p),
                                      jax.vmap(system.optimal_disturbance)(x, p))
        x = jax.vmap(system.wrap)(x + dt * f)
        cost, worst = jax.vmap(running_cost_update, in_axes=(None, 0, 0, 0))(system, cost, worst, x)
        return x, cost, worst

    return _values(model, params, horizon, states), _scan_steps(model, states, times, substep, sub)


VARIANTS = {"outer": outer, "perstep": perstep, "batched": batched}


def _spread(values) -> str:
    return f"{statistics.median(values):.3f} ({min(values):.3f}-{max(values):.3f})"


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--steps", type=int, default=100, help="Euler steps of dt 0.0025")
    parser.add_argument("--rounds", type=int, default=10)
    parser.add_argument("--variants", default="perstep:128,outer:128,batched:256")
    parser.add_argument("--out", type=Path, default=None,
                        help="JSON path (default benchmarks/results/rollout_subbatch_B<batch>.json)")
    args = parser.parse_args(argv)
    model, params = load_value_model(CHECKPOINT)
    dt, horizon = np.float32(0.0025), np.float32(args.steps * 0.0025)
    times = jnp.asarray(time_to_go_schedule(float(horizon), float(dt), args.steps))
    states = wrap_states(model.system, jnp.asarray(np.load(REFERENCE)["states"][:args.batch], jnp.float32))
    fns = {"default": functools.partial(_rollout_chunk, model, params, states, times, dt, horizon)}
    for spec in args.variants.split(","):
        name, sub = spec.split(":")
        assert args.batch % int(sub) == 0, f"sub-batch {sub} does not divide the batch {args.batch}"
        fns[spec] = functools.partial(VARIANTS[name], model, params, states, times, dt, horizon, int(sub))
    costs, wall = {}, {name: [] for name in fns}
    with jax.default_matmul_precision("highest"):
        for name, fn in fns.items():
            costs[name] = np.asarray(jax.block_until_ready(fn())[1])  # compile + first call
        for _ in range(args.rounds):
            for name, fn in fns.items():
                t0 = time.perf_counter()
                jax.block_until_ready(fn())
                wall[name].append(time.perf_counter() - t0)
    report = {}
    for name in fns:
        ratios = [b / c for b, c in zip(wall["default"], wall[name])]
        diff = np.abs(costs[name].astype(np.float64) - costs["default"])
        report[name] = {"seconds_median": statistics.median(wall[name]), "default_over_variant": ratios,
                        "max_abs_cost_diff": float(np.max(diff)), "costs_differing": int(np.sum(diff > 0))}
        print(f"B={args.batch} {name:14s} {statistics.median(wall[name]):.3f} s/call  default/variant "
              f"{_spread(ratios)}  max |cost diff| {np.max(diff):.2e} ({int(np.sum(diff > 0))} differ)", flush=True)
    out = args.out or Path(__file__).parent / "results" / f"rollout_subbatch_B{args.batch}.json"
    atomic_write_json(out, {"benchmark": "rollout_subbatch", "batch": args.batch, "steps": args.steps,
                            "rounds": args.rounds, "variants": report,
                            "machine": {"cpu_count": os.cpu_count(), "jax": jax.__version__}})
    print(f"wrote {out}")
    return report


if __name__ == "__main__":
    main()
