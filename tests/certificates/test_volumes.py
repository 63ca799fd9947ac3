"""``reachjax.certificates.volumes``: volume fractions and their intervals, rejection samples."""

from __future__ import annotations

import math

import numpy as np
import pytest

from reachjax.certificates import scenario as C
from reachjax.certificates.scenario import clopper_pearson_interval
from reachjax.certificates.volumes import paired_volume_difference, rejection_sample, volume_fraction, volume_of


def test_volume_fraction_and_ci_coverage():
    vol = volume_of(np.array([0.5, -0.2, 0.1, 0.9]), 0.0, "avoid")
    assert vol.estimate == 0.75 and vol.count == 3 and vol.total == 4
    low, high = clopper_pearson_interval(3, 4, 0.95)
    assert (vol.low, vol.high) == (low, high)
    assert volume_fraction(np.array([True, False])).estimate == 0.5
    # exact CP interval covers the truth at >= 95% (quick check, vectorised)
    rng = np.random.default_rng(0)
    p, m = 0.3, 200
    x = rng.binomial(m, p, 4000)
    lo, hi = clopper_pearson_interval(x, m, 0.95)
    cover = np.mean((lo <= p) & (p <= hi))
    assert cover >= 0.95 - 3 * math.sqrt(0.05 * 0.95 / 4000)


# ------------------------------------------------------------------------ rejection sampling
def _uniform_sampler(seed=0):
    rng = np.random.default_rng(seed)
    return lambda i, size: rng.uniform(0.0, 1.0, (size, 1))


def test_rejection_sample_returns_exactly_n_inside():
    out = rejection_sample(_uniform_sampler(), lambda x: x[:, 0], 0.8, "avoid", 500,
                           max_draws=100_000, batch=1000)
    assert out.states.shape == (500, 1) and out.values.shape == (500,)
    assert np.all(out.values >= 0.8) and np.array_equal(out.values, out.states[:, 0])
    assert out.draws % 1000 == 0 and out.volume.low <= 0.2 <= out.volume.high
    reach = rejection_sample(_uniform_sampler(1), lambda x: x[:, 0], 0.1, "reach", 50,
                             max_draws=10_000, batch=64)
    assert np.all(reach.values <= 0.1) and reach.values.shape == (50,)


def test_rejection_sample_budget_error_states_volume():
    with pytest.raises(ValueError) as err:
        rejection_sample(_uniform_sampler(), lambda x: x[:, 0], 0.999, "avoid", 1000,
                         max_draws=50_000, batch=4096)
    msg = str(err.value)
    assert "estimated volume of S_delta" in msg and "upper bound" in msg
    assert "draws would be needed" in msg and "max_draws=50000" in msg
    est = float(msg.split("estimated volume of S_delta = ")[1].split(" ")[0])
    assert 0.0003 < est < 0.002                       # truth 0.001


# --------------------------------------------------------------- statistical validity
# Synthetic system: states x, learned value V(x) = x (avoid), test box [-0.25, 1], learned
# set S_0 = [0, 1]; a state is unsafe with probability q(x), independent across states
# (equivalent to a deterministic unsafe set finely interleaved at density q(x)). The true
# unsafe fraction of S_delta = [delta, 1] is p(delta) = mean of q over [delta, 1].
U_VALUES = np.random.default_rng(99).uniform(-0.25, 1.0, 4000)   # fixed before any rollout


def test_volume_interval_and_paired_difference():
    v = volume_of(U_VALUES, 0.5, "avoid")
    assert v.low < v.estimate == np.mean(U_VALUES >= 0.5) < v.high
    assert volume_of(U_VALUES, None, "avoid").high == 0.0
    rng = np.random.default_rng(0)
    u = rng.random(100_000)
    a, b = u >= 0.5, u >= 0.4                     # B contains A: the difference is 0.1
    d = paired_volume_difference(a, b)
    share = np.mean(b & ~a)                       # about 0.1
    assert d["estimate"] == share and d["low"] < share < d["high"]
    n11, n10 = int(np.sum(a & b)), int(np.sum(b & ~a))
    assert (d["low"], d["high"]) == C.paired_difference_interval(n11, n10, 0, u.size - n11 - n10)   # Tango's
    # at about 10,000 discordant points the score interval is close to the Wald one
    assert d["high"] - d["low"] == pytest.approx(2 * 1.959964 * math.sqrt(share * (1 - share) / u.size), rel=2e-2)
    assert d["only_first"] == 0 and d["only_second"] == np.sum(b & ~a)
    same = paired_volume_difference(a, a)          # no discordant point: still a positive width
    assert same["estimate"] == 0.0 and same["low"] < 0.0 < same["high"]
    assert same["high"] == pytest.approx(1.959964 ** 2 / (u.size + 1.959964 ** 2), rel=1e-5)
    # paired beats unpaired: the interval is much narrower than from two independent samples
    assert d["high"] - d["low"] < 0.5 * 2 * 1.96 * math.sqrt(2 * 0.25 / u.size)
