"""The grid tube as a certifiable value function: multilinear interpolation of tube values
solved by ``reachjax.grid.solve`` in ``(t, x)`` (``GridInterpolant``: periodic in angles,
clamped outside the box), wrapped as a ``ValueFunction`` that ``rollout`` and ``verify``
take like a network (``grid_value_function``)."""

from __future__ import annotations

import dataclasses
import functools
import itertools
import math

import jax.numpy as jnp
import numpy as np
import numpy.typing as npt

from reachjax.grid.solve import Resolution, check_tube_size, resolution_tuple, solve_tube
from reachjax.systems import System
from reachjax.types import Array, ArrayLike, DTypeLike
from reachjax.value.base import ValueFunction

__all__ = ["GridInterpolant", "grid_value_function", "tube_times", "tube_value_function"]


@dataclasses.dataclass(frozen=True)
class GridInterpolant:
    """``V(values, t, x)``: multilinear interpolation of tube values in ``(t, x)``; hashes by value.

    Same lattice as ``solve_tube``: non-periodic dim ``i`` has ``shape[i]`` points from
    ``lower[i]`` to the box's high face; a periodic (angle) dim has ``shape[i]`` points over
    ``[lo, hi)`` (hj's periodic grids exclude the endpoint) and wraps around. Outside the box
    (and outside ``[0, times[-1]]`` in ``t``) the value is clamped to the nearest face, so its
    gradient across that face is 0 there. Differentiable in ``x`` (the gradient of the
    interpolant, piecewise constant per cell) and in ``values``; jittable.

    Attributes:
        lower: first grid coordinate of each state dim (the box's low face).
        spacing: grid step of each state dim.
        shape: points per state dim.
        periodic: per state dim, whether it wraps.
        times: increasing times-to-go (s) of the value slices, ``times[0] = 0``.
    """

    lower: tuple[float, ...]
    spacing: tuple[float, ...]
    shape: tuple[int, ...]
    periodic: tuple[bool, ...]
    times: tuple[float, ...]

    @classmethod
    def for_system(cls, system: System, shape: tuple[int, ...], times: npt.ArrayLike) -> GridInterpolant:
        """The interpolant of ``solve_tube(system, shape, times)`` values (times incl. 0)."""
        times_ = tuple(float(t) for t in np.asarray(times, dtype=np.float64).reshape(-1))
        if len(times_) < 2 or times_[0] != 0.0 or np.any(np.diff(times_) <= 0):
            raise ValueError(f"times must be increasing times-to-go starting at 0, at least two; got {times_}")
        lower, spacing, periodic = [], [], []
        for i, ((lo, hi), n) in enumerate(zip(system.state_test_range, shape, strict=True)):
            wraps = i in system.angle_dims
            lower.append(float(lo))
            spacing.append((float(hi) - float(lo)) / (n if wraps else n - 1))
            periodic.append(wraps)
        return cls(tuple(lower), tuple(spacing), tuple(int(n) for n in shape), tuple(periodic), times_)

    def __call__(self, values: Array, t: ArrayLike, x: Array) -> Array:
        """Scalar ``V(t, x)`` from ``values`` ``(len(times), *shape)``, ``t`` scalar (s), ``x`` ``(d,)``."""
        times = jnp.asarray(self.times, x.dtype)
        t = jnp.asarray(t, x.dtype)
        k0 = jnp.clip(jnp.searchsorted(times, t, side="right") - 1, 0, len(self.times) - 2)
        wt = jnp.clip((t - times[k0]) / (times[k0 + 1] - times[k0]), 0.0, 1.0)
        axes = [(k0, k0 + 1, wt)]
        for i, n in enumerate(self.shape):
            s = (x[i] - self.lower[i]) / self.spacing[i]
            if self.periodic[i]:
                s = jnp.mod(s, n)
                base = jnp.floor(s)
                i0 = base.astype(jnp.int32) % n
                axes.append((i0, (i0 + 1) % n, s - base))
            else:
                s = jnp.clip(s, 0.0, n - 1.0)
                i0 = jnp.clip(jnp.floor(s), 0, n - 2).astype(jnp.int32)
                axes.append((i0, i0 + 1, s - i0))
        total = jnp.zeros((), x.dtype)
        for corner in itertools.product((0, 1), repeat=len(axes)):
            index = tuple(hi if c else lo for c, (lo, hi, _) in zip(corner, axes, strict=True))
            weight = functools.reduce(jnp.multiply,
                                      [w if c else 1.0 - w for c, (_, _, w) in zip(corner, axes, strict=True)])
            total = total + weight * values[index].astype(x.dtype)
        return total


def tube_times(t_max: float, time_step: float) -> np.ndarray:
    """Uniform times-to-go ``0, ..., t_max`` (s) with steps of at most ``time_step``."""
    return np.linspace(0.0, t_max, _num_tube_times(t_max, time_step))


def _num_tube_times(t_max: float, time_step: float) -> int:
    if not (math.isfinite(t_max) and t_max > 0 and math.isfinite(time_step) and time_step > 0):
        raise ValueError(f"t_max and time_step must be positive; got {t_max!r}, {time_step!r}")
    return max(1, math.ceil(t_max / time_step - 1e-9)) + 1


def tube_value_function(system: System, values: np.ndarray, times: ArrayLike, *,
                        dtype: DTypeLike = np.float32) -> ValueFunction:
    """The ``ValueFunction`` interpolating tube values already solved (``solve_tube``).

    Args:
        system: the solved problem.
        values: ``(len(times), *shape)`` tube values on the ``solve_tube`` grid.
        times: their times-to-go (s), increasing from 0.
        dtype: dtype of ``params``.

    Returns:
        a ``ValueFunction`` whose ``fn`` is a ``GridInterpolant`` (equal grids hash equal,
        so compiled rollouts are reused) and whose ``params`` are the ``values`` as a JAX array.
    """
    values = np.asarray(values)
    interpolant = GridInterpolant.for_system(system, tuple(values.shape[1:]), times)
    if values.shape != (len(interpolant.times), *interpolant.shape) or len(interpolant.shape) != system.state_dim:
        raise ValueError(f"values of shape {values.shape} do not match {len(interpolant.times)} times and "
                         f"the {system.state_dim}-dimensional state of {system.name}")
    name = f"grid {'x'.join(map(str, interpolant.shape))} tube"
    return ValueFunction(system, interpolant, jnp.asarray(values, dtype), name=name)


def grid_value_function(system: System, resolution: Resolution, *, time_step: float = 0.02,
                        accuracy: str = "very_high", dtype: DTypeLike = np.float32,
                        max_values: int | None = None) -> ValueFunction:
    """The grid tube as a certifiable value function (a ``ValueFunction``).

    Solves the tube (``solve_tube``) at the times-to-go ``tube_times(system.t_max, time_step)``
    and interpolates multilinearly in ``(t, x)`` (``GridInterpolant``): pass it wherever a
    value goes (``verify``, ``rollout``, ``early_exit_rollout``).

    Args:
        system: an avoid or reach system of at most 4 state dims.
        resolution: points per state dim, an int for all or one per dim.
        time_step: largest step (s) of the solved time grid.
        accuracy: ``hj.SolverSettings.with_accuracy`` preset.
        dtype: dtype of ``params`` (the ``(num_times, *shape)`` value array).
        max_values: most tube values (times x grid points); default ``MAX_TUBE_VALUES``
            (refused before solving, with the estimate).
    """
    num_times = _num_tube_times(system.t_max, time_step)
    check_tube_size(resolution_tuple(system, resolution), num_times, max_values,
                     f"time_step={time_step:g} over t_max={system.t_max:g} s")
    times = tube_times(system.t_max, time_step)
    _, values = solve_tube(system, resolution, times, accuracy=accuracy, max_values=max_values)
    return tube_value_function(system, values, times, dtype=dtype)


