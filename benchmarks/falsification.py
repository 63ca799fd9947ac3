"""Counterexamples per rollout: the falsifier's methods against uniform sampling of ``S_0``.

Case ``multivehicle``: the shipped DeepReach checkpoint, ``S_0 = {V >= 0}``, dt 0.0025,
T = 1. Each method of ``reachjax.search.falsifier`` (gradient with the control held, finite
differences, cross-entropy, uniform) runs at the same budget of simulated trajectories for
each seed, interleaved; uniform sampling also runs once at a larger budget for a precise
rate, with an exact Clopper-Pearson interval. Every counterexample is re-checked with the
plain rollout (``unconfirmed`` must be 0).

Case ``dubins3d``: the shipped expert avoid checkpoint; the gradient falsifier's
counterexamples are located in the hj-reachability grid tube (``solve_ground_truth``): each
must lie in the grid BRT (``V_grid <= 0``) or within one grid cell of it (the smallest grid
value over the 27 points ``x + {-1, 0, 1}^3 h`` is ``<= 0``).

Usage: ``python -m benchmarks.falsification [--out PATH] [--cases multivehicle,dubins3d] [--quick]``.
"""

from __future__ import annotations

import argparse
import itertools
import json
import time
from pathlib import Path

import numpy as np

from benchmarks._machine import write_report
from reachjax.certificates.volumes import volume_fraction
from reachjax.grid.metrics import grid_brt_agreement
from reachjax.grid.solve import solve_ground_truth
from reachjax.search.falsifier import FalsifySettings, falsify
from reachjax.training.loading import load_value_model
from reachjax.zoo import pretrained_path

METHODS = ("gradient", "finite_difference", "cross_entropy", "uniform")


def multivehicle_case(budget: int, seeds: list[int], uniform_budget: int, batch: int) -> dict:
    policy = load_value_model(pretrained_path("multivehicle_avoid"))
    runs = []
    for seed, method in itertools.product(seeds, METHODS):  # interleaved: every method per seed
        r = falsify(policy, FalsifySettings(budget=budget, method=method, batch=batch, seed=seed))
        runs.append({"seed": seed, **r.summary()})
        print(f"multivehicle {method} seed {seed}: {len(r.states)} counterexamples in {r.rollouts} "
              f"rollouts ({r.per_thousand:.2f} per 1000), unconfirmed {r.unconfirmed}, {r.wall_s:.0f} s", flush=True)
    wide = falsify(policy, FalsifySettings(budget=uniform_budget, method="uniform", seed=1000))
    rate = volume_fraction(np.arange(uniform_budget) < len(wide.states)).to_json()
    per_method = {}
    for method in METHODS:
        mine = [r for r in runs if r["method"] == method]
        found, rolled = sum(r["counterexamples"] for r in mine), sum(r["rollouts"] for r in mine)
        per_1000 = 1000 * found / rolled
        per_method[method] = {
            "counterexamples": found, "rollouts": rolled, "per_1000_rollouts": per_1000,
            "separated_counterexamples": sum(r["separated_counterexamples"] for r in mine),
            "per_1000_by_seed": [r["per_1000_rollouts"] for r in mine],
            "wall_s_by_seed": [r["wall_time_s"] for r in mine],
            "unconfirmed": sum(r["unconfirmed"] for r in mine),
            "worst_cost": min((r["worst_cost"] for r in mine if r["worst_cost"] is not None), default=None),
            "ratio_to_uniform_rate": per_1000 / (1000 * rate["estimate"]) if rate["estimate"] else None}
    print(f"multivehicle uniform rate {1000 * rate['estimate']:.3f} per 1000 "
          f"[{1000 * rate['low']:.3f}, {1000 * rate['high']:.3f}] from {uniform_budget} rollouts", flush=True)
    return {"checkpoint": "multivehicle_avoid.pth", "delta": 0.0, "budget": budget, "batch": batch,
            "seeds": seeds, "runs": runs, "methods": per_method,
            "uniform_rate": {"per_1000": 1000 * rate["estimate"], "low_per_1000": 1000 * rate["low"],
                             "high_per_1000": 1000 * rate["high"], "violations": len(wide.states),
                             "rollouts": uniform_budget, "confidence": rate["confidence"]}}


def dubins3d_case(budget: int, resolution: int, batch: int) -> list[dict]:
    """Counterexamples of the expert (near-optimal) and the poor policy against the grid BRT."""
    rows, grids = [], {}
    for checkpoint, delta in (("dubins3d_expert_avoid.pth", 0.0), ("dubins3d_expert_avoid.pth", -0.05),
                              ("dubins3d_poor_avoid.pth", 0.0)):
        policy = load_value_model(pretrained_path(checkpoint.removesuffix(".pth")))
        system = policy.system
        if system not in grids:
            grids[system] = solve_ground_truth(system, resolution)
        for method in ("gradient", "uniform"):
            found = falsify(policy, FalsifySettings(budget=budget, method=method, batch=batch, delta=delta))
            agreement = grid_brt_agreement(grids[system], found.states)
            print(f"dubins3d {checkpoint} delta {delta} {method}: {len(found.states)} counterexamples; in grid "
                  f"BRT {agreement['in_grid_brt']}, within one cell {agreement['within_one_cell']}", flush=True)
            rows.append({"checkpoint": checkpoint, "delta": delta, "method": method, "budget": budget,
                         "grid_resolution": resolution, "falsification": found.summary(), **agreement})
    return rows


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "falsification.json")
    parser.add_argument("--budget", type=int, default=4096, help="trajectories per method and seed")
    parser.add_argument("--seeds", default="0,1")
    parser.add_argument("--batch", type=int, default=64)
    parser.add_argument("--uniform-budget", type=int, default=30_000)
    parser.add_argument("--dubins-budget", type=int, default=2048)
    parser.add_argument("--resolution", type=int, default=101, help="dubins3d grid points per dimension")
    parser.add_argument("--cases", default="multivehicle,dubins3d",
                        help="cases to run; the others' results in an existing --out are kept")
    parser.add_argument("--quick", action="store_true", help="budget 256, one seed, small grid")
    args = parser.parse_args(argv)
    if args.quick:
        args.budget, args.seeds, args.uniform_budget, args.dubins_budget, args.resolution = 256, "0", 2048, 256, 41
    start = time.time()
    cases = args.cases.split(",")
    report = json.loads(args.out.read_text()) if args.out.is_file() else {}
    if "multivehicle" in cases:
        report["multivehicle"] = multivehicle_case(args.budget, [int(s) for s in args.seeds.split(",")],
                                                   args.uniform_budget, args.batch)
    if "dubins3d" in cases:
        report["dubins3d"] = dubins3d_case(args.dubins_budget, args.resolution, args.batch)
    report["benchmark"] = "falsification"
    return write_report(args.out, report, started=start)


if __name__ == "__main__":
    main()
