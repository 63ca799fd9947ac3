"""A certified safety filter around any nominal controller (docs/deploy.md).

``SafetyFilter(value, certificate)`` keeps a system inside the certified set ``S_level`` of
``value`` (docs/method.md §5-6): ``filter(t, x, u_nominal) -> FilterOutput(u, active)`` for
one state at time-to-go ``t`` (seconds), ``vmap`` for batches. Everything is written on the
oriented margin ``m = sign * (V(t, x) - level)`` (``sign`` +1 for avoid, -1 for reach and
reach-avoid, ``reachjax.modes``), which is ``>= 0`` exactly inside ``S_level``:

- ``"switch"`` (least restrictive): ``u_nominal`` while ``m >= margin``, else the certified
  safety policy ``u*`` of ``value`` (``value.policy``).
- ``"qp"`` (control-affine systems only): the input of the box closest to ``u_nominal`` (in
  Euclidean norm) with ``dm/dt >= -alpha m`` along the dynamics, where ``dm/dt = sign * (-dV/dt_go
  + grad_x V . (f + G u + H d*))`` (time-to-go falls as time runs). One affine constraint on a
  box: the exact piecewise-linear solve on the multiplier ``lambda`` of
  ``u(lambda) = clip(u_nominal + lambda b, lo, hi)``; where no input of the box meets the
  constraint, the box input that best meets it (the vertex ``u*`` on the non-zero rows of ``b``).

The disturbance is the system's worst case ``d* = optimal_disturbance(x, grad_x V)`` (the one
the certificate's rollouts used); a nominal input outside the box is clipped into it first.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from reachjax.certificates.results import Certificate
from reachjax.systems.base import System
from reachjax.systems.control_affine import ControlAffineSystem
from reachjax.types import Array, ArrayLike
from reachjax.value.base import Value, as_value

FILTER_MODES = ("switch", "qp")

__all__ = ["FILTER_MODES", "FilterOutput", "FilteredPolicy", "SafetyFilter", "box_qp", "filter_policy"]


@dataclasses.dataclass(frozen=True)
class FilterOutput:
    """What the filter applies to one state.

    Attributes:
        u: ``(control_dim,)`` the input to apply (inside the control box).
        active: bool scalar, whether the filter changed the (clipped) nominal input.
    """

    u: Array
    active: Array


jax.tree_util.register_dataclass(FilterOutput, data_fields=["u", "active"], meta_fields=[])


@dataclasses.dataclass(frozen=True)
class _Claim:
    """The certificate as static pytree data: compares and hashes by its JSON."""

    certificate: Certificate

    def _key(self) -> str:
        return json.dumps(self.certificate.to_json(), sort_keys=True, default=str)

    def __hash__(self) -> int:
        return hash(self._key())

    def __eq__(self, other) -> bool:
        return isinstance(other, _Claim) and self._key() == other._key()


@dataclasses.dataclass(frozen=True)
class SafetyFilter:
    """The certified set of ``value`` and its policy as a filter; a pytree (leaves: the value's).

    ``SafetyFilter(value, verification.certificate, mode="switch", margin=0.05)``.

    Attributes:
        value: the set's value function (an ``rj.Value``); its policy is the safety policy.
        certificate: a valid, certified ``Certificate`` (its ``level`` is the set's).
        mode: ``"switch"`` or ``"qp"`` (control-affine systems only).
        margin: V units (>= 0); switch: the filter takes over once ``m < margin``.
        alpha: 1/s (> 0); qp: the decay rate of the margin the constraint allows.
    """

    value: Any
    certificate: Certificate
    mode: str = "switch"
    margin: float = 0.0
    alpha: float = 1.0

    def __post_init__(self):
        as_value(self.value, "value")
        c = self.certificate
        if not isinstance(c, Certificate):
            raise TypeError(f"certificate must be an rj.Certificate (verification.certificate); got "
                            f"{type(c).__name__}")
        if not (c.certified and c.valid and c.level is not None and np.isfinite(c.level)):
            raise ValueError(f"certificate must certify a set (certified, valid, finite level); got certified="
                             f"{c.certified}, valid={c.valid}, level={c.level}" + (f" ({c.note})" if c.note else ""))
        if self.mode not in FILTER_MODES:
            raise ValueError(f"mode must be one of {FILTER_MODES}; got mode={self.mode!r}")
        if self.mode == "qp" and not isinstance(self.system, ControlAffineSystem):
            raise ValueError(f"mode='qp' needs a control-affine system (rj.ControlAffineSystem); "
                             f"{type(self.system).__name__} is not: use mode='switch'")
        if not (isinstance(self.margin, (int, float)) and np.isfinite(self.margin) and self.margin >= 0):
            raise ValueError(f"margin must be a finite number >= 0 (V units); got margin={self.margin!r}")
        if not (isinstance(self.alpha, (int, float)) and np.isfinite(self.alpha) and self.alpha > 0):
            raise ValueError(f"alpha must be a finite number > 0 (1/s); got alpha={self.alpha!r}")
        object.__setattr__(self, "margin", float(self.margin))
        object.__setattr__(self, "alpha", float(self.alpha))

    @classmethod
    def from_verification(cls, value: Value, verification: Any, **settings) -> SafetyFilter:
        """The filter of ``verification.certificate`` (an ``rj.Verification``, e.g. from
        ``rj.load_verification``) around ``value``, which must be the network it certified:
        same system and mode, and the fingerprint its provenance records (when it records one)."""
        value = as_value(value, "value")
        system = value.system
        if verification.system != system.name or verification.mode != system.mode:
            raise ValueError(f"the results certify {verification.system} ({verification.mode}); the value function "
                             f"is of {system.name} ({system.mode})")
        recorded = (verification.provenance or {}).get("policy_fingerprint")
        if recorded is not None and recorded != value.fingerprint():
            raise ValueError(f"the results were computed for the value function with fingerprint {recorded[:16]}..., "
                             f"not this one ({value.fingerprint()[:16]}...): pass the checkpoint that was verified")
        return cls(value, verification.certificate, **settings)

    @property
    def system(self) -> System:
        return self.value.system

    @property
    def level(self) -> float:
        """The certified level, V units."""
        return float(self.certificate.level)  # type: ignore[arg-type]  # certified: never None

    @property
    def sign(self) -> float:
        return self.system.mode.sign

    def monitor(self, t: ArrayLike, x: Array) -> Array:
        """Oriented margin ``sign * (V(t, x) - level)`` (scalar, V units): ``>= 0`` inside the
        certified set (for avoid, ``V - level``)."""
        return self.sign * (self.value.value(t, x) - self.level)

    def control_box(self, dtype: Any = jnp.float32) -> tuple[Array, Array]:
        """``(lo, hi)``, each ``(control_dim,)``: the admissible inputs."""
        lo, hi = control_bounds(self.system)
        return jnp.asarray(lo, dtype), jnp.asarray(hi, dtype)

    def filter(self, t: ArrayLike, x: Array, u_nominal: ArrayLike) -> FilterOutput:
        """The input to apply at time-to-go ``t`` (seconds) in state ``x`` (``(state_dim,)``)
        given the nominal ``u_nominal`` (``(control_dim,)``)."""
        u, active, _ = self.apply(t, x, u_nominal)
        return FilterOutput(u, active)

    def apply(self, t: ArrayLike, x: Array, u_nominal: ArrayLike) -> tuple[Array, Array, Array]:
        """``(u, active, d*)`` in one pass through the value function (what ``filter`` and the
        filtered loop's policy use)."""
        lo, hi = self.control_box(x.dtype)
        u_nom = jnp.clip(jnp.asarray(u_nominal, x.dtype).reshape(lo.shape), lo, hi)
        if self.mode == "switch":
            v, u_safe, d = self._value_and_policy(t, x)
            active = self.sign * (v - self.level) < self.margin
            return jnp.clip(jnp.where(active, u_safe, u_nom), lo, hi), active, d
        b, r, d = self._constraint(t, x)
        u, active = box_qp(u_nom, b, r, lo, hi)
        return u, active, d

    def _value_and_policy(self, t: ArrayLike, x: Array) -> tuple[Array, Array, Array]:
        """``(V, u*, d*)``: one fused pass where the policy is the default one from ``grad_x V``."""
        if type(self.value).policy is Value.policy:
            v, p = self.value.value_and_grad(t, x)
            return v, self.system.optimal_control(x, p), self.system.optimal_disturbance(x, p)
        u, d = self.value.policy(t, x)
        return self.value.value(t, x), u, d

    def _constraint(self, t: ArrayLike, x: Array) -> tuple[Array, Array, Array]:
        """``(b, r, d*)``: the qp constraint ``b . u >= r`` at ``(t, x)`` and the disturbance in it."""
        system: ControlAffineSystem = self.system  # type: ignore[assignment]  # checked in __post_init__
        t = jnp.asarray(t, x.dtype)
        v, (v_t, p) = jax.value_and_grad(self.value.value, argnums=(0, 1))(t, x)
        m = self.sign * (v - self.level)
        d = system.optimal_disturbance(x, p)
        free = p @ system.drift(x) - v_t
        if system.disturbance_dim:
            free = free + p @ (system.disturbance_matrix(x) @ d)
        b = self.sign * (system.control_matrix(x).T @ p)
        return b, -self.alpha * m - self.sign * free, d

    def disturbance(self, t: ArrayLike, x: Array) -> Array:
        """``(disturbance_dim,)`` the worst-case disturbance ``d*`` the certificate assumes."""
        return self.value.policy(t, x)[1]

    def batch(self) -> Callable:
        """``(t (n,), x (n, state_dim), u_nominal (n, control_dim)) -> FilterOutput`` of ``(n, ...)``."""
        return jax.vmap(self.filter)

    def config(self) -> dict:
        """JSON description: mode, margin, alpha, level and the certificate."""
        return {"mode": self.mode, "margin": self.margin, "alpha": self.alpha, "level": self.level,
                "certificate": self.certificate.to_json()}


def _flatten(f: SafetyFilter):
    return (f.value,), (_Claim(f.certificate), f.mode, f.margin, f.alpha)


def _unflatten(aux, children) -> SafetyFilter:
    claim, mode, margin, alpha = aux
    out = object.__new__(SafetyFilter)  # leaves may be tracers: skip the checks of __post_init__
    for name, item in (("value", children[0]), ("certificate", claim.certificate), ("mode", mode),
                       ("margin", margin), ("alpha", alpha)):
        object.__setattr__(out, name, item)
    return out


jax.tree_util.register_pytree_node(SafetyFilter, _flatten, _unflatten)


def control_bounds(system: System) -> tuple[np.ndarray, np.ndarray]:
    """``(lo, hi)`` float64 control box of ``system`` (``control_bounds``); a ValueError naming
    the system when it declares none."""
    bounds = getattr(system, "control_bounds", None)
    if bounds is None:
        raise ValueError(f"{type(system).__name__} declares no control_bounds ((lo,) * control_dim, (hi,) * "
                         "control_dim): the filter needs the input box")
    lo, hi = (np.asarray(b, np.float64).reshape(-1) for b in bounds)
    if lo.shape != (system.control_dim,) or hi.shape != lo.shape or np.any(lo > hi):
        raise ValueError(f"{type(system).__name__}.control_bounds must be ((lo,) * {system.control_dim}, (hi,) * "
                         f"{system.control_dim}) with lo <= hi; got {bounds!r}")
    return lo, hi


def box_qp(u_nom: Array, b: Array, r: ArrayLike, lo: Array, hi: Array) -> tuple[Array, Array]:
    """``argmin ||u - u_nom||`` over ``lo <= u <= hi`` with ``b . u >= r``; returns ``(u, active)``.

    ``u_nom`` must lie in the box. KKT: ``u(lambda) = clip(u_nom + lambda b, lo, hi)`` with
    ``lambda >= 0`` and ``g(lambda) = b . u(lambda)`` non-decreasing and piecewise linear, with
    breakpoints where a coordinate meets its bound; the smallest ``lambda`` with ``g >= r`` is
    found exactly between two breakpoints. Infeasible (``max_box b . u < r``): the box maximiser
    of ``b . u`` (``u_nom`` on the rows with ``b_i = 0``). ``active``: the constraint binds.
    """
    def u_at(lam):
        return jnp.clip(u_nom + lam * b, lo, hi)

    tiny = jnp.finfo(u_nom.dtype).tiny
    safe_b = jnp.where(b == 0, 1.0, b)
    hits = jnp.concatenate([(lo - u_nom) / safe_b, (hi - u_nom) / safe_b])
    hits = jnp.where(jnp.concatenate([b, b]) == 0, 0.0, jnp.maximum(hits, 0.0))
    lams = jnp.sort(jnp.concatenate([jnp.zeros((1,), u_nom.dtype), hits]))
    g = jax.vmap(lambda lam: b @ u_at(lam))(lams)
    reached = g >= r
    j = jnp.argmax(reached)  # first breakpoint with g >= r (0 when none: infeasible, handled below)
    lam0, lam1 = lams[jnp.maximum(j - 1, 0)], lams[j]
    g0, g1 = g[jnp.maximum(j - 1, 0)], g[j]
    lam = lam0 + (lam1 - lam0) * jnp.clip((r - g0) / jnp.maximum(g1 - g0, tiny), 0.0, 1.0)
    best = jnp.where(b > 0, hi, jnp.where(b < 0, lo, u_nom))
    feasible = jnp.any(reached)
    binds = g[0] < r
    u = jnp.where(binds, jnp.where(feasible, u_at(lam), best), u_nom)
    return jnp.clip(u, lo, hi), binds


@dataclasses.dataclass(frozen=True)
class FilteredPolicy(Value):
    """The closed loop a filter deploys, as a ``Value`` for ``verify(..., policy=...)``: the
    value of the filter's set, and the policy ``(filter(t, x, nominal(t, x)).u, d*)``.

    Attributes:
        safety_filter: the ``SafetyFilter`` (pytree leaves: its value's).
        nominal: ``nominal(t, x) -> (control_dim,)`` a JAX callable (static; its code is fingerprinted).
        name: recorded in the fingerprint.
        enabled: False for the nominal loop alone (clipped to the input box, same ``d*``).
    """

    safety_filter: SafetyFilter
    nominal: Any = dataclasses.field(metadata={"static": True})
    name: str = dataclasses.field(default="nominal", metadata={"static": True})
    enabled: bool = dataclasses.field(default=True, metadata={"static": True})

    @property
    def system(self) -> System:
        return self.safety_filter.system

    def value(self, t: ArrayLike, x: Array) -> Array:
        return self.safety_filter.value.value(t, x)

    def value_and_grad(self, t: ArrayLike, x: Array) -> tuple[Array, Array]:
        return self.safety_filter.value.value_and_grad(t, x)

    def policy(self, t: ArrayLike, x: Array) -> tuple[Array, Array]:
        u, _, d = self.safety_filter.apply(t, x, self.nominal(t, x))
        if not self.enabled:
            lo, hi = self.safety_filter.control_box(x.dtype)
            u = jnp.clip(jnp.asarray(self.nominal(t, x), x.dtype).reshape(lo.shape), lo, hi)
        return u, d

    def fingerprint(self) -> str:
        """SHA-256 of the filter's value, its settings and certificate, and the nominal's code."""
        from reachjax.util.fingerprint import code_fingerprint, fingerprint

        return fingerprint({"kind": "safety_filter", "value": self.safety_filter.value.fingerprint(),
                            "filter": self.safety_filter.config(), "name": self.name, "enabled": self.enabled,
                            "nominal": code_fingerprint(self.nominal, "nominal")})


def filter_policy(safety_filter: SafetyFilter, nominal: Callable, name: str = "nominal", *,
                  enabled: bool = True) -> FilteredPolicy:
    """The filtered closed loop with ``nominal(t, x) -> u`` as a policy ``verify`` certifies:
    ``verify(filter_policy(f, nominal), settings, set_value=f.value)``; ``enabled=False``: the
    nominal loop alone, for comparison."""
    if not isinstance(safety_filter, SafetyFilter):
        raise TypeError(f"safety_filter must be an rj.deploy.SafetyFilter; got {type(safety_filter).__name__}")
    if not callable(nominal):
        raise TypeError(f"nominal must be a JAX callable nominal(t, x) -> u (control_dim,); got "
                        f"{type(nominal).__name__}")
    return FilteredPolicy(safety_filter, nominal, name, bool(enabled))
