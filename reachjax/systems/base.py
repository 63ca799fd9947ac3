"""Base class for reachability systems: one unbatched state at a time.

A system is a frozen dataclass whose fields are all static (floats, ints, strings,
tuples). It hashes and compares by value and is registered as a pytree with no
leaves, so it can be passed to ``jax.jit`` either as a plain argument or as a
static one, and an equal but newly constructed system reuses the compiled code.

Subclasses define, for one state ``x`` of shape ``(state_dim,)``:
``dynamics(x, u, d)``, ``target(x)`` (``l``), ``hamiltonian(x, p)``,
``optimal_control(x, p)``, ``optimal_disturbance(x, p)`` and, for reach-avoid
problems, ``avoid_set(x)`` (``g``). Everything else (ranges, normalisation, value
scaling, angle coordinates) is data.
"""

from __future__ import annotations

import abc
import dataclasses
import functools
from typing import ClassVar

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


def register_static_pytree(cls: type) -> type:
    """Register ``cls`` as a pytree with no leaves whose aux data is the instance itself."""
    jax.tree_util.register_pytree_node(cls, lambda s: ((), s), lambda aux, _: aux)
    return cls


@dataclasses.dataclass(frozen=True)
class System(abc.ABC):
    """Common data and derived quantities of a reachability problem.

    Attributes (set by subclasses as dataclass fields or class variables):
        name: registry name, e.g. ``"dubins3d"``.
        mode: a ``Mode`` (``"avoid"``, ``"reach"`` or ``"reach_avoid"``; strings are
            converted), which holds every sign convention.
        t_max: horizon ``T`` (time-to-go of the initial-time tube), seconds.
        angle_alpha_factor: angles are normalised by ``alpha * pi``.
    """

    name: ClassVar[str] = "system"
    state_dim: ClassVar[int] = 0
    control_dim: ClassVar[int] = 0
    disturbance_dim: ClassVar[int] = 0
    #: indices of angle coordinates (wrapped after every step).
    angle_dims: ClassVar[tuple[int, ...]] = ()
    #: constant-zero network inputs appended after the state (DeepReach rocket).
    extra_inputs: ClassVar[int] = 0
    #: human-readable coordinate names, for plots and errors.
    state_names: ClassVar[tuple[str, ...]] = ()
    modes: ClassVar[tuple[str, ...]] = ("avoid",)

    # ---- data every subclass defines ---------------------------------------
    @property
    @abc.abstractmethod
    def state_test_range(self) -> tuple[tuple[float, float], ...]:
        """``((lo, hi),) * state_dim``: the box states are tested (and sampled) in."""

    @property
    @abc.abstractmethod
    def state_mean(self) -> tuple[float, ...]:
        """Network input normalisation: centre of the training box."""

    @property
    @abc.abstractmethod
    def state_var(self) -> tuple[float, ...]:
        """Network input normalisation: half-width of the training box."""

    value_mean: ClassVar[float] = 0.25
    value_var: ClassVar[float] = 0.5
    value_normto: ClassVar[float] = 0.02
    diff_model: ClassVar[bool] = False

    # ---- dynamics interface (one unbatched state) --------------------------
    @abc.abstractmethod
    def dynamics(self, x: jax.Array, u: jax.Array, d: jax.Array) -> jax.Array:
        """``dx/dt`` for state ``x`` (state_dim,), control ``u``, disturbance ``d``."""

    @abc.abstractmethod
    def target(self, x: jax.Array) -> jax.Array:
        """Target function ``l(x)`` (scalar); the target set is ``{l <= 0}``."""

    def avoid_set(self, x: jax.Array) -> jax.Array:
        """Avoid function ``g(x)`` (scalar) of reach-avoid problems; no-go set ``{g <= 0}``."""
        raise NotImplementedError(f"{self.name} has no avoid function g (mode {self.mode!r})")

    @abc.abstractmethod
    def hamiltonian(self, x: jax.Array, p: jax.Array) -> jax.Array:
        """``H(x, p)`` with optimal control (and disturbance), ``p = grad_x V``."""

    @abc.abstractmethod
    def optimal_control(self, x: jax.Array, p: jax.Array) -> jax.Array:
        """``u*(x, p)`` (control_dim,): maximises ``p . f`` for avoid, minimises for reach."""

    def optimal_disturbance(self, x: jax.Array, p: jax.Array) -> jax.Array:
        return jnp.zeros((self.disturbance_dim,), dtype=jnp.result_type(x))

    def control_samples(self, num: int, seed: int = 0) -> np.ndarray:
        """``(num, control_dim)`` admissible controls densely covering the set (for tests)."""
        raise NotImplementedError

    def disturbance_samples(self, num: int, seed: int = 0) -> np.ndarray:
        return np.zeros((num, self.disturbance_dim))

    def target_lower_bound(self, x: jax.Array, steps_left: jax.Array, dt: float) -> jax.Array | None:
        """Lower bound on ``l`` over the next ``steps_left`` Euler states from ``x``, for ANY
        admissible control, or ``None`` when the system knows none (the default).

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
        mode = Mode.parse(self.mode)
        if mode not in self.modes:
            raise ValueError(
                f"{self.name} supports mode in {tuple(self.modes)}; got mode={str(mode)!r}"
            )
        object.__setattr__(self, "mode", mode)
        if not (isinstance(self.t_max, (int, float)) and np.isfinite(self.t_max) and self.t_max > 0):
            raise ValueError(f"t_max must be a positive finite number of seconds; got {self.t_max!r}")
        alpha = getattr(self, "angle_alpha_factor", None)
        if alpha is not None and not (isinstance(alpha, (int, float)) and np.isfinite(alpha) and alpha > 0):
            raise ValueError(f"angle_alpha_factor must be a positive finite number (angles are normalised "
                             f"by angle_alpha_factor * pi); got {alpha!r}")

    @property
    def input_dim(self) -> int:
        """Network input size: time + state + constant extra inputs."""
        return 1 + self.state_dim + self.extra_inputs

    def boundary_value(self, x: jax.Array) -> jax.Array:
        """``b(x)`` added to the scaled output by ``diff_model``: ``l`` or ``max(l, -g)``."""
        if self.mode.has_avoid_set:
            return jnp.maximum(self.target(x), -self.avoid_set(x))
        return self.target(x)

    def wrap(self, x: jax.Array) -> jax.Array:
        """Wrap the angle coordinates of one state."""
        if not self.angle_dims:
            return x
        idx = jnp.asarray(self.angle_dims)
        return x.at[idx].set(wrap_angle(x[idx]))

    def normalise(self, x: jax.Array) -> jax.Array:
        """Network input for the state: ``(x - state_mean) / state_var``."""
        return (x - jnp.asarray(self.state_mean, x.dtype)) / jnp.asarray(self.state_var, x.dtype)

    def sample_test_box(self, key: jax.Array, num: int, dtype: DTypeLike = jnp.float32) -> jax.Array:
        """``(num, state_dim)`` uniform samples of the test box (angles in ``[-pi, pi)``)."""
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
    lo, hi = (np.asarray(r, dtype=np.float64) for r in zip(*system.state_test_range))
    u = jax.random.uniform(key, (num, system.state_dim), dtype=dtype)
    x = jnp.asarray(lo, dtype) + u * jnp.asarray(hi - lo, dtype)
    return jax.vmap(system.wrap)(x)


def angle_var(alpha: float) -> float:
    return float(alpha * np.pi)


def speed_target_bound(target_value: jax.Array, positions: jax.Array, rate: float, steps_left: jax.Array,
                       dt: float) -> jax.Array:
    """``l - rate dt s`` minus a float32 margin: a lower bound on ``l`` over the next ``s``
    Euler states for any control, when ``l`` is 1-Lipschitz in distances that change at
    most at ``rate`` (``positions`` only scale the margin)."""
    s = steps_left.astype(positions.dtype)
    travel = rate * dt * s * (1 + TARGET_BOUND_MARGIN)
    return target_value - travel - TARGET_BOUND_MARGIN * (1.0 + jnp.max(jnp.abs(positions)))
