"""``reachjax.certificates.iterative``: the ICRA 2023 iterative baseline on a synthetic 1-D tube."""

from __future__ import annotations

import numpy as np

from reachjax.certificates.iterative import iterative_baseline
from reachjax.certificates.scenario import scenario_epsilon


# --------------------------------------------------------------------- iterative baseline
def test_iterative_baseline_clean_and_excludes_violator():
    seen = []

    def draw(level, n, r):
        seen.append(level)
        rng = np.random.default_rng(r)
        x = rng.uniform(max(level, -0.25), 1.0, n)
        if r == 0:                              # violators x < 0.2, the most extreme at 0.1999
            x = np.where(x < 0.2, np.minimum(x, 0.15), x)
            x[0] = 0.1999
        return x, x < 0.2
    out = iterative_baseline(draw, "avoid", 1e-3, 1e-16, n=5000)
    assert seen[0] == -np.inf and seen[1] == np.nextafter(0.1999, np.inf)
    assert out.final_round_clean and out.epsilon == scenario_epsilon(0, 5000, 1e-16)
    assert out.k_per_round[-1] == 0 and out.rounds == len(out.k_per_round) <= 5
    assert out.k_per_round[0] > 0 and out.level > 0.1999    # violator excluded
    assert out.method == "iterative (ICRA 2023)"
    default_n = iterative_baseline(lambda lv, n, r: (np.full(n, 1.0), np.zeros(n, bool)), "avoid", 1e-3, 1e-16)
    assert default_n.n == 36823 and default_n.rounds == 1  # the exact k = 0 size at (1e-3, 1e-16)


def test_iterative_baseline_reports_untested_final_level():
    def draw(level, n, r):                       # reach mode: violators everywhere
        rng = np.random.default_rng(r)
        v = rng.uniform(-1.0, min(level, 1.0), n)
        return v, rng.random(n) < 0.5
    out = iterative_baseline(draw, "reach", 1e-2, 1e-3, rounds=2, n=100)
    assert not out.final_round_clean and out.epsilon is None
    assert out.rounds == 2 and all(k > 0 for k in out.k_per_round)
    assert "never re-tested" in out.note and out.beta_union == 2e-3


def test_iterative_baseline_draws_no_round_from_a_set_below_min_volume():
    """Avoid mode on V uniform in [0, 1): each round's violators are its states with V below
    0.999, so round 1 moves the level past 0.99, round 2 past 0.998; the set {V >= level} then
    holds about 0.2% of the uniform samples. With min_volume 0.005 the third round is not
    drawn; with 0 it is, as the method was published, and what it certifies is smaller still."""
    uniform = np.random.default_rng(7).uniform(0.0, 1.0, 100_000)
    seen = []

    def draw(level, n, r):
        seen.append(level)
        rng = np.random.default_rng(r)
        v = rng.uniform(max(level, 0.0), 1.0, n)
        return v, v < (0.99 if r == 0 else 0.999)
    out = iterative_baseline(draw, "avoid", 1e-2, 1e-3, rounds=5, n=2000, uniform_values=uniform, min_volume=0.005)
    assert len(seen) == 2 and out.rounds == 2 and not out.final_round_clean and out.epsilon is None
    assert out.level > seen[-1] > seen[0]  # moved past round 2's violators: the level round 3 would test
    expected = np.mean(uniform >= out.level)
    assert 0 < expected < 0.005 and out.volume.estimate == expected
    assert "below min_volume 0.005" in out.note and f"{int(expected * uniform.size):,} of 100,000" in out.note
    seen.clear()
    every = iterative_baseline(draw, "avoid", 1e-2, 1e-3, rounds=5, n=2000, uniform_values=uniform)
    assert len(seen) == every.rounds > out.rounds  # min_volume 0: rounds are drawn until one is clean
    # the claim of the note: what the method certifies later is at most the volume where it stopped
    assert every.final_round_clean and every.volume.estimate <= out.volume.estimate
    try:
        iterative_baseline(draw, "avoid", 1e-2, 1e-3, n=10, min_volume=0.1)
    except ValueError as err:
        assert "needs uniform_values" in str(err)
    else:
        raise AssertionError("min_volume without uniform_values was accepted")
