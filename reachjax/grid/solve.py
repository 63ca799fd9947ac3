"""Grid ground truth of reachable tubes with ``hj_reachability``: the adapter, the solver, files.

The solver is StanfordASL's ``hj_reachability`` (the optional ``groundtruth`` extra; only
this module imports it, and without it everything but the solver still works). Our systems
already give ``H(x, p)`` with the optimal control and disturbance folded in;
``SystemDynamics`` hands that Hamiltonian to the solver unchanged.

Sign convention (checked in ``tests/grid/test_solve.py``). ``hj_reachability`` solves
``V_s + H_hj(x, grad V) = 0`` in real time ``s`` from ``s = 0`` back to ``s = -T`` with
``H_hj(x, p) = p . f(x, u*, d*)`` (control ``max`` or ``min`` as the game requires).
With time-to-go ``t = -s`` this reads ``V_t = H_hj``, which is DeepReach's ``dV/dt - H = 0``
(docs/method.md §3) when ``H_hj`` is our ``System.hamiltonian``: avoid (control maximises,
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

The grid tube as a value function is ``reachjax.grid.value``; metrics of learned tubes
against a grid solution are ``reachjax.grid.metrics``.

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

from reachjax.systems import System, system_from_dict, system_to_dict
from reachjax.types import Array, ArrayLike, PathLike
from reachjax.value.normalisation import split_legacy_system_dict

__all__ = ["ACCURACIES", "GroundTruth", "SystemDynamics", "cell_weights", "check_ground_truth", "check_tube_size",
           "grid_states", "lattice_states",
           "load_ground_truth", "resolution_tuple", "save_ground_truth", "solve_ground_truth", "solve_tube"]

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


def resolution_tuple(system: System, resolution: Resolution) -> tuple[int, ...]:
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
    return np.asarray(_hj_grid(system, resolution_tuple(system, resolution)).states)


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
    shape = resolution_tuple(system, resolution)
    times = np.asarray(times, dtype=np.float64).reshape(-1)
    check_tube_size(shape, times.size + 1, max_values, f"solving {times.size} times-to-go on a {shape} grid")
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


def check_tube_size(shape: tuple[int, ...], num_times: int, max_values: int | None, what: str) -> None:
    """Refuse a tube of more than ``max_values`` (default ``MAX_TUBE_VALUES``) values, with the estimate."""
    limit = MAX_TUBE_VALUES if max_values is None else max_values
    points = math.prod(shape)
    total = num_times * points
    if total > limit:
        raise ValueError(f"{what} gives {num_times:,} solved times x {points:,} grid points = {total:.3g} tube "
                         f"values (about {4 * total / 1e9:.3g} GB as float32), more than max_values={limit:,}; "
                         "use fewer times or pass a larger max_values")


def lattice_states(system: System, shape: tuple[int, ...]) -> np.ndarray:
    """``(*shape, state_dim)`` float64 grid points of the test box, as ``solve_tube`` lays them out
    (angle dims periodic without the endpoint), computed without hj_reachability."""
    axes = [np.linspace(lo, hi, n, endpoint=i not in system.angle_dims)
            for i, ((lo, hi), n) in enumerate(zip(system.state_test_range, shape, strict=True))]
    return np.stack(np.meshgrid(*axes, indexing="ij"), -1)


def check_ground_truth(gt: GroundTruth, source: object = "ground truth") -> GroundTruth:
    """``gt``, after checking that its states are the grid of its system's test box at its
    resolution (within 1e-3 of a cell in every dim) and that its values are finite; a
    ``ValueError`` naming ``source`` otherwise (a shifted or foreign grid gives wrong metrics)."""
    system = gt.system
    try:
        shape = resolution_tuple(system, gt.shape) if np.ndim(gt.values) == system.state_dim else None
    except ValueError as err:
        raise ValueError(f"{source}: {err}") from None
    if shape is None or np.shape(gt.states) != (*shape, system.state_dim):
        raise ValueError(f"{source}: values {np.shape(gt.values)} / states {np.shape(gt.states)} are not a grid "
                         f"over the {system.state_dim} state dims of {system.name}")
    states = np.asarray(gt.states, np.float64)
    if not np.all(np.isfinite(states)):
        raise ValueError(f"{source}: the grid states hold NaN or infinite coordinates")
    expected = lattice_states(system, shape)
    spacing = np.array([(hi - lo) / (n - (i not in system.angle_dims))
                        for i, ((lo, hi), n) in enumerate(zip(system.state_test_range, shape, strict=True))])
    off = np.max(np.abs(states - expected).reshape(-1, system.state_dim), axis=0) / spacing
    if np.any(off > 1e-3):
        dim = int(np.argmax(off))
        raise ValueError(f"{source}: the grid states are not the {'x'.join(map(str, shape))} grid of the test box of "
                         f"{system.name} (dim {dim} is off by up to {off[dim]:.3g} cells, box "
                         f"{list(system.state_test_range[dim])}); solve it again with 'ground-truth'")
    values = np.asarray(gt.values)
    if not np.all(np.isfinite(values)):
        bad = int(np.sum(~np.isfinite(values)))
        raise ValueError(f"{source}: {bad} of {values.size} grid values are NaN or infinite; a ground truth "
                         "holds finite values")
    return gt


def save_ground_truth(gt: GroundTruth, path: PathLike) -> Path:
    """Write ``states``, ``values``, ``system`` (JSON) and ``resolution`` to an npz, atomically."""
    from reachjax.util.files import atomic_save_npz

    path = Path(path)
    if path.suffix != ".npz":
        raise ValueError(f"ground-truth file must end in .npz; got {path}")
    return atomic_save_npz(path, states=np.asarray(gt.states), values=np.asarray(gt.values),
                           system=np.asarray(json.dumps(system_to_dict(gt.system), sort_keys=True)),
                           resolution=np.asarray(gt.shape, dtype=np.int64),
                           accuracy=np.asarray(gt.accuracy), solve_seconds=np.asarray(gt.solve_seconds))


def load_ground_truth(path: PathLike, *, check: bool = True) -> GroundTruth:
    """Inverse of ``save_ground_truth``; checks shapes against the stored resolution and, with
    ``check``, the grid against the system's test box and the values' finiteness
    (``check_ground_truth``; ``compare`` checks it again)."""
    from reachjax.util.safe_load import load_npz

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
    gt = GroundTruth(states=states, values=values, system=system, accuracy=accuracy, solve_seconds=seconds)
    return check_ground_truth(gt, path) if check else gt
