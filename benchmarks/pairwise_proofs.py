"""The pairwise margin from measured convergence, and what it certifies for the shipped multivehicle tube.

Solves the pair tube at the quick study's grid and two finer grids (spacing ratio 1.5:
61 x 61 x 48 -> 91 x 91 x 72 -> 136 x 136 x 108, ``reachjax.search.pairwise.solve_pairwise_brt``)
and reports the two successive grid errors, the observed order ``p``, the factor
``r^p' / (r^p' - 1)`` (``p' = min(p, 1)``), the Euler allowance and the margin. Then, on the
shipped multivehicle checkpoint (dt 0.0025, T = 1):

- the share of the test box that is grid-certified unsafe (8,192 uniform states, the
  study's draw), split into trivial states (already colliding at ``t = 0``) and dynamic ones,
  at the new margin and at the former one (``2 e_01 + 2 v dt (1 + 2 w T)``);
- the grid-certified unsafe volume of the learned set ``{V >= 0}`` (200,000 uniform states,
  exact 95% intervals), split the same way;
- ``check_proofs`` on the 64 dynamic certified states nearest the margin: the learned 9D
  policy, the pair grid's most evasive feedback and a gradient search over both cars'
  open-loop turn rates must all collide.

Usage: ``python -m benchmarks.pairwise_proofs [--out benchmarks/results/pairwise_proofs.json]
[--brt PATH]`` (``--brt``: reuse a saved pair tube instead of solving).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import jax
import numpy as np

from benchmarks._machine import write_report
from reachjax.search.pairwise import (
    check_horizon,
    check_proofs,
    euler_allowance,
    load_pairwise_brt,
    nearest_the_margin,
    proven_unsafe_volumes,
    save_pairwise_brt,
    solve_pairwise_brt,
)
from reachjax.simulate.rollouts import RolloutSettings
from reachjax.training.loading import load_value_model

CHECKPOINTS = Path(__file__).resolve().parents[2] / "shared" / "deepreach_checkpoints"
RESOLUTION = (61, 61, 48)
SEED = 0  # the quick study's seed: the same uniform draws as its pairwise_proofs


def _shares(brt, states, margin):
    with np.errstate(invalid="ignore"):
        proven = np.any(brt.pair_values(states) <= -margin, axis=1)
    trivial = brt.trivial(states)
    return {"margin": float(margin), "proven": float(proven.mean()), "trivial": float((proven & trivial).mean()),
            "dynamic": float((proven & ~trivial).mean()), "states": len(states),
            "trivial_share_of_proven": float((proven & trivial).sum() / max(proven.sum(), 1))}


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="benchmarks/results/pairwise_proofs.json")
    parser.add_argument("--brt", default=None, help="a saved pair tube (save_pairwise_brt) to reuse")
    parser.add_argument("--save-brt", default=None, help="write the solved pair tube here")
    parser.add_argument("--resolution", type=int, nargs=3, default=list(RESOLUTION),
                        help="coarsest pair grid (default 61 61 48; smaller only to try the script)")
    args = parser.parse_args(argv)
    started = time.time()
    load = __import__("os").getloadavg()
    policy = load_value_model(CHECKPOINTS / "multivehicle_avoid.pth")
    system = policy[0].system
    settings = RolloutSettings(dt=0.0025)
    if args.brt:
        brt = load_pairwise_brt(args.brt)
    else:
        brt = solve_pairwise_brt(system, tuple(args.resolution), dt=settings.dt)
        print(f"solved the three grids in {brt.solve_seconds:.0f} s: {brt.margin_detail}", flush=True)
        if args.save_brt:
            save_pairwise_brt(brt, args.save_brt)
    check_horizon(brt, settings.resolve_horizon(system.t_max), settings.dt)
    d = brt.margin_detail
    former = 2 * d["grid_error"] + 2 * system.velocity * settings.dt * (1 + 2 * system.omega_max * system.t_max)
    box = np.asarray(system.sample_test_box(jax.random.PRNGKey(SEED + 17), 8192))
    shares = {"new_margin": _shares(brt, box, brt.margin), "former_margin": _shares(brt, box, former)}
    print(f"box shares: {shares}", flush=True)
    volumes = proven_unsafe_volumes(brt, {"learned_set": (policy, 0.0)}, num=200_000, seed=SEED)["learned_set"]
    sample = nearest_the_margin(brt, box, 64)
    check = check_proofs(brt, policy, sample, settings)
    print(f"check: {check}", flush=True)
    report = {
        "benchmark": "pairwise_proofs", "resolution": list(brt.values.shape[1:]), "dt": settings.dt,
        "horizon": brt.t_max,
        "margin": brt.margin, "margin_detail": d, "solve_seconds": brt.solve_seconds,
        "observed_order": d["observed_order"], "grid_error_factor": d["grid_error_factor"],
        "grid_errors": d["grid_errors"], "resolutions": d["resolutions"],
        "euler_allowance": euler_allowance(system, settings.dt),
        "former_margin": former, "former_factor": 2.0,
        "box_fraction_proven": shares, "volumes": {"learned_set": volumes},
        "check": check, "checked_states": "the 64 dynamic certified states nearest the margin (8,192 box draws)",
    }
    write_report(Path(args.out), report, started=started, load_before=load)
    return report


if __name__ == "__main__":
    main()
