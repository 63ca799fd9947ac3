"""Derived (control-affine) against hand-written H and u*: rollout time of the multivehicle network.

    python -m benchmarks.derived_dynamics [--n 256] [--rounds 3] [--out benchmarks/results/derived_dynamics.json]

The shipped Dubins-type systems derive their dynamics, Hamiltonian and optimal inputs from
``drift``, ``control_matrix`` and the input box (``ControlAffineSystem``). This times
``rj.rollout`` of the shipped multivehicle network on ``n`` test-box states with the derived
forms and with the hand-written ones they replaced (``HandWrittenMultiVehicle`` below, the
formulas of the previous ``MultiVehicle``), interleaved round by round, and checks that both
give bitwise the same values and costs.
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import reachjax as rj
from benchmarks._timing import interleave, spread
from reachjax.systems import MultiVehicle
from reachjax.util.files import atomic_write_json
from reachjax.value.base import NeuralValue, ValueModel


@dataclasses.dataclass(frozen=True)
class HandWrittenMultiVehicle(MultiVehicle):
    """``MultiVehicle`` with the hand-written dynamics, H and u* of before the derivation."""

    def dynamics(self, x, u, d):
        th = x[6:9]
        vel = self.velocity * jnp.stack([jnp.cos(th), jnp.sin(th)], axis=-1).reshape(-1)
        return jnp.concatenate([vel, u])

    def hamiltonian(self, x, p):
        th = x[6:9]
        drift = self.velocity * jnp.sum(jnp.cos(th) * p[0:6:2] + jnp.sin(th) * p[1:6:2])
        return drift + self.omega_max * jnp.sum(jnp.abs(p[6:9]))

    def optimal_control(self, x, p):
        return self.omega_max * jnp.sign(p[6:9])


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--n", type=int, default=256, help="states (one chunk)")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--out", default="benchmarks/results/derived_dynamics.json")
    args = parser.parse_args(argv)
    derived = rj.pretrained("multivehicle_avoid")
    model = derived.model
    hand = NeuralValue(ValueModel(HandWrittenMultiVehicle(), model.hidden_features, model.num_hidden_layers,
                                  normalisation=model.normalisation), derived.params)
    states = np.asarray(derived.system.sample_test_box(jax.random.PRNGKey(0), args.n))
    settings = rj.RolloutSettings(chunk_size=args.n)
    fns = {"derived": lambda: rj.rollout(derived, states, settings), "hand_written": lambda: rj.rollout(hand, states,
                                                                                                      settings)}
    for fn in fns.values():  # compile
        fn()
    wall, cpu, last = interleave(fns, args.rounds)
    same = {k: bool(np.array_equal(getattr(last["derived"], k), getattr(last["hand_written"], k)))
            for k in ("values", "costs")}
    report = {"n": args.n, "rounds": args.rounds, "bitwise_equal": same,
              "wall_s": {k: spread(v) for k, v in wall.items()}, "cpu_s": {k: spread(v) for k, v in cpu.items()},
              "derived_over_hand_written_median_wall": float(np.median(wall["derived"]) /
                                                             np.median(wall["hand_written"])),
              "devices": [str(d) for d in jax.devices()]}
    print(report)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    atomic_write_json(args.out, report)


if __name__ == "__main__":
    main()
