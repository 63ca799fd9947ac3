"""Certificates after the sweep (docs/method.md §6): sweep exactness, the final certificates, and
statistical validity by simulation on a synthetic 1-D system."""

from __future__ import annotations

import math

import numpy as np
import pytest

from reachjax.certificates import procedures as P
from reachjax.certificates.scenario import min_samples, scenario_epsilon
from reachjax.modes import Mode

BETA = 0.05


REPS = 2000


def samples(values, violations, uniform, beta=BETA, mode="avoid", **kw):
    return P.Samples.from_values(values, violations, uniform, beta, mode, **kw)


def upper_limit(rate, reps=REPS, beta=BETA):
    """beta + 3 standard errors: the most a valid procedure's miscoverage may show."""
    return beta + 3 * math.sqrt(beta * (1 - beta) / reps)


# ------------------------------------------------------------------------- conventions
def test_rows_are_typed_counts_of_each_level_set():
    s = samples([0.1, 0.5, 0.9, 0.3], np.array([True, False, False, True]), np.linspace(0, 1, 11))
    r = s.rows([0.0, 0.4, 1.0])
    assert isinstance(r, P.LevelRows)
    assert r.t.dtype == r.epsilon.dtype == r.volume.dtype == np.float64 and r.k.dtype == r.n.dtype == np.int64
    assert r.n.tolist() == [4, 2, 0] and r.k.tolist() == [2, 0, 0]
    np.testing.assert_allclose(r.volume, [11 / 11, 7 / 11, 1 / 11])  # 0.4, 0.5, ..., 1.0
    assert r.epsilon[0] == scenario_epsilon(2, 4, BETA) and r.epsilon[1] == scenario_epsilon(0, 2, BETA)
    assert s.rows([0.4], beta=0.5).epsilon[0] == scenario_epsilon(0, 2, 0.5)


def test_orientation_and_violations():
    v = np.array([-1.0, 0.0, 2.0])
    assert list(Mode.AVOID.in_safe_set(v, 0.0)) == [False, True, True]        # V >= delta
    assert list(Mode.REACH.in_safe_set(v, 0.0)) == [True, True, False]        # V <= delta
    assert list(Mode.REACH_AVOID.in_safe_set(v, 0.0)) == [True, True, False]
    assert np.array_equal(Mode.REACH.orient(v), -v)
    assert list(Mode.AVOID.violation(v)) == [True, True, False]   # J <= 0
    assert list(Mode.REACH.violation(v)) == [False, True, True]   # J >= 0
    with pytest.raises(ValueError, match="mode must be one of"):
        Mode.parse("avoidance")
    with pytest.raises(ValueError, match="NaN"):
        Mode.AVOID.orient(np.array([np.nan]))


# -------------------------------------------------------------------------- level sweep
def _brute_force_rows(s, viol, u, t0):
    """All achievable k with the largest oriented-threshold set holding exactly k violators."""
    cands = np.unique(np.concatenate([s, np.nextafter(s, np.inf), [t0]]))
    cands = cands[cands >= t0]
    rows = {}
    for t in cands:                                   # ascending t: largest set first
        k = int(np.sum(viol & (s >= t)))
        rows.setdefault(k, t)
    return rows


@pytest.mark.parametrize("mode", ["avoid", "reach"])
@pytest.mark.parametrize("seed", range(6))
def test_level_sweep_matches_brute_force(mode, seed):
    rng = np.random.default_rng(seed)
    sign = Mode.parse(mode).sign
    n = int(rng.integers(20, 80))
    # integer-valued scores force ties among violators and with safe samples
    s = rng.integers(0, 15, n).astype(float) if seed % 2 else rng.random(n)
    viol = rng.random(n) < 0.3
    u = np.concatenate([rng.integers(-3, 15, 300).astype(float), rng.random(300) * 15])
    sweep = P.level_sweep(samples(sign * s, viol, sign * u, 0.1, mode, base_level=0.0))
    rows = _brute_force_rows(s, viol, u, 0.0)
    assert sorted(rows) == list(sweep.k)          # every achievable k, each once
    for k, n_k, lev, t, eps, vol in zip(sweep.k, sweep.n, sweep.level, sweep.oriented_level, sweep.epsilon,
                                        sweep.volume, strict=True):
        inside = Mode.parse(mode).in_safe_set(sign * s, lev)
        assert np.sum(inside & viol) == k and np.sum(inside) == n_k
        assert t == rows[k] and lev == sign * t
        assert vol == np.mean(Mode.parse(mode).in_safe_set(sign * u, lev))
        assert eps == scenario_epsilon(int(k), int(n_k), 0.1)
        if k < viol.sum():                           # one float further includes a violator
            assert np.sum(viol & (s >= np.nextafter(t, -np.inf))) > k


def test_level_sweep_checks_and_max_levels():
    rng = np.random.default_rng(1)
    s, viol = rng.random(500), rng.random(500) < 0.2
    batch = samples(s, viol, rng.random(1000), 0.05)
    full = P.level_sweep(batch)
    assert full.k[0] == 0 and full.k[-1] == viol.sum() and full.n[-1] == 500
    few = P.level_sweep(samples(s, viol, rng.random(1000), 0.05), max_levels=10)
    assert len(few.k) == 10 and few.k[0] == 0 and few.k[-1] == viol.sum()
    with pytest.raises(ValueError, match="S_base"):
        samples(s - 0.5, viol, rng.random(10), 0.05)
    with pytest.raises(ValueError, match="boolean"):
        samples(s, viol.astype(int), rng.random(10), 0.05)
    pick = P.largest_volume_at(full, batch, 0.3)
    ok = full.epsilon <= 0.3
    assert pick.volume.estimate == full.volume[ok].max()
    assert pick.method == "per_level" and not pick.valid
    assert P.largest_volume_at(full, batch, 1e-9) is None


# --------------------------------------------------------------- statistical validity
# Synthetic system: states x, learned value V(x) = x (avoid), test box [-0.25, 1], learned
# set S_0 = [0, 1]; a state is unsafe with probability q(x), independent across states
# (equivalent to a deterministic unsafe set finely interleaved at density q(x)). The true
# unsafe fraction of S_delta = [delta, 1] is p(delta) = mean of q over [delta, 1].
U_VALUES = np.random.default_rng(99).uniform(-0.25, 1.0, 4000)   # fixed before any rollout


def _flat(p):
    return (lambda x: np.full(x.shape, p)), (lambda d: p)


def _boundary(a=0.3, hi=0.3, lo=0.01):
    def q(x):
        return np.where(x < a, hi, lo)

    def p(d):
        d = max(d, 0.0)
        return (hi * max(a - d, 0.0) + lo * (1 - max(a, d))) / (1 - d)
    return q, p


def _simulate(q, p_true, n, target, procedures, seed, reps=REPS):
    rng = np.random.default_rng(seed)
    miss = dict.fromkeys(procedures, 0)
    certified = dict.fromkeys(procedures, 0)
    for _ in range(reps):
        x = rng.random(n)
        viol = rng.random(n) < q(x)
        for name, proc in procedures.items():
            c = proc(x, viol, target)
            if c is not None and c.level is not None:
                certified[name] += 1
                miss[name] += c.epsilon < p_true(c.level)
    return ({k: v / reps for k, v in miss.items()}, {k: v / reps for k, v in certified.items()})


def _naive(x, viol, target):
    batch = samples(x, viol, U_VALUES)
    return P.largest_volume_at(P.level_sweep(batch), batch, target)


def _fixed_sequence(x, viol, target):
    return P.fixed_sequence(samples(x, viol, U_VALUES), target)


def _bonferroni(x, viol, target):
    return P.bonferroni(samples(x, viol, U_VALUES), target)


def _best_of(x, viol, target):
    return P.best_of(samples(x, viol, U_VALUES), target)


def test_single_level_certificate_is_valid():
    """(i) one fixed set: P(eps(k, N, beta) < p) <= beta, by simulation and exactly."""
    rng = np.random.default_rng(5)
    n, p = 200, 0.1
    k = rng.binomial(n, p, 20000)
    eps = scenario_epsilon(k, n, BETA)
    assert np.mean(eps < p) <= upper_limit(BETA, 20000)
    kk = np.arange(n + 1)
    from scipy.stats import binom
    exact = binom.pmf(kk, n, p)[scenario_epsilon(kk, n, BETA) < p].sum()
    assert exact <= BETA and exact > 0.5 * BETA       # valid and not vacuous


@pytest.mark.slow
def test_naive_selection_fails_and_valid_procedures_hold_flat_risk():
    """(ii)+(iii) every level set has the same unsafe fraction 0.1: choosing the best-looking
    level is pure selection bias. The naive per-level epsilon undercovers far beyond beta;
    fixed-sequence testing and Bonferroni do not."""
    q, p = _flat(0.1)
    miss, _cert = _simulate(q, p, 300, 0.095, {"naive": _naive, "fs": _fixed_sequence,
                                              "bonf": _bonferroni}, 1)
    se = math.sqrt(BETA * (1 - BETA) / REPS)
    assert miss["naive"] > BETA + 8 * se, miss          # ~0.14 observed
    assert miss["fs"] <= upper_limit(BETA) and miss["bonf"] <= upper_limit(BETA), miss


@pytest.mark.slow
def test_valid_procedures_hold_with_boundary_risk():
    """Unsafe states crowd the boundary: smaller sets really are safer, so certificates
    exist; fixed-sequence and Bonferroni keep P(p_true(certified) > epsilon) <= beta."""
    q, p = _boundary()
    miss, cert = _simulate(q, p, 300, 0.05, {"fs": _fixed_sequence, "bonf": _bonferroni}, 2)
    assert miss["fs"] <= upper_limit(BETA) and miss["bonf"] <= upper_limit(BETA), miss
    assert cert["fs"] > 0.8 and cert["bonf"] > 0.4, cert      # not vacuous (~0.96, ~0.58)


def _split(x, viol, target):
    c = P.split(samples(x, viol, U_VALUES), target)
    return c if c.certified else None


def _interior(lo=0.85, hi=0.95, q_in=0.3, q_out=0.002):
    """Violations sit inside the set (a band of states well inside S_0), not at its edge."""
    def q(x):
        return np.where((x >= lo) & (x < hi), q_in, q_out)

    def p(d):
        d = max(d, 0.0)
        band = max(min(hi, 1.0) - max(lo, d), 0.0)
        return (q_in * band + q_out * (1 - d - band)) / (1 - d)
    return q, p


@pytest.mark.slow
def test_split_certificate_is_valid_and_beats_fixed_sequence_on_interior_risk():
    q, p = _interior()
    miss, cert = _simulate(q, p, 2000, 0.05, {"fs": _fixed_sequence, "split": _split}, 3)
    assert miss["split"] <= upper_limit(BETA) and miss["fs"] <= upper_limit(BETA), miss
    assert cert["split"] > cert["fs"] + 0.2, cert
    q, p = _flat(0.1)
    miss, _ = _simulate(q, p, 300, 0.095, {"split": _split}, 4)
    assert miss["split"] <= upper_limit(BETA), miss


def test_split_certificate_mechanics():
    rng = np.random.default_rng(4)
    x = rng.random(4000)
    viol = (x < 0.2) & (rng.random(4000) < 0.5)                 # unsafe only near the edge
    c = P.split(samples(x, viol, U_VALUES), 0.01)
    assert c.certified and c.details["n_select"] == 1000 and c.details["n_test"] == 3000
    test = x[1000:] >= c.level
    assert c.n == test.sum() and c.k == (test & viol[1000:]).sum()
    assert c.epsilon_level == scenario_epsilon(c.k, c.n, BETA) <= 0.01
    assert c.volume.estimate == np.mean(U_VALUES >= c.level)
    assert P.select_certificate(samples(x, viol, U_VALUES), 0.01, "split") == c
    # the test part alone decides: flags flipped in the selection part change nothing there
    flipped = viol.copy()
    flipped[:1000] = False
    other = P.split(samples(x, flipped, U_VALUES), 0.01)
    if other.level == c.level:
        assert other.k == c.k
    assert not P.split(samples(x, viol, U_VALUES), 1e-6).certified
    with pytest.raises(ValueError, match="select_fraction"):
        P.split(samples(x, viol, U_VALUES), 0.01, select_fraction=1.0)


def test_fixed_sequence_mechanics():
    rng = np.random.default_rng(4)
    x = rng.random(2000)
    viol = (x < 0.2) & (rng.random(2000) < 0.5)                 # unsafe only near the edge
    c = P.fixed_sequence(samples(x, viol, U_VALUES), 0.01)
    assert c.certified and c.method == "fixed_sequence" and c.epsilon == 0.01
    assert c.epsilon_level <= 0.01 and c.level >= 0.0
    grid = P.level_grid(samples(x, viol, U_VALUES), num=32, min_fraction=0.2)   # oriented levels
    assert np.all(np.diff(grid) < 0) and grid[-1] == 0.0      # smallest set first
    none = P.fixed_sequence(samples(x, viol, U_VALUES), 1e-6)
    assert not none.certified and none.level is None and none.volume.estimate == 0.0
    via = P.select_certificate(samples(x, viol, U_VALUES), 0.01, "fixed_sequence")
    assert via == c
    b = P.bonferroni(samples(x, viol, U_VALUES), 0.01)
    assert b.details["beta_per_level"] == BETA / b.details["grid_size"] and b.epsilon <= 0.01
    assert b.epsilon == scenario_epsilon(b.k, b.n, BETA / b.details["grid_size"])
    # reach mode mirrors avoid mode exactly
    cr = P.fixed_sequence(samples(-x, viol, -U_VALUES, mode="reach", base_level=-0.0), 0.01)
    assert cr.level == -c.level and cr.k == c.k and cr.n == c.n


def test_fixed_sequence_grid_starts_where_a_clean_set_can_pass_when_n_is_small():
    # N = 1.25 x the k = 0 minimum: too few samples to pass at violation rate eps / 2, so
    # the grid must start at the fewest samples that can pass at all (not at S_base alone)
    beta, eps = 1e-16, 1e-3
    n = int(1.25 * min_samples(eps, beta))
    rng = np.random.default_rng(5)
    x = rng.random(n)
    viol = x < 0.05                                              # unsafe only at the edge
    c = P.fixed_sequence(samples(x, viol, U_VALUES, beta), eps)
    assert c.certified and c.k == 0 and c.n >= min_samples(eps, beta)
    assert c.epsilon_level <= eps and 0.86 <= c.n / n <= 0.951
    assert c.details["grid_size"] > 2


# ------------------------------------------------------------ fresh-sample recertification
def _draw_fn(unsafe_below, seed=0):
    """draw_and_rollout_fn for the synthetic avoid system: x ~ U(S_level), unsafe iff x < a."""
    rng = np.random.default_rng(seed)

    def draw(level, n, r):
        lo = max(level, -0.25)
        x = rng.uniform(lo, 1.0, n)
        return x, x < unsafe_below
    return draw


def test_recertify():
    c = P.certify_level(0.3, _draw_fn(0.2), "avoid", 1000, 1e-3, 0.02, uniform_values=U_VALUES)
    assert c.k == 0 and c.epsilon == scenario_epsilon(0, 1000, 1e-3)
    rng = np.random.default_rng(8)
    x = rng.random(1000)
    viol = x < 0.2
    c2 = P.select_certificate(samples(x, viol, U_VALUES, 1e-3), 0.02, "recertify", draw_and_rollout_fn=_draw_fn(0.2, 1))
    assert c2.method == "recertify" and 0.15 < c2.level < 0.2
    assert c2.n == 1000 and c2.epsilon == scenario_epsilon(c2.k, 1000, 1e-3)


def test_recertify_with_a_failing_fresh_epsilon_is_not_certified():
    # a level whose fresh samples are 20% unsafe cannot meet a 2% target
    c = P.certify_level(0.0, _draw_fn(0.2), "avoid", 1000, 1e-3, 0.02, uniform_values=U_VALUES)
    assert c.details["k_fresh"] > 100 and c.epsilon_level > 0.02 and c.certified is False
    assert c.level is None and c.volume.estimate == 0.0 and "at most" in c.note
    ok = P.certify_level(0.3, _draw_fn(0.2), "avoid", 1000, 1e-3, 0.02, uniform_values=U_VALUES)
    assert ok.certified is True and ok.epsilon <= 0.02


# ----------------------------------------------------------------- new in the typed core
def test_options_a_procedure_ignores_are_refused():
    x = np.random.default_rng(1).random(500)
    batch = samples(x, x < 0.01, U_VALUES)
    with pytest.raises(ValueError, match="takes no option levels"):
        P.select_certificate(batch, 0.05, "split", levels=[0.5])
    with pytest.raises(ValueError, match="takes no option start_rate"):
        P.select_certificate(batch, 0.05, "adaptive_sequence", start_rate=0.5)
    with pytest.raises(ValueError, match="method must be one of"):
        P.select_certificate(batch, 0.05, "per_level")


def test_nothing_certified_says_what_would():
    x = np.random.default_rng(2).random(200)
    none = P.select_certificate(samples(x, np.zeros(200, bool), U_VALUES, 1e-6), 1e-4, "fixed_sequence")
    need = min_samples(1e-4, 1e-6)
    assert not none.certified and f"{need:,}" in none.note and "there were 200" in none.note
    assert none.volume.estimate == 0.0 and none.volume.total == U_VALUES.size


@pytest.mark.slow
def test_best_of_is_valid_where_a_post_hoc_best_of_the_diagnostics_is_not():
    """The best of the valid procedures at full beta undercovers on flat risk (selection over
    procedures); ``best_of``, which runs each at beta / L, does not."""
    q, p = _flat(0.1)

    def post_hoc(x, viol, target):
        batch = samples(x, viol, U_VALUES)
        found = [P.PROCEDURES[m](batch, target) for m in P.BEST_OF]
        best = max(found, key=lambda c: c.volume.estimate if c.certified else -1)
        return best if best.certified else None

    reps = 600
    miss, _ = _simulate(q, p, 300, 0.095, {"best_of": _best_of, "post_hoc": post_hoc}, 6, reps=reps)
    assert miss["best_of"] <= upper_limit(BETA, reps), miss
    assert miss["post_hoc"] > miss["best_of"], miss


def test_certify_is_a_deprecated_alias_of_select_certificate():
    import reachjax as rj

    x, viol = np.linspace(0.0, 1.0, 400), np.zeros(400, bool)
    batch = samples(x, viol, U_VALUES)
    with pytest.warns(DeprecationWarning, match="select_certificate"):
        old = P.certify(batch, 0.05, "fixed_sequence")
    assert old == P.select_certificate(batch, 0.05, "fixed_sequence") and old.certified
    assert rj.select_certificate is P.select_certificate and "select_certificate" in rj.__all__
