"""The pre-registered replication's analysis (docs/replication.md): the paired difference in
certified volume (outlier-adjusted minus starting tube) per fresh seed, its mean, a one-sided
paired t-test with its lower confidence bound, and a one-sided sign test. numpy and scipy
only; the inputs are the studies' ``results.json`` summaries."""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from scipy import stats

__all__ = ["Endpoint", "SeedRow", "endpoint", "read_summaries", "seed_row"]


@dataclasses.dataclass(frozen=True)
class SeedRow:
    """One fresh seed of one study: the starting tube's certified volume, the adjusted tubes'
    (one per refit seed) and their mean, and the paired difference ``adjusted - baseline``."""

    seed: int
    baseline: float
    adjusted: tuple[float, ...]
    adjusted_mean: float
    difference: float


@dataclasses.dataclass(frozen=True)
class Endpoint:
    """The endpoint over seeds: mean difference, its one-sided ``1 - alpha`` lower bound (paired
    t), the t-test's one-sided p-value, the sign test's (ties dropped) and every seed's row.
    ``gain_shown`` is the pre-registered decision: the lower bound is above 0."""

    study: str
    seeds: tuple[int, ...]
    rows: tuple[SeedRow, ...]
    mean_difference: float
    sd_difference: float
    lower_bound: float
    alpha: float
    t_p_value: float
    sign_positive: int
    sign_negative: int
    sign_p_value: float
    gain_shown: bool

    def to_json(self) -> dict:
        return dataclasses.asdict(self)


def seed_row(summary: dict) -> SeedRow:
    """The row of one study summary (``results.json``'s ``summary``): the adjusted volume is
    the mean over its refit seeds (``adjusted_spread``) when there are several."""
    try:
        seed, base = int(summary["seed"]), float(summary["baseline"]["volume"])
        spread = summary.get("adjusted_spread")
        adjusted = tuple(float(v) for v in spread["volumes"]) if spread else (float(summary["adjusted"]["volume"]),)
    except (KeyError, TypeError, ValueError) as err:
        raise ValueError(f"summary must be a study's results.json summary with seed, baseline.volume and "
                         f"adjusted.volume (or adjusted_spread.volumes); {type(err).__name__}: {err}") from None
    mean = float(np.mean(adjusted))
    return SeedRow(seed, base, adjusted, mean, mean - base)


def endpoint(study: str, summaries: Sequence[dict], *, alpha: float = 0.05, min_seeds: int = 8) -> Endpoint:
    """The endpoint of ``study`` from its per-seed summaries (one per fresh seed, at least
    ``min_seeds``, no seed twice)."""
    rows = tuple(sorted((seed_row(s) for s in summaries), key=lambda r: r.seed))
    seeds = tuple(r.seed for r in rows)
    if len(rows) < min_seeds:
        raise ValueError(f"summaries must hold at least {min_seeds} seeds; got {len(rows)}")
    if len(set(seeds)) != len(seeds):
        raise ValueError(f"summaries must hold each seed once; got seeds {list(seeds)}")
    if not 0 < alpha < 0.5:
        raise ValueError(f"alpha must be in (0, 0.5); got {alpha!r}")
    d = np.array([r.difference for r in rows], np.float64)
    n = len(d)
    mean, sd = float(d.mean()), float(d.std(ddof=1))
    se = sd / math.sqrt(n)
    if se > 0:
        t = mean / se
        p = float(stats.t.sf(t, n - 1))
        lower = mean - float(stats.t.ppf(1 - alpha, n - 1)) * se
    else:  # every seed the same difference: the bound is the difference itself
        p, lower = (0.0 if mean > 0 else 1.0), mean
    pos, neg = int(np.sum(d > 0)), int(np.sum(d < 0))
    sign_p = float(stats.binom.sf(pos - 1, pos + neg, 0.5)) if pos + neg else 1.0
    return Endpoint(study, seeds, rows, mean, sd, lower, alpha, p, pos, neg, sign_p, bool(lower > 0))


def read_summaries(paths: Sequence[Path]) -> list[dict]:
    """The ``summary`` of each ``results.json`` in ``paths``."""
    out = []
    for path in paths:
        data = json.loads(Path(path).read_text())
        if "summary" not in data:
            raise ValueError(f"{path} is not a study's results.json (no 'summary')")
        out.append(data["summary"])
    return out
