"""The ICRA 2023 iterative scenario method (docs/method.md §5), the baseline of the studies. numpy only;
the rollouts come from a callable."""

from __future__ import annotations

import numpy as np

from reachjax.certificates.results import IterativeBaseline
from reachjax.certificates.scenario import iterative_sample_size, scenario_epsilon
from reachjax.certificates.volumes import volume_of
from reachjax.modes import Mode

__all__ = ["iterative_baseline"]


def draw_checked(draw_and_rollout_fn, level: float, n: int, round_index: int, mode: Mode):
    """``draw_and_rollout_fn(level, n, round_index) -> (values (n,), violations (n,) bool)``,
    checked: the states must lie in ``S_level``."""
    values, viol = draw_and_rollout_fn(level, n, round_index)
    values = np.asarray(values, dtype=np.float64).reshape(-1)
    viol = np.asarray(viol)
    if viol.dtype != bool or viol.shape != (n,):
        raise ValueError(f"draw_and_rollout_fn must return ({n},) bool violations; got {viol.dtype} {viol.shape}")
    if values.shape != (n,):
        raise ValueError(f"draw_and_rollout_fn must return ({n},) values; got {values.shape}")
    if not np.all(mode.in_safe_set(values, level)):
        raise ValueError(f"draw_and_rollout_fn returned states outside S_level (level={level!r})")
    return values, viol


def iterative_baseline(draw_and_rollout_fn, mode: str | Mode, epsilon: float, beta: float, rounds: int = 5, *,
                       n: int | None = None, uniform_values=None, min_volume: float = 0.0) -> IterativeBaseline:
    """ICRA 2023 iterative scenario verification: repeat until a round is clean, at most ``rounds``.

    Each round r draws ``n`` (default ``iterative_sample_size(epsilon, beta)``) fresh samples
    via ``draw_and_rollout_fn(level, n, r)`` from S_level, starting from the whole box. With
    violations the level moves just beyond the most extreme violator (oriented
    ``nextafter(max s, +inf)``), so that violator is excluded; a clean round stops. The
    result's ``epsilon`` is ``scenario_epsilon(0, n, beta)`` for a clean final round, else None
    (the last level was never re-tested). The rounds are sequential tests, so the certificate
    holds at confidence ``1 - rounds * beta`` (``beta_union``): the method's rounds are its cap, so a study
    sizes ``rounds`` for the method to reach a clean round (``VerifySettings.quick`` and the other
    presets: ``reachjax.verification.ITERATIVE_ROUNDS``).

    ``min_volume`` (needs ``uniform_values``, the learned values at uniform test-box samples):
    a round after the first is not drawn when ``S_level``'s estimated volume on them is below
    it. The levels only move inward, so every later set lies inside this one and the method
    could certify at most that volume; drawing ``n`` states from it by rejection would take
    about ``n / volume`` uniform draws. The result then has no clean final round and says why.
    0 (default) draws every round, the method as published.
    """
    mode = Mode.parse(mode)
    n = int(iterative_sample_size(epsilon, beta)) if n is None else int(n)
    if not (isinstance(min_volume, (int, float)) and 0 <= min_volume < 1):
        raise ValueError(f"min_volume must be a number in [0, 1); got {min_volume!r}")
    if min_volume > 0 and uniform_values is None:
        raise ValueError("min_volume > 0 needs uniform_values (the learned values at uniform test-box samples)")
    t, k_per_round, clean, stopped = -np.inf, [], False, None
    for r in range(int(rounds)):
        if r > 0 and min_volume > 0:
            ahead = volume_of(uniform_values, float(mode.sign * t), mode)
            if ahead.estimate < min_volume:
                stopped = ahead
                break
        values, viol = draw_checked(draw_and_rollout_fn, float(mode.sign * t), n, r, mode)
        k_per_round.append(int(viol.sum()))
        if not viol.any():
            clean = True
            break
        t = float(np.nextafter(np.max(mode.orient(values[viol])), np.inf))
    level = float(mode.sign * t)
    if clean:
        note = "final level passed a clean round of fresh samples"
    elif stopped is not None:
        note = (f"stopped after {len(k_per_round)} rounds: the next level's set holds {stopped.count:,} of "
                f"{stopped.total:,} uniform test-box samples (estimated volume {stopped.estimate:.3g}, below "
                f"min_volume {min_volume:g}); every later level's set lies inside it, so the method could "
                "certify at most that volume; the final level was never tested, so it carries no certificate")
    else:
        note = (f"no clean round in {len(k_per_round)} rounds: the final level was never re-tested, so it carries "
                "no certificate")
    volume = stopped  # a stop has measured the final level's set already
    if volume is None and uniform_values is not None:
        volume = volume_of(uniform_values, level, mode)
    return IterativeBaseline(
        level=level, rounds=len(k_per_round), final_round_clean=clean, k_per_round=tuple(k_per_round), n=n,
        epsilon=float(scenario_epsilon(0, n, beta)) if clean else None, beta=float(beta),
        beta_union=float(min(1.0, int(rounds) * beta)),
        volume=volume, note=note)
