"""Base class for reachability systems: one unbatched state at a time.

A system is physics only: a frozen dataclass whose fields are all static (floats, ints,
strings, tuples) and whose methods give the dynamics, the target (and avoid) function and
the optimal inputs. Every subclass is registered as a pytree with no leaves when it is
defined (``System.__init_subclass__``), hashes and compares by value, and can be passed
to ``jax.jit`` either as a plain argument or as a static one; an equal but newly
constructed system reuses the compiled code. How a network sees the state (DeepReach's
input normalisation and value scaling) is not the system's business: it belongs to the
value model (``reachjax.value.normalisation.Normalisation``).

Subclasses define, for one state ``x`` of shape ``(state_dim,)``:
``dynamics(x, u, d)``, ``target(x)`` (``l``), ``hamiltonian(x, p)``,
``optimal_control(x, p)``, optionally ``optimal_disturbance(x, p)`` and, for reach-avoid
problems, ``avoid_set(x)`` (``g``); ``ControlAffineSystem`` derives the dynamics, the
Hamiltonian and the optimal inputs from ``drift``, ``control_matrix`` and box input bounds.
"""

from __future__ import annotations

import abc
import contextlib
import dataclasses
import functools
from collections.abc import Iterator
from typing import TYPE_CHECKING, ClassVar

import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import ArrayLike, DTypeLike

from reachjax.modes import Mode

MODES = tuple(m.value for m in Mode)
#: Relative safety margin of ``target_lower_bound`` against float32 drift over a trajectory.
TARGET_BOUND_MARGIN = 1e-3


def wrap_angle(a: ArrayLike) -> jax.Array:
    """Floor-mod wrap to ``[-pi, pi)``: ``mod(a + pi, 2 pi) - pi``."""
    return jnp.mod(a + jnp.pi, 2 * jnp.pi) - jnp.pi


def smooth_norm(v: ArrayLike) -> jax.Array:
    """Euclidean norm over the last axis whose gradient is finite (zero) at the origin.

    Double-``where`` trick: ``grad`` never sees ``0 / 0``; the value is exact. NaN and
    inf entries propagate (a non-finite state never looks like the origin).
    """
    sq = jnp.sum(jnp.square(v), axis=-1)
    positive = (sq > 0) | ~jnp.isfinite(sq)
    return jnp.where(positive, jnp.sqrt(jnp.where(positive, sq, 1.0)), 0.0)


_STATIC_PYTREES: set[type] = set()


def register_static_pytree(cls: type) -> type:
    """Register ``cls`` as a pytree with no leaves whose aux data is the instance itself.

    Idempotent: a class registered already (here or by any other call to
    ``jax.tree_util.register_pytree_node``) is left alone. Every ``System`` subclass is
    registered when it is defined; this is for other static settings objects.
    """
    if cls in _STATIC_PYTREES:
        return cls
    try:
        jax.tree_util.register_pytree_node(cls, lambda s: ((), s), lambda aux, _: aux)
    except ValueError as err:
        if "Duplicate" not in str(err):
            raise
    _STATIC_PYTREES.add(cls)
    return cls


#: Messages of the JAX errors that an unhashable or unregistered system causes under ``jit``.
_TRACING_ERRORS = ("not a valid JAX type", "Non-hashable static arguments", "as an abstract array",
                   "unhashable type")


def static_hint(system: object) -> str:
    """One line on what a system must be to pass through ``jax.jit``."""
    name = type(system).__name__
    return (f"hint: {name} must be a System subclass written as @dataclasses.dataclass(frozen=True) whose "
            "fields are hashable (floats, ints, strings, tuples; not lists or arrays); subclassing rj.System "
            "registers it as a static pytree")


def check_static(system: object, what: str = "system") -> None:
    """Refuse (TypeError with ``static_hint``) a system that cannot be a static jit argument:
    one that does not hash, or that is not registered as a leaf-less pytree."""
    try:
        hash(system)
    except TypeError as err:
        raise TypeError(f"{what} {type(system).__name__} is not hashable ({err}); {static_hint(system)}") from None
    if jax.tree_util.tree_leaves(system):
        raise TypeError(f"{what} {type(system).__name__} is not registered as a static pytree; "
                        f"{static_hint(system)}")


@contextlib.contextmanager
def tracing_hint(system: object) -> Iterator[None]:
    """Re-raise the JAX errors an unhashable or unregistered ``system`` causes under ``jit``
    with ``static_hint`` appended (other errors pass unchanged)."""
    try:
        yield
    except (TypeError, ValueError) as err:
        if not any(s in str(err) for s in _TRACING_ERRORS) or "hint:" in str(err):
            raise
        raise type(err)(f"{str(err).splitlines()[0]} ({static_hint(system)})") from err


def _is_class_var(annotation: object) -> bool:
    """Whether an annotation (an object, or a string under postponed evaluation) is a ClassVar
    (by name: the typing objects are not referenced, so that code fingerprints never reach them)."""
    if isinstance(annotation, str):
        return annotation.replace("typing.", "").startswith("ClassVar")
    return getattr(getattr(annotation, "__origin__", annotation), "_name", None) == "ClassVar"


def _check_dataclass(cls: type) -> None:
    """Refuse (``TypeError`` naming the class, its fields and the fix) a ``System`` subclass
    that declares fields without being a frozen dataclass: its ``__init__`` would be its
    parent's, which knows none of them."""
    for klass in cls.__mro__:
        if klass is System or not issubclass(klass, System):
            continue
        fields = [name for name, annotation in vars(klass).get("__annotations__", {}).items()
                  if not _is_class_var(annotation)]
        params = vars(klass).get("__dataclass_params__")
        if fields and params is None:
            raise TypeError(f"{klass.__name__} declares the field{'s' if len(fields) > 1 else ''} "
                            f"{', '.join(fields)} but is not a dataclass: write @dataclasses.dataclass(frozen=True) "
                            f"above class {klass.__name__} (a System is a frozen dataclass; ClassVar annotations "
                            "are class constants)")
        if params is not None and not params.frozen:
            raise TypeError(f"{klass.__name__} is a dataclass that is not frozen: write "
                            f"@dataclasses.dataclass(frozen=True) above class {klass.__name__}")


@dataclasses.dataclass(frozen=True)
class System(abc.ABC):
    """A reachability problem: dynamics, target (and avoid) function, test box, sign conventions.

    Write a subclass as a plain ``@dataclasses.dataclass(frozen=True)``: it is registered as
    a static pytree when it is defined. Attributes come in two kinds.

    Class variables (``ClassVar``, the same for every instance; declare them in the class body):
        name: registry name, e.g. ``"dubins3d"`` (``register_system``, results, messages).
        state_dim, control_dim, disturbance_dim: sizes of ``x``, ``u`` and ``d``.
        angle_dims: indices of angle coordinates (wrapped to ``[-pi, pi)`` after every step).
        state_names: coordinate names, for plots and errors.
        modes: the modes the class supports (``mode`` must be one of them).
        state_test_range: ``((lo, hi),) * state_dim``, the box states are tested and sampled
            in (a class attribute, or a property of the fields when it depends on them).

    Dataclass fields (per instance, constructor arguments; every subclass declares these two):
        mode: a ``Mode`` (``"avoid"``, ``"reach"`` or ``"reach_avoid"``; strings are converted),
            which holds every sign convention.
        t_max: horizon ``T`` (time-to-go of the initial-time tube), seconds.
    and any physical parameters (speeds, radii, input limits such as ``omega_max``).
    """

    name: ClassVar[str] = "system"
    state_dim: ClassVar[int] = 0
    control_dim: ClassVar[int] = 0
    disturbance_dim: ClassVar[int] = 0
    #: indices of angle coordinates (wrapped after every step).
    angle_dims: ClassVar[tuple[int, ...]] = ()
    #: human-readable coordinate names, for plots and errors.
    state_names: ClassVar[tuple[str, ...]] = ()
    #: the modes this class supports.
    modes: ClassVar[tuple[str, ...]] = ("avoid",)

    if TYPE_CHECKING:  # the two fields every subclass declares, for the type checker only (not fields here)
        mode: Mode  # declared ``mode: str = ...``; a Mode once __post_init__ has parsed it
        t_max: float

    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__(**kwargs)
        register_static_pytree(cls)

    def __new__(cls, *args, **kwargs):
        _check_dataclass(cls)
        missing = sorted(getattr(cls, "__abstractmethods__", ()))
        if missing:
            raise TypeError(
                f"{cls.__name__} does not define {', '.join(missing)}: a System subclass defines dynamics, "
                "target, hamiltonian, optimal_control and state_test_range (or subclass rj.ControlAffineSystem, "
                "which derives the dynamics, hamiltonian and optimal inputs from drift and control_matrix)")
        return super().__new__(cls)

    # ---- data every subclass defines ---------------------------------------
    @property
    @abc.abstractmethod
    def state_test_range(self) -> tuple[tuple[float, float], ...]:
        """``((lo, hi),) * state_dim``: the box states are tested (and sampled) in."""

    # ---- dynamics interface (one unbatched state) --------------------------
    @abc.abstractmethod
    def dynamics(self, x: jax.Array, u: jax.Array, d: jax.Array) -> jax.Array:
        """``dx/dt`` for state ``x`` (state_dim,), control ``u``, disturbance ``d``."""

    @abc.abstractmethod
    def target(self, x: jax.Array) -> jax.Array:
        """Target function ``l(x)`` (scalar); the target set is ``{l <= 0}``."""

    def avoid_set(self, x: jax.Array) -> jax.Array:
        """Avoid function ``g(x)`` (scalar) of reach-avoid problems; no-go set ``{g <= 0}``."""
        raise NotImplementedError(f"{type(self).__name__}.avoid_set(x) is not defined: {self.name} has no avoid "
                                  f"function g (mode {str(self.mode)!r}); reach-avoid systems define it")

    @abc.abstractmethod
    def hamiltonian(self, x: jax.Array, p: jax.Array) -> jax.Array:
        """``H(x, p)`` with optimal control (and disturbance), ``p = grad_x V``."""

    @abc.abstractmethod
    def optimal_control(self, x: jax.Array, p: jax.Array) -> jax.Array:
        """``u*(x, p)`` (control_dim,): maximises ``p . f`` for avoid, minimises for reach."""

    def optimal_disturbance(self, x: jax.Array, p: jax.Array) -> jax.Array:
        """``d*(x, p)`` (disturbance_dim,): plays against the control (none by default)."""
        return jnp.zeros((self.disturbance_dim,), dtype=jnp.result_type(x))

    def control_samples(self, num: int, seed: int = 0) -> np.ndarray:
        """``(num, control_dim)`` admissible controls densely covering the set (for ``check_system``)."""
        raise NotImplementedError(
            f"{type(self).__name__}.control_samples(num, seed) is not defined: a System subclass returns "
            f"(num, control_dim) admissible controls for check_system (ControlAffineSystem derives it)")

    def disturbance_samples(self, num: int, seed: int = 0) -> np.ndarray:
        """``(num, disturbance_dim)`` admissible disturbances (for ``check_system``)."""
        if self.disturbance_dim:
            raise NotImplementedError(
                f"{type(self).__name__}.disturbance_samples(num, seed) is not defined: a system with a "
                "disturbance returns (num, disturbance_dim) admissible disturbances for check_system")
        return np.zeros((num, 0))

    def target_lower_bound(self, x: jax.Array, steps_left: jax.Array, dt: float) -> jax.Array | None:
        """Lower bound on ``l`` over the next ``steps_left`` Euler states from ``x``, for ANY
        admissible control and disturbance (every disturbance model of
        ``reachjax.simulate.disturbance`` stays in the box), or ``None`` when the system knows none
        (the default).

        Used by early exit to retire trajectories that can no longer enter the target.
        One state; ``vmap`` to batch.
        """
        del x, steps_left, dt
        return None

    @property
    def has_target_bound(self) -> bool:
        """Whether ``target_lower_bound`` is defined for this system."""
        return type(self).target_lower_bound is not System.target_lower_bound

    # ---- derived -------------------------------------------------------------
    def __post_init__(self):
        cls = type(self).__name__
        for field in ("mode", "t_max"):
            if not hasattr(self, field):
                raise TypeError(f"{cls} must declare the dataclass field {field} "
                                "(e.g. mode: str = 'avoid', t_max: float = 1.0)")
        mode = Mode.parse(self.mode)
        if mode not in self.modes:
            raise ValueError(f"{self.name} supports mode in {cls}.modes = {tuple(self.modes)} (the ClassVar listing "
                             f"the modes it supports); got mode={str(mode)!r}")
        object.__setattr__(self, "mode", mode)
        if not (isinstance(self.t_max, (int, float)) and np.isfinite(self.t_max) and self.t_max > 0):
            raise ValueError(f"t_max must be a positive finite number of seconds; got {self.t_max!r}")

    def boundary_value(self, x: jax.Array) -> jax.Array:
        """``b(x) = V(0, x)``: ``l`` for avoid and reach, ``max(l, -g)`` for reach-avoid."""
        if self.mode.has_avoid_set:
            return jnp.maximum(self.target(x), -self.avoid_set(x))
        return self.target(x)

    def wrap(self, x: jax.Array) -> jax.Array:
        """Wrap the angle coordinates of one state."""
        if not self.angle_dims:
            return x
        idx = jnp.asarray(self.angle_dims)
        return x.at[idx].set(wrap_angle(x[idx]))

    def sample_test_box(self, key: jax.Array, num: int, dtype: DTypeLike = jnp.float32) -> jax.Array:
        """``(num, state_dim)`` uniform samples of the test box (angles in ``[-pi, pi)``)."""
        check_static(self)
        with tracing_hint(self):
            return _sample_box(self, key, num, jnp.dtype(dtype))

    def in_test_box(self, states: ArrayLike) -> np.ndarray:
        """``(n,)`` bool: which of the ``(n, state_dim)`` states lie in the test box (numpy)."""
        lo, hi = np.asarray(self.state_test_range, np.float64).T
        states = np.asarray(states, np.float64)
        return np.all((states >= lo) & (states <= hi), axis=-1)

    def test_box_volume(self) -> float:
        return float(np.prod([hi - lo for lo, hi in self.state_test_range]))

    @property
    def is_avoid(self) -> bool:
        return self.mode is Mode.AVOID

    def violation(self, cost: ArrayLike) -> ArrayLike:
        """Empirically unsafe: avoid ``J <= 0``; reach and reach-avoid ``J >= 0``; NaN unsafe."""
        return self.mode.violation(cost)


@functools.partial(jax.jit, static_argnums=(2, 3))
def _sample_box(system: System, key, num: int, dtype):
    lo, hi = (np.asarray(r, dtype=np.float64) for r in zip(*system.state_test_range, strict=True))
    u = jax.random.uniform(key, (num, system.state_dim), dtype=dtype)
    x = jnp.asarray(lo, dtype) + u * jnp.asarray(hi - lo, dtype)
    return jax.vmap(system.wrap)(x)


def speed_target_bound(target_value: jax.Array, positions: jax.Array, rate: float, steps_left: jax.Array,
                       dt: float) -> jax.Array:
    """``l - rate dt s`` minus a float32 margin: a lower bound on ``l`` over the next ``s``
    Euler states for any control, when ``l`` is 1-Lipschitz in distances that change at
    most at ``rate`` (``positions`` only scale the margin)."""
    s = steps_left.astype(positions.dtype)
    travel = rate * dt * s * (1 + TARGET_BOUND_MARGIN)
    return target_value - travel - TARGET_BOUND_MARGIN * (1.0 + jnp.max(jnp.abs(positions)))


def turn_limited_reach(steps_left: jax.Array, dt: float, velocity: float, omega_max: float,
                       dtype: DTypeLike) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Where a car at speed ``v`` turning at most ``w`` (rad/s) can be after ``s' <= s`` Euler steps.

    The displacement ``D = dt v sum_{j<s'} (cos th_j, sin th_j)`` has ``|D| <= L = v s' dt`` and,
    since ``|th_j - th_0| <= j dt w``, a component along the initial heading ``h`` of at least
    ``m(tau) = (v / w) sin(min(w tau, pi)) - v max(tau - pi / w, 0)`` (``tau = s' dt``; the left
    Riemann sum of the non-increasing ``v cos(min(w t, pi))`` bounds its integral from above).
    So ``D`` lies in the disc of centre ``max(m, 0) h`` and radius ``sqrt(L^2 - max(m, 0)^2)``,
    a radius non-decreasing in ``tau``. Returns ``(reach, radius, travel)`` for ``tau = s dt``:
    ``reach = max_{tau' <= tau} max(m, 0) = (v / w) sin(min(w tau, pi / 2))`` bounds the centre's
    distance along ``h``; ``radius`` and ``travel`` (``L``) are inflated by ``TARGET_BOUND_MARGIN``
    (float32 drift of the headings). Scalars of ``dtype``; ``w > 0``.
    """
    tau = steps_left.astype(dtype) * jnp.asarray(dt, dtype)
    v, w = jnp.asarray(velocity, dtype), jnp.asarray(omega_max, dtype)
    turned = jnp.minimum(w * tau, jnp.pi)
    along = jnp.maximum(v / w * jnp.sin(turned) - v * jnp.maximum(tau - jnp.pi / w, 0.0), 0.0)
    travel = v * tau
    radius = jnp.sqrt(jnp.maximum((travel - along) * (travel + along), 0.0))
    reach = v / w * jnp.sin(jnp.minimum(w * tau, jnp.pi / 2))
    grow = 1 + TARGET_BOUND_MARGIN
    return reach, radius * grow + TARGET_BOUND_MARGIN * travel, travel * grow


def segment_distance(start: jax.Array, direction: jax.Array, length: jax.Array) -> jax.Array:
    """Distance from the origin to the segment ``{start + mu direction : 0 <= mu <= length}``
    (``start``, ``direction``: ``(2,)``)."""
    sq = jnp.sum(jnp.square(direction))
    mu = jnp.clip(-jnp.dot(start, direction) / jnp.where(sq > 0, sq, 1.0), 0.0, length)
    return jnp.sqrt(jnp.sum(jnp.square(start + mu * direction)))


def relative_heading_closing(psi: jax.Array, steps_left: jax.Array, dt: float, velocity: float,
                             omega_max: float) -> jax.Array:
    """Upper bound on how much ``norm(x, y)`` of a relative Dubins state (Air3D, DubinsPair) can
    shrink over the next ``s`` Euler steps, when the relative heading turns at most ``2 w``.

    Each step is ``r -> A r + dt v (cos psi - 1, sin psi)`` with ``norm(A r) >= norm(r)`` (the
    rotation part), and the translation has norm ``2 v |sin(psi / 2)|`` with ``|psi_k|`` (wrapped)
    at most ``min(pi, |psi_0| + 2 w dt k)``; the left sum of that non-decreasing bound is at most
    its integral, ``(4 v / w) sin(|psi_0| / 2 + w t_1 / 2) sin(w t_1 / 2) + 2 v (tau - t_1)`` with
    ``t_1 = min(tau, (pi - |psi_0|) / (2 w))``. Inflated by ``TARGET_BOUND_MARGIN``; ``w > 0``.
    """
    dtype = psi.dtype
    tau = steps_left.astype(dtype) * jnp.asarray(dt, dtype)
    v, w = jnp.asarray(velocity, dtype), jnp.asarray(omega_max, dtype)
    a = jnp.minimum(jnp.abs(wrap_angle(psi)), jnp.pi)
    t1 = jnp.clip((jnp.pi - a) / (2 * w), 0.0, tau)
    closing = 4 * v / w * jnp.sin(a / 2 + w * t1 / 2) * jnp.sin(w * t1 / 2) + 2 * v * (tau - t1)
    return jnp.minimum(closing, 2 * v * tau) * (1 + TARGET_BOUND_MARGIN)
