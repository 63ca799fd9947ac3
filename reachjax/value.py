"""Value function ``V(t, x)`` in real units from a SIREN, its gradient and the induced policy.

SPEC section 1: the network sees ``(t, (x - mean) / var, 0...)`` with ``t`` the raw
time-to-go; ``V = o * value_var / value_normto + value_mean`` (or ``+ b(x)`` with
``diff_model``). ``boundary="exact"`` (beyond DeepReach) uses
``V = b(x) + t * o * value_var / value_normto`` so that ``V(0, x) = b(x)`` holds
by construction. Every function works on one ``(t, x)``; ``vmap`` to batch.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from reachjax.chunking import chunked_map
from reachjax.networks import Siren, siren_value_and_input_grad
from reachjax.systems.base import System, register_static_pytree
from reachjax.types import Array, ArrayLike, PyTree

BOUNDARIES = ("soft", "exact")


@register_static_pytree
@dataclasses.dataclass(frozen=True)
class ValueModel:
    """A system plus the SIREN architecture that represents its value; hashes by value.

    Attributes:
        system: the reachability problem (defines normalisation and scaling).
        hidden_features: SIREN width (512 in DeepReach).
        num_hidden_layers: hidden ``hidden x hidden`` layers (3 in DeepReach).
        boundary: ``"soft"`` (DeepReach, boundary loss) or ``"exact"``.
    """

    system: System
    hidden_features: int = 512
    num_hidden_layers: int = 3
    boundary: str = "soft"

    def __post_init__(self):
        if self.boundary not in BOUNDARIES:
            raise ValueError(f"boundary must be one of {BOUNDARIES}; got {self.boundary!r}")

    @property
    def network(self) -> Siren:
        return Siren(self.hidden_features, self.num_hidden_layers)

    @property
    def in_features(self) -> int:
        return self.system.input_dim

    def init(self, key: Array) -> PyTree:
        """Fresh DeepReach-initialised parameters."""
        return self.network.init(key, jnp.zeros((self.in_features,), jnp.float32))

    def network_input(self, t: ArrayLike, x: Array) -> Array:
        """``(in_features,)`` network input for time-to-go ``t`` (scalar) and state ``x``."""
        s = self.system
        parts = [jnp.reshape(t, (1,)).astype(x.dtype), s.normalise(x)]
        if s.extra_inputs:
            parts.append(jnp.zeros((s.extra_inputs,), x.dtype))
        return jnp.concatenate(parts)

    def output_scale(self, t: ArrayLike) -> ArrayLike:
        """``dV/do``: the factor from raw network output to real units at time-to-go ``t``."""
        s = self.system
        scale = s.value_var / s.value_normto
        return t * scale if self.boundary == "exact" else scale

    def value_offset(self, x: Array) -> Array:
        """The part of ``V`` that does not pass through the network."""
        s = self.system
        if self.boundary == "exact" or s.diff_model:
            return s.boundary_value(x)
        return jnp.asarray(s.value_mean, x.dtype)

    def value_from_output(self, t: ArrayLike, x: Array, output: Array) -> Array:
        """Real-units value from the raw network output ``output`` (scalar)."""
        return output * self.output_scale(t) + self.value_offset(x)

    def value(self, params: PyTree, t: ArrayLike, x: Array) -> Array:
        """``V(t, x)``, scalar, real units."""
        output = self.network.apply(params, self.network_input(t, x))[0]
        return self.value_from_output(t, x, output)

    def value_and_grad(self, params: PyTree, t: ArrayLike, x: Array) -> tuple[Array, Array]:
        """``(V, grad_x V)`` at one ``(t, x)``; the gradient has shape ``(state_dim,)``.

        One shared forward/backward pass through the SIREN (see
        ``siren_value_and_input_grad``); equal to ``jax.value_and_grad(self.value)``.
        """
        s = self.system
        output, input_grad = siren_value_and_input_grad(params, self.network_input(t, x))
        scale = self.output_scale(t)
        offset, offset_grad = jax.value_and_grad(self.value_offset)(x)
        state_grad = input_grad[1:1 + s.state_dim] / jnp.asarray(s.state_var, x.dtype)
        return output * scale + offset, state_grad * scale + offset_grad

    def config(self) -> dict:
        """JSON description of the model: its system and architecture."""
        from reachjax.systems import system_to_dict

        return {"system": system_to_dict(self.system), "hidden_features": self.hidden_features,
                "num_hidden_layers": self.num_hidden_layers, "boundary": self.boundary}

    def fingerprint(self, params: PyTree) -> str:
        """SHA-256 of the model configuration and the parameter values: the identity of a
        policy, recorded with every cached artefact made from it."""
        from reachjax.io import fingerprint

        return fingerprint(self.config(), params)

    def policy(self, params: PyTree, t: ArrayLike, x: Array) -> tuple[Array, Array]:
        """Optimal control and disturbance ``(u*, d*)`` from ``grad_x V`` at ``(t, x)``."""
        _, p = self.value_and_grad(params, t, x)
        s = self.system
        return s.optimal_control(x, p), s.optimal_disturbance(x, p)

    def closed_loop_dynamics(self, params: PyTree, t: ArrayLike, x: Array) -> Array:
        """``dx/dt`` under the learned policy at time-to-go ``t``."""
        u, d = self.policy(params, t, x)
        return self.system.dynamics(x, u, d)


def batched_values(model: ValueModel | ValueFunction, params: PyTree, t: ArrayLike, states: Array) -> Array:
    """``(n,)`` values of ``(n, state_dim)`` states at one time-to-go ``t``."""
    return jax.vmap(model.value, in_axes=(None, None, 0))(params, t, states)


_jitted_batched_values = jax.jit(batched_values)


def chunked_values(model: ValueModel | ValueFunction, params: PyTree, t: float, states: ArrayLike,
                   chunk: int = 8192) -> np.ndarray:
    """``(n,)`` float32 numpy values of ``(n, state_dim)`` states in fixed-size jitted chunks.

    The last chunk is padded, so one compilation serves any ``n``; memory stays bounded.
    """
    states = np.asarray(states, np.float32)
    t = np.float32(t)
    with jax.default_matmul_precision("highest"):
        return chunked_map(lambda block: _jitted_batched_values(model, params, t, block), states, chunk)


@register_static_pytree
@dataclasses.dataclass(frozen=True)
class ValueFunction:
    """Any JAX value function ``V(params, t, x)`` (or ``V(t, x)``) bundled with its system.

    Works wherever a ``ValueModel`` does (``rollout``, ``early_exit_rollout``, ``verify``):
    the policy comes from ``grad_x V`` through the system's optimal control, or from an
    explicit ``policy(t, x) -> (u, d)``. ``fn`` and ``policy`` are static (hashed by
    identity: reuse the same function objects to reuse compiled code); ``params`` (any
    pytree, or None) is passed to ``fn`` at each call. A grid solution, an analytic value or
    a network of another architecture are all one line.

    Attributes:
        system: the reachability problem.
        fn: ``fn(params, t, x)`` (``takes_params=True``) or ``fn(t, x)``: scalar V in real units.
        policy_fn: optional ``policy_fn(t, x) -> (u (control_dim,), d (disturbance_dim,))``.
        name: recorded in fingerprints and results.
    """

    system: System
    fn: Any
    takes_params: bool = True
    policy_fn: Any = None
    name: str = "value_function"

    def value(self, params: PyTree, t: ArrayLike, x: Array) -> Array:
        """``V(t, x)``, scalar, real units."""
        return self.fn(params, t, x) if self.takes_params else self.fn(t, x)

    def value_and_grad(self, params: PyTree, t: ArrayLike, x: Array) -> tuple[Array, Array]:
        """``(V, grad_x V)`` at one ``(t, x)`` by autodiff."""
        return jax.value_and_grad(lambda y: self.value(params, t, y))(x)

    def policy(self, params: PyTree, t: ArrayLike, x: Array) -> tuple[Array, Array]:
        """``(u*, d*)``: the explicit policy, or the optimal inputs from ``grad_x V``."""
        if self.policy_fn is not None:
            return self.policy_fn(t, x)
        _, p = self.value_and_grad(params, t, x)
        return self.system.optimal_control(x, p), self.system.optimal_disturbance(x, p)

    def closed_loop_dynamics(self, params: PyTree, t: ArrayLike, x: Array) -> Array:
        """``dx/dt`` under the policy at time-to-go ``t``."""
        u, d = self.policy(params, t, x)
        return self.system.dynamics(x, u, d)

    def config(self) -> dict:
        from reachjax.systems import system_to_dict

        qualname = getattr(self.fn, "__qualname__", repr(self.fn))
        return {"system": system_to_dict(self.system), "value_function": self.name, "fn": qualname,
                "policy": None if self.policy_fn is None else getattr(self.policy_fn, "__qualname__", "policy")}

    def fingerprint(self, params: PyTree) -> str:
        """SHA-256 of the configuration and ``params`` (the function's code is named, not hashed)."""
        from reachjax.io import fingerprint

        return fingerprint(self.config(), params if params is not None else {})
