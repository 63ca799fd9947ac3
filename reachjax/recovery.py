"""Safe-set recovery on the host (SPEC 6): volumes, rejection sampling, the level sweep,
valid certificates after the sweep, and the ICRA 2023 iterative baseline. numpy only;
the rollout side is passed in as callables.

Orientation (``reachjax.modes.Mode``). Everything works on oriented scores
``s = orient(V, mode)``: ``s = V`` for ``"avoid"``, ``s = -V`` for ``"reach"`` /
``"reach_avoid"``. A level ``delta`` (units of V) has oriented level ``t = orient(delta, mode)``
and "x in S_delta" is always ``s(x) >= t`` (avoid ``S_delta = {V >= delta}``, reach
``S_delta = {V <= delta}``). Violations are booleans (avoid ``cost <= 0``, reach
``cost >= 0``; see ``violations_from_cost``).
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple

import numpy as np

from reachjax.certificates import (
    clopper_pearson_interval,
    iterative_sample_size,
    min_samples,
    paired_difference_interval,
    scenario_epsilon,
)
from reachjax.modes import Mode

__all__ = [
    "mode_sign", "orient", "inside", "violations_from_cost", "volume_fraction",
    "RejectionSample", "rejection_sample", "level_sweep", "largest_volume_at", "level_grid",
    "FINAL_CERTIFICATES", "fixed_sequence_certificate", "adaptive_sequence_certificate", "split_certificate",
    "bonferroni_certificate", "recertify",
    "volume_interval", "paired_volume_difference",
    "certify_after_sweep", "iterative_baseline",
]

def mode_sign(mode: str) -> float:
    """+1 for avoid, -1 for reach and reach-avoid (``Mode.sign``)."""
    return Mode.parse(mode).sign


def orient(values, mode: str) -> np.ndarray:
    """Oriented scores s = sign(mode) * V (float64); inside S_delta <=> s >= orient(delta)."""
    v = np.asarray(values, dtype=np.float64)
    if np.any(np.isnan(v)):
        raise ValueError("values must not contain NaN (a NaN value is neither inside nor outside)")
    return mode_sign(mode) * v


def inside(values, delta, mode: str) -> np.ndarray:
    """Boolean mask of values inside S_delta (avoid V >= delta, reach V <= delta): the one
    membership rule ``Mode.in_safe_set`` (float64); NaN values are refused."""
    v = orient(values, mode) * mode_sign(mode)          # validates: float64, no NaN
    return np.asarray(Mode.parse(mode).in_safe_set(v, delta))


def violations_from_cost(cost, mode: str) -> np.ndarray:
    """Empirical violation (SPEC 4): avoid cost <= 0, reach / reach-avoid cost >= 0; NaN unsafe."""
    c = np.asarray(cost, dtype=np.float64)
    return Mode.parse(mode).violation(c)


def _flags(name, x, n=None):
    f = np.asarray(x)
    if f.dtype != bool:
        raise ValueError(f"{name} must be a boolean array; got dtype {f.dtype}")
    if n is not None and f.shape != (n,):
        raise ValueError(f"{name} must have shape ({n},); got {f.shape}")
    return f.reshape(-1)


def _count_at_least(sorted_scores, t):
    """#{s >= t} for an ascending array (vectorised over t)."""
    return sorted_scores.size - np.searchsorted(sorted_scores, t, side="left")


# ------------------------------------------------------------------------------ volumes
def volume_fraction(values, delta=None, mode: str = "avoid", *, confidence: float = 0.95):
    """Fraction of uniform test-box samples inside S_delta, with an exact two-sided
    Clopper-Pearson interval. ``values``: (M,) learned V (with ``delta``) or (M,) bool
    inside-flags (``delta=None``). Returns dict(estimate, low, high, count, total, confidence).
    The interval is exact for a set fixed before the samples were drawn; for a level chosen
    from the same samples (a level grid of their quantiles) it is approximate (coverage
    measured in ``benchmarks/interval_coverage.py``).
    """
    if delta is None:
        flags = _flags("inside flags", values)
    else:
        flags = inside(np.asarray(values).reshape(-1), delta, mode)
    return _volume(int(np.sum(flags)), int(flags.size), confidence)


def _volume(count, total, confidence):
    if total == 0:
        raise ValueError("volume_fraction needs at least one sample")
    low, high = clopper_pearson_interval(count, total, confidence)
    return {"estimate": count / total, "low": float(low), "high": float(high),
            "count": count, "total": total, "confidence": float(confidence)}


class RejectionSample(NamedTuple):
    states: np.ndarray      # (n, d) i.i.d. uniform on S_delta
    values: np.ndarray      # (n,) learned values at those states
    draws: int              # uniform draws used
    volume: dict            # volume_fraction of S_delta from all draws


def rejection_sample(sample_uniform_fn, value_fn, delta, mode: str, n: int, *,
                     max_draws: int, batch: int = 65536, confidence: float = 0.95):
    """n states i.i.d. uniform on S_delta by rejection from the test box.

    ``sample_uniform_fn(i, size) -> (size, d)`` uniform test-box states for batch index
    ``i = 0, 1, ...`` (fold ``i`` into a JAX key, or ignore it and use a numpy Generator);
    ``value_fn(states) -> (size,)`` learned V(x, T). Keeps the first n accepted states in
    draw order (valid: the stopping rule only sees counts). Never returns fewer than n:
    exhausting ``max_draws`` raises ValueError with the estimated volume of S_delta.
    """
    n, max_draws, batch = int(n), int(max_draws), int(batch)
    if n < 1 or max_draws < 1 or batch < 1:
        raise ValueError(f"n, max_draws, batch must be >= 1; got {n}, {max_draws}, {batch}")
    t = orient(delta, mode)
    states, values = [], []
    got = draws = hits = i = 0
    while got < n:
        size = min(batch, max_draws - draws)
        if size <= 0:
            vol = _volume(hits, draws, confidence)
            need = n / vol["estimate"] if hits else float("inf")
            raise ValueError(
                f"rejection_sample: max_draws={max_draws} uniform draws gave only {got} of the "
                f"n={n} states needed inside S_delta (delta={delta!r}, mode={mode!r}); estimated "
                f"volume of S_delta = {vol['estimate']:.4g} of the test box "
                f"({confidence:.0%} upper bound {vol['high']:.4g}); about {need:.4g} draws "
                f"would be needed (at least {n / vol['high']:.4g} even at the upper bound)")
        x = np.asarray(sample_uniform_fn(i, size))
        v = np.asarray(value_fn(x), dtype=np.float64).reshape(-1)
        if x.shape[0] != size or v.shape != (size,):
            raise ValueError(f"sample_uniform_fn/value_fn returned shapes {x.shape}, {v.shape}; "
                             f"expected ({size}, d) and ({size},)")
        mask = orient(v, mode) >= t
        draws, hits, i = draws + size, hits + int(mask.sum()), i + 1
        take = np.flatnonzero(mask)[: n - got]
        states.append(x[take])
        values.append(v[take])
        got += take.size
    vol = _volume(hits, draws, confidence)
    return RejectionSample(np.concatenate(states), np.concatenate(values), draws, vol)


# --------------------------------------------------------------------------- level sweep
def _batch(sample_values, violations, uniform_values, mode, base_level):
    s = orient(np.asarray(sample_values).reshape(-1), mode)
    viol = _flags("violations", violations, s.size)
    u = np.sort(orient(np.asarray(uniform_values).reshape(-1), mode))
    t0 = float(orient(base_level, mode))
    if s.size == 0 or u.size == 0:
        raise ValueError("need at least one sample value and one uniform value")
    if np.any(s < t0):
        raise ValueError(f"every sample must lie in S_base (base_level={base_level!r}, "
                         f"mode={mode!r}): the batch must be drawn from the set being shrunk")
    return s, viol, u, t0


def _rows(s_sorted, viol_scores, u_sorted, t, beta):
    t = np.asarray(t, dtype=np.float64)
    n = _count_at_least(s_sorted, t)
    k = _count_at_least(viol_scores, t)
    eps = np.asarray(scenario_epsilon(k, n, beta), dtype=np.float64).reshape(t.shape)
    vol = _count_at_least(u_sorted, t) / u_sorted.size
    return k.astype(np.int64), n.astype(np.int64), eps, vol


def level_sweep(sample_values, violations, uniform_values, beta, mode: str, *,
                base_level: float = 0.0, max_levels=None):
    """Per-level certificates from ONE batch of N rollouts drawn from S_base (paper Figs 1-2).

    sample_values (N,) learned V at the sampled states, violations (N,) bool,
    uniform_values (M,) V at uniform test-box states. Row k has the largest level set with
    exactly k violators inside: oriented level t_k = nextafter(v_(k+1), +inf) with v_(j) the
    j-th largest oriented violator score (k = K: t = base level); k values hidden inside a
    tie of violator scores are skipped. n_k = samples inside, epsilon_k =
    scenario_epsilon(k, n_k, beta) (valid for each level alone), volume_k = uniform fraction.
    Returns dict of (R,) arrays ``level, oriented_level, k, n, epsilon, volume`` plus meta.
    """
    s, viol, u, t0 = _batch(sample_values, violations, uniform_values, mode, base_level)
    vs = np.sort(s[viol])[::-1]                        # descending violator scores
    K = vs.size
    keep = np.ones(K, dtype=bool)
    keep[1:] = vs[:-1] > vs[1:]                         # exactly k violators strictly above
    t = np.concatenate([np.nextafter(vs[keep], np.inf), [t0]])
    if max_levels is not None and t.size > int(max_levels):
        t = t[np.unique(np.round(np.linspace(0, t.size - 1, max(int(max_levels), 2))).astype(int))]
    k, n, eps, vol = _rows(np.sort(s), vs[::-1].copy(), u, t, beta)
    return {"level": mode_sign(mode) * t, "oriented_level": t, "k": k, "n": n,
            "epsilon": eps, "volume": vol, "beta": float(beta), "mode": mode,
            "n_total": int(s.size), "base_level": float(base_level), "method": "per_level"}


def _row(sweep, i, **extra):
    out = {"level": float(sweep["level"][i]), "k": int(sweep["k"][i]), "n": int(sweep["n"][i]),
           "epsilon": float(sweep["epsilon"][i]), "beta": float(sweep["beta"]),
           "volume": float(sweep["volume"][i])}
    out.update(extra)
    return out


def largest_volume_at(sweep, epsilon_target):
    """Row with the largest volume among rows with epsilon <= target (None if none).

    This is the paper's per-level selection: its epsilon is NOT valid after selecting."""
    ok = np.flatnonzero(np.asarray(sweep["epsilon"]) <= epsilon_target)
    if ok.size == 0:
        return None
    i = ok[np.lexsort((sweep["epsilon"][ok], -sweep["volume"][ok]))[0]]
    return _row(sweep, i, method="per_level (not valid after selection)")


# ----------------------------------------------------------------- valid final certificates
def level_grid(uniform_values, mode: str, *, base_level: float = 0.0, num: int = 32,
               min_fraction=None):
    """Levels fixed before any rollout: volume quantiles of the uniform values inside S_base.

    Set j holds a fraction f_j of the uniform points inside S_base, f_j linear from
    ``min_fraction`` (default 1/num) to 1 (the last level is base_level itself). Returned in
    V units, ordered from the smallest set to the largest (the fixed-sequence order).
    """
    u = orient(np.asarray(uniform_values).reshape(-1), mode)
    t0 = float(orient(base_level, mode))
    desc = np.sort(u[u >= t0])[::-1]
    if desc.size == 0:
        raise ValueError("no uniform sample lies inside S_base: cannot build a level grid")
    num = int(num)
    f_min = 1.0 / num if min_fraction is None else float(min_fraction)
    frac = np.linspace(min(max(f_min, 0.0), 1.0), 1.0, num)
    m = np.clip(np.ceil(frac * desc.size).astype(np.int64), 1, desc.size)
    t = desc[m - 1]
    t[-1] = t0
    t = t[np.concatenate([[True], t[1:] < t[:-1]])]     # strictly growing sets
    return mode_sign(mode) * t


def _grid_rows(sample_values, violations, uniform_values, beta, mode, levels, base_level):
    s, viol, u, t0 = _batch(sample_values, violations, uniform_values, mode, base_level)
    t = orient(np.asarray(levels, dtype=np.float64).reshape(-1), mode)
    if t.size == 0 or np.any(t < t0):
        raise ValueError("levels must be non-empty and inside S_base")
    k, n, eps, vol = _rows(np.sort(s), np.sort(s[viol]), u, t, beta)
    return {"level": mode_sign(mode) * t, "k": k, "n": n, "epsilon": eps, "volume": vol,
            "beta": float(beta)}


@functools.lru_cache(maxsize=256)
def _start_size(epsilon: float, beta: float, rate: float) -> int:
    """An n (doubling, then bisection) with eps(floor(rate eps n), n, beta) <= eps: a set of
    that many samples passes when its violation rate is rate * epsilon. The test is not
    monotone in n (the floor jumps), so this n is near the smallest, not always it; it only
    places the first set of the fixed sequence (power), never validity."""
    def passes(n):
        return scenario_epsilon(math.floor(rate * epsilon * n), n, beta) <= epsilon
    lo, hi = 0, int(min_samples(epsilon, beta))
    while not passes(hi):
        lo, hi = hi, 2 * hi
    while hi - lo > 1:
        mid = (lo + hi) // 2
        lo, hi = (lo, mid) if passes(mid) else (mid, hi)
    return hi


def _default_grid(uniform_values, mode, base_level, num, n_total, epsilon, beta, rate):
    # smallest set: expected to hold enough samples to pass at violation rate rate * epsilon;
    # when even S_base cannot hold that many, 10% more than the fewest samples that can pass
    # at all (k = 0; the margin absorbs the binomial spread of the count in the first set).
    # Both depend only on (n_total, epsilon, beta, rate), fixed before the rollouts.
    size = _start_size(float(epsilon), float(beta), float(rate))
    if size > n_total:
        size = math.ceil(1.1 * int(min_samples(float(epsilon), float(beta))))
    f_min = min(1.0, size / n_total)
    return level_grid(uniform_values, mode, base_level=base_level, num=num, min_fraction=f_min)


def _nothing(method, beta, **extra):
    return dict(level=None, k=None, n=None, epsilon=None, beta=float(beta), volume=0.0,
                method=method, certified=False, **extra)


def fixed_sequence_certificate(sample_values, violations, uniform_values, beta, mode: str,
                               epsilon: float, *, levels=None, base_level: float = 0.0,
                               num: int = 32, start_rate: float = 0.5):
    """Fixed-sequence test of H_j: "unsafe fraction of S_j > epsilon", each at full beta,
    in the pre-set order of ``levels``, stopping at the first failure; certifies the last
    level passed, with ``epsilon`` = the target (``epsilon_level`` is informational).

    Default grid: ``num`` levels of ``level_grid`` from the smallest set expected to hold
    enough of the N samples to pass at a violation rate ``start_rate * epsilon`` (or, when N
    is too small for that, 1.1 x the fewest samples that can pass at all, ``min_samples``) up to
    S_base (the start only affects power, never validity). Valid (P(certified set has unsafe
    fraction > epsilon) <= beta) because grid, order and target are fixed before the
    rollouts, and a false certificate needs the first true null j* in the order to be
    rejected, which has probability <= beta given n_{j*} (those samples are i.i.d. uniform on
    S_{j*}). Choose ``epsilon`` before looking at the rollouts.
    """
    if levels is None:
        levels = _default_grid(uniform_values, mode, base_level, num,
                               np.asarray(sample_values).size, epsilon, beta, start_rate)
    g = _grid_rows(sample_values, violations, uniform_values, beta, mode, levels, base_level)
    passed = g["epsilon"] <= epsilon
    first_fail = int(np.argmin(passed)) if not np.all(passed) else passed.size
    info = {"tested": min(first_fail + 1, passed.size), "grid_size": int(passed.size)}
    if first_fail == 0:
        return _nothing("fixed_sequence", beta, **info)
    j = first_fail - 1
    return {"level": float(g["level"][j]), "k": int(g["k"][j]), "n": int(g["n"][j]),
            "epsilon": float(epsilon), "epsilon_level": float(g["epsilon"][j]),
            "beta": float(beta), "volume": float(g["volume"][j]), "method": "fixed_sequence",
            "certified": True, **info}


def bonferroni_certificate(sample_values, violations, uniform_values, beta, mode: str,
                           epsilon: float, *, levels=None, base_level: float = 0.0,
                           num: int = 32):
    """Bonferroni: every level of a fixed grid of G levels (default ``level_grid``, volume
    fractions 1/num .. 1) gets beta / G, so all G bounds hold together with probability
    >= 1 - beta and the largest-volume level with epsilon_j <= target may be chosen and
    reported with its own epsilon_j."""
    if levels is None:
        levels = level_grid(uniform_values, mode, base_level=base_level, num=num)
    G = int(np.asarray(levels).size)
    g = _grid_rows(sample_values, violations, uniform_values, beta / G, mode, levels,
                   base_level)
    ok = np.flatnonzero(g["epsilon"] <= epsilon)
    if ok.size == 0:
        return _nothing("bonferroni", beta, grid_size=G)
    j = ok[np.lexsort((g["epsilon"][ok], -g["volume"][ok]))[0]]
    return {"level": float(g["level"][j]), "k": int(g["k"][j]), "n": int(g["n"][j]),
            "epsilon": float(g["epsilon"][j]), "beta": float(beta),
            "beta_per_level": float(beta / G), "volume": float(g["volume"][j]),
            "method": "bonferroni", "certified": True, "grid_size": G}


#: Valid final certificates of ``certify_after_sweep``.
FINAL_CERTIFICATES = ("auto", "sequence_or_bonferroni", "fixed_sequence", "adaptive_sequence", "split",
                      "bonferroni", "recertify")


def auto_certificate_method(n: int, epsilon: float, beta: float, *, fallback: bool = True) -> str:
    """The procedure ``"auto"`` stands for, from ``(N, epsilon, beta)`` alone (fixed before any
    rollout, so the choice keeps validity): ``sequence_or_bonferroni`` when ``beta <=
    AUTO_FALLBACK_MAX_BETA`` (halving beta then costs little, and Bonferroni rescues a failed
    first set); otherwise ``adaptive_sequence`` when ``N`` is at least
    ``AUTO_ADAPTIVE_MIN_RATIO`` times the fewest samples that can certify at all, else
    ``fixed_sequence`` (sample-starved: splitting off a quarter costs more than it gains)."""
    if fallback and beta <= AUTO_FALLBACK_MAX_BETA:
        return "sequence_or_bonferroni"
    enough = n >= AUTO_ADAPTIVE_MIN_RATIO * int(min_samples(float(epsilon), float(beta)))
    return "adaptive_sequence" if enough else "fixed_sequence"
#: Share of the N samples that ``split_certificate`` spends on choosing the level.
SPLIT_SELECT_FRACTION = 0.25
#: ``"auto"`` runs ``adaptive_sequence`` when N is at least this many times ``min_samples(eps, beta)``
#: (then a quarter of the samples can choose where to start), else ``fixed_sequence``.
AUTO_ADAPTIVE_MIN_RATIO = 4.0
#: ``"auto"`` adds the Bonferroni fallback (each test at ``beta / 2``) at or below this beta.
AUTO_FALLBACK_MAX_BETA = 1e-6
#: Bumped whenever a certificate procedure changes: cached study results record it.
PROCEDURES_REVISION = 2


def _selection_size(select_fraction, total: int) -> int:
    n_a = int(math.floor(float(select_fraction) * total))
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


def split_certificate(sample_values, violations, uniform_values, beta, mode: str, epsilon: float, *,
                      select_fraction: float = SPLIT_SELECT_FRACTION, base_level: float = 0.0):
    """Choose the level on the first ``select_fraction`` of the samples, test it on the rest.

    Selection (first part, ``N_A`` samples): among the per-level sweep levels of that part,
    the largest-volume one predicted to pass on the test part, where the prediction scales
    its counts to the test part's size (``k_B = k_A N_B / N_A``, ``n_B = n_A N_B / N_A``) and
    adds two Poisson standard deviations to ``k_B``; if none is predicted to pass, the one
    with the smallest predicted epsilon. Test (the other ``N_B`` samples, in draw order):
    ``epsilon_B = scenario_epsilon(k_B, n_B, beta)`` of the chosen set; certified iff
    ``epsilon_B <= epsilon``.

    Valid (P(certified set has unsafe fraction > epsilon) <= beta) for any selection rule:
    the chosen level depends only on the first part and the uniform values, and the test
    part's samples inside the chosen set are i.i.d. uniform on it, independent of the choice.
    The proportion is fixed in advance; the samples must be in draw order (i.i.d.).
    """
    s, viol, u, t0 = _batch(sample_values, violations, uniform_values, mode, base_level)
    n_a = _selection_size(select_fraction, s.size)
    sign = mode_sign(mode)
    pick = level_sweep(sign * s[:n_a], viol[:n_a], sign * u, beta, mode, base_level=base_level)
    eps_pred = _predicted_epsilon(pick["k"], pick["n"], (s.size - n_a) / n_a, beta)
    ok = np.flatnonzero(eps_pred <= epsilon)
    j = ok[np.argmax(pick["volume"][ok])] if ok.size else int(np.argmin(eps_pred))
    t = pick["oriented_level"][j]
    test_s, test_v = s[n_a:], viol[n_a:]
    inside_b = test_s >= t
    n_b, k_b = int(inside_b.sum()), int((inside_b & test_v).sum())
    info = {"select_fraction": float(select_fraction), "n_select": n_a, "n_test": int(s.size - n_a),
            "predicted_epsilon": float(eps_pred[j])}
    if n_b == 0:
        return _nothing("split", beta, **info)
    eps_b = float(scenario_epsilon(k_b, n_b, beta))
    if eps_b > epsilon:
        return _nothing("split", beta, epsilon_level=eps_b, **info)
    return {"level": float(sign * t), "k": k_b, "n": n_b, "epsilon": float(epsilon), "epsilon_level": eps_b,
            "beta": float(beta), "volume": float(np.mean(u >= t)), "method": "split", "certified": True, **info}


def adaptive_sequence_certificate(sample_values, violations, uniform_values, beta, mode: str, epsilon: float, *,
                                  select_fraction: float = SPLIT_SELECT_FRACTION, base_level: float = 0.0,
                                  num: int = 32):
    """A fixed-sequence test on the last ``1 - select_fraction`` of the samples whose START is
    chosen on the first part.

    Levels: the ``num`` volume quantiles of ``level_grid`` (fixed before the rollouts). On
    the first part, each level's epsilon is predicted for the test part's size (counts
    scaled by ``N_B / N_A``); the start is the level with the smallest predicted epsilon
    (ties: the larger set). On the test part, the levels from the start outwards (growing
    sets, up to ``S_base``) are tested in order at full ``beta``, stopping at the first
    failure; the last level passed is certified.

    Valid: the order is a function of the first part and the uniform values only, and a
    fixed sequence at full beta is valid for any order fixed independently of the test data.
    It keeps the fixed sequence's reach to larger sets while its start, unlike a pre-set
    smallest set, avoids a risky core (violations inside the set rather than at its edge).
    """
    s, viol, u, t0 = _batch(sample_values, violations, uniform_values, mode, base_level)
    n_a = _selection_size(select_fraction, s.size)
    sign = mode_sign(mode)
    levels = level_grid(sign * u, mode, base_level=base_level, num=num)
    first = _grid_rows(sign * s[:n_a], viol[:n_a], sign * u, beta, mode, levels, base_level)
    eps_pred = _predicted_epsilon(first["k"], first["n"], (s.size - n_a) / n_a, beta)
    start = int(np.flatnonzero(eps_pred == eps_pred.min())[-1])  # levels go from small to large sets
    order = levels[start:]
    g = _grid_rows(sign * s[n_a:], viol[n_a:], sign * u, beta, mode, order, base_level)
    passed = g["epsilon"] <= epsilon
    first_fail = int(np.argmin(passed)) if not np.all(passed) else passed.size
    info = {"select_fraction": float(select_fraction), "n_select": n_a, "n_test": int(s.size - n_a),
            "start_volume": float(g["volume"][0]), "tested": min(first_fail + 1, passed.size),
            "sequence_length": int(passed.size)}
    if first_fail == 0:
        return _nothing("adaptive_sequence", beta, **info)
    j = first_fail - 1
    return {"level": float(g["level"][j]), "k": int(g["k"][j]), "n": int(g["n"][j]), "epsilon": float(epsilon),
            "epsilon_level": float(g["epsilon"][j]), "beta": float(beta), "volume": float(g["volume"][j]),
            "method": "adaptive_sequence", "certified": True, **info}


def sequence_or_bonferroni_certificate(sample_values, violations, uniform_values, beta, mode: str,
                                       epsilon: float, *, base_level: float = 0.0, num: int = 32):
    """The larger of two certificates at ``beta / 2`` each: the sequence test (adaptive or
    fixed, as ``auto_certificate_method`` picks for ``(N, epsilon, beta / 2)``) and Bonferroni.

    Valid by the union bound: the reported set is wrong only if one of the two is, which has
    probability at most ``beta / 2 + beta / 2``. It guards the sequence test's one weakness (a
    first set that fails stops it, even when other sets pass) at the price of halving
    ``beta``, which costs ``ln 2`` nats of evidence: little at small ``beta``.
    """
    n = np.asarray(sample_values).size
    args = (sample_values, violations, uniform_values, beta / 2, mode, epsilon)
    seq_method = auto_certificate_method(n, epsilon, beta / 2, fallback=False)
    seq = (adaptive_sequence_certificate(*args, base_level=base_level, num=num) if seq_method == "adaptive_sequence"
           else fixed_sequence_certificate(*args, base_level=base_level, num=num))
    bonf = bonferroni_certificate(*args, base_level=base_level, num=num)
    best = max((seq, bonf), key=lambda c: c["volume"] if c.get("certified") else -1.0)
    return {**best, "beta": float(beta), "beta_each": float(beta / 2), "method": "sequence_or_bonferroni",
            "chosen": best["method"], "sequence_volume": seq["volume"] if seq.get("certified") else 0.0,
            "bonferroni_volume": bonf["volume"] if bonf.get("certified") else 0.0}


def volume_interval(uniform_values, level, mode: str, *, confidence: float = 0.95) -> dict:
    """Exact (Clopper-Pearson) interval on the volume of ``S_level`` from the uniform values;
    ``level`` None (nothing certified) gives the empty set, volume 0 exactly."""
    u = np.asarray(uniform_values).reshape(-1)
    if level is None:
        return {"estimate": 0.0, "low": 0.0, "high": 0.0, "count": 0, "total": int(u.size),
                "confidence": float(confidence)}
    return volume_fraction(u, level, mode, confidence=confidence)


def paired_volume_difference(inside_a, inside_b, *, confidence: float = 0.95) -> dict:
    """``vol(B) - vol(A)`` of two sets from membership flags on the SAME uniform points, with
    Tango's score interval for paired proportions (``certificates.paired_difference_interval``;
    it uses the discordant counts ``n_ab`` in A only and ``n_ba`` in B only,
    ``d = (n_ba - n_ab) / n``). Its width is positive even when no point is discordant
    (``+- z^2 / (n + z^2)``). Approximate (a score interval): its coverage is measured in
    ``benchmarks/interval_coverage.py``."""
    a, b = _flags("inside_a", inside_a), _flags("inside_b", inside_b)
    if a.shape != b.shape or a.size == 0:
        raise ValueError(f"inside_a and inside_b must be non-empty and of one shape; got {a.shape}, {b.shape}")
    n = a.size
    only_a, only_b = int(np.sum(a & ~b)), int(np.sum(b & ~a))
    both = int(np.sum(a & b))
    d = (only_b - only_a) / n
    low, high = paired_difference_interval(both, only_b, only_a, n - both - only_a - only_b, confidence)
    return {"estimate": d, "low": float(low), "high": float(high), "confidence": float(confidence),
            "only_first": only_a, "only_second": only_b, "total": n,
            "method": "Tango score interval for paired proportions (same uniform points)"}


def _draw(draw_and_rollout_fn, level, n, r, mode):
    values, viol = draw_and_rollout_fn(level, n, r)
    values = np.asarray(values, dtype=np.float64).reshape(-1)
    viol = _flags("violations", viol, n)
    if values.shape != (n,):
        raise ValueError(f"draw_and_rollout_fn must return ({n},) values; got {values.shape}")
    if not np.all(inside(values, level, mode)):
        raise ValueError(f"draw_and_rollout_fn returned states outside S_level (level={level!r})")
    return values, viol


def recertify(level, draw_and_rollout_fn, mode: str, n: int, beta, *, epsilon=None, uniform_values=None,
              round_index: int = 0):
    """Certify ``level`` on n FRESH samples: ``draw_and_rollout_fn(level, n, round_index)
    -> (values (n,), violations (n,) bool)`` drawn uniformly from S_level. Valid for any
    level chosen on other data, since the fresh batch is independent of that choice.

    ``certified`` is whether the fresh epsilon meets the target ``epsilon`` (``None``
    without a target: the bound is reported, nothing is claimed at a target)."""
    n = int(n)
    _, viol = _draw(draw_and_rollout_fn, level, n, round_index, mode)
    k = int(viol.sum())
    vol = (float(np.mean(inside(np.asarray(uniform_values).reshape(-1), level, mode)))
           if uniform_values is not None else float("nan"))
    eps = float(scenario_epsilon(k, n, beta))
    return {"level": float(level), "k": k, "n": n, "epsilon": eps,
            "beta": float(beta), "volume": vol, "method": "recertified on fresh samples",
            "certified": None if epsilon is None else bool(eps <= epsilon), "epsilon_target": epsilon}


def certify_after_sweep(sample_values, violations, uniform_values, beta, mode: str,
                        epsilon: float, *, method: str = "fixed_sequence", levels=None,
                        base_level: float = 0.0, num: int = 32, start_rate: float = 0.5,
                        draw_and_rollout_fn=None, n_fresh=None):
    """Valid final certificate after looking at the sweep: ``fixed_sequence`` (default here),
    ``adaptive_sequence``, ``split``, ``bonferroni``, ``auto`` (``auto_certificate_method``:
    what ``VerifySettings`` uses) or ``recertify`` (pick the per-level winner on this batch,
    then certify it on ``n_fresh`` fresh samples from ``draw_and_rollout_fn``)."""
    args = (sample_values, violations, uniform_values, beta, mode, epsilon)
    kw = dict(levels=levels, base_level=base_level, num=num)
    if method == "auto":
        method = auto_certificate_method(np.asarray(sample_values).size, epsilon, beta)
    if method == "sequence_or_bonferroni":
        return sequence_or_bonferroni_certificate(*args, base_level=base_level, num=num)
    if method == "fixed_sequence":
        return fixed_sequence_certificate(*args, start_rate=start_rate, **kw)
    if method == "bonferroni":
        return bonferroni_certificate(*args, **kw)
    if method == "split":
        return split_certificate(*args, base_level=base_level)
    if method == "adaptive_sequence":
        return adaptive_sequence_certificate(*args, base_level=base_level, num=num)
    if method == "recertify":
        if draw_and_rollout_fn is None:
            raise ValueError("method='recertify' needs draw_and_rollout_fn")
        sweep = level_sweep(sample_values, violations, uniform_values, beta, mode,
                            base_level=base_level)
        pick = largest_volume_at(sweep, epsilon)
        if pick is None:
            return _nothing("recertified on fresh samples", beta)
        n = int(n_fresh) if n_fresh is not None else int(np.asarray(sample_values).size)
        return recertify(pick["level"], draw_and_rollout_fn, mode, n, beta, epsilon=epsilon,
                         uniform_values=uniform_values, round_index=1)
    raise ValueError(f"method must be one of {FINAL_CERTIFICATES}; got {method!r}")


# ---------------------------------------------------------------------- iterative baseline
def iterative_baseline(draw_and_rollout_fn, mode: str, epsilon: float, beta: float,
                       rounds: int = 5, *, n=None, uniform_values=None):
    """ICRA 2023 iterative scenario verification (SPEC 5).

    Each round r draws ``n`` (default ``iterative_sample_size(epsilon, beta)``) fresh
    samples via ``draw_and_rollout_fn(level, n, r) -> (values, violations)`` from S_level,
    starting from the whole box (level -inf for avoid, +inf for reach). With violations the
    level moves just beyond the most extreme violator (avoid: nextafter(max V, +inf); reach:
    nextafter(min V, -inf)), so that violator is excluded; a clean round stops. ``epsilon``
    in the result is scenario_epsilon(0, n, beta) for a clean final round, else NaN (the
    last level was never re-tested). The rounds are sequential tests, so the certificate
    holds at confidence 1 - rounds * beta (``beta_union``; union bound over rounds).
    """
    n = iterative_sample_size(epsilon, beta) if n is None else int(n)
    sign = mode_sign(mode)
    t, k_per_round, clean = -np.inf, [], False
    for r in range(int(rounds)):
        values, viol = _draw(draw_and_rollout_fn, float(sign * t), n, r, mode)
        k_per_round.append(int(viol.sum()))
        if not viol.any():
            clean = True
            break
        t = float(np.nextafter(np.max(orient(values[viol], mode)), np.inf))
    level = float(sign * t)
    out = {"level": level, "rounds": len(k_per_round), "final_round_clean": clean,
           "k_per_round": k_per_round, "n": n,
           "epsilon": float(scenario_epsilon(0, n, beta)) if clean else float("nan"),
           "beta": float(beta), "beta_union": float(min(1.0, int(rounds) * beta)),
           "method": "iterative (ICRA 2023)",
           "note": ("final level passed a clean round of fresh samples" if clean else
                    f"no clean round in {len(k_per_round)} rounds: the final level was never "
                    "re-tested, so it carries no certificate")}
    if uniform_values is not None:
        out["volume"] = float(np.mean(inside(np.asarray(uniform_values).reshape(-1), level, mode)))
    return out
