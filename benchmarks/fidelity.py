"""Agreement of our rollouts with the original DeepReach simulator on every reference file.

    python -m benchmarks.fidelity [--n N] [--out benchmarks/results/fidelity.json]

Writes, per file: states compared, label agreement, fraction with |cost - ref| <= 1e-4,
max |V - ref|, and wall time.
"""

import argparse
import time
from pathlib import Path

import numpy as np

from reachjax.simulate.rollouts import RolloutSettings, rollout
from reachjax.systems import make_system
from reachjax.util.files import atomic_write_json
from reachjax.value.deepreach_io import load_deepreach_model
from reachjax.value.normalisation import default_normalisation
from reachjax.zoo import pretrained_path

REFERENCE = Path(__file__).resolve().parents[1] / "tests" / "data" / "reference"
CASES = {  # reference file -> (checkpoint, system, mode, angle alpha)
    "dubins3d_expert_avoid": ("dubins3d_expert_avoid", "dubins3d", "avoid", 1.2),
    "dubins3d_expert_reach": ("dubins3d_expert_reach", "dubins3d", "reach", 1.2),
    "dubins3d_poor_avoid": ("dubins3d_poor_avoid", "dubins3d", "avoid", 1.0),
    "multivehicle": ("multivehicle_avoid", "multivehicle", "avoid", 1.2),
}


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--n", type=int, default=None, help="states per file (default: all)")
    parser.add_argument("--out", default="benchmarks/results/fidelity.json")
    args = parser.parse_args(argv)
    report = {}
    for ref, (ckpt, name, mode, alpha) in CASES.items():
        data = np.load(REFERENCE / f"{ref}_rollouts.npz")
        system = make_system(name, mode)
        value = load_deepreach_model(pretrained_path(ckpt), system,
                                     default_normalisation(system, angle_alpha_factor=alpha))
        states = data["states"][: args.n]
        start = time.time()
        out = rollout(value, states, RolloutSettings(chunk_size=512))
        n = states.shape[0]
        ref_unsafe = np.asarray(system.violation(data["costs"][:n]))
        report[ref] = {
            "n": n, "seconds": time.time() - start,
            "label_agreement": float(np.mean(out.unsafe == ref_unsafe)),
            "label_disagreements": int(np.sum(out.unsafe != ref_unsafe)),
            "cost_within_1e-4": float(np.mean(np.abs(out.costs - data["costs"][:n]) <= 1e-4)),
            "max_abs_cost_error": float(np.max(np.abs(out.costs - data["costs"][:n]))),
            "max_abs_value_error": float(np.max(np.abs(out.values - data["values"][:n]))),
            "unsafe_fraction": float(np.mean(out.unsafe)),
            "reference_unsafe_fraction": float(np.mean(ref_unsafe)),
        }
        print(ref, report[ref], flush=True)
    atomic_write_json(args.out, report)


if __name__ == "__main__":
    main()
