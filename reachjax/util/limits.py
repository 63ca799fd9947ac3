"""Limits on the work one command plans, refused before it starts with an estimate of it.

The command line lifts them with ``--force``; library callers pass ``force=True``.
"""

from __future__ import annotations

import math

__all__ = ["MAX_EULER_STEPS", "MAX_REFIT_SEEDS", "MAX_STEPS_PER_ROLLOUT", "MAX_VOLUME_SAMPLES", "WorkLimitExceeded",
           "check_falsify_budget", "check_refit_seeds", "check_rollout_work", "check_volume_samples"]

#: Euler steps of one trajectory, ``horizon / dt`` (the paper's: 1 s / 0.0025 s = 400).
MAX_STEPS_PER_ROLLOUT = 1_000_000
#: Euler steps of all the trajectories of one command (the paper's verification: 1.5e9).
MAX_EULER_STEPS = 10 ** 11
#: Uniform test-box samples of one volume estimate, 4 bytes each in memory (the paper's: 1e6).
MAX_VOLUME_SAMPLES = 100_000_000
#: Refits of one study's labels (each a full outlier-adjusted retrain, minutes to hours).
MAX_REFIT_SEEDS = 100


class WorkLimitExceeded(ValueError):
    """A command plans more work than the limits of ``reachjax.util.limits`` allow."""


def _planned_steps(trajectories: int, horizon: float, dt: float) -> tuple[int, int, bool]:
    """``(steps per trajectory, total Euler steps, over a limit)`` of ``trajectories`` of ``horizon / dt``."""
    steps = max(1, math.ceil(horizon / dt - 1e-9))
    total = int(trajectories) * steps
    return steps, total, steps > MAX_STEPS_PER_ROLLOUT or total > MAX_EULER_STEPS


def check_rollout_work(rollouts: int, horizon: float, dt: float, *, force: bool = False) -> int:
    """The Euler steps ``rollouts`` trajectories of ``horizon / dt`` steps take; raises
    ``WorkLimitExceeded`` (with the estimate) beyond ``MAX_STEPS_PER_ROLLOUT`` or
    ``MAX_EULER_STEPS`` unless ``force``."""
    steps, total, over = _planned_steps(rollouts, horizon, dt)
    if not force and over:
        raise WorkLimitExceeded(
            f"--dt {dt:g} over a horizon of {horizon:g} s plans {steps:,} Euler steps per rollout, {total:.3g} for "
            f"the {int(rollouts):,} rollouts; the limits are {MAX_STEPS_PER_ROLLOUT:,} per rollout and "
            f"{MAX_EULER_STEPS:.0e} in all; pass --force if that is meant")
    return total


def check_volume_samples(samples: int, *, force: bool = False) -> None:
    """Raise ``WorkLimitExceeded`` (with the memory it needs) for more than ``MAX_VOLUME_SAMPLES``
    uniform volume samples, unless ``force``."""
    if not force and samples > MAX_VOLUME_SAMPLES:
        raise WorkLimitExceeded(
            f"--volume-samples {samples:,} plans that many value evaluations (about {4 * samples / 1e9:,.3g} GB "
            f"of float32 values), more than {MAX_VOLUME_SAMPLES:,}; pass --force if that is meant")


def check_falsify_budget(budget: int, horizon: float, dt: float, *, force: bool = False) -> int:
    """The Euler steps a falsifier ``budget`` of trajectories of ``horizon / dt`` steps takes;
    raises ``WorkLimitExceeded`` (with the estimate and the pool's memory) beyond
    ``MAX_EULER_STEPS`` unless ``force``."""
    steps, total, over = _planned_steps(budget, horizon, dt)
    if not force and over:
        raise WorkLimitExceeded(
            f"falsify budget={int(budget):,} trajectories of {steps:,} Euler steps plans {total:.3g} Euler steps "
            f"(and a pool of {int(budget):,} states held in memory), more than the limit of {MAX_EULER_STEPS:.0e}; "
            "lower the budget, or pass force=True (--force) if that is meant")
    return total


def check_refit_seeds(refit_seeds, *, name: str = "refit_seeds") -> int:
    """``refit_seeds`` as an int in ``[1, MAX_REFIT_SEEDS]``; anything else (a bool, a float, a
    count past the bound) raises ``ValueError`` naming ``name``: each refit is a full retrain."""
    if isinstance(refit_seeds, bool) or not isinstance(refit_seeds, int) or refit_seeds < 1:
        raise ValueError(f"{name} must be an integer >= 1 (refits of the same labels); got {refit_seeds!r}")
    if refit_seeds > MAX_REFIT_SEEDS:
        raise WorkLimitExceeded(
            f"{name}={refit_seeds:,} plans {refit_seeds:,} outlier-adjusted refits, each a full retrain of the "
            f"network (about as long as the study's refit step); at most {MAX_REFIT_SEEDS} are allowed")
    return refit_seeds
