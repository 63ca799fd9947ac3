"""The verification pipeline: learned-set volume, rollouts from the set, certificates.

Wires ``value`` + ``rollout`` (JAX) to ``recovery`` and ``certificates`` (float64,
host). The set ``S_delta`` comes from the *set* value function and the violations
from rollouts of the *policy* value function; they coincide unless the set was
outlier-adjusted (SPEC 7), where the policy stays the original one.

Randomness: every batch of test-box samples is drawn with
``fold_in(fold_in(key(seed), stream), batch_index)``, so results depend only on the
seed and the settings.
"""

from __future__ import annotations

import dataclasses
import functools
import time
from pathlib import Path
from typing import Callable

import jax
import numpy as np

from reachjax import certificates, recovery
from reachjax.early_exit import early_exit_rollout
from reachjax.falsify import Falsification, FalsifySettings
from reachjax.falsify import falsify as run_falsifier
from reachjax.io import atomic_write_json, package_versions, validate_states
from reachjax.rollout import RolloutSettings, rollout
from reachjax.sampling import SetSampler
from reachjax.types import ArrayLike, PathLike
from reachjax.value import chunked_values

#: Independent random streams of one verification run.
STREAM_VOLUME, STREAM_SAMPLES, STREAM_RECERTIFY, STREAM_ITERATIVE = 1, 2, 3, 100
#: Valid final-certificate procedures after the level sweep (``VerifySettings.selection``).
FINAL_CERTIFICATES = recovery.FINAL_CERTIFICATES


class EmptySetError(ValueError):
    """The learned set holds none of the uniform volume samples: nothing can be sampled."""


@dataclasses.dataclass(frozen=True)
class VerifySettings:
    """What to certify and how much to sample.

    Attributes:
        n: rollouts from the learned set ``S_0`` for the sweep.
        epsilon: target bound on the unsafe fraction.
        beta: the certificate holds with confidence ``1 - beta``.
        volume_samples: uniform test-box samples for volumes (paper: 1e6).
        selection: valid final-certificate procedure (``recovery.certify_after_sweep``):
            ``"auto"`` (default, ``recovery.auto_certificate_method``: at ``beta <= 1e-6``
            the larger of a sequence test and Bonferroni at ``beta / 2`` each; otherwise
            ``adaptive_sequence`` when ``n`` is at least 4 times the fewest samples that can
            certify, else ``fixed_sequence``; docs/results.md has the measured power),
            ``"sequence_or_bonferroni"``, ``"fixed_sequence"``, ``"adaptive_sequence"``,
            ``"split"``, ``"bonferroni"`` or ``"recertify"`` (``n`` more rollouts).
        iterative_rounds: rounds of the ICRA 2023 baseline (0 disables it), each of
            ``certificates.iterative_sample_size(epsilon, beta)`` rollouts on top of ``n``
            (75,683 at ``epsilon = 1e-3``, ``beta = 1e-16``).
        sample_size_fractions: prefixes of the ``n`` rollouts used for Fig. 2.
        seed: base of every random stream.
        max_draw_factor: rejection-sampling budget, in multiples of the needed draws
            at the learned volume.
        early_exit: roll out with ``reachjax.early_exit`` (retire each trajectory once its
            flag is decided, pruning by the system's speed bound where one is known);
            the flags are identical to full rollouts (tested), only faster.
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


class RolloutCache:
    """Violation flags saved block by block under ``directory``, so an interrupted ``verify``
    resumes where it stopped. Each block file is named by a fingerprint of the policy, the
    rollout settings and the block's states: a block is reused only for exactly that work.

    Args:
        directory: where the block files go (created).
        block: states per block (per saved file).
    """

    def __init__(self, directory: PathLike, block: int = 4096) -> None:
        if not (isinstance(block, int) and block > 0):
            raise ValueError(f"block must be a positive integer; got {block!r}")
        self.directory, self.block = Path(directory), block
        self.directory.mkdir(parents=True, exist_ok=True)

    def flags(self, compute: Callable, key: str, states: np.ndarray, progress: bool) -> tuple[np.ndarray, np.ndarray]:
        """``(unsafe, nonfinite)`` of ``states``, ``compute(block) -> (unsafe, nonfinite)`` per
        missing block; a damaged block file is recomputed (with a warning) and replaced."""
        from reachjax.io import atomic_save_npz, fingerprint

        parts = []
        starts = range(0, len(states), self.block)
        if progress:
            from tqdm.auto import tqdm
            starts = tqdm(starts, desc="rollout blocks", unit="block")
        for start in starts:
            block = states[start:start + self.block]
            path = self.directory / f"{fingerprint(key, block)}.npz"
            saved = _saved_block(path, len(block))
            if saved is not None:
                parts.append(saved)
                continue
            unsafe, nonfinite = compute(block)
            atomic_save_npz(path, unsafe=unsafe, nonfinite=nonfinite)
            parts.append((unsafe, nonfinite))
        if not parts:
            return np.zeros((0,), bool), np.zeros((0,), bool)
        return tuple(np.concatenate(column) for column in zip(*parts))


def _saved_block(path: Path, n: int) -> tuple[np.ndarray, np.ndarray] | None:
    """A cached block's ``(unsafe, nonfinite)``, or None when it is missing or damaged (truncated,
    empty, not an npz, arrays missing or not ``(n,)`` bool): then it is warned about and redone."""
    from reachjax.io import load_npz

    if not path.is_file():
        return None
    try:
        data = load_npz(path, ("unsafe", "nonfinite"), what="rollout cache block")
        for name in ("unsafe", "nonfinite"):
            if data[name].shape != (n,) or data[name].dtype != bool:
                raise ValueError(f"'{name}' is {data[name].dtype} {data[name].shape}, not bool ({n},)")
    except ValueError as err:
        import warnings

        reason = str(err).removeprefix(f"rollout cache block {path} ")
        warnings.warn(f"rollout cache block {path} is damaged ({reason}); its rollouts are done again",
                      RuntimeWarning, stacklevel=3)
        return None
    return data["unsafe"], data["nonfinite"]


def _rollout_violations(policy, states, rollout_settings, progress, early_exit=False, nonfinite=None,
                        cache: RolloutCache | None = None, policy_id: str = ""):
    """``(n,)`` violation flags of rollouts under ``policy`` (full or early-exit: same flags);
    the count of non-finite trajectories is added to ``nonfinite["count"]`` when given."""
    model, params = policy

    def compute(x, progress=progress):
        if early_exit:
            out = early_exit_rollout(model, params, x, rollout_settings,
                                     prune_unreachable=model.system.has_target_bound, values=False,
                                     progress=progress)
        else:
            out = rollout(model, params, x, rollout_settings, progress=progress)
        return out["unsafe"], out["nonfinite"]

    if cache is None:
        unsafe, bad = compute(states)
    else:
        key = f"{policy_id}|{dataclasses.asdict(rollout_settings)}|early_exit={early_exit}"
        unsafe, bad = cache.flags(lambda x: compute(x, progress=False), key, np.asarray(states), progress)
    if nonfinite is not None:
        nonfinite["count"] += int(bad.sum())
    return unsafe


def _box_rollouts(box_rollouts, set_model, set_params, horizon):
    """``(values, unsafe, states)`` of the given uniform rollouts (values under the set), or None."""
    if box_rollouts is None:
        return None
    try:
        states, unsafe = box_rollouts
    except (TypeError, ValueError):
        raise ValueError("box_rollouts must be a pair (states (m, d), unsafe (m,))") from None
    states = validate_states(states, set_model.system.state_dim, "box_rollouts states")
    unsafe = np.asarray(unsafe)
    if unsafe.shape != (states.shape[0],) or unsafe.dtype != bool:
        raise ValueError(f"box_rollouts unsafe flags must be a bool array of shape "
                         f"({states.shape[0]},); got {unsafe.dtype} {unsafe.shape}")
    return np.asarray(chunked_values(set_model, set_params, horizon, states)), unsafe, states


def _draw_budget(settings, n, volume):
    """Uniform draws allowed to collect ``n`` samples of a set of estimated ``volume``."""
    return int(settings.max_draw_factor * n / max(volume, 1.0 / settings.volume_samples)) + 1


def sweep_rows(sweep: dict, num_uniform: int | None = None, confidence: float = 0.95) -> list[dict]:
    """One ``{level, k, n, epsilon, volume}`` dict per level of a ``recovery.level_sweep``;
    with ``num_uniform`` (the uniform samples behind the volumes) also the exact two-sided
    ``volume_low`` / ``volume_high`` at ``confidence``."""
    rows = [{"level": float(lv), "k": int(k), "n": int(n), "epsilon": float(e), "volume": float(v)}
            for lv, k, n, e, v in zip(sweep["level"], sweep["k"], sweep["n"], sweep["epsilon"],
                                      sweep["volume"])]
    if num_uniform and rows:
        counts = np.rint(np.asarray(sweep["volume"]) * num_uniform).astype(np.int64)
        low, high = certificates.clopper_pearson_interval(counts, num_uniform, confidence)
        for row, lo, hi in zip(rows, np.atleast_1d(low), np.atleast_1d(high)):
            row["volume_low"], row["volume_high"] = float(lo), float(hi)
    return rows


#: Valid procedures reported side by side in ``results["procedures"]`` (host-side, no rollouts).
COMPARED_PROCEDURES = ("sequence_or_bonferroni", "fixed_sequence", "adaptive_sequence", "split", "bonferroni")


def with_volume_interval(certificate: dict | None, uniform_values: ArrayLike, mode: str,
                         epsilon: float | None = None) -> dict | None:
    """``certificate`` plus ``volume_interval`` (exact, 95%) and, when it passed a target,
    ``margin``: the target ``epsilon`` minus the epsilon reached (how much it passed by)."""
    if certificate is None:
        return None
    out = dict(certificate)
    level = out.get("level") if out.get("certified", True) is not False else None
    out["volume_interval"] = recovery.volume_interval(uniform_values, level, mode)
    reached = out.get("epsilon_level", out.get("epsilon"))
    if epsilon is not None and out.get("certified") and reached is not None:
        out["margin"] = float(epsilon - reached)
    return out


def _compare_procedures(values, violations, uniform_values, settings, mode) -> dict:
    return {name: with_volume_interval(recovery.certify_after_sweep(
                values, violations, uniform_values, settings.beta, mode, settings.epsilon, method=name),
                uniform_values, mode, settings.epsilon)
            for name in COMPARED_PROCEDURES}


def volume_sample_values(value: tuple, settings: VerifySettings, horizon: float) -> np.ndarray:
    """``(volume_samples,)`` learned values at the uniform test-box states ``verify`` measures
    volumes with: the same states for every value function at one seed, so the volumes of two
    tubes can be compared point by point (``recovery.paired_volume_difference``)."""
    model, params = value
    key = jax.random.fold_in(jax.random.PRNGKey(settings.seed), STREAM_VOLUME)
    return SetSampler(model, params, key, horizon).values(settings.volume_samples)


def _sample_size_curves(values, violations, uniform_values, settings, mode) -> dict:
    """Fig. 2 data: the level sweep of each prefix ``sample_size_fractions`` of the samples."""
    curves = {}
    for fraction in settings.sample_size_fractions:
        m = max(1, int(round(fraction * settings.n)))
        curve = recovery.level_sweep(values[:m], violations[:m], uniform_values, settings.beta, mode)
        best = recovery.largest_volume_at(curve, settings.epsilon)
        curves[str(m)] = {"volume": curve["volume"].tolist(), "epsilon": curve["epsilon"].tolist(),
                          "best_volume": None if best is None else best["volume"]}
    return curves


def verify(policy: tuple, settings: VerifySettings, *, set_value: tuple | None = None,
           rollout_settings: RolloutSettings = RolloutSettings(), progress: bool = True,
           box_rollouts: tuple | None = None, cache_dir: PathLike | None = None, cache_block: int = 4096,
           return_samples: bool = False, falsify: FalsifySettings | None = None) -> Verification:
    """Run the whole recovery; returns a JSON-ready results dict (see module docstring).

    Args:
        policy: ``(ValueModel, params)`` whose gradient drives the rollouts.
        settings: sample sizes, target ``epsilon``, ``beta``, selection procedure.
        set_value: ``(ValueModel, params)`` defining ``S_delta``; default ``policy``.
        rollout_settings: Euler step, horizon, chunk size.
        box_rollouts: optional ``(states (m, d), unsafe (m,))``: i.i.d. uniform test-box
            states already rolled out under ``policy`` (e.g. the outlier-adjusted cost
            labels), drawn independently of everything else here *and of* ``set_value``
            (never pass the states a set was fitted on). Those inside ``S_0``, in order,
            are the first of the ``n`` sweep samples (uniform on the box and kept when
            inside ``S_0`` is rejection sampling, so they are i.i.d. uniform on ``S_0``);
            fresh draws fill up the rest. The iterative baseline's first round, which
            samples the whole box, uses the first of them when there are enough.
        return_samples: keep the sweep's samples on the result (``Verification.samples``:
            ``states`` (N, d), ``values`` (N,), ``violations`` (N,), ``uniform_values`` (M,)),
            saved as ``samples.npz`` by ``Verification.save``.
        cache_dir: save the violation flags there in blocks of ``cache_block`` states
            (``RolloutCache``) and reuse those of an interrupted run: the results equal an
            uninterrupted run's.
        falsify: also search ``S_delta`` for counterexamples (``reachjax.falsify``) after
            the certificate, on the falsifier's own random stream: adds the
            ``falsification`` section (counterexamples in the learned and certified sets,
            their rate against the sweep's uniform rate) and ``Verification.counterexamples``.
            The searched states are chosen adaptively, so they never enter the certificate.
    """
    started = time.time()
    cache = None if cache_dir is None else RolloutCache(cache_dir, cache_block)
    roll = functools.partial(_rollout_violations, policy, rollout_settings=rollout_settings, progress=progress,
                             early_exit=settings.early_exit, cache=cache,
                             policy_id="" if cache is None else policy[0].fingerprint(policy[1]))
    set_model, set_params = set_value if set_value is not None else policy
    system = set_model.system
    mode = system.mode
    horizon = rollout_settings.resolve_horizon(system.t_max)
    key = jax.random.PRNGKey(settings.seed)

    def sampler(stream):
        return SetSampler(set_model, set_params, jax.random.fold_in(key, stream), horizon)

    uniform_values = volume_sample_values(set_value or policy, settings, horizon)
    learned = recovery.volume_fraction(uniform_values, 0.0, mode)
    if learned["count"] == 0:
        raise EmptySetError(
            f"the learned set ({mode.set_name()}) holds none of "
            f"{learned['total']:,} uniform test-box samples: estimated volume 0 "
            f"({learned['confidence']:.0%} upper bound {learned['high']:.3g}); "
            "nothing can be sampled from it or certified")

    def volume_at(delta):
        return recovery.volume_fraction(uniform_values, delta, mode)["estimate"]

    box = _box_rollouts(box_rollouts, set_model, set_params, horizon)
    nonfinite = {"count": 0}  # among the sweep's fresh rollouts (given ones count as flagged)
    values, violations, states, reused = _sweep_samples(box, sampler(STREAM_SAMPLES), roll, settings, mode,
                                                        learned["estimate"], nonfinite, return_samples)
    sweep = recovery.level_sweep(values, violations, uniform_values, settings.beta, mode)
    per_level = recovery.largest_volume_at(sweep, settings.epsilon)

    def fresh_draw_and_rollout(delta, n, stream):
        if box is not None and stream == STREAM_ITERATIVE and np.isinf(delta) and len(box[0]) >= n:
            return box[0][:n], box[1][:n]  # whole-box round: the given uniform rollouts
        x, v = sampler(stream).inside(delta, n, _draw_budget(settings, n, volume_at(delta)))
        return v, roll(x)

    certified = with_volume_interval(recovery.certify_after_sweep(
        values, violations, uniform_values, settings.beta, mode, settings.epsilon,
        method=settings.selection,
        draw_and_rollout_fn=lambda delta, n, r: fresh_draw_and_rollout(delta, n, STREAM_RECERTIFY)),
        uniform_values, mode, settings.epsilon)
    baseline = None
    if settings.iterative_rounds > 0:
        baseline = recovery.iterative_baseline(
            lambda delta, n, r: fresh_draw_and_rollout(delta, n, STREAM_ITERATIVE + r),
            mode, settings.epsilon, settings.beta, rounds=settings.iterative_rounds,
            uniform_values=uniform_values)
    curves = _sample_size_curves(values, violations, uniform_values, settings, mode)
    k = int(np.sum(violations))
    result = Verification({
        "system": system.name, "mode": mode,
        "learned_volume": learned,
        "samples_from_box_rollouts": int(reused),
        "learned_set": {"level": 0.0, "k": k, "n": settings.n, "nonfinite": nonfinite["count"],
                        "epsilon": float(certificates.scenario_epsilon(k, settings.n, settings.beta)),
                        "beta": settings.beta,
                        "conformal": certificates.certificate_summary(settings.n, k, settings.beta)},
        "sweep": sweep_rows(sweep, len(uniform_values)),
        "per_level_selection": with_volume_interval(per_level, uniform_values, mode),
        "certified": certified,
        "procedures": _compare_procedures(values, violations, uniform_values, settings, mode),
        "iterative_baseline": with_volume_interval(baseline, uniform_values, mode),
        "sample_size_curves": curves,
        "settings": {**dataclasses.asdict(settings), "dt": rollout_settings.dt,
                     "horizon": horizon, "chunk_size": rollout_settings.chunk_size,
                     "versions": package_versions()},
        "wall_time_s": time.time() - started,
    })
    if return_samples:
        result.samples = {"states": states, "values": values, "violations": violations,
                          "uniform_values": uniform_values}
    if falsify is not None:  # after the certificate, on its own stream: never among its samples
        _add_falsification(result, policy, falsify, set_value, rollout_settings)
        result["wall_time_s"] = time.time() - started
    return result


def _add_falsification(result: Verification, policy, falsify, set_value, rollout_settings) -> None:
    found = run_falsifier(policy, falsify, set_value=set_value, rollout_settings=rollout_settings)
    certified = result["certified"]
    level = certified.get("level") if certified.get("certified") else None
    learned = result["learned_set"]
    result["falsification"] = falsification_section(found, level, learned["k"], learned["n"])
    result.counterexamples = found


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
        first = np.flatnonzero(recovery.inside(box[0], 0.0, mode))[:settings.n]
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


#: Version of the ``results.json`` layout (docs/results-schema.md).
SCHEMA_VERSION = 1


class Verification(dict):
    """What ``verify`` returns: the ``results.json`` content as a dict (docs/results-schema.md),
    and, with ``return_samples=True``, the sweep's samples in ``samples``."""

    samples: dict | None = None
    counterexamples: Falsification | None = None

    def save(self, out_dir: PathLike, *, prefix: str = "") -> Path:
        """Write ``results.json`` (strict JSON, with ``schema_version``) and, when there are
        samples, ``samples.npz``, each atomically, into ``out_dir``; returns the JSON's path.
        Figures are separate (``plotting.verification_figures``), drawn after this."""
        return save_results(self, out_dir, prefix=prefix)


def save_results(results: dict, out_dir: PathLike, *, prefix: str = "") -> Path:
    """Write ``results`` (a ``verify`` result) as strict JSON to ``out_dir/<prefix>results.json``
    and its samples (if any) to ``<prefix>samples.npz``, atomically; returns the JSON's path."""
    from reachjax.io import atomic_save_npz

    samples = getattr(results, "samples", None)
    found = getattr(results, "counterexamples", None)
    if found is not None:
        found.save(out_dir, prefix=prefix)
    if samples is not None:
        atomic_save_npz(Path(out_dir) / f"{prefix}samples.npz",
                        **{k: np.asarray(v) for k, v in samples.items() if v is not None})
    return atomic_write_json(Path(out_dir) / f"{prefix}results.json", {"schema_version": SCHEMA_VERSION, **results})


def load_verification(out_dir: PathLike, *, prefix: str = "") -> Verification:
    """Read back what ``Verification.save`` wrote (``samples`` too when ``samples.npz`` is there)."""
    from reachjax.io import load_npz, read_json_object

    out = Path(out_dir)
    path = out / f"{prefix}results.json"
    if not path.is_file():
        raise FileNotFoundError(f"no {path.name} in {out}")
    result = Verification(read_json_object(path, what="results file"))
    version = result.get("schema_version", SCHEMA_VERSION)
    if not (type(version) is int and 1 <= version):
        raise ValueError(f"results file {path} has schema_version {version!r}; expected an integer from 1 to "
                         f"{SCHEMA_VERSION}")
    if version > SCHEMA_VERSION:
        raise ValueError(f"results file {path} has schema_version {version}; this reachjax reads up to "
                         f"{SCHEMA_VERSION}")
    samples = out / f"{prefix}samples.npz"
    if samples.is_file():
        result.samples = load_npz(samples, what="samples file")
    return result
