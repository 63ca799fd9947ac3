"""The verification pipeline: learned-set volume, rollouts from the set, certificates.

Wires ``value`` + ``rollout`` (JAX) to ``procedures`` and ``certificates`` (float64,
host). The set ``S_delta`` comes from the *set* value function and the violations
from rollouts of the *policy* value function; they coincide unless the set was
outlier-adjusted (docs/method.md §7), where the policy stays the original one.

Randomness: every batch of test-box samples is drawn with
``fold_in(stream_key(seed, stream), batch_index)`` (``reachjax.util.streams``), so results
depend only on the seed and the settings.
"""

from __future__ import annotations

import dataclasses
import functools
import time
from collections.abc import Callable

import numpy as np

from reachjax.certificates import scenario as certificates
from reachjax.certificates.iterative import iterative_baseline
from reachjax.certificates.procedures import FINAL_CERTIFICATES, Samples, Sweep, certify, largest_volume_at, level_sweep
from reachjax.certificates.results import Certificate, LearnedSet, SweepRow, Verification, Volume
from reachjax.certificates.volumes import volume_of
from reachjax.modes import Mode
from reachjax.search.falsifier import Falsification, FalsifySettings
from reachjax.search.falsifier import falsify as run_falsifier
from reachjax.simulate.cache import RolloutCache
from reachjax.simulate.engine import Engine
from reachjax.simulate.rollouts import RolloutSettings
from reachjax.simulate.sampling import SetSampler
from reachjax.types import PathLike
from reachjax.util.provenance import provenance_of
from reachjax.util.safe_load import validate_states
from reachjax.util.streams import Stream, stream_key
from reachjax.value.base import Value, as_value, same_problem

#: Independent random streams of one verification run (``reachjax.util.streams.Stream``).
STREAM_VOLUME, STREAM_SAMPLES, STREAM_RECERTIFY, STREAM_ITERATIVE = (
    Stream.VOLUME, Stream.SAMPLES, Stream.RECERTIFY, Stream.ITERATIVE)
#: Valid procedures run side by side on the same samples as diagnostics (``Verification.diagnostics``).
#: ``verify``'s early-exit pool halves at the tail down to ``chunk_size / TAIL_SLOTS_DIVISOR`` slots.
TAIL_SLOTS_DIVISOR = 16
DIAGNOSTIC_PROCEDURES = ("sequence_or_bonferroni", "fixed_sequence", "adaptive_sequence", "split", "bonferroni")


@dataclasses.dataclass(frozen=True)
class VerifySettings:
    """What to certify and how much to sample.

    Attributes:
        n: rollouts from the learned set ``S_0`` for the sweep.
        epsilon: target bound on the unsafe fraction.
        beta: the certificate holds with confidence ``1 - beta``.
        volume_samples: uniform test-box samples for volumes (paper: 1e6).
        selection: valid final-certificate procedure (``reachjax.certificates.procedures.certify``):
            ``"auto"`` (default, ``procedures.auto_certificate_method``: at ``beta <= 1e-6``
            the larger of a sequence test and Bonferroni at ``beta / 2`` each; otherwise
            ``adaptive_sequence`` when ``n`` is at least 4 times the fewest samples that can
            certify, else ``fixed_sequence``; docs/results.md has the measured power),
            ``"sequence_or_bonferroni"``, ``"fixed_sequence"``, ``"adaptive_sequence"``,
            ``"split"``, ``"bonferroni"``, ``"best_of"`` (the largest of four procedures at
            ``beta / 4`` each) or ``"recertify"`` (``n`` more rollouts).
        iterative_rounds: rounds of the ICRA 2023 baseline (0 disables it), each of
            ``certificates.iterative_sample_size(epsilon, beta)`` rollouts on top of ``n``
            (36,823 at ``epsilon = 1e-3``, ``beta = 1e-16``).
        sample_size_fractions: prefixes of the ``n`` rollouts used for Fig. 2.
        seed: base of every random stream.
        max_draw_factor: rejection-sampling budget, in multiples of the needed draws
            at the learned volume.
        early_exit: roll out with ``reachjax.simulate.early_exit`` (retire each trajectory once its
            flag is decided, pruning by the system's speed bound where one is known, the pool
            halving at the tail down to ``tail_slots``); the flags are identical to full
            rollouts (tested), only faster.
    """

    n: int
    epsilon: float
    beta: float
    volume_samples: int = 200_000
    selection: str = "auto"
    iterative_rounds: int = 5
    sample_size_fractions: tuple[float, ...] = (1 / 16, 1 / 4, 1.0)
    seed: int = 0
    max_draw_factor: float = 20.0
    early_exit: bool = True

    def __post_init__(self):
        for name in ("epsilon", "beta"):
            value = getattr(self, name)
            if not (isinstance(value, float) and 0 < value < 1):
                raise ValueError(f"{name} must be a float in (0, 1); got {name}={value!r}")
        for name in ("n", "volume_samples"):
            value = getattr(self, name)
            if not (isinstance(value, (int, np.integer)) and value >= 1):
                raise ValueError(f"{name} must be a positive integer; got {value!r}")
        if not (isinstance(self.iterative_rounds, (int, np.integer)) and self.iterative_rounds >= 0):
            raise ValueError(f"iterative_rounds must be a non-negative integer; got {self.iterative_rounds!r}")
        if not (isinstance(self.seed, (int, np.integer)) and 0 <= self.seed < 2 ** 63):
            raise ValueError(f"seed must be an integer in [0, 2**63); got {self.seed!r}")
        if not all(0 < f <= 1 for f in self.sample_size_fractions):
            raise ValueError(f"sample_size_fractions must lie in (0, 1]; got {self.sample_size_fractions!r}")
        if self.selection not in FINAL_CERTIFICATES:
            raise ValueError(f"selection must be one of {FINAL_CERTIFICATES}; got {self.selection!r}")


def verify(policy: Value, settings: VerifySettings, *, set_value: Value | None = None,
           rollout_settings: RolloutSettings = RolloutSettings(), progress: bool = True,
           box_rollouts: tuple | None = None, cache_dir: PathLike | None = None, cache_block: int = 4096,
           return_samples: bool = False, falsify: FalsifySettings | None = None,
           provenance: dict | None = None, engine: Engine | None = None) -> Verification:
    """Certify the learned set of ``set_value`` under the rollouts of ``policy``.

    Args:
        policy: the value function (an ``rj.Value``) whose policy drives the rollouts.
        settings: sample sizes, target ``epsilon``, ``beta``, selection procedure.
        set_value: the value function defining ``S_delta``; default ``policy`` (it must
            belong to the same system and mode).
        rollout_settings: Euler step, horizon, chunk size.
        box_rollouts: optional ``(states (m, d), unsafe (m,))``: i.i.d. uniform test-box
            states already rolled out under ``policy`` (e.g. the outlier-adjusted cost
            labels), drawn independently of everything else here *and of* ``set_value``
            (never pass the states a set was fitted on). Those inside ``S_0``, in order,
            are the first of the ``n`` sweep samples; fresh draws fill up the rest. The
            iterative baseline's first (whole-box) round uses the first of them.
        return_samples: keep the sweep's samples on the result (``Verification.samples``),
            saved as ``samples.npz``.
        cache_dir: save the violation flags there in blocks of ``cache_block`` states
            (``RolloutCache``) and reuse those of an interrupted run.
        falsify: also search ``S_delta`` for counterexamples (``reachjax.search.falsifier``) after the
            certificate, on the falsifier's own random stream (never among its samples).
        provenance: entries added to the result's provenance (e.g. the checkpoint's path and hash).
        engine: where the value passes and rollouts run (an ``rj.Engine``): None, the default
            device; ``rj.Engine.on(n)``, the first ``n`` of ``jax.devices()``; ``rj.Engine.on("all")``,
            every device of every ``jax.distributed`` process. The result does not depend on it; its
            provenance's ``served_by`` says what served it.

    Returns:
        a ``Verification``; an empty learned set gives one with nothing certified and
        ``empty_note`` saying why.
    """
    started = time.time()
    if engine is not None and not isinstance(engine, Engine):
        raise TypeError(f"engine must be an rj.Engine (e.g. rj.Engine.on(4) or rj.Engine.on('all')) or None; "
                        f"got {type(engine).__name__}")
    engine = Engine() if engine is None else engine
    run = _Run.start(policy, set_value, settings, rollout_settings, progress, cache_dir, cache_block, engine)
    uniform_values = run.uniform_values = volume_sample_values(run.set_value, settings, run.horizon, engine)
    learned_volume = volume_of(uniform_values, 0.0, run.mode)
    info = {**provenance_of(run.policy), "served_by": engine.describe(), **(provenance or {})}
    if learned_volume.count == 0:
        return _empty(run, settings, rollout_settings, learned_volume, info, started)
    box = _box_rollouts(box_rollouts, run.set_value, run.horizon, engine)
    nonfinite = {"count": 0}  # among the sweep's fresh rollouts (given ones count as flagged)
    values, violations, states, reused = _sweep_samples(box, run.sampler(STREAM_SAMPLES), run.roll, settings,
                                                        run.mode, learned_volume.estimate, nonfinite, return_samples)
    samples = Samples.from_values(values, violations, uniform_values, settings.beta, run.mode)
    sweep = level_sweep(samples)
    options = {"draw_and_rollout_fn": lambda delta, n, r: run.fresh(box, delta, n, STREAM_RECERTIFY)} \
        if settings.selection == "recertify" else {}
    k = int(np.sum(violations))
    result = Verification(
        system=run.system.name, mode=run.mode, settings=_settings_json(settings, rollout_settings, run.horizon),
        learned_volume=learned_volume,
        learned_set=LearnedSet(k, settings.n, float(certificates.scenario_epsilon(k, settings.n, settings.beta)),
                               settings.beta, nonfinite["count"], int(reused)),
        sweep=sweep_rows(sweep, len(uniform_values)),
        certificate=certify(samples, settings.epsilon, settings.selection, **options),
        per_level_selection=largest_volume_at(sweep, samples, settings.epsilon),
        diagnostics={name: certify(samples, settings.epsilon, name) for name in DIAGNOSTIC_PROCEDURES},
        baseline=_baseline(run, box, settings, uniform_values), sample_size_curves=_curves(samples, settings),
        falsification=None, provenance=info, timings={},
        samples=({"states": states, "values": values, "violations": violations, "uniform_values": uniform_values}
                 if return_samples else None))
    if falsify is not None:  # after the certificate, on its own stream: never among its samples
        result = _with_falsification(result, run, falsify, rollout_settings)
    return result.replace(timings={"wall_time_s": time.time() - started})


@dataclasses.dataclass
class _Run:
    """The pieces one verification shares: values, system, horizon, samplers and rollouts."""

    policy: Value
    set_value: Value
    settings: VerifySettings
    horizon: float
    seed: int
    roll: Callable
    engine: Engine
    uniform_values: np.ndarray | None = None

    @property
    def system(self):
        return self.set_value.system

    @property
    def mode(self) -> Mode:
        return self.set_value.system.mode

    @classmethod
    def start(cls, policy, set_value, settings, rollout_settings, progress, cache_dir, cache_block, engine) -> _Run:
        policy = as_value(policy, "policy")
        set_value = policy if set_value is None else as_value(set_value, "set_value")
        same_problem(policy, set_value)
        cache = None if cache_dir is None else RolloutCache(cache_dir, cache_block)
        roll = functools.partial(_rollout_violations, policy, rollout_settings=rollout_settings, progress=progress,
                                 early_exit=settings.early_exit, cache=cache, engine=engine,
                                 policy_id="" if cache is None else policy.fingerprint())
        return cls(policy, set_value, settings, rollout_settings.resolve_horizon(set_value.system.t_max),
                   settings.seed, roll, engine)

    def sampler(self, stream: Stream, *sub: int) -> SetSampler:
        return SetSampler(self.set_value, stream_key(self.seed, stream, *sub), self.horizon, engine=self.engine)

    def fresh(self, box, delta: float, n: int, stream: Stream, *sub: int):
        """``(values, violations)`` of ``n`` fresh draws from ``S_delta`` on ``stream`` (branched by
        ``sub``), rolled out."""
        if box is not None and stream == STREAM_ITERATIVE and np.isinf(delta) and len(box[0]) >= n:
            return box[0][:n], box[1][:n]  # whole-box round: the given uniform rollouts
        volume = float(np.mean(self.mode.in_safe_set(self.uniform_values, delta)))
        x, v = self.sampler(stream, *sub).inside(delta, n, _draw_budget(self.settings, n, volume))
        return v, self.roll(x)


def _settings_json(settings: VerifySettings, rollout_settings: RolloutSettings, horizon: float) -> dict:
    return {**dataclasses.asdict(settings), "dt": rollout_settings.dt, "horizon": horizon,
            "chunk_size": rollout_settings.chunk_size}


def _baseline(run: _Run, box, settings: VerifySettings, uniform_values):
    if settings.iterative_rounds == 0:
        return None
    return iterative_baseline(lambda delta, n, r: run.fresh(box, delta, n, STREAM_ITERATIVE, r), run.mode,
                              settings.epsilon, settings.beta, rounds=settings.iterative_rounds,
                              uniform_values=uniform_values)


def _empty(run, settings, rollout_settings, learned_volume: Volume, info, started) -> Verification:
    note = (f"the learned set ({run.mode.set_name()}) holds none of {learned_volume.total:,} uniform test-box "
            f"samples: estimated volume 0 ({learned_volume.confidence:.0%} upper bound {learned_volume.high:.3g}); "
            "nothing can be sampled from it or certified")
    nothing = Certificate.nothing(settings.selection, settings.beta, learned_volume.total, note=note)
    return Verification(run.system.name, run.mode, _settings_json(settings, rollout_settings, run.horizon),
                        learned_volume, None, (), nothing, None, {}, None, {}, None, info,
                        {"wall_time_s": time.time() - started}, empty_note=note)


def _rollout_violations(policy, states, rollout_settings, progress, early_exit=False, nonfinite=None,
                        cache: RolloutCache | None = None, policy_id: str = "", engine: Engine | None = None):
    """``(n,)`` violation flags of rollouts under ``policy`` (full or early-exit: same flags) on
    ``engine``; the count of non-finite trajectories is added to ``nonfinite["count"]`` when given."""
    engine = Engine() if engine is None else engine
    def compute(x, progress=progress):
        if early_exit:
            out = engine.early_exit_rollout(policy, x, rollout_settings,
                                            prune_unreachable=policy.system.has_target_bound, values=False,
                                            progress=progress, min_slots=tail_slots(rollout_settings))
        else:
            out = engine.rollout(policy, x, rollout_settings, progress=progress)
        return out.unsafe, out.nonfinite

    if cache is None:
        unsafe, bad = compute(states)
    else:
        key = f"{policy_id}|{dataclasses.asdict(rollout_settings)}|early_exit={early_exit}"
        unsafe, bad = cache.flags(lambda x: compute(x, progress=False), key, np.asarray(states), progress)
    if nonfinite is not None:
        nonfinite["count"] += int(bad.sum())
    return unsafe


def tail_slots(rollout_settings: RolloutSettings) -> int:
    """The smallest pool ``verify``'s early-exit rollouts shrink to at the tail (``min_slots``):
    ``chunk_size / 16`` (at least 1), so a few slow trajectories do not hold a full batch."""
    return max(rollout_settings.chunk_size // TAIL_SLOTS_DIVISOR, 1)


def _box_rollouts(box_rollouts, set_value, horizon, engine: Engine):
    """``(values, unsafe, states)`` of the given uniform rollouts (values under the set), or None."""
    if box_rollouts is None:
        return None
    try:
        states, unsafe = box_rollouts
    except (TypeError, ValueError):
        raise ValueError("box_rollouts must be a pair (states (m, d), unsafe (m,))") from None
    system = set_value.system
    states = validate_states(states, system.state_dim, "box_rollouts states")
    outside = ~system.in_test_box(states)
    if outside.any():
        raise ValueError(f"box_rollouts states must lie in the test box of {system.name} (they are uniform test-box "
                         f"draws); {int(outside.sum())} of {len(states)} lie outside (first row "
                         f"{int(np.flatnonzero(outside)[0])})")
    unsafe = np.asarray(unsafe)
    if unsafe.shape != (states.shape[0],) or unsafe.dtype != bool:
        raise ValueError(f"box_rollouts unsafe flags must be a bool array of shape "
                         f"({states.shape[0]},); got {unsafe.dtype} {unsafe.shape}")
    return np.asarray(engine.values(set_value, horizon, states)), unsafe, states


def _draw_budget(settings, n, volume):
    """Uniform draws allowed to collect ``n`` samples of a set of estimated ``volume``."""
    return int(settings.max_draw_factor * n / max(volume, 1.0 / settings.volume_samples)) + 1


def sweep_rows(sweep: Sweep, num_uniform: int | None = None, confidence: float = 0.95) -> tuple[SweepRow, ...]:
    """One ``SweepRow`` per level of a ``procedures.level_sweep``; with ``num_uniform`` (the
    uniform samples behind the volumes) also the exact two-sided volume interval at ``confidence``."""
    rows = [SweepRow(float(lv), int(k), int(n), float(e), float(v))
            for lv, k, n, e, v in zip(sweep.level, sweep.k, sweep.n, sweep.epsilon, sweep.volume, strict=True)]
    if num_uniform and rows:
        counts = np.rint(np.asarray(sweep.volume) * num_uniform).astype(np.int64)
        low, high = certificates.clopper_pearson_interval(counts, num_uniform, confidence)
        rows = [dataclasses.replace(row, volume_low=float(lo), volume_high=float(hi))
                for row, lo, hi in zip(rows, np.atleast_1d(low), np.atleast_1d(high), strict=True)]
    return tuple(rows)


def volume_sample_values(value: Value, settings: VerifySettings, horizon: float,
                         engine: Engine | None = None) -> np.ndarray:
    """``(volume_samples,)`` learned values at the uniform test-box states ``verify`` measures
    volumes with: the same states for every value function at one seed, so the volumes of two
    tubes can be compared point by point (``volumes.paired_volume_difference``)."""
    sampler = SetSampler(value, stream_key(settings.seed, STREAM_VOLUME), horizon, engine=engine)
    return sampler.values(settings.volume_samples)


def _curves(samples: Samples, settings: VerifySettings) -> dict:
    """Fig. 2 data: the level sweep of each prefix ``sample_size_fractions`` of the samples."""
    curves = {}
    for fraction in settings.sample_size_fractions:
        m = max(1, int(round(fraction * settings.n)))  # noqa: RUF046 (round of a numpy<2 or jax scalar is not an int)
        part = samples.part(0, m)
        curve = level_sweep(part)
        best = largest_volume_at(curve, part, settings.epsilon)
        curves[str(m)] = {"volume": curve.volume.tolist(), "epsilon": curve.epsilon.tolist(),
                          "best_volume": None if best is None else best.volume.estimate}
    return curves


def _with_falsification(result: Verification, run: _Run, falsify: FalsifySettings, rollout_settings) -> Verification:
    found = run_falsifier(run.policy, falsify, set_value=run.set_value, rollout_settings=rollout_settings,
                          engine=run.engine)
    cert, learned = result.certificate, result.learned_set
    assert learned is not None  # every verification records its learned set
    section = falsification_section(found, cert.level if cert.certified else None, learned.k, learned.n)
    return result.replace(falsification=section, counterexamples=found)


def falsification_section(found: Falsification, certified_level: float | None, k: int, n: int) -> dict:
    """The ``falsification`` section: ``found.summary`` with the uniform rate of the sweep's
    ``k`` violations in ``n`` i.i.d. samples of ``S_0`` and the falsifier's rate over it."""
    out = found.summary(certified_level)
    out["uniform_per_1000_rollouts"] = 1000.0 * k / n
    out["ratio_to_uniform"] = out["per_1000_rollouts"] / out["uniform_per_1000_rollouts"] if k else None
    if certified_level is None:
        out["in_certified_set"] = 0  # nothing certified: the certified set is empty
    return out


def _sweep_samples(box, sampler, roll, settings, mode, learned_volume, nonfinite, keep_states):
    """The N sweep samples in draw order: the given uniform rollouts inside ``S_0`` first,
    fresh draws from ``S_0`` after; ``(values, violations, states or None, reused)``."""
    values, violations = np.zeros((0,), np.float32), np.zeros((0,), bool)
    states = []
    if box is not None:  # the given uniform rollouts that fall inside S_0 come first
        first = np.flatnonzero(mode.in_safe_set(box[0], 0.0))[:settings.n]
        values, violations = box[0][first], box[1][first]
        states.append(box[2][first])
    reused = values.size
    if reused < settings.n:  # fresh draws from S_0 fill up the rest
        need = settings.n - reused
        fresh_states, fresh_values = sampler.inside(0.0, need, _draw_budget(settings, need, learned_volume))
        fresh = roll(fresh_states, nonfinite=nonfinite)
        values = np.concatenate([values, fresh_values])
        violations = np.concatenate([violations, np.asarray(fresh, bool)])
        states.append(fresh_states)
    return values, violations, (np.concatenate(states) if keep_states else None), reused
