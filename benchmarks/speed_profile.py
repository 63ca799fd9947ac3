"""Where the time goes on CPU: one rollout step and one training step against the GEMM limit.

Measures, in one process and interleaved (candidate A, B, A, B, ...) so that other load on
the machine hits every candidate alike:

- ``gemm``: float32 products at the exact shapes and operand forms the two loops use, for
  XLA's default dot emitter (YNNPACK library fusions), XLA with them off (its Eigen dot),
  numpy's BLAS and torch (when installed): ``x W`` (forward), ``x W^T`` (input-gradient
  chain, batch-major), ``W x^T`` (the same product feature-major, output ``(hidden, n)``)
  and ``x^T g`` (the weight gradients of the backward pass). A library's rate is its
  fastest block; medians are recorded too.
- ``rollout``: the compiled rollout chunk (multivehicle 3x512, ``K`` steps) per step,
  against a scan of the same matrix products alone (3 ``x W`` + 3 ``x W^T`` of
  ``(B, 512) x (512, 512)`` per step, orthogonal ``W``); the difference is the non-GEMM
  part (sines and cosines, the elementwise backward chain, dynamics, cost, loop).
- ``training``: one Adam step on the dubins3d HJB-VI loss (``losses.pde_loss``, fused
  backward) against the same 18 large products alone (per hidden layer: forward ``x W``,
  input-gradient ``u W^T``, two backward products, two weight gradients ``x^T g``).
- ``candidates``: variants of each loop compiled in the same process with
  ``compiler_options`` (XLA debug options: dot emitter, threading, vector width) and, for
  training, the previous ``vmap``ped (feature-major) pass. Reported as the per-round time
  ratio ``baseline / candidate`` (> 1 is faster): median and min-max, plus the largest
  absolute difference of the outputs (costs, or parameters after the step) from the baseline.

Usage: ``python -m benchmarks.speed_profile [--out PATH] [--rounds 7] [--quick]``.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # before torch loads libgomp

import argparse
import functools
import statistics
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax

from benchmarks._timing import calibrated_blocks, interleave, spread
from benchmarks.rollout_throughput import CHECKPOINT, state_step_flops
from benchmarks.training_throughput import step_flops, workload_batch
from reachjax.simulate.rollouts import _rollout_chunk, time_to_go_schedule
from reachjax.systems import make_system
from reachjax.training import losses
from reachjax.training.loading import load_value_model
from reachjax.util.files import atomic_write_json
from reachjax.value import siren as networks
from reachjax.value.base import ValueModel

HI = jax.lax.Precision.HIGHEST
YNN = "xla_cpu_experimental_ynn_fusion_type"
#: XLA debug options tried on both loops (each compiled beside the default in one process)
OPTION_CANDIDATES = {
    "eigen_dot (YNNPACK fusions off)": {YNN: ""},
    "ynn_dot+eltwise (elementwise into YNNPACK too)": {YNN: "LIBRARY_FUSION_TYPE_DOT,LIBRARY_FUSION_TYPE_ELTWISE"},
    "xnn_graph (XNNPACK greedy graph fusion)": {YNN: "", "xla_cpu_use_xnnpack": True,
                                                 "xla_cpu_experimental_xnn_graph_fusion_mode":
                                                     "XNN_GRAPH_FUSION_MODE_GREEDY"},
    "one_thread (xla_cpu_multi_thread_eigen=false)": {"xla_cpu_multi_thread_eigen": False},
    "vector_width_512 (xla_cpu_prefer_vector_width=512)": {"xla_cpu_prefer_vector_width": 512},
}


def ratio_table(times: dict, baseline: str) -> dict:
    base = times[baseline]
    return {name: {"seconds": spread(t), "speedup_vs_baseline": spread([b / c for b, c in zip(base, t, strict=True)])}
            for name, t in times.items()}


def _torch():
    try:
        import torch
    except ImportError:
        return None
    torch.set_num_threads(2)
    return torch


# ---- matrix products at the loops' shapes -------------------------------------------------------

def gemm_forms(m: int, k: int, n: int, rounds: int, block_s: float = 0.3) -> dict:
    """GFLOP/s of the four operand forms of an ``(m, k) x (k, n)`` product, per library."""
    torch = _torch()
    rng = np.random.default_rng(0)
    a, w, g = (rng.standard_normal(s, np.float32) for s in ((m, k), (k, n), (m, n)))
    wt = np.ascontiguousarray(w.T)
    forms = {  # name: (jax fn, jax args, numpy thunk, torch operands)
        "x W": (lambda x, y: jnp.dot(x, y, precision=HI), (a, w), lambda: a @ w, (a, w, False, False)),
        "x W^T": (lambda x, y: jnp.dot(x, y.T, precision=HI), (a, wt), lambda: a @ wt.T, (a, wt, False, True)),
        "W x^T (feature-major)": (lambda x, y: jnp.dot(y.T, x.T, precision=HI), (a, w), lambda: wt @ a.T,
                                  (wt, a, False, True)),
        "x^T g (weight gradient)": (lambda x, y: jnp.dot(x.T, y, precision=HI), (a, g), lambda: a.T @ g,
                                    (a, g, True, False)),
    }
    flops = 2 * m * k * n
    out = {"shape": [[m, k], [k, n]], "forms": {}}
    for form, (fn, args, np_fn, (ta, tb, tra, trb)) in forms.items():
        jargs = [jnp.asarray(v) for v in args]
        cands = {}
        for label, options in (("xla_ynn", {}), ("xla_eigen", {YNN: ""})):
            compiled = jax.jit(fn).lower(*jargs).compile(compiler_options=options)
            cands[label] = functools.partial(compiled, *jargs)
        cands["numpy"] = np_fn
        if torch is not None:
            x1, x2 = torch.from_numpy(ta), torch.from_numpy(tb)
            x1, x2 = (x1.T if tra else x1), (x2.T if trb else x2)
            cands["torch"] = lambda x1=x1, x2=x2: torch.matmul(x1, x2)
        blocks, calls = calibrated_blocks(cands, block_s, probes=2)
        times = interleave(blocks, rounds, settle_s=0.1)[0]
        rates = {label: [calls[label] * flops / s / 1e9 for s in t] for label, t in times.items()}
        out["forms"][form] = {label: {"best_gflop_per_s": max(r), "median_gflop_per_s": statistics.median(r)}
                              for label, r in rates.items()}
    best = {label: max(f[label]["best_gflop_per_s"] for f in out["forms"].values())
            for label in next(iter(out["forms"].values()))}
    out["best_gflop_per_s"] = max(best.values())
    out["best_library"] = max(best, key=best.get)
    return out


# ---- rollout step --------------------------------------------------------------------------------

def _rollout_fn(value, batch: int, steps: int, options=None):
    states = value.system.sample_test_box(jax.random.PRNGKey(batch), batch)
    times = jnp.asarray(time_to_go_schedule(steps * 0.0025, 0.0025, steps))
    args = (value, jax.vmap(value.system.wrap)(states), times, np.float32(0.0025),
            np.float32(steps * 0.0025))
    with jax.default_matmul_precision("highest"):
        compiled = _rollout_chunk.lower(*args).compile(compiler_options=options or {})
    return lambda: compiled(*args)[1]


def _rollout_gemm_chain(batch: int, hidden: int, steps: int):
    """The rollout's large products alone: per step 3 ``x W`` then 3 ``x W^T`` (orthogonal ``W``)."""
    q = [np.linalg.qr(np.random.default_rng(i).normal(size=(hidden, hidden)))[0] for i in range(3)]
    ws = [jnp.asarray(m, jnp.float32) for m in q]
    x = jax.random.normal(jax.random.PRNGKey(0), (batch, hidden), jnp.float32)

    @jax.jit
    def run(x, ws):
        def step(c, _):
            for w in ws:
                c = jnp.dot(c, w, precision=HI)
            for w in ws[::-1]:
                c = jnp.dot(c, w.T, precision=HI)
            return c, None
        return jax.lax.scan(step, x, None, length=steps)[0]

    return lambda: run(x, ws)


def profile_rollout(batch: int, steps: int, rounds: int) -> dict:
    value = load_value_model(CHECKPOINT)
    model = value.model
    hidden = model.hidden_features
    fns = {"rollout": _rollout_fn(value, batch, steps), "gemm_chain": _rollout_gemm_chain(batch, hidden, steps)}
    for fn in fns.values():
        jax.block_until_ready(fn())
    times = interleave(fns, rounds)[0]
    step_flops_ = batch * state_step_flops(model.in_features, hidden, model.num_hidden_layers)
    chain_flops = batch * 6 * 2 * hidden ** 2
    full = [s / steps for s in times["rollout"]]
    gemm = [s / steps for s in times["gemm_chain"]]
    return {"batch": batch, "steps": steps, "flop_per_step": step_flops_,
            "step_ms": spread([s * 1e3 for s in full]), "gemm_chain_step_ms": spread([s * 1e3 for s in gemm]),
            "gemm_share": spread([g / f for f, g in zip(full, gemm, strict=True)]),
            "step_gflop_per_s": spread([step_flops_ / s / 1e9 for s in full]),
            "gemm_chain_gflop_per_s": spread([chain_flops / s / 1e9 for s in gemm])}


# ---- training step -------------------------------------------------------------------------------

def _training_parts(hidden: int, layers: int, points: int):
    system = make_system("dubins3d", "avoid")
    model = ValueModel(system, hidden, layers)
    params = model.init(jax.random.PRNGKey(0))
    t, x = workload_batch(system, points)
    return system, model, params, t, x


def _previous_pass(params, inputs):
    return jax.vmap(networks._siren_pass, in_axes=(None, 0))(params, inputs)


@jax.custom_vjp
def _siren_vmapped(params, inputs):
    out, grad_in, _ = _previous_pass(params, inputs)
    return out, grad_in


def _siren_vmapped_fwd(params, inputs):
    out, grad_in, saved = _previous_pass(params, inputs)
    return (out, grad_in), (params, saved)


_siren_vmapped.defvjp(_siren_vmapped_fwd, networks._siren_bwd)


def _train_fn(hidden: int, layers: int, points: int, options=None, siren=None, chunk_size=-1):
    """Compiled Adam step; ``siren`` swaps the batched network pass (``losses.siren_and_input_grad``),
    ``chunk_size`` is ``pde_loss``'s (``None``: the whole batch in one pass)."""
    system, model, params, t, x = _training_parts(hidden, layers, points)
    opt = optax.adam(2e-5)
    state = opt.init(params)

    def step(p, o):
        loss, grads = jax.value_and_grad(
            lambda q: losses.pde_loss(system, model.bind(q), t, x, mode="fused", chunk_size=chunk_size))(p)
        updates, o = opt.update(grads, o, p)
        return optax.apply_updates(p, updates), o, loss

    saved = losses.siren_and_input_grad
    if siren is not None:
        losses.siren_and_input_grad = siren
    try:
        compiled = jax.jit(step).lower(params, state).compile(compiler_options=options or {})
    finally:
        losses.siren_and_input_grad = saved
    return lambda: compiled(params, state)[0]


def _training_gemm_set(hidden: int, layers: int, points: int):
    """The step's large products alone: per hidden layer ``x W``, ``u W^T`` (x2), ``g W`` and two ``x^T g``."""
    rng = np.random.default_rng(0)
    xs = jnp.asarray(rng.standard_normal((points, hidden), np.float32))
    ws = [jnp.asarray(rng.standard_normal((hidden, hidden), np.float32) / hidden ** 0.5) for _ in range(layers)]

    @jax.jit
    def run(x, ws):
        acc = []
        for w in ws:
            acc += [jnp.dot(x, w, precision=HI), jnp.dot(x, w.T, precision=HI), jnp.dot(x + 1, w, precision=HI),
                    jnp.dot(x + 2, w.T, precision=HI), jnp.dot(x.T, x + 3, precision=HI),
                    jnp.dot((x + 4).T, x, precision=HI)]
        return acc

    return lambda: run(xs, ws)


def profile_training(hidden: int, layers: int, points: int, rounds: int) -> dict:
    fns = {"train_step": _train_fn(hidden, layers, points), "gemm_set": _training_gemm_set(hidden, layers, points)}
    for fn in fns.values():
        jax.block_until_ready(fn())
    times = interleave(fns, rounds)[0]
    flops = step_flops(4, hidden, layers, points)
    gemm_flops = 6 * layers * 2 * points * hidden ** 2
    return {"workload": f"{layers}x{hidden}@{points}", "flop_per_step": flops,
            "step_ms": spread([s * 1e3 for s in times["train_step"]]),
            "gemm_set_ms": spread([s * 1e3 for s in times["gemm_set"]]),
            "gemm_share": spread([g / f for f, g in zip(times["train_step"], times["gemm_set"], strict=True)]),
            "step_gflop_per_s": spread([flops / s / 1e9 for s in times["train_step"]]),
            "gemm_set_gflop_per_s": spread([gemm_flops / s / 1e9 for s in times["gemm_set"]])}


# ---- candidates ----------------------------------------------------------------------------------

def _max_diff(a, b) -> float:
    return max(float(np.max(np.abs(np.asarray(u, np.float64) - np.asarray(v, np.float64))))
               for u, v in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b), strict=True))


def _compare(fns: dict, rounds: int) -> dict:
    outs = {name: jax.block_until_ready(fn()) for name, fn in fns.items()}
    table = ratio_table(interleave(fns, rounds)[0], "baseline")
    for name in fns:
        table[name]["max_abs_output_diff"] = _max_diff(outs[name], outs["baseline"])
    return table


def rollout_candidates(batch: int, steps: int, rounds: int) -> dict:
    value = load_value_model(CHECKPOINT)
    fns = {"baseline": _rollout_fn(value, batch, steps)}
    for name, options in OPTION_CANDIDATES.items():
        fns[name] = _rollout_fn(value, batch, steps, options)
    return {"batch": batch, "steps": steps, "output": "costs", "table": _compare(fns, rounds)}


def training_candidates(hidden: int, layers: int, points: int, rounds: int) -> dict:
    fns = {"baseline": _train_fn(hidden, layers, points),
           "whole batch in one pass (pde_loss chunk_size=None)": _train_fn(hidden, layers, points, chunk_size=None),
           "vmapped pass (feature-major input-gradient products)": _train_fn(hidden, layers, points,
                                                                              siren=_siren_vmapped)}
    for name, options in OPTION_CANDIDATES.items():
        fns[name] = _train_fn(hidden, layers, points, options)
    return {"workload": f"{layers}x{hidden}@{points}", "output": "parameters after one Adam step",
            "table": _compare(fns, rounds)}


# ---- report --------------------------------------------------------------------------------------

def machine() -> dict:
    from reachjax.util.provenance import cpu_model

    torch = _torch()
    return {"cpu_model": cpu_model(), "nproc": os.cpu_count(), "jax": jax.__version__,
            "numpy": np.__version__, "torch": None if torch is None else torch.__version__,
            "xla_flags": os.environ.get("XLA_FLAGS", "")}


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "speed_profile.json")
    parser.add_argument("--rounds", type=int, default=7, help="interleaved rounds per comparison")
    parser.add_argument("--steps", type=int, default=40, help="rollout steps per timed call")
    parser.add_argument("--quick", action="store_true", help="batch 256, 3x128@4000 only, 3 rounds, 10 steps")
    args = parser.parse_args(argv)
    batches, workloads = (256, 2048), ((512, 3, 8000), (128, 3, 4000))
    if args.quick:
        batches, workloads, args.rounds, args.steps = (256,), ((128, 3, 4000),), 3, 10
    start = time.time()
    report = {"benchmark": "speed_profile", "quick": args.quick, "machine": machine(),
              "timing": f"{args.rounds} interleaved rounds per comparison; spreads are median, min, max over rounds",
              "gemm": [], "rollout": [], "training": [], "candidates": {"rollout": [], "training": []}}
    for b in batches:
        report["gemm"].append(gemm_forms(b, 512, 512, args.rounds))
        report["rollout"].append(profile_rollout(b, args.steps, args.rounds))
        report["candidates"]["rollout"].append(rollout_candidates(b, args.steps, args.rounds))
        r = report["rollout"][-1]
        print(f"rollout B={b}: {r['step_ms']['median']:.2f} ms/step, GEMM share {r['gemm_share']['median']:.2f}",
              flush=True)
    for hidden, layers, points in workloads:
        report["gemm"].append(gemm_forms(points, hidden, hidden, args.rounds))
        report["training"].append(profile_training(hidden, layers, points, args.rounds))
        report["candidates"]["training"].append(training_candidates(hidden, layers, points, args.rounds))
        r = report["training"][-1]
        print(f"training {r['workload']}: {r['step_ms']['median']:.1f} ms/step, GEMM share "
              f"{r['gemm_share']['median']:.2f}", flush=True)
    report["seconds"] = round(time.time() - start, 1)
    atomic_write_json(args.out, report)
    print(f"wrote {args.out}")
    return report


if __name__ == "__main__":
    main()
