"""Per-row horizons for whole-tube certificates: one early-exit pool with ``steps_to_go`` against
grouping the rows by horizon (one ``early_exit_rollout`` per distinct horizon).

Pooled tube certificates roll every ``(t, x)`` pair out for its own time-to-go ``t``. Case: the
shipped expert Dubins3D avoid network, ``dt = 0.01``, ``T = 1`` (``K = 100``), ``--n`` pairs with
``t / dt`` uniform in ``[--lowest, 100]``, ``--slots`` slots. ``pool_s``: one pool (compiled and
warmed up on other states first). ``grouped_cold_s``: one call per horizon in a fresh process
state, compilations included (each horizon is a new schedule shape, so a new compilation, as a
pooled run over those horizons would pay); ``grouped_warm_s``: the same calls again. The flags of
both are checked equal (``identical_unsafe``).

Usage: ``python -m benchmarks.tube_horizons [--out PATH] [--n 512] [--lowest 50]``.
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import jax
import numpy as np

import reachjax as rj
from benchmarks._machine import write_report
from reachjax.simulate.early_exit import early_exit_rollout
from reachjax.simulate.rollouts import RolloutSettings


def _grouped(policy, states, steps, settings):
    unsafe = np.zeros(len(states), bool)
    for j in np.unique(steps):
        rows = steps == j
        horizon = settings.horizon - settings.dt * (settings.num_steps(settings.horizon) - j)
        out = early_exit_rollout(policy, states[rows], RolloutSettings(settings.dt, horizon, settings.chunk_size),
                                 values=False, prune_unreachable=True)
        unsafe[rows] = out.unsafe
    return unsafe


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "tube_horizons.json")
    parser.add_argument("--n", type=int, default=512)
    parser.add_argument("--lowest", type=int, default=50, help="fewest steps to go (of K = 100)")
    parser.add_argument("--slots", type=int, default=128)
    args = parser.parse_args(argv)
    load_before, started = os.getloadavg(), time.time()
    policy = rj.load_value_model("pretrained:dubins3d_expert_avoid")
    settings = RolloutSettings(dt=0.01, horizon=1.0, chunk_size=args.slots)
    rng = np.random.default_rng(0)
    states = np.asarray(policy.system.sample_test_box(jax.random.PRNGKey(1), args.n))
    steps = rng.integers(args.lowest, 101, args.n)
    warm = np.asarray(policy.system.sample_test_box(jax.random.PRNGKey(2), args.slots))

    def pool(x, j):
        return early_exit_rollout(policy, x, settings, values=False, prune_unreachable=True, steps_to_go=j).unsafe

    pool(warm, steps[:args.slots])
    clock = time.perf_counter()
    pooled = pool(states, steps)
    pool_s, clock = time.perf_counter() - clock, time.perf_counter()
    grouped = _grouped(policy, states, steps, settings)
    cold_s, clock = time.perf_counter() - clock, time.perf_counter()
    _grouped(policy, states, steps, settings)
    warm_s = time.perf_counter() - clock
    report = {"n": args.n, "slots": args.slots, "dt": 0.01, "horizon": 1.0, "steps_to_go": [args.lowest, 100],
              "distinct_horizons": int(np.unique(steps).size), "pool_s": round(pool_s, 2),
              "grouped_cold_s": round(cold_s, 2), "grouped_warm_s": round(warm_s, 2),
              "identical_unsafe": bool(np.array_equal(pooled, grouped)), "unsafe_fraction": float(pooled.mean())}
    print(report)
    return write_report(args.out, report, started=started, load_before=load_before)


if __name__ == "__main__":
    main()
