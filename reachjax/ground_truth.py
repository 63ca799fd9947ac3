"""Grid ground truth of reachable tubes with ``hj_reachability``, and metrics of learned tubes against it.

The solver is StanfordASL's ``hj_reachability`` (the optional ``groundtruth`` extra; only
this module imports it, and without it everything but the solver still works). Our systems
already give ``H(x, p)`` with the optimal control and disturbance folded in;
``SystemDynamics`` hands that Hamiltonian to the solver unchanged.

Sign convention (checked in ``tests/test_ground_truth.py``). ``hj_reachability`` solves
``V_s + H_hj(x, grad V) = 0`` in real time ``s`` from ``s = 0`` back to ``s = -T`` with
``H_hj(x, p) = p . f(x, u*, d*)`` (control ``max`` or ``min`` as the game requires).
With time-to-go ``t = -s`` this reads ``V_t = H_hj``, which is DeepReach's ``dV/dt - H = 0``
(SPEC section 3) when ``H_hj`` is our ``System.hamiltonian``: avoid (control maximises,
disturbance minimises) and reach (control minimises) alike. So no sign flips: the solver's
``time`` argument is ``-t`` and its Hamiltonian is ours. The tube is the value
postprocessor ``V <- min(V, l)`` after every Runge-Kutta step, which gives
``V(x, t) = min over s in [0, t] of l(x(s))`` under optimal play: the BRT ``{V <= 0}``
is the unsafe set for avoid and the set that reaches the target within ``t`` for reach.

Lax-Friedrichs dissipation needs ``|dH/dp_i| <= max |f_i(x, u, d)|`` over admissible
``(u, d)``; ``SystemDynamics`` takes that maximum over ``system.control_samples(3) x
system.disturbance_samples(3)``. That is exact for dynamics affine in ``(u, d)`` with
interval control sets whose samples include the endpoints (dubins3d, air3d: for dubins3d
it gives ``(|v cos th|, |v sin th|, w)``).

``grid_value_function`` wraps a tube solved on a time grid ``0 .. t_max`` as a
``(ValueFunction, params)`` pair (``GridInterpolant``: multilinear in ``(t, x)``, periodic
in angles, clamped outside the box) that ``rollout`` and ``verify`` take like a network.

Compatibility: ``hj_reachability`` 0.7.0 runs unchanged on jax 0.10.2 (no shim needed).
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
import json
import math
import time as _time
from pathlib import Path
from typing import Any, TypeGuard

import jax
import jax.numpy as jnp
import numpy as np
import numpy.typing as npt

from reachjax.chunking import chunked_map
from reachjax.normalisation import split_legacy_system_dict
from reachjax.systems import System, system_from_dict, system_to_dict
from reachjax.types import Array, ArrayLike, DTypeLike, PathLike
from reachjax.value import Value, ValueFunction, as_value, batched_values

__all__ = ["GridInterpolant", "GroundTruth", "SystemDynamics", "brt_metrics", "cell_weights", "compare",
           "grid_brt_agreement", "grid_states", "grid_value_function", "learned_values_on_grid", "load_ground_truth",
           "save_ground_truth", "solve_ground_truth", "solve_tube", "tube_times", "tube_value_function"]

ACCURACIES = ("low", "medium", "high", "very_high")
#: Grids beyond this many points are refused (a 101^3 grid has 1.03e6).
MAX_GRID_POINTS = 50_000_000
#: Dense grids are for low-dimensional systems (dubins3d, air3d); 6D and 9D are out of reach.
MAX_GRID_DIM = 4
#: Most values (solved times x grid points, 4 bytes each) of one tube; ``max_values`` raises it.
MAX_TUBE_VALUES = 500_000_000


_DynamicsBase: Any  # hj.Dynamics, or object without hj_reachability
try:  # optional dependency: the rest of reachjax works without it
    import hj_reachability as _hj_module
    _DynamicsBase = _hj_module.Dynamics
except ImportError as _e:  # pragma: no cover - depends on the environment
    _hj_module, _HJ_IMPORT_ERROR, _DynamicsBase = None, _e, object


def _hj():
    if _hj_module is None:  # pragma: no cover
        raise ImportError("grid ground truth needs the optional 'hj-reachability' package: "
                          "pip install 'reachjax[groundtruth]'") from _HJ_IMPORT_ERROR
    return _hj_module


# ---- lattice --------------------------------------------------------------------------------

#: Points per state dim: one int for all dims, or one per dim.
Resolution = int | tuple[int, ...]


def _resolution_tuple(system: System, resolution: Resolution) -> tuple[int, ...]:
    if system.state_dim > MAX_GRID_DIM:
        raise ValueError(f"{system.name} has {system.state_dim} state dimensions; grid ground truth is for "
                         f"at most {MAX_GRID_DIM} (dubins3d, air3d)")
    def integer(n) -> TypeGuard[int | np.integer]:
        return isinstance(n, (int, np.integer)) and not isinstance(n, (bool, np.bool_))

    if integer(resolution):
        shape = (int(resolution),) * system.state_dim
    elif isinstance(resolution, (tuple, list, np.ndarray)) and all(integer(n) for n in resolution):
        shape = tuple(int(n) for n in resolution)
    else:
        raise ValueError(f"resolution must be an integer (points per dimension) or {system.state_dim} integers; "
                         f"got {resolution!r}")
    if len(shape) != system.state_dim:
        raise ValueError(f"resolution needs one entry per state dimension of {system.name} "
                         f"({system.state_dim}); got {resolution!r}")
    if any(n < 5 for n in shape):
        raise ValueError(f"every resolution entry must be >= 5 (WENO stencils); got {shape}")
    if math.prod(shape) > MAX_GRID_POINTS:
        raise ValueError(f"grid of shape {shape} has {math.prod(shape)} points, more than {MAX_GRID_POINTS}")
    return shape


def _hj_grid(system: System, shape: tuple[int, ...]):
    """``hj.Grid`` over the test box; angle dims periodic (``[-pi, pi)``, no endpoint)."""
    hj = _hj()
    lo, hi = (np.asarray(r, dtype=np.float64) for r in zip(*system.state_test_range, strict=True))
    return hj.Grid.from_lattice_parameters_and_boundary_conditions(
        hj.sets.Box(lo, hi), shape, periodic_dims=tuple(system.angle_dims))


def grid_states(system: System, resolution: Resolution) -> np.ndarray:
    """``(*shape, state_dim)`` grid points of the test box used by ``solve_tube``."""
    return np.asarray(_hj_grid(system, _resolution_tuple(system, resolution)).states)


def cell_weights(system: System, shape: tuple[int, ...]) -> np.ndarray:
    """``shape`` volume weights of the grid points (trapezoid rule), summing to 1.

    Non-periodic dims include both box faces, whose points stand for half cells;
    periodic (angle) dims are uniform.
    """
    weights = []
    for i, n in enumerate(shape):
        w = np.ones(n)
        if i not in system.angle_dims:
            w[0] = w[-1] = 0.5
        weights.append(w / w.sum())
    return functools.reduce(np.multiply.outer, weights)


# ---- hj_reachability adapter ------------------------------------------------------------------

class SystemDynamics(_DynamicsBase):
    """``hj.Dynamics`` that delegates the Hamiltonian and optimal inputs to a reachjax ``System``.

    Equal systems give equal (and equally hashed) adapters, so ``hj.solve`` (which takes
    the dynamics as a static jit argument) reuses its compiled code.
    """

    def __init__(self, system: System, num_bound_samples: int = 3) -> None:
        hj = _hj()
        if system.mode not in ("avoid", "reach"):
            raise ValueError(f"grid ground truth supports avoid and reach tubes; "
                             f"{system.name} has mode {system.mode!r}")
        self.system = system
        self.num_bound_samples = int(num_bound_samples)
        controls = np.asarray(system.control_samples(self.num_bound_samples), dtype=np.float64)
        if system.disturbance_dim:
            disturbances = np.asarray(system.disturbance_samples(self.num_bound_samples), dtype=np.float64)
        else:
            disturbances = np.zeros((1, 0))
        pairs = list(itertools.product(range(len(controls)), range(len(disturbances))))
        self._bound_controls = controls[[i for i, _ in pairs]]
        self._bound_disturbances = disturbances[[j for _, j in pairs]]
        control_mode = "max" if system.mode.control_maximises else "min"
        disturbance_mode = "min" if control_mode == "max" else "max"
        super().__init__(control_mode, disturbance_mode,
                         hj.sets.Box(controls.min(0), controls.max(0)),
                         hj.sets.Box(disturbances.min(0), disturbances.max(0)))

    def __eq__(self, other):
        return (type(other) is type(self) and other.system == self.system
                and other.num_bound_samples == self.num_bound_samples)

    def __hash__(self):
        return hash((type(self).__name__, self.system, self.num_bound_samples))

    def __repr__(self):
        return f"SystemDynamics({self.system!r})"

    def __call__(self, state: Array, control: Array, disturbance: Array, time: ArrayLike) -> Array:
        return self.system.dynamics(state, control, disturbance)

    def optimal_control_and_disturbance(self, state: Array, time: ArrayLike, grad_value: Array
                                        ) -> tuple[Array, Array]:
        return (self.system.optimal_control(state, grad_value),
                self.system.optimal_disturbance(state, grad_value))

    def hamiltonian(self, state: Array, time: ArrayLike, value: ArrayLike, grad_value: Array) -> Array:
        # hj's H is ours: V_s + H = 0 in real time s = -(time-to-go); see the module docstring.
        del time, value
        return self.system.hamiltonian(state, grad_value)

    def partial_max_magnitudes(self, state: Array, time: ArrayLike, value: ArrayLike, grad_value_box: object
                               ) -> Array:
        """``max |f_i(x, u, d)|`` over the bound samples: a bound on ``|dH/dp_i|``."""
        del time, value, grad_value_box
        u = jnp.asarray(self._bound_controls, state.dtype)
        d = jnp.asarray(self._bound_disturbances, state.dtype)
        f = jax.vmap(lambda ui, di: self.system.dynamics(state, ui, di))(u, d)
        return jnp.max(jnp.abs(f), axis=0)


@dataclasses.dataclass(frozen=True)
class _MinWithTarget:
    """Value postprocessor ``v -> min(v, l)`` on the grid; hashes by value (no recompiles)."""

    system: System
    shape: tuple[int, ...]

    def __call__(self, t, v):
        del t
        states = _hj_grid(self.system, self.shape).states.astype(v.dtype)
        flat = states.reshape(-1, self.system.state_dim)
        target = jax.vmap(self.system.target)(flat).reshape(self.shape)
        return jnp.minimum(v, target)


# ---- solving ----------------------------------------------------------------------------------

def solve_tube(system: System, resolution: Resolution, times: npt.ArrayLike, *, accuracy: str = "very_high",
               max_values: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Tube values on the test-box grid at each time-to-go in ``times``.

    Args:
        system: an avoid or reach system (dubins3d, air3d, ...).
        resolution: points per dimension, an int for all dims or one per dim.
        times: increasing times-to-go ``>= 0`` (a leading 0 is added if missing).
        accuracy: ``hj.SolverSettings.with_accuracy`` preset.
        max_values: most tube values (times x grid points) to solve for; default
            ``MAX_TUBE_VALUES``.

    Returns:
        ``(states, values)``: ``(*shape, d)`` grid states and ``(len(times), *shape)``
        values ``V(x, t)`` (``V(x, 0) = l(x)``), numpy float32 (float64 under x64).
    """
    hj = _hj()
    if accuracy not in ACCURACIES:
        raise ValueError(f"accuracy must be one of {ACCURACIES}; got {accuracy!r}")
    shape = _resolution_tuple(system, resolution)
    times = np.asarray(times, dtype=np.float64).reshape(-1)
    _check_tube_size(shape, times.size + 1, max_values, f"solving {times.size} times-to-go on a {shape} grid")
    if times.size == 0 or np.any(times < 0) or np.any(np.diff(times) <= 0):
        raise ValueError(f"times must be increasing times-to-go >= 0; got {times}")
    prepend = times[0] > 0
    hj_times = -np.concatenate([[0.0], times]) if prepend else -times
    grid = _hj_grid(system, shape)
    dynamics = SystemDynamics(system)
    postprocessor = _MinWithTarget(system, shape)
    initial = postprocessor(0.0, jnp.full(shape, jnp.inf, grid.states.dtype))
    settings = hj.SolverSettings.with_accuracy(accuracy, value_postprocessor=postprocessor)
    values = hj.solve(settings, dynamics, grid, jnp.asarray(hj_times, grid.states.dtype), initial,
                      progress_bar=False)
    values = np.asarray(values)
    if prepend:
        values = values[1:]
    if not np.all(np.isfinite(values)):
        raise FloatingPointError(f"grid solution of {system.name} holds non-finite values")
    return np.asarray(grid.states), values


@dataclasses.dataclass(frozen=True, eq=False)
class GroundTruth:
    """Grid solution of a tube at time-to-go ``T = system.t_max``.

    Attributes:
        states: ``(*shape, state_dim)`` grid points of the test box.
        values: ``shape`` values ``V(x, T)``; the BRT is ``{values <= 0}``.
        system: the problem that was solved (horizon ``system.t_max``).
        accuracy: solver preset; ``solve_seconds``: wall time of the solve (nan if unknown).
    """

    states: np.ndarray
    values: np.ndarray
    system: System
    accuracy: str = "very_high"
    solve_seconds: float = float("nan")

    @property
    def shape(self) -> tuple[int, ...]:
        return tuple(self.values.shape)

    @property
    def weights(self) -> np.ndarray:
        """Volume weights of the grid points (``cell_weights``)."""
        return cell_weights(self.system, self.shape)

    @property
    def brt_fraction(self) -> float:
        """Volume fraction of the test box inside the grid BRT ``{V <= 0}``."""
        return float(np.sum(self.weights * (self.values <= 0)))


def solve_ground_truth(system: System, resolution: Resolution, *, accuracy: str = "very_high") -> GroundTruth:
    """Grid tube of ``system`` at ``T = system.t_max`` over its test box (see ``solve_tube``)."""
    start = _time.perf_counter()
    states, values = solve_tube(system, resolution, [system.t_max], accuracy=accuracy)
    return GroundTruth(states=states, values=values[-1], system=system, accuracy=accuracy,
                       solve_seconds=_time.perf_counter() - start)


# ---- the grid tube as a value function ----------------------------------------------------------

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


def _check_tube_size(shape: tuple[int, ...], num_times: int, max_values: int | None, what: str) -> None:
    """Refuse a tube of more than ``max_values`` (default ``MAX_TUBE_VALUES``) values, with the estimate."""
    limit = MAX_TUBE_VALUES if max_values is None else max_values
    points = math.prod(shape)
    total = num_times * points
    if total > limit:
        raise ValueError(f"{what} gives {num_times:,} solved times x {points:,} grid points = {total:.3g} tube "
                         f"values (about {4 * total / 1e9:.3g} GB as float32), more than max_values={limit:,}; "
                         "use fewer times or pass a larger max_values")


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
    _check_tube_size(_resolution_tuple(system, resolution), num_times, max_values,
                     f"time_step={time_step:g} over t_max={system.t_max:g} s")
    times = tube_times(system.t_max, time_step)
    _, values = solve_tube(system, resolution, times, accuracy=accuracy, max_values=max_values)
    return tube_value_function(system, values, times, dtype=dtype)


def grid_brt_agreement(gt: GroundTruth, states: ArrayLike) -> dict:
    """Where states the learned tube got wrong lie in the grid tube (avoid: its BRT ``V <= 0``).

    Each ``(m, d)`` state counts as ``in_grid_brt`` when the grid value interpolated at ``T``
    is ``<= 0`` (reach: ``>= 0``, outside the grid's reach set) and ``within_one_cell`` when
    some point of ``x + {-1, 0, 1}^d h`` (``h`` the grid spacing) is: the grid's resolution.

    Returns dict: ``counterexamples``, ``in_grid_brt``, ``within_one_cell``, ``grid_values``.
    """
    system = gt.system
    target = jax.vmap(system.target)(jnp.asarray(gt.states.reshape(-1, system.state_dim), jnp.float32))
    values = jnp.asarray(np.stack([np.asarray(target).reshape(gt.shape), gt.values]), jnp.float32)
    interpolant = GridInterpolant.for_system(system, gt.shape, [0.0, system.t_max])
    offsets = np.array(list(itertools.product((-1, 0, 1), repeat=system.state_dim)), np.float32)
    spacing = np.asarray(interpolant.spacing, np.float32)
    t_top, sign = np.float32(system.t_max), system.mode.sign
    at = jax.jit(jax.vmap(lambda x: interpolant(values, t_top, x)))
    states = np.asarray(states, np.float32).reshape(-1, system.state_dim)
    if not len(states):
        return {"counterexamples": 0, "in_grid_brt": 0, "within_one_cell": 0, "grid_values": []}
    own = np.asarray(at(jnp.asarray(states)))
    around = np.asarray(at(jnp.asarray((states[:, None, :] + offsets * spacing).reshape(-1, system.state_dim))))
    nearest = (sign * around).reshape(len(states), -1).min(axis=1)
    return {"counterexamples": len(states), "in_grid_brt": int(np.sum(sign * own <= 0)),
            "within_one_cell": int(np.sum(nearest <= 0)), "grid_values": own.tolist()}


def save_ground_truth(gt: GroundTruth, path: PathLike) -> Path:
    """Write ``states``, ``values``, ``system`` (JSON) and ``resolution`` to an npz, atomically."""
    from reachjax.io import atomic_save_npz

    path = Path(path)
    if path.suffix != ".npz":
        raise ValueError(f"ground-truth file must end in .npz; got {path}")
    return atomic_save_npz(path, states=np.asarray(gt.states), values=np.asarray(gt.values),
                           system=np.asarray(json.dumps(system_to_dict(gt.system), sort_keys=True)),
                           resolution=np.asarray(gt.shape, dtype=np.int64),
                           accuracy=np.asarray(gt.accuracy), solve_seconds=np.asarray(gt.solve_seconds))


def load_ground_truth(path: PathLike) -> GroundTruth:
    """Inverse of ``save_ground_truth``; checks shapes against the stored resolution."""
    from reachjax.io import load_npz

    path = Path(path)
    data = load_npz(path, ("states", "values", "system", "resolution"), what="ground-truth file")
    try:
        states, values = data["states"], data["values"]
        # files written when the network normalisation was part of the system carry angle_alpha_factor
        system = system_from_dict(split_legacy_system_dict(json.loads(str(data["system"])))[0])
        resolution = tuple(int(n) for n in np.atleast_1d(data["resolution"]))
        accuracy = str(data["accuracy"]) if "accuracy" in data else "unknown"
        seconds = float(data["solve_seconds"]) if "solve_seconds" in data else float("nan")
    except (TypeError, KeyError, AttributeError, json.JSONDecodeError) as err:
        raise ValueError(f"{path}: not a ground-truth file written by save_ground_truth ({err})") from None
    if values.shape != resolution or states.shape != (*resolution, system.state_dim):
        raise ValueError(f"{path}: values {values.shape} / states {states.shape} do not match "
                         f"resolution {resolution} of {system.name}")
    return GroundTruth(states=states, values=values, system=system, accuracy=accuracy, solve_seconds=seconds)


# ---- metrics ------------------------------------------------------------------------------------

def _ratio(num: float, den: float) -> float:
    return float(num / den) if den > 0 else float("nan")


def brt_metrics(learned_values: ArrayLike, gt_values: ArrayLike, mode: str, *,
                weights: ArrayLike | None = None) -> dict:
    """Compare a learned tube with the grid one on the same points; all sets are ``{V <= 0}``.

    Args:
        learned_values, gt_values: values at the same points (any equal shapes).
        mode: ``"avoid"`` (the BRT is unsafe) or ``"reach"`` (the BRT is the set we want).
        weights: optional volume weight of each point (default uniform); normalised to sum 1.

    Returns a dict of floats (``nan`` where a denominator is empty):
        ``iou``: ``|L & G| / |L | G|`` of the learned and grid BRTs;
        ``learned_brt_fraction``, ``grid_brt_fraction``: BRT volumes as fractions of the box;
        ``volume_error``: ``learned_brt_fraction - grid_brt_fraction``;
        ``false_safe_fraction_of_box``: volume the learned tube wrongly calls safe, as a
        fraction of the box. Avoid: grid-unsafe (``G``) states outside ``L``; reach: states
        in ``L`` (claimed reachable) outside ``G``;
        ``false_safe_fraction_of_grid_brt``: the same volume over ``|G|`` (avoid: the share
        of the true unsafe set the learned tube misses);
        ``false_safe_fraction_of_learned_safe_set``: the same volume over the set the
        learned tube certifies (avoid: ``not L``; reach: ``L``), the rate a scenario
        verification of ``{V >= 0}`` / ``{V <= 0}`` estimates;
        ``conservative_fraction_of_box``: the opposite error (learned unsafe / unreachable
        though the grid says safe / reachable);
        ``num_points``.
    """
    if mode not in ("avoid", "reach"):
        raise ValueError(f"mode must be 'avoid' or 'reach'; got {mode!r}")
    learned = np.asarray(learned_values)
    grid = np.asarray(gt_values)
    if learned.shape != grid.shape:
        raise ValueError(f"learned values {learned.shape} and ground truth {grid.shape} differ in shape")
    if np.isnan(learned).any() or np.isnan(grid).any():
        raise ValueError("values hold NaN")
    w = np.ones(grid.shape) if weights is None else np.broadcast_to(np.asarray(weights, np.float64), grid.shape)
    if np.any(w < 0) or not w.sum() > 0:
        raise ValueError("weights must be non-negative with a positive sum")
    w = w / w.sum()
    in_l, in_g = learned <= 0, grid <= 0
    vol = lambda mask: float(np.sum(w[mask]))
    inter, union = vol(in_l & in_g), vol(in_l | in_g)
    lf, gf = vol(in_l), vol(in_g)
    if mode == "avoid":
        false_safe, conservative, certified = vol(in_g & ~in_l), vol(in_l & ~in_g), 1.0 - lf
    else:
        false_safe, conservative, certified = vol(in_l & ~in_g), vol(in_g & ~in_l), lf
    return {
        "mode": mode,
        "iou": _ratio(inter, union),
        "learned_brt_fraction": lf,
        "grid_brt_fraction": gf,
        "volume_error": lf - gf,
        "false_safe_fraction_of_box": false_safe,
        "false_safe_fraction_of_grid_brt": _ratio(false_safe, gf),
        "false_safe_fraction_of_learned_safe_set": _ratio(false_safe, certified),
        "conservative_fraction_of_box": conservative,
        "num_points": int(grid.size),
    }


def _check_compatible(model_system: System, gt_system: System):
    """The model must describe the solved problem (its normalisation is the model's own business)."""
    ours, theirs = system_to_dict(model_system), system_to_dict(gt_system)
    if ours != theirs:
        diff = {k: (ours.get(k), theirs.get(k)) for k in ours.keys() | theirs.keys() if ours.get(k) != theirs.get(k)}
        raise ValueError(f"model system differs from the ground truth's (model, grid): {diff}")


def learned_values_on_grid(value: Value, gt: GroundTruth, *, chunk_size: int = 65536) -> np.ndarray:
    """``V(x, T)`` of ``value`` at the ground-truth grid states, float32, in fixed-size chunks."""
    flat = np.asarray(gt.states, dtype=np.float32).reshape(-1, gt.system.state_dim)
    chunk_size = max(1, min(int(chunk_size), flat.shape[0]))
    fn = jax.jit(lambda v, x: batched_values(v, jnp.float32(gt.system.t_max), x))
    out = chunked_map(lambda block: fn(value, jnp.asarray(block)), flat, chunk_size)
    return out.reshape(gt.shape)


def compare(value: Value, gt: GroundTruth, *, chunk_size: int = 65536) -> dict:
    """``brt_metrics`` of the tube of ``value`` at ``t = T`` against the grid (volume-weighted)."""
    value = as_value(value)
    _check_compatible(value.system, gt.system)
    learned = learned_values_on_grid(value, gt, chunk_size=chunk_size)
    if not np.all(np.isfinite(learned)):
        raise FloatingPointError("learned values on the grid are not finite")
    metrics = brt_metrics(learned, gt.values, gt.system.mode, weights=gt.weights)
    metrics["resolution"] = list(gt.shape)
    return metrics
