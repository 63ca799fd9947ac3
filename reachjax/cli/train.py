"""``train``: a DeepReach value network from a preset, a ``--config`` file and the flags."""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

from reachjax.cli.config import read_settings_file, settings_from_file
from reachjax.cli.options import BOUNDARIES, MODES, SYSTEM_HELP, TRAIN_PRESETS
from reachjax.cli.systems import describe_system, system_from_args


def add_train_parser(sub) -> None:
    """The ``train`` sub-command."""
    p = sub.add_parser("train", help="train a DeepReach value network (HJB-VI, docs/method.md §3)",
                       description="Train a SIREN value function self-supervised on the HJB "
                                   "variational inequality; orbax checkpoints in --out, resumable.")
    p.add_argument("--system", required=True, metavar="NAME|MODULE:CLASS", help=SYSTEM_HELP)
    p.add_argument("--mode", default=None, choices=MODES,
                   help="problem type (default: the system's)")
    p.add_argument("--boundary", choices=BOUNDARIES, default=None,
                   help="soft: DeepReach boundary loss (default); exact: V(0, x) = b(x) built in")
    p.add_argument("--preset", choices=TRAIN_PRESETS, default="quick", help="quick (2 CPU cores) or paper (GPU)")
    p.add_argument("--config", type=Path, default=None, metavar="SETTINGS.toml|json",
                   help="TrainSettings fields (numpoints, pretrain_iters, counter_end, num_steps, num_src_samples, "
                        "lr, adj_rel_grads, hidden_features, num_hidden_layers, boundary, checkpoint_every, "
                        "log_every, keep_checkpoints, seed) over the preset's; the flags here override the file")
    p.add_argument("--out", required=True, type=Path, help="run directory")
    p.add_argument("--resume", action="store_true", help="continue the run in --out from its last checkpoint")
    p.add_argument("--steps", type=int, default=None, help="total steps (overrides the preset's num_steps)")
    p.add_argument("--seed", type=int, default=None, help="seed (default: the preset's)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(run=run_train)


def train_settings_from_args(args, system):
    """The preset's settings, then ``--config``, then the flags."""
    import warnings

    from reachjax.systems import SYSTEMS
    from reachjax.training.deepreach import TrainSettings, preset_settings

    from_file = settings_from_file(TrainSettings, read_settings_file(args.config), args.config) if args.config else {}
    own = SYSTEMS.get(system.name) is type(system)
    with warnings.catch_warnings():
        if args.config is not None:  # the file sizes the run: the preset's generic-size warning is moot
            warnings.simplefilter("ignore", UserWarning)
        elif not own:
            print(f"warning: {describe_system(system)} has no {args.preset!r} preset of its own; using generic "
                  f"sizes (the multivehicle {args.preset} preset); size the network and the sampler with "
                  "--config FILE", file=sys.stderr)
        settings = (preset_settings(system.name, system.mode, args.preset) if own
                    else preset_settings("multivehicle", None, args.preset))
    overrides = {k: v for k, v in (("boundary", args.boundary), ("num_steps", args.steps), ("seed", args.seed))
                 if v is not None}
    return dataclasses.replace(settings, **{**from_file, **overrides})


def run_train(args) -> int:
    """Train into ``--out``; prints one line with the last metrics."""
    from reachjax.training.deepreach import train

    if args.out.exists() and not args.out.is_dir():
        raise ValueError(f"--out {args.out} exists and is not a directory (a run directory is expected)")
    if args.config is not None:  # a bad file is refused before JAX is imported
        read_settings_file(args.config)
    system = system_from_args(args)
    settings = train_settings_from_args(args, system)
    result = train(system, settings, args.out, resume=args.resume, progress=not args.no_progress)
    m = result.last_metrics or {}
    print(f"trained {describe_system(system)} ({system.mode}) to step {result.step} in {args.out}"
          + (f": loss {m['loss']:.6g} (pde {m['loss_pde']:.6g}, bc {m['loss_bc']:.6g}, w_bc {m['w_bc']:.4g}); "
             f"per point: HJB residual {m['residual_mean']:.4g} value units/s, boundary error "
             f"{m['boundary_error_mean']:.4g} value units; horizon reached {m['horizon']:.4g} of "
             f"{system.t_max:g} s" if m else ""))
    return 0
