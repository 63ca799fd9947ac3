"""Time to a certificate: ``reachjax.verify`` against the authors' full-horizon PyTorch pipeline, same states.

The shipped multivehicle avoid network (3x512 SIREN; ``--system dubins3d``: the shipped expert
Dubins3D avoid network), dt 0.0025, the full horizon (400 Euler steps), one process, the
candidates interleaved (ours, PyTorch, GEMM reference, ours, ...) after a warm-up of each,
``--repeats`` rounds (at least 3 outside ``--quick``):

- ours: the whole ``verify`` call, ``VerifySettings(n, epsilon, beta, volume_samples,
  iterative_rounds=0)`` with its defaults otherwise (``RolloutSettings()``: 1024 slots halving
  at the tail down to ``tail_slots`` = 64; early exit with pruning by the heading-aware
  distance bound). Included: the volume samples (the network on
  ``volume_samples`` uniform test-box states), rejection sampling of the ``n`` states from
  ``S_0``, their rollouts, the level sweep, the final certificate, the diagnostic procedures
  and the sample-size curves.
- PyTorch, what a user of the authors' code runs for the same certificate: the network on the
  same ``volume_samples`` uniform states (forward passes, no gradient) for the learned volume,
  ``_torch_deepreach.multivehicle_rollout`` of every one of the same ``n`` states to the full
  horizon (batches of ``--torch-batch``), the violation count and the scenario certificate of
  ``S_0`` (``certificates.scenario_epsilon``, host). Not included on this side: drawing the
  ``n`` states (they are handed over free; drawing them needs network evaluations too), the
  sweep and the other procedures.

The states are verify's own: the sweep's samples (``verify(..., return_samples=True)``) and
its volume states (``SetSampler`` on verify's volume stream). The PyTorch loop's violation
flags must equal verify's on those states (the certificate depends only on the flags):
``label_disagreements`` is recorded and must be 0 (the run fails otherwise, after writing the
JSON). Reported: median and min-max of each side's seconds, the per-pair ratios
``torch / ours`` (the headline), the early-exit work fraction on the same states (Euler steps
integrated / ``n K``, and slot-steps computed, idle slots included, / ``n K``) from one more
``early_exit_rollout`` with verify's settings, a profile of verify's parts (volume values,
rejection sampling, rollouts, the rest) from separate calls outside the timed rounds, what
keeping the full pool to the end would cost, and the roofline: the rollouts' achieved GFLOP/s
(``benchmarks._roofline``: SIREN forward + input-gradient FLOPs per state-step) beside the best
same-run rate of a chain of ``(1024, H) x (H, H)`` float32 products, timed in the rounds.

Without torch (the ``bench-torch`` extra) the script prints a notice, writes nothing and exits 0.

Usage: ``python -m benchmarks.time_to_certificate [--out PATH] [--n 4000] [--repeats 3] [--quick]
[--system multivehicle|dubins3d]``.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # read when libgomp loads (with torch); as peer_torch

import argparse
import math
import time
from pathlib import Path

import jax
import numpy as np

from benchmarks._machine import write_report
from benchmarks._roofline import gemm_chain, roofline_entry, siren_state_step_flops, siren_widths
from benchmarks._timing import interleave, spread, timed, warm_timed
from benchmarks.peer_torch import torch_available
from reachjax.certificates import scenario as certificates
from reachjax.simulate.early_exit import early_exit_rollout
from reachjax.simulate.rollouts import Rollouts, RolloutSettings, time_to_go_schedule, wrap_states
from reachjax.simulate.sampling import SetSampler
from reachjax.systems import make_system
from reachjax.value.deepreach_io import load_deepreach_model
from reachjax.verification import (
    STREAM_SAMPLES,
    STREAM_VOLUME,
    VerifySettings,
    tail_slots,
    verify,
    volume_sample_values,
)
from reachjax.zoo import pretrained_path

#: ``--system``: the shipped avoid network each benchmark system loads.
CHECKPOINTS = {"multivehicle": "multivehicle_avoid", "dubins3d": "dubins3d_expert_avoid"}

NOTICE = ("time_to_certificate: skipped, torch is not installed (install the optional extra: "
          "pip install -e '.[bench-torch]'); nothing measured, no JSON written")


def work_fraction(out: Rollouts, num_steps: int) -> dict:
    """Early-exit work of an ``early_exit_rollout`` result over ``n`` full rollouts of ``num_steps``:
    ``euler_steps`` (steps integrated per trajectory, summed) and ``slot_steps`` (slot-steps the
    pool computed, idle slots included), each as a fraction of ``n * num_steps``."""
    n = len(out.steps)
    full = n * num_steps
    if out.full_steps != full:
        raise ValueError(f"num_steps={num_steps} does not match the rollout's full_steps "
                         f"{out.full_steps} for n={n}")
    return {"n": n, "full_steps": num_steps, "euler_steps": int(np.sum(out.steps, dtype=np.int64)),
            "slot_steps": int(out.slot_steps),
            "euler_step_fraction": float(np.sum(out.steps, dtype=np.int64) / full) if full else 0.0,
            "slot_step_fraction": float(out.slot_steps / full) if full else 0.0}


def volume_states(value, settings: VerifySettings, horizon: float) -> np.ndarray:
    """The uniform test-box states ``verify`` computes volumes on (its volume stream, in order)."""
    sampler = SetSampler(value, jax.random.fold_in(jax.random.PRNGKey(settings.seed), STREAM_VOLUME), horizon)
    draws = [sampler.draw(i)[0] for i in range(math.ceil(settings.volume_samples / sampler.batch))]
    return np.concatenate(draws)[:settings.volume_samples]


class TorchPipeline:
    """The authors' pipeline on given states: volume forward passes, full rollouts, certificate."""

    def __init__(self, net, value, vol_states: np.ndarray, *, dt: float, num_steps: int, beta: float, batch: int):
        import torch

        self.torch, self.net, self.beta, self.batch = torch, net, beta, batch
        norm = value.model.normalisation
        self.norm, self.system, self.dt = norm, value.system, dt
        self.times = time_to_go_schedule(num_steps * dt, dt, num_steps)
        self.horizon = float(num_steps * dt)
        self.mean = torch.tensor(norm.state_mean, dtype=torch.float32)
        self.var = torch.tensor(norm.state_var, dtype=torch.float32)
        self.value_scale, self.value_mean = norm.value_var / norm.value_normto, norm.value_mean
        self.vol_states = np.asarray(vol_states, np.float32)
        self.states: np.ndarray | None = None  # the sweep's states, set from verify's first result
        self.parts: dict[str, list[float]] = {"volume_values": [], "rollouts": [], "certificate": []}

    def values(self, states: np.ndarray, chunk: int = 8192) -> np.ndarray:
        """``V(T, x)`` of the network in real units (no gradient)."""
        torch = self.torch
        out = []
        with torch.no_grad():
            for i in range(0, len(states), chunk):
                x = torch.from_numpy(states[i:i + chunk])
                coords = torch.cat([torch.full((x.shape[0], 1), self.horizon), (x - self.mean) / self.var], dim=1)
                out.append((self.net(coords)[:, 0] * self.value_scale + self.value_mean).numpy())
        return np.concatenate(out) if out else np.zeros((0,), np.float32)

    def costs(self, states: np.ndarray, times=None) -> np.ndarray:
        from benchmarks import _torch_deepreach as td

        s = self.system
        times = self.times if times is None else times
        args = dict(state_mean=self.norm.state_mean, state_var=self.norm.state_var, value_scale=self.value_scale,
                    velocity=s.velocity, omega_max=s.omega_max, radius=s.radius)
        loop = td.multivehicle_rollout if s.name == "multivehicle" else td.dubins3d_rollout
        return np.concatenate([loop(self.net, states[i:i + self.batch], times, dt=self.dt, **args)
                               for i in range(0, len(states), self.batch)])

    def __call__(self) -> dict:
        if self.states is None:
            raise RuntimeError("TorchPipeline.states is not set: run verify first")
        t0 = time.perf_counter()
        volume = float(np.mean(self.values(self.vol_states) >= 0.0))  # S_0 = {V >= 0} (avoid)
        t1 = time.perf_counter()
        costs = self.costs(self.states)
        t2 = time.perf_counter()
        violations = np.asarray(self.system.mode.violation(costs))
        k, n = int(violations.sum()), len(violations)
        epsilon = float(certificates.scenario_epsilon(k, n, self.beta))
        t3 = time.perf_counter()
        for part, seconds in zip(self.parts, (t1 - t0, t2 - t1, t3 - t2), strict=True):
            self.parts[part].append(seconds)
        return {"k": k, "n": n, "epsilon": epsilon, "volume": volume, "violations": violations, "costs": costs}


def profile_verify(value, settings: VerifySettings, rollout_settings: RolloutSettings, states: np.ndarray,
                   horizon: float, num_steps: int) -> tuple[dict, dict, np.ndarray]:
    """Warm calls of verify's parts, outside the ratio (each run once untimed first):
    ``(seconds per part, work fraction, early-exit flags)``."""
    seconds = {}
    w, _, _ = warm_timed(lambda: volume_sample_values(value, settings, horizon))
    seconds["volume_values"] = w
    sampler = SetSampler(value, jax.random.fold_in(jax.random.PRNGKey(settings.seed), STREAM_SAMPLES), horizon)
    budget = int(settings.max_draw_factor * settings.n / 0.5) + 1  # ample: S_0 holds about 0.8 of the box
    w, _, _ = warm_timed(lambda: sampler.inside(0.0, settings.n, budget))
    seconds["rejection_sampling"] = w
    prune = value.system.has_target_bound
    w, _, out = warm_timed(lambda: early_exit_rollout(value, states, rollout_settings, prune_unreachable=prune,
                                                      values=False, min_slots=tail_slots(rollout_settings)))
    seconds["rollouts"] = w
    return seconds, work_fraction(out, num_steps), np.asarray(out.unsafe)


def full_pool_what_if(value, rollout_settings: RolloutSettings, states: np.ndarray, num_steps: int) -> dict:
    """The same early-exit rollouts with the pool kept at ``chunk_size`` slots to the end (what
    verify did before the tail shrink): seconds, work and flags."""
    w, _, out = warm_timed(lambda: early_exit_rollout(value, states, rollout_settings, prune_unreachable=True,
                                                      values=False))
    return {"min_slots": None, "seconds": w, "work_fraction": work_fraction(out, num_steps),
            "unsafe": np.asarray(out.unsafe)}


def roofline(value, parts: dict, work: dict, torch_rollouts_s: float, gemm_gflop_per_s: float) -> dict:
    """Achieved GFLOP/s of the rollouts (SIREN forward + input-gradient FLOPs per state-step, from
    the layer widths) beside the same-run GEMM rate: ours by slot-steps computed (idle slots
    included) and by Euler steps integrated, the PyTorch loop by its full ``n K`` steps."""
    flops = siren_state_step_flops(siren_widths(value.model))
    n_k = work["n"] * work["full_steps"]
    return {"state_step_flops": flops, "gemm_gflop_per_s": gemm_gflop_per_s,
            "ours_computed": roofline_entry(work["slot_steps"] * flops["total"], parts["rollouts"], gemm_gflop_per_s),
            "ours_useful": roofline_entry(work["euler_steps"] * flops["total"], parts["rollouts"], gemm_gflop_per_s),
            "torch_full_horizon": roofline_entry(n_k * flops["total"], torch_rollouts_s, gemm_gflop_per_s)}


def main(argv=None) -> dict | None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "time_to_certificate.json")
    parser.add_argument("--n", type=int, default=4000, help="rollouts from the learned set")
    parser.add_argument("--epsilon", type=float, default=0.02)
    parser.add_argument("--beta", type=float, default=1e-16)
    parser.add_argument("--volume-samples", type=int, default=200_000, help="uniform states for the volume (both)")
    parser.add_argument("--repeats", type=int, default=3, help="interleaved timed rounds (at least 3)")
    parser.add_argument("--torch-batch", type=int, default=2048, help="PyTorch rollout batch")
    parser.add_argument("--torch-threads", type=int, default=2)
    parser.add_argument("--quick", action="store_true", help="n 256, 8,192 volume samples, one round")
    parser.add_argument("--system", choices=sorted(CHECKPOINTS), default="multivehicle",
                        help="multivehicle (3x512 avoid network) or dubins3d (the expert avoid network)")
    parser.add_argument("--gemm-steps", type=int, default=100,
                        help="GEMM reference per round: 2 x 3 x this many (1024, H) x (H, H) products")
    args = parser.parse_args(argv)
    if not torch_available():
        print(NOTICE, flush=True)
        return None
    if args.quick:
        args.n, args.volume_samples, args.repeats, args.epsilon, args.torch_batch = 256, 8192, 1, 0.25, 256
    elif args.repeats < 3:
        parser.error(f"--repeats must be at least 3 (or use --quick); got {args.repeats}")
    import torch

    from benchmarks._torch_deepreach import load_siren

    torch.set_num_threads(args.torch_threads)
    load_before, started = os.getloadavg(), time.time()
    checkpoint = pretrained_path(CHECKPOINTS[args.system])
    value = load_deepreach_model(checkpoint, make_system(args.system, "avoid"))
    system = value.system
    rollout_settings = RolloutSettings()
    horizon = rollout_settings.resolve_horizon(system.t_max)
    num_steps = rollout_settings.num_steps(horizon)
    settings = VerifySettings(n=args.n, epsilon=args.epsilon, beta=args.beta, volume_samples=args.volume_samples,
                              iterative_rounds=0)

    vol_states = volume_states(value, settings, horizon)
    torch_run = TorchPipeline(load_siren(checkpoint), value, vol_states, dt=rollout_settings.dt,
                              num_steps=num_steps, beta=args.beta, batch=args.torch_batch)

    first: dict[str, np.ndarray] = {}

    def ours():
        result = verify(value, settings, progress=False, return_samples=True)
        if torch_run.states is None:  # the first round's sweep states are every round's (same seed)
            first["states"] = np.asarray(result.samples["states"], np.float32)
            torch_run.states = np.asarray(wrap_states(system, first["states"]), np.float32)  # as verify's rollouts
        return result

    # warm-up (compilation, thread pools): ours at the same slot count and volume batch, torch on a batch
    warm_n = min(args.n, rollout_settings.chunk_size)
    warm = {"ours": round(timed(lambda: verify(value, VerifySettings(
        n=warm_n, epsilon=0.5, beta=args.beta, volume_samples=args.volume_samples, iterative_rounds=0, seed=1),
        progress=False))[0], 2)}
    warm_states = np.asarray(system.sample_test_box(jax.random.PRNGKey(7), args.torch_batch), np.float32)
    warm["torch"] = round(timed(lambda: (torch_run.costs(warm_states, torch_run.times[:8]),
                                         torch_run.values(vol_states[:8192])))[0], 2)

    gemm, gemm_flops = gemm_chain(rollout_settings.chunk_size, value.model.hidden_features, 3 * args.gemm_steps)
    jax.block_until_ready(gemm())  # compile
    wall, cpu, last = interleave({"ours": ours, "torch": torch_run, "gemm": gemm}, args.repeats)
    gemm_rate = gemm_flops / min(wall["gemm"]) / 1e9
    ours_result, theirs = last["ours"], last["torch"]
    assert ours_result.samples is not None and ours_result.learned_set is not None
    states = first["states"]
    same_states = bool(np.array_equal(ours_result.samples["states"], states))
    disagree = int(np.sum(ours_result.samples["violations"] != theirs["violations"]))
    ratios = [t / o for o, t in zip(wall["ours"], wall["torch"], strict=True)]

    parts, work, ee_flags = profile_verify(value, settings, rollout_settings, states, horizon, num_steps)
    plain_pool = full_pool_what_if(value, rollout_settings, states, num_steps)
    plain_flags = plain_pool.pop("unsafe")
    ours_median = spread(wall["ours"])["median"]
    parts["rest_of_verify"] = ours_median - sum(parts.values())

    report = {
        "benchmark": "time_to_certificate", "quick": args.quick, "system": f"{args.system} avoid",
        "network": checkpoint.name, "n": args.n, "epsilon": args.epsilon, "beta": args.beta,
        "volume_samples": args.volume_samples, "dt": rollout_settings.dt, "horizon": horizon, "steps": num_steps,
        "timing": f"{args.repeats} interleaved rounds (ours, torch, ...) after a warm-up of each; median, min, max; "
                  "ratios torch / ours per round",
        "included": {
            "ours": "the whole verify call: volume values on the uniform states, rejection sampling of the n "
                    "states from S_0, early-exit rollouts with pruning (RolloutSettings(): 1024 slots), level "
                    "sweep, final certificate (selection 'auto'), diagnostic procedures, sample-size curves",
            "torch": f"network forward passes on the same uniform volume states, full-horizon rollouts of the "
                     f"same n states (batches of {args.torch_batch}, {args.torch_threads} threads), violation "
                     "count and the scenario certificate of S_0 (scipy, host); the n states are handed over "
                     "(their rejection sampling is not timed on this side)"},
        "warmup_s": warm,
        "candidates": {
            "ours": {"seconds": spread(wall["ours"]), "cpu_seconds": spread(cpu["ours"])},
            "torch": {"seconds": spread(wall["torch"]), "cpu_seconds": spread(cpu["torch"]),
                      "parts_seconds": {p: spread(v) for p, v in torch_run.parts.items()}}},
        "headline_torch_over_ours": spread(ratios),
        "target_ratio": 3.0,
        "labels": {"n": len(states), "same_states_every_round": same_states, "label_disagreements": disagree,
                   "early_exit_profile_disagreements": int(np.sum(ee_flags != ours_result.samples["violations"])),
                   "k_ours": ours_result.learned_set.k, "k_torch": theirs["k"],
                   "epsilon_ours": ours_result.learned_set.epsilon, "epsilon_torch": theirs["epsilon"]},
        "volume": {"ours_learned_volume": ours_result.learned_volume.estimate, "torch_volume": theirs["volume"]},
        "certificate": {"method": ours_result.certificate.method, "certified": ours_result.certificate.certified,
                        "level": ours_result.certificate.level, "epsilon": ours_result.certificate.epsilon,
                        "volume": ours_result.certificate.volume.estimate},
        "work_fraction": {**work,
                          "pruning": "heading-aware distance bound (System.target_lower_bound), verify's default"},
        "what_if_full_pool": {**plain_pool, "flag_disagreements": int(np.sum(plain_flags != ee_flags)),
                              "note": "early_exit_rollout without min_slots on the same states: the pool keeps "
                                      "chunk_size slots to the end (verify halves it at the tail down to "
                                      f"tail_slots = {tail_slots(rollout_settings)}; compare with "
                                      "verify_profile_seconds.rollouts)"},
        "roofline": {**roofline(value, parts, work, spread(torch_run.parts["rollouts"])["median"], gemm_rate),
                     "gemm": f"best of {args.repeats} interleaved rounds of {6 * args.gemm_steps} float32 "
                             f"({rollout_settings.chunk_size}, H) x (H, H) products (benchmarks._roofline.gemm_chain)",
                     "gemm_seconds": spread(wall["gemm"])},
        "verify_profile_seconds": {**parts, "note": "separate warm calls after the timed rounds (each run "
                                                    "once untimed first, so no compilation is counted); "
                                                    "rest_of_verify is "
                                                    "the median verify time minus the parts (host work: sweep, "
                                                    "certificates, diagnostics, curves)"},
    }
    report = write_report(args.out, report, started=started, load_before=load_before)
    r, roof = report["headline_torch_over_ours"], report["roofline"]["ours_computed"]
    print(f"n = {args.n}: verify {report['candidates']['ours']['seconds']['median']:.1f} s, torch pipeline "
          f"{report['candidates']['torch']['seconds']['median']:.1f} s; torch / ours {r['median']:.2f} "
          f"({r['min']:.2f}-{r['max']:.2f}); work fraction {work['euler_step_fraction']:.3f} (Euler steps), "
          f"{work['slot_step_fraction']:.3f} (slot-steps); rollouts {roof['gflop_per_s']:.0f} "
          f"GFLOP/s = {roof['fraction_of_gemm']:.0%} of the same-run GEMM "
          f"{gemm_rate:.0f} GFLOP/s; label disagreements {disagree}", flush=True)
    assert disagree == 0, f"the PyTorch loop's violation flags differ from verify's on {disagree} states"
    assert same_states, "verify drew different states between rounds"
    return report


if __name__ == "__main__":
    main()
