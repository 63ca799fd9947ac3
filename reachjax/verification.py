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
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from reachjax.certificates import scenario as certificates
from reachjax.certificates.iterative import iterative_baseline
from reachjax.certificates.procedures import (
    FINAL_CERTIFICATES,
    Samples,
    Sweep,
    largest_volume_at,
    level_sweep,
    select_certificate,
)
from reachjax.certificates.results import (
    TUBE_FORMS,
    Certificate,
    LearnedSet,
    SettingsRecord,
    SweepRow,
    TubeCertificate,
    TubeSlice,
    Verification,
    Volume,
)
from reachjax.certificates.volumes import rejection_sample, volume_of
from reachjax.modes import Mode
from reachjax.search.adversary import Adversarial, adversarial_rollout, resolve_disturbance
from reachjax.search.falsifier import Falsification, FalsifySettings
from reachjax.search.falsifier import falsify as run_falsifier
from reachjax.simulate.cache import RolloutCache
from reachjax.simulate.disturbance import DisturbanceModel, LearnedDisturbance, PolicyDisturbance, effective
from reachjax.simulate.engine import Engine
from reachjax.simulate.rollouts import RolloutSettings, time_to_go_schedule
from reachjax.simulate.sampling import SetSampler
from reachjax.types import PathLike
from reachjax.util.presets import check_preset, check_study
from reachjax.util.provenance import provenance_of
from reachjax.util.safe_load import validate_states
from reachjax.util.streams import Stream, stream_key
from reachjax.value.base import Value, as_value, same_problem

#: Independent random streams of one verification run (``reachjax.util.streams.Stream``).
STREAM_VOLUME, STREAM_SAMPLES, STREAM_RECERTIFY, STREAM_ITERATIVE = (
    Stream.VOLUME, Stream.SAMPLES, Stream.RECERTIFY, Stream.ITERATIVE)
#: The ``quick`` preset's target and confidence (``VerifySettings.quick``).
QUICK_EPSILON, QUICK_BETA = 1e-3, 1e-16
#: ``quick`` rollouts from the learned set per study, each sized so that its whole study fits 30
#: minutes on 2 CPU cores (docs/results.md). Multivehicle: the original tube's samples are the
#: labels inside S_0, so its n needs no rollouts beyond the labels; the smaller networks roll out
#: faster and get larger n.
QUICK_N = {"multivehicle": 60_000, "dubins3d": 1_000_000, "rocket_landing": 200_000, "rocket_landing_nogo": 150_000}
#: ``paper-eps``: the paper's epsilon 1e-4 at beta 1e-16 with n = 1,000,000 rollouts from the
#: learned set (up to k = 29 violations can still certify epsilon; n = 600,000 would allow 8).
PAPER_EPS_EPSILON, PAPER_EPS_BETA, PAPER_EPS_N = 1e-4, 1e-16, 1_000_000
#: The presets' cap on iterative rounds: the method repeats until a round of fresh samples is clean
#: (ICRA 2023), each round moving the level past the worst violator of the one before.
ITERATIVE_ROUNDS = 10
_LEARNED = LearnedDisturbance()
#: ``verify``'s early-exit pool halves at the tail down to ``chunk_size / TAIL_SLOTS_DIVISOR`` slots.
TAIL_SLOTS_DIVISOR = 16
#: Valid procedures run side by side on the same samples as diagnostics (``Verification.diagnostics``).
DIAGNOSTIC_PROCEDURES = ("sequence_or_bonferroni", "fixed_sequence", "adaptive_sequence", "split", "bonferroni")


@dataclasses.dataclass(frozen=True)
class VerifySettings:
    """What to certify and how much to sample.

    Attributes:
        n: rollouts from the learned set ``S_0`` for the sweep.
        epsilon: target bound on the unsafe fraction.
        beta: the certificate holds with confidence ``1 - beta``.
        volume_samples: uniform test-box samples for volumes (paper: 1e6).
        selection: valid final-certificate procedure (``reachjax.certificates.procedures.select_certificate``):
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
        iterative_min_volume: the iterative baseline draws no round from a level set whose
            estimated volume (on the ``volume_samples``) is below this fraction of the test box
            (``certificates.iterative.iterative_baseline``'s ``min_volume``): it could certify
            at most that volume, and its ``n`` rejection draws would take ``n / volume``
            uniform draws; 0 draws every round.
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
    iterative_min_volume: float = 1e-3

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
        if not (isinstance(self.iterative_min_volume, (int, float)) and 0 <= self.iterative_min_volume < 1):
            raise ValueError(f"iterative_min_volume must be a number in [0, 1); got {self.iterative_min_volume!r}")
        if not (isinstance(self.seed, (int, np.integer)) and 0 <= self.seed < 2 ** 63):
            raise ValueError(f"seed must be an integer in [0, 2**63); got {self.seed!r}")
        if not all(0 < f <= 1 for f in self.sample_size_fractions):
            raise ValueError(f"sample_size_fractions must lie in (0, 1]; got {self.sample_size_fractions!r}")
        if self.selection not in FINAL_CERTIFICATES:
            raise ValueError(f"selection must be one of {FINAL_CERTIFICATES}; got {self.selection!r}")

    @classmethod
    def smoke(cls, **overrides: Any) -> VerifySettings:
        """The ``"smoke"`` study preset: 200 rollouts at epsilon 0.1, beta 0.01 (seconds)."""
        return cls(**{**dict(n=200, epsilon=0.1, beta=0.01, volume_samples=4096, iterative_rounds=1,
                             sample_size_fractions=(0.5, 1.0)), **overrides})

    @classmethod
    def quick(cls, study: str, **overrides: Any) -> VerifySettings:
        """The ``"quick"`` study preset of ``study`` (a key of ``QUICK_N``): epsilon 1e-3 at beta
        1e-16 (``QUICK_EPSILON``, ``QUICK_BETA``) with the study's ``n``, sized so that its whole
        study fits 30 minutes on two CPU cores."""
        check_study(study, QUICK_N)
        return cls(**{**dict(n=QUICK_N[study], epsilon=QUICK_EPSILON, beta=QUICK_BETA, volume_samples=200_000,
                             iterative_rounds=ITERATIVE_ROUNDS), **overrides})

    @classmethod
    def paper(cls, **overrides: Any) -> VerifySettings:
        """The ``"paper"`` study preset: the paper's n = 3,684,118 at epsilon 1e-4, beta 1e-16 (GPU scale)."""
        return cls(**{**dict(n=3_684_118, epsilon=1e-4, beta=1e-16, volume_samples=1_000_000,
                             iterative_rounds=ITERATIVE_ROUNDS), **overrides})

    @classmethod
    def paper_eps(cls, **overrides: Any) -> VerifySettings:
        """The ``"paper-eps"`` study preset: the paper's epsilon and beta with n = ``PAPER_EPS_N`` on a CPU."""
        return cls(**{**dict(n=PAPER_EPS_N, epsilon=PAPER_EPS_EPSILON, beta=PAPER_EPS_BETA, volume_samples=1_000_000,
                             iterative_rounds=ITERATIVE_ROUNDS, early_exit=True), **overrides})

    @classmethod
    def preset(cls, name: str, study: str, **overrides: Any) -> VerifySettings:
        """The study preset ``name`` (``STUDY_PRESETS``) of ``study`` (a key of ``QUICK_N``, which
        sizes ``"quick"``), with ``overrides``."""
        check_study(study, QUICK_N)
        check_preset(name)
        if name == "quick":
            return cls.quick(study, **overrides)
        return {"smoke": cls.smoke, "paper": cls.paper, "paper-eps": cls.paper_eps}[name](**overrides)

    @classmethod
    def from_record(cls, record: Mapping[str, Any]) -> VerifySettings:
        """The settings a ``Verification.settings`` record (or its JSON) was made with: its entries
        named after fields (a field it lacks takes its default; the other entries are ignored)."""
        if not isinstance(record, Mapping):
            raise TypeError(f"record must be a SettingsRecord or a mapping (Verification.settings); "
                            f"got {type(record).__name__}")
        values = {f.name: record[f.name] for f in dataclasses.fields(cls) if f.name in record}
        if "sample_size_fractions" in values:
            values["sample_size_fractions"] = tuple(values["sample_size_fractions"])
        return cls(**values)


def verify(policy: Value, settings: VerifySettings, *, disturbance: Any = "learned", set_value: Value | None = None,
           rollout_settings: RolloutSettings = RolloutSettings(), progress: bool = True,
           box_rollouts: tuple | None = None, cache_dir: PathLike | None = None, cache_block: int = 4096,
           return_samples: bool = False, falsify: FalsifySettings | None = None,
           provenance: dict | None = None, engine: Engine | None = None,
           times: TubeTimes | None = None) -> Verification:
    """Certify the learned set of ``set_value`` under the rollouts of ``policy``.

    Args:
        policy: the value function (an ``rj.Value``) whose policy drives the rollouts.
        settings: sample sizes, target ``epsilon``, ``beta``, selection procedure.
        disturbance: who plays ``d`` in every rollout (docs/method.md §9; recorded in ``settings["disturbance"]``
            and ``guarantee()``): ``"learned"`` (default: the value's own ``d*``); ``"sampled"`` (uniform in
            the box, redrawn every Euler step, on ``Stream.DISTURBANCE`` at ``settings.seed``;
            ``rj.SampledDisturbance(seed, hold_steps)`` holds draws); ``"adversarial"`` or an
            ``rj.AdversarySettings`` (a violation if the learned rollout or the searched signal violates); a
            JAX callable ``d(t, x) -> (disturbance_dim,)``, ``t`` the time-to-go (outside the box: a
            ValueError, never clipped). Without a disturbance every model is ``"learned"``.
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
        times: None (default): the final slice. An ``rj.TubeTimes``: the whole tube, pooled over
            (time-to-go, state) or per slice at ``beta / m`` (``result.tube``; no baseline, falsifier,
            ``box_rollouts`` or ``recertify`` then; docs/method.md, "Whole-tube certificates").

    Returns:
        a ``Verification``; an empty learned set gives one with nothing certified and
        ``empty_note`` saying why.
    """
    started = time.time()
    if engine is not None and not isinstance(engine, Engine):
        raise TypeError(f"engine must be an rj.Engine (e.g. rj.Engine.on(4) or rj.Engine.on('all')) or None; "
                        f"got {type(engine).__name__}")
    engine = Engine() if engine is None else engine
    run = _Run.start(policy, set_value, settings, rollout_settings, progress, cache_dir, cache_block, engine,
                     disturbance)
    info = {**provenance_of(run.policy), "served_by": engine.describe(), **(provenance or {})}
    if times is not None:
        _check_tube_inputs(run)
        return _verify_tube(run, times, settings, rollout_settings, return_samples, started,
                            box_rollouts is None and falsify is None, info)
    return _verify_final_slice(run, settings, rollout_settings, box_rollouts, return_samples, falsify, info, started)


def _verify_final_slice(run: _Run, settings: VerifySettings, rollout_settings: RolloutSettings, box_rollouts,
                        return_samples: bool, falsify: FalsifySettings | None, info: dict, started: float
                        ) -> Verification:
    """``verify`` of the final slice at the horizon (no ``times``)."""
    engine = run.engine
    uniform_values = run.uniform_values = volume_sample_values(run.set_value, settings, run.horizon, engine)
    learned_volume = volume_of(uniform_values, 0.0, run.mode)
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
        system=run.system.name, mode=run.mode, settings=run.settings_json(rollout_settings),
        learned_volume=learned_volume,
        learned_set=LearnedSet(k, settings.n, float(certificates.scenario_epsilon(k, settings.n, settings.beta)),
                               settings.beta, nonfinite["count"], int(reused)),
        sweep=sweep_rows(sweep, len(uniform_values)),
        certificate=select_certificate(samples, settings.epsilon, settings.selection, **options),
        per_level_selection=largest_volume_at(sweep, samples, settings.epsilon),
        diagnostics={name: select_certificate(samples, settings.epsilon, name) for name in DIAGNOSTIC_PROCEDURES},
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
    disturbance: DisturbanceModel = _LEARNED
    disturbance_record: dict | None = None
    uniform_values: np.ndarray | None = None

    @property
    def system(self):
        return self.set_value.system

    @property
    def mode(self) -> Mode:
        return self.set_value.system.mode

    @classmethod
    def start(cls, policy, set_value, settings, rollout_settings, progress, cache_dir, cache_block, engine,
              disturbance="learned") -> _Run:
        policy = as_value(policy, "policy")
        set_value = policy if set_value is None else as_value(set_value, "set_value")
        same_problem(policy, set_value)
        horizon = rollout_settings.resolve_horizon(set_value.system.t_max)
        requested = resolve_disturbance(disturbance, settings.seed)
        model = effective(requested, policy.system)
        model.check(policy.system, horizon)
        cache = None if cache_dir is None else RolloutCache(cache_dir, cache_block)
        roll = functools.partial(_rollout_violations, policy, rollout_settings=rollout_settings, progress=progress,
                                 early_exit=settings.early_exit, cache=cache, engine=engine,
                                 policy_id="" if cache is None else policy.fingerprint(), disturbance=model)
        return cls(policy, set_value, settings, horizon, settings.seed, roll, engine, model,
                   disturbance_record(requested, model))

    def settings_json(self, rollout_settings: RolloutSettings) -> SettingsRecord:
        return _settings_json(self.settings, rollout_settings, self.horizon).with_entries(
            disturbance=self.disturbance_record or LearnedDisturbance().describe())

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


def _settings_json(settings: VerifySettings, rollout_settings: RolloutSettings, horizon: float) -> SettingsRecord:
    return SettingsRecord({**dataclasses.asdict(settings), "dt": rollout_settings.dt, "horizon": horizon,
                           "chunk_size": rollout_settings.chunk_size})


def _baseline(run: _Run, box, settings: VerifySettings, uniform_values):
    if settings.iterative_rounds == 0:
        return None
    return iterative_baseline(lambda delta, n, r: run.fresh(box, delta, n, STREAM_ITERATIVE, r), run.mode,
                              settings.epsilon, settings.beta, rounds=settings.iterative_rounds,
                              uniform_values=uniform_values, min_volume=settings.iterative_min_volume)


def _empty(run, settings, rollout_settings, learned_volume: Volume, info, started) -> Verification:
    note = (f"the learned set ({run.mode.set_name()}) holds none of {learned_volume.total:,} uniform test-box "
            f"samples: estimated volume 0 ({learned_volume.confidence:.0%} upper bound {learned_volume.high:.3g}); "
            "nothing can be sampled from it or certified")
    nothing = Certificate.nothing(settings.selection, settings.beta, learned_volume.total, note=note)
    return Verification(run.system.name, run.mode, run.settings_json(rollout_settings),
                        learned_volume, None, (), nothing, None, {}, None, {}, None, info,
                        {"wall_time_s": time.time() - started}, empty_note=note)


def _rollout_violations(policy, states, rollout_settings, progress, early_exit=False, nonfinite=None,
                        cache: RolloutCache | None = None, policy_id: str = "", engine: Engine | None = None,
                        disturbance: DisturbanceModel = _LEARNED, tube: bool = False):
    """``(n,)`` violation flags of rollouts under ``policy`` (full or early-exit: same flags) on
    ``engine`` with ``disturbance`` (adversarial: the learned rollout's flag or the search's);
    the count of non-finite trajectories is added to ``nonfinite["count"]`` when given.
    With ``tube`` each row is ``(state, steps to go j)``: it runs the last ``j`` Euler steps of the
    horizon (early-exit slots starting at step ``K - j``)."""
    engine = Engine() if engine is None else engine
    adversary = disturbance if isinstance(disturbance, Adversarial) else None
    model = None if adversary is not None or disturbance.is_learned else disturbance

    def compute(x, progress=progress):
        if tube:
            out = engine.early_exit_rollout(policy, x[:, :-1], rollout_settings, values=False, progress=progress,
                                            prune_unreachable=early_exit and policy.system.has_target_bound,
                                            steps_to_go=np.rint(x[:, -1]).astype(np.int64), disturbance=model)
        elif early_exit:
            out = engine.early_exit_rollout(policy, x, rollout_settings,
                                            prune_unreachable=policy.system.has_target_bound, values=False,
                                            progress=progress, disturbance=model,
                                            min_slots=tail_slots(rollout_settings))
        else:
            out = engine.rollout(policy, x, rollout_settings, progress=progress, disturbance=model)
        if adversary is None:
            return out.unsafe, out.nonfinite
        found = adversarial_rollout(policy, x, adversary.settings, rollout_settings)
        return out.unsafe | found.unsafe, out.nonfinite

    if cache is None:
        unsafe, bad = compute(states)
    else:
        key = f"{policy_id}|{dataclasses.asdict(rollout_settings)}|early_exit={early_exit}" + ("|tube" if tube else "")
        if not disturbance.is_learned:  # learned: the keys of runs before disturbance models
            key += f"|disturbance={disturbance_cache_key(disturbance)}"
        unsafe, bad = cache.flags(lambda x: compute(x, progress=False), key, np.asarray(states), progress)
    if nonfinite is not None:
        nonfinite["count"] += int(bad.sum())
    return unsafe


def disturbance_record(requested: DisturbanceModel, model: DisturbanceModel) -> dict:
    """``settings["disturbance"]``: the model's ``describe()``, and ``requested`` where the system
    (without a disturbance) reduced it to ``learned``."""
    out = model.describe()
    if requested.name != model.name:
        out = {**out, "requested": requested.name, "requested_settings": requested.describe(),
               "note": "the system has no disturbance: every model reduces to learned"}
    return out


def disturbance_cache_key(model: DisturbanceModel) -> str:
    """What names ``model`` in a rollout cache key (a user's callable: the hash of its code)."""
    if isinstance(model, PolicyDisturbance):
        from reachjax.util.fingerprint import code_fingerprint

        return f"policy:{code_fingerprint(model.fn, 'disturbance')}:{model.tolerance}"
    return repr(sorted(model.describe().items()))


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
                          engine=run.engine, disturbance=run.disturbance)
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


# ---------------------------------------------------------------------------- whole-tube certificates


@dataclasses.dataclass(frozen=True)
class TubeTimes:
    """Which times-to-go a whole-tube certificate covers (``verify(..., times=...)``).

    Build one with ``TubeTimes.pooled(t_min, t_max)`` or ``TubeTimes.per_slice(times)``.

    Attributes:
        form: ``"pooled"``: one certificate over pairs ``(t, x)``, ``t`` uniform over the Euler-grid
            times-to-go ``t_min, t_min + dt, ..., t_max`` (``t_min`` snapped up to a multiple of
            ``dt``) and ``x`` uniform in the test box; ``"per_slice"``: one certificate per listed
            time-to-go, each at ``beta / m`` (Bonferroni over the ``m`` slices).
        times: pooled: ``(t_min,)`` or ``(t_min, t_max)`` (s; ``t_max`` defaults to the rollout
            horizon); per_slice: increasing ``t_1 < ... < t_m`` (s), each a multiple of ``dt``.
    """

    form: str
    times: tuple[float, ...]

    def __post_init__(self):
        if self.form not in TUBE_FORMS:
            raise ValueError(f"form must be one of {TUBE_FORMS}; got {self.form!r}")
        times = tuple(float(t) for t in self.times)
        if not times or not all(np.isfinite(t) and t > 0 for t in times) or np.any(np.diff(times) <= 0):
            raise ValueError(f"times must be increasing positive times-to-go (s); got {self.times!r}")
        if self.form == "pooled" and len(times) > 2:
            raise ValueError(f"pooled times are (t_min,) or (t_min, t_max); got {self.times!r}")
        object.__setattr__(self, "times", times)

    @classmethod
    def pooled(cls, t_min: float, t_max: float | None = None) -> TubeTimes:
        """Pairs ``(t, x)`` with ``t`` uniform over the Euler grid of ``[t_min, t_max]`` (s)."""
        return cls("pooled", (t_min,) if t_max is None else (t_min, t_max))

    @classmethod
    def per_slice(cls, times: Sequence[float] | np.ndarray) -> TubeTimes:
        """One certificate per time-to-go of ``times`` (s), Bonferroni over them."""
        return cls("per_slice", tuple(np.atleast_1d(np.asarray(times, np.float64)).tolist()))


@functools.partial(jax.jit, static_argnums=(4,))
def _draw_pairs(value: Value, key, schedule, first_step, num: int):
    """``num`` uniform ``(steps to go j, state x)`` with ``j`` in ``[lowest, K]`` and ``V(t_j, x)``, where
    ``t_j = schedule[K - j]`` is the time-to-go a rollout of ``j`` steps starts at."""
    k_key, x_key = jax.random.split(key)
    num_steps = schedule.shape[0]
    start = jax.random.randint(k_key, (num,), 0, num_steps - first_step + 1)
    states = value.system.sample_test_box(x_key, num)
    values = jax.vmap(value.value)(schedule[start], states)
    return num_steps - start, states, values


@dataclasses.dataclass(frozen=True)
class _PairDraws:
    """Uniform ``(t, x)`` pairs of a tube in batches ``fold_in(key, i)`` of ``batch``."""

    value: Value
    key: Any
    schedule: np.ndarray
    first_step: int
    batch: int = 8192

    def draw(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """``(rows (batch, d + 1): state then steps to go, values (batch,))``."""
        j, x, v = _draw_pairs(self.value, jax.random.fold_in(self.key, i), jnp.asarray(self.schedule),
                              self.first_step, self.batch)
        return np.concatenate([np.asarray(x), np.asarray(j, np.float32)[:, None]], axis=1), np.asarray(v)

    def values(self, num: int) -> np.ndarray:
        return np.concatenate([self.draw(i)[1] for i in range(-(-num // self.batch))])[:num]

    def inside(self, mode: Mode, num: int, max_draws: int) -> tuple[np.ndarray, np.ndarray]:
        cache: dict = {}

        def sample(i, size):
            rows, cache["v"] = self.draw(i)
            cache["v"] = cache["v"][:size]
            return rows[:size]

        got = rejection_sample(sample, lambda rows: cache["v"], 0.0, mode, num, max_draws=max_draws,
                               batch=self.batch)
        return got.states, got.values.astype(np.float32)


def _tube_guarantee(cert: Certificate, tube: TubeCertificate) -> Certificate:
    return dataclasses.replace(cert, details={**cert.details, "guarantee": tube.guarantee})


def _check_tube_inputs(run: _Run) -> None:
    """A whole-tube certificate takes no adversarial search."""
    if isinstance(run.disturbance, Adversarial):
        raise ValueError("times: a whole-tube certificate takes no adversarial disturbance (its search runs "
                         "the whole horizon); certify each slice with verify(..., rollout_settings=horizon t)")


def _verify_tube(run: _Run, times: TubeTimes, settings: VerifySettings, rollout_settings: RolloutSettings,
                 return_samples: bool, started: float, plain: bool, info: dict) -> Verification:
    """``verify``'s whole-tube path: pooled over ``(t, x)`` or per slice (``TubeTimes``); ``plain``:
    neither ``box_rollouts`` nor ``falsify`` was given."""
    if not plain:
        raise ValueError("times: a whole-tube certificate takes neither box_rollouts nor falsify")
    if not isinstance(times, TubeTimes):
        raise TypeError(f"times must be an rj.TubeTimes (TubeTimes.pooled(t_min, t_max) or "
                        f"TubeTimes.per_slice(times)) or None; got {type(times).__name__}")
    if settings.selection == "recertify":
        raise ValueError("times: a whole-tube certificate takes any selection but 'recertify'")
    run.uniform_values = None
    if times.form == "pooled":
        return _verify_pooled(run, times, settings, rollout_settings, return_samples, info, started)
    return _verify_per_slice(run, times, settings, rollout_settings, return_samples, info, started)


def _tube_settings(times: TubeTimes, rollout_settings: RolloutSettings, t_max: float) -> RolloutSettings:
    top = times.times[-1] if times.form == "per_slice" or len(times.times) == 2 else t_max
    out = dataclasses.replace(rollout_settings, horizon=float(top))
    out.resolve_horizon(t_max)
    return out


def _verify_pooled(run, times, settings, rollout_settings, return_samples, info, started) -> Verification:
    rs = _tube_settings(times, rollout_settings, run.system.t_max)
    horizon = rs.resolve_horizon(run.system.t_max)
    num_steps = rs.num_steps(horizon)
    lowest = max(1, int(np.ceil(times.times[0] / rs.dt - 1e-9)))
    if lowest > num_steps:
        raise ValueError(f"times: t_min {times.times[0]} exceeds the tube's top time-to-go {horizon}")
    schedule = time_to_go_schedule(horizon, rs.dt, num_steps)
    tube = TubeCertificate("pooled", (round(horizon - rs.dt * (num_steps - lowest), 12), horizon), rs.dt,
                           num_steps - lowest + 1, "none", settings.beta, settings.beta)
    volume_draws = _PairDraws(run.set_value, stream_key(run.seed, Stream.TUBE_VOLUME), schedule, lowest)
    uniform_values = volume_draws.values(settings.volume_samples)
    learned_volume = volume_of(uniform_values, 0.0, run.mode)
    if learned_volume.count == 0:
        return _empty(run, settings, rs, learned_volume, info, started).replace(tube=tube)
    draws = _PairDraws(run.set_value, stream_key(run.seed, Stream.TUBE_SAMPLES), schedule, lowest)
    rows, values = draws.inside(run.mode, settings.n, _draw_budget(settings, settings.n, learned_volume.estimate))
    nonfinite = {"count": 0}
    violations = np.asarray(run.roll(rows, rollout_settings=rs, nonfinite=nonfinite, tube=True), bool)
    samples = {"states": rows[:, :-1], "time_to_go": schedule[num_steps - rows[:, -1].astype(np.int64)],
               "values": values, "violations": violations, "uniform_values": uniform_values}
    return _tube_result(run, settings, rs, tube, learned_volume, samples, nonfinite["count"], info, started,
                        return_samples)


def _verify_per_slice(run, times, settings, rollout_settings, return_samples, info, started) -> Verification:
    rs_top = _tube_settings(times, rollout_settings, run.system.t_max)
    m = len(times.times)
    beta_each = settings.beta / m
    slices, last = [], None
    for i, t in enumerate(times.times):
        rs = dataclasses.replace(rs_top, horizon=t)
        rs.num_steps(t)  # dt must divide every listed time-to-go
        sampler = SetSampler(run.set_value, stream_key(run.seed, Stream.TUBE_SAMPLES, i), t, engine=run.engine)
        uniform_values = SetSampler(run.set_value, stream_key(run.seed, Stream.TUBE_VOLUME, i), t,
                                    engine=run.engine).values(settings.volume_samples)
        learned_volume = volume_of(uniform_values, 0.0, run.mode)
        if learned_volume.count == 0:
            nothing = Certificate.nothing(settings.selection, beta_each, learned_volume.total,
                                          note=f"the learned slice at time-to-go {t:g} is empty")
            slices.append(TubeSlice(t, nothing, learned_volume, 0, 0))
            last = None
            continue
        x, values = sampler.inside(0.0, settings.n, _draw_budget(settings, settings.n, learned_volume.estimate))
        nonfinite = {"count": 0}
        violations = np.asarray(run.roll(x, rollout_settings=rs, nonfinite=nonfinite), bool)
        cert = select_certificate(Samples.from_values(values, violations, uniform_values, beta_each, run.mode),
                                  settings.epsilon, settings.selection)
        slices.append(TubeSlice(t, cert, learned_volume, int(violations.sum()), settings.n))
        last = (rs, learned_volume, {"states": x, "values": values, "violations": violations,
                                     "uniform_values": uniform_values}, nonfinite["count"])
    tube = TubeCertificate("per_slice", times.times, rs_top.dt, m, "bonferroni", settings.beta, beta_each)
    tube = dataclasses.replace(tube, slices=tuple(dataclasses.replace(s, certificate=_tube_guarantee(
        s.certificate, tube)) for s in slices))
    if last is None:  # the largest time-to-go's slice is empty
        return _empty(run, settings, rs_top, slices[-1].learned_volume, info, started).replace(tube=tube)
    rs, learned_volume, samples, bad = last
    return _tube_result(run, settings, rs, tube, learned_volume, samples, bad, info, started, return_samples)


def _tube_result(run, settings, rs, tube, learned_volume, samples, nonfinite, info, started,
                 return_samples) -> Verification:
    """The ``Verification`` of a tube run: its top-level fields from ``samples`` (the pooled pairs,
    or the largest time-to-go's slice), ``tube`` attached, the guarantee in the certificate's details."""
    values, violations, uniform_values = samples["values"], samples["violations"], samples["uniform_values"]
    sample_set = Samples.from_values(values, violations, uniform_values, tube.beta_each, run.mode)
    sweep = level_sweep(sample_set)
    k = int(np.sum(violations))
    settings_json = _settings_json(settings, rs, rs.resolve_horizon(run.system.t_max)).with_entries(
        disturbance=run.disturbance_record or LearnedDisturbance().describe(),
        times={"form": tube.form, "times": list(tube.times)})
    result = Verification(
        system=run.system.name, mode=run.mode, settings=settings_json, learned_volume=learned_volume,
        learned_set=LearnedSet(k, settings.n, float(certificates.scenario_epsilon(k, settings.n, tube.beta_each)),
                               tube.beta_each, int(nonfinite), 0),
        sweep=sweep_rows(sweep, len(uniform_values)),
        certificate=_tube_guarantee(select_certificate(sample_set, settings.epsilon, settings.selection), tube),
        per_level_selection=largest_volume_at(sweep, sample_set, settings.epsilon),
        diagnostics={name: select_certificate(sample_set, settings.epsilon, name) for name in DIAGNOSTIC_PROCEDURES},
        baseline=None, sample_size_curves=_curves(sample_set, settings), falsification=None, provenance=info,
        timings={"wall_time_s": time.time() - started}, tube=tube,
        samples=samples if return_samples else None)
    return result
