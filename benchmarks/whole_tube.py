"""Whole-tube certificates on Dubins3D checked against the grid tube at every certified slice.

The shipped expert avoid network (``pretrained:dubins3d_expert_avoid``) is certified twice with
``rj.verify(..., times=...)``: per slice at the times-to-go ``--slices`` (Bonferroni, ``beta / m``
each) and pooled over ``[t_min, T]`` (``t_min`` the first slice). The grid tube is solved at those
times (``solve_tube`` on a ``--resolution`` grid) and ``rj.tube_truth_check`` draws ``--check``
uniform states of each certified slice and counts those the grid puts in the BRT (grid value < 0,
interpolated). A valid per-slice certificate keeps that fraction at most its ``epsilon`` up to the
sampling interval (``within``); the pooled one bounds only the average over time-to-go, so its
per-slice fractions are reported, not claimed.

Usage: ``python -m benchmarks.whole_tube [--out PATH] [--network dubins3d_expert_avoid] [--n 3000]``.
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import numpy as np

import reachjax as rj
from benchmarks._machine import command_line, write_report
from reachjax.grid import solve_tube, tube_value_function


def _slices(result) -> list[dict]:
    return [{"time": s.time, "certified": s.certificate.certified, "level": s.certificate.level,
             "k": s.certificate.k, "n": s.certificate.n, "epsilon": s.certificate.epsilon,
             "beta": s.certificate.beta, "volume": s.certificate.volume.to_json(),
             "learned_volume": s.learned_volume.to_json(), "learned_k": s.learned_k, "learned_n": s.learned_n}
            for s in result.tube.slices]


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "whole_tube.json")
    parser.add_argument("--n", type=int, default=3000, help="rollouts per certificate")
    parser.add_argument("--epsilon", type=float, default=0.02)
    parser.add_argument("--beta", type=float, default=1e-3)
    parser.add_argument("--volume-samples", type=int, default=100_000)
    parser.add_argument("--dt", type=float, default=0.01)
    parser.add_argument("--slices", default="0.2,0.4,0.6,0.8,1.0", help="times-to-go of the slices (s)")
    parser.add_argument("--resolution", type=int, nargs=3, default=(61, 61, 48))
    parser.add_argument("--check", type=int, default=20_000, help="uniform states per certified slice")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--network", default="dubins3d_expert_avoid", help="a shipped Dubins3D avoid network")
    args = parser.parse_args(argv)
    load_before, started = os.getloadavg(), time.time()
    slices = [float(t) for t in args.slices.split(",")]
    policy = rj.load_value_model(f"pretrained:{args.network}")
    settings = rj.VerifySettings(n=args.n, epsilon=args.epsilon, beta=args.beta, volume_samples=args.volume_samples,
                                 iterative_rounds=0, sample_size_fractions=(1.0,), seed=args.seed)
    rs = rj.RolloutSettings(dt=args.dt, chunk_size=512)
    clock = time.time()
    per_slice = rj.verify(policy, settings, rollout_settings=rs, progress=False, times=rj.TubeTimes.per_slice(slices))
    per_slice_s, clock = time.time() - clock, time.time()
    pooled = rj.verify(policy, settings, rollout_settings=rs, progress=False,
                       times=rj.TubeTimes.pooled(slices[0], slices[-1]))
    pooled_s, clock = time.time() - clock, time.time()
    times = np.array([0.0, *slices])
    _, values = solve_tube(policy.system, tuple(args.resolution), times)
    grid = tube_value_function(policy.system, values, times)
    grid_s, clock = time.time() - clock, time.time()
    truth = rj.tube_truth_check(policy, grid, per_slice, num=args.check, seed=args.seed)
    pooled_truth = rj.tube_truth_check(policy, grid, pooled, num=args.check, seed=args.seed, times=slices)
    check_s = time.time() - clock
    cert = pooled.certificate
    report = {
        "command": command_line("benchmarks.whole_tube", argv),
        "network": f"pretrained:{args.network}",
        "settings": {"n": args.n, "epsilon": args.epsilon, "beta": args.beta, "volume_samples": args.volume_samples,
                     "dt": args.dt, "slices": slices, "resolution": list(args.resolution), "check": args.check,
                     "seed": args.seed},
        "per_slice": {"guarantee": per_slice.tube.guarantee, "beta_each": per_slice.tube.beta_each,
                      "slices": _slices(per_slice), "truth": [t.to_json() for t in truth],
                      "all_within": all(t.within for t in truth), "seconds": round(per_slice_s, 1)},
        "pooled": {"guarantee": pooled.tube.guarantee, "grid_times": pooled.tube.grid_times,
                   "times": list(pooled.tube.times), "certified": cert.certified, "level": cert.level,
                   "k": cert.k, "n": cert.n, "epsilon": cert.epsilon, "volume": cert.volume.to_json(),
                   "learned_volume": pooled.learned_volume.to_json(), "learned_k": pooled.learned_set.k,
                   "truth_per_slice_not_claimed": [t.to_json() for t in pooled_truth],
                   "seconds": round(pooled_s, 1)},
        "grid_solve_seconds": round(grid_s, 1), "truth_check_seconds": round(check_s, 1),
    }
    for t in truth:
        print(f"slice t={t.time:g}: epsilon {t.epsilon:.4f}, grid-unsafe {t.unsafe}/{t.states} "
              f"= {t.fraction:.4f} [{t.low:.4f}, {t.high:.4f}] within={t.within}")
    print(f"pooled: certified={cert.certified} epsilon={cert.epsilon} volume={cert.volume.estimate:.4f}")
    return write_report(args.out, report, started=started, load_before=load_before)


if __name__ == "__main__":
    main()
