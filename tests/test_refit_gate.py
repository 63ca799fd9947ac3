"""The refit gate (docs/method.md §7): the criterion, its variance, the stopping rule and the
validity of the two-tube rule."""

import numpy as np
import pytest

from benchmarks.refit_gate_variance import criterion_spread, synthetic_labels
from reachjax.certificates.scenario import scenario_epsilon
from reachjax.training import refit as oa


def test_certified_fraction_counts_k_violators_and_k0_is_recoverable_fraction():
    values = np.array([0.9, 0.8, 0.7, 0.6, 0.5, 0.4, 0.3])
    costs = np.array([1.0, -1.0, 1.0, -1.0, 1.0, 1.0, 1.0])  # unsafe (J <= 0) at V = 0.8 and 0.6
    assert oa.certified_fraction(values, costs, "avoid", 0) == oa.recoverable_fraction(values, costs, "avoid") == 1 / 7
    assert oa.certified_fraction(values, costs, "avoid", 1) == 3 / 7  # beyond the second worst (0.6)
    assert oa.certified_fraction(values, costs, "avoid", 2) == 1.0  # two unsafe states, budget two
    assert oa.selection_score(values, costs, "avoid", "certified_fraction", 1) == -3 / 7
    # reach mirrors: unsafe is J >= 0, the set is {V < level}
    assert oa.certified_fraction(-values, -costs, "reach", 1) == 3 / 7
    with pytest.raises(ValueError, match="selection_k"):
        oa.RetrainSettings(selection_k=-1)
    with pytest.raises(ValueError, match="patience"):
        oa.RetrainSettings(patience=0)


def test_certified_fraction_varies_less_than_the_single_worst_violator():
    """Over resampled validation subsets of the same synthetic labels, the k = 16 criterion's
    standard deviation is well below that of k = 0 (the share above the worst violator)."""
    values, costs = synthetic_labels(np.random.default_rng(0), 75_000)
    spread = criterion_spread(values, costs, subset=15_000, repeats=100, ks=(0, 16), seed=1)
    assert spread[16]["sd"] < 0.75 * spread[0]["sd"]


def _rows(scores):
    return [{"step": 10 * (i + 1), "validation_score": s} for i, s in enumerate(scores)]


def test_the_refit_stops_on_patience_or_budget_and_keeps_the_first_best_checkpoint():
    settings = oa.RetrainSettings(num_steps=100, eval_every=10, patience=2)
    assert oa.stop_reason([], settings) is None
    assert oa.stop_reason(_rows([-0.5, -0.6]), settings) is None
    assert oa.stop_reason(_rows([-0.5, -0.6, -0.6]), settings) is None  # one evaluation without improvement
    assert oa.stop_reason(_rows([-0.5, -0.6, -0.6, -0.55]), settings) == "patience"
    assert oa.selected_index(_rows([-0.5, -0.6, -0.6, -0.55])) == 1  # the first of the tied best
    assert oa.stop_reason(_rows([-0.1 * i for i in range(10)]), settings) == "budget"
    assert oa.stop_reason(_rows([-0.5, -0.6, -0.6, -0.55]), oa.RetrainSettings(num_steps=100)) is None


def _boundary_rate(k: int, n: int, beta: float) -> float:
    """A true violation rate just above ``scenario_epsilon(k, n, beta)``: a tube whose
    certificate is wrong with probability just under ``beta``."""
    return float(scenario_epsilon(k, n, beta)) * (1 + 1e-9)


def _miscoverage(rates, n, beta_each, repeats, rng):
    """Share of repetitions in which the reported tube's claim (true rate <= eps(K, n,
    beta_each)) is false, the report chosen adversarially: any false claim among the tubes."""
    table = np.asarray(scenario_epsilon(np.arange(n + 1), n, beta_each))
    wrong = np.zeros(repeats, bool)
    for p in rates:
        k = rng.binomial(n, p, repeats)
        wrong |= table[k] < p
    return wrong.mean()


def test_the_two_tube_rule_keeps_miscoverage_at_most_beta():
    """Two tubes, each at the worst case of its own test (true rate at the boundary, independent
    samples): certifying each at beta / 2 and reporting either keeps the miscoverage <= beta;
    certifying each at beta and reporting the better would not (about 2 beta)."""
    rng = np.random.default_rng(7)
    n, beta, repeats = 400, 0.1, 200_000
    se = np.sqrt(beta * (1 - beta) / repeats)
    rates = [_boundary_rate(3, n, beta / 2), _boundary_rate(8, n, beta / 2)]
    rule = _miscoverage(rates, n, beta / 2, repeats, rng)
    assert rule <= beta + 3 * se
    assert rule > 0.8 * beta  # the bound is nearly attained: the test would see a broken split
    naive_rates = [_boundary_rate(3, n, beta), _boundary_rate(8, n, beta)]
    naive = _miscoverage(naive_rates, n, beta, repeats, rng)
    assert naive > beta + 10 * se
