"""Certificates after looking at the rollouts (docs/method.md §6): the level sweep and the valid final
procedures, each ``procedure(samples, epsilon, **options) -> Certificate``. numpy only.

``Samples`` holds one batch of N rollouts from ``S_base``, validated once: oriented scores
``s = sign * V`` (``Mode.orient``; ``x in S_delta`` iff ``s >= sign * delta``), violation
flags in draw order, and the sorted oriented scores of the uniform volume samples. The
procedures live in ``PROCEDURES``; ``select_certificate`` runs one by name and refuses options
it does not take (``certify`` is its former, deprecated name). ``"auto"`` resolves to one of
them from ``(N, epsilon, beta)`` alone.
"""

from __future__ import annotations

import dataclasses
import functools
import inspect
import math
import warnings
from collections.abc import Callable
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from reachjax.certificates.results import Certificate, Volume
from reachjax.certificates.scenario import max_violations, min_samples, scenario_epsilon
from reachjax.modes import Mode

__all__ = [
    "AUTO_ADAPTIVE_MIN_RATIO", "AUTO_FALLBACK_MAX_BETA", "FINAL_CERTIFICATES", "PROCEDURES", "PROCEDURES_REVISION",
    "SPLIT_SELECT_FRACTION", "LevelRows", "Samples", "Sweep", "adaptive_sequence", "auto_certificate_method", "best_of",
    "bonferroni", "certify", "certify_level", "fixed_sequence", "largest_volume_at", "level_grid", "level_sweep",
    "recertify", "select_certificate", "sequence_or_bonferroni", "split", "why_not_certified",
]

#: ``draw_and_rollout_fn(level, n, round_index) -> (values (n,), violations (n,) bool)``: fresh samples of S_level.
DrawFn = Callable[[float, int, int], tuple[ArrayLike, ArrayLike]]
#: Share of the N samples that ``split`` and ``adaptive_sequence`` spend on choosing.
SPLIT_SELECT_FRACTION = 0.25
#: ``"auto"`` runs ``adaptive_sequence`` when N is at least this many times ``min_samples(eps, beta)``.
AUTO_ADAPTIVE_MIN_RATIO = 4.0
#: ``"auto"`` adds the Bonferroni fallback (each test at ``beta / 2``) at or below this beta.
AUTO_FALLBACK_MAX_BETA = 1e-6
#: Bumped whenever a certificate procedure changes: cached study results record it.
PROCEDURES_REVISION = 3


def _count_at_least(sorted_scores, t):
    """#{s >= t} for an ascending array (vectorised over t)."""
    return sorted_scores.size - np.searchsorted(sorted_scores, t, side="left")


@dataclasses.dataclass(frozen=True, eq=False)
class LevelRows:
    """The sets of oriented levels ``t`` counted on one ``Samples`` (``Samples.rows``), one entry per level.

    Attributes:
        t: ``(L,)`` oriented levels (float64; ``x in S`` iff ``s >= t``).
        k: ``(L,)`` violating samples inside each set (int64).
        n: ``(L,)`` samples inside each set (int64).
        epsilon: ``(L,)`` ``scenario_epsilon(k, n, beta)`` (float64; valid for a level fixed alone).
        volume: ``(L,)`` fraction of the uniform test-box samples inside each set (float64).
    """

    t: np.ndarray
    k: np.ndarray
    n: np.ndarray
    epsilon: np.ndarray
    volume: np.ndarray


@dataclasses.dataclass(frozen=True, eq=False)
class Samples:
    """N rollouts from ``S_base`` and the uniform volume samples, validated and oriented once.

    Attributes:
        scores: ``(N,)`` oriented scores of the samples, in draw order (float64).
        violations: ``(N,)`` bool violation flags, in draw order.
        uniform: ``(M,)`` oriented scores of the uniform test-box samples, ascending.
        beta: the confidence parameter.
        mode: sign conventions.
        base: oriented level of ``S_base`` (every sample lies in it).
    """

    scores: np.ndarray
    violations: np.ndarray
    uniform: np.ndarray
    beta: float
    mode: Mode
    base: float = 0.0

    @classmethod
    def from_values(cls, sample_values: ArrayLike, violations: ArrayLike, uniform_values: ArrayLike, beta: float,
                    mode: str | Mode, *,
                    base_level: float = 0.0) -> Samples:
        """Validate ``sample_values`` (N,) V, ``violations`` (N,) bool and ``uniform_values``
        (M,) V at uniform test-box states; every sample must lie in ``S_base_level``."""
        mode = Mode.parse(mode)
        s = mode.orient(np.asarray(sample_values).reshape(-1))
        viol = np.asarray(violations)
        if viol.dtype != bool:
            raise ValueError(f"violations must be a boolean array; got dtype {viol.dtype}")
        if viol.shape != (s.size,):
            raise ValueError(f"violations must have shape ({s.size},); got {viol.shape}")
        u = np.sort(mode.orient(np.asarray(uniform_values).reshape(-1)))
        if s.size == 0 or u.size == 0:
            raise ValueError("need at least one sample value and one uniform value")
        if not (isinstance(beta, (int, float)) and 0 < beta < 1):
            raise ValueError(f"beta must be a number in (0, 1); got {beta!r}")
        t0 = float(mode.orient(base_level))
        if np.any(s < t0):
            raise ValueError(f"every sample must lie in S_base (base_level={base_level!r}, mode={str(mode)!r}): "
                             "the batch must be drawn from the set being shrunk")
        return cls(s, viol, u, float(beta), mode, t0)

    @property
    def n(self) -> int:
        return int(self.scores.size)

    def part(self, start: int, stop: int | None = None) -> Samples:
        """The samples ``start:stop`` in draw order, with the same uniform scores."""
        return dataclasses.replace(self, scores=self.scores[start:stop], violations=self.violations[start:stop])

    def with_beta(self, beta: float) -> Samples:
        return dataclasses.replace(self, beta=float(beta))

    def level(self, t: float) -> float:
        """The V-units level of oriented level ``t``."""
        return float(self.mode.sign * t)

    def volume(self, t: float | None) -> Volume:
        """Volume of the set of oriented level ``t`` (None: the empty set)."""
        if t is None:
            return Volume.empty(self.uniform.size)
        return Volume.of(int(_count_at_least(self.uniform, t)), int(self.uniform.size))

    def rows(self, t: ArrayLike, beta: float | None = None) -> LevelRows:
        """``k``, ``n``, ``epsilon`` (at ``beta``, default the samples') and ``volume`` fraction
        of the sets of oriented levels ``t`` (vectorised)."""
        t = np.asarray(t, dtype=np.float64)
        n = _count_at_least(np.sort(self.scores), t)
        k = _count_at_least(np.sort(self.scores[self.violations]), t)
        eps = np.asarray(scenario_epsilon(k, n, self.beta if beta is None else beta), np.float64).reshape(t.shape)
        return LevelRows(t=t, k=k.astype(np.int64), n=n.astype(np.int64), epsilon=eps,
                         volume=np.asarray(_count_at_least(self.uniform, t) / self.uniform.size, np.float64))

    def certificate(self, method: str, t: float, row: LevelRows, j: int, *, epsilon: float, beta: float | None = None,
                    own_epsilon: bool = False, **details) -> Certificate:
        """The certificate of oriented level ``t`` (row ``j`` of ``rows``) passed at target ``epsilon``."""
        eps_j = float(row.epsilon[j])
        return Certificate(method, True, self.level(t), int(row.k[j]), int(row.n[j]),
                           eps_j if own_epsilon else float(epsilon), float(self.beta if beta is None else beta),
                           self.volume(t), epsilon_level=eps_j, margin=float(epsilon - eps_j), details=details)

    def nothing(self, method: str, epsilon: float, *, beta: float | None = None, **details) -> Certificate:
        beta = self.beta if beta is None else beta
        return Certificate.nothing(method, beta, self.uniform.size, note=why_not_certified(self.n, epsilon, beta),
                                   **details)


def why_not_certified(n: int, epsilon: float, beta: float) -> str:
    """What would have certified: the fewest samples that can certify ``epsilon`` at ``beta``
    at all, and the most violations a set of ``n`` samples may hold."""
    need = int(min_samples(float(epsilon), float(beta)))
    allowed = int(max_violations(int(n), float(epsilon), float(beta)))
    if n < need:
        return (f"no set passed: certifying epsilon={epsilon:g} at beta={beta:g} needs at least {need:,} samples "
                f"in the set even with no violation; there were {n:,}")
    return (f"no set passed: at n={n:,} samples a set may hold at most {allowed} violations to certify "
            f"epsilon={epsilon:g} at beta={beta:g} (at least {need:,} samples are needed with none)")


# --------------------------------------------------------------------------- level sweep
@dataclasses.dataclass(frozen=True)
class Sweep:
    """The per-level sweep: row ``i`` is the largest level set with exactly ``k[i]`` violators
    (``level`` in V units, ``oriented_level``); ``epsilon[i]`` is valid for that level alone."""

    level: np.ndarray
    oriented_level: np.ndarray
    k: np.ndarray
    n: np.ndarray
    epsilon: np.ndarray
    volume: np.ndarray
    beta: float


def level_sweep(samples: Samples, *, max_levels: int | None = None) -> Sweep:
    """Per-level certificates from ONE batch of N rollouts drawn from S_base (paper Figs 1-2).

    Oriented level ``t_k = nextafter(v_(k+1), +inf)`` with ``v_(j)`` the j-th largest oriented
    violator score (k = K: the base level); k values hidden inside a tie of violator scores
    are skipped. ``n_k`` samples inside, ``epsilon_k = scenario_epsilon(k, n_k, beta)``."""
    vs = np.sort(samples.scores[samples.violations])[::-1]
    keep = np.ones(vs.size, dtype=bool)
    keep[1:] = vs[:-1] > vs[1:]
    t = np.concatenate([np.nextafter(vs[keep], np.inf), [samples.base]])
    if max_levels is not None and t.size > int(max_levels):
        t = t[np.unique(np.round(np.linspace(0, t.size - 1, max(int(max_levels), 2))).astype(int))]
    r = samples.rows(t)
    return Sweep(samples.mode.sign * t, t, r.k, r.n, r.epsilon, r.volume, samples.beta)


def largest_volume_at(sweep: Sweep, samples: Samples, epsilon: float) -> Certificate | None:
    """The paper's per-level selection: the largest-volume row with epsilon <= target.

    Its epsilon is NOT valid after selecting (``valid=False``); None when no row passes."""
    ok = np.flatnonzero(sweep.epsilon <= epsilon)
    if ok.size == 0:
        return None
    i = ok[np.lexsort((sweep.epsilon[ok], -sweep.volume[ok]))[0]]
    t = float(sweep.oriented_level[i])
    return Certificate("per_level", True, samples.level(t), int(sweep.k[i]), int(sweep.n[i]),
                       float(sweep.epsilon[i]), sweep.beta, samples.volume(t), valid=False,
                       epsilon_level=float(sweep.epsilon[i]),
                       note="the per-level pick: its epsilon is not valid after choosing the level")


# ----------------------------------------------------------------- valid final certificates
def level_grid(samples: Samples, *, num: int = 32, min_fraction: float | None = None) -> np.ndarray:
    """Oriented levels fixed before any rollout: volume quantiles of the uniform scores inside
    S_base, from a fraction ``min_fraction`` (default 1/num) of them to all (the base level),
    strictly growing sets (the fixed-sequence order)."""
    desc = samples.uniform[samples.uniform >= samples.base][::-1]
    if desc.size == 0:
        raise ValueError("no uniform sample lies inside S_base: cannot build a level grid")
    num = int(num)
    f_min = 1.0 / num if min_fraction is None else float(min_fraction)
    frac = np.linspace(min(max(f_min, 0.0), 1.0), 1.0, num)
    m = np.clip(np.ceil(frac * desc.size).astype(np.int64), 1, desc.size)
    t = desc[m - 1]
    t[-1] = samples.base
    return t[np.concatenate([[True], t[1:] < t[:-1]])]


@functools.lru_cache(maxsize=256)
def _start_size(epsilon: float, beta: float, rate: float) -> int:
    """An n with eps(floor(rate eps n), n, beta) <= eps: a set of that many samples passes when
    its violation rate is rate * epsilon (places the first set of the fixed sequence; power
    only, never validity)."""
    def passes(n):
        return scenario_epsilon(math.floor(rate * epsilon * n), n, beta) <= epsilon
    lo, hi = 0, int(min_samples(epsilon, beta))
    while not passes(hi):
        lo, hi = hi, 2 * hi
    while hi - lo > 1:
        mid = (lo + hi) // 2
        lo, hi = (lo, mid) if passes(mid) else (mid, hi)
    return hi


def _oriented_levels(samples: Samples, levels) -> np.ndarray:
    t = samples.mode.orient(np.asarray(levels, dtype=np.float64).reshape(-1))
    if t.size == 0 or np.any(t < samples.base):
        raise ValueError("levels must be non-empty and inside S_base")
    return t


def _sequence(samples: Samples, t: np.ndarray, epsilon: float, method: str, **details) -> Certificate:
    """Test the sets of oriented levels ``t`` in order at full beta; certify the last passed."""
    r = samples.rows(t)
    passed = r.epsilon <= epsilon
    first_fail = int(np.argmin(passed)) if not np.all(passed) else passed.size
    details["tested"] = min(first_fail + 1, passed.size)
    if first_fail == 0:
        return samples.nothing(method, epsilon, epsilon_level=float(r.epsilon[0]), **details)
    j = first_fail - 1
    return samples.certificate(method, float(t[j]), r, j, epsilon=epsilon, **details)


def fixed_sequence(samples: Samples, epsilon: float, *, levels: ArrayLike | None = None, num: int = 32,
                   start_rate: float = 0.5) -> Certificate:
    """Fixed-sequence test of H_j: "unsafe fraction of S_j > epsilon", each at full beta, in
    the pre-set order of ``levels`` (V units; default ``num`` grid levels from the smallest
    set expected to pass at violation rate ``start_rate * epsilon``), stopping at the first
    failure; certifies the last level passed at the target ``epsilon``.

    Valid because grid, order and target are fixed before the rollouts: a false certificate
    needs the first true null in the order to be rejected, probability <= beta."""
    if levels is None:
        size = _start_size(float(epsilon), float(samples.beta), float(start_rate))
        if size > samples.n:
            size = math.ceil(1.1 * int(min_samples(float(epsilon), float(samples.beta))))
        t = level_grid(samples, num=num, min_fraction=min(1.0, size / samples.n))
    else:
        t = _oriented_levels(samples, levels)
    return _sequence(samples, t, epsilon, "fixed_sequence", grid_size=int(t.size))


def bonferroni(samples: Samples, epsilon: float, *, levels: ArrayLike | None = None, num: int = 32) -> Certificate:
    """Every level of a fixed grid of G levels gets beta / G, so all G bounds hold together
    and the largest-volume level with epsilon_j <= target is reported with its own epsilon_j."""
    t = level_grid(samples, num=num) if levels is None else _oriented_levels(samples, levels)
    size = int(t.size)
    r = samples.rows(t, beta=samples.beta / size)
    ok = np.flatnonzero(r.epsilon <= epsilon)
    if ok.size == 0:
        return samples.nothing("bonferroni", epsilon, grid_size=size)
    j = ok[np.lexsort((r.epsilon[ok], -r.volume[ok]))[0]]
    return samples.certificate("bonferroni", float(t[j]), r, j, epsilon=epsilon, own_epsilon=True,
                               grid_size=size, beta_per_level=samples.beta / size)


def _selection_size(select_fraction, total: int) -> int:
    n_a = math.floor(float(select_fraction) * total)
    if not (0 < select_fraction < 1) or n_a < 1 or n_a >= total:
        raise ValueError(f"select_fraction must leave samples on both sides; got {select_fraction} of {total}")
    return n_a


def _predicted_epsilon(k_a, n_a, ratio, beta):
    """Epsilon predicted for the test part from the selection part's counts: both scaled by
    ``ratio`` (test / selection sizes), plus two Poisson standard deviations on ``k``."""
    n_pred = np.maximum(np.floor(np.asarray(n_a) * ratio).astype(np.int64), 1)
    k_pred = np.asarray(k_a) * ratio
    k_pred = np.minimum(np.ceil(k_pred + 2.0 * np.sqrt(k_pred + 1.0)).astype(np.int64), n_pred)
    return np.asarray(scenario_epsilon(k_pred, n_pred, beta), np.float64)


def split(samples: Samples, epsilon: float, *, select_fraction: float = SPLIT_SELECT_FRACTION) -> Certificate:
    """Choose the level on the first ``select_fraction`` of the samples (the largest-volume
    sweep level predicted to pass on the rest), test it on the rest at full beta.

    Valid for any selection rule: the chosen level depends only on the first part and the
    uniform values, and the test part's samples inside it are i.i.d. uniform on it."""
    n_a = _selection_size(select_fraction, samples.n)
    first, rest = samples.part(0, n_a), samples.part(n_a)
    pick = level_sweep(first)
    eps_pred = _predicted_epsilon(pick.k, pick.n, rest.n / n_a, samples.beta)
    ok = np.flatnonzero(eps_pred <= epsilon)
    j = ok[np.argmax(pick.volume[ok])] if ok.size else int(np.argmin(eps_pred))
    t = float(pick.oriented_level[j])
    info: dict[str, Any] = {"select_fraction": float(select_fraction), "n_select": n_a, "n_test": rest.n,
            "predicted_epsilon": float(eps_pred[j])}
    r = rest.rows(np.array([t]))
    if r.n[0] == 0:
        return samples.nothing("split", epsilon, **info)
    if r.epsilon[0] > epsilon:
        return samples.nothing("split", epsilon, epsilon_level=float(r.epsilon[0]), **info)
    return rest.certificate("split", t, r, 0, epsilon=epsilon, **info)


def adaptive_sequence(samples: Samples, epsilon: float, *, select_fraction: float = SPLIT_SELECT_FRACTION,
                      num: int = 32) -> Certificate:
    """A fixed-sequence test on the last ``1 - select_fraction`` of the samples whose START is
    chosen on the first part (the grid level with the smallest predicted epsilon; ties: the
    larger set), going outwards to S_base. Valid: the order depends only on the first part."""
    n_a = _selection_size(select_fraction, samples.n)
    first, rest = samples.part(0, n_a), samples.part(n_a)
    t = level_grid(samples, num=num)
    r = first.rows(t)
    eps_pred = _predicted_epsilon(r.k, r.n, rest.n / n_a, samples.beta)
    start = int(np.flatnonzero(eps_pred == eps_pred.min())[-1])
    cert = _sequence(rest, t[start:], epsilon, "adaptive_sequence", select_fraction=float(select_fraction),
                     n_select=n_a, n_test=rest.n, start_volume=float(rest.rows(t[start:start + 1]).volume[0]),
                     sequence_length=int(t.size - start))
    return cert


def auto_certificate_method(n: int, epsilon: float, beta: float, *, fallback: bool = True) -> str:
    """The procedure ``"auto"`` stands for, from ``(N, epsilon, beta)`` alone (fixed before any
    rollout): ``sequence_or_bonferroni`` when ``beta <= AUTO_FALLBACK_MAX_BETA``; otherwise
    ``adaptive_sequence`` when ``N >= AUTO_ADAPTIVE_MIN_RATIO * min_samples``, else ``fixed_sequence``."""
    if fallback and beta <= AUTO_FALLBACK_MAX_BETA:
        return "sequence_or_bonferroni"
    enough = n >= AUTO_ADAPTIVE_MIN_RATIO * int(min_samples(float(epsilon), float(beta)))
    return "adaptive_sequence" if enough else "fixed_sequence"


def _larger(method: str, candidates: dict[str, Certificate], samples: Samples, epsilon: float,
            **details) -> Certificate:
    best = max(candidates.values(), key=lambda c: c.volume.estimate if c.certified else -1.0)
    volumes = {f"{name}_volume": c.volume.estimate if c.certified else 0.0 for name, c in candidates.items()}
    if not best.certified:
        return samples.nothing(method, epsilon, **details, **volumes)
    return dataclasses.replace(best, method=method, beta=samples.beta,
                               details={**best.details, **details, "chosen": best.method, **volumes})


def sequence_or_bonferroni(samples: Samples, epsilon: float, *, num: int = 32) -> Certificate:
    """The larger of the sequence test (as ``auto_certificate_method`` picks at ``beta / 2``)
    and Bonferroni, each at ``beta / 2``: valid by the union bound."""
    half = samples.with_beta(samples.beta / 2)
    seq = (adaptive_sequence if auto_certificate_method(samples.n, epsilon, half.beta, fallback=False)
           == "adaptive_sequence" else fixed_sequence)
    return _larger("sequence_or_bonferroni", {"sequence": seq(half, epsilon, num=num),
                                              "bonferroni": bonferroni(half, epsilon, num=num)},
                   samples, epsilon, beta_each=half.beta)


#: What ``best_of`` runs, each at ``beta / len(BEST_OF)``.
BEST_OF = ("fixed_sequence", "adaptive_sequence", "split", "bonferroni")


def best_of(samples: Samples, epsilon: float) -> Certificate:
    """The largest certified set among the ``BEST_OF`` procedures, each run at ``beta / L``:
    valid by the union bound (choosing the best of the diagnostics at full beta is not)."""
    part = samples.with_beta(samples.beta / len(BEST_OF))
    return _larger("best_of", {name: PROCEDURES[name](part, epsilon) for name in BEST_OF}, samples, epsilon,
                   beta_each=part.beta)


def certify_level(level: float, draw_and_rollout_fn: DrawFn, mode: str | Mode, n: int, beta: float, epsilon: float,
                  *, uniform_values: ArrayLike | None = None, round_index: int = 0) -> Certificate:
    """Certify ``S_level`` on ``n`` FRESH samples from ``draw_and_rollout_fn(level, n, round_index)
    -> (values (n,), violations (n,) bool)`` drawn uniformly from it: valid for any level chosen
    on other data. Certified iff ``scenario_epsilon(k, n, beta) <= epsilon``."""
    from reachjax.certificates.iterative import draw_checked
    from reachjax.certificates.volumes import volume_of

    mode = Mode.parse(mode)
    n = int(n)
    _, viol = draw_checked(draw_and_rollout_fn, float(level), n, round_index, mode)
    k = int(viol.sum())
    eps = float(scenario_epsilon(k, n, beta))
    volume = (volume_of(uniform_values, level, mode) if uniform_values is not None else Volume.empty(0))
    if eps > epsilon:
        return Certificate("recertify", False, None, None, None, None, float(beta), Volume.empty(volume.total),
                           epsilon_level=eps, details={"k_fresh": k, "n_fresh": n, "level_tested": float(level)},
                           note=why_not_certified(n, epsilon, beta))
    return Certificate("recertify", True, float(level), k, n, eps, float(beta), volume, epsilon_level=eps,
                       margin=float(epsilon - eps), details={"n_fresh": n})


def recertify(samples: Samples, epsilon: float, *, draw_and_rollout_fn: DrawFn, n_fresh: int | None = None
              ) -> Certificate:
    """Pick the per-level winner on these samples, then certify it on ``n_fresh`` (default N)
    FRESH samples (``certify_level``)."""
    pick = largest_volume_at(level_sweep(samples), samples, epsilon)
    if pick is None:
        return samples.nothing("recertify", epsilon)
    assert pick.level is not None  # a certified set has its level
    n = samples.n if n_fresh is None else int(n_fresh)
    t = float(samples.mode.orient(pick.level))
    cert = certify_level(pick.level, draw_and_rollout_fn, samples.mode, n, samples.beta, epsilon, round_index=1)
    return dataclasses.replace(cert, volume=samples.volume(t if cert.certified else None))


#: The valid final procedures by name.
PROCEDURES: dict[str, Callable[..., Certificate]] = {
    "sequence_or_bonferroni": sequence_or_bonferroni, "fixed_sequence": fixed_sequence,
    "adaptive_sequence": adaptive_sequence, "split": split, "bonferroni": bonferroni,
    "best_of": best_of, "recertify": recertify}
#: What ``VerifySettings.selection`` accepts.
FINAL_CERTIFICATES = ("auto", *PROCEDURES)


def select_certificate(samples: Samples, epsilon: float, method: str = "auto", **options) -> Certificate:
    """Run the selection procedure ``method`` (``"auto"``: ``auto_certificate_method``) on
    ``samples`` at the target ``epsilon``; an option the procedure does not take is a ValueError
    naming it. (Not ``scenario_epsilon``, the bound of one fixed set, nor the CLI's ``certify``
    command, which evaluates that bound.)"""
    if method == "auto":
        method = auto_certificate_method(samples.n, epsilon, samples.beta)
    if method not in PROCEDURES:
        raise ValueError(f"method must be one of {FINAL_CERTIFICATES}; got {method!r}")
    procedure = PROCEDURES[method]
    accepted = [p for p in inspect.signature(procedure).parameters.values() if p.kind is p.KEYWORD_ONLY]
    unknown = sorted(set(options) - {p.name for p in accepted})
    if unknown:
        raise ValueError(f"the {method} procedure takes no option {', '.join(unknown)}; it takes "
                         f"{[p.name for p in accepted] or 'none'}")
    return procedure(samples, epsilon, **options)


def certify(samples: Samples, epsilon: float, method: str = "auto", **options) -> Certificate:
    """Deprecated name of ``select_certificate`` (the same call, with a DeprecationWarning);
    removed in the next release."""
    warnings.warn("reachjax certify(samples, ...) is renamed select_certificate(samples, ...); "
                  "certify will be removed in the next release", DeprecationWarning, stacklevel=2)
    return select_certificate(samples, epsilon, method, **options)
