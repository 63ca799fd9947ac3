"""Certificates (docs/method.md §5) against an independent high-precision binomial tail (mpmath)."""

from __future__ import annotations

import json
import math
from fractions import Fraction

import mpmath as mp
import numpy as np
import pytest
from scipy import special as sc
from scipy import stats

from reachjax.certificates import scenario as C

mp.mp.dps = 60


# --------------------------------------------------------------------- mpmath reference
def mp_log_tail(k, n, e=None, w=None):
    """log P(Bin(n, e) <= k) = log sum_{i<=k} C(n,i) e^i (1-e)^(n-i), 60 digits.

    ``w = 1 - e`` may be given instead of ``e`` (exact for e near 1). Summed downwards from
    i = k, stopping once the geometric bound on the remaining terms is below 1e-63.
    """
    k, n = int(k), int(n)
    e = mp.mpf(e) if w is None else 1 - mp.mpf(w)
    w = 1 - e if w is None else mp.mpf(w)
    if k >= n:
        return mp.mpf(0)
    log_term = (mp.loggamma(n + 1) - mp.loggamma(k + 1) - mp.loggamma(n - k + 1)
                + k * mp.log(e) + (n - k) * mp.log(w))
    q, total, term, tol = w / e, mp.mpf(1), mp.mpf(1), mp.mpf(10) ** -63
    for i in range(k, 0, -1):
        r = i * q / (n - i + 1)
        term *= r
        total += term
        if r < 1 and term * r / (1 - r) < tol * total:
            break
    return log_term + mp.log(total)


def mp_tail_at(k, n, e):
    """Tail at float64 e, with the exact complement when e >= 1/2."""
    return mp_log_tail(k, n, w=1.0 - e) if e >= 0.5 else mp_log_tail(k, n, e=e)


def mp_root(k, n, beta):
    """Independent root of the tail equation by bisection in log(e) (no float64 input)."""
    lb = mp.log(mp.mpf(beta))
    lo, hi = mp.mpf(-800), mp.mpf(0)       # log e; tail(e -> 0) = 1 > beta, tail(1) = 0
    for _ in range(200):
        mid = (lo + hi) / 2
        if mp_log_tail(k, n, e=mp.exp(mid)) > lb:
            lo = mid
        else:
            hi = mid
        if hi - lo < mp.mpf(10) ** -25:
            break
    return mp.exp(hi)


def assert_certified(k, n, beta, eps, rel=1e-9):
    """eps is conservative (true tail <= beta) and within rel of the exact root."""
    lb = mp.log(mp.mpf(beta))
    if eps == 1.0:  # the root rounds to 1: the float below must fail, or w tiny
        below = float(np.nextafter(1.0, 0.0))
        assert k == n or mp_log_tail(k, n, w=1.0 - below) > lb
        return
    assert mp_tail_at(k, n, eps) <= lb, (k, n, beta, eps)
    if eps < 0.5:
        lower = eps * (1 - rel)
    else:
        lower = 1 - (1 - eps) * (1 + rel)
    lower = min(lower, float(np.nextafter(np.nextafter(eps, 0.0), 0.0)))
    assert mp_tail_at(k, n, lower) > lb, (k, n, beta, eps)


# ------------------------------------------------------------------------- reference values
@pytest.mark.parametrize("k, n, beta, printed", [
    (0, 75683, 1e-16, "4.86666702e-4"),
    (10, 75683, 1e-16, "8.37407367e-4"),
    (731, 3684118, 0.1, "2.08157380e-4"),
    (731, 3684118, 1e-16, "2.65221987e-4"),
    (0, 3684118, 1e-16, "9.99999926e-6"),
])
def test_spec_reference_values(k, n, beta, printed):
    eps = C.scenario_epsilon(k, n, beta)
    assert isinstance(eps, float)
    assert f"{eps:.8e}".replace("e-0", "e-") == printed
    assert_certified(k, n, beta, eps, rel=1e-10)


GRID = [
    (731, 3684118, 1e-16), (731, 3684118, 0.1), (750, 10 ** 7, 1e-16),
    (10 ** 5, 10 ** 9, 1e-16), (5, 100, 0.05),
    (0, 100, 1e-300), (10, 1000, 1e-300), (100, 10 ** 5, 1e-300), (3, 40, 1e-300),
    (0, 10 ** 10, 1e-16), (5, 10 ** 10, 1e-16), (40, 10 ** 10, 1e-300), (1000, 10 ** 10, 1e-16),
    (10 ** 6, 10 ** 10, 1e-16), (10 ** 6, 10 ** 10, 1e-300), (10 ** 6, 2 * 10 ** 6, 0.5),
    (18, 35, 1e-93), (0, 5, 1e-300), (99, 100, 0.05), (0, 1, 0.5),
]


@pytest.mark.parametrize("k, n, beta", GRID)
def test_against_mpmath_grid(k, n, beta):
    assert_certified(k, n, beta, C.scenario_epsilon(k, n, beta))


def test_all_k_at_icra_sample_size_vectorised():
    k = np.arange(101)
    eps = C.scenario_epsilon(k, 75683, 1e-16)
    assert isinstance(eps, np.ndarray) and eps.dtype == np.float64 and eps.shape == (101,)
    assert np.all(np.diff(eps) > 0)
    for ki in range(101):
        assert eps[ki] == C.scenario_epsilon(ki, 75683, 1e-16)   # vector == scalar path
        assert_certified(ki, 75683, 1e-16, eps[ki])


@pytest.mark.parametrize("k, n, beta", [(0, 75683, 1e-16), (2, 75683, 1e-16), (5, 100, 0.05),
                                        (50, 75683, 1e-16), (10, 1000, 1e-300)])
def test_independent_root(k, n, beta):
    root = mp_root(k, n, beta)
    eps = C.scenario_epsilon(k, n, beta)
    assert abs(eps - root) / root < 1e-12 and eps >= root * (1 - 1e-15)


def test_k_equals_n_and_integral_inputs():
    assert C.scenario_epsilon(7, 7, 0.1) == 1.0
    assert C.scenario_epsilon(np.int64(0), 1e7, 1e-16) == C.scenario_epsilon(0, 10 ** 7, 1e-16)
    out = C.scenario_epsilon(np.array([0, 3]), np.array([3, 3]), 0.5)
    assert out[1] == 1.0 and 0 < out[0] < 1


# ----------------------------------------------------------------------------- the traps
def test_naive_one_minus_beta_is_anti_conservative():
    k, n, beta = 0, 75683, 1e-16
    naive = sc.betaincinv(k + 1, n - k, 1 - beta)     # 1 - 1e-16 rounds to 1 - 1.11e-16
    eps = C.scenario_epsilon(k, n, beta)
    assert naive < eps * (1 - 1e-3)                    # ~0.3% too small ...
    assert mp_tail_at(k, n, naive) > mp.log(mp.mpf(beta))   # ... and the bound fails
    assert 1 - sc.betainc(k + 1, n - k, eps) in (0.0, 2.0 ** -53, 2.0 ** -52)  # 1 - I floors


def test_float32_is_unusable():
    e32 = np.float32(C.scenario_epsilon(731, 3684118, 1e-16))
    assert abs(float(e32) - C.scenario_epsilon(731, 3684118, 1e-16)) > 1e-12


# -------------------------------------------------------------------------------- Lemma 1
LEMMA_GRID = [(k, n, b) for (k, n) in [(0, 75683), (10, 75683), (100, 75683), (731, 3684118),
                                       (0, 10 ** 10), (5, 10 ** 10), (10 ** 5, 10 ** 9),
                                       (5, 100), (99, 100), (18, 35)]
              for b in (1e-16, 0.1, 1e-300)]


def test_lemma1_scenario_equals_conformal():
    k, n, b = (np.array(x, dtype=float) for x in zip(*LEMMA_GRID, strict=True))
    scen = C.scenario_epsilon(k, n, b)
    conf = C.conformal_epsilon(k, n, b)
    assert np.all(np.abs(scen - conf) <= 1e-12 * scen)
    w = C.safe_fraction_quantile(b, k, n)          # beta-quantile of Beta(n-k, k+1)
    assert np.all(np.abs((1 - w) - scen) <= 2.0 ** -52)
    assert np.all(w <= 1 - scen + 2.0 ** -53)      # quantile rounded down (conservative)


@pytest.mark.parametrize("k, n, beta", [(0, 75683, 1e-16), (10, 75683, 1e-16), (5, 100, 0.05),
                                        (100, 5000, 1e-300), (3, 10, 0.2)])
def test_lemma1_via_mpmath_beta_integral(k, n, beta):
    """Beta(n-k, k+1) cdf (regularised incomplete beta integral) at 1 - eps equals beta."""
    eps = C.conformal_epsilon(k, n, beta)
    cdf = mp.betainc(n - k, k + 1, 0, 1 - mp.mpf(eps), regularized=True)
    assert abs(cdf / mp.mpf(beta) - 1) < 1e-9


def test_safe_fraction_law():
    k, n = 731, 3684118
    a, b = C.safe_fraction_params(k, n)
    assert (a, b) == (n - k, k + 1)
    assert C.safe_fraction_mean(k, n) == pytest.approx((n - k) / (n + 1), rel=1e-15)
    q = C.safe_fraction_quantile(1e-16, k, n)
    assert C.safe_fraction_cdf(q, k, n) == pytest.approx(1e-16, rel=1e-6)
    x = C.safe_fraction_mean(k, n) + np.sqrt(k + 1) / n * np.linspace(-3, 3, 7)
    h = 1e-9
    num = (C.safe_fraction_cdf(x + h, k, n) - C.safe_fraction_cdf(x - h, k, n)) / (2 * h)
    assert np.allclose(C.safe_fraction_pdf(x, k, n), num, rtol=1e-4)
    for p in (1e-300, 1e-16, 0.05, 0.5, 0.9):
        w = C.safe_fraction_quantile(p, 3, 50)
        assert C.safe_fraction_cdf(w, 3, 50) == pytest.approx(p, rel=1e-9)


def test_safe_fraction_is_beta_distributed():
    """Theorem 2: coverage of the threshold left after discarding k of N uniform scores."""
    rng = np.random.default_rng(7)
    n, k = 60, 4
    scores = np.sort(rng.random((4000, n)), axis=1)
    coverage = scores[:, n - k - 1]          # F(threshold) for uniform scores
    p = stats.kstest(coverage, lambda x: C.safe_fraction_cdf(x, k, n)).pvalue
    assert p > 1e-3
    assert abs(coverage.mean() - C.safe_fraction_mean(k, n)) < 4 * coverage.std() / 60


# ---------------------------------------------------------------- conformal == scenario
def conformal_threshold_bruteforce(scores, alpha):
    """Split conformal: smallest t among scores with #{s <= t} >= (N + 1)(1 - alpha)."""
    need = (len(scores) + 1) * (1 - Fraction(alpha))
    for t in np.sort(scores):
        if int(np.sum(scores <= t)) >= need:
            return t
    return np.inf


def test_conformal_reduction_equals_scenario_discarding():
    rng = np.random.default_rng(3)
    checked = 0
    for _ in range(300):
        n = int(rng.integers(5, 200))
        if rng.random() < 0.5:
            alpha = float(rng.uniform(0.0, 0.5))
        else:  # right at the ceiling boundaries, where float rounding would bite
            alpha = float(int(rng.integers(1, n + 1)) / (n + 1))
        scores = rng.standard_normal(n)
        k = C.conformal_discard_count(n, alpha)
        conf = conformal_threshold_bruteforce(scores, alpha)
        if k < 0:
            assert conf == np.inf
            continue
        scen = np.sort(scores)[n - k - 1]      # largest score left after discarding k
        assert conf == scen
        assert (n - k) / (n + 1) >= 1 - alpha  # marginal coverage (mean of Beta(n-k, k+1))
        checked += 1
    assert checked > 200


# --------------------------------------------------------------------------------- inverses
@pytest.mark.parametrize("k, n, beta", [(0, 75683, 1e-16), (10, 75683, 1e-16),
                                        (731, 3684118, 1e-16), (5, 100, 0.05),
                                        (1000, 10 ** 8, 1e-300)])
def test_inverses_round_trip(k, n, beta):
    eps = C.scenario_epsilon(k, n, beta)
    assert C.max_violations(n, eps, beta) == k
    assert C.max_violations(n, float(np.nextafter(eps, 0.0)), beta) == k - 1
    assert C.min_samples(eps, beta, k) == n


def test_inverses_misc():
    kmax = C.max_violations(3684118, 1e-4, 1e-16)
    assert C.scenario_epsilon(kmax, 3684118, 1e-16) <= 1e-4
    assert C.scenario_epsilon(kmax + 1, 3684118, 1e-16) > 1e-4
    assert C.max_violations(100, 1e-3, 1e-16) == -1
    assert list(C.max_violations(np.array([75683, 3684118]), 1e-3, 1e-16)) == [
        C.max_violations(75683, 1e-3, 1e-16), C.max_violations(3684118, 1e-3, 1e-16)]
    for eps, beta in [(1e-3, 1e-16), (1e-4, 1e-16), (0.05, 0.05), (1e-6, 1e-300)]:
        exact = mp.ceil(mp.log(mp.mpf(beta)) / mp.log1p(-mp.mpf(eps)))   # k = 0 closed form
        assert C.min_samples(eps, beta) == int(exact)


def test_iterative_sample_size_is_the_exact_per_round_size():
    """Smallest N with (1 - eps)^N <= beta, against mpmath (and min_samples at k = 0)."""
    assert C.iterative_sample_size(1e-3, 1e-16) == 36823 == C.min_samples(1e-3, 1e-16)
    assert C.iterative_sample_size(1e-5, 1e-16) == 3_684_118  # the paper's N for its grey point
    assert C.iterative_sample_size(0.5, 0.25) == 2  # (1/2)^2 = 1/4 exactly: the boundary counts
    rng = np.random.default_rng(11)
    eps = 10 ** rng.uniform(-6, -1, 200)
    beta = 10 ** rng.uniform(-300, -1, 200)
    got = C.iterative_sample_size(eps, beta)
    assert got.dtype == np.int64
    for e, b, g in zip(eps, beta, got, strict=True):
        ref = mp.ceil(mp.log(mp.mpf(b)) / mp.log1p(-mp.mpf(e)))
        assert g == int(ref)
        assert (1 - mp.mpf(e)) ** int(g) <= mp.mpf(b) < (1 - mp.mpf(e)) ** (int(g) - 1)


def test_iterative_sample_size_of_a_tiny_epsilon_is_a_correct_huge_integer():
    with mp.workdps(400):
        for e in (1e-320, 5e-324, 1e-200):
            got = C.iterative_sample_size(e, 1e-16)
            assert isinstance(got, int) and got == int(mp.ceil(mp.log(mp.mpf(1e-16)) / mp.log1p(-mp.mpf(e))))
    with pytest.raises(ValueError, match="exceeds int64"):
        C.iterative_sample_size([1e-3, 1e-320], 1e-16)


def test_the_papers_grey_point_is_the_exact_bound_at_its_n():
    """The iterative method's grey point (99.999% safe) is epsilon(0, 3,684,118, 1e-16) = 1 - 1e-16^(1/N)."""
    got = C.scenario_epsilon(0, 3_684_118, 1e-16)
    with mp.workdps(50):
        exact = -mp.expm1(mp.log(mp.mpf(1e-16)) / 3_684_118)
    assert float(exact) <= got <= float(exact) * (1 + 1e-12)  # the exact bound, never below it
    assert 1e-5 * (1 - 1e-6) < got <= 1e-5  # 99.999% at the N the paper drew per round


def test_clopper_pearson():
    low, high = C.clopper_pearson_interval(5, 100, 0.95)
    assert low == pytest.approx(stats.beta.ppf(0.025, 5, 96), rel=1e-9)
    assert high == pytest.approx(stats.beta.ppf(0.975, 6, 95), rel=1e-9)
    assert C.clopper_pearson_interval(0, 10)[0] == 0.0
    assert C.clopper_pearson_interval(10, 10)[1] == 1.0


# ------------------------------------------------- score intervals (paired differences)
Z95 = mp.sqrt(2) * mp.erfinv(mp.mpf("0.95"))          # two-sided 95% normal quantile, 60 digits


def mp_bisect(f, lo, hi, iters=220):
    """Root of a decreasing f on [lo, hi] by bisection in mpmath (f(lo) > 0 > f(hi))."""
    lo, hi = mp.mpf(lo), mp.mpf(hi)
    for _ in range(iters):
        mid = (lo + hi) / 2
        if f(mid) > 0:
            lo = mid
        else:
            hi = mid
    return (lo + hi) / 2


def mp_wilson(x, n):
    """Wilson bounds as the roots of (x/n - p)^2 = z^2 p (1 - p) / n, found by bisection."""
    x, n = mp.mpf(x), mp.mpf(n)
    p = x / n
    g = lambda q: (p - q) ** 2 - Z95 ** 2 * q * (1 - q) / n
    low = mp.mpf(0) if x == 0 else mp_bisect(lambda q: g(q) if q < p else -g(q), 0, p)
    high = mp.mpf(1) if x == n else mp_bisect(lambda q: -g(q), p, 1)
    return low, high


def mp_tango(n11, n10, n01, n00):
    """Tango's interval from its definition: the restricted MLE of P(01) maximises the
    multinomial likelihood under P(10) - P(01) = theta (found by bisection on the derivative
    of the profile log-likelihood, not by the closed-form root), then |T(theta)| = z."""
    b, c = mp.mpf(n10), mp.mpf(n01)
    n = mp.mpf(n11 + n10 + n01 + n00)
    m = n - b - c

    def q_hat(theta):
        lo, hi = max(mp.mpf(0), -theta), (1 - theta) / 2

        def score(q):  # d/dq log L, decreasing in q
            out = -2 * m / (1 - 2 * q - theta) if m else mp.mpf(0)
            if b:
                out += b / (q + theta) if q + theta > 0 else mp.inf
            if c:
                out += c / q if q > 0 else mp.inf
            return out
        eps = mp.mpf(10) ** -(mp.mp.dps - 8)
        if score(lo + eps) <= 0:
            return lo
        if score(hi - eps) >= 0:
            return hi
        return mp_bisect(score, lo + eps, hi - eps, 90)

    def stat(theta):
        return (b - c - n * theta) / mp.sqrt(n * (2 * q_hat(theta) + theta * (1 - theta)))

    est = (b - c) / n
    with mp.workdps(40):
        low = mp.mpf(-1) if est == -1 else mp_bisect(lambda t: stat(t) - Z95, -1 + mp.mpf(10) ** -30, est, 90)
        high = mp.mpf(1) if est == 1 else mp_bisect(lambda t: stat(t) + Z95, est, 1 - mp.mpf(10) ** -30, 90)
    return low, high


def mp_newcombe(n11, n10, n01, n00):
    """Newcombe's method 10 in mpmath, with the correlation corrected as the docstring says."""
    n = n11 + n10 + n01 + n00
    l1, u1 = mp_wilson(n11 + n10, n)
    l2, u2 = mp_wilson(n11 + n01, n)
    p1, p2 = mp.mpf(n11 + n10) / n, mp.mpf(n11 + n01) / n
    margins = (n11 + n10) * (n01 + n00) * (n11 + n01) * (n10 + n00)
    cross = n11 * n00 - n10 * n01
    adj = cross - mp.mpf(n) / 2 if cross > mp.mpf(n) / 2 else (cross if cross < 0 else 0)
    phi = adj / mp.sqrt(margins) if margins else mp.mpf(0)
    theta = p1 - p2
    below = mp.sqrt((p1 - l1) ** 2 - 2 * phi * (p1 - l1) * (u2 - p2) + (u2 - p2) ** 2)
    above = mp.sqrt((u1 - p1) ** 2 - 2 * phi * (u1 - p1) * (p2 - l2) + (p2 - l2) ** 2)
    return max(theta - below, -1), min(theta + above, 1)


TABLES = [(36, 12, 2, 0), (1, 1, 7, 12), (10, 3, 9, 2), (0, 5, 0, 0), (120, 0, 0, 80), (100, 0, 0, 100),
          (0, 0, 0, 7), (150, 30, 0, 20), (121_200, 32_200, 0, 46_600), (99_000, 3, 1, 100_996)]


def test_wilson_interval_matches_the_roots_of_the_score_equation():
    rng = np.random.default_rng(3)
    cases = [(0, 1), (1, 1), (0, 200), (200, 200), (7, 200), (100, 200), (3, 200_000)]
    cases += [(int(x), int(n)) for n in rng.integers(1, 10**6, 6) for x in rng.integers(0, n + 1, 2)]
    for x, n in cases:
        low, high = C.wilson_interval(x, n, 0.95)
        ref_low, ref_high = mp_wilson(x, n)
        assert abs(low - float(ref_low)) <= 1e-15 * max(1.0, float(ref_low) * 1e3)
        assert abs(high - float(ref_high)) <= 1e-15 * 1e3
    assert C.wilson_interval(0, 10) == (0.0, pytest.approx(0.2775327998628893, rel=1e-14))


@pytest.mark.parametrize("table", TABLES)
def test_tango_interval_matches_an_independent_high_precision_solution(table):
    low, high = C.paired_difference_interval(*table)
    ref_low, ref_high = (float(v) for v in mp_tango(*table))
    width = max(ref_high - ref_low, 1e-300)
    # the ends are rounded outwards: never inside the exact interval, and within 1e-9 of its width
    assert low <= ref_low + 1e-15 and high >= ref_high - 1e-15
    assert ref_low - low <= 1e-9 * width + 1e-15 and high - ref_high <= 1e-9 * width + 1e-15


@pytest.mark.parametrize("table", TABLES)
def test_newcombe_interval_matches_an_independent_high_precision_computation(table):
    low, high = C.paired_difference_interval(*table, method="newcombe")
    ref_low, ref_high = (float(v) for v in mp_newcombe(*table))
    assert low == pytest.approx(ref_low, rel=1e-9, abs=1e-13)
    assert high == pytest.approx(ref_high, rel=1e-9, abs=1e-13)


def test_newcombe_interval_reproduces_the_published_example():
    # Newcombe (1998), Stat. Med. 17:2635, example (a): 36, 12, 2, 0; method 10: 0.0569 to 0.3404
    low, high = C.paired_difference_interval(36, 12, 2, 0, method="newcombe")
    assert (round(low, 4), round(high, 4)) == (0.0569, 0.3404)


@pytest.mark.parametrize("method", C.PAIRED_INTERVALS)
@pytest.mark.parametrize("n11,n00", [(0, 200), (100, 100), (120, 80), (200, 0), (100_000, 100_000), (1, 0)])
def test_no_discordant_point_gives_a_positive_width(method, n11, n00):
    low, high = C.paired_difference_interval(n11, 0, 0, n00, method=method)
    assert low < 0.0 < high
    n = n11 + n00
    z2 = float(Z95) ** 2
    if method == "tango":  # closed form at b = c = 0: |theta| <= z^2 / (n + z^2)
        assert high == pytest.approx(z2 / (n + z2), rel=1e-12) and low == -high
    else:
        assert high - low > 0.1 / n


def _exact_coverage(m, pi, method):
    """Exact coverage of the interval at a table size m: every table, weighted by its
    multinomial probability (written independently of the benchmark)."""
    a, b, c = np.meshgrid(*(np.arange(m + 1),) * 3, indexing="ij")
    keep = a + b + c <= m
    t = np.stack([a[keep], b[keep], c[keep], m - a[keep] - b[keep] - c[keep]], axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        logp = sc.gammaln(m + 1) - sc.gammaln(t + 1).sum(1) + np.where(t > 0, t * np.log(pi), 0.0).sum(1)
    if method == "wald":
        d = (t[:, 1] - t[:, 2]) / m
        half = 1.959963984540054 * np.sqrt(np.maximum(t[:, 1] + t[:, 2] - m * d * d, 0)) / m
        low, high = d - half, d + half
    else:
        low, high = C.paired_difference_interval(*t.T, method=method)
    theta = pi[1] - pi[2]
    return float(np.exp(logp)[(low <= theta) & (theta <= high)].sum())


def test_score_interval_coverage_on_small_tables():
    """Nested sets with a small difference: the Wald interval (zero width without a
    discordant point) misses far more than 5%; Tango's stays near 95%."""
    for pi in ((0.6, 0.02, 0.0, 0.38), (0.6, 0.005, 0.0, 0.395), (0.4, 0.1, 0.1, 0.4), (0.606, 0.161, 0.0, 0.233)):
        tango = _exact_coverage(60, pi, "tango")
        assert tango >= 0.93, (pi, tango)
    assert _exact_coverage(60, (0.6, 0.005, 0.0, 0.395), "wald") < 0.3       # P(no discordant) = 0.74
    assert _exact_coverage(60, (0.6, 0.02, 0.0, 0.38), "wald") < 0.75


def test_bad_paired_inputs():
    with pytest.raises(ValueError, match="method must be one of"):
        C.paired_difference_interval(1, 2, 3, 4, method="wald")
    with pytest.raises(ValueError, match="n = n11"):
        C.paired_difference_interval(0, 0, 0, 0)
    with pytest.raises(ValueError, match=r"^n10 must be integers"):
        C.paired_difference_interval(1, -2, 3, 4)


def test_certificate_summary_json():
    s = C.certificate_summary(3684118, 731, 1e-16)
    assert set(s) == {"n", "k", "beta", "epsilon", "safety", "conformal_alpha",
                      "conformal_beta", "conformal_mean", "method"}
    assert s["epsilon"] == C.scenario_epsilon(731, 3684118, 1e-16)
    assert s["safety"] == 1 - s["epsilon"] and f"{s['safety']:.5%}" == "99.97348%"
    assert (s["conformal_alpha"], s["conformal_beta"]) == (3684118 - 731, 732)
    assert json.loads(json.dumps(s)) == s


# ------------------------------------------------------------------------ input validation
@pytest.mark.parametrize("call, match", [
    (lambda: C.scenario_epsilon(5, 3, 0.1), r"k must be integers with 0 <= k <= n; got k=5 > n=3"),
    (lambda: C.scenario_epsilon(-1, 3, 0.1), r"^k must be integers"),
    (lambda: C.scenario_epsilon(3.5, 10, 0.1), r"^k must be integers.*3\.5"),
    (lambda: C.scenario_epsilon(1, 10.5, 0.1), r"^n must be integers.*10\.5"),
    (lambda: C.scenario_epsilon(1, np.nan, 0.1), r"^n must be integers"),
    (lambda: C.scenario_epsilon(True, 10, 0.1), r"^k must be integers"),
    (lambda: C.scenario_epsilon("3", 10, 0.1), r"^k must be integers"),
    (lambda: C.scenario_epsilon(np.array([1, 20]), 10, 0.1), r"got k=20 > n=10"),
    (lambda: C.scenario_epsilon(1, 10, 0.0), r"^beta must be a float in \[1e-300, 1\); got beta=0"),
    (lambda: C.scenario_epsilon(1, 10, 1.0), r"^beta must be a float in"),
    (lambda: C.scenario_epsilon(1, 10, np.nan), r"^beta must be a float in.*nan"),
    (lambda: C.scenario_epsilon(1, 10, 1e-301), r"^beta must be a float in \[1e-300"),
    (lambda: C.scenario_epsilon(1, 10, -0.1), r"^beta must be"),
    (lambda: C.max_violations(10, 0.0, 0.1), r"^epsilon must be a float in \(0, 1\)"),
    (lambda: C.max_violations(10, 1.5, 0.1), r"^epsilon must be"),
    (lambda: C.min_samples(np.nan, 0.1), r"^epsilon must be"),
    (lambda: C.min_samples(0.1, 0.1, k=-2), r"^k must be integers"),
    (lambda: C.iterative_sample_size(1e-3, 1.0), r"^beta must be"),
    (lambda: C.conformal_epsilon(4, 3, 0.1), r"got k=4 > n=3"),
    (lambda: C.safe_fraction_quantile(0.0, 1, 10), r"^q must be"),
    (lambda: C.conformal_discard_count(10, 1.0), r"^alpha must be"),
    (lambda: C.certificate_summary(3, 5, 0.1), r"got k=5 > n=3"),
])
def test_bad_inputs(call, match):
    with pytest.raises(ValueError, match=match):
        call()


def test_no_jax_import():
    """certificates and the certificate procedures are pure numpy/scipy: no jax import anywhere in them."""
    import ast
    from pathlib import Path

    for name in ("scenario.py", "procedures.py", "volumes.py", "iterative.py", "results.py", "files.py"):
        tree = ast.parse((Path(C.__file__).parent / name).read_text())
        mods = [a.name for node in ast.walk(tree) if isinstance(node, ast.Import)
                for a in node.names]
        mods += [node.module or "" for node in ast.walk(tree) if isinstance(node, ast.ImportFrom)]
        assert not [m for m in mods if m == "jax" or m.startswith("jax.")], name
    assert math.isfinite(C.BETA_MIN)
