"""One GPU run (``make gpu-run``): throughput beside PyTorch on the same card, then the paper's certificate.

Stages, in order, each timed and written to the JSON as soon as it ends (a run cut short
still leaves the stages it finished):

1. ``rollout``: ``benchmarks.peer_torch.bench_rollout``: ``reachjax.simulate.rollouts.rollout`` of the
   shipped 3x512 multivehicle network (dt 0.0025, ``rollout_steps`` Euler steps, ``chunk_size =
   rollout_batch``) against the PyTorch DeepReach loop (``_torch_deepreach.multivehicle_rollout``)
   on the same states and the same card, interleaved, with the fidelity checks of peer_torch;
2. ``training``: ``benchmarks.peer_torch.bench_training``: one Adam step on the dubins3d avoid
   HJB-VI loss, ours (fused gradient) against PyTorch (double backpropagation), same weights and
   collocation batch;
3. ``verify``: ``reachjax.verify`` of ``rj.pretrained("multivehicle_avoid")`` at the paper's
   setting (``n = 3,684,118``, ``epsilon = 1e-4``, ``beta = 1e-16``, 1e6 volume samples; early
   exit with pruning, verify's default), saved with ``save_verification`` and its three figures
   into ``<out>/verify/``; the paper's ``k = 731`` is recorded beside ours.

Float32 throughout with the matrix-product precision explicit: every stage runs inside
``jax.default_matmul_precision("highest")`` and PyTorch has TF32 off (``allow_tf32 = False``
for cuBLAS and cuDNN, ``set_float32_matmul_precision("highest")``); the JSON records both.
Achieved FLOP rates (``benchmarks._roofline``: products plus elementwise terms, as
``rollout_throughput.state_step_flops`` and ``training_throughput.step_flops``) are set against
the card's float32 non-tensor peak from ``PEAK_TFLOPS`` (None for a card not in it).

PyTorch runs on ``cuda`` when it has CUDA, else on the CPU; it is the anchor only on the device
JAX uses (a CPU PyTorch beside a GPU JAX is skipped with a notice), and without torch the
anchors are skipped with a notice in the JSON while ours is still timed.

Outputs (few files, at most two folders deep, as the device runner returns them):
``<out>/gpu_run.json``, ``<out>/verify/results.json`` and ``<out>/verify/fig{1,2,3}_*.png``;
``<out>`` is ``--out``, else ``$OUT``, else ``benchmarks/results/gpu_run``.

``GPU_RUN_TINY=1`` (or ``--tiny``) runs the same stages at tiny sizes on any backend (the
CPU smoke run); without it the run refuses to start off a GPU. ``--iterative-rounds R`` adds
``R`` rounds of the ICRA 2023 baseline to verify (each 368,396 rollouts at this setting; one
round alone certifies nothing, so the default is 0); rounds that would overrun the budget
(estimated from stage 1's throughput) are dropped, and the JSON says so.

Usage: ``PYTHONPATH=. python -m benchmarks.gpu_run [--out DIR] [--tiny] [--iterative-rounds R]``.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # read when libgomp loads (with torch); as peer_torch
# JAX takes GPU memory as it needs it rather than 75% up front: PyTorch shares the card
os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")

import argparse
import dataclasses
import sys
import time
import traceback
from collections.abc import Callable
from pathlib import Path

import jax

from benchmarks import peer_torch
from benchmarks._machine import machine_facts
from benchmarks._timing import spread
from benchmarks.rollout_throughput import CHECKPOINT
from reachjax.util.files import atomic_write_json
from reachjax.util.provenance import cpu_model

DEFAULT_OUT = Path(__file__).resolve().parent / "results" / "gpu_run"
TINY_ENV = "GPU_RUN_TINY"
PEAK_SOURCE = "NVIDIA datasheet, FP32 (non-tensor)"
#: float32 non-tensor peak, TFLOP/s, by a substring of ``jax.devices()[0].device_kind``
#: (first match wins: the PCIe and NVL forms before the SXM one).
PEAK_TFLOPS = (("H100 PCIe", "H100 PCIe", 51.0), ("H100 NVL", "H100 NVL", 60.0), ("H100", "H100 SXM", 67.0),
               ("H200 NVL", "H200 NVL", 60.0), ("H200", "H200 SXM", 67.0))
#: the paper's multivehicle result at this setting, shown beside ours
PAPER = {"label": "paper's k (Lin & Bansal 2024, Table)", "k": 731, "n": 3_684_118, "beta": 1e-16,
         "learned_volume": 0.81, "epsilon": 2.65221987e-4}
DT = 0.0025


@dataclasses.dataclass(frozen=True)
class Plan:
    """The sizes of one run."""

    name: str
    rollout_batch: int
    rollout_steps: int
    rollout_repeats: int
    training_hidden: int
    training_layers: int
    training_points: int
    training_repeats: int
    n: int
    epsilon: float
    beta: float
    volume_samples: int
    chunk_size: int
    budget_s: float


#: one H100 / H200: 65,536 trajectories a batch, the paper's collocation batch, the paper's certificate
FULL = Plan("full", rollout_batch=65_536, rollout_steps=400, rollout_repeats=3, training_hidden=512,
            training_layers=3, training_points=65_000, training_repeats=5, n=3_684_118, epsilon=1e-4,
            beta=1e-16, volume_samples=1_000_000, chunk_size=65_536, budget_s=540.0)
#: the CPU smoke run: every stage at tiny sizes
TINY = Plan("tiny", rollout_batch=32, rollout_steps=40, rollout_repeats=2, training_hidden=64, training_layers=3,
            training_points=256, training_repeats=2, n=500, epsilon=0.05, beta=1e-3, volume_samples=20_000,
            chunk_size=128, budget_s=300.0)


def card_peak(device_kind: str) -> dict:
    """``{"card", "tflop_per_s", "source"}`` of ``PEAK_TFLOPS`` for ``device_kind`` (None values off the table)."""
    for pattern, card, tflops in PEAK_TFLOPS:
        if pattern.lower() in device_kind.lower():
            return {"card": card, "tflop_per_s": tflops, "source": PEAK_SOURCE}
    return {"card": None, "tflop_per_s": None, "source": PEAK_SOURCE}


def tiny_requested(env=os.environ) -> bool:
    return env.get(TINY_ENV, "").strip().lower() not in ("", "0", "false", "no")


# ---- PyTorch: found, put on the card, TF32 off -----------------------------------------------------

def torch_setup(jax_backend: str) -> dict:
    """Whether PyTorch is the anchor, on which device, and its precision flags (TF32 off)."""
    if not peer_torch.torch_available():
        return {"used": False, "device": None, "notice": "torch is not installed: the PyTorch anchors are skipped"}
    import torch

    torch.backends.cuda.matmul.allow_tf32 = False
    torch.backends.cudnn.allow_tf32 = False
    torch.set_float32_matmul_precision("highest")
    device = "cuda" if torch.cuda.is_available() else "cpu"
    out = {"version": torch.__version__, "device": device,
           "device_name": torch.cuda.get_device_name(0) if device == "cuda" else cpu_model(),
           "precision": {"cuda.matmul.allow_tf32": torch.backends.cuda.matmul.allow_tf32,
                         "cudnn.allow_tf32": torch.backends.cudnn.allow_tf32,
                         "float32_matmul_precision": torch.get_float32_matmul_precision()}}
    if device == "cpu" and jax_backend != "cpu":
        return {**out, "used": False,
                "notice": f"torch has no CUDA while JAX runs on {jax_backend}: no same-card anchor, skipped"}
    return {**out, "used": True, "notice": None}


# ---- stages ------------------------------------------------------------------------------------------

def _with_peak(entry: dict, peak_tflops: float | None) -> None:
    """``fraction_of_peak`` (median, min-max) beside each candidate's ``gflop_per_s``."""
    for cand in entry["candidates"].values():
        rates = cand["gflop_per_s"]["all"]
        cand["fraction_of_peak"] = None if peak_tflops is None else spread([r / 1e3 / peak_tflops for r in rates])


def stage_rollout(plan: Plan, anchor: dict, peak_tflops: float | None) -> dict:
    from reachjax.training.loading import pretrained

    value = pretrained("multivehicle_avoid")
    torch_net = None  # no anchor: ours alone
    if anchor["used"]:
        from benchmarks._torch_deepreach import load_siren

        torch_net = load_siren(CHECKPOINT, anchor["device"])
    out = peer_torch.bench_rollout(value, torch_net, plan.rollout_batch, plan.rollout_steps, DT,
                                   plan.rollout_repeats, enforce=False)
    if anchor["used"] and not out["fidelity"]["passed"]:  # timings kept, the run marked failed
        out["checks_failed"] = ["rollout fidelity: the PyTorch costs or labels miss peer_torch's bars"]
    _with_peak(out, peak_tflops)
    return out


def stage_training(plan: Plan, anchor: dict, peak_tflops: float | None) -> dict:
    args = (plan.training_hidden, plan.training_layers, plan.training_points, plan.training_repeats)
    out = peer_torch.bench_training(*args, device=anchor["device"] if anchor["used"] else None, enforce=False)
    if anchor["used"] and not out["first_step_loss"]["passed"]:
        out["checks_failed"] = [f"training: first-step losses differ by more than {peer_torch.LOSS_RTOL} relative"]
    _with_peak(out, peak_tflops)
    return out


def verify_rollouts(plan: Plan, iterative_rounds: int) -> int:
    """Rollouts ``verify`` runs: the sweep's ``n`` and each baseline round's sample size."""
    from reachjax.certificates.scenario import iterative_sample_size

    return plan.n + iterative_rounds * int(iterative_sample_size(plan.epsilon, plan.beta))


def planned_rounds(plan: Plan, requested: int, rollout_entry: dict | None, seconds_left: float) -> tuple[int, str]:
    """Baseline rounds that fit the time left (by stage 1's full-horizon throughput, ignoring early
    exit: an upper bound on verify's rollout time), and why."""
    if requested == 0:
        return 0, "no baseline rounds asked for"
    if not rollout_entry or "candidates" not in rollout_entry:
        return 0, "stage 1 gave no throughput to plan by: baseline rounds dropped"
    per_s = rollout_entry["candidates"]["ours"]["traj_per_s"]["median"] * plan.rollout_steps / round(1.0 / DT)
    for rounds in range(requested, -1, -1):
        estimate = verify_rollouts(plan, rounds) / per_s
        if estimate <= seconds_left or rounds == 0:
            return rounds, (f"{rounds} of {requested} baseline rounds: estimated at most {estimate:.0f} s of "
                            f"rollouts for {seconds_left:.0f} s left")
    raise AssertionError("unreachable")


def stage_verify(plan: Plan, out_dir: Path, iterative_rounds: int) -> dict:
    from reachjax.certificates.files import save_verification
    from reachjax.plotting import draw_figures
    from reachjax.simulate.rollouts import RolloutSettings
    from reachjax.training.loading import pretrained
    from reachjax.verification import VerifySettings, verify

    value = pretrained("multivehicle_avoid")
    settings = VerifySettings(n=plan.n, epsilon=plan.epsilon, beta=plan.beta, volume_samples=plan.volume_samples,
                              iterative_rounds=iterative_rounds)
    rollout_settings = RolloutSettings(chunk_size=plan.chunk_size)
    t0 = time.perf_counter()
    result = verify(value, settings, rollout_settings=rollout_settings, progress=False,
                    provenance={"checkpoint": "pretrained:multivehicle_avoid"})
    verify_s = time.perf_counter() - t0
    folder = out_dir / "verify"
    path = save_verification(result, folder)
    figures = draw_figures(lambda plotting: plotting.verification_figures(result, folder)) or {}
    learned, cert = result.learned_set, result.certificate
    out = {"settings": {**dataclasses.asdict(settings), "dt": rollout_settings.dt,
                        "chunk_size": rollout_settings.chunk_size, "early_exit": settings.early_exit},
           "verify_seconds": round(verify_s, 2), "sweep_traj_per_s_overall": plan.n / verify_s,
           "results_json": str(path.relative_to(out_dir)),
           "figures": {name: str(Path(p).relative_to(out_dir)) for name, p in figures.items()},
           "learned_volume": result.learned_volume.to_json(), "empty_note": result.empty_note}
    if learned is not None:
        out["learned_set"] = {"k": learned.k, "n": learned.n, "epsilon": learned.epsilon, "beta": learned.beta,
                              "safe_fraction_bound": 1.0 - learned.epsilon, "nonfinite": learned.nonfinite}
    out["certificate"] = {"method": cert.method, "certified": cert.certified, "level": cert.level, "k": cert.k,
                          "n": cert.n, "epsilon": cert.epsilon, "beta": cert.beta, "volume": cert.volume.to_json()}
    if result.baseline is not None:
        out["iterative_baseline"] = result.baseline.to_json()
    out["paper"] = dict(PAPER)
    if learned is not None and plan.n == PAPER["n"] and plan.beta == PAPER["beta"]:
        out["paper"]["ours_k_minus_paper_k"] = learned.k - PAPER["k"]
    return out


# ---- the run ---------------------------------------------------------------------------------------------

def _run_stage(report: dict, name: str, fn: Callable[[], dict], json_path: Path) -> bool:
    """Run one stage into ``report[name]`` (its error instead when it raises), time it, save the JSON."""
    print(f"== {name}", flush=True)
    t0 = time.perf_counter()
    ok = True
    try:
        report[name] = fn()
        ok = not report[name].get("checks_failed")
    except Exception as err:  # record and go on: a failed stage must not lose the others
        ok = False
        report[name] = {"error": f"{type(err).__name__}: {err}", "traceback": traceback.format_exc()[-4000:]}
        traceback.print_exc()
    seconds = time.perf_counter() - t0
    report["stage_seconds"][name] = round(seconds, 2)
    report["total_seconds"] = round(sum(report["stage_seconds"].values()), 2)
    atomic_write_json(json_path, report)
    print(f"== {name}: {'ok' if ok else 'FAILED'} in {seconds:.1f} s (total {report['total_seconds']:.1f} s of "
          f"{report['plan']['budget_s']:.0f} s budget)", flush=True)
    return ok


def _summary(report: dict) -> None:
    for name in ("rollout", "training"):
        entry = report.get(name) or {}
        cands = entry.get("candidates")
        if not cands:
            continue
        unit = "traj_per_s" if name == "rollout" else "points_per_s"
        line = ", ".join(f"{c} {v[unit]['median']:.4g} {unit.replace('_per_s', '')}/s "
                         f"({v['gflop_per_s']['median']:.4g} GFLOP/s)" for c, v in cands.items())
        ratio = entry.get("ours_over_torch")
        print(f"{name}: {line}" + (f"; ours/torch {ratio['median']:.3g}" if ratio else ""), flush=True)
    v = report.get("verify") or {}
    if "learned_set" in v:
        ls, cert = v["learned_set"], v["certificate"]
        print(f"verify: k = {ls['k']} of n = {ls['n']:,} (paper {PAPER['k']}), epsilon {ls['epsilon']:.4g}; learned "
              f"volume {v['learned_volume']['estimate']:.4f}; certificate ({cert['method']}) "
              f"{'level ' + format(cert['level'], '.4g') if cert['certified'] else 'none'}, volume "
              f"{cert['volume']['estimate']:.4f} [{cert['volume']['low']:.4f}, {cert['volume']['high']:.4f}]",
              flush=True)


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", type=Path, default=None, help="output folder (default $OUT, else %(default)s)")
    parser.add_argument("--tiny", action="store_true", help=f"tiny sizes on any backend (as {TINY_ENV}=1)")
    parser.add_argument("--iterative-rounds", type=int, default=0, help="ICRA 2023 baseline rounds in verify")
    args = parser.parse_args(argv)
    if args.iterative_rounds < 0:
        parser.error(f"--iterative-rounds must be >= 0; got {args.iterative_rounds}")
    tiny = args.tiny or tiny_requested()
    plan = TINY if tiny else FULL
    backend = jax.default_backend()
    if not tiny and backend != "gpu":
        raise SystemExit(f"gpu_run: the full run (n = {FULL.n:,} certificate rollouts, rollout batch "
                         f"{FULL.rollout_batch:,}) needs a GPU, and JAX runs on {backend!r} here; set "
                         f"{TINY_ENV}=1 for the tiny CPU run")
    out_dir = args.out or Path(os.environ.get("OUT") or DEFAULT_OUT)
    out_dir.mkdir(parents=True, exist_ok=True)
    json_path = out_dir / "gpu_run.json"
    device_kind = jax.devices()[0].device_kind
    peak = card_peak(device_kind) if backend == "gpu" else {"card": None, "tflop_per_s": None, "source": PEAK_SOURCE}
    anchor = torch_setup(backend)
    if anchor["notice"]:
        print(f"gpu_run: {anchor['notice']}", flush=True)
    report: dict = {
        "benchmark": "gpu_run", "plan": dataclasses.asdict(plan),
        "device": {"jax_backend": backend, "jax_device_kind": device_kind, "jax_device_count": jax.device_count(),
                   "torch_device": anchor.get("device"), "torch_device_name": anchor.get("device_name")},
        "peak_float32": peak, "torch_anchor": anchor,
        "precision": {"dtype": "float32", "jax_default_matmul_precision": "highest",
                      "torch": anchor.get("precision")},
        "flop_count": "benchmarks._roofline: rollouts as rollout_throughput.state_step_flops, training as "
                      "training_throughput.step_flops (matrix products plus the SIREN's elementwise terms)",
        "environment": {k: os.environ.get(k) for k in ("XLA_PYTHON_CLIENT_PREALLOCATE", "OMP_WAIT_POLICY")},
        "stage_seconds": {}, "machine": machine_facts(),
    }
    started = time.perf_counter()
    ok = True
    with jax.default_matmul_precision("highest"):
        report["precision"]["jax_config_inside_run"] = str(jax.config.jax_default_matmul_precision)
        ok &= _run_stage(report, "rollout", lambda: stage_rollout(plan, anchor, peak["tflop_per_s"]), json_path)
        ok &= _run_stage(report, "training", lambda: stage_training(plan, anchor, peak["tflop_per_s"]), json_path)
        rounds, why = planned_rounds(plan, args.iterative_rounds, report.get("rollout"),
                                     plan.budget_s - (time.perf_counter() - started))
        report["verify_plan"] = {"iterative_rounds_requested": args.iterative_rounds, "iterative_rounds": rounds,
                                 "reason": why, "rollouts": verify_rollouts(plan, rounds)}
        print(f"gpu_run: verify plan: {why}", flush=True)
        ok &= _run_stage(report, "verify", lambda: stage_verify(plan, out_dir, rounds), json_path)
    report["wall_seconds"] = round(time.perf_counter() - started, 2)
    report["ok"] = bool(ok)
    atomic_write_json(json_path, report)
    _summary(report)
    print(f"wrote {json_path} ({'all stages ok' if ok else 'a stage FAILED: see its error'}; "
          f"{report['wall_seconds']:.1f} s)", flush=True)
    return report


if __name__ == "__main__":
    sys.exit(0 if main().get("ok") else 1)
