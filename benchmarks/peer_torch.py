"""Ours against the PyTorch DeepReach loops and the machine's best float32 matrix product, in one run.

Times, in one process with the candidates interleaved (ours, PyTorch, ours, PyTorch, ...)
so that a shared machine's load hits both alike:

- rollouts: ``reachjax.simulate.rollouts.rollout`` of the shipped 3x512 multivehicle network (dt
  0.0025, 400 steps, ``chunk_size = B``) against ``_torch_deepreach.multivehicle_rollout``
  (the original DeepReach verification loop: forward on ``(t, (x - mean) / var)``,
  ``torch.autograd.grad``, ``omega_max * sign(dV/dtheta)``, Euler, wrap, running minimum of
  the collision distance) on the same states, for each batch ``B``;
- training: one Adam step on the dubins3d avoid HJB-VI loss: ours as
  ``benchmarks.training_throughput`` times it (``losses.pde_loss``, fused backward) against
  ``_torch_deepreach.Dubins3DTrainStep`` (``create_graph=True`` double backpropagation),
  same initial weights and collocation batch;
- float32 matrix products at the same shapes (``(B, 512) x (512, 512)``, ``(N, H) x (H, H)``):
  ``jnp.dot`` (XLA), numpy's BLAS and ``torch.matmul``, interleaved, at least 5 blocks each;
  a library's rate is its fastest block and the *best GEMM rate* the largest of those.

Reported per workload: per-repeat timings, median and min-max of trajectories/s or
points/s for both; ``ours / torch`` (the headline: median and min-max of the per-pair
ratios); ``ours / best GEMM`` and ``ours / XLA dot`` (achieved matrix-product FLOP rate over
the product rate, per repeat; FLOPs counted as in ``rollout_throughput`` and ``training_throughput``).
Fidelity is asserted, not just recorded: the PyTorch rollout's costs must match ours (and
the original simulator's reference costs, at the full horizon) to 1e-4 on at least 99% of
the states with at least 99.9% of the safe/unsafe labels agreeing, and the two training
losses at the first step must agree to 1e-4 relative.

PyTorch runs on the CPU with ``--torch-threads`` threads (2) and libgomp's passive wait
policy (``OMP_WAIT_POLICY=PASSIVE`` unless set: with spinning waits two OpenMP threads
collapse whenever another process holds a core). Without torch (the ``bench-torch`` extra)
the script prints a notice, writes nothing and exits 0.

Usage: ``python -m benchmarks.peer_torch [--out PATH] [--repeats 3] [--quick]``.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # read when libgomp loads (with torch, below)

import argparse
import math
import platform
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks._timing import calibrated_blocks, interleave, spread, timed
from benchmarks.rollout_throughput import CHECKPOINT, state_step_flops
from benchmarks.training_throughput import WORKLOADS, ours_step, step_flops, workload_batch
from reachjax.simulate.rollouts import RolloutSettings, rollout, time_to_go_schedule
from reachjax.systems import make_system
from reachjax.training.loading import load_value_model
from reachjax.util.files import atomic_write_json
from reachjax.util.provenance import cpu_model
from reachjax.value.base import ValueModel

REFERENCE = Path(__file__).resolve().parents[1] / "tests" / "data" / "reference" / "multivehicle_rollouts.npz"
NOTICE = ("peer_torch: skipped, torch is not installed (install the optional extra: "
          "pip install -e '.[bench-torch]'); nothing measured, no JSON written")
#: fidelity bars (for the reference simulator): cost tolerance, share within it, label agreement
COST_TOL, WITHIN_SHARE, LABEL_SHARE = 1e-4, 0.99, 0.999
LOSS_RTOL = 1e-4


def torch_available() -> bool:
    try:
        import torch  # noqa: F401
    except ImportError:
        return False
    return True


# ---- matrix products -----------------------------------------------------------------------------

def gemm_rates(shape, repeats: int, block_s: float = 0.5) -> dict:
    """GFLOP/s of float32 ``(m, k) x (k, n)`` for XLA, numpy's BLAS and torch, interleaved.

    Each timed block repeats the product until it lasts about ``block_s`` (calibrated once).
    A library's rate is its fastest block (other processes only ever slow a block down); the
    best rate is the largest of those. Medians and spreads are recorded too.
    """
    import torch

    m, k, n = shape
    rng = np.random.default_rng(0)
    a, b = rng.standard_normal((m, k), np.float32), rng.standard_normal((k, n), np.float32)
    ja, jb = jnp.asarray(a), jnp.asarray(b)
    dot = jax.jit(lambda x, y: jnp.dot(x, y, precision=jax.lax.Precision.HIGHEST))
    ta, tb = torch.from_numpy(a), torch.from_numpy(b)
    tc, c = torch.empty((m, n)), np.empty((m, n), np.float32)
    once = {"xla_dot": lambda: dot(ja, jb), "numpy": lambda: np.matmul(a, b, out=c),
            "torch": lambda: torch.matmul(ta, tb, out=tc)}
    blocks, calls = calibrated_blocks(once, block_s)
    wall, _, _ = interleave(blocks, repeats, settle_s=0.2)
    flops = 2 * m * k * n
    rates = {name: [calls[name] * flops / s / 1e9 for s in wall[name]] for name in once}
    out = {"shape": [[m, k], [k, n]], "calls_per_block": calls,
           "gflop_per_s": {name: spread(r) for name, r in rates.items()}}
    best = max(once, key=lambda name: max(rates[name]))
    out["best"] = best
    out["best_gflop_per_s"] = max(rates[best])
    return out


# ---- rollouts --------------------------------------------------------------------------------------

def _rollout_states(system, batch: int):
    """The first ``batch`` reference states (original simulator's draws) when there are enough."""
    if REFERENCE.exists():
        data = np.load(REFERENCE)
        if len(data["states"]) >= batch:
            return np.asarray(data["states"][:batch], np.float32), np.asarray(data["costs"][:batch])
    return np.asarray(system.sample_test_box(jax.random.PRNGKey(batch), batch), np.float32), None


def _agreement(system, ours, theirs) -> dict:
    diff = np.abs(np.asarray(ours, np.float64) - np.asarray(theirs, np.float64))
    labels = np.asarray(system.violation(np.asarray(ours))) == np.asarray(system.violation(np.asarray(theirs)))
    return {"n": int(diff.size), "max_abs_cost_diff": float(np.max(diff)),
            "cost_within_1e-4": float(np.mean(diff <= COST_TOL)), "label_agreement": float(np.mean(labels)),
            "label_disagreements": int(np.sum(~labels))}


def _check(name: str, agreement: dict, enforce: bool = True) -> bool:
    """Whether ``agreement`` meets the fidelity bars; with ``enforce`` an AssertionError when not."""
    ok = agreement["cost_within_1e-4"] >= WITHIN_SHARE and agreement["label_agreement"] >= LABEL_SHARE
    assert ok or not enforce, f"{name}: the PyTorch rollout does not reproduce the costs ({agreement})"
    return ok


def bench_rollout(value, torch_net, batch: int, steps: int, dt: float, repeats: int, *,
                  enforce: bool = True) -> dict:
    """Ours against ``multivehicle_rollout`` on ``batch`` states; PyTorch runs where ``torch_net`` lies
    (None: ours alone, no torch needed).

    The fidelity bars are asserted (``enforce``) or only recorded (``fidelity["passed"]``)."""
    model, system = value.model, value.system
    horizon = steps * dt
    states, reference = _rollout_states(system, batch)
    states = np.asarray(jax.vmap(system.wrap)(jnp.asarray(states)))
    times = time_to_go_schedule(horizon, dt, steps)
    settings = RolloutSettings(dt=dt, horizon=horizon, chunk_size=batch)
    fns = {"ours": lambda: rollout(value, states, settings).costs}
    if torch_net is not None:
        from benchmarks import _torch_deepreach as td

        fns["torch"] = lambda: td.multivehicle_rollout(
            torch_net, states, times, dt=dt, state_mean=model.normalisation.state_mean,
            state_var=model.normalisation.state_var,
            value_scale=model.normalisation.value_var / model.normalisation.value_normto, velocity=system.velocity,
            omega_max=system.omega_max, radius=system.radius)
    warm = {name: round(timed(fn)[0], 3) for name, fn in fns.items()}  # compile + first call
    wall, cpu, last = interleave(fns, repeats)
    flops = batch * steps * state_step_flops(model.in_features, model.hidden_features, model.num_hidden_layers)
    out = {"batch": batch, "steps": steps, "dt": dt, "flop_per_call": flops,
           "compile_and_first_call_s": warm, "candidates": {}}
    for name in fns:
        out["candidates"][name] = {"seconds": spread(wall[name]), "cpu_seconds": spread(cpu[name]),
                                   "traj_per_s": spread([batch / s for s in wall[name]]),
                                   "gflop_per_s": spread([flops / s / 1e9 for s in wall[name]])}
    if torch_net is None:
        return out
    out["ours_over_torch"] = spread([t / o for o, t in zip(wall["ours"], wall["torch"], strict=True)])
    out["fidelity"] = {"torch_vs_ours": _agreement(system, last["ours"], last["torch"])}
    passed = _check(f"B={batch}", out["fidelity"]["torch_vs_ours"], enforce)
    if reference is not None and math.isclose(horizon, system.t_max):
        out["fidelity"]["torch_vs_reference"] = _agreement(system, reference, last["torch"])
        out["fidelity"]["ours_vs_reference"] = _agreement(system, reference, last["ours"])
        passed &= _check(f"B={batch} (reference)", out["fidelity"]["torch_vs_reference"], enforce)
    out["fidelity"]["passed"] = passed
    return out


# ---- training ---------------------------------------------------------------------------------------

def bench_training(hidden: int, layers: int, points: int, repeats: int, lr: float = 2e-5,
                   device: str | None = "cpu", *, enforce: bool = True) -> dict:
    """Ours against ``Dubins3DTrainStep`` (PyTorch on ``device``; None: ours alone, no torch needed)
    on one workload; the first-step losses must agree (``enforce``: asserted, else only recorded
    as ``first_step_loss["passed"]``)."""
    system = make_system("dubins3d", "avoid")
    model = ValueModel(system, hidden, layers)
    params = model.init(jax.random.PRNGKey(0))
    t, x = workload_batch(system, points)
    ours = ours_step(system, model, params, t, x)
    ours_loss = float(ours()[2])  # compile + first call, from the shared initial weights
    jax.block_until_ready(ours())  # a second warm-up call
    flops = step_flops(model.in_features, hidden, layers, points)
    out = {"workload": f"{layers}x{hidden}@{points}", "hidden": hidden, "layers": layers, "points": points,
           "flop_per_step": flops, "first_step_loss": {"ours": ours_loss}, "candidates": {}}
    if device is None:
        wall, cpu, _ = interleave({"ours": ours}, repeats)
        out["candidates"]["ours"] = _step_rates(wall["ours"], cpu["ours"], points, flops)
        return out
    from benchmarks import _torch_deepreach as td

    torch_step = td.Dubins3DTrainStep(
        td.siren_from_flax(params, device), np.asarray(t), np.asarray(x), lr=lr,
        state_mean=model.normalisation.state_mean, state_var=model.normalisation.state_var,
        value_mean=model.normalisation.value_mean,
        value_scale=model.normalisation.value_var / model.normalisation.value_normto, velocity=system.velocity,
        omega_max=system.omega_max, radius=system.radius)
    torch_loss = torch_step()
    torch_step()  # a second warm-up call
    rel = abs(torch_loss - ours_loss) / max(abs(ours_loss), 1e-30)
    assert rel <= LOSS_RTOL or not enforce, \
        f"{layers}x{hidden}@{points}: loss {torch_loss} (torch) vs {ours_loss} (ours)"
    wall, cpu, _ = interleave({"ours": ours, "torch": torch_step}, repeats)
    out["first_step_loss"].update(torch=torch_loss, rel_diff=rel, passed=rel <= LOSS_RTOL)
    for name in ("ours", "torch"):
        out["candidates"][name] = _step_rates(wall[name], cpu[name], points, flops)
    out["ours_over_torch"] = spread([t / o for o, t in zip(wall["ours"], wall["torch"], strict=True)])
    return out


def _step_rates(wall, cpu, points: int, flops: float) -> dict:
    return {"step_ms": spread([s * 1e3 for s in wall]), "cpu_ms": spread([s * 1e3 for s in cpu]),
            "points_per_s": spread([points / s for s in wall]), "gflop_per_s": spread([flops / s / 1e9 for s in wall])}


# ---- report ----------------------------------------------------------------------------------------

def _ratios(entry: dict, gemm: dict) -> None:
    """Add ``<candidate>_over_best_gemm`` and ``<candidate>_over_xla_dot`` (median, min-max) to ``entry``."""
    best, xla = gemm["best_gflop_per_s"], gemm["gflop_per_s"]["xla_dot"]["max"]
    entry["gemm"] = gemm
    for name, cand in entry["candidates"].items():
        rates = cand["gflop_per_s"]["all"]
        entry[f"{name}_over_best_gemm"] = spread([r / best for r in rates])
        entry[f"{name}_over_xla_dot"] = spread([r / xla for r in rates])


def machine_facts() -> dict:
    import torch

    blas = {}
    try:
        blas = np.show_config(mode="dicts")["Build Dependencies"]["blas"]
        blas = {"name": blas.get("name"), "version": blas.get("version")}
    except Exception:  # numpy's config layout differs between versions
        pass
    return {"cpu_model": cpu_model(), "cpu_count": os.cpu_count(),
            "usable_cores": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
            "platform": platform.platform(), "python": sys.version.split()[0], "jax": jax.__version__,
            "jax_device": str(jax.devices()[0]), "numpy": np.__version__, "numpy_blas": blas,
            "torch": torch.__version__, "torch_threads": torch.get_num_threads(),
            "torch_mkl": torch.backends.mkl.is_available(), "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY")}


def main(argv=None) -> dict | None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "peer_torch.json")
    parser.add_argument("--batch-sizes", default="256,2048", help="rollout batches, comma-separated")
    parser.add_argument("--steps", type=int, default=400, help="Euler steps (dt 0.0025: 400 is the full horizon)")
    parser.add_argument("--workloads", default=",".join(f"{l}x{h}@{n}" for h, l, n in WORKLOADS),
                        help="training workloads LxH@N, comma-separated")
    parser.add_argument("--repeats", type=int, default=3, help="interleaved timed repeats per candidate")
    parser.add_argument("--torch-threads", type=int, default=2)
    parser.add_argument("--quick", action="store_true", help="batch 256, 40 steps, 3x128@4000, one repeat")
    args = parser.parse_args(argv)
    if not torch_available():
        print(NOTICE, flush=True)
        return None
    import torch

    from benchmarks._torch_deepreach import load_siren

    torch.set_num_threads(args.torch_threads)
    if args.quick:
        args.batch_sizes, args.steps, args.workloads, args.repeats = "256", 40, "3x128@4000", 1
    dt = 0.0025
    machine = machine_facts()
    machine["loadavg_before"], start = os.getloadavg(), time.time()
    value = load_value_model(CHECKPOINT)
    torch_net = load_siren(CHECKPOINT)
    hidden = value.model.hidden_features
    rollouts = []
    for batch in (int(b) for b in args.batch_sizes.split(",")):
        r = bench_rollout(value, torch_net, batch, args.steps, dt, args.repeats)
        _ratios(r, gemm_rates((batch, hidden, hidden), max(args.repeats, 5)))
        rollouts.append(r)
        c = r["candidates"]
        print(f"rollout B={batch}: ours {c['ours']['traj_per_s']['median']:.1f} traj/s, torch "
              f"{c['torch']['traj_per_s']['median']:.1f}, ours/torch {r['ours_over_torch']['median']:.2f}, "
              f"ours/best GEMM ({r['gemm']['best']}) {r['ours_over_best_gemm']['median']:.2f}, "
              f"max |cost diff| {r['fidelity']['torch_vs_ours']['max_abs_cost_diff']:.1e}", flush=True)
    trainings = []
    for item in args.workloads.split(","):
        shape, n = item.split("@")
        layers, width = (int(v) for v in shape.split("x"))
        r = bench_training(width, layers, int(n), args.repeats)
        _ratios(r, gemm_rates((int(n), width, width), max(args.repeats, 5)))
        trainings.append(r)
        c = r["candidates"]
        print(f"training {r['workload']}: ours {c['ours']['points_per_s']['median'] / 1e3:.1f}k pts/s, torch "
              f"{c['torch']['points_per_s']['median'] / 1e3:.1f}k, ours/torch {r['ours_over_torch']['median']:.2f}, "
              f"ours/best GEMM ({r['gemm']['best']}) {r['ours_over_best_gemm']['median']:.2f}", flush=True)
    machine["loadavg_after"] = os.getloadavg()
    report = {
        "benchmark": "peer_torch", "quick": args.quick,
        "timing": f"{args.repeats} interleaved repeats (ours, torch, ours, torch, ...) after warm-up; spreads are "
                  "median, min, max over repeats; ratios ours/torch per repeat pair",
        "flop_count": "matrix products only (as benchmarks.rollout_throughput and benchmarks.training_throughput)",
        "rollout": {"system": "multivehicle avoid", "network": CHECKPOINT.name, "results": rollouts},
        "training": {"system": "dubins3d avoid", "loss": "plain HJB-VI (L_pde) + Adam 2e-5", "results": trainings},
        "headline_ours_over_torch": {**{f"rollout B={r['batch']}": r["ours_over_torch"]["median"] for r in rollouts},
                                     **{f"training {r['workload']}": r["ours_over_torch"]["median"]
                                        for r in trainings}},
        "machine": machine, "seconds": round(time.time() - start, 1),
    }
    atomic_write_json(args.out, report)
    print(f"wrote {args.out}")
    return report


if __name__ == "__main__":
    main()
