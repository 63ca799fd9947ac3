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
