"""Variance of the refit's checkpoint-selection criterion over validation subsets.

The criterion ``certified_fraction(k)`` (``reachjax.training.refit``) is the share of validation
states beyond the ``(k+1)``-th most extreme empirically unsafe one; ``k = 0`` is the old
"share above the single worst violator". Synthetic labels stand in for a tube (oriented
values ``v`` uniform on ``[-1, 1]``; unsafe with probability ``0.5 / (1 + exp(15 (v + 0.2)))``
plus a thin tail of violators at rate ``2e-3`` up to ``v = 0.6``, as a learned tube's deep
violators). Each repetition draws a validation subset of ``--subset`` states without
replacement from ``--labels`` labels and scores it; reported: mean, standard deviation and
5-95% range of each criterion over ``--repeats`` subsets.

Usage: ``python -m benchmarks.refit_gate_variance [--labels 75000] [--subset 15000]
[--repeats 400] [--out benchmarks/results/refit_gate_variance.json]`` (numpy only; seconds).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from reachjax.training.refit import certified_fraction

KS = (0, 2, 4, 8, 16)


def synthetic_labels(rng: np.random.Generator, num: int) -> tuple[np.ndarray, np.ndarray]:
    """``(values (num,), costs (num,))`` of an avoid tube: unsafe where ``cost <= 0``."""
    v = rng.uniform(-1.0, 1.0, num)
    p = 0.5 / (1.0 + np.exp(15.0 * (v + 0.2))) + np.where(v < 0.6, 2e-3, 0.0)
    unsafe = rng.random(num) < p
    return v.astype(np.float32), np.where(unsafe, -1.0, 1.0).astype(np.float32)


def criterion_spread(values, costs, *, subset: int, repeats: int, ks=KS, seed: int = 0) -> dict:
    """``{k: {"mean", "sd", "p05", "p95"}}`` of ``certified_fraction(k)`` over ``repeats``
    validation subsets of ``subset`` states drawn without replacement."""
    rng = np.random.default_rng(seed)
    scores = {k: [] for k in ks}
    for _ in range(repeats):
        idx = rng.choice(len(values), subset, replace=False)
        for k in ks:
            scores[k].append(certified_fraction(values[idx], costs[idx], "avoid", k))
    return {k: {"mean": float(np.mean(s)), "sd": float(np.std(s, ddof=1)), "p05": float(np.quantile(s, 0.05)),
                "p95": float(np.quantile(s, 0.95))} for k, s in scores.items()}


def main(argv=None) -> dict:
    from benchmarks._machine import command_line, write_report
    from reachjax.util.provenance import cpu_model

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--labels", type=int, default=75_000)
    parser.add_argument("--subset", type=int, default=15_000)
    parser.add_argument("--repeats", type=int, default=400)
    parser.add_argument("--out", default="benchmarks/results/refit_gate_variance.json")
    args = parser.parse_args(argv)
    started = time.time()
    values, costs = synthetic_labels(np.random.default_rng(0), args.labels)
    spread = criterion_spread(values, costs, subset=args.subset, repeats=args.repeats, seed=1)
    full = {k: certified_fraction(values, costs, "avoid", k) for k in KS}
    for k, row in spread.items():
        print(f"k = {k:2d}: mean {row['mean']:.4f} sd {row['sd']:.4f} [{row['p05']:.4f}, {row['p95']:.4f}] "
              f"(all labels {full[k]:.4f})")
    report = {"command": command_line("benchmarks.refit_gate_variance", argv),
              "settings": vars(args), "criterion": "certified_fraction(k)",
              "spread": {str(k): row for k, row in spread.items()},
              "all_labels": {str(k): v for k, v in full.items()}, "cpu_model": cpu_model()}
    return write_report(args.out, report, started=started)


if __name__ == "__main__":
    main()
