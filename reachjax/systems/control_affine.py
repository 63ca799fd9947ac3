"""Systems from their dynamics alone: ``dx/dt = f(x) + G(x) u + H(x) d`` with box input sets.

A subclass is a plain frozen dataclass (registered as a static pytree when it is defined)
that gives, for one state, ``drift(x)`` (``f``, shape ``(state_dim,)``), ``control_matrix(x)``
(``G``, ``(state_dim, control_dim)``), optionally ``disturbance_matrix(x)`` (``H``), the
box bounds ``control_bounds`` / ``disturbance_bounds`` (``((lo, ...), (hi, ...))``, as
hj_reachability's ``sets.Box``), ``target`` (and ``avoid_set`` for reach-avoid) and the test
box. The dynamics, the Hamiltonian and the optimal inputs follow from the mode
(``Mode.control_maximises``): with ``c = G^T p`` the control term of ``H`` is
``sum_i max/min over u_i in [lo_i, hi_i] of c_i u_i = c . mid +- |c| . half``, attained at
``u_i = mid_i + half_i sign(c_i)`` (maximising) or ``mid_i - half_i sign(c_i)``; the
disturbance plays the other side. ``check_system`` tests any system: shapes, dtypes,
finiteness, ``jit``, and the Hamiltonian and optimal inputs against densely sampled inputs.
"""

from __future__ import annotations

import abc
import dataclasses
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from reachjax.systems.base import System, check_static, tracing_hint

__all__ = ["ControlAffineSystem", "SystemCheck", "SystemCheckError", "check_system"]


def _box(bounds, dim, what):
    if dim == 0:
        return np.zeros((0,)), np.zeros((0,))
    try:
        lo, hi = (np.asarray(b, np.float64).reshape(-1) for b in bounds)
    except (TypeError, ValueError):
        lo = hi = np.zeros((0,))
    if lo.shape != (dim,) or hi.shape != (dim,) or not np.all(lo <= hi) or not np.all(np.isfinite([lo, hi])):
        raise ValueError(f"{what} must be ((lo,) * {dim}, (hi,) * {dim}) with finite lo <= hi; got {bounds!r}")
    return lo, hi


@dataclasses.dataclass(frozen=True)
class ControlAffineSystem(System):
    """``dx/dt = drift(x) + control_matrix(x) u + disturbance_matrix(x) d`` on box input sets.

    Besides ``System``'s class variables and fields, a subclass defines the methods
    ``drift(x)`` and ``control_matrix(x)`` (and ``disturbance_matrix(x)`` when
    ``disturbance_dim > 0``) and the input boxes ``control_bounds`` / ``disturbance_bounds``
    (``((lo,) * dim, (hi,) * dim)``). Give a box as a dataclass field with a default when it
    is a parameter (``control_bounds: tuple = ((-1.0,), (1.0,))``), or as a property of scalar
    fields such as ``omega_max: float = 1.1``; a field is stored as nested float tuples.
    ``dynamics``, ``hamiltonian``, ``optimal_control``, ``optimal_disturbance`` and the input
    samples of ``check_system`` are derived.
    """

    def __post_init__(self):
        super().__post_init__()
        names = {f.name for f in dataclasses.fields(self)}
        for what, dim in (("control_bounds", self.control_dim), ("disturbance_bounds", self.disturbance_dim)):
            if what in names:  # a constructor argument: nested float tuples hash and survive a JSON round trip
                lo, hi = _box(getattr(self, what), dim, what)
                object.__setattr__(self, what, (tuple(lo.tolist()), tuple(hi.tolist())))
            else:
                _box(self._bounds(what, dim), dim, what)

    @abc.abstractmethod
    def drift(self, x: jax.Array) -> jax.Array:
        """``f(x)``, ``(state_dim,)``."""

    @abc.abstractmethod
    def control_matrix(self, x: jax.Array) -> jax.Array:
        """``G(x)``, ``(state_dim, control_dim)``."""

    def disturbance_matrix(self, x: jax.Array) -> jax.Array:
        """``H(x)``, ``(state_dim, disturbance_dim)`` (zero columns by default)."""
        return jnp.zeros((self.state_dim, self.disturbance_dim), x.dtype)

    def _bounds(self, what: str, dim: int):
        bounds = getattr(self, what, None)
        if bounds is None:
            if dim == 0:
                return (), ()
            raise TypeError(f"{type(self).__name__} must define {what} = ((lo,) * {dim}, (hi,) * {dim}): a dataclass "
                            f"field with a default, or a property of its fields")
        return bounds

    def _halves(self, what, dim, dtype):
        lo, hi = _box(self._bounds(what, dim), dim, what)
        return jnp.asarray((lo + hi) / 2, dtype), jnp.asarray((hi - lo) / 2, dtype)

    def _sign(self) -> float:
        return 1.0 if self.mode.control_maximises else -1.0

    def dynamics(self, x: jax.Array, u: jax.Array, d: jax.Array) -> jax.Array:
        out = self.drift(x) + self.control_matrix(x) @ u
        return out + self.disturbance_matrix(x) @ d if self.disturbance_dim else out

    def optimal_control(self, x: jax.Array, p: jax.Array) -> jax.Array:
        """``mid + sign * half * sign(G^T p)``: the box vertex extremising ``p . G u``."""
        mid, half = self._halves("control_bounds", self.control_dim, x.dtype)
        c = self.control_matrix(x).T @ p
        return mid + self._sign() * half * jnp.sign(c)

    def optimal_disturbance(self, x: jax.Array, p: jax.Array) -> jax.Array:
        """``mid - sign * half * sign(H^T p)``: the disturbance plays against the control."""
        if not self.disturbance_dim:
            return jnp.zeros((0,), x.dtype)
        mid, half = self._halves("disturbance_bounds", self.disturbance_dim, x.dtype)
        c = self.disturbance_matrix(x).T @ p
        return mid - self._sign() * half * jnp.sign(c)

    def hamiltonian(self, x: jax.Array, p: jax.Array) -> jax.Array:
        """``p . f + c . mid + sign |c| . half`` (``c = G^T p``), the disturbance's term with ``-sign``."""
        sign = self._sign()
        mid, half = self._halves("control_bounds", self.control_dim, x.dtype)
        c = self.control_matrix(x).T @ p
        h = p @ self.drift(x) + c @ mid + sign * (jnp.abs(c) @ half)
        if self.disturbance_dim:
            mid_d, half_d = self._halves("disturbance_bounds", self.disturbance_dim, x.dtype)
            c_d = self.disturbance_matrix(x).T @ p
            h = h + c_d @ mid_d - sign * (jnp.abs(c_d) @ half_d)
        return h

    def control_samples(self, num: int, seed: int = 0) -> np.ndarray:
        return _box_samples(self._bounds("control_bounds", self.control_dim), self.control_dim, num, seed,
                            "control_bounds")

    def disturbance_samples(self, num: int, seed: int = 0) -> np.ndarray:
        return _box_samples(self._bounds("disturbance_bounds", self.disturbance_dim), self.disturbance_dim, num,
                            seed, "disturbance_bounds")


def _box_samples(bounds, dim, num, seed, what):
    """The box's vertices, then uniform points: ``(max(num, 2**dim), dim)``."""
    if dim == 0:
        return np.zeros((num, 0))
    lo, hi = _box(bounds, dim, what)
    corners = np.array(np.meshgrid(*[[a, b] for a, b in zip(lo, hi, strict=True)], indexing="ij")).reshape(dim, -1).T
    inner = np.random.default_rng(seed).uniform(lo, hi, (max(num - len(corners), 0), dim))
    return np.concatenate([corners, inner])


@dataclasses.dataclass(frozen=True)
class SystemCheck:
    """What ``check_system`` measured on a system that passed: the largest relative errors,
    each ``|error| / (1 + |H|)`` over the sampled states and costates (all at most ``rtol``).

    Attributes:
        hamiltonian_vs_optimal_inputs: ``|H(x, p) - p . f(x, u*, d*)|``.
        control_beaten_by_sample: how far the best sampled control beats ``u*`` against ``d*``
            (0 when none does).
        disturbance_beaten_by_sample: how far the best sampled disturbance beats ``d*``
            against ``u*`` (0 when none does).
    """

    hamiltonian_vs_optimal_inputs: float
    control_beaten_by_sample: float
    disturbance_beaten_by_sample: float

    @property
    def largest(self) -> float:
        """The largest of the three relative errors."""
        return max(self.as_dict().values())

    def as_dict(self) -> dict[str, float]:
        """The errors by name (JSON-ready)."""
        return dataclasses.asdict(self)


class SystemCheckError(ValueError):
    """A system's methods return the wrong shapes or dtypes, non-finite values, cannot be
    traced, or its Hamiltonian and optimal inputs disagree with its dynamics."""


# ---------------------------------------------------------------------------- the checks


def _check_declarations(system: System) -> None:
    cls = type(system).__name__
    for attr, least in (("state_dim", 1), ("control_dim", 0), ("disturbance_dim", 0)):
        value = getattr(system, attr)
        if not (isinstance(value, int) and not isinstance(value, bool) and value >= least):
            raise SystemCheckError(f"{system.name}: {cls}.{attr} must be an int ClassVar >= {least}; got {value!r}")
    try:
        box = np.asarray(system.state_test_range, np.float64)
    except (TypeError, ValueError):
        box = np.zeros((0,))
    if box.shape != (system.state_dim, 2) or not np.all(np.isfinite(box)) or not np.all(box[:, 0] < box[:, 1]):
        raise SystemCheckError(f"{system.name}: {cls}.state_test_range must be ((lo, hi),) * state_dim "
                               f"({system.state_dim} pairs, finite, lo < hi); got {system.state_test_range!r}")
    if not all(isinstance(i, int) and 0 <= i < system.state_dim for i in system.angle_dims):
        raise SystemCheckError(f"{system.name}: {cls}.angle_dims must be state indices in [0, {system.state_dim}); "
                               f"got {system.angle_dims!r}")


def _methods(system: System) -> list[tuple[str, Callable, tuple[int, ...]]]:
    """``(label, fn(system, x, p), expected shape)`` of every method ``check_system`` evaluates."""
    n, m, k = system.state_dim, system.control_dim, system.disturbance_dim
    methods: list[tuple[str, Callable, tuple[int, ...]]] = [("target(x)", lambda s, x, p: s.target(x), ())]
    if system.mode.has_avoid_set:
        methods.append(("avoid_set(x)", lambda s, x, p: s.avoid_set(x), ()))
    if isinstance(system, ControlAffineSystem):
        methods += [("drift(x)", lambda s, x, p: s.drift(x), (n,)),
                    ("control_matrix(x)", lambda s, x, p: s.control_matrix(x), (n, m)),
                    ("disturbance_matrix(x)", lambda s, x, p: s.disturbance_matrix(x), (n, k))]
    methods += [
        ("optimal_control(x, p)", lambda s, x, p: s.optimal_control(x, p), (m,)),
        ("optimal_disturbance(x, p)", lambda s, x, p: s.optimal_disturbance(x, p), (k,)),
        ("dynamics(x, u, d)", lambda s, x, p: s.dynamics(x, s.optimal_control(x, p), s.optimal_disturbance(x, p)),
         (n,)),
        ("hamiltonian(x, p)", lambda s, x, p: s.hamiltonian(x, p), ()),
    ]
    return methods


def _check_output(system: System, label: str, out, expected: tuple[int, ...], where) -> None:
    """One-line SystemCheckError unless ``out`` (batched) has shape ``expected``, a real dtype, finite values."""
    head = f"{system.name}: {type(system).__name__}.{label}"
    shape = tuple(np.shape(out))[1:]
    if shape != expected:
        want = "a scalar (shape ())" if expected == () else f"shape {expected}"
        raise SystemCheckError(f"{head} must return {want}; got shape {shape}")
    dtype = np.asarray(out).dtype
    if not np.issubdtype(dtype, np.floating):
        raise SystemCheckError(f"{head} must return real floating-point values; got dtype {dtype}")
    bad = ~np.isfinite(np.asarray(out)).reshape(len(out), -1).all(axis=1)
    if bad.any():
        raise SystemCheckError(f"{head} is not finite at {where(int(np.argmax(bad)))}")


def _evaluate(system: System, label: str, fn: Callable, x, p):
    """``fn`` over the batch under ``jax.jit`` (the system a jit argument); errors name the method."""
    head = f"{system.name}: {type(system).__name__}.{label}"
    try:
        return jax.jit(lambda s, xs, ps: jax.vmap(lambda xi, pi: fn(s, xi, pi))(xs, ps))(system, x, p)
    except NotImplementedError as err:
        raise SystemCheckError(f"{system.name}: {str(err).splitlines()[0] or type(err).__name__}") from err
    except Exception as err:  # any failure to trace is the method's fault, named here
        first = str(err).strip().splitlines()[0] if str(err).strip() else ""
        raise SystemCheckError(f"{head} fails under jax.jit / vmap on one state: {type(err).__name__}: "
                               f"{first}") from err


def _check_samples(system: System, num: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    out = []
    for label, method, dim in (("control_samples", system.control_samples, system.control_dim),
                               ("disturbance_samples", system.disturbance_samples, system.disturbance_dim)):
        head = f"{system.name}: {type(system).__name__}.{label}(num, seed)"
        try:
            samples = np.asarray(method(num, seed))
        except NotImplementedError as err:
            raise SystemCheckError(f"{system.name}: {str(err).splitlines()[0]}") from err
        if samples.ndim != 2 or samples.shape[1] != dim or samples.shape[0] < 1:
            raise SystemCheckError(f"{head} must return an (n, {dim}) array with n >= 1; got shape {samples.shape}")
        if not np.issubdtype(samples.dtype, np.floating) and not np.issubdtype(samples.dtype, np.integer):
            raise SystemCheckError(f"{head} must return real numbers; got dtype {samples.dtype}")
        if not np.all(np.isfinite(samples)):
            raise SystemCheckError(f"{head} returns non-finite inputs")
        out.append(samples)
    return out[0], out[1]


def check_system(system: System, *, num_states: int = 256, num_inputs: int = 64, seed: int = 0,
                 rtol: float = 1e-4) -> SystemCheck:
    """Check a system before it is trained or verified; returns the largest relative errors
    (a ``SystemCheck``).

    In order, each failure a one-line ``SystemCheckError`` naming the method (or class
    variable) at fault and, where it applies, the state: the system passes through ``jax.jit``
    (hashable, a static pytree: a ``TypeError`` with a hint otherwise); ``state_dim``,
    ``control_dim``, ``disturbance_dim``, ``state_test_range`` and ``angle_dims`` are
    consistent; at ``num_states`` test-box states and random costates, under ``jit`` and
    ``vmap``, ``target`` (and ``avoid_set``) return scalars, ``drift`` ``(state_dim,)``,
    ``control_matrix`` ``(state_dim, control_dim)``, ``disturbance_matrix`` ``(state_dim,
    disturbance_dim)``, the optimal inputs ``(control_dim,)`` / ``(disturbance_dim,)``,
    ``dynamics`` ``(state_dim,)`` and ``hamiltonian`` a scalar, all real and finite;
    ``control_samples`` / ``disturbance_samples`` are ``(n, dim)`` and finite. Then
    ``p . f(x, u*, d*)`` must equal ``H(x, p)``; no sampled control may beat ``u*`` against
    ``d*`` (avoid: larger, reach: smaller) and no sampled disturbance may beat ``d*``.
    """
    check_static(system)
    with tracing_hint(system):
        _check_declarations(system)
        key_x, key_p = jax.random.split(jax.random.PRNGKey(seed))
        x = system.sample_test_box(key_x, num_states)
        p = jax.random.normal(key_p, (num_states, system.state_dim))
        where = lambda i: f"x = {np.asarray(x[i]).round(4).tolist()}, p = {np.asarray(p[i]).round(4).tolist()}"
        for label, fn, expected in _methods(system):
            _check_output(system, label, _evaluate(system, label, fn, x, p), expected, where)
        us, ds = (jnp.asarray(a, jnp.float32) for a in _check_samples(system, num_inputs, seed))
        return _check_optimality(system, x, p, us, ds, rtol)


def _check_optimality(system: System, x, p, us, ds, rtol: float) -> SystemCheck:
    sign = 1.0 if system.mode.control_maximises else -1.0

    def one(x, p):
        u, d = system.optimal_control(x, p), system.optimal_disturbance(x, p)
        h = system.hamiltonian(x, p)
        h_opt = p @ system.dynamics(x, u, d)
        best_u = jnp.max(sign * jax.vmap(lambda ui: p @ system.dynamics(x, ui, d))(us))
        best_d = jnp.max(-sign * jax.vmap(lambda di: p @ system.dynamics(x, u, di))(ds)) if ds.shape[1] else -sign * h
        return h, h_opt, best_u, best_d

    h, h_opt, best_u, best_d = (np.asarray(a, np.float64) for a in jax.jit(jax.vmap(one))(x, p))
    scale = 1.0 + np.abs(h)
    errors = {"hamiltonian_vs_optimal_inputs": np.abs(h - h_opt) / scale,
              "control_beaten_by_sample": np.maximum(best_u - sign * h, 0.0) / scale,
              "disturbance_beaten_by_sample": np.maximum(best_d + sign * h, 0.0) / scale}
    for name, err in errors.items():
        worst = int(np.argmax(err))
        if err[worst] > rtol:
            raise SystemCheckError(
                f"{system.name}: {name.replace('_', ' ')} by {err[worst]:.3g} (relative) at x = "
                f"{np.asarray(x[worst]).round(4).tolist()}, p = {np.asarray(p[worst]).round(4).tolist()} "
                f"(H = {h[worst]:.6g}, p . f(x, u*, d*) = {h_opt[worst]:.6g})")
    return SystemCheck(**{name: float(err.max()) for name, err in errors.items()})
