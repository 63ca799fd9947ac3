"""Value function ``V(t, x)`` in real units from a SIREN, its gradient and the induced policy.

docs/method.md §1: the network sees ``(t, (x - mean) / var, 0...)`` with ``t`` the raw
time-to-go; ``V = o * value_var / value_normto + value_mean`` (or ``+ b(x)`` with
``diff_model``), the scaling of the model's ``Normalisation`` (``reachjax.value.normalisation``).
``boundary="exact"`` (beyond DeepReach) uses ``V = b(x) + t * o * value_var / value_normto``
so that ``V(0, x) = b(x)`` holds by construction. Every function works on one ``(t, x)``; ``vmap`` to batch.
"""

from __future__ import annotations

import abc
import dataclasses
import functools
from typing import TYPE_CHECKING, Any, cast

import jax
import jax.numpy as jnp
import numpy as np

from reachjax.systems.base import System, check_static, register_static_pytree
from reachjax.types import Array, ArrayLike, PyTree
from reachjax.util.chunking import chunked_map
from reachjax.value.normalisation import Normalisation, default_normalisation
from reachjax.value.siren import Siren, siren_value_and_input_grad

BOUNDARIES = ("soft", "exact")
#: Field metadata of a ``Value`` field held as static pytree aux data (as ``jax.tree_util.register_dataclass``).
_STATIC = {"static": True}


@register_static_pytree
@dataclasses.dataclass(frozen=True)
class ValueModel:
    """A system, how the network sees it, and the SIREN that represents its value; hashes by value.

    ``ValueModel(system, 64, 2, normalisation=rj.default_normalisation(system, angle_alpha_factor=1.0))``.

    Attributes:
        system: the reachability problem (physics only).
        hidden_features: SIREN width (512 in DeepReach).
        num_hidden_layers: hidden ``hidden x hidden`` layers (3 in DeepReach).
        boundary: ``"soft"`` (DeepReach, boundary loss) or ``"exact"``.
        normalisation: input normalisation and value scaling (keyword only); ``None`` (the
            default) is ``default_normalisation(system)``.
    """

    system: System
    hidden_features: int = 512
    num_hidden_layers: int = 3
    boundary: str = "soft"
    normalisation: Normalisation | None = dataclasses.field(default=None, kw_only=True)

    def __post_init__(self):
        if self.boundary not in BOUNDARIES:
            raise ValueError(f"boundary must be one of {BOUNDARIES}; got {self.boundary!r}")
        check_static(self.system)
        if self.normalisation is None:
            object.__setattr__(self, "normalisation", default_normalisation(self.system))
        if not isinstance(self.normalisation, Normalisation):
            raise TypeError(f"normalisation must be an rj.Normalisation (or None for the system's default); got "
                            f"{type(self.normalisation).__name__}")
        self.normalisation.check_system(self.system)

    @property
    def _normalisation(self) -> Normalisation:
        """``normalisation``, never None once ``__post_init__`` has chosen the system's default."""
        return cast(Normalisation, self.normalisation)

    @property
    def network(self) -> Siren:
        return Siren(self.hidden_features, self.num_hidden_layers)

    @property
    def in_features(self) -> int:
        """Network input size: time, the state and ``normalisation.extra_inputs`` zeros."""
        return 1 + self.system.state_dim + self._normalisation.extra_inputs

    def init(self, key: Array) -> PyTree:
        """Fresh DeepReach-initialised parameters."""
        return self.network.init(key, jnp.zeros((self.in_features,), jnp.float32))

    def network_input(self, t: ArrayLike, x: Array) -> Array:
        """``(in_features,)`` network input for time-to-go ``t`` (scalar) and state ``x``."""
        n = self._normalisation
        parts = [jnp.reshape(t, (1,)).astype(x.dtype), n.normalise(x)]
        if n.extra_inputs:
            parts.append(jnp.zeros((n.extra_inputs,), x.dtype))
        return jnp.concatenate(parts)

    def output_scale(self, t: ArrayLike) -> ArrayLike:
        """``dV/do``: the factor from raw network output to real units at time-to-go ``t``."""
        n = self._normalisation
        scale = n.value_var / n.value_normto
        return t * scale if self.boundary == "exact" else scale

    def value_offset(self, x: Array) -> Array:
        """The part of ``V`` that does not pass through the network."""
        if self.boundary == "exact" or self._normalisation.diff_model:
            return self.system.boundary_value(x)
        return jnp.asarray(self._normalisation.value_mean, x.dtype)

    def value_from_output(self, t: ArrayLike, x: Array, output: Array) -> Array:
        """Real-units value from the raw network output ``output`` (scalar)."""
        return output * self.output_scale(t) + self.value_offset(x)

    def raw_value(self, params: PyTree, t: ArrayLike, x: Array) -> Array:
        """``V(t, x)`` for the parameters ``params`` (scalar, real units): what ``NeuralValue``
        evaluates, and what training differentiates with respect to ``params``."""
        output = self.network.apply(params, self.network_input(t, x))[0]
        return self.value_from_output(t, x, output)

    def raw_value_and_grad(self, params: PyTree, t: ArrayLike, x: Array) -> tuple[Array, Array]:
        """``(V, grad_x V)`` for ``params`` in one shared forward/backward pass through the
        SIREN (``siren_value_and_input_grad``); equal to autodiff of ``raw_value``."""
        s = self.system
        output, input_grad = siren_value_and_input_grad(params, self.network_input(t, x))
        scale = self.output_scale(t)
        offset, offset_grad = jax.value_and_grad(self.value_offset)(x)
        state_grad = input_grad[1:1 + s.state_dim] / jnp.asarray(self._normalisation.state_var, x.dtype)
        return output * scale + offset, state_grad * scale + offset_grad

    def bind(self, params: PyTree) -> NeuralValue:
        """The value function of this architecture with parameters ``params``."""
        return NeuralValue(self, params)

    def config(self) -> dict:
        """JSON description of the model: its system, normalisation and architecture."""
        from reachjax.systems import system_to_dict

        return {"system": system_to_dict(self.system), "normalisation": self._normalisation.to_dict(),
                "hidden_features": self.hidden_features, "num_hidden_layers": self.num_hidden_layers,
                "boundary": self.boundary}


class Value(abc.ABC):
    """What every pipeline function takes: a value function bundled with its parameters.

    ``system`` is the reachability problem; ``value(t, x)`` the scalar ``V`` in real units at
    time-to-go ``t`` and one state ``x`` (``(state_dim,)``); ``value_and_grad(t, x)`` adds
    ``grad_x V`` (``(state_dim,)``); ``policy(t, x)`` the inputs ``(u (control_dim,), d
    (disturbance_dim,))`` that drive rollouts; ``fingerprint()`` a hex string naming the
    function and its parameters (the key of every cached artefact made from it).

    Kinds: ``NeuralValue`` (a SIREN with its parameters), ``ValueFunction`` (any JAX
    callable), the grid tube (``rj.grid_value_function``). A user class is a
    ``@dataclasses.dataclass(frozen=True)`` subclass with a ``system`` (field or property)
    that defines ``value`` and ``fingerprint``; ``value_and_grad`` (autodiff of ``value``) and
    ``policy`` (the system's optimal inputs from ``grad_x V``) are derived. Every subclass is
    registered as a pytree when it is defined, so it passes through ``jax.jit``: its fields
    are the children (arrays, parameter trees, systems, other values), except fields declared
    ``dataclasses.field(metadata={"static": True})`` (names, functions, flags; hashable), which
    are static aux data, as in ``jax.tree_util.register_dataclass``.
    """

    if TYPE_CHECKING:  # a field or a property of each subclass
        @property
        def system(self) -> System: ...

    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__(**kwargs)
        jax.tree_util.register_pytree_with_keys(cls, _flatten_with_keys, functools.partial(_unflatten, cls),
                                                _flatten)

    def __new__(cls, *args, **kwargs):
        missing = sorted(getattr(cls, "__abstractmethods__", ()))
        if missing:
            raise TypeError(f"{cls.__name__} does not define {', '.join(missing)}: an rj.Value subclass defines "
                            "value(t, x) and fingerprint() (value_and_grad and policy are derived)")
        return super().__new__(cls)

    @abc.abstractmethod
    def value(self, t: ArrayLike, x: Array) -> Array:
        """``V(t, x)``, scalar, real units, at time-to-go ``t`` (seconds) and one state ``x``."""

    @abc.abstractmethod
    def fingerprint(self) -> str:
        """Hex digest naming the function and its parameters (keys every cached artefact)."""

    def value_and_grad(self, t: ArrayLike, x: Array) -> tuple[Array, Array]:
        """``(V, grad_x V)`` at one ``(t, x)`` by autodiff."""
        return jax.value_and_grad(lambda y: self.value(t, y))(x)

    def policy(self, t: ArrayLike, x: Array) -> tuple[Array, Array]:
        """Optimal control and disturbance ``(u*, d*)`` from ``grad_x V`` at ``(t, x)``."""
        _, p = self.value_and_grad(t, x)
        return self.system.optimal_control(x, p), self.system.optimal_disturbance(x, p)


@functools.cache
def _field_names(cls: type) -> tuple[tuple[str, ...], tuple[str, ...]]:
    """``(children, static)`` field names of a ``Value`` dataclass."""
    if not dataclasses.is_dataclass(cls):
        raise TypeError(f"{cls.__name__} subclasses rj.Value but is not a dataclass: write it as "
                        "@dataclasses.dataclass(frozen=True) so that its fields can pass through jax.jit")
    fields = dataclasses.fields(cls)
    return (tuple(f.name for f in fields if not f.metadata.get("static", False)),
            tuple(f.name for f in fields if f.metadata.get("static", False)))


def _flatten_with_keys(obj: Value):
    children, static_names = _field_names(type(obj))
    return ([(jax.tree_util.GetAttrKey(n), getattr(obj, n)) for n in children],
            tuple(getattr(obj, n) for n in static_names))


def _flatten(obj: Value):
    children, static_names = _field_names(type(obj))
    return [getattr(obj, n) for n in children], tuple(getattr(obj, n) for n in static_names)


def _unflatten(cls: type, aux: tuple, leaves) -> Value:
    """Rebuild without ``__init__`` (leaves may be tracers or placeholders during tree ops)."""
    children, static_names = _field_names(cls)
    obj: Value = object.__new__(cls)
    for name, item in (*zip(children, leaves, strict=True), *zip(static_names, aux, strict=True)):
        object.__setattr__(obj, name, item)
    return obj


_VALUE_METHODS = ("value", "value_and_grad", "policy", "fingerprint")


def as_value(obj: Any, name: str = "value") -> Value:
    """``obj`` when it is a ``Value``; otherwise a ValueError naming ``name`` and the fix."""
    if isinstance(obj, tuple) and len(obj) == 2:
        raise ValueError(f"{name} must be an rj.Value (a value function bundled with its parameters); got a "
                         f"pair: use model.bind(params) or rj.load_value_model(path), which returns one object")
    missing = [m for m in _VALUE_METHODS if not callable(getattr(obj, m, None))]
    if missing or not hasattr(obj, "system"):
        raise ValueError(f"{name} must be an rj.Value (system, value, value_and_grad, policy, fingerprint); got "
                         f"{type(obj).__name__}" + (f" without {', '.join(missing)}" if missing else " without system"))
    check_static(obj.system, f"the system of {name}")
    return obj


def same_problem(policy: Value, set_value: Value) -> None:
    """Refuse a policy and a set value of different systems or modes (ValueError naming both)."""
    a, b = policy.system, set_value.system
    if type(a) is not type(b) or a.mode != b.mode or a.state_dim != b.state_dim:
        raise ValueError(f"policy and set_value must belong to one problem; got {type(a).__name__} "
                         f"({a.mode}) and {type(b).__name__} ({b.mode})")


def closed_loop_dynamics(value: Value, t: ArrayLike, x: Array) -> Array:
    """``dx/dt`` of one state under the policy of ``value`` at time-to-go ``t``."""
    u, d = value.policy(t, x)
    dx = value.system.dynamics(x, u, d)
    if jnp.shape(dx) != jnp.shape(x):
        raise ValueError(f"{type(value.system).__name__}.dynamics(x, u, d) must return shape {jnp.shape(x)} "
                         f"(state_dim,); got {jnp.shape(dx)}")
    return dx


@dataclasses.dataclass(frozen=True)
class NeuralValue(Value):
    """A SIREN value function with its parameters: a pytree whose leaves are ``params``.

    Attributes:
        model: the architecture and system (static; hashes by value).
        params: the flax parameter tree.
    """

    model: ValueModel = dataclasses.field(metadata=_STATIC)
    params: PyTree

    @property
    def system(self) -> System:
        return self.model.system

    def value(self, t: ArrayLike, x: Array) -> Array:
        """``V(t, x)``, scalar, real units."""
        return self.model.raw_value(self.params, t, x)

    def value_and_grad(self, t: ArrayLike, x: Array) -> tuple[Array, Array]:
        """``(V, grad_x V)`` in one fused SIREN pass (equal to autodiff of ``value``)."""
        return self.model.raw_value_and_grad(self.params, t, x)

    def with_params(self, params: PyTree) -> NeuralValue:
        return NeuralValue(self.model, params)

    def config(self) -> dict:
        return self.model.config()

    def fingerprint(self) -> str:
        """SHA-256 of the system's identity, the architecture and the parameter values."""
        from reachjax.systems import system_identity
        from reachjax.util.fingerprint import fingerprint

        return fingerprint({"kind": "siren", **self.model.config(), "system": system_identity(self.system)},
                           self.params)


def batched_values(value: Value, t: ArrayLike, states: Array) -> Array:
    """``(n,)`` values of ``(n, state_dim)`` states at one time-to-go ``t``."""
    return jax.vmap(value.value, in_axes=(None, 0))(t, states)


_jitted_batched_values = jax.jit(batched_values)


def chunked_values(value: Value, t: float, states: ArrayLike, chunk: int = 8192) -> np.ndarray:
    """``(n,)`` float32 numpy values of ``(n, state_dim)`` states in fixed-size jitted chunks.

    The last chunk is padded, so one compilation serves any ``n``; memory stays bounded.
    """
    states = np.asarray(states, np.float32)
    t32 = np.float32(t)
    with jax.default_matmul_precision("highest"):
        return chunked_map(lambda block: _jitted_batched_values(value, t32, block), states, chunk)


@dataclasses.dataclass(frozen=True)
class ValueFunction(Value):
    """Any JAX value function bundled with its system: a ``Value`` in one line.

    The policy comes from ``grad_x V`` through the system's optimal control, or from an
    explicit ``policy_fn(t, x) -> (u, d)``. ``fn`` and ``policy_fn`` are static (jit reuses
    compiled code for the same function objects); ``params`` (any pytree, or None) is the
    pytree's leaves and is passed to ``fn`` when ``takes_params``. Cached artefacts are keyed
    on the functions' code (bytecode, constants, closure values) or on ``cache_key``.

    Attributes:
        system: the reachability problem.
        fn: ``fn(params, t, x)`` (``takes_params=True``) or ``fn(t, x)``: scalar V in real units.
        params: passed to ``fn``.
        takes_params: whether ``fn`` takes ``params`` first.
        policy_fn: optional ``policy_fn(t, x) -> (u (control_dim,), d (disturbance_dim,))``.
        name: recorded in results.
        cache_key: optional string that names the code instead of hashing it (for functions
            whose closures hold objects that cannot be hashed).
    """

    system: System = dataclasses.field(metadata=_STATIC)
    fn: Any = dataclasses.field(metadata=_STATIC)
    params: PyTree = None
    takes_params: bool = dataclasses.field(default=True, metadata=_STATIC)
    policy_fn: Any = dataclasses.field(default=None, metadata=_STATIC)
    name: str = dataclasses.field(default="value_function", metadata=_STATIC)
    cache_key: str | None = dataclasses.field(default=None, metadata=_STATIC)

    def value(self, t: ArrayLike, x: Array) -> Array:
        """``V(t, x)``, scalar, real units."""
        return self.fn(self.params, t, x) if self.takes_params else self.fn(t, x)

    def policy(self, t: ArrayLike, x: Array) -> tuple[Array, Array]:
        """``(u*, d*)``: the explicit policy, or the optimal inputs from ``grad_x V``."""
        if self.policy_fn is not None:
            return self.policy_fn(t, x)
        return super().policy(t, x)

    def config(self) -> dict:
        from reachjax.systems import system_to_dict

        return {"system": system_to_dict(self.system), "value_function": self.name,
                "fn": getattr(self.fn, "__qualname__", repr(self.fn)),
                "policy": None if self.policy_fn is None else getattr(self.policy_fn, "__qualname__", "policy")}

    def fingerprint(self) -> str:
        """SHA-256 of the system's identity, the functions' code (or ``cache_key``) and ``params``."""
        from reachjax.systems import system_identity
        from reachjax.util.fingerprint import code_fingerprint, fingerprint

        if self.cache_key is not None:
            code: dict[str, str | None] = {"cache_key": self.cache_key}
        else:
            code = {"fn": code_fingerprint(self.fn, "fn"),
                    "policy_fn": None if self.policy_fn is None else code_fingerprint(self.policy_fn, "policy_fn")}
        return fingerprint({"kind": "function", "name": self.name, "takes_params": self.takes_params,
                            "system": system_identity(self.system), **code},
                           self.params if self.params is not None else {})


@dataclasses.dataclass(frozen=True)
class HeldControl(Value):
    """``base`` with controls that carry no derivative: ``u = base.policy(stop_gradient(x))``.

    Same values and trajectories as ``base``; ``jax.grad`` of a rollout cost through it is the
    derivative along the held control sequence (a bang-bang policy's own derivative is zero
    almost everywhere). Used by the gradient falsifier.
    """

    base: Any

    @property
    def system(self) -> System:
        return self.base.system

    def value(self, t: ArrayLike, x: Array) -> Array:
        return self.base.value(t, x)

    def value_and_grad(self, t: ArrayLike, x: Array) -> tuple[Array, Array]:
        return self.base.value_and_grad(t, x)

    def policy(self, t: ArrayLike, x: Array) -> tuple[Array, Array]:
        return self.base.policy(t, jax.lax.stop_gradient(x))

    def fingerprint(self) -> str:
        return self.base.fingerprint()
