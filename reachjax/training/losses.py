"""DeepReach losses: HJB-VI and reach-avoid residuals, boundary loss, adaptive boundary weight.

docs/method.md §3, with ``t`` the time-to-go and ``V`` in real units:

- avoid / reach ("minWith target"): ``r = max(dV/dt - H(x, grad_x V), V - l(x))``;
- reach-avoid (BRAT): ``r = min(max(dV/dt - H, V - l), V + g)``;
- ``L_pde = sum |r|`` over the batch, ``L_bc = sum over t == 0 rows of |V - b(x)|``
  with ``b = system.boundary_value`` (``l``, or ``max(l, -g)`` for reach-avoid);
- ``adj_rel_grads``: ``w <- 0.9 w + 0.1 mean|grad L_pde| / mean|grad L_bc|`` when ``L_pde > 0.01``.

Every formula is written for one ``(t, x)`` and ``vmap``ped. A value is an ``rj.Value``
(``value.value(t, x) -> V``); ``dV/dt`` and ``grad_x V`` come from autodiff of the
real-units value (``value_and_derivatives``).

On a ``NeuralValue`` (a SIREN with its parameters) ``pde_loss`` runs ``networks.siren_and_input_grad``
(one pass giving the network output and its input gradient, with a hand-written
parameter backward pass), and on the CPU its gradient chunk by chunk (``fused_chunk_size``:
each chunk's forward and backward passes run while its activations are still in cache);
``mode="reverse"`` (autodiff, reverse over reverse) and
``mode="forward"`` (a ``vmap``ped ``jvp``) compute the same and are kept for checks.
Their speeds are measured by ``benchmarks/training_throughput.py``.
"""

from __future__ import annotations

import functools
from typing import Any, NamedTuple, TypeGuard

import jax
import jax.numpy as jnp
import numpy as np
from jax.custom_derivatives import CustomVJPPrimal

from reachjax.systems.base import System
from reachjax.value.base import NeuralValue, Value, as_value
from reachjax.value.siren import siren_and_input_grad

__all__ = [
    "DERIVATIVE_MODES", "Derivatives", "batch_derivatives", "boundary_loss", "fused_chunk_size",
    "hjb_residual", "pde_loss", "pde_residuals", "pointwise_residual", "siren_and_input_grad", "update_boundary_weight",
    "value_and_derivatives",
]

#: How ``value_and_derivatives`` differentiates with respect to ``(t, x)``.
DERIVATIVE_MODES = ("auto", "fused", "reverse", "forward")

def _is_neural(value) -> TypeGuard[NeuralValue]:
    return isinstance(value, NeuralValue)

# ---------------------------------------------------------------------------- values


class Derivatives(NamedTuple):
    """``V``, ``dV/dt`` (time-to-go) and ``grad_x V`` at one ``(t, x)`` (or batched: a leading axis)."""

    value: Any
    dvdt: Any
    dvdx: Any


def value_and_derivatives(value: Value, t, x, *, mode: str = "reverse") -> Derivatives:
    """``V(t, x)`` with its time and state derivatives at one point, sharing the forward pass.

    Args:
        value: an ``rj.Value``.
        t: scalar time-to-go.
        x: ``(state_dim,)`` state.
        mode: ``"reverse"`` (one backward pass) or ``"forward"`` (``1 + state_dim``
            tangents pushed together by a ``vmap``ped ``jvp``).
    """
    fn = as_value(value).value
    t = jnp.asarray(t, x.dtype)
    if mode == "reverse":
        v, (dvdt, dvdx) = jax.value_and_grad(fn, argnums=(0, 1))(t, x)
        return Derivatives(v, dvdt, dvdx)
    if mode == "forward":
        tx = jnp.concatenate([t[None], x])

        def push(direction):
            return jax.jvp(lambda z: fn(z[0], z[1:]), (tx,), (direction,))

        v, jac = jax.vmap(push, out_axes=(None, 0))(jnp.eye(tx.shape[0], dtype=x.dtype))
        return Derivatives(v, jac[0], jac[1:])
    raise ValueError(f"mode must be 'reverse' or 'forward' for one point; got {mode!r}")


def batch_derivatives(value: Value, t, x, *, mode: str = "auto") -> Derivatives:
    """``value_and_derivatives`` over a batch: ``t`` (n,), ``x`` (n, state_dim).

    ``mode="fused"`` (what ``"auto"`` picks for a ``NeuralValue``) runs the
    SIREN once over the batch with ``siren_and_input_grad``, whose hand-written backward
    pass for the parameters does 6 matrix products per hidden layer and few elementwise
    passes; ``"reverse"`` / ``"forward"`` ``vmap`` the autodiff of ``value_and_derivatives``
    (``"auto"`` picks ``"reverse"`` for any other value).
    """
    value = as_value(value)
    if mode == "auto":
        mode = "fused" if _is_neural(value) else "reverse"
    if mode != "fused":
        return jax.vmap(lambda ti, xi: value_and_derivatives(value, ti, xi, mode=mode))(t, x)
    if not _is_neural(value):
        raise ValueError(f"mode='fused' needs a NeuralValue (a SIREN with its parameters); got {type(value).__name__}")
    model, params = value.model, value.params
    t = jnp.asarray(t, x.dtype)
    inputs = jax.vmap(model.network_input)(t, x)
    out, grad_in = siren_and_input_grad(params, inputs)

    def to_real_units(ti, xi, oi, gi):
        # chain rule through the (linear) network input and value_from_output
        jt, jx = jax.jacfwd(model.network_input, argnums=(0, 1))(ti, xi)
        v, (ft, fx, fo) = jax.value_and_grad(model.value_from_output, argnums=(0, 1, 2))(ti, xi, oi)
        return Derivatives(v, ft + fo * (gi @ jt), fx + fo * (gi @ jx))

    return jax.vmap(to_real_units)(t, x, out, grad_in)


# ---------------------------------------------------------------------------- residuals


def hjb_residual(system: System, d: Derivatives, x):
    """Pointwise HJB-VI residual (signed) from the value and its derivatives at state ``x``.

    avoid / reach: ``max(dV/dt - H, V - l)``; reach-avoid: ``min(max(dV/dt - H, V - l), V + g)``.
    """
    r = jnp.maximum(d.dvdt - system.hamiltonian(x, d.dvdx), d.value - system.target(x))
    if system.mode.has_avoid_set:
        r = jnp.minimum(r, d.value + system.avoid_set(x))
    return r


def pointwise_residual(system: System, value: Value, t, x, *, mode: str = "reverse"):
    """``hjb_residual`` of ``value`` at one ``(t, x)``."""
    return hjb_residual(system, value_and_derivatives(value, t, x, mode=mode), x)


def pde_residuals(system: System, value: Value, t, x, *, mode: str = "auto"):
    """``(n,)`` residuals ``r(t_i, x_i)`` of a batch: ``t`` (n,), ``x`` (n, state_dim)."""
    d = batch_derivatives(value, t, x, mode=mode)
    return jax.vmap(lambda di, xi: hjb_residual(system, di, xi))(d, x)


def fused_chunk_size(hidden_features: int) -> int | None:
    """Points per chunk of ``pde_loss``'s fused gradient: ``None`` (the whole batch) off the CPU.

    On the CPU, ``2**17 / hidden_features`` points (a multiple of 64, at least 512; 1024 for a
    width of 128, 512 for 512): one chunk's ``(points, hidden)`` activations and their adjoints
    stay in the core caches between the passes that produce and consume them, where the whole
    batch's would go through memory (chosen by ``benchmarks.training_throughput`` timings).
    """
    if jax.default_backend() != "cpu":
        return None
    return max(512, (2 ** 17 // max(int(hidden_features), 1)) // 64 * 64)


def pde_loss(system: System, value: Value, t, x, *, mode: str = "auto", chunk_size: int | None = -1):
    """``L_pde = sum_i |r(t_i, x_i)|`` over a batch (see ``batch_derivatives`` for ``mode``).

    With ``mode="fused"`` on a ``NeuralValue`` (``"auto"`` picks it) the value is
    the same as unchunked, and reverse-mode derivatives are computed chunk by chunk: each chunk
    of ``chunk_size`` points runs its forward pass, input-gradient chain and backward pass
    before the next starts (the loss is a sum of per-point terms, so its gradient is the sum
    of the chunks' gradients). ``chunk_size=-1`` picks ``fused_chunk_size``; ``None`` runs
    the whole batch at once.
    """
    if mode == "auto":
        mode = "fused" if _is_neural(value) else "reverse"
    if mode == "fused" and _is_neural(value):
        model, params = value.model, value.params
        chunk = fused_chunk_size(model.hidden_features) if chunk_size == -1 else chunk_size
        if chunk is not None and chunk < t.shape[0]:
            return _chunked_fused_loss(system, model, int(chunk), params, t, x)
    return jnp.sum(jnp.abs(pde_residuals(system, value, t, x, mode=mode)))


def _fused_abs_residuals(system, model, params, t, x):
    return jnp.abs(pde_residuals(system, model.bind(params), t, x, mode="fused"))


@functools.partial(jax.custom_vjp, nondiff_argnums=(0, 1, 2))
def _chunked_fused_loss(system, model, chunk, params, t, x):
    return jnp.sum(_fused_abs_residuals(system, model, params, t, x))


def _chunked_fused_loss_fwd(system, model, chunk, params, t, x):
    """Per-point ``|r|`` and the gradients, chunk by chunk (a ``scan``, then the remainder)."""
    wrt_tx = t.perturbed or x.perturbed  # the training step differentiates only the parameters
    params = jax.tree.map(lambda leaf: leaf.value, params, is_leaf=lambda leaf: isinstance(leaf, CustomVJPPrimal))
    t, x = t.value, x.value

    def chunk_pass(tc, xc):
        if wrt_tx:
            r, vjp = jax.vjp(lambda p, a, b: _fused_abs_residuals(system, model, p, a, b), params, tc, xc)
            return r, vjp(jnp.ones_like(r))
        r, vjp = jax.vjp(lambda p: _fused_abs_residuals(system, model, p, tc, xc), params)
        return r, (vjp(jnp.ones_like(r))[0], None, None)

    n = t.shape[0]
    k = n // chunk

    def body(g_params, txc):
        r, (gp, gt, gx) = chunk_pass(*txc)
        return jax.tree.map(jnp.add, g_params, gp), (r, gt, gx)

    head = (t[:k * chunk].reshape(k, chunk), x[:k * chunk].reshape(k, chunk, *x.shape[1:]))
    g_params, (r, gt, gx) = jax.lax.scan(body, jax.tree.map(jnp.zeros_like, params), head)
    rs, gts, gxs = [r.reshape(-1)], [gt], [gx]
    if k * chunk < n:
        r, (gp, gt, gx) = chunk_pass(t[k * chunk:], x[k * chunk:])
        g_params = jax.tree.map(jnp.add, g_params, gp)
        rs.append(r)
        gts.append(gt)
        gxs.append(gx)
    g_t = jnp.concatenate([g.reshape(-1) for g in gts]) if wrt_tx else None
    g_x = jnp.concatenate([g.reshape(-1, *x.shape[1:]) for g in gxs]) if wrt_tx else None
    return jnp.sum(jnp.concatenate(rs)), (g_params, g_t, g_x)


def _chunked_fused_loss_bwd(system, model, chunk, res, ct):
    g_params, g_t, g_x = res
    scale = lambda g: None if g is None else ct * g
    return jax.tree.map(scale, g_params), scale(g_t), scale(g_x)


_chunked_fused_loss.defvjp(_chunked_fused_loss_fwd, _chunked_fused_loss_bwd, symbolic_zeros=True)


def boundary_loss(system: System, value: Value, t, x):
    """``L_bc = sum over rows with t == 0 of |V(0, x) - b(x)|``; ``t`` (n,), ``x`` (n, state_dim)."""
    value = as_value(value)
    err = jax.vmap(lambda ti, xi: value.value(ti, xi) - system.boundary_value(xi))(t, x)
    return jnp.sum(jnp.where(t == 0, jnp.abs(err), 0.0))


# ---------------------------------------------------------------------------- weighting


def _mean_abs(tree):
    leaves = jax.tree_util.tree_leaves(tree)
    total = sum(jnp.sum(jnp.abs(leaf)) for leaf in leaves)
    return total / sum(int(np.prod(leaf.shape)) for leaf in leaves)


def update_boundary_weight(weight, grads_pde, grads_bc, loss_pde, *, threshold: float = 0.01,
                           momentum: float = 0.9):
    """DeepReach's ``adj_rel_grads`` step for the boundary weight (functional; starts at 1).

    ``w <- momentum w + (1 - momentum) mean|grads_pde| / mean|grads_bc|`` where the means run
    over every parameter entry, applied only when ``loss_pde > threshold`` (and the boundary
    gradient is not identically zero); otherwise ``w`` is returned unchanged.
    """
    den = _mean_abs(grads_bc)
    ratio = _mean_abs(grads_pde) / jnp.where(den > 0, den, 1.0)
    new = momentum * weight + (1.0 - momentum) * ratio
    return jnp.where((loss_pde > threshold) & (den > 0), new, weight)
