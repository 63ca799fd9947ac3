"""Systems from their dynamics alone: ``dx/dt = f(x) + G(x) u + H(x) d`` with box input sets.

A subclass (a frozen dataclass, registered as a static pytree) defines for one state
``drift(x)`` (``f``, shape ``(state_dim,)``), ``control_matrix(x)`` (``G``, ``(state_dim,
control_dim)``), optionally ``disturbance_matrix(x)`` (``H``), the box bounds
``control_bounds`` / ``disturbance_bounds`` (``((lo, ...), (hi, ...))``), ``target`` (and
``avoid_set`` for reach-avoid), the test box and the normalisation. The Hamiltonian and the
optimal inputs follow from the mode (``Mode.control_maximises``): with ``c = G^T p`` the
control term of ``H`` is ``sum_i max/min over u_i in [lo_i, hi_i] of c_i u_i``, attained at
``u_i = mid_i + half_i sign(c_i)`` (maximising) or ``mid_i - half_i sign(c_i)``; the
disturbance plays the other side. ``check_system`` tests any system's Hamiltonian and
optimal inputs against densely sampled inputs.
"""

from __future__ import annotations

import dataclasses
from typing import ClassVar

import jax
import jax.numpy as jnp
import numpy as np

from reachjax.systems.base import System

__all__ = ["ControlAffineSystem", "SystemCheckError", "check_system"]


def _box(bounds, dim, what):
    if dim == 0:
        return np.zeros((0,)), np.zeros((0,))
    lo, hi = (np.asarray(b, np.float64).reshape(-1) for b in bounds)
    if lo.shape != (dim,) or hi.shape != (dim,) or not np.all(lo <= hi):
        raise ValueError(f"{what} must be ((lo,) * {dim}, (hi,) * {dim}) with lo <= hi; got {bounds!r}")
    return lo, hi


@dataclasses.dataclass(frozen=True)
class ControlAffineSystem(System):
    """``dx/dt = drift(x) + control_matrix(x) u + disturbance_matrix(x) d`` on box input sets."""

    control_bounds: ClassVar[tuple] = ((), ())
    disturbance_bounds: ClassVar[tuple] = ((), ())

    def drift(self, x: jax.Array) -> jax.Array:
        """``f(x)``, ``(state_dim,)``."""
        raise NotImplementedError(f"{type(self).__name__} must define drift(x)")

    def control_matrix(self, x: jax.Array) -> jax.Array:
        """``G(x)``, ``(state_dim, control_dim)``."""
        raise NotImplementedError(f"{type(self).__name__} must define control_matrix(x)")

    def disturbance_matrix(self, x: jax.Array) -> jax.Array:
        """``H(x)``, ``(state_dim, disturbance_dim)`` (zero columns by default)."""
        return jnp.zeros((self.state_dim, self.disturbance_dim), x.dtype)

    def _halves(self, bounds, dim, what, dtype):
        lo, hi = _box(bounds, dim, what)
        return jnp.asarray((lo + hi) / 2, dtype), jnp.asarray((hi - lo) / 2, dtype)

    def dynamics(self, x: jax.Array, u: jax.Array, d: jax.Array) -> jax.Array:
        out = self.drift(x) + self.control_matrix(x) @ u
        return out + self.disturbance_matrix(x) @ d if self.disturbance_dim else out

    def optimal_control(self, x: jax.Array, p: jax.Array) -> jax.Array:
        mid, half = self._halves(self.control_bounds, self.control_dim, "control_bounds", x.dtype)
        c = self.control_matrix(x).T @ p
        return mid + (1.0 if self.mode.control_maximises else -1.0) * half * jnp.sign(c)

    def optimal_disturbance(self, x: jax.Array, p: jax.Array) -> jax.Array:
        if not self.disturbance_dim:
            return jnp.zeros((0,), x.dtype)
        mid, half = self._halves(self.disturbance_bounds, self.disturbance_dim, "disturbance_bounds", x.dtype)
        c = self.disturbance_matrix(x).T @ p
        return mid - (1.0 if self.mode.control_maximises else -1.0) * half * jnp.sign(c)

    def hamiltonian(self, x: jax.Array, p: jax.Array) -> jax.Array:
        return p @ self.dynamics(x, self.optimal_control(x, p), self.optimal_disturbance(x, p))

    def control_samples(self, num: int, seed: int = 0) -> np.ndarray:
        return _box_samples(self.control_bounds, self.control_dim, num, seed, "control_bounds")

    def disturbance_samples(self, num: int, seed: int = 0) -> np.ndarray:
        return _box_samples(self.disturbance_bounds, self.disturbance_dim, num, seed, "disturbance_bounds")


def _box_samples(bounds, dim, num, seed, what):
    """The box's vertices, then uniform points: ``(max(num, 2**dim), dim)``."""
    if dim == 0:
        return np.zeros((num, 0))
    lo, hi = _box(bounds, dim, what)
    corners = np.array(np.meshgrid(*[[a, b] for a, b in zip(lo, hi)], indexing="ij")).reshape(dim, -1).T
    inner = np.random.default_rng(seed).uniform(lo, hi, (max(num - len(corners), 0), dim))
    return np.concatenate([corners, inner])


class SystemCheckError(ValueError):
    """A system's Hamiltonian or optimal inputs disagree with its dynamics."""


def check_system(system: System, *, num_states: int = 256, num_inputs: int = 64, seed: int = 0,
                 rtol: float = 1e-4) -> dict:
    """Check ``hamiltonian`` and the optimal inputs against densely sampled admissible inputs.

    At ``num_states`` random test-box states and costates: ``p . f(x, u*, d*)`` must equal
    ``H(x, p)``; no sampled control may beat ``u*`` against ``d*`` (avoid: larger, reach:
    smaller) and no sampled disturbance may beat ``d*`` against ``u*``. Raises
    ``SystemCheckError`` naming the first mismatch and the state; returns the largest errors.
    """
    key_x, key_p = jax.random.split(jax.random.PRNGKey(seed))
    x = system.sample_test_box(key_x, num_states)
    p = jax.random.normal(key_p, (num_states, system.state_dim))
    us = jnp.asarray(system.control_samples(num_inputs, seed), jnp.float32)
    ds = jnp.asarray(system.disturbance_samples(num_inputs, seed), jnp.float32)
    sign = 1.0 if system.mode.control_maximises else -1.0

    def one(x, p):
        u, d = system.optimal_control(x, p), system.optimal_disturbance(x, p)
        h = system.hamiltonian(x, p)
        h_opt = p @ system.dynamics(x, u, d)
        best_u = jnp.max(sign * jax.vmap(lambda ui: p @ system.dynamics(x, ui, d))(us))
        best_d = jnp.max(-sign * jax.vmap(lambda di: p @ system.dynamics(x, u, di))(ds)) if ds.shape[1] else -sign * h
        return h, h_opt, best_u, best_d

    h, h_opt, best_u, best_d = (np.asarray(a, np.float64) for a in jax.vmap(one)(x, p))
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
    return {name: float(err.max()) for name, err in errors.items()}
