"""The three kinds of reachability problem and their sign conventions, in one place.

docs/method.md §3-6. With ``V`` the learned value at the horizon and ``J`` the rollout cost:

=============  ======================  ======================  ==================
mode           safe set ``S_delta``    empirical violation     conservative error
=============  ======================  ======================  ==================
avoid          ``V >= delta``          ``J <= 0``              ``V < J``
reach          ``V <= delta``          ``J >= 0``              ``V > J``
reach_avoid    ``V <= delta``          ``J >= 0``              ``V > J``
=============  ======================  ======================  ==================

Everything is also written on oriented scores ``s = sign * V`` (``sign`` +1 for avoid,
-1 otherwise), for which the safe set is always ``s >= sign * delta``. The methods
work on numpy and JAX arrays alike; this module imports numpy, never JAX.

Membership has one rule (``Mode.in_safe_set``): the value and the level are compared as
real numbers, i.e. in float64 (the value is widened, never the level rounded to the
value's precision). Every caller uses it: ``volumes``, ``procedures``, the falsifier's counts,
the pairwise volumes, the studies' paired difference.
"""

from __future__ import annotations

import enum
import sys
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["Mode"]

#: A numpy or JAX array (or scalar), compared with operators: numpy's ``ArrayLike`` (which
#: includes ``str``, ``bytes`` and nested sequences) has no comparison operators, so ``Any``.
Values = Any


class Mode(enum.StrEnum):
    """``"avoid"``, ``"reach"`` or ``"reach_avoid"``; compares equal to those strings."""

    AVOID = "avoid"
    REACH = "reach"
    REACH_AVOID = "reach_avoid"

    __hash__ = str.__hash__  # equal to its string, so it must hash like it

    @classmethod
    def parse(cls, mode: str | Mode, *, name: str = "mode") -> Mode:
        """``mode`` as a ``Mode``; any other spelling is a ValueError naming the valid ones."""
        if isinstance(mode, cls):
            return mode
        if isinstance(mode, str):
            for member in cls:
                if mode == member.value:
                    return member
        raise ValueError(f"{name} must be one of {[m.value for m in cls]}; got {name}={mode!r}")

    @property
    def sign(self) -> float:
        """+1 for avoid, -1 for reach and reach-avoid: oriented score ``s = sign * V``."""
        return 1.0 if self is Mode.AVOID else -1.0

    @property
    def has_avoid_set(self) -> bool:
        """Whether the problem has an avoid function ``g`` (reach-avoid)."""
        return self is Mode.REACH_AVOID

    @property
    def control_maximises(self) -> bool:
        """Avoid: the control maximises ``V`` (and the disturbance minimises); else the reverse."""
        return self is Mode.AVOID

    def orient(self, values: ArrayLike) -> NDArray:
        """Oriented scores ``s = sign * V`` as a float64 numpy array (``S_delta`` is always
        ``s >= orient(delta)``); a NaN value is a ValueError (neither inside nor outside)."""
        import numpy as np

        v = np.asarray(values, dtype=np.float64)
        if np.any(np.isnan(v)):
            raise ValueError("values must not contain NaN (a NaN value is neither inside nor outside)")
        return self.sign * v

    def in_safe_set(self, values: Values, delta: float = 0.0) -> Values:
        """Membership of ``S_delta``: avoid ``V >= delta``; reach and reach-avoid ``V <= delta``.

        The comparison is exact, as between real numbers: numpy (and Python) values are
        compared in float64 (a float32 ``V`` is widened exactly, the level is never rounded
        to float32), giving a numpy bool array. A JAX array (also inside ``jit``) is compared
        in its own dtype against the level rounded *towards the set's interior* (avoid:
        the smallest representable value ``>= delta``; reach: the largest ``<= delta``), which
        is the same exact comparison for every value of that dtype. ``delta`` is a Python
        or numpy scalar (a host number, not a traced value).
        """
        level = float(delta)
        if level != level:
            raise ValueError("delta must not be NaN")
        jax = sys.modules.get("jax")
        if jax is not None and isinstance(values, jax.Array):
            return self._compare(values, _representable(level, values.dtype, up=self is Mode.AVOID))
        return self._compare(np.asarray(values, dtype=np.float64), level)

    def _compare(self, values, level):
        return values >= level if self is Mode.AVOID else values <= level

    def violation(self, cost: Values) -> Values:
        """Empirically unsafe rollout: avoid ``J <= 0``; reach and reach-avoid ``J >= 0``; a NaN
        cost (a trajectory that turned non-finite) is unsafe in every mode."""
        return (cost <= 0 if self is Mode.AVOID else cost >= 0) | (cost != cost)

    def decided(self, cost: Values, worst: Values) -> Values:
        """Whether a running cost already fixes the violation flag (early exit, docs/method.md §4).

        avoid: ``cost <= 0`` (unsafe for good); reach: ``cost < 0`` (safe for good);
        reach-avoid: ``cost < 0`` (safe) or ``worst >= 0`` (every later term is ``>= 0``).
        ``worst`` is the running ``max_j -g(x_j)``, ignored but for reach-avoid.
        """
        if self is Mode.AVOID:
            return cost <= 0
        if self is Mode.REACH:
            return cost < 0
        return (cost < 0) | (worst >= 0)

    def conservative(self, values: Values, costs: Values) -> Values:
        """Where ``V`` errs on the safe side of ``J``: avoid ``V < J``; reach ``V > J``."""
        return values < costs if self is Mode.AVOID else values > costs

    def set_name(self, delta: float = 0.0) -> str:
        """``"V >= 0"`` or ``"V <= 0"``: the safe set in words."""
        return f"V {'>=' if self is Mode.AVOID else '<='} {delta:g}"


def _representable(level: float, dtype, *, up: bool):
    """The value of ``dtype`` nearest ``level`` on one side: the smallest ``>= level``
    (``up``) or the largest ``<= level``. For a value ``v`` of that dtype, ``v >= level``
    iff ``v >= result`` (``up``), and ``v <= level`` iff ``v <= result`` (not ``up``)."""
    dtype = np.dtype(dtype)
    if not np.issubdtype(dtype, np.floating):
        return level
    with np.errstate(over="ignore"):
        r = dtype.type(level)
    if up and float(r) < level:
        r = np.nextafter(r, dtype.type(np.inf))
    elif not up and float(r) > level:
        r = np.nextafter(r, dtype.type(-np.inf))
    return r

