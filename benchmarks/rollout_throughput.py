"""Rollout throughput of the 3x512 multivehicle network against plain JAX and a matmul.

For each batch size ``B`` it times, in the same process and interleaved round-robin
(so a shared machine's load hits every candidate alike), ``B`` rollouts of
``K = horizon / dt`` Euler steps (default ``dt = 0.0025``, 400 steps):

- ``rollout``: ``reachjax.simulate.rollouts.rollout`` with ``chunk_size = B`` (the public call,
  host work included);
- ``baseline``: the straightforward JAX rollout (previous implementation):
  ``jit(vmap(scan))`` of Euler steps whose policy takes ``jax.grad`` of the flax
  value network with plain ``jnp.sin`` (``baseline_rollout`` below);
- ``matmul``: a chain of the rollout's ``6 K`` large products, ``(B, 512) x (512, 512)``
  float32 (``3 K`` of ``x W``, then ``3 K`` of ``x W^T``: the forward and input-gradient
  shapes), the machine's reference rate at the rollout's shapes over as long a run.

FLOPs per state-step (``benchmarks._roofline.siren_state_step_flops`` of the layer widths
``10, 512, 512, 512, 512, 1``): the products of the forward pass ``2 (in 512 + 3 512^2 + 512)``
(``in = 10``: time + 9 states) plus the input-gradient pass of the same size, i.e.
``4 (in 512 + 3 512^2 + 512) = 3.17 MFLOP``, plus the bias, sine and gradient terms (0.4 %).
``flop_ratio`` = achieved rollout FLOP rate / measured matmul rate (the headline;
``roofline_traj_per_s`` is the matmul rate divided by the FLOPs of one trajectory).

Usage: ``python -m benchmarks.rollout_throughput [--out PATH] [--quick]``.
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from benchmarks._machine import write_report
from benchmarks._roofline import gemm_chain, siren_state_step_flops
from reachjax.simulate.rollouts import RolloutSettings, rollout, time_to_go_schedule
from reachjax.systems import make_system
from reachjax.value.base import ValueModel
from reachjax.zoo import pretrained_path

CHECKPOINT = pretrained_path("multivehicle_avoid")
#: Measured on one of these 2-core machines (from the issue), trajectories per second.
ANCHORS = {"pytorch_simulator": {"256": 110, "2048": 160}, "straightforward_jax": {"256-2048": "96-101"},
           "matmul_gflop_per_s": 360, "roofline_traj_per_s": 280}


# ---- the previous implementation (baseline) ----------------------------------------------

class PlainSiren(nn.Module):
    """The SIREN of ``reachjax.value.siren.Siren`` with ``jnp.sin`` (same parameter names)."""

    hidden_features: int = 512
    num_hidden_layers: int = 3

    @nn.compact
    def __call__(self, z):
        for i in range(self.num_hidden_layers + 2):
            last = i == self.num_hidden_layers + 1
            z = nn.Dense(1 if last else self.hidden_features, name=f"dense_{i}",
                         precision=jax.lax.Precision.HIGHEST)(z)
            z = z if last else jnp.sin(30.0 * z)
        return z


def baseline_rollout(model: ValueModel):
    """``jit(vmap(scan))`` rollout with ``jax.grad`` of the flax value (``jnp.sin``): costs only."""
    system, net = model.system, PlainSiren(model.hidden_features, model.num_hidden_layers)

    def value(params, t, x):
        return model.value_from_output(t, x, net.apply(params, model.network_input(t, x))[0])

    grad_x = jax.grad(value, argnums=2)

    def one(params, x0, times, dt):
        def step(carry, t):
            x, cost = carry
            p = grad_x(params, t, x)
            u, d = system.optimal_control(x, p), system.optimal_disturbance(x, p)
            x = system.wrap(x + dt * system.dynamics(x, u, d))
            return (x, jnp.minimum(cost, system.target(x))), None

        (_, cost), _ = jax.lax.scan(step, (x0, system.target(x0)), times)
        return cost

    return jax.jit(jax.vmap(one, in_axes=(None, 0, None, None)))


# ---- measurement -----------------------------------------------------------------------------

def state_step_flops(in_features: int, hidden: int = 512, layers: int = 3) -> float:
    """FLOPs of one state-step (``benchmarks._roofline.siren_state_step_flops``: the products and
    the bias, sine and gradient terms)."""
    return siren_state_step_flops((in_features,) + (hidden,) * (layers + 1) + (1,))["total"]


def _matmul_chain(batch: int, hidden: int, length: int):
    """``gemm_chain``: ``length`` products ``x W`` then ``length`` products ``x W^T``, exactly the
    rollout's ``6 K`` large products (3 forward + 3 input-gradient per step, ``length = 3 K``)."""
    return gemm_chain(batch, hidden, length)[0]


def _time(fn):
    w0, c0 = time.perf_counter(), time.process_time()
    jax.block_until_ready(fn())
    return time.perf_counter() - w0, time.process_time() - c0


def _fresh_wrap_seconds(system, states) -> float:
    """What ``rollout`` spends per call on ``jax.jit(jax.vmap(system.wrap))`` (a new jit each call)."""
    t0 = time.perf_counter()
    jax.block_until_ready(jax.jit(jax.vmap(system.wrap))(jnp.asarray(states)))
    return time.perf_counter() - t0


def load_model():
    system = make_system("multivehicle")
    if CHECKPOINT.exists():
        from reachjax.value.deepreach_io import load_deepreach_model

        return load_deepreach_model(CHECKPOINT, system), str(CHECKPOINT.name)
    model = ValueModel(system, 512, 3)
    return model.bind(model.init(jax.random.PRNGKey(0))), "random DeepReach init (checkpoint not found)"


def bench_batch(value, batch: int, settings: RolloutSettings, repeats: int) -> dict:
    model, params, system = value.model, value.params, value.system
    horizon = settings.resolve_horizon(system.t_max)
    steps = settings.num_steps(horizon)
    states = np.asarray(system.sample_test_box(jax.random.PRNGKey(batch), batch))
    times = jnp.asarray(time_to_go_schedule(horizon, settings.dt, steps))
    settings = RolloutSettings(dt=settings.dt, horizon=horizon, chunk_size=batch)
    wrapped = jax.vmap(system.wrap)(jnp.asarray(states))
    base = baseline_rollout(model)
    hidden = model.hidden_features
    fns = {"rollout": lambda: rollout(value, states, settings).costs,
           "baseline": lambda: base(params, wrapped, times, jnp.float32(settings.dt)),
           "matmul": _matmul_chain(batch, hidden, 3 * steps)}
    compile_s = {name: round(_time(fn)[0], 3) for name, fn in fns.items()}  # compile + warm-up
    wall = {name: [] for name in fns}
    cpu = {name: [] for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            w, c = _time(fn)
            wall[name].append(w)
            cpu[name].append(c)

    flops_traj = state_step_flops(model.in_features, hidden, model.num_hidden_layers) * steps
    mm_flops = 2 * batch * hidden ** 2 * 6 * steps
    mm_wall, mm_cpu = mm_flops / min(wall["matmul"]) / 1e9, mm_flops / min(cpu["matmul"]) / 1e9
    out = {"batch": batch, "steps": steps, "flop_per_trajectory": flops_traj,
           "matmul_shape": [[batch, hidden], [hidden, hidden]],
           "matmul_gflop_per_s": mm_wall, "matmul_gflop_per_cpu_s": mm_cpu,
           "roofline_traj_per_s": mm_wall * 1e9 / flops_traj,
           "compile_and_first_call_s": compile_s, "candidates": {}}
    for name in ("rollout", "baseline"):
        best, best_cpu = min(wall[name]), min(cpu[name])
        out["candidates"][name] = {
            "seconds_min": best, "seconds_all": [round(v, 3) for v in wall[name]],
            "cpu_seconds_min": best_cpu, "cpu_seconds_all": [round(v, 3) for v in cpu[name]],
            "traj_per_s": batch / best, "gflop_per_s": batch * flops_traj / best / 1e9,
            "flop_ratio": batch * flops_traj / best / 1e9 / mm_wall,
            "flop_ratio_cpu_time": batch * flops_traj / best_cpu / 1e9 / mm_cpu}
    c = out["candidates"]
    out["speedup_over_baseline"] = c["baseline"]["seconds_min"] / c["rollout"]["seconds_min"]
    out["speedup_over_baseline_cpu_time"] = c["baseline"]["cpu_seconds_min"] / c["rollout"]["cpu_seconds_min"]
    out["rollout_fresh_wrap_jit_s"] = _fresh_wrap_seconds(system, states)
    # the baseline computes the same rollouts: outcomes agree (float32 rounding aside)
    ours, theirs = np.asarray(fns["rollout"]()), np.asarray(fns["baseline"]())
    out["baseline_agreement"] = {"max_abs_cost_diff": float(np.max(np.abs(ours - theirs))),
                                 "same_unsafe_fraction": float(np.mean(
                                     np.asarray(system.violation(ours)) == np.asarray(system.violation(theirs))))}
    return out


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", type=Path,
                        default=Path(__file__).parent / "results" / "rollout_throughput.json")
    parser.add_argument("--batch-sizes", default="256,1024,2048", help="comma-separated")
    parser.add_argument("--dt", type=float, default=0.0025)
    parser.add_argument("--horizon", type=float, default=None, help="seconds (default: T = 1)")
    parser.add_argument("--repeats", type=int, default=2, help="interleaved timed repeats (min reported)")
    parser.add_argument("--quick", action="store_true", help="batch 256, 40 steps, one repeat")
    args = parser.parse_args(argv)
    if args.quick:
        args.batch_sizes, args.horizon, args.repeats = "256", 0.1, 1
    settings = RolloutSettings(dt=args.dt, horizon=args.horizon)
    value, source = load_model()
    load_before, start = os.getloadavg(), time.time()
    results = []
    for batch in (int(b) for b in args.batch_sizes.split(",")):
        r = bench_batch(value, batch, settings, args.repeats)
        results.append(r)
        c = r["candidates"]
        print(f"B={batch}: rollout {c['rollout']['traj_per_s']:.1f} traj/s "
              f"({c['rollout']['gflop_per_s']:.0f} GFLOP/s, {c['rollout']['flop_ratio']:.0%} of matmul "
              f"{r['matmul_gflop_per_s']:.0f}; by CPU time {c['rollout']['flop_ratio_cpu_time']:.0%}), "
              f"baseline {c['baseline']['traj_per_s']:.1f} traj/s, speed-up {r['speedup_over_baseline']:.2f}x",
              flush=True)
    report = {
        "benchmark": "rollout_throughput", "system": "multivehicle avoid", "network": source,
        "dt": args.dt, "horizon": settings.resolve_horizon(value.system.t_max),
        "flop_count": "per state-step benchmarks._roofline.siren_state_step_flops((10, 512, 512, 512, 512, 1)): "
                      "4 x (in 512 + 3 512^2 + 512) for the products of the forward + input-gradient pass, plus "
                      "the bias, sine and gradient terms",
        "timing": f"min of {args.repeats} interleaved repeats after compile + warm-up; wall clock and "
                  "process CPU time (robust to other processes' load)",
        "roofline": {str(r["batch"]): {"rollout_gflop_per_s": r["candidates"]["rollout"]["gflop_per_s"],
                                       "gemm_gflop_per_s": r["matmul_gflop_per_s"],
                                       "fraction_of_gemm": r["candidates"]["rollout"]["flop_ratio"]}
                     for r in results},
        "headline_flop_ratio": {str(r["batch"]): r["candidates"]["rollout"]["flop_ratio"] for r in results},
        "headline_flop_ratio_cpu_time": {str(r["batch"]): r["candidates"]["rollout"]["flop_ratio_cpu_time"]
                                         for r in results},
        "anchors": ANCHORS, "results": results,
    }
    return write_report(args.out, report, started=start, load_before=load_before)


if __name__ == "__main__":
    main()
