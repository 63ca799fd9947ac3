"""Speed-up of early-exit rollouts (``reachjax.simulate.early_exit``) over full rollouts, same batch size.

Cases (3x512 SIRENs, dt = 0.0025, T = 1, 400 steps):

- ``dubins3d_reach``: the shipped expert reach checkpoint (``angle_alpha_factor = 1.2``);
- ``rocket_landing``: reach, a randomly initialised DeepReach network (or ``--rocket-checkpoint``);
- ``rocket_landing_nogo``: reach-avoid, a randomly initialised network.

For each, in one process and on the same ``n`` states: ``rollout`` (``chunk_size = slots``),
``early_exit_rollout`` with the outcome rule only, with ``prune_unreachable`` (speed bound),
and with ``prune_unreachable`` plus tail shrinking (``min_slots``). Every variant (and every
pool size of the shrinking one) is compiled and warmed up on other states first. The flags of
every variant are checked equal to the full rollouts' (``identical_unsafe``). ``work_fraction``
is slot-steps computed / ``n K``.

Usage: ``python -m benchmarks.early_exit [--out PATH] [--quick]``.
"""

from __future__ import annotations

import argparse
import functools
import os
import time
from pathlib import Path

import jax
import numpy as np

from benchmarks._machine import write_report
from reachjax.simulate.early_exit import early_exit_rollout
from reachjax.simulate.rollouts import RolloutSettings, rollout
from reachjax.systems import make_system
from reachjax.value.base import ValueModel
from reachjax.zoo import pretrained_path


def load_case(name: str, rocket_checkpoint: str | None):
    if name == "dubins3d_reach":
        from reachjax.value.deepreach_io import load_deepreach_model

        system = make_system("dubins3d", "reach")  # angle_alpha_factor 1.2: the checkpoint's normalisation
        return load_deepreach_model(pretrained_path("dubins3d_expert_reach"), system), "dubins3d_expert_reach.pth"
    system = make_system(name)
    if name == "rocket_landing" and rocket_checkpoint:
        from reachjax.training.loading import load_value_model

        return load_value_model(Path(rocket_checkpoint), system=system), str(rocket_checkpoint)
    model = ValueModel(system, 512, 3)
    return model.bind(model.init(jax.random.PRNGKey(0))), "random DeepReach init (PRNGKey(0))"


def _timed(fn):
    t0 = time.perf_counter()
    out = fn()
    return time.perf_counter() - t0, out


def bench_case(name, n, slots, settings, rocket_checkpoint, block_steps):
    value, source = load_case(name, rocket_checkpoint)
    system = value.system
    states = np.asarray(system.sample_test_box(jax.random.PRNGKey(1), n))
    warm = np.asarray(system.sample_test_box(jax.random.PRNGKey(2), slots))
    run_settings = RolloutSettings(dt=settings.dt, horizon=settings.horizon, chunk_size=slots)
    min_slots = max(slots // 16, 1)
    variants = {
        "rollout": lambda s: rollout(value, s, run_settings),
        "early_exit": lambda s: early_exit_rollout(value, s, run_settings, block_steps=block_steps),
        "early_exit_prune": lambda s: early_exit_rollout(value, s, run_settings,
                                                         block_steps=block_steps, prune_unreachable=True),
        "early_exit_prune_shrink": lambda s: early_exit_rollout(
            value, s, run_settings, block_steps=block_steps, prune_unreachable=True,
            min_slots=min_slots),
    }
    for fn in variants.values():  # compile and warm up
        fn(warm)
    size = slots // 2
    while size >= min_slots:  # every pool size the shrinking variant may use
        early_exit_rollout(value, warm[:size], run_settings, num_slots=size, block_steps=block_steps,
                           prune_unreachable=True, values=False)
        size //= 2
    timed = {name_: _timed(functools.partial(fn, states)) for name_, fn in variants.items()}
    full_s, full = timed["rollout"]
    out = {"case": name, "network": source, "n": n, "slots": slots, "block_steps": block_steps,
           "min_slots_shrink": min_slots, "unsafe_fraction": float(full.unsafe.mean()),
           "rollout_s": full_s, "rollout_traj_per_s": n / full_s, "variants": {}}
    for vname, (secs, res) in timed.items():
        if vname == "rollout":
            continue
        out["variants"][vname] = {
            "seconds": secs, "traj_per_s": n / secs, "speedup": full_s / secs,
            "identical_unsafe": bool(np.array_equal(res.unsafe, full.unsafe)),
            "work_fraction": res.slot_steps / res.full_steps,
            "mean_steps": float(res.steps.mean()), "complete_fraction": float(res.complete.mean())}
    return out


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "early_exit.json")
    parser.add_argument("--cases", default="dubins3d_reach,rocket_landing,rocket_landing_nogo")
    parser.add_argument("--n", type=int, default=2048, help="rollouts per case")
    parser.add_argument("--slots", type=int, default=256, help="batch size (rollout chunk = early-exit pool)")
    parser.add_argument("--block-steps", type=int, default=8)
    parser.add_argument("--dt", type=float, default=0.0025)
    parser.add_argument("--horizon", type=float, default=None)
    parser.add_argument("--rocket-checkpoint", default=None, help="trained rocket_landing run directory")
    parser.add_argument("--quick", action="store_true", help="n 128, 64 slots, 100 steps")
    args = parser.parse_args(argv)
    if args.quick:
        args.n, args.slots, args.horizon = 128, 64, 0.25
    settings = RolloutSettings(dt=args.dt, horizon=args.horizon)
    load_before, start = os.getloadavg(), time.time()
    results = []
    for case in args.cases.split(","):
        r = bench_case(case, args.n, args.slots, settings, args.rocket_checkpoint, args.block_steps)
        results.append(r)
        v = r["variants"]
        print(f"{case}: rollout {r['rollout_traj_per_s']:.1f} traj/s; " + ", ".join(
            f"{k} {x['speedup']:.2f}x (work {x['work_fraction']:.2f}, identical {x['identical_unsafe']})"
            for k, x in v.items()), flush=True)
    report = {
        "benchmark": "early_exit", "dt": args.dt, "horizon": args.horizon,
        "timing": "one timed call per variant after compile + warm-up on other states",
        "results": results,
    }
    return write_report(args.out, report, started=start, load_before=load_before)


if __name__ == "__main__":
    main()
