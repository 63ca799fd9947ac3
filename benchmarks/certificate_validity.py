"""Validity and power of the final-certificate procedures on synthetic risk profiles.

Synthetic tube (as in ``tests/certificates/test_procedures.py``): learned value ``V(x) = x`` (avoid), test
box ``x in [-0.25, 1]``, learned set ``S_0 = [0, 1]``, the level sets ``S_d = [d, 1]``. A
state is unsafe with probability ``q(x)``, so the true unsafe fraction of ``S_d`` is
``p(d) = mean of q over [d, 1]``, known in closed form. Each repetition draws ``N`` i.i.d.
uniform samples of ``S_0`` and runs every procedure on the same draw.

Reported per profile and procedure: miscoverage ``P(certified and p(level) > epsilon)`` (a
valid procedure keeps it at most ``beta``) with its standard error, power ``P(certified)``,
and the mean certified volume as a share of ``S_0`` (0 when nothing is certified), beside
the oracle: the largest set whose true unsafe fraction is at most ``epsilon``.

Two regimes (``REGIMES``): many samples, and sample-starved as in the quick studies.

Least-favourable regimes (``LEAST_FAVOURABLE``, profile ``least_favourable``): every set has
true unsafe fraction ``epsilon (1 + 1e-9)``, so every certificate is a miss, and ``N`` is the
sample size in a range near the regime's whose critical binomial tail
``P(Bin(N, epsilon) <= k*)``, ``k* = max_violations(N, epsilon, beta)``, is closest to
``beta``: a test of the whole set then misses with probability just under ``beta``, the
most a valid procedure may. Also reported there: the best of the five valid procedures
picked after the fact (largest certified set), which is not a valid procedure, as a check
that the benchmark detects a moderate invalidity.

Usage: ``python -m benchmarks.certificate_validity [--reps 20000] [--out PATH]``; the
least-favourable profile: ``python -m benchmarks.certificate_validity --regimes lf_ample
lf_starved lf_beta02 --reps 2000 --out benchmarks/results/certificate_validity_least_favourable.json``.
"""

from __future__ import annotations

import argparse
import math
import multiprocessing
import platform
import time
from pathlib import Path

import numpy as np

from reachjax.certificates import procedures as P
from reachjax.util.files import atomic_write_json
from reachjax.util.fingerprint import package_versions

#: (N, epsilon, beta) of each regime: many samples, and sample-starved (N about 1.7 x the
#: fewest that can certify at all, as in the quick studies).
REGIMES = {"ample": (2000, 0.05, 0.05), "starved": (500, 0.01, 0.05),
           # power only (a miscoverage of 1e-16 cannot be simulated): the studies' beta
           "tiny_beta": (2000, 0.05, 1e-16)}
U_VALUES = np.random.default_rng(99).uniform(-0.25, 1.0, 20_000)  # fixed before any rollout
#: The least-favourable risk: every set just above the target.
LF_FACTOR = 1.0 + 1e-9


def critical_sample_size(eps: float, beta: float, lo: int, hi: int) -> tuple[int, int, float]:
    """``(N, k*, tail)``: the ``N`` in ``[lo, hi]`` whose critical tail ``P(Bin(N, eps (1 + 1e-9))
    <= k*)`` is largest, ``k* = max_violations(N, eps, beta)`` (the most violations a test of
    one set at ``N`` samples still certifies); the tail is at most ``beta``."""
    from scipy import stats

    from reachjax.certificates.scenario import max_violations

    n = np.arange(int(lo), int(hi) + 1)
    k = np.asarray(max_violations(n, eps, beta))
    tail = np.where(k >= 0, stats.binom.cdf(k, n, eps * LF_FACTOR), 0.0)
    i = int(np.argmax(tail))
    return int(n[i]), int(k[i]), float(tail[i])


#: (epsilon, beta, N range) of the least-favourable regimes; N is fixed by critical_sample_size.
LEAST_FAVOURABLE = {"lf_ample": (0.05, 0.05, 1800, 2200), "lf_starved": (0.01, 0.05, 400, 600),
                    "lf_beta02": (0.01, 0.2, 1100, 1400)}
for _name, (_eps, _beta, _lo, _hi) in LEAST_FAVOURABLE.items():
    REGIMES[_name] = (critical_sample_size(_eps, _beta, _lo, _hi)[0], _eps, _beta)


def _profile(name, eps):
    """``(q(x), p(d))`` of a named risk profile, scaled to the target ``eps``."""
    if name == "flat":  # every set slightly above the target: any certificate is a miss
        return (lambda x: np.full(x.shape, 1.1 * eps)), (lambda d: 1.1 * eps)
    if name == "least_favourable":  # every set at the target plus one part in 1e9
        return (lambda x: np.full(x.shape, LF_FACTOR * eps)), (lambda d: LF_FACTOR * eps)
    if name == "boundary":  # unsafe states crowd the edge of S_0
        a, hi, lo = 0.2, 6 * eps, 0.2 * eps
        return (lambda x: np.where(x < a, hi, lo)), (
            lambda d: (hi * max(a - d, 0.0) + lo * (1 - max(a, d))) / (1 - d))
    if name == "slow_creep":  # the risk falls off linearly towards the inside
        return (lambda x: 2.4 * eps * (1 - x)), (lambda d: 1.2 * eps * (1 - d))
    if name == "interior":  # a risky band deep inside the set, not at its edge
        lo, hi, q_in, q_out = 0.85, 0.95, 6 * eps, 0.04 * eps

        def p(d):
            band = max(hi - max(lo, d), 0.0)
            return (q_in * band + q_out * (1 - d - band)) / (1 - d)
        return (lambda x: np.where((x >= lo) & (x < hi), q_in, q_out)), p
    raise ValueError(f"unknown profile {name!r}")


PROFILES = ("flat", "boundary", "slow_creep", "interior")
#: The five valid procedures besides ``auto`` (which is one of them, chosen by (N, epsilon, beta)).
FIVE_VALID = ("sequence_or_bonferroni", "fixed_sequence", "adaptive_sequence", "split", "bonferroni")


def _profiles(regime):
    return ("least_favourable",) if regime in LEAST_FAVOURABLE else PROFILES


def _procedures(eps, beta):
    def samples(x, v):
        return P.Samples.from_values(x, v, U_VALUES, beta, "avoid")

    def valid(method):
        return lambda x, v: P.select_certificate(samples(x, v), eps, method)

    def per_level(x, v):
        batch = samples(x, v)
        return P.largest_volume_at(P.level_sweep(batch), batch, eps)

    return {"auto": valid("auto"), "sequence_or_bonferroni": valid("sequence_or_bonferroni"),
            "fixed_sequence": valid("fixed_sequence"),
            "adaptive_sequence": valid("adaptive_sequence"), "split": valid("split"),
            "bonferroni": valid("bonferroni"),
            "per_level (invalid)": per_level}


def _oracle(p, eps) -> float:
    """Largest share of S_0 whose true unsafe fraction is at most epsilon (0 if none)."""
    ok = [d for d in np.linspace(0.0, 0.999, 9991) if p(d) <= eps]
    return 1.0 - min(ok) if ok else 0.0


def run_profile(args) -> dict:
    regime, name, reps, seed, only = args
    n, eps, beta = REGIMES[regime]
    q, p = _profile(name, eps)
    procedures = {k: v for k, v in _procedures(eps, beta).items() if not only or k in only}
    rng = np.random.default_rng(seed)
    miss = dict.fromkeys(procedures, 0)
    certified = dict.fromkeys(procedures, 0)
    volume = dict.fromkeys(procedures, 0.0)
    best_of = name == "least_favourable" and not only
    if best_of:
        best = "best of the five valid, picked after the fact (invalid)"
        miss[best], certified[best], volume[best] = 0, 0, 0.0
    for _ in range(reps):
        x = rng.random(n)
        viol = rng.random(n) < q(x)
        levels = {}
        for proc, fn in procedures.items():
            c = fn(x, viol)
            if c is None or c.level is None or not c.certified:
                continue
            level = max(float(c.level), 0.0)
            levels[proc] = level
            certified[proc] += 1
            miss[proc] += p(level) > eps
            volume[proc] += 1.0 - level
        if best_of:
            picks = [levels[k] for k in FIVE_VALID if k in levels]
            if picks:
                level = min(picks)                       # the largest certified set
                certified[best] += 1
                miss[best] += p(level) > eps
                volume[best] += 1.0 - level
    out = {}
    for proc in miss:
        rate = miss[proc] / reps
        out[proc] = {"miscoverage": rate, "miscoverage_se": math.sqrt(max(rate * (1 - rate), 1e-12) / reps),
                     "power": certified[proc] / reps, "mean_certified_share_of_S0": volume[proc] / reps}
    row = {"regime": regime, "n": n, "epsilon": eps, "beta": beta, "profile": name, "p_of_S0": p(0.0),
           "oracle_share_of_S0": _oracle(p, eps), "procedures": out}
    if regime in LEAST_FAVOURABLE:
        _, k_star, tail = critical_sample_size(*LEAST_FAVOURABLE[regime])
        row.update(critical_k=k_star, critical_tail=tail)
    return row


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--reps", type=int, default=20_000, help="repetitions per profile (default 20000)")
    parser.add_argument("--out", default="benchmarks/results/certificate_validity.json")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--procedures", nargs="*", default=None, help="only these procedures (default: all)")
    parser.add_argument("--regimes", nargs="*", default=["ample", "starved"], choices=sorted(REGIMES),
                        help="regimes to run (default: ample starved)")
    args = parser.parse_args(argv)
    start = time.time()
    jobs = [(regime, name, args.reps, (5000 if regime in LEAST_FAVOURABLE else 1000) + 10 * j + i, args.procedures)
            for j, regime in enumerate(args.regimes) for i, name in enumerate(_profiles(regime))]
    with multiprocessing.get_context("spawn").Pool(args.workers) as pool:
        rows = pool.map(run_profile, jobs)
    report = {"benchmark": "certificate_validity", "regimes": {r: REGIMES[r] for r in args.regimes},
              "reps": args.reps,
              "split_select_fraction": P.SPLIT_SELECT_FRACTION, "auto_adaptive_min_ratio": P.AUTO_ADAPTIVE_MIN_RATIO,
              "max_valid_miscoverage": {r: b + 3 * math.sqrt(b * (1 - b) / args.reps)
                                        for r, (_, _, b) in REGIMES.items() if r in args.regimes},
              "profiles": rows, "wall_time_s": round(time.time() - start, 1),
              "machine": platform.processor() or platform.machine(), "versions": package_versions()}
    for row in rows:  # a valid procedure's miscoverage must stay within beta + 3 s.e.
        limit = report["max_valid_miscoverage"][row["regime"]]
        row["valid_within_limit"] = {proc: r["miscoverage"] <= limit for proc, r in row["procedures"].items()
                                     if "invalid" not in proc}
    atomic_write_json(Path(args.out), report)
    for row in rows:
        print(f"{row['regime']} {row['profile']:>11s}: p(S_0) {row['p_of_S0']:.4f}, "
              f"oracle share {row['oracle_share_of_S0']:.3f}")
        for proc, r in row["procedures"].items():
            print(f"  {proc:>20s}: miscoverage {r['miscoverage']:.4f} +- {r['miscoverage_se']:.4f}, "
                  f"power {r['power']:.3f}, mean share {r['mean_certified_share_of_S0']:.3f}")
    return report


if __name__ == "__main__":
    main()
