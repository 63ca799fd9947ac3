"""Coverage of the volume intervals: the paired difference and the volume after selection.

Part 1, the paired difference ``vol(B) - vol(A)`` of two sets on the same ``M`` uniform
points (``volumes.paired_volume_difference``). The four cells (in both, in B only, in A
only, in neither) are multinomial with probabilities ``(pi11, pi10, pi01, pi00)`` and the
true difference is ``pi10 - pi01``. Compared: Tango's score interval (what the library
uses), Newcombe's hybrid score interval (both ``certificates.paired_difference_interval``)
and the Wald interval the library used before. At ``M = 200`` the coverage is exact: every
table is enumerated and weighted by its multinomial probability. At ``M = 2,000`` it is
Monte Carlo (``--reps`` tables per configuration, binomial standard error reported).
Configurations: a named list (nested sets as in the studies, crossing sets, tiny
discordance) and random ones (total discordance log-uniform in ``[1e-3, 0.5]``, half of
them nested). Also the interval when no point is discordant, at several ``M``.

Part 2, the Clopper-Pearson volume interval of a set chosen with the same uniform points.
Synthetic tube of ``benchmarks/certificate_validity.py`` (``V(x) = x``, box ``[-0.25, 1]``,
``S_d = [d, 1]``, true volume ``(1 - d) / 1.25``). Each repetition draws fresh uniform values
and fresh samples, a procedure picks the level (its level grid is made of volume quantiles
of those uniform values), and the exact interval is computed from the same values. Miss
rate ``P(true volume outside the interval)``, against ``1 - confidence = 0.05`` (exact only
for a set fixed before the draw; a fixed level is run as the control).

Usage: ``python -m benchmarks.interval_coverage [--reps 20000] [--selection-reps 4000]
[--out benchmarks/results/interval_coverage.json]``.
"""

from __future__ import annotations

import argparse
import math
import time
from pathlib import Path

import numpy as np
from scipy import special as sc
from scipy import stats

from reachjax.certificates import procedures as P
from reachjax.certificates.scenario import paired_difference_interval
from reachjax.certificates.volumes import volume_of

CONFIDENCE = 0.95
#: (name, (pi11, pi10, pi01, pi00)); "10" is in B only (B is the first proportion).
NAMED = [
    ("nested, difference 0.16 (studies)", (0.606, 0.161, 0.0, 0.233)),
    ("nested, difference 0.1", (0.6, 0.1, 0.0, 0.3)),
    ("nested, difference 0.02", (0.6, 0.02, 0.0, 0.38)),
    ("nested, difference 0.005", (0.6, 0.005, 0.0, 0.395)),
    ("nested, difference 0.002", (0.6, 0.002, 0.0, 0.398)),
    ("crossing, 0.05 / 0.02", (0.5, 0.05, 0.02, 0.43)),
    ("balanced, 0.1 / 0.1", (0.4, 0.1, 0.1, 0.4)),
    ("balanced tiny, 0.005 / 0.005", (0.5, 0.005, 0.005, 0.49)),
    ("half the box, tiny difference", (0.495, 0.01, 0.0, 0.495)),
]


def wald_interval(n11, n10, n01, n00, confidence=CONFIDENCE):
    """The Wald interval for paired proportions (the library's former interval)."""
    n = n11 + n10 + n01 + n00
    d = (n10 - n01) / n
    half = stats.norm.isf((1 - confidence) / 2) * np.sqrt(np.maximum(n10 + n01 - n * d * d, 0.0)) / n
    return d - half, d + half


METHODS = {"tango": lambda *t: paired_difference_interval(*t, method="tango"),
           "newcombe": lambda *t: paired_difference_interval(*t, method="newcombe"),
           "wald": wald_interval}


def all_tables(m: int) -> np.ndarray:
    """``(T, 4)`` every table ``(n11, n10, n01, n00)`` with sum ``m``."""
    rows = []
    for a in range(m + 1):
        b, c = np.meshgrid(np.arange(m - a + 1), np.arange(m - a + 1), indexing="ij")
        keep = b + c <= m - a
        b, c = b[keep], c[keep]
        rows.append(np.stack([np.full(b.shape, a), b, c, m - a - b - c], axis=1))
    return np.concatenate(rows).astype(np.float64)


def log_pmf(tables: np.ndarray, pi) -> np.ndarray:
    m = tables[0].sum()
    pi = np.asarray(pi, np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        logs = np.where(tables > 0, tables * np.log(pi), 0.0)
    return sc.gammaln(m + 1) - np.sum(sc.gammaln(tables + 1), axis=1) + np.sum(logs, axis=1)


def exact_coverage(m: int, configs) -> list[dict]:
    tables = all_tables(m)
    intervals = {method: fn(*tables.T, CONFIDENCE) for method, fn in METHODS.items()}
    out = []
    for name, pi in configs:
        w = np.exp(log_pmf(tables, pi))
        theta = pi[1] - pi[2]
        row = {"name": name, "pi": list(pi), "difference": theta, "p_no_discordant": float((1 - pi[1] - pi[2]) ** m)}
        for method, (low, high) in intervals.items():
            row[method] = float(np.sum(w[(low <= theta) & (theta <= high)]))
        out.append(row)
    return out


def monte_carlo_coverage(m: int, configs, reps: int, seed: int) -> list[dict]:
    rng = np.random.default_rng(seed)
    out = []
    for name, pi in configs:
        tables = rng.multinomial(m, pi, size=reps).astype(np.float64)
        theta = pi[1] - pi[2]
        row = {"name": name, "pi": list(pi), "difference": theta}
        for method, fn in METHODS.items():
            low, high = fn(*tables.T, CONFIDENCE)
            cover = float(np.mean((low <= theta) & (theta <= high)))
            row[method] = cover
            row[f"{method}_se"] = math.sqrt(max(cover * (1 - cover), 1e-12) / reps)
        out.append(row)
    return out


def random_configs(count: int, seed: int):
    rng = np.random.default_rng(seed)
    out = []
    for i in range(count):
        d = math.exp(rng.uniform(math.log(1e-3), math.log(0.5)))
        r = 1.0 if i % 2 == 0 else float(rng.uniform())
        p11 = float(rng.uniform(0, 1 - d))
        out.append((f"random {i}", (p11, d * r, d * (1 - r), max(1.0 - p11 - d, 0.0))))
    return out


def summarise(rows) -> dict:
    out = {}
    for method in METHODS:
        cov = np.array([r[method] for r in rows])
        out[method] = {"min": float(cov.min()), "p05": float(np.quantile(cov, 0.05)), "mean": float(cov.mean()),
                       "below_0.94": int(np.sum(cov < 0.94)), "configs": int(cov.size)}
    return out


def zero_discordant() -> list[dict]:
    rows = []
    for m in (200, 2000, 200_000):
        for share in (0.0, 0.3, 0.5, 0.6, 1.0):
            a = round(share * m)
            row = {"m": m, "n11": a, "n00": m - a}
            for method, fn in METHODS.items():
                low, high = fn(a, 0, 0, m - a, CONFIDENCE)
                row[method] = [float(low), float(high)]
            rows.append(row)
    return rows


# ---------------------------------------------------------------- part 2: after selection
def _procedure(name, u, x, viol, eps, beta):
    if name == "fixed level 0.3":
        return 0.3
    if name == "grid quantile 16 of 32":
        return float(P.level_grid(P.Samples.from_values(x, viol, u, beta, "avoid"), num=32)[15])
    c = P.select_certificate(P.Samples.from_values(x, viol, u, beta, "avoid"), eps, name)
    return c.level if c.certified else None


def selection_coverage(m: int, reps: int, seed: int, procedures, n=2000, eps=0.05, beta=0.05) -> list[dict]:
    """Miss rate of the exact volume interval of the chosen set, the same uniform values used
    to choose it. Risk profile "boundary" of the validity benchmark (unsafe states crowd the
    edge of S_0: 6 eps below 0.2, 0.2 eps above)."""
    rng = np.random.default_rng(seed)
    miss = dict.fromkeys(procedures, 0)
    chosen = dict.fromkeys(procedures, 0)
    for _ in range(reps):
        u = rng.uniform(-0.25, 1.0, m)
        x = rng.random(n)
        viol = rng.random(n) < np.where(x < 0.2, 6 * eps, 0.2 * eps)
        for name in procedures:
            level = _procedure(name, u, x, viol, eps, beta)
            if level is None:
                continue
            v = volume_of(u, level, "avoid", confidence=CONFIDENCE)
            true = (1.0 - level) / 1.25
            chosen[name] += 1
            miss[name] += not (v.low <= true <= v.high)
    rows = []
    for name in procedures:
        k = chosen[name]
        rate = miss[name] / k if k else float("nan")
        rows.append({"procedure": name, "m": m, "sets": k, "misses": miss[name], "miss_rate": rate,
                     "miss_rate_se": math.sqrt(max(rate * (1 - rate), 1e-12) / k) if k else float("nan")})
    return rows


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--reps", type=int, default=20_000, help="Monte Carlo tables per configuration at M = 2000")
    parser.add_argument("--random-configs", type=int, default=200)
    parser.add_argument("--selection-reps", type=int, default=4000, help="repetitions of part 2 per M")
    parser.add_argument("--out", default="benchmarks/results/interval_coverage.json")
    args = parser.parse_args(argv)
    started = time.time()
    configs = NAMED + random_configs(args.random_configs, seed=5)
    exact = exact_coverage(200, configs)
    print(f"M = 200 exact: {summarise(exact)} ({time.time() - started:.0f} s)", flush=True)
    mc = monte_carlo_coverage(2000, NAMED + random_configs(args.random_configs // 4, seed=6), args.reps, seed=7)
    print(f"M = 2000 Monte Carlo: {summarise(mc)} ({time.time() - started:.0f} s)", flush=True)
    procedures = ["fixed level 0.3", "grid quantile 16 of 32", "fixed_sequence", "bonferroni", "adaptive_sequence"]
    selection = []
    for m in (2000, 20_000):
        selection += selection_coverage(m, args.selection_reps, seed=11 + m, procedures=procedures)
        print(f"after selection, M = {m}: {selection[-len(procedures):]} ({time.time() - started:.0f} s)", flush=True)
    report = {
        "benchmark": "interval_coverage", "confidence": CONFIDENCE,
        "paired_difference": {
            "m200_exact": {"summary": summarise(exact), "named": exact[:len(NAMED)],
                           "random": exact[len(NAMED):]},
            "m2000_monte_carlo": {"reps": args.reps, "summary": summarise(mc), "named": mc[:len(NAMED)],
                                  "random": mc[len(NAMED):]},
            "zero_discordant": zero_discordant()},
        "volume_after_selection": {"reps": args.selection_reps, "n": 2000, "epsilon": 0.05, "beta": 0.05,
                                   "profile": "boundary", "rows": selection},
    }
    from benchmarks._machine import write_report

    write_report(Path(args.out), report, started=started)
    return report


if __name__ == "__main__":
    main()
