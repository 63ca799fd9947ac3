"""Command line: ``python -m reachjax {rollout,certify,verify,train,ground-truth,compare,pretrained} ...``.

The only module that parses arguments, prints results and chooses exit codes: every
command wires public library functions (which take and return Python values) and
saves what they return. A user error is one ``error:`` line and exit status 2.

Parsing, ``--help``, ``certify`` and argument errors import no JAX: each command imports
what it needs, and the choices below are plain copies (a test pins them to the library's).

``--system`` takes a shipped name, a name an installed package registers (entry-point group
``reachjax.systems``) or an import path ``package.module:ClassName``; a class that is not
shipped is checked with ``reachjax.check_system`` before use. ``verify``, ``rollout`` and
``compare`` read the system a checkpoint records (a training run's ``config.json``, a DeepReach
``settings.json``) when ``--system`` is omitted; a flag that contradicts it is an error.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import math
import sys
from pathlib import Path

__all__ = ["build_parser", "main"]

#: Rollouts a single ``verify`` plans at most without ``--force`` (the paper's N is 3.7e6).
MAX_ROLLOUTS = 100_000_000
#: ``verify``'s iterative rounds without ``--iterative-rounds``; reduced (down to none) where
#: their rollouts would exceed both ``ITERATIVE_BOUND_FACTOR * --n`` and ``ITERATIVE_BOUND_FLOOR``.
DEFAULT_ITERATIVE_ROUNDS = 5
ITERATIVE_BOUND_FACTOR = 10
ITERATIVE_BOUND_FLOOR = 100_000

#: ``reachjax.systems.SHIPPED_SYSTEMS`` (the shipped systems), without importing JAX.
SYSTEM_NAMES = ("air3d", "dubins3d", "dubins3d_wind", "dubins_pair", "multivehicle", "rocket_landing",
                "rocket_landing_nogo")
#: ``reachjax.certificates.procedures.FINAL_CERTIFICATES``.
FINAL_CERTIFICATES = ("auto", "sequence_or_bonferroni", "fixed_sequence", "adaptive_sequence", "split", "bonferroni",
                      "best_of", "recertify")
#: ``reachjax.search.falsifier.FALSIFY_METHODS``.
FALSIFY_METHODS = ("gradient", "finite_difference", "cross_entropy", "uniform")
#: ``reachjax.training.deepreach.TRAIN_PRESETS``.
TRAIN_PRESETS = ("quick", "paper")
#: ``reachjax.value.base.BOUNDARIES``.
BOUNDARIES = ("soft", "exact")
#: ``reachjax.grid.solve.ACCURACIES``.
ACCURACIES = ("low", "medium", "high", "very_high")
#: ``reachjax.systems.ENTRY_POINT_GROUP``.
ENTRY_POINT_GROUP = "reachjax.systems"
#: ``reachjax.modes.Mode`` values.
MODES = ("avoid", "reach", "reach_avoid")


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


SYSTEM_HELP = (f"reachability problem: a shipped system ({', '.join(SYSTEM_NAMES)}; paper parameters as "
               "defaults), a name an installed package registers (entry points 'reachjax.systems'), or your "
               "own System subclass as package.module:ClassName (checked with reachjax.check_system)")


def add_system_arguments(parser: argparse.ArgumentParser, *, checkpoint: bool = True) -> None:
    """``--system``, ``--mode``, ``--angle-alpha-factor`` and (optionally) ``--checkpoint``."""
    recorded = "; default: the one the checkpoint records" if checkpoint else ""
    parser.add_argument("--system", default=None, metavar="NAME|MODULE:CLASS",
                        help=SYSTEM_HELP + (recorded + " (required for a .pth without settings)" if checkpoint
                                            else " (required)"))
    parser.add_argument("--mode", default=None, choices=MODES,
                        help="problem type; default: " + ("the checkpoint's, else " if checkpoint else "")
                             + "the system's first supported mode")
    parser.add_argument("--angle-alpha-factor", type=float, default=None, metavar="A",
                        help="network normalisation: angles are normalised by A*pi in the network input "
                             "(DeepReach 'expert' models: 1.2, 'poor': 1.0); default: the checkpoint's "
                             "settings, else the system's")
    if checkpoint:
        parser.add_argument("--checkpoint", required=True, metavar="PATH", type=_checkpoint, help=CHECKPOINT_HELP)
        _add_trust_argument(parser)


TRUST_HELP = ("import the system that the checkpoint's files name by import path (module:Class); without it "
              "only shipped names, installed entry points and the --system you give are resolved from files")


def _add_trust_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--trust-run", action="store_true", help=TRUST_HELP)


def check_system_arguments(args) -> None:
    """Refuse an unknown ``--system`` name, a malformed import path and a non-positive
    ``--angle-alpha-factor`` (one line each), without importing JAX."""
    spec = getattr(args, "system", None)
    if spec is not None:
        module, sep, qualname = spec.partition(":")
        if sep:
            if not all(part.isidentifier() for part in module.split(".") + qualname.split(".")):
                raise ValueError(f"--system {spec!r} is not an import path; write package.module:ClassName")
        elif spec not in SYSTEM_NAMES and spec not in _installed_system_names():
            installed = sorted(set(_installed_system_names()) - set(SYSTEM_NAMES))
            raise ValueError(f"--system: unknown system {spec!r}; shipped systems: {', '.join(SYSTEM_NAMES)}"
                             + (f"; installed: {', '.join(installed)}" if installed else "")
                             + "; or give your own System subclass as package.module:ClassName")
    alpha = getattr(args, "angle_alpha_factor", None)
    if alpha is not None and not (math.isfinite(alpha) and alpha > 0):
        raise ValueError("--angle-alpha-factor: angle_alpha_factor must be a positive finite number (angles are "
                         f"normalised by angle_alpha_factor * pi); got {alpha}")


def _installed_system_names() -> tuple[str, ...]:
    from importlib.metadata import entry_points

    return tuple(ep.name for ep in entry_points(group=ENTRY_POINT_GROUP))


def _system_class(spec: str):
    from reachjax.systems import system_class

    try:
        return system_class(spec)
    except ValueError as err:
        raise ValueError(f"--system {err}" if str(err).startswith(spec) else f"--system {spec}: {err}") from None


def _checked(system, spec: str):
    """``system``, after ``check_system`` when its class is not shipped with reachjax."""
    from reachjax.systems import check_system, import_path, is_shipped

    if is_shipped(type(system)):
        return system
    try:
        check_system(system)
    except Exception as err:  # a user's class may fail anywhere: one line naming it
        first = (str(err).strip().splitlines() or [""])[0]
        raise ValueError(f"{spec or import_path(type(system))} fails reachjax.check_system: "
                         f"{type(err).__name__}: {first}") from None
    return system


def system_from_args(args):
    """The system ``--system`` / ``--mode`` / ``--angle-alpha-factor`` describe (checked)."""

    from reachjax.modes import Mode

    if args.system is None:
        raise ValueError(f"--system is required here (one of {', '.join(SYSTEM_NAMES)}, or "
                         "package.module:ClassName)")
    cls = _system_class(args.system)
    params = {}
    if args.mode is not None:
        params["mode"] = Mode.parse(args.mode)
    try:
        system = cls(**params)
    except TypeError as err:  # a user class whose fields have no defaults
        raise ValueError(f"--system {args.system} cannot be built from the command line: {err}") from None
    normalisation_from_args(args, system)  # a bad --angle-alpha-factor is refused before any work
    return _checked(system, args.system)


def _describe(system) -> str:
    from reachjax.systems import import_path, is_shipped

    return system.name if is_shipped(type(system)) else import_path(type(system))


def check_flags_against(args, system, where, *, flags=("system", "mode")) -> None:
    """A ``--system`` or ``--mode`` that contradicts ``system`` (what ``where`` records) is an
    error naming the flag and both values (a contradicting ``--angle-alpha-factor`` is refused by
    ``load_value_model``, which compares the normalisation with the checkpoint's)."""
    from reachjax.modes import Mode

    spec = getattr(args, "system", None)
    if "system" in flags and spec is not None and _system_class(spec) is not type(system):
        raise ValueError(f"--system {spec} contradicts {where}, which records the system {_describe(system)}; "
                         "omit --system to use it")
    mode = getattr(args, "mode", None)
    if "mode" in flags and mode is not None and Mode.parse(mode) is not Mode.parse(system.mode):
        raise ValueError(f"--mode {mode} contradicts {where}, which records mode {Mode.parse(system.mode)}; "
                         "omit --mode to use it")


def checkpoint_system(args):
    """The system of ``--checkpoint``: the one it records (the flags must agree with it), or,
    for a DeepReach ``.pth`` without settings, the one the flags describe."""
    from reachjax.training.loading import recorded_system
    from reachjax.zoo import resolve_checkpoint

    path = resolve_checkpoint(args.checkpoint)
    if not path.exists():
        raise FileNotFoundError(f"--checkpoint {path} does not exist")
    found = recorded_system(path)
    if found is None:
        if args.system is None:
            raise ValueError(f"--checkpoint {path} is a DeepReach .pth without a settings file, which does not "
                             "record its system; pass --system (and --mode, --angle-alpha-factor)")
        return system_from_args(args)
    system, where = found
    check_flags_against(args, system, where)
    return _checked(system, None)


def normalisation_from_args(args, system):
    """The network normalisation ``--angle-alpha-factor`` asks for (``None`` without the flag:
    the checkpoint's own, or the system's default)."""
    if getattr(args, "angle_alpha_factor", None) is None:
        return None
    from reachjax.value.normalisation import default_normalisation

    return default_normalisation(system, angle_alpha_factor=args.angle_alpha_factor)


def _load_model(path, system, normalisation=None):
    from reachjax.training.loading import CheckpointSettingsError, load_value_model
    from reachjax.zoo import resolve_checkpoint

    path = resolve_checkpoint(path)
    if not path.exists():
        raise FileNotFoundError(f"--checkpoint {path} does not exist")
    # a .pth needs the command line's system; a run directory knows its own
    try:
        return load_value_model(path, system if path.is_file() else None, normalisation=normalisation)
    except CheckpointSettingsError as err:
        recorded = getattr(err, "recorded", None)
        if normalisation is None or recorded is None or err.field != "angle_alpha_factor":
            raise
        raise ValueError(f"--angle-alpha-factor {normalisation.angle_alpha_factor:g} contradicts {err.source}, which "
                         f"records angle_alpha_factor {recorded:g}; omit --angle-alpha-factor to use it") from None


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
    from reachjax.util.files import to_json

    print(json.dumps(to_json(data), indent=2))


# ---------------------------------------------------------------------------- rollout


def _add_rollout_parser(sub):
    p = sub.add_parser("rollout", help="roll out the learned policy from given initial states",
                       description="Roll out the learned safety policy (forward Euler, docs/method.md §4) "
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
                   help="allow more Euler steps than the limits of reachjax.util.limits")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    p.set_defaults(run=_run_rollout)


def _run_rollout(args):
    import numpy as np

    from reachjax.simulate.rollouts import RolloutSettings, rollout
    from reachjax.util.files import atomic_save_npz, check_output_file
    from reachjax.util.limits import check_rollout_work
    from reachjax.util.safe_load import load_states

    settings = RolloutSettings(dt=args.dt, horizon=args.horizon, chunk_size=args.chunk_size)
    from reachjax.zoo import resolve_checkpoint

    check_output_file(args.out, inputs=(args.states, resolve_checkpoint(args.checkpoint)))
    system = checkpoint_system(args)
    value = _load_model(args.checkpoint, system, normalisation_from_args(args, system))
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


# ---------------------------------------------------------------------------- certify


def _add_certify_parser(sub):
    p = sub.add_parser("certify", help="epsilon from N rollouts with k violations",
                       description="Robust-scenario / conformal certificate (docs/method.md §5): prints JSON.")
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
    from reachjax.certificates.scenario import certificate_summary

    beta = float(args.beta)
    n = _parse_count(args.n, "--n")
    if n < 1:
        raise ValueError(f"--n must be at least 1 (a certificate needs rollouts); got {n}")
    summary = certificate_summary(n, _parse_count(args.k, "--k"), beta)
    print(json.dumps(summary, indent=2))


# ---------------------------------------------------------------------------- verify


def devices_arg(text: str) -> int | str:
    """``--devices``'s value: a positive integer or ``all`` (an argparse ``type``)."""
    if text == "all":
        return text
    try:
        count = int(text)
    except ValueError:
        count = 0
    if count < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer or 'all'; got {text!r}")
    return count


def tube_times_arg(text: str) -> tuple[str, tuple[float, ...]]:
    """``--times``'s value: ``T_MIN:T`` (pooled) or ``T1,T2,...`` (per slice), as ``(form, times)``."""
    try:
        if ":" in text:
            low, high = text.split(":")
            return "pooled", (float(low), float(high))
        return "per_slice", tuple(float(t) for t in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected T_MIN:T (pooled) or T1,T2,... (per slice) in seconds; "
                                         f"got {text!r}") from None


def _add_verify_parser(sub):
    p = sub.add_parser("verify", help="certify a learned tube and recover the safe set",
                       description="Sample N states from the learned safe set, roll them out, "
                                   "and certify (robust scenario / conformal, docs/method.md §5-6); writes "
                                   "DIR/results.json and Figs. 1-3.")
    add_system_arguments(p)
    p.add_argument("--n", type=_count("--n"), required=True, help="rollouts from the learned set (200000 or 2e5)")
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
    p.add_argument("--iterative-rounds", type=int, default=None,
                   help="rounds of the ICRA 2023 baseline, each of iterative_sample_size(epsilon, beta) "
                        f"rollouts; 0 skips it (default {DEFAULT_ITERATIVE_ROUNDS}, fewer where they would plan "
                        f"more than {ITERATIVE_BOUND_FACTOR} times --n and {ITERATIVE_BOUND_FLOOR:,} rollouts: "
                        "verify says so)")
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
                        f"{MAX_ROLLOUTS:,} and work beyond the limits of reachjax.util.limits")
    p.add_argument("--falsify-budget", type=int, default=0, metavar="N",
                   help="after the certificate, search the learned set for counterexamples with N more "
                        "rollouts (reachjax.search.falsifier; default 0: no search)")
    p.add_argument("--falsify-method", choices=FALSIFY_METHODS, default="gradient",
                   help="search method of --falsify-budget (default gradient)")
    p.add_argument("--disturbance", choices=("learned", "sampled", "adversarial"), default="learned",
                   help="who plays the disturbance in every rollout (docs/method.md §9): learned (default, the "
                        "value's own d*), sampled (uniform in the box, redrawn every Euler step, on the seed's "
                        "disturbance stream) or adversarial (a per-state search of a disturbance signal); recorded "
                        "in results.json and the guarantee")
    p.add_argument("--devices", default=None, type=devices_arg, metavar="N|all",
                   help="run the value passes and rollouts on the first N devices or on all devices of all "
                        "processes (default: the default device); the results do not depend on it")
    p.add_argument("--distributed", action="store_true",
                   help="join a jax.distributed run first (SLURM / Open MPI detected, or REACHJAX_COORDINATOR, "
                        "REACHJAX_NUM_PROCESSES, REACHJAX_PROCESS_ID); implies --devices all; process 0 writes")
    p.add_argument("--distributed-timeout", type=_positive_float("--distributed-timeout"), default=300.0,
                   metavar="S", help="seconds a process other than 0 waits for the coordinator (default 300)")
    p.add_argument("--times", type=tube_times_arg, default=None, metavar="T_MIN:T|T1,T2,...",
                   help="certify the whole tube instead of the final slice: T_MIN:T one certificate over "
                        "(time-to-go, state) pairs, the time-to-go uniform over the Euler grid of [T_MIN, T]; "
                        "T1,T2,... one certificate per time-to-go at beta/m each (Bonferroni); --n rollouts per "
                        "certificate, no iterative baseline (docs/method.md)")
    p.add_argument("--no-progress", action="store_true", help="hide progress bars")
    p.set_defaults(run=_run_verify)


def check_verify_arguments(args) -> None:
    """Refuse out-of-range ``verify`` arguments (one line each) before JAX is imported."""
    if args.resume and args.force:
        raise ValueError("--resume and --force contradict each other (--resume continues the run in --out, "
                         "--force replaces it); pass one of them")
    for name in ("epsilon", "beta"):
        value = getattr(args, name)
        if not (math.isfinite(value) and 0 < value < 1):
            raise ValueError(f"--{name} must be a number in (0, 1); got {value!r}")
    if args.n < 1:
        raise ValueError(f"--n: n must be a positive integer (rollouts from the learned set); got {args.n}")
    if args.n > MAX_ROLLOUTS and not args.force:
        raise ValueError(f"--n {args.n:,} is more than {MAX_ROLLOUTS:,} rollouts; pass --force if that is meant")
    if args.volume_samples < 1:
        raise ValueError(f"--volume-samples: volume_samples must be a positive integer; got {args.volume_samples}")
    if args.iterative_rounds is not None and args.iterative_rounds < 0:
        raise ValueError(f"--iterative-rounds: iterative_rounds must be a non-negative integer; "
                         f"got {args.iterative_rounds}")
    if not 0 <= args.seed < 2 ** 63:
        raise ValueError(f"--seed: seed must be an integer in [0, 2**63); got {args.seed}")
    for flag, value, least in (("--chunk-size", args.chunk_size, 1), ("--save-every", args.save_every, 1),
                               ("--falsify-budget", args.falsify_budget, 0)):
        if value < least:
            raise ValueError(f"{flag} must be an integer >= {least}; got {value}")
    if not (math.isfinite(args.dt) and args.dt > 0):
        raise ValueError(f"--dt must be a positive finite number of seconds; got {args.dt!r}")
    if getattr(args, "times", None) and (args.falsify_budget or args.iterative_rounds):
        raise ValueError("--times certifies the whole tube without the falsifier or the iterative baseline; "
                         "drop --falsify-budget and --iterative-rounds")


@dataclasses.dataclass(frozen=True)
class VerifyPlan:
    """The rollouts one ``verify`` plans: ``n`` from the learned set, ``rounds`` iterative rounds
    of ``per_round`` each, ``falsify`` for the counterexample search; ``total`` in all;
    ``note`` says why the default rounds were reduced ("" when they were not)."""

    n: int
    rounds: int
    per_round: int
    falsify: int
    note: str = ""

    @property
    def total(self) -> int:
        return self.n + self.rounds * self.per_round + self.falsify

    def describe(self) -> str:
        rounds = (f"{self.rounds} iterative rounds of {self.per_round:,}" if self.rounds
                  else "no iterative rounds")
        return (f"up to {self.total:,} rollouts ({self.n:,} from the learned set, {rounds}"
                + (f", {self.falsify:,} for the falsifier" if self.falsify else "") + ")"
                + (f"; {self.note}" if self.note else ""))


def plan_verify(args) -> VerifyPlan:
    """``verify``'s plan from its arguments (no JAX). Without ``--iterative-rounds`` the baseline
    is sized from ``--n``: the default rounds, fewer (down to none) where they would plan more
    than ``ITERATIVE_BOUND_FACTOR * --n`` and ``ITERATIVE_BOUND_FLOOR`` rollouts, saying so."""
    from reachjax.certificates.scenario import iterative_sample_size

    tube = getattr(args, "times", None)
    if tube:  # whole tube: --n per certificate, no baseline
        return VerifyPlan(args.n * (len(tube[1]) if tube[0] == "per_slice" else 1), 0, 0, 0)
    rounds = DEFAULT_ITERATIVE_ROUNDS if args.iterative_rounds is None else args.iterative_rounds
    per_round = int(iterative_sample_size(args.epsilon, args.beta)) if rounds else 0
    note = ""
    bound = max(ITERATIVE_BOUND_FACTOR * args.n, ITERATIVE_BOUND_FLOOR)
    if args.iterative_rounds is None and rounds * per_round > bound:
        fit = min(rounds, bound // per_round)
        note = (f"the default {rounds} iterative-baseline rounds of {per_round:,} would plan {rounds * per_round:,} "
                f"rollouts, {rounds * per_round / args.n:,.0f} times --n; reduced to {fit} (at most "
                f"{bound:,} rollouts), pass --iterative-rounds {rounds} to run them all")
        rounds = fit
    plan = VerifyPlan(args.n, rounds, per_round if rounds else 0, args.falsify_budget, note)
    if plan.total > MAX_ROLLOUTS and not args.force:
        raise ValueError(f"this verification plans {plan.total:,} rollouts, more than {MAX_ROLLOUTS:,}; "
                         "pass --force if that is meant")
    return plan


def _run_verify(args):
    check_verify_arguments(args)
    plan = plan_verify(args)
    if args.distributed:  # before any JAX work
        from reachjax.simulate.parallel import initialize_distributed

        initialize_distributed(timeout_s=args.distributed_timeout,
                               announce=lambda line: print(f"verify: {line}", file=sys.stderr))
        args.devices = "all"
    from reachjax.certificates.files import save_verification
    from reachjax.plotting import draw_figures
    from reachjax.search.falsifier import FalsifySettings
    from reachjax.simulate.rollouts import RolloutSettings
    from reachjax.util.files import check_output_dir, directory_lock, record_outputs
    from reachjax.util.limits import check_rollout_work, check_volume_samples
    from reachjax.verification import TubeTimes, VerifySettings, verify

    times = None if args.times is None else TubeTimes(*args.times)
    settings = VerifySettings(n=args.n, epsilon=args.epsilon, beta=args.beta, seed=args.seed,
                              volume_samples=args.volume_samples, selection=args.selection,
                              iterative_rounds=plan.rounds, early_exit=not args.no_early_exit)
    falsify = (FalsifySettings(budget=args.falsify_budget, method=args.falsify_method, seed=args.seed)
               if args.falsify_budget else None)
    planned = plan.total
    check_volume_samples(settings.volume_samples, force=args.force)
    rollout_settings = RolloutSettings(dt=args.dt, chunk_size=args.chunk_size)
    system = checkpoint_system(args)  # a contradicting flag is refused before --out is made
    from reachjax.simulate.engine import Engine

    engine = Engine.on(args.devices)
    if not engine.writes:  # another process of a distributed run: compute, write nothing
        policy = _load_model(args.checkpoint, system, normalisation_from_args(args, system))
        verify(policy, settings, rollout_settings=rollout_settings, progress=False, falsify=falsify,
               cache_dir=Path(args.out) / ".rollouts", cache_block=args.save_every, engine=engine,
               disturbance=args.disturbance, times=times)
        return
    out = check_output_dir(args.out, resume=args.resume, force=args.force)
    policy = _load_model(args.checkpoint, system, normalisation_from_args(args, system))
    check_rollout_work(planned, rollout_settings.resolve_horizon(policy.system.t_max), rollout_settings.dt,
                       force=args.force)
    with directory_lock(out):
        check_output_dir(out, resume=args.resume, force=args.force)  # again under the lock: a run may have ended
        provenance = checkpoint_provenance(args.checkpoint)
        if args.resume:
            check_resumed_settings(out, settings, rollout_settings, provenance, args.disturbance)
        for stale in out.glob(".*.tmp"):  # half-written files of a killed run (each write is atomic)
            stale.unlink(missing_ok=True)
        if args.force and not args.resume:
            _clear_verify_outputs(out)
        print(f"verify: {plan.describe()}{_estimate(policy, rollout_settings, planned)}", file=sys.stderr)
        results = verify(policy, settings, rollout_settings=rollout_settings, progress=not args.no_progress,
                         cache_dir=out / ".rollouts", cache_block=args.save_every, return_samples=True,
                         falsify=falsify, provenance=provenance, engine=engine, disturbance=args.disturbance,
                         times=times)
        path = save_verification(results, out)
        written = [path, *(out / name for name in ("samples.npz", "counterexamples.npz", "falsification.json")
                           if (out / name).is_file())]
        if not args.no_figures:
            written += (draw_figures(lambda plotting: plotting.verification_figures(results, out)) or {}).values()
        record_outputs(out, written)
    if not results.certificate.certified:  # say why, and what would certify
        print(f"verify: nothing certified: {results.certificate.note or results.empty_note or 'no note'}",
              file=sys.stderr)
    if results.tube is not None:
        print(f"verify: {results.tube.guarantee}", file=sys.stderr)
    _print_json({"guarantee": results.guarantee(), "learned_volume": results.learned_volume.to_json(),
                 "certificate": results.certificate.to_json(),
                 "baseline": None if results.baseline is None else results.baseline.to_json(),
                 "falsification": results.falsification, "results": str(path),
                 **({} if results.tube is None else {"tube": results.tube.to_json()})})


#: What a finished run's ``results.json`` records and ``verify --resume`` must repeat.
RESUMED_SETTINGS = ("n", "epsilon", "beta", "volume_samples", "selection", "iterative_rounds", "seed", "early_exit",
                    "dt")


def check_resumed_settings(out: Path, settings, rollout_settings, provenance: dict,
                           disturbance: str = "learned") -> None:
    """Refuse ``--resume`` into a finished run (``out/results.json``) with other settings or
    another checkpoint: its results would be replaced by a different run's (``--force`` is
    for that); an unreadable or foreign ``results.json`` is refused too."""
    path = out / "results.json"
    if not path.is_file():
        return  # an interrupted run: its rollout cache is keyed on the policy and the rollout settings
    try:
        recorded = json.loads(path.read_text())
        old = {k: recorded["settings"][k] for k in RESUMED_SETTINGS}
        old_sha = recorded["provenance"].get("checkpoint_sha256")
        record = recorded["settings"].get("disturbance") or {}
        old_disturbance = record.get("requested", record.get("model", "learned"))
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        raise ValueError(f"--resume: {path} is not the results.json of a finished verify run; pass --force to "
                         "replace it") from None
    new = {**dataclasses.asdict(settings), "dt": rollout_settings.dt, "chunk_size": rollout_settings.chunk_size}
    changed = [f"{k} {old[k]!r} -> {new[k]!r}" for k in RESUMED_SETTINGS if old[k] != new[k]]
    if old_disturbance != disturbance:
        changed.append(f"disturbance {old_disturbance!r} -> {disturbance!r}")
    if old_sha != provenance.get("checkpoint_sha256"):
        changed.append("the checkpoint's content (checkpoint_sha256)")
    if changed:
        raise ValueError(f"--resume: {out} holds the finished results of a run with other settings "
                         f"({'; '.join(changed)}); rerun with its settings, or pass --force (without --resume) to "
                         "replace its results")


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
    out: dict[str, object] = {"checkpoint": str(checkpoint), "checkpoint_sha256": digest.hexdigest()}
    if path.is_dir():  # a training run (or one of its checkpoints): the step whose weights were loaded
        from reachjax.training.deepreach import restored_step

        out["training_step"] = restored_step(path)
    return out


def _estimate(policy, rollout_settings, planned: int) -> str:
    """``"; about N min"`` from timing one compiled batch of full rollouts (an upper bound: early
    exit retires decided trajectories sooner), for jobs of more than ten batches."""
    import time

    import jax
    import numpy as np

    from reachjax.simulate.rollouts import rollout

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


#: What ``verify`` writes into ``--out`` (also removed from directories written before manifests).
VERIFY_OUTPUTS = ("results.json", "samples.npz", "counterexamples.npz", "falsification.json", "fig1_sweep.png",
                  "fig2_sample_sizes.png", "fig3_beta_density.png")


def _clear_verify_outputs(out: Path) -> None:
    """Remove exactly a previous run's outputs (its manifest, and reachjax's own file names),
    so old results never sit beside new ones and a user's other files are left alone."""
    import shutil

    from reachjax.util.files import remove_recorded_outputs

    remove_recorded_outputs(out, VERIFY_OUTPUTS)
    shutil.rmtree(out / ".rollouts", ignore_errors=True)


# ---------------------------------------------------------------------------- train


def _add_train_parser(sub):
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
    p.set_defaults(run=_run_train)


def read_settings_file(path) -> dict:
    """The table of a ``.toml`` or ``.json`` settings file (no JAX)."""
    path = Path(path)
    if path.suffix.lower() not in (".toml", ".json"):
        raise ValueError(f"--config {path}: a settings file ends in .toml or .json")
    if not path.is_file():
        raise FileNotFoundError(f"--config {path} does not exist or is not a file")
    text = path.read_bytes().decode("utf-8", errors="replace")
    if path.suffix.lower() == ".toml":
        import tomllib

        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as err:
            raise ValueError(f"--config {path} is not valid TOML ({err})".replace("\n", " ")) from None
    else:
        try:
            data = json.loads(text)
        except json.JSONDecodeError as err:
            raise ValueError(f"--config {path} is not valid JSON ({err})") from None
    if not isinstance(data, dict):
        raise ValueError(f"--config {path} must hold a table of settings; got {type(data).__name__}")
    return data


def settings_from_file(cls, data: dict, path) -> dict:
    """``data`` checked against the fields of the dataclass ``cls``: unknown keys refused by name,
    each value of its field's type (an int where a float is expected is fine)."""
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = [k for k in data if k not in fields]
    if unknown:
        raise ValueError(f"--config {path}: unknown setting{'s' if len(unknown) > 1 else ''} "
                         f"{', '.join(map(repr, unknown))}; {cls.__name__} fields: {', '.join(fields)}")
    out = {}
    for key, value in data.items():
        default = fields[key].default
        if isinstance(default, bool):
            ok, kind = isinstance(value, bool), "true or false"
        elif isinstance(default, int):
            ok, kind = isinstance(value, int) and not isinstance(value, bool), "an integer"
        elif isinstance(default, float):
            ok, kind = isinstance(value, (int, float)) and not isinstance(value, bool), "a number"
            value = float(value) if ok else value
        else:
            ok, kind = isinstance(value, type(default)), f"a {type(default).__name__}"
        if not ok:
            raise ValueError(f"--config {path}: {key} must be {kind}; got {value!r}")
        out[key] = value
    return out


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
            print(f"warning: {_describe(system)} has no {args.preset!r} preset of its own; using generic sizes "
                  f"(the multivehicle {args.preset} preset); size the network and the sampler with --config FILE",
                  file=sys.stderr)
        settings = (preset_settings(system.name, system.mode, args.preset) if own
                    else preset_settings("multivehicle", None, args.preset))
    overrides = {k: v for k, v in (("boundary", args.boundary), ("num_steps", args.steps), ("seed", args.seed))
                 if v is not None}
    return dataclasses.replace(settings, **{**from_file, **overrides})


def _run_train(args) -> int:
    from reachjax.training.deepreach import train

    if args.out.exists() and not args.out.is_dir():
        raise ValueError(f"--out {args.out} exists and is not a directory (a run directory is expected)")
    if args.config is not None:  # a bad file is refused before JAX is imported
        read_settings_file(args.config)
    system = system_from_args(args)
    settings = train_settings_from_args(args, system)
    result = train(system, settings, args.out, resume=args.resume, progress=not args.no_progress)
    m = result.last_metrics or {}
    print(f"trained {_describe(system)} ({system.mode}) to step {result.step} in {args.out}"
          + (f": loss {m['loss']:.6g} (pde {m['loss_pde']:.6g}, bc {m['loss_bc']:.6g}, w_bc {m['w_bc']:.4g}); "
             f"per point: HJB residual {m['residual_mean']:.4g} value units/s, boundary error "
             f"{m['boundary_error_mean']:.4g} value units; horizon reached {m['horizon']:.4g} of "
             f"{system.t_max:g} s" if m else ""))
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
    _print_json({"out": str(path), "system": system_to_dict(system), "resolution": list(gt.shape),
                 "accuracy": gt.accuracy, "grid_brt_fraction": gt.brt_fraction,
                 "solve_seconds": round(gt.solve_seconds, 3)})


def _add_compare_parser(sub):
    p = sub.add_parser("compare", help="IoU / false-safe metrics of a learned tube against a grid ground truth",
                       description="Evaluate the checkpoint at t = T on the ground-truth grid and print JSON "
                                   "metrics; the system comes from the ground-truth file.")
    p.add_argument("--checkpoint", required=True, metavar="PATH", type=_checkpoint, help=CHECKPOINT_HELP)
    p.add_argument("--ground-truth", required=True, metavar="FILE.npz", help="npz written by 'ground-truth'")
    p.add_argument("--system", default=None, metavar="NAME|MODULE:CLASS",
                   help="optional: must be the system of the ground-truth file and of the checkpoint")
    p.add_argument("--mode", default=None, choices=MODES,
                   help="optional: must be the mode of the ground-truth file and of the checkpoint")
    p.add_argument("--angle-alpha-factor", type=float, default=None, metavar="A",
                   help="angle normalisation of the network (1.0 for the 'poor' Dubins model); default: "
                        "the checkpoint's settings, else the system's")
    p.add_argument("--chunk-size", type=int, default=65536, help="states per compiled batch")
    _add_trust_argument(p)
    p.set_defaults(run=_run_compare)


def _run_compare(args):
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
    value = _load_model(args.checkpoint, _checked(system, None), normalisation_from_args(args, system))
    metrics = compare(value, gt, chunk_size=args.chunk_size, source=f"--ground-truth {args.ground_truth}")
    model = getattr(value, "model", None)
    if path.is_dir():  # a short curriculum explains a poor match: say so
        from reachjax.training.deepreach import trained_horizon

        reached = trained_horizon(path)
        if reached is not None and reached < system.t_max - 1e-6:
            metrics["note"] = (f"the run trained up to a horizon of {reached:.4g} s only, short of the ground "
                               f"truth's T = {system.t_max:g} s (train more steps than pretrain_iters + counter_end)")
            print(f"warning: {metrics['note']}", file=sys.stderr)
    _print_json({"checkpoint": str(args.checkpoint), "ground_truth": str(args.ground_truth),
                 "system": system_to_dict(value.system),
                 "normalisation": None if model is None else model.normalisation.to_dict(), **metrics})


# ---------------------------------------------------------------------------- pretrained


def _add_export_parser(sub):
    p = sub.add_parser("export", help="export a certified safety filter (StableHLO + certificate.json)",
                       description="Build the safety filter of a verified network (docs/deploy.md) and write "
                                   "filter.stablehlo, monitor.stablehlo, claims.stablehlo and certificate.json "
                                   "to --out; reachjax/deploy/loader.py runs them without reachjax.")
    add_system_arguments(p)
    p.add_argument("--results", required=True, metavar="RESULTS.json",
                   help="the results.json of `verify` for this checkpoint (or its folder)")
    p.add_argument("--out", required=True, metavar="DIR", help="artifact folder (created)")
    p.add_argument("--filter-mode", default="switch", choices=("switch", "qp"),
                   help="switch: nominal input inside the set, safety policy near its edge; qp: the closest "
                        "input keeping dV/dt >= -alpha (V - level) (control-affine systems; default switch)")
    p.add_argument("--margin", type=float, default=0.0, help="V units: switch once V - level < margin (default 0)")
    p.add_argument("--alpha", type=_positive_float("--alpha"), default=1.0, help="qp decay rate, 1/s (default 1)")
    p.add_argument("--platforms", default="cpu", help="comma-separated jax.export platforms (default cpu)")
    p.set_defaults(run=_run_export)


def _run_export(args):
    from reachjax.certificates.files import load_verification
    from reachjax.deploy import SafetyFilter, export_filter

    system = checkpoint_system(args)
    results = load_verification(args.results)
    value = _load_model(args.checkpoint, system, normalisation_from_args(args, system))
    safety_filter = SafetyFilter.from_verification(value, results, mode=args.filter_mode, margin=args.margin,
                                                   alpha=args.alpha)
    artifact = export_filter(safety_filter, args.out, platforms=tuple(args.platforms.split(",")),
                             extra={"results": str(args.results), **checkpoint_provenance(args.checkpoint)})
    _print_json({"out": str(artifact.directory), "certificate": artifact.certificate["certificate"],
                 "modules": artifact.certificate["modules"]})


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
    name = None if err.errno is None else errno.errorcode.get(err.errno)
    code = f" ({name})" if name else ""
    return f"{what}{where}{code}".replace("\n", " ")


class _Parser(argparse.ArgumentParser):
    """An ``ArgumentParser`` whose errors are one ``error:`` line (exit status 2), no usage dump."""

    def error(self, message):
        self.exit(2, f"error: {self.prog}: {message} (see {self.prog} --help)\n".replace("\n", " ").rstrip() + "\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="python -m reachjax",
        description="Neural Hamilton-Jacobi reachability with scenario/conformal guarantees.")
    from reachjax import __version__

    parser.add_argument("--version", action="version", version=f"reachjax {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND", parser_class=_Parser)
    for add in (_add_rollout_parser, _add_certify_parser, _add_verify_parser, _add_train_parser,
                _add_ground_truth_parser, _add_compare_parser, _add_pretrained_parser, _add_export_parser):
        add(sub)
    return parser


def _training_diverged() -> tuple[type[BaseException], ...]:
    """``(reachjax.training.runner.TrainingDiverged,)`` once a command has imported it, else ``()``
    (evaluated when an exception is matched, so that parsing imports no JAX)."""
    runner = sys.modules.get("reachjax.training.runner")
    return (runner.TrainingDiverged,) if runner is not None else ()


def _consent(args):
    """Import paths that files record are imported with ``--trust-run``, or when ``--system``
    gives the same path (``reachjax.systems.allow_recorded_imports``)."""
    import contextlib

    spec = getattr(args, "system", None)
    trust, paths = bool(getattr(args, "trust_run", False)), (spec,) if spec and ":" in spec else ()
    if not (trust or paths):
        return contextlib.nullcontext()  # the default; imports no JAX
    from reachjax.systems.registry import allow_recorded_imports

    return allow_recorded_imports(trust=trust, paths=paths)


class _StderrHandler(logging.Handler):
    """The library's warnings as ``warning: ...`` lines on the current ``sys.stderr``."""

    def emit(self, record: logging.LogRecord) -> None:
        print(f"{record.levelname.lower()}: {record.getMessage()}", file=sys.stderr)


def _log_to_stderr() -> None:
    logger = logging.getLogger("reachjax")
    if not any(isinstance(h, _StderrHandler) for h in logger.handlers):
        logger.addHandler(_StderrHandler(logging.WARNING))


def main(argv=None) -> int:
    """Run one command; returns the exit status (0 ok, 1 training diverged, 2 user error)."""
    _log_to_stderr()
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        check_system_arguments(args)
        with _consent(args):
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
