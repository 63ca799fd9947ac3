"""Rollout throughput of the 3x512 multivehicle network against plain JAX and a matmul.

For each batch size ``B`` it times, in the same process and interleaved round-robin
(so a shared machine's load hits every candidate alike), ``B`` rollouts of
``K = horizon / dt`` Euler steps (default ``dt = 0.0025``, 400 steps):

- ``rollout``: ``reachjax.rollout.rollout`` with ``chunk_size = B`` (the public call,
  host work included);
- ``rollout_core``: its compiled chunk function alone (``rollout._rollout_chunk``);
- ``baseline``: the straightforward JAX rollout (previous implementation):
  ``jit(vmap(scan))`` of Euler steps whose policy takes ``jax.grad`` of the flax
  value network with plain ``jnp.sin`` (``baseline_rollout`` below);
- ``matmul_nn`` / ``matmul_nt``: chains of ``(B, 512) x (512, 512)`` float32 products
  (``x W`` and ``x W^T``, the shapes of the forward and input-gradient passes), the
  machine's reference rate at the rollout's shapes.

FLOPs per state-step: forward ``2 (in 512 + 3 512^2 + 512)`` (``in = 10``: time + 9
states) plus the input-gradient backward pass of the same size, i.e.
``4 (in 512 + 3 512^2 + 512) = 3.17 MFLOP``; elementwise work is not counted.
``flop_ratio`` = achieved rollout FLOP rate / measured matmul rate (the headline;
``roofline_traj_per_s`` is the matmul rate divided by the FLOPs of one trajectory).

Usage: ``python -m benchmarks.rollout_throughput [--out PATH] [--quick]``.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from reachjax import rollout as rollout_mod
from reachjax.io import atomic_write_json
from reachjax.networks import Siren
from reachjax.rollout import RolloutSettings, rollout, time_to_go_schedule
from reachjax.systems import make_system
from reachjax.value import ValueModel

CHECKPOINT = Path(__file__).resolve().parents[2] / "shared" / "deepreach_checkpoints" / "multivehicle_avoid.pth"
#: Measured on one of these 2-core machines (from the issue), trajectories per second.
ANCHORS = {"pytorch_simulator": {"256": 110, "2048": 160}, "straightforward_jax": {"256-2048": "96-101"},
           "matmul_gflop_per_s": 360, "roofline_traj_per_s": 280}


# ---- the previous implementation (baseline) ----------------------------------------------

class PlainSiren(nn.Module):
    """The SIREN of ``reachjax.networks.Siren`` with ``jnp.sin`` (same parameter names)."""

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
    return 2 * 2 * (in_features * hidden + layers * hidden ** 2 + hidden)


def _matmul_chains(batch: int, hidden: int, length: int):
    """Jitted chains of ``length`` products ``x W`` / ``x W^T`` with an orthogonal ``W`` (no denormals)."""
    q, _ = np.linalg.qr(np.random.default_rng(0).normal(size=(hidden, hidden)))
    w = jnp.asarray(q, jnp.float32)
    x = jax.random.normal(jax.random.PRNGKey(0), (batch, hidden), jnp.float32)

    def chain(transpose):
        @jax.jit
        def run(x, w):
            def body(c, _):
                return jnp.dot(c, w.T if transpose else w, precision=jax.lax.Precision.HIGHEST), None
            return jax.lax.scan(body, x, None, length=length)[0]
        return lambda: run(x, w)

    return chain(False), chain(True)


def _time(fn):
    t0 = time.perf_counter()
    jax.block_until_ready(fn())
    return time.perf_counter() - t0


def load_model():
    system = make_system("multivehicle")
    if CHECKPOINT.exists():
        from reachjax.deepreach_io import load_deepreach_model

        model, params = load_deepreach_model(CHECKPOINT, system)
        return model, params, str(CHECKPOINT.name)
    model = ValueModel(system, 512, 3)
    return model, model.init(jax.random.PRNGKey(0)), "random DeepReach init (checkpoint not found)"


def bench_batch(model, params, batch: int, settings: RolloutSettings, repeats: int) -> dict:
    system = model.system
    horizon = settings.resolve_horizon(system.t_max)
    steps = settings.num_steps(horizon)
    states = np.asarray(system.sample_test_box(jax.random.PRNGKey(batch), batch))
    times = jnp.asarray(time_to_go_schedule(horizon, settings.dt, steps))
    settings = RolloutSettings(dt=settings.dt, horizon=horizon, chunk_size=batch)
    wrapped = jax.vmap(system.wrap)(jnp.asarray(states))
    base = baseline_rollout(model)
    chain_len = 48
    nn_chain, nt_chain = _matmul_chains(batch, model.hidden_features, chain_len)

    def core():
        with jax.default_matmul_precision("highest"):
            return rollout_mod._rollout_chunk(model, params, wrapped, times, np.float32(settings.dt),
                                              np.float32(horizon))

    fns = {"rollout": lambda: rollout(model, params, states, settings)["costs"],
           "rollout_core": core,
           "baseline": lambda: base(params, wrapped, times, jnp.float32(settings.dt)),
           "matmul_nn": nn_chain, "matmul_nt": nt_chain}
    compile_s = {name: round(_time(fn), 3) for name, fn in fns.items()}  # compile + warm-up
    wall = {name: [] for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            wall[name].append(_time(fn))

    flops_traj = state_step_flops(model.in_features, model.hidden_features, model.num_hidden_layers) * steps
    mm_flops = 2 * batch * model.hidden_features ** 2 * chain_len
    mm = {name: mm_flops / min(wall[name]) / 1e9 for name in ("matmul_nn", "matmul_nt")}
    ref = mm["matmul_nn"]
    out = {"batch": batch, "steps": steps, "flop_per_trajectory": flops_traj,
           "matmul_gflop_per_s": mm, "roofline_traj_per_s": ref * 1e9 / flops_traj,
           "compile_and_first_call_s": compile_s, "candidates": {}}
    for name in ("rollout", "rollout_core", "baseline"):
        best = min(wall[name])
        out["candidates"][name] = {
            "seconds_min": best, "seconds_median": statistics.median(wall[name]),
            "seconds_all": [round(v, 3) for v in wall[name]],
            "traj_per_s": batch / best, "gflop_per_s": batch * flops_traj / best / 1e9,
            "flop_ratio": batch * flops_traj / best / 1e9 / ref}
    c = out["candidates"]
    out["speedup_over_baseline"] = c["baseline"]["seconds_min"] / c["rollout"]["seconds_min"]
    out["host_overhead_fraction"] = 1 - c["rollout_core"]["seconds_min"] / c["rollout"]["seconds_min"]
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
    model, params, source = load_model()
    load_before, start = os.getloadavg(), time.time()
    results = []
    for batch in (int(b) for b in args.batch_sizes.split(",")):
        r = bench_batch(model, params, batch, settings, args.repeats)
        results.append(r)
        c = r["candidates"]
        print(f"B={batch}: rollout {c['rollout']['traj_per_s']:.1f} traj/s "
              f"({c['rollout']['gflop_per_s']:.0f} GFLOP/s, {c['rollout']['flop_ratio']:.0%} of matmul "
              f"{r['matmul_gflop_per_s']['matmul_nn']:.0f}), core {c['rollout_core']['traj_per_s']:.1f}, "
              f"baseline {c['baseline']['traj_per_s']:.1f} traj/s, speed-up {r['speedup_over_baseline']:.2f}x",
              flush=True)
    report = {
        "benchmark": "rollout_throughput", "system": "multivehicle avoid", "network": source,
        "dt": args.dt, "horizon": settings.resolve_horizon(model.system.t_max),
        "flop_count": "per state-step 4 x (in 512 + 3 512^2 + 512), in = 10: forward + input-gradient pass; "
                      "matrix products only",
        "timing": f"min of {args.repeats} interleaved repeats after compile + warm-up",
        "headline": {str(r["batch"]): r["candidates"]["rollout"]["flop_ratio"] for r in results},
        "anchors": ANCHORS, "results": results,
        "machine": {"platform": platform.platform(), "processor": platform.processor(),
                    "cpu_count": os.cpu_count(), "jax": jax.__version__, "device": str(jax.devices()[0]),
                    "python": sys.version.split()[0], "loadavg_before": load_before,
                    "loadavg_after": os.getloadavg()},
        "seconds": round(time.time() - start, 1),
    }
    atomic_write_json(args.out, report)
    print(f"wrote {args.out}")
    return report


if __name__ == "__main__":
    main()
