"""Volumes of level sets from uniform test-box samples, rejection sampling of a set, and
the paired difference of two sets' volumes (docs/method.md §6). numpy only.

A set is ``S_delta``: avoid ``{V >= delta}``, reach and reach-avoid ``{V <= delta}``
(``Mode.in_safe_set``); volumes are fractions of the test box.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from reachjax.certificates.results import Volume
from reachjax.modes import Mode

__all__ = ["RejectionSample", "paired_volume_difference", "rejection_sample", "volume_fraction", "volume_of"]


def _flags(name, x, n=None):
    f = np.asarray(x)
    if f.dtype != bool:
        raise ValueError(f"{name} must be a boolean array; got dtype {f.dtype}")
    if n is not None and f.shape != (n,):
        raise ValueError(f"{name} must have shape ({n},); got {f.shape}")
    return f.reshape(-1)


def volume_fraction(inside_flags, *, confidence: float = 0.95) -> Volume:
    """The fraction of uniform samples flagged inside a set, with its exact interval."""
    flags = _flags("inside flags", inside_flags)
    return Volume.of(int(np.sum(flags)), int(flags.size), confidence)


def volume_of(uniform_values, level: float | None, mode: str | Mode, *, confidence: float = 0.95) -> Volume:
    """Volume of ``S_level`` from the learned values at uniform test-box samples (exact
    Clopper-Pearson interval); ``level`` None (nothing certified) is the empty set, volume 0."""
    u = np.asarray(uniform_values).reshape(-1)
    if level is None:
        return Volume.empty(u.size, confidence)
    return volume_fraction(Mode.parse(mode).in_safe_set(u, level), confidence=confidence)


@dataclasses.dataclass(frozen=True)
class RejectionSample:
    """``n`` states i.i.d. uniform on ``S_delta`` with their learned values, the uniform draws
    used and the volume of ``S_delta`` estimated from all of them."""

    states: np.ndarray
    values: np.ndarray
    draws: int
    volume: Volume


def rejection_sample(sample_uniform_fn, value_fn, delta, mode: str | Mode, n: int, *,
                     max_draws: int, batch: int = 65536, confidence: float = 0.95) -> RejectionSample:
    """n states i.i.d. uniform on S_delta by rejection from the test box.

    ``sample_uniform_fn(i, size) -> (size, d)`` uniform test-box states for batch index
    ``i = 0, 1, ...``; ``value_fn(states) -> (size,)`` learned V(x, T). Keeps the first n
    accepted states in draw order (valid: the stopping rule only sees counts). Never returns
    fewer than n: exhausting ``max_draws`` raises ValueError with the estimated volume.
    """
    mode = Mode.parse(mode)
    n, max_draws, batch = int(n), int(max_draws), int(batch)
    if n < 1 or max_draws < 1 or batch < 1:
        raise ValueError(f"n, max_draws, batch must be >= 1; got {n}, {max_draws}, {batch}")
    states, values = [], []
    got = draws = hits = i = 0
    while got < n:
        size = min(batch, max_draws - draws)
        if size <= 0:
            vol = Volume.of(hits, draws, confidence)
            need = n / vol.estimate if hits else float("inf")
            raise ValueError(
                f"rejection_sample: max_draws={max_draws} uniform draws gave only {got} of the "
                f"n={n} states needed inside S_delta (delta={delta!r}, mode={str(mode)!r}); estimated "
                f"volume of S_delta = {vol.estimate:.4g} of the test box "
                f"({confidence:.0%} upper bound {vol.high:.4g}); about {need:.4g} draws "
                f"would be needed (at least {n / vol.high:.4g} even at the upper bound)")
        x = np.asarray(sample_uniform_fn(i, size))
        v = np.asarray(value_fn(x), dtype=np.float64).reshape(-1)
        if x.shape[0] != size or v.shape != (size,):
            raise ValueError(f"sample_uniform_fn/value_fn returned shapes {x.shape}, {v.shape}; "
                             f"expected ({size}, d) and ({size},)")
        mode.orient(v)  # NaN values are refused
        mask = mode.in_safe_set(v, delta)
        draws, hits, i = draws + size, hits + int(mask.sum()), i + 1
        take = np.flatnonzero(mask)[: n - got]
        states.append(x[take])
        values.append(v[take])
        got += take.size
    return RejectionSample(np.concatenate(states), np.concatenate(values), draws, Volume.of(hits, draws, confidence))


def paired_volume_difference(inside_a, inside_b, *, confidence: float = 0.95) -> dict:
    """``vol(B) - vol(A)`` of two sets from membership flags on the SAME uniform points, with
    Tango's score interval for paired proportions (``certificates.paired_difference_interval``;
    it uses the discordant counts ``n_ab`` in A only and ``n_ba`` in B only,
    ``d = (n_ba - n_ab) / n``). Its width is positive even when no point is discordant
    (``+- z^2 / (n + z^2)``). Approximate (a score interval): its coverage is measured in
    ``benchmarks/interval_coverage.py``."""
    from reachjax.certificates.scenario import paired_difference_interval

    a, b = _flags("inside_a", inside_a), _flags("inside_b", inside_b)
    if a.shape != b.shape or a.size == 0:
        raise ValueError(f"inside_a and inside_b must be non-empty and of one shape; got {a.shape}, {b.shape}")
    n = a.size
    only_a, only_b = int(np.sum(a & ~b)), int(np.sum(b & ~a))
    both = int(np.sum(a & b))
    d = (only_b - only_a) / n
    low, high = paired_difference_interval(both, only_b, only_a, n - both - only_a - only_b, confidence)
    return {"estimate": d, "low": float(low), "high": float(high), "confidence": float(confidence),
            "only_first": only_a, "only_second": only_b, "total": n,
            "method": "Tango score interval for paired proportions (same uniform points)"}
