"""``verify``: certify a learned tube and recover the safe set (its options, their checks, the
rollouts it plans, ``--resume`` and ``--force`` into ``--out``).

Each option of ``verify`` is one line of ``VERIFY_OPTIONS`` (after the shared ``--system``,
``--mode``, ``--angle-alpha-factor``, ``--checkpoint`` and ``--trust-run``)."""

from __future__ import annotations

import dataclasses
import json
import math
import sys
from pathlib import Path

from reachjax.cli.checkpoints import checkpoint_provenance, load_model
from reachjax.cli.options import (
    FALSIFY_METHODS,
    FINAL_CERTIFICATES,
    add_options,
    add_system_arguments,
    count_arg,
    devices_arg,
    option,
    positive_float,
    print_json,
    tube_times_arg,
)
from reachjax.cli.systems import checkpoint_system, normalisation_from_args

#: Rollouts a single ``verify`` plans at most without ``--force`` (the paper's N is 3.7e6).
MAX_ROLLOUTS = 100_000_000
#: ``verify``'s iterative rounds without ``--iterative-rounds``; reduced (down to none) where
#: their rollouts would exceed both ``ITERATIVE_BOUND_FACTOR * --n`` and ``ITERATIVE_BOUND_FLOOR``.
DEFAULT_ITERATIVE_ROUNDS = 5
ITERATIVE_BOUND_FACTOR = 10
ITERATIVE_BOUND_FLOOR = 100_000

#: ``verify``'s own options, in the order ``--help`` lists them: one line each.
VERIFY_OPTIONS = (
    option("--n", type=count_arg("--n"), required=True, help="rollouts from the learned set (200000 or 2e5)"),
    option("--epsilon", type=float, required=True, help="target epsilon in (0, 1)"),
    option("--beta", type=float, required=True, help="confidence parameter in (0, 1)"),
    option("--out", required=True, metavar="DIR", help="output directory"),
    option("--seed", type=int, default=0, help="random seed (default 0)"),
    option("--volume-samples", type=count_arg("--volume-samples"), default=200_000,
           help="uniform test-box samples for volumes (default 200000; paper 1e6)"),
    option("--selection", choices=FINAL_CERTIFICATES, default="auto",
           help="valid final certificate after the sweep (default auto: at beta <= 1e-6 the "
                "larger of a sequence test and Bonferroni at beta/2 each; else adaptive_sequence "
                "with n >= 4 min_samples(epsilon, beta), else fixed_sequence)"),
    option("--iterative-rounds", type=int, default=None,
           help="rounds of the ICRA 2023 baseline, each of iterative_sample_size(epsilon, beta) "
                f"rollouts; 0 skips it (default {DEFAULT_ITERATIVE_ROUNDS}, fewer where they would plan "
                f"more than {ITERATIVE_BOUND_FACTOR} times --n and {ITERATIVE_BOUND_FLOOR:,} rollouts: "
                "verify says so)"),
    option("--iterative-min-volume", type=float, default=1e-3,
           help="draw no iterative round from a level set below this fraction of the test box (it could "
                "certify at most that volume; default 0.001; 0 draws every round, docs/method.md)"),
    option("--dt", type=float, default=0.0025, help="Euler step (default 0.0025)"),
    option("--chunk-size", type=int, default=1024, help="trajectories per batch"),
    option("--no-early-exit", action="store_true",
           help="integrate every rollout to the horizon (default: retire decided ones; same flags)"),
    option("--no-figures", action="store_true", help="save results only, draw no figures"),
    option("--resume", action="store_true",
           help="continue an interrupted run in --out (its saved rollouts are reused)"),
    option("--save-every", type=int, default=4096, metavar="N",
           help="rollouts per saved block of an interruptible run (default 4096)"),
    option("--force", action="store_true",
           help="replace the results in a non-empty --out; also allows --n above "
                f"{MAX_ROLLOUTS:,} and work beyond the limits of reachjax.util.limits"),
    option("--falsify-budget", type=int, default=0, metavar="N",
           help="after the certificate, search the learned set for counterexamples with N more "
                "rollouts (reachjax.search.falsifier; default 0: no search)"),
    option("--falsify-method", choices=FALSIFY_METHODS, default="gradient",
           help="search method of --falsify-budget (default gradient)"),
    option("--disturbance", choices=("learned", "sampled", "adversarial"), default="learned",
           help="who plays the disturbance in every rollout (docs/method.md §9): learned (default, the "
                "value's own d*), sampled (uniform in the box, redrawn every Euler step, on the seed's "
                "disturbance stream) or adversarial (a per-state search of a disturbance signal); recorded "
                "in results.json and the guarantee"),
    option("--devices", default=None, type=devices_arg, metavar="N|all",
           help="run the value passes and rollouts on the first N devices or on all devices of all "
                "processes (default: the default device); the results do not depend on it"),
    option("--distributed", action="store_true",
           help="join a jax.distributed run first (SLURM / Open MPI detected, or REACHJAX_COORDINATOR, "
                "REACHJAX_NUM_PROCESSES, REACHJAX_PROCESS_ID); implies --devices all; process 0 writes"),
    option("--distributed-timeout", type=positive_float("--distributed-timeout"), default=300.0, metavar="S",
           help="seconds a process other than 0 waits for the coordinator (default 300)"),
    option("--times", type=tube_times_arg, default=None, metavar="T_MIN:T|T1,T2,...",
           help="certify the whole tube instead of the final slice: T_MIN:T one certificate over "
                "(time-to-go, state) pairs, the time-to-go uniform over the Euler grid of [T_MIN, T]; "
                "T1,T2,... one certificate per time-to-go at beta/m each (Bonferroni); --n rollouts per "
                "certificate, no iterative baseline (docs/method.md)"),
    option("--no-progress", action="store_true", help="hide progress bars"),
)


def add_verify_parser(sub) -> None:
    """The ``verify`` sub-command: the system options, then ``VERIFY_OPTIONS``."""
    p = sub.add_parser("verify", help="certify a learned tube and recover the safe set",
                       description="Sample N states from the learned safe set, roll them out, "
                                   "and certify (robust scenario / conformal, docs/method.md §5-6); writes "
                                   "DIR/results.json and Figs. 1-3.")
    add_system_arguments(p)
    add_options(p, VERIFY_OPTIONS)
    p.set_defaults(run=run_verify)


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
    if not (math.isfinite(args.iterative_min_volume) and 0 <= args.iterative_min_volume < 1):
        raise ValueError(f"--iterative-min-volume must be a fraction of the test box in [0, 1); "
                         f"got {args.iterative_min_volume!r}")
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


def run_verify(args) -> None:
    """Run ``verify``: the certificate, ``results.json``, the figures; prints a JSON summary."""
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
                              iterative_rounds=plan.rounds, iterative_min_volume=args.iterative_min_volume,
                              early_exit=not args.no_early_exit)
    falsify = (FalsifySettings(budget=args.falsify_budget, method=args.falsify_method, seed=args.seed)
               if args.falsify_budget else None)
    planned = plan.total
    check_volume_samples(settings.volume_samples, force=args.force)
    rollout_settings = RolloutSettings(dt=args.dt, chunk_size=args.chunk_size)
    system = checkpoint_system(args)  # a contradicting flag is refused before --out is made
    from reachjax.simulate.engine import Engine

    engine = Engine.on(args.devices)
    if not engine.writes:  # another process of a distributed run: compute, write nothing
        policy = load_model(args.checkpoint, system, normalisation_from_args(args, system))
        verify(policy, settings, rollout_settings=rollout_settings, progress=False, falsify=falsify,
               cache_dir=Path(args.out) / ".rollouts", cache_block=args.save_every, engine=engine,
               disturbance=args.disturbance, times=times)
        return
    out = check_output_dir(args.out, resume=args.resume, force=args.force)
    policy = load_model(args.checkpoint, system, normalisation_from_args(args, system))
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
    print_json({"guarantee": results.guarantee(), "learned_volume": results.learned_volume.to_json(),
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
