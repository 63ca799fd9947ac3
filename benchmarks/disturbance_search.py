"""Cost of the disturbance models per state: learned rollout, sampled rollout, adversarial search.

Case: ``air3d`` with a randomly initialised DeepReach SIREN (``ValueModel(air3d, hidden, layers)``,
``PRNGKey(0)``; no trained Air3D network ships with reachjax), ``n`` uniform test-box states. For
each model, in one process and on the same states, after a warm-up call of the same shapes on
other states: wall seconds of ``rollout`` (learned ``d*``), ``rollout`` with
``SampledDisturbance(seed=0)`` and ``adversarial_rollout`` (``AdversarySettings`` from the flags),
per state, and the violations each finds (adversarial: the learned rollout's or the signal's, as
``verify`` counts them).

Usage: ``python -m benchmarks.disturbance_search [--out PATH] [--quick]``.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import jax
import numpy as np

from benchmarks._machine import write_report
from benchmarks._timing import timed
from reachjax.search.adversary import AdversarySettings, adversarial_rollout
from reachjax.simulate.disturbance import SampledDisturbance
from reachjax.simulate.rollouts import RolloutSettings, rollout
from reachjax.systems import make_system
from reachjax.value.base import ValueModel


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "disturbance_search.json")
    parser.add_argument("--n", type=int, default=256, help="states")
    parser.add_argument("--hidden", type=int, default=512)
    parser.add_argument("--layers", type=int, default=3)
    parser.add_argument("--dt", type=float, default=0.0025)
    parser.add_argument("--segments", type=int, default=4)
    parser.add_argument("--restarts", type=int, default=4)
    parser.add_argument("--iterations", type=int, default=16)
    parser.add_argument("--quick", action="store_true", help="n 16, a 3x64 network, dt 0.02, 4 iterations")
    args = parser.parse_args(argv)
    if args.quick:
        args.n, args.hidden, args.dt, args.iterations = 16, 64, 0.02, 4
    start = time.time()
    system = make_system("air3d")
    model = ValueModel(system, args.hidden, args.layers)
    value = model.bind(model.init(jax.random.PRNGKey(0)))
    states = np.asarray(system.sample_test_box(jax.random.PRNGKey(1), 2 * args.n))
    warm, test = states[:args.n], states[args.n:]
    settings = RolloutSettings(dt=args.dt, chunk_size=args.n)
    adversary = AdversarySettings(segments=args.segments, restarts=args.restarts, iterations=args.iterations,
                                  chunk_size=args.n)
    runs = {"learned": lambda x: rollout(value, x, settings).unsafe,
            "sampled": lambda x: rollout(value, x, settings, disturbance=SampledDisturbance(seed=0)).unsafe,
            "adversarial_search": lambda x: adversarial_rollout(value, x, adversary, settings).unsafe}
    report: dict = {"system": "air3d", "value": f"random DeepReach init {args.layers}x{args.hidden} (PRNGKey(0))",
                    "n": args.n, "dt": args.dt, "steps": settings.num_steps(system.t_max),
                    "adversary": {"segments": args.segments, "restarts": args.restarts,
                                  "iterations": args.iterations, "step": adversary.step,
                                  "rollouts_per_state": adversary.rollouts_per_state},
                    "backend": jax.default_backend(), "models": {}}
    flags = {}
    for name, run in runs.items():
        run(warm)  # compile on other states of the same shapes
        wall, _, flags[name] = timed(lambda run=run: run(test))
        report["models"][name] = {"wall_s": round(wall, 4), "per_state_ms": round(1000 * wall / args.n, 4),
                                  "unsafe": int(np.sum(flags[name]))}
    union = flags["learned"] | flags["adversarial_search"]
    report["models"]["adversarial_search"]["unsafe_with_learned"] = int(union.sum())
    base = report["models"]["learned"]["wall_s"]
    report["adversarial_over_learned_time"] = round(report["models"]["adversarial_search"]["wall_s"] / base, 2)
    return write_report(args.out, report, started=start)


if __name__ == "__main__":
    main()
