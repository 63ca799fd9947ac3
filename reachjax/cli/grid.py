"""``ground-truth`` (a grid tube of a low-dimensional system) and ``compare`` (a learned tube's
IoU / false-safe metrics against it)."""

from __future__ import annotations

import argparse
import dataclasses
import sys

from reachjax.cli.checkpoints import load_model
from reachjax.cli.options import (
    ACCURACIES,
    CHECKPOINT_HELP,
    MODES,
    SYSTEM_NAMES,
    add_system_arguments,
    add_trust_argument,
    checkpoint_arg,
    positive_float,
    print_json,
)
from reachjax.cli.systems import check_flags_against, checked_system, normalisation_from_args, system_from_args


def parse_resolution(text: str):
    """``--resolution``: ``51`` or one int per dimension, ``51,51,41``."""
    try:
        values = [int(p) for p in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"resolution must be an int or comma-separated ints; got {text!r}") from None
    return values[0] if len(values) == 1 else tuple(values)


def add_ground_truth_parser(sub) -> None:
    """The ``ground-truth`` sub-command."""
    p = sub.add_parser("ground-truth", help="grid BRT of a low-dimensional system (hj_reachability)",
                       description="Solve the tube at T = t_max on a grid over the test box and save an npz "
                                   "(states, values, system, resolution).")
    add_system_arguments(p, checkpoint=False)
    p.add_argument("--t-max", type=positive_float("--t-max"), default=None, metavar="T",
                   help="horizon T in seconds (default: the system's t_max)")
    p.add_argument("--resolution", type=parse_resolution, required=True, metavar="R",
                   help="grid points per dimension: an int, or one per dimension as 51,51,41")
    p.add_argument("--accuracy", choices=ACCURACIES, default="very_high",
                   help="hj_reachability solver preset (default very_high: WENO5 + TVD-RK3)")
    p.add_argument("--out", required=True, metavar="FILE.npz", help="output npz")
    p.set_defaults(run=run_ground_truth)


def run_ground_truth(args) -> None:
    """Solve and save the grid tube; prints a JSON summary."""
    if args.system is None:
        raise ValueError(f"ground-truth needs --system (one of {', '.join(SYSTEM_NAMES)}, or "
                         "package.module:ClassName)")
    from reachjax.grid.solve import save_ground_truth, solve_ground_truth
    from reachjax.systems import system_to_dict
    from reachjax.util.files import check_output_file

    check_output_file(args.out)
    system = system_from_args(args)  # --system is required here
    if args.t_max is not None:
        system = dataclasses.replace(system, t_max=args.t_max)
    gt = solve_ground_truth(system, args.resolution, accuracy=args.accuracy)
    path = save_ground_truth(gt, args.out)
    print_json({"out": str(path), "system": system_to_dict(system), "resolution": list(gt.shape),
                "accuracy": gt.accuracy, "grid_brt_fraction": gt.brt_fraction,
                "solve_seconds": round(gt.solve_seconds, 3)})


def add_compare_parser(sub) -> None:
    """The ``compare`` sub-command."""
    p = sub.add_parser("compare", help="IoU / false-safe metrics of a learned tube against a grid ground truth",
                       description="Evaluate the checkpoint at t = T on the ground-truth grid and print JSON "
                                   "metrics; the system comes from the ground-truth file.")
    p.add_argument("--checkpoint", required=True, metavar="PATH", type=checkpoint_arg, help=CHECKPOINT_HELP)
    p.add_argument("--ground-truth", required=True, metavar="FILE.npz", help="npz written by 'ground-truth'")
    p.add_argument("--system", default=None, metavar="NAME|MODULE:CLASS",
                   help="optional: must be the system of the ground-truth file and of the checkpoint")
    p.add_argument("--mode", default=None, choices=MODES,
                   help="optional: must be the mode of the ground-truth file and of the checkpoint")
    p.add_argument("--angle-alpha-factor", type=float, default=None, metavar="A",
                   help="angle normalisation of the network (1.0 for the 'poor' Dubins model); default: "
                        "the checkpoint's settings, else the system's")
    p.add_argument("--chunk-size", type=int, default=65536, help="states per compiled batch")
    add_trust_argument(p)
    p.set_defaults(run=run_compare)


def run_compare(args) -> None:
    """Print the metrics of ``--checkpoint`` against ``--ground-truth`` as JSON."""
    from reachjax.grid.metrics import compare
    from reachjax.grid.solve import load_ground_truth
    from reachjax.systems import system_to_dict
    from reachjax.training.loading import recorded_system
    from reachjax.zoo import resolve_checkpoint

    gt = load_ground_truth(args.ground_truth, check=False)  # the flags first; compare checks the grid
    system = gt.system
    check_flags_against(args, system, f"--ground-truth {args.ground_truth}", flags=("system", "mode"))
    path = resolve_checkpoint(args.checkpoint)
    if not path.exists():
        raise FileNotFoundError(f"--checkpoint {path} does not exist")
    found = recorded_system(path)
    if found is not None:  # the checkpoint's own system must be the ground truth's
        recorded, where = found
        check_flags_against(args, recorded, where)
    value = load_model(args.checkpoint, checked_system(system, None), normalisation_from_args(args, system))
    metrics = compare(value, gt, chunk_size=args.chunk_size, source=f"--ground-truth {args.ground_truth}").to_json()
    model = getattr(value, "model", None)
    if path.is_dir():  # a short curriculum explains a poor match: say so
        from reachjax.training.deepreach import trained_horizon

        reached = trained_horizon(path)
        if reached is not None and reached < system.t_max - 1e-6:
            metrics["note"] = (f"the run trained up to a horizon of {reached:.4g} s only, short of the ground "
                               f"truth's T = {system.t_max:g} s (train more steps than pretrain_iters + counter_end)")
            print(f"warning: {metrics['note']}", file=sys.stderr)
    print_json({"checkpoint": str(args.checkpoint), "ground_truth": str(args.ground_truth),
                "system": system_to_dict(value.system),
                "normalisation": None if model is None else model.normalisation.to_dict(), **metrics})
