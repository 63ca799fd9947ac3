"""Command line: ``python -m reachjax {rollout,certify,verify,train,ground-truth,compare} ...``."""

from __future__ import annotations

import argparse
import json
import sys

from reachjax.systems import SYSTEMS


def add_system_arguments(parser: argparse.ArgumentParser, *, checkpoint: bool = True) -> None:
    """``--system``, ``--mode``, ``--angle-alpha-factor`` and (optionally) ``--checkpoint``."""
    parser.add_argument("--system", required=True, choices=sorted(SYSTEMS),
                        help="reachability problem (paper parameters as defaults)")
    parser.add_argument("--mode", default=None, choices=["avoid", "reach", "reach-avoid"],
                        help="problem type; default: the system's first supported mode")
    parser.add_argument("--angle-alpha-factor", type=float, default=None, metavar="A",
                        help="angles are normalised by A*pi in the network input "
                             "(DeepReach 'expert' models: 1.2, 'poor': 1.0); default: system's")
    if checkpoint:
        parser.add_argument("--checkpoint", required=True, metavar="PATH",
                            help="DeepReach .pth file or a reachjax training run directory")


def system_from_args(args):
    from reachjax.systems import make_system

    params = {}
    if args.angle_alpha_factor is not None:
        params["angle_alpha_factor"] = args.angle_alpha_factor
    return make_system(args.system, args.mode, **params)


def load_model_from_args(args):
    """``(ValueModel, params)`` for ``--checkpoint`` interpreted with the CLI's system."""
    from pathlib import Path

    path, system = Path(args.checkpoint), system_from_args(args)
    if not path.exists():
        raise FileNotFoundError(f"--checkpoint {path} does not exist")
    if path.is_file():
        from reachjax.deepreach_io import load_deepreach_model

        return load_deepreach_model(path, system)
    from reachjax.training import load_value_model

    return load_value_model(path, system=system)


def _positive_float(name):
    def parse(text):
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be a number; got {text!r}") from None
        if not value > 0:
            raise argparse.ArgumentTypeError(f"{name} must be positive; got {text}")
        return value
    return parse


def _add_rollout_parser(sub):
    p = sub.add_parser("rollout", help="roll out the learned policy from given initial states",
                       description="Roll out the learned safety policy (forward Euler, SPEC 4) "
                                   "and write values, costs and violation flags.")
    add_system_arguments(p)
    p.add_argument("--states", required=True, metavar="IN.npz",
                   help="npz file holding 'states' of shape (n, state_dim)")
    p.add_argument("--out", required=True, metavar="OUT.npz",
                   help="output npz: states, values (V at t = horizon), costs, unsafe (bool)")
    p.add_argument("--dt", type=_positive_float("--dt"), default=0.0025,
                   help="Euler step in seconds; must divide the horizon (default 0.0025)")
    p.add_argument("--horizon", type=_positive_float("--horizon"), default=None,
                   help="time-to-go of the initial states, seconds (default: system's t_max, 1.0)")
    p.add_argument("--chunk-size", type=int, default=1024,
                   help="trajectories per compiled batch; bounds memory (default 1024)")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    p.set_defaults(run=_run_rollout)


def _run_rollout(args):
    import numpy as np

    from reachjax.io import atomic_save_npz, load_states
    from reachjax.rollout import RolloutSettings, rollout

    settings = RolloutSettings(dt=args.dt, horizon=args.horizon, chunk_size=args.chunk_size)
    model, params = load_model_from_args(args)
    states = load_states(args.states, model.system.state_dim)
    result = rollout(model, params, states, settings, progress=not args.no_progress)
    atomic_save_npz(args.out, states=states, **result)
    print(json.dumps({"n": int(states.shape[0]), "unsafe": int(np.sum(result["unsafe"])),
                      "unsafe_fraction": float(np.mean(result["unsafe"])) if len(states) else 0.0,
                      "out": args.out}))


def _add_certify_parser(sub):
    p = sub.add_parser("certify", help="epsilon from N rollouts with k violations",
                       description="Robust-scenario / conformal certificate (SPEC 5): prints JSON.")
    p.add_argument("--n", required=True, help="number of i.i.d. rollouts N (integer >= 1)")
    p.add_argument("--k", required=True, help="number of violations k (integer, 0 <= k <= N)")
    p.add_argument("--beta", required=True, help="confidence parameter beta in (0, 1)")
    p.set_defaults(run=_run_certify)


def _parse_count(text, name):
    """An integer count written as ``100``, ``1e7`` or ``3684118.0``."""
    import math

    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not math.isfinite(value) or value != int(value):
        raise ValueError(f"{name} must be an integer count; got {text!r}")
    return int(value)


def _run_certify(args):
    from reachjax.certificates import certificate_summary

    beta = float(args.beta)
    summary = certificate_summary(_parse_count(args.n, "--n"), _parse_count(args.k, "--k"), beta)
    print(json.dumps(summary, indent=2))


def _add_train_parser(sub):
    from reachjax.training import add_train_arguments, run_train_command

    p = sub.add_parser("train", help="train a DeepReach value network (HJB-VI, SPEC 3)",
                       description="Train a SIREN value function self-supervised on the HJB "
                                   "variational inequality; orbax checkpoints in --out, resumable.")
    add_train_arguments(p)
    p.set_defaults(run=run_train_command)


def build_parser() -> argparse.ArgumentParser:
    from reachjax.ground_truth import add_compare_parser, add_ground_truth_parser
    from reachjax.verification import add_verify_parser

    parser = argparse.ArgumentParser(
        prog="python -m reachjax",
        description="Neural Hamilton-Jacobi reachability with scenario/conformal guarantees.")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for add in (_add_rollout_parser, _add_certify_parser, add_verify_parser, _add_train_parser,
                add_ground_truth_parser, add_compare_parser):
        add(sub)
    return parser


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        status = args.run(args)
    except (ValueError, FileNotFoundError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    return status if isinstance(status, int) else 0
