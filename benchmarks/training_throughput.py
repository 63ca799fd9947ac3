"""Throughput of one DeepReach training step (dubins3d avoid), against plain JAX and a matmul.

For each workload (SIREN width x depth, batch size) it times, in the same process and
interleaved round-robin so that a shared machine's load hits every candidate alike:

- ``fused``: ours: ``losses.pde_loss`` on a ``NeuralValue`` (``model.bind(params)``; batched SIREN
  pass with the input gradient and a hand-written parameter backward pass, the gradient
  computed in chunks of ``losses.fused_chunk_size`` points) + Adam: one full step on the
  plain HJB-VI loss;
- ``train_step``: ``training.make_train_step`` (sampling, PDE + boundary loss, adaptive weight, Adam);
- ``reverse`` / ``forward``: autodiff of ``NeuralValue.value`` (``networks.fast_sin``) for the input
  derivatives (reverse over reverse / forward then reverse);
- ``baseline``: the straightforward JAX step: ``jit(grad(sum(vmap(residual))))`` with
  ``jax.grad`` for the input derivatives of a SIREN with ``jnp.sin`` (as first written);
- ``matmul``: ``jnp.dot`` of ``(N, H) x (H, H)`` float32, as the machine's reference rate.

FLOPs counted for a step (``benchmarks._roofline.siren_train_point_flops``): per point
``6 x 2 x (L H^2 + in H + H)`` of products for ``L`` hidden ``H x H`` layers, ``in`` inputs and
one output: forward, input-gradient pass, and the parameter backward pass of both (two
products each), plus three times the state-step's bias, sine and gradient terms.
``flop_ratio`` = achieved step FLOP rate / matmul rate (same run, interleaved).

Usage: ``python benchmarks/training_throughput.py [--out PATH] [--repeats 7]``.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import optax

from benchmarks._machine import write_report
from benchmarks._roofline import siren_train_point_flops
from reachjax.systems import make_system
from reachjax.training import deepreach as training
from reachjax.training import losses
from reachjax.value.base import ValueModel
from reachjax.value.siren import OMEGA_0

WORKLOADS = ((512, 3, 8000), (128, 3, 4000))  # (hidden, hidden layers, points)
#: Original PyTorch DeepReach and a straightforward JAX step, measured on one of these 2-core
#: machines (from the issue), points per second.
ANCHORS = {"pytorch_deepreach": {"3x128@4000": 156e3, "3x512@8000": 17.8e3},
           "straightforward_jax": {"3x128@4000": 46.6e3, "3x512@8000": 7.3e3}}


def step_flops(in_features: int, hidden: int, layers: int, points: int) -> float:
    """FLOPs of one step on ``points`` points (``benchmarks._roofline.siren_train_point_flops``)."""
    return points * siren_train_point_flops((in_features,) + (hidden,) * (layers + 1) + (1,))


def adam_step(loss_fn, params, lr: float = 2e-5):
    """Jitted Adam step on ``loss_fn(params)`` from ``params``: a thunk returning ``(params, opt_state, loss)``."""
    opt = optax.adam(lr)
    opt_state = opt.init(params)

    @jax.jit
    def step(p, o):
        loss, grads = jax.value_and_grad(loss_fn)(p)
        updates, o = opt.update(grads, o, p)
        return optax.apply_updates(p, updates), o, loss

    return lambda: step(params, opt_state)


def ours_step(system, model, params, t, x):
    """The ``fused`` candidate: ``losses.pde_loss`` (hand-written fused backward) + Adam, one step."""
    return adam_step(lambda p: losses.pde_loss(system, model.bind(p), t, x, mode="fused"), params)


def workload_batch(system, points: int):
    """The collocation batch ``(t, x)`` every candidate of a workload is timed on."""
    settings = training.TrainSettings(numpoints=points, num_src_samples=points // 16, pretrain_iters=0, counter_end=1)
    return training.sample_batch(system, settings, jax.random.PRNGKey(1), 1)


def _candidates(system, model, params, t, x):

    def plain_value(p, ti, xi):  # the SIREN as first written: jnp.sin after each hidden layer
        z = model.network_input(ti, xi)
        layers = [p["params"][f"dense_{i}"] for i in range(len(p["params"]))]
        for i, layer in enumerate(layers):
            z = jnp.dot(z, layer["kernel"], precision=jax.lax.Precision.HIGHEST) + layer["bias"]
            if i < len(layers) - 1:
                z = jnp.sin(OMEGA_0 * z)
        return model.value_from_output(ti, xi, z[0])

    def baseline_loss(p):
        def residual(ti, xi):
            v, (vt, vx) = jax.value_and_grad(plain_value, argnums=(1, 2))(p, ti, xi)
            return jnp.abs(jnp.maximum(vt - system.hamiltonian(xi, vx), v - system.target(xi)))
        return jnp.sum(jax.vmap(residual)(t, x))

    settings = training.TrainSettings(numpoints=t.shape[0], pretrain_iters=0, counter_end=1, num_steps=1,
                                      num_src_samples=t.shape[0] // 16, hidden_features=model.hidden_features,
                                      num_hidden_layers=model.num_hidden_layers)
    state = training.init_train_state(model, settings)._replace(step=jnp.int32(1))
    train_step = training.make_train_step(model, settings)
    return {
        "fused": ours_step(system, model, params, t, x),
        "train_step": lambda: train_step(state),
        "reverse": adam_step(lambda p: losses.pde_loss(system, model.bind(p), t, x, mode="reverse"), params),
        "forward": adam_step(lambda p: losses.pde_loss(system, model.bind(p), t, x, mode="forward"), params),
        "baseline": adam_step(baseline_loss, params),
    }


def _time(fn):
    w0, c0 = time.perf_counter(), time.process_time()
    jax.block_until_ready(fn())
    return time.perf_counter() - w0, time.process_time() - c0


def bench_workload(hidden: int, layers: int, points: int, repeats: int) -> dict:
    system = make_system("dubins3d", "avoid")
    model = ValueModel(system, hidden, layers)
    params = model.init(jax.random.PRNGKey(0))
    t, x = workload_batch(system, points)
    fns = _candidates(system, model, params, t, x)
    a = jax.random.normal(jax.random.PRNGKey(2), (points, hidden), jnp.float32)
    b = jax.random.normal(jax.random.PRNGKey(3), (hidden, hidden), jnp.float32)
    matmul = jax.jit(jnp.dot)
    fns["matmul"] = lambda: matmul(a, b)
    compile_s = {}
    for name, fn in fns.items():  # compile and warm up
        compile_s[name] = round(_time(fn)[0], 3)
        _time(fn)
    wall = {name: [] for name in fns}
    cpu = {name: [] for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            w, c = _time(fn)
            wall[name].append(w)
            cpu[name].append(c)
    flops = step_flops(model.in_features, hidden, layers, points)
    matmul_s = statistics.median(wall["matmul"])
    matmul_gflops = 2 * points * hidden ** 2 / matmul_s / 1e9
    out = {"workload": f"{layers}x{hidden}@{points}", "hidden": hidden, "layers": layers, "points": points,
           "step_matmul_gflop": flops / 1e9, "matmul_gflop_per_s": matmul_gflops,
           "matmul_shape": [[points, hidden], [hidden, hidden]], "compile_s": compile_s, "candidates": {}}
    for name in fns:
        if name == "matmul":
            continue
        med = statistics.median(wall[name])
        out["candidates"][name] = {
            "step_ms_median": med * 1e3, "step_ms_min": min(wall[name]) * 1e3,
            "step_ms_all": [round(v * 1e3, 2) for v in wall[name]],
            "cpu_ms_median": statistics.median(cpu[name]) * 1e3,
            "points_per_s": points / med,
            "gflop_per_s": flops / med / 1e9, "flop_ratio": flops / med / 1e9 / matmul_gflops}
    c = out["candidates"]
    key = out["workload"]
    out["speedup_fused_over_baseline"] = c["baseline"]["step_ms_median"] / c["fused"]["step_ms_median"]
    anchor = ANCHORS["pytorch_deepreach"].get(key)
    if anchor is not None:
        out["speedup_fused_over_pytorch_anchor"] = c["fused"]["points_per_s"] / anchor
        out["speedup_train_step_over_pytorch_anchor"] = c["train_step"]["points_per_s"] / anchor
    return out


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "training_throughput.json")
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--workloads", default=",".join(f"{l}x{h}@{n}" for h, l, n in WORKLOADS),
                        help="comma-separated LxH@N")
    args = parser.parse_args(argv)
    workloads = []
    for item in args.workloads.split(","):
        shape, n = item.split("@")
        layers, hidden = shape.split("x")
        workloads.append((int(hidden), int(layers), int(n)))
    load_before = os.getloadavg()
    start = time.time()
    results = []
    for hidden, layers, points in workloads:
        results.append(bench_workload(hidden, layers, points, args.repeats))
        r = results[-1]
        summary = ", ".join(f"{k} {v['points_per_s'] / 1e3:.1f}k pts/s" for k, v in r["candidates"].items())
        print(f"{r['workload']}: {summary}; matmul {r['matmul_gflop_per_s']:.1f} GFLOP/s; "
              f"fused/baseline {r['speedup_fused_over_baseline']:.2f}x", flush=True)
    report = {
        "benchmark": "training_throughput", "system": "dubins3d avoid", "loss": "plain HJB-VI (L_pde) + Adam",
        "flop_count": "benchmarks._roofline.siren_train_point_flops: 6 x 2 x N x (L H^2 + in H + H) of products "
                      "per step plus the elementwise terms",
        "timing": f"median of {args.repeats} interleaved repeats after compile + warm-up",
        "anchors_points_per_s": ANCHORS, "results": results,
    }
    return write_report(args.out, report, started=start, load_before=load_before)


if __name__ == "__main__":
    main()
