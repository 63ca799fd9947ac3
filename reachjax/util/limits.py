"""Limits on the work one command plans, refused before it starts with an estimate of it.

The command line lifts them with ``--force``; library callers pass ``force=True``.
"""

from __future__ import annotations

import math

__all__ = ["MAX_EULER_STEPS", "MAX_STEPS_PER_ROLLOUT", "MAX_VOLUME_SAMPLES", "WorkLimitExceeded",
           "check_rollout_work", "check_volume_samples"]

#: Euler steps of one trajectory, ``horizon / dt`` (the paper's: 1 s / 0.0025 s = 400).
MAX_STEPS_PER_ROLLOUT = 1_000_000
#: Euler steps of all the trajectories of one command (the paper's verification: 1.5e9).
MAX_EULER_STEPS = 10 ** 11
#: Uniform test-box samples of one volume estimate, 4 bytes each in memory (the paper's: 1e6).
MAX_VOLUME_SAMPLES = 100_000_000


class WorkLimitExceeded(ValueError):
    """A command plans more work than the limits of ``reachjax.util.limits`` allow."""


def check_rollout_work(rollouts: int, horizon: float, dt: float, *, force: bool = False) -> int:
    """The Euler steps ``rollouts`` trajectories of ``horizon / dt`` steps take; raises
    ``WorkLimitExceeded`` (with the estimate) beyond ``MAX_STEPS_PER_ROLLOUT`` or
    ``MAX_EULER_STEPS`` unless ``force``."""
    steps = max(1, math.ceil(horizon / dt - 1e-9))
    total = int(rollouts) * steps
    if not force and (steps > MAX_STEPS_PER_ROLLOUT or total > MAX_EULER_STEPS):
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
