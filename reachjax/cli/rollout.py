"""``rollout``: the learned policy rolled out from given initial states."""

from __future__ import annotations

import json
import sys

from reachjax.cli.checkpoints import load_model
from reachjax.cli.options import add_system_arguments, positive_float
from reachjax.cli.systems import checkpoint_system, normalisation_from_args


def add_rollout_parser(sub) -> None:
    """The ``rollout`` sub-command."""
    p = sub.add_parser("rollout", help="roll out the learned policy from given initial states",
                       description="Roll out the learned safety policy (forward Euler, docs/method.md §4) "
                                   "and write values, costs and violation flags.")
    add_system_arguments(p)
    p.add_argument("--states", required=True, metavar="IN.npz",
                   help="npz file holding 'states' of shape (n, state_dim)")
    p.add_argument("--out", required=True, metavar="OUT.npz",
                   help="output npz: states, values (V at t = horizon), costs, unsafe (bool)")
    p.add_argument("--dt", type=positive_float("--dt"), default=0.0025,
                   help="Euler step in seconds; must divide the horizon (default 0.0025)")
    p.add_argument("--horizon", type=positive_float("--horizon"), default=None,
                   help="time-to-go of the initial states, seconds (default: system's t_max, 1.0)")
    p.add_argument("--chunk-size", type=int, default=1024,
                   help="trajectories per compiled batch; bounds memory (default 1024)")
    p.add_argument("--force", action="store_true",
                   help="allow more Euler steps than the limits of reachjax.util.limits")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    p.set_defaults(run=run_rollout)


def run_rollout(args) -> None:
    """Roll out ``--states`` and save ``--out``; prints a JSON summary."""
    import numpy as np

    from reachjax.simulate.rollouts import RolloutSettings, rollout
    from reachjax.util.files import atomic_save_npz, check_output_file
    from reachjax.util.limits import check_rollout_work
    from reachjax.util.safe_load import load_states

    settings = RolloutSettings(dt=args.dt, horizon=args.horizon, chunk_size=args.chunk_size)
    from reachjax.zoo import resolve_checkpoint

    check_output_file(args.out, inputs=(args.states, resolve_checkpoint(args.checkpoint)))
    system = checkpoint_system(args)
    value = load_model(args.checkpoint, system, normalisation_from_args(args, system))
    states = load_states(args.states, value.system.state_dim)
    check_rollout_work(len(states), settings.resolve_horizon(value.system.t_max), settings.dt, force=args.force)
    outside = int(np.sum(~value.system.in_test_box(states)))
    if outside:
        print(f"warning: {outside} of {len(states)} states lie outside the test box of {value.system.name}, "
              "where the value function was not trained", file=sys.stderr)
    result = rollout(value, states, settings, progress=not args.no_progress)
    atomic_save_npz(args.out, states=states, values=result.values, costs=result.costs,
                    unsafe=result.unsafe)  # a NaN cost marks a non-finite trajectory
    print(json.dumps({"n": int(states.shape[0]), "unsafe": int(np.sum(result.unsafe)),
                      "nonfinite": int(np.sum(result.nonfinite)), "outside_test_box": outside,
                      "unsafe_fraction": float(np.mean(result.unsafe)) if len(states) else 0.0,
                      "out": args.out}))
