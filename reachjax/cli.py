"""Command line: ``python -m reachjax {rollout,certify,verify,train,ground-truth,compare,pretrained} ...``.

The only module that parses arguments, prints results and chooses exit codes: every
command wires public library functions (which take and return Python values) and
saves what they return. A user error is one ``error:`` line and exit status 2.

Parsing, ``--help``, ``certify`` and argument errors import no JAX: each command imports
what it needs, and the choices below are plain copies (a test pins them to the library's).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
from pathlib import Path

__all__ = ["build_parser", "main"]

#: Rollouts a single ``verify`` plans at most without ``--force`` (the paper's N is 3.7e6).
MAX_ROLLOUTS = 100_000_000

#: ``reachjax.systems.SYSTEMS`` (the shipped systems), without importing JAX.
SYSTEM_NAMES = ("air3d", "dubins3d", "dubins_pair", "multivehicle", "rocket_landing", "rocket_landing_nogo")
#: ``reachjax.procedures.FINAL_CERTIFICATES``.
FINAL_CERTIFICATES = ("auto", "sequence_or_bonferroni", "fixed_sequence", "adaptive_sequence", "split", "bonferroni",
                      "best_of", "recertify")
#: ``reachjax.falsify.FALSIFY_METHODS``.
FALSIFY_METHODS = ("gradient", "finite_difference", "cross_entropy", "uniform")
#: ``reachjax.training.TRAIN_PRESETS``.
TRAIN_PRESETS = ("quick", "paper")
#: ``reachjax.value.BOUNDARIES``.
BOUNDARIES = ("soft", "exact")
#: ``reachjax.ground_truth.ACCURACIES``.
ACCURACIES = ("low", "medium", "high", "very_high")


# ---------------------------------------------------------------------------- shared options

CHECKPOINT_HELP = ("DeepReach .pth file, a reachjax training run directory, or pretrained:NAME for a network "
                   "shipped with reachjax (see 'python -m reachjax pretrained')")


def _checkpoint(text: str) -> str:
    """``--checkpoint`` as given; a ``pretrained:NAME`` must name a shipped network."""
    from reachjax.zoo import resolve_checkpoint

    try:
        resolve_checkpoint(text)
    except (ValueError, FileNotFoundError) as err:
        raise argparse.ArgumentTypeError(str(err)) from None
    return text


def add_system_arguments(parser: argparse.ArgumentParser, *, checkpoint: bool = True) -> None:
    """``--system``, ``--mode``, ``--angle-alpha-factor`` and (optionally) ``--checkpoint``."""
    parser.add_argument("--system", required=True, choices=SYSTEM_NAMES,
                        help="reachability problem (paper parameters as defaults)")
    parser.add_argument("--mode", default=None, choices=["avoid", "reach", "reach_avoid"],
                        help="problem type; default: the system's first supported mode")
    parser.add_argument("--angle-alpha-factor", type=float, default=None, metavar="A",
                        help="network normalisation: angles are normalised by A*pi in the network input "
                             "(DeepReach 'expert' models: 1.2, 'poor': 1.0); default: the checkpoint's "
                             "settings, else the system's")
    if checkpoint:
        parser.add_argument("--checkpoint", required=True, metavar="PATH", type=_checkpoint, help=CHECKPOINT_HELP)


def system_from_args(args):
    from reachjax.systems import make_system

    system = make_system(args.system, args.mode)
    normalisation_from_args(args, system)  # a bad --angle-alpha-factor is refused before any work
    return system


def normalisation_from_args(args, system):
    """The network normalisation ``--angle-alpha-factor`` asks for (``None`` without the flag:
    the checkpoint's own, or the system's default)."""
    if getattr(args, "angle_alpha_factor", None) is None:
        return None
    from reachjax.normalisation import default_normalisation

    return default_normalisation(system, angle_alpha_factor=args.angle_alpha_factor)


def _load_model(path, system, normalisation=None):
    from reachjax.loading import load_value_model
    from reachjax.zoo import resolve_checkpoint

    path = resolve_checkpoint(path)
    if not path.exists():
        raise FileNotFoundError(f"--checkpoint {path} does not exist")
    # a .pth needs the command line's system; a run directory knows its own
    return load_value_model(path, system if path.is_file() else None, normalisation=normalisation)


def _positive_float(name):
    def parse(text):
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be a number; got {text!r}") from None
        if not (value > 0 and math.isfinite(value)):
            raise argparse.ArgumentTypeError(f"{name} must be a positive finite number; got {text}")
        return value
    return parse


def _count(name):
    """argparse type: an integer count written as ``200000`` or ``1e6`` (``_parse_count``)."""
    def parse(text):
        try:
            return _parse_count(text, name)
        except ValueError as err:
            raise argparse.ArgumentTypeError(str(err)) from None
    return parse


def _print_json(data) -> None:
    from reachjax.io import to_json

    print(json.dumps(to_json(data), indent=2))


# ---------------------------------------------------------------------------- rollout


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
    p.add_argument("--force", action="store_true",
                   help="allow more Euler steps than the limits of reachjax.limits")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    p.set_defaults(run=_run_rollout)


def _run_rollout(args):
    import numpy as np

    from reachjax.io import atomic_save_npz, check_output_file, load_states
    from reachjax.limits import check_rollout_work
    from reachjax.rollout import RolloutSettings, rollout

    settings = RolloutSettings(dt=args.dt, horizon=args.horizon, chunk_size=args.chunk_size)
    from reachjax.zoo import resolve_checkpoint

    check_output_file(args.out, inputs=(args.states, resolve_checkpoint(args.checkpoint)))
    system = system_from_args(args)
    value = _load_model(args.checkpoint, system, normalisation_from_args(args, system))
    states = load_states(args.states, value.system.state_dim)
    check_rollout_work(len(states), settings.resolve_horizon(value.system.t_max), settings.dt, force=args.force)
    outside = int(np.sum(~value.system.in_test_box(states)))
    if outside:
        print(f"warning: {outside} of {len(states)} states lie outside the test box of {value.system.name}, "
              "where the value function was not trained", file=sys.stderr)
    result = rollout(value, states, settings, progress=not args.no_progress)
    atomic_save_npz(args.out, states=states, values=result["values"], costs=result["costs"],
                    unsafe=result["unsafe"])  # a NaN cost marks a non-finite trajectory
    print(json.dumps({"n": int(states.shape[0]), "unsafe": int(np.sum(result["unsafe"])),
                      "nonfinite": int(np.sum(result["nonfinite"])), "outside_test_box": outside,
                      "unsafe_fraction": float(np.mean(result["unsafe"])) if len(states) else 0.0,
                      "out": args.out}))


# ---------------------------------------------------------------------------- certify


def _add_certify_parser(sub):
    p = sub.add_parser("certify", help="epsilon from N rollouts with k violations",
                       description="Robust-scenario / conformal certificate (SPEC 5): prints JSON.")
    p.add_argument("--n", required=True, help="number of i.i.d. rollouts N (integer >= 1)")
    p.add_argument("--k", required=True, help="number of violations k (integer, 0 <= k <= N)")
    p.add_argument("--beta", required=True, help="confidence parameter beta in (0, 1)")
    p.set_defaults(run=_run_certify)


def _parse_count(text, name):
    """An integer count written as ``100``, ``1e7`` or ``3684118.0``, parsed exactly (no float)."""
    import decimal

    try:
        value = decimal.Decimal(text.strip())
    except decimal.InvalidOperation:
        value = decimal.Decimal("NaN")
    if not value.is_finite() or value != value.to_integral_value():
        raise ValueError(f"{name} must be an integer count; got {text!r}")
    return int(value)


def _run_certify(args):
    from reachjax.certificates import certificate_summary

    beta = float(args.beta)
    n = _parse_count(args.n, "--n")
    if n < 1:
        raise ValueError(f"--n must be at least 1 (a certificate needs rollouts); got {n}")
    summary = certificate_summary(n, _parse_count(args.k, "--k"), beta)
    print(json.dumps(summary, indent=2))


# ---------------------------------------------------------------------------- verify


def _add_verify_parser(sub):
    p = sub.add_parser("verify", help="certify a learned tube and recover the safe set",
                       description="Sample N states from the learned safe set, roll them out, "
                                   "and certify (robust scenario / conformal, SPEC 5-6); writes "
                                   "DIR/results.json and Figs. 1-3.")
    add_system_arguments(p)
    p.add_argument("--n", type=int, required=True, help="rollouts from the learned set")
    p.add_argument("--epsilon", type=float, required=True, help="target epsilon in (0, 1)")
    p.add_argument("--beta", type=float, required=True, help="confidence parameter in (0, 1)")
    p.add_argument("--out", required=True, metavar="DIR", help="output directory")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--volume-samples", type=_count("--volume-samples"), default=200_000,
                   help="uniform test-box samples for volumes (default 200000; paper 1e6)")
    p.add_argument("--selection", choices=FINAL_CERTIFICATES, default="auto",
                   help="valid final certificate after the sweep (default auto: at beta <= 1e-6 the "
                        "larger of a sequence test and Bonferroni at beta/2 each; else adaptive_sequence "
                        "with n >= 4 min_samples(epsilon, beta), else fixed_sequence)")
    p.add_argument("--iterative-rounds", type=int, default=5,
                   help="rounds of the ICRA 2023 baseline, each of iterative_sample_size(epsilon, beta) "
                        "rollouts; 0 skips it (default 5)")
    p.add_argument("--dt", type=float, default=0.0025, help="Euler step (default 0.0025)")
    p.add_argument("--chunk-size", type=int, default=1024, help="trajectories per batch")
    p.add_argument("--no-early-exit", action="store_true",
                   help="integrate every rollout to the horizon (default: retire decided ones; same flags)")
    p.add_argument("--no-figures", action="store_true", help="save results only, draw no figures")
    p.add_argument("--resume", action="store_true",
                   help="continue an interrupted run in --out (its saved rollouts are reused)")
    p.add_argument("--save-every", type=int, default=4096, metavar="N",
                   help="rollouts per saved block of an interruptible run (default 4096)")
    p.add_argument("--force", action="store_true",
                   help="replace the results in a non-empty --out; also allows --n above "
                        f"{MAX_ROLLOUTS:,} and work beyond the limits of reachjax.limits")
    p.add_argument("--falsify-budget", type=int, default=0, metavar="N",
                   help="after the certificate, search the learned set for counterexamples with N more "
                        "rollouts (reachjax.falsify; default 0: no search)")
    p.add_argument("--falsify-method", choices=FALSIFY_METHODS, default="gradient",
                   help="search method of --falsify-budget (default gradient)")
    p.add_argument("--no-progress", action="store_true", help="hide progress bars")
    p.set_defaults(run=_run_verify)


def _run_verify(args):
    from reachjax.certificates import iterative_sample_size
    from reachjax.falsify import FalsifySettings
    from reachjax.io import check_output_dir, directory_lock
    from reachjax.limits import check_rollout_work, check_volume_samples
    from reachjax.plotting import draw_figures
    from reachjax.result_files import save_verification
    from reachjax.rollout import RolloutSettings
    from reachjax.verification import VerifySettings, verify

    settings = VerifySettings(n=args.n, epsilon=args.epsilon, beta=args.beta, seed=args.seed,
                              volume_samples=args.volume_samples, selection=args.selection,
                              iterative_rounds=args.iterative_rounds, early_exit=not args.no_early_exit)
    falsify = (FalsifySettings(budget=args.falsify_budget, method=args.falsify_method, seed=args.seed)
               if args.falsify_budget else None)
    planned = (settings.n + settings.iterative_rounds * int(iterative_sample_size(settings.epsilon, settings.beta))
               + args.falsify_budget)
    if planned > MAX_ROLLOUTS and not args.force:
        raise ValueError(f"this verification plans {planned:,} rollouts, more than {MAX_ROLLOUTS:,}; "
                         "pass --force if that is meant")
    check_volume_samples(settings.volume_samples, force=args.force)
    rollout_settings = RolloutSettings(dt=args.dt, chunk_size=args.chunk_size)
    out = check_output_dir(args.out, resume=args.resume, force=args.force)
    system = system_from_args(args)
    policy = _load_model(args.checkpoint, system, normalisation_from_args(args, system))
    check_rollout_work(planned, rollout_settings.resolve_horizon(policy.system.t_max), rollout_settings.dt,
                       force=args.force)
    with directory_lock(out):
        for stale in out.glob(".*.tmp"):  # half-written files of a killed run (each write is atomic)
            stale.unlink(missing_ok=True)
        if args.force and not args.resume:
            _clear_verify_outputs(out)
        print(f"verify: up to {planned:,} rollouts ({settings.n:,} from the learned set, "
              f"{settings.iterative_rounds} iterative rounds){_estimate(policy, rollout_settings, planned)}",
              file=sys.stderr)
        results = verify(policy, settings, rollout_settings=rollout_settings, progress=not args.no_progress,
                         cache_dir=out / ".rollouts", cache_block=args.save_every, return_samples=True,
                         falsify=falsify, provenance=checkpoint_provenance(args.checkpoint))
        path = save_verification(results, out)
        if not args.no_figures:
            draw_figures(lambda plotting: plotting.verification_figures(results, out))
    _print_json({"learned_volume": results.learned_volume.to_json(), "certificate": results.certificate.to_json(),
                 "baseline": None if results.baseline is None else results.baseline.to_json(),
                 "falsification": results.falsification, "results": str(path)})


def checkpoint_provenance(checkpoint) -> dict:
    """The checkpoint's path and the SHA-256 of its content (of every file, for a run directory)."""
    import hashlib

    from reachjax.zoo import resolve_checkpoint

    path = resolve_checkpoint(checkpoint)
    digest = hashlib.sha256()
    files = [path] if path.is_file() else sorted(p for p in path.rglob("*") if p.is_file())
    for file in files:
        digest.update(str(file.relative_to(path) if path.is_dir() else file.name).encode())
        with open(file, "rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                digest.update(block)
    return {"checkpoint": str(checkpoint), "checkpoint_sha256": digest.hexdigest()}


def _estimate(policy, rollout_settings, planned: int) -> str:
    """``"; about N min"`` from timing one compiled batch of full rollouts (an upper bound: early
    exit retires decided trajectories sooner), for jobs of more than ten batches."""
    import time

    import jax
    import numpy as np

    from reachjax.rollout import rollout

    batch = rollout_settings.chunk_size
    if planned <= 10 * batch:
        return ""
    states = np.asarray(policy.system.sample_test_box(jax.random.PRNGKey(12345), batch))
    rollout(policy, states, rollout_settings)  # compiles the batch shape the run uses
    start = time.perf_counter()
    rollout(policy, states, rollout_settings)
    per_rollout = (time.perf_counter() - start) / batch
    seconds = planned * per_rollout
    took = f"{seconds:.0f} s" if seconds < 120 else f"{seconds / 60:.0f} min"
    return f"; at most about {took} at {1 / per_rollout:,.0f} rollouts/s (timed on one batch)"


def _clear_verify_outputs(out: Path) -> None:
    """Remove a previous run's outputs, so a killed run can never leave old beside new."""
    import shutil

    for path in [out / "results.json", *out.glob("fig*.png")]:
        path.unlink(missing_ok=True)
    shutil.rmtree(out / ".rollouts", ignore_errors=True)


# ---------------------------------------------------------------------------- train


def _add_train_parser(sub):
    p = sub.add_parser("train", help="train a DeepReach value network (HJB-VI, SPEC 3)",
                       description="Train a SIREN value function self-supervised on the HJB "
                                   "variational inequality; orbax checkpoints in --out, resumable.")
    p.add_argument("--system", required=True, choices=SYSTEM_NAMES, help="system to train")
    p.add_argument("--mode", default=None, choices=["avoid", "reach", "reach_avoid"],
                   help="problem type (default: the system's)")
    p.add_argument("--boundary", choices=BOUNDARIES, default=None,
                   help="soft: DeepReach boundary loss (default); exact: V(0, x) = b(x) built in")
    p.add_argument("--preset", choices=TRAIN_PRESETS, default="quick", help="quick (2 CPU cores) or paper (GPU)")
    p.add_argument("--out", required=True, type=Path, help="run directory")
    p.add_argument("--resume", action="store_true", help="continue the run in --out from its last checkpoint")
    p.add_argument("--steps", type=int, default=None, help="total steps (overrides the preset's num_steps)")
    p.add_argument("--seed", type=int, default=None, help="seed (default: the preset's)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(run=_run_train)


def _run_train(args) -> int:
    from reachjax.systems import make_system
    from reachjax.training import preset_settings, train

    if args.out.exists() and not args.out.is_dir():
        raise ValueError(f"--out {args.out} exists and is not a directory (a run directory is expected)")
    system = make_system(args.system, args.mode)
    settings = preset_settings(args.system, system.mode, args.preset)
    overrides = {k: v for k, v in (("boundary", args.boundary), ("num_steps", args.steps), ("seed", args.seed))
                 if v is not None}
    settings = dataclasses.replace(settings, **overrides)
    result = train(system, settings, args.out, resume=args.resume, progress=not args.no_progress)
    m = result.last_metrics or {}
    print(f"trained {system.name} ({system.mode}) to step {result.step} in {args.out}"
          + (f": loss {m['loss']:.6g} (pde {m['loss_pde']:.6g}, bc {m['loss_bc']:.6g}, w_bc {m['w_bc']:.4g})"
             if m else ""))
    return 0


# ---------------------------------------------------------------------------- ground truth


def _parse_resolution(text: str):
    try:
        values = [int(p) for p in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"resolution must be an int or comma-separated ints; got {text!r}") from None
    return values[0] if len(values) == 1 else tuple(values)


def _add_ground_truth_parser(sub):
    p = sub.add_parser("ground-truth", help="grid BRT of a low-dimensional system (hj_reachability)",
                       description="Solve the tube at T = t_max on a grid over the test box and save an npz "
                                   "(states, values, system, resolution).")
    add_system_arguments(p, checkpoint=False)
    p.add_argument("--t-max", type=_positive_float("--t-max"), default=None, metavar="T",
                   help="horizon T in seconds (default: the system's t_max)")
    p.add_argument("--resolution", type=_parse_resolution, required=True, metavar="R",
                   help="grid points per dimension: an int, or one per dimension as 51,51,41")
    p.add_argument("--accuracy", choices=ACCURACIES, default="very_high",
                   help="hj_reachability solver preset (default very_high: WENO5 + TVD-RK3)")
    p.add_argument("--out", required=True, metavar="FILE.npz", help="output npz")
    p.set_defaults(run=_run_ground_truth)


def _run_ground_truth(args):
    from reachjax.ground_truth import save_ground_truth, solve_ground_truth
    from reachjax.io import check_output_file
    from reachjax.systems import system_to_dict

    check_output_file(args.out)
    system = system_from_args(args)
    if args.t_max is not None:
        system = dataclasses.replace(system, t_max=args.t_max)
    gt = solve_ground_truth(system, args.resolution, accuracy=args.accuracy)
    path = save_ground_truth(gt, args.out)
    _print_json({"out": str(path), "system": system_to_dict(system), "resolution": list(gt.shape),
                 "accuracy": gt.accuracy, "grid_brt_fraction": gt.brt_fraction,
                 "solve_seconds": round(gt.solve_seconds, 3)})


def _add_compare_parser(sub):
    p = sub.add_parser("compare", help="IoU / false-safe metrics of a learned tube against a grid ground truth",
                       description="Evaluate the checkpoint at t = T on the ground-truth grid and print JSON "
                                   "metrics; the system comes from the ground-truth file.")
    p.add_argument("--checkpoint", required=True, metavar="PATH", type=_checkpoint, help=CHECKPOINT_HELP)
    p.add_argument("--ground-truth", required=True, metavar="FILE.npz", help="npz written by 'ground-truth'")
    p.add_argument("--angle-alpha-factor", type=float, default=None, metavar="A",
                   help="angle normalisation of the network (1.0 for the 'poor' Dubins model); default: "
                        "the checkpoint's settings, else the system's")
    p.add_argument("--chunk-size", type=int, default=65536, help="states per compiled batch")
    p.set_defaults(run=_run_compare)


def _run_compare(args):
    from reachjax.ground_truth import compare, load_ground_truth
    from reachjax.systems import system_to_dict

    gt = load_ground_truth(args.ground_truth)
    system = gt.system
    value = _load_model(args.checkpoint, system, normalisation_from_args(args, system))
    metrics = compare(value, gt, chunk_size=args.chunk_size)
    model = getattr(value, "model", None)
    _print_json({"checkpoint": str(args.checkpoint), "ground_truth": str(args.ground_truth),
                 "system": system_to_dict(value.system),
                 "normalisation": None if model is None else model.normalisation.to_dict(), **metrics})


# ---------------------------------------------------------------------------- pretrained


def _add_pretrained_parser(sub):
    p = sub.add_parser("pretrained", help="list the DeepReach networks shipped with reachjax",
                       description="Print each shipped network's name and file, one per line; pass "
                                   "--checkpoint pretrained:NAME (or the file) to the other commands.")
    p.set_defaults(run=_run_pretrained)


def _run_pretrained(args):
    from reachjax.zoo import pretrained_names, pretrained_path

    for name in pretrained_names():
        print(f"{name}\t{pretrained_path(name)}")


# ---------------------------------------------------------------------------- entry point


def _os_error(err: OSError) -> str:
    """``No space left on device: PATH (ENOSPC)``: one line naming the file where known."""
    import errno

    what = err.strerror or str(err) or type(err).__name__
    where = f": {err.filename}" if err.filename else ""
    code = f" ({errno.errorcode[err.errno]})" if err.errno in errno.errorcode else ""
    return f"{what}{where}{code}".replace("\n", " ")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m reachjax",
        description="Neural Hamilton-Jacobi reachability with scenario/conformal guarantees.")
    from reachjax import __version__

    parser.add_argument("--version", action="version", version=f"reachjax {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for add in (_add_rollout_parser, _add_certify_parser, _add_verify_parser, _add_train_parser,
                _add_ground_truth_parser, _add_compare_parser, _add_pretrained_parser):
        add(sub)
    return parser


def _training_diverged() -> tuple[type[BaseException], ...]:
    """``(reachjax.runner.TrainingDiverged,)`` once a command has imported it, else ``()``
    (evaluated when an exception is matched, so that parsing imports no JAX)."""
    runner = sys.modules.get("reachjax.runner")
    return (runner.TrainingDiverged,) if runner is not None else ()


def main(argv=None) -> int:
    """Run one command; returns the exit status (0 ok, 1 training diverged, 2 user error)."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        status = args.run(args)
    except _training_diverged() as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
    except (ValueError, FileNotFoundError, ImportError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    except OSError as err:  # a full disk, a refused permission: nothing half-written is left
        print(f"error: {_os_error(err)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"interrupted: what was done is saved; rerun with --resume to continue ({args.command})",
              file=sys.stderr)
        return 130
    return status if isinstance(status, int) else 0
